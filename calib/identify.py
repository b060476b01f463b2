"""Step 3 of the method: which parameters can be identified, and the identification itself.

``select_identifiable`` finds a complete, non-redundant parameter set automatically;
``identify`` solves min_x sum_i |f(Delta_i(x))|^2 by Gauss-Newton with a Levenberg-Marquardt
safeguard, f a preconditioner from ``calib.precondition``.

Identifiability. The identification Jacobian (standard delta, nominal x) is stacked over the shots
and its columns are scaled to unit norm, so the test is unit-free: a column is kept when the sine of
its angle to the span of the columns already kept exceeds ``tol`` (DEFAULT_TOL = 1e-6; exact
structural redundancies give ~1e-13, identifiable parameters on well-spread poses ~1e-2). Columns
are visited in a fixed priority order, i.e. QR with restricted column pivoting: joint offsets first
(the physically meaningful encoder zeros), then base and camera parameters, then joint-origin
rotations, then joint-origin translations, in chain order within each group; every parameter of a
joint that hardly moves over the shots goes last. Of two redundant columns the one earlier in that
order is kept, whatever the poses, so the choice is deterministic. The numerical rank of the same
unit-column matrix (its singular values above ``tol``; the smallest singular value never exceeds
the smallest of those sines) is reported alongside.

Solver. Columns are scaled by their norms at x0 (z = D x). Each iteration solves the (damped)
normal equations of the scaled Jacobian; a step is kept only if the cost decreases, otherwise the
damping grows (Levenberg-Marquardt) and shrinks back to pure Gauss-Newton after successes. Every
trial point is evaluated together with its Jacobian, so an accepted step already carries the next
iteration's (and finally the statistics') Jacobian. Before iterating, a Cholesky factorisation of
the scaled normal matrix screens for rank deficiency; only if it flags does the exact analysis
above run, to name the parameters and say why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import Enum, IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.model import KinematicModel, PoseEvaluator
from calib.precondition import DEFAULT_L, Measurements, Preconditioner, standard
from calib.se3 import is_rigid

F64 = NDArray[np.float64]

DEFAULT_TOL = 1e-6
MIN_JOINT_RANGE = 1e-3  # rad (or m): a joint moving less than this over all shots counts as still


class SolverStatus(IntEnum):
    """IdentificationResult.status; success == status > 0."""

    GTOL = 1  # converged: gradient (cosine between residual and every column) below gtol
    FTOL = 2  # converged: relative cost decrease below ftol
    XTOL = 3  # converged: scaled step below xtol
    STEP_SIGMA = 4  # converged: the next Gauss-Newton step is below step_sigma_tol standard deviations
    MAX_ITER = 0  # stopped: max_iter reached before any convergence test held
    RANK_DEFICIENT = -1  # some requested parameters are not identifiable from these shots
    DIVERGED = -2  # non-finite values, parameters out of their validity range, or no descent

    @property
    def text(self) -> str:
        """The one-line message of this status."""
        return STATUS_TEXT[self]


# The names the module had before SolverStatus (kept: callers and tests use them).
STATUS_GTOL = SolverStatus.GTOL
STATUS_FTOL = SolverStatus.FTOL
STATUS_XTOL = SolverStatus.XTOL
STATUS_MAX_ITER = SolverStatus.MAX_ITER
STATUS_RANK_DEFICIENT = SolverStatus.RANK_DEFICIENT
STATUS_DIVERGED = SolverStatus.DIVERGED

STATUS_TEXT = {
    SolverStatus.GTOL: "converged (gradient below gtol)",
    SolverStatus.FTOL: "converged (relative cost change below ftol)",
    SolverStatus.XTOL: "converged (step below xtol)",
    SolverStatus.STEP_SIGMA: "converged (the next step is below step_sigma_tol standard deviations)",
    SolverStatus.MAX_ITER: "not converged: max_iter reached",
    SolverStatus.RANK_DEFICIENT: "rank-deficient",
    SolverStatus.DIVERGED: "diverged",
}


# ---------------------------------------------------------------------------------------------
# Identifiability
# ---------------------------------------------------------------------------------------------


class DropKind(Enum):
    """Why a candidate parameter is not identified.

    REDUNDANT: structurally a combination of kept parameters, whatever the poses (nothing to do).
    UNOBSERVABLE: these shots do not separate it from the kept ones (or it does not move the
    camera at all); more varied shots would. STILL: its joint hardly moves across the shots."""

    REDUNDANT = "redundant"
    UNOBSERVABLE = "unobservable"
    STILL = "still"


@dataclass(frozen=True)
class DroppedParameter:
    """One candidate left out of the identification. index: into ``KinematicModel.candidates``;
    name: its name; kind: see ``DropKind``; related: the kept parameters it is (nearly) a
    combination of, largest share first (empty when it does not move the camera); message: the
    reason for people, e.g. "redundant with shoulder_pan_joint.offset" or "unobservable from these
    poses: ... vary joint wrist_2_joint"."""

    index: int
    name: str
    kind: DropKind
    related: tuple[str, ...]
    message: str

    @property
    def identifiable_with_more_shots(self) -> bool:
        """True for UNOBSERVABLE and STILL: the model could identify it from other poses."""
        return self.kind is not DropKind.REDUNDANT


