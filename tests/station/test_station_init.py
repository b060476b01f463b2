"""`station init` (issue "Keeping a cell calibrated", A station folder): from a config, the folder
stands alone (URDF and board file copied in, paths relative to the folder, [acceptance] written
out); from --sim, a [sim] table; a misuse is one line, exit 2, and writes nothing."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

from typer.testing import CliRunner

from station.cli import app
from station.lifecycle import load_setup
from station.stationdir import StationDir

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "fixtures" / "stations" / "ur5e_example.toml"


def cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.stdout, r.stderr


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def test_init_from_a_config_makes_a_folder_that_stands_alone(tmp_path):
    root = tmp_path / "cell"
    code, out, err = cli("init", str(root), "--config", str(EXAMPLE))
    assert code == 0, err
    assert f"next: station recalibrate --station {root}" in out
    doc = tomllib.loads((root / "station.toml").read_text())
    assert doc["robot"]["urdf"] == "robot/ur5e.urdf" and doc["board"]["file"] == "robot/charuco_a4.json"
    assert (root / "robot" / "ur5e.urdf").read_bytes() == (ROOT / "fixtures" / "robots" / "ur5e.urdf").read_bytes()
    assert doc["acceptance"]["max_position_error_mm"] == 0.2 and doc["acceptance"]["check_alpha"] == 0.01
    assert (root / "models").is_dir() and (root / "runs").is_dir() and not (root / "current").exists()
    # Moved elsewhere, it still reads: nothing refers outside the folder.
    moved = tmp_path / "elsewhere" / "cell"
    shutil.move(str(root), str(moved))
    setup = load_setup(StationDir.open(moved))
    assert setup.config is not None and Path(setup.config.robot.urdf) == moved.resolve() / "robot" / "ur5e.urdf"
    assert setup.acceptance.max_position_error_m == 2e-4
    # A second init over it is refused and changes nothing.
    before = (moved / "station.toml").read_bytes()
    code, _, err = cli("init", str(moved), "--sim")
    assert code == 2 and "already a station folder" in _one_error_line(err)
    assert (moved / "station.toml").read_bytes() == before


def test_init_misuse_is_one_line_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    text = EXAMPLE.read_text().replace('"../', f'"{EXAMPLE.parent.parent}/')
    bad.write_text(text.replace("standoff_mm = 300", "standoff_m = 200"))
    cases = [
        (["--config", str(tmp_path / "missing.toml")], "config file not found"),
        (["--config", str(bad)], "were millimetres meant"),
        ([], "give exactly one of --config FILE or --sim"),
        (["--sim", "--config", str(EXAMPLE)], "give exactly one of --config FILE or --sim"),
        (["--sim", "--robot", "abb"], "--robot must be one of sim, ur, kuka"),
        (["--sim", "--seed", "-1"], "seed must be >= 0"),
        (["--sim", "--arm", "puma560"], "no fixture robot 'puma560'"),
        (["--sim", "--time-scale", "0"], "--time-scale must be > 0"),
    ]
    for i, (args, words) in enumerate(cases):
        root = tmp_path / f"cell{i}"
        code, _, err = cli("init", str(root), *args)
        assert code == 2, (args, err)
        assert words in _one_error_line(err), (args, err)
        assert not root.exists(), args


def test_init_sim_writes_the_sim_table(tmp_path):
    root = tmp_path / "sim"
    assert cli("init", str(root), "--sim", "--robot", "ur", "--seed", "3", "--time-scale", "40")[0] == 0
    doc = tomllib.loads((root / "station.toml").read_text())
    assert doc["sim"] == {"robot": "ur", "arm": "ur5e", "seed": 3, "time_scale": 40.0}
    setup = load_setup(StationDir.open(root))
    assert setup.sim is not None and setup.sim.seed == 3 and setup.config is None


def test_recalibrate_optimize_plans_the_full_acquisition_d_optimally(tmp_path):
    """`station recalibrate --optimize d`: the full acquisition's plan is chosen from a feasible
    pool (its design record in dataset.json, its index above the random plans'); a bad criterion
    is refused in one line before anything runs."""
    import json

    from station import cli

    root = tmp_path / "cell"
    assert cli.run(["init", str(root), "--sim", "--seed", "3", "--time-scale", "100"]) == 0
    assert cli.run(["recalibrate", "--station", str(root), "--optimize", "x"]) == 2
    assert not any((root / "runs").iterdir())
    assert cli.run(["recalibrate", "--station", str(root), "--optimize", "d", "--views", "16", "--json"]) in (0, 3)
    (run,) = [p for p in (root / "runs").iterdir() if p.name.endswith("recalibrate")]
    design = json.loads((run / "acquisition" / "dataset.json").read_text())["plan"]["design"]
    assert design["criterion"] == "d" and design["index"] > design["random_median"]


def test_recalibrate_records_every_view_of_a_plan_that_once_left_the_safety_box(tmp_path, capsys):
    """Plan seed 412315276 on world seed 6 once planned paths that left the safety box from view 8
    on (the tour jumped to another IK branch): 8 of 20 views were recorded. The planner now keeps
    every move inside the box: all 20 are recorded, nothing is skipped, no "only N of M" note."""
    import json

    from station import cli

    root = tmp_path / "cell"
    assert cli.run(["init", str(root), "--sim", "--seed", "6", "--time-scale", "100"]) == 0
    capsys.readouterr()
    cli.run(["recalibrate", "--station", str(root), "--plan-seed", "412315276", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert not [n for n in out.get("notes", []) if n.startswith("only ")], out.get("notes")
    (run,) = [p for p in (root / "runs").iterdir() if p.name.endswith("recalibrate")]
    ds = json.loads((run / "acquisition" / "dataset.json").read_text())
    assert ds["skipped"] == {} and "topup" not in ds
    assert (run / "acquisition" / "shots.jsonl").read_text().count("\n") == 20
    assert json.loads((run / "run.json").read_text())["plan_seed"] == 412315276
