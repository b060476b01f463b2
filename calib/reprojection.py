"""The ``reprojection`` identification mode: maximum likelihood on the detected corner pixels.

Residuals are the pixel errors of every detected ChArUco corner through the whole chain
board -> base -> joints -> flange -> camera -> pixels (``calib.projection``, OpenCV's model), so
no PnP pose, and none of its linearisation, stands between the images and the model.

Noise model (errors in variables). Each corner is seen with isotropic Gaussian pixel noise
sigma_px; each joint reading q_i is the true joint value plus Gaussian noise sigma_q (rad, or m for
prismatic joints). The true joint values enter as unknowns q_i + dq_i with the prior
dq_i ~ N(0, sigma_q^2 I), so the whitened residual vector is

    [ (project(T_board_camera(x, q_i + dq_i)^-1 X_j) - u_ij) / sigma_px   (2 per corner)
      dq_i / sigma_q                                                       (n per shot)
      (theta - theta_0) / sigma_theta                                      (refined intrinsics) ]

and its least-squares minimum is the maximum-likelihood estimate of x (and of the intrinsics when
they are refined). With sigma_q = 0 the joint readings are taken as exact (no dq).

Structure. Per corner, d r / d x = d px / d X_c . d X_c / d xi_i . d xi_i / d x: the analytic
projection Jacobian (incl. distortion), the camera-pose twist Jacobian and the model's pose
Jacobian (``KinematicModel.jacobian``); d xi_i / d dq_i is the same Jacobian's joint-offset columns.
The pixel rows of shot i enter the normal equations only through the 6x6 matrix
H_i = sum_j P_ij^T P_ij and the gradient g_i = sum_j P_ij^T r_ij in its pose twist (P_ij the 2x6
pixel-to-twist Jacobian), so one Gauss-Newton step costs O(corners) for H_i and O(shots k^2) for
the normal equations; the per-shot dq_i are eliminated by their n x n blocks (Schur complement),
never forming the (2C + N n) x (k + N n) Jacobian. No finite differences.

Noise levels. sigma_px and sigma_q, when not given, are variance components estimated from the
residuals (Foerstner's iteration, i.e. REML in the linearised model): sigma_k^2 <- |r_k|^2 / r_k
with r_k the group's redundancy (its rows minus its share of the hat-matrix trace), re-solving
between updates. The pixel noise then comes out of the within-image residuals and the encoder
noise out of the pose discrepancies between images, which the model cannot explain.

Solver: Levenberg-Marquardt on the column-scaled global block (like ``calib.identify``), the dq
blocks damped with the same factor on their diagonal. The result mirrors
``calib.identify.IdentificationResult`` (status, message, x, std, corr, covariance, sigma2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.identify import (
    STATUS_DIVERGED,
    STATUS_FTOL,
    STATUS_GTOL,
    STATUS_MAX_ITER,
    STATUS_TEXT,
    STATUS_XTOL,
    Identifiability,
    identify,
    select_identifiable,
)
from calib.model import KinematicModel
from calib.precondition import Measurements, standard
from calib.projection import Projection, camera_theta, project, theta_camera, theta_names
from calib.se3 import exp6_batch

F64 = NDArray[np.float64]

NAME = "reprojection"
# Variance-component floors: below these the group no longer matters (kept > 0 for the algebra).
_MIN_SIGMA_PX = 1e-6
_MIN_SIGMA_Q = 1e-10


# ---------------------------------------------------------------------------------------------
# Packed corners
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Corners:
    """All detected corners of N shots, packed shot by shot.

    shot (C,) shot index of each corner; ids (C,) ChArUco corner ids; px (C, 2) detected pixels;
    X (C, 3) board points (m); start (N,) index of each shot's first corner (for reduceat);
    count (N,) corners per shot."""

    shot: NDArray[np.int64]
    ids: NDArray[np.int64]
    px: F64
    X: F64
    start: NDArray[np.int64]
    count: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.px.shape[0])

    @classmethod
    def from_measurements(cls, meas: Measurements, min_corners: int = 4) -> Corners:
        """Pack ``meas.corners`` with ``meas.board_points``. Every shot needs >= min_corners."""
        if meas.corners is None or meas.board_points is None:
            raise CalibrationError(
                "reprojection mode needs the detected corners and the board geometry (image shots); "
                "these measurements carry poses only"
            )
        P = meas.board_points
        shot, ids, px, count = [], [], [], []
        for i, (cid, cpx) in enumerate(meas.corners):
            cid = np.asarray(cid, dtype=np.int64).reshape(-1)
            if cid.size < min_corners:
                raise CalibrationError(f"shot {i}: {cid.size} corners (reprojection mode needs >= {min_corners})")
            shot.append(np.full(cid.size, i))
            ids.append(cid)
            px.append(np.asarray(cpx, dtype=np.float64).reshape(-1, 2))
            count.append(cid.size)
        ids_a = np.concatenate(ids)
        cnt = np.array(count, dtype=np.int64)
        return cls(np.concatenate(shot), ids_a, np.concatenate(px), P[ids_a],
                   np.r_[0, np.cumsum(cnt)[:-1]].astype(np.int64), cnt)


def camera_points(T_board_camera: F64, corners: Corners) -> F64:
    """Board points of every corner in its shot's camera frame (C, 3): R^T (X - P)."""
    R = T_board_camera[corners.shot, :3, :3]
    d = corners.X - T_board_camera[corners.shot, :3, 3]
    Xc: F64 = np.einsum("cji,cj->ci", R, d)
    return Xc


def pooled_pixel_sigma(meas: Measurements, camera: CameraModel | None = None) -> float:
    """Pixel noise (px, 1 sigma per axis) pooled over the shots from the residuals of their own
    measured (PnP) poses: sqrt(sum |r|^2 / (2 C - 6 N)). These residuals do not depend on the robot
    or its encoders, only on the detection."""
    cam = meas.camera if camera is None else camera
    if cam is None:
        raise CalibrationError("pooled_pixel_sigma: no camera model")
    c = Corners.from_measurements(meas)
    uv = project(camera_theta(cam), camera_points(meas.T_board_camera, c)).uv
    dof = 2 * c.n - 6 * meas.n_shots
    if dof <= 0:
        raise CalibrationError(f"{c.n} corners on {meas.n_shots} shots leave no redundancy for the pixel noise")
    return float(np.sqrt(np.sum((uv - c.px) ** 2) / dof))


