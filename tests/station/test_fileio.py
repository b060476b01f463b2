"""station.fileio: the one JSON normaliser and the one atomic writer (fsync, umask, no debris)."""

from __future__ import annotations

import enum
import json
import os
import stat
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest

from station.fileio import atomic_write_bytes, atomic_write_text, dumps, to_jsonable


class _Kind(enum.Enum):
    A = "a"


class _Code(enum.IntEnum):
    OK = 3


def test_to_jsonable_plain_types():
    v = {
        "arr": np.arange(4.0).reshape(2, 2), "i": np.int64(3), "f": np.float32(0.5), "b": np.bool_(True),
        "t": (1, np.float64(2.0)), "p": Path("images") / "a.png", "ro": MappingProxyType({"x": [np.int8(1)]}),
        "e": _Kind.A, "c": _Code.OK, 7: None,
    }
    out = to_jsonable(v)
    assert out == {"arr": [[0.0, 1.0], [2.0, 3.0]], "i": 3, "f": 0.5, "b": True, "t": [1, 2.0], "p": "images/a.png",
                   "ro": {"x": [1]}, "e": "a", "c": 3, "7": None}
    assert type(out["c"]) is int and type(out["b"]) is bool
    json.dumps(out, allow_nan=False)  # plain all the way down


def test_to_jsonable_lenient_and_strict():
    assert to_jsonable([float("nan"), np.inf, object]) == [None, None, str(object)]
    with pytest.raises(ValueError, match="non-finite"):
        to_jsonable({"x": np.array([1.0, np.nan])}, strict=True)
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        to_jsonable({"x": object()}, strict=True)
    with pytest.raises(TypeError, match="keys"):
        to_jsonable({(1, 2): 0}, strict=True)
    assert json.loads(dumps({"a": np.float64("nan")})) == {"a": None}


def test_atomic_write_respects_the_umask_and_replaces(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.txt", "one")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o640  # 0666 & ~umask, not mkstemp's 0600
    atomic_write_bytes(tmp_path / "a.txt", b"two")
    assert (tmp_path / "a.txt").read_bytes() == b"two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temp files left


def test_atomic_write_failure_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "b.json"
    target.write_text("old")

    def boom(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.json"]


def test_json_narrowing_names_the_file_and_what_was_expected():
    from station.fileio import json_float, json_int, json_list, json_object

    assert json_object({"a": 1}) == {"a": 1} and json_list([1, "x"]) == [1, "x"]
    assert json_float("2.5") == 2.5 and json_float(3) == 3.0 and json_int(4.0) == 4
    for fn, bad, words in ((json_object, [1], "expected an object, got list"), (json_list, {}, "expected a list, got dict"),
                           (json_float, None, "expected a number, got NoneType"), (json_int, [2], "expected an integer, got list")):
        with pytest.raises(TypeError) as e:
            fn(bad, "calibration.json: ")
        assert str(e.value) == f"calibration.json: {words}"
    with pytest.raises(ValueError):
        json_float("many")
