"""Statistics for keeping a cell calibrated: is the model still right, is a new one better, which
of nested models do the data support. Pure math on arrays; no I/O.

- ``consistency``: are pose errors (N, 6) what their covariances (N, 6, 6) predict? The sum of
  e_i^T C_i^-1 e_i is chi-square with 6N degrees of freedom when they are.
- ``paired_improvement``: does a candidate beat a reference on the same held-out shots by more
  than the shot-to-shot scatter? One-sided paired t-test on the per-shot differences.
- ``step_change``: did something jump somewhere in acquisition order (a board or a mount that
  moved mid-acquisition)? A likelihood-ratio (F) test of a jump of that part from some shot on,
  over every split, on what the fit could not absorb; ``step_change_noise`` the same with the
  joint-reading noise of the residuals' covariance estimated under each alternative.
- ``kfold`` and ``choose_nested``: cross-validation folds, and the simplest of nested models that
  no richer one beats significantly on the cross-validated per-shot errors ("do no harm").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError

F64 = NDArray[np.float64]


# Distribution tails. scipy.special is imported where a chi-square or F tail is needed (its import
# costs ~0.4 s, scipy.stats' ~1 s), and the paired t-test, which `station calibrate`'s model choice
# runs, needs no scipy at all: Student's t with an integer number of degrees of freedom has a
# closed form. The calls are the ones scipy.stats' chi2 and f distributions make.


def _chi2_sf(x: float, dof: float) -> float:
    from scipy.special import chdtrc

    return float(chdtrc(dof, x))


def _chi2_isf(alpha: float, dof: float) -> float:
    from scipy.special import chdtri

    return float(chdtri(dof, alpha))


def _f_sf(x: float, dfn: float, dfd: float) -> float:
    from scipy.special import fdtrc

    return float(fdtrc(dfn, dfd, x))


def _f_isf(alpha: float, dfn: float, dfd: float) -> float:
    from scipy.special import fdtri

    return float(fdtri(dfn, dfd, 1.0 - alpha))


def t_sf(t: float, dof: int) -> float:
    """P(T >= t) for Student's t with an integer ``dof`` >= 1 degrees of freedom (no scipy).

    The finite series of Abramowitz & Stegun 26.7.3-4 for A = P(|T| <= |t|), theta = atan(|t| /
    sqrt(dof)): dof odd, A = (2 theta + 2 sin(theta) sum_k c_k cos^(2k+1)(theta)) / pi with c_0 = 1,
    c_k = c_(k-1) 2k / (2k + 1), k < (dof - 1) / 2; dof even, A = sin(theta) sum_k c_k
    cos^(2k)(theta) with c_0 = 1, c_k = c_(k-1) (2k - 1) / (2k), k < dof / 2. Accurate to ~1e-16
    absolute (a tail below that is 0)."""
    if dof < 1 or int(dof) != dof:
        raise CalibrationError(f"t_sf: dof must be a positive integer, got {dof}")
    if math.isnan(t):
        return float("nan")
    if math.isinf(t):
        return 0.0 if t > 0 else 1.0
    theta = math.atan(abs(t) / math.sqrt(dof))
    s, c2 = math.sin(theta), math.cos(theta) ** 2
    if dof % 2:
        term, total = math.cos(theta), 0.0
        for k in range(1, (dof - 1) // 2 + 1):
            total += term
            term *= c2 * (2 * k) / (2 * k + 1)
        a = 2.0 * (theta + s * total) / math.pi
    else:
        term, total = 1.0, 0.0
        for k in range(1, dof // 2 + 1):
            total += term
            term *= c2 * (2 * k - 1) / (2 * k)
        a = s * total
    a = min(max(a, 0.0), 1.0)
    return 0.5 * (1.0 - a) if t >= 0 else 0.5 * (1.0 + a)


@dataclass(frozen=True)
class Consistency:
    """statistic = sum_i e_i^T C_i^-1 e_i; dof = 6N; p_value = P(chi2_dof >= statistic) (or of
    F(dof, scale_dof) >= statistic / dof); per_shot (N,) the terms; ratio = statistic / dof (1 on
    average when consistent)."""

    statistic: float
    dof: int
    p_value: float
    per_shot: F64
    scale_dof: int | None = None

    def critical_ratio(self, alpha: float) -> float:
        """statistic / dof beyond which the test rejects at alpha."""
        if self.scale_dof:
            return _f_isf(alpha, self.dof, self.scale_dof)
        return _chi2_isf(alpha, self.dof) / self.dof

    @property
    def ratio(self) -> float:
        return self.statistic / self.dof if self.dof else float("nan")


def consistency(errors: ArrayLike, covs: ArrayLike, scale_dof: int | None = None) -> Consistency:
    """errors (N, d), covs (N, d, d) positive definite (same units). scale_dof: when the
    covariances' scale was itself estimated from residuals with that many degrees of freedom (a
    fit's sigma^2), statistic / dof is F(dof, scale_dof) distributed rather than chi-square / dof,
    and the p-value says so (a noise level estimated from 60 residual dof is uncertain by ~20 %).
    Raises CalibrationError."""
    e = np.asarray(errors, dtype=np.float64)
    C = np.asarray(covs, dtype=np.float64)
    if e.ndim != 2 or C.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise CalibrationError(f"consistency: errors (N, d) and covs (N, d, d) expected, got {e.shape} and {C.shape}")
    try:
        L = np.linalg.cholesky(0.5 * (C + np.swapaxes(C, 1, 2)))
    except np.linalg.LinAlgError as e_:
        raise CalibrationError("consistency: a covariance is not positive definite") from e_
    z = np.linalg.solve(L, e[:, :, None])[:, :, 0]
    per = (z * z).sum(axis=1)
    stat = float(per.sum())
    dof = int(e.size)
    if scale_dof is not None and scale_dof > 0:
        return Consistency(stat, dof, _f_sf(stat / dof, dof, scale_dof), per, int(scale_dof))
    return Consistency(stat, dof, _chi2_sf(stat, dof), per)


@dataclass(frozen=True)
class PairedTest:
    """Per-shot errors of a reference and a candidate on the same n shots. mean_diff = mean(ref -
    new) (> 0: the candidate is better); p_value: one-sided paired t-test of mean_diff > 0 (NaN for
    n < 2); significant: p_value < alpha."""

    n: int
    mean_reference: float
    mean_candidate: float
    mean_diff: float
    sd_diff: float
    t: float
    p_value: float
    alpha: float

    @property
    def significant(self) -> bool:
        return bool(np.isfinite(self.p_value) and self.p_value < self.alpha and self.mean_diff > 0)


def paired_improvement(reference: ArrayLike, candidate: ArrayLike, alpha: float = 0.05) -> PairedTest:
    """Is ``candidate`` (n,) lower than ``reference`` (n,) by more than the shot-to-shot scatter?"""
    a = np.asarray(reference, dtype=np.float64).ravel()
    b = np.asarray(candidate, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise CalibrationError(f"paired test: {a.size} reference errors but {b.size} candidate errors")
    n = int(a.size)
    d = a - b
    md = float(d.mean()) if n else float("nan")
    if n < 2:
        return PairedTest(n, float(a.mean()) if n else float("nan"), float(b.mean()) if n else float("nan"),
                          md, float("nan"), float("nan"), float("nan"), alpha)
    sd = float(d.std(ddof=1))
    if sd == 0.0:
        t = float("inf") if md > 0 else (float("-inf") if md < 0 else 0.0)
        p = 0.0 if md > 0 else 1.0
    else:
        t = md / (sd / np.sqrt(n))
        p = t_sf(float(t), n - 1)
    return PairedTest(n, float(a.mean()), float(b.mean()), md, sd, float(t), p, alpha)


@dataclass(frozen=True)
class StepChange:
    """The most likely step in acquisition order. split: index of the first shot after it (shots
    [0, split) vs [split, N)); what: the name of the step's parameter block (e.g. "board");
    statistic: its F statistic; p_value: Bonferroni-corrected over every split and block tried."""

    split: int
    what: str
    statistic: float
    p_value: float


def step_change(residuals: ArrayLike, jacobian: ArrayLike, steps: Mapping[str, ArrayLike], *,
                min_side: int = 3) -> StepChange:
    """Likelihood-ratio test for one step change in acquisition order.

    residuals (N, d) whitened residual rows of a fit, jacobian (N, d, p) their derivative w.r.t. the
    fitted parameters; steps: per candidate cause, (N, d, s) columns of a jump that applies from
    some shot on (e.g. a board -> base twist: the board was bumped). For every split k in
    [min_side, N - min_side] and every cause, the jump's columns on shots >= k, made orthogonal to
    the fitted parameters (what the fit could not absorb), explain part of the residual: the F
    statistic of that part against the rest (Gauss-Newton at the fit, i.e. the linearised
    likelihood ratio) is F(s, m - p - s) distributed without a step. The largest one wins; its
    p-value is Bonferroni-corrected for the number of (split, cause) pairs tried. N < 2 min_side or
    no degrees of freedom left: p-value 1."""
    r = np.asarray(residuals, dtype=np.float64)
    J = np.asarray(jacobian, dtype=np.float64)
    N, d = r.shape
    p = J.shape[2]
    m = N * d
    splits = list(range(min_side, N - min_side + 1))
    best = StepChange(0, "", 0.0, 1.0)
    if not splits or not steps:
        return best
    Q, _ = np.linalg.qr(J.reshape(m, p))
    rv = r.reshape(m)
    pr = rv - Q @ (Q.T @ rv)
    rss = float(pr @ pr)
    tries = len(splits) * len(steps)
    for name, cols in steps.items():
        S_all = np.asarray(cols, dtype=np.float64)
        s = S_all.shape[2]
        dof = m - p - s
        if dof <= 0:
            continue
        for k in splits:
            S = S_all.copy()
            S[:k] = 0.0
            S = S.reshape(m, s)
            PS = S - Q @ (Q.T @ S)
            beta, *_ = np.linalg.lstsq(PS, pr, rcond=1e-10)
            fitted = PS @ beta
            delta = float(fitted @ fitted)
            rank = int(np.linalg.matrix_rank(PS, tol=1e-10 * max(1.0, float(np.abs(PS).max()))))
            if rank == 0 or rss - delta <= 0:
                continue
            F = (delta / rank) / ((rss - delta) / dof)
            pv = min(1.0, tries * _f_sf(F, rank, dof))
            if pv < best.p_value or (pv == best.p_value and F > best.statistic):
                best = StepChange(k, name, float(F), pv)
    return best


@dataclass(frozen=True, eq=False)
class NoiseFamily:
    """The covariance of residual rows known up to one variance: C_i(v) = base_i + v * extra_i,
    v >= 0 (e.g. the PnP pose covariance plus v = sigma_enc^2 times Jq Jq^T, the joint-reading
    noise carried to the pose). base, extra (N, d, d); v_max: the largest v to consider."""

    base: F64
    extra: F64
    v_max: float


STEP_NOISE_GRID = 41  # values of v tried: 0 and a log grid over six decades up to v_max (sigma x1.19)


def _step_designs(r: F64, J: F64, steps: Mapping[str, F64],
                  splits: Sequence[int]) -> tuple[float, float, list[tuple[str, int, int, float, float]]]:
    """For whitened r (N, d), J (N, d, p) and jump blocks: the null fit's residual sum of squares
    and log det(J^T J); then per (cause, split) its rank, explained sum of squares and the log det
    its columns add (what an F statistic and a REML likelihood need)."""
    N, d = r.shape
    p = J.shape[2]
    m = N * d
    Q, R = np.linalg.qr(J.reshape(m, p))
    rv = r.reshape(m)
    pr = rv - Q @ (Q.T @ rv)
    rss = float(pr @ pr)
    logdet_J = 2.0 * float(np.sum(np.log(np.abs(np.diag(R)) + 1e-300)))
    out = []
    for name, cols in steps.items():
        s = cols.shape[2]
        for k in splits:
            S = cols.copy()
            S[:k] = 0.0
            S = S.reshape(m, s)
            PS = S - Q @ (Q.T @ S)
            U, sv, _ = np.linalg.svd(PS, full_matrices=False)
            rank = int(np.sum(sv > 1e-10 * max(1.0, float(np.abs(PS).max()), float(sv[0]) if sv.size else 0.0)))
            if rank == 0:
                out.append((name, k, 0, 0.0, 0.0))
                continue
            proj = U[:, :rank].T @ pr
            out.append((name, k, rank, float(proj @ proj), 2.0 * float(np.sum(np.log(sv[:rank])))))
    return rss, logdet_J, out


def step_change_noise(errors: ArrayLike, jacobian: ArrayLike, steps: Mapping[str, ArrayLike], noise: NoiseFamily, *,
                      min_side: int = 3) -> StepChange:
    """``step_change`` on raw residual rows whose covariance is ``noise``'s family, its variance v
    estimated for every alternative (split and cause) by restricted maximum likelihood with the
    jump's columns in the model, and the F statistic taken in that noise model.

    Why: the F test is exact only in the right noise model, and the joint-reading noise weighs
    most on the views far out on the arm's levers (an optimal design's high-leverage views): with
    too little of it those views' residuals look too large, and a jump fitted to them looks real.
    Estimating v under the alternative (not under the null) keeps the power: a real jump, left in
    the null fit's residuals, would inflate the null's v and hide itself.

    errors (N, d) residual rows of a fit (unwhitened), jacobian (N, d, p) their derivative w.r.t. the
    fitted parameters, steps (N, d, s) per cause, as for ``step_change``. The p-value is
    Bonferroni-corrected over every (split, cause) pair; one degree of freedom is spent on v."""
    e = np.asarray(errors, dtype=np.float64)
    J = np.asarray(jacobian, dtype=np.float64)
    S_all = {k: np.asarray(v, dtype=np.float64) for k, v in steps.items()}
    N, d = e.shape
    p = J.shape[2]
    m = N * d
    splits = list(range(min_side, N - min_side + 1))
    best = StepChange(0, "", 0.0, 1.0)
    if not splits or not S_all or noise.v_max <= 0:
        return best
    grid = np.concatenate([[0.0], noise.v_max * np.geomspace(1e-6, 1.0, STEP_NOISE_GRID - 1)])
    # per grid value: every alternative's REML log-likelihood and F statistic
    ll: list[list[float]] = []
    fs: list[list[tuple[str, int, int, float]]] = []
    for v in grid:
        L = np.linalg.cholesky(noise.base + v * noise.extra)
        logdet_C = 2.0 * float(np.sum(np.log(np.diagonal(L, axis1=1, axis2=2))))
        W = np.linalg.inv(L)
        rss, logdet_J, designs = _step_designs((W @ e[:, :, None])[:, :, 0], W @ J,
                                               {k: W @ c for k, c in S_all.items()}, splits)
        row_ll, row_f = [], []
        for name, k, rank, delta, logdet_S in designs:
            dof = m - p - rank - 1
            res = rss - delta
            if rank == 0 or dof <= 0 or res <= 0:
                row_ll.append(-np.inf)
                row_f.append((name, k, rank, 0.0))
                continue
            row_ll.append(-0.5 * (logdet_C + logdet_J + logdet_S + (m - p - rank) * math.log(res)))
            row_f.append((name, k, rank, (delta / rank) / (res / dof)))
        ll.append(row_ll)
        fs.append(row_f)
    lla = np.array(ll)
    tries = lla.shape[1]
    for j in range(tries):
        i = int(np.argmax(lla[:, j]))
        if not np.isfinite(lla[i, j]):
            continue
        name, k, rank, F = fs[i][j]
        pv = min(1.0, tries * _f_sf(F, rank, m - p - rank - 1))
        if pv < best.p_value or (pv == best.p_value and F > best.statistic):
            best = StepChange(k, name, float(F), pv)
    return best


def kfold(n: int, k: int, seed: int = 0) -> list[NDArray[np.int64]]:
    """Test indices of k folds over n items (seeded shuffle; fold sizes differ by at most one)."""
    if n < 2:
        raise CalibrationError(f"cross-validation needs at least 2 shots, got {n}")
    k = max(2, min(int(k), n))
    order = np.random.default_rng(seed).permutation(n)
    return [np.sort(f).astype(np.int64) for f in np.array_split(order, k)]


@dataclass(frozen=True)
class NestedChoice:
    """index: the chosen candidate (0 = the simplest); steps: why each richer candidate was taken
    or not, one line each."""

    index: int
    steps: tuple[str, ...]


def choose_nested(
    names: Sequence[str],
    position_errors: Sequence[ArrayLike | None],
    rotation_errors: Sequence[ArrayLike | None],
    alpha: float = 0.05,
) -> NestedChoice:
    """The simplest of nested candidates (ordered simplest first) the cross-validated per-shot
    errors support: a richer candidate replaces the current choice only when it is significantly
    better (paired one-sided test at alpha) in position or in rotation, and not worse on average in
    either. A candidate without errors (None: it could not be fitted in some fold) is skipped."""
    if not (len(names) == len(position_errors) == len(rotation_errors)) or not names:
        raise CalibrationError("choose_nested: one name and one error array per candidate expected")
    if position_errors[0] is None or rotation_errors[0] is None:
        raise CalibrationError(f"choose_nested: the simplest candidate ({names[0]}) has no cross-validated errors")
    cur = 0
    steps: list[str] = []
    for j in range(1, len(names)):
        if position_errors[j] is None or rotation_errors[j] is None:
            steps.append(f"{names[j]}: not supported by the data (cannot be fitted on every fold)")
            continue
        pc, pj, rc, rj = position_errors[cur], position_errors[j], rotation_errors[cur], rotation_errors[j]
        assert pc is not None and pj is not None and rc is not None and rj is not None  # checked above
        tp = paired_improvement(pc, pj, alpha)
        tr = paired_improvement(rc, rj, alpha)
        if (tp.significant or tr.significant) and tp.mean_diff >= 0 and tr.mean_diff >= 0:
            steps.append(f"{names[j]}: better than {names[cur]} (position p = {tp.p_value:.2g}, rotation p = {tr.p_value:.2g})")
            cur = j
        else:
            steps.append(f"{names[j]}: not significantly better than {names[cur]} "
                         f"(position p = {tp.p_value:.2g}, rotation p = {tr.p_value:.2g}); kept the simpler")
    return NestedChoice(cur, tuple(steps))


__all__ = [
    "Consistency",
    "NestedChoice",
    "NoiseFamily",
    "PairedTest",
    "StepChange",
    "choose_nested",
    "consistency",
    "kfold",
    "paired_improvement",
    "step_change",
    "step_change_noise",
    "t_sf",
]