# ---------------------------------------------------------------------------------------------
# Options and result
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IntrinsicsPrior:
    """Refine the intrinsics with the given ones as a Gaussian prior.

    refine: names among ``calib.projection.theta_names(nd)`` (fx fy cx cy k1 k2 p1 p2 k3 ...);
    std: prior 1-sigma per refined name (px for fx fy cx cy, unit-free for distortion), same order.
    """

    refine: tuple[str, ...]
    std: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.refine) != len(self.std):
            raise CalibrationError(f"IntrinsicsPrior: {len(self.refine)} names but {len(self.std)} std values")
        if len(set(self.refine)) != len(self.refine):
            raise CalibrationError("IntrinsicsPrior: duplicate names")
        bad = [s for s in self.std if not (np.isfinite(s) and s > 0)]
        if bad:
            raise CalibrationError(f"IntrinsicsPrior: std must be finite and > 0, got {bad}")


@dataclass(frozen=True)
class ReprojectionOptions:
    """Settings of the reprojection solver.

    pixel_sigma_px: corner noise (px per axis); None: estimated (variance component).
    encoder_sigma_rad: joint-reading noise (rad; m for prismatic joints); None: estimated; 0: the
    readings are exact (no errors-in-variables unknowns).
    intrinsics: refine them (``IntrinsicsPrior``) or None (held at the given camera).
    max_iter, xtol, ftol, gtol, damping_*: as ``calib.identify.SolverOptions`` (per inner solve).
    vce_max_iter: variance-component updates at most; vce_rtol: stop when every sigma^2 changes by
    less than this fraction.
    max_rotation_rad / max_translation_m: validity bounds of the error parameters (DIVERGED beyond).
    """

    pixel_sigma_px: float | None = None
    encoder_sigma_rad: float | None = None
    intrinsics: IntrinsicsPrior | None = None
    max_iter: int = 50
    xtol: float = 1e-10
    ftol: float = 1e-12
    gtol: float = 1e-10
    damping_start: float = 1e-6
    damping_up: float = 10.0
    damping_down: float = 10.0
    max_tries: int = 30
    vce_max_iter: int = 60
    vce_rtol: float = 1e-3
    max_rotation_rad: float = 0.5
    max_translation_m: float = 0.5

    def __post_init__(self) -> None:
        for label, v in (("pixel_sigma_px", self.pixel_sigma_px), ("encoder_sigma_rad", self.encoder_sigma_rad)):
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise CalibrationError(f"ReprojectionOptions.{label} must be finite and >= 0, got {v}")
        if self.pixel_sigma_px is not None and self.pixel_sigma_px == 0:
            raise CalibrationError("ReprojectionOptions.pixel_sigma_px must be > 0 (or None to estimate it)")


@dataclass(frozen=True, eq=False)
class ReprojectionResult:
    """Result of ``identify_reprojection``; the fields of ``calib.identify.IdentificationResult``
    plus the noise model and the per-shot estimates.

    x (n_candidates,), params, names, success, status, message, n_iter (total inner iterations),
    cost (whitened, unit-free), cost_history, std (n_candidates,) 1 sigma (NaN for dropped),
    corr (k, k), cond, T_board_base, T_flange_camera, preconditioner ("reprojection"),
    n_equations (2 x corners), sigma2 (cost / (n_equations - k): ~1 when the noise model holds).
    covariance: (k, k) of x[params] in SI units (m, rad), marginal over the dq and intrinsics.
    pixel_sigma_px, encoder_sigma_rad: the noise levels used (given or estimated; ``estimated``
    says which). dq: (N, n) estimated joint-reading corrections (true = reading + dq).
    camera: the intrinsics at the end (refined or as given); intrinsics_names: the refined ones;
    intrinsics_std: their 1 sigma; intrinsics_covariance (p, p); cross_covariance (k, p) between
    x[params] and the refined intrinsics. rms_px: overall pixel RMS; shot_rms_px (N,).
    vce_iterations: variance-component updates made. intrinsics_identifiability: which intrinsics
    were estimated, left to their prior or fixed, and why (None without refinement)."""

    x: F64
    params: tuple[int, ...]
    names: tuple[str, ...]
    success: bool
    status: int
    message: str
    n_iter: int
    cost: float
    cost_history: tuple[float, ...]
    std: F64
    corr: F64
    cond: float
    T_board_base: F64
    T_flange_camera: F64
    preconditioner: str = NAME
    n_equations: int = 0
    sigma2: float = float("nan")
    covariance: F64 = field(default_factory=lambda: np.zeros((0, 0)))
    pixel_sigma_px: float = float("nan")
    encoder_sigma_rad: float = float("nan")
    estimated: tuple[str, ...] = ()
    dq: F64 = field(default_factory=lambda: np.zeros((0, 0)))
    camera: CameraModel | None = None
    intrinsics_names: tuple[str, ...] = ()
    intrinsics_std: F64 = field(default_factory=lambda: np.zeros(0))
    intrinsics_covariance: F64 = field(default_factory=lambda: np.zeros((0, 0)))
    cross_covariance: F64 = field(default_factory=lambda: np.zeros((0, 0)))
    rms_px: float = float("nan")
    shot_rms_px: F64 = field(default_factory=lambda: np.zeros(0))
    vce_iterations: int = 0
    intrinsics_identifiability: IntrinsicsIdentifiability | None = None


# ---------------------------------------------------------------------------------------------
# The problem: evaluation of residuals and normal-equation blocks
# ---------------------------------------------------------------------------------------------


@dataclass
class _State:
    x: F64  # (n_candidates,)
    theta: F64  # (4 + nd,) full intrinsics vector
    dq: F64  # (N, n) or (N, 0)


@dataclass
class _Eval:
    """Residual pieces at one state, whitened."""

    cost: float
    cost_px: float
    cost_q: float
    cost_th: float
    res: F64  # (C, 2) whitened pixel residuals


@dataclass
class _EvalJ(_Eval):
    """``_Eval`` plus the normal-equation blocks (m = k + p; the q blocks have n = 0 columns when
    the joint readings are exact)."""

    Ayy: F64  # (m, m)
    gy: F64  # (m,)
    Aqq: F64  # (N, n, n)
    Ayq: F64  # (N, m, n)
    gq: F64  # (N, n)
    H: F64  # (N, 6, 6) per-shot pixel information in the camera-pose twist
    g: F64  # (N, 6) per-shot pixel gradient in the camera-pose twist
    Pc: F64  # (C, 2, 6) whitened pixel-to-twist Jacobian per corner


