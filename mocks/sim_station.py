"""The whole simulated station: one SimWorld, a robot, a camera, and the config that goes with it.

``build_sim_station(robot="sim", arm="ur5e", seed=0, time_scale=20)`` returns a ``SimStation``
whose robot is
  - "sim": the in-process simulated controller (mocks.sim_robot.SimRobot), or
  - "ur" / "kuka": the real station drivers (drivers.ur, drivers.kuka_rsi) talking over loopback
    to the UR RTDE / KUKA RSI simulators, started here in threads of this process
    (when those drivers have landed),
and whose camera renders from the TRUE joints of whichever simulator moves the arm. With
``instrument=True`` it also has the lighting / temperature instrument: a serial simulator on a
pty (mocks.serial_instrument) behind the real serial driver (drivers.serial_instrument).
Faults (mocks.faults) are fired on it by ``FaultInjector``.

``station_config(world, ...)`` is the config an operator would write for that world: the ROUGH
board pose and camera mount (not the truth), a workspace box, caps and plan settings. It is a
plain dict in the TOML schema of station/config.py (mocks never import the station).

``register_sim_schemes()`` makes ``sim://`` addresses work with drivers.registry:
robot "sim://ur5e?seed=3&time_scale=20", camera "sim://ur5e?seed=3" (the camera attaches to the
live sim robot of the same world in this process, else to a still arm at the world's home pose).
``&mount=eye-to-hand`` on both selects the eye-to-hand world (camera fixed in the cell, board on
the flange; ``build_sim_station(..., mount="eye-to-hand")``), whose config has
``[camera.mount] kind = "eye-to-hand"`` with the rough camera pose in the base frame and the
rough board pose on the flange.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import NDArray

from drivers import registry
from drivers.errors import AddressError, DriverError
from mocks.motion import SimClock
from mocks.sim_camera import SimCamera
from mocks.sim_robot import SimRobot
from mocks.world import EYE_TO_HAND, SimWorld

F64 = NDArray[np.float64]

ROBOT_KINDS = ("sim", "ur", "kuka")
DEFAULT_ARM = {"sim": "ur5e", "ur": "ur5e", "kuka": "kr6_r900"}
# RSI answers every 4 ms / time_scale: beyond ~2x a loaded 2-core machine makes replies late.
DEFAULT_TIME_SCALE = {"sim": 20.0, "ur": 20.0, "kuka": 2.0}

# Eye-to-hand the A4 board on the flange is viewed from further away than eye-in-hand's 0.2 m.
E2H_STANDOFF_M = 0.3

# Station defaults for a simulated UR-like arm: movej's usual 1.05 rad/s and 1.4 rad/s^2.
SIM_SPEED = 1.05
SIM_ACCEL = 1.4


@dataclass
class SimStation:
    """A running simulated station. Close it to stop its simulators."""

    kind: str
    world: SimWorld
    robot: Any
    camera: SimCamera
    clock: SimClock
    config: dict[str, Any]
    address: str
    sim_robot: SimRobot | None = None
    instrument: Any = None
    ur_sim: Any = None  # mocks.ur_controller.URSimHandle of a "ur" station
    kuka_sim: Any = None  # mocks.kuka_rsi.KukaSimProcess of a "kuka" station
    serial_sim: Any = None  # mocks.serial_instrument.SerialSimulator behind ``instrument``
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for f in reversed(self._closers):
            try:
                f()
            except Exception:  # closing is best effort: the process may be exiting
                pass
        self._closers.clear()

    def __enter__(self) -> SimStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Addresses


EYE_IN_HAND = "eye-in-hand"


def _mount_query(mount: str) -> str:
    return "" if mount == EYE_IN_HAND else f"&mount={mount}"


def sim_address(arm: str = "ur5e", seed: int = 0, time_scale: float = 20.0, mount: str = EYE_IN_HAND) -> str:
    """The robot address of a simulated arm, e.g. sim://ur5e?seed=3&time_scale=20 (eye-to-hand:
    ...&mount=eye-to-hand)."""
    return f"sim://{arm}?seed={int(seed)}&time_scale={time_scale:g}{_mount_query(mount)}"


def sim_camera_address(arm: str = "ur5e", seed: int = 0, mount: str = EYE_IN_HAND) -> str:
    """The camera address of a simulated world, e.g. sim://ur5e?seed=3."""
    return f"sim://{arm}?seed={int(seed)}{_mount_query(mount)}"


