"""calib.projection and calib.reprojection: OpenCV-exact projection, analytic Jacobians against
finite differences, recovery of a simulated world's truth, the noise levels it estimates."""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import pytest

from calib.errors import CalibrationError
from calib.handeye import shah
from calib.identify import identify, select_identifiable
from calib.model import KinematicModel
from calib.precondition import Measurements, weighted
from calib.projection import camera_theta, project
from calib.reprojection import (
    Corners,
    IntrinsicsPrior,
    ReprojectionOptions,
    _Problem,
    _State,
    identify_reprojection,
    pooled_pixel_sigma,
)
from mocks.corners import simulate_shots
from mocks.world import SimWorld


@pytest.mark.parametrize("nd", [4, 5, 8, 12, 14])
def test_projection_matches_opencv_values_and_jacobians(nd):
    rng = np.random.default_rng(nd)
    th = np.r_[1600.0, 1610.0, 960.0, 540.0, rng.normal(0, 0.05, nd)]
    if nd == 14:
        th[-2:] = 0.0
    X = np.c_[rng.uniform(-0.1, 0.1, (40, 2)), rng.uniform(0.15, 0.3, 40)]
    K = np.array([[th[0], 0, th[2]], [0, th[1], th[3]], [0, 0, 1]])
    uv, J = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, th[4:])
    J = J.reshape(40, 2, -1)
    p = project(th, X, jac_point=True, jac_theta=True)
    m = min(nd, 12)
    assert np.abs(p.uv - uv.reshape(-1, 2)).max() < 1e-9
    assert np.abs(p.d_uv_d_Xc - J[:, :, 3:6]).max() < 1e-8 * np.abs(J[:, :, 3:6]).max()
    assert np.abs(p.d_uv_d_theta[:, :, :4] - J[:, :, 6:10]).max() < 1e-9
    assert np.abs(p.d_uv_d_theta[:, :, 4:4 + m] - J[:, :, 10:10 + m]).max() < 1e-9


def test_projection_refuses_tilt_and_points_behind():
    from calib.camera import CameraModel

    cam = CameraModel(640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.r_[np.zeros(12), 0.01, 0.0])
    with pytest.raises(CalibrationError, match="tilted"):
        camera_theta(cam)
    with pytest.raises(CalibrationError, match="behind"):
        project(np.r_[500.0, 500, 320, 240, np.zeros(5)], np.array([[0.0, 0.0, -1.0]]))


@cache
def _world(robot: str, seed: int, n: int, n_ver: int = 20, sigma_px: float = 0.0033, encoder: bool = True):
    w = SimWorld.create(robot, seed)
    model = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
    rng = np.random.default_rng([seed, 99])
    shots = simulate_shots(w, w.views(n + n_ver, rng), rng, sigma_px=sigma_px, encoder_noise=encoder)
    return w, model, shots[:n], shots[n:]


def _meas(w, shots, pose_cov=False):
    return Measurements(
        np.stack([s.T_pnp for s in shots]), cov=np.stack([s.cov for s in shots]) if pose_cov else None,
        corners=tuple((s.ids, s.px) for s in shots), camera=w.camera, board_points=w.board.corners_board(),
    )


def _setup(robot="ur5e", seed=0, n=15, **kw):
    w, model, ident, ver = _world(robot, seed, n, **kw)
    q = np.stack([s.q for s in ident])
    meas = _meas(w, ident, pose_cov=True)
    he = shah(model.fk_base_flange(q), meas.T_board_camera)
    return w, model, ident, ver, q, meas, he


def _held_out(model, res_x, he, ver, at_true_q=True):
    qv = np.stack([s.q_true if at_true_q else s.q for s in ver])
    Tv = np.stack([s.T_true for s in ver])
    Tp = model.predict(qv, res_x, he.T_board_base, he.T_flange_camera)
    return float(np.mean(np.linalg.norm(Tp[:, :3, 3] - Tv[:, :3, 3], axis=1)))


