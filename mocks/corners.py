"""Simulated ChArUco detections without rendering: the visible corners of the TRUE camera pose,
projected with the world's camera model plus Gaussian pixel noise.

For tests and benchmarks of the identification that need many shots quickly (rendering and
detecting a 1080p image costs ~0.15 s; this costs ~0.1 ms). The default noise, 0.0033 px per axis,
is what the detection measures on the simulator's renders (rendered UR5e views, seed 0: RMS of
detected minus true corner pixels). Rendered images stay the reference for end-to-end tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import se3
from calib.errors import CalibrationError
from calib.observations import Detection, estimate_pose
from calib.planning import project
from mocks.world import SimWorld

F64 = NDArray[np.float64]

RENDER_PIXEL_SIGMA_PX = 0.0033


@dataclass(frozen=True, eq=False)
class SimShot:
    """One simulated shot. q_true (n,) rad where the robot is; q (n,) the encoder reading; ids (M,)
    visible corner ids; px (M, 2) detected pixels; T_true (4, 4) true T_board_camera; T_pnp (4, 4)
    and cov (6, 6) PnP pose from the detections (calib.observations.estimate_pose); rms_px."""

    q_true: F64
    q: F64
    ids: NDArray[np.int64]
    px: F64
    T_true: F64
    T_pnp: F64
    cov: F64
    rms_px: float


def detect_corners(world: SimWorld, q_true: ArrayLike, rng: np.random.Generator,
                   sigma_px: float = RENDER_PIXEL_SIGMA_PX, margin_px: float = 2.0) -> tuple[NDArray[np.int64], F64]:
    """(ids (M,), px (M, 2)): the corners the true camera sees at q_true, with N(0, sigma_px) noise."""
    T_cb = se3.inv(world.true_T_board_camera(q_true))
    P = world.board.corners_board()
    vis = world.visible_corners(q_true, margin_px)
    ids = np.nonzero(vis)[0].astype(np.int64)
    uv, _ = project(world.camera, T_cb, P[ids])
    return ids, uv + rng.normal(0.0, sigma_px, uv.shape)


def simulate_shots(world: SimWorld, q_true: ArrayLike, rng: np.random.Generator, *,
                   sigma_px: float = RENDER_PIXEL_SIGMA_PX, encoder_noise: bool = True) -> list[SimShot]:
    """Shots at the true joint positions q_true (N, n): encoder readings (world noise), noisy
    detections and their PnP poses. Raises CalibrationError when a view shows < 4 corners."""
    out = []
    for qt in np.atleast_2d(np.asarray(q_true, dtype=np.float64)):
        q = world.encoder_reading(qt, rng) if encoder_noise else qt.copy()
        ids, px = detect_corners(world, qt, rng, sigma_px)
        if ids.size < 4:
            raise CalibrationError(f"simulated view shows {ids.size} corners")
        pe = estimate_pose(Detection(ids.astype(np.int32), px), world.camera, world.board)
        out.append(SimShot(qt, q, ids, px, world.true_T_board_camera(qt), pe.T_board_camera, pe.cov, pe.rms_px))
    return out
