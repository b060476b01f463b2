"""Synthetic calibration problems shared by the calib model/identify/handeye/metrics tests.

A truth is a random candidate vector (joint-origin errors ~0.5 mm / 0.5 mrad, offsets ~1.5 mrad)
plus random board and camera mounts; measurements are the exact model predictions at random joint
values, optionally with encoder and pose noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from calib import se3
from calib.model import KinematicModel

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "robots"
ROBOTS = {
    "ur5e": ("base_link", "tool0"),
    "kr6_r900": ("base_link", "tool0"),
    "iiwa7": ("iiwa_link_0", "iiwa_link_ee"),
}


def urdf_text(name: str) -> str:
    return (FIXTURES / f"{name}.urdf").read_text()


@cache
def load_model(name: str) -> KinematicModel:
    base, flange = ROBOTS[name]
    return KinematicModel.from_urdf(urdf_text(name), base, flange)


def random_q(model: KinematicModel, rng: np.random.Generator, N: int) -> np.ndarray:
    lo = np.maximum(model.lower, -np.pi)
    hi = np.minimum(model.upper, np.pi)
    return lo + (hi - lo) * rng.random((N, model.n))


def random_truth(model: KinematicModel, rng: np.random.Generator, origin: float = 5e-4, offset: float = 1.5e-3) -> np.ndarray:
    x = model.zeros()
    for i in range(model.n):
        s = 6 + 7 * i
        x[s:s + 6] = rng.normal(0.0, origin, 6)  # 0.5 mm / 0.5 mrad
        x[s + 6] = rng.normal(0.0, offset)
    return x


def random_pose(rng: np.random.Generator, rot: float, trans: float, t0=(0.0, 0.0, 0.0)) -> np.ndarray:
    return se3.make_T(se3.rotvec_to_R(rng.normal(0.0, rot, 3)), np.asarray(t0) + rng.normal(0.0, trans, 3))


def perturb(T: np.ndarray, rng: np.random.Generator, pos_sigma: float, rot_sigma: float) -> np.ndarray:
    """Pose noise: P + N(0, pos_sigma) in the board frame, R -> exp(N(0, rot_sigma)) R."""
    out = T.copy()
    for i in range(T.shape[0]):
        out[i, :3, :3] = se3.rotvec_to_R(rng.normal(0.0, rot_sigma, 3)) @ T[i, :3, :3]
        out[i, :3, 3] += rng.normal(0.0, pos_sigma, 3)
    return out


@dataclass
class Problem:
    model: KinematicModel
    q_true: np.ndarray  # (N, n) where the robot really was
    q: np.ndarray  # (N, n) what the encoders reported
    T_meas: np.ndarray  # (N, 4, 4) measured T_board_camera
    x_true: np.ndarray
    T_board_base: np.ndarray  # true mounts
    T_flange_camera: np.ndarray
    q_test: np.ndarray  # held-out joint values

    def truth(self, q: np.ndarray) -> np.ndarray:
        return self.model.predict(q, self.x_true, self.T_board_base, self.T_flange_camera)


def make_problem(name: str, N: int, seed: int, *, enc_noise: float = 0.0, pos_noise: float = 0.0,
                 rot_noise: float = 0.0, x_true: np.ndarray | None = None, q: np.ndarray | None = None) -> Problem:
    model = load_model(name)
    rng = np.random.default_rng(seed)
    xt = random_truth(model, rng) if x_true is None else x_true
    Tbb = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1.0, 3)), rng.normal(0, 0.5, 3))
    Tfc = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1.0, 3)), rng.normal(0, 0.05, 3))
    q_true = random_q(model, rng, N) if q is None else q
    T = model.predict(q_true, xt, Tbb, Tfc)
    if pos_noise or rot_noise:
        T = perturb(T, rng, pos_noise, rot_noise)
    q_meas = q_true + rng.normal(0.0, enc_noise, q_true.shape) if enc_noise else q_true.copy()
    return Problem(model, q_true, q_meas, T, xt, Tbb, Tfc, random_q(model, rng, 50))


def pose_error(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    """Max position error (m) and max rotation angle (rad) between two pose stacks."""
    dp = float(np.max(np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1)))
    dr = float(np.max(se3.rotation_angle(np.swapaxes(Ta[:, :3, :3], 1, 2) @ Tb[:, :3, :3])))
    return dp, dr


def mean_pose_error(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    dp = float(np.mean(np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1)))
    dr = float(np.mean(se3.rotation_angle(np.swapaxes(Ta[:, :3, :3], 1, 2) @ Tb[:, :3, :3])))
    return dp, dr
