"""Acquisition: plan the views, drive the arm through them, capture, check, record (seed, Step 2).

``acquire(cfg, robot, camera, out)`` and ``resume(folder, robot, camera)`` take any objects that
implement the device Protocols (drivers.protocols), so tests run them on the in-process simulator.

What one run does:
  1. connect the robot read-only and open the camera; read where the arm is;
  2. plan on the NOMINAL URDF with the config's rough board pose and camera mount
     (calib.planning); check every planned target against the joint limits and the workspace box
     (station.safety) - none of that moves anything;
  3. create the dataset and save the plan in dataset.json (extra "plan") BEFORE the first motion;
  4. ask the operator (hardware only; --yes skips), enable motion;
  5. per view: check the path from where the arm is; move with capped speed and acceleration;
     wait until settled (every joint velocity below a threshold for a dwell time); read the
     joints, capture, read them again; check the board is detected (calib.observations.observe)
     - capture once more if not, then skip the view with its reason; save the image and append
     the shot (q as read at capture, image, extras: view index, timestamps, move and settle time,
     temperature) - each line fsync'ed before the arm moves on.
Shot ids are the plan's view indices, so a view can never be recorded twice and ``resume``
simply does the views that have no shot yet.

The plan keeps every view and every move of its tour inside the guard's workspace box
(``plan_acquisition``), so the guard refuses nothing a plan asks for. Views skipped at run time
anyway (no board seen, a refused move) are topped up: the run plans as many replacement views
from where the arm is (``_top_up``, up to TOP_UP_ROUNDS rounds), appends them to the saved plan,
retires the views they replace (dataset extra "topup": resume leaves those alone) and says so.

Stopping: a stop request (Ctrl-C through ``sigint_stops``) stops the arm at once and ends the
run after the current step with ``AcquisitionInterrupted``; a DriverError stops the arm and ends
it with ``AcquisitionFailed``. Either way every recorded line is complete and the run resumes.
What is said about the arm is only what the controller confirmed (``stop_and_wait``): "the arm
is stopped" (exit code 4 for a fault) or "could not confirm the arm stopped ...; check the cell"
(exit code 5). A driver names a fault while the arm moves (MotionHandle.done raises it), so the
cause is known at once, not after a timeout.

Retries: one policy, ``[retries]`` of the config (``Retries``): every device call that is safe to
repeat (connecting; a capture that failed, showed no board or a stale frame; an instrument
query) is tried 1 + N times; the retries spent are recorded in each shot ("retries"), in the run
record and in the summary. A move is never repeated.

Camera health: every capture must be a fresh frame of the arm's current pose: newer than the
last one, and the board pose it shows must have moved since the previous view of this run as the
nominal model says the camera moved (rotation angle and screw pitch of the motion, which do not
depend on the camera mount), within the nominal model's error. A frozen or stale frame, or a
camera that is not on this arm, is caught at the second view, recaptured per the policy, then
the run stops naming the camera.

Times: ``clock`` (now(), sleep(s)) is the robot's time base - a SimClock for a simulator running
faster than life, real time otherwise. Settling, timeouts and the recorded move/settle times use
it; the progress display and the summary use wall time.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import re
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib import se3
from calib.camera import CameraModel
from calib.errors import StationError
from drivers.errors import DriverError, DriverTimeoutError, MoveRefusedError
from drivers.protocols import Camera, Instrument, JsonObject, JsonValue, MotionHandle, Robot, Still
from station.config import RetryConfig, StationConfig, parse_config
from station.errors import ConfigError, DatasetError
from station.exitcodes import ExitCode
from station.fileio import to_jsonable
from station.safety import SafetyError, SafetyGuard, confirm_motion

if TYPE_CHECKING:  # imported where used: rich, the planner and the dataset writer load on demand
    from rich.console import Console
    from rich.progress import Progress

    from calib.observations import Observation
    from calib.planning import Plan, PlannedView
    from station.dataset import DatasetWriter, Shot

F64 = NDArray[np.float64]
T = TypeVar("T")
log = logging.getLogger("station.acquire")
log.addHandler(logging.NullHandler())  # where it goes is the application's choice (station.log)

# The arm must not move more than this (rad, any joint) between the readings around a capture.
CAPTURE_STILL_RAD = 2e-4
# Poll period while waiting for a move or for the arm to settle (clock seconds).
POLL_S = 0.01
# Corners observe() must find for a view to count as "board detected".
MIN_CORNERS = 8
# Camera health: how far the camera motion measured between two views (from the board poses) may
# differ from the nominal model's (the URDF and the controller's joints). The nominal model is
# mm and mrad off the true robot; these bounds carry a margin for that, for PnP noise and for a
# board bumped by a few mm (the calibration's gates judge that, not the camera check).
CAMERA_HEALTH_ROT_TOL_RAD = math.radians(1.0)
CAMERA_HEALTH_POS_TOL_M = 0.010
# Below this rotation between two views the screw axis is ill-defined: compare the translation
# length instead, allowing for the lever arm of the (unknown exactly) mount.
_HEALTH_SCREW_MIN_RAD = math.radians(5.0)
_HEALTH_LEVER_M = 0.3
# How long (wall s) the station keeps trying to see the arm at rest after a fault or a stop.
STOP_CONFIRM_S = 3.0
# Top-up: when views are skipped at run time (capture failures, refusals, a guard refusal), a run
# plans replacement views from where the arm is, up to this many rounds, until the plan's number
# of views is recorded (``acquire(top_up_rounds=...)``; 0: no replacements).
TOP_UP_ROUNDS = 3
# Each round's plan seed: the plan's seed plus this many per round (a run repeats from its seed).
_TOP_UP_SEED_STRIDE = 1_000_003


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class RealClock:
    """Wall time (time.monotonic), for real hardware."""

    time_scale = 1.0

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))


class StopRequest:
    """Set from anywhere (a signal handler, another thread) to end a run at the next safe point."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str = "stop requested") -> None:
        if not self._event.is_set():
            self.reason = reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


# ----------------------------------------------------------------------------------------------
# Results and errors


@dataclass(frozen=True)
class ViewOutcome:
    """What happened to one view in this run. status: "shot" or "skipped"; seconds: wall time."""

    view: int
    status: str
    reason: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class AcquireResult:
    """One run's outcome. planned: views in the plan; shot_views: views with a shot in the
    dataset (all runs, sorted); outcomes: this run's views in order; elapsed_s: wall time;
    interrupted: ended by a stop request; error: the fault that ended it ("" if none);
    retries: device calls repeated by the retry policy, by kind; stop_confirmed: after a fault or
    a stop request, whether the controller confirmed the arm at rest (None: no stop was needed).
    planned: the views to record (the first plan's; a top-up adds replacement views to the plan
    for the skipped ones, not to this count)."""

    folder: Path
    planned: int
    requested: int
    plan_message: str
    shot_views: tuple[int, ...]
    outcomes: tuple[ViewOutcome, ...]
    elapsed_s: float
    interrupted: bool = False
    error: str = ""
    resumed: bool = False
    retries: Mapping[str, int] = field(default_factory=dict)
    stop_confirmed: bool | None = None
    notes: tuple[str, ...] = ()  # what the run said on the way (top-up rounds and their limit)

    @property
    def new_shots(self) -> int:
        return sum(1 for o in self.outcomes if o.status == "shot")

    @property
    def skipped(self) -> tuple[ViewOutcome, ...]:
        return tuple(o for o in self.outcomes if o.status == "skipped")

    @property
    def remaining(self) -> int:
        """Planned views without a shot yet."""
        return self.planned - len(self.shot_views)

    def resume_hint(self) -> str:
        return f"station acquire --resume {self.folder}"


