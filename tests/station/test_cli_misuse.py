"""Every user-facing command, misused the way a hurried operator does: exactly one line on stderr,
the exit code of station.exitcodes, no traceback, and nothing half-written on disk.

The table runs in process through ``station.cli.run`` (the console script's own entry point, with
its exit-code mapping and log); one smoke test runs the real console script in a subprocess."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from station import cli, log
from station.exitcodes import ExitCode
from station.simdata import make_sim_dataset

ROOT = Path(__file__).resolve().parents[2]
SIM_TOML = ROOT / "fixtures" / "stations" / "sim.toml"
_SCRIPT = Path(sys.executable).parent / "station"  # the console script of this venv
STATION = [str(_SCRIPT)] if _SCRIPT.is_file() else [sys.executable, "-m", "station.cli"]


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    """A folder with: a 12-shot measured-pose dataset, a frozen-camera copy, a plain file, configs
    with values in the wrong units."""
    root = tmp_path_factory.mktemp("misuse")
    make_sim_dataset(root / "ds", seed=1, n_shots=12, images=False)
    # The same joints, but every camera pose the first one's: a camera that does not follow the arm.
    make_sim_dataset(root / "frozen", seed=1, n_shots=12, images=False)
    lines = (root / "frozen" / "shots.jsonl").read_text().splitlines()
    first = json.loads(lines[0])["T_board_camera"]
    out = []
    for ln in lines:
        d = json.loads(ln)
        d["T_board_camera"] = first
        out.append(json.dumps(d))
    (root / "frozen" / "shots.jsonl").write_text("\n".join(out) + "\n")
    (root / "afile").write_text("not a folder\n")
    base = SIM_TOML.read_text().replace('urdf = "../robots/', f'urdf = "{ROOT}/fixtures/robots/')
    for name, old, new in (
        ("standoff", "standoff_m = 0.2", "standoff_m = 200"),
        ("square", "square_m = 0.02", "square_m = 20"),
        ("rpy", "rpy = [3.095702178, -0.002904509, 0.048676487]", "rpy_deg = [3.0958, -0.0029, 0.0487]"),
        ("speed", "speed = 1.05", "speed = 60"),
        ("unknown", "[retries]", "[retry]"),
    ):
        assert old in base
        (root / f"{name}.toml").write_text(base.replace(old, new))
    (root / "broken.toml").write_text("[robot\naddress = 1\n")
    return root


@pytest.fixture(autouse=True)
def _guard(tmp_path, monkeypatch):
    """The log goes to a temporary state folder; a misuse that is not refused fails, never hangs."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))

    def timeout(signum, frame):
        raise TimeoutError("the command ran instead of refusing")

    old = signal.signal(signal.SIGALRM, timeout)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.name != log.LOG_NAME}


P = "{p}"  # the fixture folder, formatted into every argument below

