"""Do no harm: the exported model is chosen on held-out evidence (``station calibrate`` and
``station recalibrate``).

Nested candidates on the identification shots, simplest first:
  1. hand-eye-world on nominal kinematics (board->base and flange->camera only),
  2. plus the joint offsets,
  3. the full identifiable set.
Each is cross-validated over the identification shots (k folds, the same preconditioning and
noise model as the fit); ``calib.selection.choose_nested`` keeps the simplest that no richer one
beats significantly on the per-shot held-out errors. Then, whatever the cross-validation said, a
model worse than hand-eye-world on the verification shots (position or rotation) is never
exported: the choice steps back to the next simpler candidate. Every candidate's errors are
reported (calibration.json "model_selection", report.md).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibrationError
from calib.handeye import HandEye
from calib.identify import identify
from calib.model import KinematicModel
from calib.precondition import Measurements, Preconditioner
from calib.selection import choose_nested, kfold
from station.dataset import Dataset
from station.results import SELECTION_ALPHA, CalibrateOptions, Candidate, MethodResult, Selection, ShotObservation

F64 = NDArray[np.float64]

CV_FOLDS = 5
ALPHA = SELECTION_ALPHA
NAMES = ("hand-eye-world (nominal kinematics)", "+ joint offsets", "full identifiable set")


def nested_sets(model: KinematicModel, kept: Sequence[int]) -> list[tuple[str, tuple[int, ...]]]:
    """(name, parameter indices) of the nested candidates; duplicates (same set) left out."""
    kept = sorted(int(i) for i in kept)
    hew = tuple(i for i in kept if model.candidates[i].group in ("base", "camera"))
    off = tuple(i for i in kept if model.candidates[i].group in ("base", "camera") or model.candidates[i].kind == "offset")
    out: list[tuple[str, tuple[int, ...]]] = []
    for name, cols in zip(NAMES, (hew, off, tuple(kept)), strict=True):
        if cols and all(cols != c for _, c in out):
            out.append((name, cols))
    return out


def subset(meas: Measurements, idx: NDArray[np.int64]) -> Measurements:
    """The measurements of shots ``idx``."""
    return Measurements(
        meas.T_board_camera[idx],
        None if meas.cov is None else meas.cov[idx],
        None if meas.corners is None else tuple(meas.corners[int(i)] for i in idx),
        meas.camera,
        meas.board_points,
    )


def pose_errors(T_pred: F64, T_meas: F64) -> tuple[F64, F64]:
    """Per-shot position (m) and rotation (rad) errors between (N, 4, 4) poses."""
    from calib.se3 import rotation_angle

    dp = np.linalg.norm(T_pred[:, :3, 3] - T_meas[:, :3, 3], axis=1)
    dr = rotation_angle(np.swapaxes(T_meas[:, :3, :3], 1, 2) @ T_pred[:, :3, :3])
    return dp, np.asarray(dr, dtype=np.float64)


def cross_validate(model: KinematicModel, q: F64, meas: Measurements, T0bb: F64, T0fc: F64, pre: Preconditioner,
                   cols: Sequence[int], folds: list[NDArray[np.int64]]) -> tuple[F64, F64] | None:
    """Per-shot held-out position and rotation errors of the candidate ``cols`` (each shot predicted
    by the fit on the other folds); None when some fold cannot fit it."""
    n = q.shape[0]
    pos, rot = np.full(n, np.nan), np.full(n, np.nan)
    for test in folds:
        train = np.setdiff1d(np.arange(n), test)
        try:
            r = identify(model, q[train], subset(meas, train), T0bb, T0fc, preconditioner=pre, params=list(cols))
        except CalibrationError:
            return None
        if not r.success:
            return None
        T = model.predict(q[test], r.x, T0bb, T0fc)
        pos[test], rot[test] = pose_errors(T, meas.T_board_camera[test])
    return pos, rot


def choose_model(
    model: KinematicModel,
    q_ident: F64,
    meas_ident: Measurements,
    T0bb: F64,
    T0fc: F64,
    pre: Preconditioner,
    kept: Sequence[int],
    full: MethodResult,
    fit: Callable[[str, tuple[int, ...]], MethodResult | None],
    *,
    seed: int = 0,
    floor: int = 0,
) -> tuple[MethodResult, Selection]:
    """Choose the exported model (see the module docstring).

    full: the full model's MethodResult (already fitted); fit(name, cols): the MethodResult of a
    candidate fitted on all identification shots (None if it cannot be), whose ``verification`` holds
    its held-out metrics. Returns (chosen MethodResult, Selection)."""
    sets = nested_sets(model, kept)
    n = q_ident.shape[0]
    k = min(CV_FOLDS, n)
    folds = kfold(n, k, seed) if n >= 4 else []
    cv: list[tuple[F64, F64] | None] = [
        cross_validate(model, q_ident, meas_ident, T0bb, T0fc, pre, cols, folds) if folds else None for _, cols in sets
    ]
    names = [nm for nm, _ in sets]
    if cv[0] is None:
        # Too few shots to cross-validate even hand-eye-world: no evidence for anything richer than
        # what the fit itself did; keep the full model (the acceptance gates judge it).
        return full, Selection(tuple(Candidate(nm, cols, None, None) for nm, cols in sets), len(sets) - 1,
                               ("too few identification shots to cross-validate",), k)
    choice = choose_nested(names, [c[0] if c else None for c in cv], [c[1] if c else None for c in cv], ALPHA)
    fitted: dict[int, MethodResult | None] = {len(sets) - 1: full}

    def result(j: int) -> MethodResult | None:
        if j not in fitted:
            fitted[j] = fit(sets[j][0], sets[j][1])
        return fitted[j]

    steps = list(choice.steps)
    j = choice.index
    if j < min(floor, len(sets) - 1):
        j = min(floor, len(sets) - 1)
        steps.append(f"{names[j]}: the class of the model in use; a recalibration does not export a simpler one")
    hew = result(0)
    if hew is not None and hew.verification is not None:
        while j > 0:
            m = result(j)
            v, h = (m.verification if m is not None else None), hew.verification
            if m is not None and v is not None and v.position_m <= h.position_m and v.rotation_rad <= h.rotation_rad:
                break
            if m is not None and v is not None:
                steps.append(f"{names[j]}: worse than hand-eye-world on the verification shots "
                             f"({v.position_m * 1e6:.1f} vs {h.position_m * 1e6:.1f} µm, "
                             f"{v.rotation_rad * 1e6:.1f} vs {h.rotation_rad * 1e6:.1f} µrad): not exported")
            j -= 1
    chosen = result(j)
    if chosen is None:  # the simplest cannot be fitted on all shots: keep what calibrate did
        j, chosen = len(sets) - 1, full
    cands: list[Candidate] = []
    for i, (nm, cols) in enumerate(sets):
        cvi = cv[i]
        m = result(i)  # every candidate's verification errors are reported
        ver = m.verification if m is not None else None
        cands.append(Candidate(
            nm, cols,
            float(np.mean(cvi[0])) if cvi is not None else None,
            float(np.mean(cvi[1])) if cvi is not None else None,
            ver.position_m if ver is not None else None,
            ver.rotation_rad if ver is not None else None,
            "" if cvi is not None else "not supported: cannot be fitted on every fold",
        ))
    return chosen, Selection(tuple(cands), j, tuple(steps), k)


__all__ = ["Candidate", "Selection", "choose_model", "cross_validate", "nested_sets", "pose_errors", "subset"]


def select_for_run(model: KinematicModel, ds: Dataset, ident: Sequence[ShotObservation], ver: Sequence[ShotObservation],
                   meas: Measurements, he: HandEye, kept: Sequence[int], options: CalibrateOptions,
                   full: MethodResult) -> tuple[MethodResult, Selection]:
    """``choose_model`` wired to ``station.calibrate``'s pieces: ident / ver the identification and
    verification ShotObservations, meas the identification measurements the exported mode fits
    (with its noise model), he Shah's guess, options the CalibrateOptions, full the full model's
    MethodResult."""
    from station.calibrate import split_metrics

    mode = options.preconditioning
    pre = options.preconditioner(mode)
    q_id = np.stack([s.q for s in ident])
    Tbb, Tfc, L = he.T_board_base, he.T_flange_camera, options.L

    def fit(name: str, cols: tuple[int, ...]) -> MethodResult | None:
        try:
            r = identify(model, q_id, meas, Tbb, Tfc, preconditioner=pre, params=list(cols))
        except CalibrationError:
            return None
        if not r.success:
            return None
        return MethodResult(
            f"combined {mode}, {name}",
            split_metrics(model, ident, r.x, Tbb, Tfc, ds, L),
            split_metrics(model, ver, r.x, Tbb, Tfc, ds, L),
            split_metrics(model, list(ver) or list(ident), r.x, Tbb, Tfc, ds, L, against_truth=True),
            r.T_board_base, r.T_flange_camera, r.x, r,
        )

    return choose_model(model, q_id, meas, Tbb, Tfc, pre, kept, full, fit, seed=options.seed,
                        floor=int(getattr(options, "min_nested", 0)))
