"""The RTDE protocol (v1 and v2) as the controller speaks it: framing, recipes, text messages,
data packages, and one client's session (setup, then inputs in and data packages out without
ever blocking the controller cycle)."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from mocks.ur_controller.config import CONTROLLER_VERSION
from mocks.ur_controller.net import hard_close

if TYPE_CHECKING:
    from mocks.ur_controller.controller import URController


class PackageType(IntEnum):
    """RTDE package types: the ASCII letter of each request (the reply carries the same type)."""

    REQUEST_PROTOCOL_VERSION = ord("V")
    GET_URCONTROL_VERSION = ord("v")
    TEXT_MESSAGE = ord("M")
    DATA_PACKAGE = ord("U")
    CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
    CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
    CONTROL_PACKAGE_START = ord("S")
    CONTROL_PACKAGE_PAUSE = ord("P")


HEADER = struct.Struct(">HB")
MAX_FREQUENCY_HZ = 500.0
MAX_PENDING_BYTES = 1 << 20  # unread output beyond this: the controller hangs up

# ---------------------------------------------------------------------------------------- RTDE types

TYPE_FMT = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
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
    return struct.Struct(">" + ("B" if with_id else "") + "".join(TYPE_FMT[t] for t in types))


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


@dataclass
class _OutputRecipe:
    rid: int
    names: list[str]
    types: list[str]
    fmt: struct.Struct
    every: int  # send on every this many controller cycles (500 Hz / the recipe's frequency)
    next_cycle: int = 0


class RtdeSession:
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
                hard_close(self.conn)

    def on_cycle(self, snap: dict[str, Any], wall: float, cycle: int) -> None:
        if self.started and not self.closed:
            for rec in self.outputs:
                if cycle >= rec.next_cycle:  # by cycle count: timestamps exactly `every` periods apart
                    rec.next_cycle = cycle + rec.every
                    payload = rec.fmt.pack(rec.rid, *_flatten(snap, rec.names))
                    with self._lock:
                        self._queue.append((wall + self.ctrl.faults.package_delay_s, frame(PackageType.DATA_PACKAGE, payload)))
        self.flush(wall)

    def text(self, message: str, level: int = 1) -> None:
        if self.protocol_version >= 2:
            self.send(PackageType.TEXT_MESSAGE, text_message(message, "RTDE", level))
        else:
            self.send(PackageType.TEXT_MESSAGE, bytes([level]) + message.encode())

    def handle(self, kind: int, payload: bytes) -> None:
        """One package from the client: its type's handler from _HANDLERS (an unknown type is
        answered with a text message)."""
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.text(f"unknown RTDE package type {kind}")
            return
        handler(self, kind, payload)

    # -- one handler per package type: (the session, the type, its payload); replies carry the type
    def _protocol_version(self, kind: int, payload: bytes) -> None:
        (version,) = struct.unpack_from(">H", payload)
        ok = version in (1, 2)
        if ok:
            self.protocol_version = version
        self.send(kind, bytes([1 if ok else 0]))

    def _urcontrol_version(self, kind: int, payload: bytes) -> None:
        self.send(kind, struct.pack(">IIII", *CONTROLLER_VERSION))

    def _client_text(self, kind: int, payload: bytes) -> None:
        if self.protocol_version >= 2 and payload:
            n = payload[0]
            self.ctrl._log(f"RTDE text from client: {payload[1:1 + n].decode(errors='replace')}")
        else:
            self.ctrl._log(f"RTDE text from client: {payload[1:].decode(errors='replace')}")

    def _setup_outputs(self, kind: int, payload: bytes) -> None:
        ctrl = self.ctrl
        if self.protocol_version >= 2:
            (freq,) = struct.unpack_from(">d", payload)
            names_raw = payload[8:]
        else:
            freq, names_raw = MAX_FREQUENCY_HZ, payload
        names = [n for n in names_raw.decode(errors="replace").split(",") if n]
        types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
        valid = bool(names) and all(t in TYPE_FMT for t in types) and 0 < freq <= MAX_FREQUENCY_HZ
        rid = 0
        if valid:
            rid = self._next_output_id
            self._next_output_id += 1
            every = max(1, round(ctrl.config.frequency_hz / freq))
            self.outputs.append(_OutputRecipe(rid, names, types, recipe_struct(types), every))
        ctrl._log(f"RTDE output recipe {rid} at {freq:g} Hz: {len(names)} fields"
                  + ("" if valid else f" (invalid: {[n for n, t in zip(names, types, strict=True) if t not in TYPE_FMT]})"))
        body = ",".join(types).encode()
        self.send(kind, (bytes([rid]) + body) if self.protocol_version >= 2 else body)

    def _setup_inputs(self, kind: int, payload: bytes) -> None:
        ctrl = self.ctrl
        names = [n for n in payload.decode(errors="replace").split(",") if n]
        types = ctrl.claim_inputs(self, names)
        ctrl._log(f"RTDE input recipe: {len(names)} fields" + (f" ({sorted(set(t for t in types if t not in TYPE_FMT))})"
                                                               if not all(t in TYPE_FMT for t in types) else ""))
        rid = 0
        if names and all(t in TYPE_FMT for t in types):
            rid = self._next_input_id
            self._next_input_id += 1
            self.inputs[rid] = (names, recipe_struct(types, with_id=False))
        self.send(kind, bytes([rid]) + ",".join(types).encode())

    def _control_start(self, kind: int, payload: bytes) -> None:
        ok = bool(self.outputs) or bool(self.inputs)
        self.ctrl._log(f"RTDE start: {'ok' if ok else 'refused'}")
        if ok:
            for rec in self.outputs:
                rec.next_cycle = 0  # from the next cycle on
            self.started = True
        self.send(kind, bytes([1 if ok else 0]))

    def _control_pause(self, kind: int, payload: bytes) -> None:
        self.started = False
        self.send(kind, bytes([1]))

    def _data(self, kind: int, payload: bytes) -> None:
        rid = payload[0] if payload else 0
        inp = self.inputs.get(rid)
        if inp is None:
            self.text(f"data package for unknown input recipe {rid}")
            return
        names, fmt = inp
        if len(payload) - 1 != fmt.size:
            self.text(f"input recipe {rid}: {len(payload) - 1} bytes, expected {fmt.size}")
            return
        self.ctrl.apply_inputs(names, list(fmt.unpack_from(payload, 1)))


# RTDE package type -> its RtdeSession handler.
_HANDLERS: dict[int, Callable[[RtdeSession, int, bytes], None]] = {
    PackageType.REQUEST_PROTOCOL_VERSION: RtdeSession._protocol_version,
    PackageType.GET_URCONTROL_VERSION: RtdeSession._urcontrol_version,
    PackageType.TEXT_MESSAGE: RtdeSession._client_text,
    PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS: RtdeSession._setup_outputs,
    PackageType.CONTROL_PACKAGE_SETUP_INPUTS: RtdeSession._setup_inputs,
    PackageType.CONTROL_PACKAGE_START: RtdeSession._control_start,
    PackageType.CONTROL_PACKAGE_PAUSE: RtdeSession._control_pause,
    PackageType.DATA_PACKAGE: RtdeSession._data,
}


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
