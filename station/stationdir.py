"""A station folder: the one place a cell's calibration lives over months.

Layout (``station init DIR``)::

    DIR/station.toml     the station's config (relative paths resolved; the URDF copied to DIR/robot/),
                         or, for a simulated station, its [sim] table; the [acceptance] thresholds
    DIR/robot/           the nominal URDF (and a board file) the config refers to
    DIR/models/<id>/     every model ever made, accepted or rejected (station.history)
    DIR/runs/<id>/       every check / recalibration run: its datasets, calibration, verdict.json
    DIR/current          the id of the model in use (one line), switched atomically
    DIR/history.jsonl    one JSON line per switch of ``current`` (recalibration, rollback)
    DIR/station.lock     held (flock) by the run that uses the folder: pid, process start, command

Atomicity: ``current`` is written to a temporary file, fsync'ed, renamed over the old one and the
folder fsync'ed, so a run killed at any point leaves it naming a complete model (models are
published by renaming a finished folder into models/). The lock is an ``fcntl.flock`` on
station.lock, released by the kernel when its holder dies, so a killed run never blocks the next;
the file keeps the holder's pid and start time, so a lock left by a dead process is recognised and
said ("stale lock of pid N ... cleared").
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import shutil
import socket
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from drivers.protocols import JsonObject
from station.errors import ConfigError, StationError
from station.fileio import atomic_write_bytes

STATION_TOML = "station.toml"
CURRENT = "current"
LOCK = "station.lock"
HISTORY = "history.jsonl"
RUN_JSON = "run.json"


class StationDirError(StationError):
    """A station folder is missing, malformed or in an unexpected state. Names the file at fault."""


class StationLockedError(StationDirError):
    """Another run holds the station folder's lock."""


def utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def iso(t: _dt.datetime | None = None) -> str:
    return (t or utc_now()).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------------------------
