"""The ChArUco renderer: exact geometry (poses recovered, half-pixel convention), distortion,
visibility (behind / back face / horizon), photometry and determinism."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import se3
from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.observations import Observation, observe
from mocks.render import INK_LEVEL, PAPER_LEVEL, look_at_board, render_board

ROOT = Path(__file__).resolve().parents[2]
DIST = np.array([-0.12, 0.09, 0.0004, -0.0003, -0.02])


def _pose_errors(obs: Observation, T_camera_board: np.ndarray) -> tuple[float, float]:
    T_true = se3.inv(T_camera_board)
    dp = float(np.linalg.norm(obs.T_board_camera[:3, 3] - T_true[:3, 3]))
    dr = float(se3.rotation_angle(obs.T_board_camera[:3, :3] @ T_true[:3, :3].T))
    return dp, dr


def _truth_px(camera: CameraModel, board: BoardSpec, T_camera_board, ids) -> np.ndarray:
    rvec = cv2.Rodrigues(T_camera_board[:3, :3])[0]
    p, _ = cv2.projectPoints(board.corners_board()[ids], rvec, T_camera_board[:3, 3], camera.K, camera.dist)
    return p.reshape(-1, 2)


VIEWS = [  # (aim fraction x, y), standoff m, tilt deg, azimuth deg, roll deg
    ((0.5, 0.5), 0.25, 0.0, 0.0, 5.0),
    ((0.4, 0.6), 0.20, 25.0, 40.0, -20.0),
    ((0.6, 0.4), 0.30, 30.0, 200.0, 30.0),
]


@pytest.mark.parametrize("view", VIEWS)
def test_pose_recovered_from_rendered_image(camera, board, view):
    (fx, fy), d, tilt, az, roll = view
    w, h = board.size_m
    T = look_at_board(board, (fx * w, fy * h), d, np.deg2rad(tilt), np.deg2rad(az), np.deg2rad(roll))
    img = render_board(camera, board, T, rng=np.random.default_rng(1))
    obs = observe(img, camera, board, "v")
    assert isinstance(obs, Observation), obs
    dp, dr = _pose_errors(obs, T)
    assert dp < 20e-6 and dr < 50e-6, (dp, dr)
    assert obs.rms_px < 0.03


def test_corners_unbiased_for_plain_opencv_detection(camera, board):
    """The renderer's geometry, checked without this project's refinement: OpenCV's own ChArUco
    corners scatter around the projected truth with no systematic offset."""
    w, h = board.size_m
    errs = []
    for k, (tilt, az) in enumerate([(20, 30), (30, 130), (10, 250)]):
        T = look_at_board(board, (0.5 * w, 0.5 * h), 0.25, np.deg2rad(tilt), np.deg2rad(az), 0.3 * k)
        img = render_board(camera, board, T, noise_std=0.0)
        cc, ci, _, _ = cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(img)
        errs.append(cc.reshape(-1, 2) - _truth_px(camera, board, T, ci.ravel()))
    e = np.concatenate(errs)
    assert len(e) > 100
    assert np.all(np.abs(e.mean(axis=0)) < 0.005), e.mean(axis=0)
    assert np.sqrt(np.mean(np.sum(e * e, axis=1))) < 0.05


@pytest.mark.parametrize("corner_px", [(960.0, 540.0), (960.5, 540.0), (960.5, 539.5)])
def test_half_pixel_convention(camera, board, corner_px):
    """A corner placed at pixel coordinates (u, v) (centres at integers) renders point-symmetric
    about (u, v): the image sampled at u + d equals the inverted image at u - d."""
    cid = 12
    X = board.corners_board()[cid]
    z = 0.25
    n = (np.array(corner_px) - camera.K[:2, 2]) / camera.fx * z
    T = se3.make_T(np.eye(3), np.array([n[0], n[1], z]) - X)
    img = render_board(camera, board, T, noise_std=0.0).astype(np.float64)
    # Sample on a grid symmetric about the corner with bilinear interpolation (exact for the
    # half-integer cases, where the grid falls between pixels).
    off = np.arange(-6, 7, dtype=np.float32)
    gx, gy = np.meshgrid(off + np.float32(corner_px[0]), off + np.float32(corner_px[1]))
    patch = cv2.remap(img.astype(np.float32), gx, gy, cv2.INTER_LINEAR)
    lo, hi = 255 * INK_LEVEL, 255 * PAPER_LEVEL
    # An X-corner is point-symmetric: I(q + d) == I(q - d).
    assert np.abs(patch - patch[::-1, ::-1]).max() < 0.03 * (hi - lo)
    # and the corner itself is mid-grey.
    assert abs(patch[6, 6] - 0.5 * (lo + hi)) < 0.03 * (hi - lo)


def test_distortion_honoured(camera, board):
    cam_d = CameraModel(camera.width, camera.height, camera.K, DIST)
    w, h = board.size_m
    T = look_at_board(board, (0.45 * w, 0.55 * h), 0.25, np.deg2rad(20), np.deg2rad(60), 0.2)
    img = render_board(cam_d, board, T, rng=np.random.default_rng(2))
    obs = observe(img, cam_d, board, "d")
    assert isinstance(obs, Observation), obs
    dp, dr = _pose_errors(obs, T)
    assert dp < 20e-6 and dr < 50e-6, (dp, dr)
    assert obs.rms_px < 0.03
    # The distortion is really in the image: ignoring it leaves px-level residuals.
    wrong = observe(img, camera, board, "d")
    assert isinstance(wrong, Observation)
    assert wrong.rms_px > 10 * obs.rms_px


def test_board_behind_camera_or_seen_from_behind_is_blank(camera, board):
    w, h = board.size_m
    T = look_at_board(board, (0.5 * w, 0.5 * h), 0.25)
    flip = se3.make_T(se3.rotvec_to_R([0.0, np.pi, 0.0]), [0, 0, 0])
    behind = flip @ T  # the board is now at z = -0.25 m in the camera frame
    img = render_board(camera, board, behind, noise_std=0.0, background=77)
    assert np.all(img == 77)
    # Camera in front of the board's back face (board rotated 180 deg about its own y axis).
    back = T @ se3.make_T(se3.rotvec_to_R([0.0, np.pi, 0.0]), [w, 0.0, 0.0])
    assert back[2, 3] > 0  # the board is in front of the camera...
    img = render_board(camera, board, back, noise_std=0.0, background=77)
    assert np.all(img == 77)  # ...but its printed face looks away


def test_horizon_masks_rays_that_never_meet_the_board(camera, board):
    """Looking along the board plane: rays pointing away from it must show background, not the
    board behind the camera (the plane's intersection at negative depth)."""
    w, h = board.size_m
    # Camera 5 mm in front of the middle of the board, looking along +x_board and pitched
    # 10 deg towards it: the plane's horizon cuts the image horizontally. A ray pointing away
    # from the plane would meet it behind the camera, on the board's first half.
    pitch = np.deg2rad(10)
    z = np.array([np.cos(pitch), 0.0, np.sin(pitch)])
    y = np.array([np.sin(pitch), 0.0, -np.cos(pitch)])
    x = np.cross(y, z)
    T_bc = se3.make_T(np.column_stack([x, y, z]), [0.5 * w, 0.5 * h, -0.005])
    img = render_board(camera, board, se3.inv(T_bc), noise_std=0.0, blur_sigma_px=0.0, background=0)
    col = img[:, camera.width // 2]
    rows = np.arange(camera.height)
    dz = y[2] * (rows - camera.K[1, 2]) / camera.K[1, 1] + z[2]  # z_board of the ray of each row
    away = dz < -1e-3
    assert away.sum() > 100 and (~away).sum() > 100
    assert np.all(col[away] == 0)
    assert col[~away].max() > 100  # the board is seen where rays do meet it


def test_photometry_background_and_illumination(camera, board):
    _w, _h = board.size_m
    T = look_at_board(board, (0.0, 0.0), 0.3)  # aim at the board's corner: a quarter of the view
    img = render_board(camera, board, T, noise_std=0.0, background=40, illumination=0.8)
    assert img[camera.height // 4, camera.width // 4] == 40  # off the board (top-left quadrant)
    levels = np.unique(img[camera.height // 2 + 5 :, camera.width // 2 + 5 :])
    assert levels.min() == pytest.approx(255 * 0.8 * INK_LEVEL, abs=1.0)
    assert levels.max() == pytest.approx(255 * 0.8 * PAPER_LEVEL, abs=1.0)


def test_seeded_rng_is_deterministic_and_noise_has_the_requested_std(camera, board):
    w, h = board.size_m
    T = look_at_board(board, (0.3 * w, 0.6 * h), 0.22, 0.3, 1.0, 0.1)
    a = render_board(camera, board, T, rng=np.random.default_rng(42))
    b = render_board(camera, board, T, rng=np.random.default_rng(42))
    c = render_board(camera, board, T, rng=np.random.default_rng(43))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    flat = render_board(camera, board, se3.inv(T), noise_std=3.0, background=128, rng=np.random.default_rng(0))
    assert abs(float(flat.std()) - 3.0) < 0.1  # board behind: only background + noise


def test_rejects_bad_pose(camera, board):
    with pytest.raises(ValueError):
        render_board(camera, board, np.eye(3))


def test_dim_board_keeps_the_background_exact(camera, board):
    """Below ~1/10 illumination the background no longer fits the texture's border value: the
    renderer must still show it exactly and scale the board."""
    _w, _h = board.size_m
    T = look_at_board(board, (0.0, 0.0), 0.3)
    img = render_board(camera, board, T, noise_std=0.0, background=200, illumination=0.05)
    assert img[camera.height // 4, camera.width // 4] == 200
    levels = np.unique(img[camera.height // 2 + 5 :, camera.width // 2 + 5 :])
    assert levels.max() == pytest.approx(255 * 0.05 * PAPER_LEVEL, abs=1.0)
