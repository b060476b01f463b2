"""ChArUco observations on rendered images: corner and pose accuracy vs the rendering truth,
rejection reasons, IPPE ambiguity, outlier rejection, and the pose covariance convention
(Monte-Carlo)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import observations as ob
from calib import se3
from calib.camera import CameraModel
from calib.observations import Detection, Observation, Rejection, detect, estimate_pose, observe, reject_outliers
from mocks.render import look_at_board, render_board

ROOT = Path(__file__).resolve().parents[2]
DIST = np.array([-0.10, 0.05, 0.0003, -0.0002, -0.01])


@pytest.fixture(scope="module")
def cam_dist(camera) -> CameraModel:
    return CameraModel(camera.width, camera.height, camera.K, DIST)


def _view(board, fx, fy, d, tilt_deg, az_deg, roll_deg=0.0):
    w, h = board.size_m
    return look_at_board(board, (fx * w, fy * h), d, np.deg2rad(tilt_deg), np.deg2rad(az_deg), np.deg2rad(roll_deg))


def _truth_px(camera, board, T_camera_board, ids):
    rvec = cv2.Rodrigues(T_camera_board[:3, :3])[0]
    p, _ = cv2.projectPoints(board.corners_board()[ids], rvec, T_camera_board[:3, 3], camera.K, camera.dist)
    return p.reshape(-1, 2)


def _errors(T_board_camera, T_camera_board):
    T_true = se3.inv(T_camera_board)
    return (
        float(np.linalg.norm(T_board_camera[:3, 3] - T_true[:3, 3])),
        float(se3.rotation_angle(T_board_camera[:3, :3] @ T_true[:3, :3].T)),
    )


# ------------------------------------------------------------------------------------ accuracy

VIEWS = [
    (0.5, 0.5, 0.22, 15, 10, 0),
    (0.3, 0.6, 0.25, 30, 100, 40),
    (0.7, 0.4, 0.28, 25, 220, -30),
    (0.5, 0.3, 0.30, 35, 300, 80),
]


@pytest.mark.parametrize("distorted", [False, True])
def test_pose_accuracy_vs_truth(camera, cam_dist, board, distorted):
    cam = cam_dist if distorted else camera
    rng = np.random.default_rng(11)
    for v in VIEWS:
        T = _view(board, *v)
        obs = observe(render_board(cam, board, T, rng=rng), cam, board, f"{v}")
        assert isinstance(obs, Observation), obs.reason
        dp, dr = _errors(obs.T_board_camera, T)
        assert dp < 20e-6 and dr < 50e-6, (v, dp, dr)
        # The corners and what the result reports about them agree with the truth.
        assert obs.n_corners == len(obs.corner_ids) >= 30
        e = obs.corners_px - _truth_px(cam, board, T, obs.corner_ids)
        assert np.sqrt(np.mean(np.sum(e * e, 1))) < 0.02
        assert 0.002 < obs.rms_px < 0.02
        assert obs.cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(obs.cov) > 0)


def test_refinement_beats_opencv_corners(camera, cam_dist, board):
    """Noise-free renders: the masked-cross refinement is several times closer to the truth than
    the CharucoDetector's own cornerSubPix output (measured: ~0.007 vs ~0.02 px rms)."""
    for cam in (camera, cam_dist):
        raw, ref = [], []
        for v in VIEWS[:3]:
            T = _view(board, *v)
            img = render_board(cam, board, T, noise_std=0.0)
            d0 = detect(img, board, camera=cam, refine=False)
            d1 = detect(img, board, camera=cam)
            assert np.array_equal(d0.ids, d1.ids)
            raw.append(d0.corners_px - _truth_px(cam, board, T, d0.ids))
            ref.append(d1.corners_px - _truth_px(cam, board, T, d1.ids))
        rms = lambda e: float(np.sqrt(np.mean(np.sum(np.concatenate(e) ** 2, 1))))  # noqa: E731
        assert rms(ref) < 0.012
        assert rms(ref) < 0.6 * rms(raw)


