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
order is kept, whatever the poses, so the choice is deterministic. The numerical rank from SciPy's
pivoted QR of the same matrix, with the same relative tolerance, is reported alongside.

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
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.model import KinematicModel, exp6_batch
from calib.precondition import DEFAULT_L, Measurements, Preconditioner, standard

F64 = NDArray[np.float64]

DEFAULT_TOL = 1e-6
MIN_JOINT_RANGE = 1e-3  # rad (or m): a joint moving less than this over all shots counts as still


class SolverStatus(IntEnum):
    """IdentificationResult.status; success == status > 0."""

    GTOL = 1  # converged: gradient (cosine between residual and every column) below gtol
    FTOL = 2  # converged: relative cost decrease below ftol
    XTOL = 3  # converged: scaled step below xtol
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
    rank: numerical rank of the scaled Jacobian (pivoted QR, relative tolerance ``tolerance``);
    singular_values: of the scaled (N*6, n_candidates) Jacobian, descending; names: of kept;
    note: non-empty when the greedy selection and the QR rank disagree (borderline conditioning)."""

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
        elif p.group in ("base", "camera"):
            t = p.group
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
    sv = np.linalg.svd(As, compute_uv=False) if As.size else np.zeros(0)
    if As.shape[1]:
        Rq = scipy.linalg.qr(As, mode="r", pivoting=True)[0]
        dg = np.abs(np.diag(Rq))
        rank = int(np.count_nonzero(dg > tol * max(float(dg[0]), 1e-300))) if dg.size else 0
    else:
        rank = 0
    note = ""
    if rank != len(kept):
        note = (f"borderline conditioning: the priority selection keeps {len(kept)} parameters but the "
                f"pivoted-QR rank at tolerance {tol:g} is {rank}")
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
    R = T[:3, :3]
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or det < 0:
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
    T0_board_base: ArrayLike = np.eye(4),
    T0_flange_camera: ArrayLike = np.eye(4),
    *,
    L: float | None = DEFAULT_L,
    tol: float = DEFAULT_TOL,
    min_joint_range: float = MIN_JOINT_RANGE,
) -> Identifiability:
    """A complete, non-redundant parameter set for these shots.

    q: (N, n) joint values of the shots (random well-spread poses give the structural set: 4 per
    revolute joint + 6 for a serial arm with board and camera unknown). T0_*: nominal mounts (4, 4).
    L: rotation lever of the standard delta (m). tol: relative tolerance (sine of the angle between
    a unit column and the span of the kept ones). See the module docstring for the priority order.
    Dropped reasons read "redundant with A, B" (structural) or "unobservable from these poses: ..."
    with what would help (e.g. "vary joint X")."""
    q = _as_q(model, q)
    L = DEFAULT_L if L is None else float(L)
    T0bb, T0fc = _as_pose(T0_board_base, "T0_board_base"), _as_pose(T0_flange_camera, "T0_flange_camera")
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


def _resolve_params(model: KinematicModel, params, q: F64, T0bb: F64, T0fc: F64, L: float) -> list[int]:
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
    options: SolverOptions = SolverOptions(),
    x0: ArrayLike | None = None,
) -> IdentificationResult:
    """Identify the error parameters ``params`` (default: ``select_identifiable`` on these shots)
    from joint values q (N, n) and measured poses ``meas`` (N shots), starting from x0 (default
    nominal) with the mounts T0_board_base / T0_flange_camera (e.g. from ``calib.handeye.shah``).
    preconditioner: default ``standard()``. Raises CalibrationError on invalid inputs (shapes,
    non-finite values, too few shots); a failed solve is reported through status and message."""
    pre = standard() if preconditioner is None else preconditioner
    if not hasattr(pre, "residual"):
        raise CalibrationError(f"preconditioner {pre!r} has no residual(T_pred, meas) method")
    if not isinstance(meas, Measurements):
        raise CalibrationError(f"meas must be calib.precondition.Measurements, got {type(meas).__name__}")
    q = _as_q(model, q)
    if q.shape[0] != meas.n_shots:
        raise CalibrationError(f"q has {q.shape[0]} shots but meas has {meas.n_shots}")
    T0bb, T0fc = _as_pose(T0_board_base, "T0_board_base"), _as_pose(T0_flange_camera, "T0_flange_camera")
    L = float(getattr(pre, "L", DEFAULT_L))
    cols = _resolve_params(model, params, q, T0bb, T0fc, L)
    k = len(cols)
    x = model.zeros() if x0 is None else np.array(x0, dtype=np.float64)
    if x.shape != (model.n_candidates,) or not np.all(np.isfinite(x)):
        raise CalibrationError(f"x0 must be finite with shape ({model.n_candidates},), got {x.shape}")
    name = str(getattr(pre, "name", type(pre).__name__))
    names = tuple(model.candidates[c].name for c in cols)

    idx = model._colmap[cols]  # inputs are checked once here, so the hot path skips the checks

    def evaluate(xv: F64, with_jac: bool):
        if with_jac:
            T, Jm = model._jacobian(q, xv, T0bb, T0fc, idx)
        else:
            T, Jm = model._predict(q, xv, T0bb, T0fc), None
        r, Jf = pre.residual(T, meas)
        r = np.asarray(r, dtype=np.float64)
        rv = r.reshape(-1)
        Jh = None
        if with_jac:
            Jf = np.asarray(Jf, dtype=np.float64).reshape(q.shape[0], -1, 6)
            Jh = (Jf @ Jm).reshape(-1, k)
        return rv, Jh

    rv, Jh = evaluate(x, True)
    m_eq = int(pre.n_equations(meas)) if hasattr(pre, "n_equations") else int(rv.size)
    if m_eq <= k:
        per = max(1, rv.size // max(1, q.shape[0]))
        raise CalibrationError(
            f"{q.shape[0]} shots give {m_eq} equations for {k} parameters: need at least "
            f"{k // per + 1} shots"
        )

    def fail(status: SolverStatus, message: str, n_iter: int, hist: list[float], xv: F64) -> IdentificationResult:
        cost_v = hist[-1] if hist else float("nan")
        return IdentificationResult(
            x=xv, params=tuple(cols), names=names, success=False, status=status, message=message,
            n_iter=n_iter, cost=cost_v, cost_history=tuple(hist), std=np.full(model.n_candidates, np.nan),
            corr=np.full((k, k), np.nan), cond=float("inf"), T_board_base=model.T_board_base(xv, T0bb),
            T_flange_camera=model.T_flange_camera(xv, T0fc), preconditioner=name, n_equations=m_eq,
        )

    if not (np.isfinite(rv).all() and np.isfinite(Jh).all()):
        return fail(STATUS_DIVERGED, "diverged: non-finite residual or Jacobian at the initial guess", 0, [], x)
    cost = float(rv @ rv)
    hist = [cost]
    D = np.sqrt((Jh * Jh).sum(axis=0))
    # Column scaling: z = D x makes every column of the Jacobian unit-norm at the start.
    Js = Jh / np.where(D > 0, D, 1.0)
    # Cheap rank test on the scaled normal matrix; the exact analysis (which also explains what is
    # missing) runs only when it flags, so the common case costs one 30x30 eigen-decomposition.
    A = Js.T @ Js
    if np.any(D == 0) or _gram_suspect(A, options.rank_tol):
        _, dropped, _, _, _ = _analyse(model, q, T0bb, T0fc, cols, L, options.rank_tol, x=x)
        if dropped or np.any(D == 0):
            if not dropped:
                dropped = [DroppedParameter(cols[i], model.candidates[cols[i]].name, DropKind.UNOBSERVABLE, (),
                                            "does not change the camera pose at all")
                           for i in np.nonzero(D == 0)[0]]
            detail = "; ".join(f"{d.name}: {d.message}" for d in dropped)
            return fail(
                STATUS_RANK_DEFICIENT,
                f"rank-deficient: {len(dropped)} of the {k} requested parameters cannot be identified from "
                f"these {q.shape[0]} shots ({', '.join(d.name for d in dropped)}): {detail}",
                0, hist, x,
            )
    lim = _limits(model, cols, options)
    ca = np.asarray(cols)
    lam = options.damping_init
    status, message, it = STATUS_MAX_ITER, STATUS_TEXT[STATUS_MAX_ITER], 0
    for it in range(1, options.max_iter + 1):
        if A is None:  # normal matrix of the current Js
            A = Js.T @ Js
        g = Js.T @ rv
        diag = A.diagonal()
        rn = float(np.sqrt(cost))
        if rn == 0.0 or float((np.abs(g) / np.maximum(np.sqrt(diag) * rn, 1e-300)).max()) <= options.gtol:
            status, message = STATUS_GTOL, STATUS_TEXT[STATUS_GTOL]
            it -= 1
            break
        dmax = float(diag.max())
        z = D * x[ca]
        accepted = small = False
        for _ in range(options.max_tries):
            try:
                dz = -np.linalg.solve(A + lam * np.eye(k) if lam > 0 else A, g)  # numpy: less overhead than scipy
            except np.linalg.LinAlgError:
                lam = max(lam * options.damping_up, options.damping_start * dmax)
                continue
            small = float(np.sqrt(dz @ dz)) <= options.xtol * (float(np.sqrt(z @ z)) + options.xtol)
            x_new = x.copy()
            x_new[ca] += dz / D
            # The trial's Jacobian comes along: accepted steps are the rule, and it is then the next
            # iteration's (and, at the end, the statistics') Jacobian without another evaluation.
            r_new, J_new = evaluate(x_new, True)
            c_new = float(r_new @ r_new)
            if not (np.isfinite(c_new) and np.isfinite(J_new.sum())):  # one reduction each, not a mask
                c_new = np.inf
            if c_new < cost or (small and c_new <= cost):
                accepted = True
                decrease = cost - c_new
                x, cost, rv, Js, A = x_new, c_new, r_new, J_new / D, None
                hist.append(cost)
                lam = lam / options.damping_down if lam > options.damping_start * dmax * 1e-6 else 0.0
                break
            if small:
                break
            lam = max(lam * options.damping_up, options.damping_start * dmax)
        if accepted and (np.abs(x[ca]) > lim).any():
            over = np.nonzero(np.abs(x[ca]) > lim)[0]
            if over.size:
                i = int(over[0])
                status = STATUS_DIVERGED
                message = (f"diverged: {names[i]} reached {x[cols][i]:.3g} (limit {lim[i]:g}); the initial "
                           "guess of the mounts or kinematics is too far off (check the hand-eye init)")
                break
        if small:
            status, message = STATUS_XTOL, STATUS_TEXT[STATUS_XTOL]
            break
        if not accepted:
            status = STATUS_DIVERGED
            message = (f"diverged: no step reduces the cost after {options.max_tries} damping increases "
                       f"(cost {cost:.3g})")
            break
        if decrease <= options.ftol * (cost + decrease):
            status, message = STATUS_FTOL, STATUS_TEXT[STATUS_FTOL]
            break
    if status == STATUS_DIVERGED:
        return fail(status, message, it, hist, x)
    # Statistics at the final x (Js is its scaled Jacobian), from the k x k normal matrix only.
    if A is None:
        A = Js.T @ Js
    w = np.linalg.eigvalsh(A)
    cond = float(np.sqrt(w[-1] / w[0])) if w[0] > 0 else float("inf")
    try:
        Cz = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        Cz = np.full((k, k), np.nan)
    dof = m_eq - k
    sigma2 = cost / dof
    Cx = Cz / np.outer(D, D) * sigma2
    sd = np.sqrt(np.maximum(np.diag(Cx), 0.0))
    std = np.full(model.n_candidates, np.nan)
    std[cols] = sd
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = Cx / np.outer(sd, sd)
    E = exp6_batch(x[model._twist_idx[[0, -1]]])  # base and camera twists
    return IdentificationResult(
        x=x, params=tuple(cols), names=names, success=status > 0, status=status,
        message=message if status > 0 else message + f" after {it} iterations (cost {cost:.3g})",
        n_iter=it, cost=cost, cost_history=tuple(hist), std=std, corr=corr, cond=cond,
        T_board_base=T0bb @ E[0], T_flange_camera=T0fc @ E[1],
        preconditioner=name, n_equations=m_eq, sigma2=sigma2,
    )