def _residual_vector(pb: _Problem, z, sig_px, sig_q, base: _State):
    k, p = pb.k, pb.p
    x = base.x.copy()
    x[pb.cols] += z[:k]
    th = base.theta.copy()
    th[pb.refine] += z[k:k + p]
    dq = base.dq + z[k + p:].reshape(base.dq.shape)
    ev = pb.evaluate(_State(x, th, dq), sig_px, sig_q, False)
    dth = (th[pb.refine] - pb.theta0[pb.refine]) / pb.prior_std
    return np.r_[ev.res.ravel(), dq.ravel() / sig_q, dth]


def test_normal_equation_blocks_match_finite_differences():
    """The structured (Schur-ready) blocks equal J^T J and J^T r of the finite-difference Jacobian
    of the full whitened residual vector (pixels, encoder prior, intrinsics prior)."""
    w, model, _ident, _ver, q, meas, he = _setup(n=5)
    sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
    cols = list(sel.kept)[:12]
    c = Corners.from_measurements(meas)
    theta0 = camera_theta(w.camera)
    refine = np.array([0, 2, 4, 6])  # fx, cx, k1, p1
    pb = _Problem(model, q, c, he.T_board_base, he.T_flange_camera, cols, theta0, refine,
                  np.array([10.0, 3.0, 0.01, 0.001]), True)
    rng = np.random.default_rng(3)
    x = model.zeros()
    x[cols] = rng.normal(0, 1e-4, len(cols))
    th = theta0.copy()
    th[refine] += [2.0, 1.0, 0.002, 1e-4]
    s = _State(x, th, rng.normal(0, 1e-5, (q.shape[0], model.n)))
    sig_px, sig_q = 0.01, 2e-5
    ev = pb.evaluate(s, sig_px, sig_q, True)
    nz = pb.k + pb.p + q.shape[0] * model.n
    r0 = _residual_vector(pb, np.zeros(nz), sig_px, sig_q, s)
    steps = np.r_[np.full(pb.k, 1e-7), [1e-4, 1e-4, 1e-7, 1e-8], np.full(nz - pb.k - pb.p, 1e-8)]
    Jfd = np.empty((r0.size, nz))
    for j in range(nz):
        e = np.zeros(nz)
        e[j] = steps[j]
        Jfd[:, j] = (_residual_vector(pb, e, sig_px, sig_q, s) - _residual_vector(pb, -e, sig_px, sig_q, s)) / (2 * steps[j])
    A = Jfd.T @ Jfd
    g = Jfd.T @ r0
    m = pb.k + pb.p
    scale = np.sqrt(np.outer(np.diag(A), np.diag(A)))
    assert np.abs((ev.Ayy - A[:m, :m]) / scale[:m, :m]).max() < 1e-5
    assert np.allclose(ev.gy, g[:m], rtol=1e-5, atol=1e-6 * np.abs(g[:m]).max())
    n = model.n
    for i in range(q.shape[0]):
        sl = slice(m + i * n, m + (i + 1) * n)
        assert np.abs((ev.Aqq[i] - A[sl, sl]) / scale[sl, sl]).max() < 1e-5
        assert np.abs((ev.Ayq[i] - A[:m, sl]) / scale[:m, sl]).max() < 1e-5
        assert np.allclose(ev.gq[i], g[sl], rtol=1e-5, atol=1e-6 * np.abs(g[sl]).max())
    assert ev.cost == pytest.approx(float(r0 @ r0), rel=1e-12)


def test_noise_free_data_recovers_the_truth_exactly():
    _w, model, _ident, ver, q, meas, he = _setup(seed=1, n=12, sigma_px=0.0, encoder=False)
    r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera,
                              options=ReprojectionOptions(pixel_sigma_px=1e-3, encoder_sigma_rad=0.0))
    assert r.success, r.message
    assert r.rms_px < 1e-7
    assert _held_out(model, r.x, he, ver) < 1e-9


