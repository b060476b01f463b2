"""The app's one JSON normaliser and one crash-safe file writer.

``to_jsonable`` turns numpy arrays and scalars, paths, mappings and tuples into plain JSON types;
``atomic_write_bytes`` / ``atomic_write_text`` write a file so that a crash leaves either the old
or the new content, never a mix: temp file in the same folder, fsync, rename, fsync the folder.
Files get the permissions the user's umask gives (as ``open`` would), not mkstemp's 0600.
"""

from __future__ import annotations

import enum
import json
import math
import os
import uuid
from collections.abc import Mapping
from pathlib import Path, PurePath, PurePosixPath
from typing import Any

import numpy as np

from drivers.protocols import JsonObject, JsonValue

# Any: to_jsonable's result has the shape of its input (callers name it, e.g. JsonObject for a
# mapping), and dumps forwards **kw to json.dumps verbatim.

def to_jsonable(v: object, *, strict: bool = False) -> Any:
    """v as plain JSON types: numpy arrays -> (nested) lists, numpy scalars -> bool/int/float,
    paths -> POSIX strings, mappings -> dicts with string keys, tuples -> lists, enums -> their
    value. Non-finite floats become None and other objects their str(), unless ``strict``: then
    both raise (ValueError, TypeError), so that what is written is exactly what was given."""
    if v is None or isinstance(v, (str, bool)):
        return v
    if isinstance(v, enum.Enum):
        return to_jsonable(v.value, strict=strict)
    if isinstance(v, (int, np.integer)) and not isinstance(v, np.bool_):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isfinite(f):
            return f
        if strict:
            raise ValueError(f"non-finite number {f}")
        return None
    if isinstance(v, np.ndarray):
        return to_jsonable(v.tolist(), strict=strict)
    if isinstance(v, PurePath):
        return PurePosixPath(v).as_posix()
    if isinstance(v, Mapping):
        if strict and not all(isinstance(k, (str, int)) for k in v):
            raise TypeError(f"mapping keys must be strings, got {sorted({type(k).__name__ for k in v})}")
        return {str(k): to_jsonable(x, strict=strict) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_jsonable(x, strict=strict) for x in v]
    if strict:
        raise TypeError(f"{type(v).__name__} is not JSON-serialisable")
    return str(v)


def dumps(obj: object, *, indent: int | None = 2, strict: bool = False, **kw: Any) -> str:
    """``json.dumps(to_jsonable(obj, strict=strict))``, NaN never written (see ``to_jsonable``)."""
    return json.dumps(to_jsonable(obj, strict=strict), indent=indent, allow_nan=False, **kw)


def fsync_dir(path: Path) -> None:
    """fsync a folder, so a rename or a new file in it survives a crash (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # platforms without directory fds
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write data to path atomically: a temp file in the same folder, fsync, rename over path,
    fsync the folder. The file's mode follows the umask (0666 & ~umask). Raises OSError."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    """``atomic_write_bytes`` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


__all__ = ["atomic_write_bytes", "atomic_write_text", "dumps", "fsync_dir", "to_jsonable"]


# ----------------------------------------------------------------------------------------------
# Narrowing a JSON value read back from disk (calibration.json, model.json, a dataset's records) to
# what the reader expects: one home, so every reader says the same thing about a malformed file.
# ``where`` prefixes the message (e.g. "calibration.json: "). TypeError for the wrong kind, as the
# readers' callers turn it into their own error naming the file.


def json_object(v: JsonValue, where: str = "") -> JsonObject:
    """v as a JSON object (dict)."""
    if not isinstance(v, dict):
        raise TypeError(f"{where}expected an object, got {type(v).__name__}")
    return v


def json_list(v: JsonValue, where: str = "") -> list[JsonValue]:
    """v as a JSON list."""
    if not isinstance(v, list):
        raise TypeError(f"{where}expected a list, got {type(v).__name__}")
    return v


def json_float(v: JsonValue, where: str = "") -> float:
    """float(v) of a JSON number (or numeric string); ValueError as float() raises it."""
    if not isinstance(v, (int, float, str)):
        raise TypeError(f"{where}expected a number, got {type(v).__name__}")
    return float(v)


def json_int(v: JsonValue, where: str = "") -> int:
    """int(v) of a JSON number (or numeric string); ValueError as int() raises it."""
    if not isinstance(v, (int, float, str)):
        raise TypeError(f"{where}expected an integer, got {type(v).__name__}")
    return int(v)
