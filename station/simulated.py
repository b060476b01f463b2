"""The simulated station, as the app sees it: the ONE module of station/ that imports mocks/.

- ``acquire_simulated`` / ``resume_simulated``: an acquisition on the simulated station
  (``station acquire --sim``, ``station demo``, simulated station folders), with faults injected
  from specs (``--sim-fault KIND@VIEW[:ARG]``, mocks.faults);
- ``register_sim_schemes``: ``sim://`` robot and camera addresses for drivers.registry;
- ``fault_specs``, ``FAULT_HELP``: the fault specs, checked for a simulated robot;
- ``serve_ur`` / ``serve_kuka`` / ``serve_serial``: one device simulator in the foreground
  (``station sim ...``);
- ``sim_world``: the simulated world of (robot, seed) (``station.simdata``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from numpy.typing import ArrayLike

from calib.board import BoardSpec
from drivers.protocols import JsonObject, JsonValue
from mocks import faults as _faults
from mocks.shared_state import SharedJointState
from mocks.sim_station import (
    DEFAULT_ARM,
    DEFAULT_TIME_SCALE,
    ROBOT_KINDS,
    SimStation,
    build_sim_station,
    register_sim_schemes,
    world_for,
)
from mocks.standalone_camera import announce, camera_address, shared_state_name, withdraw
from mocks.world import ROBOTS_DIR, SimWorld
from station.acquire import AcquireResult, NullProgress, ProgressSink, StopRequest, ViewOutcome, acquire, resume
from station.config import SimConfig, parse_config
from station.errors import ConfigError, DatasetError

FaultSpec = _faults.FaultSpec
# Any only for serve_ur / serve_kuka's **options, forwarded verbatim to the simulators' serve_forever.
log = logging.getLogger("station.simulated")
log.addHandler(logging.NullHandler())

__all__ = [
    "DEFAULT_ARM",
    "DEFAULT_TIME_SCALE",
    "FAULT_HELP",
    "ROBOTS_DIR",
    "ROBOT_KINDS",
    "FaultSpec",
    "SimWorld",
    "acquire_simulated",
    "announce",
    "arm_folder_faults",
    "camera_address",
    "default_arm",
    "default_time_scale",
    "fault_specs",
    "folder_world",
    "open_folder_station",
    "register_sim_schemes",
    "resume_simulated",
    "serve_kuka",
    "serve_serial",
    "serve_ur",
    "shared_joint_state",
    "shared_state_name",
    "sim_world",
    "ur_ports_free",
    "withdraw",
    "world_for",
]

FAULT_HELP = "Fault kinds (KIND@VIEW[:ARG], VIEW = the plan's view number from 1; [robots]):\n" + _faults.describe()
# The key of the run record (dataset.json "acquisition" -> "runs") listing the faults that fired.
FIRED_KEY = "sim_faults_fired"


def fault_specs(specs: Iterable[str | FaultSpec], robot: str | None = None) -> tuple[FaultSpec, ...]:
    """Fault specs (text or parsed), checked to apply to the simulated robot kind when given.
    ConfigError (a usage error, one line) for a malformed or inapplicable spec."""
    try:
        out = tuple(s if isinstance(s, FaultSpec) else _faults.parse_fault_spec(s) for s in specs)
        if robot is not None:
            _faults.check_applicable(out, robot)
    except ValueError as e:
        raise ConfigError(str(e)) from e
    return out


def sim_world(robot: str = "ur5e", seed: int = 0, *, board: BoardSpec | None = None,
              mount: str = "eye-in-hand", **options: float) -> SimWorld:
    """The simulated world of (robot, seed): the same in every process. board: the target
    (default ``mocks.world.default_board()``); mount: "eye-in-hand" (board on the table, camera on
    the flange) or "eye-to-hand" (camera fixed in the cell, board on the flange); options: the
    other keyword arguments of ``SimWorld.create`` (noise levels)."""
    return SimWorld.create(robot, seed, camera=None, board=board, mount=mount, **options)  # the default camera


class _FaultTrigger:
    """A progress sink that fires the faults of a view as the acquisition begins it, then passes
    every call on (views are 0-based in the plan, 1-based in fault specs)."""

    def __init__(self, inner: ProgressSink, injector: _faults.FaultInjector) -> None:
        self.inner = inner
        self.injector = injector

    def start(self, total: int, done: int, planned: int) -> None:
        self.inner.start(total, done, planned)

    def begin(self, view: int, k: int) -> None:
        before = len(self.injector.fired)
        try:
            self.injector.at_view(view + 1)
        except Exception as e:  # a simulator that is already gone: the fault shows as what it did
            log.warning("fault injection at view %d failed: %s", view + 1, e)
        for spec in self.injector.fired[before:]:  # the log says when each rehearsed fault was armed
            log.warning("simulated fault %s armed as view %d begins", spec, view + 1)
        self.inner.begin(view, k)

    def end(self, outcome: ViewOutcome) -> None:
        self.inner.end(outcome)

    def note(self, text: str) -> None:
        self.inner.note(text)

    def close(self) -> None:
        self.inner.close()


MOUNTS = ("eye-in-hand", "eye-to-hand")


def _sim_block(robot: str, arm: str, seed: int, time_scale: float, views: int, instrument: bool,
               specs: tuple[FaultSpec, ...], mount: str = "eye-in-hand", plan_seed: int = 0) -> JsonObject:
    return {"robot": robot, "arm": arm, "seed": int(seed), "time_scale": float(time_scale), "views": int(views),
            "instrument": bool(instrument), "faults": [str(s) for s in specs], "mount": mount,
            "plan_seed": int(plan_seed)}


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
    faults: Iterable[str | FaultSpec] = (),
    instrument: bool = True,
    preflight: bool = False,
    optimize: str | None = None,
    mount: str = "eye-in-hand",
    plan_seed: int = 0,
) -> AcquireResult:
    """Acquire ``views`` views on the simulated station (``station acquire --sim``; ``station demo``).

    robot: "sim" (in-process controller), "ur" (ur_rtde driver + UR simulator process) or "kuka"
    (RSI driver + RSI simulator); arm: fixture robot (default per kind); seed: the world;
    time_scale: simulated seconds per wall second; faults: fault specs (mocks.faults, e.g.
    "pstop@4", "drop@6:2") fired as the acquisition reaches their view; instrument: the station
    has the serial lighting / temperature instrument (read per shot); preflight: check the robot
    may be taken first, as an unattended run does; optimize: "d" | "o1" chooses the views for the
    identification (``station.acquire.plan_acquisition``). The dataset records how to rebuild the station
    and which faults fired ("sim" in dataset.json) so ``resume_simulated`` / ``--resume`` can
    continue it without repeating them. mount: "eye-to-hand" for the world with the camera fixed in
    the cell and the board on the flange (any robot kind; a station.dataset/2 folder). plan_seed:
    the planner's seed ([plan] seed): another seed plans other views of the same world (an
    independent verification set for ``station calibrate --verify-dataset``).
    """
    if mount not in MOUNTS:
        raise ConfigError(f"unknown mount {mount!r} (choose from {', '.join(MOUNTS)})")
    specs = fault_specs(faults, robot)
    bumps = [str(s) for s in specs if s.kind == "board-bump"]
    if mount == "eye-to-hand" and bumps:
        raise ConfigError(f"fault {bumps[0]} does not apply to the eye-to-hand station (its board is on the flange)")
    st = build_sim_station(robot, arm, seed, time_scale, views=views, instrument=instrument, mount=mount,
                           plan_seed=plan_seed)
    try:
        injector = _faults.FaultInjector(st, specs)
        cfg = parse_config(st.config, source=f"simulated station ({st.kind}, {st.world.robot}, seed {seed}, {mount})")
        extra = {"sim": _sim_block(st.kind, st.world.robot, seed, time_scale, views, instrument, specs, mount,
                                   plan_seed)}
        return acquire(
            cfg, st.robot, st.camera, out, clock=st.clock, simulated=True,
            progress=_FaultTrigger(progress or NullProgress(), injector), stop=stop, extra=extra,
            instrument=st.instrument, preflight=preflight, optimize=optimize,
            run_info=lambda: {FIRED_KEY: [str(s) for s in injector.fired]},
        )
    finally:
        st.close()


def _fired_before(extra: Mapping[str, JsonValue]) -> set[str]:
    acq = extra.get("acquisition")
    runs = (acq.get("runs") if isinstance(acq, dict) else None) or []
    return {str(s) for r in _items(runs) if isinstance(r, dict) for s in _items(r.get(FIRED_KEY))}


def _items(v: JsonValue) -> list[JsonValue]:
    """The items of a recorded list ([] when there is none)."""
    return v if isinstance(v, list) else []


def _number(v: JsonValue) -> int | float | str:
    """A recorded number (or numeric text) for int() / float(); TypeError for anything else."""
    if isinstance(v, (int, float, str)):
        return v
    raise TypeError(f"{v!r} is not a number")


def resume_simulated(
    folder: str | Path,
    *,
    time_scale: float | None = None,
    progress: ProgressSink | None = None,
    stop: StopRequest | None = None,
    faults: Iterable[str | FaultSpec] | None = None,
    preflight: bool = False,
) -> AcquireResult:
    """Resume a dataset made by ``acquire_simulated``: rebuild the same simulated station (its
    "sim" block in dataset.json; time_scale may differ) and continue. faults: default the
    dataset's own; a fault that fired in an earlier run of this dataset does not fire again."""
    from station.dataset import load_dataset

    folder = Path(folder)
    ds = load_dataset(folder, check_images=False)
    sim = ds.extra.get("sim")
    if not isinstance(sim, Mapping):
        raise DatasetError(f"{folder / 'dataset.json'}: not a simulated acquisition (no 'sim' block); resume it with its config")
    try:
        kind = str(sim["robot"])
        specs = fault_specs([str(s) for s in _items(sim.get("faults", []))] if faults is None else faults, kind)
        ts = float(time_scale or _number(sim.get("time_scale", 20.0)))
        st = build_sim_station(kind, str(sim["arm"]), int(_number(sim["seed"])), ts,
                               views=int(_number(sim.get("views", 20))), instrument=bool(sim.get("instrument", False)),
                               mount=str(sim.get("mount", ds.mount)), plan_seed=int(_number(sim.get("plan_seed", 0))))
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{folder / 'dataset.json'}: malformed 'sim' block: {e}") from e
    fired = _fired_before(ds.extra)
    try:
        injector = _faults.FaultInjector(st, [s for s in specs if str(s) not in fired])
        return resume(folder, st.robot, st.camera, clock=st.clock, simulated=True,
                      progress=_FaultTrigger(progress or NullProgress(), injector), stop=stop,
                      instrument=st.instrument, preflight=preflight,
                      run_info=lambda: {FIRED_KEY: [str(s) for s in injector.fired]})
    finally:
        st.close()


