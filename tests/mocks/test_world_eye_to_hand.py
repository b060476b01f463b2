"""The eye-to-hand simulated world: a fixed camera, the board on the flange, the same true robot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import se3
from calib.errors import ModelError
from calib.planning import corners_in_image
from mocks.world import SimWorld

E2H = "eye-to-hand"


@pytest.fixture(scope="module")
def w():
    return SimWorld.create("ur5e", 3, mount=E2H)


def test_same_seed_same_world_and_the_same_robot_as_eye_in_hand(w):
    again = SimWorld.create("ur5e", 3, mount=E2H)
    for a in ("T_base_camera", "T_flange_board", "T_base_camera_rough", "T_flange_board_rough", "q_home"):
        assert np.array_equal(getattr(w, a), getattr(again, a)), a
    eih = SimWorld.create("ur5e", 3)
    assert np.array_equal(w.joint_origin_twists, eih.joint_origin_twists)
    assert np.array_equal(w.joint_offsets_rad, eih.joint_offsets_rad)
    # the eye-in-hand mounts are not this world's: NaN, so a simulator using them fails at once
    assert np.all(np.isnan(w.T_base_board)) and np.all(np.isnan(w.T_flange_camera))
    with pytest.raises(ModelError, match="board of an eye-to-hand world is on the flange"):
        w.with_board_moved([0.01, 0, 0])
    with pytest.raises(ModelError, match="unknown mount"):
        SimWorld.create("ur5e", 3, mount="eye-on-base")


def test_the_truth_is_the_fixed_camera_and_the_board_on_the_true_flange(w):
    rng = np.random.default_rng(2)
    for _ in range(4):
        q = rng.uniform(-3, 3, 6)
        assert np.array_equal(w.true_T_base_camera(q), w.T_base_camera)  # fixed, whatever q
        T_base_board = w.true_T_base_flange(q) @ w.T_flange_board
        assert np.allclose(w.true_T_base_board(q), T_base_board, atol=1e-12)
        assert np.allclose(w.true_T_board_camera(q), se3.inv(T_base_board) @ w.T_base_camera, atol=1e-12)
    # the camera stands in front of the robot, above the table, looking back at it
    p = w.T_base_camera[:3, 3]
    assert 0.5 < np.hypot(p[0], p[1]) < 1.0 and p[2] > 0.3
    assert w.T_base_camera[:3, 2] @ -p / np.linalg.norm(p) > 0.5
    # the board sits on the flange face, printed face outwards (board z into the flange)
    assert np.linalg.norm(w.T_flange_board[:3, :3] @ (w.board.size_m[0] / 2 * np.eye(3)[0]
                                                      + w.board.size_m[1] / 2 * np.eye(3)[1])
                          + w.T_flange_board[:3, 3] - [0, 0, 0.012]) < 0.01
    assert w.T_flange_board[:3, 2] @ [0, 0, 1.0] < -0.99
    rough = np.linalg.norm(w.T_base_camera_rough[:3, 3] - w.T_base_camera[:3, 3])
    assert 1e-4 < rough < 0.02
    d = json.loads(json.dumps(w.to_dict()))
    assert d["mount"] == E2H and set(d["truth"]) >= {"T_base_camera", "T_flange_board"}
    assert "T_base_board" not in d["truth"] and set(d["rough"]) == {"T_base_camera", "T_flange_board"}


@pytest.mark.parametrize("robot", ["ur5e", "kr6_r900", "iiwa7"])
def test_views_show_the_board_to_the_camera_inside_the_limits(robot):
    w = SimWorld.create(robot, 1, mount=E2H)
    assert w.visible_corners(w.q_home).sum() >= 20
    q = w.views(8, np.random.default_rng(4), standoff_m=0.3)
    P = w.board.corners_board()
    for qi in q:
        assert np.all(qi > w.lower + 1e-3) and np.all(qi < w.upper - 1e-3)
        T_cb = se3.inv(w.true_T_board_camera(qi))
        assert corners_in_image(w.camera, T_cb, P, 20.0).sum() >= 20
        assert T_cb[:3, 2] @ [0, 0, 1.0] > np.cos(np.deg2rad(60))  # facing the camera
        assert 0.15 < np.linalg.norm(T_cb[:3, 3]) < 0.6
        assert w.collision(qi) is None
