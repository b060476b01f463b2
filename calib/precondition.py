"""Preconditioning of the identification delta (the seed's "error preconditioning" section).

The identification minimises sum_i |f(Delta_i)|^2 where f is a pluggable *preconditioner*:
``residual(T_pred, meas)`` returns the per-shot residual rows r (N, m) and their Jacobian
J_f (N, m, 6) with respect to the board-aligned twist of the predicted camera pose (dP in the board
frame, then the camera's angular velocity in the board frame, as ``KinematicModel.jacobian``). The
solver forms J_hat = J_f @ J_model, so a preconditioner never needs to know about the robot.

Modes: ``standard`` and ``spherical`` (the seed's deltas, in m) and ``weighted`` (``Weighted``):
the pose error in the covariance's own parameterisation, whitened by each shot's PnP covariance
``Measurements.cov`` (N, 6, 6) plus an isotropic floor (unit-free rows, r' = W e, J' = W J_e).
The interface is meant to also carry, later and unchanged,
- a reprojection mode: ``Measurements.corners`` (per shot ids (M,), px (M, 2)), ``camera`` and
  ``board_points``; shots with fewer corners than the widest one pad their rows with r = 0, J = 0
  and the mode reports the true equation count through the optional ``n_equations(meas)``.

Default lever L (``DEFAULT_L`` = 0.8 m). The rotation term is L x MRP(R~^T R) and an MRP is
tan(angle / 4) ~ angle / 4, so L x MRP ~ (L / 4) x angle = 0.2 m x angle: a camera rotation error of
angle then weighs as much as the displacement it causes on the board seen at the seed's 0.2 m
standoff, which makes the position and rotation rows commensurate (both in m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.se3 import R_to_mrp, rigidity_defect, skew

F64 = NDArray[np.float64]

STANDOFF_M = 0.2
DEFAULT_L = 4.0 * STANDOFF_M  # m; see the module docstring
_I3 = np.eye(3)
_I3.setflags(write=False)


@dataclass(frozen=True, eq=False)
class Measurements:
    """What was measured at each of N shots.

    T_board_camera: (N, 4, 4) measured camera poses in the board frame (from PnP).
    cov: optional (N, 6, 6) pose covariances (dP in m, rotation in rad; for a weighted mode).
    corners: optional tuple of N (ids (M,) int, px (M, 2) float) detected ChArUco corners.
    camera: optional intrinsics; board_points: optional (K, 3) board corners in m, indexed by id.
    """

    T_board_camera: F64
    cov: F64 | None = None
    corners: tuple[tuple[NDArray[np.int64], F64], ...] | None = None
    camera: CameraModel | None = None
    board_points: F64 | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_board_camera, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise CalibrationError(f"Measurements.T_board_camera must be (N, 4, 4), got {T.shape}")
        bad = np.nonzero(~np.all(np.isfinite(T), axis=(1, 2)))[0]
        if bad.size:
            raise CalibrationError(f"Measurements.T_board_camera has non-finite values at shot(s) {bad.tolist()}")
        bad = np.nonzero(rigidity_defect(T) > 1e-6)[0]
        if bad.size:
            raise CalibrationError(f"Measurements.T_board_camera is not a rigid transform at shot(s) {bad.tolist()}")
        object.__setattr__(self, "T_board_camera", T)
        N = T.shape[0]
        if self.cov is not None:
            C = np.asarray(self.cov, dtype=np.float64)
            if C.shape != (N, 6, 6) or not np.all(np.isfinite(C)):
                raise CalibrationError(f"Measurements.cov must be finite (N, 6, 6) = ({N}, 6, 6), got {C.shape}")
            object.__setattr__(self, "cov", C)
        if self.corners is not None:
            if len(self.corners) != N:
                raise CalibrationError(f"Measurements.corners must have one entry per shot ({N}), got {len(self.corners)}")
            cs = []
            for i, c in enumerate(self.corners):
                ids, px = np.asarray(c[0]).reshape(-1).astype(np.int64), np.asarray(c[1], dtype=np.float64)
                if px.shape != (ids.size, 2) or not np.all(np.isfinite(px)):
                    raise CalibrationError(
                        f"Measurements.corners[{i}]: px must be finite ({ids.size}, 2), got {px.shape}"
                    )
                cs.append((ids, px))
            object.__setattr__(self, "corners", tuple(cs))
        if self.board_points is not None:
            P = np.asarray(self.board_points, dtype=np.float64)
            if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
                raise CalibrationError(f"Measurements.board_points must be finite (K, 3), got {P.shape}")
            object.__setattr__(self, "board_points", P)
            if self.corners is not None:
                for i, (ids, _) in enumerate(self.corners):
                    if ids.size and (ids.min() < 0 or ids.max() >= P.shape[0]):
                        raise CalibrationError(
                            f"Measurements.corners[{i}]: corner id out of range 0..{P.shape[0] - 1}"
                        )

    @property
    def n_shots(self) -> int:
        return int(self.T_board_camera.shape[0])

    def take(self, idx: ArrayLike) -> Measurements:
        """The measurements of a subset of shots (e.g. identification vs verification)."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        return Measurements(
            self.T_board_camera[idx],
            None if self.cov is None else self.cov[idx],
            None if self.corners is None else tuple(self.corners[i] for i in idx),
            self.camera,
            self.board_points,
        )


