"""Robust identification: a Huber or Cauchy loss with its scale from the data, and outlier
rejection of whole shots and single corners, each with the reason.

Two levels, tested in this order after every fit:

- Shot. A wrong joint reading, a board or camera knocked during the shot, or a board decoded one
  square off shifts the whole camera pose of that shot. Its statistic is the shot's
  likelihood-ratio chi^2 against a free pose (``calib.reprojection.diagnostics``; in the pose modes
  its pose error whitened by its covariance after the fit when the noise model is given, else its
  squared rows scaled by the degrees of freedom the fit leaves it: both ~chi^2_6 for a clean shot,
  however many parameters the fit takes up), divided by a robust scale s = median / median(chi^2_6). The worst
  shot is rejected when it exceeds the chi^2_6 quantile at the family-wise level ``shot_alpha`` (a
  Bonferroni bound over the shots); then the fit is redone without it and the test repeats.
- Corner (reprojection mode). A mis-detected corner (occlusion, clutter, a wrong id) shows as one
  large pixel residual. Residual norms t = |r| / s_px with s_px the robust pixel scale
  sqrt(median |r|^2 / median(chi^2_2)) (a MAD-type scale: |r|^2 / sigma^2 ~ chi^2_2);
  t^2 above the chi^2_2 quantile at ``corner_alpha`` / corners rejects the corner; the others get
  the loss's IRLS weight (Huber: min(1, c / t); Cauchy: 1 / (1 + (t / c)^2)) and the fit is
  iterated to a fixed point. A shot left with fewer than ``min_corners`` corners is rejected.

The reasons name the shot (its index in the given shots), the corner id, the value and the
threshold, and for shots the joint whose reading would explain the discrepancy when one does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.identify import IdentificationResult, identify
from calib.model import KinematicModel
from calib.precondition import Measurements, Preconditioner
from calib.reprojection import (
    Corners,
    ReprojectionOptions,
    ReprojectionResult,
    diagnostics,
    identify_reprojection,
)

F64 = NDArray[np.float64]
# The fit a robust solve wraps: reprojection mode or one of the pose modes.
R_co = TypeVar("R_co", ReprojectionResult, IdentificationResult, covariant=True)
# solve(q (N, n), measurements, shot weights (N,) or None, params) -> (fit, preconditioner whose rows are tested)
PoseSolve = Callable[[F64, Measurements, "F64 | None", "Sequence[int] | None"], tuple[IdentificationResult, Preconditioner]]

LOSSES = ("huber", "cauchy")


# Chi-square quantiles through scipy.special, imported when first needed: scipy.stats' import
# alone took ~0.5 s (1.7 s at load) of every `station calibrate`, which imports this module but
# runs no robust fit by default. The calls are the ones scipy.stats' chi2 makes (same values).


def _chi2_ppf(p: float, dof: int) -> float:
    from scipy.special import gammaincinv

    return float(2 * gammaincinv(dof / 2, p))


def _chi2_isf(p: float, dof: int) -> float:
    from scipy.special import chdtri

    return float(chdtri(dof, p))


@cache
def _med_chi2(dof: int) -> float:
    """The median of chi^2 with ``dof`` degrees of freedom (2: 2 ln 2)."""
    return _chi2_ppf(0.5, dof)


@dataclass(frozen=True)
class RobustOptions:
    """loss: "huber" | "cauchy". quadratic_fraction: the loss constant c_k is the chi_k quantile
    of this probability for a k-dimensional residual norm (k = 2 per corner, 6 per shot pose), so
    that fraction of clean residuals keeps full weight (0.95: c_2 = 2.45, c_6 = 3.55).
    corner_alpha / shot_alpha: family-wise probabilities of rejecting a clean corner / shot
    (Bonferroni over all of them). min_corners: fewest corners a shot may keep; min_shots: never
    reject below this many shots. max_rounds: fits at most (each rejection or weight update is one)."""

    loss: str = "huber"
    quadratic_fraction: float = 0.95
    corner_alpha: float = 1e-3
    shot_alpha: float = 1e-3
    min_corners: int = 6
    min_shots: int = 6
    max_rounds: int = 12

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise CalibrationError(f"unknown robust loss {self.loss!r} (choose from {', '.join(LOSSES)})")
        if not (0 < self.quadratic_fraction < 1):
            raise CalibrationError(f"RobustOptions.quadratic_fraction must be in (0, 1), got {self.quadratic_fraction}")
        for label, a in (("corner_alpha", self.corner_alpha), ("shot_alpha", self.shot_alpha)):
            if not (0 < a < 1):
                raise CalibrationError(f"RobustOptions.{label} must be in (0, 1), got {a}")

    def weights(self, t: F64, k: int) -> F64:
        """IRLS weights of standardised k-dimensional residual norms t (t^2 ~ chi^2_k when clean)."""
        c = float(np.sqrt(_chi2_ppf(self.quadratic_fraction, k)))
        if self.loss == "huber":
            return np.minimum(1.0, c / np.maximum(t, 1e-300))
        return 1.0 / (1.0 + (t / c) ** 2)

    def shot_threshold(self, n_shots: int) -> float:
        """chi^2_6 quantile a scaled shot statistic must exceed to be rejected."""
        return _chi2_isf(self.shot_alpha / max(n_shots, 1), 6)

    def corner_threshold(self, n_corners: int) -> float:
        """Standardised residual norm t above which a corner is rejected."""
        return float(np.sqrt(_chi2_isf(self.corner_alpha / max(n_corners, 1), 2)))


@dataclass(frozen=True)
class Rejection:
    """One rejected shot (corner None) or corner (its ChArUco id); shot is the index in the
    shots given to the robust solver."""

    shot: int
    corner: int | None
    reason: str


@dataclass(frozen=True, eq=False)
class RobustResult(Generic[R_co]):
    """result: the final fit on the kept shots (ReprojectionResult or IdentificationResult);
    kept: indices of the kept shots (ascending); rejections: shots first, then corners;
    corner_weights: (C,) final weights over all given shots' corners in ``Corners`` order (0 for
    rejected corners and the corners of rejected shots), None in the pose modes; shot_weights: (N,)
    in the pose modes (0 for rejected shots), None in reprojection mode; pixel_scale_px: robust
    pixel scale (NaN in the pose modes); shot_scale: robust scale of the shot statistic;
    rounds: fits made."""

    result: R_co
    kept: tuple[int, ...]
    rejections: tuple[Rejection, ...]
    corner_weights: F64 | None
    shot_weights: F64 | None
    pixel_scale_px: float
    shot_scale: float
    rounds: int

    @property
    def rejected_shots(self) -> tuple[int, ...]:
        return tuple(r.shot for r in self.rejections if r.corner is None)


def _explain_joint(model: KinematicModel, dq_sigma: F64, dq: F64) -> str:
    """'; the reading of joint J looks off by D rad' when one joint carries >= 80 % of the joint
    correction (dq / sigma_q) of a rejected shot."""
    if dq.size == 0:
        return ""
    a = np.abs(dq_sigma)
    j = int(np.argmax(a))
    # the shot is already judged inconsistent; name the joint when one carries most of the correction
    if a[j] ** 2 < 0.8 * float(np.sum(a * a)):
        return ""
    unit = "rad" if model.joint_types[j] == "revolute" else "m"
    # true = reading + dq, so the reading's error is -dq
    return f"; the reading of joint {model.joint_names[j]} looks off by about {-dq[j]:+.3g} {unit}"


def _pose_joint_hint(model: KinematicModel, q: F64, x: F64, T0bb: F64, T0fc: F64, e: F64) -> str:
    """The joint whose reading alone explains a pose error e (6,) (dP, w) best, if it does (>= 90 %)."""
    offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
    _, Jq = model.jacobian(q[None], x, T0bb, T0fc, cols=offsets)
    Jq = Jq[0]
    s = np.r_[np.ones(3), np.full(3, 0.2)]  # rotation to m at the 0.2 m standoff, so both count
    A, b = Jq * s[:, None], e * s
    best, best_fit, best_d = -1, 0.0, 0.0
    for j in range(model.n):
        a = A[:, j]
        d = float(a @ b / max(a @ a, 1e-300))
        fit = 1.0 - float(np.sum((b - d * a) ** 2)) / max(float(b @ b), 1e-300)
        if fit > best_fit:
            best, best_fit, best_d = j, fit, d
    if best < 0 or best_fit < 0.9:
        return ""
    unit = "rad" if model.joint_types[best] == "revolute" else "m"
    return f"; the reading of joint {model.joint_names[best]} looks off by about {-best_d:+.3g} {unit}"


# ---------------------------------------------------------------------------------------------
# Reprojection mode
# ---------------------------------------------------------------------------------------------


def robust_reprojection(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    *,
    params: Sequence[int] | None = None,
    options: ReprojectionOptions = ReprojectionOptions(),
    robust: RobustOptions = RobustOptions(),
) -> RobustResult[ReprojectionResult]:
    """``identify_reprojection`` with the robust loss and shot / corner rejection (module doc).
    Raises CalibrationError when too few shots or corners would be left."""
    q = np.asarray(q, dtype=np.float64)
    N = q.shape[0]
    corners = Corners.from_measurements(meas)
    T0bb = np.asarray(T0_board_base, dtype=np.float64)
    T0fc = np.asarray(T0_flange_camera, dtype=np.float64)
    w = np.ones(corners.n)
    kept = list(range(N))
    rejections: list[Rejection] = []
    corner_rej: dict[int, Rejection] = {}  # corner index -> rejection
    x_prev = None
    res = None
    s_px = s_shot = float("nan")
    rounds = 0
    thr_shot = robust.shot_threshold(N)
    while rounds < robust.max_rounds:
        rounds += 1
        sel = np.isin(corners.shot, kept)
        mk = meas.take(kept)
        res = identify_reprojection(model, q[kept], mk, T0bb, T0fc, params=params, options=options,
                                    x0=x_prev, corner_weights=w[sel])
        if not res.success:
            break
        x_prev = res.x
        if params is None:
            params = list(res.params)
        dg = diagnostics(model, q[kept], mk, T0bb, T0fc, res, corner_weights=w[sel])
        # -- corners, against their shot's own pose (a wrong joint reading does not show here)
        e = np.linalg.norm(dg.corner_residual_free_px, axis=1)
        idx = np.nonzero(sel)[0]  # corner indices of the kept shots
        live = w[idx] > 0
        s_px = float(np.sqrt(np.median(e[live] ** 2) / _med_chi2(2)))
        t = e / max(s_px, 1e-300)
        thr_c = robust.corner_threshold(int(live.sum()))
        new_w = w.copy()
        new_w[idx] = np.where(t > thr_c, 0.0, robust.weights(t, 2))
        new_w[idx[~live]] = 0.0
        fresh = np.nonzero((t > thr_c) & live)[0]
        for j in fresh:
            c = int(idx[j])
            sh = int(corners.shot[c])
            corner_rej[c] = Rejection(sh, int(corners.ids[c]), (
                f"shot {sh}, corner {int(corners.ids[c])}: residual {e[j]:.3g} px against the shot's own pose = "
                f"{t[j]:.3g} x the robust pixel scale {s_px:.3g} px (threshold {thr_c:.3g}): mis-detected"))
        left = np.bincount(corners.shot[new_w > 0], minlength=N)
        thin = [i for i in kept if left[i] < robust.min_corners]
        if thin and len(kept) - len(thin) >= robust.min_shots:
            for i in thin:  # a shot with too few corners left goes as a whole
                nrej = int(corners.count[i] - left[i])
                rejections.append(Rejection(i, None, (
                    f"shot {i}: {nrej} of its {int(corners.count[i])} corners rejected as mis-detected, "
                    f"{int(left[i])} left (need {robust.min_corners})")))
                kept.remove(i)
                for c in [c for c, r in corner_rej.items() if r.shot == i]:
                    del corner_rej[c]
            w = new_w
            continue
        change = float(np.max(np.abs(new_w - w))) if w.size else 0.0
        w = new_w
        if fresh.size or change >= 0.02:
            continue  # refit with the new corner weights before judging the shots
        # -- shots (corner weights settled)
        d = dg.shot_pose_chi2
        s_shot = max(float(np.median(d)) / _med_chi2(6), 1e-300)
        worst = int(np.argmax(d))
        if d[worst] / s_shot > thr_shot and len(kept) > robust.min_shots:
            i = kept[worst]
            hint = _explain_joint(model, dg.shot_dq_sigma[worst], res.dq[worst] if res.dq.size else np.zeros(0))
            rejections.append(Rejection(i, None, (
                f"shot {i}: camera pose inconsistent with the model and the other shots (chi^2 {d[worst]:.3g} = "
                f"{d[worst] / s_shot:.3g} x the robust scale {s_shot:.3g}; threshold {thr_shot:.3g}){hint}")))
            kept.remove(i)
            w[corners.shot == i] = 0.0
            for c in [c for c, r in corner_rej.items() if r.shot == i]:
                del corner_rej[c]
            continue
        break
    if res is None or not res.success:
        msg = res.message if res is not None else "no fit"
        raise CalibrationError(f"robust reprojection identification failed: {msg}")
    if len(kept) < N:
        w[~np.isin(corners.shot, kept)] = 0.0
    rej = rejections + sorted(corner_rej.values(), key=lambda r: (r.shot, r.corner))
    return RobustResult(res, tuple(kept), tuple(rej), w, None, s_px, s_shot, rounds)


# ---------------------------------------------------------------------------------------------
# Pose modes (standard, spherical, weighted, estimated variance components)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ShotWeighted:
    """A preconditioner with per-shot weights: rows of shot i times sqrt(w_i)."""

    inner: Preconditioner
    w: F64

    @property
    def name(self) -> str:
        return str(getattr(self.inner, "name", type(self.inner).__name__))

    @property
    def L(self) -> float:
        return float(getattr(self.inner, "L", 0.8))

    def residual(self, T_pred: F64, meas: Measurements) -> tuple[F64, F64]:
        r, J = self.inner.residual(T_pred, meas)
        s = np.sqrt(self.w)
        return np.asarray(r) * s[:, None], np.asarray(J) * s[:, None, None]


def _shot_leverage(A: F64, w: F64) -> F64:
    """Per-shot leverage h_i = w_i tr(A_i M^-1 A_i^T), M = sum w_i A_i^T A_i, of the whitened
    per-shot Jacobians A (N, m, k) under the fit's shot weights w (N,): the share of the shot's
    residual degrees of freedom the fitted parameters absorb (sum h_i = k)."""
    M = np.einsum("n,nai,naj->ij", w, A, A)
    Minv = np.linalg.pinv(M)
    return np.asarray(w * np.einsum("nai,ij,naj->n", A, Minv, A), dtype=np.float64)


def _studentise(d: F64, h: F64, dof: int = 6) -> F64:
    """Squared residual norms d (N,) of dof-row shots scaled to dof degrees of freedom: a shot
    whose rows the fit absorbs h_i of has E[d_i] = s (dof - h_i), so d_i dof / (dof - h_i) is
    comparable across shots and with the chi^2_dof quantile (with 30 parameters on 15 shots the
    fit absorbs a third of every shot's rows; unscaled, clean shots were rejected)."""
    return np.asarray(d * dof / np.maximum(dof - h, 0.5), dtype=np.float64)


def _whitened_fit_residuals(e: F64, C: F64, J: F64, Jf: F64, w: F64) -> F64:
    """e_i^T Cov(e_i)^-1 e_i per shot: the pose errors e (N, 6) of a fit whitened by their own
    covariance after the fit, so that they are ~chi^2_6 whatever the fit's metric.

    The measured poses carry errors of covariance C (N, 6, 6); the fit (rows with Jacobian Jf
    (N, m, 6) w.r.t. the pose twist, shot weights w) takes up dx = M^-1 sum_j w_j A_j^T Jf_j d_j,
    A = Jf J, M = sum w A^T A, so e_i = J_i dx - d_i has Cov = C_i - J_i G_i C_i - (.)^T
    + J_i Cx J_i^T with G_i = w_i M^-1 A_i^T Jf_i and Cx = sum_j G_j C_j G_j^T (first order). When
    the fit's metric is the test's (weighted), this is C_i - J_i M^-1 J_i^T; for standard or
    spherical fits the shots the fit over-trusts keep larger residuals, which this accounts for."""
    A = Jf @ J  # (N, m, k)
    Minv = np.linalg.pinv(np.einsum("n,nai,naj->ij", w, A, A))
    G = w[:, None, None] * (Minv[None] @ np.swapaxes(A, 1, 2) @ Jf)  # (N, k, 6)
    Cx = np.einsum("nia,nab,njb->ij", G, C, G)
    JGC = J @ G @ C
    Ce = C - JGC - np.swapaxes(JGC, 1, 2) + J @ Cx @ np.swapaxes(J, 1, 2)
    Ce = 0.5 * (Ce + np.swapaxes(Ce, 1, 2))
    lam, V = np.linalg.eigh(Ce)
    # directions the fit absorbs completely carry no test information: floor them, do not divide by ~0
    lam = np.maximum(lam, 1e-6 * lam[:, -1:])
    u = np.einsum("nai,na->ni", V, e)
    return np.asarray(np.sum(u * u / lam, axis=1), dtype=np.float64)


def _rows(pre: Preconditioner, T: F64, meas: Measurements) -> F64:
    if hasattr(pre, "delta"):
        return np.asarray(pre.delta(T, meas))
    return np.asarray(pre.residual(T, meas)[0])


def robust_identify(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    *,
    preconditioner: Preconditioner | None = None,
    params: Sequence[int] | None = None,
    robust: RobustOptions = RobustOptions(),
    solve: PoseSolve | None = None,
    test_cov: ArrayLike | None = None,
) -> RobustResult[IdentificationResult]:
    """A pose-mode identification (``calib.identify.identify`` with ``preconditioner``) with
    per-shot IRLS weights (the loss on t_i = sqrt(|r_i|^2 / s)) and the shot rejection of the
    module docstring on the squared residual rows |r_i|^2 of each shot. ``solve(q, meas, w, params)
    -> (result, preconditioner)``, when given, replaces the fit (e.g. the variance-component fit,
    whose preconditioner is only known after it): it must apply the shot weights w (N,) itself and
    return the unweighted preconditioner whose rows are tested. test_cov (N, 6, 6): when given,
    the shots are tested (and weighted) by e_i^T C_i^-1 e_i, e_i = (P - P~, log(R R~^T)) of the
    fit, instead of by the mode's own rows: rows in m and rad mixed (standard, spherical) are not
    chi^2 distributed, a pose error whitened by its noise model is. One of preconditioner and
    solve must be given."""
    if preconditioner is None and solve is None:
        raise CalibrationError("robust_identify needs a preconditioner or a solve function")
    q = np.asarray(q, dtype=np.float64)
    N = q.shape[0]
    T0bb = np.asarray(T0_board_base, dtype=np.float64)
    T0fc = np.asarray(T0_flange_camera, dtype=np.float64)
    w = np.ones(N)
    kept = list(range(N))
    rejections: list[Rejection] = []
    res = None
    s_shot = float("nan")
    thr_shot = robust.shot_threshold(N)
    rounds = 0

    def fit(idx: list[int], wk: F64) -> tuple[IdentificationResult, Preconditioner, Measurements]:
        mk = meas.take(idx)
        if solve is not None:
            res, pre_used = solve(q[idx], mk, wk, params)
            return res, pre_used, mk
        assert preconditioner is not None  # checked on entry
        pre = _ShotWeighted(preconditioner, wk)
        return identify(model, q[idx], mk, T0bb, T0fc, preconditioner=pre, params=params), preconditioner, mk

    while rounds < robust.max_rounds:
        rounds += 1
        res, pre_used, mk = fit(kept, w[kept])
        if not res.success:
            break
        if params is None:
            params = list(res.params)
        T, Jm = model.jacobian(q[kept], res.x, T0bb, T0fc, cols=list(params))
        if test_cov is not None:
            Tm = mk.T_board_camera
            e = np.concatenate([T[:, :3, 3] - Tm[:, :3, 3],
                                np.stack([_rotvec(T[j, :3, :3] @ Tm[j, :3, :3].T) for j in range(len(kept))])], axis=1)
            Ck = np.asarray(test_cov, dtype=np.float64)[kept]
            d = _whitened_fit_residuals(e, Ck, Jm, np.asarray(pre_used.residual(T, mk)[1], dtype=np.float64), w[kept])
        else:
            r, Jf = pre_used.residual(T, mk)
            r = np.asarray(r, dtype=np.float64)
            d = _studentise(np.sum(r * r, axis=1), _shot_leverage(np.asarray(Jf, dtype=np.float64) @ Jm, w[kept]))
        s_shot = max(float(np.median(d)) / _med_chi2(6), 1e-300)
        worst = int(np.argmax(d))
        if d[worst] / s_shot > thr_shot and len(kept) > robust.min_shots:
            i = kept[worst]
            Tm = mk.T_board_camera[worst]
            e = np.r_[T[worst, :3, 3] - Tm[:3, 3], _rotvec(T[worst, :3, :3] @ Tm[:3, :3].T)]
            hint = _pose_joint_hint(model, q[i], res.x, T0bb, T0fc, e)
            rejections.append(Rejection(i, None, (
                f"shot {i}: camera pose inconsistent with the model and the other shots (squared residual "
                f"{d[worst]:.3g} = {d[worst] / s_shot:.3g} x the robust scale {s_shot:.3g}; threshold "
                f"{thr_shot:.3g}; pose error {np.linalg.norm(e[:3]) * 1e3:.3g} mm, "
                f"{np.linalg.norm(e[3:]) * 1e3:.3g} mrad){hint}")))
            kept.remove(i)
            w[i] = 0.0
            continue
        new_w = w.copy()
        new_w[kept] = robust.weights(np.sqrt(d / s_shot), 6)
        change = float(np.max(np.abs(new_w[kept] - w[kept])))
        w = new_w
        if change < 0.02:
            break
    if res is None or not res.success:
        msg = res.message if res is not None else "no fit"
        raise CalibrationError(f"robust identification failed: {msg}")
    return RobustResult(res, tuple(kept), tuple(rejections), None, w, float("nan"), s_shot, rounds)


def _rotvec(R: F64) -> F64:
    from calib.se3 import R_to_rotvec

    return R_to_rotvec(R)