def _camera_points_checked(T: F64, c: Corners) -> tuple[F64, F64, F64]:
    """(R (C, 3, 3), d = X - P (C, 3), X_c (C, 3)) of every corner under poses T (N, 4, 4).
    Raises _Behind for points behind a camera."""
    R = T[c.shot, :3, :3]
    d = c.X - T[c.shot, :3, 3]
    Xc: F64 = np.einsum("cji,cj->ci", R, d)
    if np.any(Xc[:, 2] <= 1e-6):
        raise _Behind()
    return R, d, Xc


def _pixel_residuals(T: F64, c: Corners, theta: F64, sw: F64) -> F64:
    """Whitened pixel residuals (C, 2) = (projected - detected) * sw of poses T (N, 4, 4).
    Raises _Behind for points behind a camera."""
    Xc = _camera_points_checked(T, c)[2]
    res: F64 = (project(theta, Xc).uv - c.px) * sw[:, None]
    return res


def _pixel_terms(T: F64, c: Corners, theta: F64, sw: F64, jac_theta: bool) -> tuple[F64, F64, Projection]:
    """Whitened pixel residuals (C, 2) as ``_pixel_residuals``, their Jacobian Pc (C, 2, 6) w.r.t.
    each shot's board-aligned camera twist (dP, w), and the Projection (with d_uv_d_theta when
    jac_theta). Raises _Behind for points behind a camera."""
    R, d, Xc = _camera_points_checked(T, c)
    pr = project(theta, Xc, jac_point=True, jac_theta=jac_theta)
    assert pr.d_uv_d_Xc is not None  # asked for above
    res: F64 = (pr.uv - c.px) * sw[:, None]
    # X_c = R^T exp(-[w]x)(X - P - dP)  =>  dX_c = -R^T dP + R^T [d]x w
    AR = np.einsum("cai,cji->caj", pr.d_uv_d_Xc * sw[:, None, None], R)  # (d px / d X_c) R^T
    Pc = np.empty((c.n, 2, 6))
    Pc[:, :, :3] = -AR
    Pc[:, :, 3:] = np.cross(AR, d[:, None, :])  # a [d]x w = (a x d) . w for each row a
    return res, Pc, pr


def free_poses(T: F64, corners: Corners, theta: F64, sigma_px: float, weights: F64, *,
               robust_c: float | None = None, iters: int = 10) -> tuple[F64, F64, F64]:
    """Each shot's own best camera pose (a PnP refinement of all shots at once): Gauss-Newton on
    the board-aligned twist of every pose, from T (N, 4, 4), with corner weights (C,). robust_c:
    also re-weight by the Cauchy weight 1 / (1 + (|r| / (robust_c s))^2) every iteration, s the
    median-based pixel scale of all corners, so mis-detected corners do not pull their shot's pose. Returns (poses (N, 4, 4), residuals
    (C, 2) px against them, final weights (C,))."""
    T = T.copy()
    w = weights.copy()
    for _ in range(iters):
        sw = np.sqrt(w) / sigma_px
        res, Pc, _ = _pixel_terms(T, corners, theta, sw, False)
        H = np.add.reduceat(np.einsum("cai,caj->cij", Pc, Pc), corners.start, axis=0)
        g = np.add.reduceat(np.einsum("cai,ca->ci", Pc, res), corners.start, axis=0)
        H += 1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None] * np.eye(6)
        xi = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
        T[:, :3, 3] += xi[:, :3]
        T[:, :3, :3] = exp6_batch(np.c_[np.zeros((T.shape[0], 3)), xi[:, 3:]])[:, :3, :3] @ T[:, :3, :3]
        raw = _pixel_residuals(T, corners, theta, np.ones(corners.n))
        if robust_c is not None:
            # the scale is the robust spread of all shots' residuals (most shots are clean), so a
            # shot pulled by its wrong corners cannot widen its own tolerance
            e2 = np.sum(raw * raw, axis=1)
            scale = max(float(np.sqrt(np.median(e2[weights > 0]) / (2.0 * np.log(2.0)))), _MIN_SIGMA_PX)
            w = weights / (1.0 + e2 / (robust_c * scale) ** 2)
        if float(np.abs(xi).max()) < 1e-12:
            break
    raw = _pixel_residuals(T, corners, theta, np.ones(corners.n))
    return T, raw, w