def parse_sim_address(address: str) -> tuple[str, int, float, dict[str, str]]:
    """(arm, seed, time_scale, other options) of a sim:// address."""
    u = urlsplit(address)
    if u.scheme != "sim":
        raise AddressError(f"not a simulator address: {address!r} (expected sim://ARM?seed=S)")
    arm = u.netloc or u.path.strip("/") or "ur5e"
    opts = {k: v[-1] for k, v in parse_qs(u.query).items()}
    try:
        seed = int(opts.pop("seed", "0"))
        time_scale = float(opts.pop("time_scale", "1"))
    except ValueError as e:
        raise AddressError(f"bad simulator address {address!r}: {e}") from e
    if not time_scale > 0:
        raise AddressError(f"bad simulator address {address!r}: time_scale must be > 0")
    return arm, seed, time_scale, opts


# Live in-process sim robots by (arm, seed, mount): the camera of the same world attaches to them.
_LIVE: dict[tuple[str, int, str], SimRobot] = {}
_WORLDS: dict[tuple[str, int, str], SimWorld] = {}
_LOCK = threading.Lock()


def world_for(arm: str, seed: int, mount: str = EYE_IN_HAND) -> SimWorld:
    """The (cached) SimWorld of (arm, seed, mount); building it is deterministic in any process."""
    with _LOCK:
        w = _WORLDS.get((arm, seed, mount))
        if w is None:
            try:
                w = SimWorld.create(arm, seed, mount=mount)
            except Exception as e:
                raise AddressError(f"simulator sim://{arm}?seed={seed}{_mount_query(mount)}: cannot build the world: {e}") from e
            _WORLDS[(arm, seed, mount)] = w
        return w


def _address_mount(opts: dict[str, str]) -> str:
    return opts.pop("mount", EYE_IN_HAND)


def standoff_for(world: SimWorld) -> float:
    """The planned camera-board distance (m) of a simulated world's station config."""
    return E2H_STANDOFF_M if world.eye_to_hand else 0.2


def make_sim_robot(world: SimWorld, address: str, clock: SimClock, seed: int = 0) -> SimRobot:
    """A SimRobot of the world: its limits, home pose, encoder model and nominal flange pose."""
    return SimRobot(
        address,
        world.joint_names,
        world.q_home,
        world.lower,
        world.upper,
        clock=clock,
        encoder=world.encoder_reading,
        fk_nominal=world.nominal_T_base_flange,
        seed=seed,
    )


def _open_sim_robot(address: str, **_: Any) -> SimRobot:
    arm, seed, time_scale, opts = parse_sim_address(address)
    mount = _address_mount(opts)
    world = world_for(arm, seed, mount)
    robot = make_sim_robot(world, address, SimClock(time_scale), seed)
    with _LOCK:
        _LIVE[(arm, seed, mount)] = robot
    return robot


def _open_sim_camera(address: str, **_: Any) -> SimCamera:
    arm, seed, time_scale, opts = parse_sim_address(address)
    mount = _address_mount(opts)
    world = world_for(arm, seed, mount)
    with _LOCK:
        robot = _LIVE.get((arm, seed, mount))
    if robot is not None:
        return SimCamera(address, world, robot.true_joints, clock=robot.clock, seed=seed)
    q = world.q_home.copy()
    return SimCamera(address, world, lambda: q, clock=SimClock(time_scale), seed=seed)


def _open_standalone_camera(address: str, **options: Any) -> Any:
    from mocks.standalone_camera import open_standalone_camera

    return open_standalone_camera(address, **options)


def register_sim_schemes() -> None:
    """Register the sim:// robot and camera schemes with drivers.registry (idempotent), and the
    simcam:// camera of the standalone simulators (mocks.standalone_camera)."""
    registry.register("robot", "sim", _open_sim_robot)
    registry.register("camera", "sim", _open_sim_camera)
    registry.register("camera", "simcam", _open_standalone_camera)


# ----------------------------------------------------------------------------------------------
# The config an operator would write for this world


