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

Stopping: a stop request (Ctrl-C through ``sigint_stops``) stops the arm at once and ends the
run after the current step with ``AcquisitionInterrupted``; a DriverError stops the arm and ends
it with ``AcquisitionFailed``. Either way every recorded line is complete and the run resumes.

Times: ``clock`` (now(), sleep(s)) is the robot's time base - a SimClock for a simulator running
faster than life, real time otherwise. Settling, timeouts and the recorded move/settle times use
it; the progress display and the summary use wall time.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from calib.camera import CameraModel
from calib.errors import StationError
from drivers.errors import DriverError, DriverTimeoutError, MoveRefusedError
from drivers.protocols import Camera, Instrument, Robot, Still
from station.config import StationConfig, parse_config
from station.errors import ConfigError, DatasetError
from station.fileio import to_jsonable
from station.safety import SafetyError, SafetyGuard, confirm_motion

F64 = NDArray[np.float64]

# The arm must not move more than this (rad, any joint) between the readings around a capture.
CAPTURE_STILL_RAD = 2e-4
# Poll period while waiting for a move or for the arm to settle (clock seconds).
POLL_S = 0.01
# Corners observe() must find for a view to count as "board detected".
MIN_CORNERS = 8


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
    interrupted: ended by a stop request; error: the fault that ended it ("" if none)."""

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
    """The operator stopped the run (Ctrl-C). The arm is stopped and the dataset valid."""

    def __init__(self, message: str, result: AcquireResult) -> None:
        super().__init__(message)
        self.result = result


class AcquisitionFailed(StationError):
    """A device fault ended the run. The arm is stopped (as far as it can be) and the dataset valid."""

    def __init__(self, message: str, result: AcquireResult) -> None:
        super().__init__(message)
        self.result = result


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

    def __init__(self, console: Any = None) -> None:
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self._p: Any = None
        self._task: Any = None
        self._times: list[float] = []
        self._t0 = 0.0

    def start(self, total: int, done: int, planned: int) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._p = Progress(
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
        self._p.start()
        self._task = self._p.add_task("acquiring", total=planned, completed=done, per_view="")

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


def _safe_stop(robot: Robot) -> None:
    try:
        robot.stop()
    except Exception:  # stopping is best effort; the caller reports the fault that got us here
        pass


def stop_and_wait(robot: Robot, clock: Clock | None = None, timeout_s: float = 5.0) -> bool:
    """Stop the arm and wait (clock seconds) until the controller reports it at rest. Best effort:
    never raises; False when the arm could not be seen at rest in time."""
    clock = clock or RealClock()
    _safe_stop(robot)
    t0 = clock.now()
    while clock.now() - t0 < timeout_s:
        try:
            if not robot.state().moving:
                return True
        except Exception:  # a lost connection: nothing more to do from here
            return False
        clock.sleep(POLL_S)
    return False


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
def sigint_stops(robot: Robot, stop: StopRequest) -> Iterator[StopRequest]:
    """While inside: the first Ctrl-C (SIGINT) sets ``stop`` and stops the arm at once (from a
    helper thread, so a driver call in progress is not re-entered); a second one raises
    KeyboardInterrupt. Only installs itself on the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: Any) -> None:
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
    cfg: StationConfig, robot: Robot, camera: Camera, clock: Clock | None = None
) -> CameraModel:
    """Connect the robot read-only and open/configure the camera (retrying per config); return the
    camera model (config intrinsics, else the device's factory intrinsics)."""
    clock = clock or RealClock()
    attempts = 1 + cfg.retries.connect
    for i in range(attempts):
        try:
            robot.connect()
            break
        except DriverError:
            if i == attempts - 1:
                raise
            time.sleep(0.5)
    camera.open()
    s = cfg.camera.settings
    if s.exposure_us is not None or s.iso is not None or s.focus is not None:
        camera.configure(s)
    model = cfg.camera.intrinsics or camera.intrinsics()
    if model is None:
        raise ConfigError(
            f"{cfg.source}: camera {camera.address} stores no factory intrinsics; give them in [camera.intrinsics]"
        )
    return model


