"""Keeping a cell calibrated, end to end on the simulated station (in-process robot), through the
CLI: first model; no drift -> in tolerance, nothing changes; the mount bumped 0.5 mm / 1 mrad ->
drifted; kill -9 mid-recalibration -> current intact, the next run goes on and accepts a model
back within 1.5x of the first one's error against the truth; the board bumped 1 mm at view 10 of
20 -> the step change named, the model rejected, current unchanged; a lock held -> refusal;
rollback with `models use`; a corrupted model folder -> a clear error, `models list` still works."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from station.cli import app
from station.stationdir import StationDir

STATION = [str(Path(sys.executable).parent / "station")]
SEED = 6  # (seeds 4, 5, 8, 12: the rough mount trips the config's radians-in-rpy_deg check)
TIME_SCALE = 100
FAST = ["--check-views", "6"]


def cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.stdout, r.stderr


def truth_error(sd: StationDir, model_id: str, world) -> float:
    """Mean camera position error (m) of a stored model against the world's truth at 30 fixed
    configurations (the same for every model: a far steadier yardstick than 5 held-out shots)."""
    from station.history import load_model

    kin = load_model(sd, model_id).kinematics()
    q = world.views(30, np.random.default_rng(123), standoff_m=0.2, cone_deg=30.0)
    T = kin.predict(q)
    T_true = np.stack([world.true_T_board_camera(qi) for qi in q])
    return float(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1).mean())


def set_sim_tables(sd: StationDir, extra: str) -> None:
    text = sd.toml.read_text().split("\n# -- test tables --")[0]
    sd.toml.write_text(text + "\n# -- test tables --\n" + extra)


def test_station_lifecycle_on_the_simulated_station(tmp_path):
    from mocks.world import SimWorld

    root = tmp_path / "cell"
    code, out, _ = cli("init", str(root), "--sim", "--seed", str(SEED), "--time-scale", str(TIME_SCALE))
    assert code == 0, out
    sd = StationDir.open(root)

    # First model, through the real binary: --json prints one object and nothing else on stdout.
    p = subprocess.run(STATION + ["recalibrate", "--station", str(root), "--json", *FAST], capture_output=True,
                       text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    first = json.loads(p.stdout)
    assert first["verdict"] == "recalibrated" and first["current"] == sd.current_id() == first["model"]
    held = next(g for g in first["gates"] if g["name"] == "held_out")
    assert held["passed"] and "hand-eye-world" in held["detail"]
    assert {g["name"] for g in first["gates"]} >= {"solver", "usable_shots", "residual_variance", "step_change", "held_out"}
    m1 = first["model"]
    for f in ("corrected.urdf", "calibration.json", "report.md", "verdict.json", "model.json", "nominal.urdf"):
        assert (root / "models" / m1 / f).is_file(), f
    rec = json.loads((root / "models" / m1 / "model.json").read_text())
    assert rec["dataset"]["fingerprint_sha256"] and (root / rec["dataset"]["folder"] / "shots.jsonl").is_file()
    cal = json.loads((root / "models" / m1 / "calibration.json").read_text())
    assert cal["model_selection"]["chosen"] == "full identifiable set" and len(cal["model_selection"]["candidates"]) == 3
    world0 = SimWorld.create("ur5e", SEED)
    err1 = truth_error(sd, m1, world0)
    assert err1 < 30e-6, err1

    # No drift: in tolerance, nothing changes.
    code, out, err = cli("check", "--station", str(root), "--views", "6", "--json")
    chk = json.loads(out)
    assert code == 0 and chk["verdict"] == "in_tolerance", chk["reason"]
    assert chk["current"] == m1 and sd.current_id() == m1
    assert {t["name"] for t in chk["check"]["tests"]} == {"position", "rotation", "consistency"}
    assert len(chk["errors"]["per_shot"]) >= 3 and chk["errors"]["predicted_sigma_position_m"] > 0

    # A lock held: the second run refuses, and says who holds it.
    with sd.lock("station recalibrate"):
        code, out, err = cli("check", "--station", str(root))
    assert code == 2 and "in use by pid" in err

    # The mount bumped: drifted (exit 3), current unchanged.
    drift = "[sim.drift]\nmount_shift_mm = 0.5\nmount_tilt_mrad = 1.0\n"
    set_sim_tables(sd, drift)
    code, out, err = cli("check", "--station", str(root), "--views", "6")
    assert code == 3 and out.startswith("DRIFTED"), out
    assert sd.current_id() == m1

    # kill -9 mid-recalibration: current intact; the next run marks it incomplete and goes on.
    runs_before = {r.id for r in sd.runs()}
    proc = subprocess.Popen(STATION + ["recalibrate", "--station", str(root), "--json", *FAST],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    killed_run = None
    while time.monotonic() < deadline and killed_run is None:
        for r in sd.runs():
            shots = r.path / "acquisition" / "shots.jsonl"
            if r.id not in runs_before and shots.exists() and len(shots.read_text().splitlines()) >= 2:
                killed_run = r
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed_run is not None, "the recalibration never reached its acquisition"
    assert sd.current_id() == m1 and [m.name for m in sd.models_dir.iterdir() if not m.name.startswith(".")] == [m1]
    assert killed_run.info()["status"] == "running"

    code, out, err = cli("recalibrate", "--station", str(root), "--json", *FAST)
    second = json.loads(out)
    assert code == 0 and second["verdict"] == "recalibrated", second["reason"]
    assert any("marked incomplete" in n and killed_run.id in n for n in second["notes"])
    assert any("stale lock" in n for n in second["notes"])
    assert killed_run.info()["status"] == "incomplete"
    assert not (killed_run.path / "acquisition" / "calibration").exists()
    m2 = second["current"]
    assert m2 != m1 and sd.current_id() == m2 and second["previous"] == m1
    assert second["check"]["verdict"] == "drifted"
    err2 = truth_error(sd, m2, world0.with_drift(mount_shift_m=5e-4, mount_tilt_rad=1e-3))
    assert err2 <= 1.5 * err1 + 2e-6, (err1, err2)  # 2 um: the yardstick's own noise

    # diff: the camera moved (flagged beyond 3 sigma), by about the bump at the check views
    code, out, _ = cli("models", "diff", m1, m2, "--station", str(root), "--json")
    d = json.loads(out)
    assert code == 0 and any(p["flag"] for p in d["parameters"] if p["name"].startswith("camera."))
    assert 0.2e-3 < d["camera_pose_change"]["mean_position_m"] < 1.0e-3
    # (the tilt may be shared between the mount and the last joint's origin: only the pose change is unique)
    mount = next(p for p in d["parts"] if p["part"] == "flange->camera")
    assert 0.2e-3 < mount["translation_m"] < 0.8e-3

    # The board bumped 1 mm at view 10 of 20: the step change is named, the model rejected.
    set_sim_tables(sd, drift + "\n[sim.fault]\nfaults = [\"board-bump@10:1\"]\n")
    code, out, err = cli("recalibrate", "--station", str(root), "--force", "--json", *FAST)
    third = json.loads(out)
    assert code == 3 and third["verdict"] == "rejected"
    assert "step_change" in third["reason"] and "board" in third["reason"] and "views 9 and 10" in third["reason"]
    assert sd.current_id() == m2 and third["current"] == m2
    m3 = third["model"]
    v3 = json.loads((root / "models" / m3 / "verdict.json").read_text())
    assert v3["verdict"] == "rejected" and "step_change" in v3["failed_gates"]
    assert all({"name", "passed", "value", "threshold", "detail"} <= set(g) for g in v3["gates"])

    # list: one object a model
    code, out, _ = cli("models", "list", "--station", str(root), "--json")
    ls = json.loads(out)["models"]
    assert [(m["id"], m["verdict"], m["current"]) for m in ls] == [
        (m1, "accepted", False), (m2, "accepted", True), (m3, "rejected", False)]
    assert all(m["held_out_position_m"] > 0 and m["created"] and m["reason"] for m in ls)

    # Rollback, atomically and logged; a rejected model needs --force.
    code, out, err = cli("models", "use", m3, "--station", str(root))
    assert code == 2 and "rejected" in err and sd.current_id() == m2
    code, out, _ = cli("models", "use", m1, "--station", str(root), "--json")
    assert code == 0 and json.loads(out) == {"verdict": "current", "current": m1, "previous": m2}
    assert sd.current_id() == m1
    assert sd.history()[-1]["model"] == m1 and sd.history()[-1]["reason"].startswith("station models use")

    # A corrupted model folder: a clear error naming the file; `models list` still works.
    (root / "models" / m2 / "model.json").write_text('{"format": "station.mo')
    code, out, err = cli("models", "use", m2, "--station", str(root))
    assert code == 2 and "corrupted" in err and "model.json" in err and len(err.strip().splitlines()) == 1
    code, out, _ = cli("models", "list", "--station", str(root), "--json")
    ls = json.loads(out)["models"]
    assert code == 0 and [m["verdict"] for m in ls] == ["accepted", "corrupt", "rejected"]
    sd.set_current(m2, "test: the current model corrupted")
    code, out, err = cli("check", "--station", str(root), "--json")
    assert code == 2 and json.loads(out)["verdict"] == "failed" and "models use" in err
