"""Joint-space motion of a simulated arm: synchronised trapezoidal profiles on a scalable clock.

Shared by every simulated controller (in-process sim, UR RTDE simulator, KUKA RSI simulator) so
they all move the same simulated world the same way. Thread-safe: a controller thread may sample
while a command thread issues moves.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class SimClock:
    """Simulated time = wall time x time_scale (time_scale 10 runs ten times faster than life)."""

    def __init__(self, time_scale: float = 1.0) -> None:
        if time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Simulated seconds since the clock was made."""
        return (time.monotonic() - self._t0) * self.time_scale

    def sleep(self, sim_seconds: float) -> None:
        time.sleep(max(0.0, sim_seconds) / self.time_scale)


class CycleClock(SimClock):
    """A controller's clock: simulated time advances by exactly one control period per cycle.

    A real controller stamps its data with the count of its cycles (a UR e-Series' RTDE
    ``timestamp`` steps by exactly 2 ms), not with a reading of a wall clock; this clock does the
    same for a simulator whose cycle loop calls ``tick()``. period_s: the control period in wall
    seconds at time_scale 1 (0.002 at 500 Hz); one cycle is ``period_s * time_scale`` simulated
    seconds. When the loop falls behind the wall clock, simulated time falls behind with it (as
    if the time scale dipped) instead of jumping. ``now()`` between two ticks is the last tick's
    time: everything the controller does in one cycle shares one time.
    """

    def __init__(self, time_scale: float, period_s: float) -> None:
        super().__init__(time_scale)
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.cycle_s = float(period_s) * self.time_scale  # simulated seconds per cycle
        self._cycles = 0

    @property
    def cycles(self) -> int:
        """Cycles ticked so far."""
        return self._cycles

    def tick(self) -> None:
        """One control cycle (called by the cycle loop only)."""
        self._cycles += 1

    def now(self) -> float:
        """Simulated seconds: cycles x cycle_s (exact multiples, as a controller counts)."""
        return self._cycles * self.cycle_s


@dataclass(frozen=True)
class Trapezoid:
    """One synchronised move from q0 to q1 starting at t0: every joint shares the same phase times.

    t_acc: acceleration (and deceleration) time, s; t_total: whole duration, s; v_peak: (n,) rad/s.
    """

    q0: F64
    q1: F64
    t0: float
    t_acc: float
    t_total: float

    @staticmethod
    def plan(q0: F64, q1: F64, t0: float, vmax: float, amax: float) -> Trapezoid:
        """Time-optimal synchronised profile for the joint that travels furthest."""
        d = float(np.max(np.abs(q1 - q0))) if q0.size else 0.0
        if d < 1e-15:
            return Trapezoid(q0.copy(), q1.copy(), t0, 0.0, 0.0)
        if d * amax <= vmax**2:  # triangular: never reaches vmax
            t_acc = float(np.sqrt(d / amax))
            return Trapezoid(q0.copy(), q1.copy(), t0, t_acc, 2 * t_acc)
        t_acc = vmax / amax
        t_total = d / vmax + t_acc
        return Trapezoid(q0.copy(), q1.copy(), t0, t_acc, t_total)

    def fraction(self, t: float) -> tuple[float, float]:
        """(s, ds/dt) of the normalised path 0..1 at time t."""
        if self.t_total <= 0.0:
            return 1.0, 0.0
        tau = t - self.t0
        ta, T = self.t_acc, self.t_total
        tc = T - 2 * ta  # cruise time
        vn = 1.0 / (ta + tc)  # normalised peak speed so the area is 1
        an = vn / ta if ta > 0 else 0.0
        if tau <= 0:
            return 0.0, 0.0
        if tau >= T:
            return 1.0, 0.0
        if tau < ta:
            return 0.5 * an * tau**2, an * tau
        if tau < ta + tc:
            return 0.5 * an * ta**2 + vn * (tau - ta), vn
        r = T - tau
        return 1.0 - 0.5 * an * r**2, an * r

    def sample(self, t: float) -> tuple[F64, F64]:
        s, ds = self.fraction(t)
        dq = self.q1 - self.q0
        return self.q0 + s * dq, ds * dq

    def end_time(self) -> float:
        return self.t0 + self.t_total


class JointMotion:
    """The moving joints of one simulated arm (true joint positions, rad)."""

    def __init__(self, q_start: F64, clock: SimClock) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self._traj = Trapezoid(np.asarray(q_start, float).copy(), np.asarray(q_start, float).copy(), 0.0, 0.0, 0.0)
        self.halted_reason: str | None = None

    def state(self) -> tuple[F64, F64]:
        """(q, qd) now: rad, rad/s."""
        with self._lock:
            return self._traj.sample(self.clock.now())

    def moving(self) -> bool:
        with self._lock:
            return self.clock.now() < self._traj.end_time()

    def move_to(self, q_target: F64, vmax: float, amax: float) -> float:
        """Start a move from the current state (at rest or not); return its duration in sim s."""
        if vmax <= 0 or amax <= 0:
            raise ValueError(f"speed and acceleration must be > 0, got {vmax}, {amax}")
        with self._lock:
            t = self.clock.now()
            q, _ = self._traj.sample(t)
            self._traj = Trapezoid.plan(q, np.asarray(q_target, float), t, vmax, amax)
            self.halted_reason = None
            return self._traj.t_total

    def stop(self, decel: float = 4.0, reason: str | None = None) -> None:
        """Brake to rest at ``decel`` rad/s^2 along the current path (as a stopJ does)."""
        with self._lock:
            t = self.clock.now()
            q, qd = self._traj.sample(t)
            v = float(np.max(np.abs(qd)))
            if v < 1e-12:
                self._traj = Trapezoid(q, q.copy(), t, 0.0, 0.0)
            else:
                t_stop = v / decel
                # Constant deceleration: q_end = q + qd * t_stop / 2, as a symmetric triangle's tail.
                q_end = q + qd * t_stop / 2.0
                self._traj = _Braking(q, q_end, t, 0.0, t_stop, qd)
            self.halted_reason = reason

    def wait_until_stopped(self, timeout_s: float) -> bool:
        """Block (wall time) until the arm is at rest; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while self.moving():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True


@dataclass(frozen=True)
class _Braking(Trapezoid):
    """Linear velocity ramp from qd0 (n,) rad/s to zero over t_total (t_acc unused: 0)."""

    qd0: F64

    def sample(self, t: float) -> tuple[F64, F64]:
        tau = min(max(t - self.t0, 0.0), self.t_total)
        k = 1.0 - tau / self.t_total
        qd = self.qd0 * k
        q = self.q0 + self.qd0 * (tau - 0.5 * tau**2 / self.t_total)
        return q, qd
