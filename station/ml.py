"""The maximum-likelihood parts of the calibration pipeline (issue 12), called by
``station.calibrate``:

- the ``reprojection`` mode (``calib.reprojection``: corner pixels through the whole chain, joint
  readings as errors in variables, noise levels estimated), optionally with the intrinsics refined
  (``--refine-intrinsics``, the dataset's intrinsics as the prior);
- the ``variance`` mode for measured-pose datasets (``calib.variance``: position, rotation and
  encoder noise estimated from the residuals, the fixed lever L as the named fall-back);
- the robust loss for any mode (``--robust``: ``calib.robust``, shot and corner rejections with
  their reasons, in dataset shot ids);
- the predicted 1-sigma camera-pose error of every verification shot (``calib.uncertainty``).

Nothing here prints or writes; ``station.ml_report`` renders what this produces.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.identify import Identifiability, IdentificationResult
from calib.model import KinematicModel
from calib.precondition import Measurements, Preconditioner
from calib.projection import theta_names
from calib.reprojection import IntrinsicsPrior, ReprojectionOptions, ReprojectionResult, identify_reprojection
from calib.robust import Rejection, robust_identify, robust_reprojection
from calib.uncertainty import estimator_covariance, predict_pose_uncertainty, shot_noise_covariance
from calib.variance import PoseNoise, identify_variance_components

if TYPE_CHECKING:  # station.results holds this module's records as data; no import at run time
    from station.results import ShotObservation

F64 = NDArray[np.float64]

ML_MODES = ("reprojection", "variance")
NEEDS_CORNERS = frozenset({"reprojection"})  # modes that need the detected corners (image shots)
# Compared (with --compare) only where the PnP covariances are missing: on image shots the
# weighted and reprojection modes use the better, per-shot noise information.
POSE_ONLY_COMPARE = frozenset({"variance"})

# The prior of --refine-intrinsics when none is given: wide enough for a factory calibration
# (a few % focal, tens of px principal point), tight enough to hold what the shots cannot see.
DEFAULT_PRIOR_REL_FOCAL = 0.02
DEFAULT_PRIOR_PRINCIPAL_FRACTION = 0.02  # of the image width
DEFAULT_PRIOR_DIST = {"k1": 0.1, "k2": 0.1, "p1": 0.01, "p2": 0.01, "k3": 0.1, "k4": 0.1, "k5": 0.1, "k6": 0.1,
                      "s1": 0.01, "s2": 0.01, "s3": 0.01, "s4": 0.01}


@dataclass(frozen=True)
class IntrinsicsRefinement:
    """What --refine-intrinsics produced: camera (the refined intrinsics), given (the dataset's),
    names / std (the refined parameters and their 1 sigma), prior_std (their prior), lines (the
    identifiability analysis: which were fixed or left to the prior, the near-redundancies)."""

    camera: CameraModel
    given: CameraModel
    names: tuple[str, ...]
    std: tuple[float, ...]
    prior_std: tuple[float, ...]
    fixed: tuple[str, ...]
    lines: tuple[str, ...]


@dataclass(frozen=True)
class MethodDetails:
    """Per combined method: rejections ((shot id, corner id or None, reason)); noise: the noise
    levels it used or estimated (pixel_sigma_px, encoder_sigma_rad, position/rotation for the
    variance mode); pose_noise (variance mode); intrinsics (reprojection with refinement);
    covariance (k, k) of x[params] and the joint-reading sigma the uncertainty uses, with the
    name of where it comes from."""

    rejections: tuple[tuple[int, int | None, str], ...] = ()
    noise: dict[str, float] = field(default_factory=dict)
    pose_noise: PoseNoise | None = None
    intrinsics: IntrinsicsRefinement | None = None
    covariance: F64 | None = None
    encoder_sigma_rad: float = 0.0
    covariance_source: str = ""


def default_intrinsics_prior(camera: CameraModel, names: Sequence[str] | None = None,
                             std: dict[str, float] | None = None) -> IntrinsicsPrior:
    """The prior of --refine-intrinsics: every intrinsic of the camera's model (fx fy cx cy and its
    distortion coefficients, the tilt excepted) with ``std`` where given, else the defaults."""
    all_names = [n for n in theta_names(camera.dist.size) if not n.startswith("tau")]
    names = list(all_names if names is None else names)
    defaults = {"fx": DEFAULT_PRIOR_REL_FOCAL * camera.K[0, 0], "fy": DEFAULT_PRIOR_REL_FOCAL * camera.K[1, 1],
                "cx": DEFAULT_PRIOR_PRINCIPAL_FRACTION * camera.width, "cy": DEFAULT_PRIOR_PRINCIPAL_FRACTION * camera.width,
                **DEFAULT_PRIOR_DIST}
    given = std or {}
    return IntrinsicsPrior(tuple(names), tuple(float(given.get(n, defaults[n])) for n in names))


def _ids(rejections: Sequence[Rejection], shot_ids: Sequence[int]) -> tuple[tuple[int, int | None, str], ...]:
    """calib rejections (shot = index into the identification shots) -> dataset shot ids; the
    reasons say "shot <index>", which is replaced by the dataset id."""
    out = []
    for r in rejections:
        sid = int(shot_ids[r.shot])
        reason = r.reason.replace(f"shot {r.shot}", f"shot {sid}", 1)
        out.append((sid, r.corner, reason))
    return tuple(out)


def identify_mode(
    mode: str,
    model: KinematicModel,
    q: F64,
    meas: Measurements,
    T0_board_base: F64,
    T0_flange_camera: F64,
    sel: Identifiability,
    shot_ids: Sequence[int],
    *,
    robust: bool = False,
    encoder_sigma_rad: float | None = None,
    refine_intrinsics: bool = False,
    intrinsics_prior: IntrinsicsPrior | None = None,
) -> tuple[ReprojectionResult | IdentificationResult, MethodDetails]:
    """Identify with one of ML_MODES on the identification shots (ids ``shot_ids``)."""
    if mode == "reprojection":
        return _reprojection_mode(model, q, meas, T0_board_base, T0_flange_camera, sel, shot_ids, robust=robust,
                                  encoder_sigma_rad=encoder_sigma_rad, refine_intrinsics=refine_intrinsics,
                                  intrinsics_prior=intrinsics_prior)
    if mode == "variance":
        return _variance_mode(model, q, meas, T0_board_base, T0_flange_camera, sel, shot_ids, robust=robust)
    raise CalibrationError(f"unknown maximum-likelihood mode {mode!r}")


def _reprojection_mode(
    model: KinematicModel, q: F64, meas: Measurements, T0_board_base: F64, T0_flange_camera: F64,
    sel: Identifiability, shot_ids: Sequence[int], *, robust: bool, encoder_sigma_rad: float | None,
    refine_intrinsics: bool, intrinsics_prior: IntrinsicsPrior | None,
) -> tuple[ReprojectionResult, MethodDetails]:
    given = meas.camera
    if given is None:
        raise CalibrationError("reprojection mode needs the camera intrinsics (image shots)")
    prior = None
    if refine_intrinsics:
        prior = intrinsics_prior or default_intrinsics_prior(given)
    opts = ReprojectionOptions(encoder_sigma_rad=encoder_sigma_rad, intrinsics=prior)
    rej: tuple[tuple[int, int | None, str], ...] = ()
    if robust:
        rr = robust_reprojection(model, q, meas, T0_board_base, T0_flange_camera, params=list(sel.kept), options=opts)
        res, rej = rr.result, _ids(rr.rejections, shot_ids)
    else:
        res = identify_reprojection(model, q, meas, T0_board_base, T0_flange_camera, params=sel, options=opts)
    intr = None
    if prior is not None and res.success:
        ia = res.intrinsics_identifiability
        std_by = dict(zip(res.intrinsics_names, res.intrinsics_std, strict=True))
        pri_by = dict(zip(prior.refine, prior.std, strict=True))
        intr = IntrinsicsRefinement(res.camera or given, given, res.intrinsics_names,
                                    tuple(float(std_by[n]) for n in res.intrinsics_names),
                                    tuple(float(pri_by[n]) for n in res.intrinsics_names),
                                    ia.fixed if ia else (), tuple(ia.lines()) if ia else ())
    det = MethodDetails(rej, {"pixel_sigma_px": res.pixel_sigma_px, "encoder_sigma_rad": res.encoder_sigma_rad},
                        None, intr, res.covariance if res.success else None, float(res.encoder_sigma_rad),
                        "reprojection: inverse information (maximum likelihood, noise levels "
                        + ("estimated" if res.estimated else "given") + ")")
    return res, det


def _variance_mode(
    model: KinematicModel, q: F64, meas: Measurements, T0_board_base: F64, T0_flange_camera: F64,
    sel: Identifiability, shot_ids: Sequence[int], *, robust: bool,
) -> tuple[IdentificationResult, MethodDetails]:
    noise_box: list[PoseNoise] = []

    def solve(qq: F64, mm: Measurements, w: F64 | None,
              params: Sequence[int] | None) -> tuple[IdentificationResult, Preconditioner]:
        r, noise, pre = identify_variance_components(model, qq, mm, T0_board_base, T0_flange_camera,
                                                     params=params, shot_weights=w)
        noise_box[:] = [noise]
        return r, pre

    rej: tuple[tuple[int, int | None, str], ...] = ()
    if robust:
        rr = robust_identify(model, q, meas, T0_board_base, T0_flange_camera, solve=solve, params=list(sel.kept))
        res, rej = rr.result, _ids(rr.rejections, shot_ids)
    else:
        res, _ = solve(q, meas, None, list(sel.kept))
    noise = noise_box[0]
    k = list(res.params)
    cov = res.corr * np.outer(res.std[k], res.std[k]) if res.success else None
    det = MethodDetails(rej, {"position_m": noise.sigma_position_m, "rotation_rad": noise.sigma_rotation_rad,
                              "encoder_sigma_rad": noise.sigma_encoder_rad}, noise, None, cov,
                        noise.sigma_encoder_rad,
                        "variance: inverse information under the estimated noise model" if not noise.fallback
                        else f"variance fall-back (fixed L): sigma^2 (J^T J)^-1 ({noise.fallback})")
    return res, det


def identify_pose_mode(
    model: KinematicModel, q: F64, meas: Measurements, T0_board_base: F64, T0_flange_camera: F64,
    pre: Preconditioner, sel: Identifiability, shot_ids: Sequence[int], *, robust: bool,
    test_cov: F64 | None = None,
) -> tuple[IdentificationResult, MethodDetails]:
    """standard / spherical / weighted with the robust loss (``--robust``); test_cov (N, 6, 6):
    the pose-error covariances the shots are tested with (PnP + encoder noise), None: their rows."""
    rr = robust_identify(model, q, meas, T0_board_base, T0_flange_camera, preconditioner=pre, params=list(sel.kept),
                         test_cov=test_cov)
    return rr.result, MethodDetails(_ids(rr.rejections, shot_ids))


def method_covariance(model: KinematicModel, q: F64, meas: Measurements, T0_board_base: F64,
                      T0_flange_camera: F64, res: IdentificationResult | ReprojectionResult, pre: Preconditioner | None,
                      encoder_sigma_rad: float | None, details: MethodDetails | None) -> tuple[F64, float, str]:
    """(covariance of x[params], joint-reading sigma, where it comes from) for the uncertainty of a
    method. ML modes: their own. Pose modes: with PnP covariances, the covariance of the estimator
    under the noise model PnP covariance + sigma_q^2 J_q J_q^T (``calib.uncertainty``); without,
    the classic sigma^2 (J^T J)^-1."""
    k = list(res.params)
    if details is not None and details.covariance is not None:
        return details.covariance, details.encoder_sigma_rad, details.covariance_source
    sq = float(encoder_sigma_rad or 0.0)
    if pre is not None and meas.cov is not None and getattr(pre, "name", "") != "weighted":
        noise = shot_noise_covariance(model, q, res.x, T0_board_base, T0_flange_camera, meas.cov, sq)
        C = estimator_covariance(model, q, meas, res.x, T0_board_base, T0_flange_camera, k, pre, noise)
        return C, sq, f"{pre.name}: estimator covariance under PnP covariances + encoder noise {sq * 1e6:.3g} µrad"
    C = res.corr * np.outer(res.std[k], res.std[k])
    src = ("weighted: inverse information (PnP covariances + encoder noise)" if getattr(pre, "name", "") == "weighted"
           else f"{getattr(pre, 'name', '?')}: sigma^2 (J^T J)^-1 (rows taken as equally noisy)")
    return C, sq, src


@dataclass(frozen=True)
class VerificationUncertainty:
    """Predicted and achieved errors of the exported model on the verification shots.

    ids (V,); predicted_position_m / predicted_rotation_rad (V,): 1 sigma (RMS) of the predicted
    camera pose at each shot's joint reading (model + reading parts); model_* (V,): the model part
    alone; error_position_m / error_rotation_rad (V,): against the measured pose; truth_* (V,) or
    None: against the simulator's truth; encoder_sigma_rad, source: where the covariance comes from."""

    ids: tuple[int, ...]
    predicted_position_m: F64
    predicted_rotation_rad: F64
    model_position_m: F64
    model_rotation_rad: F64
    error_position_m: F64
    error_rotation_rad: F64
    truth_position_m: F64 | None
    truth_rotation_rad: F64 | None
    encoder_sigma_rad: float
    source: str

    def ratio(self) -> tuple[float, float]:
        """Achieved / predicted RMS position and rotation error (against the truth when known)."""
        ep = self.truth_position_m if self.truth_position_m is not None else self.error_position_m
        er = self.truth_rotation_rad if self.truth_rotation_rad is not None else self.error_rotation_rad
        from calib.metrics import rms

        return rms(ep) / max(rms(self.predicted_position_m), 1e-300), rms(er) / max(rms(self.predicted_rotation_rad), 1e-300)


