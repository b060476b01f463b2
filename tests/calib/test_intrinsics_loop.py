"""Intrinsics in the loop (reprojection mode with IntrinsicsPrior): recovery from perturbed
intrinsics, and the identifiability analysis that names the redundancies and fixes what the shots
cannot determine."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import CameraModel
from calib.handeye import shah
from calib.observations import Detection, estimate_pose
from calib.precondition import Measurements
from calib.projection import camera_theta
from calib.reprojection import IntrinsicsPrior, ReprojectionOptions, identify_reprojection
from tests.calib.test_reprojection import _held_out, _setup

NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def _perturbed(cam: CameraModel) -> CameraModel:
    K = cam.K.copy()
    K[0, 0] *= 1.01  # 1 % focal length
    K[1, 1] *= 1.01
    K[0, 2] += 3.0  # 3 px principal point
    K[1, 2] -= 3.0
    return CameraModel(cam.width, cam.height, K, cam.dist)


def _with_camera(w, ident, meas, cam):
    T = np.stack([estimate_pose(Detection(s.ids.astype(np.int32), s.px), cam, w.board).T_board_camera for s in ident])
    return Measurements(T, corners=meas.corners, camera=cam, board_points=meas.board_points)


def _prior(cam, std_pp=10.0):
    return IntrinsicsPrior(NAMES, (0.02 * cam.fx, 0.02 * cam.K[1, 1], std_pp, std_pp, 0.05, 0.05, 0.005, 0.005, 0.05))


def test_refined_intrinsics_match_the_true_intrinsics_accuracy():
    """From intrinsics off by 1 % focal and 3 px principal point, the held-out errors come within
    20 % of those with the true intrinsics (the issue's target), over three worlds."""
    e_true, e_bad, e_ref, th_err = [], [], [], []
    for seed in (0, 2, 3):
        w, model, ident, ver, q, meas, he = _setup(seed=seed, n=20)
        bad = _perturbed(w.camera)
        mb = _with_camera(w, ident, meas, bad)
        heb = shah(model.fk_base_flange(q), mb.T_board_camera)
        r_true = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera)
        r_bad = identify_reprojection(model, q, mb, heb.T_board_base, heb.T_flange_camera)
        r_ref = identify_reprojection(model, q, mb, heb.T_board_base, heb.T_flange_camera,
                                      options=ReprojectionOptions(intrinsics=_prior(bad)))
        assert r_ref.success, r_ref.message
        assert r_ref.intrinsics_names == NAMES
        e_true.append(_held_out(model, r_true.x, he, ver, at_true_q=False))
        e_bad.append(_held_out(model, r_bad.x, heb, ver, at_true_q=False))
        e_ref.append(_held_out(model, r_ref.x, heb, ver, at_true_q=False))
        err = camera_theta(r_ref.camera)[:4] - camera_theta(w.camera)[:4]
        th_err.append(np.abs(err) / r_ref.intrinsics_std[:4])
    assert np.mean(e_bad) > 50 * np.mean(e_true)  # the wrong intrinsics matter (mm against µm)
    assert np.mean(e_ref) <= 1.2 * np.mean(e_true), (e_ref, e_true)
    assert np.max(th_err) < 4.0  # fx fy cx cy within 4 of their stated sigma


def test_analysis_names_the_principal_point_against_mount_rotation():
    w, model, _ident, _ver, q, meas, he = _setup(seed=0, n=20)
    r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera,
                              options=ReprojectionOptions(intrinsics=_prior(w.camera)))
    ia = r.intrinsics_identifiability
    by = {e.name: e for e in ia.entries}
    assert by["cx"].sine < 0.1 and any(n.startswith("camera.r") for n in by["cx"].related)
    assert "principal point against the mount rotation" in by["cx"].reason
    assert by["cx"].status == "estimated" and by["cx"].data_std < 0.1  # separated by these shots
    assert ia.fixed == ()


def test_a_prior_tighter_than_the_data_fixes_the_parameter_and_says_why():
    w, model, _ident, _ver, q, meas, he = _setup(seed=0, n=12)
    prior = IntrinsicsPrior(("fx", "cx", "cy"), (30.0, 1e-4, 10.0))
    r = identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera,
                              options=ReprojectionOptions(intrinsics=prior))
    ia = r.intrinsics_identifiability
    assert ia.fixed == ("cx",)
    assert r.intrinsics_names == ("fx", "cy")
    assert "fixed at the given value" in {e.name: e for e in ia.entries}["cx"].reason
    assert r.camera.K[0, 2] == w.camera.K[0, 2]


def test_unknown_intrinsic_names_are_refused():
    from calib.errors import CalibrationError

    _w, model, _ident, _ver, q, meas, he = _setup(seed=0, n=8)
    with pytest.raises(CalibrationError, match="cannot refine"):
        identify_reprojection(model, q, meas, he.T_board_base, he.T_flange_camera,
                              options=ReprojectionOptions(intrinsics=IntrinsicsPrior(("k6",), (0.1,))))
