"""The seed's verification table: fitness, position, rotation, optical-axis rotation, reprojection.

All metrics compare predicted camera poses T_board_camera (N, 4, 4) with reference ones (measured,
or the truth in simulation); R~, P~ are the reference rotation and position, R, P the predicted.

- fitness (m^2): mean over shots of Delta^T Delta, Delta = (P - P~, L x MRP(R~^T R)) the standard
  identification delta with lever L (m; default ``calib.precondition.DEFAULT_L``). The seed quotes
  the *sum* over the shots; the mean makes shot sets of different sizes comparable.
- mean_position_error_m: mean of |P - P~|.
- mean_rotation_error_rad: mean of the angle of R~^T R.
- mean_rotation_error_z_rad: mean of |z component| of the rotation vector of R~^T R, i.e. of the
  residual rotation about the camera's optical axis, expressed in the reference camera frame.
- reprojection_rms_px: sqrt(mean over all corners of |u_pred - u|^2), u_pred the board corners
  projected with the predicted pose through the camera model (cv2.projectPoints), u the detected
  pixels (``pose_metrics``) or the projections through the true pose (``error_against_truth``).
  NaN when there are no corners or no camera model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.precondition import DEFAULT_L, Measurements
from calib.se3 import R_to_mrp, R_to_rotvec, inv, rotation_angle

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PoseMetrics:
    """Means over the shots (see the module docstring for definitions and units) plus the per-shot
    values (N,) they come from."""

    fitness: float
    mean_position_error_m: float
    mean_rotation_error_rad: float
    mean_rotation_error_z_rad: float
    reprojection_rms_px: float
    n_shots: int
    L: float
    position_errors_m: F64
    rotation_errors_rad: F64
    rotation_errors_z_rad: F64
    reprojection_rms_per_shot_px: F64

    # Short aliases (the names station/calibrate.py reads).
    @property
    def position_m(self) -> float:
        return self.mean_position_error_m

    @property
    def rotation_rad(self) -> float:
        return self.mean_rotation_error_rad

    @property
    def z_rotation_rad(self) -> float:
        return self.mean_rotation_error_z_rad

    def as_dict(self) -> dict[str, float]:
        """The table row (scalars only)."""
        return {
            "fitness_m2": self.fitness,
            "mean_position_error_m": self.mean_position_error_m,
            "mean_rotation_error_rad": self.mean_rotation_error_rad,
            "mean_rotation_error_z_rad": self.mean_rotation_error_z_rad,
            "reprojection_rms_px": self.reprojection_rms_px,
        }


def rms(v: ArrayLike) -> float:
    """Root mean square of the values of v (any shape), as a float."""
    return float(np.sqrt(np.mean(np.asarray(v, dtype=np.float64) ** 2)))


def _poses(T: ArrayLike, name: str) -> F64:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"metrics: {name} must be finite (N, 4, 4) poses, got shape {T.shape}")
    return T


def _pose_errors(T_pred: F64, T_ref: F64, L: float) -> tuple[float, F64, F64, F64]:
    """(fitness, position errors (N,) m, rotation errors (N,) rad, optical-axis rotation errors (N,) rad)."""
    if T_pred.shape != T_ref.shape:
        raise CalibrationError(f"metrics: predicted {T_pred.shape} and reference {T_ref.shape} poses differ in shape")
    E = np.swapaxes(T_ref[:, :3, :3], 1, 2) @ T_pred[:, :3, :3]
    dP = T_pred[:, :3, 3] - T_ref[:, :3, 3]
    delta = np.concatenate([dP, L * R_to_mrp(E)], axis=1)
    fitness = float(np.mean(np.sum(delta * delta, axis=1)))
    pos = np.linalg.norm(dP, axis=1)
    rot = rotation_angle(E)
    rz = np.abs(np.array([R_to_rotvec(Ei)[2] for Ei in E]))
    return fitness, pos, rot, rz


def project(camera: CameraModel, T_board_camera: ArrayLike, points_board: ArrayLike) -> F64:
    """Pixels (M, 2) of board points (M, 3) seen from a camera at T_board_camera (4, 4)."""
    T_cb = inv(np.asarray(T_board_camera, dtype=np.float64))
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_cb[:3, :3]))
    pts = np.ascontiguousarray(np.asarray(points_board, dtype=np.float64).reshape(-1, 1, 3))
    if pts.shape[0] == 0:
        return np.zeros((0, 2))
    uv, _ = cv2.projectPoints(pts, rvec, np.ascontiguousarray(T_cb[:3, 3]), camera.K, camera.dist)
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


def reprojection_rms_px(
    T_pred: ArrayLike,
    corners: Sequence[tuple[ArrayLike, ArrayLike]],
    camera: CameraModel,
    board_points: ArrayLike,
) -> float:
    """RMS (px) over all corners of |projected - detected|: board_points[ids] (K, 3) projected with
    the predicted poses T_pred (N, 4, 4) vs the detected px, corners = per shot (ids (M,), px (M, 2))."""
    T_pred = _poses(T_pred, "T_pred")
    sq, cnt, _ = _reprojection(T_pred, corners, camera, board_points)
    return float(np.sqrt(sq / cnt)) if cnt else float("nan")


def _reprojection(T_pred: F64, corners: Sequence[tuple[ArrayLike, ArrayLike]], camera: CameraModel,
                  board_points: ArrayLike) -> tuple[float, int, F64]:
    """(sum of squared px errors, corner count, per-shot RMS (N,) px, NaN without corners)."""
    N = T_pred.shape[0]
    if len(corners) != N:
        raise CalibrationError(f"metrics: corners has {len(corners)} entries for {N} shots")
    P = np.asarray(board_points, dtype=np.float64).reshape(-1, 3)
    per = np.full(N, np.nan)
    sq, cnt = 0.0, 0
    for i, (ids_in, px_in) in enumerate(corners):
        ids = np.asarray(ids_in, dtype=int).reshape(-1)
        px = np.asarray(px_in, dtype=np.float64).reshape(-1, 2)
        if ids.size == 0:
            continue
        if ids.min() < 0 or ids.max() >= P.shape[0] or px.shape[0] != ids.size:
            raise CalibrationError(f"metrics: shot {i}: corner ids/pixels do not match the {P.shape[0]} board points")
        e = project(camera, T_pred[i], P[ids]) - px
        s = float(np.sum(e * e))
        per[i] = np.sqrt(s / ids.size)
        sq += s
        cnt += ids.size
    return sq, cnt, per


def _make(fitness: float, pos: F64, rot: F64, rz: F64, reproj_shot: F64, sq_sum: float, count: int,
          L: float) -> PoseMetrics:
    rms = float(np.sqrt(sq_sum / count)) if count > 0 else float("nan")
    return PoseMetrics(
        fitness=fitness,
        mean_position_error_m=float(np.mean(pos)),
        mean_rotation_error_rad=float(np.mean(rot)),
        mean_rotation_error_z_rad=float(np.mean(rz)),
        reprojection_rms_px=rms,
        n_shots=int(pos.size),
        L=float(L),
        position_errors_m=pos,
        rotation_errors_rad=rot,
        rotation_errors_z_rad=rz,
        reprojection_rms_per_shot_px=reproj_shot,
    )


def pose_metrics(
    T_pred: ArrayLike,
    measured: Measurements | ArrayLike,
    *,
    L: float | None = DEFAULT_L,
    corners: Sequence[tuple[ArrayLike, ArrayLike]] | None = None,
    camera: CameraModel | None = None,
    board_points: ArrayLike | None = None,
) -> PoseMetrics:
    """Metrics of predicted poses T_pred (N, 4, 4) against measured ones. ``measured`` is either a
    Measurements (whose corners/camera/board_points are used unless given here) or (N, 4, 4)
    poses. corners: per shot (ids (M,), px (M, 2)) detections; board_points (K, 3) by corner id."""
    if isinstance(measured, Measurements):
        T_ref = measured.T_board_camera
        corners = measured.corners if corners is None else corners
        camera = measured.camera if camera is None else camera
        board_points = measured.board_points if board_points is None else board_points
    else:
        T_ref = _poses(measured, "measured")
    T_pred = _poses(T_pred, "T_pred")
    L = DEFAULT_L if L is None else float(L)
    fitness, pos, rot, rz = _pose_errors(T_pred, T_ref, L)
    per = np.full(T_pred.shape[0], np.nan)
    sq, cnt = 0.0, 0
    if corners is not None and camera is not None and board_points is not None:
        sq, cnt, per = _reprojection(T_pred, corners, camera, board_points)
    return _make(fitness, pos, rot, rz, per, sq, cnt, L)


def error_against_truth(
    T_pred: ArrayLike,
    T_true: ArrayLike,
    *,
    L: float | None = DEFAULT_L,
    camera: CameraModel | None = None,
    board_points: ArrayLike | None = None,
) -> PoseMetrics:
    """The same metrics against the true poses (simulation). Reprojection: every board point in
    front of both cameras is projected through the predicted and the true pose; RMS of the pixel
    differences (NaN without camera or board_points)."""
    T_pred = _poses(T_pred, "T_pred")
    T_true = _poses(T_true, "T_true")
    L = DEFAULT_L if L is None else float(L)
    fitness, pos, rot, rz = _pose_errors(T_pred, T_true, L)
    N = T_pred.shape[0]
    per = np.full(N, np.nan)
    sq, cnt = 0.0, 0
    if camera is not None and board_points is not None:
        P = np.asarray(board_points, dtype=np.float64).reshape(-1, 3)
        for i in range(N):
            zp = (inv(T_pred[i]) @ np.c_[P, np.ones(len(P))].T)[2]
            zt = (inv(T_true[i]) @ np.c_[P, np.ones(len(P))].T)[2]
            sel = (zp > 0) & (zt > 0)
            if not np.any(sel):
                continue
            e = project(camera, T_pred[i], P[sel]) - project(camera, T_true[i], P[sel])
            s = float(np.sum(e * e))
            per[i] = np.sqrt(s / np.count_nonzero(sel))
            sq += s
            cnt += int(np.count_nonzero(sel))
    return _make(fitness, pos, rot, rz, per, sq, cnt, L)