# ----------------------------------------------------------------------------------------------
# One device simulator in the foreground (station sim ...)


def serve_ur(host: str, **options: Any) -> None:
    """The UR e-Series controller simulator on host until Ctrl-C (options: those of
    mocks.ur_controller.serve_forever: time_scale, robot, seed, shared_state_name, verbose, ready)."""
    from mocks.ur_controller import serve_forever

    serve_forever(host, **options)


def ur_ports_free(host: str) -> bool:
    """True when the UR simulator's ports (29999, 30003, 30004, 29990) are free on host."""
    from mocks.ur_controller import ports_free

    return bool(ports_free(host))


def serve_kuka(driver_address: str, **options: Any) -> None:
    """The KUKA RSI controller simulator sending to driver_address until Ctrl-C (options: those of
    mocks.kuka_rsi.serve_forever)."""
    from mocks.kuka_rsi import serve_forever

    serve_forever(driver_address, **options)


def serve_serial(*, baudrate: int = 115200, seed: int = 0) -> None:
    """The serial lighting / temperature instrument on a pty until Ctrl-C."""
    from mocks.serial_instrument import serve_forever

    serve_forever(baudrate=baudrate, seed=seed)


def shared_joint_state(name: str, n_joints: int, q_home: ArrayLike) -> SharedJointState:
    """A new shared-memory block where a standalone simulator publishes its true joints (for the
    simcam:// camera); the caller closes and unlinks it."""
    from mocks.shared_state import SharedJointState

    return SharedJointState.create(name, n_joints, q_home)