class _Problem:
    """Everything fixed during one solve; evaluates costs and normal-equation blocks."""

    def __init__(self, model: KinematicModel, q: F64, corners: Corners, T0bb: F64, T0fc: F64,
                 cols: list[int], theta0: F64, refine_idx: NDArray[np.int64], prior_std: F64,
                 eiv: bool) -> None:
        self.model, self.q, self.c, self.T0bb, self.T0fc = model, q, corners, T0bb, T0fc
        self.cols = cols
        self.k = len(cols)
        self.offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
        self.eiv = eiv
        self.nq = model.n if eiv else 0
        self.jcols = cols + (self.offsets if eiv else [])
        self.theta0 = theta0
        self.refine = refine_idx
        self.p = int(refine_idx.size)
        self.prior_std = prior_std
        self.weights = np.ones(corners.n)  # per-corner weights (robust loss; 0 = rejected)
        self.N = q.shape[0]

    @overload
    def evaluate(self, s: _State, sig_px: float, sig_q: float, with_jac: Literal[True]) -> _EvalJ: ...
    @overload
    def evaluate(self, s: _State, sig_px: float, sig_q: float, with_jac: Literal[False]) -> _Eval: ...

    def evaluate(self, s: _State, sig_px: float, sig_q: float, with_jac: bool) -> _Eval | _EvalJ:
        """Whitened costs at s; with_jac: also the normal-equation blocks (an ``_EvalJ``)."""
        m, c = self.model, self.c
        qq = self.q + s.dq if self.eiv else self.q
        sw = np.sqrt(self.weights) / sig_px
        cost_q = float(np.sum(s.dq * s.dq)) / sig_q**2 if self.eiv else 0.0
        dth: F64 = (s.theta[self.refine] - self.theta0[self.refine]) / self.prior_std if self.p else np.zeros(0)
        cost_th = float(dth @ dth)
        if not with_jac:
            res = _pixel_residuals(m.predict(qq, s.x, self.T0bb, self.T0fc), c, s.theta, sw)
            cost_px = float(np.sum(res * res))
            return _Eval(cost_px + cost_q + cost_th, cost_px, cost_q, cost_th, res)
        T, J = m.jacobian(qq, s.x, self.T0bb, self.T0fc, cols=self.jcols)
        res, Pc, pr = _pixel_terms(T, c, s.theta, sw, self.p > 0)
        cost_px = float(np.sum(res * res))
        H = np.add.reduceat(np.einsum("cai,caj->cij", Pc, Pc), c.start, axis=0)  # (N, 6, 6)
        g = np.add.reduceat(np.einsum("cai,ca->ci", Pc, res), c.start, axis=0)  # (N, 6)
        k, p = self.k, self.p
        Jx = J[:, :, :k]
        JxH = np.einsum("nai,nab->nib", Jx, H)  # (N, k, 6)
        mdim = k + p
        Ayy = np.zeros((mdim, mdim))
        gy = np.zeros(mdim)
        Ayy[:k, :k] = np.einsum("nib,nbj->ij", JxH, Jx)
        gy[:k] = np.einsum("nai,na->i", Jx, g)
        if p:
            assert pr.d_uv_d_theta is not None  # asked for when p > 0
            Q = pr.d_uv_d_theta[:, :, self.refine] * sw[:, None, None]  # (C, 2, p)
            E = np.add.reduceat(np.einsum("cai,caj->cij", Pc, Q), c.start, axis=0)  # (N, 6, p)
            Ayy[:k, k:] = np.einsum("nbi,nbj->ij", Jx, E)
            Ayy[k:, :k] = Ayy[:k, k:].T
            Ayy[k:, k:] = np.einsum("cai,caj->ij", Q, Q) + np.diag(1.0 / self.prior_std**2)
            gy[k:] = np.einsum("cai,ca->i", Q, res) + dth / self.prior_std
        Aqq = np.zeros((self.N, 0, 0))
        Ayq = np.zeros((self.N, mdim, 0))
        gq = np.zeros((self.N, 0))
        if self.eiv:
            Jq = J[:, :, k:]
            HJq = H @ Jq  # (N, 6, n)
            Aqq = np.swapaxes(Jq, 1, 2) @ HJq
            Aqq[:, np.arange(self.nq), np.arange(self.nq)] += 1.0 / sig_q**2
            Ayq = np.zeros((self.N, mdim, self.nq))
            Ayq[:, :k] = JxH @ Jq
            if p:
                Ayq[:, k:] = np.swapaxes(E, 1, 2) @ Jq
            gq = np.einsum("nai,na->ni", Jq, g) + s.dq / sig_q**2
        return _EvalJ(cost_px + cost_q + cost_th, cost_px, cost_q, cost_th, res,
                      Ayy, gy, Aqq, Ayq, gq, H, g, Pc)

    def step(self, s: _State, dy: F64, dqs: F64) -> _State:
        x = s.x.copy()
        x[self.cols] += dy[:self.k]
        th = s.theta.copy()
        if self.p:
            th[self.refine] += dy[self.k:]
        dq = s.dq + dqs if self.eiv else s.dq
        return _State(x, th, dq)


class _Behind(Exception):
    """A board point ended up behind the camera at a trial point (the step is rejected)."""


def _schur(ev: _EvalJ, lam: float, Dy: F64, eiv: bool) -> tuple[F64, F64, F64, F64]:
    """Reduced system of the damped normal equations. Returns (S (m, m) in scaled coordinates,
    b (m,) scaled, Ainv (N, n, n), K = Ayq Ainv (N, m, n)); n = 0 without joint unknowns."""
    S = ev.Ayy.copy()
    b = ev.gy.copy()
    Ainv: F64 = np.zeros_like(ev.Aqq)
    K: F64 = np.zeros_like(ev.Ayq)
    if eiv:
        Aqq = ev.Aqq
        if lam > 0:
            Aqq = Aqq.copy()
            n = Aqq.shape[1]
            Aqq[:, np.arange(n), np.arange(n)] *= 1.0 + lam
        Ainv = np.asarray(np.linalg.inv(Aqq), dtype=np.float64)
        K = ev.Ayq @ Ainv
        S -= np.einsum("nij,nkj->ik", K, ev.Ayq)
        b -= np.einsum("nij,nj->i", K, ev.gq)
    S = S / np.outer(Dy, Dy)
    b = b / Dy
    return S, b, Ainv, K


def _solve_step(ev: _EvalJ, lam: float, Dy: F64, eiv: bool) -> tuple[F64, F64]:
    """Damped Gauss-Newton step (dy (m,), dq step (N, n)) of the reduced system."""
    S, b, Ainv, _K = _schur(ev, lam, Dy, eiv)
    if lam > 0:
        S = S + lam * np.diag(np.diag(S).clip(min=1e-300))
    dz = -np.linalg.solve(S, b)
    dy: F64 = dz / Dy
    dqs: F64 = np.zeros_like(ev.gq)
    if eiv:
        dqs = -np.einsum("nij,nj->ni", Ainv, ev.gq + np.einsum("nmi,m->ni", ev.Ayq, dy))
    return dy, dqs