def workspace_box(world: SimWorld) -> tuple[list[float], list[float]]:
    """A generous box (base frame, m): the arm's reach horizontally, from 5 cm above the table up."""
    z0 = world.table_z_m
    return [-1.0, -1.0, z0 + 0.05], [1.0, 1.0, z0 + 1.2]


def _pose_dict(T: F64) -> dict[str, list[float]]:
    R = T[:3, :3]
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    else:
        roll, yaw = 0.0, math.atan2(-R[0, 1], R[1, 1])
    # rpy in rad: a mount's angles in degrees can look like radians (-1.568 deg next to pi/2) and be
    # refused by the config's unit check; radians under "rpy" are never ambiguous.
    return {"xyz_m": [float(v) for v in T[:3, 3]], "rpy": [float(v) for v in (roll, pitch, yaw)]}


def station_config(
    world: SimWorld,
    robot_address: str,
    camera_address: str,
    *,
    views: int = 20,
    standoff_m: float = 0.2,
    cone_deg: float = 35.0,
    plan_seed: int = 0,
    instrument_address: str | None = None,
) -> dict[str, Any]:
    """The station config (TOML schema of station/config.py, as a dict) for a simulated world.

    Board pose and camera mount are the world's ROUGH values; the truth stays in the world.
    Eye-to-hand: the camera's rough place in the cell and the board's on the flange.
    """
    lo, hi = workspace_box(world)
    b = world.board
    if world.eye_to_hand:
        assert world.T_base_camera_rough is not None and world.T_flange_board_rough is not None
        cam_mount: dict[str, Any] = {"kind": "eye-to-hand", **_pose_dict(world.T_base_camera_rough)}
        board_pose = _pose_dict(world.T_flange_board_rough)
    else:
        cam_mount, board_pose = _pose_dict(world.T_flange_camera_rough), _pose_dict(world.T_base_board_rough)
    cfg: dict[str, Any] = {
        "robot": {
            "address": robot_address,
            "urdf": str(world.urdf_path),
            "base_frame": world.base_frame,
            "flange_frame": world.flange_frame,
            "speed": SIM_SPEED,
            "accel": SIM_ACCEL,
            "joint_margin_deg": 2.0,
        },
        "camera": {"address": camera_address, "mount": cam_mount},
        "board": {**{k: v for k, v in b.to_dict().items() if k != "kind"}, "pose": board_pose},
        "plan": {"views": int(views), "standoff_m": float(standoff_m), "cone_deg": float(cone_deg), "seed": int(plan_seed)},
        "workspace": {"min_m": lo, "max_m": hi, "margin_m": 0.01},
        "settle": {"velocity_threshold": 0.002, "dwell_s": 0.15, "timeout_s": 5.0},
        "retries": {"capture": 1, "connect": 1},
    }
    if instrument_address is not None:
        cfg["instrument"] = {"address": instrument_address, "temperature_query": "MEAS:TEMP?"}
    return cfg


