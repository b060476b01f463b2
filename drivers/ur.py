"""Universal Robots e-Series driver on the real ``ur_rtde`` bindings (rtde_receive, rtde_control,
dashboard_client). Implements ``drivers.protocols.Robot``; address ``ur://HOST``.

- ``connect()`` is read-only: a DashboardClient (29999) and an RTDEReceiveInterface (30004).
  Nothing can move the arm until ``enable_motion()`` creates the RTDEControlInterface, which
  uploads ur_rtde's control script to the controller (30003).
- Moves are issued asynchronously (moveJ with asynchronous=True) and followed here: the driver
  owns every timeout (ur_rtde's own are 3 s / 300 s and cannot be changed), checks the safety
  status on every poll, and stops the arm when a wait times out.
- ur_rtde's objects live in a process of their own (drivers.ur_rtde_host): a crash of ur_rtde
  (its reconnect thread can segfault on a troubled link, its destructors abort on a dead one)
  ends that process only and is reported as a lost connection; its console output goes to the
  log (``drivers.ur.rtde``), not the operator's screen; its constructors hold that process's GIL.
- Every ur_rtde call that can block runs in a worker thread with a deadline. A command that is
  not acknowledged in time is aborted by stopping the program from the dashboard, as an operator
  would.
- Faults become ``DriverError`` subclasses naming the address and the state: protective or
  emergency stop -> ProtectiveStopError, lost connection -> ConnectionLostError (after bounded
  reconnect attempts), timeouts -> DriverTimeoutError, refusals -> DriverError.
- SI units throughout (rad, rad/s, rad/s^2, m); the TCP pose (x, y, z, axis-angle) becomes a
  4x4 T_base_flange.

Caps: moves above ``URConfig.max_joint_speed`` / ``max_joint_accel`` (and linear moves above
``max_linear_speed`` / ``max_linear_accel``) are refused here, before anything reaches the controller.

Beyond the Robot protocol: ``move_linear`` / ``move_linear_async`` (moveL: a straight TCP line to a
flange pose, m/s and m/s^2; URScript paces a rotation-dominated move in rad/s and rad/s^2 with
the same numbers); ``stop()`` during a linear move is a stopL (braking along the line).
"""

from __future__ import annotations

import atexit
import logging
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from enum import IntEnum, IntFlag
from typing import Any, Generic, Protocol, SupportsInt, TypeVar, TypeVarTuple
from urllib.parse import parse_qsl, urlsplit

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import se3
from drivers import realtime
from drivers.errors import AddressError, ConnectionLostError, DriverError, DriverTimeoutError, ProtectiveStopError
from drivers.protocols import RobotState
from drivers.registry import register
from drivers.ur_rtde_host import HostDied, RtdeHost

F64 = NDArray[np.float64]
log = logging.getLogger("drivers.ur")
_R = TypeVar("_R")
_R_co = TypeVar("_R_co", covariant=True)
_Ts = TypeVarTuple("_Ts")
# Any only in URConfig.from_options: option values (strings from the address query, or any type from
# keywords) are converted to each field's type at run time and go by name into replace().


# The surface of ur_rtde 1.6.5 this driver calls (signatures from the bindings' own docstrings).
# The objects are drivers.ur_rtde_host.Remote proxies (any method name forwards to the ur_rtde
# process), so these Protocols only state what we rely on; nothing checks them at run time.
class _AsyncProgress(Protocol):
    """rtde_control.AsyncOperationStatus (a picklable copy of it, through the proxy)."""

    def isAsyncOperationRunning(self) -> bool: ...
    def operationId(self) -> int: ...
    def value(self) -> int: ...


class _Receive(Protocol):
    """rtde_receive.RTDEReceiveInterface."""

    def isConnected(self) -> bool: ...
    def getTimestamp(self) -> float: ...
    def getActualQ(self) -> list[float]: ...
    def getActualQd(self) -> list[float]: ...
    def getActualTCPPose(self) -> list[float]: ...
    def getRobotMode(self) -> int: ...
    def getSafetyMode(self) -> int: ...
    def getSafetyStatusBits(self) -> int: ...
    def getRuntimeState(self) -> int: ...


class _Control(Protocol):
    """rtde_control.RTDEControlInterface."""

    def isConnected(self) -> bool: ...
    def isProgramRunning(self) -> bool: ...
    def moveJ(self, q: list[float], speed: float, acceleration: float, asynchronous: bool, /) -> bool: ...
    def moveL(self, pose: list[float], speed: float, acceleration: float, asynchronous: bool, /) -> bool: ...
    # 1.6.5 returns None; stop() takes a False as the controller's refusal.
    def stopJ(self, a: float, asynchronous: bool, /) -> bool | None: ...
    def stopL(self, a: float, asynchronous: bool, /) -> bool | None: ...
    def getTCPOffset(self) -> list[float]: ...
    def reuploadScript(self) -> bool: ...
    def stopScript(self) -> None: ...
    def getAsyncOperationProgressEx(self) -> _AsyncProgress: ...


class _Dashboard(Protocol):
    """dashboard_client.DashboardClient (its other commands go by name through URRobot._dashboard)."""

    def connect(self, timeout_ms: int, /) -> None: ...
    def isConnected(self) -> bool: ...
    def polyscopeVersion(self) -> str: ...


_FLAG_UPLOAD_SCRIPT = 1  # ur_rtde's RTDEControlInterface.FLAG_UPLOAD_SCRIPT
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint")
# The controller's joint range (every UR e-Series joint): targets beyond it are refused here.
JOINT_RANGE_RAD = 2.0 * np.pi
# What the receive interface subscribes to (names from ur_rtde's own table, so it parses them).
RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "target_q", "actual_TCP_pose", "robot_mode",
                     "safety_mode", "safety_status_bits", "robot_status_bits", "runtime_state", "speed_scaling"]

