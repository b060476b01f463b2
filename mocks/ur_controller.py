"""A UR e-Series controller simulator that speaks what ur_rtde 1.6.5 really uses, over loopback.

Ports (fixed by ur_rtde, so each simulator binds its own 127.0.0.x address):

- 29999 dashboard server: welcome line, then one reply line per command line, in the wording
  ur_rtde's DashboardClient parses ("Protective stop releasing", "Starting program", ...).
- 30004 RTDE (protocol v2): version negotiation, controller version, text messages, output and
  input recipe setup (types per variable, NOT_FOUND for unknown names, IN_USE for input
  registers another client holds), start/pause, data packages at up to 500 Hz; big-endian frames
  ``uint16 size (incl. header), uint8 type, payload``, read with partial reads and several frames
  per read handled. Outputs are sent without ever blocking the controller cycle; a client that
  stops reading is disconnected, as the real controller does when its buffer overflows.
- 30003 script interface: accepts URScript programs. The control program ur_rtde uploads
  (``def rtde_control(): ... end``) is not interpreted line by line: the simulator recognises it,
  reads the injected register offsets and runs an emulation of its main loop — it reads the
  command from input_int_register_0, parameters from the input registers, signals ready (1) and
  done (2) in output_int_register_0 and async progress in output_int_register_2, with ur_rtde's
  command codes (movej 1, movel 3, movel_fk 4, stopl 33, stopj 34, stop script 255, ...).
  moveL is a straight TCP line (trapezoid on the path length, orientation slerped with it; the
  rotation angle paces it when it dominates), the joints from the controller's nominal IK at every
  control cycle, planned and checked (reach, IK, joint limits, joint speeds) before the arm moves;
  stopL brakes along the line, stopJ in joint space.
- 29990 (not a UR port) a JSON-lines control channel for tests: inject faults, read the truth.

Kinematics come from ``mocks.world.SimWorld`` (same robot and seed => the same world as every
other simulator): joints move with ``mocks.motion.JointMotion`` on a scaled clock; actual_q =
true q + encoder noise; actual_TCP_pose is the controller's NOMINAL forward kinematics of
actual_q (axis-angle, m) with its TCP offset. The true joints are published each cycle into an
optional ``mocks.shared_state.SharedJointState`` so a simulated camera can render the truth.

Run it in its own process (ur_rtde's constructors hold the GIL while they wait for the
controller): ``start_ur_simulator(host, ...)`` or ``python -m mocks.ur_controller --host ...``.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from calib import se3
from mocks.motion import CycleClock, JointMotion, Trapezoid

F64 = NDArray[np.float64]
_PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SCRIPT_PORT = 30003
CONTROL_PORT = 29990  # the simulator's own test channel (not a UR port)
SERVICE_PORTS = (DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT)

CONTROLLER_VERSION = (5, 15, 2, 124711)  # what RTDE 'v' reports (major, minor, bugfix, build)
SERIAL_NUMBER = "20235500042"
ROBOT_MODEL = "UR5"  # what "get robot model" answers on a UR5e

# RTDE package types (ASCII letters).
RTDE_REQUEST_PROTOCOL_VERSION = 86  # V
RTDE_GET_URCONTROL_VERSION = 118  # v
RTDE_TEXT_MESSAGE = 77  # M
RTDE_DATA_PACKAGE = 85  # U
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # O
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73  # I
RTDE_CONTROL_PACKAGE_START = 83  # S
RTDE_CONTROL_PACKAGE_PAUSE = 80  # P
HEADER = struct.Struct(">HB")
MAX_FREQUENCY_HZ = 500.0
MAX_PENDING_BYTES = 1 << 20  # unread output beyond this: the controller hangs up

ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
STOPPED, PLAYING, PAUSED = 1, 2, 4
# safety_status_bits per safety mode (bit 10: "stopped due to safety").
_SAFETY_BITS = {1: 1 << 0, 2: 1 << 1, 3: (1 << 2) | (1 << 10), 4: 1 << 3, 5: (1 << 4) | (1 << 10),
                6: (1 << 5) | (1 << 7) | (1 << 10), 7: (1 << 6) | (1 << 7) | (1 << 10),
                8: (1 << 8) | (1 << 10), 9: (1 << 9) | (1 << 10)}
_JOINT_MODE = {RUNNING: 254, IDLE: 255, POWER_ON: 246, POWER_OFF: 239}  # JOINT_RUNNING_MODE etc.

# ur_rtde's command codes (RTDE::RobotCommand::Type) -> names used in logs and refusal faults.
COMMAND_NAMES = {
    0: "no_cmd", 1: "movej", 2: "movej_ik", 3: "movel", 4: "movel_fk", 6: "force_mode", 7: "force_mode_stop",
    8: "zero_ft_sensor", 9: "speedj", 10: "speedl", 11: "servoj", 12: "servoc", 13: "set_std_digital_out",
    14: "set_tool_digital_out", 15: "speed_stop", 16: "servo_stop", 17: "set_payload", 18: "teach_mode",
    19: "end_teach_mode", 20: "force_mode_set_damping", 21: "force_mode_set_gain_scaling", 22: "set_speed_slider",
    23: "set_std_analog_out", 24: "servol", 25: "tool_contact", 26: "get_steptime",
    27: "get_actual_joint_positions_history", 28: "get_target_waypoint", 29: "set_tcp",
    30: "get_inverse_kinematics_args", 31: "protective_stop", 33: "stopl", 34: "stopj", 35: "set_watchdog",
    36: "is_pose_within_safety_limits", 37: "is_joints_within_safety_limits", 38: "get_joint_torques",
    39: "pose_trans", 40: "get_tcp_offset", 41: "jog_start", 42: "jog_stop", 43: "get_forward_kinematics_default",
    44: "get_forward_kinematics_args", 45: "move_path", 46: "get_inverse_kinematics_default", 47: "is_steady",
    48: "set_conf_digital_out", 51: "move_until_contact", 52: "freedrive_mode", 53: "end_freedrive_mode",
    54: "get_freedrive_status", 55: "set_external_force_torque", 56: "ft_rtde_input_enable",
    57: "enable_external_ft_sensor", 58: "get_actual_tool_flange_pose", 59: "set_gravity",
    60: "get_inverse_kinematics_has_solution_default", 61: "get_inverse_kinematics_has_solution_args",
    62: "start_contact_detection", 63: "stop_contact_detection", 64: "read_contact_detection",
    65: "set_target_payload", 66: "direct_torque", 67: "get_mass_matrix",
    68: "get_coriolis_and_centrifugal_torques", 69: "get_target_joint_accelerations", 70: "get_jacobian",
    71: "get_jacobian_time_derivative", 254: "internal", 255: "stop_script",
}
# The control script's "realtime" commands: processed and answered with ready, never with done.
_REALTIME_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
# Commands the emulation accepts without effect on the simulated arm (66-71 are placeholders in
# the 1.6.5 script too: ur_rtde computes those itself).
_ACCEPTED_NOOPS = {8, 17, 20, 21, 59, 65, 66, 67, 68, 69, 70, 71}

# ---------------------------------------------------------------------------------------- RTDE types

_TYPE_FMT = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
             "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}


def _output_types() -> dict[str, str]:
    """Output (controller -> client) fields and their RTDE types, as the RTDE guide lists them."""
    t: dict[str, str] = {"timestamp": "DOUBLE"}
    for n in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
              "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force",
              "target_TCP_pose", "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench",
              "payload_inertia", "actual_current_as_torque"):
        t[n] = "VECTOR6D"
    for n in ("actual_digital_input_bits", "actual_digital_output_bits"):
        t[n] = "UINT64"
    for n in ("actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
              "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
              "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "io_current",
              "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature",
              "tcp_force_scalar", "payload"):
        t[n] = "DOUBLE"
    for n in ("robot_mode", "safety_mode", "safety_status", "tool_output_voltage"):
        t[n] = "INT32"
    t["joint_mode"] = "VECTOR6INT32"
    for n in ("actual_tool_accelerometer", "elbow_position", "elbow_velocity", "payload_cog"):
        t[n] = "VECTOR3D"
    for n in ("runtime_state", "robot_status_bits", "safety_status_bits", "analog_io_types", "tool_mode",
              "tool_analog_input_types", "script_control_line", "output_bit_registers0_to_31",
              "output_bit_registers32_to_63", "input_bit_registers0_to_31", "input_bit_registers32_to_63"):
        t[n] = "UINT32"
    for i in range(64, 128):
        t[f"output_bit_register_{i}"] = "BOOL"
        t[f"input_bit_register_{i}"] = "BOOL"
    for i in range(48):
        t[f"output_int_register_{i}"] = "INT32"
        t[f"output_double_register_{i}"] = "DOUBLE"
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


def _input_types() -> dict[str, str]:
    """Input (client -> controller) fields and their RTDE types."""
    t = {"speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE", "standard_analog_output_0": "DOUBLE",
         "standard_analog_output_1": "DOUBLE", "input_bit_registers0_to_31": "UINT32",
         "input_bit_registers32_to_63": "UINT32", "external_force_torque": "VECTOR6D"}
    for n in ("standard_digital_output_mask", "standard_digital_output", "configurable_digital_output_mask",
              "configurable_digital_output", "tool_digital_output_mask", "tool_digital_output",
              "standard_analog_output_mask", "standard_analog_output_type"):
        t[n] = "UINT8"
    for i in range(64, 128):
        t[f"input_bit_register_{i}"] = "BOOL"
    for i in range(48):
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


OUTPUT_TYPES = _output_types()
INPUT_TYPES = _input_types()


def recipe_struct(types: list[str], with_id: bool = True) -> struct.Struct:
    """Big-endian struct for a data package payload of these RTDE types (recipe id byte first)."""
    return struct.Struct(">" + ("B" if with_id else "") + "".join(_TYPE_FMT[t] for t in types))


def frame(kind: int, payload: bytes = b"") -> bytes:
    """One RTDE package: uint16 size (incl. the 3-byte header), uint8 type, payload."""
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


def text_message(message: str, source: str = "URControl", level: int = 3) -> bytes:
    """Payload of an RTDE v2 text message: len-prefixed message and source, then the level
    (0 exception, 1 error, 2 warning, 3 info)."""
    m, s = message.encode()[:255], source.encode()[:255]
    return bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level])


class FrameBuffer:
    """Reassembles RTDE frames from a byte stream (partial reads, several frames per read)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Add received bytes; return the complete (type, payload) frames, in order.
        Raises ValueError on a size field smaller than the header (a corrupt stream)."""
        self._buf += data
        out = []
        while len(self._buf) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buf, 0)
            if size < HEADER.size:
                raise ValueError(f"RTDE frame size {size} < header size")
            if len(self._buf) < size:
                break
            out.append((kind, bytes(self._buf[HEADER.size:size])))
            del self._buf[:size]
        return out


# ---------------------------------------------------------------------------------------- faults


@dataclass(frozen=True)
class URFaults:
    """Faults the simulator injects (also settable at run time over the control channel).

    protective_stop_at_fraction: the first move that passes this fraction of its path triggers a
        protective stop (safety mode PROTECTIVE_STOP, the arm brakes, the program pauses).
    drop_at_fraction: likewise, but every connection is closed and the listeners go down for
        ``down_for_s`` wall seconds (a pulled cable / rebooting controller).
    stall_at_fraction: likewise, but the controller sends no RTDE data for ``stall_for_s`` wall
        seconds (a frozen controller; the sockets stay open).
    kill_at_fraction: likewise, but the controller process dies (SIGKILL) there.
    The fraction faults fire once, on a move started after they were set.
    command_delay_s: the control program takes this long (wall) before it acts on each command
        (a slow controller: ready/done come late).
    dashboard_delay_s: every dashboard reply comes this late (wall).
    package_delay_s: every RTDE data package leaves this late (wall).
    refuse_commands: control-script command names (COMMAND_NAMES values, e.g. "movej") the
        controller refuses: the program stops with a runtime error, as it does on an illegal move.
    remote_control: what "is in remote control" answers (ur_rtde refuses to control a robot in
        local mode).
    """

    protective_stop_at_fraction: float | None = None
    drop_at_fraction: float | None = None
    down_for_s: float = 0.0
    stall_at_fraction: float | None = None
    stall_for_s: float = 0.0
    kill_at_fraction: float | None = None
    command_delay_s: float = 0.0
    dashboard_delay_s: float = 0.0
    package_delay_s: float = 0.0
    refuse_commands: tuple[str, ...] = ()
    remote_control: bool = True

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "URFaults":
        d = dict(d)
        if "refuse_commands" in d:
            d["refuse_commands"] = tuple(d["refuse_commands"])
        return cls(**d)


@dataclass(frozen=True)
class URSimConfig:
    """Everything the simulator process needs (picklable).

    host: the 127.0.0.x address to bind. time_scale: simulated seconds per wall second.
    robot, seed: the SimWorld. powered: start RUNNING (else POWER_OFF). q0: (n,) rad start joints
    (default the world's home). shared_state_name: publish the true joints there (attached; the
    parent creates it). frequency_hz: controller cycle (500 on e-Series). control_port: the
    JSON-lines test channel (0 disables it).
    """

    host: str = "127.0.0.2"
    time_scale: float = 1.0
    robot: str = "ur5e"
    seed: int = 0
    faults: URFaults = field(default_factory=URFaults)
    powered: bool = True
    q0: tuple[float, ...] | None = None
    shared_state_name: str | None = None
    frequency_hz: float = 500.0
    control_port: int = CONTROL_PORT
    verbose: bool = False


# ---------------------------------------------------------------------------------------- controller


class _ProgramKilled(Exception):
    """The running program was stopped or replaced: unwind its thread."""


class _ScriptError(Exception):
    """A runtime error in the program: the controller stops it."""


@dataclass
class _Program:
    name: str
    kind: str  # "rtde_control" (emulated) or "other"
    text: str
    script: "_ControlScript | None" = None


class URController:
    """The simulated controller: state, cycle, servers. Use ``start()``/``stop()`` or ``serve_forever``."""

    def __init__(self, config: URSimConfig) -> None:
        from mocks.world import SimWorld  # heavy import (pinocchio), kept out of module import time

        if not config.robot.startswith("ur"):
            raise ValueError(f"the UR simulator simulates UR robots, not {config.robot!r}")
        self.config = config
        self.faults = config.faults
        self.world = SimWorld.create(config.robot, config.seed)
        self.n = self.world.n_joints
        # RTDE timestamps count cycles, as a real controller's do: exactly one period apart.
        self.clock = CycleClock(config.time_scale, 1.0 / config.frequency_hz)
        q0 = np.asarray(config.q0 if config.q0 is not None else self.world.q_home, float)
        self.motion = JointMotion(q0, self.clock)
        self._rng = np.random.default_rng([config.seed, 100])
        self._lock = threading.RLock()
        self._cycle_cv = threading.Condition(self._lock)
        self._cycle = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: dict[int, socket.socket | None] = {}
        self._clients: dict[socket.socket, str] = {}  # connection -> "service" | "control"
        self._rtde_sessions: set[_RtdeSession] = set()
        self._down_until = 0.0
        self._stall_until = 0.0
        # Robot and safety state.
        self.robot_mode = RUNNING if config.powered else POWER_OFF
        self._mode_target: tuple[int, float] | None = None  # (mode, sim time) of a pending transition
        self._release_after_power_on = False
        self._ik_chain = None
        self._ik_lock = threading.Lock()  # the Chain owns scratch data: one solver at a time
        self.safety_mode = NORMAL
        self._safety_since = 0.0
        self.runtime_state = STOPPED
        self.program: _Program | None = None
        self.loaded_urp: str | None = None
        self.last_error = ""
        self.speed_slider = 1.0
        self.tcp_offset = np.zeros(6)
        # General purpose registers.
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = 0  # 128 bits as an int
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = 0
        self._in_update_wall: dict[str, float] = {}
        self._watchdog: tuple[str, float] | None = None
        self._claimed_inputs: dict[str, "_RtdeSession"] = {}
        # Moves, for progress-triggered faults and resume after a pause.
        self._move: tuple[F64, F64, float, float] | None = None  # (q0, q1, v, a)
        self._interrupted: tuple[F64, float, float] | None = None
        self._fault_fired: set[str] = set()
        self._move_seq = 0  # moves started so far
        self._faults_set_at = 0  # _move_seq when the faults were (re)set: they apply to later moves
        self.events: deque[str] = deque(maxlen=400)
        self.command_counts: Counter[str] = Counter()  # control-script commands processed, by name
        self.last_script = ""
        self.script_uploads = 0
        self._shared = None
        self._last_snapshot: dict[str, Any] = {}
        self._prev_tcp: tuple[float, F64] | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Bind every port (OSError if one is taken), then start the cycle and the servers."""
        ports = list(SERVICE_PORTS) + ([self.config.control_port] if self.config.control_port else [])
        try:
            for port in ports:
                self._listeners[port] = self._listen(port)
        except OSError:
            self._close_listeners()
            raise
        if self.config.shared_state_name:
            from mocks.shared_state import SharedJointState

            self._shared = SharedJointState.attach(self.config.shared_state_name, timeout_s=5.0)
        handlers = {DASHBOARD_PORT: self._serve_dashboard, RTDE_PORT: self._serve_rtde,
                    SCRIPT_PORT: self._serve_script, self.config.control_port: self._serve_control}
        self._spawn(self._cycle_loop, "ur-sim-cycle")
        for port in ports:
            self._spawn(self._accept_loop, f"ur-sim-accept-{port}", port, handlers[port])
        self._log(f"listening on {self.config.host} ports {ports}")

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            if self.program and self.program.script:
                self.program.script.kill()
            self._cycle_cv.notify_all()
        self._close_listeners()
        self._close_clients()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        if self._shared is not None:
            self._shared.close()
            self._shared = None

    def serve_forever(self, ready: Callable[[], None] | None = None) -> None:
        self.start()
        if ready:
            ready()
        try:
            while not self._stop.wait(0.2):
                pass
        finally:
            self.stop()

    def _spawn(self, fn, name, *args) -> threading.Thread:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.config.host, port))
        s.listen(8)
        s.settimeout(0.1)
        return s

    def _close_listeners(self) -> None:
        for port, s in list(self._listeners.items()):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
            self._listeners[port] = None

    def _close_clients(self, keep_control: bool = False) -> None:
        with self._lock:
            clients = list(self._clients.items())
        for c, kind in clients:
            if keep_control and kind == "control":
                continue
            _hard_close(c)

    def _accept_loop(self, port: int, handler) -> None:
        while not self._stop.is_set():
            s = self._listeners.get(port)
            if s is None:
                # Listeners are down (dropped-connection fault): come back when the outage ends.
                if port != self.config.control_port and time.monotonic() >= self._down_until:
                    try:
                        self._listeners[port] = self._listen(port)
                        continue
                    except OSError:
                        pass
                time.sleep(0.02)
                continue
            try:
                conn, _addr = s.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._listeners.get(port) is s:
                    time.sleep(0.02)
                continue
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients[conn] = "control" if port == self.config.control_port else "service"
            threading.Thread(target=self._run_client, args=(handler, conn), daemon=True,
                             name=f"ur-sim-client-{port}").start()

    def _run_client(self, handler, conn: socket.socket) -> None:
        try:
            handler(conn)
        except Exception as e:  # a broken or hostile client must not take the controller down
            self._log(f"client closed: {e!r}")
        finally:
            with self._lock:
                self._clients.pop(conn, None)
            _hard_close(conn)

    def _log(self, msg: str) -> None:
        line = f"[{self.clock.now():9.3f}] {msg}"
        self.events.append(line)
        if self.config.verbose:
            print(f"ur-sim {self.config.host}: {line}", flush=True)

    # ------------------------------------------------------------------ cycle

    def _cycle_loop(self) -> None:
        period = 1.0 / self.config.frequency_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_t:
                time.sleep(next_t - now)
            next_t += period
            if time.perf_counter() - next_t > 10 * period:  # fell far behind: skip, do not burst
                next_t = time.perf_counter() + period
            self.clock.tick()
            try:
                snap = self._step()
            except Exception as e:  # keep the controller alive; report what went wrong
                self._log(f"cycle error: {e!r}")
                continue
            wall = time.monotonic()
            if wall >= self._stall_until:
                for sess in list(self._rtde_sessions):
                    sess.on_cycle(snap, wall, self.clock.cycles)
            else:
                for sess in list(self._rtde_sessions):
                    sess.flush(wall)

    def _step(self) -> dict[str, Any]:
        with self._lock:
            t = self.clock.now()
            if self._mode_target is not None and t >= self._mode_target[1]:
                self.robot_mode = self._mode_target[0]
                self._mode_target = None
                if self.robot_mode == IDLE and self._release_after_power_on:
                    self._release_after_power_on = False
                    self._mode_target = (RUNNING, t + 1.0)
            q, qd = self.motion.state()
            moving = self.motion.moving()
            self._check_move_faults(q)
            self._check_watchdog()
            q_act = self.world.encoder_reading(q, self._rng)
            snap = self._snapshot(t, q, qd, q_act, moving)
            self._last_snapshot = snap
            self._cycle += 1
            self._cycle_cv.notify_all()
        if self._shared is not None:
            from mocks import shared_state as ss

            flags = (ss.FLAG_MOVING * moving) | (ss.FLAG_PROTECTIVE_STOP * (self.safety_mode == PROTECTIVE_STOP)) | (
                ss.FLAG_EMERGENCY_STOP * (self.safety_mode in (6, 7))) | (
                ss.FLAG_PROGRAM_RUNNING * (self.runtime_state == PLAYING)) | (ss.FLAG_POWERED * (self.robot_mode == RUNNING))
            self._shared.write(q, qd, t, flags)
        return snap

    def _pose(self, q: F64, tcp: F64 | None = None) -> F64:
        """The controller's TCP pose (x, y, z, rx, ry, rz) for q, from its nominal model."""
        T = self.world.nominal_T_base_flange(q)
        tcp = self.tcp_offset if tcp is None else tcp
        if np.any(tcp):
            T = T @ se3.make_T(se3.rotvec_to_R(tcp[3:]), tcp[:3])
        return np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])])

    def _snapshot(self, t: float, q: F64, qd: F64, q_act: F64, moving: bool) -> dict[str, Any]:
        pose_act = self._pose(q_act)
        pose_tgt = self._pose(q)
        tcp_speed = np.zeros(6)
        if self._prev_tcp is not None and t > self._prev_tcp[0]:
            tcp_speed[:3] = (pose_tgt[:3] - self._prev_tcp[1][:3]) / (t - self._prev_tcp[0])
        self._prev_tcp = (t, pose_tgt)
        running = self.robot_mode == RUNNING
        powered = self.robot_mode in (POWER_ON, IDLE, RUNNING)
        status_bits = (1 if powered else 0) | (2 if self.runtime_state == PLAYING else 0)
        return {
            "timestamp": t,
            "target_q": q, "target_qd": qd, "target_qdd": np.zeros(self.n), "actual_q": q_act, "actual_qd": qd,
            "target_current": np.zeros(6), "target_moment": np.zeros(6), "actual_current": np.zeros(6),
            "joint_control_output": np.zeros(6), "actual_TCP_pose": pose_act, "actual_TCP_speed": tcp_speed,
            "actual_TCP_force": np.zeros(6), "target_TCP_pose": pose_tgt, "target_TCP_speed": tcp_speed,
            "joint_temperatures": np.full(6, 31.5), "actual_joint_voltage": np.full(6, 47.9 if powered else 0.0),
            "ft_raw_wrench": np.zeros(6), "payload_inertia": np.zeros(6), "actual_current_as_torque": np.zeros(6),
            "actual_digital_input_bits": 0, "actual_digital_output_bits": 0, "actual_execution_time": 0.09,
            "speed_scaling": 1.0 if (running and self.safety_mode == NORMAL) else 0.0,
            "target_speed_fraction": self.speed_slider, "actual_momentum": 0.0, "actual_main_voltage": 48.1,
            "actual_robot_voltage": 47.9 if powered else 0.0, "actual_robot_current": 0.6 if powered else 0.0,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0, "standard_analog_output0": 0.0,
            "standard_analog_output1": 0.0, "io_current": 0.0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_current": 0.0, "tool_temperature": 33.0, "tcp_force_scalar": 0.0, "payload": 0.0,
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode, "safety_status": self.safety_mode,
            "tool_output_voltage": 0, "joint_mode": [_JOINT_MODE.get(self.robot_mode, 239)] * 6,
            "actual_tool_accelerometer": np.array([0.0, 0.0, -9.81]), "elbow_position": np.zeros(3),
            "elbow_velocity": np.zeros(3), "payload_cog": np.zeros(3),
            "runtime_state": self.runtime_state, "robot_status_bits": status_bits,
            "safety_status_bits": _SAFETY_BITS.get(self.safety_mode, 0), "analog_io_types": 0, "tool_mode": 0,
            "tool_analog_input_types": 0, "script_control_line": 0,
            "output_bit_registers0_to_31": self.out_bits & 0xFFFFFFFF,
            "output_bit_registers32_to_63": (self.out_bits >> 32) & 0xFFFFFFFF,
            "input_bit_registers0_to_31": self.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": (self.in_bits >> 32) & 0xFFFFFFFF,
            "_out_int": list(self.out_int), "_out_double": list(self.out_double), "_out_bits": self.out_bits,
            "_in_int": list(self.in_int), "_in_double": list(self.in_double), "_in_bits": self.in_bits,
            "_moving": moving,
        }

    def _check_move_faults(self, q: F64) -> None:
        if self._move is None or self._move_seq <= self._faults_set_at or not self.motion.moving():
            return
        q0, q1, _v, _a = self._move
        traj = self.motion._traj
        if isinstance(traj, _LinearPath):  # a moveL: the fraction of the line
            s = traj.fraction(self.clock.now())
        else:
            dq = q1 - q0
            d2 = float(dq @ dq)
            s = float((q - q0) @ dq / d2) if d2 > 1e-18 else 1.0
        f = self.faults
        if f.protective_stop_at_fraction is not None and "pstop" not in self._fault_fired and s >= f.protective_stop_at_fraction:
            self._fault_fired.add("pstop")
            self.protective_stop(f"injected fault at {s:.2f} of the move")
        if f.drop_at_fraction is not None and "drop" not in self._fault_fired and s >= f.drop_at_fraction:
            self._fault_fired.add("drop")
            threading.Thread(target=self.drop_connections, args=(f.down_for_s,), daemon=True).start()
        if f.stall_at_fraction is not None and "stall" not in self._fault_fired and s >= f.stall_at_fraction:
            self._fault_fired.add("stall")
            self.stall(f.stall_for_s)
        if f.kill_at_fraction is not None and "kill" not in self._fault_fired and s >= f.kill_at_fraction:
            self._fault_fired.add("kill")
            self._log(f"KILLED at {s:.2f} of the move (injected fault)")
            os.kill(os.getpid(), signal.SIGKILL)

    def _check_watchdog(self) -> None:
        if self._watchdog is None or self.runtime_state != PLAYING:
            return
        reg, min_hz = self._watchdog
        last = self._in_update_wall.get(reg, 0.0)
        if time.monotonic() - last > 1.0 / min_hz:
            self._watchdog = None
            self._program_error(f"RTDE watchdog: {reg} not updated at {min_hz:g} Hz; program stopped")

    def wait_cycle(self, script: "_ControlScript") -> None:
        """The program's sync(): wait for the next cycle; raise if killed; block while paused."""
        with self._lock:
            c = self._cycle
            while not script.killed and (self._cycle == c or self.runtime_state == PAUSED):
                if self._stop.is_set():
                    script.killed = True
                    break
                self._cycle_cv.wait(0.05)
            if script.killed:
                raise _ProgramKilled()

    # ------------------------------------------------------------------ motion and safety

    def ready_to_move(self) -> str | None:
        """None when the arm may move, else why not."""
        if self.robot_mode != RUNNING:
            return f"robot mode is {ROBOT_MODES.get(self.robot_mode)}"
        if self.safety_mode not in (1, 2):
            return f"safety mode is {SAFETY_MODES.get(self.safety_mode)}"
        return None

    def start_move(self, q: F64, v: float, a: float) -> float:
        with self._lock:
            why = self.ready_to_move()
            if why:
                raise _ScriptError(f"movej: cannot move, {why}")
            q = np.asarray(q, float)
            if not self.world.within_limits(q):
                raise _ScriptError(f"movej: target {np.round(q, 4).tolist()} is outside the joint limits")
            if not (v > 0 and a > 0):
                raise _ScriptError(f"movej: speed {v} and acceleration {a} must be > 0")
            cur, _ = self.motion.state()
            self._move = (cur, q.copy(), float(v), float(a))
            self._move_seq += 1
            self._interrupted = None
            dur = self.motion.move_to(q, v, a)
            self._log(f"move to {np.round(q, 4).tolist()} v={v:g} a={a:g}: {dur:.3f} s")
            return dur

    def brake(self, decel: float, reason: str | None = None) -> None:
        """stopj: decelerate every joint at decel rad/s^2 along the current joint path. stopl
        (reason "stopl") during a moveL: decelerate the TCP along its line at decel m/s^2 (rad/s^2
        when the rotation dominates the move); during a joint move stopl brakes the joints."""
        with self._lock:
            decel = max(float(decel), 1e-3)
            traj = self.motion._traj
            now = self.clock.now()
            if reason == "stopl" and isinstance(traj, _LinearPath) and now < traj.end_time():
                _install(self.motion, traj.braking(now, decel), reason)
                self._log(f"stopl: braking along the line at {decel:g}")
            else:
                self.motion.stop(decel, reason=reason)
            self._move = None
            self._interrupted = None

    def moving(self) -> bool:
        return self.motion.moving()

    def protective_stop(self, reason: str) -> None:
        with self._lock:
            if self.safety_mode == PROTECTIVE_STOP:
                return
            if self._move is not None and self.motion.moving():
                self._interrupted = (self._move[1], self._move[2], self._move[3])
            self.motion.stop(10.0, reason="protective stop")
            self._move = None
            self.safety_mode = PROTECTIVE_STOP
            self._safety_since = self.clock.now()
            if self.runtime_state == PLAYING:
                self.runtime_state = PAUSED
            self._log(f"PROTECTIVE STOP: {reason}")

    def emergency_stop(self, reason: str) -> None:
        with self._lock:
            self.motion.stop(20.0, reason="emergency stop")
            self._move = self._interrupted = None
            self.safety_mode = ROBOT_EMERGENCY_STOP
            self._safety_since = self.clock.now()
            self._stop_program("emergency stop")
            self.robot_mode = POWER_OFF
            self._log(f"EMERGENCY STOP: {reason}")

    def _resume(self) -> None:
        with self._lock:
            if self._interrupted is not None:
                q1, v, a = self._interrupted
                self._interrupted = None
                cur, _ = self.motion.state()
                self._move = (cur, q1, v, a)
                self.motion.move_to(q1, v, a)
            self.runtime_state = PLAYING
            self._cycle_cv.notify_all()

    def inverse_kinematics(self, pose: F64, q_near: F64 | None = None) -> F64:
        """The controller's get_inverse_kin: (6,) TCP pose -> (n,) rad near q_near (default: now)."""
        from calib.ik import Chain, solve_ik

        w = self.world
        if self._ik_chain is None:
            self._ik_chain = Chain(w.nominal_model, w.base_frame, w.flange_frame)
        T = _pose_T(pose)
        if np.any(self.tcp_offset):
            T = T @ se3.inv(_pose_T(self.tcp_offset))
        seed = self.motion.state()[0] if q_near is None or not np.any(q_near) else q_near
        with self._ik_lock:
            res = solve_ik(self._ik_chain, T, seed)
        if not res.success:
            raise _ScriptError(f"get_inverse_kin: no solution for pose {np.round(pose, 4).tolist()}")
        return res.q

    def _chain(self):
        from calib.ik import Chain

        if self._ik_chain is None:
            w = self.world
            self._ik_chain = Chain(w.nominal_model, w.base_frame, w.flange_frame)
        return self._ik_chain

    def plan_linear(self, pose: F64, v: float, a: float, what: str = "movel") -> "_LinearPath | None":
        """Plan a moveL from the arm's current joints to the TCP pose (6,) (m, axis-angle rad).

        The TCP runs a straight line (orientation slerped with the same fraction) on a trapezoid
        of the path length at v m/s, a m/s^2; when the rotation angle needs longer at v rad/s,
        a rad/s^2 it sets the pace instead (URScript's rule). The joints come from the controller's
        nominal IK at every control cycle of that profile, each seeded from the previous one (the
        arm stays on its branch). Raises _ScriptError, before anything moves, when the line
        leaves the reach, IK fails, a joint limit or a joint speed limit would be crossed (a
        singularity). None when the TCP is already there. Runs outside the controller lock.
        """
        from calib.ik import solve_ik

        pose = np.asarray(pose, float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise _ScriptError(f"{what}: target pose {pose.tolist()} is not 6 finite numbers")
        if not (v > 0 and a > 0):
            raise _ScriptError(f"{what}: speed {v} and acceleration {a} must be > 0")
        q0 = self.motion.state()[0]
        T_flange_tcp = _pose_T(self.tcp_offset)
        T_tcp_flange = se3.inv(T_flange_tcp)
        T0 = self.world.nominal_T_base_flange(q0) @ T_flange_tcp
        line = _Line(T0, _pose_T(pose))
        if line.d < 1e-9:
            return None
        prof = _TrapezoidProfile(0.0, 1.0, line.d, float(v), float(a))
        n = max(2, int(np.ceil(prof.duration * self.config.frequency_hz)))  # one IK per control cycle
        h = prof.duration / n
        s_grid = np.array([prof.at(k * h)[0] for k in range(n + 1)])
        s_grid[-1] = 1.0
        keep = np.concatenate([[True], np.diff(s_grid) > 1e-15])  # strictly increasing for the lookup
        s_grid = s_grid[keep]
        q_grid = np.empty((s_grid.size, self.n))
        q_grid[0] = q0
        vmax = self.world.velocity_limit
        with self._ik_lock:
            chain = self._chain()
            q_prev = q0
            for k in range(1, s_grid.size):
                T = line.T(s_grid[k]) @ T_tcp_flange
                res = solve_ik(chain, T, q_prev, tol_pos=1e-9, tol_rot=1e-9, max_iter=40, restarts=0)
                where = f"at {s_grid[k]:.3f} of the line to {np.round(pose, 4).tolist()}"
                if not res.success:
                    raise _ScriptError(f"{what}: no inverse kinematics solution {where} (out of reach or "
                                       f"singular; residual {res.pos_error_m:.1e} m)")
                if not self.world.within_limits(res.q):
                    raise _ScriptError(f"{what}: a joint limit would be crossed {where}")
                # h is the time of one grid step (the deduplicated ones are only shorter in s)
                if np.any(np.abs(res.q - q_prev) > vmax * h * 1.05 + 1e-9):
                    j = int(np.argmax(np.abs(res.q - q_prev) / vmax))
                    raise _ScriptError(f"{what}: joint {j} would exceed its speed limit {where} (a singularity, or the "
                                       "edge of the reach)")
                q_grid[k] = q_prev = res.q
        return _LinearPath(line, s_grid, q_grid, prof, 0.0, pose.copy())

    def start_linear_move(self, path: "_LinearPath", v: float, a: float) -> float:
        """Start a planned moveL now (the arm must still be where it was planned from)."""
        with self._lock:
            why = self.ready_to_move()
            if why:
                raise _ScriptError(f"movel: cannot move, {why}")
            cur, _ = self.motion.state()
            if np.max(np.abs(cur - path.q_grid[0])) > 1e-9:
                raise _ScriptError("movel: the arm moved while the line was planned")
            path = path.started(self.clock.now())
            self._move = (cur, path.q_grid[-1].copy(), float(v), float(a))
            self._move_seq += 1
            self._interrupted = None
            _install(self.motion, path, None)
            dur = path.profile.duration
            self._log(f"linear move to {np.round(path.target, 4).tolist()} v={v:g} a={a:g}: {dur:.3f} s, "
                      f"{path.s_grid.size} IK points")
            return dur

    # ------------------------------------------------------------------ programs

    def run_program(self, name: str, text: str) -> None:
        """A program arrived on the script port: replace the running one and start it."""
        with self._lock:
            self.script_uploads += 1
            self.last_script = text
            self._stop_program(f"replaced by {name}")
            why = self.ready_to_move()
            if why:
                self.last_error = f"cannot start program {name}: {why}"
                self._log(self.last_error)
                return
            if name == "rtde_control" or "RTDE Control Script" in text:
                # ur_rtde injects the value after the placeholder comment's newline, so the
                # assignment continues on the next line ("= # float register offset\n0    global ...").
                m_f = re.search(r"global reg_offset_float\s*=\s*(?:#[^\n]*\n)?\s*(\S+)", text)
                m_i = re.search(r"global reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\S+)", text)
                try:
                    off_f, off_i = int(m_f.group(1)), int(m_i.group(1))  # type: ignore[union-attr]
                except (AttributeError, ValueError):
                    self.last_error = f"compile error in {name}: register offsets not injected"
                    self._log(self.last_error)
                    return
                prog = _Program(name, "rtde_control", text)
                prog.script = _ControlScript(self, name, off_i, off_f)
                self.program = prog
                self.runtime_state = PLAYING
                self._watchdog = None
                self._log(f"program {name} started ({len(text)} chars, register offsets int {off_i} float {off_f})")
                prog.script.start()
            else:
                # Any other program (e.g. sendCustomScriptFunction): not interpreted. It is reported as
                # having run to its end, with the start/done handshake ur_rtde's wrapper writes.
                self.program = None
                self.out_int[0] = 2
                self.runtime_state = STOPPED
                self.last_error = f"program {name} not interpreted by the simulator (ran as a no-op)"
                self._log(self.last_error)

    def _stop_program(self, reason: str) -> None:
        with self._lock:
            prog = self.program
            if prog is not None and prog.script is not None:
                prog.script.kill()
                self._log(f"program {prog.name} stopped: {reason}")
            self.program = None
            self._watchdog = None
            if self.runtime_state != STOPPED:
                self.runtime_state = STOPPED
            self._interrupted = None
            if self.motion.moving():  # a program stop halts the arm (stop category 2)
                self.motion.stop(4.0, reason=f"program stopped: {reason}")
                self._move = None
            self._cycle_cv.notify_all()

    def program_finished(self, script: "_ControlScript", error: str | None) -> None:
        with self._lock:
            if self.program is None or self.program.script is not script:
                return
            if error:
                self.last_error = f"runtime error in {script.name}: {error}"
                self._log(self.last_error)
                # A runtime error halts the arm as a program stop does.
                self.motion.stop(4.0, reason="program stopped")
                self._move = None
            else:
                self._log(f"program {script.name} ended")
            self.program = None
            self.runtime_state = STOPPED
            self._watchdog = None

    def _program_error(self, msg: str) -> None:
        with self._lock:
            prog = self.program
            if prog is not None and prog.script is not None:
                prog.script.kill()
                self.program_finished(prog.script, msg)

    # ------------------------------------------------------------------ register I/O

    def apply_inputs(self, names: list[str], values: list[Any]) -> None:
        wall = time.monotonic()
        with self._lock:
            for n, v in zip(names, values):
                self._in_update_wall[n] = wall
                if n.startswith("input_int_register_"):
                    self.in_int[int(n.rsplit("_", 1)[1])] = int(v)
                elif n.startswith("input_double_register_"):
                    self.in_double[int(n.rsplit("_", 1)[1])] = float(v)
                elif n.startswith("input_bit_register_"):
                    i = int(n.rsplit("_", 1)[1])
                    self.in_bits = (self.in_bits | (1 << i)) if v else (self.in_bits & ~(1 << i))
                elif n == "input_bit_registers0_to_31":
                    self.in_bits = (self.in_bits & ~0xFFFFFFFF) | int(v)
                elif n == "input_bit_registers32_to_63":
                    self.in_bits = (self.in_bits & ~(0xFFFFFFFF << 32)) | (int(v) << 32)
                elif n == "speed_slider_fraction":
                    self.speed_slider = float(v)
                # other inputs (digital/analog outputs, external wrench) have no simulated effect

    def claim_inputs(self, sess: "_RtdeSession", names: list[str]) -> list[str]:
        """Types for an input recipe; registers another live session holds answer IN_USE."""
        with self._lock:
            types = []
            for n in names:
                t = INPUT_TYPES.get(n, "NOT_FOUND")
                holder = self._claimed_inputs.get(n)
                if t != "NOT_FOUND" and holder is not None and holder is not sess and not holder.closed:
                    t = "IN_USE"
                types.append(t)
            if all(t in _TYPE_FMT for t in types):
                for n in names:
                    self._claimed_inputs[n] = sess
            return types

    def release_inputs(self, sess: "_RtdeSession") -> None:
        with self._lock:
            for n in [n for n, s in self._claimed_inputs.items() if s is sess]:
                del self._claimed_inputs[n]

    # ------------------------------------------------------------------ faults

    def drop_connections(self, down_for_s: float = 0.0) -> None:
        """Close every service connection; listeners stay down for down_for_s wall seconds."""
        self._log(f"DROP all connections (down for {down_for_s:g} s)")
        self._down_until = time.monotonic() + max(0.0, down_for_s)
        for port in SERVICE_PORTS:
            s = self._listeners.get(port)
            self._listeners[port] = None
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._close_clients(keep_control=True)

    def stall(self, seconds: float) -> None:
        """Send no RTDE data packages for this many wall seconds (a frozen controller)."""
        self._stall_until = time.monotonic() + max(0.0, seconds)
        self._log(f"STALL data packages for {seconds:g} s")

    # ------------------------------------------------------------------ dashboard

    def _serve_dashboard(self, conn: socket.socket) -> None:
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while not self._stop.is_set():
            data = conn.recv(4096)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                cmd = line.decode(errors="replace").strip()
                if not cmd:
                    continue
                reply = self.dashboard(cmd)
                if self.faults.dashboard_delay_s > 0:
                    time.sleep(self.faults.dashboard_delay_s)
                conn.sendall(reply.encode() + b"\n")
                if cmd.lower() == "quit":
                    return

    def dashboard(self, cmd: str) -> str:
        """The reply line (without newline) to one dashboard command."""
        low = cmd.lower()
        with self._lock:
            self._log(f"dashboard: {cmd}")
            t = self.clock.now()
            if low == "polyscopeversion":
                return "URSoftware {}.{}.{}.{} (Mar 12 2024)".format(*CONTROLLER_VERSION)
            if low == "version":
                return "{}.{}.{}.{}".format(*CONTROLLER_VERSION)
            if low == "get serial number":
                return SERIAL_NUMBER
            if low == "get robot model":
                return ROBOT_MODEL
            if low == "is in remote control":
                return "true" if self.faults.remote_control else "false"
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODES.get(self.robot_mode)}"
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODES.get(self.safety_mode)}"
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODES.get(self.safety_mode)}"
            if low == "programstate":
                name = self.program.name if self.program else (self.loaded_urp or "<unnamed>")
                return f"{RUNTIME_STATES.get(self.runtime_state)} {name}"
            if low == "running":
                return f"Program running: {'true' if self.runtime_state == PLAYING else 'false'}"
            if low == "power on":
                if self.robot_mode == POWER_OFF and self.safety_mode in (1, 2):
                    self.robot_mode = POWER_ON
                    self._mode_target = (IDLE, t + 0.5)
                return "Powering on"
            if low == "power off":
                self._stop_program("power off")
                self.motion.stop(20.0, reason="power off")
                self.robot_mode = POWER_OFF
                self._mode_target = None
                return "Powering off"
            if low == "brake release":
                if self.safety_mode in (1, 2):
                    if self.robot_mode == IDLE:
                        self._mode_target = (RUNNING, t + 1.0)
                    elif self.robot_mode in (POWER_OFF, POWER_ON):
                        if self.robot_mode == POWER_OFF:
                            self.robot_mode = POWER_ON
                            self._mode_target = (IDLE, t + 0.5)
                        self._release_after_power_on = True
                return "Brake releasing"
            if low == "unlock protective stop":
                if self.safety_mode == PROTECTIVE_STOP:
                    if t - self._safety_since < 5.0:
                        return ("Cannot unlock protective stop until 5s after occurrence. "
                                "Always inspect cause of protective stop before unlocking")
                    self.safety_mode = NORMAL
                    self._log("protective stop unlocked")
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("popup "):
                return "showing popup"
            if low == "restart safety":
                if self.safety_mode != NORMAL:
                    self.safety_mode = NORMAL
                    self.robot_mode = POWER_OFF
                return "Restarting safety"
            if low == "play":
                if self.ready_to_move() is None:
                    if self.program is not None and self.runtime_state == PAUSED:
                        self._resume()
                        return "Starting program"
                    if self.program is None and self.loaded_urp:
                        self.runtime_state = PLAYING
                        return "Starting program"
                return "Failed to execute: play"
            if low == "stop":
                self._stop_program("dashboard stop")
                self.motion.stop(4.0, reason="program stopped")
                self._move = None
                return "Stopped"
            if low == "pause":
                if self.runtime_state == PLAYING:
                    if self._move is not None and self.motion.moving():
                        self._interrupted = (self._move[1], self._move[2], self._move[3])
                    self.motion.stop(4.0, reason="program paused")
                    self.runtime_state = PAUSED
                    return "Pausing program"
                return "Failed to execute: pause"
            if low.startswith("load installation "):
                return f"Loading installation: {cmd[18:].strip()}"
            if low.startswith("load "):
                path = cmd[5:].strip()
                if path.endswith(".urp"):
                    self.loaded_urp = path if path.startswith("/") else f"/programs/{path}"
                    return f"Loading program: {self.loaded_urp}"
                return f"File not found: {path}"
            if low == "get loaded program":
                return f"Loaded program: {self.loaded_urp}" if self.loaded_urp else "No program loaded"
            if low == "isprogramsaved":
                return f"true {self.loaded_urp or '<unnamed>'}"
            if low.startswith("addtolog "):
                return "Added log message"
            if low.startswith("setuserrole "):
                return f"Setting user role: {cmd[12:].strip()}"
            if low == "quit":
                return "Disconnected"
            if low == "shutdown":
                return "Shutting down"
            return f"could not understand: '{cmd}'"

    # ------------------------------------------------------------------ RTDE

    def _serve_rtde(self, conn: socket.socket) -> None:
        sess = _RtdeSession(self, conn)
        with self._lock:
            self._rtde_sessions.add(sess)
        try:
            sess.run()
        finally:
            sess.closed = True
            with self._lock:
                self._rtde_sessions.discard(sess)
            self.release_inputs(sess)

    # ------------------------------------------------------------------ script interface

    def _serve_script(self, conn: socket.socket) -> None:
        buf = ""
        prog_name: str | None = None
        prog_lines: list[str] = []
        while not self._stop.is_set():
            data = conn.recv(65536)
            if not data:
                return
            buf += data.decode(errors="replace")
            while "\n" in buf:
                line, buf = buf.split("\n", 1)
                stripped = line.rstrip()
                if prog_name is None:
                    m = re.match(r"^(def|sec)\s+(\w+)\s*\(\s*\)\s*:", stripped)
                    if m:
                        prog_name, prog_lines = m.group(2), [line]
                    elif stripped:
                        self._primary_command(stripped.strip())
                    continue
                prog_lines.append(line)
                if stripped == "end":  # the program's own end: the only unindented "end"
                    self.run_program(prog_name, "\n".join(prog_lines) + "\n")
                    prog_name, prog_lines = None, []

    def _primary_command(self, line: str) -> None:
        """A single URScript statement sent outside a program (it runs as a one-line program)."""
        self._log(f"script statement: {line[:80]}")
        m = re.match(r"^(stopj|stopl)\(\s*([-+0-9.eE]+)", line)
        if m:
            with self._lock:
                self._stop_program(line)
                self.brake(float(m.group(2)))
        elif line.startswith("protective_stop("):
            self.protective_stop("protective_stop() statement")

    # ------------------------------------------------------------------ control channel

    def _serve_control(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb")
        for raw in f:
            try:
                req = json.loads(raw)
                res = {"ok": True, **(self.control(req) or {})}
            except Exception as e:  # report to the caller, keep serving
                res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            f.write((json.dumps(res) + "\n").encode())
            f.flush()
            if req.get("op") == "shutdown":
                return

    def control(self, req: dict[str, Any]) -> dict[str, Any] | None:
        """Test-channel operations; see URSimControl for the client side."""
        op = req.get("op")
        if op == "status":
            with self._lock:
                q, qd = self.motion.state()
                s = self._last_snapshot
                return {
                    "q": q.tolist(), "qd": qd.tolist(), "t_sim": self.clock.now(),
                    "actual_q": np.asarray(s.get("actual_q", q)).tolist(),
                    "actual_TCP_pose": np.asarray(s.get("actual_TCP_pose", np.zeros(6))).tolist(),
                    "moving": self.motion.moving(), "robot_mode": ROBOT_MODES.get(self.robot_mode),
                    "safety_mode": SAFETY_MODES.get(self.safety_mode),
                    "runtime_state": RUNTIME_STATES.get(self.runtime_state),
                    "program": self.program.name if self.program else None, "last_error": self.last_error,
                    "script_uploads": self.script_uploads, "rtde_sessions": len(self._rtde_sessions),
                    "clients": len(self._clients), "out_int": self.out_int[:4], "in_int": self.in_int[:4],
                    "command_counts": dict(self.command_counts),
                    "events": list(self.events)[-60:],
                }
        if op == "script":
            return {"text": self.last_script}
        if op == "protective_stop":
            self.protective_stop(req.get("reason", "requested over the control channel"))
        elif op == "emergency_stop":
            self.emergency_stop(req.get("reason", "requested over the control channel"))
        elif op == "release_emergency_stop":
            with self._lock:
                if self.safety_mode in (6, 7):
                    self.safety_mode = NORMAL
        elif op == "drop":
            threading.Thread(target=self.drop_connections, args=(float(req.get("down_for_s", 0.0)),),
                             daemon=True).start()
        elif op == "stall":
            self.stall(float(req["seconds"]))
        elif op == "set_faults":
            with self._lock:
                fields = {k: v for k, v in req.items() if k != "op"}
                if "refuse_commands" in fields:
                    fields["refuse_commands"] = tuple(fields["refuse_commands"])
                self.faults = dataclasses.replace(self.faults, **fields)
                self._fault_fired.clear()
                self._faults_set_at = self._move_seq
        elif op == "set_q":
            with self._lock:
                if self.motion.moving():
                    raise RuntimeError("set_q while the arm moves")
                self.motion = JointMotion(np.asarray(req["q"], float), self.clock)
        elif op == "power":
            self.dashboard("power on" if req.get("on", True) else "power off")
        elif op == "shutdown":
            threading.Thread(target=self._stop.set, daemon=True).start()
        else:
            raise ValueError(f"unknown op {op!r}")
        return None


def _hard_close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass


# ---------------------------------------------------------------------------------------- RTDE session


@dataclass
class _OutputRecipe:
    rid: int
    names: list[str]
    types: list[str]
    fmt: struct.Struct
    every: int  # send on every this many controller cycles (500 Hz / the recipe's frequency)
    next_cycle: int = 0


class _RtdeSession:
    """One RTDE client: setup, then inputs in and data packages out (never blocking the cycle)."""

    def __init__(self, ctrl: URController, conn: socket.socket) -> None:
        self.ctrl = ctrl
        self.conn = conn
        self.frames = FrameBuffer()
        self.protocol_version = 1
        self.outputs: list[_OutputRecipe] = []
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}
        self.started = False
        self.closed = False
        self._lock = threading.Lock()
        self._queue: deque[tuple[float, bytes]] = deque()
        self._pending = bytearray()
        self._next_output_id = 1
        self._next_input_id = 1

    def run(self) -> None:
        while not self.closed:
            data = self.conn.recv(65536)
            if not data:
                return
            for kind, payload in self.frames.feed(data):
                self.handle(kind, payload)

    def send(self, kind: int, payload: bytes = b"", delay: float = 0.0) -> None:
        self._enqueue(frame(kind, payload), delay)

    def _enqueue(self, data: bytes, delay: float) -> None:
        with self._lock:
            self._queue.append((time.monotonic() + delay, data))
        self.flush(time.monotonic())

    def flush(self, wall: float) -> None:
        with self._lock:
            if self.closed:
                return
            while self._queue and self._queue[0][0] <= wall:
                self._pending += self._queue.popleft()[1]
            if self._pending:
                try:
                    n = self.conn.send(self._pending, socket.MSG_DONTWAIT)
                    del self._pending[:n]
                except BlockingIOError:
                    pass
                except OSError:
                    self.closed = True
                    return
            if len(self._pending) > MAX_PENDING_BYTES:
                self.ctrl._log("RTDE client does not read its data: closing the connection (buffer overflow)")
                self.closed = True
                _hard_close(self.conn)

    def on_cycle(self, snap: dict[str, Any], wall: float, cycle: int) -> None:
        if self.started and not self.closed:
            for rec in self.outputs:
                if cycle >= rec.next_cycle:  # by cycle count: timestamps exactly `every` periods apart
                    rec.next_cycle = cycle + rec.every
                    payload = rec.fmt.pack(rec.rid, *_flatten(snap, rec.names))
                    with self._lock:
                        self._queue.append((wall + self.ctrl.faults.package_delay_s, frame(RTDE_DATA_PACKAGE, payload)))
        self.flush(wall)

    def text(self, message: str, level: int = 1) -> None:
        if self.protocol_version >= 2:
            self.send(RTDE_TEXT_MESSAGE, text_message(message, "RTDE", level))
        else:
            self.send(RTDE_TEXT_MESSAGE, bytes([level]) + message.encode())

    def handle(self, kind: int, payload: bytes) -> None:
        ctrl = self.ctrl
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack_from(">H", payload)
            ok = version in (1, 2)
            if ok:
                self.protocol_version = version
            self.send(kind, bytes([1 if ok else 0]))
        elif kind == RTDE_GET_URCONTROL_VERSION:
            self.send(kind, struct.pack(">IIII", *CONTROLLER_VERSION))
        elif kind == RTDE_TEXT_MESSAGE:
            if self.protocol_version >= 2 and payload:
                n = payload[0]
                ctrl._log(f"RTDE text from client: {payload[1:1 + n].decode(errors='replace')}")
            else:
                ctrl._log(f"RTDE text from client: {payload[1:].decode(errors='replace')}")
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            if self.protocol_version >= 2:
                (freq,) = struct.unpack_from(">d", payload)
                names_raw = payload[8:]
            else:
                freq, names_raw = MAX_FREQUENCY_HZ, payload
            names = [n for n in names_raw.decode(errors="replace").split(",") if n]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            valid = bool(names) and all(t in _TYPE_FMT for t in types) and 0 < freq <= MAX_FREQUENCY_HZ
            rid = 0
            if valid:
                rid = self._next_output_id
                self._next_output_id += 1
                every = max(1, round(ctrl.config.frequency_hz / freq))
                self.outputs.append(_OutputRecipe(rid, names, types, recipe_struct(types), every))
            ctrl._log(f"RTDE output recipe {rid} at {freq:g} Hz: {len(names)} fields"
                      + ("" if valid else f" (invalid: {[n for n, t in zip(names, types) if t not in _TYPE_FMT]})"))
            body = ",".join(types).encode()
            self.send(kind, (bytes([rid]) + body) if self.protocol_version >= 2 else body)
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode(errors="replace").split(",") if n]
            types = ctrl.claim_inputs(self, names)
            ctrl._log(f"RTDE input recipe: {len(names)} fields" + (f" ({sorted(set(t for t in types if t not in _TYPE_FMT))})"
                                                                   if not all(t in _TYPE_FMT for t in types) else ""))
            rid = 0
            if names and all(t in _TYPE_FMT for t in types):
                rid = self._next_input_id
                self._next_input_id += 1
                self.inputs[rid] = (names, recipe_struct(types, with_id=False))
            self.send(kind, bytes([rid]) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_START:
            ok = bool(self.outputs) or bool(self.inputs)
            ctrl._log(f"RTDE start: {'ok' if ok else 'refused'}")
            if ok:
                for rec in self.outputs:
                    rec.next_cycle = 0  # from the next cycle on
                self.started = True
            self.send(kind, bytes([1 if ok else 0]))
        elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
            self.started = False
            self.send(kind, bytes([1]))
        elif kind == RTDE_DATA_PACKAGE:
            rid = payload[0] if payload else 0
            rec = self.inputs.get(rid)
            if rec is None:
                self.text(f"data package for unknown input recipe {rid}")
                return
            names, fmt = rec
            if len(payload) - 1 != fmt.size:
                self.text(f"input recipe {rid}: {len(payload) - 1} bytes, expected {fmt.size}")
                return
            ctrl.apply_inputs(names, list(fmt.unpack_from(payload, 1)))
        else:
            self.text(f"unknown RTDE package type {kind}")


def _flatten(snap: dict[str, Any], names: list[str]) -> list[Any]:
    out: list[Any] = []
    for n in names:
        v = snap.get(n)
        if v is None:
            if n.startswith("output_int_register_"):
                v = snap["_out_int"][int(n[20:])]
            elif n.startswith("output_double_register_"):
                v = snap["_out_double"][int(n[23:])]
            elif n.startswith("input_int_register_"):
                v = snap["_in_int"][int(n[19:])]
            elif n.startswith("input_double_register_"):
                v = snap["_in_double"][int(n[22:])]
            elif n.startswith("output_bit_register_"):
                v = bool((snap["_out_bits"] >> int(n[20:])) & 1)
            elif n.startswith("input_bit_register_"):
                v = bool((snap["_in_bits"] >> int(n[19:])) & 1)
            else:
                raise KeyError(n)
        if isinstance(v, (np.ndarray, list, tuple)):
            out.extend(float(x) if isinstance(x, (float, np.floating)) else x for x in v)
        else:
            out.append(v)
    return out


# ---------------------------------------------------------------------------------------- control script


def _int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= (1 << 31) else v


class _ControlScript:
    """Emulation of the main loop of ur_rtde's rtde_control.script (the 14.02.2024 version that
    ur_rtde 1.6.5 uploads), on the controller's registers with its register offsets."""

    def __init__(self, ctrl: URController, name: str, int_off: int, float_off: int) -> None:
        self.ctrl = ctrl
        self.name = name
        self.io = int_off
        self.fo = float_off
        self.killed = False
        self.async_wr_count = 0
        self.async_op_id = 0
        self.async_move = False  # a "move_thrd" is running
        self.async_stop = False  # a "stop_thrd" is running
        self._thread = threading.Thread(target=self._main, name=f"urscript-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def kill(self) -> None:
        self.killed = True

    # registers, with the program's offsets
    def rin(self, i: int) -> int:
        return self.ctrl.in_int[i + self.io]

    def fin(self, i: int) -> float:
        return self.ctrl.in_double[i + self.fo]

    def wout(self, i: int, v: int) -> None:
        if self.killed:
            raise _ProgramKilled()
        self.ctrl.out_int[i + self.io] = _int32(v)

    def fout(self, i: int, v: float) -> None:
        if self.killed:
            raise _ProgramKilled()
        self.ctrl.out_double[i + self.fo] = float(v)

    def sync(self) -> None:
        self.ctrl.wait_cycle(self)
        self._poll_threads()

    def _poll_threads(self) -> None:
        """The script's move/stop threads finish when the arm comes to rest."""
        if (self.async_move or self.async_stop) and not self.ctrl.moving():
            self.async_move = self.async_stop = False
            self.write_async(-1)

    def write_async(self, value: int) -> None:
        """The script's write_async_progress_register (op id, change count, running bit, progress)."""
        self.async_wr_count += 1
        if self.async_wr_count > 127:
            self.async_wr_count = 0
        if value == 0:
            self.async_op_id += 1
            if self.async_op_id > 127:
                self.async_op_id = 0
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.wout(2, reg)

    def _main(self) -> None:
        try:
            self.write_async(-1)  # reset_async_progress
            self.wout(0, 1)  # signal_ready
            executing = False
            keep_running = True
            while keep_running:
                cmd = self.rin(0)
                if cmd in _REALTIME_COMMANDS:
                    keep_running = self.process(cmd)
                    self.wout(0, 1)
                elif cmd == 0:
                    executing = False
                    self.wout(0, 1)
                else:
                    if not executing:
                        keep_running = self.process(cmd)
                    executing = True
                self.sync()
            self.ctrl.program_finished(self, None)
        except _ProgramKilled:
            pass
        except _ScriptError as e:
            self.ctrl.program_finished(self, str(e))
        except Exception as e:  # a bug in the emulation: stop the program, say why
            self.ctrl.program_finished(self, f"simulator error: {e!r}")

    def _stop_async_move(self) -> None:
        if self.async_move:
            self.async_move = False
            self.write_async(-1)

    def _wait_until_still(self) -> None:
        while self.ctrl.moving():
            self.sync()

    def _q(self, first: int = 0) -> F64:
        return np.array([self.fin(first + i) for i in range(6)])

    def _pose_out(self, pose: F64) -> None:
        for i in range(6):
            self.fout(i, pose[i])

    def process(self, cmd: int) -> bool:
        """One command; returns False for stop script (which ends the program)."""
        ctrl = self.ctrl
        name = COMMAND_NAMES.get(cmd, f"command {cmd}")
        ctrl._log(f"script command {cmd} ({name})")
        ctrl.command_counts[name] += 1
        delay = ctrl.faults.command_delay_s
        if delay > 0:  # a slow controller: the program acts late
            t_end = time.monotonic() + delay
            while time.monotonic() < t_end:
                self.sync()
        if name in ctrl.faults.refuse_commands:
            raise _ScriptError(f"{name}: refused by the controller (injected fault)")
        if cmd == 255:
            return False
        if cmd in (1, 2):
            if cmd == 1:
                q = self._q(0)
            else:
                q = ctrl.inverse_kinematics(self._q(0))
            v, a, asynchronous = self.fin(6), self.fin(7), self.rin(1)
            self._stop_async_move()
            ctrl.start_move(q, v, a)
            if asynchronous == 1:
                self.async_move = True
                self.write_async(0)  # the move thread's signal_async_operation_started
            else:
                self._wait_until_still()
        elif cmd in (3, 4):
            pose = self._q(0) if cmd == 3 else ctrl._pose(self._q(0))  # movel_fk: the pose of joints q
            v, a, asynchronous = self.fin(6), self.fin(7), self.rin(1)
            self._stop_async_move()
            if ctrl.moving():  # a new move interrupts the one under way: come to rest first
                ctrl.brake(4.0, reason="movel")
                self._wait_until_still()
            path = ctrl.plan_linear(pose, v, a, name)  # refuses (runtime error) before anything moves
            if path is not None:
                ctrl.start_linear_move(path, v, a)
            if asynchronous == 1:
                self.async_move = True
                self.write_async(0)
            else:
                self._wait_until_still()
        elif cmd in (33, 34):
            decel, asynchronous = self.fin(0), self.rin(1)
            stop_move = True
            if self.async_stop:
                stop_move = False
                self.async_stop = False
                self.write_async(-1)
            if stop_move:
                self._stop_async_move()
            ctrl.brake(decel, reason=name)
            if asynchronous == 1:
                self.async_stop = True
                self.write_async(0)
            else:
                self._wait_until_still()
        elif cmd == 31:
            ctrl.protective_stop("protective_stop() called by the control script")
        elif cmd == 35:
            reg = f"input_int_register_{self.io}"
            min_hz = self.fin(0)
            if min_hz > 0:
                with ctrl._lock:
                    ctrl._in_update_wall.setdefault(reg, time.monotonic())
                    ctrl._watchdog = (reg, min_hz)
        elif cmd == 29:
            ctrl.tcp_offset = self._q(0)
        elif cmd == 40:
            self._pose_out(ctrl.tcp_offset)
        elif cmd == 43:
            self._pose_out(ctrl._pose(ctrl.motion.state()[0]))
        elif cmd == 44:
            self._pose_out(ctrl._pose(self._q(0), self._q(6)))
        elif cmd == 58:
            self._pose_out(ctrl._pose(ctrl.motion.state()[0], np.zeros(6)))
        elif cmd == 47:
            self.wout(1, 0 if ctrl.moving() else 1)
        elif cmd == 26:
            self.fout(0, 1.0 / ctrl.config.frequency_hz)
        elif cmd in (30, 46):
            q = ctrl.inverse_kinematics(self._q(0), self._q(6) if cmd == 30 else None)
            for i in range(6):
                self.fout(i, q[i])
        elif cmd == 39:
            T = _pose_T(self._q(0)) @ _pose_T(self._q(6))
            self._pose_out(np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])]))
        elif cmd in _ACCEPTED_NOOPS:
            pass
        elif cmd in COMMAND_NAMES:
            raise _ScriptError(f"{name} is not emulated by the UR simulator (moveJ, moveL, stopJ/stopL, stopScript, "
                               "kinematics queries and setters are)")
        # an unknown code: the real script has no branch for it and just signals done
        if cmd not in _REALTIME_COMMANDS:
            self.wout(0, 2)  # signal_done_with_cmd
        return True


