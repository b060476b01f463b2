"""The hardware path without hardware, exactly as the README walks a newcomer through it:

    station sim ur &
    station robot status --config fixtures/stations/ur_sim.toml
    station acquire --config fixtures/stations/ur_sim.toml --out DS --yes
    station calibrate DS

as subprocesses of the console script, the simulator in the background (faster than life and
with fewer views, the only liberties taken: --time-scale and --views); and the same eye-to-hand
(`station sim ur|kuka --mount eye-to-hand`, fixtures/stations/*_sim_eye_to_hand.toml: the camera
fixed in the cell, the board on the flange), calibrated against the simulator's truth."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mocks.standalone_camera import announcement_path, standalone_config_toml

E2H = "eye-to-hand"

ROOT = Path(__file__).resolve().parents[2]
STATIONS = ROOT / "fixtures" / "stations"
_SCRIPT = Path(sys.executable).parent / "station"
STATION = [str(_SCRIPT)] if _SCRIPT.is_file() else [sys.executable, "-m", "station.cli"]

# A real-time controller simulator against the real client on loopback (see tests/conftest.py).
pytestmark = [pytest.mark.realtime, pytest.mark.flaky(reruns=2, reruns_delay=1)]


def test_the_fixture_configs_are_the_generators_output():
    for kind in ("ur", "kuka"):
        for name, mount in ((f"{kind}_sim.toml", "eye-in-hand"), (f"{kind}_sim_eye_to_hand.toml", E2H)):
            text = (STATIONS / name).read_text()
            assert text == standalone_config_toml(kind, mount=mount), (
                f"regenerate: python -c \"from mocks.standalone_camera import standalone_config_toml as t; "
                f"open('fixtures/stations/{name}', 'w').write(t('{kind}', mount='{mount}'))\"")
    e2h = (STATIONS / "ur_sim_eye_to_hand.toml").read_text()
    assert 'address = "simcam://ur/127.0.0.2?mount=eye-to-hand"' in e2h and 'kind = "eye-to-hand"' in e2h


def _wait_for_line(proc: subprocess.Popen, words: str, timeout_s: float) -> str:
    got: list[str] = []

    def read() -> None:
        for line in proc.stderr:  # type: ignore[union-attr]
            got.append(line)
            if words in line:
                return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout_s)
    if not any(words in g for g in got):
        proc.kill()
        raise AssertionError(f"the simulator did not start within {timeout_s} s: {''.join(got)!r}")
    return got[-1]


def _host_and_config(tmp_path: Path, fixture: str = "ur_sim.toml") -> tuple[str, Path]:
    """The fixture as it is when its host is free (127.0.0.2); else the same config on a free one
    (another simulator of this machine may hold 127.0.0.2's fixed UR ports)."""
    from mocks.ur_controller import ports_free

    cfg = STATIONS / fixture
    if ports_free("127.0.0.2"):
        return "127.0.0.2", cfg
    for last in range(60, 250):
        host = f"127.0.0.{last}"
        if ports_free(host):
            text = cfg.read_text().replace("127.0.0.2", host).replace('urdf = "../robots/', f'urdf = "{STATIONS.parent}/robots/')
            alt = tmp_path / fixture
            alt.write_text(text)
            return host, alt
    pytest.skip("no free loopback address for a UR simulator")


def test_sim_ur_then_status_acquire_calibrate(tmp_path):
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    host, cfg = _host_and_config(tmp_path)
    t0 = time.monotonic()
    sim = subprocess.Popen(STATION + ["sim", "ur", "--host", host, "--time-scale", "20"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ready = _wait_for_line(sim, "Ctrl-C to stop", 30)
        assert f"simcam://ur/{host}" in ready

        def station(*argv: str, timeout: float = 90) -> subprocess.CompletedProcess:
            r = subprocess.run(STATION + list(argv), cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
            assert r.returncode == 0, (argv, r.stdout[-2000:], r.stderr[-2000:])
            assert "Traceback" not in r.stderr
            return r

        r = station("robot", "status", "--config", str(cfg))
        assert f"robot ur://{host}" in r.stdout and "shoulder_pan_joint" in r.stdout

        ds = tmp_path / "DS"
        r = station("acquire", "--config", str(cfg), "--out", str(ds), "--yes", "--views", "8")
        assert "8 of 8 planned views recorded" in r.stdout
        assert f"next: station calibrate {ds}" in r.stdout

        r = station("calibrate", str(ds))  # the `next:` hint, as printed
        cal = json.loads((ds / "calibration" / "calibration.json").read_text())
        # 8 views (6 identification shots) for 30 identifiable parameters: the exported model is the
        # nested one the held-out evidence supports (do no harm), and calibration.json says which.
        sel = cal["model_selection"]
        chosen = next(c for c in sel["candidates"] if c["name"] == sel["chosen"])
        assert cal["shots"]["used"] == 8 and cal["n_identified"] == chosen["n_params"] >= 12, sel
        # The camera saw the arm's motion (not a frozen frame): the combined model beats Shah against the
        # simulator's truth, through the real ur_rtde driver and the controller's noisy encoders.
        shah, combined = cal["methods"][0]["truth"], next(m for m in cal["methods"] if m["name"].startswith("combined"))["truth"]
        assert combined["position_m"] < 0.5 * shah["position_m"], (shah, combined)
        assert (ds / "station.log").is_file()
    finally:
        sim.send_signal(signal.SIGTERM)  # `kill %1`: stops like Ctrl-C, cleans up
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
            raise
    assert not announcement_path("ur", host).exists()
    assert not [p for p in Path("/dev/shm").glob(f"station-sim-ur-{host.replace('.', '_')}-*")]
    assert time.monotonic() - t0 < 120  # ~25 s on an idle 2-core machine


def test_the_camera_says_when_no_simulator_runs(tmp_path):
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    r = subprocess.run(STATION + ["camera", "capture", "--address", "simcam://ur/127.0.0.199", "--out", str(tmp_path / "x.png")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1
    assert "no UR simulator on 127.0.0.199 is running; start it first: station sim ur --host 127.0.0.199" in r.stderr
    assert not (tmp_path / "x.png").exists()


# -- eye-to-hand: the camera fixed in the cell, the board on the flange ---------------------------------


def _station_runner(env: dict[str, str]):
    def station(*argv: str, timeout: float = 120, fails: bool = False) -> subprocess.CompletedProcess:
        r = subprocess.run(STATION + list(argv), cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        assert (r.returncode != 0) if fails else (r.returncode == 0), (argv, r.stdout[-2000:], r.stderr[-2000:])
        assert "Traceback" not in r.stderr
        return r
    return station


def _stop(sim: subprocess.Popen) -> None:
    sim.send_signal(signal.SIGTERM)
    try:
        sim.wait(15)
    except subprocess.TimeoutExpired:
        sim.kill()
        raise


def _assert_eye_to_hand_calibration(ds: Path, views: int) -> None:
    """The dataset is eye-to-hand (station.dataset/2) and every combined mode beats Shah's
    hand-eye-world against the simulator's truth: the fixed camera saw the board on the flange
    move as the arm really moved, through the real driver and the controller's noisy encoders."""
    meta = json.loads((ds / "dataset.json").read_text())
    assert meta["format"] == "station.dataset/2" and meta["mount"] == {"kind": E2H}
    cal = json.loads((ds / "calibration" / "calibration.json").read_text())
    assert cal["mount"] == E2H and cal["shots"]["used"] == views
    shah = cal["methods"][0]["truth"]
    # the combined modes (not the do-no-harm candidates, "combined weighted, + joint offsets")
    combined = [m["truth"] for m in cal["methods"] if m["name"].startswith("combined") and "," not in m["name"]]
    assert combined and all(c["position_m"] < 0.25 * shah["position_m"] for c in combined), (shah, combined)
    assert min(c["position_m"] for c in combined) < 80e-6, combined  # Shah: ~350 um on nominal kinematics


def test_sim_ur_eye_to_hand_then_acquire_calibrate(tmp_path):
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    host, cfg = _host_and_config(tmp_path, "ur_sim_eye_to_hand.toml")
    sim = subprocess.Popen(STATION + ["sim", "ur", "--host", host, "--time-scale", "20", "--mount", E2H], cwd=ROOT,
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ready = _wait_for_line(sim, "Ctrl-C to stop", 30)
        assert f"simcam://ur/{host}?mount=eye-to-hand" in ready and E2H in ready
        station = _station_runner(env)
        # An eye-in-hand camera address against the eye-to-hand simulator: refused in one line.
        r = station("camera", "capture", "--address", f"simcam://ur/{host}", "--out", str(tmp_path / "x.png"), fails=True)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert f"simulates the eye-to-hand station, this address the eye-in-hand one; use camera address " \
               f"simcam://ur/{host}?mount=eye-to-hand" in r.stderr and not (tmp_path / "x.png").exists()
        ds = tmp_path / "DS"
        r = station("acquire", "--config", str(cfg), "--out", str(ds), "--yes", "--views", "8")
        assert "8 of 8 planned views recorded" in r.stdout
        station("calibrate", str(ds), "--report", "md")
        _assert_eye_to_hand_calibration(ds, 8)
    finally:
        _stop(sim)
    assert not announcement_path("ur", host).exists()


def test_sim_kuka_eye_to_hand_then_acquire_calibrate(tmp_path):
    import socket

    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free port for the driver (RSI's listener)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = (STATIONS / "kuka_sim_eye_to_hand.toml").read_text()
    cfg = tmp_path / "kuka_sim_eye_to_hand.toml"
    cfg.write_text(text.replace("127.0.0.1:49152", f"127.0.0.1:{port}")
                   .replace('urdf = "../robots/', f'urdf = "{STATIONS.parent}/robots/'))
    sim = subprocess.Popen(STATION + ["sim", "kuka", "--port", str(port), "--time-scale", "2", "--mount", E2H], cwd=ROOT,
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ready = _wait_for_line(sim, "Ctrl-C to stop", 30)
        assert f"simcam://kuka/127.0.0.1:{port}?mount=eye-to-hand" in ready
        station = _station_runner(env)
        ds = tmp_path / "DS"
        r = station("acquire", "--config", str(cfg), "--out", str(ds), "--yes", "--views", "8", timeout=180)
        assert "8 of 8 planned views recorded" in r.stdout
        station("calibrate", str(ds), "--report", "md")
        _assert_eye_to_hand_calibration(ds, 8)
    finally:
        _stop(sim)
    assert not announcement_path("kuka", f"127.0.0.1:{port}").exists()