class RobotMode(IntEnum):
    """RTDE ``robot_mode`` (UR RTDE guide)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """RTDE ``safety_mode``."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(IntEnum):
    """RTDE ``runtime_state`` (the program's state)."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyStatusBit(IntFlag):
    """RTDE ``safety_status_bits``."""

    NORMAL_MODE = 1 << 0
    REDUCED_MODE = 1 << 1
    PROTECTIVE_STOPPED = 1 << 2
    RECOVERY_MODE = 1 << 3
    SAFEGUARD_STOPPED = 1 << 4
    SYSTEM_EMERGENCY_STOPPED = 1 << 5
    ROBOT_EMERGENCY_STOPPED = 1 << 6
    EMERGENCY_STOPPED = 1 << 7
    VIOLATION = 1 << 8
    FAULT = 1 << 9
    STOPPED_DUE_TO_SAFETY = 1 << 10


# Safety modes in which the arm is held by a protective (not an emergency) stop.
PROTECTIVE_STOP_MODES = frozenset({SafetyMode.PROTECTIVE_STOP, SafetyMode.SAFEGUARD_STOP,
                                   SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP,
                                   SafetyMode.SYSTEM_THREE_POSITION_ENABLING_STOP})
FAULT_MODES = frozenset({SafetyMode.VIOLATION, SafetyMode.FAULT})
# Safety modes in which the arm may move.
MOVABLE_MODES = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})
PROTECTIVE_BITS = SafetyStatusBit.PROTECTIVE_STOPPED | SafetyStatusBit.SAFEGUARD_STOPPED
EMERGENCY_BITS = (SafetyStatusBit.SYSTEM_EMERGENCY_STOPPED | SafetyStatusBit.ROBOT_EMERGENCY_STOPPED
                  | SafetyStatusBit.EMERGENCY_STOPPED)
FAULT_BITS = SafetyStatusBit.VIOLATION | SafetyStatusBit.FAULT
# The name ur_rtde gives the control script it uploads ("def rtde_control():"): the station's own.
CONTROL_SCRIPT_NAME = "rtde_control"


def _name(enum: type[IntEnum], value: SupportsInt | str) -> str:
    """The enum name of a controller value, or the number when the controller sent an unknown one."""
    try:
        return enum(int(value)).name
    except (ValueError, TypeError):
        return str(value)


@dataclass(frozen=True)
class URConfig:
    """Driver settings (SI). Address query parameters override them: ``ur://host?max_joint_speed=0.5``.

    max_joint_speed / max_joint_accel: caps, rad/s and rad/s^2; faster moves are refused.
    frequency_hz: RTDE output rate requested from the controller (500 on e-Series).
    stop_decel: deceleration of ``stop()`` and of a stop after a timed-out wait, rad/s^2.
    command_timeout_s: how long a command (moveJ/stopJ/stopScript handshake) may take to be
        acknowledged. connect_timeout_s: per connection attempt (dashboard, script start).
    stale_after_s: no new RTDE package for this long = the connection is lost.
    reconnect_attempts / reconnect_delay_s: bounded reconnection after a lost connection.
    target_tol_rad: a blocking move must end this close (max over joints) to its target.
    max_linear_speed / max_linear_accel: caps of moveL, m/s and m/s^2 (the same numbers bound a
        rotation-dominated move in rad/s and rad/s^2, as URScript reads them).
    linear_stop_decel: deceleration of ``stop()`` during a linear move (stopL), m/s^2.
    target_tol_m / target_tol_rot_rad: a blocking linear move must end this close to its pose.
    power_on: ``enable_motion`` powers the arm on and releases the brakes when needed (otherwise
        it refuses and says so). tcp_offset: (x, y, z, rx, ry, rz) m/rad, the TCP the controller is
        set to relative to the flange; ``enable_motion`` checks the controller agrees.
    rt_priority: SCHED_FIFO priority ur_rtde gives its receive and control threads (0: normal);
        ``realtime_priority`` is accepted as its name in the station's config.
    """

    max_joint_speed: float = 1.05
    max_joint_accel: float = 1.4
    frequency_hz: float = 500.0
    stop_decel: float = 2.0
    command_timeout_s: float = 3.0
    connect_timeout_s: float = 5.0
    stale_after_s: float = 0.5
    reconnect_attempts: int = 3
    reconnect_delay_s: float = 0.5
    target_tol_rad: float = 1e-3
    max_linear_speed: float = 0.25
    max_linear_accel: float = 1.2
    linear_stop_decel: float = 1.0
    target_tol_m: float = 1e-4
    target_tol_rot_rad: float = 1e-3
    power_on: bool = False
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    rt_priority: int = 0

    @classmethod
    def from_options(cls, base: URConfig | None = None, **options: Any) -> URConfig:
        """A config from keyword/query-string options (strings are converted to the field type)."""
        cfg = base or cls()
        known = {f.name: f for f in fields(cls)}
        changes: dict[str, Any] = {}
        for k, v in options.items():
            if k == "realtime_priority":  # the station's name for it (every driver takes it)
                k = "rt_priority"
            if k not in known:
                raise AddressError(f"unknown UR driver option {k!r} (known: {', '.join(sorted(known))})")
            default = getattr(cfg, k)
            try:
                if isinstance(default, bool):
                    v = v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes", "on")
                elif isinstance(default, tuple):
                    v = tuple(float(x) for x in (v.split(",") if isinstance(v, str) else v))
                else:
                    v = type(default)(v)
            except (TypeError, ValueError) as e:
                raise AddressError(f"UR driver option {k}={v!r}: {e}") from e
            changes[k] = v
        return replace(cfg, **changes)


def parse_address(address: str) -> tuple[str, dict[str, str]]:
    """``ur://HOST[?opt=value&...]`` -> (HOST, options)."""
    parts = urlsplit(address)
    if parts.scheme != "ur" or not parts.hostname:
        raise AddressError(f"UR address {address!r} is not of the form 'ur://HOST' (e.g. 'ur://192.168.1.10')")
    if parts.port is not None:
        raise AddressError(f"UR address {address!r}: the ports are fixed by the controller; give the host only")
    return parts.hostname, dict(parse_qsl(parts.query))


def pose_to_T(pose: ArrayLike) -> F64:
    """(6,) UR pose (x, y, z m; rx, ry, rz axis-angle rad) -> (4, 4)."""
    p = np.asarray(pose, dtype=np.float64).reshape(6)
    return se3.make_T(se3.rotvec_to_R(p[3:]), p[:3])


def T_to_pose(T: ArrayLike) -> F64:
    """(4, 4) -> (6,) UR pose."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])])


class _Worker(Generic[_R_co]):
    """Run one blocking ur_rtde call in a thread with a deadline (the bindings release the GIL)."""

    def __init__(self, fn: Callable[[*_Ts], _R_co], *args: *_Ts) -> None:
        self._out: list[_R_co] = []  # fn's result, once it returned
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(fn, args), daemon=True, name="ur-rtde-call")
        self.thread.start()

    def _run(self, fn: Callable[[*_Ts], _R_co], args: tuple[*_Ts]) -> None:
        try:
            self._out.append(fn(*args))
        except BaseException as e:  # handed to the caller
            self.error = e

    @property
    def result(self) -> _R_co:
        """fn's result (after wait() returned True with no error)."""
        return self._out[0]

    def wait(self, timeout_s: float) -> bool:
        self.thread.join(timeout_s)
        return not self.thread.is_alive()