CASES = [
    # (name, argv, exit code, words the one line must hold)
    ("version-unknown-option", ["version", "--bogus"], 2, "No such option"),
    ("root-unknown-command", ["calibrat"], 2, "No such command"),
    ("demo-zero-views", ["demo", "--views", "0", "--dir", f"{P}/new"], 2, "--views must be >= 1"),
    ("demo-bad-robot", ["demo", "--robot", "abb", "--dir", f"{P}/new"], 2, "--robot must be one of"),
    ("demo-dir-is-a-file", ["demo", "--dir", f"{P}/afile"], 2, "not a folder"),
    ("demo-bad-preconditioning", ["demo", "-p", "cubic", "--dir", f"{P}/new"], 2, "unknown preconditioning"),
    ("demo-views-not-a-number", ["demo", "--views", "many"], 2, "--views"),
    ("demo-too-few-views-to-calibrate", ["demo", "--views", "3", "--dir", f"{P}/new"], 2, "ask for at least 8"),
    ("demo-dir-cannot-be-made", ["demo", "--dir", f"{P}/afile/sub"], 2, "afile/sub"),
    ("acquire-no-mode", ["acquire"], 2, "give exactly one of"),
    ("acquire-two-modes", ["acquire", "--sim", "--resume", f"{P}/ds"], 2, "give exactly one of"),
    ("acquire-sim-no-out", ["acquire", "--sim"], 2, "--out DATASET is required"),
    ("acquire-sim-out-is-a-file", ["acquire", "--sim", "--out", f"{P}/afile"], 2, "not a folder"),
    ("acquire-sim-out-holds-a-dataset", ["acquire", "--sim", "--out", f"{P}/ds"], 2, "already holds a dataset"),
    ("acquire-sim-zero-views", ["acquire", "--sim", "--views", "0", "--out", f"{P}/new"], 2, "--views must be >= 1"),
    ("acquire-sim-bad-time-scale", ["acquire", "--sim", "--time-scale", "0", "--out", f"{P}/new"], 2, "--time-scale"),
    ("acquire-config-not-found", ["acquire", "--config", f"{P}/nope.toml", "--out", f"{P}/new"], 2, "not found"),
    ("acquire-config-not-toml", ["acquire", "--config", f"{P}/broken.toml", "--out", f"{P}/new"], 2, "not valid TOML"),
    ("acquire-config-unknown-section", ["acquire", "--config", f"{P}/unknown.toml", "--out", f"{P}/new"], 2, "unknown section 'retry'"),
    ("acquire-config-standoff-in-mm", ["acquire", "--config", f"{P}/standoff.toml", "--out", f"{P}/new"], 2, "standoff_mm = 200"),
    ("acquire-config-square-in-mm", ["acquire", "--config", f"{P}/square.toml", "--out", f"{P}/new"], 2, "square_mm = 20"),
    ("acquire-config-rpy-in-radians", ["acquire", "--config", f"{P}/rpy.toml", "--out", f"{P}/new"], 2, "looks like radians"),
    ("acquire-config-speed-in-deg", ["acquire", "--config", f"{P}/speed.toml", "--out", f"{P}/new"], 2, "speed_deg = 60"),
    ("acquire-config-out-is-a-file", ["acquire", "--config", str(SIM_TOML), "--out", f"{P}/afile"], 2, "not a folder"),
    ("acquire-config-with-sim-options", ["acquire", "--config", str(SIM_TOML), "--seed", "3", "--out", f"{P}/new"], 2,
     "apply to --sim only"),
    ("acquire-resume-not-found", ["acquire", "--resume", f"{P}/nope"], 2, "not found"),
    ("acquire-resume-with-out", ["acquire", "--resume", f"{P}/ds", "--out", f"{P}/new"], 2, "drop --out"),
    ("acquire-resume-not-acquired", ["acquire", "--resume", f"{P}/ds"], 2, "no saved station_config"),
    ("calibrate-no-dataset", ["calibrate"], 2, "Missing argument"),
    ("calibrate-dataset-not-found", ["calibrate", f"{P}/nope"], 2, "dataset folder not found"),
    ("calibrate-out-is-a-file", ["calibrate", f"{P}/ds", "--out", f"{P}/afile"], 2, "not a folder"),
    ("calibrate-verify-all", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "--verify-fraction", "0.99"], 2,
     "only 0 identification shots for 30 parameters: need at least 6"),
    ("calibrate-verify-most", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "--verify-fraction", "0.9"], 2,
     "only 1 identification shot for 30 parameters: need at least 6"),
    ("calibrate-verify-fraction-above-1", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "--verify-fraction", "1.5"], 2,
     "verify fraction must be in [0, 1)"),
    ("calibrate-verify-ids-not-numbers", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "--verify-ids", "a,b"], 2,
     "comma-separated integers"),
    ("calibrate-verify-ids-unknown", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "--verify-ids", "99"], 2,
     "not among the usable shots"),
    ("calibrate-bad-preconditioning", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "-p", "cubic"], 2, "unknown preconditioning"),
    ("calibrate-weighted-without-images", ["calibrate", f"{P}/ds", "--out", f"{P}/new", "-p", "weighted"], 2,
     "needs per-shot PnP pose covariances"),
    ("calibrate-camera-not-following-the-arm", ["calibrate", f"{P}/frozen", "--out", f"{P}/new"], 2,
     "the camera does not move with the arm"),
    ("robot-status-nothing-given", ["robot", "status"], 2, "give --config FILE or --address ADDRESS"),
    ("robot-status-address-without-scheme", ["robot", "status", "--address", "192.168.1.10"], 2, "has no scheme"),
    ("robot-status-config-not-found", ["robot", "status", "--config", f"{P}/nope.toml"], 2, "not found"),
    ("robot-move-no-config", ["robot", "move", "--address", "sim://ur5e", "--joints", "0,0,0,0,0,0"], 2,
     "moving needs --config"),
    ("robot-move-joints-not-numbers", ["robot", "move", "--config", str(SIM_TOML), "--joints", "a,b"], 2,
     "comma-separated numbers"),
    ("robot-move-wrong-joint-count", ["robot", "move", "--config", str(SIM_TOML), "--joints", "0,0"], 2, "2 joints"),
    ("robot-move-outside-the-limits", ["robot", "move", "--config", str(SIM_TOML), "--deg", "--joints", "0,-90,400,0,0,0"], 2,
     "outside its allowed range"),
    ("robot-move-no-joints", ["robot", "move", "--config", str(SIM_TOML)], 2, "Missing option"),
    ("camera-capture-nothing-given", ["camera", "capture", "--out", f"{P}/new/still.png"], 2, "give --config FILE or --address"),
    ("camera-capture-unknown-format", ["camera", "capture", "--address", "sim://ur5e", "--out", f"{P}/still.nope"], 2,
     "cannot write the image"),
    ("camera-capture-unknown-arm", ["camera", "capture", "--address", "sim://abb", "--out", f"{P}/still.png"], 2,
     "no fixture robot 'abb'"),
    ("sim-ur-port", ["sim", "ur", "--port", "5"], 2, "ports are fixed"),
    ("sim-ur-bad-time-scale", ["sim", "ur", "--time-scale", "0"], 2, "--time-scale must be > 0"),
    ("sim-ur-unknown-arm", ["sim", "ur", "--arm", "abb"], 2, "no fixture robot 'abb'"),
    ("sim-ur-not-loopback", ["sim", "ur", "--host", "10.1.2.3"], 2, "loopback"),
    ("sim-kuka-bad-port", ["sim", "kuka", "--port", "70000"], 2, "--port"),
    ("sim-kuka-bad-time-scale", ["sim", "kuka", "--time-scale", "-1"], 2, "--time-scale must be > 0"),
    ("sim-serial-bad-baudrate", ["sim", "serial", "--baudrate", "0"], 2, "--baudrate"),
]