def _inner_solve(pb: _Problem, s: _State, sig_px: float, sig_q: float, opt: ReprojectionOptions,
                 lim: F64, hist: list[float]) -> tuple[_State, _EvalJ, int, int, str]:
    """LM at fixed noise levels. Returns (state, evaluation with blocks, iterations, status, message)."""
    ev = pb.evaluate(s, sig_px, sig_q, True)
    hist.append(ev.cost)
    Dy = np.sqrt(np.maximum(np.diag(ev.Ayy), 1e-300))
    lam = 0.0
    status, message = STATUS_MAX_ITER, STATUS_TEXT[STATUS_MAX_ITER]
    it = 0
    for it in range(1, opt.max_iter + 1):
        gs = ev.gy / Dy
        if pb.eiv:
            # gradient test on the reduced problem (dq at their conditional optimum)
            _, bs, _, _ = _schur(ev, 0.0, Dy, True)
            gs = bs
        rn = np.sqrt(max(ev.cost, 1e-300))
        if float(np.abs(gs).max()) <= opt.gtol * rn:
            status, message = STATUS_GTOL, STATUS_TEXT[STATUS_GTOL]
            it -= 1
            break
        accepted = small = False
        for _ in range(opt.max_tries):
            try:
                dy, dqs = _solve_step(ev, lam, Dy, pb.eiv)
            except np.linalg.LinAlgError:
                lam = max(lam * opt.damping_up, opt.damping_start)
                continue
            dz = dy * Dy
            zn = float(np.linalg.norm(np.r_[s.x[pb.cols], s.theta[pb.refine]] * Dy))
            small = float(np.linalg.norm(dz)) <= opt.xtol * (zn + opt.xtol)
            s_new = pb.step(s, dy, dqs)
            try:
                ev_new = pb.evaluate(s_new, sig_px, sig_q, True)
                c_new = ev_new.cost if np.isfinite(ev_new.cost) else np.inf
            except _Behind:
                c_new = np.inf
            if c_new < ev.cost or (small and c_new <= ev.cost):
                accepted = True
                decrease = ev.cost - c_new
                s, ev = s_new, ev_new
                hist.append(ev.cost)
                lam = lam / opt.damping_down if lam > opt.damping_start * 1e-6 else 0.0
                break
            if small:
                break
            lam = max(lam * opt.damping_up, opt.damping_start)
        if accepted and (np.abs(s.x[pb.cols]) > lim).any():
            i = int(np.nonzero(np.abs(s.x[pb.cols]) > lim)[0][0])
            return s, ev, it, STATUS_DIVERGED, (
                f"diverged: {pb.model.candidates[pb.cols[i]].name} reached {s.x[pb.cols][i]:.3g} (limit {lim[i]:g}); "
                "the initial guess of the mounts or kinematics is too far off")
        if small:
            status, message = STATUS_XTOL, STATUS_TEXT[STATUS_XTOL]
            break
        if not accepted:
            return s, ev, it, STATUS_DIVERGED, (
                f"diverged: no step reduces the cost after {opt.max_tries} damping increases (cost {ev.cost:.3g})")
        if decrease <= opt.ftol * (ev.cost + decrease):
            status, message = STATUS_FTOL, STATUS_TEXT[STATUS_FTOL]
            break
    return s, ev, it, status, message


@dataclass(frozen=True)
class _Stats:
    Syy: F64  # (m, m) covariance of y (natural units, not scaled by sigma2)
    h_q: float  # hat-matrix trace of the encoder prior rows
    h_th: float  # ... of the intrinsics prior rows
    S: F64  # undamped reduced normal matrix (natural units)


def _statistics(pb: _Problem, ev: _EvalJ) -> _Stats:
    m = pb.k + pb.p
    S, _, Ainv, K = _schur(ev, 0.0, np.ones(m), pb.eiv)
    Syy = np.asarray(np.linalg.inv(S), dtype=np.float64)
    h_q = 0.0
    if pb.eiv:
        # diag blocks of the full inverse: Ainv_i + K_i^T Syy K_i; trace / sigma_q^2 handled by caller
        h_q = float(np.trace(Ainv, axis1=1, axis2=2).sum() + np.einsum("nmi,mk,nki->", K, Syy, K))
    h_th = float(np.sum(np.diag(Syy)[pb.k:] / pb.prior_std**2)) if pb.p else 0.0
    return _Stats(Syy, h_q, h_th, S)


# ---------------------------------------------------------------------------------------------
# Identifiability of the intrinsics
# ---------------------------------------------------------------------------------------------

STRUCTURAL_TOL = 1e-6  # geometric sine below which an intrinsic is a combination of the others
PRIOR_RATIO_FIXED = 10.0  # data std / prior std above which the shots add nothing: held fixed
WEAK_SINE = 0.1  # geometric sine below which a near-redundancy is reported


@dataclass(frozen=True)
class IntrinsicStatus:
    """One refinable intrinsic.

    status: "estimated" (the shots determine it better than its prior), "prior" (mostly set by
    its prior: data_std > prior_std) or "fixed" (held at the given value: structurally redundant,
    or the shots determine it more than PRIOR_RATIO_FIXED times worse than the prior).
    sine: geometric separation (sine of the angle between its pixel column and the span of the
    robot/mount parameters and of the intrinsics before it, joint readings exact; 0 = redundant);
    related: the parameters its pixel column resembles most (pairwise |cosine| > 0.3, largest
    first); data_std: its marginal 1 sigma
    from the shots alone (joint readings as nuisance, no prior; inf when not determined);
    prior_std; reason: one line."""

    name: str
    status: str
    sine: float
    related: tuple[str, ...]
    data_std: float
    prior_std: float
    reason: str


@dataclass(frozen=True)
class IntrinsicsIdentifiability:
    """The intrinsics analysis of a reprojection run (``analyse_intrinsics``)."""

    entries: tuple[IntrinsicStatus, ...]

    @property
    def fixed(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entries if e.status == "fixed")

    @property
    def weak(self) -> tuple[IntrinsicStatus, ...]:
        """Near-redundancies worth reporting (geometric sine below WEAK_SINE)."""
        return tuple(e for e in self.entries if e.sine < WEAK_SINE)

    def lines(self) -> list[str]:
        """Report lines: every fixed or prior-dominated intrinsic and every near-redundancy."""
        out = [e.reason for e in self.entries if e.status != "estimated" or e.sine < WEAK_SINE]
        return out or ["every refined intrinsic is determined by the shots better than by its prior"]


def _kind_of(name: str, related: Sequence[str]) -> str:
    rot = [r for r in related if r.startswith("camera.r")]
    if name in ("cx", "cy") and rot:
        return " (principal point against the mount rotation)"
    if name in ("fx", "fy") and any(r in ("camera.tz", "fx", "fy") or r.endswith(".tz") for r in related):
        return " (focal length against distance)"
    return ""


