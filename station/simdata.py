"""Datasets made straight from the simulated world (no acquisition loop): for tests, benchmarks and
``station simulate-dataset``. The simulated world comes through station.simulated (the one module of
the app that imports mocks/)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from calib.board import BoardSpec
from drivers.protocols import TRUTH_KEY
from station.dataset import RobotInfo, Shot, create_dataset
from station.simulated import SimWorld, sim_world


def make_sim_dataset(
    folder: Path | str,
    *,
    robot: str = "ur5e",
    seed: int = 0,
    n_shots: int = 20,
    images: bool = True,
    pose_noise: tuple[float, float] = (0.0, 0.0),
    encoder_noise: bool = True,
    standoff_m: float = 0.2,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    board: BoardSpec | None = None,
    mount: str = "eye-in-hand",
    world_options: Mapping[str, float] | None = None,
    view_seed: int | None = None,
) -> SimWorld:
    """Write a dataset folder of n_shots views of the simulated world (robot, seed): a
    station.dataset/1 one, or for mount "eye-to-hand" (the camera fixed in the cell, the board on
    the flange; standoff_m ~0.3 m then) a station.dataset/2 one.

    images: render each view (blur + noise) and store a PNG; otherwise store the true camera pose
    as a measured T_board_camera, perturbed by pose_noise = (sigma_m, sigma_rad) per axis.
    encoder_noise: q is the controller's noisy reading (else the true joint position).
    Each shot carries its true camera pose under ``sim_true_T_board_camera``. board: the world's
    board (default ``mocks.world.default_board()``; a plain chessboard is viewed whole: raise
    standoff_m to ~0.35 m for the A4 size). world_options: keyword arguments of
    ``SimWorld.create`` (e.g. ``origin_sigma_m=0`` for a robot whose joint origins are exact).
    view_seed: another stream of views (and noise) of the same world, e.g. an independent
    verification set (None: the world seed's own). Returns the world.
    """
    from calib.se3 import exp6

    world = sim_world(robot, seed, board=board, mount=mount, **dict(world_options or {}))
    rng = np.random.default_rng([seed, 7] if view_seed is None else [seed, 7, 1 + int(view_seed)])
    q_true = world.views(n_shots, rng, standoff_m=standoff_m)
    info = RobotInfo(Path("robot.urdf"), world.base_frame, world.flange_frame, world.joint_names)
    extra = {"station": {"kind": "simulated", "robot": robot, "seed": seed}, "sim_truth": world.to_dict()}
    writer = create_dataset(
        folder,
        info,
        world.camera if images else None,
        world.board if images else None,
        extra,
        urdf_source=world.urdf_path,
        overwrite=overwrite,
        mount=mount,
    )
    with writer:
        for i, qt in enumerate(q_true):
            q = world.encoder_reading(qt, rng) if encoder_noise else qt.copy()
            T_true = world.true_T_board_camera(qt)
            if images:
                rel = writer.save_image(i, world.render(qt, rng))
                shot = Shot(i, q, image=rel, extra={TRUTH_KEY: T_true.tolist()})
            else:
                s_m, s_r = pose_noise
                xi = np.r_[rng.normal(0, s_m, 3), rng.normal(0, s_r, 3)]
                shot = Shot(i, q, T_board_camera=T_true @ exp6(xi), extra={TRUTH_KEY: T_true.tolist()})
            writer.append(shot)
            if progress:
                progress(i + 1, n_shots)
    return world