def verification_uncertainty(model: KinematicModel, shots: Sequence[ShotObservation], x: F64, T0_board_base: F64,
                             T0_flange_camera: F64, params: Sequence[int], covariance: F64,
                             encoder_sigma_rad: float, source: str) -> VerificationUncertainty | None:
    """Per verification shot (``station.results.ShotObservation``): predicted 1 sigma and achieved
    errors. None without verification shots."""
    from calib.se3 import R_to_rotvec

    if not shots:
        return None
    q = np.stack([s.q for s in shots])
    u = predict_pose_uncertainty(model, q, x, T0_board_base, T0_flange_camera, params, covariance,
                                 encoder_sigma_rad=encoder_sigma_rad)
    T = model.predict(q, x, T0_board_base, T0_flange_camera)

    def err(ref: F64) -> tuple[F64, F64]:
        dp = np.linalg.norm(T[:, :3, 3] - ref[:, :3, 3], axis=1)
        dr = np.array([np.linalg.norm(R_to_rotvec(T[i, :3, :3] @ ref[i, :3, :3].T)) for i in range(len(ref))])
        return dp, dr

    ep, er = err(np.stack([s.T_board_camera for s in shots]))
    tp = tr = None
    truth = [s.T_true for s in shots if s.T_true is not None]
    if len(truth) == len(shots):
        tp, tr = err(np.stack(truth))
    return VerificationUncertainty(tuple(int(s.id) for s in shots), u.position_m, u.rotation_rad, u.model_position_m,
                                   u.model_rotation_rad, ep, er, tp, tr, float(encoder_sigma_rad), source)


