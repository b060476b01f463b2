"""A simulated camera that sees what a standalone controller simulator's arm does.

``station sim ur`` and ``station sim kuka`` run a controller simulator in their own process; the
station then talks to it through the real drivers (ur_rtde, RSI over UDP), as it would to a real
controller. For the operator's whole workflow (status, acquire, calibrate) the station also needs
a camera on that arm. This module provides it without any new wire: the simulator publishes its
TRUE joints into a named shared-memory block (``mocks.shared_state``) and announces itself in a
small JSON file; the camera address names the simulator, the camera finds the announcement,
attaches to the block and renders the same simulated world (``mocks.world``, same arm and seed)
at those joints.

Addresses (registered as the ``simcam`` camera scheme by ``mocks.sim_station.register_sim_schemes``):

    simcam://ur/HOST          the UR simulator bound to HOST   (robot address ur://HOST)
    simcam://kuka/HOST:PORT   the KUKA RSI simulator sending to the driver at HOST:PORT
                              (robot address kuka-rsi://HOST:PORT)
    ...?mount=eye-to-hand     the same simulators started with ``--mount eye-to-hand``: the
                              camera stands fixed in the cell, the board rides on the flange

The camera renders the world its simulator announces; an address whose mount (eye-in-hand
unless ``?mount=`` says otherwise) is not the simulator's is refused on ``open()``, so a config
cannot calibrate one setup on images of the other.

Announcements live in ``$XDG_RUNTIME_DIR/station-sim/`` (else ``/tmp/station-sim-<uid>/``), one
file per simulator (``ur-127.0.0.2.json``, ``kuka-127.0.0.1-49152.json``) holding
``{"kind", "key", "arm", "seed", "time_scale", "shared_state", "pid", "mount"}`` (no "mount":
eye-in-hand); the simulator removes it
when it stops, and a file whose process is gone counts as absent.

``standalone_config(kind, mount=...)`` is the station config for such a simulator (the world's ROUGH
board pose and camera mount, as for ``fixtures/stations/sim.toml``); ``fixtures/stations/ur_sim.toml``,
``kuka_sim.toml`` and their eye-to-hand twins ``ur_sim_eye_to_hand.toml``,
``kuka_sim_eye_to_hand.toml`` are its output (``standalone_config_toml``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from drivers.errors import AddressError, DriverError
from mocks.motion import SimClock
from mocks.sim_camera import SimCamera
from mocks.world import EYE_IN_HAND, EYE_TO_HAND, MOUNTS

KINDS = ("ur", "kuka")
DEFAULT_ARM = {"ur": "ur5e", "kuka": "kr6_r900"}
DEFAULT_ROBOT_ADDRESS = {"ur": "ur://127.0.0.2", "kuka": "kuka-rsi://127.0.0.1:49152"}
START_HINT = {"ur": "station sim ur --host {key}", "kuka": "station sim kuka --host {host} --port {port}"}
CONFIG_NAME = {EYE_IN_HAND: "{kind}_sim.toml", EYE_TO_HAND: "{kind}_sim_eye_to_hand.toml"}


def announcement_dir() -> Path:
    """Where running simulators announce themselves (created on demand, private to the user)."""
    run = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(run) / "station-sim" if run and Path(run).is_dir() else Path(tempfile.gettempdir()) / f"station-sim-{os.getuid()}"
    return base


def sim_key(kind: str, robot_address: str) -> str:
    """The simulator's key from the robot address it serves: HOST (UR) or HOST:PORT (KUKA)."""
    u = urlsplit(robot_address if "://" in robot_address else f"x://{robot_address}")
    host = u.hostname or "127.0.0.1"
    if kind == "ur":
        return host
    return f"{host}:{u.port or 49152}"


def camera_address(kind: str, key: str, mount: str = EYE_IN_HAND) -> str:
    """simcam://ur/HOST or simcam://kuka/HOST:PORT (eye-to-hand: ...?mount=eye-to-hand)."""
    return f"simcam://{kind}/{key}" + ("" if mount == EYE_IN_HAND else f"?mount={mount}")


def announcement_path(kind: str, key: str) -> Path:
    return announcement_dir() / f"{kind}-{key.replace(':', '-')}.json"


