"""The lifecycle through the real ur_rtde driver against the UR controller simulator (its own
process): a first model, then no drift -> the check is in tolerance and nothing changes; the mount
bumped -> drifted."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from station.cli import app
from station.stationdir import StationDir

# A real-time controller simulator on loopback: re-run on a missed cycle (tests/conftest.py).
pytestmark = [pytest.mark.realtime, pytest.mark.flaky(reruns=2, reruns_delay=1)]


def cli(*args: str):
    r = CliRunner().invoke(app, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.stdout, r.stderr


def test_lifecycle_through_ur_rtde(tmp_path):
    root = tmp_path / "ur-cell"
    assert cli("init", str(root), "--sim", "--robot", "ur", "--seed", "2", "--time-scale", "40")[0] == 0
    sd = StationDir.open(root)
    code, out, _err = cli("recalibrate", "--station", str(root), "--views", "12", "--check-views", "5", "--json")
    first = json.loads(out)
    assert code == 0 and first["verdict"] == "recalibrated", first["reason"]
    ds = json.loads((root / "runs").joinpath(first["run"].split("/runs/")[1], "acquisition", "dataset.json").read_text())
    assert ds["station_config"]["robot"]["address"].startswith("ur://")  # the real driver did it
    assert ds["station_config"]["acceptance"]["max_position_error_m"] > 0  # the dataset carries the thresholds
    m1 = first["current"]
    code, out, _ = cli("check", "--station", str(root), "--views", "5", "--json")
    chk = json.loads(out)
    assert code == 0 and chk["verdict"] == "in_tolerance" and sd.current_id() == m1, chk["reason"]
    sd.toml.write_text(sd.toml.read_text() + "\n[sim.drift]\nmount_shift_mm = 0.5\nmount_tilt_mrad = 1.0\n")
    code, out, _ = cli("check", "--station", str(root), "--views", "5", "--json")
    chk = json.loads(out)
    assert code == 3 and chk["verdict"] == "drifted" and sd.current_id() == m1
    assert chk["errors"]["mean_position_m"] > 0.3e-3
