"""An in-process simulated robot controller (drivers.protocols.Robot) over mocks.motion.JointMotion.

It behaves like a UR-style controller as far as the station can tell:
  - connects read-only; refuses motion until ``enable_motion``;
  - moves with synchronised trapezoidal joint profiles, the speed and acceleration capped by the
    controller's own maxima (UR-like: pi rad/s, 8 rad/s^2), refusing targets outside its joint limits;
  - reports motion as it happens: ``read_joints`` returns the ENCODER reading of the moving joints
    (the true joints through the world's encoder model: noise, resolution), velocities likewise;
  - after each move the arm rings slightly (a damped residual vibration proportional to the
    deceleration), so "wait until settled" is real work and an early capture sees a moved arm;
  - ``stop`` brakes along the path; faults are injected on purpose: a protective stop part-way
    through a move (``inject_protective_stop``), a lost connection (``inject_connection_loss``,
    for good), the link down for a while part-way through a move (``inject_outage``: the arm
    goes on with its move, as a controller does when the station's connection drops).

Time runs on a ``SimClock``: time_scale 20 plays a 2 s move in 0.1 s of wall time. Every time in
this module (durations, timeouts) is simulated seconds.

The true joint state (``true_joints``) is what a simulated camera renders from; ``on_state`` lets
a caller mirror it elsewhere (e.g. into shared memory for a camera in another process).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.errors import ConnectionLostError, DriverError, DriverTimeoutError, MoveRefusedError, ProtectiveStopError
from drivers.protocols import RobotState
from mocks.motion import JointMotion, SimClock

F64 = NDArray[np.float64]

UR_MAX_SPEED = math.pi  # rad/s, UR e-series joint speed limit
UR_MAX_ACCEL = 8.0  # rad/s^2, a generous movej acceleration limit
UR_STOP_DECEL = 4.0  # rad/s^2, stopj-like braking
PROTECTIVE_STOP_DECEL = 12.0  # rad/s^2, a category-2 stop brakes harder


@dataclass(frozen=True)
class Ringing:
    """Residual vibration after a move: per joint q_ring(t) = A exp(-t/tau) sin(2 pi f t), with
    A = gain_s2 * (the joint's deceleration, rad/s^2). gain_s2: s^2; tau_s: decay time, s; freq_hz."""

    gain_s2: float = 1.0e-4
    tau_s: float = 0.08
    freq_hz: float = 7.0

    def at(self, amp: F64, tau: float) -> tuple[F64, F64]:
        """(q, qd) offsets tau simulated seconds after the arm stopped."""
        if tau < 0 or self.gain_s2 == 0.0:
            return np.zeros_like(amp), np.zeros_like(amp)
        w = 2 * math.pi * self.freq_hz
        e = math.exp(-tau / self.tau_s)
        if e < 1e-9:
            return np.zeros_like(amp), np.zeros_like(amp)
        s, c = math.sin(w * tau), math.cos(w * tau)
        return amp * e * s, amp * e * (w * c - s / self.tau_s)


class SimMove:
    """MotionHandle of one simulated move (times in simulated seconds)."""

    def __init__(self, robot: SimRobot, seq: int, t0: float, duration: float, target: F64) -> None:
        self._robot = robot
        self.seq = seq
        self.t0 = t0
        self.duration = duration
        self.target = target

    def progress(self) -> float:
        if self.duration <= 0:
            return 1.0
        r = self._robot
        with r._lock:
            t_end = r._halted_at if (r._halted_at is not None and r._halt_seq == self.seq) else None
        t = self._robot.clock.now() if t_end is None else t_end
        return float(min(1.0, max(0.0, (t - self.t0) / self.duration)))

    def done(self) -> bool:
        r = self._robot
        if r._fault_due is not None:
            r._poll_fault()
        if r._outage():
            raise ConnectionLostError(f"robot {r.address}: connection lost during the move (no answer from the controller)")
        return r._seq != self.seq or not r.motion.moving()

    def wait(self, timeout_s: float) -> None:
        """Block until the move ends (timeout in simulated s); raise on fault, stop or timeout."""
        r = self._robot
        deadline = r.clock.now() + timeout_s
        while not self.done():
            if r.clock.now() > deadline:
                raise DriverTimeoutError(f"robot {r.address}: move did not finish within {timeout_s:.1f} s")
            time.sleep(0.001)
        r._raise_if_faulted()
        with r._lock:
            if r._halt_seq == self.seq:
                raise DriverError(f"robot {r.address}: move stopped before reaching its target ({r._halt_reason})")
            if r._seq != self.seq:
                raise DriverError(f"robot {r.address}: move superseded by a newer move")


class SimRobot:
    """Simulated controller. Joint positions in the controller's coordinates (rad).

    joint_names: (n,); q_home: (n,) rad start pose; lower/upper: (n,) rad controller limits;
    clock: the simulated clock; encoder: (q_true, rng) -> q_reported (None = exact);
    fk_nominal: (n,) -> (4, 4) T_base_flange the controller reports (its own nominal model);
    max_speed (rad/s), max_accel (rad/s^2): the controller's maxima; requests above are clamped.
    velocity_noise: std of reported joint velocities, rad/s; ringing: residual vibration model;
    on_state: called with (q_true, qd_true, moving) at every state read (mirror to shared memory).
    """

    def __init__(
        self,
        address: str,
        joint_names: tuple[str, ...],
        q_home: ArrayLike,
        lower: ArrayLike,
        upper: ArrayLike,
        *,
        clock: SimClock | None = None,
        encoder: Callable[[F64, np.random.Generator], F64] | None = None,
        fk_nominal: Callable[[F64], F64] | None = None,
        max_speed: float = UR_MAX_SPEED,
        max_accel: float = UR_MAX_ACCEL,
        velocity_noise: float = 2e-5,
        ringing: Ringing | None = None,
        seed: int = 0,
        on_state: Callable[[F64, F64, bool], None] | None = None,
    ) -> None:
        self.address = address
        self._names = tuple(joint_names)
        self.lower = np.asarray(lower, dtype=np.float64).copy()
        self.upper = np.asarray(upper, dtype=np.float64).copy()
        self.clock = clock or SimClock(1.0)
        q_home = np.asarray(q_home, dtype=np.float64).copy()
        if q_home.shape != (len(self._names),) or self.lower.shape != q_home.shape:
            raise ValueError("joint_names, q_home, lower and upper must all have n entries")
        self.motion = JointMotion(q_home, self.clock)
        self.encoder = encoder
        self.fk_nominal = fk_nominal
        self.max_speed = float(max_speed)
        self.max_accel = float(max_accel)
        self.velocity_noise = float(velocity_noise)
        self.ringing = ringing if ringing is not None else Ringing()
        self.on_state = on_state
        self.rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._connected = False
        self._motion_enabled = False
        self._protective_stop = False
        self._pstop_reason = ""
        self._connection_lost = False
        self._seq = 0
        self._halt_seq = -1
        self._halted_at: float | None = None
        self._halt_reason = ""
        self._ring_t0 = -math.inf
        self._ring_amp = np.zeros_like(q_home)
        self._pending_fault: tuple[float, int | None, str, float] | None = None  # (fraction, move, kind, s)
        self._fault_due: tuple[int, float, str, str, float] | None = None  # (move, t, reason, kind, s)
        self._outage_until = -math.inf  # wall time (time.monotonic) the link is down until
        self._fault_timer: threading.Timer | None = None
        # Observability for tests: every move command that reached the controller.
        self.commands: list[tuple[F64, float, float]] = []
        self.stop_count = 0

    # --- protocol ---------------------------------------------------------------------------

    def connect(self) -> None:
        if self._connection_lost:
            raise ConnectionLostError(f"robot {self.address}: cannot connect (simulated network fault)")
        self._connected = True

    def enable_motion(self) -> None:
        self._require_connected()
        if self._outage():
            raise ConnectionLostError(f"robot {self.address}: connection lost (no answer from the controller)")
        if self._protective_stop:
            raise ProtectiveStopError(f"robot {self.address}: in protective stop; unlock it before enabling motion")
        self._motion_enabled = True

    def joint_names(self) -> tuple[str, ...]:
        return self._names

    def read_joints(self) -> F64:
        self._require_connected()
        q, _ = self.true_state()
        return self.encoder(q, self.rng) if self.encoder is not None else q.copy()

    def read_joint_velocities(self) -> F64:
        self._require_connected()
        _, qd = self.true_state()
        return qd + self.rng.normal(0.0, self.velocity_noise, qd.shape) if self.velocity_noise > 0 else qd

    def read_flange_pose(self) -> F64:
        self._require_connected()
        if self.fk_nominal is None:
            raise DriverError(f"robot {self.address}: this simulator has no nominal model for the flange pose")
        return self.fk_nominal(self.read_joints())

    def move_joints(self, q: ArrayLike, speed: float, accel: float, timeout_s: float) -> None:
        self.move_joints_async(q, speed, accel).wait(timeout_s)

    def move_joints_async(self, q: ArrayLike, speed: float, accel: float) -> SimMove:
        self._require_connected()
        self._raise_if_faulted()
        if not self._motion_enabled:
            raise DriverError(f"robot {self.address}: connected read-only; call enable_motion() before moving")
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != self.lower.shape or not np.all(np.isfinite(q)):
            raise DriverError(f"robot {self.address}: bad target {q.tolist()} (need {self.lower.size} finite joints)")
        bad = np.nonzero((q < self.lower - 1e-9) | (q > self.upper + 1e-9))[0]
        if bad.size:
            i = int(bad[0])
            raise MoveRefusedError(
                f"robot {self.address}: target {self._names[i]} = {q[i]:.4f} rad is outside the controller "
                f"limits [{self.lower[i]:.4f}, {self.upper[i]:.4f}]"
            )
        if not (speed > 0 and accel > 0):
            raise DriverError(f"robot {self.address}: speed and acceleration must be > 0, got {speed}, {accel}")
        v = min(float(speed), self.max_speed)
        a = min(float(accel), self.max_accel)
        with self._lock:
            q_now, _ = self.motion.state()
            t0 = self.clock.now()
            duration = self.motion.move_to(q, v, a)
            self._seq += 1
            seq = self._seq
            self._halted_at = None
            self._halt_reason = ""
            # The residual vibration starts when the arm stops; its size follows the deceleration.
            dq = q - q_now
            dmax = float(np.max(np.abs(dq))) if dq.size else 0.0
            a_eff = a if dmax * a > v * v else (dmax / (duration / 2) ** 2 if duration > 0 else 0.0)
            self._ring_amp = (
                self.ringing.gain_s2 * a_eff * dq / dmax if dmax > 1e-12 else np.zeros_like(dq)
            )
            self._ring_t0 = t0 + duration
            self.commands.append((q.copy(), v, a))
            self._arm_fault(seq, duration)
        return SimMove(self, seq, t0, duration, q.copy())

    def stop(self) -> None:
        """Brake to rest (stopj-like). Safe at any time; never raises for a lost connection (while
        the link is down the stop does not reach the controller: the arm goes on)."""
        if self._outage():
            return
        self.stop_count += 1
        self._halt("stopped by stop()", UR_STOP_DECEL)

    def state(self) -> RobotState:
        if self._outage():
            return RobotState(connected=False, moving=False, motion_enabled=self._motion_enabled,
                              detail=f"no link to {self.address} (connection lost)")
        moving = self.motion.moving()
        detail = "protective stop" if self._protective_stop else ""
        if self._connection_lost:
            detail = "connection lost"
        return RobotState(
            connected=self._connected and not self._connection_lost,
            moving=moving,
            protective_stop=self._protective_stop,
            program_running=self._motion_enabled,
            motion_enabled=self._motion_enabled,
            detail=detail,
        )

    def preflight(self) -> list[str]:
        """What stops a run from taking this simulated arm now (empty: it may be taken)."""
        problems = []
        if self._connection_lost or self._outage():
            problems.append(f"robot {self.address}: connection lost")
        if self._protective_stop:
            problems.append(f"robot {self.address}: in protective stop ({self._pstop_reason}); unlock it first")
        if self.motion.moving():
            problems.append(f"robot {self.address}: the arm is moving")
        return problems

    def close(self) -> None:
        if self.motion.moving():
            self.stop()
        with self._lock:
            if self._fault_timer is not None:
                self._fault_timer.cancel()
        self._connected = False
        self._motion_enabled = False

    # --- simulator side -----------------------------------------------------------------------

    def true_state(self) -> tuple[F64, F64]:
        """(q, qd) of the TRUE joints now (trajectory plus residual vibration), rad and rad/s."""
        if self._fault_due is not None:
            self._poll_fault()
        with self._lock:
            q, qd = self.motion.state()
            t = self.clock.now()
            rq, rqd = self.ringing.at(self._ring_amp, t - self._ring_t0)
        q, qd = q + rq, qd + rqd
        if self.on_state is not None:
            self.on_state(q, qd, bool(np.max(np.abs(qd)) > 1e-9))
        return q, qd

    def true_joints(self) -> F64:
        """(n,) true joint positions now, rad (what a simulated camera renders from)."""
        return self.true_state()[0]

    def inject_protective_stop(self, at_fraction: float = 0.5, on_move: int | None = None) -> None:
        """Arm a protective stop part-way (fraction 0..1 of its duration) through the next move, or
        through the ``on_move``-th move counted from now (1 = next)."""
        with self._lock:
            self._pending_fault = (float(at_fraction), None if on_move is None else self._seq + int(on_move), "pstop", 0.0)

    def inject_outage(self, duration_s: float, at_fraction: float = 0.5, on_move: int | None = 1) -> None:
        """The link goes down part-way (fraction of its duration) through the ``on_move``-th move from
        now (1 = next) for duration_s WALL seconds: calls raise ConnectionLostError, stop() does not
        reach the controller and the arm finishes its move, state() reports no connection."""
        with self._lock:
            self._pending_fault = (float(at_fraction), None if on_move is None else self._seq + int(on_move), "outage",
                                   float(duration_s))

    def inject_connection_loss(self) -> None:
        """From now on every call but stop/state/close raises ConnectionLostError."""
        self._connection_lost = True
        self._halt("connection lost", PROTECTIVE_STOP_DECEL)

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop (the pendant's or dashboard's "unlock"); motion must be re-enabled."""
        self._protective_stop = False
        self._motion_enabled = False

    def trigger_protective_stop(self, reason: str = "protective stop") -> None:
        self._pstop_reason = reason
        self._protective_stop = True
        self._halt(reason, PROTECTIVE_STOP_DECEL)

    # --- internals ----------------------------------------------------------------------------

    def _outage(self) -> bool:
        if self._fault_due is not None:
            self._poll_fault()
        return time.monotonic() < self._outage_until

    def _require_connected(self) -> None:
        if self._outage():
            raise ConnectionLostError(f"robot {self.address}: connection lost (no answer from the controller)")
        if self._connection_lost:
            raise ConnectionLostError(f"robot {self.address}: connection lost")
        if not self._connected:
            raise DriverError(f"robot {self.address}: not connected; call connect() first")

    def _raise_if_faulted(self) -> None:
        if self._connection_lost:
            raise ConnectionLostError(f"robot {self.address}: connection lost")
        if self._protective_stop:
            raise ProtectiveStopError(f"robot {self.address}: {self._pstop_reason or 'protective stop'}")

    def _halt(self, reason: str, decel: float) -> None:
        with self._lock:
            _q, qd = self.motion.state()
            v = float(np.max(np.abs(qd))) if qd.size else 0.0
            moving = self.motion.moving()
            t = self.clock.now()
            self.motion.stop(decel=decel, reason=reason)
            if moving:
                self._halt_seq = self._seq
                self._halted_at = t
                self._halt_reason = reason
                # Braking ends in v / decel; it rings from there, in the direction of travel.
                self._ring_t0 = t + v / decel
                self._ring_amp = self.ringing.gain_s2 * decel * qd / v if v > 1e-12 else np.zeros_like(qd)
            if self._fault_timer is not None and self._fault_timer is not threading.current_thread():
                self._fault_timer.cancel()
            self._fault_timer = None
            self._fault_due = None

    def _arm_fault(self, seq: int, duration: float) -> None:
        if self._fault_timer is not None:
            self._fault_timer.cancel()
            self._fault_timer = None
        if self._pending_fault is None or duration <= 0:
            return
        frac, on_seq, kind, seconds = self._pending_fault
        if on_seq is not None and on_seq != seq:
            return
        self._pending_fault = None
        # Due at a simulated time: every state read checks it (exact when someone is polling, as a
        # waiting station always is); a timer covers the case nobody looks.
        what = "protective stop" if kind == "pstop" else "connection lost"
        self._fault_due = (seq, self.clock.now() + frac * duration, f"{what} at {frac * 100:.0f}% of move {seq}", kind,
                           seconds)
        self._fault_timer = threading.Timer(frac * duration / self.clock.time_scale, self._poll_fault)
        self._fault_timer.daemon = True
        self._fault_timer.start()

    def _poll_fault(self) -> None:
        with self._lock:
            due = self._fault_due
            if due is None:
                return
            seq, t_due, reason, kind, seconds = due
            if self._seq != seq:
                self._fault_due = None
                return
            if self.clock.now() < t_due:
                return
            self._fault_due = None
            if kind == "outage":
                self._outage_until = time.monotonic() + seconds
            else:
                self.trigger_protective_stop(reason)
