"""The lifecycle's one window onto ``station.calibrate`` / ``station.report``: run a calibration
into a folder and read what the lifecycle needs from its result as plain facts (``RunFacts``).
Everything else in station/lifecycle.py and station/history.py uses these facts only, so a change of
the calibration's result types touches this file alone."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib.model import KinematicModel
from drivers.protocols import JsonObject

if TYPE_CHECKING:  # imported where used: station.dataset and station.results load cv2 and pinocchio
    from station.dataset import Dataset
    from station.results import CalibrationRun, Progress

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Shot:
    """A usable shot: id, encoder reading q (n,) rad, measured T_board_camera (4, 4), PnP pose
    covariance (6, 6) or None, detected corners (ids, px) or None, the simulator's truth or None."""

    id: int
    q: F64
    T_board_camera: F64
    cov: F64 | None
    corners: tuple[NDArray[np.int64], F64] | None
    T_true: F64 | None


@dataclass(frozen=True, eq=False)
class RunFacts:
    """What a calibration produced, as the lifecycle needs it (SI units)."""

    model: KinematicModel
    dataset: Dataset
    fingerprint: str
    shots: tuple[Shot, ...]
    identification_ids: tuple[int, ...]
    verification_ids: tuple[int, ...]
    T0_board_base: F64  # Shah's guess: the frame the candidate vector x is relative to
    T0_flange_camera: F64
    name: str  # the exported method
    x: F64
    params: tuple[int, ...]
    std: F64  # (n_candidates,)
    cov: F64  # (k, k) of x[params]
    success: bool
    rank_deficient: bool
    solver_message: str
    sigma2: float
    residual_dof: int  # equations - parameters of the fit: how well its noise level is known
    preconditioning: str
    encoder_sigma_rad: float | None
    sigma_floor_m: float
    sigma_floor_rad: float
    L: float
    selection: JsonObject | None
    truth_position_m: float | None
    truth_rotation_rad: float | None
    files: dict[str, Path]

    def shot(self, i: int) -> Shot:
        return next(s for s in self.shots if s.id == i)

    def split(self, ids: Sequence[int]) -> list[Shot]:
        by = {s.id: s for s in self.shots}
        return [by[i] for i in ids]


def min_identification_shots(n_params: int, equations_per_shot: int = 6) -> int:
    """The fewest shots that identify n_params parameters: more equations than parameters (the
    rule ``calib.identify`` applies, "need at least M shots")."""
    return n_params // equations_per_shot + 1


def calibrate_into(dataset: Path, out_dir: Path | None, *, seed: int = 0, progress: Progress | None = None,
                   min_nested: int = 0) -> tuple[CalibrationRun, dict[str, Path]]:
    """Calibrate ``dataset`` with the station's defaults (the do-no-harm choice included, never
    simpler than nested class ``min_nested``, see CalibrateOptions) and write the outputs to
    out_dir (when given). Returns (the calibration run, the files written); ``facts`` reads them."""
    from station.calibrate import calibrate_dataset
    from station.report import write_outputs
    from station.results import CalibrateOptions

    if out_dir is None:
        return calibrate_dataset(dataset, CalibrateOptions(seed=seed, min_nested=min_nested), progress), {}
    from station.plotting import Plotter

    with Plotter() as plotter:  # the reports' figures in a second process, its import overlapping the detection
        run = calibrate_dataset(dataset, CalibrateOptions(seed=seed, min_nested=min_nested), progress)
        files = write_outputs(run, Path(out_dir), plotter=plotter)
    return run, dict(files)


def facts(run: CalibrationRun, files: dict[str, Path] | None = None) -> RunFacts:
    """The facts of a ``station.calibrate`` run (files: what ``calibrate_into`` wrote)."""
    from calib.identify import SolverStatus
    from calib.precondition import DEFAULT_SIGMA_FLOOR_M, DEFAULT_SIGMA_FLOOR_RAD

    shah = run.methods[0]
    ch = run.chosen
    r = ch.result
    assert r is not None, f"{ch.name}: the exported method carries its solver result"
    params = tuple(int(i) for i in r.params)
    sd = np.asarray(r.std, dtype=np.float64)[list(params)]
    cov = np.asarray(r.corr, dtype=np.float64) * np.outer(sd, sd)
    cov = np.where(np.isfinite(cov), cov, 0.0)
    shots = tuple(
        Shot(int(s.id), np.asarray(s.q, np.float64), np.asarray(s.T_board_camera, np.float64),
             None if s.cov is None else np.asarray(s.cov, np.float64),
             None if s.corner_ids is None else (np.asarray(s.corner_ids), np.asarray(s.corners_px, np.float64)),
             None if s.T_true is None else np.asarray(s.T_true, np.float64))
        for s in run.used
    )
    o = run.options
    sel = run.selection.to_dict() if run.selection is not None else None
    return RunFacts(
        model=run.model, dataset=run.dataset, fingerprint=run.fingerprint, shots=shots,
        identification_ids=tuple(run.identification_ids), verification_ids=tuple(run.verification_ids),
        T0_board_base=np.asarray(shah.T_board_base), T0_flange_camera=np.asarray(shah.T_flange_camera),
        name=ch.name, x=np.asarray(ch.x, np.float64), params=params, std=np.asarray(r.std, np.float64), cov=cov,
        success=bool(r.success), rank_deficient=int(r.status) == int(SolverStatus.RANK_DEFICIENT), solver_message=str(r.message),
        sigma2=float(r.sigma2), residual_dof=int(r.n_equations) - len(params), preconditioning=str(o.preconditioning),
        encoder_sigma_rad=run.encoder_sigma_rad,
        sigma_floor_m=DEFAULT_SIGMA_FLOOR_M if o.sigma_floor_m is None else float(o.sigma_floor_m),
        sigma_floor_rad=DEFAULT_SIGMA_FLOOR_RAD if o.sigma_floor_rad is None else float(o.sigma_floor_rad),
        L=float(o.L), selection=sel,
        truth_position_m=ch.truth.position_m if ch.truth is not None else None,
        truth_rotation_rad=ch.truth.rotation_rad if ch.truth is not None else None,
        files=dict(files or {}),
    )


def observe(dataset: Path | Dataset) -> tuple[Dataset, list[Shot], list[tuple[int, str]]]:
    """(dataset, usable shots, excluded (id, reason)) of a dataset's images, as calibrate sees them."""
    from station.calibrate import observe_dataset
    from station.dataset import Dataset, load_dataset
    from station.results import CalibrateOptions

    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_images=False)
    used, excluded = observe_dataset(ds, CalibrateOptions())
    shots = [
        Shot(int(s.id), np.asarray(s.q, np.float64), np.asarray(s.T_board_camera, np.float64),
             None if s.cov is None else np.asarray(s.cov, np.float64),
             None if s.corner_ids is None else (np.asarray(s.corner_ids), np.asarray(s.corners_px, np.float64)),
             None if s.T_true is None else np.asarray(s.T_true, np.float64))
        for s in used
    ]
    return ds, shots, list(excluded)


__all__ = ["RunFacts", "Shot", "calibrate_into", "facts", "min_identification_shots", "observe"]
