"""Unattended runs (issue "Keeping a cell calibrated"): before the first motion `station check` /
`station recalibrate` run the robot driver's preflight (UR: remote control, no protective stop, no
other program; the in-process simulator: no protective stop, not moving) and refuse in one line
with exit 3, nothing moved, `current` untouched; without a terminal and without --yes a run on
hardware refuses at once instead of waiting for an answer (exit 2)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import station.simulated as simulated
from station.cli import app
from station.stationdir import StationDir

ROOT = Path(__file__).resolve().parents[2]
STATIONS = ROOT / "fixtures" / "stations"
_SCRIPT = Path(sys.executable).parent / "station"
STATION = [str(_SCRIPT)] if _SCRIPT.is_file() else [sys.executable, "-m", "station.cli"]


def cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.stdout, r.stderr


def _only_run(sd: StationDir) -> dict:
    runs = sd.runs()
    assert len(runs) == 1
    return runs[0].info() | {"path": runs[0].path}


def test_a_protective_stop_before_the_run_is_refused_in_one_line_nothing_moved(tmp_path, monkeypatch):
    root = tmp_path / "cell"
    assert cli("init", str(root), "--sim", "--seed", "6", "--time-scale", "100")[0] == 0
    stations = []
    real = simulated.open_folder_station

    @contextlib.contextmanager
    def in_protective_stop(*a, **kw):
        with real(*a, **kw) as st:
            st.sim_robot.trigger_protective_stop("someone leaned on the arm")
            stations.append(st)
            yield st

    monkeypatch.setattr(simulated, "open_folder_station", in_protective_stop)
    code, out, err = cli("recalibrate", "--station", str(root), "--json")
    assert code == 3, err
    o = json.loads(out)
    assert o["verdict"] == "failed" and o["current"] is None and o["exit_code"] == 3
    assert "protective stop" in o["reason"] and "nothing moved" in o["reason"]
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and lines[0] == f"error: {o['reason']}" and "Traceback" not in err
    st = stations[0]
    assert st.sim_robot.commands == [] and st.sim_robot.stop_count == 0  # not a single command sent
    sd = StationDir.open(root)
    run = _only_run(sd)
    assert run["status"] == "failed" and "protective stop" in run["error"]
    assert not (run["path"] / "acquisition" / "shots.jsonl").exists()
    assert sd.current_id() is None and not [m for m in sd.models_dir.iterdir()]


def _host_and_config(tmp_path: Path) -> tuple[str, Path]:
    """fixtures/stations/ur_sim.toml on a free loopback host (another simulator on this machine may
    hold a host's fixed UR ports)."""
    from mocks.ur_controller import ports_free

    text = (STATIONS / "ur_sim.toml").read_text().replace('urdf = "../robots/', f'urdf = "{STATIONS.parent}/robots/')
    for last in [2] + list(range(61, 250)):
        host = f"127.0.0.{last}"
        if ports_free(host):
            cfg = tmp_path / "ur_sim.toml"
            cfg.write_text(text.replace("127.0.0.2", host))
            return host, cfg
    pytest.skip("no free loopback address for a UR simulator")


@pytest.mark.realtime
@pytest.mark.flaky(reruns=2, reruns_delay=1)
def test_unattended_runs_on_the_ur_simulator_check_the_robot_may_be_taken(tmp_path):
    from mocks.standalone_camera import true_joints_now
    from mocks.ur_controller import CONTROL_PORT, URSimControl

    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    host, cfg = _host_and_config(tmp_path)
    root = tmp_path / "ur-cell"
    assert cli("init", str(root), "--config", str(cfg))[0] == 0
    sim = subprocess.Popen(STATION + ["sim", "ur", "--host", host, "--time-scale", "20"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ready = threading.Event()

        def read() -> None:
            for line in sim.stderr:  # type: ignore[union-attr]
                if "Ctrl-C to stop" in line:
                    ready.set()

        threading.Thread(target=read, daemon=True).start()
        assert ready.wait(30), "the UR simulator did not start"
        control = URSimControl(host, CONTROL_PORT)
        q0 = true_joints_now("ur", host).copy()

        def station(*argv: str) -> subprocess.CompletedProcess:
            # stdin is not a terminal: an unattended run (a systemd service, cron)
            return subprocess.run(STATION + list(argv), cwd=ROOT, env=env, capture_output=True, text=True,
                                  timeout=90, stdin=subprocess.DEVNULL)

        # Local mode on the pendant: refused before anything is sent, in one line, exit 3.
        control.set_faults(remote_control=False)
        r = station("recalibrate", "--station", str(root), "--yes", "--json")
        assert r.returncode == 3, r.stderr[-2000:]
        o = json.loads(r.stdout)
        assert o["verdict"] == "failed" and o["exit_code"] == 3
        assert "local mode" in o["reason"] and "remote control" in o["reason"] and "nothing moved" in o["reason"]
        assert [ln for ln in r.stderr.splitlines() if ln.startswith("error:")] == [f"error: {o['reason']}"]
        assert "Traceback" not in r.stderr

        # Remote control again, but no --yes and no terminal: refused at once, not waiting for an answer.
        control.set_faults(remote_control=True)
        r = station("recalibrate", "--station", str(root))
        assert r.returncode == 2, r.stderr[-2000:]
        err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        assert len(err) == 1 and "refusing to move without confirmation" in err[0] and "--yes" in err[0]

        assert np.allclose(true_joints_now("ur", host), q0, atol=1e-9)  # the arm never moved
        sd = StationDir.open(root)
        assert sd.current_id() is None and not list(sd.models_dir.iterdir())
        assert {r.info()["status"] for r in sd.runs()} == {"failed"}
    finally:
        sim.terminate()
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
            raise
