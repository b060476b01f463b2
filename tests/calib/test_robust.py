"""calib.robust and calib.variance: one bad shot or a few mis-detected corners among 20 shots do
not move the model by more than its stated uncertainty; measured-pose noise levels come back from
the residuals."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import CalibrationError
from calib.identify import identify, select_identifiable
from calib.precondition import Measurements, standard, weighted
from calib.reprojection import identify_reprojection
from calib.robust import RobustOptions, robust_identify, robust_reprojection
from calib.variance import identify_variance_components
from tests.calib.calib_synth import make_problem, mean_pose_error
from tests.calib.test_reprojection import _setup


def _shift_in_sigma(model, x_new, x_ref, cov, cols, T0bb, T0fc, q_views):
    """Largest change of the predicted camera position over the views, in units of the stated
    1-sigma position uncertainty of the reference fit at each view."""
    T_ref, J = model.jacobian(q_views, x_ref, T0bb, T0fc, cols=cols)
    T_new = model.predict(q_views, x_new, T0bb, T0fc)
    C = J @ cov @ np.swapaxes(J, 1, 2)
    dp = np.linalg.norm(T_new[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    return float(np.max(dp / np.sqrt(np.trace(C[:, :3, :3], axis1=1, axis2=2))))


@pytest.fixture(scope="module")
def clean():
    w, model, _ident, ver, q, meas, he = _setup(seed=0, n=20)
    sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
    ref = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera, params=sel)
    qv = np.stack([s.q_true for s in ver])
    return w, model, q, meas, he, list(sel.kept), ref, qv


def test_wrong_joint_reading_is_rejected_and_does_not_move_the_model(clean):
    _w, model, q, meas, he, cols, ref, qv = clean
    qb = q.copy()
    qb[7, 2] += 0.01  # the elbow reading of shot 7 is 10 mrad off
    plain = identify_reprojection(model, qb, meas, he.T_board_base, he.T_flange_camera, params=cols)
    rob = robust_reprojection(model, qb, meas, he.T_board_base, he.T_flange_camera, params=cols)
    args = (ref.x, ref.covariance, list(ref.params), he.T_board_base, he.T_flange_camera, qv)
    assert _shift_in_sigma(model, plain.x, *args) > 10  # the bad shot matters without the robust loss
    assert _shift_in_sigma(model, rob.result.x, *args) < 1.0
    assert rob.rejected_shots == (7,)
    assert "elbow_joint" in rob.rejections[0].reason and "inconsistent" in rob.rejections[0].reason
    assert 7 not in rob.kept and len(rob.kept) == 19


def test_mis_detected_corners_are_rejected_one_by_one(clean):
    _w, model, q, meas, he, cols, ref, qv = clean
    cs = list(meas.corners)
    ids, px = cs[4]
    px = px.copy()
    px[:8] = px[1:9]  # eight corners of shot 4 carry their neighbour's pixels (wrong ids)
    cs[4] = (ids, px)
    mb = Measurements(meas.T_board_camera, corners=tuple(cs), camera=meas.camera, board_points=meas.board_points)
    plain = identify_reprojection(model, q, mb, he.T_board_base, he.T_flange_camera, params=cols)
    rob = robust_reprojection(model, q, mb, he.T_board_base, he.T_flange_camera, params=cols)
    args = (ref.x, ref.covariance, list(ref.params), he.T_board_base, he.T_flange_camera, qv)
    assert _shift_in_sigma(model, plain.x, *args) > 10
    assert _shift_in_sigma(model, rob.result.x, *args) < 1.0
    assert rob.rejected_shots == ()
    assert sorted(r.corner for r in rob.rejections) == sorted(int(i) for i in ids[:8])
    assert all(r.shot == 4 and "mis-detected" in r.reason for r in rob.rejections)


def test_clean_data_rejects_nothing_and_keeps_the_fit(clean):
    _w, model, q, meas, he, cols, ref, qv = clean
    rob = robust_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera, params=cols)
    assert rob.rejections == ()
    args = (ref.x, ref.covariance, list(ref.params), he.T_board_base, he.T_flange_camera, qv)
    assert _shift_in_sigma(model, rob.result.x, *args) < 0.2


def test_pose_mode_rejects_a_wrong_joint_reading(clean):
    _w, model, q, meas, he, cols, _ref, qv = clean
    offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
    _, Jq = model.jacobian(q, None, he.T_board_base, he.T_flange_camera, cols=offsets)
    mw = Measurements(meas.T_board_camera, cov=meas.cov + 1e-10 * Jq @ np.swapaxes(Jq, 1, 2))
    base = identify(model, q, mw, he.T_board_base, he.T_flange_camera, preconditioner=weighted(), params=cols)
    cov = base.corr * np.outer(base.std[cols], base.std[cols])
    qb = q.copy()
    qb[11, 1] -= 0.005
    rob = robust_identify(model, qb, mw, he.T_board_base, he.T_flange_camera, preconditioner=weighted(), params=cols)
    assert rob.rejected_shots == (11,)
    assert "shoulder_lift_joint" in rob.rejections[0].reason
    args = (base.x, cov, cols, he.T_board_base, he.T_flange_camera, qv)
    assert _shift_in_sigma(model, rob.result.x, *args) < 1.0


@pytest.mark.parametrize("seed", [2, 19])
def test_pose_modes_reject_no_clean_shot_whatever_the_fit_metric(seed):
    """15 clean shots, 30 parameters: the fit absorbs a third of every shot's pose rows, and a
    standard fit tested in the PnP + encoder metric leaves the shots it over-trusts larger
    residuals; the test whitens each residual by its covariance after the fit, so nothing is
    rejected (these seeds lost a clean shot each when the residuals were taken as chi^2_6)."""
    _w, model, _ident, _ver, q, meas, he = _setup(seed=seed, n=15)
    cols = list(select_identifiable(model, q, he.T_board_base, he.T_flange_camera).kept)
    offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
    _, Jq = model.jacobian(q, None, he.T_board_base, he.T_flange_camera, cols=offsets)
    mw = Measurements(meas.T_board_camera, cov=meas.cov + 1e-10 * Jq @ np.swapaxes(Jq, 1, 2))
    for pre, mm in ((standard(), meas), (weighted(), mw)):
        rob = robust_identify(model, q, mm, he.T_board_base, he.T_flange_camera, preconditioner=pre, params=cols,
                              test_cov=mw.cov)
        assert rob.rejections == (), (pre.name, [r.reason for r in rob.rejections])


def test_robust_options_are_checked():
    with pytest.raises(CalibrationError, match="loss"):
        RobustOptions(loss="l1")
    o = RobustOptions(loss="cauchy")
    w = o.weights(np.array([0.0, 1.0, 100.0]), 2)
    assert w[0] == 1.0 and w[2] < 1e-3


@pytest.mark.parametrize("noise", [(20e-6, 50e-6, 1e-5), (5e-6, 200e-6, 3e-5)])
def test_variance_components_recover_the_noise_and_beat_the_fixed_lever(noise):
    pn, rn, en = noise
    est, err_fixed, err_vce = [], [], []
    for seed in (1, 2, 4):
        p = make_problem("ur5e", 40, seed, enc_noise=en, pos_noise=pn, rot_noise=rn)
        m = Measurements(p.T_meas)
        r, pn_est, _ = identify_variance_components(p.model, p.q, m, p.T_board_base, p.T_flange_camera)
        assert r.success and pn_est.fallback == ""
        est.append((pn_est.sigma_position_m, pn_est.sigma_rotation_rad, pn_est.sigma_encoder_rad))
        r0 = identify(p.model, p.q, m, p.T_board_base, p.T_flange_camera)
        Tt = p.truth(p.q_test)
        err_fixed.append(mean_pose_error(p.model.predict(p.q_test, r0.x, p.T_board_base, p.T_flange_camera), Tt))
        err_vce.append(mean_pose_error(p.model.predict(p.q_test, r.x, p.T_board_base, p.T_flange_camera), Tt))
    est = np.mean(est, axis=0)
    assert est[0] == pytest.approx(pn, rel=0.2)
    assert est[1] == pytest.approx(rn, rel=0.2)
    assert est[2] == pytest.approx(en, rel=0.5)
    assert np.mean(err_vce, axis=0)[0] <= np.mean(err_fixed, axis=0)[0]
    assert np.mean(err_vce, axis=0)[1] <= np.mean(err_fixed, axis=0)[1]


def test_variance_components_fall_back_to_the_fixed_lever_and_say_why():
    p = make_problem("ur5e", 6, 0, pos_noise=1e-5, rot_noise=1e-5)
    r, noise, _ = identify_variance_components(p.model, p.q, Measurements(p.T_meas), p.T_board_base,
                                               p.T_flange_camera)
    assert r.success
    assert "degrees of freedom" in noise.fallback
    assert "fall-back" in noise.describe() and "0.8 m" in noise.describe()


def test_variance_components_with_a_robust_loss():
    p = make_problem("ur5e", 30, 3, enc_noise=1e-5, pos_noise=20e-6, rot_noise=50e-6)
    q = p.q.copy()
    q[5, 3] += 0.003
    m = Measurements(p.T_meas)

    def solve(qq, mm, w, params):
        r, _, pre = identify_variance_components(p.model, qq, mm, p.T_board_base, p.T_flange_camera, params=params,
                                                 shot_weights=w)
        return r, pre

    rob = robust_identify(p.model, q, m, p.T_board_base, p.T_flange_camera, preconditioner=weighted(), solve=solve)
    assert rob.rejected_shots == (5,)
    assert "wrist_1_joint" in rob.rejections[0].reason


def test_fast_encoder_sigma_matches_the_bisection():
    """calib.variance.encoder_sigma_unit_variance: the station's unit-variance encoder noise in a
    few solves, the same value as station.calibrate.estimate_encoder_sigma's bisection."""
    from calib.variance import encoder_sigma_unit_variance
    from station.calibrate import estimate_encoder_sigma

    _w, model, _ident, _ver, q, meas, he = _setup(seed=0, n=20)
    sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
    slow = estimate_encoder_sigma(model, q, meas, he.T_board_base, he.T_flange_camera, weighted(), sel)
    fast, res = encoder_sigma_unit_variance(model, q, meas, he.T_board_base, he.T_flange_camera, weighted(), sel)
    assert fast == pytest.approx(slow, rel=0.01) and 3e-6 < fast < 3e-5
    assert res.sigma2 == pytest.approx(1.0, abs=2e-3)  # the defining equation holds to rtol (1e-3)


