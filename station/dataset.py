"""The ``station.dataset/1`` and ``/2`` formats: a folder of shots, read, written and validated here.

Version 2 adds the ``mount`` block (``{"kind": "eye-to-hand"}``: the camera fixed in the cell, the
board on the flange); an eye-in-hand dataset is still written as version 1, so older readers
read it, while they refuse a version-2 one instead of taking it for eye-in-hand.

Layout (documented for users in docs/dataset-format.md)::

    <folder>/dataset.json   format, robot, camera, board, and any other (kept) top-level keys
    <folder>/shots.jsonl    one JSON object per shot, appended as shots are taken
    <folder>/<urdf>         the nominal URDF, copied in by ``create_dataset``
    <folder>/images/        the shots' PNG images (``DatasetWriter.save_image``)

Loading validates everything and raises ``DatasetError`` with one message naming the file, the
line (shots.jsonl) and the field at fault. A truncated *last* line of shots.jsonl (a writer
killed mid-line) is skipped with a warning kept on ``Dataset.warnings``; any other bad line is an
error. Writing appends one fsync'ed line per shot, writes images atomically (temp file + rename)
and rewrites dataset.json atomically. Units: q in rad, T_board_camera in m.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from types import MappingProxyType

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.board import BoardSpec
from calib.camera import VALID_DIST_LENGTHS, CameraModel
from calib.se3 import is_rigid
from drivers.protocols import JsonObject, JsonValue
from station.errors import DatasetError
from station.fileio import atomic_write_bytes as _atomic_write
from station.fileio import dumps
from station.fileio import fsync_dir as _fsync_dir

F64 = NDArray[np.float64]

FORMAT = "station.dataset/1"  # eye-in-hand (no mount block)
FORMAT_V2 = "station.dataset/2"  # with the mount block (eye-to-hand)
FORMATS = (FORMAT, FORMAT_V2)
EYE_IN_HAND, EYE_TO_HAND = "eye-in-hand", "eye-to-hand"  # as calib.model.MOUNTS
MOUNTS = (EYE_IN_HAND, EYE_TO_HAND)
META_FILE = "dataset.json"
SHOTS_FILE = "shots.jsonl"
IMAGES_DIR = "images"
RESERVED_KEYS = ("format", "robot", "camera", "board", "mount")
SHOT_KEYS = ("id", "q", "image", "T_board_camera")
# Encoders may report a hair beyond a software limit; anything further is a unit mistake.
LIMIT_SLACK_RAD = 1e-6
RIGID_TOL = 1e-6


# --------------------------------------------------------------------------------------------------
# Data


@dataclass(frozen=True)
class RobotInfo:
    """The robot of a dataset. urdf: the URDF's path relative to the dataset folder;
    base_frame, flange_frame: URDF link names; joints: the moving joints of the base -> flange
    chain, in chain order (the order of every shot's q)."""

    urdf: Path
    base_frame: str
    flange_frame: str
    joints: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "urdf", Path(self.urdf))
        object.__setattr__(self, "joints", tuple(self.joints))


def _readonly(a: F64) -> F64:
    a = np.array(a, dtype=np.float64)  # a private copy
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Shot:
    """One shot. id: unique non-negative int; q: (n,) joint positions in rad, in RobotInfo.joints
    order; exactly one of image (path relative to the dataset folder) or T_board_camera ((4, 4)
    measured camera pose in the board frame, m); extra: any other JSON fields (kept)."""

    id: int
    q: F64
    image: Path | None = None
    T_board_camera: F64 | None = None
    extra: Mapping[str, JsonValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.id, bool) or not isinstance(self.id, (int, np.integer)) or self.id < 0:
            raise DatasetError(f"shot id must be a non-negative int, got {self.id!r}")
        object.__setattr__(self, "id", int(self.id))
        q = np.asarray(self.q, dtype=np.float64)
        if q.ndim != 1 or not np.all(np.isfinite(q)):
            raise DatasetError(f"shot {self.id}: q must be a finite 1-D array (rad), got {self.q!r}")
        object.__setattr__(self, "q", _readonly(q))
        if (self.image is None) == (self.T_board_camera is None):
            raise DatasetError(f"shot {self.id}: give exactly one of image or T_board_camera")
        if self.image is not None:
            object.__setattr__(self, "image", Path(self.image))
        if self.T_board_camera is not None:
            T = np.asarray(self.T_board_camera, dtype=np.float64)
            if T.shape != (4, 4) or not is_rigid(T, RIGID_TOL):
                raise DatasetError(f"shot {self.id}: T_board_camera must be a (4, 4) rigid transform")
            object.__setattr__(self, "T_board_camera", _readonly(T))
        bad = sorted(set(self.extra) & set(SHOT_KEYS))
        if bad:
            raise DatasetError(f"shot {self.id}: extra must not repeat the shot fields {bad}")
        object.__setattr__(self, "extra", MappingProxyType(dict(self.extra)))