@runtime_checkable
class Preconditioner(Protocol):
    """f(Delta) with its Jacobian. ``residual`` returns r (N, m) and J_f (N, m, 6), the derivative
    of r w.r.t. the board-aligned twist (dP, w) of the *predicted* pose T_pred (N, 4, 4).
    Optional: ``n_equations(meas) -> int`` when some rows are padding (r = 0, J = 0), and
    ``delta(T_pred, meas) -> r`` for the rows alone (the built-in modes have it)."""

    # Read-only: the built-in modes are frozen dataclasses (a bare ``name: str`` member would
    # demand a settable attribute, which they do not have).
    @property
    def name(self) -> str: ...

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]: ...


def mrp_rate_matrix(sigma: F64, scale: float = 1.0) -> F64:
    """B(sigma) (..., 3, 3) with d(sigma) = B(sigma) @ eta for a right (body-frame) rotation
    increment eta: B = ((1 - |s|^2) I + 2 [s]x + 2 s s^T) / 4. With scale L, pass L sigma and get
    L B(sigma) (the Jacobian of L x MRP) in the same few operations."""
    sig = sigma / scale if scale != 1.0 else sigma  # sigma of the rotation itself
    B = skew(0.5 * sigma)
    B += (0.5 * sigma)[..., :, None] * sig[..., None, :]
    B.reshape(B.shape[:-2] + (9,))[..., ::4] += 0.25 * scale * (1.0 - (sig * sig).sum(axis=-1))[..., None]
    return B


def _check(T_pred: F64, meas: Measurements) -> F64:
    T_pred = np.asarray(T_pred, dtype=np.float64)
    if T_pred.shape != meas.T_board_camera.shape:
        raise CalibrationError(
            f"predicted poses {T_pred.shape} do not match the measurements {meas.T_board_camera.shape}"
        )
    return T_pred


def _mrp(R: F64) -> F64:
    """calib.se3.R_to_mrp for (N, 3, 3) with a mask-free fast path (residual rotations are small)."""
    qw = 0.5 * np.sqrt(np.maximum(1.0 + R.diagonal(0, 1, 2).sum(axis=1), 0.0))
    if not (qw > 1e-6).all():
        return R_to_mrp(R)
    v = (R - np.swapaxes(R, 1, 2))[:, _AX_I, _AX_J]  # (R21 - R12, R02 - R20, R10 - R01)
    return cast(F64, v / (4.0 * qw * (1.0 + qw))[:, None])


_AX_I, _AX_J = np.array([2, 0, 1]), np.array([1, 2, 0])


def _measured(meas: Measurements) -> tuple[F64, F64]:
    """P~ (N, 3) and R~^T (N, 3, 3) of the measurements, contiguous, computed once per object
    (the solver evaluates the residual many times against the same measurements)."""
    c = meas.__dict__.get("_cache")
    if c is None:
        T = meas.T_board_camera
        c = (np.ascontiguousarray(T[:, :3, 3]), np.ascontiguousarray(np.swapaxes(T[:, :3, :3], 1, 2)))
        object.__setattr__(meas, "_cache", c)  # a private memo on a frozen object: not part of its value
    return c