@dataclass(frozen=True, eq=False)
class Identifiability:
    """kept: candidate indices to identify (ascending); dropped: a ``DroppedParameter`` each for the others;
    rank: numerical rank of the scaled Jacobian (singular values above ``tolerance``);
    singular_values: of the scaled (N*6, n_candidates) Jacobian, descending; names: of kept;
    note: non-empty when the greedy selection and the rank disagree (borderline conditioning)."""

    kept: tuple[int, ...]
    dropped: tuple[DroppedParameter, ...]
    rank: int
    singular_values: F64
    tolerance: float
    names: tuple[str, ...] = ()
    note: str = ""

    def reason(self, index: int) -> str | None:
        """Why candidate ``index`` was dropped (its message), or None if it is kept."""
        d = self.dropped_record(index)
        return None if d is None else d.message

    def dropped_record(self, index: int) -> DroppedParameter | None:
        """The record of candidate ``index``, or None if it is kept."""
        for d in self.dropped:
            if d.index == index:
                return d
        return None

    @property
    def unobservable(self) -> tuple[DroppedParameter, ...]:
        """The dropped parameters that other shots could identify (kinds UNOBSERVABLE and STILL)."""
        return tuple(d for d in self.dropped if d.identifiable_with_more_shots)


def _stacked_standard_jacobian(model: KinematicModel, q: F64, x: F64, T0bb: F64, T0fc: F64,
                               cols: Sequence[int], L: float) -> F64:
    """(6N, k) Jacobian of the standard delta at zero residual: rows dP and (L/4) R^T w."""
    T, J = model.jacobian(q, x, T0bb, T0fc, cols=cols)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    J = J.copy()
    J[:, 3:] = (L / 4.0) * (Rt @ J[:, 3:])
    return J.reshape(-1, J.shape[-1])


def _priority(model: KinematicModel, cols: Sequence[int], still: set[str]) -> list[int]:
    tiers = {"offset": 0, "base": 1, "camera": 2, "rot": 3, "trans": 4, "still": 5}

    def key(c: int) -> tuple[int, int]:
        p = model.candidates[c]
        if p.joint is not None and p.joint in still:
            t = "still"
        elif p.kind == "offset":
            t = "offset"
        elif p.group in ("base", "camera", "board"):  # board: the tool mount of an eye-to-hand setup
            t = "camera" if p.group == "board" else p.group
        else:
            t = "rot" if p.kind.startswith("r") else "trans"
        return tiers[t], c

    return sorted(cols, key=key)


def _greedy(A: F64, order: Sequence[int], tol: float) -> tuple[list[int], list[int]]:
    """QR with restricted pivoting on unit columns A (m, K): visit columns in ``order`` and keep
    a column when its distance to the span of the kept ones exceeds tol. Returns kept, dropped."""
    Q = np.empty((A.shape[0], 0))
    kept, dropped = [], []
    for c in order:
        v = A[:, c]
        w = v - Q @ (Q.T @ v)
        w = w - Q @ (Q.T @ w)  # re-orthogonalise (classical Gram-Schmidt twice is enough)
        nw = float(np.linalg.norm(w))
        if nw > tol:
            kept.append(c)
            Q = np.column_stack([Q, w / nw])
        else:
            dropped.append(c)
    return kept, dropped