def plan_acquisition(
    cfg: StationConfig, camera: CameraModel, q_start: F64 | None, joint_limits: tuple[F64, F64] | None = None,
    optimize: str | None = None, pool_size: int | None = None,
) -> Any:
    """The plan for this config (calib.planning on the nominal URDF, rough board pose and mount),
    within joint_limits (rad) when the robot driver reaches less than the URDF allows. optimize:
    "d" | "o1" chooses the views from a large feasible pool (pool_size views; default
    ``plan_optimal_views``'s) for the identification; None plans random non-overlapping views."""
    from calib.planning import PlanOptions, plan_optimal_views, plan_views

    try:
        opts = PlanOptions(
            n_views=cfg.plan.views,
            standoff_m=cfg.plan.standoff_m,
            cone_deg=math.degrees(cfg.plan.cone),
            min_corners=cfg.plan.min_corners,
            table_z_m=cfg.plan.table_z_m,
            seed=cfg.plan.seed,
            order=cfg.plan.order,
        )
    except ValueError as e:
        raise ConfigError(f"{cfg.source}: [plan] {e}") from e
    if optimize is not None:
        from calib.design import DesignOptions

        return plan_optimal_views(
            Path(cfg.robot.urdf).read_text(), cfg.robot.base_frame, cfg.robot.flange_frame, cfg.board.pose.T,
            cfg.camera.mount.T, camera, cfg.board.spec, opts, DesignOptions(criterion=optimize, seed=cfg.plan.seed),
            pool_size=pool_size, q_start=q_start, joint_limits=joint_limits,
        )
    return plan_views(
        Path(cfg.robot.urdf).read_text(),
        cfg.robot.base_frame,
        cfg.robot.flange_frame,
        cfg.board.pose.T,
        cfg.camera.mount.T,
        camera,
        cfg.board.spec,
        opts,
        q_start=q_start,
        joint_limits=joint_limits,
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
        + ", ".join(f"[{math.degrees(a):.0f}, {math.degrees(b):.0f}]" for a, b in zip(lo, hi)) + " deg"
    )
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