def test_refinement_needs_the_camera_when_distorted(cam_dist, board):
    """Chessboard lines curve in a distorted image; refining there without the camera is biased."""
    T = _view(board, 0.5, 0.5, 0.25, 20, 45)
    img = render_board(cam_dist, board, T, noise_std=0.0)
    with_cam = detect(img, board, camera=cam_dist)
    without = detect(img, board)
    e_with = with_cam.corners_px - _truth_px(cam_dist, board, T, with_cam.ids)
    e_without = without.corners_px - _truth_px(cam_dist, board, T, without.ids)
    assert np.abs(e_with).max() < 0.05
    assert np.abs(e_without).max() > 3 * np.abs(e_with).max()


def test_detection_output_format_and_colour_input(camera, board):
    T = _view(board, 0.5, 0.5, 0.25, 10, 0)
    img = render_board(camera, board, T, rng=np.random.default_rng(0))
    d = detect(img, board)
    dc = detect(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), board)
    assert d.ids.dtype == np.int32 and d.corners_px.dtype == np.float64
    assert d.corners_px.shape == (len(d.ids), 2)
    assert np.all(np.diff(d.ids) > 0)
    assert np.array_equal(d.ids, dc.ids) and np.allclose(d.corners_px, dc.corners_px)


# ---------------------------------------------------------------------------------- rejections


def test_blank_image_rejected(camera, board):
    img = np.full((camera.height, camera.width), 90, np.uint8)
    r = observe(img, camera, board, 7)
    assert isinstance(r, Rejection) and r.shot_id == 7
    assert r.reason == "only 0 ChArUco corners detected (need 8)"


def test_occluded_board_rejected_with_the_count(camera, board):
    T = _view(board, 0.5, 0.5, 0.25, 10, 30)
    img = render_board(camera, board, T, rng=np.random.default_rng(3))
    d_full = detect(img, board)
    assert len(d_full.ids) > 40
    # Occlude everything but a window around one square (something in front of the board).
    keep = d_full.corners_px[np.isin(d_full.ids, [23, 24, 33, 34])]
    x0, y0 = np.floor(keep.min(0) - 140).astype(int)
    x1, y1 = np.ceil(keep.max(0) + 140).astype(int)
    occluded = np.full_like(img, 60)
    occluded[y0:y1, x0:x1] = img[y0:y1, x0:x1]
    n = len(detect(occluded, board).ids)
    assert 0 < n < 8
    r = observe(occluded, camera, board, "s3")
    assert isinstance(r, Rejection)
    assert r.reason == f"only {n} ChArUco corners detected (need 8)"
    # min_corners is honoured both ways.
    assert isinstance(observe(occluded, camera, board, "s3", min_corners=n + 1), Rejection)
    if n >= 4:
        r = observe(occluded, camera, board, "s3", min_corners=n)
        assert isinstance(r, Observation) or not r.reason.startswith("only")


def test_image_size_mismatch_rejected(camera, board):
    r = observe(np.zeros((480, 640), np.uint8), camera, board, 1)
    assert isinstance(r, Rejection) and "640x480" in r.reason and "1920x1080" in r.reason


def test_ippe_ambiguity_detected_on_a_small_far_patch(camera, board):
    """Six corners of one 40 mm patch at 1.5 m, nearly frontal, 0.2 px noise: the two IPPE
    solutions fit equally well, the tilt is undecided and the estimate says so."""
    rng = np.random.default_rng(0)
    ids = np.array([0, 1, 10, 11, 20, 21], dtype=np.int32)
    T = _view(board, 0.14, 0.19, 1.5, 8, 60)
    p = _truth_px(camera, board, T, ids) + rng.normal(0, 0.2, (len(ids), 2))
    pe = estimate_pose(Detection(ids, p), camera, board)
    assert pe.ambiguous
    assert pe.rms_px <= pe.rms_alt_px < ob.AMBIGUITY_RATIO * pe.rms_px
    # A well-conditioned view is not ambiguous: the mirrored solution is far worse.
    T = _view(board, 0.5, 0.5, 0.25, 25, 60)
    all_ids = np.arange(len(board.corners_board()), dtype=np.int32)
    pe = estimate_pose(Detection(all_ids, _truth_px(camera, board, T, all_ids) + rng.normal(0, 0.02, (70, 2))),
                       camera, board)
    assert not pe.ambiguous and pe.rms_alt_px > 10 * pe.rms_px