def test_estimates_the_simulated_noise_levels_and_beats_the_pose_modes():
    """Pixel noise 0.0033 px and encoder noise 1e-5 rad come back as variance components; the
    held-out model error (at the true joint values, against the truth) is no worse than the
    weighted mode's on the same shots, over three worlds."""
    errs = {"weighted": [], "reprojection": []}
    for seed in (0, 2, 3):
        _w, model, _ident, ver, q, meas, he = _setup(seed=seed, n=20)
        sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
        r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera, params=sel)
        assert r.success, r.message
        assert r.pixel_sigma_px == pytest.approx(0.0033, rel=0.1)
        assert r.encoder_sigma_rad == pytest.approx(1e-5, rel=0.35)
        assert r.sigma2 == pytest.approx(1.0, rel=0.02)
        assert set(r.estimated) == {"pixel_sigma_px", "encoder_sigma_rad"}
        # weighted with the true encoder noise added to the PnP covariances (its best case)
        offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
        _, Jq = model.jacobian(q, None, he.T_board_base, he.T_flange_camera, cols=offsets)
        mw = Measurements(meas.T_board_camera, meas.cov + 1e-10 * Jq @ np.swapaxes(Jq, 1, 2))
        rw = identify(model, q, mw, he.T_board_base, he.T_flange_camera, preconditioner=weighted(), params=sel)
        errs["weighted"].append(_held_out(model, rw.x, he, ver))
        errs["reprojection"].append(_held_out(model, r.x, he, ver))
    assert np.mean(errs["reprojection"]) <= 1.05 * np.mean(errs["weighted"]), errs


def test_stated_uncertainty_covers_the_error():
    """Parameter covariance -> predicted camera position error at held-out joint values; the
    achieved RMS error is within a factor 2 of it (the benchmark checks [0.8, 1.25] on 30 seeds)."""
    ach, pred = [], []
    for seed in (0, 2):
        _w, model, _ident, ver, q, meas, he = _setup(seed=seed, n=20)
        r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera)
        qv = np.stack([s.q_true for s in ver])
        Tp, J = model.jacobian(qv, r.x, he.T_board_base, he.T_flange_camera, cols=list(r.params))
        C = J @ r.covariance @ np.swapaxes(J, 1, 2)
        ach.append(np.sum((Tp[:, :3, 3] - np.stack([s.T_true for s in ver])[:, :3, 3]) ** 2, axis=1))
        pred.append(np.trace(C[:, :3, :3], axis1=1, axis2=2))
    ratio = np.sqrt(np.mean(np.concatenate(ach)) / np.mean(np.concatenate(pred)))
    assert 0.5 < ratio < 2.0, ratio


def test_given_noise_levels_are_used_and_exact_readings_skip_the_joint_unknowns():
    _w, model, _ident, _ver, q, meas, he = _setup(n=12)
    r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera,
                              options=ReprojectionOptions(pixel_sigma_px=0.005, encoder_sigma_rad=0.0))
    assert r.success and r.estimated == () and r.encoder_sigma_rad == 0.0 and r.dq.shape == (12, 0)
    assert r.pixel_sigma_px == 0.005
    # exact readings are wrong here (the simulator's encoders are noisy): sigma2 far above 1
    assert r.sigma2 > 10


def test_pooled_pixel_sigma_from_the_pnp_residuals():
    _w, _model, _ident, _ver, _q, meas, _he = _setup(n=15)
    assert pooled_pixel_sigma(meas) == pytest.approx(0.0033, rel=0.1)


def test_refuses_pose_only_measurements_and_bad_weights():
    _w, model, _ident, _ver, q, meas, he = _setup(n=8)
    with pytest.raises(CalibrationError, match="corners"):
        identify_reprojection(model, q, Measurements(meas.T_board_camera), he.T_board_base, he.T_flange_camera)
    with pytest.raises(CalibrationError, match="corner_weights"):
        identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera, corner_weights=np.ones(3))
    with pytest.raises(CalibrationError, match="std"):
        IntrinsicsPrior(("fx",), (0.0,))
