"""One log for every ``station`` command: ``station.log``.

Where it goes: ``FOLDER/station.log`` in the dataset or station folder the command works on, else
``$XDG_STATE_HOME/station/station.log`` (``XDG_STATE_HOME`` defaults to ``~/.local/state``). A
folder that cannot be written (a read-only recorded dataset) falls back to that default.

How: a handler on the ROOT logger, so every module's records land there, the station's and the
drivers' alike (``logging.getLogger("drivers.ur")``, ...), at INFO and above. Records made before a
command knows its folder are held in memory and written out first when the log is opened, so a
new dataset folder gets the whole story without a file appearing in it before it exists. The
console never sees these records: the CLI prints its own one-line messages.

API (the console script calls ``start`` and ``finish``; commands call ``open_log``):

- ``start(argv)``: install the handler and record the command line (once per process).
- ``open_log(folder)``: send the log to ``folder/station.log`` (``None``: the default file);
  returns the file now in use (None before ``start`` or when nothing can be written). A later
  call with another folder moves later records there.
- ``log_path()``: the file records go to now, or None while they are still held in memory.
- ``default_log_path()``: ``$XDG_STATE_HOME/station/station.log``.
- ``log_exception(what)``: record the exception being handled, with its traceback; opens the
  default file if no folder was given yet; returns the file that holds it.
- ``finish(code)``: record the exit code, write out what is still held (default file), close.

Line format: ``2026-12-14T10:11:12.345Z 12345 INFO drivers.ur: message`` (UTC, pid, level,
logger name), tracebacks on the following lines.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from pathlib import Path

LOG_NAME = "station.log"
_FORMAT = "%(asctime)s.%(msecs)03dZ %(process)d %(levelname)s %(name)s: %(message)s"
_DATEFMT = "%Y-%m-%dT%H:%M:%S"
_HELD_MAX = 20_000  # records held before the log is opened (oldest dropped beyond)


class _Formatter(logging.Formatter):
    converter = staticmethod(time.gmtime)  # UTC stamps


class _LogHandler(logging.Handler):
    """Holds records in memory until a file is chosen, then writes them there (and every later one)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.setFormatter(_Formatter(_FORMAT, _DATEFMT))
        self.held: deque[logging.LogRecord] = deque(maxlen=_HELD_MAX)
        self.file: logging.FileHandler | None = None
        self.path: Path | None = None

    def emit(self, record: logging.LogRecord) -> None:
        if self.file is None:
            self.held.append(record)
        else:
            self.file.handle(record)

    def use(self, path: Path) -> None:
        """Write to path from now on (created with its folder; appended to); held records first."""
        if self.path == path:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        new = logging.FileHandler(path, encoding="utf-8", delay=False)
        new.setFormatter(self.formatter)
        new.setLevel(logging.INFO)
        old, self.file, self.path = self.file, new, path
        if old is not None:
            old.close()
        while self.held:
            new.handle(self.held.popleft())
        new.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        super().close()


_handler: _LogHandler | None = None


def default_log_path() -> Path:
    """``$XDG_STATE_HOME/station/station.log`` (``~/.local/state/station/station.log`` by default)."""
    base = os.environ.get("XDG_STATE_HOME") or ""
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "state"
    return root / "station" / LOG_NAME


def _ensure_handler() -> _LogHandler:
    global _handler
    if _handler is None:
        _handler = _LogHandler()
        root = logging.getLogger()
        root.addHandler(_handler)
        if root.level == logging.NOTSET or root.level > logging.INFO:
            root.setLevel(logging.INFO)
    return _handler


def start(argv: list[str]) -> None:
    """Install the station's log handler on the root logger and record the command line."""
    from station import __version__

    _ensure_handler()
    logging.getLogger("station").info("station %s: %s", __version__, " ".join(["station", *argv]))


def open_log(folder: Path | str | None) -> Path | None:
    """Send the log to ``folder/station.log`` (or the default file when folder is None or cannot be
    written); returns the file in use, None when no file can be written or the log was not started
    (a command run in process, e.g. by a test, logs nowhere unless ``start`` was called).
    Records held so far are written there first."""
    h = _handler
    if h is None:
        return None
    if folder is not None:
        try:
            h.use(Path(folder) / LOG_NAME)
            return h.path
        except OSError as e:
            logging.getLogger("station").warning("cannot write the log in %s (%s); using %s", folder, e,
                                                 default_log_path())
    try:
        h.use(default_log_path())
    except OSError:
        return None
    return h.path


def log_path() -> Path | None:
    """The file records go to now; None while they are held in memory (no folder chosen yet)."""
    return None if _handler is None else _handler.path


def log_exception(what: str) -> Path | None:
    """Record the exception being handled (message ``what`` and its traceback) and return the file
    that holds it (the default file when no folder was chosen). None if no file can be written."""
    h = _ensure_handler()
    logging.getLogger("station").error("%s", what, exc_info=True)
    if h.path is None:
        open_log(None)
    if h.file is not None:
        h.file.flush()
    return h.path


def finish(code: int) -> None:
    """Record the exit code, write out held records (to the default file if no folder was chosen)
    and close the file. Never raises: the log must not change how a command ends."""
    global _handler
    if _handler is None:
        return
    try:
        logging.getLogger("station").info("exit code %d", code)
        if _handler.path is None:
            open_log(None)
    finally:
        logging.getLogger().removeHandler(_handler)
        _handler.close()
        _handler = None


__all__ = ["LOG_NAME", "default_log_path", "finish", "log_exception", "log_path", "open_log", "start"]