@dataclass
class _AsyncStatus:
    running: bool
    op_id: int
    raw: int


class URMotion:
    """An asynchronous joint move under way (``drivers.protocols.MotionHandle``).

    q_start, q_target: (6,) rad. ``stopped`` is True when ``URRobot.stop`` cut it short.
    ``duration_s``: controller-clock duration from command to rest, once done.
    """

    linear = False

    def __init__(self, robot: URRobot, q_start: F64, q_target: F64, op_id: int, t0_ctrl: float) -> None:
        self.robot = robot
        self.q_start = q_start
        self.q_target = q_target
        self.op_id = op_id
        self.t0_ctrl = t0_ctrl
        self.t_end_ctrl: float | None = None
        self.stopped = False
        self._finished = False
        self.link_gen = robot._link_gen

    @property
    def duration_s(self) -> float | None:
        return None if self.t_end_ctrl is None else self.t_end_ctrl - self.t0_ctrl

    def progress(self) -> float:
        """Fraction of the path covered, 0..1 (from the reported joints; 1 once arrived)."""
        if self._finished and not self.stopped:
            return 1.0
        d = self.q_target - self.q_start
        d2 = float(d @ d)
        if d2 < 1e-18:
            return 1.0
        q = self.robot.read_joints()
        return float(np.clip((q - self.q_start) @ d / d2, 0.0, 1.0))

    def running(self) -> bool:
        """True while the controller's async move is known to be under way (never raises)."""
        if self._finished:
            return False
        try:
            st = self.robot._async_status()
        except Exception:  # a dying link: not known to be running
            return False
        return st is not None and st.running and st.op_id == self.op_id

    def done(self) -> bool:
        """True once the controller reports the move over. Raises as soon as something ends it
        otherwise (``URRobot.check_motion``: protective stop, link lost, controller not answering,
        program stopped), so a caller polling this learns the cause at once, not at its timeout."""
        if self._finished:
            return True
        r = self.robot
        try:
            r.check_motion(f"during {self._what()}")
            if r._link_gen != self.link_gen:
                self._link_lost()
            st = r._async_status()
        except DriverError:
            self._finish()
            raise
        if st is None:  # the control link went between the check and now: the next poll names it
            return False
        if not st.running or st.op_id != self.op_id:
            self._finish()
            return True
        return False

    def _link_lost(self) -> None:
        """The link was reset while this move ran: what the arm does is no longer followed."""
        r = self.robot
        what = f"during {self._what()} ({r._link_lost}); the move was interrupted"
        if r._link_silent:
            raise DriverTimeoutError(f"UR {r.address}: the controller stopped answering {what}")
        raise ConnectionLostError(f"UR {r.address}: the connection to {r.host} was lost {what}")

    def _finish(self) -> None:
        if not self._finished:
            self._finished = True
            rx = self.robot._rx
            # The end time from the data already there: after a lost link, reading it through
            # read_timestamp() would reconnect (seconds of attempts) before the fault is told.
            try:
                self.t_end_ctrl = float(rx.getTimestamp()) if rx is not None and rx.isConnected() else None
            except Exception:  # a dying link: no end time
                self.t_end_ctrl = None
        if self.robot._motion is self:
            self.robot._motion = None

    def _what(self) -> str:
        return f"the move to {_fmt(self.q_target)}"

    def wait(self, timeout_s: float) -> None:
        """Block until the arm is at rest; ProtectiveStopError, ConnectionLostError, DriverError or
        DriverTimeoutError (the arm is then stopped) naming the cause."""
        r = self.robot
        what = self._what()
        deadline = time.monotonic() + timeout_s
        while not self.done():
            if time.monotonic() > deadline:
                r.stop()
                self._finish()
                raise DriverTimeoutError(
                    f"UR {r.address}: {what} did not finish within {timeout_s:g} s "
                    f"(progress {self.progress():.2f}); the arm was stopped")
            time.sleep(0.004)
        r._raise_if_safety_stop(f"at the end of {what}")


class URLinearMotion(URMotion):
    """An asynchronous linear move (moveL) under way: T_start, T_target (4, 4) T_base_flange.
    ``progress()`` is the fraction of the line covered (of its length, or of its rotation angle
    when the rotation dominates), from the reported TCP pose."""

    linear = True

    def __init__(self, robot: URRobot, T_start: F64, T_target: F64, q_start: F64, op_id: int,
                 t0_ctrl: float) -> None:
        super().__init__(robot, q_start, q_start, op_id, t0_ctrl)
        self.T_start, self.T_target = T_start, T_target

    def _what(self) -> str:
        return f"the linear move to {_fmt(T_to_pose(self.T_target))}"

    def progress(self) -> float:
        if self._finished and not self.stopped:
            return 1.0
        return line_fraction(self.T_start, self.T_target, self.robot.read_flange_pose())


def line_fraction(T0: ArrayLike, T1: ArrayLike, T: ArrayLike) -> float:
    """How far pose T (4, 4) is along the line T0 -> T1, 0..1: the projection of its position on
    the segment, or its rotation angle from T0 over the whole angle when the rotation dominates."""
    T0, T1, T = (np.asarray(x, dtype=np.float64) for x in (T0, T1, T))
    d = T1[:3, 3] - T0[:3, 3]
    length = float(np.linalg.norm(d))
    angle = float(se3.rotation_angle(T0[:3, :3].T @ T1[:3, :3]))
    if max(length, angle) < 1e-12:
        return 1.0
    if length >= angle:
        s = float((T[:3, 3] - T0[:3, 3]) @ d) / length**2
    else:
        s = float(se3.rotation_angle(T0[:3, :3].T @ T[:3, :3])) / angle
    return float(np.clip(s, 0.0, 1.0))