@dataclass(frozen=True, eq=False)
class Dataset:
    """A loaded dataset. folder: the dataset folder; camera and board are None for datasets whose
    shots all carry measured poses; extra: every other top-level key of dataset.json (kept);
    warnings: what loading tolerated (a truncated last line of shots.jsonl); mount: "eye-in-hand"
    (version 1) or the version-2 mount block's kind. The shots' T_board_camera is the camera pose
    in the board frame for both mounts."""

    folder: Path
    robot: RobotInfo
    camera: CameraModel | None
    board: BoardSpec | None
    extra: Mapping[str, JsonValue]
    shots: tuple[Shot, ...]
    warnings: tuple[str, ...] = ()
    # The exact bytes loaded, so the fingerprint describes what was validated (None: read disk).
    _meta_bytes: bytes | None = field(default=None, repr=False)
    _shots_bytes: bytes | None = field(default=None, repr=False)
    mount: str = EYE_IN_HAND

    @property
    def urdf_path(self) -> Path:
        return self.folder / self.robot.urdf

    def urdf_text(self) -> str:
        """The dataset's (nominal) URDF as text."""
        try:
            return self.urdf_path.read_text()
        except OSError as e:
            raise DatasetError(f"{self.urdf_path}: cannot read the dataset's URDF: {e}") from e

    def image_path(self, shot: Shot) -> Path:
        """Absolute path of a shot's image."""
        if shot.image is None:
            raise DatasetError(f"{self.folder / SHOTS_FILE}: shot {shot.id} has no image (it carries T_board_camera)")
        return self.folder / shot.image

    def q_matrix(self) -> F64:
        """(M, n) joint positions of all shots, rad."""
        return np.array([s.q for s in self.shots], dtype=np.float64).reshape(len(self.shots), len(self.robot.joints))

    def fingerprint(self) -> str:
        """sha256 (hex) over dataset.json, shots.jsonl, the URDF copy and every referenced image's
        bytes, each framed by its name and length. Changes when any of them changes by one byte."""
        h = hashlib.sha256()

        def part(name: str, data: bytes) -> None:
            h.update(f"{name}\0{len(data)}\0".encode())
            h.update(data)

        part(META_FILE, self._meta_bytes if self._meta_bytes is not None else (self.folder / META_FILE).read_bytes())
        part(SHOTS_FILE, self._shots_bytes if self._shots_bytes is not None else (self.folder / SHOTS_FILE).read_bytes())
        part(str(PurePosixPath(self.robot.urdf)), self.urdf_path.read_bytes())
        for s in self.shots:
            if s.image is not None:
                try:
                    part(str(PurePosixPath(s.image)), self.image_path(s).read_bytes())
                except OSError as e:
                    raise DatasetError(f"{self.image_path(s)}: cannot read image of shot {s.id}: {e}") from e
        return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# Validation helpers


def _where(file: Path, fld: str | None = None, line: int | None = None) -> str:
    s = str(file)
    if line is not None:
        s += f" line {line}"
    if fld is not None:
        s += f", field {fld}"
    return s


def _err(file: Path, fld: str | None, msg: str, line: int | None = None) -> DatasetError:
    return DatasetError(f"{_where(file, fld, line)}: {msg}")


