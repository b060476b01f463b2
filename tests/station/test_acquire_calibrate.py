"""Acquisition issue, end to end: acquire on the simulated station, calibrate, compare to the truth."""

from __future__ import annotations

import json

from station.calibrate import CalibrateOptions, calibrate_dataset
from station.dataset import load_dataset
from station.report import write_outputs
from station.simulated import acquire_simulated


def test_acquire_then_calibrate_beats_shah_twentyfold(tmp_path):
    res = acquire_simulated(tmp_path / "ds", robot="sim", seed=1, views=20, time_scale=50)
    assert res.new_shots == 20 and not res.skipped
    ds = load_dataset(tmp_path / "ds")
    assert len(ds.shots) == 20 and "plan" in ds.extra
    run = calibrate_dataset(ds, CalibrateOptions())
    write_outputs(run, tmp_path / "out")
    shah, comb = run.methods[0].truth, run.chosen.truth
    assert comb is not None and shah is not None
    assert shah.position_m / comb.position_m >= 20, (shah.position_m, comb.position_m)
    # Encoder-noise draws follow the settle loop's reads, which follow wall time at a time scale of
    # 50: the combined error varies run to run (5-15 um seen), the ratio stays well above 20.
    assert comb.position_m < 25e-6
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert cal["n_identified"] == 30 and cal["shots"]["used"] == 20
