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
    [board]       file | (squares, square_m|square_mm, marker_m|marker_mm, dictionary, legacy),
                  [board.pose]
    [plan]        views, standoff_m|standoff_mm, cone|cone_deg, seed, min_corners,
                  table_z_m|table_z_mm, order
    [workspace]   min_m, max_m, margin_m                (an axis-aligned box in the base frame)
    [settle]      velocity_threshold|velocity_threshold_deg, dwell_s, timeout_s
    [retries]     capture, connect, instrument  (extra attempts of calls that are safe to repeat)

``[board.pose]`` (rough T_base_board) and ``[camera.mount]`` (rough T_flange_camera) take
``xyz_m`` (or ``xyz_mm``) and ``rpy_deg`` (or ``rpy``, rad): URDF convention, fixed-axis roll
about x, then pitch about y, then yaw about z, i.e. R = Rz(yaw) Ry(pitch) Rx(roll).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.se3 import R_to_rpy, make_T, rpy_to_R  # rpy: one home, re-exported here
from drivers.protocols import CameraSettings
from station.errors import ConfigError

F64 = NDArray[np.float64]

DEG = math.pi / 180.0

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
    def from_T(T: F64) -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        return Pose(tuple(float(v) for v in T[:3, 3]), R_to_rpy(T[:3, :3]))  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        return {"xyz_m": list(self.xyz_m), "rpy_deg": [v / DEG for v in self.rpy]}


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the base frame the flange and camera must stay in. min_m, max_m: (3,) m."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def contains(self, p: F64) -> bool:
        """True when the (3,) point p (m, base frame) is inside the box (boundary included)."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        return bool(np.all(p >= np.asarray(self.min_m)) and np.all(p <= np.asarray(self.max_m)))

    def outside_by(self, p: F64) -> float:
        """How far (m) the (3,) point p lies outside the box; 0 inside."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        d = np.maximum(np.asarray(self.min_m) - p, 0.0) + np.maximum(p - np.asarray(self.max_m), 0.0)
        return float(np.linalg.norm(d))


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
    device's factory intrinsics when given; mount: rough T_flange_camera."""

    address: str
    settings: CameraSettings
    intrinsics: CameraModel | None
    mount: Pose


@dataclass(frozen=True)
class InstrumentConfig:
    """A serial instrument read once per shot; temperature_query returns degrees Celsius."""

    address: str
    temperature_query: str = "MEAS:TEMP?"


