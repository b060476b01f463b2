"""Station config: one TOML file describing the devices, the board, the motion limits and the plan.

``load_config(path)`` reads it with ``tomllib`` into frozen dataclasses, validating every key; a
mistake raises ``ConfigError`` naming the file and the ``[section] key`` at fault. SI units inside
(m, rad, rad/s, rad/s^2, s). At the edge, keys may carry a unit suffix instead and are converted:
``speed_deg`` (deg/s), ``accel_deg`` (deg/s^2), ``cone_deg``, ``standoff_mm``, ``square_mm``, ...
Giving both forms of one key is an error. Relative paths are relative to the config file.

Layout (see fixtures/stations/ur5e_example.toml for a commented hardware example)::

    [robot]       address, urdf, base_frame, flange_frame, speed|speed_deg, accel|accel_deg,
                  joint_margin|joint_margin_deg, realtime_priority
    [camera]      address, exposure_us, iso, focus, [camera.intrinsics] (optional), [camera.mount]
    [instrument]  address, temperature_query                       (optional section)
    [board]       file | (kind = "charuco" | "chessboard", squares, square_m|square_mm,
                  marker_m|marker_mm, dictionary, legacy: ChArUco only), [board.detection], [board.pose]
    [plan]        views, standoff_m|standoff_mm, cone|cone_deg, seed, min_corners,
                  table_z_m|table_z_mm, order
    [workspace]   min_m, max_m, margin_m                (an axis-aligned box in the base frame)
    [settle]      velocity_threshold|velocity_threshold_deg, dwell_s, timeout_s
    [retries]     capture, connect, instrument  (extra attempts of calls that are safe to repeat)

``[board.pose]`` (rough T_base_board) and ``[camera.mount]`` (rough T_flange_camera) take
``xyz_m`` (or ``xyz_mm``) and ``rpy_deg`` (or ``rpy``, rad): URDF convention, fixed-axis roll
about x, then pitch about y, then yaw about z, i.e. R = Rz(yaw) Ry(pitch) Rx(roll).

``[camera.mount] kind``: "eye-in-hand" (default: the camera on the flange, the board fixed in the
cell) or "eye-to-hand" (the camera fixed in the cell, the board on the flange). Eye-to-hand, the
two rough poses swap roles: ``[camera.mount]`` is the camera in the base frame (rough
T_base_camera) and ``[board.pose]`` the board on the flange (rough T_flange_board; left out, the
acquisition estimates it from a first detection at the start pose).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.se3 import R_to_rpy, make_T, rpy_to_R  # rpy: one home, re-exported here
from calib.workspace import WorkspaceBox as WorkspaceBox  # the box's one home (the planner checks paths against it too)
from drivers.protocols import CameraSettings, JsonObject, JsonValue
from station.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

F64 = NDArray[np.float64]
Vec3 = tuple[float, float, float]

DEG = math.pi / 180.0
MOUNT_KINDS = ("eye-in-hand", "eye-to-hand")  # [camera.mount] kind

# Views planned when nothing says otherwise (the config's [plan] views, `--sim`, `station demo`):
# the method's split of 15 identification and 5 held-out verification shots.
DEFAULT_VIEWS = 20


@dataclass(frozen=True)
class Pose:
    """A rough pose from the config. xyz_m: (3,) m; rpy: (3,) rad (URDF roll-pitch-yaw)."""

    xyz_m: tuple[float, float, float]
    rpy: tuple[float, float, float]

    @property
    def T(self) -> F64:
        """(4, 4) transform."""
        return make_T(rpy_to_R(self.rpy), self.xyz_m)

    @staticmethod
    def from_T(T: F64) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        x, y, z = (float(v) for v in T[:3, 3])
        return Pose((x, y, z), R_to_rpy(T[:3, :3]))

    def to_dict(self) -> JsonObject:
        return {"xyz_m": list(self.xyz_m), "rpy_deg": [v / DEG for v in self.rpy]}


@dataclass(frozen=True)
class RobotConfig:
    """address: driver address; urdf: nominal URDF; speed: rad/s and accel: rad/s^2 caps for every
    station move; joint_margin: rad kept away from the URDF's joint limits; realtime_priority:
    SCHED_FIFO priority (1..99) for the driver's real-time loop (KUKA RSI: its 4 ms replies), with
    its memory locked; 0 = normal scheduling. The station says at the start whether it was granted
    (it needs root, CAP_SYS_NICE / CAP_IPC_LOCK or rtprio / memlock limits)."""

    address: str
    urdf: Path
    base_frame: str = "base_link"
    flange_frame: str = "tool0"
    speed: float = 0.5
    accel: float = 1.0
    joint_margin: float = 2 * DEG
    realtime_priority: int = 0


@dataclass(frozen=True)
class CameraConfig:
    """address: driver address; settings: manual capture settings; intrinsics: overrides the
    device's factory intrinsics when given; mount: rough T_flange_camera (eye-to-hand: rough
    T_base_camera); kind: "eye-in-hand" | "eye-to-hand" (``[camera.mount] kind``)."""

    address: str
    settings: CameraSettings
    intrinsics: CameraModel | None
    mount: Pose
    kind: str = "eye-in-hand"

    @property
    def eye_to_hand(self) -> bool:
        return self.kind == "eye-to-hand"


@dataclass(frozen=True)
class InstrumentConfig:
    """A serial instrument read once per shot; temperature_query returns degrees Celsius."""

    address: str
    temperature_query: str = "MEAS:TEMP?"


@dataclass(frozen=True)
class BoardConfig:
    """spec: the ChArUco board; source: "inline" or the board file's path; pose: rough T_base_board
    (eye-to-hand: rough T_flange_board), or None when the config leaves ``[board.pose]`` out: the
    acquisition then estimates it from a first detection at the operator's start pose (and saves
    the estimate in the dataset)."""

    spec: BoardSpec
    source: str
    pose: Pose | None


@dataclass(frozen=True)
class PlanConfig:
    """views: how many views to plan; standoff_m: camera-board distance, m; cone: half-angle of the
    cone of viewing directions around the board normal, rad; seed: planner's random seed;
    min_corners: corners a planned view must show; table_z_m: table plane height in the base frame
    (the planner keeps the arm above it), m; order: reorder the views for short joint travel."""

    views: int = DEFAULT_VIEWS
    standoff_m: float = 0.3
    cone: float = 30 * DEG
    seed: int = 0
    min_corners: int = 20
    table_z_m: float = 0.0
    order: bool = True


@dataclass(frozen=True)
class SettleConfig:
    """The arm counts as settled once every |joint velocity| < velocity_threshold (rad/s) for
    dwell_s seconds; timeout_s bounds the wait."""

    velocity_threshold: float = 0.002
    dwell_s: float = 0.2
    timeout_s: float = 5.0


@dataclass(frozen=True)
class RetryConfig:
    """The station's one retry policy: extra attempts of each kind of device call that is safe to
    repeat. capture: a capture that failed, showed no board or a stale frame; connect: connecting
    a device; instrument: an instrument query (garbled or missing reply). Moves are never repeated."""

    capture: int = 1
    connect: int = 1
    instrument: int = 1


@dataclass(frozen=True)
class StationConfig:
    """A whole station. source: the file it came from (for messages)."""

    source: str
    robot: RobotConfig
    camera: CameraConfig
    board: BoardConfig
    plan: PlanConfig
    workspace: WorkspaceBox
    settle: SettleConfig = field(default_factory=SettleConfig)
    retries: RetryConfig = field(default_factory=RetryConfig)
    instrument: InstrumentConfig | None = None
    workspace_margin_m: float = 0.0
    acceptance: AcceptanceConfig = field(default_factory=lambda: AcceptanceConfig())

    @property
    def simulated(self) -> bool:
        """True when the robot is the in-process simulator (no confirmation needed before motion)."""
        return urlsplit(self.robot.address).scheme == "sim"

    def to_dict(self) -> JsonObject:
        """A JSON/TOML-compatible dict in SI keys that ``parse_config`` reads back to an equal config
        (paths absolute). Stored in the dataset so ``--resume`` needs no config file."""
        mount = self.camera.mount.to_dict()
        if self.camera.eye_to_hand:
            mount["kind"] = self.camera.kind
        cam: JsonObject = {"address": self.camera.address, "mount": mount}
        s = self.camera.settings
        for k in ("exposure_us", "iso", "focus"):
            if getattr(s, k) is not None:
                cam[k] = getattr(s, k)
        if self.camera.intrinsics is not None:
            m = self.camera.intrinsics
            cam["intrinsics"] = {
                "width": m.width,
                "height": m.height,
                "fx": float(m.K[0, 0]),
                "fy": float(m.K[1, 1]),
                "cx": float(m.K[0, 2]),
                "cy": float(m.K[1, 2]),
                "skew": float(m.K[0, 1]),
                "dist": [float(v) for v in m.dist],
            }
        b = self.board.spec
        d: JsonObject = {
            "robot": {
                "address": self.robot.address,
                "urdf": str(self.robot.urdf),
                "base_frame": self.robot.base_frame,
                "flange_frame": self.robot.flange_frame,
                "speed": self.robot.speed,
                "accel": self.robot.accel,
                "joint_margin": self.robot.joint_margin,
                "realtime_priority": self.robot.realtime_priority,
            },
            "camera": cam,
            "board": {
                **{k: v for k, v in b.to_dict().items() if not (k == "kind" and v == "charuco")},
                **({"pose": self.board.pose.to_dict()} if self.board.pose is not None else {}),
            },
            "plan": {
                "views": self.plan.views,
                "standoff_m": self.plan.standoff_m,
                "cone": self.plan.cone,
                "seed": self.plan.seed,
                "min_corners": self.plan.min_corners,
                "table_z_m": self.plan.table_z_m,
                "order": self.plan.order,
            },
            "workspace": {
                "min_m": list(self.workspace.min_m),
                "max_m": list(self.workspace.max_m),
                "margin_m": self.workspace_margin_m,
            },
            "settle": {
                "velocity_threshold": self.settle.velocity_threshold,
                "dwell_s": self.settle.dwell_s,
                "timeout_s": self.settle.timeout_s,
            },
            "retries": {"capture": self.retries.capture, "connect": self.retries.connect,
                        "instrument": self.retries.instrument},
        }
        if self.instrument is not None:
            d["instrument"] = {
                "address": self.instrument.address,
                "temperature_query": self.instrument.temperature_query,
            }
        d["acceptance"] = self.acceptance.to_dict()  # a dataset carries the thresholds of its acquisition
        return d


# ----------------------------------------------------------------------------------------------
# Parsing


def _default(cls: type[DataclassInstance], name: str) -> Any:
    """The dataclass default of cls.name: every config default is written once, on its dataclass.
    (Untyped: the field's type, which mypy cannot look up by name; the accessor it goes to checks it.)"""
    (f,) = [f for f in fields(cls) if f.name == name]
    return f.default


class _Section:
    """One table of the TOML file, tracking which keys were read so unknown keys can be reported."""

    def __init__(self, data: object, source: str, name: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: [{name}] must be a table, got {type(data).__name__}")
        self.data: Mapping[str, object] = data
        self.source = source
        self.name = name
        self.known: set[str] = set()

    def where(self, key: str) -> str:
        if not self.name:  # the top level: keys are sections
            return f"{self.source}: [{key}]"
        return f"{self.source}: [{self.name}] {key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: object = None, required: bool = False) -> object:
        self.known.add(key)
        if key not in self.data:
            if required:
                raise ConfigError(f"{self.where(key)} missing (required)" if not self.name else f"{self.where(key)}: missing (required)")
            return default
        return self.data[key]

    def sub(self, key: str, required: bool = False) -> _Section | None:
        v = self.raw(key, required=required)
        if v is None:
            return None
        return _Section(v, self.source, f"{self.name}.{key}" if self.name else key)

    # The typed accessors: with a default, or required, the value is there (else ConfigError), so
    # the overloads say it is not None; only an optional key without a default may be None.
    @overload
    def string(self, key: str, default: str, required: bool = False) -> str: ...
    @overload
    def string(self, key: str, default: None = None, *, required: Literal[True]) -> str: ...
    @overload
    def string(self, key: str, default: None = None, required: bool = False) -> str | None: ...
    def string(self, key: str, default: str | None = None, required: bool = False) -> str | None:
        v = self.raw(key, default, required)
        if v is not None and not isinstance(v, str):
            raise ConfigError(f"{self.where(key)}: expected a string, got {v!r}")
        if isinstance(v, str) and required and not v.strip():
            raise ConfigError(f"{self.where(key)}: must not be empty")
        return v

    def number(self, key: str, v: object) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ConfigError(f"{self.where(key)}: expected a finite number, got {v!r}")
        return float(v)

    @overload
    def integer(self, key: str, default: int, required: bool = False, minimum: int | None = None) -> int: ...
    @overload
    def integer(self, key: str, default: None = None, *, required: Literal[True], minimum: int | None = None) -> int: ...
    @overload
    def integer(
        self, key: str, default: None = None, required: bool = False, minimum: int | None = None
    ) -> int | None: ...
    def integer(self, key: str, default: int | None = None, required: bool = False, minimum: int | None = None) -> int | None:
        v = self.raw(key, default, required)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{self.where(key)}: expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise ConfigError(f"{self.where(key)}: must be >= {minimum}, got {v}")
        return int(v)

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{self.where(key)}: expected true or false, got {v!r}")
        return v

    def _pick(self, key: str, units: Mapping[str, float], required: bool) -> tuple[str, float] | None:
        """The one key among ``key + suffix`` that is given, with its SI factor; None if none is
        (ConfigError if required, or if several are)."""
        given = [(key + suf, f) for suf, f in units.items() if (key + suf) in self.data]
        for suf in units:
            self.known.add(key + suf)
        if len(given) > 1:
            names = " and ".join(k for k, _ in given)
            raise ConfigError(f"{self.source}: [{self.name}] gives both {names}; keep one")
        if not given:
            if required:
                alts = ", ".join(key + s for s in units)
                raise ConfigError(f"{self.where(key)}: missing (required; give one of {alts})")
            return None
        return given[0]

    @overload
    def quantity(
        self, key: str, units: Mapping[str, float], default: float, required: bool = False,
        positive: bool = False, nonnegative: bool = False,
    ) -> float: ...
    @overload
    def quantity(
        self, key: str, units: Mapping[str, float], default: None = None, *, required: Literal[True],
        positive: bool = False, nonnegative: bool = False,
    ) -> float: ...
    @overload
    def quantity(
        self, key: str, units: Mapping[str, float], default: None = None, required: bool = False,
        positive: bool = False, nonnegative: bool = False,
    ) -> float | None: ...
    def quantity(
        self,
        key: str,
        units: Mapping[str, float],
        default: float | None = None,
        required: bool = False,
        positive: bool = False,
        nonnegative: bool = False,
    ) -> float | None:
        """A scalar given under ``key`` (SI) or one suffixed key of ``units`` (suffix -> SI factor)."""
        picked = self._pick(key, units, required)
        if picked is None:
            return default
        k, factor = picked
        v = self.number(k, self.data[k]) * factor
        if positive and not v > 0:
            raise ConfigError(f"{self.where(k)}: must be > 0, got {self.data[k]!r}")
        if nonnegative and v < 0:
            raise ConfigError(f"{self.where(k)}: must be >= 0, got {self.data[k]!r}")
        return v

    @overload
    def vector3(self, key: str, units: Mapping[str, float], default: Vec3, required: bool = False) -> Vec3: ...
    @overload
    def vector3(self, key: str, units: Mapping[str, float], default: None = None, *, required: Literal[True]) -> Vec3: ...
    @overload
    def vector3(
        self, key: str, units: Mapping[str, float], default: None = None, required: bool = False
    ) -> Vec3 | None: ...
    def vector3(
        self, key: str, units: Mapping[str, float], default: Vec3 | None = None, required: bool = False
    ) -> Vec3 | None:
        """A list of 3 numbers under ``key`` or one suffixed key of ``units``, in SI."""
        picked = self._pick(key, units, required)
        if picked is None:
            return default
        k, factor = picked
        v = self.data[k]
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            raise ConfigError(f"{self.where(k)}: expected a list of 3 numbers, got {v!r}")
        x, y, z = (self.number(k, c) * factor for c in v)
        return (x, y, z)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.known)
        if unknown:
            known = ", ".join(sorted(self.known))
            where = f"[{self.name}] unknown key" if self.name else "unknown section"
            raise ConfigError(f"{self.source}: {where} {unknown[0]!r} (known: {known})")


_ANGLE = {"": 1.0, "_deg": DEG}
_RATE = {"": 1.0, "_deg": DEG}  # rad/s or deg/s; rad/s^2 or deg/s^2
_LENGTH = {"_m": 1.0, "_mm": 1e-3}
_LENGTH_BARE = {"": 1.0, "_m": 1.0, "_mm": 1e-3}


# Values plausible only in other units: said with what was probably meant, as the dataset says
# "were degrees written instead of radians?". A value is suspect when it is outside the plausible
# range [lo, hi] in the unit given and inside it in the other unit.


def _given(sec: _Section, key: str, units: Mapping[str, float]) -> tuple[str, float] | None:
    for suf, f in units.items():
        if key + suf in sec.data:
            return key + suf, f
    return None


def _fmt(v: object) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _scaled(v: object, f: float) -> JsonValue:
    """v (a number or list of numbers, already checked by the accessor that read it) times f."""
    if isinstance(v, (list, tuple)):
        return [_scaled(x, f) for x in v]
    assert isinstance(v, (int, float)), v
    return round(float(v) * f, 9)


def _suspect_length(sec: _Section, key: str, units: Mapping[str, float], size_m: float, lo: float, hi: float, what: str) -> None:
    """ConfigError when size_m (the largest magnitude given, m) is plausible only in the other unit."""
    g = _given(sec, key, units)
    if g is None or lo <= size_m <= hi:
        return
    k, f = g
    raw = sec.data[k]
    if f == 1.0 and size_m > hi and lo <= size_m * 1e-3 <= hi:  # metres given, millimetres meant
        meant = f"{key}_mm = {_fmt(raw)} (or {key}_m = {_fmt(_scaled(raw, 1e-3))})"
        unit = "millimetres"
    elif f == 1e-3 and size_m < lo and size_m * 1e3 <= hi:  # millimetres given, metres meant
        meant = f"{key}_m = {_fmt(raw)} (or {key}_mm = {_fmt(_scaled(raw, 1e3))})"
        unit = "metres"
    else:
        return
    raise ConfigError(
        f"{sec.where(k)} = {_fmt(raw)}: {size_m:g} m is not a plausible {what} (expected {lo:g} to {hi:g} m); "
        f"were {unit} meant? write {meant}"
    )


def _suspect_angle(sec: _Section, key: str, v_rad: float, lo: float, hi: float, what: str) -> None:
    """ConfigError when an angle (rad) is plausible only if the other unit (deg or rad) was meant."""
    g = _given(sec, key, _ANGLE)
    if g is None or lo <= v_rad <= hi:
        return
    k, f = g
    raw = sec.data[k]
    if f == 1.0 and v_rad > hi and lo <= v_rad * DEG <= hi:
        meant, unit = f"{key}_deg = {_fmt(raw)}", "degrees"
    elif f == DEG and v_rad < lo and lo <= v_rad / DEG <= hi:
        meant, unit = f"{key} = {_fmt(raw)} (rad) or {key}_deg = {_fmt(_scaled(raw, 1 / DEG))}", "radians"
    else:
        return
    raise ConfigError(
        f"{sec.where(k)} = {_fmt(raw)}: {v_rad / DEG:g} deg is not a plausible {what} "
        f"(expected {lo / DEG:g} to {hi / DEG:g} deg); were {unit} meant? write {meant}"
    )


def _radian_key_hint(sec: _Section, key: str, cap: float, deg_unit: str) -> str:
    """"; were deg/s meant? write speed_deg = 30" when a bare (rad) key is over its cap only in rad."""
    if key not in sec.data:
        return ""
    raw = sec.data[key]
    if isinstance(raw, (int, float)) and not isinstance(raw, bool) and float(raw) * DEG <= cap:
        return f"; were {deg_unit} meant? write {key}_deg = {_fmt(raw)}"
    return ""


_RADIAN_LANDMARKS = (math.pi / 2, math.pi, 3 * math.pi / 2, 2 * math.pi)


def _suspect_rpy(sec: _Section, rpy: tuple[float, ...]) -> None:
    """Radians in rpy_deg (e.g. [3.1416, 0, 1.5708]) or degrees in rpy (e.g. [180, 0, 90])."""
    if "rpy_deg" in sec.data:
        deg = [v / DEG for v in rpy]
        small = all(abs(v) <= 2 * math.pi + 0.01 for v in deg)
        # Near pi or 2 pi (a camera turned about 180 deg, e.g. 3.0958 = 177.4 deg), or within 0.01
        # of pi/2 or 3 pi/2 (1.57, 4.71: what a person writes meaning radians); a small real angle
        # in degrees such as -1.52 is not taken for radians.
        landmark = [v for v in deg if any(abs(abs(v) - m) < (0.06 if m in (math.pi, 2 * math.pi) else 0.01)
                                          for m in _RADIAN_LANDMARKS)]
        if small and landmark and max(abs(v) for v in deg) > 1.0:
            raw = sec.data["rpy_deg"]
            raise ConfigError(
                f"{sec.where('rpy_deg')} = {_fmt(raw)}: {landmark[0]:g} looks like radians "
                f"({landmark[0] / math.pi:.2g} pi); were radians meant? write rpy = {_fmt(raw)} "
                f"or rpy_deg = {_fmt([round(v * 180 / math.pi, 4) for v in deg])}"
            )
    elif "rpy" in sec.data and any(abs(v) > 2 * math.pi + 0.01 for v in rpy):
        raw = sec.data["rpy"]
        raise ConfigError(
            f"{sec.where('rpy')} = {_fmt(raw)}: angles beyond 2 pi rad; were degrees meant? write rpy_deg = {_fmt(raw)}"
        )


def _address(sec: _Section, key: str = "address") -> str:
    a = sec.string(key, required=True)
    assert a is not None
    if not urlsplit(a).scheme:
        raise ConfigError(f"{sec.where(key)}: {a!r} has no scheme (expected e.g. 'ur://192.168.1.10')")
    return a


@overload
def _path(sec: _Section, key: str, base_dir: Path, required: Literal[True] = True) -> Path: ...
@overload
def _path(sec: _Section, key: str, base_dir: Path, required: bool) -> Path | None: ...
def _path(sec: _Section, key: str, base_dir: Path, required: bool = True) -> Path | None:
    s = sec.string(key, required=required)
    if s is None:
        return None
    p = Path(s).expanduser()
    if not p.is_absolute():
        p = base_dir / p
    if not p.is_file():
        raise ConfigError(f"{sec.where(key)}: file {str(p)!r} does not exist")
    return p.resolve()


def _pose(sec: _Section | None, source: str, name: str, reach_m: float) -> Pose:
    """A rough pose; reach_m: the largest plausible distance of its origin (m)."""
    if sec is None:
        raise ConfigError(f"{source}: [{name}] missing (required: xyz_m and rpy_deg)")
    xyz = sec.vector3("xyz", _LENGTH, required=True)
    rpy = sec.vector3("rpy", _ANGLE, default=(0.0, 0.0, 0.0))
    sec.finish()
    _suspect_length(sec, "xyz", _LENGTH, max(abs(v) for v in xyz), 0.0, reach_m, "offset")
    _suspect_rpy(sec, rpy)
    return Pose(xyz, rpy)


def _board_fields(sec: _Section) -> BoardSpec:
    kind = sec.string("kind", "charuco")
    if kind not in ("charuco", "chessboard"):
        raise ConfigError(f"{sec.where('kind')}: unknown board kind {kind!r} (charuco or chessboard)")
    det = sec.sub("detection")
    detection = dict(det.data) if det is not None else {}
    squares = sec.raw("squares", required=True)
    if (
        not isinstance(squares, (list, tuple))
        or len(squares) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in squares)
    ):
        raise ConfigError(f"{sec.where('squares')}: expected [columns, rows] integers, got {squares!r}")
    square = sec.quantity("square", _LENGTH, required=True, positive=True)
    where = f"{sec.source}: [{sec.name}.detection]" if det is not None else f"{sec.source}: [{sec.name}]"
    if kind == "chessboard":
        try:
            return BoardSpec.chessboard((int(squares[0]), int(squares[1])), float(square), detection)
        except ValueError as e:
            raise ConfigError(f"{where if 'detection' in str(e) else f'{sec.source}: [{sec.name}]'} {e}") from e
    marker = sec.quantity("marker", _LENGTH, required=True, positive=True)
    _suspect_length(sec, "square", _LENGTH, float(square or 0), 0.001, 0.5, "ChArUco square size")
    _suspect_length(sec, "marker", _LENGTH, float(marker or 0), 0.001, 0.5, "ChArUco marker size")
    dictionary = sec.string("dictionary", required=True)
    legacy = sec.boolean("legacy", False)
    try:
        return BoardSpec((int(squares[0]), int(squares[1])), square, marker, dictionary, legacy,
                         detection=tuple(detection.items()))
    except ValueError as e:
        raise ConfigError(f"{where if 'detection' in str(e) else f'{sec.source}: [{sec.name}]'} {e}") from e


