"""OpenCV's pinhole + distortion projection in numpy, batched, with analytic Jacobians.

The same model as ``cv2.projectPoints`` with the intrinsics of ``calib.camera.CameraModel``
(tests check values and Jacobians against OpenCV). For a point X_c = (X, Y, Z) in the camera's
optical frame (m), x = X / Z, y = Y / Z, r2 = x^2 + y^2:

    radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
    x'' = x radial + 2 p1 x y + p2 (r2 + 2 x^2) + s1 r2 + s2 r2^2
    y'' = y radial + p1 (r2 + 2 y^2) + 2 p2 x y + s3 r2 + s4 r2^2
    u = fx x'' + cx,  v = fy y'' + cy                                     (px)

Intrinsics vector ``theta`` = (fx, fy, cx, cy, d_0 .. d_{nd-1}) with the OpenCV coefficient order
k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]] (``DIST_NAMES``). The tilted-sensor terms
(14 coefficients) are supported only when both are zero (they are then held fixed). The skew
K[0, 1] is ignored, as OpenCV's projectPoints does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError

F64 = NDArray[np.float64]

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy")
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")


def theta_names(nd: int) -> tuple[str, ...]:
    """Names of the intrinsics vector with nd distortion coefficients."""
    return INTRINSIC_NAMES + DIST_NAMES[:nd]


def camera_theta(camera: CameraModel) -> F64:
    """(4 + nd,) intrinsics vector (fx, fy, cx, cy, dist...) of a camera. Raises CalibrationError for
    a non-zero tilt (14-coefficient models with tau != 0) or skew."""
    K = camera.K
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
        raise CalibrationError(f"camera matrix has a skew K[0, 1] = {K[0, 1]:g}: not supported by the projection model")
    d = camera.dist
    if d.size == 14 and np.any(d[12:] != 0):
        raise CalibrationError("tilted-sensor distortion (tau_x, tau_y != 0) is not supported by the projection model")
    theta: F64 = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d]
    return theta


def theta_camera(theta: F64, like: CameraModel) -> CameraModel:
    """A CameraModel with ``like``'s image size and the intrinsics vector theta."""
    theta = np.asarray(theta, dtype=np.float64)
    K = np.array([[theta[0], 0.0, theta[2]], [0.0, theta[1], theta[3]], [0.0, 0.0, 1.0]])
    return CameraModel(like.width, like.height, K, theta[4:].copy())


@dataclass(frozen=True, eq=False)
class Projection:
    """uv (C, 2) px; d_uv_d_Xc (C, 2, 3) px/m (None unless asked); d_uv_d_theta (C, 2, 4 + nd)
    (None unless asked); normalised (C, 2) undistorted x, y (for coverage checks)."""

    uv: F64
    d_uv_d_Xc: F64 | None
    d_uv_d_theta: F64 | None
    normalised: F64


def project(theta: F64, Xc: F64, *, jac_point: bool = False, jac_theta: bool = False) -> Projection:
    """Project camera-frame points Xc (C, 3) m with intrinsics theta (4 + nd,). Points must be in
    front of the camera (Z > 0; CalibrationError otherwise)."""
    theta = np.asarray(theta, dtype=np.float64)
    Xc = np.asarray(Xc, dtype=np.float64).reshape(-1, 3)
    nd = theta.size - 4
    if nd not in (4, 5, 8, 12, 14):
        raise CalibrationError(f"intrinsics vector must hold 4, 5, 8, 12 or 14 distortion coefficients, got {nd}")
    fx, fy, cx, cy = theta[:4]
    d = np.zeros(12)
    d[:min(nd, 12)] = theta[4:4 + min(nd, 12)]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    Z = Xc[:, 2]
    if np.any(Z <= 0):
        raise CalibrationError(f"{int(np.count_nonzero(Z <= 0))} point(s) behind the camera (Z <= 0)")
    iz = 1.0 / Z
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1 = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
    a2 = 1.0 + k4 * r2 + k5 * r4 + k6 * r6
    ia2 = 1.0 / a2
    rad = a1 * ia2
    xy = x * y
    xd = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r4
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy + s3 * r2 + s4 * r4
    uv = np.column_stack([fx * xd + cx, fy * yd + cy])
    J_pt = J_th = None
    if jac_point:
        # d radial / d r2, then the 2x2 Jacobian of (x'', y'') w.r.t. (x, y)
        da1 = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4
        da2 = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4
        drad = (da1 - rad * da2) * ia2
        sx = s1 + 2.0 * s2 * r2
        sy = s3 + 2.0 * s4 * r2
        dxx = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * sx * x
        dxy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * sx * y
        dyx = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * sy * x
        dyy = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x + 2.0 * sy * y
        # (x, y) w.r.t. (X, Y, Z): [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
        J_pt = np.empty((Xc.shape[0], 2, 3))
        J_pt[:, 0, 0] = fx * dxx * iz
        J_pt[:, 0, 1] = fx * dxy * iz
        J_pt[:, 0, 2] = -fx * (dxx * x + dxy * y) * iz
        J_pt[:, 1, 0] = fy * dyx * iz
        J_pt[:, 1, 1] = fy * dyy * iz
        J_pt[:, 1, 2] = -fy * (dyx * x + dyy * y) * iz
    if jac_theta:
        C = Xc.shape[0]
        J_th = np.zeros((C, 2, 4 + nd))
        J_th[:, 0, 0] = xd
        J_th[:, 1, 1] = yd
        J_th[:, 0, 2] = 1.0
        J_th[:, 1, 3] = 1.0
        # distortion columns: d x'' / d coefficient (times fx), d y'' (times fy)
        dx = np.zeros((C, 12))
        dy = np.zeros((C, 12))
        dx[:, 0], dx[:, 1], dx[:, 4] = x * r2 * ia2, x * r4 * ia2, x * r6 * ia2
        dy[:, 0], dy[:, 1], dy[:, 4] = y * r2 * ia2, y * r4 * ia2, y * r6 * ia2
        g = -rad * ia2
        dx[:, 5], dx[:, 6], dx[:, 7] = x * g * r2, x * g * r4, x * g * r6
        dy[:, 5], dy[:, 6], dy[:, 7] = y * g * r2, y * g * r4, y * g * r6
        dx[:, 2], dx[:, 3] = 2.0 * xy, r2 + 2.0 * x * x
        dy[:, 2], dy[:, 3] = r2 + 2.0 * y * y, 2.0 * xy
        dx[:, 8], dx[:, 9] = r2, r4
        dy[:, 10], dy[:, 11] = r2, r4
        m = min(nd, 12)
        J_th[:, 0, 4:4 + m] = fx * dx[:, :m]
        J_th[:, 1, 4:4 + m] = fy * dy[:, :m]
        # tau_x, tau_y (14 coefficients, zero): held fixed, columns left at 0
    return Projection(uv, J_pt, J_th, np.column_stack([x, y]))
