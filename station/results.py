"""What a calibration run is made of: its options and its results (leaf types, no pipeline code).

``station.calibrate`` produces a ``CalibrationRun``; ``station.report`` turns one into files and
tables; the commands do both. Neither of those two imports the other: they meet here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib.identify import Identifiability, IdentificationResult
from calib.model import KinematicModel
from calib.precondition import (
    DEFAULT_L,
    DEFAULT_SIGMA_FLOOR_M,
    DEFAULT_SIGMA_FLOOR_RAD,
    Preconditioner,
    spherical,
    standard,
    weighted,
)
from calib.reprojection import ReprojectionResult
from drivers.protocols import TRUTH_KEY, JsonObject  # TRUTH_KEY: the shot extra a simulated camera puts its truth in
from station.dataset import Dataset
from station.errors import StationError

if TYPE_CHECKING:
    # Annotations only: station.ml and station.independent import this module (ShotObservation,
    # SplitMetrics), so a runtime import would be a circle.
    from station.independent import IndependentVerification
    from station.ml import MethodDetails, VerificationUncertainty

F64 = NDArray[np.float64]

PRECONDITIONINGS = ("standard", "spherical", "weighted", "reprojection", "variance")
NEEDS_COVARIANCE = frozenset({"weighted"})  # modes that need per-shot PnP covariances (image shots)
# reprojection: corner pixels (image shots); variance: noise levels from the residuals (station.ml)

# Significance of the do-no-harm choice's paired test (station.modelselect).
SELECTION_ALPHA = 0.05

Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): stage "detect" | "identify"."""


@dataclass(frozen=True)
class CalibrateOptions:
    """Options of one calibration run.

    preconditioning: "auto" | "standard" | "spherical" | "weighted" (the one exported; with
    ``compare`` the others are reported beside it). "auto" (default): weighted when the shots carry
    PnP covariances (image shots), else standard. "weighted" whitens the pose error with each shot's PnP
    covariance and needs image shots; pose-only datasets refuse it (and skip it in the comparison).
    verify_fraction: share of usable shots held out for verification (seeded random choice).
    verify_ids: explicit verification shot ids (overrides verify_fraction).
    L_m: lever of the rotation term (m); None takes ``calib.precondition.DEFAULT_L``.
    workers: detection processes (None: one per core). min_corners: fewest ChArUco corners per shot.
    outlier_factor: a shot whose PnP RMS exceeds this many times the median is excluded.
    sigma_floor_m / sigma_floor_rad: isotropic std added to every shot's PnP covariance by the
    weighted mode (encoder noise and model error are not in it); None takes the calib defaults.
    encoder_sigma_rad: std of the joint readings (rad, m for prismatic joints); when given, the
    weighted mode adds their effect on each camera pose, sigma^2 J_q J_q^T (J_q the nominal model's
    joint Jacobian at that shot), to the PnP covariance. None: estimated from the data — the
    smallest sigma that makes the weighted fit's normalised residual variance 1 (0 if the PnP
    covariances alone already explain the residuals); see ``estimate_encoder_sigma``.
    "reprojection" (image shots): maximum likelihood on the corner pixels, the joint readings as
    errors in variables, pixel and encoder noise estimated (``station.ml``); refine_intrinsics: it
    also refines the camera intrinsics, the dataset's as the prior. "variance" (any shots, compared
    on measured-pose datasets): position, rotation and encoder noise estimated from the residuals.
    robust: the robust loss with shot (and, in reprojection mode, corner) rejection, every mode.
    """

    preconditioning: str = "auto"
    verify_fraction: float = 0.25
    seed: int = 0
    verify_ids: tuple[int, ...] | None = None
    L_m: float | None = None
    workers: int | None = None
    min_corners: int = 8
    outlier_factor: float = 5.0
    compare: bool = True
    sigma_floor_m: float | None = None
    sigma_floor_rad: float | None = None
    encoder_sigma_rad: float | None = None
    refine_intrinsics: bool = False
    robust: bool = False
    # The simplest nested model class the do-no-harm choice may export (0 hand-eye-world, 1 + joint
    # offsets, 2 the full identifiable set): a recalibration does not fall below the model in use's.
    min_nested: int = 0

    def __post_init__(self) -> None:
        if self.preconditioning not in (*PRECONDITIONINGS, "auto"):
            raise StationError(
                f"unknown preconditioning {self.preconditioning!r} "
                f"(choose from auto, {', '.join(PRECONDITIONINGS)})"
            )
        if not (0.0 <= self.verify_fraction < 1.0):
            raise StationError(f"verify fraction must be in [0, 1), got {self.verify_fraction}")
        if self.L_m is not None and not (self.L_m > 0 and np.isfinite(self.L_m)):
            raise StationError(f"L must be a positive length in m, got {self.L_m}")
        for label, v in (("sigma floor (m)", self.sigma_floor_m), ("sigma floor (rad)", self.sigma_floor_rad),
                         ("encoder sigma (rad)", self.encoder_sigma_rad)):
            if v is not None and not (v >= 0 and np.isfinite(v)):
                raise StationError(f"{label} must be finite and >= 0, got {v}")

    @property
    def L(self) -> float:
        return DEFAULT_L if self.L_m is None else float(self.L_m)

    def preconditioner(self, mode: str) -> Preconditioner:
        """The calib preconditioner of ``mode`` (one of PRECONDITIONINGS) with these options."""
        if mode == "standard":
            return standard(self.L)
        if mode == "spherical":
            return spherical(self.L)
        if mode == "weighted":
            return weighted(
                DEFAULT_SIGMA_FLOOR_M if self.sigma_floor_m is None else self.sigma_floor_m,
                DEFAULT_SIGMA_FLOOR_RAD if self.sigma_floor_rad is None else self.sigma_floor_rad,
            )
        raise StationError(f"unknown preconditioning {mode!r} (choose from {', '.join(PRECONDITIONINGS)})")


