"""Per-shot and per-corner residuals of a calibration run, for calibration.json and the reports.

A residual compares the camera pose a model predicts from the joint readings with the one
measured by PnP on the shot's image (as the seed's table does, shot by shot): position error
|P - P~| (m), rotation error angle(R~^T R) (rad), and, for image shots, the RMS distance (px)
of the detected ChArUco corners to the board corners projected with the predicted pose.
Works on a ``station.results.CalibrationRun``; never imports the pipeline or the report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.protocols import JsonObject
from station.results import CalibrationRun, MethodResult

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ShotResidual:
    """One used shot under one model. split: "identification" | "verification";
    position_m, rotation_rad: against the PnP pose; reprojection_px: RMS over its corners (NaN
    for measured-pose shots); camera_board_m (3,): the measured camera position in the board frame."""

    id: int
    split: str
    position_m: float
    rotation_rad: float
    reprojection_px: float
    camera_board_m: F64

    def to_dict(self) -> JsonObject:
        rp = self.reprojection_px
        return {"id": self.id, "position_m": self.position_m, "rotation_rad": self.rotation_rad,
                "reprojection_px": rp if np.isfinite(rp) else None}


def predicted_poses(run: CalibrationRun, method: MethodResult) -> F64:
    """T_board_camera (N, 4, 4) the method predicts at every used shot (dataset order). Every
    method's x is relative to the Shah guess (methods[0]), as ``station.calibrate`` identifies it."""
    shah = run.methods[0]
    q = np.stack([s.q for s in run.used])
    return run.model.predict(q, method.x, shah.T_board_base, shah.T_flange_camera)


def shot_residuals(run: CalibrationRun, method: MethodResult | None = None) -> list[ShotResidual]:
    """The residual of every used shot (dataset order) under ``method`` (default: the exported one)."""
    from calib.metrics import project
    from calib.se3 import rotation_angle

    method = run.chosen if method is None else method
    T_pred = predicted_poses(run, method)
    T_meas = np.stack([s.T_board_camera for s in run.used])
    dp = np.linalg.norm(T_pred[:, :3, 3] - T_meas[:, :3, 3], axis=1)
    dr = rotation_angle(np.swapaxes(T_meas[:, :3, :3], 1, 2) @ T_pred[:, :3, :3])
    ver = set(run.verification_ids)
    ds = run.dataset
    pts = ds.board.corners_board() if ds.board is not None and ds.camera is not None else None
    out = []
    for k, s in enumerate(run.used):
        rp = float("nan")
        if pts is not None and ds.camera is not None and s.corner_ids is not None and s.corners_px is not None \
                and len(s.corner_ids):
            e = project(ds.camera, T_pred[k], pts[s.corner_ids]) - s.corners_px
            rp = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
        out.append(ShotResidual(int(s.id), "verification" if s.id in ver else "identification", float(dp[k]),
                                float(dr[k]), rp, np.asarray(s.T_board_camera[:3, 3], dtype=np.float64)))
    return out


def corner_residuals(run: CalibrationRun, method: MethodResult | None = None) -> tuple[F64, F64]:
    """(detected corner px (K, 2), reprojection error px (K,)) of every detected corner of every used
    image shot under ``method`` (default: the exported one); empty for measured-pose datasets."""
    from calib.metrics import project

    ds = run.dataset
    if ds.board is None or ds.camera is None:
        return np.zeros((0, 2)), np.zeros(0)
    method = run.chosen if method is None else method
    T_pred = predicted_poses(run, method)
    pts = ds.board.corners_board()
    uv, err = [], []
    for k, s in enumerate(run.used):
        if s.corner_ids is None or s.corners_px is None or not len(s.corner_ids):
            continue
        e = project(ds.camera, T_pred[k], pts[s.corner_ids]) - s.corners_px
        uv.append(np.asarray(s.corners_px, dtype=np.float64))
        err.append(np.linalg.norm(e, axis=1))
    if not uv:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(uv), np.concatenate(err)


def residuals_json(run: CalibrationRun) -> JsonObject:
    """calibration.json's "residuals": per-shot errors of the exported model and of Shah's guess,
    identification and verification shots apart, by shot id (SI units, px)."""

    def block(method: MethodResult) -> JsonObject:
        rs = shot_residuals(run, method)
        return {
            "method": method.name,
            "identification": [r.to_dict() for r in rs if r.split == "identification"],
            "verification": [r.to_dict() for r in rs if r.split == "verification"],
        }

    return {
        "against": "the camera pose measured by PnP on each shot's image; reprojection: RMS over the "
                   "shot's detected corners of the board corners projected with the predicted pose",
        "units": {"position": "m", "rotation": "rad", "reprojection": "px"},
        "exported": block(run.chosen),
        "shah_hew": block(run.methods[0]),
    }


__all__ = ["ShotResidual", "corner_residuals", "predicted_poses", "residuals_json", "shot_residuals"]