def _number(v: object, file: Path, fld: str, line: int | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(file, fld, f"expected a number, got {json.dumps(v)}", line)
    if not math.isfinite(v):
        raise _err(file, fld, f"non-finite number {v!r}", line)
    return float(v)


def _int(v: object, file: Path, fld: str, line: int | None = None, minimum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(file, fld, f"expected an integer, got {json.dumps(v)}", line)
    if minimum is not None and v < minimum:
        raise _err(file, fld, f"must be >= {minimum}, got {v}", line)
    return v


def _matrix(v: object, rows: int, cols: int, file: Path, fld: str, line: int | None = None) -> F64:
    if not isinstance(v, list) or len(v) != rows or not all(isinstance(r, list) and len(r) == cols for r in v):
        shape = _shape_of(v)
        raise _err(file, fld, f"expected a {rows}x{cols} nested list, got shape {shape}", line)
    return np.array(
        [[_number(x, file, f"{fld}[{i}][{j}]", line) for j, x in enumerate(r)] for i, r in enumerate(v)],
        dtype=np.float64,
    )


def _shape_of(v: object) -> str:
    if not isinstance(v, list):
        return type(v).__name__
    inner = {len(r) if isinstance(r, list) else -1 for r in v}
    if len(inner) == 1 and -1 not in inner:
        return f"{len(v)}x{inner.pop()}"
    return f"list of {len(v)}"


def _str(v: object, file: Path, fld: str) -> str:
    if not isinstance(v, str) or not v:
        raise _err(file, fld, f"expected a non-empty string, got {json.dumps(v)}")
    return v


def _block(meta: Mapping[str, JsonValue], key: str, file: Path) -> JsonObject:
    if key not in meta:
        raise _err(file, key, "missing")
    b = meta[key]
    if not isinstance(b, dict):
        raise _err(file, key, f"expected an object, got {json.dumps(b)[:40]}")
    return b


def _req(block: Mapping[str, JsonValue], key: str, file: Path, prefix: str) -> JsonValue:
    if key not in block:
        raise _err(file, f"{prefix}.{key}", "missing")
    return block[key]


def _relative_inside(rel: str, folder: Path, file: Path, fld: str, line: int | None = None) -> Path:
    p = PurePosixPath(rel)
    if p.is_absolute() or Path(rel).is_absolute() or ".." in p.parts:
        raise _err(file, fld, f"{rel!r} must be a path relative to the dataset folder, inside it", line)
    return Path(*p.parts)


# --------------------------------------------------------------------------------------------------
# The robot chain (pinocchio directly: calib/model.py is another layer's business)


@dataclass(frozen=True, eq=False)
class _Chain:
    joints: tuple[str, ...]  # moving joints base -> flange, in order
    lower: F64  # (n,) rad; -inf when unbounded (continuous joints)
    upper: F64
    fixed_joints: frozenset[str]  # the URDF's fixed joints (pinocchio keeps them as frames)
    all_joints: frozenset[str]  # the URDF's moving joints


def _inspect_chain(urdf_text: str, base: str, flange: str, file: Path, urdf_name: str) -> _Chain:
    """The moving joints joining base to flange, with their limits. Errors name dataset.json's fields."""
    import pinocchio as pin  # heavy: only when a dataset is actually read or written

    from calib.errors import ModelError
    from calib.urdf import build_model

    try:
        model = build_model(urdf_text)
    except ModelError as e:
        raise _err(file, "robot.urdf", f"{urdf_name} does not load as a URDF: {e}") from e
    for name, fld in ((base, "robot.base_frame"), (flange, "robot.flange_frame")):
        if not model.existFrame(name, pin.BODY):
            links = ", ".join(f.name for f in model.frames if f.type == pin.BODY)
            raise _err(file, fld, f"{name!r} is not a link of {urdf_name} (links: {links})")
    base_id, fid = model.getFrameId(base, pin.BODY), model.getFrameId(flange, pin.BODY)
    # Walk up from the flange through parent frames; the base must be on the way.
    chain_rev: list[str] = []
    f = fid
    while f != base_id:
        frame = model.frames[f]
        if f == 0 or frame.parentFrame == f:
            raise _err(
                file,
                "robot.flange_frame",
                f"{flange!r} is not below base_frame {base!r} in {urdf_name}: no kinematic chain joins them",
            )
        if frame.type == pin.JOINT:
            chain_rev.append(frame.name)
        f = frame.parentFrame
    names = tuple(reversed(chain_rev))
    lower, upper = [], []
    for n in names:
        j = model.getJointId(n)
        if model.nqs[j] == 1:
            lo, hi = float(model.lowerPositionLimit[model.idx_qs[j]]), float(model.upperPositionLimit[model.idx_qs[j]])
        else:  # continuous joint (cos, sin): no limits
            lo, hi = -math.inf, math.inf
        lower.append(lo if abs(lo) < 1e10 else -math.inf)
        upper.append(hi if abs(hi) < 1e10 else math.inf)
    fixed = frozenset(fr.name for fr in model.frames if fr.type == pin.FIXED_JOINT)
    return _Chain(names, np.array(lower), np.array(upper), fixed, frozenset(model.names[1:]))


def _check_listed_joints(listed: tuple[str, ...], chain: _Chain, file: Path, urdf_name: str, base: str, flange: str) -> None:
    seen: dict[str, int] = {}
    for i, n in enumerate(listed):
        fld = f"robot.joints[{i}]"
        if n in seen:
            raise _err(file, fld, f"{n!r} is listed twice (also robot.joints[{seen[n]}])")
        seen[n] = i
        if n in chain.fixed_joints:
            raise _err(file, fld, f"{n!r} is a fixed joint of {urdf_name}; list only the moving joints")
        if n not in chain.all_joints:
            raise _err(file, fld, f"{n!r} is not a joint of {urdf_name}")
        if n not in chain.joints:
            raise _err(file, fld, f"{n!r} is not on the {base} -> {flange} chain ({', '.join(chain.joints)})")
    for n in chain.joints:
        if n not in seen:
            raise _err(file, "robot.joints", f"lacks {n!r} of the {base} -> {flange} chain ({', '.join(chain.joints)})")
    if tuple(listed) != chain.joints:
        i = next(k for k, (a, b) in enumerate(zip(listed, chain.joints, strict=True)) if a != b)
        raise _err(
            file,
            f"robot.joints[{i}]",
            f"joints out of chain order: expected {list(chain.joints)}, got {list(listed)}",
        )


def _check_q(q: F64, robot: RobotInfo, chain: _Chain, file: Path, line: int | None, shot_id: int | None = None) -> None:
    """q length and joint limits. Located by line (loading) or by shot id (appending)."""

    def fail(fld: str, msg: str) -> DatasetError:
        if line is None and shot_id is not None:
            return DatasetError(f"{file}, shot {shot_id}, field {fld}: {msg}")
        return _err(file, fld, msg, line)

    n = len(robot.joints)
    if q.shape != (n,):
        raise fail("q", f"has {q.size} values but robot.joints lists {n} joints ({', '.join(robot.joints)})")
    for k, v in enumerate(q):
        lo, hi = chain.lower[k], chain.upper[k]
        if not (lo - LIMIT_SLACK_RAD <= v <= hi + LIMIT_SLACK_RAD):
            raise fail(
                f"q[{k}]",
                f"{float(v)!r} is outside the joint limits of {robot.joints[k]} [{lo:.4f}, {hi:.4f}] rad"
                " — were degrees written instead of radians?",
            )


# --------------------------------------------------------------------------------------------------
# dataset.json


def _parse_robot(meta: Mapping[str, JsonValue], folder: Path, file: Path) -> tuple[RobotInfo, _Chain]:
    b = _block(meta, "robot", file)
    urdf_rel = _relative_inside(_str(_req(b, "urdf", file, "robot"), file, "robot.urdf"), folder, file, "robot.urdf")
    base = _str(_req(b, "base_frame", file, "robot"), file, "robot.base_frame")
    flange = _str(_req(b, "flange_frame", file, "robot"), file, "robot.flange_frame")
    joints = _req(b, "joints", file, "robot")
    if not isinstance(joints, list) or not joints:
        raise _err(file, "robot.joints", f"expected a non-empty list of joint names, got {json.dumps(joints)}")
    names = tuple(_str(n, file, f"robot.joints[{i}]") for i, n in enumerate(joints))
    urdf_path = folder / urdf_rel
    try:
        text = urdf_path.read_text()
    except FileNotFoundError:
        raise _err(file, "robot.urdf", f"{urdf_path} not found (the dataset keeps its own copy of the URDF)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise _err(file, "robot.urdf", f"cannot read {urdf_path}: {e}") from e
    robot = RobotInfo(urdf_rel, base, flange, names)
    chain = _inspect_chain(text, base, flange, file, str(urdf_rel))
    _check_listed_joints(robot.joints, chain, file, str(urdf_rel), base, flange)
    return robot, chain


def _parse_camera(b: Mapping[str, JsonValue], file: Path) -> CameraModel:
    w = _int(_req(b, "width", file, "camera"), file, "camera.width", minimum=1)
    h = _int(_req(b, "height", file, "camera"), file, "camera.height", minimum=1)
    K = _matrix(_req(b, "K", file, "camera"), 3, 3, file, "camera.K")
    dist = _req(b, "dist", file, "camera")
    if not isinstance(dist, list):
        raise _err(file, "camera.dist", f"expected a list of coefficients, got {json.dumps(dist)}")
    if len(dist) not in VALID_DIST_LENGTHS:
        raise _err(file, "camera.dist", f"has {len(dist)} coefficients; OpenCV takes 4, 5, 8, 12 or 14")
    d = np.array([_number(x, file, f"camera.dist[{i}]") for i, x in enumerate(dist)])
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[2, 0] != 0:
        raise _err(file, "camera.K", f"not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: {K.tolist()}")
    try:
        return CameraModel(w, h, K, d)
    except ValueError as e:
        raise _err(file, "camera", str(e)) from e


def _parse_board(b: Mapping[str, JsonValue], file: Path) -> BoardSpec:
    kind = _req(b, "kind", file, "board")
    if kind not in ("charuco", "chessboard"):
        raise _err(file, "board.kind", f"unknown board kind {json.dumps(kind)} (supported: \"charuco\", \"chessboard\")")
    sq = _req(b, "squares", file, "board")
    if not isinstance(sq, list) or len(sq) != 2:
        raise _err(file, "board.squares", f"expected [columns, rows], got {json.dumps(sq)}")
    cols = _int(sq[0], file, "board.squares[0]", minimum=2)
    rows = _int(sq[1], file, "board.squares[1]", minimum=2)
    square = _number(_req(b, "square_m", file, "board"), file, "board.square_m")
    detection = b.get("detection", {})
    if not isinstance(detection, Mapping):
        raise _err(file, "board.detection", f"expected an object of detection parameters, got {json.dumps(detection)}")
    if kind == "chessboard":
        if not 0 < square < 1.0:
            raise _err(file, "board.square_m", f"{square!r} m is not a plausible square size (metres expected, 0 < square_m < 1)")
        try:
            return BoardSpec.chessboard((cols, rows), square, detection)
        except ValueError as e:
            raise _err(file, "board.detection" if "detection" in str(e) else "board", str(e)) from e
    marker = _number(_req(b, "marker_m", file, "board"), file, "board.marker_m")
    if not 0 < square < 1.0:
        raise _err(file, "board.square_m", f"{square!r} m is not a plausible square size (metres expected, 0 < square_m < 1)")
    if not 0 < marker < square:
        raise _err(file, "board.marker_m", f"{marker!r} m must be > 0 and smaller than square_m {square!r}")
    dictionary = _req(b, "dictionary", file, "board")
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise _err(file, "board.dictionary", f"unknown OpenCV ArUco dictionary {json.dumps(dictionary)} (e.g. \"DICT_5X5_100\")")
    legacy = _req(b, "legacy", file, "board")
    if not isinstance(legacy, bool):
        raise _err(file, "board.legacy", f"expected true or false, got {json.dumps(legacy)}")
    try:
        return BoardSpec((cols, rows), square, marker, dictionary, legacy, detection=tuple(detection.items()))
    except ValueError as e:
        raise _err(file, "board.detection" if "detection" in str(e) else "board", str(e)) from e


def _read_json_file(path: Path) -> tuple[JsonObject, bytes]:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing file (is {path.parent} a station dataset folder?)") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read: {e}") from e
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path} line {e.lineno}: bad JSON: {e.msg} (column {e.colno})") from e
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: bad JSON: not UTF-8 ({e})") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: bad JSON: expected an object at the top level")
    return meta, raw


