"""Statistics for keeping a cell calibrated: is the model still right, is a new one better, which
of nested models do the data support. Pure math on arrays; no I/O.

- ``consistency``: are pose errors (N, 6) what their covariances (N, 6, 6) predict? The sum of
  e_i^T C_i^-1 e_i is chi-square with 6N degrees of freedom when they are.
- ``paired_improvement``: does a candidate beat a reference on the same held-out shots by more
  than the shot-to-shot scatter? One-sided paired t-test on the per-shot differences.
- ``step_change``: did the residuals jump somewhere in acquisition order (a board or a mount that
  moved mid-acquisition)? The largest standardised difference of the means before and after any
  split, its p-value from random permutations of the order (exchangeable when nothing moved).
- ``kfold`` and ``choose_nested``: cross-validation folds, and the simplest of nested models that
  no richer one beats significantly on the cross-validated per-shot errors ("do no harm").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Consistency:
    """statistic = sum_i e_i^T C_i^-1 e_i; dof = 6N; p_value = P(chi2_dof >= statistic);
    per_shot (N,) the terms; ratio = statistic / dof (1 on average when consistent)."""

    statistic: float
    dof: int
    p_value: float
    per_shot: F64

    @property
    def ratio(self) -> float:
        return self.statistic / self.dof if self.dof else float("nan")


def consistency(errors: ArrayLike, covs: ArrayLike) -> Consistency:
    """errors (N, d), covs (N, d, d) positive definite (same units). Raises CalibrationError."""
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
    return Consistency(stat, dof, float(scipy.stats.chi2.sf(stat, dof)), per)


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
        p = float(scipy.stats.t.sf(t, n - 1))
    return PairedTest(n, float(a.mean()), float(b.mean()), md, sd, float(t), p, alpha)


@dataclass(frozen=True)
class StepChange:
    """split: index of the first shot after the most likely step (shots [0, split) vs [split, N));
    statistic: the standardised squared mean difference there; p_value: share of permutations of
    the order reaching it; shift (d,): mean after minus mean before, in the residuals' units."""

    split: int
    statistic: float
    p_value: float
    shift: F64


def _max_split_stat(R: F64, min_side: int) -> tuple[F64, F64]:
    """R (P, N, d) standardised residual sequences -> (max over splits (P,), argmax split (P,))."""
    N = R.shape[1]
    cs = np.cumsum(R, axis=1)  # (P, N, d)
    total = cs[:, -1:, :]
    k = np.arange(min_side, N - min_side + 1)
    before = cs[:, k - 1, :] / k[None, :, None]
    after = (total - cs[:, k - 1, :]) / (N - k)[None, :, None]
    w = (k * (N - k) / N)[None, :]
    s = w * ((after - before) ** 2).sum(axis=2)  # (P, K)
    j = np.argmax(s, axis=1)
    return s[np.arange(s.shape[0]), j], k[j]


def step_change(residuals: ArrayLike, *, min_side: int = 3, n_perm: int = 1999, seed: int = 0) -> StepChange:
    """Test residuals (N, d) in acquisition order for one step change of their mean.

    Each component is standardised by its scatter about its mean; for a split k the statistic is
    k (N - k) / N |mean(after) - mean(before)|^2 (chi-square with d dof at a fixed k without a
    step), maximised over k in [min_side, N - min_side]. Its null distribution is taken from n_perm
    random orders (no assumption on the noise's law). N < 2 min_side: p-value 1."""
    R = np.asarray(residuals, dtype=np.float64)
    if R.ndim == 1:
        R = R[:, None]
    N, d = R.shape
    if N < 2 * min_side:
        return StepChange(0, 0.0, 1.0, np.zeros(d))
    sd = R.std(axis=0, ddof=1)
    Z = (R - R.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    obs, split = _max_split_stat(Z[None], min_side)
    rng = np.random.default_rng(seed)
    count, done, batch = 0, 0, 500
    while done < n_perm:
        m = min(batch, n_perm - done)
        perm = np.argsort(rng.random((m, N)), axis=1)
        s, _ = _max_split_stat(Z[perm], min_side)
        count += int((s >= obs[0] - 1e-12).sum())
        done += m
    k = int(split[0])
    shift = R[k:].mean(axis=0) - R[:k].mean(axis=0)
    return StepChange(k, float(obs[0]), (1 + count) / (1 + n_perm), shift)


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
        tp = paired_improvement(position_errors[cur], position_errors[j], alpha)
        tr = paired_improvement(rotation_errors[cur], rotation_errors[j], alpha)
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
    "PairedTest",
    "StepChange",
    "choose_nested",
    "consistency",
    "kfold",
    "paired_improvement",
    "step_change",
]
