"""The whole calibration path against the simulator's truth: dataset -> (detection -> PnP) ->
identification -> corrected URDF, and the `station calibrate` command."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from calib.se3 import inv, rotation_angle
from station.calibrate import CalibrateOptions, calibrate_dataset
from station.errors import CalibrationError, StationError
from station.report import write_outputs
from station.simdata import make_sim_dataset

STATION = [sys.executable, "-m", "station.cli"]


def _truth_error(run, world, n=30, seed=99):
    """Mean position / rotation error of the calibrated model against the truth at fresh views."""
    rng = np.random.default_rng(seed)
    q_true = world.views(n, rng)
    T_true = np.stack([world.true_T_board_camera(q) for q in q_true])
    q_read = np.stack([world.encoder_reading(q, rng) for q in q_true])
    m = run.chosen
    T_pred = run.model.predict(q_read, m.x, run.methods[0].T_board_base, run.methods[0].T_flange_camera)
    dp = np.linalg.norm(T_pred[:, :3, 3] - T_true[:, :3, 3], axis=1)
    dr = rotation_angle(np.swapaxes(T_true[:, :3, :3], 1, 2) @ T_pred[:, :3, :3])
    return dp, dr, T_pred, q_read


@pytest.fixture(scope="module")
def image_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    world = make_sim_dataset(root / "ds", robot="ur5e", seed=3, n_shots=20)
    run = calibrate_dataset(root / "ds", CalibrateOptions())
    write_outputs(run, root / "out")
    return root, world, run


def test_noise_free_poses_recover_the_truth(tmp_path):
    world = make_sim_dataset(tmp_path / "ds", seed=5, n_shots=25, images=False, encoder_noise=False)
    run = calibrate_dataset(tmp_path / "ds", CalibrateOptions())
    assert run.chosen.result.success
    assert len(run.identifiability.kept) == 30
    rng = np.random.default_rng(1)
    q_true = world.views(15, rng)
    T_true = np.stack([world.true_T_board_camera(q) for q in q_true])
    for m in run.methods[1:]:  # standard and spherical
        T_pred = run.model.predict(q_true, m.x, run.methods[0].T_board_base, run.methods[0].T_flange_camera)
        assert np.max(np.linalg.norm(T_pred[:, :3, 3] - T_true[:, :3, 3], axis=1)) < 1e-8, m.name
        assert np.max(rotation_angle(np.swapaxes(T_true[:, :3, :3], 1, 2) @ T_pred[:, :3, :3])) < 1e-8, m.name
    # Shah on nominal kinematics cannot do this: the robot really differs from its URDF.
    assert run.methods[0].truth.position_m > 1e-4


def test_rendered_images_combined_beats_shah_twentyfold(image_run):
    _, _world, run = image_run
    names = [m.name for m in run.methods]
    assert names == ["Shah HEW (nominal)", "combined standard", "combined spherical", "combined weighted",
                     "combined reprojection"]
    shah, comb = run.methods[0], run.chosen
    assert comb.verification is not None and comb.truth is not None
    assert shah.truth.position_m / comb.truth.position_m >= 20
    # The held-out verification shots against the simulator's truth.
    assert comb.truth.position_m < 30e-6 and comb.truth.rotation_rad < 150e-6
    assert comb.verification.reprojection_px < 0.5
    for m in run.methods[1:]:
        assert np.isfinite(m.verification.position_m)


def test_corrected_urdf_reproduces_the_calibrated_poses(image_run):
    root, world, run = image_run
    urdf = (root / "out" / "corrected.urdf").read_text()
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    fid = model.getFrameId("camera_optical")
    bid = model.getFrameId("board")
    _, _, T_pred, q_read = _truth_error(run, world, n=8, seed=5)
    names = run.model.joint_names
    for q, Tp in zip(q_read, T_pred, strict=True):
        qp = pin.neutral(model)
        for name, v in zip(names, q, strict=True):
            j = model.getJointId(name)
            qp[model.idx_qs[j]] = v
        pin.framesForwardKinematics(model, data, qp)
        T_board = data.oMf[bid].homogeneous
        T = inv(T_board) @ data.oMf[fid].homogeneous
        assert np.allclose(T, Tp, atol=1e-10), np.abs(T - Tp).max()
    assert "<calibration" not in urdf


def test_outputs_on_disk(image_run):
    root, _, run = image_run
    cal = json.loads((root / "out" / "calibration.json").read_text())
    assert cal["dataset"]["fingerprint_sha256"] == run.fingerprint
    assert cal["n_identified"] == 30 and len(cal["parameters"]) == 54
    dropped = [p for p in cal["parameters"] if p["status"] == "dropped"]
    assert len(dropped) == 24 and all(p["reason"] for p in dropped)
    ident = [p for p in cal["parameters"] if p["status"] == "identified"]
    assert all(p["std"] is not None and p["std"] > 0 for p in ident)
    assert cal["methods"][1]["solver"]["success"] is True
    assert {m["name"] for m in cal["methods"]} >= {"combined standard", "combined spherical"}
    report = (root / "out" / "report.md").read_text()
    assert "Verification shots" in report and "Average position error" in report
    png = (root / "out" / "errors.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and "errors.png" in report
    umask = os.umask(0)
    os.umask(umask)
    for f in ("calibration.json", "corrected.urdf", "report.md", "errors.png"):  # the user's umask, not 0600
        assert stat.S_IMODE((root / "out" / f).stat().st_mode) == 0o666 & ~umask, f
    assert not [p for p in (root / "out").iterdir() if p.name.startswith(".")]


def test_frozen_joint_is_reported_unobservable(tmp_path):
    make_sim_dataset(tmp_path / "ds", seed=2, n_shots=12, images=False, encoder_noise=False)
    # Rewrite the dataset so joint 6 never moves: its errors cannot be told from the camera mount.
    lines = (tmp_path / "ds" / "shots.jsonl").read_text().splitlines()
    out = []
    for ln in lines:
        d = json.loads(ln)
        d["q"][5] = 0.3
        out.append(json.dumps(d))
    (tmp_path / "ds" / "shots.jsonl").write_text("\n".join(out) + "\n")
    with pytest.raises(CalibrationError, match="wrist_3_joint"):
        calibrate_dataset(tmp_path / "ds", CalibrateOptions())
    r = subprocess.run(STATION + ["calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and "wrist_3_joint" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_calibrate_writes_files_and_table(image_run, tmp_path):
    root, _, _ = image_run
    r = subprocess.run(
        STATION + ["calibrate", str(root / "ds"), "--out", str(tmp_path / "o"), "--preconditioning", "spherical",
                   "--verify-ids", "0,1,2,3", "--workers", "1"],
        capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "Average position error" in r.stdout
    cal = json.loads((tmp_path / "o" / "calibration.json").read_text())
    assert cal["preconditioning"] == "spherical"
    assert cal["shots"]["verification_ids"] == [0, 1, 2, 3]
    assert (tmp_path / "o" / "corrected.urdf").exists()


def test_cli_bad_input_is_one_line(tmp_path):
    r = subprocess.run(STATION + ["calibrate", str(tmp_path / "missing"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "missing" in r.stderr
    r = subprocess.run(STATION + ["calibrate", str(tmp_path), "--out", str(tmp_path / "o"), "-p", "cubic"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "cubic" in r.stderr and "Traceback" not in r.stderr


def test_weighted_mode_on_images_and_refused_without_covariances(image_run, tmp_path):
    root, _world, run = image_run
    w = run.methods[3]
    assert w.name == "combined weighted" and w.result.success and w.result.preconditioner == "weighted"
    # By default the encoder noise is estimated so that the whitened residuals have unit variance;
    # the estimate lands near the simulator's true 1e-5 rad.
    assert run.options.preconditioning == "weighted" and run.chosen is w  # auto: images -> weighted
    assert 0.95 < w.result.sigma2 < 1.05
    assert 3e-6 < run.encoder_sigma_rad < 3e-5
    assert w.truth.position_m < 30e-6 and run.methods[0].truth.position_m / w.truth.position_m >= 20
    # With the encoder noise left out (0), the PnP covariances alone under-explain the scatter.
    run0 = calibrate_dataset(root / "ds", CalibrateOptions(preconditioning="weighted", encoder_sigma_rad=0.0,
                                                                 compare=False))
    assert 1.0 < run0.chosen.result.sigma2 < 100.0
    # Modelling the encoder noise (the simulator's 1e-5 rad) brings sigma^2 close to 1.
    run2 = calibrate_dataset(root / "ds", CalibrateOptions(preconditioning="weighted", encoder_sigma_rad=1e-5,
                                                                 compare=False))
    assert [m.name for m in run2.methods] == ["Shah HEW (nominal)", "combined weighted"]
    assert 0.3 < run2.chosen.result.sigma2 < 3.0
    assert run2.chosen.truth.position_m < 30e-6
    # Pose-only shots have no covariance: skipped in the comparison, refused as the chosen mode.
    make_sim_dataset(tmp_path / "poses", seed=4, n_shots=20, images=False, pose_noise=(1e-6, 5e-6))
    r = calibrate_dataset(tmp_path / "poses", CalibrateOptions())
    assert [m.name for m in r.methods] == ["Shah HEW (nominal)", "combined standard", "combined spherical",
                                           "combined variance"]
    assert r.options.preconditioning == "standard" and r.encoder_sigma_rad is None  # auto falls back
    with pytest.raises(StationError, match="weighted preconditioning needs per-shot PnP pose covariances"):
        calibrate_dataset(tmp_path / "poses", CalibrateOptions(preconditioning="weighted"))


def test_unreadable_or_wrong_size_image_is_a_dataset_error(image_run, tmp_path):
    import shutil

    import cv2

    from station.errors import DatasetError

    root, _, _ = image_run
    ds = tmp_path / "ds"
    shutil.copytree(root / "ds", ds)
    (ds / "images" / "000003.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"000003\.png: shot 3: cannot read image"):
        calibrate_dataset(ds, CalibrateOptions())
    cv2.imwrite(str(ds / "images" / "000003.png"), np.zeros((100, 120), np.uint8))
    with pytest.raises(DatasetError, match=r"shot 3: image is .* but the camera model is 1920x1080"):
        calibrate_dataset(ds, CalibrateOptions())


BLOCK_SDKS = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):  # as if the [ur], [oak] and [serial] extras were not installed
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("rtde_control", "rtde_receive", "rtde_io", "dashboard_client", "depthai", "serial"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Block())
sys.argv = ["station"] + sys.argv[1:]
from station.cli import main
sys.exit(main())
"""


def test_analysis_needs_no_device_sdk(tmp_path):
    """An analysis-only install (no [ur], [oak], [serial] extras): --help and calibrate work."""
    make_sim_dataset(tmp_path / "ds", seed=4, n_shots=12, images=False, encoder_noise=False)
    r = subprocess.run([sys.executable, "-c", BLOCK_SDKS, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "calibrate" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-c", BLOCK_SDKS, "calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "o" / "calibration.json").read_text())["n_identified"] == 30
