"""Poses measured by other tools -> a ``station.dataset/1`` folder (``station import``).

The source is a CSV file (a header row, then one row per shot) or a JSON file (a list of objects,
or ``{"shots": [...]}``), each row holding the robot's joint values and the measured camera pose.

Columns / keys (names are case-sensitive; other columns are kept in the shot's ``import_extra``):

- joints: the URDF chain's joint names, else ``q1`` .. ``qn``; in JSON also ``"q": [..]``;
- position: ``x y z``; in JSON also ``"xyz": [..]``;
- rotation, by ``ImportOptions.rotation``:
  ``quat-wxyz`` / ``quat-xyzw``: ``qw qx qy qz`` (JSON ``"quat": [..]`` in that order), a unit
  quaternion (normalised when within 1e-3 of unit norm, else refused);
  ``rotvec``: ``rx ry rz`` (axis times angle; JSON ``"rotvec"``);
  ``rpy``: ``roll pitch yaw``, fixed-axis as in URDF: R = Rz(yaw) Ry(pitch) Rx(roll) (JSON ``"rpy"``);
  ``matrix``: ``r11 .. r33`` row-major (JSON ``"R"``: 3x3, or ``"T"``: 4x4 with the position in it);
- optional ``id`` (a non-negative integer; default the row's index from 0).

``ImportOptions.pose``: ``T_board_camera`` (the camera's pose in the board frame, what a dataset
stores) or ``T_camera_board`` (the board's / marker's pose in the camera frame, what PnP and most
marker trackers report; inverted on import). Units: positions m or mm, joint values and rotation
angles (rotvec, rpy) rad or deg, converted here to SI.

Every bad row is refused with a ``DatasetError`` naming the file, the row (1-based data row; for
CSV also the line) and the column.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib.export import urdf_origin_to_T
from calib.se3 import inv, make_T, rotvec_to_R
from station.dataset import RobotInfo, Shot, create_dataset
from station.errors import DatasetError

F64 = NDArray[np.float64]

ROTATIONS = ("quat-wxyz", "quat-xyzw", "rotvec", "rpy", "matrix")
POSES = ("T_board_camera", "T_camera_board")
ROT_COLUMNS = {
    "quat-wxyz": ("qw", "qx", "qy", "qz"),
    "quat-xyzw": ("qx", "qy", "qz", "qw"),
    "rotvec": ("rx", "ry", "rz"),
    "rpy": ("roll", "pitch", "yaw"),
    "matrix": tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
}
ROT_KEYS = {"quat-wxyz": "quat", "quat-xyzw": "quat", "rotvec": "rotvec", "rpy": "rpy", "matrix": "R"}
POS_COLUMNS = ("x", "y", "z")
QUAT_NORM_TOL = 1e-3
ORTHO_TOL = 1e-6


@dataclass(frozen=True)
class ImportOptions:
    """How to read the source. rotation: one of ROTATIONS; pose: one of POSES; length_unit: "m" |
    "mm" (positions); angle_unit: "rad" | "deg" (rotvec, rpy); joint_unit: "rad" | "deg" (None: as
    angle_unit); format: "csv" | "json" | None (by the file's suffix); joint_columns: column names
    of the joints in chain order (None: the joint names, else q1..qn); mount: "eye-in-hand" (a
    station.dataset/1 folder) or "eye-to-hand" (the camera fixed, the board or marker on the
    flange: a station.dataset/2 folder)."""

    rotation: str = "quat-wxyz"
    pose: str = "T_board_camera"
    length_unit: str = "m"
    angle_unit: str = "rad"
    joint_unit: str | None = None
    format: str | None = None
    joint_columns: tuple[str, ...] | None = None
    mount: str = "eye-in-hand"

    def __post_init__(self) -> None:
        for name, value, allowed in (("rotation", self.rotation, ROTATIONS), ("pose", self.pose, POSES),
                                     ("length unit", self.length_unit, ("m", "mm")),
                                     ("angle unit", self.angle_unit, ("rad", "deg")),
                                     ("joint unit", self.joint_unit or "rad", ("rad", "deg")),
                                     ("format", self.format or "csv", ("csv", "json")),
                                     ("mount", self.mount, ("eye-in-hand", "eye-to-hand"))):
            if value not in allowed:
                raise DatasetError(f"unknown {name} {value!r} (choose from {', '.join(allowed)})")

    @property
    def m_per_length(self) -> float:
        return 1e-3 if self.length_unit == "mm" else 1.0

    @property
    def rad_per_angle(self) -> float:
        return math.pi / 180.0 if self.angle_unit == "deg" else 1.0

    @property
    def rad_per_joint(self) -> float:
        return math.pi / 180.0 if (self.joint_unit or self.angle_unit) == "deg" else 1.0


@dataclass(frozen=True)
class ImportResult:
    """folder: the dataset written; n_shots; base_frame, flange_frame: the chain used;
    joint_columns: the columns read as joints, in order."""

    folder: Path
    n_shots: int
    base_frame: str
    flange_frame: str
    joint_columns: tuple[str, ...]


@dataclass(frozen=True)
class _Row:
    number: int  # 1-based data row
    line: int | None  # CSV line (header = line 1)
    values: Mapping[str, Any]


def _where(path: Path, row: _Row, column: str | None = None) -> str:
    s = f"{path} row {row.number}"
    if row.line is not None:
        s += f" (line {row.line})"
    if column is not None:
        s += f", column {column}"
    return s


def _read_rows(path: Path, fmt: str) -> list[_Row]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read: {e}") from e
    if fmt == "json":
        try:
            doc = json.loads(text)
        except ValueError as e:
            raise DatasetError(f"{path}: not valid JSON: {e}") from e
        items = doc.get("shots") if isinstance(doc, dict) else doc
        if not isinstance(items, list):
            raise DatasetError(f"{path}: expected a JSON list of rows or {{\"shots\": [...]}}")
        rows = []
        for i, it in enumerate(items):
            if not isinstance(it, dict):
                raise DatasetError(f"{path} row {i + 1}: expected a JSON object, got {type(it).__name__}")
            rows.append(_Row(i + 1, None, it))
        return rows
    reader = csv.reader(text.splitlines())
    try:
        header = next(reader)
    except StopIteration:
        raise DatasetError(f"{path}: empty file (expected a header row, then one row per shot)") from None
    header = [h.strip() for h in header]
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise DatasetError(f"{path} line 1: duplicate column(s) {', '.join(dup)}")
    rows = []
    for line_no, cells in enumerate(reader, start=2):
        if not cells or all(not c.strip() for c in cells):
            continue  # blank line
        n = len(rows) + 1
        if len(cells) != len(header):
            raise DatasetError(f"{path} row {n} (line {line_no}): {len(cells)} values for {len(header)} columns")
        rows.append(_Row(n, line_no, {h: c.strip() for h, c in zip(header, cells, strict=True)}))
    return rows


def _num(v: Any, path: Path, row: _Row, col: str) -> float:
    if isinstance(v, bool) or v is None:
        raise DatasetError(f"{_where(path, row, col)}: expected a number, got {json.dumps(v)}")
    if isinstance(v, (int, float)):
        f = float(v)
    else:
        try:
            f = float(str(v))
        except ValueError:
            raise DatasetError(f"{_where(path, row, col)}: not a number ({v!r})") from None
    if not math.isfinite(f):
        raise DatasetError(f"{_where(path, row, col)}: not a finite number ({v!r})")
    return f


def _vector(row: _Row, path: Path, key: str | None, columns: Sequence[str]) -> F64:
    """Values of `columns`, or of the JSON array `key` when the row has it."""
    vals = row.values
    if key is not None and key in vals:
        arr = vals[key]
        if not isinstance(arr, list) or len(arr) != len(columns):
            raise DatasetError(f"{_where(path, row, key)}: expected a list of {len(columns)} numbers, got "
                               f"{json.dumps(arr)[:80]}")
        return np.array([_num(v, path, row, f"{key}[{i}]") for i, v in enumerate(arr)])
    missing = [c for c in columns if c not in vals]
    if missing:
        alt = f" (or a list {key!r})" if key else ""
        raise DatasetError(f"{_where(path, row, missing[0])}: missing{alt}; this row has {', '.join(list(vals)[:12])}")
    return np.array([_num(vals[c], path, row, c) for c in columns])


def _rotation(row: _Row, path: Path, opts: ImportOptions) -> tuple[F64, F64 | None]:
    """(R (3, 3), position from a 4x4 "T" or None)."""
    vals = row.values
    if opts.rotation == "matrix" and "T" in vals:
        T = vals["T"]
        if not (isinstance(T, list) and len(T) == 4 and all(isinstance(r, list) and len(r) == 4 for r in T)):
            raise DatasetError(f"{_where(path, row, 'T')}: expected a 4x4 list of lists")
        A = np.array([[_num(v, path, row, f"T[{i}][{j}]") for j, v in enumerate(r)] for i, r in enumerate(T)])
        if not np.allclose(A[3], [0, 0, 0, 1], atol=ORTHO_TOL):
            raise DatasetError(f"{_where(path, row, 'T[3]')}: last row must be [0, 0, 0, 1], got {A[3].tolist()}")
        return _check_R(A[:3, :3], path, row, "T"), A[:3, 3]
    key = ROT_KEYS[opts.rotation]
    cols = ROT_COLUMNS[opts.rotation]
    if opts.rotation == "matrix" and key in vals:
        Rv = vals[key]
        if not (isinstance(Rv, list) and len(Rv) == 3 and all(isinstance(r, list) and len(r) == 3 for r in Rv)):
            raise DatasetError(f"{_where(path, row, key)}: expected a 3x3 list of lists")
        R = np.array([[_num(v, path, row, f"R[{i}][{j}]") for j, v in enumerate(r)] for i, r in enumerate(Rv)])
        return _check_R(R, path, row, key), None
    v = _vector(row, path, key, cols)
    if opts.rotation.startswith("quat"):
        xyzw = np.r_[v[1:], v[0]] if opts.rotation == "quat-wxyz" else v
        nrm = float(np.linalg.norm(xyzw))
        if abs(nrm - 1.0) > QUAT_NORM_TOL:
            raise DatasetError(f"{_where(path, row, key if key in vals else '/'.join(cols))}: quaternion norm "
                               f"{nrm:.6g} is not 1 (wrong order or not a quaternion? --rotation {opts.rotation})")
        return Rotation.from_quat(xyzw / nrm).as_matrix(), None
    if opts.rotation == "rotvec":
        return rotvec_to_R(v * opts.rad_per_angle), None
    if opts.rotation == "rpy":
        return urdf_origin_to_T((0, 0, 0), v * opts.rad_per_angle)[:3, :3], None
    return _check_R(v.reshape(3, 3), path, row, "r11..r33"), None


def _check_R(R: F64, path: Path, row: _Row, col: str) -> F64:
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHO_TOL or np.linalg.det(R) < 0:
        raise DatasetError(f"{_where(path, row, col)}: not a rotation matrix (|R^T R - I| = {err:.3g}, "
                           f"det = {np.linalg.det(R):.6g})")
    return R


def _chain(urdf_text: str, base: str, flange: str) -> tuple[tuple[str, ...], F64, F64]:
    """(joint names, lower, upper) of the base -> flange chain; +-inf for continuous joints."""
    from calib.model import KinematicModel

    km = KinematicModel.from_urdf(urdf_text, base, flange)
    lo, hi = km.lower.copy(), km.upper.copy()
    for k in range(km.n):  # continuous joints (cos, sin): no limits (the model maps them to -pi..pi)
        if km.pin_model.joints[k + 1].nq == 2:
            lo[k], hi[k] = -math.inf, math.inf
    return km.joint_names, lo, hi


def _joint_columns(rows: Sequence[_Row], joints: tuple[str, ...], options: ImportOptions, base_frame: str,
                   flange_frame: str) -> tuple[str, ...]:
    """The columns read as joints, in chain order: options.joint_columns, else the joint names
    when the first row has them all (or a "q" list), else q1..qn; one per joint of the chain."""
    jcols = options.joint_columns
    if jcols is None:
        first = rows[0].values
        jcols = joints if all(j in first for j in joints) or "q" in first else tuple(f"q{i + 1}" for i in range(len(joints)))
    jcols = tuple(jcols)
    if len(jcols) != len(joints):
        raise DatasetError(f"{len(jcols)} joint columns given ({', '.join(jcols)}) for the {len(joints)} joints of "
                           f"{base_frame} -> {flange_frame} ({', '.join(joints)})")
    return jcols


def _row_q(row: _Row, source: Path, jcols: tuple[str, ...], joints: tuple[str, ...], lower: F64, upper: F64,
           options: ImportOptions) -> F64:
    """The row's (n,) joint values, rad, each within its joint's limits (a hint when the values
    look like degrees read as radians)."""
    q = _vector(row, source, "q", jcols) * options.rad_per_joint
    for k, name in enumerate(joints):
        if not (lower[k] - 1e-9 <= q[k] <= upper[k] + 1e-9):
            col = jcols[k] if jcols[k] in row.values else f"q[{k}]"
            hint = " (degrees? use --joint-unit deg)" if options.rad_per_joint == 1.0 and abs(q[k]) > 2 * math.pi else ""
            raise DatasetError(f"{_where(source, row, col)}: {q[k]:.6g} rad is outside the limits of {name} "
                               f"[{lower[k]:.4f}, {upper[k]:.4f}]{hint}")
    return q


def _row_T(row: _Row, source: Path, options: ImportOptions) -> F64:
    """The row's pose as (4, 4) T_board_camera, m (rotation and position read by options, inverted
    when the source gives T_camera_board)."""
    R, p_T = _rotation(row, source, options)
    p = p_T if p_T is not None else _vector(row, source, "xyz", POS_COLUMNS)
    T = make_T(R, p * options.m_per_length)
    return inv(T) if options.pose == "T_camera_board" else T


def _row_id(row: _Row, source: Path) -> int:
    """The row's shot id: its "id" column (a non-negative integer), else the row's index from 0."""
    if "id" not in row.values:
        return row.number - 1
    v = row.values["id"]
    try:
        sid = int(v) if not isinstance(v, (bool, float)) else -1
    except (TypeError, ValueError):
        sid = -1
    if sid < 0:
        raise DatasetError(f"{_where(source, row, 'id')}: expected a non-negative integer, got {v!r}")
    return sid


def _import_meta(source: Path, fmt: str, options: ImportOptions, jcols: tuple[str, ...]) -> dict[str, Any]:
    """The dataset's "import" block: where the poses came from and how they were read."""
    return {
        "import": {
            "source": str(source),
            "sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
            "format": fmt,
            "rotation": options.rotation,
            "pose": options.pose,
            "length_unit": options.length_unit,
            "angle_unit": options.angle_unit,
            "joint_unit": options.joint_unit or options.angle_unit,
            "joint_columns": list(jcols),
            "mount": options.mount,
        }
    }


