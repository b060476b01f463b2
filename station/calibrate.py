"""The calibration pipeline behind ``station calibrate`` (Steps 2-4 of the method).

dataset -> observations (ChArUco + PnP, in parallel) -> exclusions -> identification/verification
split -> Shah's robot-world/hand-eye guess on nominal kinematics -> identifiable parameter set ->
Gauss-Newton identification (the chosen preconditioning, and the others for comparison) ->
metrics on both splits (and against the simulator's truth when the shots carry it).

The pipeline returns a ``CalibrationRun`` (``station.results``); it never prints and writes no
files: ``station.report.write_outputs`` turns a run into ``corrected.urdf``, ``calibration.json``,
``report.md`` and ``errors.png``. Progress goes through a callback.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibrationError
from calib.handeye import HandEye, shah
from calib.identify import Identifiability, SolverOptions, identify, select_identifiable
from calib.metrics import error_against_truth, pose_metrics
from calib.model import KinematicModel
from calib.precondition import Measurements, Preconditioner, Weighted
from calib.sanity import check_identification_shots, check_motion_consistency, structural_parameter_count
from station.dataset import Dataset, Shot, load_dataset
from station.errors import DatasetError, StationError
from station.results import (
    NEEDS_COVARIANCE,
    PRECONDITIONINGS,
    TRUTH_KEY,
    CalibrateOptions,
    CalibrationRun,
    MethodResult,
    Progress,
    Selection,
    ShotObservation,
    SplitMetrics,
)

if TYPE_CHECKING:  # imported where used (station.ml's fits and the independent verification are lazy)
    from calib.identify import IdentificationResult
    from calib.reprojection import ReprojectionResult
    from station.independent import IndependentVerification
    from station.ml import MethodDetails, VerificationUncertainty

F64 = NDArray[np.float64]

# --------------------------------------------------------------------------------------------------
# Observations


def observe_dataset(
    ds: Dataset, options: CalibrateOptions, progress: Progress | None = None
) -> tuple[list[ShotObservation], list[tuple[int, str]]]:
    """Turn every shot into a measured pose, or an exclusion with its reason."""
    from calib.observations import Observation, reject_outliers
    from station.observe import observe_images

    used: dict[int, ShotObservation] = {}
    excluded: list[tuple[int, str]] = []
    truth = {s.id: _truth_of(s, ds) for s in ds.shots}
    by_id = {s.id: s for s in ds.shots}
    image_shots = [s for s in ds.shots if s.image is not None]
    if image_shots:
        assert ds.camera is not None and ds.board is not None  # the loader guarantees it
        items = [(s.id, ds.image_path(s)) for s in image_shots]
        cb = None if progress is None else (lambda done, total: progress("detect", done, total))
        results = observe_images(
            items, ds.camera, ds.board, workers=options.workers, progress=cb, min_corners=options.min_corners
        )
        bad = [r for r in results if not isinstance(r, Observation) and r.bad_input]
        if bad:
            shot = by_id[int(bad[0].shot_id)]
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise DatasetError(f"{ds.image_path(shot)}: shot {shot.id}: {bad[0].reason}{more}")
        obs = [r for r in results if isinstance(r, Observation)]
        excluded += [(int(r.shot_id), r.reason) for r in results if not isinstance(r, Observation)]
        kept, rejected = reject_outliers(obs, factor=options.outlier_factor)
        excluded += [(int(r.shot_id), r.reason) for r in rejected]
        for o in kept:
            sid = int(o.shot_id)
            used[sid] = ShotObservation(
                sid, by_id[sid].q, o.T_board_camera, np.asarray(o.corner_ids, np.int64), o.corners_px, o.cov,
                float(o.rms_px), truth[sid],
            )
    for s in ds.shots:
        if s.T_board_camera is not None:
            used[s.id] = ShotObservation(s.id, s.q, np.array(s.T_board_camera), T_true=truth[s.id])
    order = [s.id for s in ds.shots if s.id in used]
    excluded.sort()
    return [used[i] for i in order], excluded


def _truth_of(shot: Shot, ds: Dataset) -> F64 | None:
    v = shot.extra.get(TRUTH_KEY)
    if v is None:
        return None
    T = np.asarray(v, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DatasetError(f"{ds.folder / 'shots.jsonl'}: shot {shot.id}, field {TRUTH_KEY}: not a 4x4 matrix")
    return T


def split_shots(
    ids: Sequence[int], options: CalibrateOptions
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(identification ids, verification ids). Explicit ids win; else a seeded random fraction."""
    ids = list(ids)
    if options.verify_ids is not None:
        unknown = sorted(set(options.verify_ids) - set(ids))
        if unknown:
            raise StationError(f"verification shot ids {unknown} are not among the usable shots")
        ver = [i for i in ids if i in set(options.verify_ids)]
    else:
        n_ver = int(round(options.verify_fraction * len(ids)))
        rng = np.random.default_rng(options.seed)
        ver = sorted(rng.choice(ids, size=n_ver, replace=False).tolist()) if n_ver else []
    ident = tuple(i for i in ids if i not in set(ver))
    return ident, tuple(ver)


