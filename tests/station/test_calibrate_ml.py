"""`station calibrate` with the maximum-likelihood parts (issue 12): the reprojection mode in the
comparison, --refine-intrinsics from wrong intrinsics, --robust on a wrong joint reading, the
variance mode on measured poses, and the predicted uncertainty in calibration.json / report.md."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from station.calibrate import CalibrateOptions, calibrate_dataset
from station.errors import StationError
from station.report import write_outputs
from station.simdata import make_sim_dataset

ROOT = Path(__file__).resolve().parents[2]
STATION = [sys.executable, "-m", "station.cli"]


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("ml")
    make_sim_dataset(root / "ds", robot="ur5e", seed=5, n_shots=16)
    return root


def test_reprojection_mode_exports_with_its_uncertainty(ds_dir, tmp_path):
    run = calibrate_dataset(ds_dir / "ds", CalibrateOptions(preconditioning="reprojection"))
    assert [m.name for m in run.methods][-1] == "combined reprojection" and run.chosen.name == "combined reprojection"
    r = run.chosen.result
    assert r.success and r.preconditioner == "reprojection" and 0.9 < r.sigma2 < 1.1
    assert run.chosen.truth.position_m < 30e-6 and run.methods[0].truth.position_m / run.chosen.truth.position_m > 20
    n = run.chosen.details.noise
    assert 0.002 < n["pixel_sigma_px"] < 0.006 and 3e-6 < n["encoder_sigma_rad"] < 3e-5
    u = run.uncertainty
    assert len(u.ids) == len(run.verification_ids) and np.all(u.predicted_position_m > u.model_position_m)
    rp, rr = u.ratio()
    assert 0.4 < rp < 2.5 and 0.4 < rr < 2.5  # 4 shots here; 30 seeds in bench_uncertainty.py
    files = write_outputs(run, tmp_path / "out")
    cal = json.loads(files["json"].read_text())
    assert [s["id"] for s in cal["uncertainty"]["shots"]] == list(run.verification_ids)
    assert cal["uncertainty"]["shots"][0]["predicted_position_m"] > 0 and cal["uncertainty_map"]["points"] > 100
    assert "combined reprojection" in cal["methods_details"]
    rep = files["report"].read_text()
    assert "## Uncertainty of the exported model" in rep and "uncertainty.png" in rep
    assert files["uncertainty_map"].stat().st_size > 10_000


def test_refine_intrinsics_recovers_from_wrong_intrinsics(ds_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(ds_dir / "ds", bad)
    meta = json.loads((bad / "dataset.json").read_text())
    K = np.array(meta["camera"]["K"])
    K[0, 0] *= 1.01
    K[1, 1] *= 1.01
    K[0, 2] += 3.0
    K[1, 2] -= 3.0
    meta["camera"]["K"] = K.tolist()
    (bad / "dataset.json").write_text(json.dumps(meta))
    good = calibrate_dataset(ds_dir / "ds", CalibrateOptions(preconditioning="reprojection", compare=False))
    wrong = calibrate_dataset(bad, CalibrateOptions(preconditioning="reprojection", compare=False))
    fixed = calibrate_dataset(bad, CalibrateOptions(preconditioning="reprojection", refine_intrinsics=True, compare=False))
    assert wrong.chosen.truth.position_m > 30 * good.chosen.truth.position_m  # mm against µm
    assert fixed.chosen.truth.position_m < 1.5 * good.chosen.truth.position_m
    it = fixed.chosen.details.intrinsics
    assert it is not None and "cx" in it.names
    true_cx = json.loads((ds_dir / "ds" / "dataset.json").read_text())["camera"]["K"][0][2]
    assert abs(it.camera.K[0, 2] - true_cx) < 0.1
    rep = write_outputs(fixed, tmp_path / "out")["report"].read_text()
    assert "## Refined intrinsics" in rep and "[camera.intrinsics]" in rep and "mount rotation" in rep


def test_robust_rejects_a_wrong_joint_reading_with_its_reason(ds_dir, tmp_path):
    bad = tmp_path / "joint"
    shutil.copytree(ds_dir / "ds", bad)
    lines = (bad / "shots.jsonl").read_text().splitlines()
    run0 = calibrate_dataset(ds_dir / "ds", CalibrateOptions(preconditioning="reprojection", compare=False))
    victim = run0.identification_ids[3]
    shots = [json.loads(s) for s in lines]
    for s in shots:
        if s["id"] == victim:
            s["q"][2] += 0.01
    (bad / "shots.jsonl").write_text("\n".join(json.dumps(s) for s in shots) + "\n")
    plain = calibrate_dataset(bad, CalibrateOptions(preconditioning="reprojection", compare=False))
    rob = calibrate_dataset(bad, CalibrateOptions(preconditioning="reprojection", robust=True, compare=False))
    rej = rob.chosen.details.rejections
    assert [s for s, c, _ in rej if c is None] == [victim]
    assert f"shot {victim}:" in rej[0][2] and "elbow_joint" in rej[0][2]
    assert plain.chosen.truth.position_m > 5 * rob.chosen.truth.position_m
    assert rob.chosen.truth.position_m < 1.5 * run0.chosen.truth.position_m


def test_variance_mode_on_measured_poses_and_refusals(tmp_path):
    make_sim_dataset(tmp_path / "poses", seed=4, n_shots=30, images=False, pose_noise=(20e-6, 10e-6))
    run = calibrate_dataset(tmp_path / "poses", CalibrateOptions(preconditioning="variance"))
    assert [m.name for m in run.methods] == ["Shah HEW (nominal)", "combined standard", "combined spherical",
                                           "combined variance"]
    pn = run.chosen.details.pose_noise
    assert pn.fallback == "" and 10e-6 < pn.sigma_position_m < 40e-6 and 4e-6 < pn.sigma_rotation_rad < 25e-6
    files = write_outputs(run, tmp_path / "out")
    assert "estimated from the residuals" in files["report"].read_text()
    assert json.loads(files["json"].read_text())["methods_details"]["combined variance"]["pose_noise"]["fallback"] is None
    with pytest.raises(StationError, match="needs the detected corners"):
        calibrate_dataset(tmp_path / "poses", CalibrateOptions(preconditioning="reprojection"))
    with pytest.raises(StationError, match="--refine-intrinsics needs the reprojection mode"):
        calibrate_dataset(tmp_path / "poses", CalibrateOptions(refine_intrinsics=True))
    r = subprocess.run(STATION + ["calibrate", str(tmp_path / "poses"), "--refine-intrinsics"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "reprojection mode" in r.stderr and "Traceback" not in r.stderr