def test_ambiguous_reason_format(camera, board, monkeypatch):
    """observe turns an ambiguous estimate into the documented one-line reason."""
    T = _view(board, 0.5, 0.5, 0.25, 25, 60)
    img = render_board(camera, board, T, rng=np.random.default_rng(4))
    real = ob.estimate_pose

    def ambiguous(det, cam, brd):
        pe = real(det, cam, brd)
        return dataclasses.replace(pe, ambiguous=True, rms_alt_px=1.07 * pe.rms_px)

    monkeypatch.setattr(ob, "estimate_pose", ambiguous)
    r = observe(img, camera, board, "a")
    assert isinstance(r, Rejection)
    pe = real(detect(img, board), camera, board)
    assert r.reason == f"ambiguous PnP (IPPE solutions {pe.rms_px:.3g} px vs {1.07 * pe.rms_px:.3g} px)"


def test_collinear_corners_fail_pnp(camera, board):
    ids = np.arange(10, dtype=np.int32)  # one row of corners
    T = _view(board, 0.5, 0.5, 0.25, 20, 30)
    det = Detection(ids, _truth_px(camera, board, T, ids))
    with pytest.raises(ob.CalibrationError):
        estimate_pose(det, camera, board)


# ------------------------------------------------------------------------------------ outliers


def _fake_obs(shot_id, rms):
    return Observation(shot_id, np.zeros(0, np.int32), np.zeros((0, 2)), np.eye(4), rms, np.eye(6), 0)


def test_reject_outliers_rule_and_reason():
    rms = [0.013, 0.014, 0.015, 0.016, 0.014, 0.2]
    obs = [_fake_obs(i, r) for i, r in enumerate(rms)]
    kept, rej = reject_outliers(obs + [Rejection(99, "blank")], factor=5.0)
    assert [o.shot_id for o in kept] == [0, 1, 2, 3, 4]
    assert [r.shot_id for r in rej] == [99, 5]
    med = float(np.median(rms))
    thr = med + 5.0 * max(1.4826 * float(np.median(np.abs(np.array(rms) - med))), 0.1 * med)
    assert 0.021 < thr < 0.023
    assert rej[1].reason.startswith(f"reprojection RMS 0.2000 px above the outlier threshold {thr:.4f} px")
    # A tight cluster does not reject shots a little worse than the median (spread floor).
    kept, rej = reject_outliers([_fake_obs(i, r) for i, r in enumerate([0.010, 0.010, 0.010, 0.014])])
    assert len(kept) == 4 and not rej
    # Too few to judge.
    kept, rej = reject_outliers([_fake_obs(0, 0.01), _fake_obs(1, 1.0)])
    assert len(kept) == 2


def test_reject_outliers_on_rendered_shots(camera, cam_dist, board):
    """A shot taken through a lens the model does not know (distorted render, ideal intrinsics)
    stands out by its reprojection RMS and is the one rejected."""
    rng = np.random.default_rng(5)
    shots = []
    for i, v in enumerate(VIEWS):
        T = _view(board, *v)
        cam_img = cam_dist if i == 2 else camera
        shots.append(observe(render_board(cam_img, board, T, rng=rng), camera, board, i))
    assert all(isinstance(s, Observation) for s in shots)
    kept, rej = reject_outliers(shots)
    assert [o.shot_id for o in kept] == [0, 1, 3]
    assert len(rej) == 1 and rej[0].shot_id == 2 and "reprojection RMS" in rej[0].reason


# ---------------------------------------------------------------------------------- covariance


def _twist_error(T_est, T_true):
    """(dP, w) with T_true = [exp(w^) R_est, P_est + dP], board frame (the module's convention)."""
    dP = T_true[:3, 3] - T_est[:3, 3]
    w = se3.R_to_rotvec(T_true[:3, :3] @ T_est[:3, :3].T)
    return np.concatenate([dP, w])