def test_fast_encoder_sigma_fit_is_the_strict_fit_at_that_sigma():
    """The estimate's returned fit (linearised root, statistical stopping rule) is the fully
    converged weighted fit at the returned sigma to within 1e-3 of each parameter's std; with exact
    joint readings the PnP covariances explain the residuals and the estimate is 0."""
    from calib.variance import encoder_sigma_unit_variance
    from station.calibrate import encoder_covariance, with_encoder_noise

    _w, model, _ident, _ver, q, meas, he = _setup(seed=1, n=20)
    Tbb, Tfc = he.T_board_base, he.T_flange_camera
    sel = select_identifiable(model, q, Tbb, Tfc)
    s, res = encoder_sigma_unit_variance(model, q, meas, Tbb, Tfc, weighted(), sel)
    strict = identify(model, q, with_encoder_noise(meas, encoder_covariance(model, q, Tbb, Tfc), s), Tbb, Tfc,
                      preconditioner=weighted(), params=sel)
    assert res.success and strict.success and s > 0
    p = list(strict.params)
    assert np.max(np.abs(res.x[p] - strict.x[p]) / strict.std[p]) < 1e-3
    assert res.sigma2 == pytest.approx(strict.sigma2, rel=1e-4)

    _w, model, _ident, _ver, q, meas, he = _setup(seed=1, n=20, encoder=False)
    sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
    s0, r0 = encoder_sigma_unit_variance(model, q, meas, he.T_board_base, he.T_flange_camera, weighted(), sel)
    assert s0 == 0.0 and r0.success and r0.sigma2 <= 1.0