def _parse_mount(meta: Mapping[str, JsonValue], file: Path) -> str:
    """The mount kind: "eye-in-hand" for version 1 (which has no mount block), the block's kind for
    version 2. A version-1 file with a mount block is refused rather than read as eye-in-hand."""
    if meta["format"] == FORMAT:
        if "mount" in meta:
            kind = meta["mount"].get("kind") if isinstance(meta["mount"], Mapping) else meta["mount"]
            raise _err(file, "mount", f"a {FORMAT!r} dataset has no mount block (it is eye-in-hand); "
                       f"this one says {json.dumps(kind)}: its format must be {FORMAT_V2!r}")
        return EYE_IN_HAND
    if "mount" not in meta:
        raise _err(file, "mount", f"missing (a {FORMAT_V2!r} dataset says its mount, e.g. "
                   f'{{"kind": "{EYE_TO_HAND}"}})')
    b = _block(meta, "mount", file)
    kind = _req(b, "kind", file, "mount")
    if kind not in MOUNTS:
        raise _err(file, "mount.kind", f"expected one of {', '.join(MOUNTS)}, got {json.dumps(kind)}")
    unknown = sorted(set(b) - {"kind"})
    if unknown:
        raise _err(file, "mount", f"unknown key(s) {unknown} (a mount block has only kind)")
    return str(kind)