def estimate_board_pose(
    cfg: StationConfig, camera: Camera, model: CameraModel, q_start: F64
) -> tuple[StationConfig, dict[str, Any]]:
    """A rough T_base_board from one detection at the start pose, for configs without [board.pose]:
    T_base_board = T_base_flange(q_start, nominal URDF) @ T_flange_camera (rough mount) @ T_camera_board
    (PnP). Good to the mount's and the nominal model's errors (mm, degree), enough to plan views.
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
    T = kin.fk_base_flange(q_start) @ cfg.camera.mount.T @ inv(obs.T_board_camera)
    pose = Pose.from_T(T)
    new = replace(cfg, board=replace(cfg.board, pose=pose))
    record = {
        "T_base_board": T.tolist(),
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
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


@dataclass
class _Run:
    """The state one run shares between its steps."""

    cfg: StationConfig
    robot: Robot
    camera: Camera
    model: CameraModel
    guard: SafetyGuard
    clock: Clock
    stop: StopRequest
    progress: ProgressSink
    instrument: Instrument | None
    writer: Any
    plan: Any
    device: str = "robot"  # which device the current step talks to (for error messages)
    outcomes: list[ViewOutcome] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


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
    extra: Mapping[str, Any] | None = None,
    optimize: str | None = None,
) -> AcquireResult:
    """Plan and acquire a new dataset in ``out`` (see the module docstring).
    optimize: "d" | "o1" to choose the views for the identification (``plan_acquisition``).

    The devices are given unconnected; acquire connects them (the caller closes them).
    simulated: skip the operator's confirmation (default: the robot address is sim://);
    prompt: asks the operator (None: no terminal, so --yes is required on hardware);
    extra: more top-level dataset.json keys (e.g. how to rebuild a simulated station).
    Raises SafetyError / ConfigError before anything moves, AcquisitionInterrupted after a stop
    request, AcquisitionFailed after a device fault.
    """
    from station.dataset import RobotInfo, create_dataset

    clock = clock or RealClock()
    stop = stop or StopRequest()
    progress = progress or NullProgress()
    out = Path(out)
    if (out / "dataset.json").exists() or (out / "shots.jsonl").exists():
        raise DatasetError(f"{out}: already holds a dataset; continue it with `station acquire --resume {out}` or choose another --out")
    guard = SafetyGuard.from_config(cfg)
    model = connect_devices(cfg, robot, camera, clock)
    q_start = np.asarray(robot.read_joints(), dtype=np.float64)
    if q_start.shape != guard.lower.shape:
        raise DriverError(
            f"robot {robot.address}: reports {q_start.size} joints but {cfg.robot.urdf} has {guard.lower.size} "
            f"between {cfg.robot.base_frame} and {cfg.robot.flange_frame}"
        )
    _check_start(guard, q_start, robot)

    board_estimate: dict[str, Any] | None = None
    if cfg.board.pose is None:
        cfg, board_estimate = estimate_board_pose(cfg, camera, model, q_start)
        progress.note(
            "board pose estimated from a first detection at the start pose: xyz "
            + " ".join(f"{v:.4f}" for v in cfg.board.pose.xyz_m) + " m"  # type: ignore[union-attr]
        )
    plan = plan_acquisition(cfg, model, q_start, _driver_envelope(robot, progress), optimize=optimize)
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
        raise SafetyError(f"{cfg.source}: none of the {len(plan.views)} planned views passes the safety checks; nothing moved. First: {first}")

    info = RobotInfo(Path(Path(cfg.robot.urdf).name), cfg.robot.base_frame, cfg.robot.flange_frame, tuple(guard.joint_names))
    meta: dict[str, Any] = {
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
    writer = create_dataset(out, info, model, cfg.board.spec, meta, urdf_source=cfg.robot.urdf)
    try:
        run = _Run(cfg, robot, camera, model, guard, clock, stop, progress, instrument, writer, plan)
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
) -> AcquireResult:
    """Continue an acquisition from the plan saved in its dataset: the views that have no shot yet
    are done, in plan order. cfg: default the config saved in the dataset (its URDF: the
    dataset's copy)."""
    from calib.planning import Plan

    folder = Path(folder)
    clock = clock or RealClock()
    stop = stop or StopRequest()
    progress = progress or NullProgress()
    cfg = cfg or saved_config(folder)
    writer = _open_writer(folder)
    try:
        try:
            plan = Plan.from_dict(writer.extra["plan"])
        except (KeyError, StationError) as e:
            raise DatasetError(f"{folder / 'dataset.json'}: no valid saved plan (was it made by `station acquire`?): {e}") from e
        cfg = replace(cfg, robot=replace(cfg.robot, urdf=(folder / writer.robot.urdf).resolve()))
        guard = SafetyGuard.from_config(cfg)
        ds = writer.dataset(check_images=False)
        done = sorted({_view_of(s) for s in ds.shots})
        model = connect_devices(cfg, robot, camera, clock)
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
        run = _Run(cfg, robot, camera, model, guard, clock, stop, progress, instrument, writer, plan)
        run.skipped = {}
        todo = [i for i in range(len(plan.views)) if i not in set(done)]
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


def acquire_simulated(
    out: str | Path,
    *,
    robot: str = "sim",
    arm: str | None = None,
    seed: int = 0,
    views: int = 20,
    time_scale: float = 20.0,
    progress: ProgressSink | None = None,
    stop: StopRequest | None = None,
    fault: str | None = None,
) -> AcquireResult:
    """Acquire ``views`` views on the simulated station (``station acquire --sim``; ``station demo``).

    robot: "sim" (in-process controller), "ur" (ur_rtde driver + UR simulator process) or "kuka"
    (RSI driver + RSI simulator); arm: fixture robot (default per kind); seed: the world;
    time_scale: simulated seconds per wall second. The dataset records how to rebuild the
    station ("sim" in dataset.json) so ``resume_simulated`` / ``--resume`` can continue it.
    fault: a fault to inject (mocks.sim_station.inject_fault: "pstop@K", "camera@K").
    """
    from mocks.sim_station import build_sim_station, inject_fault  # the simulated station is the only reason to import mocks

    st = build_sim_station(robot, arm, seed, time_scale, views=views)
    try:
        if fault:
            inject_fault(st, fault)
        cfg = parse_config(st.config, source=f"simulated station ({st.kind}, {st.world.robot}, seed {seed})")
        extra = {"sim": {"robot": st.kind, "arm": st.world.robot, "seed": int(seed), "time_scale": float(time_scale), "views": int(views)}}
        return acquire(
            cfg, st.robot, st.camera, out, clock=st.clock, simulated=True, progress=progress, stop=stop,
            extra=extra, instrument=st.instrument,
        )
    finally:
        st.close()


def resume_simulated(
    folder: str | Path,
    *,
    time_scale: float | None = None,
    progress: ProgressSink | None = None,
    stop: StopRequest | None = None,
) -> AcquireResult:
    """Resume a dataset made by ``acquire_simulated``: rebuild the same simulated station (its
    "sim" block in dataset.json; time_scale may differ) and continue."""
    from mocks.sim_station import build_sim_station
    from station.dataset import load_dataset

    folder = Path(folder)
    sim = load_dataset(folder, check_images=False).extra.get("sim")
    if not isinstance(sim, Mapping):
        raise DatasetError(f"{folder / 'dataset.json'}: not a simulated acquisition (no 'sim' block); resume it with its config")
    try:
        ts = float(time_scale or sim.get("time_scale", 20.0))
        st = build_sim_station(str(sim["robot"]), str(sim["arm"]), int(sim["seed"]), ts, views=int(sim.get("views", 20)))
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{folder / 'dataset.json'}: malformed 'sim' block: {e}") from e
    try:
        return resume(folder, st.robot, st.camera, clock=st.clock, simulated=True, progress=progress, stop=stop,
                      instrument=st.instrument)
    finally:
        st.close()


def saved_config(folder: str | Path) -> StationConfig:
    """The station config saved in a dataset by ``acquire`` (extra "station_config")."""
    from station.dataset import load_dataset

    folder = Path(folder)
    ds = load_dataset(folder, check_images=False)
    d = ds.extra.get("station_config")
    if not isinstance(d, Mapping):
        raise DatasetError(f"{folder / 'dataset.json'}: no saved station_config (was it made by `station acquire`?)")
    d = to_jsonable(d)  # plain dicts and lists (the loaded extra is read-only)
    d["robot"]["urdf"] = str(ds.urdf_path.resolve())
    return parse_config(d, source=f"{folder / 'dataset.json'} [station_config]", base_dir=folder)


def _check_start(guard: SafetyGuard, q: F64, robot: Robot) -> None:
    """The arm must start inside its limits and the box: every path is checked from there."""
    what = f"the arm's current position (robot {robot.address})"
    try:
        guard.check_limits(q, what)
        guard.check_pose(q, what)
    except SafetyError as e:
        raise SafetyError(f"{e}; jog the arm inside first (station robot move); nothing moved") from e


def _open_writer(folder: Path) -> Any:
    from station.dataset import open_for_append

    return open_for_append(folder)


def _view_of(shot: Any) -> int:
    v = shot.extra.get("view", shot.id)
    return int(v)


# ----------------------------------------------------------------------------------------------
# The loop


def _execute(run: _Run, todo: list[int], resumed: bool) -> AcquireResult:
    t_start = time.monotonic()
    planned = len(run.plan.views)
    run_record: dict[str, Any] = {"started": _now_iso(), "resumed": resumed, "todo": len(todo)}
    status = "complete"
    error = ""
    interrupted = False
    run.progress.start(len(todo), planned - len(todo), planned)
    try:
        if run.skipped:
            run.writer.update_extra("skipped", {**dict(run.writer.extra.get("skipped", {})), **run.skipped})
        if todo:
            run.device = "robot"
            run.robot.enable_motion()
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
                run.writer.update_extra("skipped", {**dict(run.writer.extra.get("skipped", {})), str(view): str(s)})
            else:
                o = ViewOutcome(view, "shot", "", time.monotonic() - t0)
                if str(view) in dict(run.writer.extra.get("skipped", {})):
                    left = {kk: vv for kk, vv in dict(run.writer.extra["skipped"]).items() if kk != str(view)}
                    run.writer.update_extra("skipped", left)
            run.outcomes.append(o)
            run.progress.end(o)
    except (_Stopped, KeyboardInterrupt):
        interrupted = True
        status = "interrupted"
        stop_and_wait(run.robot, run.clock)
    except DriverError as e:
        status = "failed"
        error = _device_message(run, e)
        stop_and_wait(run.robot, run.clock)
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
        planned=planned,
        requested=int(run.plan.requested),
        plan_message=str(run.plan.message),
        shot_views=shot_views,
        outcomes=tuple(run.outcomes),
        elapsed_s=elapsed,
        interrupted=interrupted,
        error=error,
        resumed=resumed,
    )
    run_record.update(
        {
            "ended": _now_iso(),
            "status": status,
            "shots": result.new_shots,
            "skipped": {str(o.view): o.reason for o in result.skipped},
            "elapsed_s": round(elapsed, 3),
            **({"error": error} if error else {}),
        }
    )
    acq = dict(run.writer.extra.get("acquisition", {}))
    acq["runs"] = list(acq.get("runs", [])) + [run_record]
    with contextlib.suppress(StationError, OSError):
        run.writer.update_extra("acquisition", to_jsonable(acq))
    where = f"{result.folder}: {len(shot_views)} of {planned} views recorded"
    if interrupted:
        raise AcquisitionInterrupted(
            f"interrupted: the arm is stopped; {where}; resume with: {result.resume_hint()}", result
        )
    if status == "failed":
        raise AcquisitionFailed(f"{error}; the arm is stopped; {where}; resume with: {result.resume_hint()}", result)
    return result