def import_poses(
    source: Path | str,
    out: Path | str,
    urdf: Path | str,
    options: ImportOptions = ImportOptions(),
    *,
    base_frame: str | None = None,
    flange_frame: str | None = None,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> ImportResult:
    """Read source (CSV/JSON, see module docstring) and write a station.dataset/1 folder at out
    (station.dataset/2 for options.mount "eye-to-hand")
    with the URDF copied in. base_frame / flange_frame: default the URDF's root link and its
    ``flange``/``tool0`` (``calib.ik.default_frames``). Every row is validated before anything is
    written. Raises DatasetError naming the file, row and column at fault."""
    from calib.ik import default_frames, model_from_urdf

    source, out, urdf = Path(source), Path(out), Path(urdf)
    fmt = options.format or ("json" if source.suffix.lower() == ".json" else "csv")
    try:
        urdf_text = urdf.read_text()
    except OSError as e:
        raise DatasetError(f"{urdf}: cannot read the URDF: {e.strerror or e}") from e
    if base_frame is None or flange_frame is None:
        b, f = default_frames(model_from_urdf(urdf_text))
        base_frame, flange_frame = base_frame or b, flange_frame or f
    joints, lower, upper = _chain(urdf_text, base_frame, flange_frame)
    if not overwrite and (out / "dataset.json").exists():
        raise DatasetError(f"{out}: already holds a dataset (overwrite it with --overwrite)")
    rows = _read_rows(source, fmt)
    if not rows:
        raise DatasetError(f"{source}: no rows")
    jcols = _joint_columns(rows, joints, options, base_frame, flange_frame)
    known = set(jcols) | set(POS_COLUMNS) | set(ROT_COLUMNS[options.rotation]) | {"id", "q", "xyz", "T",
                                                                                   ROT_KEYS[options.rotation]}
    shots: list[Shot] = []
    seen: dict[int, int] = {}
    for row in rows:
        q = _row_q(row, source, jcols, joints, lower, upper, options)
        T = _row_T(row, source, options)
        sid = _row_id(row, source)
        if sid in seen:
            raise DatasetError(f"{_where(source, row, 'id')}: shot id {sid} repeats row {seen[sid]}")
        seen[sid] = row.number
        extra = {k: v for k, v in row.values.items() if k not in known}
        shots.append(Shot(sid, q, T_board_camera=T, extra={"import_row": row.number, **({"import_extra": extra} if extra else {})}))
    info = RobotInfo(Path(urdf.name if urdf.suffix == ".urdf" else "robot.urdf"), base_frame, flange_frame, joints)
    meta = _import_meta(source, fmt, options, jcols)
    writer = create_dataset(out, info, None, None, meta, urdf_source=urdf, overwrite=overwrite, mount=options.mount)
    with writer:
        for i, s in enumerate(shots):
            writer.append(s)
            if progress:
                progress(i + 1, len(shots))
    return ImportResult(out, len(shots), base_frame, flange_frame, jcols)


__all__ = ["POSES", "ROTATIONS", "ImportOptions", "ImportResult", "import_poses"]