def _pose_T(p: F64) -> F64:
    return se3.make_T(se3.rotvec_to_R(p[3:]), p[:3])


def _install(motion: JointMotion, traj: Any, reason: str | None) -> None:
    """Put a trajectory (anything with sample(t) -> (q, qd) and end_time()) into the arm's
    JointMotion: JointMotion plans joint trapezoids only, a moveL brings its own joint path."""
    with motion._lock:
        motion._traj = traj
        motion.halted_reason = reason


class _Line:
    """A straight TCP line from T0 to T1 (4, 4): position linear, orientation slerped, both with
    the same fraction s in 0..1. d: the path parameter's length, the larger of the translation
    (m) and the rotation angle (rad), as URScript's movel paces the dominant one."""

    def __init__(self, T0: F64, T1: F64) -> None:
        self.p0, self.p1 = T0[:3, 3].copy(), T1[:3, 3].copy()
        self.R0 = T0[:3, :3].copy()
        self.w = se3.R_to_rotvec(self.R0.T @ T1[:3, :3])
        self.length_m = float(np.linalg.norm(self.p1 - self.p0))
        self.angle_rad = float(np.linalg.norm(self.w))
        self.d = max(self.length_m, self.angle_rad)

    def T(self, s: float) -> F64:
        return se3.make_T(self.R0 @ se3.rotvec_to_R(s * self.w), self.p0 + s * (self.p1 - self.p0))