def _device_message(run: _Run, e: DriverError) -> str:
    msg = str(e)
    addr = {"robot": run.robot.address, "camera": run.camera.address}.get(run.device)
    if run.device == "instrument" and run.instrument is not None:
        addr = run.instrument.address
    if addr and addr not in msg:
        msg = f"{run.device} {addr}: {msg}"
    return msg


def _check_stop(run: _Run) -> None:
    if run.stop.is_set():
        _safe_stop(run.robot)
        raise _Stopped()


def _do_view(run: _Run, view: int) -> dict[str, Any]:
    """Move to one view, settle, capture (retrying once), record. Raises _Skip for a view that
    cannot be done, _Stopped on a stop request, DriverError on a device fault."""
    cfg, robot, clock = run.cfg, run.robot, run.clock
    target = np.asarray(run.plan.views[view].q, dtype=np.float64)

    # 1. The path from where the arm is, checked before anything is sent.
    run.device = "robot"
    q_now = np.asarray(robot.read_joints(), dtype=np.float64)
    try:
        run.guard.check_move(q_now, target, f"view {view}")
    except SafetyError as e:
        raise _Skip(f"unsafe: {e}") from e
    speed, accel = run.guard.caps()

    # 2. Move, watching for a stop request.
    t_move0 = clock.now()
    expected = move_time_estimate(float(np.max(np.abs(target - q_now))), speed, accel)
    timeout = 2.0 * expected + 5.0
    try:
        handle = robot.move_joints_async(target, speed, accel)
    except MoveRefusedError as e:  # refused before anything moved: skip this view, go on
        raise _Skip(f"refused by the robot: {e}") from e
    while not handle.done():
        _check_stop(run)
        if clock.now() - t_move0 > timeout:
            _safe_stop(robot)
            raise DriverTimeoutError(f"robot {robot.address}: move to view {view} did not finish within {timeout:.1f} s")
        clock.sleep(POLL_S)
    _check_stop(run)
    handle.wait(max(1.0, timeout))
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

    # 4. Capture until the board is detected (1 + retries attempts), the arm still throughout.
    from calib.observations import Observation, observe

    reasons: list[str] = []
    attempts = 1 + cfg.retries.capture
    for attempt in range(1, attempts + 1):
        _check_stop(run)
        run.device = "robot"
        q_before = np.asarray(robot.read_joints(), dtype=np.float64)
        t_capture = clock.now()
        run.device = "camera"
        still: Still = run.camera.capture()
        run.device = "robot"
        q_after = np.asarray(robot.read_joints(), dtype=np.float64)
        moved = float(np.max(np.abs(q_after - q_before)))
        if moved > CAPTURE_STILL_RAD:
            reasons.append(f"the arm moved {math.degrees(moved):.3f} deg during the capture")
            continue
        obs = observe(still.image, run.model, cfg.board.spec, str(view), min_corners=MIN_CORNERS)
        if isinstance(obs, Observation):
            break
        reasons.append(obs.reason)
    else:
        tried = "capture" if attempts == 1 else f"{attempts} captures"
        raise _Skip(f"board not detected after {tried}: {reasons[-1]}")

    # 5. Record: image first, then the line (fsync'ed); then move on.
    temperature = None
    if run.instrument is not None and cfg.instrument is not None:
        run.device = "instrument"
        temperature = _read_temperature(run.instrument, cfg.instrument.temperature_query)
    extras: dict[str, Any] = {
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
    if temperature is not None:
        extras["temperature_c"] = temperature
    st = still.settings
    cam_settings = {k: getattr(st, k) for k in ("exposure_us", "iso", "focus") if getattr(st, k) is not None}
    if cam_settings:
        extras["camera_settings"] = cam_settings
    for k, val in dict(still.meta or {}).items():
        if k not in extras and k not in ("id", "q", "image", "T_board_camera"):
            extras[str(k)] = to_jsonable(val)
    from station.dataset import Shot

    run.device = "dataset"
    rel = run.writer.save_image(view, still.image)
    run.writer.append(Shot(id=view, q=q_before, image=rel, extra=extras))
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
    if result.remaining == 0:
        lines.append(f"next: station calibrate {result.folder}")
    elif not result.interrupted and not result.error:
        lines.append(f"{result.remaining} view(s) without a shot; retry them with: {result.resume_hint()}")
    return lines