def _parse_meta(folder: Path) -> tuple[JsonObject, bytes, RobotInfo, _Chain, CameraModel | None, BoardSpec | None, str]:
    file = folder / META_FILE
    meta, raw = _read_json_file(file)
    if "format" not in meta:
        raise _err(file, "format", f"missing (expected {FORMAT!r} or {FORMAT_V2!r})")
    if meta["format"] not in FORMATS:
        raise _err(file, "format", f"expected {FORMAT!r} or {FORMAT_V2!r}, got {json.dumps(meta['format'])}")
    mount = _parse_mount(meta, file)
    robot, chain = _parse_robot(meta, folder, file)
    camera = _parse_camera(_block(meta, "camera", file), file) if meta.get("camera") is not None else None
    board = _parse_board(_block(meta, "board", file), file) if meta.get("board") is not None else None
    return meta, raw, robot, chain, camera, board, mount


# --------------------------------------------------------------------------------------------------
# shots.jsonl


def _shot_id(obj: Mapping[str, JsonValue], file: Path, line: int) -> int:
    """The shot's "id": a non-negative integer."""
    if "id" not in obj:
        raise _err(file, "id", "missing", line)
    return _int(obj["id"], file, "id", line, minimum=0)


def _shot_q(obj: Mapping[str, JsonValue], file: Path, line: int, robot: RobotInfo, chain: _Chain) -> F64:
    """The shot's "q": (n,) joint positions, rad, checked against the chain's joints and limits."""
    if "q" not in obj:
        raise _err(file, "q", "missing", line)
    qv = obj["q"]
    if not isinstance(qv, list):
        raise _err(file, "q", f"expected a list of joint positions (rad), got {json.dumps(qv)[:40]}", line)
    q = np.array([_number(x, file, f"q[{k}]", line) for k, x in enumerate(qv)], dtype=np.float64)
    _check_q(q, robot, chain, file, line)
    return q


def _shot_has_image(obj: Mapping[str, JsonValue], file: Path, line: int) -> bool:
    """True for an image shot, False for a measured-pose shot; a shot carries exactly one of them."""
    has_img, has_T = obj.get("image") is not None, obj.get("T_board_camera") is not None
    if has_img and has_T:
        raise _err(file, "image/T_board_camera", "a shot carries either an image or a measured T_board_camera, not both", line)
    if not has_img and not has_T:
        raise _err(file, "image/T_board_camera", "a shot must carry an image or a measured T_board_camera", line)
    return has_img


def _shot_image(
    obj: Mapping[str, JsonValue],
    sid: int,
    line: int,
    folder: Path,
    camera: CameraModel | None,
    board: BoardSpec | None,
    check_images: bool,
) -> Path:
    """The shot's "image": a path relative to the folder of an existing file; with check_images
    also decoded and its size checked against the camera. The dataset must have camera and board."""
    file = folder / SHOTS_FILE
    for what, val in (("camera", camera), ("board", board)):
        if val is None:
            raise _err(folder / META_FILE, what, f"missing, but {file} line {line} (shot {sid}) carries an image")
    rel = obj["image"]
    if not isinstance(rel, str) or not rel:
        raise _err(file, "image", f"expected a relative path string, got {json.dumps(rel)}", line)
    image = _relative_inside(rel, folder, file, "image", line)
    path = folder / image
    if not path.is_file():
        raise _err(file, "image", f"{path} not found", line)
    if check_images:
        assert camera is not None
        _check_image_file(path, camera, file, line)
    return image


def _check_image_file(path: Path, camera: CameraModel, file: Path, line: int) -> None:
    """The image at path decodes (cv2.imread) and is camera.width x camera.height px."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _err(file, "image", f"{path} cannot be read as an image (cv2.imread failed)", line)
    if img.shape[:2] != (camera.height, camera.width):
        raise _err(
            file,
            "image",
            f"{path} is {img.shape[1]}x{img.shape[0]} px but camera is {camera.width}x{camera.height}",
            line,
        )


def _shot_pose(obj: Mapping[str, JsonValue], file: Path, line: int) -> F64:
    """The shot's measured "T_board_camera": a (4, 4) rigid transform, m."""
    T = _matrix(obj["T_board_camera"], 4, 4, file, "T_board_camera", line)
    if not is_rigid(T, RIGID_TOL):
        R = T[:3, :3]
        dev = float(np.max(np.abs(R.T @ R - np.eye(3))))
        raise _err(
            file,
            "T_board_camera",
            f"not a rigid transform (|R^T R - I| = {dev:.2g}, det R = {np.linalg.det(R):.6g}, last row {T[3].tolist()})",
            line,
        )
    return T