# --------------------------------------------------------------------------------------------------
# Metrics


def _covariances(shots: Sequence[ShotObservation]) -> F64 | None:
    """The shots' PnP covariances (N, 6, 6), or None unless every shot has one."""
    covs = [s.cov for s in shots if s.cov is not None]
    return np.stack(covs) if covs and len(covs) == len(shots) else None


def _corners(shots: Sequence[ShotObservation]) -> tuple[tuple[NDArray[np.int64], F64], ...] | None:
    """Per shot (corner ids (M,), px (M, 2)), or None unless every shot has detected corners."""
    out = []
    for s in shots:
        if s.corner_ids is None or s.corners_px is None:
            return None
        out.append((s.corner_ids, s.corners_px))
    return tuple(out)


def _measurements(shots: Sequence[ShotObservation], ds: Dataset) -> Measurements:
    corners = _corners(shots) if ds.board is not None else None
    return Measurements(
        np.stack([s.T_board_camera for s in shots]),
        cov=_covariances(shots),
        corners=corners,
        camera=ds.camera if corners is not None else None,
        board_points=ds.board.corners_board() if corners is not None and ds.board is not None else None,
    )


def encoder_covariance(model: KinematicModel, q: F64, T0_board_base: F64, T0_flange_camera: F64) -> F64:
    """J_q J_q^T (N, 6, 6): the pose covariance per unit (rad^2) of joint-reading noise. J_q (N, 6, n)
    is the derivative of the nominal camera pose (board-aligned twist, as ``Measurements.cov``)
    w.r.t. the joint readings, i.e. the model Jacobian of the joint-offset candidates."""
    offsets = [c for c, p in enumerate(model.candidates) if p.kind == "offset"]
    _, Jq = model.jacobian(q, model.zeros(), T0_board_base, T0_flange_camera, cols=offsets)
    return Jq @ np.swapaxes(Jq, 1, 2)


def with_encoder_noise(meas: Measurements, JJt: F64, sigma_q: float) -> Measurements:
    """``meas`` with sigma_q^2 J_q J_q^T (``encoder_covariance``) added to every shot's covariance.
    Raises CalibrationError when the measurements carry no covariances (pose-only shots)."""
    if meas.cov is None:
        raise CalibrationError("encoder noise can only be added to PnP pose covariances; these shots have none")
    return Measurements(meas.T_board_camera, meas.cov + sigma_q**2 * JJt, meas.corners, meas.camera,
                        meas.board_points)


def estimate_encoder_sigma(model: KinematicModel, q: F64, meas: Measurements, T0_board_base: F64,
                           T0_flange_camera: F64, pre: Preconditioner, params: Identifiability | Sequence[int] | None,
                           lo: float = 1e-7, hi: float = 1e-3, steps: int = 12) -> float:
    """The joint-reading noise (rad, 1 sigma) that the residuals call for: bisection (in log sigma)
    for normalised residual variance sigma^2_hat = 1 of the weighted fit with sigma^2 J_q J_q^T added to
    the PnP covariances. 0 when the PnP covariances alone give sigma^2_hat <= 1; hi when even hi
    does not (then other errors dominate and the weighting is only as good as that bound)."""
    JJt = encoder_covariance(model, q, T0_board_base, T0_flange_camera)  # once, not per trial sigma

    def s2(sig: float) -> float:
        m = with_encoder_noise(meas, JJt, sig) if sig > 0 else meas
        r = identify(model, q, m, T0_board_base, T0_flange_camera, preconditioner=pre, params=params)
        return float(r.sigma2) if r.success else float("nan")

    base = s2(0.0)
    if not np.isfinite(base) or base <= 1.0:
        return 0.0
    a, b = np.log(lo), np.log(hi)
    if s2(hi) > 1.0:
        return hi
    for _ in range(steps):
        mid = 0.5 * (a + b)
        if s2(float(np.exp(mid))) > 1.0:
            a = mid
        else:
            b = mid
    return float(np.exp(0.5 * (a + b)))