def _related(model: KinematicModel, A: F64, c: int, basis: Sequence[int]) -> tuple[str, ...]:
    """Names of the kept parameters (columns ``basis`` of A) that column c is (nearly) a
    combination of, largest coefficient first."""
    if not basis:
        return ()
    coef, *_ = np.linalg.lstsq(A[:, list(basis)], A[:, c], rcond=None)
    mag = np.abs(coef)
    big = [i for i in np.argsort(-mag) if mag[i] > 1e-6 * mag.max()]
    return tuple(model.candidates[basis[i]].name for i in big)


def _combo_text(related: Sequence[str]) -> str:
    """"A, B, C, D and 3 more" (at most four names), or "nothing"."""
    if not related:
        return "nothing"
    more = f" and {len(related) - 4} more" if len(related) > 4 else ""
    return ", ".join(related[:4]) + more


def _reference_kept(model: KinematicModel, T0bb: F64, T0fc: F64, cols: Sequence[int], L: float,
                    tol: float) -> set[int]:
    """Kept set on rich, well-spread random poses (fixed seed): what the model structure allows."""
    rng = np.random.default_rng(12345)
    lo = np.maximum(model.lower, -np.pi)
    hi = np.minimum(model.upper, np.pi)
    lo = np.where(np.isfinite(lo), lo, -np.pi)
    hi = np.where(np.isfinite(hi), hi, np.pi)
    N = max(30, len(cols))
    q = lo + (hi - lo) * rng.random((N, model.n))
    A = _stacked_standard_jacobian(model, q, model.zeros(), T0bb, T0fc, cols, L)
    nrm = np.linalg.norm(A, axis=0)
    A = A / np.where(nrm > 0, nrm, 1.0)
    kept, _ = _greedy(A, [cols.index(c) for c in _priority(model, cols, set())], tol)
    return {cols[i] for i in kept}


def _analyse(model: KinematicModel, q: F64, T0bb: F64, T0fc: F64, cols: Sequence[int], L: float,
             tol: float, x: F64 | None = None,
             min_range: float = MIN_JOINT_RANGE) -> tuple[list[int], list[DroppedParameter], int, F64, str]:
    """Shared by select_identifiable and identify's rank check. Returns
    (kept, dropped records, rank, singular values, note) with indices into candidates."""
    cols = list(cols)
    xx = model.zeros() if x is None else x
    A = _stacked_standard_jacobian(model, q, xx, T0bb, T0fc, cols, L)
    nrm = np.linalg.norm(A, axis=0)
    zero = nrm <= 1e-12 * max(float(nrm.max()), 1e-300)
    As = A / np.where(zero, 1.0, nrm)
    As[:, zero] = 0.0
    ptp = np.ptp(q, axis=0) if q.shape[0] > 1 else np.zeros(model.n)
    still = {model.joint_names[k] for k in range(model.n) if ptp[k] < min_range}
    order = _priority(model, cols, still)
    pos = {c: i for i, c in enumerate(cols)}
    kept_l, dropped_l = _greedy(As, [pos[c] for c in order], tol)
    kept = sorted(cols[i] for i in kept_l)
    sv = np.asarray(np.linalg.svd(As, compute_uv=False) if As.size else np.zeros(0), dtype=np.float64)
    # Unit columns: singular values and the greedy sines share one scale (no scipy import needed).
    rank = int(np.count_nonzero(sv > tol))
    note = ""
    if rank != len(kept):
        note = (f"borderline conditioning: the priority selection keeps {len(kept)} parameters but the "
                f"numerical rank (singular values above {tol:g}) is {rank}")
    dropped: list[DroppedParameter] = []
    if dropped_l:
        ref = None
        slow = [(model.joint_names[k], ptp[k]) for k in np.argsort(ptp) if ptp[k] < 0.2]
        hint_slow = ", ".join(f"{j} moves only {r:.2g}" for j, r in slow[:3])
        kept_pos = sorted(kept_l)
        for i in sorted(dropped_l):
            c = cols[i]
            p = model.candidates[c]
            related = () if zero[i] else _related(model, As, i, kept_pos)
            if p.joint is not None and p.joint in still:
                k = model.joint_names.index(p.joint)
                kind = DropKind.STILL
                reason = (f"unobservable from these poses: joint {p.joint} hardly moves across the shots "
                          f"(range {ptp[k]:.2g}); vary joint {p.joint}")
            elif zero[i]:
                kind = DropKind.UNOBSERVABLE
                reason = ("unobservable from these poses: it does not change the camera pose at all"
                          + (f"; vary the joints ({hint_slow})" if hint_slow else ""))
            else:
                if ref is None:
                    ref = _reference_kept(model, T0bb, T0fc, cols, L, tol)
                combo = _combo_text(related)
                if c in ref:
                    kind = DropKind.UNOBSERVABLE
                    reason = (f"unobservable from these poses: the shots do not separate it from {combo}; "
                              "add shots with more varied joint angles"
                              + (f" ({hint_slow})" if hint_slow else ""))
                else:
                    kind = DropKind.REDUNDANT
                    reason = f"redundant with {combo}"
            dropped.append(DroppedParameter(c, p.name, kind, related, reason))
    return kept, dropped, rank, sv, note


