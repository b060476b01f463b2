"""ur_rtde's objects in a process of their own, used from the station's process through proxies.

Why: ur_rtde 1.6.5 is fragile on a troubled link, and what it does then reaches the whole process
that hosts it: its control interface's own reconnect thread can crash the process (SIGSEGV in
``RTDE::isDataAvailable`` after a receive timeout), its destructors abort the process
(std::terminate) on a dead link, its constructors hold the GIL for seconds, and it prints to
the console from C++ (``RTDEControlInterface Exception: End of file``, ``Reconnecting...``). In a
child process (``python -m drivers.ur_rtde_host``) a crash ends the child only, the GIL is the
child's, and the child's stdout and stderr are pipes whose lines the parent logs to
``drivers.ur.rtde`` (the station's log file), never the operator's screen.

``RtdeHost()`` starts the child; ``host.new("rtde_receive", "RTDEReceiveInterface", *args)``
builds an object there and returns a ``Remote`` proxy whose methods are called remotely (any
number of threads at once; each call runs on a worker thread of the child). A ur_rtde exception
comes back as RuntimeError with its text; a dead child makes every call raise ``HostDied``.
``close()`` disconnects every object (bounded), then ends the child without running ur_rtde's
destructors.
"""

from __future__ import annotations

import itertools
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from drivers.errors import ConnectionLostError

# Any only for what ur_rtde's (untyped, compiled) methods return: in the child (_plain, which
# duck-types it) and through Remote's forwarded methods, whose results cross the process boundary
# pickled; drivers/ur.py states the surface it reads as Protocols, which a Remote satisfies through
# __getattr__ only because these return Any. RtdeHost's own calls return object.

log = logging.getLogger("drivers.ur.rtde")
_WARN = re.compile(r"exception|error|refused|fail|lost|timeout|timed out|cancel", re.IGNORECASE)
_MODULES = ("rtde_receive", "rtde_control", "dashboard_client")


class HostDied(ConnectionLostError):
    """The ur_rtde process is gone (crashed or killed): every object it held is lost."""


class _AsyncStatus:
    """A picklable copy of ur_rtde's AsyncOperationStatus (getAsyncOperationProgressEx)."""

    def __init__(self, running: bool, op_id: int, value: int) -> None:
        self._running, self._op_id, self._value = running, op_id, value

    def isAsyncOperationRunning(self) -> bool:
        return self._running

    def operationId(self) -> int:
        return self._op_id

    def value(self) -> int:
        return self._value


def _plain(v: Any) -> object:
    """A result that can cross the process boundary."""
    if hasattr(v, "isAsyncOperationRunning"):
        return _AsyncStatus(bool(v.isAsyncOperationRunning()), int(v.operationId()), int(v.value()))
    return v


# ----------------------------------------------------------------------------------------------
# The child


def _serve(fd: int) -> None:
    """Child: build ur_rtde objects and run their methods on request, until the parent goes."""
    import importlib
    from concurrent.futures import ThreadPoolExecutor

    conn = Connection(fd)
    objects: dict[int, object] = {}  # ur_rtde's interface objects
    send_lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=16, thread_name_prefix="rtde-call")

    def reply(rid: int, ok: bool, value: object) -> None:
        with send_lock:
            try:
                conn.send((rid, ok, value))
            except (OSError, ValueError):
                pass

    def run(rid: int, op: str, oid: int, name: str, args: tuple[object, ...]) -> None:
        try:
            if op == "new":
                mod, cls = name.split(":")
                obj = getattr(importlib.import_module(mod), cls)(*args)
                objects[oid] = obj
                reply(rid, True, None)
            else:
                reply(rid, True, _plain(getattr(objects[oid], name)(*args)))
        except BaseException as e:  # ur_rtde's exceptions are RuntimeError; the text is what matters
            reply(rid, False, (type(e).__name__, str(e)))

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        rid, op, oid, name, args = msg
        if op == "exit":
            break
        pool.submit(run, rid, op, oid, name, args)
    sys.stdout.flush()
    sys.stderr.flush()
    # Never run ur_rtde's destructors (they abort on a dead link): leave at once.
    os._exit(0)


# ----------------------------------------------------------------------------------------------
# The parent


class Remote:
    """A proxy of one object in the child: ``proxy.method(*args)`` runs it there."""

    def __init__(self, host: RtdeHost, oid: int, what: str) -> None:
        self._host, self._oid, self._what = host, oid, what

    def __getattr__(self, name: str) -> Callable[..., Any]:
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*args: object) -> Any:
            return self._host.call(self._oid, name, args)

        return call

    def __repr__(self) -> str:
        return f"Remote({self._what} #{self._oid})"


