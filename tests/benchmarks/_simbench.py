"""Shared set-up of the identification benchmarks (bench_ml.py, bench_uncertainty.py, ...): one
simulated world per seed, rendered identification shots detected like the station does, and an
independent set of verification views (other board points and directions, planned separately)
whose truth is known. Not a benchmark itself (no bench_ prefix)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from calib.handeye import shah
from calib.identify import select_identifiable
from calib.model import KinematicModel
from calib.observations import Observation, observe
from calib.precondition import Measurements
from calib.se3 import R_to_rotvec
from mocks.world import SimWorld


@dataclass
class Case:
    robot: str
    seed: int
    world: SimWorld
    model: KinematicModel
    q: np.ndarray  # (N, n) readings of the identification shots
    q_true: np.ndarray
    meas: Measurements  # PnP poses, covariances, corners
    T_true: np.ndarray  # (N, 4, 4)
    q_ver: np.ndarray  # (V, n) readings of the verification views
    q_ver_true: np.ndarray
    T_ver: np.ndarray  # (V, 4, 4) true camera poses of the verification views
    he: object
    sel: object
    pixel_noise_px: float  # RMS per axis of detected minus true corner pixels (renders)
    extra: dict = field(default_factory=dict)


def make_case(robot: str, seed: int, n_ident: int, n_ver: int = 30, *, render: bool = True) -> Case:
    """n_ident rendered (or, render=False, simulated-detection) shots and n_ver independent
    verification views of world (robot, seed)."""
    from mocks.corners import detect_corners

    w = SimWorld.create(robot, seed)
    model = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
    rng = np.random.default_rng([seed, 4242])
    q_true = w.views(n_ident + 10, rng)  # a few spare views for rejected detections
    # verification: an independent plan (own stream, other board points, other directions)
    q_ver_true = w.views(n_ver, np.random.default_rng([seed, 777]))
    P = w.board.corners_board()
    shots = []
    errs = []
    for qt in q_true:
        if len(shots) == n_ident:
            break
        q = w.encoder_reading(qt, rng)
        if render:
            o = observe(w.render(qt, rng), w.camera, w.board, len(shots))
            if not isinstance(o, Observation):
                continue
        else:
            from calib.observations import Detection, estimate_pose

            ids, px = detect_corners(w, qt, rng)
            pe = estimate_pose(Detection(ids.astype(np.int32), px), w.camera, w.board)
            o = Observation(len(shots), ids.astype(np.int32), px, pe.T_board_camera, pe.rms_px, pe.cov, len(ids))
        T_true = w.true_T_board_camera(qt)
        from calib.metrics import project

        errs.append(project(w.camera, T_true, P[o.corner_ids]) - o.corners_px)
        shots.append((q, qt, o, T_true))
    q = np.stack([s[0] for s in shots])
    meas = Measurements(
        np.stack([s[2].T_board_camera for s in shots]), cov=np.stack([s[2].cov for s in shots]),
        corners=tuple((np.asarray(s[2].corner_ids, np.int64), s[2].corners_px) for s in shots),
        camera=w.camera, board_points=P,
    )
    he = shah(model.fk_base_flange(q), meas.T_board_camera)
    sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
    E = np.concatenate(errs)
    q_ver = np.stack([w.encoder_reading(qt, rng) for qt in q_ver_true])
    return Case(robot, seed, w, model, q, np.stack([s[1] for s in shots]), meas, np.stack([s[3] for s in shots]),
                q_ver, q_ver_true, np.stack([w.true_T_board_camera(qt) for qt in q_ver_true]), he, sel,
                float(np.sqrt(np.mean(E**2))))


def errors(case: Case, x: np.ndarray, T0bb=None, T0fc=None, at_true_q: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per verification view: position error (m) and rotation error vector (3,) rad against the truth,
    predicted at the readings (default) or at the true joint values."""
    T0bb = case.he.T_board_base if T0bb is None else T0bb
    T0fc = case.he.T_flange_camera if T0fc is None else T0fc
    qv = case.q_ver_true if at_true_q else case.q_ver
    Tp = case.model.predict(qv, x, T0bb, T0fc)
    dp = Tp[:, :3, 3] - case.T_ver[:, :3, 3]
    dr = np.array([R_to_rotvec(Tp[i, :3, :3] @ case.T_ver[i, :3, :3].T) for i in range(len(Tp))])
    return dp, dr


class Timer:
    def __enter__(self):
        self.t = time.perf_counter()
        return self

    def __exit__(self, *a):
        self.dt = time.perf_counter() - self.t
