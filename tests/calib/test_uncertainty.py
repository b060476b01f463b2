"""calib.uncertainty: the stated 1-sigma camera-pose error holds on the simulator, a few seeds
here (6; 30 in tests/benchmarks/bench_uncertainty.py): achieved / predicted near 1 for the
reprojection mode (its own covariance) and for the standard delta (its estimator covariance under
the PnP + encoder noise model), on verification views the identification did not see."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import CalibrationError
from calib.identify import identify, select_identifiable
from calib.precondition import standard
from calib.reprojection import identify_reprojection
from calib.uncertainty import estimator_covariance, predict_pose_uncertainty, shot_noise_covariance
from tests.calib.test_reprojection import _setup


def _model_errors(model, x, he, ver):
    """Position (m) and rotation (rad) errors of the model at the TRUE joint values of ver."""
    from calib.se3 import R_to_rotvec

    q = np.stack([s.q_true for s in ver])
    T = model.predict(q, x, he.T_board_base, he.T_flange_camera)
    Tt = np.stack([s.T_true for s in ver])
    dp = np.linalg.norm(T[:, :3, 3] - Tt[:, :3, 3], axis=1)
    dr = np.array([np.linalg.norm(R_to_rotvec(T[i, :3, :3] @ Tt[i, :3, :3].T)) for i in range(len(ver))])
    return dp, dr


def test_achieved_over_predicted_is_near_one_for_reprojection_and_standard():
    acc = {m: {"ep": [], "sp": [], "er": [], "sr": []} for m in ("reprojection", "standard")}
    for seed in range(6):
        _w, model, _ident, ver, q, meas, he = _setup(seed=seed, n=20)
        sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
        cols = list(sel.kept)
        qv = np.stack([s.q_true for s in ver])
        rr = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera, params=sel)
        rs = identify(model, q, meas, he.T_board_base, he.T_flange_camera, preconditioner=standard(), params=cols)
        noise = shot_noise_covariance(model, q, rr.x, he.T_board_base, he.T_flange_camera, meas.cov, rr.encoder_sigma_rad)
        Cs = estimator_covariance(model, q, meas, rs.x, he.T_board_base, he.T_flange_camera, cols, standard(), noise)
        for name, x, C in (("reprojection", rr.x, rr.covariance), ("standard", rs.x, Cs)):
            u = predict_pose_uncertainty(model, qv, x, he.T_board_base, he.T_flange_camera, cols, C)
            dp, dr = _model_errors(model, x, he, ver)
            a = acc[name]
            a["ep"] += list(dp)
            a["er"] += list(dr)
            a["sp"] += list(u.model_position_m)
            a["sr"] += list(u.model_rotation_rad)
    for name, a in acc.items():
        # each view's error in units of its own predicted 1 sigma (E |e|^2 = sigma^2 when the stated
        # uncertainty holds), so views far from the identification's workspace do not dominate
        rp = float(np.sqrt(np.mean(np.square(np.array(a["ep"]) / np.array(a["sp"])))))
        rr_ = float(np.sqrt(np.mean(np.square(np.array(a["er"]) / np.array(a["sr"])))))
        # 6 seeds (one seed alone ranges 0.65-1.5): the benchmark's target (30 seeds) is [0.8, 1.25]
        assert 0.7 < rp < 1.4 and 0.7 < rr_ < 1.4, (name, rp, rr_)


def test_prediction_inputs_are_checked():
    _w, model, _ident, _ver, q, _meas, he = _setup(seed=0, n=20)
    cols = list(select_identifiable(model, q, he.T_board_base, he.T_flange_camera).kept)
    with pytest.raises(CalibrationError, match="covariance"):
        predict_pose_uncertainty(model, q, None, he.T_board_base, he.T_flange_camera, cols, np.eye(3))
    with pytest.raises(CalibrationError, match="encoder_sigma_rad"):
        predict_pose_uncertainty(model, q, None, he.T_board_base, he.T_flange_camera, cols, np.eye(len(cols)),
                                 encoder_sigma_rad=-1.0)
