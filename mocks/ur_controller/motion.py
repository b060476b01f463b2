"""The arm's linear moves (moveL): the TCP line, its time profiles, and its joint path."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib import se3
from mocks.motion import JointMotion, Trapezoid

F64 = NDArray[np.float64]


def pose_T(p: F64) -> F64:
    return se3.make_T(se3.rotvec_to_R(p[3:]), p[:3])


def install_trajectory(motion: JointMotion, traj: Any, reason: str | None) -> None:
    """Put a trajectory (anything with sample(t) -> (q, qd) and end_time()) into the arm's
    JointMotion: JointMotion plans joint trapezoids only, a moveL brings its own joint path."""
    with motion._lock:
        motion._traj = traj
        motion.halted_reason = reason


class Line:
    """A straight TCP line from T0 to T1 (4, 4): position linear, orientation slerped, both with
    the same fraction s in 0..1. d: the path parameter's length, the larger of the translation
    (m) and the rotation angle (rad), as URScript's movel paces the dominant one."""

    def __init__(self, T0: F64, T1: F64) -> None:
        self.p0, self.p1 = T0[:3, 3].copy(), T1[:3, 3].copy()
        self.R0 = T0[:3, :3].copy()
        self.w = se3.R_to_rotvec(self.R0.T @ T1[:3, :3])
        self.length_m = float(np.linalg.norm(self.p1 - self.p0))
        self.angle_rad = float(np.linalg.norm(self.w))
        self.d = max(self.length_m, self.angle_rad)

    def T(self, s: float) -> F64:
        return se3.make_T(self.R0 @ se3.rotvec_to_R(s * self.w), self.p0 + s * (self.p1 - self.p0))


class TrapezoidProfile:
    """s(tau) from s0 to s1 on a trapezoid of the distance (s1 - s0) * d at v, a."""

    def __init__(self, s0: float, s1: float, d: float, v: float, a: float) -> None:
        self.s0, self.span = s0, s1 - s0
        self.tr = Trapezoid.plan(np.zeros(1), np.array([self.span * d]), 0.0, v, a)
        self.duration = self.tr.t_total

    def at(self, tau: float) -> tuple[float, float]:
        f, fd = self.tr.fraction(tau)
        return self.s0 + self.span * f, self.span * fd


class BrakeProfile:
    """s(tau) under a constant deceleration dec (fraction/s^2) from s0 at sd0 (fraction/s)."""

    def __init__(self, s0: float, sd0: float, dec: float) -> None:
        self.s0, self.sd0, self.dec = s0, sd0, dec
        self.duration = sd0 / dec

    def at(self, tau: float) -> tuple[float, float]:
        tau = min(max(tau, 0.0), self.duration)
        return self.s0 + self.sd0 * tau - 0.5 * self.dec * tau**2, self.sd0 - self.dec * tau


class LinearPath:
    """A moveL as the arm's joint trajectory: the joints q_grid (m, n) at the line fractions
    s_grid (m,) (IK at every control cycle of the planned profile), and a time profile s(t) from
    t0. Between grid points the joints are interpolated (the TCP then leaves the line by far less
    than a micrometre: grid points are one cycle, <= v/500 s, apart)."""

    def __init__(self, line: Line, s_grid: F64, q_grid: F64, profile: Any, t0: float, target: F64) -> None:
        self.line, self.s_grid, self.q_grid, self.profile, self.t0, self.target = line, s_grid, q_grid, profile, t0, target

    def started(self, t0: float) -> LinearPath:
        return LinearPath(self.line, self.s_grid, self.q_grid, self.profile, t0, self.target)

    def fraction(self, t: float) -> float:
        return self.profile.at(t - self.t0)[0]

    def q_at(self, s: float) -> tuple[F64, F64]:
        """(q, dq/ds) at line fraction s."""
        sg = self.s_grid
        k = int(np.clip(np.searchsorted(sg, s, side="right") - 1, 0, sg.size - 2))
        ds = sg[k + 1] - sg[k]
        dq = self.q_grid[k + 1] - self.q_grid[k]
        f = min(max((s - sg[k]) / ds, 0.0), 1.0)
        return self.q_grid[k] + f * dq, dq / ds

    def sample(self, t: float) -> tuple[F64, F64]:
        s, sd = self.profile.at(t - self.t0)
        q, dqds = self.q_at(s)
        return q, dqds * sd

    def end_time(self) -> float:
        return self.t0 + self.profile.duration

    def braking(self, t: float, decel: float) -> LinearPath:
        """This line from time t on, decelerating at decel (m/s^2, or rad/s^2 when the rotation
        paces the move) to rest; never beyond the line's end (then it brakes harder, to stop there)."""
        s, sd = self.profile.at(t - self.t0)
        dec = decel / self.line.d
        if sd <= 1e-12:
            return LinearPath(self.line, self.s_grid, self.q_grid, BrakeProfile(s, 0.0, 1.0), t, self.target)
        if s + sd * sd / (2.0 * dec) > 1.0:
            dec = sd * sd / (2.0 * max(1.0 - s, 1e-12))
        return LinearPath(self.line, self.s_grid, self.q_grid, BrakeProfile(s, sd, dec), t, self.target)