def _gram_suspect(A: F64, tol: float) -> bool:
    """True when some unit column of Js (A = Js^T Js) lies within ~10 tol (sine) of the span of the
    columns before it: the Cholesky factor of the normalised A has L_ii = that sine. Cheap (one
    k x k factorisation); when it flags, the exact greedy analysis decides and explains."""
    d = np.sqrt(np.diag(A))
    try:
        Lc = np.linalg.cholesky(A / np.outer(d, d))
    except np.linalg.LinAlgError:
        return True
    return bool(np.min(np.diag(Lc)) < 10.0 * tol)


def _as_pose(T: ArrayLike, name: str) -> F64:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name} must be a finite (4, 4) transform, got shape {T.shape}")
    if not is_rigid(T):
        raise CalibrationError(f"{name} is not a rigid transform (rotation not orthonormal)")
    return T


def _as_q(model: KinematicModel, q: ArrayLike, name: str = "q") -> F64:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != model.n:
        raise CalibrationError(f"{name} must be (N, {model.n}) joint values, got shape {q.shape}")
    bad = np.nonzero(~np.all(np.isfinite(q), axis=1))[0]
    if bad.size:
        raise CalibrationError(f"{name} has non-finite joint values at shot(s) {bad.tolist()}")
    return q


def select_identifiable(
    model: KinematicModel,
    q: ArrayLike,
    T0_board_base: ArrayLike | None = None,
    T0_flange_camera: ArrayLike | None = None,
    *,
    L: float | None = DEFAULT_L,
    tol: float = DEFAULT_TOL,
    min_joint_range: float = MIN_JOINT_RANGE,
) -> Identifiability:
    """A complete, non-redundant parameter set for these shots.

    q: (N, n) joint values of the shots (random well-spread poses give the structural set: 4 per
    revolute joint + 6 for a serial arm with board and camera unknown). T0_*: nominal mounts (4, 4)
    (None: identity).
    L: rotation lever of the standard delta (m). tol: relative tolerance (sine of the angle between
    a unit column and the span of the kept ones). See the module docstring for the priority order.
    Dropped reasons read "redundant with A, B" (structural) or "unobservable from these poses: ..."
    with what would help (e.g. "vary joint X")."""
    q = _as_q(model, q)
    L = DEFAULT_L if L is None else float(L)
    T0bb = np.eye(4) if T0_board_base is None else _as_pose(T0_board_base, "T0_board_base")
    T0fc = np.eye(4) if T0_flange_camera is None else _as_pose(T0_flange_camera, "T0_flange_camera")
    kept, dropped, rank, sv, note = _analyse(model, q, T0bb, T0fc, range(model.n_candidates), L, tol,
                                             min_range=min_joint_range)
    return Identifiability(
        kept=tuple(kept), dropped=tuple(dropped), rank=rank, singular_values=sv, tolerance=tol,
        names=tuple(model.candidates[c].name for c in kept), note=note,
    )


