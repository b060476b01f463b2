"""calib.se3 against scipy's matrix exponential and logarithm and against pinocchio, including tiny
and large angles, the series threshold, gimbal lock and non-rigid inputs."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import expm

from calib import se3


def _hat(xi):
    H = np.zeros((4, 4))
    H[:3, :3] = se3.skew(xi[3:])
    H[:3, 3] = xi[:3]
    return H


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 1e-3, 9e-3, 1.1e-2, 0.3, 2.0, 3.1])
def test_exp_log_round_trip_and_match_expm(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        xi = np.r_[rng.normal(0, 0.2, 3), axis * angle]
        T = se3.exp6(xi)
        assert np.allclose(T, expm(_hat(xi)), rtol=0, atol=1e-15 + 1e-15 * np.abs(T).max())
        back = se3.log6(T)
        assert np.allclose(back, xi, rtol=0, atol=1e-14), (angle, back - xi)
        assert se3.is_rigid(T)


def test_rotvec_round_trip_near_pi_and_tiny():
    for th in (1e-10, 1e-6, np.pi - 1e-6, np.pi - 1e-3):
        w = np.array([0.3, -0.5, 0.81])
        w = w / np.linalg.norm(w) * th
        assert np.allclose(se3.R_to_rotvec(se3.rotvec_to_R(w)), w, atol=1e-12 * max(1.0, th) + 1e-9 * (th > 3))


def test_inverse_and_mrp():
    rng = np.random.default_rng(0)
    T = se3.exp6(rng.normal(size=6))
    assert np.allclose(se3.inv(T) @ T, np.eye(4), atol=1e-14)
    w = np.array([0.2, -0.1, 0.4])
    th = np.linalg.norm(w)
    assert np.allclose(se3.R_to_mrp(se3.rotvec_to_R(w)), w / th * np.tan(th / 4), atol=1e-15)
    assert np.isclose(se3.rotation_angle(se3.rotvec_to_R(w)), th, atol=1e-15)


# -- the one home of the conversions, against pinocchio ------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.029, 0.0301, 0.5, 3.0])
def test_exp6_single_and_batched_match_pinocchio_around_the_series_threshold(angle):
    rng = np.random.default_rng(int(angle * 1e4) + 3)
    xis = []
    for _ in range(4):
        axis = rng.normal(size=3)
        xis.append(np.r_[rng.normal(0, 0.3, 3), axis / np.linalg.norm(axis) * angle])
    xis = np.array(xis)
    E = se3.exp6_batch(xis)
    for xi, Eb in zip(xis, E, strict=True):
        ref = pin.exp6(pin.Motion(xi)).homogeneous  # pinocchio's Motion is (linear, angular) too
        assert np.abs(se3.exp6(xi) - ref).max() < 1e-15
        assert np.abs(Eb - ref).max() < 1e-15
        assert np.abs(se3.rotvec_to_R(xi[3:]) - pin.exp3(xi[3:])).max() < 1e-15
        assert np.abs(se3.R_to_rotvec(ref[:3, :3]) - pin.log3(ref[:3, :3])).max() < 1e-12


def test_skew_single_and_batched_match_pinocchio():
    w = np.random.default_rng(4).normal(size=(5, 3))
    S = se3.skew(w)
    assert S.shape == (5, 3, 3)
    for wi, Si in zip(w, S, strict=True):
        assert np.array_equal(Si, pin.skew(wi)) and np.array_equal(se3.skew(wi), Si)


def test_rpy_matches_pinocchio_and_reconstructs_at_gimbal_lock():
    rng = np.random.default_rng(5)
    for _ in range(50):
        rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = se3.rpy_to_R(rpy)
        assert np.abs(R - pin.rpy.rpyToMatrix(*rpy)).max() < 1e-15
        assert np.allclose(se3.R_to_rpy(R), pin.rpy.matrixToRpy(R), atol=1e-12)
    # at and near gimbal lock the angles are not unique; the rotation they give back must be
    for pitch in (np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2 + 1e-7):
        R = pin.rpy.rpyToMatrix(0.4, pitch, -1.1)
        r, p, y = se3.R_to_rpy(R)
        assert abs(p) <= np.pi / 2
        assert np.abs(se3.rpy_to_R((r, p, y)) - R).max() < 1e-15


def test_rigidity_defect_is_the_one_check():
    T = se3.exp6([0.1, -0.2, 0.3, 0.4, 0.5, -0.6])
    assert se3.rigidity_defect(T) < 1e-15 and se3.is_rigid(T)
    bad = np.stack([T, T, T, T])
    bad[1, :3, :3] *= 1.001  # not orthonormal
    bad[2, :3, 0] *= -1  # a reflection
    bad[3, 3, 0] = 1e-3  # not an affine last row
    d = se3.rigidity_defect(bad)
    assert d[0] < 1e-15 and np.all(d[1:] > 1e-4)
    nan = T.copy()
    nan[0, 3] = np.nan
    assert se3.rigidity_defect(nan) == np.inf and not se3.is_rigid(nan)
    assert not se3.is_rigid(T[:3])
