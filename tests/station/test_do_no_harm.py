"""Do no harm, for plain `station calibrate` too (issue "Keeping a cell calibrated"): nested models
(hand-eye-world on nominal kinematics, + joint offsets, the full identifiable set) are compared by
cross-validation over the identification shots; the simplest one the data supports is exported,
never one worse than hand-eye-world on the held-out shots; every candidate's errors are reported.
`station calibrate` on a dataset reports against the [acceptance] copy the dataset carries from its
acquisition, or the defaults. (Measured-pose datasets: deterministic and fast.)"""

from __future__ import annotations

import json

from typer.testing import CliRunner

from station.cli import app
from station.simdata import make_sim_dataset

HEW, OFFSETS, FULL = "hand-eye-world (nominal kinematics)", "+ joint offsets", "full identifiable set"


def _calibrate(ds) -> dict:
    r = CliRunner().invoke(app, ["calibrate", str(ds)])
    assert r.exit_code == 0, r.output
    return json.loads((ds / "calibration" / "calibration.json").read_text())


def _never_worse_than_hand_eye(ms: dict) -> dict:
    c = {x["name"]: x for x in ms["candidates"]}
    assert list(c) == [HEW, OFFSETS, FULL]
    chosen, hew = c[ms["chosen"]], c[HEW]
    assert chosen["verification_position_m"] <= hew["verification_position_m"]
    assert chosen["verification_rotation_rad"] <= hew["verification_rotation_rad"]
    assert all(x["cv_position_m"] > 0 and x["cv_rotation_rad"] > 0 for x in c.values())
    return c


def test_the_full_model_is_exported_when_the_data_supports_it(tmp_path):
    ds = tmp_path / "ds"
    make_sim_dataset(ds, seed=0, n_shots=20, images=False)  # a true robot mm and mrad off its URDF
    cal = _calibrate(ds)
    ms = cal["model_selection"]
    assert ms["chosen"] == FULL
    c = _never_worse_than_hand_eye(ms)
    assert c[FULL]["cv_position_m"] < 0.2 * c[HEW]["cv_position_m"]
    assert any("full identifiable set: better than + joint offsets" in s for s in ms["steps"])
    report = (ds / "calibration" / "report.md").read_text()
    assert all(name in report for name in (HEW, OFFSETS, FULL))
    # A dataset without an acquisition's [acceptance] copy: the defaults, said.
    assert cal["acceptance"]["from"] == "defaults" and cal["acceptance"]["thresholds"]["max_position_error_m"] == 2e-4
    assert cal["acceptance"]["held_out_within_tolerance"] is True


def test_noisy_data_that_supports_no_richer_model_exports_hand_eye_world(tmp_path):
    ds = tmp_path / "ds"
    # 3 mm / 3 mrad pose noise on 12 shots swamps the robot's sub-mm errors: 30 parameters overfit.
    make_sim_dataset(ds, seed=0, n_shots=12, images=False, pose_noise=(3e-3, 3e-3))
    # ... and the dataset carries the [acceptance] thresholds of its acquisition.
    meta = json.loads((ds / "dataset.json").read_text())
    meta["station_config"] = {"acceptance": {"max_position_error_mm": 10.0, "max_rotation_error_mrad": 20.0}}
    (ds / "dataset.json").write_text(json.dumps(meta))
    cal = _calibrate(ds)
    ms = cal["model_selection"]
    assert ms["chosen"] == HEW, ms["steps"]
    c = _never_worse_than_hand_eye(ms)
    assert c[FULL]["cv_position_m"] > c[HEW]["cv_position_m"]  # what exporting the richest would have cost
    assert all("kept the simpler" in s for s in ms["steps"])
    # Only board->base and flange->camera are exported; every joint parameter says why not.
    joints = [p for p in cal["parameters"] if p["group"] not in ("base", "camera")]
    assert all(p["status"] == "dropped" for p in joints)
    by_evidence = [p for p in joints if "held-out evidence does not support it" in (p["reason"] or "")]
    assert len(by_evidence) == c[FULL]["n_params"] - c[HEW]["n_params"]  # identifiable, but not supported
    acc = cal["acceptance"]
    assert acc["from"] == "acquisition" and acc["thresholds"]["max_position_error_m"] == 0.01
    assert acc["held_out_within_tolerance"] is True