# Durable small files


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write a file so that it is either the old or the whole new content, whatever happens
    (station.fileio's one atomic writer: temp file, fsync, rename, fsync the folder)."""
    atomic_write_bytes(Path(path), data.encode() if isinstance(data, str) else data)


def write_json(path: Path, obj: object) -> None:
    atomic_write(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def read_json(path: Path, what: str = "file") -> JsonObject:
    """A JSON object from ``path``; StationDirError naming the file when missing or malformed."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError as e:
        raise StationDirError(f"{path}: {what} missing") from e
    except OSError as e:
        raise StationDirError(f"{path}: cannot read {what}: {e}") from e
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise StationDirError(f"{path}: {what} is not valid JSON (line {e.lineno}: {e.msg})") from e
    if not isinstance(obj, dict):
        raise StationDirError(f"{path}: {what} must hold a JSON object")
    return obj


# ----------------------------------------------------------------------------------------------
# Processes


def process_start(pid: int) -> str | None:
    """An identifier of when process ``pid`` started (Linux: /proc/PID/stat start time in clock
    ticks since boot), so a reused pid is not taken for the lock's holder; None if unknown/dead."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    # the command name (field 2) may contain spaces and parentheses: split after the last ')'
    fields = stat[stat.rfind(")") + 2:].split()
    return fields[19] if len(fields) > 19 else None


def process_alive(pid: int, start: object) -> bool:
    """True when ``pid`` runs and (if ``start``, a ``process_start`` identifier, is known) is the
    process that started then (a start of any other type never matches a known one)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, another user's
    except (OverflowError, ValueError):
        return False
    now = process_start(pid)
    return start is None or now is None or now == start


@dataclass(frozen=True)
class LockInfo:
    """Who holds (or held) the lock: pid, its process start id, command line, host, since when."""

    pid: int
    start: str | None
    command: str
    host: str
    since: str

    @staticmethod
    def mine(command: str) -> LockInfo:
        return LockInfo(os.getpid(), process_start(os.getpid()), command, socket.gethostname(), iso())

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host} ({self.command}, since {self.since})"


class StationLock:
    """The exclusive lock of a station folder (see the module docstring). Use as a context manager
    or acquire()/release(). ``stale`` is the record of a dead holder found (and cleared) on acquire."""

    def __init__(self, path: Path, command: str) -> None:
        self.path = Path(path)
        self.command = command
        self.stale: LockInfo | None = None
        self._fd: int | None = None

    def _read(self, fd: int) -> LockInfo | None:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            raw = os.read(fd, 65536).decode(errors="replace").strip()
            if not raw:
                return None
            d = json.loads(raw)
            return LockInfo(int(d["pid"]), d.get("start"), str(d.get("command", "?")), str(d.get("host", "?")),
                            str(d.get("since", "?")))
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def acquire(self) -> StationLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read(fd)
            os.close(fd)
            who = holder.describe() if holder else "another process"
            raise StationLockedError(
                f"{self.path.parent}: in use by {who}; try again when it has finished (lock {self.path})"
            ) from None
        except OSError as e:
            os.close(fd)
            raise StationDirError(f"{self.path}: cannot lock: {e}") from e
        old = self._read(fd)
        # We hold the flock, so whoever wrote ``old`` is gone (or is us, re-entering by mistake).
        if old is not None and not (old.pid == os.getpid() and old.start == process_start(os.getpid())):
            self.stale = old
        me = LockInfo.mine(self.command)
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(me.__dict__) + "\n").encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(self._fd, 0)
        with contextlib.suppress(OSError):
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> StationLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def stale_message(self) -> str | None:
        s = self.stale
        if s is None:
            return None
        alive = process_alive(s.pid, s.start)
        state = "no longer running" if not alive else "running but no longer holding it"
        return f"stale lock of {s.describe()} cleared: that process is {state}"


# ----------------------------------------------------------------------------------------------
# Runs


@dataclass(frozen=True)
class RunFolder:
    """DIR/runs/<id>/: one check or recalibration. run.json holds kind, status (running |
    complete | failed | incomplete), pid and times; a run killed while "running" is marked
    "incomplete" by the next run (it is not resumed)."""

    path: Path

    @property
    def id(self) -> str:
        return self.path.name

    def info(self) -> JsonObject:
        return read_json(self.path / RUN_JSON, "run record")

    def update(self, **fields: object) -> None:
        try:
            d = self.info()
        except StationDirError:
            d = {}
        write_json(self.path / RUN_JSON, {**d, **fields})


# ----------------------------------------------------------------------------------------------
# The folder


@dataclass(frozen=True)
class StationDir:
    """A station folder (see the module docstring). ``open`` checks it exists; ``init`` creates it."""

    root: Path

    # paths
    @property
    def toml(self) -> Path:
        return self.root / STATION_TOML

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    @property
    def current_file(self) -> Path:
        return self.root / CURRENT

    @property
    def history_file(self) -> Path:
        return self.root / HISTORY

    @staticmethod
    def open(root: str | Path) -> StationDir:
        root = Path(root)
        if not (root / STATION_TOML).is_file():
            hint = "create it with `station init DIR --config FILE` (or --sim)"
            if not root.exists():
                raise StationDirError(f"{root}: no such station folder; {hint}")
            raise StationDirError(f"{root}: not a station folder ({STATION_TOML} missing); {hint}")
        return StationDir(root.resolve())

    def raw_config(self) -> dict[str, object]:
        """station.toml as a dict (ConfigError naming the file when it is not valid TOML)."""
        try:
            with self.toml.open("rb") as f:
                return tomllib.load(f)
        except OSError as e:
            raise ConfigError(f"{self.toml}: cannot read: {e}") from e
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{self.toml}: not valid TOML: {e}") from e

    def lock(self, command: str) -> StationLock:
        return StationLock(self.root / LOCK, command)

    # current
    def current_id(self) -> str | None:
        """The id in ``current``, or None when no model was accepted yet."""
        try:
            text = self.current_file.read_text().strip()
        except FileNotFoundError:
            return None
        except OSError as e:
            raise StationDirError(f"{self.current_file}: cannot read: {e}") from e
        return text or None

    def set_current(self, model_id: str, reason: str, *, previous: str | None = None) -> None:
        """Point ``current`` at ``model_id`` atomically and log the switch to history.jsonl."""
        if not (self.models_dir / model_id).is_dir():
            raise StationDirError(f"{self.models_dir / model_id}: no such model")
        atomic_write(self.current_file, model_id + "\n")
        self.log_event({"event": "current", "model": model_id, "previous": previous, "reason": reason})

    def log_event(self, event: Mapping[str, object]) -> None:
        line = json.dumps({"time": iso(), "pid": os.getpid(), **dict(event)}) + "\n"
        with open(self.history_file, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def history(self) -> list[JsonObject]:
        out: list[JsonObject] = []
        try:
            lines = self.history_file.read_text().splitlines()
        except FileNotFoundError:
            return []
        for line in lines:
            with contextlib.suppress(ValueError):
                d = json.loads(line)
                if isinstance(d, dict):
                    out.append(d)
        return out

    # runs
    def new_run(self, kind: str, argv: list[str] | None = None) -> RunFolder:
        """A new run folder runs/<UTC time>-<kind>[-n], its run.json saying "running"."""
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        base = f"{utc_now():%Y%m%d-%H%M%S}-{kind}"
        for n in range(1, 1000):
            p = self.runs_dir / (base if n == 1 else f"{base}-{n}")
            try:
                p.mkdir()
                break
            except FileExistsError:
                continue
        else:  # pragma: no cover - a thousand runs in one second
            raise StationDirError(f"{self.runs_dir}: cannot make a new run folder")
        run = RunFolder(p)
        run.update(kind=kind, status="running", pid=os.getpid(), pid_start=process_start(os.getpid()),
                   started=iso(), argv=list(argv if argv is not None else sys.argv))
        return run

    def runs(self) -> list[RunFolder]:
        if not self.runs_dir.is_dir():
            return []
        return [RunFolder(p) for p in sorted(self.runs_dir.iterdir()) if p.is_dir() and not p.name.startswith(".")]

    def mark_abandoned_runs(self) -> list[str]:
        """Runs still "running" whose process is gone become "incomplete" (call with the lock held:
        then no other run can be running). Returns their ids."""
        out = []
        for r in self.runs():
            try:
                d = r.info()
            except StationDirError:
                continue
            if d.get("status") != "running":
                continue
            pid = d.get("pid")
            if isinstance(pid, int) and pid == os.getpid():
                continue
            if isinstance(pid, int) and process_alive(pid, d.get("pid_start")):
                continue
            r.update(status="incomplete", ended=iso(),
                     reason=f"the run (pid {pid}) ended without finishing (killed?); not resumed")
            out.append(r.id)
        return out


# ----------------------------------------------------------------------------------------------
# Creating a folder


def _copy_into(src: Path, dest_dir: Path) -> Path:
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / src.name
    shutil.copy2(src, dest)
    return dest


def init_station(root: str | Path, toml_text: str) -> StationDir:
    """Create the folder (which must not hold a station yet) with station.toml = ``toml_text``."""
    root = Path(root)
    if (root / STATION_TOML).exists():
        raise StationDirError(f"{root}: already a station folder ({STATION_TOML} exists)")
    if root.exists() and not root.is_dir():
        raise StationDirError(f"{root}: exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    for sub in ("models", "runs"):
        (root / sub).mkdir(exist_ok=True)
    atomic_write(root / STATION_TOML, toml_text)
    return StationDir(root.resolve())


def localise_config(data: dict[str, object], config_path: Path, root: Path) -> dict[str, object]:
    """A copy of a config document whose files (robot.urdf, board.file) are copied into
    ROOT/robot/ and referred to relative to ROOT, so the folder stands alone."""
    import copy

    d = copy.deepcopy(data)
    base = config_path.resolve().parent
    for table, key in (("robot", "urdf"), ("board", "file")):
        sec = d.get(table)
        if not isinstance(sec, dict) or not isinstance(sec.get(key), str):
            continue
        p = Path(sec[key]).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            raise ConfigError(f"{config_path}: [{table}] {key}: file {str(p)!r} does not exist")
        dest = _copy_into(p, root / "robot")
        sec[key] = str(dest.relative_to(root))
    return d


__all__ = [
    "LockInfo",
    "RunFolder",
    "StationDir",
    "StationDirError",
    "StationLock",
    "StationLockedError",
    "atomic_write",
    "init_station",
    "localise_config",
    "process_alive",
    "process_start",
    "read_json",
    "write_json",
]