@dataclass(frozen=True)
class BoardConfig:
    """spec: the ChArUco board; source: "inline" or the board file's path; pose: rough T_base_board,
    or None when the config leaves ``[board.pose]`` out: the acquisition then estimates it from a
    first detection at the operator's start pose (and saves the estimate in the dataset)."""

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

    @property
    def simulated(self) -> bool:
        """True when the robot is the in-process simulator (no confirmation needed before motion)."""
        return urlsplit(self.robot.address).scheme == "sim"

    def to_dict(self) -> dict[str, Any]:
        """A JSON/TOML-compatible dict in SI keys that ``parse_config`` reads back to an equal config
        (paths absolute). Stored in the dataset so ``--resume`` needs no config file."""
        cam: dict[str, Any] = {"address": self.camera.address, "mount": self.camera.mount.to_dict()}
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
        d: dict[str, Any] = {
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
                **{k: v for k, v in b.to_dict().items() if k != "kind"},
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
        return d


# ----------------------------------------------------------------------------------------------
# Parsing


def _default(cls: type, name: str) -> Any:
    """The dataclass default of cls.name: every config default is written once, on its dataclass."""
    f = cls.__dataclass_fields__[name]  # type: ignore[attr-defined]
    return f.default


class _Section:
    """One table of the TOML file, tracking which keys were read so unknown keys can be reported."""

    def __init__(self, data: Any, source: str, name: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: [{name}] must be a table, got {type(data).__name__}")
        self.data = data
        self.source = source
        self.name = name
        self.known: set[str] = set()

    def where(self, key: str) -> str:
        if not self.name:  # the top level: keys are sections
            return f"{self.source}: [{key}]"
        return f"{self.source}: [{self.name}] {key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None, required: bool = False) -> Any:
        self.known.add(key)
        if key not in self.data:
            if required:
                raise ConfigError(f"{self.where(key)} missing (required)" if not self.name else f"{self.where(key)}: missing (required)")
            return default
        return self.data[key]

    def sub(self, key: str, required: bool = False) -> "_Section | None":
        v = self.raw(key, required=required)
        if v is None:
            return None
        return _Section(v, self.source, f"{self.name}.{key}" if self.name else key)

    def string(self, key: str, default: str | None = None, required: bool = False) -> str | None:
        v = self.raw(key, default, required)
        if v is not None and not isinstance(v, str):
            raise ConfigError(f"{self.where(key)}: expected a string, got {v!r}")
        if isinstance(v, str) and required and not v.strip():
            raise ConfigError(f"{self.where(key)}: must not be empty")
        return v

    def number(self, key: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ConfigError(f"{self.where(key)}: expected a finite number, got {v!r}")
        return float(v)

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

    def vector(self, key: str, units: Mapping[str, float], n: int, default: tuple | None = None, required: bool = False) -> tuple[float, ...] | None:
        picked = self._pick(key, units, required)
        if picked is None:
            return default
        k, factor = picked
        v = self.data[k]
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ConfigError(f"{self.where(k)}: expected a list of {n} numbers, got {v!r}")
        return tuple(self.number(k, x) * factor for x in v)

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


def _fmt(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _scaled(v: Any, f: float) -> Any:
    if isinstance(v, (list, tuple)):
        return [_scaled(x, f) for x in v]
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
        landmark = [v for v in deg if any(abs(abs(v) - m) < 0.06 for m in _RADIAN_LANDMARKS)]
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
    xyz = sec.vector("xyz", _LENGTH, 3, required=True)
    rpy = sec.vector("rpy", _ANGLE, 3, default=(0.0, 0.0, 0.0))
    sec.finish()
    assert xyz is not None and rpy is not None
    _suspect_length(sec, "xyz", _LENGTH, max(abs(v) for v in xyz), 0.0, reach_m, "offset")
    _suspect_rpy(sec, rpy)
    return Pose(xyz, rpy)  # type: ignore[arg-type]


def _board_fields(sec: _Section) -> BoardSpec:
    squares = sec.raw("squares", required=True)
    if (
        not isinstance(squares, (list, tuple))
        or len(squares) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in squares)
    ):
        raise ConfigError(f"{sec.where('squares')}: expected [columns, rows] integers, got {squares!r}")
    square = sec.quantity("square", _LENGTH, required=True, positive=True)
    marker = sec.quantity("marker", _LENGTH, required=True, positive=True)
    _suspect_length(sec, "square", _LENGTH, float(square or 0), 0.001, 0.5, "ChArUco square size")
    _suspect_length(sec, "marker", _LENGTH, float(marker or 0), 0.001, 0.5, "ChArUco marker size")
    dictionary = sec.string("dictionary", required=True)
    legacy = sec.boolean("legacy", False)
    try:
        return BoardSpec((int(squares[0]), int(squares[1])), float(square), float(marker), str(dictionary), legacy)  # type: ignore[arg-type]
    except ValueError as e:
        raise ConfigError(f"{sec.source}: [{sec.name}] {e}") from e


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
        return CameraModel(int(w), int(h), K, np.array(d))  # type: ignore[arg-type]
    except ValueError as e:
        raise ConfigError(f"{sec.source}: [{sec.name}] {e}") from e


def parse_config(data: Mapping[str, Any], source: str = "<config>", base_dir: Path | None = None) -> StationConfig:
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
        urdf=_path(rs, "urdf", base_dir),  # type: ignore[arg-type]
        base_frame=rs.string("base_frame", _default(RobotConfig, "base_frame")) or _default(RobotConfig, "base_frame"),
        flange_frame=rs.string("flange_frame", _default(RobotConfig, "flange_frame")) or _default(RobotConfig, "flange_frame"),
        speed=rs.quantity("speed", _RATE, default=_default(RobotConfig, "speed"), positive=True),  # type: ignore[arg-type]
        accel=rs.quantity("accel", _RATE, default=_default(RobotConfig, "accel"), positive=True),  # type: ignore[arg-type]
        joint_margin=rs.quantity("joint_margin", _ANGLE, default=_default(RobotConfig, "joint_margin"), nonnegative=True),  # type: ignore[arg-type]
        realtime_priority=rs.integer("realtime_priority", 0, minimum=0),  # type: ignore[arg-type]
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
    mount = _pose(cs.sub("mount"), source, "camera.mount", reach_m=1.0)
    cs.finish()
    camera = CameraConfig(cam_address, settings, intr, mount)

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
    bpose = _pose(bs.sub("pose"), source, "board.pose", reach_m=10.0) if bs.has("pose") else None
    bs.finish()
    board = BoardConfig(spec, bsource, bpose)

    # [plan]
    ps = top.sub("plan") or _Section({}, source, "plan")
    plan = PlanConfig(
        views=ps.integer("views", _default(PlanConfig, "views"), minimum=1),  # type: ignore[arg-type]
        standoff_m=ps.quantity("standoff", _LENGTH_BARE, default=_default(PlanConfig, "standoff_m"), positive=True),  # type: ignore[arg-type]
        cone=ps.quantity("cone", _ANGLE, default=_default(PlanConfig, "cone"), positive=True),  # type: ignore[arg-type]
        seed=ps.integer("seed", _default(PlanConfig, "seed")),  # type: ignore[arg-type]
        min_corners=ps.integer("min_corners", _default(PlanConfig, "min_corners"), minimum=4),  # type: ignore[arg-type]
        table_z_m=ps.quantity("table_z", _LENGTH, default=_default(PlanConfig, "table_z_m")),  # type: ignore[arg-type]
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
    lo = ws.vector("min", _LENGTH, 3, required=True)
    hi = ws.vector("max", _LENGTH, 3, required=True)
    margin = ws.quantity("margin", _LENGTH, default=_default(StationConfig, "workspace_margin_m"), nonnegative=True)
    ws.finish()
    for key, v in (("min", lo), ("max", hi)):
        _suspect_length(ws, key, _LENGTH, max(abs(x) for x in v), 0.0, 10.0, "workspace corner (base frame)")  # type: ignore[union-attr]
    _suspect_length(ws, "margin", _LENGTH, float(margin or 0.0), 0.0, 1.0, "workspace margin")
    assert lo is not None and hi is not None
    for ax, a, b in zip("xyz", lo, hi):
        if not a < b:
            raise ConfigError(f"{source}: [workspace] min_m.{ax} = {a} must be below max_m.{ax} = {b}")
    workspace = WorkspaceBox(lo, hi)  # type: ignore[arg-type]

    # [settle]
    ss = top.sub("settle") or _Section({}, source, "settle")
    settle = SettleConfig(
        velocity_threshold=ss.quantity("velocity_threshold", _RATE, default=_default(SettleConfig, "velocity_threshold"), positive=True),  # type: ignore[arg-type]
        dwell_s=ss.quantity("dwell", {"_s": 1.0, "_ms": 1e-3}, default=_default(SettleConfig, "dwell_s"), nonnegative=True),  # type: ignore[arg-type]
        timeout_s=ss.quantity("timeout", {"_s": 1.0}, default=_default(SettleConfig, "timeout_s"), positive=True),  # type: ignore[arg-type]
    )
    ss.finish()

    # [retries]
    rt = top.sub("retries") or _Section({}, source, "retries")
    retries = RetryConfig(
        capture=rt.integer("capture", _default(RetryConfig, "capture"), minimum=0),  # type: ignore[arg-type]
        connect=rt.integer("connect", _default(RetryConfig, "connect"), minimum=0),  # type: ignore[arg-type]
        instrument=rt.integer("instrument", _default(RetryConfig, "instrument"), minimum=0),  # type: ignore[arg-type]
    )
    rt.finish()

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