def analyse_intrinsics(pb: _Problem, x: F64, sig_px: float, sig_q: float) -> IntrinsicsIdentifiability:
    """Geometric redundancies and statistical support of the refined intrinsics of ``pb`` at the
    model state x and the nominal intrinsics (see ``IntrinsicStatus``)."""
    m, k, p = pb.model, pb.k, pb.p
    names = [m.candidates[c].name for c in pb.cols] + [theta_names(pb.theta0.size - 4)[i] for i in pb.refine]
    # geometric Gram matrix of the pixel columns (joint readings exact), priors removed
    pg = _Problem(m, pb.q, pb.c, pb.T0bb, pb.T0fc, pb.cols, pb.theta0, pb.refine, pb.prior_std, False)
    pg.weights = pb.weights
    ev = pg.evaluate(_State(x, pb.theta0.copy(), np.zeros((pb.N, 0))), sig_px, 1.0, True)
    G = ev.Ayy.copy()
    G[k:, k:] -= np.diag(1.0 / pb.prior_std**2)
    d = np.sqrt(np.maximum(np.diag(G), 1e-300))
    A = G / np.outer(d, d)
    # statistical: marginal information of the shots (joint readings as nuisance), no prior
    if pb.eiv:
        es = pb.evaluate(_State(x, pb.theta0.copy(), np.zeros((pb.N, pb.nq))), sig_px, sig_q, True)
        S = _schur(es, 0.0, np.ones(k + p), True)[0]
    else:
        S = ev.Ayy.copy()
    S[k:, k:] -= np.diag(1.0 / pb.prior_std**2)
    Ds = np.sqrt(np.maximum(np.diag(S), 1e-300))
    try:
        Sinv = np.linalg.inv(S / np.outer(Ds, Ds)) / np.outer(Ds, Ds)
        data_std = np.sqrt(np.where(np.diag(Sinv)[k:] > 0, np.diag(Sinv)[k:], np.inf))
    except np.linalg.LinAlgError:
        data_std = np.full(p, np.inf)
    entries = []
    basis = list(range(k))
    for j in range(p):
        col = k + j
        Ab = A[np.ix_(basis, basis)]
        a = A[basis, col]
        beta = np.linalg.lstsq(Ab, a, rcond=1e-12)[0]
        sine = float(np.sqrt(max(1.0 - a @ beta, 0.0)))
        # the names it resembles most, by pairwise |cosine| (regression shares spread arbitrarily
        # over correlated robot parameters; the pairwise view says what it trades against)
        cos = np.abs(a)
        top = [basis[i] for i in np.argsort(-cos)[:3] if cos[i] > 0.3]
        related = tuple(names[t] for t in top)
        nm, ps, ds = names[col], float(pb.prior_std[j]), float(data_std[j])
        kind = _kind_of(nm, related)
        if sine < STRUCTURAL_TOL:
            status = "fixed"
            reason = (f"{nm}: fixed at the given value: redundant with {', '.join(related)}{kind} "
                      f"(geometric sine {sine:.2g}); no shot set can separate them")
        elif not np.isfinite(ds) or ds > PRIOR_RATIO_FIXED * ps:
            status = "fixed"
            reason = (f"{nm}: fixed at the given value: the shots determine it only to ±{ds:.3g}, more than "
                      f"{PRIOR_RATIO_FIXED:g}x its prior ±{ps:.3g}" + (f"; nearly redundant with {', '.join(related)}"
                                                                      f"{kind} (sine {sine:.2g})" if sine < WEAK_SINE else ""))
        elif ds > ps:
            status = "prior"
            reason = (f"{nm}: mostly set by its prior (shots ±{ds:.3g}, prior ±{ps:.3g})"
                      + (f"; nearly redundant with {', '.join(related)}{kind} (sine {sine:.2g})" if sine < WEAK_SINE else ""))
        else:
            status = "estimated"
            reason = (f"{nm}: estimated (shots ±{ds:.3g}, prior ±{ps:.3g})"
                      + (f"; nearly redundant with {', '.join(related)}{kind} (geometric sine {sine:.2g}), separated "
                         "by the shots' perspective and distortion" if sine < WEAK_SINE else ""))
        entries.append(IntrinsicStatus(nm, status, sine, related, ds, ps, reason))
        if status != "fixed":
            basis.append(col)
    return IntrinsicsIdentifiability(tuple(entries))


# ---------------------------------------------------------------------------------------------
# The entry point
# ---------------------------------------------------------------------------------------------


def _as_pose(T: ArrayLike, name: str) -> F64:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-6:
        raise CalibrationError(f"{name} must be a finite rigid (4, 4) transform")
    return T


def _resolve_refine(theta0: F64, prior: IntrinsicsPrior | None) -> tuple[NDArray[np.int64], F64]:
    if prior is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    names = theta_names(theta0.size - 4)
    unknown = [r for r in prior.refine if r not in names or r.startswith("tau")]
    if unknown:
        raise CalibrationError(f"cannot refine {unknown}: the camera's intrinsics are {list(names[:min(len(names), 16)])}")
    idx = np.array([names.index(r) for r in prior.refine], dtype=np.int64)
    order = np.argsort(idx)
    return idx[order], np.asarray(prior.std, dtype=np.float64)[order]


