"""Optimal measurement configurations: pick N views from a feasible pool to maximise an
information criterion of the identification (the seed's "measurement configurations
optimization").

Per candidate view v (joint values q_v on the NOMINAL model, rough mounts) the identification
sees the camera pose through the model Jacobian J_v (6, k) of the identifiable parameters. Two
criteria, both of the form log det(sum_{v in S} F_v^T F_v) with a per-view factor F_v (6, k):

- ``d`` (D-optimal on the Fisher information): F_v = Sigma_v^(-1/2) J_v with Sigma_v the predicted
  covariance of the view's pose error: the PnP covariance of the corners the camera would see there
  (sigma_px^2 (sum_c P_c^T P_c)^-1, P_c the pixel-to-pose Jacobian of each visible corner, projected
  with the camera model) plus sigma_q^2 J_q J_q^T of the joint-reading noise. Maximising det of the
  information minimises the volume of the parameters' confidence ellipsoid.
- ``o1`` (observability index O1, Borm & Menq): the geometric mean of the singular values of the
  stacked, column-scaled standard-delta Jacobian (rows dP and (L/4) R^T w, as
  ``calib.identify.select_identifiable``) over sqrt(6 N); for a fixed N its maximiser is that of
  det(J^T J), i.e. D-optimality without the noise model.

Search: greedy (each step adds the view of largest log-det gain, a 6x6 determinant per candidate
by the matrix determinant lemma, all candidates at once), then Fedorov exchange (swap a chosen view
for an unchosen one while the criterion grows). The pool itself holds only feasible,
non-overlapping views (``calib.planning``), so every subset satisfies the planner's constraints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.model import KinematicModel
from calib.precondition import DEFAULT_L
from calib.projection import camera_theta, project

F64 = NDArray[np.float64]

CRITERIA = ("d", "o1")
DEFAULT_PIXEL_SIGMA_PX = 0.005  # corner noise the design assumes (the station's refined corners: ~0.003-0.005 px)
DEFAULT_ENCODER_SIGMA_RAD = 1e-5


@dataclass(frozen=True)
class DesignOptions:
    """criterion: "d" | "o1"; pixel_sigma_px, encoder_sigma_rad: the noise model of "d";
    exchange_passes: Fedorov passes at most; n_random: random subsets the result is compared with;
    seed: their random stream; ridge: relative regulariser of the information while it is still
    rank-deficient (early greedy steps)."""

    criterion: str = "d"
    pixel_sigma_px: float = DEFAULT_PIXEL_SIGMA_PX
    encoder_sigma_rad: float = DEFAULT_ENCODER_SIGMA_RAD
    exchange_passes: int = 10
    n_random: int = 100
    seed: int = 0
    ridge: float = 1e-9

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise CalibrationError(f"unknown design criterion {self.criterion!r} (choose from {', '.join(CRITERIA)})")
        if not (self.pixel_sigma_px > 0 and self.encoder_sigma_rad >= 0):
            raise CalibrationError("design noise model: pixel_sigma_px must be > 0 and encoder_sigma_rad >= 0")


@dataclass(frozen=True, eq=False)
class Design:
    """chosen: pool indices of the selected views (in selection order); index: the criterion of
    the selection (log det for "d", O1 for "o1"); random_index: (n_random,) the same for random
    subsets of the pool of the same size; criterion; params: the parameters the information is
    about; gains: log-det gain of each greedy step; exchanges: swaps made."""

    chosen: tuple[int, ...]
    index: float
    random_index: F64
    criterion: str
    params: tuple[int, ...]
    exchanges: int

    @property
    def random_median(self) -> float:
        return float(np.median(self.random_index)) if self.random_index.size else float("nan")

    @property
    def random_best(self) -> float:
        return float(np.max(self.random_index)) if self.random_index.size else float("nan")

    def summary(self) -> str:
        """One line: the index against random subsets of the pool."""
        name = "log det of the information" if self.criterion == "d" else "observability index O1"
        if self.criterion == "d":
            gain = f"det x{np.exp(self.index - self.random_median):.3g} vs the random median"
        else:
            gain = f"{self.index / self.random_median:.3g}x the random median"
        return (f"{name} {self.index:.4g} ({gain}; best of {self.random_index.size} random subsets "
                f"{self.random_best:.4g}, median {self.random_median:.4g})")


def view_factors(
    model: KinematicModel,
    q: ArrayLike,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    params: Sequence[int],
    camera: CameraModel,
    board_points: ArrayLike,
    options: DesignOptions = DesignOptions(),
    *,
    min_corners: int = 4,
) -> F64:
    """Per-view factors F (P, 6, k) of the criterion (module docstring) at joint values q (P, n),
    nominal model (x = 0). board_points (K, 3): the board's corners (visible ones are found by
    projection). Views seeing fewer than min_corners corners get F = 0."""
    q2 = np.atleast_2d(np.asarray(q, dtype=np.float64))
    cols = list(params)
    T, J = model.jacobian(q2, None, T0_board_base, T0_flange_camera, cols=cols)
    P = q2.shape[0]
    if options.criterion == "o1":
        Rt = np.swapaxes(T[:, :3, :3], 1, 2)
        F = J.copy()
        F[:, 3:] = (DEFAULT_L / 4.0) * (Rt @ J[:, 3:])
        return F
    offsets = [i for i, p in enumerate(model.candidates) if p.kind == "offset"]
    _, Jq = model.jacobian(q2, None, T0_board_base, T0_flange_camera, cols=offsets)
    theta = camera_theta(camera)
    X = np.asarray(board_points, dtype=np.float64)
    F = np.zeros((P, 6, len(cols)))
    for v in range(P):
        R, p = T[v, :3, :3], T[v, :3, 3]
        d = X - p
        Xc = d @ R
        front = Xc[:, 2] > 1e-3
        if front.sum() < min_corners:
            continue
        pr = project(theta, Xc[front], jac_point=True)
        uv = pr.uv
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
        if inside.sum() < min_corners:
            continue
        assert pr.d_uv_d_Xc is not None  # asked for (jac_point)
        A = pr.d_uv_d_Xc[inside] @ R.T  # (M, 2, 3): d px / d X_c . R^T
        dd = d[front][inside]
        Pc = np.concatenate([-A, np.cross(A, dd[:, None, :])], axis=2)  # (M, 2, 6)
        H = np.einsum("mai,maj->ij", Pc, Pc) / options.pixel_sigma_px**2
        Sig = np.linalg.inv(H + 1e-30 * np.eye(6)) + options.encoder_sigma_rad**2 * (Jq[v] @ Jq[v].T)
        Lc = np.linalg.cholesky(np.linalg.inv(0.5 * (Sig + Sig.T)))
        F[v] = Lc.T @ J[v]
    return F


def _logdet(M: F64) -> float:
    s, ld = np.linalg.slogdet(M)
    return float(ld) if s > 0 else -np.inf


def _gains(Minv: F64, F: F64) -> F64:
    """log det(I + F_v M^-1 F_v^T) for every candidate (P,)."""
    G = F @ Minv @ np.swapaxes(F, 1, 2)
    G[:, np.arange(6), np.arange(6)] += 1.0
    s, ld = np.linalg.slogdet(G)
    return np.where(s > 0, ld, -np.inf)


def design_index(F: F64, chosen: Sequence[int] | NDArray[np.int64], criterion: str, ridge: float = 0.0) -> float:
    """The criterion of a subset: log det(sum F^T F + ridge I) for "d"; O1 for "o1" (F column-scaled).
    ridge > 0 keeps log det finite for subsets too small to determine every parameter (fewer than
    k / 6 views), as in the search; -inf for a singular information without it."""
    Fs = F[list(chosen)]
    M = np.einsum("vai,vaj->ij", Fs, Fs)
    if criterion == "d":
        M = M + ridge * np.eye(M.shape[0])
        return _logdet(M)
    k = M.shape[0]
    ev = np.clip(np.linalg.eigvalsh(M), 0.0, None)
    return float(np.exp(np.sum(np.log(np.sqrt(np.maximum(ev, 1e-300)))) / k) / np.sqrt(6 * len(chosen)))


def select_views(F: F64, n: int, options: DesignOptions = DesignOptions(), *, params: Sequence[int] = (),
                 required: Sequence[int] = ()) -> Design:
    """Choose n of the P pool views (factors F (P, 6, k)) by greedy + exchange; ``required``
    views are always kept. Columns are scaled to unit norm over the pool first (the criterion's
    maximiser does not depend on it; the numbers do, and O1 needs it)."""
    F = np.asarray(F, dtype=np.float64)
    P, _, k = F.shape
    if not (0 < n <= P):
        raise CalibrationError(f"cannot choose {n} views from a pool of {P}")
    D = np.sqrt(np.einsum("vai,vai->i", F, F))
    if np.any(D == 0):
        raise CalibrationError("a parameter is not observed by any view of the pool (enlarge the pool)")
    Fs = F / D
    eps = options.ridge * float(np.sum(Fs * Fs)) / k
    chosen = [int(i) for i in required]
    M = np.einsum("vai,vaj->ij", Fs[chosen], Fs[chosen]) + eps * np.eye(k) if chosen else eps * np.eye(k)
    avail = np.ones(P, bool)
    avail[chosen] = False
    while len(chosen) < n:
        g = _gains(np.linalg.inv(M), Fs)
        g[~avail] = -np.inf
        v = int(np.argmax(g))
        chosen.append(v)
        avail[v] = False
        M = M + Fs[v].T @ Fs[v]
    # Fedorov exchange on the non-required views
    fixed = set(int(i) for i in required)
    swaps = 0
    for _ in range(options.exchange_passes):
        improved = False
        for pos in range(len(chosen)):
            s = chosen[pos]
            if s in fixed:
                continue
            Mm = M - Fs[s].T @ Fs[s]
            g = _gains(np.linalg.inv(Mm), Fs)
            g[~avail] = -np.inf
            v = int(np.argmax(g))
            cur = _logdet(M) - _logdet(Mm)
            if g[v] > cur + 1e-9:
                chosen[pos] = v
                avail[v], avail[s] = False, True
                M = Mm + Fs[v].T @ Fs[v]
                swaps += 1
                improved = True
        if not improved:
            break
    rng = np.random.default_rng(options.seed)
    # the same regulariser as the search: finite, comparable figures even when n views cannot
    # determine all k parameters (6 n < k; calibrate refuses such a set anyway)
    rand = np.array([design_index(Fs, rng.choice(P, n, replace=False), options.criterion, eps)
                     for _ in range(options.n_random)])
    return Design(tuple(chosen), design_index(Fs, chosen, options.criterion, eps), rand, options.criterion,
                  tuple(params), swaps)
