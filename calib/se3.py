"""Rigid transforms as 4x4 float64 arrays: the one home of the station's geometric conversions.

Convention: ``T_a_b`` is the pose of frame b in frame a, so ``p_a = T_a_b @ p_b`` and
``T_a_c = T_a_b @ T_b_c``. Twists are 6-vectors ``(v, w)``: linear first (m), angular second (rad).
Roll-pitch-yaw is the URDF convention (fixed axes): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

Functions marked "batched" take a leading axis (..., or M) and are what the identification's hot
path uses; the single-transform forms are thin wrappers of them, so every exponential in the
package goes through one set of angle functions (``exp_coefficients``). Checked against pinocchio
(``tests/calib/test_se3.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

_I3 = np.eye(3)
_I3.setflags(write=False)

# row i: the 3x3 generator of rotations about axis i ([e_i]x), flattened
_SKEW_GEN = np.array([
    [0, 0, 0, 0, 0, -1, 0, 1, 0],
    [0, 0, 1, 0, 0, 0, -1, 0, 0],
    [0, -1, 0, 1, 0, 0, 0, 0, 0],
], dtype=np.float64)
_SKEW_GEN.setflags(write=False)


def make_T(R: ArrayLike, p: ArrayLike) -> F64:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation in metres."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(p, dtype=np.float64).reshape(3)
    return T


def inv(T: ArrayLike) -> F64:
    """Inverse of a (..., 4, 4) rigid transform (uses R^T, not a general inverse). Batched."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, p)
    out[..., 3, 3] = 1.0
    return out


def skew(w: ArrayLike) -> F64:
    """(..., 3) -> (..., 3, 3) cross-product matrices, so ``skew(a) @ b == cross(a, b)``. Batched
    (one small product: sum_i w_i [e_i]x)."""
    w = np.asarray(w, dtype=np.float64)
    return (w @ _SKEW_GEN).reshape((*w.shape[:-1], 3, 3))


# --------------------------------------------------------------------------------------------------
# Exponentials

_POW = np.arange(4.0)
_SERIES = np.array([
    [1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040],  # sin t / t
    [0.5, -1.0 / 24, 1.0 / 720, -1.0 / 40320],  # (1 - cos t) / t^2
    [1.0 / 6, -1.0 / 120, 1.0 / 5040, -1.0 / 362880],  # (t - sin t) / t^3
    [1.0 / 24, -1.0 / 720, 1.0 / 40320, -1.0 / 3628800],  # (t^2 + 2 cos t - 2) / (2 t^4)
    [1.0 / 120, -1.0 / 2520, 1.0 / 120960, -1.0 / 9979200],  # (2 t - 3 sin t + t cos t) / (2 t^5)
])
SERIES_BELOW_RAD = 0.03  # angles below this use the Taylor series (the closed forms cancel there)


def exp_coefficients(th: ArrayLike) -> F64:
    """Angle functions of the SO(3)/SE(3) exponentials and their Jacobians at angles th (M,) rad,
    accurate at any angle: a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3,
    d = (t^2 + 2 cos t - 2) / (2 t^4), e = (2 t - 3 sin t + t cos t) / (2 t^5).
    Taylor series (to t^6) below SERIES_BELOW_RAD, where the closed forms cancel; error ~1e-18
    there. Returns (5, M): rows a, b, c, d, e. Batched."""
    th = np.asarray(th, dtype=np.float64).reshape(-1)
    t2 = th * th
    # all five series at once: [1, t^2, t^4, t^6] @ coefficients (one small product, not 35 ufuncs)
    ser = (t2[:, None] ** _POW) @ _SERIES.T  # (M, 5)
    small = th < SERIES_BELOW_RAD
    if small.all():  # the usual case: error parameters are small rotations
        return np.ascontiguousarray(ser.T)
    sa, sb, sc, sd, se = ser.T
    t = np.where(small, 1.0, th)
    s_, c_ = np.sin(t), np.cos(t)
    a = np.where(small, sa, s_ / t)
    b = np.where(small, sb, (1.0 - c_) / t**2)
    c = np.where(small, sc, (t - s_) / t**3)
    d = np.where(small, sd, (t**2 + 2 * c_ - 2) / (2 * t**4))
    e = np.where(small, se, (2 * t - 3 * s_ + t * c_) / (2 * t**5))
    return np.stack([a, b, c, d, e])


