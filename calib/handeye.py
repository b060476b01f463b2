"""Initial guess of the board and camera mounts: Shah's robot-world / hand-eye solution.

The seed runs Shah's Kronecker-product method on all shots with the *nominal* kinematics; the
result seeds T0_board_base and T0_flange_camera of the combined identification.

Frame mapping onto OpenCV's ``calibrateRobotWorldHandEye`` (world = board, gripper = flange):
  inputs  R/t_world2cam   = T_camera_board = inv(T_board_camera)
          R/t_base2gripper = T_flange_base = inv(T_base_flange)
  outputs R/t_base2world  = T_board_base
          R/t_gripper2cam = T_camera_flange, so T_flange_camera = its inverse.

Eye-to-hand (camera fixed, board on the flange) is the same equation with board and camera
swapped (world = camera, "cam" = board): ``shah(..., mount="eye-to-hand")`` feeds it
T_board_camera = inv(measured T_camera_board) and returns T_camera_base and T_flange_board, in
the fields ``T_board_base`` and ``T_flange_camera`` that the model takes as its fixed and tool mounts
(``calib.model``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.se3 import R_to_rotvec, inv, make_T, rotation_angle

F64 = NDArray[np.float64]

MIN_ROTATION_RAD = 1e-2  # relative flange rotations smaller than this carry no axis information


@dataclass(frozen=True, eq=False)
class HandEye:
    """T_board_base and T_flange_camera (4, 4) each: the fixed mount (the base in the frame fixed
    in the cell) and the tool mount (the flange's load). Eye-to-hand: T_camera_base and
    T_flange_board (``camera_base`` / ``flange_board`` name them)."""

    T_board_base: F64
    T_flange_camera: F64

    @property
    def camera_base(self) -> F64:
        """Eye-to-hand: T_camera_base (the fixed mount)."""
        return self.T_board_base

    @property
    def flange_board(self) -> F64:
        """Eye-to-hand: T_flange_board (the tool mount)."""
        return self.T_flange_camera


def orthonormalize(R: ArrayLike) -> F64:
    """Nearest rotation (Frobenius) to a (3, 3) matrix, via SVD with det = +1."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return cast(F64, U @ D @ Vt)


def _check_poses(T: ArrayLike, name: str) -> F64:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"shah: {name} must be (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = np.nonzero(~np.all(np.isfinite(T), axis=(1, 2)))[0].tolist()
        raise CalibrationError(f"shah: {name} has non-finite values at shot(s) {bad}")
    return T


def shah(T_base_flange: ArrayLike, T_board_camera: ArrayLike, mount: str = "eye-in-hand") -> HandEye:
    """Shah's closed-form robot-world/hand-eye calibration.

    T_base_flange: (N, 4, 4) flange poses from (nominal) forward kinematics; T_board_camera: (N, 4, 4)
    measured camera poses. mount: "eye-in-hand" (returns T_board_base, T_flange_camera) or
    "eye-to-hand" (returns T_camera_base, T_flange_board in the same fields; see the module
    docstring). Needs N >= 3 and rotations about at least two non-parallel axes.
    Raises CalibrationError otherwise, or if OpenCV fails.
    """
    if mount not in ("eye-in-hand", "eye-to-hand"):
        raise CalibrationError(f"shah: unknown mount {mount!r} (choose from eye-in-hand, eye-to-hand)")
    A = _check_poses(T_base_flange, "T_base_flange")
    B = _check_poses(T_board_camera, "T_board_camera")
    if mount == "eye-to-hand":
        B = inv(B)  # the chain's fixed frame is the camera: T_camera_board plays T_board_camera
    if A.shape[0] != B.shape[0]:
        raise CalibrationError(f"shah: {A.shape[0]} flange poses but {B.shape[0]} camera poses")
    N = A.shape[0]
    if N < 3:
        raise CalibrationError(f"shah: needs at least 3 shots, got {N}")
    _check_motion(A)
    T_cam_board = inv(B)
    T_flange_base = inv(A)
    try:
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
            [np.ascontiguousarray(T[:3, :3]) for T in T_cam_board],
            [np.ascontiguousarray(T[:3, 3:4]) for T in T_cam_board],
            [np.ascontiguousarray(T[:3, :3]) for T in T_flange_base],
            [np.ascontiguousarray(T[:3, 3:4]) for T in T_flange_base],
            method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
        )
    except cv2.error as e:
        raise CalibrationError(f"shah: OpenCV calibrateRobotWorldHandEye failed: {e}") from e
    R_bw, t_bw, R_gc, t_gc = (np.asarray(a, dtype=np.float64) for a in (R_bw, t_bw, R_gc, t_gc))
    if not all(np.all(np.isfinite(a)) for a in (R_bw, t_bw, R_gc, t_gc)):
        raise CalibrationError("shah: OpenCV returned non-finite transforms (degenerate motion?)")
    T_board_base = make_T(orthonormalize(R_bw), t_bw.reshape(3))
    T_flange_camera = inv(make_T(orthonormalize(R_gc), t_gc.reshape(3)))
    return HandEye(T_board_base, T_flange_camera)


def _check_motion(T_base_flange: F64) -> None:
    """Raise unless the flange rotates about at least two non-parallel axes between shots."""
    R = T_base_flange[:, :3, :3]
    rel = np.swapaxes(R[0:1], 1, 2) @ R[1:]  # rotations relative to the first shot
    ang = rotation_angle(rel)
    keep = ang > MIN_ROTATION_RAD
    if np.count_nonzero(keep) < 2:
        raise CalibrationError(
            f"shah: degenerate motion: fewer than 2 shots rotate the flange by more than {MIN_ROTATION_RAD} rad "
            "relative to the first one"
        )
    v = np.array([R_to_rotvec(Ri) for Ri in rel[keep]])  # robust near pi, unlike the skew part
    axes = v / np.linalg.norm(v, axis=1, keepdims=True)
    # rank of the axis set: the largest pairwise sine must be clearly non-zero
    s = np.linalg.svd(axes, compute_uv=False)
    if s.size < 2 or s[1] / s[0] < 1e-2:
        raise CalibrationError(
            "shah: degenerate motion: every relative flange rotation is about the same axis; "
            "rotate the flange about at least two different axes"
        )