def split_metrics(
    model: KinematicModel,
    shots: Sequence[ShotObservation],
    x: F64,
    T_board_base: F64,
    T_flange_camera: F64,
    ds: Dataset,
    L: float,
    *,
    against_truth: bool = False,
) -> SplitMetrics | None:
    """The seed's table on a set of shots (None if empty). Against the truth the reference pose is
    the simulator's true camera pose instead of the PnP measurement."""
    if not shots:
        return None
    if against_truth:
        truth = [s.T_true for s in shots if s.T_true is not None]
        if len(truth) != len(shots):
            return None
        ref = np.stack(truth)
    else:
        ref = np.stack([s.T_board_camera for s in shots])
    q = np.stack([s.q for s in shots])
    T_pred = model.predict(q, x, T_board_base, T_flange_camera)
    if against_truth:
        pm = error_against_truth(T_pred, ref, L=L)
    else:
        corners = _corners(shots) if ds.camera is not None and ds.board is not None else None
        pm = pose_metrics(
            T_pred,
            ref,
            L=L,
            corners=corners,
            camera=ds.camera if corners is not None else None,
            board_points=ds.board.corners_board() if corners is not None and ds.board is not None else None,
        )
    return SplitMetrics(
        len(shots),
        pm.fitness,
        pm.mean_position_error_m,
        pm.mean_rotation_error_rad,
        pm.mean_rotation_error_z_rad,
        pm.reprojection_rms_px if not against_truth else float("nan"),
    )


# --------------------------------------------------------------------------------------------------
# The run


def calibrate_dataset(
    dataset: Path | str | Dataset,
    options: CalibrateOptions | None = None,
    progress: Progress | None = None,
    verify_dataset: Path | str | Dataset | None = None,
) -> CalibrationRun:
    """Calibrate a dataset (a folder or a loaded ``Dataset``) and return the run; nothing is
    written (``station.report.write_outputs(run, out_dir)`` does that). Raises DatasetError on bad
    input and CalibrationError when the data cannot identify the model (too few shots,
    unobservable parameters, divergence). verify_dataset: a separate acquisition of the same
    station, planned independently (``station.independent``), on which the exported model is
    evaluated (``CalibrationRun.independent``); DatasetError when it is not of the same station."""
    if options is None:
        options = CalibrateOptions()
    if not isinstance(options, CalibrateOptions):
        raise TypeError(
            f"calibrate_dataset(dataset, options, progress): options must be CalibrateOptions, got "
            f"{type(options).__name__} (it no longer takes an output folder: write the run with "
            "station.report.write_outputs(run, out_dir))"
        )
    from calib.observations import single_thread_blas

    # One BLAS thread for the whole run, not only the detection: the identification's matrices
    # are small (~200 x 40), and OpenBLAS's second thread spinning for each of their thousands
    # of products was ~15% of `station calibrate`'s CPU on two shared cores (same results, bit
    # for bit: checked on calibration.json).
    with single_thread_blas():
        return _calibrate_dataset(dataset, options, progress, verify_dataset)