def exp6_and_right_jacobian(xi: F64, with_jr: bool) -> tuple[F64, F64 | None]:
    """exp6 (M, 4, 4) and, if asked, the right Jacobians (M, 6, 6) of twists xi (M, 6). Batched.
    At xi == 0 everywhere the results are read-only broadcast identities (no arithmetic)."""
    if not xi.any():  # nominal (e.g. the first evaluation): identities, no arithmetic
        M = xi.shape[0]
        return np.broadcast_to(np.eye(4), (M, 4, 4)), (np.broadcast_to(np.eye(6), (M, 6, 6)) if with_jr else None)
    v, w = xi[:, :3], xi[:, 3:]
    th = np.sqrt((w * w).sum(axis=1))
    a, b, c, d, e = exp_coefficients(th)[:, :, None, None]
    W = skew(w)
    WW = W @ W
    T = np.zeros((xi.shape[0], 4, 4))
    T[:, :3, :3] = _I3 + a * W + b * WW
    T[:, :3, 3] = ((_I3 + b * W + c * WW) @ v[:, :, None])[:, :, 0]
    T[:, 3, 3] = 1.0
    if not with_jr:
        return T, None
    # Jr(xi) = Jl(-xi), Jl(v, w) = [[Jl3, Q], [0, Jl3]], Jl3 = I + b W + c W^2 and
    # Q(v, w) = V/2 + c (WV + VW + WVW) + d (WWV + VWW - 3 WVW) + e (WVWW + WWVW);
    # substituting (-v, -w) flips the sign of the odd terms.
    # W and V are skew, so VW = (WV)^T, VWW = -(WWV)^T and WWVW = (WVWW)^T: four products suffice.
    Vx = skew(v)
    WV = W @ Vx
    WVW = WV @ W
    WWV = W @ WV
    WVWW = WVW @ W

    def tr(X: F64) -> F64:
        return X.transpose(0, 2, 1)

    Q = (-0.5 * Vx + c * (WV + tr(WV) - WVW) - d * (WWV - tr(WWV) - 3.0 * WVW) + e * (WVWW + tr(WVWW)))
    J3 = _I3 - b * W + c * WW
    J = np.zeros((xi.shape[0], 6, 6))
    J[:, :3, :3] = J3
    J[:, 3:, 3:] = J3
    J[:, :3, 3:] = Q
    return T, J


def exp6_batch(xi: ArrayLike) -> F64:
    """Twists (M, 6) = (v, w) -> (M, 4, 4) transforms, the SE(3) exponential. Batched."""
    return np.array(exp6_and_right_jacobian(np.asarray(xi, dtype=np.float64).reshape(-1, 6), False)[0])


def right_jacobian_batch(xi: ArrayLike) -> F64:
    """SE(3) right Jacobians (M, 6, 6) of twists (M, 6) = (v, w):
    ``exp6(xi + d) = exp6(xi) @ exp6(Jr(xi) @ d) + O(|d|^2)``. Batched.

    Closed form Jr(xi) = Jl(-xi), Jl = [[Jl3(w), Q(v, w)], [0, Jl3(w)]] (Q the usual sum of nested
    skew products). Needed because the error parameters enter through exp6 and are not zero at the
    current estimate.
    """
    jr = exp6_and_right_jacobian(np.asarray(xi, dtype=np.float64).reshape(-1, 6), True)[1]
    assert jr is not None
    return np.array(jr)


def exp6(xi: ArrayLike) -> F64:
    """Twist (6,) = (v, w) -> (4, 4) transform, the SE(3) exponential (``exp6_batch`` of one)."""
    T: F64 = exp6_batch(np.asarray(xi, dtype=np.float64).reshape(1, 6))[0]
    return T


def rotvec_to_R(w: ArrayLike) -> F64:
    """Rotation vector (3,) in rad (axis * angle) -> (3, 3) rotation matrix (Rodrigues)."""
    return exp6(np.r_[np.zeros(3), np.asarray(w, dtype=np.float64).reshape(3)])[:3, :3]


# --------------------------------------------------------------------------------------------------
# Logarithms