class AcquisitionInterrupted(StationError):
    """The operator stopped the run (Ctrl-C). The dataset is valid; the message says whether the
    arm's stop was confirmed."""

    exit_code = ExitCode.INTERRUPTED

    def __init__(self, message: str, result: AcquireResult) -> None:
        super().__init__(message)
        self.result = result


class AcquisitionFailed(StationError):
    """A device fault ended the run; the dataset is valid. ``exit_code``: FAULT_STOPPED when the
    controller confirmed the arm at rest, FAULT_UNCONFIRMED otherwise (the message says which)."""

    def __init__(self, message: str, result: AcquireResult, stopped: bool = False) -> None:
        super().__init__(message)
        self.result = result
        self.stopped = stopped
        self.exit_code = ExitCode.FAULT_STOPPED if stopped else ExitCode.FAULT_UNCONFIRMED


class PreflightRefused(StationError):
    """An unattended run found the robot not ready to be taken (``Robot.preflight``); nothing moved."""

    exit_code = ExitCode.ATTENTION

    def __init__(self, message: str, problems: list[str]) -> None:
        super().__init__(message)
        self.problems = problems


# ----------------------------------------------------------------------------------------------
# Progress


class ProgressSink(Protocol):
    def start(self, total: int, done: int, planned: int) -> None: ...

    def begin(self, view: int, k: int) -> None: ...

    def end(self, outcome: ViewOutcome) -> None: ...

    def note(self, text: str) -> None: ...

    def close(self) -> None: ...


class NullProgress:
    def start(self, total: int, done: int, planned: int) -> None: ...

    def begin(self, view: int, k: int) -> None: ...

    def end(self, outcome: ViewOutcome) -> None: ...

    def note(self, text: str) -> None: ...

    def close(self) -> None: ...


class CallbackProgress(NullProgress):
    """Progress as calls fn(stage, done, total) (the shape ``station demo`` uses for its bars)."""

    def __init__(self, fn: Callable[[str, int, int], None], stage: str = "simulated acquisition") -> None:
        self.fn = fn
        self.stage = stage
        self.done = 0
        self.total = 0

    def start(self, total: int, done: int, planned: int) -> None:
        self.done, self.total = done, planned
        self.fn(self.stage, self.done, self.total)

    def end(self, outcome: ViewOutcome) -> None:
        self.done += 1
        self.fn(self.stage, self.done, self.total)


class RichProgress:
    """A rich progress bar on stderr: current view, time per view, elapsed and ETA."""

    def __init__(self, console: Console | None = None) -> None:
        from rich.console import Console
        from rich.progress import TaskID

        self.console = console or Console(stderr=True)
        self._p: Progress | None = None
        self._task = TaskID(0)
        self._times: list[float] = []
        self._t0 = 0.0

    def start(self, total: int, done: int, planned: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = p = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[per_view]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
        )
        p.start()
        self._task = p.add_task("acquiring", total=planned, completed=done, per_view="")

    def begin(self, view: int, k: int) -> None:
        self._t0 = time.monotonic()
        if self._p is not None:
            self._p.update(self._task, description=f"view {view} ({k})")

    def end(self, outcome: ViewOutcome) -> None:
        self._times.append(outcome.seconds)
        if self._p is not None:
            per = sum(self._times) / len(self._times)
            self._p.update(self._task, advance=1, per_view=f"{per:.1f} s/view")
            if outcome.status == "skipped":
                self._p.console.print(f"[yellow]view {outcome.view} skipped: {outcome.reason}", soft_wrap=True, highlight=False)

    def note(self, text: str) -> None:
        console = self._p.console if self._p is not None else self.console
        console.print(text, soft_wrap=True, highlight=False)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None


# ----------------------------------------------------------------------------------------------
# Interrupts


class Stoppable(Protocol):
    """What a stop needs of a robot (a Robot, or a stand-in whose acquisition stops its own)."""

    def stop(self) -> None: ...


def _safe_stop(robot: Stoppable) -> None:
    try:
        robot.stop()
    except Exception:  # stopping is best effort; the caller reports the fault that got us here
        pass


@dataclass(frozen=True)
class StopOutcome:
    """What the controller confirmed after a stop. text: the words for the operator."""

    confirmed: bool
    text: str

    def __bool__(self) -> bool:
        return self.confirmed


def stop_and_wait(robot: Robot, clock: Clock | None = None, timeout_s: float = STOP_CONFIRM_S) -> StopOutcome:
    """Stop the arm and confirm from the controller's state that it is at rest: a state read from
    the controller (``connected``) saying it does not move. Keeps sending the stop while the arm is
    seen moving and reading the state while the link is down, up to timeout_s WALL seconds (a
    link that comes back in time still confirms). Never raises. clock: unused (kept for callers)."""
    deadline = time.monotonic() + timeout_s
    why = ""
    last_stop = -math.inf
    while True:
        now = time.monotonic()
        if now - last_stop > 0.2:
            last_stop = now
            try:
                robot.stop()
            except Exception as e:  # a refused or unsendable stop: the state read below decides
                log.warning("stop of %s failed: %s", robot.address, e)
        try:
            st = robot.state()
        except Exception as e:  # a driver whose state() raises: no link either
            st = None
            why = str(e)
        if st is not None:
            if st.connected and not st.moving:
                log.info("robot %s confirmed at rest (%s)", robot.address, st.detail)
                return StopOutcome(True, "the arm is stopped")
            why = "the arm is still moving" if st.connected else (st.detail or "no link")
        if time.monotonic() > deadline:
            break
        time.sleep(0.02)
    log.warning("robot %s: stop not confirmed within %.1f s: %s", robot.address, timeout_s, why)
    if why == "the arm is still moving":
        return StopOutcome(False, f"could not confirm the arm stopped: robot {robot.address} still reports motion "
                                  f"{timeout_s:g} s after the stop; check the cell")
    return StopOutcome(False, f"could not confirm the arm stopped: no link to {robot.address}; check the cell")


