"""Uncertainty you can trust: predicted camera-pose errors at any joint configuration.

From a parameter covariance C_x (k, k) of the identified x[params] the camera pose predicted at a
joint configuration q has the covariance J(q) C_x J(q)^T (J the model's pose Jacobian, rows dP
then the board-frame rotation, as ``KinematicModel.jacobian``). When the prediction uses a joint
*reading* (a verification shot, a measurement the calibrated cell will make), the reading's own
noise adds sigma_q^2 J_q(q) J_q(q)^T; both parts are reported. The 1-sigma figures are RMS
values: sqrt(trace) of the 3x3 position (m) and rotation (rad) blocks, i.e. what sqrt(mean |e|^2)
of the achieved errors is compared with.

Which covariance. The maximum-likelihood modes (``weighted`` with the right covariances,
``reprojection``) estimate their own. For any other weighting W_i of the pose errors (``standard``,
``spherical``) the classic sigma^2 (J^T J)^-1 assumes the rows are i.i.d., which pose errors in m
and rad are not; ``estimator_covariance`` gives the covariance of that estimator under a noise
model Sigma_i (the per-shot pose-error covariance, e.g. PnP covariance plus encoder noise):
M^-1 (sum_i A_i^T W_i Sigma_i W_i^T A_i) M^-1, A_i = W_i^(1/2) J_i, M = sum A_i^T A_i (a sandwich
with a model, not empirical, middle; for W_i = Sigma_i^-1 it is (sum J_i^T Sigma_i^-1 J_i)^-1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.model import KinematicModel
from calib.precondition import Measurements, Preconditioner

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PoseUncertainty:
    """Predicted 1-sigma (RMS) camera-pose errors at N joint configurations.

    position_m, rotation_rad: (N,) total; model_position_m, model_rotation_rad: (N,) from the
    parameter covariance alone (the error of the calibrated model at the true joint values);
    reading_position_m, reading_rotation_rad: (N,) from the joint-reading noise of the
    configuration itself (0 when sigma_q = 0); cov: (N, 6, 6) total covariance (dP m, w rad)."""

    position_m: F64
    rotation_rad: F64
    model_position_m: F64
    model_rotation_rad: F64
    reading_position_m: F64
    reading_rotation_rad: F64
    cov: F64

    def rms_position_m(self) -> float:
        return float(np.sqrt(np.mean(self.position_m**2)))

    def rms_rotation_rad(self) -> float:
        return float(np.sqrt(np.mean(self.rotation_rad**2)))


def block_sigma(M: F64, sl: slice) -> F64:
    """(V,) sqrt of the trace of each shot's diagonal block sl of the (V, 6, 6) covariances M: the 1σ
    position (sl = 0:3, m) or rotation (3:6, rad) error's RMS length (a tiny negative trace is 0)."""
    out: F64 = np.sqrt(np.maximum(np.trace(M[:, sl, sl], axis1=1, axis2=2), 0.0))
    return out


def _offset_cols(model: KinematicModel) -> list[int]:
    return [i for i, p in enumerate(model.candidates) if p.kind == "offset"]


def predict_pose_uncertainty(
    model: KinematicModel,
    q: ArrayLike,
    x: ArrayLike,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    params: Sequence[int],
    covariance: ArrayLike,
    *,
    encoder_sigma_rad: float = 0.0,
) -> PoseUncertainty:
    """Predicted camera-pose uncertainty at joint configurations q (N, n) (or (n,)) of the model
    x with covariance (k, k) of x[params]; encoder_sigma_rad: std of a joint reading (rad, m for
    prismatic joints) when q are readings, 0 for true joint values."""
    q2 = np.atleast_2d(np.asarray(q, dtype=np.float64))
    C = np.asarray(covariance, dtype=np.float64)
    k = len(params)
    if C.shape != (k, k) or not np.all(np.isfinite(C)):
        raise CalibrationError(f"covariance must be finite ({k}, {k}) for {k} parameters, got {C.shape}")
    if not (np.isfinite(encoder_sigma_rad) and encoder_sigma_rad >= 0):
        raise CalibrationError(f"encoder_sigma_rad must be finite and >= 0, got {encoder_sigma_rad}")
    _, J = model.jacobian(q2, x, T0_board_base, T0_flange_camera, cols=list(params))
    Cm = J @ C @ np.swapaxes(J, 1, 2)
    Cr = np.zeros_like(Cm)
    if encoder_sigma_rad > 0:
        _, Jq = model.jacobian(q2, x, T0_board_base, T0_flange_camera, cols=_offset_cols(model))
        Cr = encoder_sigma_rad**2 * (Jq @ np.swapaxes(Jq, 1, 2))
    tot = Cm + Cr

    p, r = slice(0, 3), slice(3, 6)
    return PoseUncertainty(block_sigma(tot, p), block_sigma(tot, r), block_sigma(Cm, p), block_sigma(Cm, r),
                           block_sigma(Cr, p), block_sigma(Cr, r), tot)


def shot_noise_covariance(model: KinematicModel, q: ArrayLike, x: ArrayLike, T0_board_base: ArrayLike,
                          T0_flange_camera: ArrayLike, pose_cov: ArrayLike | None, encoder_sigma_rad: float) -> F64:
    """Per-shot covariance (N, 6, 6) of the pose error e_i = (P - P~, log(R R~^T)) between the
    model's prediction at the reading and the measurement: the measurement's own covariance
    (e.g. PnP, (N, 6, 6) or None) plus sigma_q^2 J_q J_q^T."""
    q2 = np.atleast_2d(np.asarray(q, dtype=np.float64))
    _, Jq = model.jacobian(q2, x, T0_board_base, T0_flange_camera, cols=_offset_cols(model))
    S = encoder_sigma_rad**2 * (Jq @ np.swapaxes(Jq, 1, 2))
    if pose_cov is not None:
        S = S + np.asarray(pose_cov, dtype=np.float64)
    return S


def estimator_covariance(
    model: KinematicModel,
    q: ArrayLike,
    meas: Measurements,
    x: ArrayLike,
    T0_board_base: ArrayLike,
    T0_flange_camera: ArrayLike,
    params: Sequence[int],
    preconditioner: Preconditioner,
    noise_cov: ArrayLike,
) -> F64:
    """Covariance (k, k) of the pose-mode estimate of x[params] with this preconditioner when
    the pose errors have the covariances noise_cov (N, 6, 6) (module docstring). The
    preconditioner's J_f maps the twist (dP, w) of the predicted pose to its residual rows; the
    noise covariance is in the same twist convention (first order, residual rotations small)."""
    q2 = np.atleast_2d(np.asarray(q, dtype=np.float64))
    T, Jm = model.jacobian(q2, x, T0_board_base, T0_flange_camera, cols=list(params))
    _, Jf = preconditioner.residual(T, meas)
    Jf = np.asarray(Jf, dtype=np.float64).reshape(q2.shape[0], -1, 6)
    A = Jf @ Jm  # (N, m, k)
    M = np.einsum("nai,naj->ij", A, A)
    S = np.asarray(noise_cov, dtype=np.float64)
    B = np.einsum("nai,nab,nbc,ndc,ndj->ij", A, Jf, S, Jf, A, optimize=True)
    Mi = np.asarray(np.linalg.inv(M), dtype=np.float64)
    C: F64 = Mi @ B @ Mi
    return 0.5 * (C + C.T)