def R_to_rotvec(R: ArrayLike) -> F64:
    """(3, 3) rotation matrix -> rotation vector (3,) in rad, angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    # atan2 of the antisymmetric and symmetric parts stays accurate at tiny angles (arccos does not).
    th = float(np.arctan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0)))
    if np.pi - th < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        B = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
        if np.dot(axis, v) < 0:
            axis = -axis
        return np.asarray(axis * th, dtype=np.float64)
    sinc = float(exp_coefficients(th)[0, 0])
    return v / (2.0 * sinc)


def log6(T: ArrayLike) -> F64:
    """(4, 4) transform -> twist (6,) = (v, w), the SE(3) logarithm (inverse of ``exp6``)."""
    T = np.asarray(T, dtype=np.float64)
    w = R_to_rotvec(T[:3, :3])
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 0.1:  # the closed form cancels badly here; the series is exact to 1e-17 below 0.1
        t2 = th * th
        k = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2**3 / 1209600.0
    else:
        k = (1.0 - th / 2.0 * np.sin(th) / (1.0 - np.cos(th))) / th**2
    Vinv = np.eye(3) - 0.5 * K + k * K @ K
    return np.concatenate([Vinv @ T[:3, 3], w])


def R_to_mrp(R: ArrayLike) -> F64:
    """(..., 3, 3) rotation -> modified Rodrigues parameters (..., 3): axis * tan(angle / 4). Batched.

    Uses the quaternion with non-negative scalar part so the result has norm <= 1.
    """
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    qw = 0.5 * np.sqrt(np.maximum(1.0 + tr, 0.0))
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    # MRP = q_vec / (1 + q_w) with q_vec = v / (4 q_w)  =>  v / (4 q_w (1 + q_w)).
    # Near 180 deg q_w -> 0; callers work near identity, so fall back to the rotvec route there.
    safe = qw > 1e-6
    out = np.empty((*R.shape[:-2], 3))
    denom = 4.0 * qw * (1.0 + qw)
    out[safe] = v[safe] / denom[safe][..., None]
    if not np.all(safe):
        for idx in zip(*np.nonzero(~safe), strict=True) if R.ndim > 2 else [()]:
            rv = R_to_rotvec(R[idx])
            th = np.linalg.norm(rv)
            out[idx] = rv / th * np.tan(th / 4.0)
    return out


def rotation_angle(R: ArrayLike) -> F64:
    """Angle in rad of (..., 3, 3) rotations, accurate for tiny angles (uses the chordal form). Batched."""
    R = np.asarray(R, dtype=np.float64)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    s = 0.5 * np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.asarray(np.arctan2(s, c), dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# Roll-pitch-yaw (URDF, fixed axes)


def _rx(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_R(rpy: ArrayLike) -> F64:
    """(3,) roll, pitch, yaw in rad -> (3, 3) rotation, URDF convention R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in np.asarray(rpy, dtype=np.float64).reshape(3))
    return _rz(y) @ _ry(p) @ _rx(r)


def R_to_rpy(R: ArrayLike) -> tuple[float, float, float]:
    """(3, 3) rotation -> (roll, pitch, yaw) in rad with ``rpy_to_R(rpy) == R`` to rounding.

    Extracts yaw, then pitch, then roll, each from the rotation left after removing the previous
    ones. Near gimbal lock (pitch = +-pi/2) yaw is ill-determined, but whatever yaw is chosen the
    residual roll absorbs it, so the reconstruction stays exact to rounding (no threshold: one
    would drop a real O(cos pitch) part of the rotation). Ranges: roll, yaw in (-pi, pi], pitch
    in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=np.float64)
    yaw = math.atan2(R[1, 0], R[0, 0])
    R1 = _rz(yaw).T @ R  # = Ry(pitch) Rx(roll)
    # R1[0, 0] = cos(pitch) >= 0 up to rounding; clamping keeps pitch inside [-pi/2, pi/2].
    pitch = math.atan2(-R1[2, 0], max(R1[0, 0], 0.0))
    R2 = _ry(pitch).T @ R1  # = Rx(roll)
    roll = math.atan2(R2[2, 1], R2[1, 1])
    return roll, pitch, yaw


# --------------------------------------------------------------------------------------------------
# Rigidity


def rigidity_defect(T: ArrayLike) -> F64:
    """How far (..., 4, 4) matrices are from rigid transforms, (...): the largest of
    max |R^T R - I|, |det R - 1| and max |last row - [0 0 0 1]|; inf where T is not finite. Batched."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    with np.errstate(invalid="ignore", over="ignore"):
        orth = np.abs(np.swapaxes(R, -1, -2) @ R - _I3).max(axis=(-2, -1))
        det = np.abs(np.linalg.det(R) - 1.0)
        row = np.abs(T[..., 3, :] - (0.0, 0.0, 0.0, 1.0)).max(axis=-1)
        d = np.maximum(np.maximum(orth, det), row)
    return np.where(np.all(np.isfinite(T), axis=(-2, -1)), d, np.inf)


def is_rigid(T: ArrayLike, tol: float = 1e-6) -> bool:
    """True when T is (4, 4), finite, has an orthonormal right-handed rotation and [0 0 0 1] last
    row, each to ``tol`` (see ``rigidity_defect``)."""
    T = np.asarray(T, dtype=np.float64)
    return T.shape == (4, 4) and bool(rigidity_defect(T) <= tol)
