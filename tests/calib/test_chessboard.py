"""Plain chessboards: the board spec, detection (whole board, orientation from the colours) against
the rendered truth, planning whole-board views; and the board's own detection parameters."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib import se3
from calib.board import CHESSBOARD_OPTIONS, BoardSpec
from calib.observations import Observation, Rejection, detect, make_detector, observe
from calib.planning import PlanOptions, aim_camera, corners_in_image, plan_views
from mocks.render import render_board
from mocks.world import SimWorld, default_camera

CB = BoardSpec.chessboard((11, 8), 0.02)


def test_chessboard_spec():
    assert CB.is_chessboard and CB.to_dict() == {"kind": "chessboard", "squares": [11, 8], "square_m": 0.02}
    charuco = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100")
    # Same corner ids and coordinates as the ChArUco board of that size.
    np.testing.assert_allclose(CB.corners_board(), charuco.corners_board(), atol=1e-7)
    for squares in ((10, 8), (9, 7)):  # a half turn maps these onto themselves: refused
        with pytest.raises(ValueError, match="orientation is unambiguous"):
            BoardSpec.chessboard(squares, 0.02)
    with pytest.raises(ValueError, match="unknown chessboard detection option 'exhaustiv'"):
        BoardSpec.chessboard((11, 8), 0.02, {"exhaustiv": True})
    with pytest.raises(ValueError, match="expected true or false"):
        BoardSpec.chessboard((11, 8), 0.02, {"fast_check": 1})
    with pytest.raises(ValueError, match="no OpenCV CharucoBoard"):
        CB.cv_board()
    b = BoardSpec.chessboard((11, 8), 0.02, {"fast_check": False, "half_resolution": False})
    assert b.to_dict()["detection"] == {"fast_check": False, "half_resolution": False}
    assert not b.chessboard_flags() & cv2.CALIB_CB_FAST_CHECK and CB.chessboard_flags() & cv2.CALIB_CB_FAST_CHECK
    assert set(CHESSBOARD_OPTIONS) >= {"fast_check", "half_resolution", "sb_fallback"}


def _view(camera, board, roll_deg, standoff=0.36, tilt=(0.15, -0.1)):
    """T_camera_board looking at the board centre from `standoff` m, tilted, rolled."""
    w, h = board.size_m
    d = np.array([tilt[0], tilt[1], 1.0])
    T_board_camera = aim_camera(np.eye(4), [w / 2, h / 2, 0.0], d / np.linalg.norm(d), standoff, np.deg2rad(roll_deg))
    return se3.inv(T_board_camera)


@pytest.mark.parametrize("roll_deg", [0.0, 90.0, 180.0, -135.0])
def test_detection_matches_the_truth_at_any_roll(roll_deg):
    """OpenCV orders the corners its own way (and a chessboard looks alike turned by half a turn):
    the ids must still be the board's, so the corners land on their true projections."""
    camera = default_camera()
    T_cb = _view(camera, CB, roll_deg)
    img = render_board(camera, CB, T_cb, rng=np.random.default_rng(3))
    det = detect(img, CB, camera=camera)
    assert len(det.ids) == 70 and np.array_equal(det.ids, np.arange(70))
    truth, _ = cv2.projectPoints(CB.corners_board(), cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], camera.K, camera.dist)
    err = np.linalg.norm(det.corners_px - truth.reshape(-1, 2), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.05, err.max()
    o = observe(img, camera, CB, "s")
    assert isinstance(o, Observation)
    dp = np.linalg.norm(o.T_board_camera[:3, 3] - se3.inv(T_cb)[:3, 3])
    assert dp < 50e-6, dp
    # The same with the slower full-resolution search by findChessboardCornersSB.
    full = BoardSpec.chessboard((11, 8), 0.02, {"half_resolution": False, "sb": True})
    assert np.sqrt(np.mean(np.sum((detect(img, full, camera=camera).corners_px - truth.reshape(-1, 2)) ** 2, 1))) < 0.05


def test_part_of_the_board_out_of_view_is_rejected():
    camera = default_camera()
    T_cb = _view(camera, CB, 0.0, standoff=0.2)  # too close: the board overflows the image
    assert not corners_in_image(camera, T_cb, CB.corners_board()).all()
    img = render_board(camera, CB, T_cb, rng=np.random.default_rng(1))
    o = observe(img, camera, CB, 7)
    assert isinstance(o, Rejection) and "all 70 inner corners must be in view" in o.reason


def test_planning_a_chessboard_asks_for_the_whole_board():
    w = SimWorld.create("ur5e", 11, board=CB)
    opts = PlanOptions(n_views=8, seed=2, standoff_m=0.36, min_corners=20)
    plan = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board, opts, q_start=w.q_home)
    assert len(plan.views) >= 6, plan.message
    T_board_base = se3.inv(w.T_base_board_rough)
    for v in plan.views:
        vis = corners_in_image(w.camera, se3.inv(T_board_base @ v.T_base_camera), CB.corners_board(), opts.margin_px)
        assert vis.all() and v.n_corners == 70


def test_charuco_detection_parameters_reach_opencv():
    b = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100",
                  detection={"adaptiveThreshWinSizeMax": 31, "minMarkerPerimeterRate": 0.02})
    assert b.detection == (("adaptiveThreshWinSizeMax", 31), ("minMarkerPerimeterRate", 0.02))
    dp = make_detector(b).getDetectorParameters()
    assert dp.adaptiveThreshWinSizeMax == 31 and dp.minMarkerPerimeterRate == pytest.approx(0.02)
    assert make_detector(BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100")).getDetectorParameters().adaptiveThreshWinSizeMax != 31
    with pytest.raises(ValueError, match="unknown ChArUco detection parameter 'adaptiveThresh'"):
        BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100", detection={"adaptiveThresh": 3})
    with pytest.raises(ValueError, match="expected a number"):
        BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100", detection={"minMarkerPerimeterRate": "x"})
    # A parameter that makes detection impossible shows that it is used: markers need a perimeter
    # of at least 4x the image's larger side.
    camera = default_camera()
    charuco = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100")
    img = render_board(camera, charuco, _view(camera, charuco, 0.0, standoff=0.25), rng=np.random.default_rng(0))
    assert len(detect(img, charuco, camera=camera).ids) > 40
    blind = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100", detection={"minMarkerPerimeterRate": 3.9,
                                                                        "maxMarkerPerimeterRate": 4.0})
    assert len(detect(img, blind, camera=camera).ids) == 0