def _parse_shot(
    obj: JsonValue,
    line: int,
    folder: Path,
    robot: RobotInfo,
    chain: _Chain,
    camera: CameraModel | None,
    board: BoardSpec | None,
    check_images: bool,
) -> Shot:
    """One shots.jsonl line (parsed JSON, 1-based line number) -> Shot: one step per field, each
    with its own message; keys outside SHOT_KEYS are kept in extra."""
    file = folder / SHOTS_FILE
    if not isinstance(obj, dict):
        raise _err(file, None, f"expected a JSON object, got {json.dumps(obj)[:40]}", line)
    sid = _shot_id(obj, file, line)
    q = _shot_q(obj, file, line, robot, chain)
    image: Path | None = None
    T: F64 | None = None
    if _shot_has_image(obj, file, line):
        image = _shot_image(obj, sid, line, folder, camera, board, check_images)
    else:
        T = _shot_pose(obj, file, line)
    extra = {k: v for k, v in obj.items() if k not in SHOT_KEYS}
    return Shot(sid, q, image, T, extra)


def _parse_shots(
    folder: Path,
    robot: RobotInfo,
    chain: _Chain,
    camera: CameraModel | None,
    board: BoardSpec | None,
    check_images: bool,
) -> tuple[tuple[Shot, ...], tuple[str, ...], bytes, int]:
    """(shots, warnings, raw bytes, byte length of the valid prefix)."""
    file = folder / SHOTS_FILE
    try:
        raw = file.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{file}: missing file (an empty dataset has an empty shots.jsonl)") from None
    except OSError as e:
        raise DatasetError(f"{file}: cannot read: {e}") from e
    lines = raw.split(b"\n")
    shots: list[Shot] = []
    warnings: list[str] = []
    first_line: dict[int, int] = {}
    offset = 0
    good_end = 0
    for i, text in enumerate(lines, start=1):
        last_partial = i == len(lines) and text != b""  # no newline after it: possibly cut short
        end = offset + len(text) + (0 if last_partial else 1)
        if text.strip():
            try:
                obj = json.loads(text)
            except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
                if last_partial:
                    warnings.append(
                        f"{file} line {i}: skipped a truncated last line ({len(text)} bytes without a newline; "
                        "the writer was probably stopped mid-write)"
                    )
                    break
                raise _err(file, None, f"bad JSON: {e}", i) from e
            shot = _parse_shot(obj, i, folder, robot, chain, camera, board, check_images)
            if shot.id in first_line:
                raise _err(file, "id", f"duplicate shot id {shot.id} (first on line {first_line[shot.id]})", i)
            first_line[shot.id] = i
            shots.append(shot)
        offset = end
        good_end = end
    return tuple(shots), tuple(warnings), raw, min(good_end, len(raw))