class Retries:
    """The run's one retry policy (config ``[retries]``) and what it spent.

    ``attempts(kind)``: 1 + the configured extra attempts of a kind of call that is safe to
    repeat ("connect", "capture", "instrument"); ``spent(kind, what, why)`` records one repetition
    (logged, counted, kept for the shot and the run record); ``call(kind, what, fn)`` runs fn,
    repeating it on DriverError until the attempts are used up (then the last error is raised)."""

    KINDS = ("connect", "capture", "instrument")

    def __init__(self, cfg: RetryConfig, sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg = cfg
        self.sleep = sleep
        self.used: Counter[str] = Counter()
        self.notes: list[str] = []

    def attempts(self, kind: str) -> int:
        return 1 + int(getattr(self.cfg, kind))

    def spent(self, kind: str, what: str, why: str) -> None:
        self.used[kind] += 1
        note = f"{what}: retried after {why}"
        self.notes.append(note)
        log.warning("retry (%s): %s", kind, note)

    def call(self, kind: str, what: str, fn: Callable[[], T], delay_s: float = 0.0) -> T:
        n = self.attempts(kind)
        first: DriverError | None = None
        for i in range(n):
            try:
                return fn()
            except DriverError as e:
                if i == n - 1:
                    if first is not None and str(first) != str(e):  # name what went wrong first, too
                        err = type(e)(f"{first}; the retry failed too: {_unprefixed(str(e), str(first))}")
                        err.exit_code = e.exit_code
                        raise err from e
                    raise
                first = first or e
                self.spent(kind, what, str(e))
                if delay_s > 0:
                    self.sleep(delay_s)
        raise AssertionError("unreachable")


def _unprefixed(text: str, like: str) -> str:
    """text without the device prefix ("instrument /dev/ttyUSB0: ") it shares with like, so a
    message joining two errors of one device names it once."""
    head = like.split(": ", 1)[0] + ": "
    return text[len(head):] if len(head) > 2 and text.startswith(head) else text


@contextlib.contextmanager
def default_sigint() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt again while inside (e.g. around a question to the operator,
    which must be abortable); restores the previous handler after. Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def sigint_stops(robot: Stoppable, stop: StopRequest) -> Iterator[StopRequest]:
    """While inside: the first Ctrl-C (SIGINT) sets ``stop`` and stops the arm at once (from a
    helper thread, so a driver call in progress is not re-entered); a second one raises
    KeyboardInterrupt. Only installs itself on the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set("interrupted (Ctrl-C)")
        threading.Thread(target=_safe_stop, args=(robot,), name="sigint-stop", daemon=True).start()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


# ----------------------------------------------------------------------------------------------
# Helpers


def move_time_estimate(dq_max: float, speed: float, accel: float) -> float:
    """Duration (s) of a synchronised trapezoidal move of the leading joint over dq_max (rad)."""
    d = abs(float(dq_max))
    if d < 1e-12:
        return 0.0
    if d * accel <= speed * speed:
        return 2.0 * math.sqrt(d / accel)
    return d / speed + speed / accel


def connect_devices(
    cfg: StationConfig, robot: Robot, camera: Camera, clock: Clock | None = None, retries: Retries | None = None
) -> CameraModel:
    """Connect the robot read-only and open/configure the camera (retrying per the policy); return
    the camera model (config intrinsics, else the device's factory intrinsics)."""
    retries = retries or Retries(cfg.retries)
    retries.call("connect", f"connect robot {robot.address}", robot.connect, delay_s=0.5)
    retries.call("connect", f"open camera {camera.address}", camera.open, delay_s=0.5)
    s = cfg.camera.settings
    if s.exposure_us is not None or s.iso is not None or s.focus is not None:
        camera.configure(s)
    model = cfg.camera.intrinsics or camera.intrinsics()
    if model is None:
        raise ConfigError(
            f"{cfg.source}: camera {camera.address} stores no factory intrinsics; give them in [camera.intrinsics]"
        )
    return model


def preflight_check(robot: Robot) -> None:
    """Before the first motion of an unattended run: the robot must be ready to be taken
    (``Robot.preflight``); otherwise PreflightRefused, one line, and nothing is touched."""
    check = getattr(robot, "preflight", None)
    problems = list(check()) if check is not None else [f"robot {robot.address}: its driver has no preflight check"]
    if problems:
        log.warning("preflight of %s refused: %s", robot.address, problems)
        more = f" (and {len(problems) - 1} more: see station.log)" if len(problems) > 1 else ""
        raise PreflightRefused(f"refusing to start an unattended run: {problems[0]}{more}; nothing moved", problems)


def realtime_note(cfg: StationConfig, robot: Robot) -> str | None:
    """The plain sentence on the robot link's real-time scheduling when ``[robot] realtime_priority``
    asks for it (None otherwise, or when the driver has no real-time loop)."""
    if cfg.robot.realtime_priority <= 0:
        return None
    status = getattr(robot, "realtime_status", None)
    if status is None:
        return None
    try:
        return str(status().detail)
    except DriverError as e:
        return f"real-time status of {robot.address} not available: {e}"


def plan_acquisition(
    cfg: StationConfig, camera: CameraModel, q_start: F64 | None, joint_limits: tuple[F64, F64] | None = None,
    optimize: str | None = None, pool_size: int | None = None, *, views: int | None = None, seed: int | None = None,
    avoid: Sequence[PlannedView] = (),
) -> Plan:
    """The plan for this config (calib.planning on the nominal URDF, rough board pose and mount),
    within joint_limits (rad) when the robot driver reaches less than the URDF allows, and within
    what the safety guard allows (``SafetyGuard.from_config``: its joint limits, and its workspace
    box for every view and every move of the tour from q_start, sampled as the guard samples it).
    optimize: "d" | "o1" chooses the views from a large feasible pool (pool_size views; default
    ``plan_optimal_views``'s) for the identification; None plans random non-overlapping views.
    views, seed: instead of the config's [plan] values; avoid: planned views the new ones must
    not overlap (random plans only: a top-up's replacements)."""
    from calib.planning import PlanOptions, plan_optimal_views, plan_views

    guard = SafetyGuard.from_config(cfg)
    # The guard's joint range (the URDF's less [robot] joint_margin), within the driver's envelope.
    lo, hi = guard.lower, guard.upper
    if joint_limits is not None:
        lo, hi = np.maximum(lo, joint_limits[0]), np.minimum(hi, joint_limits[1])
    try:
        opts = PlanOptions(
            n_views=cfg.plan.views if views is None else int(views),
            standoff_m=cfg.plan.standoff_m,
            cone_deg=math.degrees(cfg.plan.cone),
            min_corners=cfg.plan.min_corners,
            table_z_m=cfg.plan.table_z_m,
            seed=cfg.plan.seed if seed is None else int(seed),
            order=cfg.plan.order,
            workspace=guard.box,
            path_step_rad=guard.step,
        )
    except ValueError as e:
        raise ConfigError(f"{cfg.source}: [plan] {e}") from e
    if cfg.board.pose is None:  # acquire() estimates it first (estimate_board_pose)
        raise ConfigError(f"{cfg.source}: [board.pose] is needed to plan the views (or let `station acquire` "
                          "estimate it from a first detection)")
    # Eye-to-hand the fixed mount is the camera's place and the tool the board (calib.planning).
    e2h = cfg.camera.eye_to_hand
    if optimize is not None:
        if e2h:
            raise ConfigError(f"{cfg.source}: --optimize plans eye-in-hand views only (this station is eye-to-hand)")
        from calib.design import DesignOptions

        return plan_optimal_views(
            Path(cfg.robot.urdf).read_text(), cfg.robot.base_frame, cfg.robot.flange_frame, cfg.board.pose.T,
            cfg.camera.mount.T, camera, cfg.board.spec, opts, DesignOptions(criterion=optimize, seed=opts.seed),
            pool_size=pool_size, q_start=q_start, joint_limits=(lo, hi),
        )
    return plan_views(
        Path(cfg.robot.urdf).read_text(),
        cfg.robot.base_frame,
        cfg.robot.flange_frame,
        cfg.camera.mount.T if e2h else cfg.board.pose.T,
        cfg.board.pose.T if e2h else cfg.camera.mount.T,
        camera,
        cfg.board.spec,
        opts,
        q_start=q_start,
        joint_limits=(lo, hi),
        mount=cfg.camera.kind,
        avoid=avoid,
    )


def _driver_envelope(robot: Robot, progress: ProgressSink) -> tuple[F64, F64] | None:
    """The joint range the driver can reach this session, when it has one narrower than its limits
    (``joint_envelope()``, e.g. KUKA RSI: start pose + correction limits); None otherwise."""
    envelope = getattr(robot, "joint_envelope", None)
    if envelope is None:
        return None
    lo, hi = envelope()
    progress.note(
        f"planning within the range {robot.address} reaches this session: "
        + ", ".join(f"[{math.degrees(a):.0f}, {math.degrees(b):.0f}]" for a, b in zip(lo, hi, strict=True)) + " deg"
    )
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


def estimate_board_pose(
    cfg: StationConfig, camera: Camera, model: CameraModel, q_start: F64
) -> tuple[StationConfig, JsonObject]:
    """A rough T_base_board from one detection at the start pose, for configs without [board.pose]:
    T_base_board = T_base_flange(q_start, nominal URDF) @ T_flange_camera (rough mount) @ T_camera_board
    (PnP). Eye-to-hand the board's place on the flange instead: T_flange_board =
    inv(T_base_flange(q_start)) @ T_base_camera (rough mount) @ T_camera_board. Good to the mount's
    and the nominal model's errors (mm, degree), enough to plan views.
    Returns the config with the estimate filled in, and a record for dataset.json."""
    from calib.model import KinematicModel
    from calib.observations import Observation, observe
    from calib.se3 import inv
    from station.config import Pose

    still = camera.capture()
    obs = observe(still.image, model, cfg.board.spec, "start pose")
    if not isinstance(obs, Observation):
        raise ConfigError(
            f"{cfg.source}: no [board.pose] given and the board is not usable at the start pose "
            f"({obs.reason}); jog the arm so camera {camera.address} sees the whole board, or give [board.pose]"
        )
    kin = KinematicModel.from_urdf(Path(cfg.robot.urdf).read_text(), cfg.robot.base_frame, cfg.robot.flange_frame)
    if cfg.camera.eye_to_hand:
        T = inv(kin.fk_base_flange(q_start)) @ cfg.camera.mount.T @ inv(obs.T_board_camera)
    else:
        T = kin.fk_base_flange(q_start) @ cfg.camera.mount.T @ inv(obs.T_board_camera)
    pose = Pose.from_T(T)
    new = replace(cfg, board=replace(cfg.board, pose=pose))
    record: JsonObject = {
        ("T_flange_board" if cfg.camera.eye_to_hand else "T_base_board"): T.tolist(),
        "q_start": [float(v) for v in q_start],
        "n_corners": int(obs.n_corners),
        "rms_px": float(obs.rms_px),
    }
    return new, record


def _read_temperature(instrument: Instrument, query: str) -> float:
    reply = instrument.request(query)
    m = re.search(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?", reply)
    if not m:
        raise DriverError(f"instrument {instrument.address}: reply {reply!r} to {query!r} holds no temperature")
    return float(m.group(0))


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


# What a caller adds to the run's record in dataset.json when the run ends (JSON-able values).
RunInfo = Callable[[], Mapping[str, object]]


@dataclass
class _Run:
    """The state one run shares between its steps (writer: the dataset's, plan: the views)."""

    cfg: StationConfig
    robot: Robot
    camera: Camera
    model: CameraModel
    guard: SafetyGuard
    clock: Clock
    stop: StopRequest
    progress: ProgressSink
    instrument: Instrument | None
    writer: DatasetWriter
    plan: Plan
    retries: Retries
    run_info: RunInfo | None = None
    device: str = "robot"  # which device the current step talks to (for error messages)
    outcomes: list[ViewOutcome] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    # The last accepted view of this run: (view, q rad, T_board_camera, still timestamp), for the
    # camera health check of the next one.
    last_view: tuple[int, F64, F64, float] | None = None
    # Top-up: views to record (the first plan's count), the plan views replaced (not to be done
    # again, also on resume), rounds this run may still plan, the driver's joint envelope.
    target: int = 0
    retired: set[int] = field(default_factory=set)
    top_up_rounds: int = TOP_UP_ROUNDS
    joint_limits: tuple[F64, F64] | None = None
    notes: list[str] = field(default_factory=list)


class _Skip(Exception):
    """This view cannot be done; the run goes on."""


class _Stopped(Exception):
    """A stop was requested."""


# ----------------------------------------------------------------------------------------------
# Public entry points


def acquire(
    cfg: StationConfig,
    robot: Robot,
    camera: Camera,
    out: str | Path,
    *,
    instrument: Instrument | None = None,
    clock: Clock | None = None,
    yes: bool = False,
    prompt: Callable[[str], bool] | None = None,
    simulated: bool | None = None,
    progress: ProgressSink | None = None,
    stop: StopRequest | None = None,
    extra: Mapping[str, object] | None = None,
    optimize: str | None = None,
    preflight: bool = False,
    run_info: RunInfo | None = None,
    top_up_rounds: int = TOP_UP_ROUNDS,
) -> AcquireResult:
    """Plan and acquire a new dataset in ``out`` (see the module docstring).
    optimize: "d" | "o1" to choose the views for the identification (``plan_acquisition``).
    top_up_rounds: how many times views skipped at run time may be replaced by newly planned
    ones (random views, planned from where the arm is; ``_top_up``); 0: never.

    The devices are given unconnected; acquire connects them (the caller closes them).
    simulated: skip the operator's confirmation (default: the robot address is sim://);
    prompt: asks the operator (None: no terminal, so --yes is required on hardware);
    extra: more top-level dataset.json keys (e.g. how to rebuild a simulated station);
    preflight: an unattended run: check the robot may be taken (``Robot.preflight``) before
    anything else is done with it; run_info: called when the run ends, its items go into the
    run's record in dataset.json (e.g. which simulated faults fired).
    Raises PreflightRefused / SafetyError / ConfigError before anything moves,
    AcquisitionInterrupted after a stop request, AcquisitionFailed after a device fault.
    """
    from station.dataset import RobotInfo, create_dataset

    clock = clock or RealClock()
    stop = stop or StopRequest()
    progress = progress or NullProgress()
    out = Path(out)
    if (out / "dataset.json").exists() or (out / "shots.jsonl").exists():
        raise DatasetError(f"{out}: already holds a dataset; continue it with `station acquire --resume {out}` or choose another --out")
    guard = SafetyGuard.from_config(cfg)
    retries = Retries(cfg.retries)
    if preflight:
        preflight_check(robot)
    model = connect_devices(cfg, robot, camera, clock, retries)
    note = realtime_note(cfg, robot)
    if note:
        progress.note(note)
        log.info("%s", note)
    q_start = np.asarray(robot.read_joints(), dtype=np.float64)
    if q_start.shape != guard.lower.shape:
        raise DriverError(
            f"robot {robot.address}: reports {q_start.size} joints but {cfg.robot.urdf} has {guard.lower.size} "
            f"between {cfg.robot.base_frame} and {cfg.robot.flange_frame}"
        )
    _check_start(guard, q_start, robot)

    board_estimate: JsonObject | None = None
    if cfg.board.pose is None:
        cfg, board_estimate = estimate_board_pose(cfg, camera, model, q_start)
        assert cfg.board.pose is not None  # filled in by the estimate
        progress.note(
            ("board pose on the flange" if cfg.camera.eye_to_hand else "board pose")
            + " estimated from a first detection at the start pose: xyz "
            + " ".join(f"{v:.4f}" for v in cfg.board.pose.xyz_m) + " m"
        )
        if cfg.camera.eye_to_hand:  # the guard checks the board's place on the flange too
            guard = SafetyGuard.from_config(cfg)
    envelope = _driver_envelope(robot, progress)
    plan = plan_acquisition(cfg, model, q_start, envelope, optimize=optimize)
    if not plan.views:
        raise StationError(f"{cfg.source}: no view can be planned: {plan.message}")
    progress.note(f"plan: {plan.message} (tour {plan.tour_time_s:.1f} s at the URDF speed limits)")
    unsafe: dict[int, str] = {}
    for i, v in enumerate(plan.views):
        try:
            guard.check_move(None, v.q, f"view {i}")
        except SafetyError as e:
            unsafe[i] = str(e)
    if len(unsafe) == len(plan.views):
        first = next(iter(unsafe.values()))
        raise SafetyError(f"{cfg.source}: none of the {len(plan.views)} planned views passes the safety checks; "
                          f"nothing moved. First: {first}")

    info = RobotInfo(Path(Path(cfg.robot.urdf).name), cfg.robot.base_frame, cfg.robot.flange_frame, tuple(guard.joint_names))
    meta: dict[str, object] = {
        "plan": plan.to_dict(),
        "station_config": cfg.to_dict(),
        "acquisition": {"runs": []},
        "skipped": {},
    }
    if board_estimate is not None:
        meta["board_pose_estimate"] = board_estimate
    meta.update(dict(extra or {}))
    todo = [i for i in range(len(plan.views)) if i not in unsafe]
    sim = cfg.simulated if simulated is None else simulated
    desc = (
        f"the robot {robot.address} is about to move through {len(todo)} views at up to "
        f"{math.degrees(guard.speed_cap):.0f} deg/s"
    )
    confirm_motion(desc, simulated=sim, yes=yes, prompt=prompt)
    if stop.is_set():  # Ctrl-C while planning or at the question: leave nothing behind
        nothing = AcquireResult(out, len(plan.views), int(plan.requested), str(plan.message), (), (), 0.0, interrupted=True)
        raise AcquisitionInterrupted("interrupted before the first motion: nothing moved, no dataset written", nothing)
    writer = create_dataset(out, info, model, cfg.board.spec, meta, urdf_source=cfg.robot.urdf, mount=cfg.camera.kind)
    try:
        run = _Run(cfg, robot, camera, model, guard, clock, stop, progress, instrument, writer, plan, retries, run_info,
                   target=len(plan.views), top_up_rounds=int(top_up_rounds), joint_limits=envelope)
        for i, reason in unsafe.items():
            run.outcomes.append(ViewOutcome(i, "skipped", reason))
            run.skipped[str(i)] = reason
        return _execute(run, todo, resumed=False)
    finally:
        writer.close()


def resume(
    folder: str | Path,
    robot: Robot,
    camera: Camera,
    *,
    cfg: StationConfig | None = None,
    instrument: Instrument | None = None,
    clock: Clock | None = None,
    yes: bool = False,
    prompt: Callable[[str], bool] | None = None,
    simulated: bool | None = None,
    progress: ProgressSink | None = None,
    stop: StopRequest | None = None,
    preflight: bool = False,
    run_info: RunInfo | None = None,
    top_up_rounds: int = TOP_UP_ROUNDS,
) -> AcquireResult:
    """Continue an acquisition from the plan saved in its dataset: the views that have no shot yet
    and were not replaced by a top-up (dataset extra "topup") are done, in plan order; then, when
    fewer than the plan's views are recorded, the run tops up like ``acquire``. cfg: default the
    config saved in the dataset (its URDF: the dataset's copy); preflight, run_info,
    top_up_rounds: as for ``acquire``."""
    from calib.planning import Plan

    folder = Path(folder)
    clock = clock or RealClock()
    stop = stop or StopRequest()
    progress = progress or NullProgress()
    cfg = cfg or saved_config(folder)
    writer = _open_writer(folder)
    try:
        try:
            saved = writer.extra.get("plan")
            if not isinstance(saved, dict):
                raise KeyError("plan")
            plan = Plan.from_dict(saved)
        except (KeyError, StationError) as e:
            raise DatasetError(f"{folder / 'dataset.json'}: no valid saved plan (was it made by `station acquire`?): {e}") from e
        cfg = replace(cfg, robot=replace(cfg.robot, urdf=(folder / writer.robot.urdf).resolve()))
        guard = SafetyGuard.from_config(cfg)
        ds = writer.dataset(check_images=False)
        done = sorted({_view_of(s) for s in ds.shots})
        retries = Retries(cfg.retries)
        if preflight:
            preflight_check(robot)
        model = connect_devices(cfg, robot, camera, clock, retries)
        note = realtime_note(cfg, robot)
        if note:
            progress.note(note)
            log.info("%s", note)
        if ds.camera is not None and (
            (ds.camera.width, ds.camera.height) != (model.width, model.height) or not np.allclose(ds.camera.K, model.K, atol=1e-6)
        ):
            raise DatasetError(
                f"{folder / 'dataset.json'}: camera {camera.address} intrinsics differ from the dataset's; "
                "resume with the same camera"
            )
        q_now = np.asarray(robot.read_joints(), dtype=np.float64)
        if q_now.shape != guard.lower.shape:
            raise DriverError(f"robot {robot.address}: reports {q_now.size} joints, the dataset's robot has {guard.lower.size}")
        _check_start(guard, q_now, robot)
        topup = _record(writer.extra, "topup")
        envelope = getattr(robot, "joint_envelope", None)
        limits = None if envelope is None else envelope()
        run = _Run(cfg, robot, camera, model, guard, clock, stop, progress, instrument, writer, plan, retries, run_info,
                   target=_int(topup.get("target", len(plan.views))),
                   retired={_int(i) for i in _items(topup.get("retired"))},
                   top_up_rounds=int(top_up_rounds),
                   joint_limits=None if limits is None else (np.asarray(limits[0], dtype=np.float64),
                                                             np.asarray(limits[1], dtype=np.float64)))
        run.skipped = {}
        todo = [i for i in range(len(plan.views)) if i not in set(done) and i not in run.retired]
        progress.note(f"resuming {folder}: {len(done)} of {len(plan.views)} planned views recorded, {len(todo)} to do")
        for i in list(todo):
            try:
                guard.check_move(None, plan.views[i].q, f"view {i}")
            except SafetyError as e:
                run.outcomes.append(ViewOutcome(i, "skipped", str(e)))
                run.skipped[str(i)] = str(e)
                todo.remove(i)
        if todo:
            sim = cfg.simulated if simulated is None else simulated
            desc = f"the robot {robot.address} is about to move through the {len(todo)} remaining views"
            confirm_motion(desc, simulated=sim, yes=yes, prompt=prompt)
        return _execute(run, todo, resumed=True)
    finally:
        writer.close()


def saved_config(folder: str | Path) -> StationConfig:
    """The station config saved in a dataset by ``acquire`` (extra "station_config")."""
    from station.dataset import load_dataset

    folder = Path(folder)
    ds = load_dataset(folder, check_images=False)
    d = ds.extra.get("station_config")
    if not isinstance(d, Mapping):
        raise DatasetError(f"{folder / 'dataset.json'}: no saved station_config (was it made by `station acquire`?)")
    plain: JsonObject = to_jsonable(d)  # plain dicts and lists (the loaded extra is read-only)
    robot = plain.get("robot")
    if not isinstance(robot, dict):
        raise KeyError("robot")
    robot["urdf"] = str(ds.urdf_path.resolve())
    return parse_config(plain, source=f"{folder / 'dataset.json'} [station_config]", base_dir=folder)


def _check_start(guard: SafetyGuard, q: F64, robot: Robot) -> None:
    """The arm must start inside its limits and the box: every path is checked from there."""
    what = f"the arm's current position (robot {robot.address})"
    try:
        guard.check_limits(q, what)
        guard.check_pose(q, what)
    except SafetyError as e:
        raise SafetyError(f"{e}; jog the arm inside first (station robot move); nothing moved") from e


def _open_writer(folder: Path) -> DatasetWriter:
    from station.dataset import open_for_append

    return open_for_append(folder)


def _view_of(shot: Shot) -> int:
    return _int(shot.extra.get("view", shot.id))


def _int(v: JsonValue) -> int:
    """int(v) of a number the dataset recorded (TypeError / ValueError as int() raises them)."""
    if isinstance(v, (int, float, str)):
        return int(v)
    raise TypeError(f"{v!r} is not an integer")


def _record(extra: Mapping[str, JsonValue], key: str) -> JsonObject:
    """A copy of the object dataset.json keeps under key ({} when there is none yet)."""
    v = extra.get(key)
    return dict(v) if isinstance(v, dict) else {}


def _items(v: JsonValue) -> list[JsonValue]:
    """The items of a recorded list ([] when there is none)."""
    return list(v) if isinstance(v, list) else []


# ----------------------------------------------------------------------------------------------
# The loop


def _execute(run: _Run, todo: list[int], resumed: bool) -> AcquireResult:
    t_start = time.monotonic()
    planned = len(run.plan.views)
    run_record: dict[str, object] = {"started": _now_iso(), "resumed": resumed, "todo": len(todo)}
    status = "complete"
    error = ""
    interrupted = False
    stopped: StopOutcome | None = None
    run.progress.start(len(todo), planned - len(todo), planned)
    try:
        if run.skipped:
            run.writer.update_extra("skipped", {**_record(run.writer.extra, "skipped"), **run.skipped})
        if todo:
            run.device = "robot"
            run.robot.enable_motion()
        _run_views(run, todo)
        _top_up(run, enabled=bool(todo))
    except (_Stopped, KeyboardInterrupt):
        interrupted = True
        status = "interrupted"
        stopped = stop_and_wait(run.robot)
    except DriverError as e:
        status = "failed"
        error = _device_message(run, e)
        log.error("acquisition fault: %s", error)
        stopped = stop_and_wait(run.robot)
    except BaseException:
        _safe_stop(run.robot)
        raise
    finally:
        run.progress.close()
    elapsed = time.monotonic() - t_start
    ds = run.writer.dataset(check_images=False)
    shot_views = tuple(sorted({_view_of(s) for s in ds.shots}))
    result = AcquireResult(
        folder=run.writer.folder,
        planned=run.target or planned,
        requested=int(run.plan.requested),
        plan_message=str(run.plan.message),
        shot_views=shot_views,
        outcomes=tuple(run.outcomes),
        elapsed_s=elapsed,
        interrupted=interrupted,
        error=error,
        resumed=resumed,
        retries=dict(run.retries.used),
        stop_confirmed=None if stopped is None else stopped.confirmed,
        notes=tuple(run.notes),
    )
    run_record.update(
        {
            "ended": _now_iso(),
            "status": status,
            "shots": result.new_shots,
            "skipped": {str(o.view): o.reason for o in result.skipped},
            "elapsed_s": round(elapsed, 3),
            "retries": dict(run.retries.used),
            **({"retry_notes": list(run.retries.notes)} if run.retries.notes else {}),
            **({"notes": list(run.notes)} if run.notes else {}),
            **({"error": error} if error else {}),
            **({"stop_confirmed": stopped.confirmed, "stop": stopped.text} if stopped is not None else {}),
        }
    )
    if run.run_info is not None:
        with contextlib.suppress(Exception):  # extra facts for the record must never mask the outcome
            run_record.update(dict(run.run_info()))
    before = _record(run.writer.extra, "acquisition")
    acq: dict[str, object] = {**before, "runs": [*_items(before.get("runs")), run_record]}
    with contextlib.suppress(StationError, OSError):
        run.writer.update_extra("acquisition", to_jsonable(acq))
    where = f"{result.folder}: {len(shot_views)} of {result.planned} views recorded"
    if interrupted:
        assert stopped is not None
        raise AcquisitionInterrupted(f"interrupted: {stopped.text}; {where}; resume with: {result.resume_hint()}", result)
    if status == "failed":
        assert stopped is not None
        raise AcquisitionFailed(f"{error}; {stopped.text}; {where}; resume with: {result.resume_hint()}", result,
                                stopped=stopped.confirmed)
    return result


def _run_views(run: _Run, todo: list[int]) -> None:
    """Do the views of todo in order (``_do_view``), recording each outcome."""
    for k, view in enumerate(todo):
        if run.stop.is_set():
            raise _Stopped()
        run.progress.begin(view, k + 1)
        t0 = time.monotonic()
        try:
            _do_view(run, view)
        except _Skip as s:
            o = ViewOutcome(view, "skipped", str(s), time.monotonic() - t0)
            run.skipped[str(view)] = str(s)
            run.writer.update_extra("skipped", {**_record(run.writer.extra, "skipped"), str(view): str(s)})
        else:
            o = ViewOutcome(view, "shot", "", time.monotonic() - t0)
            if str(view) in _record(run.writer.extra, "skipped"):
                left = {kk: vv for kk, vv in _record(run.writer.extra, "skipped").items() if kk != str(view)}
                run.writer.update_extra("skipped", left)
        run.outcomes.append(o)
        run.progress.end(o)


def _note(run: _Run, text: str) -> None:
    run.notes.append(text)
    run.progress.note(text)
    log.info("%s", text)


def _top_up(run: _Run, enabled: bool = True) -> None:
    """Replace the views skipped at run time until run.target views are recorded: plan the missing
    number from where the arm is (random views, ``plan_acquisition`` with a seed derived from the
    plan's, not overlapping the recorded ones), append them to the plan (saved in dataset.json
    before they are done, so resume knows them), retire the skipped views they replace (dataset
    extra "topup"), do them; at most run.top_up_rounds rounds, then say how far it got."""
    from dataclasses import replace as dc_replace

    if not enabled or run.top_up_rounds <= 0:
        return
    rounds_done = 0
    while True:
        shots = {_view_of(s) for s in run.writer.dataset(check_images=False).shots}
        need = run.target - len(shots)
        if need <= 0:
            return
        if rounds_done >= run.top_up_rounds:
            _note(run, f"topping up stopped after {rounds_done} round(s) (the limit): {len(shots)} of {run.target} "
                       "views recorded")
            return
        _check_stop(run)
        replaced = sorted(i for i in range(len(run.plan.views)) if i not in shots and i not in run.retired)
        topup = _record(run.writer.extra, "topup")
        rounds = _items(topup.get("rounds"))
        base_seed = int(run.plan.options.seed) if run.plan.options is not None else int(run.cfg.plan.seed)
        seed = (base_seed + _TOP_UP_SEED_STRIDE * (len(rounds) + 1)) % (2**31)
        run.device = "robot"
        q_now = np.asarray(run.robot.read_joints(), dtype=np.float64)
        recorded = [run.plan.views[i] for i in sorted(shots) if i < len(run.plan.views)]
        try:
            new = plan_acquisition(run.cfg, run.model, q_now, run.joint_limits, views=need, seed=seed, avoid=recorded)
        except (StationError, OSError, ValueError) as e:
            _note(run, f"topping up: no replacement views could be planned ({e}); {len(shots)} of {run.target} "
                       "views recorded")
            return
        rounds_done += 1
        if not new.views:
            _note(run, f"topping up: no replacement view can be planned ({new.message}); {len(shots)} of "
                       f"{run.target} views recorded")
            return
        first = len(run.plan.views)
        run.plan = dc_replace(run.plan, views=tuple(run.plan.views) + tuple(new.views))
        run.retired |= set(replaced)
        rounds.append({"seed": seed, "replaces": [*replaced], "views": [first, first + len(new.views) - 1],
                       "message": str(new.message), "at": _now_iso()})
        run.device = "dataset"
        # The plan first: a run killed from here on resumes with the new views known.
        run.writer.update_extra("plan", to_jsonable(run.plan.to_dict()))
        run.writer.update_extra("topup", to_jsonable({"target": run.target, "retired": sorted(run.retired),
                                                      "rounds": rounds}))
        _note(run, f"topping up (round {rounds_done} of at most {run.top_up_rounds}): {len(shots)} of {run.target} "
                   f"views recorded, {len(replaced)} skipped; {len(new.views)} replacement view(s) planned as views "
                   f"{first}..{first + len(new.views) - 1} (seed {seed})")
        _run_views(run, list(range(first, first + len(new.views))))


def _device_message(run: _Run, e: DriverError) -> str:
    """The fault's message with its device named once (drivers name it by address or port)."""
    msg = str(e)
    dev = {"robot": run.robot, "camera": run.camera, "instrument": run.instrument}.get(run.device)
    if dev is None:
        return msg
    names = [str(n) for n in (getattr(dev, "address", None), getattr(dev, "port", None)) if n]
    inner = getattr(dev, "instrument", None)  # a facade (LabInstrument) names its port
    if inner is not None:
        names += [str(n) for n in (getattr(inner, "address", None), getattr(inner, "port", None)) if n]
    if names and not any(n in msg for n in names):
        msg = f"{run.device} {names[0]}: {msg}"
    return msg


def _check_stop(run: _Run) -> None:
    if run.stop.is_set():
        _safe_stop(run.robot)
        raise _Stopped()


def _screw(T: F64) -> tuple[float, float, float]:
    """(rotation angle rad, translation along the rotation axis m, translation length m) of a rigid
    motion (4, 4): the angle and the pitch do not change when the motion is seen from another
    frame (conjugation), so a flange motion and the camera motion it causes share them."""
    w = se3.R_to_rotvec(T[:3, :3])
    th = float(np.linalg.norm(w))
    t = T[:3, 3]
    d = float(t @ (w / th)) if th > 1e-9 else 0.0
    return th, d, float(np.linalg.norm(t))


def camera_motion_mismatch(
    fk: Callable[[F64], F64], q_a: F64, T_board_camera_a: F64, q_b: F64, T_board_camera_b: F64,
    eye_to_hand: bool = False,
) -> str | None:
    """None when the camera motion the board poses show between two views (T_board_camera (4, 4)
    at joints q_a, q_b, rad) is the one the nominal model (fk: (n,) -> (4, 4) T_base_flange) gives
    for the flange, within CAMERA_HEALTH_*_TOL; else what differs, in words. eye_to_hand: the
    board is what moves with the flange; its motion as the fixed camera sees it is compared."""
    A = se3.inv(fk(q_a)) @ fk(q_b)  # the flange's motion, as the nominal model has it
    if eye_to_hand:  # T_camera_board = T_camera_base T_base_flange T_flange_board: conjugate to A
        B = T_board_camera_a @ se3.inv(T_board_camera_b)
    else:
        B = se3.inv(T_board_camera_a) @ T_board_camera_b  # the camera's, as the images have it
    th_a, d_a, n_a = _screw(A)
    th_b, d_b, n_b = _screw(B)
    moved = "board" if eye_to_hand else "camera"
    what = (f"the nominal model moved the {moved} by {math.degrees(th_a):.1f} deg / {n_a * 1000:.0f} mm, the images "
            f"show {math.degrees(th_b):.1f} deg / {n_b * 1000:.0f} mm")
    if abs(th_a - th_b) > CAMERA_HEALTH_ROT_TOL_RAD:
        return what
    if min(th_a, th_b) >= _HEALTH_SCREW_MIN_RAD:
        if abs(d_a - d_b) > CAMERA_HEALTH_POS_TOL_M:
            return what + f" (pitch {d_a * 1000:.0f} mm against {d_b * 1000:.0f} mm)"
    elif abs(n_a - n_b) > CAMERA_HEALTH_POS_TOL_M + max(th_a, th_b) * _HEALTH_LEVER_M:
        return what
    return None


def _wait_move(run: _Run, handle: MotionHandle, view: int, timeout: float) -> None:
    """Follow a move until it ends: the driver names a fault as soon as it sees one (done() raises),
    a stop request stops the arm, and the move may not outlast timeout (clock seconds)."""
    clock, robot = run.clock, run.robot
    t0 = clock.now()
    while not handle.done():
        _check_stop(run)
        if clock.now() - t0 > timeout:
            _safe_stop(robot)
            raise DriverTimeoutError(f"robot {robot.address}: move to view {view} did not finish within {timeout:.1f} s "
                                     "(no fault reported by the controller)")
        clock.sleep(POLL_S)
    _check_stop(run)
    handle.wait(max(1.0, timeout))


def _capture(run: _Run, view: int) -> tuple[Observation, Still, F64, float, float, int, list[str]]:
    """Capture until a fresh frame of the current pose shows the board (1 + retries.capture
    attempts): (observation, still, q at capture, t_capture, joint change, attempt, reasons).
    Raises _Skip when the board is not seen, DriverError when the camera fails or its frames do
    not follow the arm (a stale frame, a camera not on this arm) to the last attempt."""
    from calib.observations import Observation, observe

    cfg, robot, clock = run.cfg, run.robot, run.clock
    reasons: list[str] = []
    attempts = run.retries.attempts("capture")
    cam = f"camera {run.camera.address}"
    for attempt in range(1, attempts + 1):
        last = attempt == attempts
        _check_stop(run)
        if attempt > 1:
            run.retries.spent("capture", f"view {view}", reasons[-1])
        run.device = "robot"
        q_before = np.asarray(robot.read_joints(), dtype=np.float64)
        t_capture = clock.now()
        run.device = "camera"
        try:
            still: Still = run.camera.capture()
        except DriverError as e:
            if last:
                raise
            reasons.append(f"capture failed ({e})")
            continue
        run.device = "robot"
        q_after = np.asarray(robot.read_joints(), dtype=np.float64)
        moved = float(np.max(np.abs(q_after - q_before)))
        if moved > CAPTURE_STILL_RAD:
            reasons.append(f"the arm moved {math.degrees(moved):.3f} deg during the capture")
            continue
        prev = run.last_view
        if prev is not None and float(still.timestamp_s) <= prev[3]:
            stale = f"it returned a frame no newer than view {prev[0]}'s (a frozen or stale frame)"
            if last:
                run.device = "camera"
                raise DriverError(f"{cam}: {stale}; stopped after {attempts} capture(s)")
            reasons.append(stale)
            continue
        obs = observe(still.image, run.model, cfg.board.spec, str(view), min_corners=MIN_CORNERS)
        if not isinstance(obs, Observation):
            reasons.append(obs.reason)
            continue
        if prev is not None:
            why = camera_motion_mismatch(run.guard.fk_flange, prev[1], prev[2], q_before, obs.T_board_camera,
                                         eye_to_hand=run.cfg.camera.eye_to_hand)
            if why is not None:
                stale = (f"its frame does not follow the arm from view {prev[0]} to view {view}: {why} (a frozen or "
                         "stale frame, or a camera not on this arm)")
                if last:
                    run.device = "camera"
                    raise DriverError(f"{cam}: {stale}; stopped after {attempts} capture(s)")
                reasons.append(stale)
                continue
        return obs, still, q_before, t_capture, moved, attempt, reasons
    tried = "capture" if attempts == 1 else f"{attempts} captures"
    raise _Skip(f"board not detected after {tried}: {reasons[-1]}")


def _do_view(run: _Run, view: int) -> JsonObject:
    """Move to one view, settle, capture (per the retry policy), record. Raises _Skip for a view
    that cannot be done, _Stopped on a stop request, DriverError on a device fault."""
    cfg, robot, clock = run.cfg, run.robot, run.clock
    target = np.asarray(run.plan.views[view].q, dtype=np.float64)
    used_before = Counter(run.retries.used)

    # 1. The path from where the arm is, checked before anything is sent.
    run.device = "robot"
    q_now = np.asarray(robot.read_joints(), dtype=np.float64)
    try:
        run.guard.check_move(q_now, target, f"view {view}")
    except SafetyError as e:
        raise _Skip(f"unsafe: {e}") from e
    speed, accel = run.guard.caps()

    # 2. Move, watching for a fault and a stop request.
    t_move0 = clock.now()
    expected = move_time_estimate(float(np.max(np.abs(target - q_now))), speed, accel)
    timeout = 2.0 * expected + 5.0
    try:
        handle = robot.move_joints_async(target, speed, accel)
    except MoveRefusedError as e:  # refused before anything moved: skip this view, go on
        raise _Skip(f"refused by the robot: {e}") from e
    _wait_move(run, handle, view, timeout)
    move_s = clock.now() - t_move0

    # 3. Settle: every joint slower than the threshold for the dwell time.
    s = cfg.settle
    t_settle0 = clock.now()
    calm_since: float | None = None
    peak = 0.0
    while True:
        _check_stop(run)
        v = float(np.max(np.abs(robot.read_joint_velocities())))
        t = clock.now()
        if v < s.velocity_threshold:
            calm_since = t if calm_since is None else calm_since
            if t - calm_since >= s.dwell_s:
                break
        else:
            calm_since = None
            peak = max(peak, v)
        if t - t_settle0 > s.timeout_s:
            raise _Skip(
                f"did not settle within {s.timeout_s:.1f} s (joint speed {math.degrees(v):.3f} deg/s, "
                f"threshold {math.degrees(s.velocity_threshold):.3f} deg/s)"
            )
        clock.sleep(POLL_S)
    settle_s = clock.now() - t_settle0

    # 4. Capture a fresh frame of this pose showing the board, the arm still throughout.
    obs, still, q_before, t_capture, moved, attempt, reasons = _capture(run, view)

    # 5. Record: image first, then the line (fsync'ed); then move on.
    temperature = None
    if run.instrument is not None and cfg.instrument is not None:
        run.device = "instrument"
        inst, query = run.instrument, cfg.instrument.temperature_query
        temperature = run.retries.call("instrument", f"view {view}: {query} to instrument {inst.address}",
                                       lambda: _read_temperature(inst, query))
    extras: JsonObject = {
        "view": view,
        "captured_at": _now_iso(),
        "t_capture_s": round(float(t_capture), 6),
        "still_timestamp_s": float(still.timestamp_s),
        "move_s": round(float(move_s), 4),
        "settle_s": round(float(settle_s), 4),
        "attempts": attempt,
        "n_corners": int(obs.n_corners),
        "rms_px": round(float(obs.rms_px), 4),
        "q_change_rad": float(moved),
    }
    spent = {k: n - used_before.get(k, 0) for k, n in run.retries.used.items() if n > used_before.get(k, 0)}
    if spent:
        extras["retries"] = {**spent}
    if reasons:
        extras["retry_reasons"] = [*reasons]
    if temperature is not None:
        extras["temperature_c"] = temperature
    st = still.settings
    cam_settings: JsonObject = {k: getattr(st, k) for k in ("exposure_us", "iso", "focus") if getattr(st, k) is not None}
    if cam_settings:
        extras["camera_settings"] = cam_settings
    for k, val in dict(still.meta or {}).items():
        if k not in extras and k not in ("id", "q", "image", "T_board_camera"):
            extras[str(k)] = to_jsonable(val)
    from station.dataset import Shot

    run.device = "dataset"
    rel = run.writer.save_image(view, still.image)
    run.writer.append(Shot(id=view, q=q_before, image=rel, extra=extras))
    run.last_view = (view, q_before, np.asarray(obs.T_board_camera, dtype=np.float64), float(still.timestamp_s))
    return extras


# ----------------------------------------------------------------------------------------------
# Reporting


def summary_lines(result: AcquireResult) -> list[str]:
    """A few lines for the operator: shots taken, skipped views with reasons, time."""
    n = result.new_shots
    per = (sum(o.seconds for o in result.outcomes if o.status == "shot") / n) if n else 0.0
    lines = [
        f"{'resumed: ' if result.resumed else ''}{n} shot(s) taken this run in {result.elapsed_s:.1f} s"
        + (f" ({per:.2f} s per view)" if n else "")
        + f"; {len(result.shot_views)} of {result.planned} planned views recorded in {result.folder}",
    ]
    if result.planned < result.requested:
        lines.append(f"plan: {result.plan_message}")
    for o in result.skipped:
        lines.append(f"  skipped view {o.view}: {o.reason}")
    lines += list(result.notes)
    if result.retries:
        lines.append("retried (policy [retries]): " + ", ".join(f"{n} {k}" for k, n in sorted(result.retries.items())))
    if result.remaining == 0:
        lines.append(f"next: station calibrate {result.folder}")
    elif not result.interrupted and not result.error:
        lines.append(f"{result.remaining} view(s) without a shot; retry them with: {result.resume_hint()}")
    return lines