def _calibrate_dataset(
    dataset: Path | str | Dataset, options: CalibrateOptions, progress: Progress | None,
    verify_dataset: Path | str | Dataset | None,
) -> CalibrationRun:
    """``calibrate_dataset`` once its options are checked, in its BLAS context: the named steps
    below, in order, each timed into ``CalibrationRun.timings`` (s)."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ds, vds = _load_inputs(dataset, verify_dataset)
    timings["load"] = time.perf_counter() - t0

    obs = _observe(ds, options, progress, timings)
    split = _split(ds, obs, options)

    t = time.perf_counter()
    if progress:
        progress("identify", 0, 1)
    he, q_id, meas, sel = _hand_eye_and_parameters(ds, obs, split, options)
    options, modes = _resolve_modes(ds, options, meas)
    prob = _Problem(ds, obs.model, split, options, modes, he, q_id, meas, sel)
    methods = [_shah_method(prob)]
    noise = _encoder_noise(prob)
    results = _identify_methods(prob, noise)
    methods.extend(results[mode] for mode in PRECONDITIONINGS if mode in results)
    chosen, selection = _select_model(prob, noise, results[options.preconditioning])
    if chosen is not results[options.preconditioning]:
        methods.append(chosen)
    timings["identify"] = time.perf_counter() - t

    uncertainty = None
    if split.ver or vds is not None:
        C, s_q, src = _covariance(obs.model, q_id, _fit_measurements(prob, noise), he, chosen, options,
                                  noise.encoder_sigma, results)
        uncertainty = _uncertainty(obs.model, he, chosen, split.ver, C, s_q, src)
    if progress:
        progress("identify", 1, 1)
    independent = None
    if vds is not None:
        t = time.perf_counter()
        independent = independent_verification(vds, options, obs.model, he, methods, chosen, split.ident, C, s_q, src,
                                               progress)
        timings["independent_verification"] = time.perf_counter() - t

    run = CalibrationRun(
        ds, obs.fingerprint, options, obs.model, tuple(obs.used), tuple(obs.excluded), tuple(split.ident_ids),
        tuple(split.ver_ids), sel, tuple(methods), chosen, timings,
        encoder_sigma_rad=noise.encoder_sigma if "weighted" in modes else None,
        uncertainty=uncertainty,
        selection=selection,
        independent=independent,
    )
    timings["total"] = time.perf_counter() - t0  # the run holds this dict: its total includes building it
    return run


@dataclass(frozen=True)
class _Observed:
    """The observation step's output: the usable shots, the excluded ones (id, reason), the
    nominal model and the dataset's fingerprint."""

    used: list[ShotObservation]
    excluded: list[tuple[int, str]]
    model: KinematicModel
    fingerprint: str


@dataclass(frozen=True)
class _Split:
    """The identification / verification split of the usable shots (ids and observations)."""

    ident_ids: tuple[int, ...]
    ver_ids: tuple[int, ...]
    ident: list[ShotObservation]
    ver: list[ShotObservation]


@dataclass(frozen=True)
class _Problem:
    """What every identification of the run shares: options with the preconditioning resolved,
    the modes to run (the chosen first), Shah's guess, the identification shots' joint readings
    q_id (N, n) and measurements, and the identifiable parameter set."""

    ds: Dataset
    model: KinematicModel
    split: _Split
    options: CalibrateOptions
    modes: list[str]
    he: HandEye
    q_id: F64
    meas: Measurements
    sel: Identifiability


@dataclass(frozen=True)
class _EncoderNoise:
    """The joint-reading noise of the run: meas_w is meas with sigma^2 J_q J_q^T added to its PnP
    covariances (meas itself when there is none), encoder_sigma (rad) its estimate or the option,
    fit_weighted the estimate's last fit (the weighted fit on meas_w) when it succeeded."""

    meas_w: Measurements
    encoder_sigma: float | None
    fit_weighted: IdentificationResult | None


def _load_inputs(dataset: Path | str | Dataset,
                 verify_dataset: Path | str | Dataset | None) -> tuple[Dataset, Dataset | None]:
    """Load the dataset and the verification dataset (if any; DatasetError before any work when it
    is not this station's)."""
    # Images are decoded once, by the (parallel) detection, which reports unreadable or wrong-size
    # ones as dataset errors; the loader only checks that they exist.
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_images=False)
    vds = None
    if verify_dataset is not None:  # checked before any work: one line if it is not this station's
        from station.independent import check_same_station

        vds = verify_dataset if isinstance(verify_dataset, Dataset) else load_dataset(verify_dataset,
                                                                                      check_images=False)
        check_same_station(ds, vds)
    return ds, vds


def _observe(ds: Dataset, options: CalibrateOptions, progress: Progress | None,
             timings: dict[str, float]) -> _Observed:
    """Detect every shot (progress "detect"), build the nominal model and hash the dataset;
    timings["observe"]: the detection's wall time (s)."""
    # The fingerprint (hashing every image) and the model (importing pinocchio, ~0.3 s) are made
    # in two side threads while the images are detected: hashing and the detection release the
    # GIL, so all three overlap.
    t = time.perf_counter()
    with ThreadPoolExecutor(2, "calibrate-side") as side:
        fingerprint_f = side.submit(ds.fingerprint)
        model_f = side.submit(KinematicModel.from_urdf, ds.urdf_text(), ds.robot.base_frame, ds.robot.flange_frame,
                              ds.robot.joints, ds.mount)
        used, excluded = observe_dataset(ds, options, progress)
        timings["observe"] = time.perf_counter() - t
        model = model_f.result()
        fingerprint = fingerprint_f.result()
    return _Observed(used, excluded, model, fingerprint)


