"""`station correct` on the simulated station: commanding through the corrected model puts the TRUE
camera where it was asked, >= 20x closer than commanding the nominal kinematics with Shah's
hand-eye / robot-world (the full figure: tests/benchmarks/bench_correct.py)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.correct import pose_errors
from station.calibrate import CalibrateOptions, calibrate_dataset
from station.commands.correct import load_models
from station.report import write_outputs
from station.simdata import make_sim_dataset

STATION = [sys.executable, "-m", "station.cli"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    root = tmp_path_factory.mktemp("correct")
    # Measured poses (no images, for speed) with PnP-like noise: 5 µm, 20 µrad per axis.
    world = make_sim_dataset(root / "ds", robot="ur5e", seed=3, n_shots=30, images=False, pose_noise=(5e-6, 20e-6))
    write_outputs(calibrate_dataset(root / "ds", CalibrateOptions()), root / "cal")
    return root, world


def test_commanding_through_the_correction_beats_the_nominal_twentyfold(calibrated):
    root, world = calibrated
    models = load_models(root / "cal", need_nominal=True)
    targets = np.stack([world.true_T_board_camera(q) for q in world.views(20, np.random.default_rng(11))])
    sol_c = models.corrected.solve_path(targets, world.q_home)
    sol_n = models.nominal.solve_path(targets, world.q_home)
    # What the arm really does: the controller moves the joints to the values sent; the camera lands
    # where the TRUE kinematics put it.
    err_c = np.array([pose_errors(world.true_T_board_camera(q), T) for q, T in zip(sol_c.q, targets, strict=True)])
    err_n = np.array([pose_errors(world.true_T_board_camera(q), T) for q, T in zip(sol_n.q, targets, strict=True)])
    pos_c, rot_c = err_c.mean(axis=0)
    pos_n, rot_n = err_n.mean(axis=0)
    assert pos_n / pos_c >= 20 and rot_n / rot_c >= 20, (pos_c, pos_n, rot_c, rot_n)
    assert pos_c < 20e-6, pos_c
    assert all(world.within_limits(q) for q in sol_c.q)


def test_cli_poses_in_joint_values_out_and_back(calibrated):
    from station.cli import app

    root, world = calibrated
    corr = load_models(root / "cal").corrected
    qs = world.views(3, np.random.default_rng(5))
    Ts = [world.true_T_board_camera(q) for q in qs]
    args = ["correct", "--model", str(root / "cal"), "--json", "--nominal", "--near", ",".join(map(str, qs[0]))]
    from calib.se3 import R_to_rotvec

    for T in Ts:
        args += ["--pose", *(repr(float(v)) for v in np.r_[T[:3, 3], R_to_rotvec(T[:3, :3])])]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["joint_names"] == list(world.joint_names) and len(out["results"]) == 3
    for res, T in zip(out["results"], Ts, strict=True):
        q = np.array(res["corrected"]["q_rad"])
        assert max(pose_errors(corr.fk(q), T)) < 1e-8
        assert 1e-5 < np.max(np.abs(np.array(res["nominal"]["q_rad"]) - q)) < 0.05  # the baseline differs
    # mm / deg in, same answer; and --joints gives the pose back.
    xyz, w = Ts[0][:3, 3] * 1e3, np.degrees(R_to_rotvec(Ts[0][:3, :3]))
    q0 = np.array(out["results"][0]["corrected"]["q_rad"])
    r = CliRunner().invoke(app, ["correct", "-m", str(root / "cal" / "corrected.urdf"), "--mm", "--deg", "--json",
                                 "--near", ",".join(map(str, np.degrees(qs[0]))),
                                 "--pose", *(repr(float(v)) for v in np.r_[xyz, w])])
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(json.loads(r.output)["results"][0]["corrected"]["q_rad"], q0, atol=1e-7)
    r = CliRunner().invoke(app, ["correct", "-m", str(root / "cal"), "--json", "--joints", ",".join(repr(float(v)) for v in q0)])
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(json.loads(r.output)["results"][0]["corrected"]["T"], Ts[0], atol=1e-8)
    r = CliRunner().invoke(app, ["correct", "-m", str(root / "cal"), "--target", "tool0", "--frame", "base",
                                 "--joints", ",".join(repr(float(v)) for v in q0)])
    assert r.exit_code == 0 and "tool0 in base" in r.output, r.output


def test_cli_refuses_unreachable_pose_in_one_line(calibrated):
    root, _ = calibrated
    r = subprocess.run(STATION + ["correct", "--model", str(root / "cal"), "--pose", "0.1", "0.08", "-0.25", "0", "0", "0",
                                  "--pose", "0.1", "0.08", "-3", "0", "0", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "pose 2 (0.1 0.08 -3 0 0 0): out of reach" in r.stderr, r.stderr
    r = subprocess.run(STATION + ["correct", "--model", str(root / "nowhere"), "--pose", "0", "0", "0", "0", "0", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "nowhere" in r.stderr and "Traceback" not in r.stderr