@pytest.mark.parametrize("distorted", [False, True])
def test_covariance_matches_monte_carlo_in_the_board_aligned_convention(camera, cam_dist, board, distorted):
    cam = cam_dist if distorted else camera
    rng = np.random.default_rng(21)
    T = _view(board, 0.4, 0.6, 0.25, 30, 120, 20)
    T_true = se3.inv(T)
    ids = np.arange(len(board.corners_board()), dtype=np.int32)
    p = _truth_px(cam, board, T, ids)
    sigma = 0.05
    errs, covs = [], []
    for _ in range(600):
        pe = estimate_pose(Detection(ids, p + rng.normal(0, sigma, p.shape)), cam, board)
        errs.append(_twist_error(pe.T_board_camera, T_true))
        covs.append(pe.cov)
    E = np.array(errs)
    C_emp = np.cov(E.T)
    C_pred = np.mean(covs, axis=0)
    # Each standard deviation within 30 %...
    ratio = np.sqrt(np.diag(C_emp) / np.diag(C_pred))
    assert np.all((ratio > 0.7) & (ratio < 1.3)), ratio
    # ...and the whole matrix, correlations and frame included: whitened, the errors are ~I.
    L = np.linalg.cholesky(np.linalg.inv(C_pred))
    eig = np.linalg.eigvalsh(np.cov((E @ L).T))
    assert np.all((eig > 0.7) & (eig < 1.3)), eig
    # The same errors in another plausible convention (camera-frame twist) do not fit: the
    # test discriminates the convention.
    R = T_true[:3, :3]
    Ad = np.block([[R.T, np.zeros((3, 3))], [np.zeros((3, 3)), R.T]])
    eig_wrong = np.linalg.eigvalsh(np.cov((E @ Ad.T @ L).T))
    assert eig_wrong.max() > 2.0 or eig_wrong.min() < 0.5


def test_covariance_scales_with_residuals(camera, board):
    rng = np.random.default_rng(8)
    T = _view(board, 0.5, 0.5, 0.25, 20, 45)
    ids = np.arange(len(board.corners_board()), dtype=np.int32)
    p = _truth_px(camera, board, T, ids)
    noise = rng.normal(0, 1.0, p.shape)
    a = estimate_pose(Detection(ids, p + 0.01 * noise), camera, board)
    b = estimate_pose(Detection(ids, p + 0.04 * noise), camera, board)
    assert np.allclose(b.cov, 16 * a.cov, rtol=0.02)
    assert b.rms_px == pytest.approx(4 * a.rms_px, rel=0.02)


@pytest.mark.parametrize("distorted", [False, True])
def test_covariance_consistent_with_errors_on_rendered_images(camera, cam_dist, board, distorted):
    """On rendered images (detection, refinement and all) the reported covariance explains the
    actual pose errors: the mean squared Mahalanobis distance over 8 views is ~6 (measured 7.0
    and 4.7); an over- or under-confident covariance would be off by a large factor."""
    cam = cam_dist if distorted else camera
    rng = np.random.default_rng(11)
    views = VIEWS + [(0.5, 0.5, 0.22, 15, 10, 0), (0.5, 0.5, 0.2, 0, 0, 0), (0.5, 0.5, 0.3, 5, 0, 0),
                     (0.4, 0.5, 0.25, 10, 90, 45)]
    d2 = []
    for v in views:
        T = _view(board, *v)
        obs = observe(render_board(cam, board, T, rng=rng), cam, board, 0)
        assert isinstance(obs, Observation)
        e = _twist_error(obs.T_board_camera, se3.inv(T))
        d2.append(float(e @ np.linalg.solve(obs.cov, e)))
    assert 2.0 < np.mean(d2) < 14.0, d2


def test_window_gradients_equal_the_whole_images_inside_it():
    """The refinement differentiates only its windows: the same Sobel values as the whole image's
    cv2.spatialGradient at every window pixel inside the image, also for windows that cross the
    image's edges or are centred off it."""
    from calib.observations import _window_gradients

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (5, 5), 1.5)
    gx_full, gy_full = cv2.spatialGradient(img)
    half = 9
    off = np.arange(-half, half + 1, dtype=np.float32)
    ox, oy = np.meshgrid(off, off)
    disk = (ox * ox + oy * oy) <= half * half
    ox, oy = ox[disk], oy[disk]
    c = np.array([[80, 60], [2, 3], [159, 119], [0, 119], [-4, 50], [163, 70]], dtype=np.int64)
    Gx, Gy = _window_gradients(img, c, half, ox, oy)
    px = c[:, 0:1] + ox.astype(np.int64)[None, :]
    py = c[:, 1:2] + oy.astype(np.int64)[None, :]
    inside = (px >= 1) & (px < 159) & (py >= 1) & (py < 119)
    assert inside.sum() > 0.3 * inside.size  # (edge windows are mostly outside)
    assert np.array_equal(Gx[inside], gx_full[py[inside], px[inside]].astype(np.float32))
    assert np.array_equal(Gy[inside], gy_full[py[inside], px[inside]].astype(np.float32))