def _split(ds: Dataset, obs: _Observed, options: CalibrateOptions) -> _Split:
    """Split the usable shots into identification and verification; CalibrationError, in words and
    before any solve, when there are too few of them."""
    used = obs.used
    if len(used) < 4:
        raise CalibrationError(
            f"{ds.folder}: only {len(used)} usable shot(s) of {len(ds.shots)} (need at least 4; "
            + (f"excluded: {_reasons(obs.excluded)}" if obs.excluded else "add shots")
            + ")"
        )
    ident_ids, ver_ids = split_shots([s.id for s in used], options)
    by_id = {s.id: s for s in used}
    ident = [by_id[i] for i in ident_ids]
    ver = [by_id[i] for i in ver_ids]
    check_identification_shots(len(ident), structural_parameter_count(obs.model),
                               hint=f"{len(ver)} of {len(used)} usable shots are held out: hold out fewer or add views")
    return _Split(ident_ids, ver_ids, ident, ver)


def _hand_eye_and_parameters(ds: Dataset, obs: _Observed, split: _Split,
                             options: CalibrateOptions) -> tuple[HandEye, F64, Measurements, Identifiability]:
    """Check that the measured poses follow the arm, make Shah's guess on nominal kinematics (all
    usable shots) and pick the identifiable parameters on the identification shots: (Shah's
    guess, q_id (N, n) rad, their measurements, the parameter set). CalibrationError when
    some parameter cannot be observed from these shots."""
    model, used, ident = obs.model, obs.used, split.ident
    q_all = np.stack([s.q for s in used])
    # Eye-to-hand: the board turns with the flange as the camera sees it (the chain's poses); the
    # mounts below are then T_camera_base and T_flange_board (calib.model).
    T_meas_all = np.stack([s.T_board_camera for s in used])
    check_motion_consistency(model.fk_base_flange(q_all), model.chain_poses(T_meas_all), [s.id for s in used],
                             q=q_all, joint_names=model.joint_names, mount=model.mount)
    he = shah(model.fk_base_flange(q_all), T_meas_all, mount=model.mount)
    q_id = np.stack([s.q for s in ident])
    meas = _measurements(ident, ds)
    sel = select_identifiable(model, q_id, he.T_board_base, he.T_flange_camera, L=options.L)
    unobservable = sel.unobservable  # redundant parameters are fine; these need other shots
    if unobservable:
        names = ", ".join(d.name for d in unobservable)
        raise CalibrationError(
            f"the {len(ident)} identification shots cannot observe {names}: {unobservable[0].message}"
        )
    return he, q_id, meas, sel


def _resolve_modes(ds: Dataset, options: CalibrateOptions, meas: Measurements) -> tuple[CalibrateOptions, list[str]]:
    """(options with "auto" preconditioning resolved, the modes to run: the chosen one first, then
    with --compare every other mode these measurements allow). StationError when the chosen mode
    needs what the measurements lack (PnP covariances, corners)."""
    if options.preconditioning == "auto":
        # Weighted when the shots carry PnP covariances (images): it beats standard on the simulator
        # (README figures); measured poses without covariances fall back to the seed's standard delta.
        options = replace(options, preconditioning="weighted" if meas.cov is not None else "standard")
    if options.preconditioning in NEEDS_COVARIANCE and meas.cov is None:
        raise StationError(
            f"{ds.folder}: {options.preconditioning} preconditioning needs per-shot PnP pose covariances, i.e. "
            "image shots; this dataset has measured poses without covariances (choose standard or spherical)"
        )
    from station.ml import NEEDS_CORNERS, POSE_ONLY_COMPARE

    if options.preconditioning in NEEDS_CORNERS and meas.corners is None:
        raise StationError(f"{ds.folder}: {options.preconditioning} mode needs the detected corners, i.e. image shots; "
                           "this dataset has measured poses (choose variance, standard or spherical)")
    if options.refine_intrinsics and options.preconditioning != "reprojection":
        raise StationError("--refine-intrinsics needs the reprojection mode (-p reprojection)")
    # The comparison runs every mode these measurements allow (weighted only with covariances,
    # reprojection only with corners, variance only without covariances).
    modes = [options.preconditioning] + (
        [m for m in PRECONDITIONINGS
         if m != options.preconditioning and (m not in NEEDS_COVARIANCE or meas.cov is not None)
         and (m not in NEEDS_CORNERS or meas.corners is not None) and (m not in POSE_ONLY_COMPARE or meas.cov is None)]
        if options.compare else []
    )
    return options, modes


