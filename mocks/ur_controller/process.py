"""The simulator as a process: start it (``start_ur_simulator``), talk to its control channel
(``URSimControl``), run it in the foreground (``serve_forever``, ``main``)."""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from mocks.ur_controller.config import CONTROL_PORT, SERVICE_PORTS, URSimConfig
from mocks.ur_controller.controller import URController
from mocks.ur_controller.faults import URFaults

# the project root, for the child process's PYTHONPATH and working directory
_PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class URSimControl:
    """Client of a simulator's JSON-lines control channel (tests and the CLI)."""

    def __init__(self, host: str, port: int = CONTROL_PORT, timeout_s: float = 5.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s

    def call(self, op: str, **kw: Any) -> dict[str, Any]:
        with socket.create_connection((self.host, self.port), timeout=self.timeout_s) as s:
            f = s.makefile("rwb")
            f.write((json.dumps({"op": op, **kw}) + "\n").encode())
            f.flush()
            line = f.readline()
        if not line:
            raise ConnectionError(f"UR simulator at {self.host}:{self.port} closed the control channel")
        res = json.loads(line)
        if not res.get("ok"):
            raise RuntimeError(f"UR simulator at {self.host}: {op} failed: {res.get('error')}")
        return res

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def protective_stop(self, reason: str = "test") -> None:
        self.call("protective_stop", reason=reason)

    def drop(self, down_for_s: float = 0.0) -> None:
        self.call("drop", down_for_s=down_for_s)

    def stall(self, seconds: float) -> None:
        self.call("stall", seconds=seconds)

    def set_faults(self, **fields: Any) -> None:
        self.call("set_faults", **fields)


class URSimHandle:
    """A simulator running in its own process. ``stop()`` ends it; usable as a context manager."""

    def __init__(self, host: str, process: subprocess.Popen, config: URSimConfig, shared_state=None) -> None:
        self.host = host
        self.process = process
        self.config = config
        self.control = URSimControl(host, config.control_port) if config.control_port else None
        self.shared_state = shared_state
        self.address = f"ur://{host}"

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Shut the simulator down (control channel, then stdin EOF, then SIGTERM/SIGKILL)."""
        if self.alive() and self.control is not None:
            try:
                self.control.call("shutdown")
            except (OSError, RuntimeError, ValueError):
                pass
        if self.process.stdin is not None:
            try:
                self.process.stdin.close()
            except OSError:
                pass
        for signal_fn in (None, self.process.terminate, self.process.kill):
            if signal_fn is not None:
                signal_fn()
            try:
                self.process.wait(timeout_s if signal_fn is None else 2.0)
                break
            except subprocess.TimeoutExpired:
                continue
        if self.process.stdout is not None:
            self.process.stdout.close()
        if self.shared_state is not None:
            self.shared_state.close()
            self.shared_state.unlink()
            self.shared_state = None
        _LIVE.discard(self)

    def __enter__(self) -> URSimHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


_LIVE: set[URSimHandle] = set()


@atexit.register
def _stop_leftovers() -> None:
    for h in list(_LIVE):
        h.stop(timeout_s=1.0)


def _config_to_json(config: URSimConfig) -> str:
    d = dataclasses.asdict(config)
    return json.dumps(d)


def _config_from_json(text: str) -> URSimConfig:
    d = json.loads(text)
    d["faults"] = URFaults.from_dict(d["faults"])
    if d.get("q0") is not None:
        d["q0"] = tuple(d["q0"])
    return URSimConfig(**d)


def _child_main(config_json: str) -> int:
    """Entry point of the simulator process: READY line on stdout, runs until stdin closes."""
    try:
        ctrl = URController(_config_from_json(config_json))
        ctrl.start()
    except Exception as e:
        print(f"ERROR {type(e).__name__}: {e}", flush=True)
        return 1
    print("READY", flush=True)

    def watch_parent() -> None:  # the parent closed our stdin (stopped, or died): stop
        try:
            while os.read(0, 4096):  # raw fd: no buffered-reader lock held at shutdown
                pass
        except OSError:
            pass
        ctrl._stop.set()

    threading.Thread(target=watch_parent, daemon=True).start()
    try:
        while not ctrl._stop.wait(0.2):
            pass
    finally:
        ctrl.stop()
        sys.stdout.flush()
    # Daemon threads (client handlers, the stdin watcher) may still be blocked in system calls:
    # leave without interpreter finalization, everything of ours is closed.
    os._exit(0)


def start_ur_simulator(
    host: str = "127.0.0.2",
    *,
    time_scale: float = 1.0,
    robot: str = "ur5e",
    seed: int = 0,
    faults: URFaults | None = None,
    powered: bool = True,
    q0=None,
    shared_state: bool | str = False,
    control_port: int = CONTROL_PORT,
    verbose: bool = False,
    ready_timeout_s: float = 30.0,
) -> URSimHandle:
    """Start a simulator in its own process bound to ``host``; returns once every port listens.

    The process is a fresh interpreter (``python -m mocks.ur_controller``), so it works from any
    caller (no main-module re-import) and ur_rtde in the caller never shares its GIL.
    shared_state: True (a fresh name) or a name: create a SharedJointState the controller
    publishes its true joints into (``handle.shared_state``; unlinked by ``stop()``).
    Raises RuntimeError naming the host when the simulator cannot start (e.g. a port is taken).
    """
    shm = None
    name = None
    if shared_state:
        from mocks.shared_state import SharedJointState

        name = (shared_state if isinstance(shared_state, str)
                else f"ursim_{host.replace('.', '_')}_{os.getpid()}_{time.monotonic_ns() % 10**9}")
        shm = SharedJointState.create(name, 6)
    config = URSimConfig(host=host, time_scale=time_scale, robot=robot, seed=seed, faults=faults or URFaults(),
                         powered=powered, q0=None if q0 is None else tuple(float(x) for x in q0),
                         shared_state_name=name, control_port=control_port, verbose=verbose)
    env = dict(os.environ)
    env["PYTHONPATH"] = _PROJECT_ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen([sys.executable, "-m", "mocks.ur_controller", "--child", _config_to_json(config)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=_PROJECT_ROOT)
    handle = URSimHandle(host, proc, config, shm)
    _LIVE.add(handle)
    line = _readline_with_timeout(proc, ready_timeout_s)
    if line != "READY":
        handle.stop(1.0)
        why = line or f"no ready signal within {ready_timeout_s} s (exit code {proc.poll()})"
        raise RuntimeError(f"UR simulator on {host} failed to start: {why}")
    if verbose:  # keep forwarding the simulator's log lines
        threading.Thread(target=_forward_output, args=(proc, host), daemon=True).start()
    return handle


def _readline_with_timeout(proc: subprocess.Popen, timeout_s: float) -> str:
    out: list[str] = []

    def read() -> None:
        while True:
            raw = proc.stdout.readline()  # type: ignore[union-attr]
            if not raw:
                return
            text = raw.decode(errors="replace").rstrip()
            if text == "READY" or text.startswith("ERROR"):
                out.append(text)
                return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0] if out else ""


def _forward_output(proc: subprocess.Popen, host: str) -> None:
    try:
        for raw in proc.stdout:  # type: ignore[union-attr]
            print(raw.decode(errors="replace").rstrip(), flush=True)
    except (OSError, ValueError):
        pass


def ports_free(host: str, ports=SERVICE_PORTS + (CONTROL_PORT,)) -> bool:
    """True when every simulator port can be bound on host now."""
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def serve_forever(host: str, *, time_scale: float = 1.0, robot: str = "ur5e", seed: int = 0,
                  faults: URFaults | None = None, powered: bool = True, q0=None,
                  shared_state_name: str | None = None, control_port: int = CONTROL_PORT,
                  verbose: bool = True, ready: Callable[[], None] | None = None) -> None:
    """Run a simulator in this process until interrupted (``station sim ur --host ...``).

    shared_state_name: create (and on exit unlink) a SharedJointState of that name.
    """
    shm = None
    if shared_state_name:
        from mocks.shared_state import SharedJointState

        shm = SharedJointState.create(shared_state_name, 6)
    config = URSimConfig(host=host, time_scale=time_scale, robot=robot, seed=seed, faults=faults or URFaults(),
                         powered=powered, q0=None if q0 is None else tuple(float(x) for x in q0),
                         shared_state_name=shared_state_name, control_port=control_port, verbose=verbose)
    ctrl = URController(config)
    try:
        ctrl.serve_forever(ready)
    except KeyboardInterrupt:
        pass
    finally:
        ctrl.stop()
        if shm is not None:
            shm.close()
            shm.unlink()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ur-sim", description="UR e-Series controller simulator for ur_rtde")
    p.add_argument("--host", default="127.0.0.2", help="loopback address to bind (127.0.0.x)")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--robot", default="ur5e")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--power-off", action="store_true", help="start powered off")
    p.add_argument("--shared-state", default=None, help="publish the true joints to this shared-memory name")
    p.add_argument("--protective-stop-at", type=float, default=None, help="fault: fraction of the first move")
    p.add_argument("--command-delay", type=float, default=0.0, help="fault: slow controller, s per command")
    p.add_argument("--refuse", action="append", default=[], help="fault: refuse this command (e.g. movej)")
    p.add_argument("--local-mode", action="store_true", help="fault: not in remote control")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)  # internal: start_ur_simulator's process
    a = p.parse_args(argv)
    if a.child is not None:
        return _child_main(a.child)
    faults = URFaults(protective_stop_at_fraction=a.protective_stop_at, command_delay_s=a.command_delay,
                      refuse_commands=tuple(a.refuse), remote_control=not a.local_mode)
    serve_forever(a.host, time_scale=a.time_scale, robot=a.robot, seed=a.seed, faults=faults,
                  powered=not a.power_off, shared_state_name=a.shared_state, verbose=not a.quiet,
                  ready=lambda: print(f"UR simulator listening on {a.host} (dashboard 29999, RTDE 30004, "
                                      f"script 30003, control {CONTROL_PORT})", flush=True))
    return 0
