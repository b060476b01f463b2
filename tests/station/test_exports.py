"""`station calibrate` writes the ROS exports next to corrected.urdf (UR YAML for UR arms only), and
they agree with corrected.urdf and calibration.json."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import yaml

from station.calibrate import CalibrateOptions, calibrate_dataset
from station.exports import FILES
from station.report import write_outputs
from station.simdata import make_sim_dataset
from tests.calib.test_export_ros import UR_JOINTS, _fk, _ur_macro_urdf


def _calibrate(tmp_path, robot):
    make_sim_dataset(tmp_path / "ds", robot=robot, seed=2, n_shots=16, images=False, pose_noise=(5e-6, 2e-5))
    return write_outputs(calibrate_dataset(tmp_path / "ds", CalibrateOptions(compare=False)), tmp_path / "cal")


def test_ur_arm_gets_every_export_and_they_match_the_corrected_urdf(tmp_path):
    files = _calibrate(tmp_path, "ur5e")
    out = tmp_path / "cal"
    for key, name in FILES.items():
        assert files[key] == out / name and (out / name).is_file()
    corrected = (out / "corrected.urdf").read_text()
    kin = yaml.safe_load((out / FILES["ur_kinematics"]).read_text())["kinematics"]
    built = _ur_macro_urdf(kin)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 6)
        np.testing.assert_allclose(_fk(built, UR_JOINTS, q, "base_link_inertia", "tool0"),
                                   _fk(corrected, UR_JOINTS, q, "base_link", "tool0"), atol=1e-9, rtol=0)
    cal = json.loads((out / "calibration.json").read_text())
    tfs = yaml.safe_load((out / FILES["transforms"]).read_text())["transforms"]
    assert [(t["header"]["frame_id"], t["child_frame_id"]) for t in tfs] == [("board", "base_link"), ("tool0", "camera_optical")]
    np.testing.assert_allclose(tfs[0]["transform"]["translation"]["x"], cal["T_board_base"]["T"][0][3], atol=1e-15)
    np.testing.assert_allclose(tfs[1]["xyz"], np.array(cal["T_flange_camera"]["T"])[:3, 3], atol=1e-15)
    jo = yaml.safe_load((out / FILES["joint_origins"]).read_text())
    assert list(jo["joints"]) == list(UR_JOINTS)
    assert os.access(out / FILES["static_transforms"], os.X_OK)
    if shutil.which("check_urdf"):
        r = subprocess.run(["check_urdf", str(out / "corrected.urdf")], capture_output=True, text=True)
        assert r.returncode == 0 and "root Link: board" in r.stdout, r.stdout + r.stderr


def test_other_arms_get_no_ur_yaml(tmp_path):
    files = _calibrate(tmp_path, "kr6_r900")
    assert "ur_kinematics" not in files and not (tmp_path / "cal" / FILES["ur_kinematics"]).exists()
    assert (tmp_path / "cal" / FILES["joint_origins"]).is_file() and (tmp_path / "cal" / FILES["transforms"]).is_file()