@dataclass(frozen=True)
class SplitMetrics:
    """The seed's table for one method on one split of shots. SI units; ``reprojection_px`` is NaN
    when the shots carry measured poses, not images."""

    n_shots: int
    fitness: float
    position_m: float
    rotation_rad: float
    z_rotation_rad: float
    reprojection_px: float


@dataclass(frozen=True)
class MethodResult:
    """One calibration method (Shah on nominal kinematics, or the combined model). T_board_base and
    T_flange_camera are the model's fixed and tool mounts: for an eye-to-hand dataset T_camera_base
    and T_flange_board (``calib.model``; ``station.report`` names them by the setup)."""

    name: str
    identification: SplitMetrics | None
    verification: SplitMetrics | None
    truth: SplitMetrics | None  # error against the simulator's truth on the verification shots
    T_board_base: F64
    T_flange_camera: F64
    x: F64
    result: IdentificationResult | ReprojectionResult | None = None
    details: MethodDetails | None = None  # rejections, noise levels, refined intrinsics, covariance


@dataclass(frozen=True)
class ShotObservation:
    """A usable shot: encoder reading q (n,), measured camera pose T_board_camera (4, 4) and, for
    images, the detected corners (ids (M,), px (M, 2)), the PnP covariance (6, 6) and RMS (px);
    T_true: the simulator's true camera pose when the shot carries it."""

    id: int
    q: F64
    T_board_camera: F64
    corner_ids: NDArray[np.int64] | None = None
    corners_px: F64 | None = None
    cov: F64 | None = None
    rms_px: float = float("nan")
    T_true: F64 | None = None


@dataclass(frozen=True)
class Candidate:
    """One nested candidate: its parameters and errors (means in m / rad; None when not fitted)."""

    name: str
    params: tuple[int, ...]
    cv_position_m: float | None
    cv_rotation_rad: float | None
    verification_position_m: float | None = None
    verification_rotation_rad: float | None = None
    note: str = ""

    def to_dict(self) -> JsonObject:
        return {
            "name": self.name,
            "n_params": len(self.params),
            "params": list(self.params),
            "cv_position_m": self.cv_position_m,
            "cv_rotation_rad": self.cv_rotation_rad,
            "verification_position_m": self.verification_position_m,
            "verification_rotation_rad": self.verification_rotation_rad,
            "note": self.note,
        }


@dataclass(frozen=True)
class Selection:
    """candidates simplest first; chosen: index into them; steps: the selection's reasoning."""

    candidates: tuple[Candidate, ...]
    chosen: int
    steps: tuple[str, ...] = ()
    folds: int = 0
    extra: JsonObject = field(default_factory=dict)

    @property
    def chosen_name(self) -> str:
        return self.candidates[self.chosen].name

    def to_dict(self) -> JsonObject:
        return {
            "rule": "simplest nested model that no richer one beats significantly in "
                    f"{self.folds}-fold cross-validation over the identification shots (paired test, "
                    f"alpha {SELECTION_ALPHA}); never worse than hand-eye-world on the verification shots",
            "chosen": self.chosen_name,
            "folds": self.folds,
            "candidates": [c.to_dict() for c in self.candidates],
            "steps": list(self.steps),
        }


@dataclass(frozen=True)
class CalibrationRun:
    """Everything a calibration produced (no files: ``station.report.write_outputs`` writes them).
    ``methods[0]`` is Shah-only; the exported one is ``chosen``."""

    dataset: Dataset
    fingerprint: str
    options: CalibrateOptions
    model: KinematicModel
    used: tuple[ShotObservation, ...]
    excluded: tuple[tuple[int, str], ...]
    identification_ids: tuple[int, ...]
    verification_ids: tuple[int, ...]
    identifiability: Identifiability
    methods: tuple[MethodResult, ...]
    chosen: MethodResult
    timings_s: dict[str, float] = field(default_factory=dict)
    # Joint-reading noise (rad) the weighted mode used: given, or estimated from the residuals;
    # None when the weighted mode did not run.
    encoder_sigma_rad: float | None = None
    # The exported model's predicted and achieved errors (None without verification shots)
    uncertainty: VerificationUncertainty | None = None
    # The do-no-harm choice among nested models (station.modelselect); None if not made.
    selection: Selection | None = None
    # The exported model on a separate acquisition of the same station (--verify-dataset); None
    # without one.
    independent: IndependentVerification | None = None


__all__ = [
    "NEEDS_COVARIANCE",
    "PRECONDITIONINGS",
    "TRUTH_KEY",
    "CalibrateOptions",
    "CalibrationRun",
    "Candidate",
    "MethodResult",
    "Progress",
    "Selection",
    "ShotObservation",
    "SplitMetrics",
]