@pytest.mark.parametrize("name, argv, code, words", CASES, ids=[c[0] for c in CASES])
def test_misuse_is_one_line_and_touches_nothing(place, capsys, name, argv, code, words):
    before = _files(place)
    rc = cli.run([a.format(p=place) for a in argv])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == code, err
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("error: ")
    assert words in lines[0], lines[0]
    assert _files(place) == before, "a refused command left files behind"


def test_resume_with_a_config_is_a_resume(tmp_path, capsys):
    """`station acquire --resume DS --config FILE` (an example of its own --help) resumes."""
    ds = tmp_path / "ds"
    assert cli.run(["acquire", "--sim", "--views", "3", "--time-scale", "50", "--out", str(ds)]) == 0
    capsys.readouterr()
    rc = cli.run(["acquire", "--resume", str(ds), "--config", str(SIM_TOML)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "resumed: 0 shot(s) taken" in out and "3 of 3 planned views recorded" in out
    assert (ds / log.LOG_NAME).is_file()  # the log of both runs is in the dataset


def test_truncated_last_line_is_said_once_and_calibration_goes_on(tmp_path, capsys):
    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=13, images=False)
    shots = tmp_path / "ds" / "shots.jsonl"
    shots.write_bytes(shots.read_bytes()[:-40])  # a writer killed mid-line
    rc = cli.run(["calibrate", str(tmp_path / "ds")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "truncated" in lines[0], err
    assert "12/12 shots used" in out  # the cut 13th shot is left out
    assert (tmp_path / "ds" / "calibration" / "calibration.json").is_file()  # the default --out


def test_rerun_says_what_it_replaces_and_keeps_the_umask(tmp_path, capsys):
    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=12, images=False)
    old = os.umask(0o022)
    try:
        assert cli.run(["calibrate", str(tmp_path / "ds"), "--no-compare"]) == 0
        first = capsys.readouterr().out
        assert cli.run(["calibrate", str(tmp_path / "ds"), "--no-compare"]) == 0
        second = capsys.readouterr().out
    finally:
        os.umask(old)
    assert "replaced" not in first
    assert "replaced the previous run's calibration.json, corrected.urdf, errors.png, report.html, report.md" in second
    for f in ("calibration.json", "corrected.urdf", "report.md", "errors.png", "report.html", "transforms.yaml"):
        assert (tmp_path / "ds" / "calibration" / f).stat().st_mode & 0o777 == 0o644, f


# --------------------------------------------------------------------------------------------------
# The exit-code table and the last-resort handler


def _boom(exc: BaseException):
    def calibrate_dataset(*a, **k):
        raise exc

    return calibrate_dataset


def test_unexpected_exception_is_one_line_naming_it_and_the_log(tmp_path, capsys, monkeypatch):
    import station.calibrate

    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=6, images=False)
    monkeypatch.setattr(station.calibrate, "calibrate_dataset", _boom(ValueError("need at least one array to stack")))
    rc = cli.run(["calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == ExitCode.INTERNAL == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert "internal error" in lines[0] and "ValueError: need at least one array to stack" in lines[0]
    logfile = tmp_path / "ds" / log.LOG_NAME  # the command's dataset folder
    assert str(logfile) in lines[0]
    text = logfile.read_text()
    assert "Traceback (most recent call last)" in text and "ValueError: need at least one array" in text
    assert "station calibrate" in text and "exit code 1" in text
    assert not (tmp_path / "out").exists()


def test_unexpected_exception_without_a_folder_goes_to_the_state_log(tmp_path, capsys, monkeypatch):
    import station.commands.robot as robot_cmd

    def broken(*a, **k):
        raise KeyError("flange")

    monkeypatch.setattr(robot_cmd, "_config_and_address", broken)
    rc = cli.run(["robot", "status", "--address", "sim://ur5e"])
    err = capsys.readouterr().err.strip()
    state_log = tmp_path / "state" / "station" / log.LOG_NAME
    assert rc == 1 and str(state_log) in err and len(err.splitlines()) == 1
    assert "KeyError: 'flange'" in state_log.read_text()


@pytest.mark.parametrize("exc, code", [
    (KeyboardInterrupt(), ExitCode.INTERRUPTED),
    (type("FaultStopped", (Exception,), {})("x"), ExitCode.INTERNAL),
])
def test_interrupt_and_unknown_errors_map_to_their_codes(tmp_path, capsys, monkeypatch, exc, code):
    import station.calibrate

    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=6, images=False)
    monkeypatch.setattr(station.calibrate, "calibrate_dataset", _boom(exc))
    assert cli.run(["calibrate", str(tmp_path / "ds")]) == code
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("kind, attr, code", [
    ("station", None, ExitCode.USAGE),  # a StationError without a code is a usage/input error
    ("address", None, ExitCode.USAGE),  # a malformed address: nothing was contacted
    ("driver", None, ExitCode.FAULT_UNCONFIRMED),  # a device fault nobody confirmed the arm's stop after
    ("driver", 4, ExitCode.FAULT_STOPPED),
    ("driver", 5, ExitCode.FAULT_UNCONFIRMED),
])
def test_station_errors_carry_their_exit_code(tmp_path, capsys, monkeypatch, kind, attr, code):
    import station.calibrate
    from drivers.errors import AddressError, DriverError
    from station.errors import StationError

    cls = {"station": StationError, "address": AddressError, "driver": DriverError}[kind]
    e = cls("robot ur://127.0.0.9: protective stop")
    if attr is not None:
        e.exit_code = attr
    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=6, images=False)
    monkeypatch.setattr(station.calibrate, "calibrate_dataset", _boom(e))
    assert cli.run(["calibrate", str(tmp_path / "ds")]) == code
    assert capsys.readouterr().err.strip() == "error: robot ur://127.0.0.9: protective stop"


def test_log_api(tmp_path, monkeypatch):
    """station.log: records held until a folder is chosen, the root logger's records included."""
    import logging

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    log.start(["x"])
    try:
        assert log.log_path() is None
        logging.getLogger("drivers.ur").warning("dashboard said %s", "hello")
        assert not (tmp_path / "ds").exists()
        assert log.open_log(tmp_path / "ds") == tmp_path / "ds" / log.LOG_NAME == log.log_path()
        logging.getLogger("drivers.kuka_rsi").info("after")
    finally:
        log.finish(0)
    text = (tmp_path / "ds" / log.LOG_NAME).read_text()
    assert "WARNING drivers.ur: dashboard said hello" in text and "INFO drivers.kuka_rsi: after" in text
    assert text.index("station 0") < text.index("dashboard") < text.index("exit code 0")
    assert log.default_log_path() == tmp_path / "state" / "station" / log.LOG_NAME
    assert log.open_log(tmp_path) is None  # not started: in-process commands log nowhere


def test_console_script_smoke(tmp_path):
    """The real console script: the three tracebacks of the operator's report are one line each."""
    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=12, images=False)
    (tmp_path / "EXISTING_FILE").write_text("x")
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    for argv, words in (
        (["acquire", "--sim", "--out", str(tmp_path / "EXISTING_FILE")], "not a folder"),
        (["calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "X"), "--verify-fraction", "0.99"], "need at least 6"),
    ):
        r = subprocess.run(STATION + argv, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "X").exists()
    assert "exit code 2" in (tmp_path / "ds" / log.LOG_NAME).read_text()


def test_a_file_that_is_not_a_urdf_is_one_line_on_the_real_stderr(tmp_path):
    """pinocchio's URDF parser (C++) writes its own complaint to fd 2 before raising; the station
    refuses non-XML text first, so the operator sees exactly the station's one line."""
    bad = tmp_path / "robot.urdf"
    bad.write_text("this: is yaml, not a URDF\n")
    poses = tmp_path / "poses.csv"
    poses.write_text("q1,q2\n0,0\n")
    r = subprocess.run([*STATION, "import", str(poses), "--urdf", str(bad), "--out", str(tmp_path / "ds")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == ExitCode.USAGE, r.stderr
    assert len(lines) == 1 and "not a URDF" in lines[0], r.stderr
    assert not (tmp_path / "ds").exists()


def test_python_dash_m_station_is_the_console_script(tmp_path):
    """`python -m station` runs the same CLI: its version line, and a user error's one line and exit 2."""
    ok = subprocess.run([sys.executable, "-m", "station", "--version"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout.startswith("station "), ok
    bad = subprocess.run([sys.executable, "-m", "station", "calibrate", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert bad.returncode == ExitCode.USAGE and bad.stderr.strip().count("\n") == 0, bad
    assert "dataset folder not found" in bad.stderr