def _encoder_noise(prob: _Problem) -> _EncoderNoise:
    """The joint-reading noise the covariance-weighted modes fit with: --encoder-sigma, else (with
    PnP covariances and a weighted mode to run) its unit-variance estimate (calib.variance)."""
    meas, he = prob.meas, prob.he
    meas_w = meas
    encoder_sigma = prob.options.encoder_sigma_rad
    fit_weighted = None  # the estimate's last fit: the weighted fit on meas_w itself
    if meas.cov is not None and "weighted" in prob.modes:
        if encoder_sigma is None:
            # the same unit-variance estimate as estimate_encoder_sigma, in a few solves (calib.variance)
            from calib.variance import encoder_sigma_unit_variance

            pre_w = prob.options.preconditioner("weighted")
            assert isinstance(pre_w, Weighted)  # what CalibrateOptions.preconditioner("weighted") builds
            encoder_sigma, fit_w = encoder_sigma_unit_variance(prob.model, prob.q_id, meas, he.T_board_base,
                                                               he.T_flange_camera, pre_w, prob.sel)
            fit_weighted = fit_w if fit_w.success else None
        if encoder_sigma > 0:
            JJt = encoder_covariance(prob.model, prob.q_id, he.T_board_base, he.T_flange_camera)
            meas_w = with_encoder_noise(meas, JJt, encoder_sigma)
    return _EncoderNoise(meas_w, encoder_sigma, fit_weighted)


def _fit_measurements(prob: _Problem, noise: _EncoderNoise, mode: str | None = None) -> Measurements:
    """The measurements a mode (default: the exported one) fits: with the joint-reading noise for
    the covariance-weighted modes."""
    return noise.meas_w if (mode or prob.options.preconditioning) in NEEDS_COVARIANCE else prob.meas


def _method_result(prob: _Problem, name: str, x: F64, ds: Dataset, T_board_base: F64, T_flange_camera: F64,
                   result: IdentificationResult | ReprojectionResult | None = None,
                   details: MethodDetails | None = None) -> MethodResult:
    """A method's row: its metrics (x (p,) evaluated from Shah's mounts) on the identification and
    verification shots and against the truth, with its own mounts, x and solver result."""
    split, he, L = prob.split, prob.he, prob.options.L
    return MethodResult(
        name,
        split_metrics(prob.model, split.ident, x, he.T_board_base, he.T_flange_camera, ds, L),
        split_metrics(prob.model, split.ver, x, he.T_board_base, he.T_flange_camera, ds, L),
        split_metrics(prob.model, split.ver or split.ident, x, he.T_board_base, he.T_flange_camera, ds, L,
                      against_truth=True),
        T_board_base,
        T_flange_camera,
        x,
        result,
        details,
    )


def _shah_method(prob: _Problem) -> MethodResult:
    """The baseline row: Shah's hand-eye/robot-world guess on nominal kinematics (x = 0)."""
    return _method_result(prob, "Shah HEW (nominal)", prob.model.zeros(), prob.ds, prob.he.T_board_base,
                          prob.he.T_flange_camera)


def _identify_one(prob: _Problem, noise: _EncoderNoise, mode: str) -> MethodResult:
    """Identify the combined model with one mode on the identification shots; CalibrationError when
    its solver fails."""
    from station.ml import ML_MODES, identify_mode, identify_pose_mode

    options, he, meas, model = prob.options, prob.he, prob.meas, prob.model
    det = None
    dsm = prob.ds
    res: IdentificationResult | ReprojectionResult
    if mode in ML_MODES:
        res, det = identify_mode(mode, model, prob.q_id, meas, he.T_board_base, he.T_flange_camera, prob.sel,
                                 prob.split.ident_ids, robust=options.robust,
                                 encoder_sigma_rad=options.encoder_sigma_rad,
                                 refine_intrinsics=options.refine_intrinsics and mode == "reprojection")
        if det.intrinsics is not None:  # its metrics with its own intrinsics
            dsm = replace(prob.ds, camera=det.intrinsics.camera)
    elif options.robust:
        res, det = identify_pose_mode(model, prob.q_id, _fit_measurements(prob, noise, mode), he.T_board_base,
                                      he.T_flange_camera, options.preconditioner(mode), prob.sel, prob.split.ident_ids,
                                      robust=True, test_cov=noise.meas_w.cov if noise.meas_w is not meas else None)
    elif mode == "weighted" and noise.fit_weighted is not None:
        # the estimate ends with this very fit: PnP covariances (floored) + sigma^2 J_q J_q^T
        res = noise.fit_weighted
    else:
        res = identify(model, prob.q_id, _fit_measurements(prob, noise, mode), he.T_board_base, he.T_flange_camera,
                       preconditioner=options.preconditioner(mode), params=prob.sel, options=SolverOptions())
    if not res.success:
        raise CalibrationError(f"identification ({mode} preconditioning) failed: {res.message}")
    return _method_result(prob, f"combined {mode}", res.x, dsm, res.T_board_base, res.T_flange_camera, res, det)


