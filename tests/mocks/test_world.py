"""The simulated world: deterministic from its seed, a true robot that differs from the URDF by
the expected amounts (checked against a hand-built chain, not only pinocchio), views that see the
board (geometrically and in rendered images)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import se3
from mocks.world import SimWorld

ROBOTS = ["ur5e", "kr6_r900", "iiwa7"]


@pytest.fixture(scope="module")
def ur() -> SimWorld:
    return SimWorld.create("ur5e", seed=3)


@pytest.mark.parametrize("robot", ROBOTS)
def test_same_seed_same_world_other_seed_other_world(robot):
    a, b, c = SimWorld.create(robot, 7), SimWorld.create(robot, 7), SimWorld.create(robot, 8)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    assert np.array_equal(a.q_home, b.q_home)
    q = a.q_home + 0.1
    assert np.array_equal(a.true_T_base_flange(q), b.true_T_base_flange(q))
    assert not np.allclose(a.joint_offsets_rad, c.joint_offsets_rad)
    assert not np.allclose(a.T_base_board, c.T_base_board)
    assert not np.allclose(a.T_flange_camera, c.T_flange_camera)


def test_another_process_rebuilds_the_very_same_world():
    code = (
        "import json, hashlib; from mocks.world import SimWorld; w = SimWorld.create('kr6_r900', 42); "
        "print(hashlib.sha256(json.dumps(w.to_dict()).encode()).hexdigest())"
    )
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    here = hashlib.sha256(json.dumps(SimWorld.create("kr6_r900", 42).to_dict()).encode()).hexdigest()
    assert r.stdout.strip() == here


def test_perturbation_magnitudes_match_the_requested_sigmas():
    # Pool several worlds so the sample std is meaningful (6 joints x 3 axes x 8 worlds).
    worlds = [SimWorld.create("ur5e", s) for s in range(8)]
    tw = np.concatenate([w.joint_origin_twists for w in worlds])
    off = np.concatenate([w.joint_offsets_rad for w in worlds])
    assert 0.4e-3 < tw[:, :3].std() < 0.6e-3
    assert 0.4e-3 < tw[:, 3:].std() < 0.6e-3
    assert 1.2e-3 < off.std() < 1.8e-3
    w = worlds[0]
    # True joint origins are the nominal ones times the recorded twists.
    for Tn, Tt, xi in zip(w.nominal_joint_placements(), w.true_joint_placements(), w.joint_origin_twists, strict=True):
        assert np.allclose(Tn @ se3.exp6(xi), Tt, atol=1e-12)
        assert 1e-5 < np.linalg.norm(xi) < 5e-3
    # Flange error: mm / mrad level, never zero.
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-2, 2, w.n_joints)
        d = se3.inv(w.nominal_T_base_flange(q)) @ w.true_T_base_flange(q)
        assert 0.2e-3 < np.linalg.norm(d[:3, 3]) < 10e-3
        assert 0.5e-3 < se3.rotation_angle(d[:3, :3]) < 15e-3


def test_true_kinematics_equal_a_hand_built_chain(ur):
    """UR5e joints all turn about their local z: T = prod(T_nom_j exp(xi_j) Rz(q_j + off_j)) T_6_tool0."""
    w = ur
    # T_6_tool0 from the nominal model at q = 0: T_base_6(0) is the product of nominal origins.
    T_b6 = np.eye(4)
    for Tn in w.nominal_joint_placements():
        T_b6 = T_b6 @ Tn
    T_6_tool = se3.inv(T_b6) @ w.nominal_T_base_flange(np.zeros(6))

    def rz(a):
        return se3.make_T(se3.rotvec_to_R([0, 0, a]), np.zeros(3))

    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-3, 3, 6)
        T = np.eye(4)
        for Tn, xi, qj, oj in zip(w.nominal_joint_placements(), w.joint_origin_twists, q, w.joint_offsets_rad, strict=True):
            T = T @ Tn @ se3.exp6(xi) @ rz(qj + oj)
        assert np.allclose(T @ T_6_tool, w.true_T_base_flange(q), atol=1e-12)
        assert np.allclose(w.true_T_base_flange(q) @ w.T_flange_camera, w.true_T_base_camera(q), atol=1e-12)
        assert np.allclose(
            se3.inv(w.T_base_board) @ w.true_T_base_camera(q), w.true_T_board_camera(q), atol=1e-12
        )


def test_offsets_only_world_is_the_nominal_shifted_by_the_offsets():
    w = SimWorld.create("kr6_r900", 2, origin_sigma_m=0.0, origin_sigma_rad=0.0)
    q = np.array([0.1, -1.2, 1.5, 0.3, 0.8, -0.4])
    assert np.allclose(w.true_T_base_flange(q), w.nominal_T_base_flange(q + w.joint_offsets_rad), atol=1e-12)
    assert not np.allclose(w.true_T_base_flange(q), w.nominal_T_base_flange(q), atol=1e-6)


def test_encoder_noise_and_rough_config(ur):
    rng = np.random.default_rng(0)
    q = ur.q_home
    r = np.array([ur.encoder_reading(q, rng) for _ in range(2000)]) - q
    assert 0.9e-5 < r.std() < 1.1e-5 and abs(r.mean()) < 1e-6
    for T, Tr in [(ur.T_base_board, ur.T_base_board_rough), (ur.T_flange_camera, ur.T_flange_camera_rough)]:
        d = se3.inv(T) @ Tr
        assert 0.3e-3 < np.linalg.norm(d[:3, 3]) < 15e-3
        assert np.deg2rad(0.1) < se3.rotation_angle(d[:3, :3]) < np.deg2rad(6)


def test_scene_layout_board_on_table_camera_on_flange(ur):
    # Board printed face up on the table: its z axis points down, its plane is the table.
    assert ur.T_base_board[2, 2] == pytest.approx(-1.0)
    corners_base = ur.board.corners_board() @ ur.T_base_board[:3, :3].T + ur.T_base_board[:3, 3]
    assert np.allclose(corners_base[:, 2], ur.table_z_m)
    assert 0.3 < np.linalg.norm(corners_base.mean(axis=0)[:2]) < 0.6
    # Camera a few cm off the flange, looking within a few degrees of flange z.
    p = ur.T_flange_camera[:3, 3]
    assert 0.02 < np.linalg.norm(p) < 0.1
    assert ur.T_flange_camera[2, 2] > np.cos(np.deg2rad(5))
    # The world reports collisions (upper arm down through the table).
    assert ur.collision([0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0]) == "collision_table"
    # Home looks at the board from above.
    assert ur.within_limits(ur.q_home)
    assert ur.visible_corners(ur.q_home, 20).sum() >= 30


def test_to_dict_is_plain_json(ur):
    d = json.loads(json.dumps(ur.to_dict()))
    assert d["robot"] == "ur5e" and d["seed"] == 3
    assert np.allclose(d["truth"]["T_base_board"], ur.T_base_board)
    assert np.allclose(d["truth"]["joint_offsets_rad"], ur.joint_offsets_rad)
    assert np.allclose(d["rough"]["T_flange_camera"], ur.T_flange_camera_rough)
    t = ur.truth()
    assert t.joint_names == ur.joint_names and np.allclose(t.T_flange_camera, ur.T_flange_camera)


@pytest.mark.parametrize("robot", ROBOTS)
def test_views_aim_at_the_board_within_the_cone_and_limits(robot):
    w = SimWorld.create(robot, 1)
    Q = w.views(12, np.random.default_rng(5), standoff_m=0.2, cone_deg=40)
    assert Q.shape == (12, w.n_joints)
    for q in Q:
        assert w.within_limits(q)
        assert w.visible_corners(q, 20).sum() >= 20
        T_board_cam = w.true_T_board_camera(q)
        c, z = T_board_cam[:3, 3], T_board_cam[:3, 2]
        # The optical axis meets the board plane 0.2 m ahead, on the corner area.
        hit = c + 0.2 * z
        assert abs(hit[2]) < 1e-6
        corners = w.board.corners_board()
        assert np.all(hit[:2] >= corners[:, :2].min(0) - 1e-6) and np.all(hit[:2] <= corners[:, :2].max(0) + 1e-6)
        assert np.degrees(np.arccos(z[2])) <= 40 + 1e-6
        # Every joint above the table.
        assert w.true_T_base_camera(q)[2, 3] > w.table_z_m + 0.03
    # Clear of collisions (the planner's scene re-checks the nominal geometry at the true mount).
    from calib.planning import PlanningScene

    scene = PlanningScene(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board, w.T_flange_camera,
                          w.camera, w.board, collision_margin_m=0.0)
    assert scene.collision(w.q_home) is None
    assert all(scene.collision(q) is None for q in Q)
    assert all(w.collision(q) is None for q in Q)
    # The views are diverse (not all the same).
    assert np.min(np.linalg.norm(Q[1:] - Q[:-1], axis=1)) > 1e-3


def test_rendered_views_show_the_board_where_the_truth_says():
    pytest.importorskip("mocks.render")
    w = SimWorld.create("ur5e", 4)
    rng = np.random.default_rng(2)
    Q = w.views(2, rng)
    det = cv2.aruco.CharucoDetector(w.board.cv_board())
    obj = w.board.corners_board()
    for q in Q:
        img = w.render(q, rng)
        assert img.shape == (w.camera.height, w.camera.width) and img.dtype == np.uint8
        cc, ids, _, _ = det.detectBoard(img)
        assert ids is not None and len(ids) >= 15
        ids = ids.ravel()
        assert set(ids) <= set(np.nonzero(w.visible_corners(q))[0])
        ok, rvec, tvec = cv2.solvePnP(obj[ids], cc.reshape(-1, 2), w.camera.K, w.camera.dist)
        assert ok
        T_cb = se3.make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())
        T_true = se3.inv(w.true_T_board_camera(q))
        assert np.linalg.norm(T_cb[:3, 3] - T_true[:3, 3]) < 1e-3