def load_dataset(folder: Path | str, *, check_images: bool = True) -> Dataset:
    """Read and validate a dataset folder. check_images: also decode every image (cv2.imread) and
    check its size against the camera; without it images need only exist.
    Raises DatasetError naming the file, line and field at fault."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: dataset folder not found")
    meta, meta_raw, robot, chain, camera, board, mount = _parse_meta(folder)
    shots, warnings, shots_raw, _ = _parse_shots(folder, robot, chain, camera, board, check_images)
    extra = {k: v for k, v in meta.items() if k not in RESERVED_KEYS}
    return Dataset(folder, robot, camera, board, MappingProxyType(extra), shots, warnings, meta_raw, shots_raw,
                   mount)


# --------------------------------------------------------------------------------------------------
# Writing


def _dumps(obj: object, what: str, separators: tuple[str, str] | None = None) -> str:
    try:
        return dumps(obj, indent=None, strict=True, separators=separators)  # NaN and unknown objects refused
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{what}: cannot be written as JSON: {e}") from e


def _is_scalar(v: JsonValue) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def _pretty(v: JsonValue, level: int = 0) -> str:
    """JSON for people: objects one key a line, number lists on one line, matrices one row a line."""
    ind, ind1 = "  " * level, "  " * (level + 1)
    if isinstance(v, dict):
        if not v:
            return "{}"
        items = [f"{ind1}{json.dumps(k)}: {_pretty(x, level + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + ind + "}"
    if isinstance(v, list):
        if all(_is_scalar(x) for x in v):
            return json.dumps(v, separators=(", ", ": "))
        if all(isinstance(x, list) and all(_is_scalar(y) for y in x) for x in v):
            rows = [ind1 + json.dumps(x, separators=(", ", ": ")) for x in v]
            return "[\n" + ",\n".join(rows) + "\n" + ind + "]"
        return "[\n" + ",\n".join(ind1 + _pretty(x, level + 1) for x in v) + "\n" + ind + "]"
    return json.dumps(v)


def _dumps_pretty(obj: object, what: str) -> str:
    plain: JsonValue = json.loads(_dumps(obj, what))  # numpy -> plain types, NaN refused
    return _pretty(plain) + "\n"


def _camera_block(c: CameraModel) -> JsonObject:
    return {"width": int(c.width), "height": int(c.height), "K": c.K.tolist(), "dist": c.dist.tolist()}


def _board_block(b: BoardSpec) -> JsonObject:
    return b.to_dict()


class DatasetWriter:
    """Appends shots to a dataset folder (from ``create_dataset`` or ``open_for_append``).

    One writer per folder at a time (an advisory lock on shots.jsonl enforces it). Use as a
    context manager or call ``close()``.
    """

    def __init__(
        self,
        folder: Path,
        robot: RobotInfo,
        camera: CameraModel | None,
        board: BoardSpec | None,
        extra: Mapping[str, JsonValue],
        chain: _Chain,
        ids: set[int],
        warnings: tuple[str, ...] = (),
    ) -> None:
        self.folder = folder
        self.robot = robot
        self.camera = camera
        self.board = board
        self._extra = dict(extra)
        self._chain = chain
        self._ids = set(ids)
        self.warnings = warnings
        self._shots_path = folder / SHOTS_FILE
        self._fd: int | None = os.open(self._shots_path, os.O_WRONLY | os.O_APPEND)
        try:
            import fcntl

            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no lock
            pass
        except OSError as e:
            os.close(self._fd)
            self._fd = None
            raise DatasetError(f"{self._shots_path}: already open for writing by another writer") from e

    # -- state
    @property
    def extra(self) -> Mapping[str, JsonValue]:
        return MappingProxyType(self._extra)

    @property
    def ids(self) -> frozenset[int]:
        """Shot ids already recorded."""
        return frozenset(self._ids)

    @property
    def next_id(self) -> int:
        """The id the next shot should take: one past the largest recorded (0 for a new dataset)."""
        return max(self._ids) + 1 if self._ids else 0

    # -- writing
    def append(self, shot: Shot) -> None:
        """Validate one shot and append it as one line, flushed and fsync'ed before returning."""
        if self._fd is None:
            raise DatasetError(f"{self._shots_path}: writer is closed")
        where = f"{self._shots_path}: shot {shot.id}"
        if shot.id in self._ids:
            raise DatasetError(f"{where}: id {shot.id} is already recorded (next free id {self.next_id})")
        _check_q(shot.q, self.robot, self._chain, self._shots_path, None, shot_id=shot.id)
        rec: dict[str, object] = {"id": shot.id, "q": [float(v) for v in shot.q]}
        if shot.image is not None:
            if self.camera is None or self.board is None:
                raise DatasetError(f"{where}: carries an image but the dataset has no camera/board in {META_FILE}")
            rel = _relative_inside(PurePosixPath(shot.image).as_posix(), self.folder, self._shots_path, "image")
            if not (self.folder / rel).is_file():
                raise DatasetError(f"{where}: image {self.folder / rel} not found (save it with save_image first)")
            rec["image"] = PurePosixPath(rel).as_posix()
        else:
            assert shot.T_board_camera is not None
            rec["T_board_camera"] = shot.T_board_camera.tolist()
        rec.update(shot.extra)
        data = (_dumps(rec, where, separators=(",", ":")) + "\n").encode()
        # One write of the whole line with O_APPEND, then fsync: a crash leaves at most a cut last
        # line, which loading skips with a warning.
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self._ids.add(shot.id)

    def save_image(self, shot_id: int, image: NDArray[np.uint8 | np.uint16]) -> Path:
        """Write a shot's image as PNG atomically (temp file + fsync + rename); return its path
        relative to the folder (``images/000042.png``). image: (H, W) or (H, W, 3|4) uint8/uint16, BGR."""
        if shot_id in self._ids:
            raise DatasetError(f"{self._shots_path}: shot {shot_id} is already recorded; its image must not change")
        img = np.asarray(image)
        if img.dtype not in (np.uint8, np.uint16) or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))):
            raise DatasetError(f"shot {shot_id}: image must be (H, W) or (H, W, 3) uint8/uint16, got {img.dtype} {img.shape}")
        if self.camera is not None and img.shape[:2] != (self.camera.height, self.camera.width):
            raise DatasetError(
                f"shot {shot_id}: image is {img.shape[1]}x{img.shape[0]} px but camera is {self.camera.width}x{self.camera.height}"
            )
        rel = Path(IMAGES_DIR) / f"{shot_id:06d}.png"
        final = self.folder / rel
        final.parent.mkdir(exist_ok=True)
        tmp = final.with_name(f".{final.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.png")
        try:
            if not cv2.imwrite(str(tmp), img):
                raise DatasetError(f"{final}: cv2.imwrite failed")
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, final)
        except BaseException as e:
            tmp.unlink(missing_ok=True)
            if isinstance(e, cv2.error):
                raise DatasetError(f"{final}: cannot write image: {e}") from e
            raise
        _fsync_dir(final.parent)
        return rel

    def update_extra(self, key: str, value: object) -> None:
        """Set one optional top-level key of dataset.json (e.g. a saved plan), rewriting the file
        atomically. Keys inside the file this writer does not know about are kept."""
        if not isinstance(key, str) or not key or key in RESERVED_KEYS:
            raise DatasetError(f"{self.folder / META_FILE}: cannot set key {key!r} (reserved: {', '.join(RESERVED_KEYS)})")
        path = self.folder / META_FILE
        meta, _ = _read_json_file(path)
        updated: dict[str, object] = {**meta, key: value}  # an existing key keeps its place
        _atomic_write(path, _dumps_pretty(updated, f"{path}, field {key}").encode())
        self._extra[key] = json.loads(_dumps(value, key))

    def dataset(self, *, check_images: bool = True) -> Dataset:
        """Load what has been written so far."""
        return load_dataset(self.folder, check_images=check_images)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # releases the lock
            self._fd = None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def check_new_dataset_folder(folder: Path | str) -> None:
    """Raise DatasetError unless ``folder`` can become a new dataset: it does not exist yet and its
    nearest existing parent is a writable folder, or it is an empty writable folder. Creates
    nothing: callers check before planning or moving anything."""
    folder = Path(folder)
    if folder.exists() or folder.is_symlink():
        if not folder.is_dir():
            raise DatasetError(f"{folder}: exists and is not a folder; choose a new folder for the dataset")
        if (folder / META_FILE).exists() or (folder / SHOTS_FILE).exists():
            raise DatasetError(
                f"{folder}: already holds a dataset; continue it with `station acquire --resume {folder}` "
                "or choose another folder"
            )
        if any(folder.iterdir()):
            raise DatasetError(f"{folder}: folder is not empty; a new dataset needs a new or empty folder")
        parent = folder
    else:
        parent = folder.absolute().parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not parent.is_dir():
            raise DatasetError(f"{folder}: cannot be created: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(f"{folder}: cannot be created: {parent} is not writable")


def create_dataset(
    folder: Path | str,
    robot: RobotInfo,
    camera: CameraModel | None,
    board: BoardSpec | None,
    extra: Mapping[str, object] | None = None,
    *,
    urdf_source: Path | str,
    overwrite: bool = False,
    mount: str = EYE_IN_HAND,
) -> DatasetWriter:
    """Start a new dataset in folder (created if needed): copies urdf_source to folder/robot.urdf,
    writes dataset.json and an empty shots.jsonl. Refuses if folder already holds a dataset unless
    overwrite=True (which removes its dataset.json, shots.jsonl and images/ first).
    camera and board may be None only if every shot will carry a measured T_board_camera.
    mount: "eye-in-hand" (written as station.dataset/1) or "eye-to-hand" (station.dataset/2 with
    its mount block)."""
    folder = Path(folder)
    if mount not in MOUNTS:
        raise DatasetError(f"{folder}: unknown mount {mount!r} (choose from {', '.join(MOUNTS)})")
    meta_path = folder / META_FILE
    urdf_rel = _relative_inside(PurePosixPath(robot.urdf).as_posix(), folder, meta_path, "robot.urdf")
    try:
        urdf_bytes = Path(urdf_source).read_bytes()
        urdf_text = urdf_bytes.decode()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{urdf_source}: cannot read the URDF to copy into the dataset: {e}") from e
    chain = _inspect_chain(urdf_text, robot.base_frame, robot.flange_frame, meta_path, str(urdf_source))
    _check_listed_joints(robot.joints, chain, meta_path, str(urdf_source), robot.base_frame, robot.flange_frame)
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(RESERVED_KEYS))
    if clash:
        raise DatasetError(f"{meta_path}: extra keys {clash} are reserved")
    meta: dict[str, object] = {
        "format": FORMAT if mount == EYE_IN_HAND else FORMAT_V2,
        "robot": {
            "urdf": PurePosixPath(urdf_rel).as_posix(),
            "base_frame": robot.base_frame,
            "flange_frame": robot.flange_frame,
            "joints": list(robot.joints),
        },
    }
    if mount != EYE_IN_HAND:
        meta["mount"] = {"kind": mount}
    if camera is not None:
        meta["camera"] = _camera_block(camera)
    if board is not None:
        meta["board"] = _board_block(board)
    meta.update(extra)
    text = _dumps_pretty(meta, str(meta_path))

    shots_path = folder / SHOTS_FILE
    if meta_path.exists() or shots_path.exists():
        if not overwrite:
            raise DatasetError(f"{folder}: already holds a dataset; pass overwrite=True to replace it")
        shots_path.unlink(missing_ok=True)
        meta_path.unlink(missing_ok=True)
        shutil.rmtree(folder / IMAGES_DIR, ignore_errors=True)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / urdf_rel).parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file in the way, no permission
        raise DatasetError(f"{folder}: cannot create the dataset folder: {e.strerror or e}") from e
    _atomic_write(folder / urdf_rel, urdf_bytes)
    _atomic_write(meta_path, text.encode())
    fd = os.open(shots_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    os.fsync(fd)
    os.close(fd)
    _fsync_dir(folder)
    robot = RobotInfo(urdf_rel, robot.base_frame, robot.flange_frame, robot.joints)
    return DatasetWriter(folder, robot, camera, board, json.loads(_dumps(extra, "extra")), chain, set())


def open_for_append(folder: Path | str) -> DatasetWriter:
    """Resume a dataset: validates it (images must exist; they are not decoded), repairs a
    truncated last line of shots.jsonl (cut off; reported in ``writer.warnings``) and returns a
    writer whose ``next_id`` continues after the recorded shots."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: dataset folder not found")
    meta, _, robot, chain, camera, board, _ = _parse_meta(folder)
    shots, warnings, raw, good_end = _parse_shots(folder, robot, chain, camera, board, check_images=False)
    path = folder / SHOTS_FILE
    if good_end < len(raw):  # a cut last line: drop it so the next line starts clean
        with open(path, "r+b") as f:
            f.truncate(good_end)
            f.flush()
            os.fsync(f.fileno())
        warnings = warnings + (f"{path}: removed the truncated last line ({len(raw) - good_end} bytes) before appending",)
    elif raw and not raw.endswith(b"\n"):  # a complete last line without its newline
        with open(path, "ab") as f:
            f.write(b"\n")
            f.flush()
            os.fsync(f.fileno())
    extra = {k: v for k, v in meta.items() if k not in RESERVED_KEYS}
    return DatasetWriter(folder, robot, camera, board, extra, chain, {s.id for s in shots}, warnings)