def config_toml(cfg: dict[str, Any], header: str = "") -> str:
    """Render a station config dict (two levels of tables) as TOML text."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            return repr(round(float(v), 9))
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} as TOML")

    out = [header.rstrip() + "\n"] if header else []

    def table(name: str, d: dict[str, Any]) -> None:
        out.append(f"\n[{name}]\n")
        subs = []
        for k, v in d.items():
            if isinstance(v, dict):
                subs.append((k, v))
            else:
                out.append(f"{k} = {val(v)}\n")
        for k, v in subs:
            table(f"{name}.{k}", v)

    for k, v in cfg.items():
        table(k, v)
    return "".join(out)


# ----------------------------------------------------------------------------------------------
# Building the station


def build_sim_station(
    robot: str = "sim",
    arm: str | None = None,
    seed: int = 0,
    time_scale: float = 20.0,
    *,
    views: int = 20,
    plan_seed: int = 0,
    host: str | None = None,
    world: SimWorld | None = None,
    instrument: bool = False,
    mount: str = EYE_IN_HAND,
) -> SimStation:
    """Build a simulated station (see the module docstring). robot: "sim", "ur" or "kuka"; arm: a
    fixture robot (default ur5e, kr6_r900 for kuka); time_scale: simulated s per wall s (RSI
    runs its 4 ms cycle time_scale times faster: keep it small, see DEFAULT_TIME_SCALE).
    world: the world the camera sees (default ``world_for(arm, seed, mount)``), e.g. a drifted one
    (``SimWorld.with_drift``); the controllers only use its nominal kinematics and limits.
    instrument: add the serial lighting / temperature instrument (its config read per shot);
    mount: "eye-in-hand" or "eye-to-hand" (the camera fixed in the cell, the board on the flange;
    every robot kind: the UR and KUKA simulators then start at the eye-to-hand world's home)."""
    if robot not in ROBOT_KINDS:
        raise AddressError(f"unknown simulated robot kind {robot!r} (known: {', '.join(ROBOT_KINDS)})")
    if mount not in (EYE_IN_HAND, EYE_TO_HAND):
        raise AddressError(f"unknown mount {mount!r} (choose from {EYE_IN_HAND}, {EYE_TO_HAND})")
    arm = arm or DEFAULT_ARM[robot]
    register_sim_schemes()
    world = world if world is not None else world_for(arm, seed, mount)
    clock = SimClock(time_scale)
    cam_address = sim_camera_address(arm, seed, mount)
    if robot == "sim":
        address = sim_address(arm, seed, time_scale, mount)
        sim = make_sim_robot(world, address, clock, seed)
        with _LOCK:
            _LIVE[(arm, seed, mount)] = sim
        camera = SimCamera(cam_address, world, sim.true_joints, clock=clock, seed=seed)
        cfg = station_config(world, address, cam_address, views=views, plan_seed=plan_seed, standoff_m=standoff_for(world))
        st = SimStation("sim", world, sim, camera, clock, cfg, address, sim_robot=sim)
        key = (arm, seed, mount)

        def forget() -> None:
            _LIVE.pop(key, None)

        st._closers.append(forget)
    elif robot == "ur":
        st = _build_ur(world, arm, seed, clock, cam_address, views, plan_seed, host)
    else:
        st = _build_kuka(world, arm, seed, clock, cam_address, views, plan_seed, host)
    if instrument:
        try:
            _add_instrument(st, seed)
        except BaseException:
            st.close()
            raise
    return st


# The simulated instrument answers at once; its driver waits this long (wall s) for a reply, so a
# silent instrument costs little time before the retry.
SIM_INSTRUMENT_TIMEOUT_S = 0.3


def _add_instrument(st: SimStation, seed: int) -> None:
    """The serial instrument on a pty behind the real serial driver, read once per shot."""
    from drivers.serial_instrument import SerialInstrument
    from mocks.serial_instrument import start_serial_simulator

    sim = start_serial_simulator(seed=seed)
    address = f"serial://{sim.port}?timeout={SIM_INSTRUMENT_TIMEOUT_S:g}"
    inst = SerialInstrument(address)
    st.serial_sim, st.instrument = sim, inst
    st.config["instrument"] = {"address": address, "temperature_query": "MEAS:TEMP?"}
    st._closers += [sim.stop, inst.close]


def _free_ur_host() -> str:
    """A 127.0.0.x address whose UR ports are all free (a UR controller's ports are fixed)."""
    import random

    from mocks.ur_controller import ports_free

    rng = random.SystemRandom()
    for _ in range(40):
        host = f"127.0.0.{rng.randint(20, 250)}"
        if ports_free(host):
            return host
    raise DriverError("no free 127.0.0.x address for a UR simulator (every candidate has its ports taken)")


def _build_ur(world, arm, seed, clock, cam_address, views, plan_seed, host) -> SimStation:
    """The real UR driver (ur_rtde) talking to the UR controller simulator in its own process; the
    camera renders from the simulator's true joints, shared through shared memory."""
    try:
        from drivers.ur import URRobot
        from mocks.ur_controller import start_ur_simulator
    except ImportError as e:
        raise DriverError(f"the UR simulated station needs drivers/ur.py and mocks/ur_controller/: {e}") from e
    if host in (None, "", "127.0.0.1"):
        host = _free_ur_host()
    # The controller builds the eye-in-hand world of (arm, seed) for its kinematics and limits (the
    # same robot either way); an eye-to-hand arm starts at its own world's home, the board in view.
    q0 = world.q_home if world.eye_to_hand else None
    try:
        handle = start_ur_simulator(host, time_scale=clock.time_scale, robot=arm, seed=seed, shared_state=True, q0=q0)
    except RuntimeError as e:
        raise DriverError(f"cannot start the UR simulator on {host}: {e}") from e
    shm = handle.shared_state
    robot = URRobot(f"ur://{host}")
    camera = SimCamera(cam_address, world, lambda: shm.read()[0], clock=clock, seed=seed)
    cfg = station_config(world, robot.address, cam_address, views=views, plan_seed=plan_seed, standoff_m=standoff_for(world))
    st = SimStation("ur", world, robot, camera, clock, cfg, robot.address, ur_sim=handle)
    st._closers += [handle.stop, robot.close]
    return st


def _build_kuka(world, arm, seed, clock, cam_address, views, plan_seed, host) -> SimStation:
    """The real KUKA RSI driver listening on loopback, the RSI controller simulator sending to it
    (a thread of this process); the camera renders from the simulator's true joints."""
    try:
        from drivers.kuka_rsi import KukaRsiRobot
        from mocks.kuka_rsi import start_kuka_simulator
    except ImportError as e:
        raise DriverError(f"the KUKA simulated station needs drivers/kuka_rsi.py and mocks/kuka_rsi.py: {e}") from e
    import os
    import time

    from mocks.shared_state import SharedJointState

    # The driver's default AXISCORR limits (+-90 deg about the RSI start pose, as in the usual
    # ros_rsi.rsi.xml): the acquisition plans within that envelope (KukaRsiRobot.joint_envelope).
    robot = KukaRsiRobot(f"kuka-rsi://{host or '127.0.0.1'}:0", loss_timeout_s=0.5)
    port = robot.listen()
    q0_deg = tuple(math.degrees(v) for v in world.q_home)
    # The controller runs in its own process (its own GIL, like a real KR C4: rendering here must
    # not make its replies late) and publishes its TRUE joints to shared memory for the camera.
    name = f"kukasim_{os.getpid()}_{time.monotonic_ns() % 10**9}"
    shm = SharedJointState.create(name, world.n_joints, world.q_home)
    try:
        sim = start_kuka_simulator(f"{host or '127.0.0.1'}:{port}", seed=seed, time_scale=clock.time_scale,
                                   q_start_deg=q0_deg, urdf=str(world.urdf_path), process=True, shared_state=name)
    except Exception as e:
        robot.close()
        shm.close()
        shm.unlink()
        raise DriverError(f"cannot start the KUKA RSI simulator for {robot.address}: {e}") from e
    camera = SimCamera(cam_address, world, lambda: shm.read()[0], clock=clock, seed=seed)
    cfg = station_config(world, robot.address, cam_address, views=views, plan_seed=plan_seed, standoff_m=standoff_for(world))
    st = SimStation("kuka", world, robot, camera, clock, cfg, robot.address, kuka_sim=sim)
    st._closers += [shm.unlink, shm.close, sim.close, robot.close]
    return st

SIM_TOML_HEADER = """# The simulated station's config (generated by mocks.sim_station.sim_config_toml; do not edit by
# hand - tests/mocks/test_sim_station.py checks it matches the simulated world of this seed).
# The board pose and camera mount are the world's ROUGH values, as an operator would measure them.
#   station acquire --config fixtures/stations/sim.toml --out /tmp/sim-ds
#   station robot status --config fixtures/stations/sim.toml"""


def sim_config_toml(arm: str = "ur5e", seed: int = 0, time_scale: float = 20.0, views: int = 20, urdf: str | None = None) -> str:
    """TOML text of the simulated station's config (fixtures/stations/sim.toml). urdf: the path to
    write for the URDF (default: relative to fixtures/stations/)."""
    world = world_for(arm, seed)
    cfg = station_config(world, sim_address(arm, seed, time_scale), f"sim://{arm}?seed={int(seed)}", views=views)
    cfg["robot"]["urdf"] = urdf or f"../robots/{world.urdf_path.name}"
    return config_toml(cfg, SIM_TOML_HEADER)