class URRobot:
    """A UR e-Series arm behind ur_rtde. Thread-safe for one caller plus readers."""

    def __init__(self, address: str, config: URConfig | None = None, **options: object) -> None:
        host, query = parse_address(address)
        self.address = address
        self.host = host
        self.config = URConfig.from_options(config, **{**query, **options})
        self._rx: _Receive | None = None
        self._ctrl: _Control | None = None
        self._db: _Dashboard | None = None
        self._motion: URMotion | None = None
        self._cmd_lock = threading.RLock()
        self._db_lock = threading.Lock()
        self._rx_lock = threading.RLock()
        self._pending: _Worker[object] | None = None
        self._rtde: RtdeHost | None = None  # the process holding this robot's ur_rtde objects
        self._link_gen = 0  # increments at every reset of the link (a move started before is void)
        self._link_lost = ""  # why the link was last reset
        self._link_silent = False  # ... because the controller stopped answering
        self._crashed = ""  # why the last ur_rtde process died ("" if it never did)
        self._motion_wanted = False  # enable_motion() was called: a lost control link is re-made
        self._last_ts: float | None = None
        self._last_ts_wall = 0.0
        self._T_flange_tcp = pose_to_T(self.config.tcp_offset)
        self._T_tcp_flange = se3.inv(self._T_flange_tcp)
        self.polyscope_version = ""
        _LIVE_ROBOTS.add(self)

    # ------------------------------------------------------------------ connection

    def connect(self) -> None:
        """Read-only connection: dashboard and RTDE receive. Idempotent."""
        if self._rx is not None and self._db is not None:
            return
        self._connect_dashboard()
        self._reconnect_receive(first=True)

    def _host(self) -> RtdeHost:
        """The live ur_rtde process (started on first use)."""
        if self._rtde is None:
            try:
                self._rtde = RtdeHost(f"ur_rtde process of {self.address}")
            except OSError as e:
                raise DriverError(f"UR {self.address}: cannot start the ur_rtde process: {e}") from e
        return self._rtde

    def _check_host(self) -> None:
        """Raise ConnectionLostError once when the ur_rtde process died (all its objects with it);
        the next call connects anew."""
        h = self._rtde
        if h is None or h.alive:
            return
        why = h.death
        log.error("UR %s: %s", self.address, why)
        self._rtde = None
        had_control = self._ctrl is not None
        self._rx = self._ctrl = self._db = None
        self._pending = None
        if self._motion is not None:
            self._motion._finished = True
            self._motion = None
        self._crashed = why
        h.close()
        raise ConnectionLostError(f"UR {self.address}: the ur_rtde client crashed: {why}"
                                  + ("; the control connection is gone" if had_control else ""))

    def _connect_dashboard(self) -> None:
        try:
            db: _Dashboard = self._host().new("dashboard_client", "DashboardClient", self.host)
        except HostDied as e:
            raise ConnectionLostError(f"UR {self.address}: {e}") from e
        try:
            self._call(db.connect, int(self.config.connect_timeout_s * 1000), what="dashboard connect",
                       timeout_s=self.config.connect_timeout_s + 1.0)
            self.polyscope_version = str(self._call(db.polyscopeVersion, what="PolyscopeVersion"))
        except DriverError as e:
            raise ConnectionLostError(f"UR {self.address}: cannot reach the dashboard server "
                                      f"({self.host}:29999): {e}") from e
        self._db = db
        log.info("UR %s: dashboard connected (%s)", self.address, self.polyscope_version)

    def _reconnect_receive(self, first: bool = False) -> _Receive:
        """(Re)create the receive interface (returned, and kept), bounded attempts. ConnectionLostError naming the address
        when it cannot be made; DriverTimeoutError when the controller accepts the connection but
        sends no data (not answering): that is not retried, a stalled controller stays stalled."""
        with self._rx_lock:
            self._rx = None  # an old one stays in the ur_rtde process until close (never destroyed there)
            attempts = max(1, self.config.reconnect_attempts if not first else 1)
            last: Exception | None = None
            silent = False
            for i in range(attempts):
                if i:
                    time.sleep(self.config.reconnect_delay_s)
                log.info("UR %s: %s the RTDE receive interface (attempt %d of %d)", self.address,
                         "connecting" if first else "reconnecting", i + 1, attempts)
                try:
                    # The constructor connects and waits for the first package (in the ur_rtde process).
                    rx: _Receive = self._host().new("rtde_receive", "RTDEReceiveInterface", self.host, self.config.frequency_hz,
                                          RECEIVE_VARIABLES, False, False, self.config.rt_priority)
                except HostDied:
                    self._check_host()
                    raise
                except RuntimeError as e:
                    last = e
                    continue
                if rx.isConnected():
                    self._rx = rx
                    self._last_ts = None
                    self._last_ts_wall = time.monotonic()
                    return rx
                last = RuntimeError("connected, but no data arrived")
                silent = True
                break
            if silent:
                raise DriverTimeoutError(
                    f"UR {self.address}: the controller is not answering: it accepts RTDE connections on "
                    f"{self.host}:30004 but sends no data")
            raise ConnectionLostError(
                f"UR {self.address}: RTDE connection to {self.host}:30004 "
                f"{'could not be made' if first else 'lost'} ({last}); "
                f"{attempts} attempt{'s' if attempts > 1 else ''} failed") from last

    def _live_rx(self) -> _Receive:
        """The receive interface with fresh data (newer than the last read), reconnecting if needed.

        A link in doubt (the connection closed, or no package for stale_after_s) is never left to
        ur_rtde's own reconnection (its control interface re-uploads its script by itself, and can
        crash doing so): the ur_rtde process is ended and the driver connects anew (bounded
        attempts). A move under way is then void: its handle raises (``_link_lost``)."""
        self._check_host()
        if self._rx is None:
            if self._db is None and not (self._crashed or self._link_lost):
                raise DriverError(f"UR {self.address}: not connected; call connect() first")
            self._reconnect_receive()  # after a crash or a reset: connect anew (the dashboard when needed)
        with self._rx_lock:
            rx = self._rx
            if rx is None:  # reset by another thread since
                raise ConnectionLostError(f"UR {self.address}: the RTDE connection was reset ({self._link_lost or 'closed'})")
            # Fresh = a package newer than the last one seen, or the last one if it arrived within
            # ~2 periods. Otherwise wait for the next package up to stale_after_s.
            recent = 2.5 / self.config.frequency_hz
            why = f"the RTDE connection to {self.host}:30004 closed"
            silent = False
            while rx.isConnected():
                ts = rx.getTimestamp()
                now = time.monotonic()
                if ts != self._last_ts:
                    self._last_ts, self._last_ts_wall = ts, now
                    return rx
                if now - self._last_ts_wall < recent:
                    return rx
                if now - self._last_ts_wall > self.config.stale_after_s:
                    why = f"no RTDE data from {self.host}:30004 for {now - self._last_ts_wall:.2f} s"
                    silent = True
                    break
                time.sleep(0.0005)
            self._reset_link(why, silent)
            try:
                rx = self._reconnect_receive()
            except DriverError as e:
                err = DriverTimeoutError if silent and isinstance(e, DriverTimeoutError) else ConnectionLostError
                cause = "the controller is not answering" if silent else "connection lost"
                # One line, the address once: what failed again, without the parts already said.
                short = str(e).removeprefix(f"UR {self.address}: ").removeprefix(f"{cause}: ")
                short = short.replace(f"RTDE connection to {self.host}:30004 lost ", "")
                short = short.replace(f"(Error: Could not connect to: {self.host} at 30004, verify the IP)", "could not connect")
                raise err(f"UR {self.address}: {cause}: {why}; connecting again failed: {short}") from e
            return rx

    def _reset_link(self, why: str, silent: bool = False) -> None:
        """End the ur_rtde process (every connection of this robot) because its link is in doubt;
        the next call connects anew. silent: the controller stopped answering (else: closed)."""
        log.warning("UR %s: %s; restarting the ur_rtde client", self.address, why)
        old, self._rtde = self._rtde, None
        self._rx = self._ctrl = self._db = None
        self._pending = None
        self._link_lost, self._link_silent = why, silent
        self._link_gen += 1
        if old is not None:
            old.kill()

    def enable_motion(self) -> None:
        """Create the control interface (uploads ur_rtde's control script). Idempotent.

        Refuses (DriverError) when the robot is in local mode, not powered with brakes released
        (unless config.power_on), in a safety stop (ProtectiveStopError) or when the controller's
        TCP offset differs from config.tcp_offset.
        """
        self.connect()
        self._motion_wanted = True
        if self._ctrl is not None and self._ctrl.isConnected() and self._program_running():
            return
        self._raise_if_safety_stop("cannot enable motion")
        rx = self._live_rx()
        mode = rx.getRobotMode()
        if mode != RobotMode.RUNNING:
            if not self.config.power_on:
                raise DriverError(
                    f"UR {self.address}: robot mode is {_name(RobotMode, mode)}, not RUNNING; power it on "
                    "and release the brakes on the pendant, or set power_on=True")
            self.power_on()
        ctrl = self._open_control()
        # The driver turns the TCP pose into the flange pose: the controller must use the TCP we assume.
        offset = np.asarray(self._ctrl_call("getTCPOffset", ctrl.getTCPOffset), dtype=np.float64)
        if offset.shape == (6,) and not np.allclose(offset, self.config.tcp_offset, atol=1e-6):
            raise DriverError(
                f"UR {self.address}: the controller's TCP offset is {_fmt(offset)} but the driver is configured "
                f"for {_fmt(self.config.tcp_offset)}; set the TCP on the pendant or configure tcp_offset")

    def _open_control(self) -> _Control:
        """Create the control interface (kept, and returned)."""
        with self._cmd_lock:
            self._ctrl = None  # an old one stays in the ur_rtde process until close
            try:
                # Connects, uploads the script and waits for it to run (in the ur_rtde process).
                ctrl: _Control = self._host().new("rtde_control", "RTDEControlInterface", self.host, self.config.frequency_hz,
                                        _FLAG_UPLOAD_SCRIPT, 50002, self.config.rt_priority)
            except HostDied:
                self._check_host()
                raise
            except RuntimeError as e:
                raise _classify(e, f"UR {self.address}: cannot enable motion") from e
            if not ctrl.isConnected() or not ctrl.isProgramRunning():
                raise DriverError(f"UR {self.address}: the control script does not run ({self._state_text()})")
            self._ctrl = ctrl
            return ctrl

    def _live_ctrl(self) -> _Control:
        """The control interface, connected with its program running (re-created when needed)."""
        self._check_host()
        if self._ctrl is not None and not self._ctrl.isConnected():
            self._reset_link(f"the control connection to {self.host}:30004 closed")
        if self._ctrl is None and self._motion_wanted and (self._crashed or self._link_lost):
            self._live_rx()  # connects anew (or ConnectionLostError)
            last: Exception | None = None
            for i in range(max(1, self.config.reconnect_attempts)):
                if i:
                    time.sleep(self.config.reconnect_delay_s)
                try:
                    self._open_control()  # after a crash or a reset of ur_rtde: enable motion anew
                    break
                except DriverError as e:
                    last = e
            else:
                raise ConnectionLostError(f"UR {self.address}: control connection lost and not restored ({last})") from last
        if self._ctrl is None:
            raise DriverError(f"UR {self.address}: motion is not enabled (connected read-only); "
                              "call enable_motion() first")
        if self._pending is not None:
            if self._pending.wait(0.0):
                self._pending = None
            else:
                raise DriverError(f"UR {self.address}: a previous command has still not returned")
        if not self._program_running():
            self._raise_if_safety_stop("the control program is not running")
            try:
                ok = self._ctrl_call("reuploadScript", self._ctrl.reuploadScript)
            except DriverError:
                ok = False
            t_end = time.monotonic() + self.config.connect_timeout_s
            while ok and not self._program_running() and time.monotonic() < t_end:
                time.sleep(0.01)
            if not self._program_running():
                raise DriverError(f"UR {self.address}: the control script could not be restarted ({self._state_text()})")
        return self._ctrl

    # ------------------------------------------------------------------ calls with deadlines

    def _call(self, fn: Callable[[*_Ts], _R], *args: *_Ts, what: str, timeout_s: float | None = None) -> _R:
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        w = _Worker(fn, *args)
        if not w.wait(timeout_s):
            raise DriverTimeoutError(f"UR {self.address}: {what} did not return within {timeout_s:g} s")
        if w.error is not None:
            raise _classify(w.error, f"UR {self.address}: {what} failed")
        return w.result

    def _ctrl_call(self, what: str, fn: Callable[[*_Ts], _R], *args: *_Ts, timeout_s: float | None = None) -> _R:
        """A control-interface command; on a missed deadline the program is stopped to abort it."""
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        with self._cmd_lock:
            w = _Worker(fn, *args)
            if w.wait(timeout_s):
                if w.error is not None:
                    raise _classify(w.error, f"UR {self.address}: {what} failed")
                return w.result
            # ur_rtde waits up to 300 s for the controller's "done"; abort the program so it returns.
            self._pending = w
            note = "the program was stopped from the dashboard to abort it"
            try:
                self._dashboard("stop", "stop", timeout_s=3.0)
            except DriverError as e:
                note = f"stopping the program failed too ({e})"
            if w.wait(1.0):
                self._pending = None
            raise DriverTimeoutError(f"UR {self.address}: the controller did not acknowledge {what} within "
                                     f"{timeout_s:g} s (slow or unresponsive controller); {note}")

    def _dashboard(self, name: str, method: str, timeout_s: float = 3.0) -> object:
        if self._db is None and (self._crashed or self._link_lost):
            self._check_host()
            self._connect_dashboard()  # the link was reset: the dashboard client went with it
        if self._db is None:
            raise DriverError(f"UR {self.address}: not connected; call connect() first")
        with self._db_lock:
            if not self._db.isConnected():
                self._call(self._db.connect, int(self.config.connect_timeout_s * 1000), what="dashboard reconnect",
                           timeout_s=self.config.connect_timeout_s + 1.0)
            fn: Callable[[], object] = getattr(self._db, method)  # powerOn, stop, programState, ... (no arguments)
            return self._call(fn, what=f"dashboard {name}", timeout_s=timeout_s)

    # ------------------------------------------------------------------ reading

    def joint_names(self) -> tuple[str, ...]:
        return JOINT_NAMES

    def read_joints(self) -> F64:
        """(6,) actual joint positions, rad."""
        return np.asarray(self._live_rx().getActualQ(), dtype=np.float64)

    def read_joint_velocities(self) -> F64:
        """(6,) actual joint velocities, rad/s."""
        return np.asarray(self._live_rx().getActualQd(), dtype=np.float64)

    def read_tcp_pose(self) -> F64:
        """(6,) the controller's actual TCP pose (x, y, z m; axis-angle rad) in its base frame."""
        return np.asarray(self._live_rx().getActualTCPPose(), dtype=np.float64)

    def read_flange_pose(self) -> F64:
        """(4, 4) T_base_flange from the controller's TCP pose and the configured TCP offset."""
        return pose_to_T(self.read_tcp_pose()) @ self._T_tcp_flange

    def read_timestamp(self) -> float:
        """The controller's clock, s (time since it started)."""
        return float(self._live_rx().getTimestamp())

    def state(self) -> RobotState:
        """The controller's state. ``connected`` only when fresh RTDE data came in; ``moving`` from
        the reported joint speeds and the async move still running."""
        try:
            rx = self._live_rx()
        except DriverError as e:
            return RobotState(connected=False, moving=False, motion_enabled=self._ctrl is not None, detail=str(e))
        bits = SafetyStatusBit(int(rx.getSafetyStatusBits()) & 0x7FF)
        qd = np.asarray(rx.getActualQd())
        m = self._motion
        moving = bool(np.max(np.abs(qd)) > 1e-4) or (m is not None and m.running())
        return RobotState(
            connected=True,
            moving=moving,
            protective_stop=bool(bits & PROTECTIVE_BITS) or int(rx.getSafetyMode()) in PROTECTIVE_STOP_MODES,
            emergency_stop=bool(bits & EMERGENCY_BITS),
            program_running=int(rx.getRuntimeState()) == RuntimeState.PLAYING,
            motion_enabled=self._ctrl is not None,
            detail=self._state_text(),
        )

    def _state_text(self) -> str:
        rx = self._rx
        if rx is None or not rx.isConnected():
            return "no RTDE data"
        return (f"robot_mode {_name(RobotMode, rx.getRobotMode())}, "
                f"safety_mode {_name(SafetyMode, rx.getSafetyMode())}, "
                f"runtime_state {_name(RuntimeState, rx.getRuntimeState())}")

    def _program_running(self) -> bool:
        return int(self._live_rx().getRuntimeState()) == RuntimeState.PLAYING

    def _raise_if_safety_stop(self, context: str) -> None:
        rx = self._live_rx()
        raw = int(rx.getSafetyStatusBits())
        bits = SafetyStatusBit(raw & 0x7FF)
        mode = int(rx.getSafetyMode())
        name = _name(SafetyMode, mode)
        if bits & EMERGENCY_BITS:
            raise ProtectiveStopError(f"UR {self.address}: emergency stop (safety mode {name}, "
                                      f"safety_status_bits 0x{raw:x}) {context}")
        if bits & PROTECTIVE_BITS or mode in PROTECTIVE_STOP_MODES:
            raise ProtectiveStopError(
                f"UR {self.address}: protective stop (safety mode {name}, safety_status_bits 0x{raw:x}) {context}; "
                "inspect the cause, then unlock_protective_stop()")
        if bits & FAULT_BITS or mode in FAULT_MODES:
            raise DriverError(f"UR {self.address}: safety {name} (safety_status_bits 0x{raw:x}) {context}; "
                              "the controller needs a safety restart")

    def check_motion(self, context: str) -> None:
        """Raise as soon as the controller reports what ends a move: a protective or emergency stop
        (ProtectiveStopError with the safety mode), the link lost (ConnectionLostError with the
        address), the controller not answering (DriverTimeoutError), the control program stopped
        (DriverError). Returns when none of these is the case."""
        self._raise_if_safety_stop(context)
        ctrl = self._ctrl
        if ctrl is not None and not ctrl.isConnected():
            self._reset_link(f"the control connection to {self.host}:30004 closed")
            raise ConnectionLostError(f"UR {self.address}: the control connection to {self.host}:30004 was lost "
                                      f"{context}")
        if ctrl is not None and not self._program_running():
            self._raise_if_safety_stop(context)  # a stop the first read just missed is the cause
            raise DriverError(f"UR {self.address}: the control program stopped {context} ({self._state_text()})")

    def realtime_status(self) -> realtime.RealtimeStatus:
        """Whether the SCHED_FIFO priority asked for (``rt_priority``) can be given to ur_rtde's
        receive and control threads (they run in the ur_rtde process, under this user; ur_rtde
        sets it; memory is not locked)."""
        return realtime.probe(self.config.rt_priority, f"UR {self.address} RTDE threads")

    def preflight(self) -> list[str]:
        """What stops the station from taking this arm now (empty: it may be taken): remote control,
        no protective or emergency stop, powered with brakes released (unless power_on), and no
        program running on the controller other than the station's own. Connects read-only
        (nothing is sent that moves or changes the controller)."""
        problems: list[str] = []
        try:
            self.connect()
            rx = self._live_rx()
        except DriverError as e:
            return [str(e)]
        try:
            remote = bool(self._dashboard("is in remote control", "isInRemoteControl"))
        except DriverError as e:
            problems.append(f"UR {self.address}: cannot ask the dashboard whether it is in remote control ({e})")
        else:
            if not remote:
                problems.append(f"UR {self.address}: the robot is in local mode; switch it to remote control on "
                                "the pendant")
        try:
            self._raise_if_safety_stop("now")
        except DriverError as e:
            problems.append(str(e))
        mode = int(rx.getRobotMode())
        if mode != RobotMode.RUNNING and not self.config.power_on:
            problems.append(f"UR {self.address}: robot mode is {_name(RobotMode, mode)}, not RUNNING; power it on and "
                            "release the brakes")
        if int(rx.getRuntimeState()) in (RuntimeState.PLAYING, RuntimeState.PAUSED, RuntimeState.RESUMING,
                                         RuntimeState.PAUSING):
            try:
                state = str(self._dashboard("programState", "programState")).strip()
            except DriverError as e:
                state = f"(programState not available: {e})"
            program = state.split(None, 1)[1] if " " in state else state
            if CONTROL_SCRIPT_NAME not in program:
                problems.append(f"UR {self.address}: another program is running on the controller "
                                f"({_name(RuntimeState, rx.getRuntimeState())}: {state!r}); stop it first")
        return problems

    def _async_status(self) -> _AsyncStatus | None:
        ctrl = self._ctrl
        if ctrl is None or not ctrl.isConnected():
            return None
        st = ctrl.getAsyncOperationProgressEx()
        return _AsyncStatus(bool(st.isAsyncOperationRunning()), int(st.operationId()), int(st.value()))

    # ------------------------------------------------------------------ motion

    def _check_move(self, q: ArrayLike, speed: float, accel: float) -> F64:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise DriverError(f"UR {self.address}: target must be 6 finite joint angles in rad, got {q!r}")
        if np.any(np.abs(q) > JOINT_RANGE_RAD):
            raise DriverError(f"UR {self.address}: target {_fmt(q)} rad is outside the joint range +-2 pi")
        self._check_cap("joint speed", speed, self.config.max_joint_speed, "rad/s")
        self._check_cap("joint acceleration", accel, self.config.max_joint_accel, "rad/s^2")
        return q

    def _check_cap(self, what: str, value: float, cap: float, unit: str) -> None:
        """Refuse a non-positive, non-finite or over-the-cap speed or acceleration before sending."""
        if not (value > 0 and np.isfinite(value)) or value > cap:
            raise DriverError(f"UR {self.address}: {what} {value:g} {unit} refused (cap {cap:g} {unit})")

    def move_joints_async(self, q: ArrayLike, speed: float, accel: float) -> URMotion:
        """Start a joint move (moveJ, asynchronous) to q (6,) rad at speed rad/s, accel rad/s^2."""
        q = self._check_move(q, speed, accel)
        ctrl = self._live_ctrl()
        self._raise_if_safety_stop(f"before the move to {_fmt(q)}")
        q_start = self.read_joints()
        t0 = self.read_timestamp()
        ok = self._ctrl_call("moveJ", ctrl.moveJ, q.tolist(), float(speed), float(accel), True)
        if not ok:
            self._raise_refusal(f"moveJ to {_fmt(q)}")
        st = self._async_status()
        motion = URMotion(self, q_start, q, st.op_id if st else -1, t0)
        if st is None or not st.running:
            motion._finish()  # already there (or a move so short it ended before we looked)
        else:
            self._motion = motion
        return motion

    def move_joints(self, q: ArrayLike, speed: float, accel: float, timeout_s: float) -> None:
        """Blocking joint move; raises unless the arm ends within target_tol_rad of q."""
        m = self.move_joints_async(q, speed, accel)
        m.wait(timeout_s)
        err = float(np.max(np.abs(self.read_joints() - m.q_target)))
        if err > self.config.target_tol_rad and not m.stopped:
            raise DriverError(f"UR {self.address}: the move to {_fmt(m.q_target)} ended {err:.2e} rad short of it "
                              f"({self._state_text()})")

    def _check_linear(self, T_base_flange: ArrayLike, speed: float, accel: float) -> F64:
        T = np.asarray(T_base_flange, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not se3.is_rigid(T):
            raise DriverError(f"UR {self.address}: linear target must be a rigid (4, 4) T_base_flange, got {T!r}")
        self._check_cap("linear speed", speed, self.config.max_linear_speed, "m/s")
        self._check_cap("linear acceleration", accel, self.config.max_linear_accel, "m/s^2")
        return T

    def move_linear_async(self, T_base_flange: ArrayLike, speed: float, accel: float) -> URLinearMotion:
        """Start a linear move (moveL, asynchronous): the TCP on a straight line to the pose that
        puts the flange at T_base_flange (4, 4), at speed m/s and accel m/s^2 (URScript reads them
        as rad/s, rad/s^2 when the rotation dominates). The controller refuses a line that leaves
        its reach or crosses a singularity before moving (DriverError)."""
        T = self._check_linear(T_base_flange, speed, accel)
        pose = T_to_pose(T @ self._T_flange_tcp)  # UR's (x, y, z, rx, ry, rz) of the TCP
        ctrl = self._live_ctrl()
        what = f"moveL to {_fmt(pose)}"
        self._raise_if_safety_stop(f"before the {what}")
        q_start = self.read_joints()
        T_start = self.read_flange_pose()
        t0 = self.read_timestamp()
        ok = self._ctrl_call("moveL", ctrl.moveL, pose.tolist(), float(speed), float(accel), True)
        if not ok:
            self._raise_refusal(what)
        st = self._async_status()
        motion = URLinearMotion(self, T_start, T, q_start, st.op_id if st else -1, t0)
        if st is None or not st.running:
            motion._finish()
        else:
            self._motion = motion
        return motion

    def move_linear(self, T_base_flange: ArrayLike, speed_m_s: float, accel_m_s2: float, timeout_s: float) -> None:
        """Blocking linear move; raises unless the flange ends within target_tol_m / target_tol_rot_rad."""
        m = self.move_linear_async(T_base_flange, speed_m_s, accel_m_s2)
        m.wait(timeout_s)
        if m.stopped:
            return
        T = self.read_flange_pose()
        dp = float(np.linalg.norm(T[:3, 3] - m.T_target[:3, 3]))
        dr = se3.rotation_angle(T[:3, :3].T @ m.T_target[:3, :3])
        if dp > self.config.target_tol_m or dr > self.config.target_tol_rot_rad:
            raise DriverError(f"UR {self.address}: {m._what()} ended {dp:.2e} m / {dr:.2e} rad short of it "
                              f"({self._state_text()})")

    def stop(self) -> None:
        """Decelerate to rest: stopJ at config.stop_decel, or during a linear move stopL at
        config.linear_stop_decel (along the line). A no-op when read-only or not moving."""
        if self._ctrl is None:
            if self._motion_wanted and (self._link_lost or self._crashed):
                # The control link was reset: our program may still be running the move on the
                # controller. Stopping the program halts the arm (the dashboard is independent).
                try:
                    if self._program_running():
                        self._dashboard("stop", "stop", timeout_s=3.0)
                except DriverError as e:
                    log.warning("UR %s: stop through the dashboard failed: %s", self.address, e)
            return
        m = self._motion
        if m is not None:
            m.stopped = True
        try:
            if not self._program_running():
                return  # no control program: nothing of ours is moving the arm
            ctrl = self._live_ctrl()
        except DriverError:
            return  # no connection: nothing of ours can be moving the arm either
        if m is not None and m.linear:
            ok = self._ctrl_call("stopL", ctrl.stopL, float(self.config.linear_stop_decel), False)
            name = "stopL"
        else:
            ok = self._ctrl_call("stopJ", ctrl.stopJ, float(self.config.stop_decel), False)
            name = "stopJ"
        if ok is False:  # ur_rtde 1.6.5 returns None; False means the controller refused it
            self._raise_refusal(name)
        if m is not None:
            m._finish()

    def stop_script(self) -> None:
        """Stop ur_rtde's control program on the controller (motion must be re-enabled after)."""
        if self._ctrl is None:
            return
        self._ctrl_call("stopScript", self._ctrl.stopScript)

    def _raise_refusal(self, what: str) -> None:
        self._raise_if_safety_stop(f"({what} refused)")
        if self._ctrl is not None and not self._ctrl.isConnected():
            raise ConnectionLostError(f"UR {self.address}: connection lost during {what}")
        detail = self._state_text()
        try:
            detail += f", dashboard programState {self._dashboard('programState', 'programState')!r}"
        except DriverError:
            pass
        raise DriverError(f"UR {self.address}: the controller refused {what} ({detail})")

    # ------------------------------------------------------------------ power and recovery

    def power_on(self, timeout_s: float = 30.0) -> None:
        """Power on and release the brakes (dashboard), then wait for robot mode RUNNING."""
        self.connect()
        self._raise_if_safety_stop("cannot power on")
        if int(self._live_rx().getRobotMode()) == RobotMode.RUNNING:
            return
        self._dashboard("power on", "powerOn")
        self._dashboard("brake release", "brakeRelease")
        deadline = time.monotonic() + timeout_s
        while int(self._live_rx().getRobotMode()) != RobotMode.RUNNING:
            if time.monotonic() > deadline:
                raise DriverTimeoutError(f"UR {self.address}: not RUNNING {timeout_s:g} s after power on and brake "
                                         f"release ({self._state_text()})")
            time.sleep(0.02)

    def unlock_protective_stop(self, timeout_s: float = 5.0) -> None:
        """Unlock a protective stop (after inspecting its cause), close the safety popup and wait
        until the controller's RTDE data no longer reports the stop."""
        self._dashboard("unlock protective stop", "unlockProtectiveStop")
        self._dashboard("close safety popup", "closeSafetyPopup")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._raise_if_safety_stop("after unlocking")
                return
            except ProtectiveStopError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.005)

    # ------------------------------------------------------------------ teardown

    def close(self) -> None:
        """Stop the control program (best effort), disconnect everything and end the ur_rtde
        process. Idempotent."""
        rx, ctrl = self._rx, self._ctrl
        try:
            if (ctrl is not None and rx is not None and self._pending is None and rx.isConnected()
                    and ctrl.isConnected() and self._program_running()):
                self.stop_script()
        except DriverError:
            pass
        self._ctrl = self._rx = self._db = None
        self._motion_wanted = False
        self._link_lost = self._crashed = ""
        if self._rtde is not None:
            self._rtde.close()  # disconnects each object (bounded), never runs ur_rtde's destructors
            self._rtde = None
        _LIVE_ROBOTS.discard(self)

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"URRobot({self.address!r}, motion_enabled={self._ctrl is not None})"


