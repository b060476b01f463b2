"""The dashboard server (port 29999): a welcome line, then one reply line per command line, in
the wording ur_rtde's DashboardClient parses ("Protective stop releasing", "Starting program", ...).

Commands are matched case-insensitively: first the whole line against ``COMMANDS``, then its
start against ``PREFIXED`` (commands with an argument, in that order: "load installation "
before "load "); anything else is not understood, as on a real controller.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from mocks.ur_controller.config import CONTROLLER_VERSION, ROBOT_MODEL, SERIAL_NUMBER
from mocks.ur_controller.modes import MOVABLE, ProgramState, RobotMode, SafetyMode, name_of

if TYPE_CHECKING:
    from mocks.ur_controller.controller import URController

WELCOME = "Connected: Universal Robots Dashboard Server"
# How long a protective stop must have lasted before "unlock protective stop" clears it, s.
UNLOCK_AFTER_S = 5.0

# A command's handler: (controller, argument, simulated time) -> the reply line. The argument is
# the stripped text after a prefixed command's words ("" for the others). Handlers run under the
# controller's lock.
Handler = Callable[["URController", str, float], str]


def _movable(c: URController) -> bool:
    return c.safety_mode in MOVABLE


def _program_state(c: URController, arg: str, t: float) -> str:
    name = c.program.name if c.program else (c.loaded_urp or "<unnamed>")
    return f"{name_of(ProgramState, c.runtime_state)} {name}"


def _power_on(c: URController, arg: str, t: float) -> str:
    if c.robot_mode == RobotMode.POWER_OFF and _movable(c):
        c.robot_mode = RobotMode.POWER_ON
        c._mode_target = (RobotMode.IDLE, t + 0.5)
    return "Powering on"


def _power_off(c: URController, arg: str, t: float) -> str:
    c._stop_program("power off")
    c.motion.stop(20.0, reason="power off")
    c.robot_mode = RobotMode.POWER_OFF
    c._mode_target = None
    return "Powering off"


def _brake_release(c: URController, arg: str, t: float) -> str:
    if _movable(c):
        if c.robot_mode == RobotMode.IDLE:
            c._mode_target = (RobotMode.RUNNING, t + 1.0)
        elif c.robot_mode in (RobotMode.POWER_OFF, RobotMode.POWER_ON):
            if c.robot_mode == RobotMode.POWER_OFF:
                c.robot_mode = RobotMode.POWER_ON
                c._mode_target = (RobotMode.IDLE, t + 0.5)
            c._release_after_power_on = True
    return "Brake releasing"


def _unlock_protective_stop(c: URController, arg: str, t: float) -> str:
    if c.safety_mode == SafetyMode.PROTECTIVE_STOP:
        if t - c._safety_since < UNLOCK_AFTER_S:
            return ("Cannot unlock protective stop until 5s after occurrence. "
                    "Always inspect cause of protective stop before unlocking")
        c.safety_mode = SafetyMode.NORMAL
        c._log("protective stop unlocked")
    return "Protective stop releasing"


def _restart_safety(c: URController, arg: str, t: float) -> str:
    if c.safety_mode != SafetyMode.NORMAL:
        c.safety_mode = SafetyMode.NORMAL
        c.robot_mode = RobotMode.POWER_OFF
    return "Restarting safety"


def _play(c: URController, arg: str, t: float) -> str:
    if c.ready_to_move() is None:
        if c.program is not None and c.runtime_state == ProgramState.PAUSED:
            c._resume()
            return "Starting program"
        if c.program is None and c.loaded_urp:
            c.runtime_state = ProgramState.PLAYING
            return "Starting program"
    return "Failed to execute: play"


def _stop(c: URController, arg: str, t: float) -> str:
    c._stop_program("dashboard stop")
    c.motion.stop(4.0, reason="program stopped")
    c._move = None
    return "Stopped"


def _pause(c: URController, arg: str, t: float) -> str:
    if c.runtime_state == ProgramState.PLAYING:
        if c._move is not None and c.motion.moving():
            c._interrupted = (c._move[1], c._move[2], c._move[3])
        c.motion.stop(4.0, reason="program paused")
        c.runtime_state = ProgramState.PAUSED
        return "Pausing program"
    return "Failed to execute: pause"


def _load(c: URController, path: str, t: float) -> str:
    if path.endswith(".urp"):
        c.loaded_urp = path if path.startswith("/") else f"/programs/{path}"
        return f"Loading program: {c.loaded_urp}"
    return f"File not found: {path}"


def _fixed(reply: str) -> Handler:
    """A handler that always answers the same line."""
    return lambda c, arg, t: reply


_VERSION = "{}.{}.{}.{}".format(*CONTROLLER_VERSION)

# Whole-line commands (lower case).
COMMANDS: dict[str, Handler] = {
    "polyscopeversion": _fixed(f"URSoftware {_VERSION} (Mar 12 2024)"),
    "version": _fixed(_VERSION),
    "get serial number": _fixed(SERIAL_NUMBER),
    "get robot model": _fixed(ROBOT_MODEL),
    "is in remote control": lambda c, arg, t: "true" if c.faults.remote_control else "false",
    "robotmode": lambda c, arg, t: f"Robotmode: {name_of(RobotMode, c.robot_mode)}",
    "safetymode": lambda c, arg, t: f"Safetymode: {name_of(SafetyMode, c.safety_mode)}",
    "safetystatus": lambda c, arg, t: f"Safetystatus: {name_of(SafetyMode, c.safety_mode)}",
    "programstate": _program_state,
    "running": lambda c, arg, t: f"Program running: {'true' if c.runtime_state == ProgramState.PLAYING else 'false'}",
    "power on": _power_on,
    "power off": _power_off,
    "brake release": _brake_release,
    "unlock protective stop": _unlock_protective_stop,
    "close safety popup": _fixed("closing safety popup"),
    "close popup": _fixed("closing popup"),
    "restart safety": _restart_safety,
    "play": _play,
    "stop": _stop,
    "pause": _pause,
    "get loaded program": lambda c, arg, t: f"Loaded program: {c.loaded_urp}" if c.loaded_urp else "No program loaded",
    "isprogramsaved": lambda c, arg, t: f"true {c.loaded_urp or '<unnamed>'}",
    "quit": _fixed("Disconnected"),
    "shutdown": _fixed("Shutting down"),
}

# Commands with an argument: (lower-case prefix, handler of the stripped rest), first match wins.
PREFIXED: tuple[tuple[str, Handler], ...] = (
    ("popup ", _fixed("showing popup")),
    ("load installation ", lambda c, arg, t: f"Loading installation: {arg}"),
    ("load ", _load),
    ("addtolog ", _fixed("Added log message")),
    ("setuserrole ", lambda c, arg, t: f"Setting user role: {arg}"),
)


def reply(ctrl: URController, cmd: str) -> str:
    """The reply line (without newline) to one dashboard command line."""
    low = cmd.lower()
    with ctrl._lock:
        ctrl._log(f"dashboard: {cmd}")
        t = ctrl.clock.now()
        handler = COMMANDS.get(low)
        if handler is not None:
            return handler(ctrl, "", t)
        for prefix, handler in PREFIXED:
            if low.startswith(prefix):
                return handler(ctrl, cmd[len(prefix):].strip(), t)
        return f"could not understand: '{cmd}'"


def serve(ctrl: URController, conn: socket.socket) -> None:
    """One dashboard client: reply to each line until it quits or disconnects."""
    conn.sendall(WELCOME.encode() + b"\n")
    buf = b""
    while not ctrl._stop.is_set():
        data = conn.recv(4096)
        if not data:
            return
        buf += data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            cmd = line.decode(errors="replace").strip()
            if not cmd:
                continue
            answer = reply(ctrl, cmd)
            if ctrl.faults.dashboard_delay_s > 0:
                time.sleep(ctrl.faults.dashboard_delay_s)
            conn.sendall(answer.encode() + b"\n")
            if cmd.lower() == "quit":
                return