# ----------------------------------------------------------------------------------------------
# The simulated station of a station folder ([sim] in station.toml, issue "Keeping a cell calibrated")


def default_time_scale(robot: str) -> float:
    """Simulated seconds per wall second of a simulated robot kind (RSI's cycle is real time)."""
    return float(DEFAULT_TIME_SCALE.get(robot, 20.0))


def default_arm(robot: str) -> str:
    """The fixture robot a simulated robot kind uses when [sim] names none."""
    return str(DEFAULT_ARM.get(robot, "ur5e"))


def folder_world(sim: SimConfig, source: str) -> SimWorld:
    """The folder's world: its seed's world with [sim.drift] applied (magnitudes from the config,
    directions from the seed). ConfigError naming source for a drift the world cannot take."""
    world = world_for(sim.arm or default_arm(sim.robot), sim.seed)
    d = sim.drift
    if d.any:
        try:
            world = world.with_drift(mount_shift_m=d.mount_shift_m, mount_tilt_rad=d.mount_tilt_rad,
                                     link_growth_ppm=d.link_growth_ppm, joint_offset_rad=dict(d.joint_offset_rad))
        except Exception as e:  # unknown joint names: the folder's config is wrong
            raise ConfigError(f"{source}: [sim.drift] {e}") from e
    return world


@contextlib.contextmanager
def open_folder_station(sim: SimConfig, *, views: int, plan_seed: int, source: str) -> Iterator[SimStation]:
    """The running simulated station (mocks.sim_station.SimStation) of a folder; closed on exit."""
    st = build_sim_station(sim.robot, sim.arm, sim.seed, sim.time_scale or default_time_scale(sim.robot),
                           views=views, plan_seed=plan_seed, world=folder_world(sim, source))
    try:
        yield st
    finally:
        st.close()


def arm_folder_faults(st: SimStation, faults: Iterable[str], progress: ProgressSink | None) -> ProgressSink | None:
    """The progress sink that fires the folder's [sim.fault] specs on a freshly built station as
    each acquisition reaches their view (counted from 1; a folder's acquisitions are never resumed).
    ConfigError for a malformed or inapplicable spec."""
    specs = fault_specs(faults, st.kind)
    if not specs:
        return progress
    try:
        injector = _faults.FaultInjector(st, specs)
    except ValueError as e:
        raise ConfigError(f"[sim.fault] {e}") from e
    return _FaultTrigger(progress or NullProgress(), injector)