def _identify_methods(prob: _Problem, noise: _EncoderNoise) -> dict[str, MethodResult]:
    """Every mode of the run (the exported one first), by mode."""
    return {mode: _identify_one(prob, noise, mode) for mode in prob.modes}


def _select_model(prob: _Problem, noise: _EncoderNoise,
                  full: MethodResult) -> tuple[MethodResult, Selection | None]:
    """Do no harm: (the exported method, the model selection) -- the simplest nested model the
    held-out evidence supports (station.modelselect); full, with no selection, for the pixel-level
    and variance modes."""
    from station.modelselect import select_for_run

    if prob.options.preconditioning in ("standard", "spherical", "weighted"):  # the pose modes
        return select_for_run(prob.model, prob.ds, prob.split.ident, prob.split.ver, _fit_measurements(prob, noise),
                              prob.he, prob.sel.kept, prob.options, full)
    # the pixel-level and variance modes are not refitted on nested subsets (yet): say so
    logging.getLogger("station.calibrate").info(
        "model selection skipped: the %s mode exports its full identifiable set", prob.options.preconditioning)
    return full, None


def _covariance(model: KinematicModel, q_id: F64, meas: Measurements, he: HandEye, chosen: MethodResult,
                options: CalibrateOptions, encoder_sigma: float | None,
                results: dict[str, MethodResult]) -> tuple[F64, float, str]:
    """(covariance of the exported x[params], joint-reading sigma, where they come from) for the
    predicted uncertainty (station.ml.method_covariance). The joint-reading noise comes from the
    chosen mode, else from the weighted or reprojection estimate of this run."""
    from station.ml import method_covariance

    sq = encoder_sigma
    for m in ("reprojection", "weighted"):
        d = results[m].details if m in results else None
        if sq is None and d is not None:
            sq = d.encoder_sigma_rad
    mode = options.preconditioning
    pre = None if mode in ("reprojection", "variance") else options.preconditioner(mode)
    assert chosen.result is not None  # a combined method: it was identified
    return method_covariance(model, q_id, meas, he.T_board_base, he.T_flange_camera, chosen.result, pre, sq,
                             chosen.details)


def _uncertainty(model: KinematicModel, he: HandEye, chosen: MethodResult, ver: Sequence[ShotObservation], C: F64,
                 s_q: float, src: str) -> VerificationUncertainty | None:
    """Predicted vs achieved errors of the exported model on the verification shots (station.ml)."""
    from station.ml import verification_uncertainty

    if not ver:
        return None
    assert chosen.result is not None  # a combined method: it was identified
    return verification_uncertainty(model, ver, chosen.x, he.T_board_base, he.T_flange_camera, chosen.result.params,
                                    C, s_q, src)