def identify_reprojection(  # noqa: C901 -- the solver in one place; named steps pending, as for identify() (issue 10)
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    *,
    params: Identifiability | Sequence[int] | None = None,
    options: ReprojectionOptions = ReprojectionOptions(),
    x0: ArrayLike | None = None,
    corner_weights: ArrayLike | None = None,
) -> ReprojectionResult:
    """Maximum-likelihood identification from the detected corners of image shots.

    q: (N, n) joint readings; meas: Measurements with corners, camera and board_points (image
    shots; T_board_camera, the PnP poses, only seed the pixel-noise estimate and the start);
    T0_*: (4, 4) nominal mounts (e.g. from Shah); params: the parameters to identify (default
    ``select_identifiable``); x0: start (default: the ``standard`` identification, a few ms).
    corner_weights: (C,) per-corner weights in [0, 1] in ``Corners`` order (robust loss; 0 drops
    a corner), default 1. Raises CalibrationError on invalid input; a failed solve is reported
    through status and message."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != model.n or not np.all(np.isfinite(q)):
        raise CalibrationError(f"q must be finite (N, {model.n}) joint values, got shape {q.shape}")
    if not isinstance(meas, Measurements):
        raise CalibrationError(f"meas must be calib.precondition.Measurements, got {type(meas).__name__}")
    if q.shape[0] != meas.n_shots:
        raise CalibrationError(f"q has {q.shape[0]} shots but meas has {meas.n_shots}")
    corners = Corners.from_measurements(meas)
    if meas.camera is None:
        raise CalibrationError("reprojection mode needs the camera intrinsics (Measurements.camera)")
    T0bb, T0fc = _as_pose(T0_board_base, "T0_board_base"), _as_pose(T0_flange_camera, "T0_flange_camera")
    if params is None:
        params = select_identifiable(model, q, T0bb, T0fc)
    cols = sorted(int(c) for c in (params.kept if isinstance(params, Identifiability) else params))
    if not cols or len(set(cols)) != len(cols) or not all(0 <= c < model.n_candidates for c in cols):
        raise CalibrationError(f"params must be distinct candidate indices in 0..{model.n_candidates - 1}, got {cols}")
    k = len(cols)
    theta0 = camera_theta(meas.camera)
    refine, prior_std = _resolve_refine(theta0, options.intrinsics)
    opt = options
    if x0 is None:
        r0 = identify(model, q, meas, T0bb, T0fc, preconditioner=standard(), params=cols)
        x = r0.x.copy() if r0.success else model.zeros()
    else:
        x = np.array(x0, dtype=np.float64)
        if x.shape != (model.n_candidates,) or not np.all(np.isfinite(x)):
            raise CalibrationError(f"x0 must be finite with shape ({model.n_candidates},), got {x.shape}")
    m_eq = 2 * corners.n
    if m_eq <= k + refine.size:
        raise CalibrationError(f"{corners.n} corners give {m_eq} equations for {k + refine.size} parameters")

    estimated = []
    sig_px = opt.pixel_sigma_px
    if sig_px is None:
        sig_px = max(pooled_pixel_sigma(meas), _MIN_SIGMA_PX)
        estimated.append("pixel_sigma_px")
    sig_q = opt.encoder_sigma_rad
    if sig_q is None:
        sig_q = 1e-5  # a typical encoder; the variance-component iteration moves it
        estimated.append("encoder_sigma_rad")
    eiv = sig_q > 0
    pb = _Problem(model, q, corners, T0bb, T0fc, cols, theta0, refine, prior_std, eiv)
    if corner_weights is not None:
        w = np.asarray(corner_weights, dtype=np.float64).reshape(-1)
        if w.shape != (corners.n,) or np.any(~np.isfinite(w)) or np.any(w < 0):
            raise CalibrationError(f"corner_weights must be ({corners.n},) finite and >= 0")
        pb.weights = w
    intr_id = None
    if refine.size:
        intr_id = analyse_intrinsics(pb, x, sig_px, sig_q)
        keep = np.array([e.status != "fixed" for e in intr_id.entries])
        refine, prior_std = refine[keep], prior_std[keep]
        pb = _Problem(model, q, corners, T0bb, T0fc, cols, theta0, refine, prior_std, eiv)
        pb.weights = w if corner_weights is not None else pb.weights
    names = tuple(model.candidates[c].name for c in cols)
    lim = np.where(model.angular[cols], opt.max_rotation_rad, opt.max_translation_m)
    s = _State(x, theta0.copy(), np.zeros((q.shape[0], pb.nq)))
    hist: list[float] = []
    total_it = 0
    n_vce = 0
    ev: _EvalJ | None = None
    try:
        s, ev, it, status, message = _inner_solve(pb, s, sig_px, sig_q, opt, lim, hist)
        total_it += it
        if status >= 0 and estimated:
            for n_vce in range(1, opt.vce_max_iter + 1):  # noqa: B007 -- the count is reported after the loop
                st = _statistics(pb, ev)
                n_par = k + refine.size + q.shape[0] * pb.nq
                h_q = st.h_q / sig_q**2 if eiv else 0.0
                r_px = m_eq - (n_par - h_q - st.h_th)
                change = 0.0
                if "pixel_sigma_px" in estimated and r_px > 0:
                    new = max(sig_px * np.sqrt(ev.cost_px / r_px), _MIN_SIGMA_PX)
                    change = max(change, abs(new**2 / sig_px**2 - 1.0))
                    sig_px = new
                if "encoder_sigma_rad" in estimated and eiv:
                    r_q = q.shape[0] * pb.nq - h_q
                    if r_q > 0.5:
                        new = max(np.sqrt(float(np.sum(s.dq * s.dq)) / r_q), _MIN_SIGMA_Q)
                        change = max(change, abs(new**2 / sig_q**2 - 1.0))
                        sig_q = new
                s, ev, it, status, message = _inner_solve(pb, s, sig_px, sig_q, opt, lim, hist)
                total_it += it
                if status < 0 or change < opt.vce_rtol:
                    break
    except _Behind:
        status, message = STATUS_DIVERGED, "diverged: board points behind the camera at the initial guess"
        ev = None
    if status < 0 or ev is None:
        return ReprojectionResult(
            x=s.x, params=tuple(cols), names=names, success=False, status=status, message=message,
            n_iter=total_it, cost=hist[-1] if hist else float("nan"), cost_history=tuple(hist),
            std=np.full(model.n_candidates, np.nan), corr=np.full((k, k), np.nan), cond=float("inf"),
            T_board_base=model.T_board_base(s.x, T0bb), T_flange_camera=model.T_flange_camera(s.x, T0fc),
            n_equations=m_eq, pixel_sigma_px=sig_px, encoder_sigma_rad=sig_q if eiv else 0.0,
            estimated=tuple(estimated), dq=s.dq, camera=meas.camera, vce_iterations=n_vce,
            intrinsics_identifiability=intr_id,
        )
    if intr_id is not None and pb.p:
        # the report's figures at the solution and the estimated noise (the fixing used the start)
        final = {e.name: e for e in analyse_intrinsics(pb, s.x, sig_px, sig_q if eiv else 1.0).entries}
        intr_id = IntrinsicsIdentifiability(tuple(final.get(e.name, e) if e.status != "fixed" else e
                                                  for e in intr_id.entries))
    st = _statistics(pb, ev)
    dof = m_eq - k - 0  # the priors add as many rows as unknowns (dq, intrinsics)
    sigma2 = ev.cost / dof
    Syy = st.Syy * sigma2
    Cx = Syy[:k, :k]
    sd = np.sqrt(np.maximum(np.diag(Cx), 0.0))
    std = np.full(model.n_candidates, np.nan)
    std[cols] = sd
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = Cx / np.outer(sd, sd)
        Dn = np.sqrt(np.diag(st.S))
        w = np.linalg.eigvalsh(st.S / np.outer(Dn, Dn))
    cond = float(np.sqrt(w[-1] / w[0])) if w[0] > 0 else float("inf")
    cam = theta_camera(s.theta, meas.camera) if refine.size else meas.camera
    res_px = ev.res * sig_px / np.sqrt(np.maximum(pb.weights, 1e-300))[:, None]
    res_px[pb.weights == 0] = 0.0
    sq = np.add.reduceat(np.sum(res_px**2, axis=1), corners.start)
    nw = np.add.reduceat((pb.weights > 0).astype(float), corners.start)
    return ReprojectionResult(
        x=s.x, params=tuple(cols), names=names, success=True, status=status, message=message,
        n_iter=total_it, cost=ev.cost, cost_history=tuple(hist), std=std, corr=corr, cond=cond,
        T_board_base=model.T_board_base(s.x, T0bb), T_flange_camera=model.T_flange_camera(s.x, T0fc),
        n_equations=m_eq, sigma2=sigma2,
        covariance=Cx, pixel_sigma_px=float(sig_px), encoder_sigma_rad=float(sig_q) if eiv else 0.0,
        estimated=tuple(estimated), dq=s.dq, camera=cam,
        intrinsics_names=tuple(theta_names(theta0.size - 4)[i] for i in refine),
        intrinsics_std=np.sqrt(np.maximum(np.diag(Syy)[k:], 0.0)), intrinsics_covariance=Syy[k:, k:],
        cross_covariance=Syy[:k, k:], rms_px=float(np.sqrt(np.sum(sq) / max(np.sum(nw), 1))),
        shot_rms_px=np.sqrt(sq / np.maximum(nw, 1)), vce_iterations=n_vce, intrinsics_identifiability=intr_id,
    )


# ---------------------------------------------------------------------------------------------
# Diagnostics at a solution (for the robust loss and the reports)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """Per-corner and per-shot residual statistics at a reprojection solution.

    corner_residual_px: (C, 2) projected minus detected px, in ``Corners`` order (rejected corners
    included). corner_residual_free_px: (C, 2) the same against each shot's own best camera pose
    (one weighted Gauss-Newton step in its pose twist from the model's), i.e. what is left once the
    shot's pose is free: a mis-detected corner shows here, a wrong joint reading does not.
    shot_pose_chi2: (N,) the shot's likelihood-ratio statistic against a free camera pose: the
    pixel cost it would save with its own pose (g^T H^-1 g) plus its joint-correction prior cost
    |dq|^2 / sigma_q^2, whitened; ~chi^2 with about 6 degrees of freedom when the model and the
    noise levels hold. shot_dq_sigma: (N, n) dq / sigma_q (zeros without joint unknowns)."""

    corner_residual_px: F64
    corner_residual_free_px: F64
    shot_pose_chi2: F64
    shot_dq_sigma: F64


def diagnostics(model: KinematicModel, q: ArrayLike, meas: Measurements, T0_board_base: ArrayLike,
                T0_flange_camera: ArrayLike, result: ReprojectionResult,
                corner_weights: ArrayLike | None = None, robust_c: float = 3.0) -> Diagnostics:
    """Residual statistics of ``result`` on these shots (the same inputs as the solve).
    robust_c: Cauchy constant (in units of the solution's pixel sigma) of the free-pose fit that
    gives corner_residual_free_px."""
    q = np.asarray(q, dtype=np.float64)
    corners = Corners.from_measurements(meas)
    cam = result.camera if result.camera is not None else meas.camera
    if cam is None:
        raise CalibrationError("diagnostics need the camera intrinsics (Measurements.camera)")
    theta = camera_theta(cam)
    eiv = result.encoder_sigma_rad > 0
    dq = result.dq if eiv else np.zeros((q.shape[0], 0))
    sig_q = result.encoder_sigma_rad if eiv else 1.0
    sig_px = result.pixel_sigma_px
    w = np.ones(corners.n) if corner_weights is None else np.asarray(corner_weights, dtype=np.float64).reshape(-1)
    T = model.predict(q + dq if eiv else q, result.x, T0_board_base, T0_flange_camera)
    raw = _pixel_residuals(T, corners, theta, np.ones(corners.n))
    # likelihood ratio against a free pose, same weights (least squares, like the fit)
    _, raw_free, _ = free_poses(T, corners, theta, sig_px, w)
    cost_model = np.add.reduceat(w * np.sum(raw**2, axis=1), corners.start) / sig_px**2
    cost_free = np.add.reduceat(w * np.sum(raw_free**2, axis=1), corners.start) / sig_px**2
    prior = np.sum(dq * dq, axis=1) / sig_q**2 if eiv else np.zeros(q.shape[0])
    # robust free pose for the corner test
    _, raw_rob, _ = free_poses(T, corners, theta, sig_px, np.where(w > 0, 1.0, 0.0), robust_c=robust_c)
    return Diagnostics(raw, raw_rob, np.maximum(cost_model - cost_free, 0.0) + prior,
                       dq / sig_q if eiv else np.zeros((q.shape[0], model.n)))


def information_covariance(model: KinematicModel, q: ArrayLike, meas: Measurements, T0_board_base: ArrayLike,
                           T0_flange_camera: ArrayLike, params: Sequence[int], x: ArrayLike, *,
                           pixel_sigma_px: float, encoder_sigma_rad: float) -> F64:
    """Inverse Fisher information (k, k) of x[params] at x for KNOWN noise levels (the
    Cramér-Rao bound of the reprojection model at x, the joint readings' corrections as nuisance
    with their prior; not scaled by any residual variance)."""
    q = np.asarray(q, dtype=np.float64)
    corners = Corners.from_measurements(meas)
    eiv = encoder_sigma_rad > 0
    if meas.camera is None:
        raise CalibrationError("information_covariance needs the camera intrinsics (Measurements.camera)")
    theta = camera_theta(meas.camera)
    pb = _Problem(model, q, corners, np.asarray(T0_board_base, float), np.asarray(T0_flange_camera, float),
                  list(params), theta, np.zeros(0, dtype=np.int64), np.zeros(0), eiv)
    ev = pb.evaluate(_State(np.asarray(x, dtype=np.float64), theta, np.zeros((q.shape[0], pb.nq))),
                     pixel_sigma_px, encoder_sigma_rad if eiv else 1.0, True)
    return _statistics(pb, ev).Syy
