"""Variance components for measured-pose datasets (``T_board_camera`` given, no images).

The seed weighs the rotation rows against the position rows with a fixed lever L = 0.8 m and
treats every shot alike. Here the pose error of shot i, e_i = (P - P~ (m), log(R R~^T) (rad)) in
the board frame, gets the covariance

    Sigma_i = sigma_p^2 diag(I3, 0) + sigma_r^2 diag(0, I3) + sigma_q^2 J_q,i J_q,i^T

(measurement noise of the position and of the rotation, and the joint-reading noise through the
joint Jacobian J_q,i (6, n) at that shot's configuration, which makes the noise differ from shot
to shot), and the three variances are estimated from the residuals with Foerstner's iteration
(REML in the linearised model): theta_k <- theta_k (u^T Q_k u) / tr(P Q_k), u = Sigma^-1 e,
P = Sigma^-1 - Sigma^-1 A N^-1 A^T Sigma^-1, re-solving the weighted identification
(``calib.precondition.Weighted`` with Sigma_i as the covariance, no floors) between updates.

A component whose redundancy share tr(P Q_k) theta_k stays below ``min_redundancy`` is not
separable from the others on these shots and is dropped (the message says so). When the estimation
cannot run (too little redundancy, no convergence, a failed fit) the fixed lever L = 0.8 m of the
standard delta is the named fall-back: ``PoseNoise.fallback`` holds the reason.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.identify import Identifiability, IdentificationResult, identify
from calib.model import KinematicModel
from calib.precondition import (
    DEFAULT_L,
    Measurements,
    Preconditioner,
    Weighted,
    _rotvec,
    so3_left_jacobian_inv,
    standard,
)
from calib.robust import _ShotWeighted

F64 = NDArray[np.float64]

NAME = "variance"
COMPONENTS = ("position", "rotation", "encoder")


@dataclass(frozen=True)
class PoseNoise:
    """Estimated (or fall-back) noise model of a measured-pose dataset.

    sigma_position_m, sigma_rotation_rad: measurement noise per axis; sigma_encoder_rad: joint
    reading noise (rad; m for prismatic joints); 0 for a dropped component. redundancy: the
    components' redundancy shares (sum = 6 N - k). iterations: updates made. fallback: "" when
    estimated, else why the fixed lever was used. notes: dropped components and why.
    L_equivalent_m: the standard delta's lever that gives the same position / rotation weighting,
    4 sigma_p / sigma_r (NaN when a component is 0)."""

    sigma_position_m: float
    sigma_rotation_rad: float
    sigma_encoder_rad: float
    redundancy: tuple[float, float, float]
    iterations: int
    fallback: str = ""
    notes: tuple[str, ...] = ()

    @property
    def L_equivalent_m(self) -> float:
        if self.sigma_position_m > 0 and self.sigma_rotation_rad > 0:
            return 4.0 * self.sigma_position_m / self.sigma_rotation_rad
        return float("nan")

    def describe(self) -> str:
        """One line for reports."""
        if self.fallback:
            return f"fixed lever L = {DEFAULT_L:g} m (fall-back: {self.fallback})"
        s = (f"estimated from the residuals: position {self.sigma_position_m * 1e6:.3g} µm, rotation "
             f"{self.sigma_rotation_rad * 1e6:.3g} µrad, joint readings {self.sigma_encoder_rad * 1e6:.3g} µrad "
             f"(1 sigma; equivalent lever L = {self.L_equivalent_m:.3g} m)")
        if self.notes:
            s += "; " + "; ".join(self.notes)
        return s


def _joint_jacobian(model: KinematicModel, q: F64, x: F64, T0bb: F64, T0fc: F64) -> F64:
    offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
    return model.jacobian(q, x, T0bb, T0fc, cols=offsets)[1]


def _components(Jq: F64) -> F64:
    """Q (3, N, 6, 6): position, rotation and encoder structure matrices per shot."""
    N = Jq.shape[0]
    Q = np.zeros((3, N, 6, 6))
    Q[0, :, [0, 1, 2], [0, 1, 2]] = 1.0
    Q[1, :, [3, 4, 5], [3, 4, 5]] = 1.0
    Q[2] = Jq @ np.swapaxes(Jq, 1, 2)
    return Q


def identify_variance_components(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    *,
    params: Sequence[int] | None = None,
    shot_weights: ArrayLike | None = None,
    max_iter: int = 60,
    rtol: float = 1e-3,
    min_redundancy: float = 0.5,
) -> tuple[IdentificationResult, PoseNoise, Preconditioner]:
    """Identify with the estimated noise model (module docstring). shot_weights (N,): robust
    per-shot weights (Sigma_i / w_i), default 1. Returns (result, noise model, the unweighted
    preconditioner of the final fit — ``Weighted`` on the estimated covariances, or the standard
    delta on the fall-back)."""
    q = np.asarray(q, dtype=np.float64)
    T0bb = np.asarray(T0_board_base, dtype=np.float64)
    T0fc = np.asarray(T0_flange_camera, dtype=np.float64)
    N = q.shape[0]
    w = np.ones(N) if shot_weights is None else np.asarray(shot_weights, dtype=np.float64).reshape(N)
    pre0 = standard(DEFAULT_L)

    def fallback(reason: str) -> tuple[IdentificationResult, PoseNoise, Preconditioner]:
        r = identify(model, q, meas, T0bb, T0fc, preconditioner=_ShotWeighted(pre0, w), params=params)
        return r, PoseNoise(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), 0, reason), pre0

    r0 = identify(model, q, meas, T0bb, T0fc, preconditioner=pre0, params=params)
    if not r0.success:
        return fallback(f"the standard fit failed ({r0.message})")
    k = len(r0.params)
    if 6 * N - k < 12:
        return fallback(f"{N} shots leave {6 * N - k} residual degrees of freedom (need >= 12)")
    params = list(r0.params)
    T = model.predict(q, r0.x, T0bb, T0fc)
    Tm = meas.T_board_camera
    ep = T[:, :3, 3] - Tm[:, :3, 3]
    er = _rotvec(T[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2))
    # start: each component explains a third of the residual variance
    th = np.array([np.mean(ep**2) / 3.0, np.mean(er**2) / 3.0, 0.0])
    Jq = _joint_jacobian(model, q, r0.x, T0bb, T0fc)
    Q = _components(Jq)
    tq = np.trace(Q[2], axis1=1, axis2=2).mean()  # typical J_q J_q^T scale
    th[2] = (np.mean(ep**2) * 3 + np.mean(er**2) * 3) / 3.0 / max(tq, 1e-300)
    active = np.ones(3, bool)
    notes: list[str] = []
    res = r0
    red = np.zeros(3)
    it = 0
    x = r0.x
    total = float(np.mean(np.einsum("k,knii->n", th, Q)))  # typical total variance per shot
    neg = np.zeros(3, dtype=int)
    for it in range(1, max_iter + 1):  # noqa: B007 -- the count is reported after the loop
        Sig = np.einsum("k,knij->nij", th * active, Q) / w[:, None, None]
        mk = Measurements(Tm, cov=Sig)
        res = identify(model, q, mk, T0bb, T0fc, preconditioner=Weighted(0.0, 0.0, 1e-12), params=params, x0=x)
        if not res.success:
            return fallback(f"the weighted fit with the estimated covariances failed ({res.message})")
        x = res.x
        Tp, Jm = model.jacobian(q, x, T0bb, T0fc, cols=params)
        e = np.empty((N, 6))
        e[:, :3] = Tp[:, :3, 3] - Tm[:, :3, 3]
        e[:, 3:] = _rotvec(Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2))
        Je = Jm.copy()
        Je[:, 3:] = so3_left_jacobian_inv(e[:, 3:]) @ Jm[:, 3:]
        Si = np.linalg.inv(Sig)
        u = np.einsum("nij,nj->ni", Si, e)
        SiA = Si @ Je  # (N, 6, k)
        Ninv = np.linalg.inv(np.einsum("nai,naj->ij", Je, SiA))
        act = np.nonzero(active)[0]
        Qw = Q[act] / w[None, :, None, None]
        SQ = Si[None] @ Qw  # (a, N, 6, 6) Sigma^-1 Q_k
        B = np.swapaxes(SiA, 1, 2)[None] @ Qw @ SiA[None]  # (a, N, k, k)
        Bs = B.sum(axis=1)  # (a, k, k)
        # tr(P Q_k) and the REML score / Fisher information (block-diagonal Sigma, low-rank P part)
        trPQ = np.trace(SQ, axis1=2, axis2=3).sum(axis=1) - np.sum(Ninv[None] * np.swapaxes(Bs, 1, 2), axis=(1, 2))
        quad = np.sum((Qw @ u[None, :, :, None])[..., 0] * u[None], axis=(1, 2))
        AtSQ = np.swapaxes(SiA, 1, 2)[None] @ Qw  # (a, N, k, 6): A^T Si Q_k
        SQA = SQ @ SiA[None]  # (a, N, 6, k): Si Q_k Si A
        NB = Ninv[None] @ Bs  # (a, k, k)
        F = np.empty((act.size, act.size))
        for a in range(act.size):
            for b in range(a, act.size):
                # tr(P Q_a P Q_b) = tr(Si Qa Si Qb) - 2 tr(Ninv A^T Si Qa Si Qb Si A) + tr(Ninv Ba Ninv Bb)
                t1 = float(np.sum(SQ[a] * np.swapaxes(SQ[b], 1, 2)))
                t2 = float(np.sum(Ninv * (AtSQ[a] @ SQA[b]).sum(axis=0).T))
                t3 = float(np.sum(NB[a] * NB[b].T))
                F[a, b] = F[b, a] = 0.5 * (t1 - 2.0 * t2 + t3)
        red[act] = th[act] * trPQ
        score = 0.5 * (quad - trPQ)
        try:
            step = np.linalg.solve(F, score)
        except np.linalg.LinAlgError:
            step = th[act] * (quad / trPQ - 1.0)  # Foerstner's multiplicative update
        new = th.copy()
        new[act] = th[act] + step
        bad = new[act] <= 0
        # a step below zero: the REML optimum is at (or near) the boundary; shrink, and after three
        # such steps in a row take the boundary (the component is left out)
        neg[act[bad]] += 1
        neg[act[~bad]] = 0
        new[act[bad]] = 0.1 * th[act[bad]]
        for _a, c in enumerate(act):
            if red[c] < min_redundancy or neg[c] >= 3 or new[c] * np.trace(Q[c, 0]) < 1e-8 * total:
                active[c] = False
                new[c] = 0.0
                why = (f"not separable from the others on these shots (redundancy {red[c]:.2g})"
                       if red[c] < min_redundancy else "estimated at zero (the likelihood is largest without it)")
                notes.append(f"{COMPONENTS[c]} noise {why}; left out")
        if not active.any():
            return fallback("no noise component is estimable")
        change = float(np.max(np.abs(new[active] / np.maximum(th[active], 1e-300) - 1.0))) if active.any() else 0.0
        dropped = bool(np.any(active[act] != True))  # noqa: E712
        th = new
        if change < rtol and not dropped:
            break
    else:
        return fallback(f"the variance components did not converge in {max_iter} iterations")
    # final fit at the converged components
    Sig = np.einsum("k,knij->nij", th * active, Q)
    pre = Weighted(0.0, 0.0, 1e-12)
    res = identify(model, q, Measurements(Tm, cov=Sig), T0bb, T0fc, preconditioner=_ShotWeighted(pre, w),
                   params=params, x0=x)
    if not res.success:
        return fallback(f"the final weighted fit failed ({res.message})")
    noise = PoseNoise(float(np.sqrt(th[0])), float(np.sqrt(th[1])), float(np.sqrt(th[2])),
                      (float(red[0]), float(red[1]), float(red[2])), it, "", tuple(notes))
    return res, noise, _Bound(pre, Measurements(Tm, cov=Sig))


@dataclass(frozen=True)
class _Bound:
    """The weighted preconditioner bound to the estimated covariances (its rows for any subset of
    the shots it was built on are taken by index order)."""

    inner: Weighted
    meas: Measurements
    name: str = NAME

    @property
    def L(self) -> float:
        return DEFAULT_L

    def _bound(self, meas: Measurements) -> Measurements:
        return Measurements(meas.T_board_camera, cov=self.meas.cov)

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        return self.inner.residual(T_pred, self._bound(meas))

    def delta(self, T_pred: F64, meas: Measurements) -> F64:
        return self.inner.delta(T_pred, self._bound(meas))


def _decreasing_root(g: Callable[[float], float], lo: float, hi: float) -> float:
    """The root of a decreasing g on [lo, hi] (g(lo) > 0 >= g(hi)), by bisection down to adjacent
    floats. ~50 evaluations of a cheap g, and no scipy.optimize import (~0.35 s CPU, more than
    the whole search took with brentq)."""
    while True:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:  # no float left between them
            return hi
        if g(mid) > 0:
            lo = mid
        else:
            hi = mid


def encoder_sigma_unit_variance(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    pre: Weighted,
    params: Sequence[int] | Identifiability,
    *,
    hi: float = 1e-3,
    rtol: float = 1e-3,
    max_outer: int = 8,
    step_sigma_tol: float = 1e-3,
) -> tuple[float, IdentificationResult]:
    """The joint-reading noise sigma_q (rad) for which the weighted fit with sigma_q^2 J_q J_q^T added
    to the PnP covariances has normalised residual variance 1 — the same definition as
    ``station.calibrate.estimate_encoder_sigma`` (bisection, ~14 solves), found in two solves.

    The fit at s = 0 gives the residuals e and their Jacobian J at its solution. Linearised there,
    the refit at any s costs nothing to evaluate: sigma^2_hat(s) = min_dx sum_i (e_i + J_i dx)^T
    (C_i + s^2 Q_i)^-1 (e_i + J_i dx) / (m - k), a small k x k solve per trial s, and monotone in s
    (each term shrinks as s grows, and so does their minimum over dx), so its root is a cheap 1-D
    search. The fit at that root starts at the linearised solution x + dx, which is already within
    the model's nonlinearity of the answer (one or two evaluations); the linearisation is redone at
    the new solution only while sigma^2_hat there is off 1 by more than rtol. Both fits stop when the
    next Gauss-Newton step is below ``step_sigma_tol`` standard deviations of the estimate
    (``SolverOptions.step_sigma_tol``: digits far below the noise are not computed). 0 when the PnP
    covariances alone give sigma^2_hat <= 1, hi when even hi does not. Returns (sigma_q, the fit at
    sigma_q)."""

    from calib.identify import SolverOptions

    q = np.asarray(q, dtype=np.float64)
    T0bb = np.asarray(T0_board_base, dtype=np.float64)
    T0fc = np.asarray(T0_flange_camera, dtype=np.float64)
    cols = list(params.kept) if isinstance(params, Identifiability) else list(params)
    C = pre.covariance(meas)
    Jq = _joint_jacobian(model, q, model.zeros(), T0bb, T0fc)
    Q = Jq @ np.swapaxes(Jq, 1, 2)
    floors = Weighted(0.0, 0.0, 0.0)  # C already holds the floors (and Q is a Gram matrix: C + s^2 Q stays PD)
    opts = SolverOptions(step_sigma_tol=step_sigma_tol)
    Tm = meas.T_board_camera

    def fit(s: float, x0: F64 | None) -> IdentificationResult:
        m = Measurements(Tm, cov=C + s * s * Q)
        return identify(model, q, m, T0bb, T0fc, preconditioner=floors, params=cols, x0=x0, options=opts)

    r = fit(0.0, None)
    if not r.success or r.sigma2 <= 1.0:
        return 0.0, r
    dof = r.n_equations - len(cols)
    s = 0.0
    # C_i + s^2 Q_i = L_i (I + s^2 U_i Lam_i U_i^T) L_i^T (C_i = L_i L_i^T, L_i^-1 Q_i L_i^-T = U_i Lam_i U_i^T):
    # in the rotated whitened rows V_i = U_i^T L_i^-1 the weight of each row is 1 / (1 + s^2 lam), so a
    # trial s costs one weighted (6N x (1 + k)) Gram product
    Li = np.linalg.inv(np.linalg.cholesky(C))
    lam, U = np.linalg.eigh(Li @ Q @ np.swapaxes(Li, 1, 2))
    V = np.swapaxes(U, 1, 2) @ Li  # (N, 6, 6)
    lam = np.maximum(lam, 0.0).reshape(-1)
    for _ in range(max_outer):
        # the residuals and their Jacobian at this fit's solution (the weighted error's rows)
        T, Jm = model.jacobian(q, r.x, T0bb, T0fc, cols=cols)
        e = np.concatenate([T[:, :3, 3] - Tm[:, :3, 3], _rotvec(T[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2))],
                           axis=1)
        Je = Jm.copy()
        Je[:, 3:] = so3_left_jacobian_inv(e[:, 3:]) @ Jm[:, 3:]
        Z = (V @ np.concatenate([e[:, :, None], Je], axis=2)).reshape(-1, 1 + len(cols))  # (6N, 1 + k)

        def linearised(log_s: float, Z: F64 = Z) -> tuple[float, F64]:  # Z bound: this iteration's
            """(sigma^2_hat - 1 of the linearised refit at s = exp(log_s), its step dx (k,))."""
            G = Z.T @ (Z / (1.0 + np.exp(2.0 * log_s) * lam)[:, None])  # [[e'Se, e'SJ], [J'Se, J'SJ]]
            dx = -np.linalg.solve(G[1:, 1:], G[1:, 0])
            return float(G[0, 0] + G[1:, 0] @ dx) / dof - 1.0, dx

        def g(log_s: float) -> float:
            return linearised(log_s)[0]

        lo_l, hi_l = np.log(1e-9), np.log(hi)
        if g(hi_l) > 0:
            s_new = hi
        elif g(lo_l) <= 0:
            s_new = 0.0
        else:
            s_new = float(np.exp(_decreasing_root(g, lo_l, hi_l)))
        x0 = r.x.copy()
        if s_new > 0:
            x0[cols] += linearised(np.log(s_new))[1]
        r = fit(s_new, x0)
        s = s_new
        if not r.success or s == 0.0 or s == hi or abs(r.sigma2 - 1.0) <= rtol:
            break
    return float(s), r