def shared_state_name(kind: str, key: str) -> str:
    """A fresh shared-memory name for one simulator run (the pid keeps runs apart)."""
    return f"station-sim-{kind}-{key.replace(':', '-').replace('.', '_')}-{os.getpid()}"


def announce(kind: str, key: str, *, arm: str, seed: int, time_scale: float, shared_state: str,
             mount: str = EYE_IN_HAND) -> Path:
    """Write the announcement of a running simulator (atomically); returns its path. mount: the
    world it simulates, "eye-in-hand" or "eye-to-hand"."""
    d = announcement_dir()
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = announcement_path(kind, key)
    rec = {"kind": kind, "key": key, "arm": arm, "seed": int(seed), "time_scale": float(time_scale),
           "shared_state": shared_state, "pid": os.getpid(), "mount": mount}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(rec) + "\n")
    os.replace(tmp, path)
    return path


def withdraw(path: Path) -> None:
    """Remove an announcement (only one of this process)."""
    try:
        if json.loads(path.read_text()).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def find_simulator(kind: str, key: str) -> dict[str, Any] | None:
    """The announcement of a running simulator, or None (absent, unreadable, or its process gone)."""
    try:
        rec = json.loads(announcement_path(kind, key).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or not _alive(int(rec.get("pid", -1))):
        return None
    return rec


def parse_camera_address(address: str) -> tuple[str, str, str]:
    """(kind, key, mount) of simcam://KIND/KEY[?mount=eye-to-hand] (mount: eye-in-hand unless said)."""
    u = urlsplit(address)
    kind = u.netloc
    key = u.path.strip("/")
    if u.scheme != "simcam" or kind not in KINDS or not key:
        raise AddressError(
            f"camera {address!r}: expected simcam://ur/HOST or simcam://kuka/HOST:PORT (the simulator it looks at)"
        )
    opts = parse_qs(u.query, keep_blank_values=True)
    unknown = sorted(set(opts) - {"mount"})
    if unknown:
        raise AddressError(f"camera {address!r}: unknown option {unknown[0]!r} (simcam:// takes ?mount=eye-to-hand only)")
    mount = opts.get("mount", [EYE_IN_HAND])[-1]
    if mount not in MOUNTS:
        raise AddressError(f"camera {address!r}: mount must be one of {', '.join(MOUNTS)}, got {mount!r}")
    return kind, key, mount


class StandaloneSimCamera(SimCamera):
    """A SimCamera whose true joints come from a standalone simulator's shared state. ``open()``
    finds the simulator (DriverError naming it and how to start it when none runs)."""

    def __init__(self, address: str, **kw: Any) -> None:
        self.kind, self.key, self.mount = parse_camera_address(address)
        self._kw = kw
        self._shm: Any = None
        self.address = address
        self._open = False
        self.frames = 0

    def _start_hint(self) -> str:
        host, _, port = self.key.partition(":")
        return START_HINT[self.kind].format(key=self.key, host=host, port=port or 49152)

    def open(self) -> None:
        from mocks.shared_state import SharedJointState
        from mocks.sim_station import world_for

        rec = find_simulator(self.kind, self.key)
        if rec is None:
            what = "UR simulator on" if self.kind == "ur" else "KUKA RSI simulator for the driver at"
            raise DriverError(f"camera {self.address}: no {what} {self.key} is running; start it first: {self._start_hint()}")
        theirs = str(rec.get("mount", EYE_IN_HAND))
        if theirs != self.mount:
            # Images of one setup calibrated as the other would fail far from here, and unclearly.
            fix = (f"use camera address {camera_address(self.kind, self.key, theirs)} with [camera.mount] kind = "
                   f"\"{theirs}\"" + (f" (fixtures/stations/{CONFIG_NAME[theirs].format(kind=self.kind)})"))
            start = self._start_hint() + ("" if self.mount == EYE_IN_HAND else f" --mount {self.mount}")
            raise DriverError(f"camera {self.address}: the simulator on {self.key} simulates the {theirs} station, "
                              f"this address the {self.mount} one; {fix}, or restart the simulator: {start}")
        try:
            self._shm = SharedJointState.attach(str(rec["shared_state"]), timeout_s=1.0)
        except (FileNotFoundError, ValueError, KeyError) as e:
            raise DriverError(f"camera {self.address}: cannot read the simulator's joints: {e}") from e
        world = world_for(str(rec["arm"]), int(rec["seed"]), theirs)
        shm = self._shm
        super().__init__(self.address, world, lambda: shm.read()[0], clock=SimClock(float(rec["time_scale"])),
                         seed=int(rec["seed"]), **self._kw)
        self._open = True

    def intrinsics(self):
        if not hasattr(self, "world"):
            raise DriverError(f"camera {self.address}: not open; call open() first")
        return self.world.camera

    def close(self) -> None:
        self._open = False
        if self._shm is not None:
            self._shm.close()
            self._shm = None


def open_standalone_camera(address: str, **options: Any) -> StandaloneSimCamera:
    """Registry factory of the simcam:// scheme (the camera connects on ``open()``)."""
    return StandaloneSimCamera(address, **options)


# ----------------------------------------------------------------------------------------------
# The station configs of the standalone simulators (fixtures/stations/ur_sim.toml, kuka_sim.toml,
# ur_sim_eye_to_hand.toml, kuka_sim_eye_to_hand.toml)

TOML_HEADER = """# The station config for the standalone {what} simulator with its simulated camera (generated
# by mocks.standalone_camera.standalone_config_toml; do not edit by hand - tests check it). It
# talks to the simulator through the real driver, as to a real controller:
#   {sim_cmd}# in another terminal, or in the background
#   station robot status --config fixtures/stations/{config}
#   station acquire --config fixtures/stations/{config} --out /tmp/{ds}-ds --yes
#   station calibrate /tmp/{ds}-ds
# The board pose and camera mount are the simulated world's ROUGH values (arm {arm}, seed {seed}).{setup}"""

E2H_SETUP = """
# Eye-to-hand: the camera stands fixed in the cell ([camera.mount] is its pose in the base frame)
# and the board rides on the flange ([board.pose] is its pose on the flange)."""


def standalone_config(kind: str, *, robot_address: str | None = None, seed: int = 0, views: int = 20,
                      urdf: str | None = None, mount: str = EYE_IN_HAND) -> dict[str, Any]:
    """The station config (TOML schema of station/config.py, as a dict) for the standalone simulator
    of kind "ur" or "kuka" at robot_address (default ur://127.0.0.2, kuka-rsi://127.0.0.1:49152);
    mount "eye-to-hand": for the simulator started with ``--mount eye-to-hand``."""
    from mocks.sim_station import standoff_for, station_config, world_for

    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if mount not in MOUNTS:
        raise ValueError(f"mount must be one of {MOUNTS}, got {mount!r}")
    robot_address = robot_address or DEFAULT_ROBOT_ADDRESS[kind]
    world = world_for(DEFAULT_ARM[kind], seed, mount)
    cfg = station_config(world, robot_address, camera_address(kind, sim_key(kind, robot_address), mount), views=views,
                         standoff_m=standoff_for(world))
    cfg["robot"]["urdf"] = urdf or f"../robots/{world.urdf_path.name}"
    return cfg


def standalone_config_toml(kind: str, **kw: Any) -> str:
    """TOML text of ``standalone_config`` (fixtures/stations/<kind>_sim.toml, with mount="eye-to-hand"
    <kind>_sim_eye_to_hand.toml)."""
    from mocks.sim_station import config_toml

    cfg = standalone_config(kind, **kw)
    what = {"ur": "UR e-Series controller", "kuka": "KUKA KR C4 RSI"}[kind]
    mount = kw.get("mount", EYE_IN_HAND)
    e2h = mount == EYE_TO_HAND
    sim_cmd = f"station sim {kind} --mount eye-to-hand &  " if e2h else f"station sim {kind} &" + " " * 21
    header = TOML_HEADER.format(what=what, sim_cmd=sim_cmd, config=CONFIG_NAME[mount].format(kind=kind),
                                ds=f"{kind}-e2h" if e2h else kind, arm=DEFAULT_ARM[kind], seed=kw.get("seed", 0),
                                setup=E2H_SETUP if e2h else "")
    return config_toml(cfg, header)


def true_joints_now(kind: str, key: str) -> np.ndarray:
    """The running simulator's true joints (rad), for tests and checks."""
    from mocks.shared_state import SharedJointState

    rec = find_simulator(kind, key)
    if rec is None:
        raise DriverError(f"no {kind} simulator {key} is running")
    with SharedJointState.attach(str(rec["shared_state"])) as s:
        return s.read()[0].copy()