def _rotation_rows(L: float, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
    """L x MRP(R~^T R) (N, 3) and its Jacobian (N, 3, 3) w.r.t. the board-frame angular velocity."""
    R = T_pred[:, :3, :3]
    sigma = _mrp(_measured(meas)[1] @ R)
    # R -> exp([w]x) R  <=>  R~^T R -> (R~^T R) exp([R^T w]x): a body increment R^T w.
    J = mrp_rate_matrix(L * sigma, L) @ np.swapaxes(R, 1, 2)
    return L * sigma, J


def _check_lever(L: float) -> None:
    if not (np.isfinite(L) and L > 0):
        raise CalibrationError(f"preconditioner L must be a positive length in m, got {L}")


@dataclass(frozen=True)
class Standard:
    """The seed's identification delta: Delta = (P - P~ (3, m), L x MRP(R~^T R) (3)). L in m."""

    L: float = DEFAULT_L
    name: str = "standard"

    def __post_init__(self) -> None:
        _check_lever(self.L)

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        T_pred = _check(T_pred, meas)
        N = T_pred.shape[0]
        r = np.empty((N, 6))
        J = np.zeros((N, 6, 6))
        r[:, :3] = T_pred[:, :3, 3] - _measured(meas)[0]
        J[:, :3, :3] = _I3
        r[:, 3:], J[:, 3:, 3:] = _rotation_rows(self.L, T_pred, meas)
        return r, J

    def delta(self, T_pred: F64, meas: Measurements) -> F64:
        """The residual rows (N, 6) alone, without J_f (for derivative-free solvers and metrics)."""
        T_pred = _check(T_pred, meas)
        Pm, Rmt = _measured(meas)
        return np.concatenate([T_pred[:, :3, 3] - Pm, self.L * _mrp(Rmt @ T_pred[:, :3, :3])], axis=1)


def spherical_coordinates(P: F64) -> F64:
    """Camera positions P (..., 3) in the board frame -> (r, theta, phi) (..., 3): r = |P| (m);
    theta (rad) the angle from the board's front normal -z (OpenCV board frames have z pointing
    into the board, so cameras in front of it sit at z < 0 and theta is small); phi = atan2(y, x)
    (rad) in (-pi, pi]."""
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    rho = np.hypot(x, y)
    return np.stack([np.sqrt(rho * rho + z * z), np.arctan2(rho, -z), np.arctan2(y, x)], axis=-1)


@dataclass(frozen=True)
class Spherical:
    """The seed's spherical delta Delta_s = (r - r~ (m), theta - theta~ (rad), phi - phi~ (rad,
    wrapped to (-pi, pi]), L x MRP(R~^T R)) with (r, theta, phi) = ``spherical_coordinates`` of the
    camera position about the board origin. Angles are kept in rad as in the seed, which weighs
    errors across the line of sight (theta, phi) more than along it (r), like a camera does.
    phi is undefined on the board normal through the origin: a measured camera within 1 um of that
    axis raises CalibrationError."""

    L: float = DEFAULT_L
    name: str = "spherical"

    def __post_init__(self) -> None:
        _check_lever(self.L)

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        T_pred = _check(T_pred, meas)
        N = T_pred.shape[0]
        Pm = meas.T_board_camera[:, :3, 3]
        rho_m = np.hypot(Pm[:, 0], Pm[:, 1])
        if np.any(rho_m < 1e-6):
            bad = np.nonzero(rho_m < 1e-6)[0].tolist()
            raise CalibrationError(
                f"spherical preconditioning: the measured camera of shot(s) {bad} lies on the board normal "
                "through the board origin, where phi is undefined"
            )
        P = T_pred[:, :3, 3]
        s, sm = spherical_coordinates(P), spherical_coordinates(Pm)
        r = np.empty((N, 6))
        r[:, :3] = s - sm
        r[:, 2] = (r[:, 2] + np.pi) % (2.0 * np.pi) - np.pi  # phi wrap-around
        x, y, z = P[:, 0], P[:, 1], P[:, 2]
        rho2 = np.maximum(x * x + y * y, 1e-300)
        rho = np.sqrt(rho2)
        rr = s[:, 0]
        r2 = rr * rr
        h = -z
        J = np.zeros((N, 6, 6))
        J[:, 0, :3] = P / rr[:, None]
        J[:, 1, 0] = h * x / (rho * r2)
        J[:, 1, 1] = h * y / (rho * r2)
        J[:, 1, 2] = rho / r2
        J[:, 2, 0] = -y / rho2
        J[:, 2, 1] = x / rho2
        r[:, 3:], J[:, 3:, 3:] = _rotation_rows(self.L, T_pred, meas)
        return r, J

    def delta(self, T_pred: F64, meas: Measurements) -> F64:
        """The residual rows (N, 6) alone, without J_f."""
        return self.residual(T_pred, meas)[0]


def standard(L: float | None = DEFAULT_L) -> Standard:
    """The seed's standard delta with lever L (m; None = DEFAULT_L)."""
    return Standard(DEFAULT_L if L is None else float(L))


def spherical(L: float | None = DEFAULT_L) -> Spherical:
    """The seed's spherical delta with lever L (m; None = DEFAULT_L) for the rotation rows."""
    return Spherical(DEFAULT_L if L is None else float(L))


# ---------------------------------------------------------------------------------------------
# Statistically weighted mode
# ---------------------------------------------------------------------------------------------

DEFAULT_SIGMA_FLOOR_M = 1e-6  # m: 1 um isotropic floor added to every shot's position variance
DEFAULT_SIGMA_FLOOR_RAD = 5e-6  # rad: 5 urad isotropic floor added to the rotation variance
DEFAULT_EIG_FLOOR = 1e-9  # eigenvalues below this fraction of the largest are raised to it


def _rotvec(R: F64) -> F64:
    """Rotation vectors (N, 3) in rad of rotations R (N, 3, 3) with angles below pi (batched log)."""
    v = (R - np.swapaxes(R, 1, 2))[:, _AX_I, _AX_J]  # 2 sin(theta) axis
    s = 0.5 * np.sqrt((v * v).sum(axis=1))  # sin(theta)
    c = 0.5 * (R.diagonal(0, 1, 2).sum(axis=1) - 1.0)  # cos(theta)
    th = np.arctan2(s, c)
    if np.any(np.pi - th < 1e-4):  # the antisymmetric part vanishes near pi: slow exact path
        from calib.se3 import R_to_rotvec

        return np.stack([R_to_rotvec(Ri) for Ri in R])
    # theta / (2 sin theta), with its series below 1e-4 rad (1/2 + theta^2/12)
    small = th < 1e-4
    f = np.where(small, 0.5 + th * th / 12.0, th / (2.0 * np.where(small, 1.0, s)))
    return cast(F64, v * f[:, None])


def so3_left_jacobian_inv(e: F64) -> F64:
    """J_l^-1(e) (N, 3, 3) for rotation vectors e (N, 3) in rad: log(exp([w]x) exp([e]x)) =
    e + J_l^-1(e) w + O(w^2). J_l^-1 = I - [e]x / 2 + c(theta) [e]x^2 with
    c = 1 / theta^2 - (1 + cos theta) / (2 theta sin theta) (-> 1/12 as theta -> 0)."""
    th = np.sqrt((e * e).sum(axis=1))
    small = th < 1e-3
    ts = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th * th / 720.0, 1.0 / (ts * ts) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    K = skew(e)
    return _I3 - 0.5 * K + c[:, None, None] * (K @ K)


@dataclass(frozen=True)
class Weighted:
    """Statistically weighted delta: the pose error whitened by each shot's pose covariance.

    The error e = (P - P~ (3, m), log(R R~^T) (3, rad)) is in the parameterisation of
    ``Measurements.cov``: (dP, w) in the board frame with T_true ~= [exp([w]x) R~, P~ + dP], so at
    the true pose e ~ N(0, cov). The residual is r = W e with W^T W = C^-1 (W = Lc^-1 from the
    Cholesky factor C = Lc Lc^T), hence |r|^2 = e^T C^-1 e, unit-free: the solver's residual
    variance sigma^2 = cost / (m - k) comes out ~1 when the covariances are right (and the
    parameter std in SI units). J_f = W diag(I, J_l^-1(log(R R~^T))).

    C = floor_eig(cov) + diag(sigma_floor_m^2 I3, sigma_floor_rad^2 I3), where
    - floor_eig raises the eigenvalues of the (symmetrised) PnP covariance to at least
      ``eig_floor`` x the largest one, after scaling the rotation block to metres with the seed's
      0.2 m standoff (so the relative floor does not depend on the m/rad mix); PnP covariances are
      well conditioned, this only guards against a degenerate or slightly indefinite one;
    - the isotropic floor stands for what the PnP covariance does not contain (encoder noise,
      unmodelled kinematics): without it one over-confident shot could dominate the fit. Defaults
      1 um and 5 urad (``DEFAULT_SIGMA_FLOOR_*``); 0 disables a floor.
    The whitening matrices are computed once per Measurements object. Raises CalibrationError when
    the measurements carry no covariances."""

    sigma_floor_m: float = DEFAULT_SIGMA_FLOOR_M
    sigma_floor_rad: float = DEFAULT_SIGMA_FLOOR_RAD
    eig_floor: float = DEFAULT_EIG_FLOOR
    name: str = "weighted"

    def __post_init__(self) -> None:
        for label, v in (("sigma_floor_m", self.sigma_floor_m), ("sigma_floor_rad", self.sigma_floor_rad)):
            if not (np.isfinite(v) and v >= 0):
                raise CalibrationError(f"weighted preconditioning: {label} must be finite and >= 0, got {v}")
        if not (np.isfinite(self.eig_floor) and 0 <= self.eig_floor < 1):
            raise CalibrationError(f"weighted preconditioning: eig_floor must be in [0, 1), got {self.eig_floor}")

    def covariance(self, meas: Measurements) -> F64:
        """The regularised covariances C (N, 6, 6) (m, rad) the residual is whitened with."""
        if meas.cov is None:
            raise CalibrationError(
                "weighted preconditioning needs per-shot pose covariances (Measurements.cov, from PnP on "
                "images); these measurements have none"
            )
        C = 0.5 * (meas.cov + np.swapaxes(meas.cov, 1, 2))
        if self.eig_floor == 0 and self.sigma_floor_m == 0 and self.sigma_floor_rad == 0:
            # no floor at all: the covariances as given (an indefinite one fails in ``whitening``, as
            # its clamped-to-singular version would); saves the batched eigen-decomposition
            return C
        s = np.r_[np.ones(3), np.full(3, STANDOFF_M)]  # rotation block to m: unit-balanced eigenvalues
        w, V = np.linalg.eigh(C * np.outer(s, s))
        w = np.maximum(w, self.eig_floor * np.maximum(w[:, -1:], 0.0))
        C = ((V * w[:, None, :]) @ np.swapaxes(V, 1, 2)) / np.outer(s, s)
        C[:, [0, 1, 2], [0, 1, 2]] += self.sigma_floor_m ** 2
        C[:, [3, 4, 5], [3, 4, 5]] += self.sigma_floor_rad ** 2
        return cast(F64, 0.5 * (C + np.swapaxes(C, 1, 2)))

    def whitening(self, meas: Measurements) -> F64:
        """W (N, 6, 6) with W^T W = C^-1 (C from ``covariance``), memoised on ``meas``."""
        key = ("_whitening", self.sigma_floor_m, self.sigma_floor_rad, self.eig_floor)
        memo = meas.__dict__.get("_wmemo")
        if memo is None:
            memo = {}
            object.__setattr__(meas, "_wmemo", memo)  # a private memo on a frozen object, as _measured
        W = memo.get(key)
        if W is None:
            C = self.covariance(meas)
            try:
                Lc = np.linalg.cholesky(C)
            except np.linalg.LinAlgError as e:
                bad = [i for i in range(C.shape[0]) if np.linalg.eigvalsh(C[i])[0] <= 0]
                raise CalibrationError(
                    f"weighted preconditioning: the pose covariance of shot(s) {bad} is not positive definite "
                    "(all eigenvalues zero? set a sigma floor)"
                ) from e
            W = np.linalg.solve(Lc, np.broadcast_to(np.eye(6), Lc.shape))  # Lc^-1
            W.setflags(write=False)
            memo[key] = W
        return W

    def _error(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        Pm, Rmt = _measured(meas)
        R = T_pred[:, :3, :3]
        e = np.empty((T_pred.shape[0], 6))
        e[:, :3] = T_pred[:, :3, 3] - Pm
        e[:, 3:] = _rotvec(R @ Rmt)  # log(R R~^T): the board-frame rotation error
        return e, R

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        T_pred = _check(T_pred, meas)
        W = self.whitening(meas)
        e, _ = self._error(T_pred, meas)
        N = T_pred.shape[0]
        # R -> exp([w]x) R  <=>  R R~^T -> exp([w]x) R R~^T: d log / d w = J_l^-1(e_rot).
        Je = np.zeros((N, 6, 6))
        Je[:, :3, :3] = _I3
        Je[:, 3:, 3:] = so3_left_jacobian_inv(e[:, 3:])
        return (W @ e[:, :, None])[:, :, 0], W @ Je

    def delta(self, T_pred: F64, meas: Measurements) -> F64:
        """The whitened residual rows (N, 6) alone (unit-free)."""
        T_pred = _check(T_pred, meas)
        e, _ = self._error(T_pred, meas)
        return (self.whitening(meas) @ e[:, :, None])[:, :, 0]


def weighted(sigma_floor_m: float | None = DEFAULT_SIGMA_FLOOR_M,
             sigma_floor_rad: float | None = DEFAULT_SIGMA_FLOOR_RAD,
             eig_floor: float = DEFAULT_EIG_FLOOR) -> Weighted:
    """The statistically weighted delta (see ``Weighted``); None takes the default floor."""
    return Weighted(
        DEFAULT_SIGMA_FLOOR_M if sigma_floor_m is None else float(sigma_floor_m),
        DEFAULT_SIGMA_FLOOR_RAD if sigma_floor_rad is None else float(sigma_floor_rad),
        float(eig_floor),
    )