_LIVE_ROBOTS: weakref.WeakSet[URRobot] = weakref.WeakSet()
@atexit.register
def _close_live_robots() -> None:
    """A robot left open at exit is closed: its control program stopped, its ur_rtde process ended."""
    for r in list(_LIVE_ROBOTS):
        try:
            r.close()
        except Exception:  # exiting anyway; never turn a clean exit into a traceback
            pass


def _fmt(v: ArrayLike) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in np.asarray(v, dtype=np.float64).ravel()) + "]"


def _classify(e: BaseException, prefix: str) -> DriverError:
    """An exception from ur_rtde -> the station's error for it, message kept."""
    if isinstance(e, HostDied):
        return ConnectionLostError(f"{prefix}: the ur_rtde client crashed: {e}")
    if isinstance(e, DriverError):
        return e
    text = str(e)
    low = text.lower()
    if "remote control" in low:
        return DriverError(f"{prefix}: the robot is in local mode ({text}); switch it to remote control")
    if any(k in low for k in ("connect", "end of file", "broken pipe", "reset by peer", "eof", "read:")):
        return ConnectionLostError(f"{prefix}: {text}")
    if "timeout" in low or "timed out" in low or "canceled" in low or "cancelled" in low:
        # ur_rtde's 2.5 s read deadline closes the socket and the pending read ends "Operation canceled"
        return DriverTimeoutError(f"{prefix}: {text}")
    return DriverError(f"{prefix}: {type(e).__name__}: {text}")


def open_ur(address: str, config: URConfig | None = None, **options: object) -> URRobot:
    """Registry factory: a URRobot for ``ur://HOST`` (not yet connected)."""
    return URRobot(address, config, **options)


register("robot", "ur", open_ur)