def _board_file(path: Path, where: str) -> BoardSpec:
    """A board file: TOML or JSON holding the dataset's board block fields (possibly under "board")."""
    try:
        text = path.read_text()
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{where}: cannot read board file {str(path)!r}: {e}") from e
    if isinstance(data, Mapping) and "board" in data and isinstance(data["board"], Mapping):
        data = data["board"]
    sec = _Section(data, str(path), "board")
    spec = _board_fields(sec)
    return spec  # other keys in a board file (name, notes, print size) are ignored on purpose


def _intrinsics(sec: _Section) -> CameraModel:
    w = sec.integer("width", required=True, minimum=1)
    h = sec.integer("height", required=True, minimum=1)
    vals = {}
    for k in ("fx", "fy", "cx", "cy"):
        vals[k] = sec.number(k, sec.raw(k, required=True))
    skew = sec.number("skew", sec.raw("skew", 0.0))
    dist = sec.raw("dist", [0.0, 0.0, 0.0, 0.0, 0.0])
    if not isinstance(dist, (list, tuple)):
        raise ConfigError(f"{sec.where('dist')}: expected a list of numbers, got {dist!r}")
    d = [sec.number("dist", v) for v in dist]
    sec.finish()
    K = np.array([[vals["fx"], skew, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    try:
        return CameraModel(w, h, K, np.array(d))
    except ValueError as e:
        raise ConfigError(f"{sec.source}: [{sec.name}] {e}") from e


def parse_config(data: Mapping[str, object], source: str = "<config>", base_dir: Path | None = None) -> StationConfig:
    """Validate a parsed TOML document (or ``StationConfig.to_dict()`` output) into a StationConfig.

    source names the file in error messages; base_dir resolves relative paths (default: cwd).
    """
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    top = _Section(data, source, "")

    # [robot]
    rs = top.sub("robot", required=True)
    assert rs is not None
    robot = RobotConfig(
        address=_address(rs),
        urdf=_path(rs, "urdf", base_dir),
        base_frame=rs.string("base_frame", _default(RobotConfig, "base_frame")) or _default(RobotConfig, "base_frame"),
        flange_frame=rs.string("flange_frame", _default(RobotConfig, "flange_frame")) or _default(RobotConfig, "flange_frame"),
        speed=rs.quantity("speed", _RATE, default=_default(RobotConfig, "speed"), positive=True),
        accel=rs.quantity("accel", _RATE, default=_default(RobotConfig, "accel"), positive=True),
        joint_margin=rs.quantity("joint_margin", _ANGLE, default=_default(RobotConfig, "joint_margin"), nonnegative=True),
        realtime_priority=rs.integer("realtime_priority", 0, minimum=0),
    )
    if robot.realtime_priority > 99:
        raise ConfigError(f"{rs.where('realtime_priority')}: {robot.realtime_priority} is above SCHED_FIFO's 99")
    if robot.speed > math.pi:
        raise ConfigError(f"{rs.where('speed')}: {robot.speed:.3f} rad/s is above the station's hard cap of pi rad/s"
                          + _radian_key_hint(rs, "speed", math.pi, "deg/s"))
    if robot.accel > 10 * math.pi:
        raise ConfigError(f"{rs.where('accel')}: {robot.accel:.3f} rad/s^2 is above the station's hard cap of 10 pi rad/s^2"
                          + _radian_key_hint(rs, "accel", 10 * math.pi, "deg/s^2"))
    _suspect_angle(rs, "joint_margin", robot.joint_margin, 0.0, 30 * DEG, "joint margin")
    rs.finish()

    # [camera]
    cs = top.sub("camera", required=True)
    assert cs is not None
    cam_address = _address(cs)
    settings = CameraSettings(
        exposure_us=cs.integer("exposure_us", None, minimum=1),
        iso=cs.integer("iso", None, minimum=1),
        focus=cs.integer("focus", None, minimum=0),
    )
    isec = cs.sub("intrinsics")
    intr = _intrinsics(isec) if isec is not None else None
    msec = cs.sub("mount")
    kind = (msec.string("kind", "eye-in-hand") if msec is not None else None) or "eye-in-hand"
    if kind not in MOUNT_KINDS:
        assert msec is not None
        raise ConfigError(f"{msec.where('kind')}: unknown mount kind {kind!r} (choose from {', '.join(MOUNT_KINDS)})")
    # Eye-to-hand the mount is the camera's place in the cell: as far as a board pose may be.
    mount = _pose(msec, source, "camera.mount", reach_m=10.0 if kind == "eye-to-hand" else 1.0)
    cs.finish()
    camera = CameraConfig(cam_address, settings, intr, mount, kind)

    # [instrument] (optional)
    instrument = None
    ins = top.sub("instrument")
    if ins is not None:
        tq = _default(InstrumentConfig, "temperature_query")
        instrument = InstrumentConfig(_address(ins), ins.string("temperature_query", tq) or tq)
        ins.finish()

    # [board]
    bs = top.sub("board", required=True)
    assert bs is not None
    if bs.has("file"):
        bpath = _path(bs, "file", base_dir)
        assert bpath is not None
        inline = [k for k in bs.data if k not in ("file", "pose")]
        if inline:
            raise ConfigError(f"{source}: [board] gives both file and inline key {inline[0]!r}; keep one")
        spec = _board_file(bpath, bs.where("file"))
        bsource = str(bpath)
    else:
        spec = _board_fields(bs)
        bsource = "inline"
    # Eye-to-hand the board pose is its place on the flange: as near as a camera mount.
    bpose = (_pose(bs.sub("pose"), source, "board.pose", reach_m=1.0 if camera.eye_to_hand else 10.0)
             if bs.has("pose") else None)
    bs.finish()
    board = BoardConfig(spec, bsource, bpose)

    # [plan]
    ps = top.sub("plan") or _Section({}, source, "plan")
    plan = PlanConfig(
        views=ps.integer("views", _default(PlanConfig, "views"), minimum=1),
        standoff_m=ps.quantity("standoff", _LENGTH_BARE, default=_default(PlanConfig, "standoff_m"), positive=True),
        cone=ps.quantity("cone", _ANGLE, default=_default(PlanConfig, "cone"), positive=True),
        seed=ps.integer("seed", _default(PlanConfig, "seed")),
        min_corners=ps.integer("min_corners", _default(PlanConfig, "min_corners"), minimum=4),
        table_z_m=ps.quantity("table_z", _LENGTH, default=_default(PlanConfig, "table_z_m")),
        order=ps.boolean("order", _default(PlanConfig, "order")),
    )
    _suspect_length(ps, "standoff", _LENGTH_BARE, plan.standoff_m, 0.02, 5.0, "camera-board distance")
    _suspect_length(ps, "table_z", _LENGTH, abs(plan.table_z_m), 0.0, 5.0, "table height")
    if plan.cone >= math.pi / 2:
        raise ConfigError(f"{source}: [plan] cone must be below 90 deg, got {plan.cone / DEG:.1f} deg"
                          + _radian_key_hint(ps, "cone", math.pi / 2, "deg"))
    _suspect_angle(ps, "cone", plan.cone, 2 * DEG, 89 * DEG, "viewing cone half-angle")
    ps.finish()

    # [workspace]
    ws = top.sub("workspace", required=True)
    assert ws is not None
    lo = ws.vector3("min", _LENGTH, required=True)
    hi = ws.vector3("max", _LENGTH, required=True)
    margin = ws.quantity("margin", _LENGTH, default=_default(StationConfig, "workspace_margin_m"), nonnegative=True)
    ws.finish()
    for key, v in (("min", lo), ("max", hi)):
        _suspect_length(ws, key, _LENGTH, max(abs(x) for x in v), 0.0, 10.0, "workspace corner (base frame)")
    _suspect_length(ws, "margin", _LENGTH, float(margin or 0.0), 0.0, 1.0, "workspace margin")
    for ax, a, b in zip("xyz", lo, hi, strict=True):
        if not a < b:
            raise ConfigError(f"{source}: [workspace] min_m.{ax} = {a} must be below max_m.{ax} = {b}")
    workspace = WorkspaceBox(lo, hi)

    # [settle]
    ss = top.sub("settle") or _Section({}, source, "settle")
    settle = SettleConfig(
        velocity_threshold=ss.quantity("velocity_threshold", _RATE, default=_default(SettleConfig, "velocity_threshold"), positive=True),
        dwell_s=ss.quantity("dwell", {"_s": 1.0, "_ms": 1e-3}, default=_default(SettleConfig, "dwell_s"), nonnegative=True),
        timeout_s=ss.quantity("timeout", {"_s": 1.0}, default=_default(SettleConfig, "timeout_s"), positive=True),
    )
    ss.finish()

    # [retries]
    rt = top.sub("retries") or _Section({}, source, "retries")
    retries = RetryConfig(
        capture=rt.integer("capture", _default(RetryConfig, "capture"), minimum=0),
        connect=rt.integer("connect", _default(RetryConfig, "connect"), minimum=0),
        instrument=rt.integer("instrument", _default(RetryConfig, "instrument"), minimum=0),
    )
    rt.finish()

    acceptance = parse_acceptance(top.raw("acceptance", {}), source)

    top.finish()
    return StationConfig(
        source=source,
        robot=robot,
        camera=camera,
        board=board,
        plan=plan,
        workspace=workspace,
        settle=settle,
        retries=retries,
        instrument=instrument,
        workspace_margin_m=float(margin or 0.0),
        acceptance=acceptance,
    )


def load_config(path: str | Path) -> StationConfig:
    """Read and validate a station TOML file. Raises ConfigError naming the file and key."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError(f"{p}: config file not found") from e
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from e
    return parse_config(data, source=str(p), base_dir=p.resolve().parent)


def replace_addresses(cfg: StationConfig, robot: str | None = None, camera: str | None = None) -> StationConfig:
    """The same config with the robot and/or camera address swapped (for --address overrides)."""
    from dataclasses import replace

    if robot is not None:
        cfg = replace(cfg, robot=replace(cfg.robot, address=robot))
    if camera is not None:
        cfg = replace(cfg, camera=replace(cfg.camera, address=camera))
    return cfg


# ----------------------------------------------------------------------------------------------
# [acceptance]: the one place the station's thresholds live (station check / recalibrate gates, the
# report's verdict). A dataset carries a copy from its acquisition (StationConfig.to_dict).

_ACC_LENGTH = {"_m": 1.0, "_mm": 1e-3, "_um": 1e-6}
_ACC_ANGLE = {"_rad": 1.0, "_mrad": 1e-3, "_urad": 1e-6, "_deg": DEG}


@dataclass(frozen=True)
class AcceptanceConfig:
    """Thresholds (SI) of the check's verdict and of a new model's acceptance gates.

    max_position_error_m / max_rotation_error_rad: mean held-out camera position / rotation error
    (against PnP) a cell in tolerance may show (keys ``max_position_error_mm``,
    ``max_rotation_error_mrad``; defaults 0.2 mm, 0.5 mrad).
    check_alpha: significance of the check's consistency test: the errors against what the current
    model's own uncertainty plus the measurement noise predicts (chi-square; default 0.01).
    step_alpha: significance of the step-change test on a new model's residuals in acquisition
    order (a board or mount that moved mid-acquisition; permutation test; default 0.01).
    compare_alpha: significance of the paired test "the new model beats the current one" over the
    held-out shots (one-sided, per position and rotation; default 0.05).
    sigma2_band: (low, high) band of the normalised residual variance of the fit (default 0.2, 5).
    max_encoder_sigma_rad: the joint-reading noise the weighted fit may estimate (default 0.2 mrad;
    more means the data are inconsistent, e.g. something moved).
    max_change_m / max_change_rad: largest change of board->base, flange->camera or any joint
    origin from the current model (defaults 5 mm, 10 mrad).
    min_shots: usable identification shots required on top of calibrate's rule (0: the rule alone).
    """

    max_position_error_m: float = 0.2e-3
    max_rotation_error_rad: float = 0.5e-3
    check_alpha: float = 0.01
    step_alpha: float = 0.01
    compare_alpha: float = 0.05
    sigma2_band: tuple[float, float] = (0.2, 5.0)
    max_encoder_sigma_rad: float = 0.2e-3
    max_change_m: float = 5e-3
    max_change_rad: float = 10e-3
    min_shots: int = 0

    def to_dict(self) -> JsonObject:
        """SI keys ``parse_acceptance`` reads back to an equal config."""
        return {
            "max_position_error_m": self.max_position_error_m,
            "max_rotation_error_rad": self.max_rotation_error_rad,
            "check_alpha": self.check_alpha,
            "step_alpha": self.step_alpha,
            "compare_alpha": self.compare_alpha,
            "sigma2_band": list(self.sigma2_band),
            "max_encoder_sigma_rad": self.max_encoder_sigma_rad,
            "max_change_m": self.max_change_m,
            "max_change_rad": self.max_change_rad,
            "min_shots": self.min_shots,
        }

    def to_toml_dict(self) -> JsonObject:
        """The same in the units an operator writes (mm, mrad), for station.toml."""
        return {
            "max_position_error_mm": self.max_position_error_m * 1e3,
            "max_rotation_error_mrad": self.max_rotation_error_rad * 1e3,
            "check_alpha": self.check_alpha,
            "step_alpha": self.step_alpha,
            "compare_alpha": self.compare_alpha,
            "sigma2_band": list(self.sigma2_band),
            "max_encoder_sigma_mrad": self.max_encoder_sigma_rad * 1e3,
            "max_change_mm": self.max_change_m * 1e3,
            "max_change_mrad": self.max_change_rad * 1e3,
            "min_shots": self.min_shots,
        }


def parse_acceptance(data: object, source: str = "<config>") -> AcceptanceConfig:
    """Validate an [acceptance] table (TOML units or ``AcceptanceConfig.to_dict`` SI keys)."""
    sec = _Section(data if data is not None else {}, source, "acceptance")
    d = AcceptanceConfig()

    def alpha(key: str, default: float) -> float:
        v = sec.raw(key, default)
        v = sec.number(key, v)
        if not 0.0 < v < 0.5:
            raise ConfigError(f"{sec.where(key)}: a significance level must be in (0, 0.5), got {v}")
        return v

    band = sec.raw("sigma2_band", list(d.sigma2_band))
    if (not isinstance(band, (list, tuple)) or len(band) != 2
            or not all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in band)
            or not 0.0 <= float(band[0]) < float(band[1])):
        raise ConfigError(f"{sec.where('sigma2_band')}: expected [low, high] with 0 <= low < high, got {band!r}")
    out = AcceptanceConfig(
        max_position_error_m=sec.quantity("max_position_error", _ACC_LENGTH, d.max_position_error_m, positive=True),
        max_rotation_error_rad=sec.quantity("max_rotation_error", _ACC_ANGLE, d.max_rotation_error_rad, positive=True),
        check_alpha=alpha("check_alpha", d.check_alpha),
        step_alpha=alpha("step_alpha", d.step_alpha),
        compare_alpha=alpha("compare_alpha", d.compare_alpha),
        sigma2_band=(float(band[0]), float(band[1])),
        max_encoder_sigma_rad=sec.quantity("max_encoder_sigma", _ACC_ANGLE, d.max_encoder_sigma_rad, positive=True),
        max_change_m=sec.quantity("max_change", _ACC_LENGTH, d.max_change_m, positive=True),
        max_change_rad=sec.quantity("max_change", _ACC_ANGLE, d.max_change_rad, positive=True),
        min_shots=sec.integer("min_shots", d.min_shots, minimum=0),
    )
    sec.finish()
    return out


# ----------------------------------------------------------------------------------------------
# [sim], [sim.drift], [sim.fault]: a simulated station folder (station init --sim)

SIM_ROBOTS = ("sim", "ur", "kuka")


@dataclass(frozen=True)
class SimDrift:
    """Drift of the simulated world on top of its seed (magnitudes; directions drawn from the seed).
    mount_shift_m: camera mount translation, m; mount_tilt_rad: its rotation, rad; link_growth_ppm:
    every joint origin's translation scaled by 1 + ppm 1e-6; joint_offset_rad: (joint name, rad)
    added to those joints' offsets."""

    mount_shift_m: float = 0.0
    mount_tilt_rad: float = 0.0
    link_growth_ppm: float = 0.0
    joint_offset_rad: tuple[tuple[str, float], ...] = ()

    @property
    def any(self) -> bool:
        return bool(self.mount_shift_m or self.mount_tilt_rad or self.link_growth_ppm
                    or any(v for _, v in self.joint_offset_rad))


@dataclass(frozen=True)
class SimConfig:
    """A simulated station: robot "sim" | "ur" | "kuka", arm (fixture robot; None: per robot),
    seed of the world, time_scale (None: the simulator's default), drift, and faults (specs
    "KIND@VIEW[:ARG]" applied to every acquisition of the folder, VIEW counted from 1)."""

    robot: str = "sim"
    arm: str | None = None
    seed: int = 0
    time_scale: float | None = None
    drift: SimDrift = field(default_factory=SimDrift)
    faults: tuple[str, ...] = ()


def parse_sim(data: object, source: str = "<config>") -> SimConfig:
    """Validate a [sim] table with its optional [sim.drift] and [sim.fault] sub-tables."""
    import re

    sec = _Section(data if data is not None else {}, source, "sim")
    robot = sec.string("robot", "sim") or "sim"
    if robot not in SIM_ROBOTS:
        raise ConfigError(f"{sec.where('robot')}: expected one of {', '.join(SIM_ROBOTS)}, got {robot!r}")
    arm = sec.string("arm", None)
    seed = sec.integer("seed", 0)
    ts = sec.quantity("time_scale", {"": 1.0}, None, positive=True)
    drift = SimDrift()
    ds = sec.sub("drift")
    if ds is not None:
        offs = ds.raw("joint_offset_mrad", {})
        if not isinstance(offs, Mapping):
            raise ConfigError(f"{ds.where('joint_offset_mrad')}: expected a table {{ joint = mrad }}, got {offs!r}")
        drift = SimDrift(
            mount_shift_m=ds.quantity("mount_shift", _ACC_LENGTH, 0.0, nonnegative=True),
            mount_tilt_rad=ds.quantity("mount_tilt", _ACC_ANGLE, 0.0, nonnegative=True),
            link_growth_ppm=ds.number("link_growth_ppm", ds.raw("link_growth_ppm", 0.0)),
            joint_offset_rad=tuple((str(k), ds.number(f"joint_offset_mrad.{k}", v) * 1e-3) for k, v in offs.items()),
        )
        ds.finish()
    faults: tuple[str, ...] = ()
    fs = sec.sub("fault")
    if fs is not None:
        lst = fs.raw("faults", [])
        if not isinstance(lst, (list, tuple)) or not all(isinstance(f, str) for f in lst):
            raise ConfigError(f"{fs.where('faults')}: expected a list of strings \"KIND@VIEW[:ARG]\", got {lst!r}")
        for f in lst:
            if not re.fullmatch(r"[a-z][a-z0-9-]*@[1-9][0-9]*(:[^\s]+)?", f):
                raise ConfigError(f"{fs.where('faults')}: {f!r} is not a fault spec KIND@VIEW[:ARG] (VIEW from 1)")
        faults = tuple(lst)
        fs.finish()
    sec.finish()
    return SimConfig(robot, arm, int(seed or 0), ts, drift, faults)


def dataset_acceptance(extra: Mapping[str, object], source: str = "dataset.json") -> tuple[AcceptanceConfig, str]:
    """The [acceptance] thresholds a dataset carries from its acquisition (its saved
    station_config), or the defaults; and which ("acquisition" | "defaults")."""
    sc = extra.get("station_config") if isinstance(extra, Mapping) else None
    acc = sc.get("acceptance") if isinstance(sc, Mapping) else None
    if isinstance(acc, Mapping):
        return parse_acceptance(acc, f"{source} [station_config]"), "acquisition"
    return AcceptanceConfig(), "defaults"