class RtdeHost:
    """The child process holding ur_rtde's objects (see the module docstring)."""

    def __init__(self, label: str = "ur_rtde") -> None:
        self.label = label
        a, b = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PYTHONUNBUFFERED"] = "1"
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.ur_rtde_host", str(b.fileno())],
            pass_fds=(b.fileno(),), env=env, cwd=root, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )
        b.close()
        self._conn = Connection(os.dup(a.fileno()))
        a.close()
        self._send_lock = threading.Lock()
        self._pending: dict[int, tuple[threading.Event, list[object]]] = {}  # rid -> (set, [ok, value])
        self._pending_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._oids = itertools.count(1)
        self._objects: list[Remote] = []
        self._dead: str = ""
        self._closed = False
        threading.Thread(target=self._read_replies, name=f"{label}-replies", daemon=True).start()
        threading.Thread(target=self._read_console, name=f"{label}-console", daemon=True).start()

    # -- replies and console
    def _read_replies(self) -> None:
        while True:
            try:
                rid, ok, value = self._conn.recv()
            except (EOFError, OSError):
                break
            except Exception as e:  # a reply that does not unpickle: a bug; end the child, fail the calls
                log.error("%s: unreadable reply (%r); ending it", self.label, e)
                self._proc.kill()
                break
            with self._pending_lock:
                slot = self._pending.pop(rid, None)
            if slot is not None:
                slot[1].extend((ok, value))
                slot[0].set()
        rc = self._proc.wait()
        why = f"killed by signal {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        self._dead = f"the {self.label} process died ({why})" if not self._closed else "closed"
        if not self._closed:
            log.error("%s", self._dead)
        with self._pending_lock:
            pending, self._pending = list(self._pending.values()), {}
        for ev, out in pending:
            out.extend((False, ("HostDied", self._dead)))
            ev.set()

    def _read_console(self) -> None:
        assert self._proc.stdout is not None
        for raw in self._proc.stdout:
            text = raw.decode(errors="replace").rstrip()
            if text.strip():
                log.log(logging.WARNING if _WARN.search(text) else logging.INFO, "%s", text)

    # -- calls
    @property
    def alive(self) -> bool:
        return not self._dead and self._proc.poll() is None

    @property
    def death(self) -> str:
        """Why the process is gone ("" while it runs)."""
        if not self._dead and self._proc.poll() is not None:
            rc = self._proc.returncode
            return f"the {self.label} process died ({'signal ' + signal.Signals(-rc).name if rc < 0 else f'exit code {rc}'})"
        return self._dead

    def _request(self, op: str, oid: int, name: str, args: tuple[object, ...]) -> object:
        if self._dead:
            raise HostDied(self._dead)
        rid = next(self._ids)
        ev, out = threading.Event(), list[object]()
        with self._pending_lock:
            self._pending[rid] = (ev, out)
        try:
            with self._send_lock:
                self._conn.send((rid, op, oid, name, args))
        except (OSError, ValueError) as e:
            with self._pending_lock:
                self._pending.pop(rid, None)
            raise HostDied(self.death or f"the {self.label} process is gone ({e})") from e
        ev.wait()
        ok, value = out
        if ok:
            return value
        assert isinstance(value, tuple), value  # (exception name, text), as _serve and _read_replies send
        kind, text = value
        if kind == "HostDied":
            raise HostDied(text)
        raise RuntimeError(text)

    def new(self, module: str, cls: str, *args: object) -> Remote:
        """Build ``module.cls(*args)`` in the child (module: one of rtde_receive, rtde_control,
        dashboard_client); raises RuntimeError with ur_rtde's message when it throws."""
        if module not in _MODULES:
            raise ValueError(f"not a ur_rtde module: {module!r}")
        oid = next(self._oids)
        self._request("new", oid, f"{module}:{cls}", args)
        r = Remote(self, oid, f"{module}.{cls}")
        self._objects.append(r)
        return r

    def call(self, oid: int, name: str, args: tuple[object, ...]) -> object:
        return self._request("call", oid, name, args)

    def close(self, disconnect_timeout_s: float = 2.0) -> None:
        """Disconnect every object (all within the timeout), then end the child."""
        if self._closed:
            return
        if self.alive:
            waits = []
            for r in self._objects:
                t = threading.Thread(target=_quietly, args=(r.disconnect,), daemon=True)
                t.start()
                waits.append(t)
            deadline = time.monotonic() + disconnect_timeout_s
            for t in waits:
                t.join(max(0.0, deadline - time.monotonic()))
        self._closed = True
        try:
            with self._send_lock:
                self._conn.send((0, "exit", 0, "", ()))
        except (OSError, ValueError):
            pass
        try:
            self._proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._conn.close()


    def kill(self) -> None:
        """End the child at once (its objects' links are in doubt: nothing is disconnected)."""
        if self._closed:
            return
        self._closed = True
        self._proc.kill()
        self._proc.wait()
        self._conn.close()


def _quietly(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception:  # disconnecting a dead object: nothing to do
        pass


if __name__ == "__main__":
    # Run from the importable module, not __main__, so pickled results name drivers.ur_rtde_host classes.
    from drivers.ur_rtde_host import _serve as serve

    serve(int(sys.argv[1]))