def independent_verification(vds: Dataset, options: CalibrateOptions, model: KinematicModel, he: HandEye,
                             methods: Sequence[MethodResult], chosen: MethodResult, ident: Sequence[ShotObservation],
                             C: F64, s_q: float, src: str, progress: Progress | None = None) -> IndependentVerification:
    """The exported model (``chosen``; every method for the table) on the shots of an independent
    verification dataset of the same station (``station.independent``): its shots are detected
    like the dataset's, each camera pose predicted at the shot's joint reading. C (k, k): the
    covariance of chosen.x[params]; s_q: the joint-reading noise (rad); src: where they come from.
    DatasetError when no shot of vds is usable."""
    from calib.se3 import rotation_angle
    from calib.uncertainty import block_sigma, predict_pose_uncertainty
    from station.independent import IndependentVerification, station_fingerprint

    used, excluded = observe_dataset(vds, options, progress)
    if not used:
        raise DatasetError(f"--verify-dataset {vds.folder}: no usable shot of {len(vds.shots)} ("
                           + (_reasons(excluded) if excluded else "no shots") + ")")
    Tbb, Tfc = he.T_board_base, he.T_flange_camera
    camera = vds.camera
    refined = chosen.details.intrinsics if chosen.details is not None else None
    if refined is not None:
        camera = refined.camera  # a --refine-intrinsics model projects with its own
    vds_m = replace(vds, camera=camera) if camera is not vds.camera else vds
    table = tuple((m.name, split_metrics(model, used, m.x, Tbb, Tfc, vds_m, options.L),
                   split_metrics(model, used, m.x, Tbb, Tfc, vds_m, options.L, against_truth=True)) for m in methods)
    q = np.stack([s.q for s in used])
    T = model.predict(q, chosen.x, Tbb, Tfc)
    T_meas = np.stack([s.T_board_camera for s in used])
    ep = np.linalg.norm(T[:, :3, 3] - T_meas[:, :3, 3], axis=1)
    er = rotation_angle(np.swapaxes(T_meas[:, :3, :3], 1, 2) @ T[:, :3, :3])
    rp = np.full(len(used), np.nan)
    if camera is not None and vds.board is not None:
        from calib.metrics import project

        pts = vds.board.corners_board()
        for k, s in enumerate(used):
            if s.corner_ids is not None and s.corners_px is not None and len(s.corner_ids):
                e = project(camera, T[k], pts[s.corner_ids]) - s.corners_px
                rp[k] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
    assert chosen.result is not None  # a combined method: it was identified
    u = predict_pose_uncertainty(model, q, chosen.x, Tbb, Tfc, chosen.result.params, C, encoder_sigma_rad=s_q)
    S = u.cov  # (V, 6, 6): model + reading, the error against the truth
    pnp = _covariances(used)
    S_meas = S + pnp if pnp is not None else S
    P, R = slice(0, 3), slice(3, 6)
    truth = all(s.T_true is not None for s in used)
    # signed error vectors (dP, board-frame rotation vector) for the chi-square, against the reference z uses
    from calib.se3 import R_to_rotvec

    ref = np.stack([s.T_true for s in used]) if truth else T_meas  # type: ignore[misc]
    Sz = S if truth else S_meas
    dP = T[:, :3, 3] - ref[:, :3, 3]
    dW = np.array([R_to_rotvec(T[k, :3, :3] @ ref[k, :3, :3].T) for k in range(len(used))])

    def chi2(e: F64, blk: F64) -> float:
        return float(sum(e[k] @ np.linalg.solve(blk[k], e[k]) for k in range(len(e))))

    tp = tr = None
    if truth:
        tp = np.linalg.norm(dP, axis=1)
        tr = np.linalg.norm(dW, axis=1)
    # how far each verification shot is from the identification shots (joint space, camera position)
    q_id = np.stack([s.q for s in ident])
    dq = q[:, None, :] - q_id[None, :, :]
    rev = np.array([t == "revolute" for t in model.joint_types])
    dq[..., rev] = (dq[..., rev] + np.pi) % (2 * np.pi) - np.pi
    near_q = np.min(np.linalg.norm(dq, axis=2), axis=1)
    P_id = np.stack([s.T_board_camera[:3, 3] for s in ident])
    near_m = np.min(np.linalg.norm(T_meas[:, None, :3, 3] - P_id[None], axis=2), axis=1)
    return IndependentVerification(
        str(vds.folder), vds.fingerprint(), station_fingerprint(vds), len(vds.shots), tuple(int(s.id) for s in used),
        tuple(excluded), ep, er, rp, tp, tr, block_sigma(S, P), block_sigma(S, R), block_sigma(S_meas, P), block_sigma(S_meas, R),
        chi2(dP, Sz[:, P, P]), chi2(dW, Sz[:, R, R]), near_q, near_m, table, float(s_q), src)


def _reasons(excluded: Sequence[tuple[int, str]], limit: int = 3) -> str:
    parts = [f"shot {i}: {r}" for i, r in excluded[:limit]]
    if len(excluded) > limit:
        parts.append(f"... {len(excluded) - limit} more")
    return "; ".join(parts)


__all__ = [
    "NEEDS_COVARIANCE",
    "PRECONDITIONINGS",
    "TRUTH_KEY",
    "CalibrateOptions",
    "CalibrationRun",
    "MethodResult",
    "ShotObservation",
    "SplitMetrics",
    "calibrate_dataset",
    "encoder_covariance",
    "estimate_encoder_sigma",
    "observe_dataset",
    "split_metrics",
    "split_shots",
    "with_encoder_noise",
]
