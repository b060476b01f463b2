"""Motion safety: every target is checked before it is sent; speeds are capped; hardware asks first.

A ``SafetyGuard`` holds the nominal kinematics (URDF), the joint limits (the URDF's, shrunk by the
config's margin), the workspace box and the speed/acceleration caps. ``check_move(q_from, q_to)``
refuses a target outside the joint limits, or whose flange or camera origin would leave the box
anywhere along the joint-space straight line from q_from (the path a synchronised joint move such
as UR ``movej`` or the simulator's trapezoid follows), BEFORE anything is sent to the robot.

The camera is checked with the config's rough mount; the box should carry a margin for that
roughness (``[workspace] margin_m`` shrinks it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import StationError
from calib.workspace import PATH_STEP_RAD, path_fractions
from station.config import StationConfig, WorkspaceBox

F64 = NDArray[np.float64]


class SafetyError(StationError):
    """A motion was refused before being sent (limits, workspace, caps, no confirmation)."""


@dataclass(frozen=True)
class MoveCheck:
    """The outcome of a successful check. samples: how many path points were checked;
    min_clearance_m: smallest distance of a checked point to the box boundary (inside), m."""

    samples: int
    min_clearance_m: float


class SafetyGuard:
    """Checks targets against joint limits and a workspace box, and caps speed and acceleration.

    fk_flange: (n,) rad -> (4, 4) T_base_flange of the nominal model. lower/upper: (n,) rad allowed
    joint range. T_flange_camera: (4, 4) rough mount of the flange's load, named tool_name in
    messages (the camera; eye-to-hand the board). box: the workspace (base frame, m).
    speed_cap (rad/s), accel_cap (rad/s^2): the largest values any move may use.
    step: joint-space path sampling step, rad (the largest joint travel between samples).
    """

    def __init__(
        self,
        fk_flange: Callable[[F64], F64],
        lower: ArrayLike,
        upper: ArrayLike,
        T_flange_camera: ArrayLike,
        box: WorkspaceBox,
        speed_cap: float,
        accel_cap: float,
        *,
        joint_names: tuple[str, ...] | None = None,
        step: float = PATH_STEP_RAD,
        where: str = "",
        tool_name: str = "camera",
    ) -> None:
        self.tool_name = tool_name
        self.fk_flange = fk_flange
        self.lower = np.asarray(lower, dtype=np.float64).copy()
        self.upper = np.asarray(upper, dtype=np.float64).copy()
        if self.lower.shape != self.upper.shape or np.any(self.lower > self.upper):
            raise SafetyError(f"{where}joint range is empty or malformed: lower {self.lower}, upper {self.upper}")
        self.T_flange_camera = np.asarray(T_flange_camera, dtype=np.float64).copy()
        self.box = box
        self.speed_cap = float(speed_cap)
        self.accel_cap = float(accel_cap)
        self.joint_names = joint_names or tuple(f"joint {i + 1}" for i in range(self.lower.size))
        self.step = float(step)
        self.where = where

    @classmethod
    def from_config(cls, cfg: StationConfig) -> SafetyGuard:
        """Nominal URDF chain base_frame -> flange_frame, limits shrunk by joint_margin, the box
        shrunk by margin_m, the config's speed and acceleration as caps."""
        from calib.ik import Chain

        urdf = Path(cfg.robot.urdf)
        try:
            chain = Chain.from_urdf(urdf.read_text(), cfg.robot.base_frame, cfg.robot.flange_frame)
        except OSError as e:
            raise SafetyError(f"{cfg.source}: cannot read URDF {str(urdf)!r}: {e}") from e
        except StationError as e:
            raise SafetyError(f"{cfg.source}: URDF {str(urdf)!r}: {e}") from e
        m = cfg.robot.joint_margin
        lower = np.asarray(chain.lower, dtype=np.float64) + m
        upper = np.asarray(chain.upper, dtype=np.float64) - m
        mm = cfg.workspace_margin_m
        box = cfg.workspace.shrunk(mm)
        names = tuple(chain.joint_names)
        # Eye-to-hand the flange carries the board: its rough pose there, when the config gives it.
        if cfg.camera.eye_to_hand:
            tool, tool_name = (cfg.board.pose.T if cfg.board.pose is not None else np.eye(4)), "board"
        else:
            tool, tool_name = cfg.camera.mount.T, "camera"
        return cls(
            chain.fk,
            lower,
            upper,
            tool,
            box,
            cfg.robot.speed,
            cfg.robot.accel,
            joint_names=names if len(names) == lower.size else None,
            where=f"{cfg.source}: ",
            tool_name=tool_name,
        )

    # ------------------------------------------------------------------------------------------

    def check_limits(self, q: ArrayLike, what: str = "target") -> None:
        """Raise SafetyError when q (n,) rad is outside the allowed joint range, naming the joint."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != self.lower.shape:
            raise SafetyError(f"{what} has {q.size} joints, the robot has {self.lower.size}")
        if not np.all(np.isfinite(q)):
            raise SafetyError(f"{what} {np.round(q, 4).tolist()} is not finite")
        bad = np.nonzero((q < self.lower) | (q > self.upper))[0]
        if bad.size:
            i = int(bad[0])
            raise SafetyError(
                f"{what}: {self.joint_names[i]} = {math.degrees(q[i]):.2f} deg is outside its allowed range "
                f"[{math.degrees(self.lower[i]):.2f}, {math.degrees(self.upper[i]):.2f}] deg"
            )

    def points(self, q: ArrayLike) -> tuple[F64, F64]:
        """(flange origin, camera origin) in the base frame, m, at q."""
        T = self.fk_flange(np.asarray(q, dtype=np.float64))
        return T[:3, 3].copy(), (T @ self.T_flange_camera)[:3, 3].copy()

    def check_pose(self, q: ArrayLike, what: str = "target") -> float:
        """Raise SafetyError when the flange or camera origin at q is outside the box; return the
        smallest clearance to the box boundary, m."""
        clear = math.inf
        lo, hi = np.asarray(self.box.min_m), np.asarray(self.box.max_m)
        for name, p in zip(("flange", self.tool_name), self.points(q), strict=True):
            if not self.box.contains(p):
                raise SafetyError(
                    f"{what}: the {name} would be at {_fmt(p)} m, "
                    f"{self.box.outside_by(p) * 1000:.0f} mm outside the workspace box "
                    f"{_fmt(self.box.min_m)}..{_fmt(self.box.max_m)} m"
                )
            clear = min(clear, float(np.min(np.concatenate([p - lo, hi - p]))))
        return clear

    def check_move(self, q_from: ArrayLike | None, q_to: ArrayLike, what: str = "target") -> MoveCheck:
        """Check a joint move before it is sent: q_to within limits, the flange and camera inside the
        box at the target and (when q_from is given) along the joint-space straight line to it."""
        q_to = np.asarray(q_to, dtype=np.float64).reshape(-1)
        self.check_limits(q_to, what)
        if q_from is None:
            return MoveCheck(1, self.check_pose(q_to, what))
        q_from = np.asarray(q_from, dtype=np.float64).reshape(-1)
        if q_from.shape != q_to.shape:
            raise SafetyError(f"{what}: start has {q_from.size} joints, target {q_to.size}")
        # The sampling calib.planning checks too (calib.workspace), so a plan passes this guard.
        fractions = path_fractions(q_from, q_to, self.step)
        clear = math.inf
        for s in fractions:  # the start is where the arm already is
            q = q_from + s * (q_to - q_from)
            label = what if s == 1.0 else f"{what} (path at {s * 100:.0f}%)"
            clear = min(clear, self.check_pose(q, label))
        return MoveCheck(int(fractions.size), clear)

    def caps(self, speed: float | None = None, accel: float | None = None) -> tuple[float, float]:
        """(speed rad/s, accel rad/s^2) for a move: the requested values, or the caps when None.
        Raise SafetyError when a request exceeds its cap or is not positive."""
        v = self.speed_cap if speed is None else float(speed)
        a = self.accel_cap if accel is None else float(accel)
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise SafetyError(f"speed and acceleration must be > 0, got {v} rad/s and {a} rad/s^2")
        if v > self.speed_cap * (1 + 1e-9):
            raise SafetyError(
                f"speed {v:.3f} rad/s ({math.degrees(v):.1f} deg/s) exceeds the config cap "
                f"{self.speed_cap:.3f} rad/s ({math.degrees(self.speed_cap):.1f} deg/s)"
            )
        if a > self.accel_cap * (1 + 1e-9):
            raise SafetyError(f"acceleration {a:.3f} rad/s^2 exceeds the config cap {self.accel_cap:.3f} rad/s^2")
        return v, a


def _fmt(v: ArrayLike) -> str:
    return "[" + ", ".join(f"{float(x):.3f}" for x in np.asarray(v).reshape(-1)) + "]"


def confirm_motion(
    description: str,
    *,
    simulated: bool,
    yes: bool,
    prompt: Callable[[str], bool] | None,
) -> None:
    """Ask the operator before the first motion of real hardware.

    simulated: the in-process simulator (never asks); yes: the operator passed --yes; prompt: asks
    the question and returns the answer, or None when there is no one to ask (not a terminal).
    Raises SafetyError when the answer is no or cannot be asked.
    """
    if simulated or yes:
        return
    if prompt is None:
        raise SafetyError(f"refusing to move without confirmation ({description}): run in a terminal or pass --yes")
    if not prompt(f"{description}. Is the workspace clear and the emergency stop at hand?"):
        raise SafetyError(f"not confirmed by the operator; nothing moved ({description})")