class _TrapezoidProfile:
    """s(tau) from s0 to s1 on a trapezoid of the distance (s1 - s0) * d at v, a."""

    def __init__(self, s0: float, s1: float, d: float, v: float, a: float) -> None:
        self.s0, self.span = s0, s1 - s0
        self.tr = Trapezoid.plan(np.zeros(1), np.array([self.span * d]), 0.0, v, a)
        self.duration = self.tr.t_total

    def at(self, tau: float) -> tuple[float, float]:
        f, fd = self.tr.fraction(tau)
        return self.s0 + self.span * f, self.span * fd


class _BrakeProfile:
    """s(tau) under a constant deceleration dec (fraction/s^2) from s0 at sd0 (fraction/s)."""

    def __init__(self, s0: float, sd0: float, dec: float) -> None:
        self.s0, self.sd0, self.dec = s0, sd0, dec
        self.duration = sd0 / dec

    def at(self, tau: float) -> tuple[float, float]:
        tau = min(max(tau, 0.0), self.duration)
        return self.s0 + self.sd0 * tau - 0.5 * self.dec * tau**2, self.sd0 - self.dec * tau


class _LinearPath:
    """A moveL as the arm's joint trajectory: the joints q_grid (m, n) at the line fractions
    s_grid (m,) (IK at every control cycle of the planned profile), and a time profile s(t) from
    t0. Between grid points the joints are interpolated (the TCP then leaves the line by far less
    than a micrometre: grid points are one cycle, <= v/500 s, apart)."""

    def __init__(self, line: _Line, s_grid: F64, q_grid: F64, profile: Any, t0: float, target: F64) -> None:
        self.line, self.s_grid, self.q_grid, self.profile, self.t0, self.target = line, s_grid, q_grid, profile, t0, target

    def started(self, t0: float) -> "_LinearPath":
        return _LinearPath(self.line, self.s_grid, self.q_grid, self.profile, t0, self.target)

    def fraction(self, t: float) -> float:
        return self.profile.at(t - self.t0)[0]

    def q_at(self, s: float) -> tuple[F64, F64]:
        """(q, dq/ds) at line fraction s."""
        sg = self.s_grid
        k = int(np.clip(np.searchsorted(sg, s, side="right") - 1, 0, sg.size - 2))
        ds = sg[k + 1] - sg[k]
        dq = self.q_grid[k + 1] - self.q_grid[k]
        f = min(max((s - sg[k]) / ds, 0.0), 1.0)
        return self.q_grid[k] + f * dq, dq / ds

    def sample(self, t: float) -> tuple[F64, F64]:
        s, sd = self.profile.at(t - self.t0)
        q, dqds = self.q_at(s)
        return q, dqds * sd

    def end_time(self) -> float:
        return self.t0 + self.profile.duration

    def braking(self, t: float, decel: float) -> "_LinearPath":
        """This line from time t on, decelerating at decel (m/s^2, or rad/s^2 when the rotation
        paces the move) to rest; never beyond the line's end (then it brakes harder, to stop there)."""
        s, sd = self.profile.at(t - self.t0)
        dec = decel / self.line.d
        if sd <= 1e-12:
            return _LinearPath(self.line, self.s_grid, self.q_grid, _BrakeProfile(s, 0.0, 1.0), t, self.target)
        if s + sd * sd / (2.0 * dec) > 1.0:
            dec = sd * sd / (2.0 * max(1.0 - s, 1e-12))
        return _LinearPath(self.line, self.s_grid, self.q_grid, _BrakeProfile(s, sd, dec), t, self.target)




# ---------------------------------------------------------------------------------------- processes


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

    def __enter__(self) -> "URSimHandle":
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

        name = shared_state if isinstance(shared_state, str) else f"ursim_{host.replace('.', '_')}_{os.getpid()}_{time.monotonic_ns() % 10**9}"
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


if __name__ == "__main__":
    raise SystemExit(main())