# ---------------------------------------------------------------------------------------------
# Identification
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SolverOptions:
    """Gauss-Newton / Levenberg-Marquardt settings. Scaled quantities use the column norms D of the
    first Jacobian (z = D x).

    max_iter: outer iterations. xtol: stop when |dz| <= xtol (|z| + xtol). ftol: stop when the
    accepted cost decrease <= ftol * cost. gtol: stop when max_j |J_j . r| / (|J_j| |r|) <= gtol.
    step_sigma_tol: when > 0, also stop (before evaluating a trial point) when the next undamped
    Gauss-Newton step dx is shorter than step_sigma_tol standard deviations of the estimate:
    dx^T Cov_x^-1 dx = g^T A^-1 g / sigma^2 <= step_sigma_tol^2 (sigma^2 = cost / (m - k)), i.e. the
    iterate is already within that fraction of its own uncertainty of the solution; it saves the
    evaluations that the strict gtol / xtol defaults spend on digits far below the noise. 0 (default)
    disables the test.
    damping_*: LM damping lambda of (A + lambda I) dz = -g on the scaled normal matrix A; starts at
    damping_init (0 = pure Gauss-Newton), is multiplied by damping_up on a rejected step (first
    rejection sets it to damping_start x max diag A), divided by damping_down on an accepted one.
    max_tries: rejected steps in a row before giving up (status DIVERGED).
    rank_tol: identifiability tolerance of the up-front rank check (see DEFAULT_TOL).
    max_rotation_rad / max_translation_m: the error parameters are small corrections; leaving these
    bounds means the initial guess was too far (status DIVERGED).
    """

    max_iter: int = 50
    xtol: float = 1e-10
    ftol: float = 1e-12
    gtol: float = 1e-10
    damping_init: float = 0.0
    damping_start: float = 1e-6
    damping_up: float = 10.0
    damping_down: float = 10.0
    max_tries: int = 30
    rank_tol: float = DEFAULT_TOL
    step_sigma_tol: float = 0.0
    max_rotation_rad: float = 0.5
    max_translation_m: float = 0.5


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """x: (n_candidates,) full candidate vector (not-identified entries stay at x0, zeros by default);
    params: identified candidate indices; names: their names; success (status > 0), status (a
    ``SolverStatus``), message; n_iter; cost = sum of squared residuals at x (units of the preconditioner,
    m^2 for standard); cost_history (cost per accepted iterate, starting at x0); std (n_candidates,)
    1-sigma from (J^T J)^-1 sigma^2 with sigma^2 = cost / (m - k), NaN for dropped; corr (k, k);
    cond: condition number of the column-scaled Jacobian at x; T_board_base, T_flange_camera (4, 4)
    at x; preconditioner: its name; n_equations m; sigma2 the residual variance estimate."""

    x: F64
    params: tuple[int, ...]
    names: tuple[str, ...]
    success: bool
    status: SolverStatus
    message: str
    n_iter: int
    cost: float
    cost_history: tuple[float, ...]
    std: F64
    corr: F64
    cond: float
    T_board_base: F64
    T_flange_camera: F64
    preconditioner: str = ""
    n_equations: int = 0
    sigma2: float = float("nan")


def _resolve_params(model: KinematicModel, params: Identifiability | Sequence[int] | None, q: F64, T0bb: F64,
                    T0fc: F64, L: float) -> list[int]:
    if params is None:
        params = select_identifiable(model, q, T0bb, T0fc, L=L)
    if isinstance(params, Identifiability):
        cols = list(params.kept)
    else:
        try:
            cols = [int(c) for c in params]
        except (TypeError, ValueError) as e:
            raise CalibrationError(
                f"params must be an Identifiability or a sequence of indices, got {type(params).__name__}"
            ) from e
    if not cols:
        raise CalibrationError("params: no parameter to identify")
    bad = [c for c in cols if not 0 <= c < model.n_candidates]
    if bad:
        raise CalibrationError(f"params: indices {bad} out of range 0..{model.n_candidates - 1}")
    if len(set(cols)) != len(cols):
        raise CalibrationError("params: duplicate indices")
    return sorted(cols)


@dataclass(frozen=True, eq=False)
class _Problem:
    """One identification problem: min_x |r(x)|^2 over the candidates ``ev.cols``, r the
    preconditioner's rows of every shot stacked, (m,); J its (m, k) Jacobian w.r.t. x[cols]."""

    ev: PoseEvaluator
    pre: Preconditioner
    meas: Measurements
    n_equations: int  # true equation count (rows may include padding)

    def residual_and_jacobian(self, x: F64) -> tuple[F64, F64]:
        T, Jm = self.ev.poses_and_jacobian(x)
        r, Jf = self.pre.residual(T, self.meas)
        N = self.ev.n_shots
        Jh = np.asarray(Jf, dtype=np.float64).reshape(N, -1, 6) @ Jm
        return np.asarray(r, dtype=np.float64).reshape(-1), Jh.reshape(-1, len(self.ev.cols))


@dataclass
class _Iterate:
    """The solver's state: x (n_candidates,), its cost |r|^2, residual r (m,), the column-scaled
    Jacobian Js (m, k) and, once formed, its normal matrix A (k, k)."""

    x: F64
    cost: float
    r: F64
    Js: F64
    A: F64 | None = None

    def normal_matrix(self) -> F64:
        if self.A is None:
            self.A = self.Js.T @ self.Js
        return self.A


@dataclass(frozen=True)
class _Outcome:
    status: SolverStatus
    message: str
    n_iter: int


def _check_inputs(model: KinematicModel, q: ArrayLike, meas: Measurements, pre: Preconditioner, x0: ArrayLike | None
                  ) -> tuple[F64, F64]:
    """Validated q (N, n) and start x (n_candidates,)."""
    if not hasattr(pre, "residual"):
        raise CalibrationError(f"preconditioner {pre!r} has no residual(T_pred, meas) method")
    if not isinstance(meas, Measurements):
        raise CalibrationError(f"meas must be calib.precondition.Measurements, got {type(meas).__name__}")
    qa = _as_q(model, q)
    if qa.shape[0] != meas.n_shots:
        raise CalibrationError(f"q has {qa.shape[0]} shots but meas has {meas.n_shots}")
    x = model.zeros() if x0 is None else np.array(x0, dtype=np.float64)
    if x.shape != (model.n_candidates,) or not np.all(np.isfinite(x)):
        raise CalibrationError(f"x0 must be finite with shape ({model.n_candidates},), got {x.shape}")
    return qa, x


def _equation_count(pre: Preconditioner, meas: Measurements, n_rows: int, n_shots: int, k: int) -> int:
    """The preconditioner's true equation count; raises when it cannot determine k parameters."""
    n_eq = getattr(pre, "n_equations", None)
    m_eq = int(n_eq(meas)) if callable(n_eq) else n_rows
    if m_eq <= k:
        per = max(1, n_rows // max(1, n_shots))
        raise CalibrationError(
            f"{n_shots} shots give {m_eq} equations for {k} parameters: need at least {k // per + 1} shots"
        )
    return m_eq


def _rank_deficiency(model: KinematicModel, prob: _Problem, D: F64, A: F64, x: F64, L: float,
                     tol: float) -> str | None:
    """None when the scaled normal matrix A has full rank; else the rank-deficient message naming
    the parameters and why. A cheap Cholesky screen first; the exact analysis (which also explains
    what is missing) runs only when it flags, so the common case costs one k x k factorisation."""
    if not (np.any(D == 0) or _gram_suspect(A, tol)):
        return None
    ev = prob.ev
    cols = list(ev.cols)
    _, dropped, _, _, _ = _analyse(model, ev.q, ev.T0_board_base, ev.T0_flange_camera, cols, L, tol, x=x)
    if not dropped and not np.any(D == 0):
        return None
    if not dropped:
        dropped = [DroppedParameter(cols[i], model.candidates[cols[i]].name, DropKind.UNOBSERVABLE, (),
                                    "does not change the camera pose at all")
                   for i in np.nonzero(D == 0)[0]]
    detail = "; ".join(f"{d.name}: {d.message}" for d in dropped)
    return (f"rank-deficient: {len(dropped)} of the {len(cols)} requested parameters cannot be identified from "
            f"these {ev.n_shots} shots ({', '.join(d.name for d in dropped)}): {detail}")


def _damped_step(prob: _Problem, it: _Iterate, D: F64, ca: NDArray[np.intp], g: F64, lam: float,
                 opts: SolverOptions) -> tuple[_Iterate | None, bool, float]:
    """One Levenberg-Marquardt step from ``it``: (damped) normal equations of the scaled
    Jacobian, the damping raised until the cost decreases. Returns (the accepted iterate or None,
    whether the step was below xtol, the damping to continue with)."""
    A = it.normal_matrix()
    k = A.shape[0]
    dmax = float(A.diagonal().max())
    z = D * it.x[ca]
    small = False
    for _ in range(opts.max_tries):
        try:
            dz = -np.linalg.solve(A + lam * np.eye(k) if lam > 0 else A, g)  # numpy: less overhead than scipy
        except np.linalg.LinAlgError:
            lam = max(lam * opts.damping_up, opts.damping_start * dmax)
            continue
        small = float(np.sqrt(dz @ dz)) <= opts.xtol * (float(np.sqrt(z @ z)) + opts.xtol)
        x_new = it.x.copy()
        x_new[ca] += dz / D
        # The trial's Jacobian comes along: accepted steps are the rule, and it is then the next
        # iteration's (and, at the end, the statistics') Jacobian without another evaluation.
        r_new, J_new = prob.residual_and_jacobian(x_new)
        c_new = float(r_new @ r_new)
        if not (np.isfinite(c_new) and np.isfinite(J_new.sum())):  # one reduction each, not a mask
            c_new = np.inf
        if c_new < it.cost or (small and c_new <= it.cost):
            lam = lam / opts.damping_down if lam > opts.damping_start * dmax * 1e-6 else 0.0
            return _Iterate(x_new, c_new, r_new, J_new / D), small, lam
        if small:
            break
        lam = max(lam * opts.damping_up, opts.damping_start * dmax)
    return None, small, lam


def _step_below_sigma(A: F64, g: F64, cost: float, dof: int, tol: float) -> bool:
    """True when the undamped Gauss-Newton step -A^-1 g (scaled normal matrix A, gradient g) is
    within tol standard deviations of the estimate (Mahalanobis length g^T A^-1 g / sigma^2, sigma^2 =
    cost / dof): see ``SolverOptions.step_sigma_tol``."""
    if tol <= 0 or dof <= 0 or cost <= 0:
        return False
    try:
        dz = np.linalg.solve(A, g)
    except np.linalg.LinAlgError:
        return False
    return bool(float(g @ dz) <= tol * tol * cost / dof)


def _gauss_newton(prob: _Problem, it: _Iterate, D: F64, cols: list[int], names: tuple[str, ...],
                  lim: F64, opts: SolverOptions, hist: list[float]) -> tuple[_Iterate, _Outcome]:
    """Iterate ``_damped_step`` until a convergence test holds, max_iter, or divergence; appends
    each accepted cost to hist. Returns the last iterate and the outcome."""
    ca = np.asarray(cols)
    lam = opts.damping_init
    dof = prob.n_equations - len(cols)
    n = 0
    for n in range(1, opts.max_iter + 1):
        A = it.normal_matrix()
        g = it.Js.T @ it.r
        rn = float(np.sqrt(it.cost))
        if rn == 0.0 or float((np.abs(g) / np.maximum(np.sqrt(A.diagonal()) * rn, 1e-300)).max()) <= opts.gtol:
            return it, _Outcome(SolverStatus.GTOL, SolverStatus.GTOL.text, n - 1)
        if _step_below_sigma(A, g, it.cost, dof, opts.step_sigma_tol):
            return it, _Outcome(SolverStatus.STEP_SIGMA, SolverStatus.STEP_SIGMA.text, n - 1)
        new, small, lam = _damped_step(prob, it, D, ca, g, lam, opts)
        if new is not None:
            decrease = it.cost - new.cost
            it = new
            hist.append(it.cost)
            over = np.nonzero(np.abs(it.x[ca]) > lim)[0]
            if over.size:
                i = int(over[0])
                return it, _Outcome(
                    SolverStatus.DIVERGED,
                    f"diverged: {names[i]} reached {it.x[cols][i]:.3g} (limit {lim[i]:g}); the initial "
                    "guess of the mounts or kinematics is too far off (check the hand-eye init)", n)
        if small:
            return it, _Outcome(SolverStatus.XTOL, SolverStatus.XTOL.text, n)
        if new is None:
            return it, _Outcome(SolverStatus.DIVERGED,
                                f"diverged: no step reduces the cost after {opts.max_tries} damping increases "
                                f"(cost {it.cost:.3g})", n)
        if decrease <= opts.ftol * (it.cost + decrease):
            return it, _Outcome(SolverStatus.FTOL, SolverStatus.FTOL.text, n)
    return it, _Outcome(SolverStatus.MAX_ITER, SolverStatus.MAX_ITER.text, n)


def _statistics(A: F64, D: F64, cost: float, dof: int) -> tuple[F64, F64, float, float]:
    """(std (k,), corr (k, k), cond, sigma2) at the solution, from the scaled normal matrix A
    (k, k) only: C_x = (J^T J)^-1 sigma^2 with sigma^2 = cost / dof."""
    k = A.shape[0]
    w = np.linalg.eigvalsh(A)
    cond = float(np.sqrt(w[-1] / w[0])) if w[0] > 0 else float("inf")
    try:
        Cz = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        Cz = np.full((k, k), np.nan)
    sigma2 = cost / dof
    Cx = Cz / np.outer(D, D) * sigma2
    sd = np.sqrt(np.maximum(np.diag(Cx), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = Cx / np.outer(sd, sd)
    return sd, corr, cond, sigma2


def _limits(model: KinematicModel, cols: list[int], opts: SolverOptions) -> F64:
    """Per identified parameter, its validity bound: rad for angles, m for lengths."""
    return np.where(model.angular[cols], opts.max_rotation_rad, opts.max_translation_m)


def identify(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    *,
    preconditioner: Preconditioner | None = None,
    params: Identifiability | Sequence[int] | None = None,
    options: SolverOptions | None = None,
    x0: ArrayLike | None = None,
) -> IdentificationResult:
    """Identify the error parameters ``params`` (default: ``select_identifiable`` on these shots)
    from joint values q (N, n) and measured poses ``meas`` (N shots), starting from x0 (default
    nominal) with the mounts T0_board_base / T0_flange_camera (e.g. from ``calib.handeye.shah``).
    preconditioner: default ``standard()``; options: default ``SolverOptions()``. Raises
    CalibrationError on invalid inputs (shapes, non-finite values, too few shots); a failed solve
    is reported through status and message.

    Steps: check the inputs; evaluate r and J at x0; scale the columns to unit norm (z = D x);
    screen the scaled normal matrix for rank deficiency; Gauss-Newton with a Levenberg-Marquardt
    safeguard (``_gauss_newton``); the statistics at the solution (``_statistics``)."""
    pre = standard() if preconditioner is None else preconditioner
    opts = SolverOptions() if options is None else options
    qa, x = _check_inputs(model, q, meas, pre, x0)
    T0bb, T0fc = _as_pose(T0_board_base, "T0_board_base"), _as_pose(T0_flange_camera, "T0_flange_camera")
    L = float(getattr(pre, "L", DEFAULT_L))
    cols = _resolve_params(model, params, qa, T0bb, T0fc, L)
    k = len(cols)
    name = str(getattr(pre, "name", type(pre).__name__))
    names = tuple(model.candidates[c].name for c in cols)
    ev = model.evaluator(qa, T0bb, T0fc, cols)
    prob = _Problem(ev, pre, meas, n_equations=0)
    r0, J0 = prob.residual_and_jacobian(x)
    prob = replace(prob, n_equations=_equation_count(pre, meas, r0.size, qa.shape[0], k))

    def result(status: SolverStatus, message: str, n_iter: int, hist: list[float], xv: F64,
               stats: tuple[F64, F64, float, float] | None = None) -> IdentificationResult:
        std = np.full(model.n_candidates, np.nan)
        if stats is None:
            corr, cond, sigma2 = np.full((k, k), np.nan), float("inf"), float("nan")
        else:
            std[cols], corr, cond, sigma2 = stats
        Tbb, Tfc = ev.mounts(xv)
        return IdentificationResult(
            x=xv, params=tuple(cols), names=names, success=status > 0, status=status, message=message,
            n_iter=n_iter, cost=hist[-1] if hist else float("nan"), cost_history=tuple(hist), std=std, corr=corr,
            cond=cond, T_board_base=Tbb, T_flange_camera=Tfc, preconditioner=name,
            n_equations=prob.n_equations, sigma2=sigma2,
        )

    if not (np.isfinite(r0).all() and np.isfinite(J0).all()):
        return result(SolverStatus.DIVERGED, "diverged: non-finite residual or Jacobian at the initial guess", 0, [], x)
    cost = float(r0 @ r0)
    hist = [cost]
    D = np.sqrt((J0 * J0).sum(axis=0))  # column scaling: z = D x makes every column unit-norm at x0
    it = _Iterate(x, cost, r0, J0 / np.where(D > 0, D, 1.0))
    deficient = _rank_deficiency(model, prob, D, it.normal_matrix(), x, L, opts.rank_tol)
    if deficient is not None:
        return result(SolverStatus.RANK_DEFICIENT, deficient, 0, hist, x)
    it, out = _gauss_newton(prob, it, D, cols, names, _limits(model, cols, opts), opts, hist)
    if out.status == SolverStatus.DIVERGED:
        return result(out.status, out.message, out.n_iter, hist, it.x)
    message = out.message if out.status > 0 else out.message + f" after {out.n_iter} iterations (cost {it.cost:.3g})"
    stats = _statistics(it.normal_matrix(), D, it.cost, prob.n_equations - k)
    return result(out.status, message, out.n_iter, hist, it.x, stats)
