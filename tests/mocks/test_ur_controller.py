"""mocks/ur_controller.py at the byte level: raw sockets, no ur_rtde.

RTDE frames (split headers, several frames per write, exact reply bytes, data rate and layout),
input recipes and IN_USE, the dashboard's reply lines, the control-script handshake driven
through RTDE input registers, the shared true-joint state, and the process lifecycle.
"""

from __future__ import annotations

import random
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from mocks.shared_state import FLAG_POWERED, FLAG_PROGRAM_RUNNING, SharedJointState
from mocks.ur_controller import (
    CONTROLLER_VERSION,
    DASHBOARD_PORT,
    RTDE_PORT,
    SCRIPT_PORT,
    FrameBuffer,
    frame,
    ports_free,
    start_ur_simulator,
)
from mocks.ur_controller.rtde import text_message

TIME_SCALE = 2.0
_rng = random.SystemRandom()


def _start(**kw):
    kw.setdefault("time_scale", TIME_SCALE)
    for _ in range(30):
        host = f"127.0.0.{_rng.randint(60, 250)}"
        if ports_free(host):
            try:
                return start_ur_simulator(host, **kw)
            except RuntimeError:
                continue
    raise RuntimeError("no free 127.0.0.x address")


@pytest.fixture(scope="module")
def sim():
    h = _start(shared_state=True)
    yield h
    h.stop()


class Rtde:
    """A minimal raw RTDE client that reassembles frames itself."""

    def __init__(self, host: str) -> None:
        self.s = socket.create_connection((host, RTDE_PORT), timeout=2.0)
        self.s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.fb = FrameBuffer()
        self.frames: list[tuple[int, bytes]] = []

    def recv_frame(self) -> tuple[int, bytes]:
        while not self.frames:
            data = self.s.recv(4096)
            assert data, "simulator closed the connection"
            self.frames += self.fb.feed(data)
        return self.frames.pop(0)

    def request(self, kind: int, payload: bytes = b"") -> tuple[int, bytes]:
        self.s.sendall(frame(kind, payload))
        return self.recv_frame()

    def close(self) -> None:
        self.s.close()


def test_frame_buffer_partial_and_multiple():
    fb = FrameBuffer()
    a, b = frame(ord("V"), b"\x00\x02"), frame(ord("S"))
    stream = a + b + a
    out = []
    for i in range(len(stream)):  # one byte at a time
        out += fb.feed(stream[i:i + 1])
    assert out == [(86, b"\x00\x02"), (83, b""), (86, b"\x00\x02")]
    assert fb.feed(a + b) == [(86, b"\x00\x02"), (83, b"")]  # several per read
    with pytest.raises(ValueError):
        FrameBuffer().feed(b"\x00\x01V")


def test_split_header_and_exact_reply_bytes(sim):
    s = socket.create_connection((sim.host, RTDE_PORT), timeout=2.0)
    try:
        req = frame(ord("V"), struct.pack(">H", 2))
        assert req == b"\x00\x05V\x00\x02"
        s.sendall(req[:1])  # the header split over two writes
        time.sleep(0.05)
        s.sendall(req[1:] + frame(ord("v")))  # ...and a second request in the same write
        got = b""
        want = 4 + 3 + 16
        while len(got) < want:
            got += s.recv(64)
        assert got[:4] == b"\x00\x04V\x01"  # version 2 accepted
        assert got[4:] == b"\x00\x13v" + struct.pack(">IIII", *CONTROLLER_VERSION)
    finally:
        s.close()


def test_output_recipe_types_not_found_and_data_packages(sim):
    c = Rtde(sim.host)
    try:
        assert c.request(ord("V"), struct.pack(">H", 2)) == (86, b"\x01")
        kind, body = c.request(ord("O"), struct.pack(">d", 100.0) + b"timestamp,no_such_field,actual_q")
        assert kind == ord("O") and body == b"\x00DOUBLE,NOT_FOUND,VECTOR6D"  # recipe 0: invalid
        names = b"timestamp,actual_q,actual_TCP_pose,robot_mode,safety_status_bits,runtime_state,output_int_register_2"
        kind, body = c.request(ord("O"), struct.pack(">d", 100.0) + names)
        assert body == b"\x01DOUBLE,VECTOR6D,VECTOR6D,INT32,UINT32,UINT32,INT32"
        assert c.request(ord("S")) == (83, b"\x01")
        t0 = time.monotonic()
        pkgs = []
        while time.monotonic() - t0 < 0.5:
            pkgs.append(c.recv_frame())
        fmt = struct.Struct(">B d 6d 6d i I I i")
        assert all(k == ord("U") and len(p) == fmt.size for k, p in pkgs)
        rows = [fmt.unpack(p) for _, p in pkgs]
        assert all(r[0] == 1 for r in rows)
        assert 40 <= len(rows) <= 60  # 100 Hz
        ts = np.array([r[1] for r in rows])
        dt = np.diff(ts)  # controller clock, scaled: 5 cycles of 2 ms apart, exactly (a cycle count)
        assert np.max(np.abs(dt - 0.01 * TIME_SCALE)) < 1e-9
        q = np.array(rows[-1][2:8])
        truth = np.asarray(sim.control.status()["q"])
        assert np.max(np.abs(q - truth)) < 1e-4  # encoder noise only
        assert rows[-1][14] == 7 and rows[-1][15] == 1  # RUNNING, safety bit 0 (normal)
        c.s.sendall(frame(ord("P")))
        while (k := c.recv_frame()) [0] != ord("P"):  # data already under way comes first
            assert k[0] == ord("U")
        assert k == (ord("P"), b"\x01")  # pause is always accepted
    finally:
        c.close()


def test_input_recipes_in_use_and_register_writes(sim):
    a, b = Rtde(sim.host), Rtde(sim.host)
    try:
        for c in (a, b):
            c.request(ord("V"), struct.pack(">H", 2))
        kind, body = a.request(ord("I"), b"input_int_register_20,input_double_register_20")
        assert (kind, body) == (ord("I"), b"\x01INT32,DOUBLE")
        kind, body = b.request(ord("I"), b"input_int_register_20,input_int_register_21")
        assert body == b"\x00IN_USE,INT32"  # another client holds register 20
        assert b.request(ord("I"), b"input_int_register_21,nope")[1] == b"\x00INT32,NOT_FOUND"
        a.request(ord("O"), struct.pack(">d", 50.0) + b"input_int_register_20,input_double_register_20")
        a.request(ord("S"))
        a.s.sendall(frame(ord("U"), struct.pack(">Bid", 1, -7, 2.5)))
        deadline = time.monotonic() + 1.0
        while True:
            k, p = a.recv_frame()
            if k == ord("U") and struct.unpack(">Bid", p)[1:] == (-7, 2.5):
                break
            assert time.monotonic() < deadline, "input register write not reflected"
    finally:
        a.close()
        b.close()
    # a closed client's registers are free again, once the controller has seen the close (its
    # session thread notices the EOF asynchronously, so allow it a moment on a loaded machine)
    deadline = time.monotonic() + 3.0
    while True:
        c = Rtde(sim.host)
        try:
            c.request(ord("V"), struct.pack(">H", 2))
            body = c.request(ord("I"), b"input_int_register_20")[1]
        finally:
            c.close()
        if body == b"\x01INT32" or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert body == b"\x01INT32"


def test_refusals_are_text_messages_verbatim(sim):
    """What the controller answers to packages it cannot take, byte for byte (v2: a text message
    from "RTDE" at level 1; v1: the level byte, then the text)."""
    c = Rtde(sim.host)
    try:
        assert c.request(ord("V"), struct.pack(">H", 3)) == (86, b"\x00")  # v3 refused: still v1
        assert c.request(ord("Z"), b"x") == (ord("M"), b"\x01unknown RTDE package type 90")
        assert c.request(ord("V"), struct.pack(">H", 2)) == (86, b"\x01")
        assert c.request(ord("S")) == (ord("S"), b"\x00")  # no recipe yet: start refused
        assert c.request(ord("U"), b"\x05") == (ord("M"), text_message("data package for unknown input recipe 5", "RTDE", 1))
        assert c.request(ord("I"), b"input_int_register_23") == (ord("I"), b"\x01INT32")
        assert c.request(ord("U"), b"\x01\x00\x00") == (ord("M"), text_message("input recipe 1: 2 bytes, expected 4", "RTDE", 1))
        assert c.request(ord("O"), struct.pack(">d", 501.0) + b"timestamp") == (ord("O"), b"\x00DOUBLE")  # > 500 Hz
        assert c.request(ord("P")) == (ord("P"), b"\x01")
    finally:
        c.close()


def _dashboard(host: str, lines: list[str]) -> tuple[str, list[str]]:
    with socket.create_connection((host, DASHBOARD_PORT), timeout=2.0) as s:
        f = s.makefile("rwb")
        welcome = f.readline().decode().rstrip("\n")
        out = []
        for line in lines:
            f.write((line + "\n").encode())
            f.flush()
            out.append(f.readline().decode().rstrip("\n"))
        return welcome, out


def test_dashboard_replies(sim):
    welcome, out = _dashboard(sim.host, ["PolyscopeVersion", "robotmode", "safetystatus", "is in remote control",
                                         "get serial number", "programState", "unlock protective stop",
                                         "close safety popup", "load nothing.txt", "frobnicate"])
    assert welcome == "Connected: Universal Robots Dashboard Server"
    v = ".".join(str(x) for x in CONTROLLER_VERSION)
    assert out[0].startswith(f"URSoftware {v} (")
    assert out[1:6] == ["Robotmode: RUNNING", "Safetystatus: NORMAL", "true", out[4], out[5]]
    assert out[4].isdigit() and out[4].startswith("20")
    assert out[5].split(" ")[0] in ("STOPPED", "PLAYING", "PAUSED")
    assert out[6:] == ["Protective stop releasing", "closing safety popup", "File not found: nothing.txt",
                       "could not understand: 'frobnicate'"]


CONTROL_PROGRAM = (
    "def rtde_control():\n"
    "    global reg_offset_float = # float register offset\n"
    "24    global reg_offset_int = # int register offset\n"
    "24    textmsg(\"RTDE Control Script Loaded\")\n"
    "    while True:\n"
    "        sync()\n"
    "    end\n"
    "end\n"
)


def test_control_script_handshake_over_raw_registers():
    """Upload a control program (upper register range) and drive moveJ through the registers."""
    sim = _start()
    c = Rtde(sim.host)
    try:
        with socket.create_connection((sim.host, SCRIPT_PORT), timeout=2.0) as s:
            s.sendall(CONTROL_PROGRAM.encode()[:50])  # the program arrives in pieces
            time.sleep(0.05)
            s.sendall(CONTROL_PROGRAM.encode()[50:])
            deadline = time.monotonic() + 2.0
            while sim.control.status()["runtime_state"] != "PLAYING":
                assert time.monotonic() < deadline, sim.control.status()["last_error"]
                time.sleep(0.01)
        wait_for = _register_session(c, b"output_int_register_24,output_int_register_26,actual_q", ">B i i 6d", timeout_s=3.0)

        row = wait_for(lambda r: r[1] == 1)  # ready
        assert not (row[2] & 0x8000)  # no async operation
        q0 = np.array(row[3:9])
        target = q0 + np.array([0.3, 0, 0, 0, 0, 0])
        c.s.sendall(frame(ord("U"), struct.pack(">Bi8di", 1, 1, *target, 1.0, 2.0, 1)))  # movej, async
        row = wait_for(lambda r: r[1] == 2)  # done with the command
        assert row[2] & 0x8000 and (row[2] >> 24) & 0x7F == 1  # async op 1 running
        c.s.sendall(frame(ord("U"), struct.pack(">Bi8di", 1, 0, *target, 1.0, 2.0, 1)))  # clear -> ready
        wait_for(lambda r: r[1] == 1)
        row = wait_for(lambda r: not (r[2] & 0x8000))  # the move finished
        assert np.max(np.abs(np.array(row[3:9]) - target)) < 1e-4
        st = sim.control.status()
        assert st["command_counts"] == {"movej": 1}
        assert np.max(np.abs(np.asarray(st["q"]) - target)) < 1e-12
        # stop script (255): the program ends
        c.s.sendall(frame(ord("U"), struct.pack(">Bi8di", 1, 255, *target, 1.0, 2.0, 0)))
        deadline = time.monotonic() + 2.0
        while sim.control.status()["runtime_state"] != "STOPPED":
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        c.close()
        sim.stop()


def test_shared_state_publishes_the_true_joints(sim):
    shm = SharedJointState.attach(sim.shared_state.name)
    try:
        a = shm.sample()
        time.sleep(0.05)
        b = shm.sample()
        assert b.seq > a.seq and b.t_sim > a.t_sim
        assert b.flags & FLAG_POWERED and not b.flags & FLAG_PROGRAM_RUNNING
        q_truth = np.asarray(sim.control.status()["q"])
        assert np.array_equal(b.q, q_truth)  # the truth, no encoder noise
    finally:
        shm.close()


def test_shared_state_across_processes():
    name = f"sjs_test_{_rng.randint(0, 10**9)}"
    with SharedJointState.create(name, 6, np.arange(6.0)) as owner:
        owner.write(np.linspace(0.1, 0.6, 6), np.full(6, 0.5), 12.5, FLAG_POWERED)
        code = (f"from mocks.shared_state import SharedJointState as S; s = S.attach({name!r}); x = s.sample(); "
                "print(x.q.tolist(), x.qd.tolist(), x.t_sim, x.flags); s.close()")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == f"{np.linspace(0.1, 0.6, 6).tolist()} {[0.5] * 6} 12.5 {FLAG_POWERED}"
        # the attaching process exiting did not remove the block
        assert SharedJointState.attach(name).read()[1][0] == 0.5
    with pytest.raises(FileNotFoundError):
        SharedJointState.attach(name)


def test_simulator_process_lifecycle():
    h = _start()
    host, pid = h.host, h.pid
    assert h.alive() and not ports_free(host)
    with pytest.raises(RuntimeError, match=host):  # the ports are taken: a second one refuses to start
        start_ur_simulator(host)
    h.stop()
    assert not h.alive() and h.process.returncode == 0
    assert ports_free(host)
    with pytest.raises(ProcessLookupError):
        import os

        os.kill(pid, 0)


def _register_session(c, outputs: bytes, row_format: str, timeout_s: float):
    """Protocol v2, an output recipe of ``outputs`` at 500 Hz, the control program's input
    registers, start; returns wait_for(pred): the first data row (unpacked by row_format) for
    which pred holds, failing after timeout_s."""
    c.request(ord("V"), struct.pack(">H", 2))
    c.request(ord("O"), struct.pack(">d", 500.0) + outputs)
    regs = ",".join(["input_int_register_24"] + [f"input_double_register_{24 + i}" for i in range(8)]
                    + ["input_int_register_25"]).encode()
    assert c.request(ord("I"), regs)[1].startswith(b"\x01")
    c.request(ord("S"))
    fmt = struct.Struct(row_format)

    def wait_for(pred):
        deadline = time.monotonic() + timeout_s
        while True:
            k, p = c.recv_frame()
            if k == ord("U"):
                row = fmt.unpack(p)
                if pred(row):
                    return row
            assert time.monotonic() < deadline

    return wait_for


def _start_control_program(sim) -> None:
    with socket.create_connection((sim.host, SCRIPT_PORT), timeout=2.0) as s:
        s.sendall(CONTROL_PROGRAM.encode())
    deadline = time.monotonic() + 2.0
    while sim.control.status()["runtime_state"] != "PLAYING":
        assert time.monotonic() < deadline, sim.control.status()["last_error"]
        time.sleep(0.01)


def test_movel_command_code_over_raw_registers():
    """moveL (3) with ur_rtde's layout (pose in doubles 0-5, speed 6, acceleration 7, async in
    int 1), then an async moveL cut short by stopJ (34); TCP pose read from actual_TCP_pose."""
    from calib import se3

    sim = _start()
    c = Rtde(sim.host)
    try:
        _start_control_program(sim)
        wait_for = _register_session(c, b"output_int_register_24,output_int_register_26,actual_TCP_pose,actual_qd",
                                     ">B i i 6d 6d", timeout_s=5.0)

        def send(cmd, vals, asynchronous):
            c.s.sendall(frame(ord("U"), struct.pack(">Bi8di", 1, cmd, *vals, asynchronous)))

        row = wait_for(lambda r: r[1] == 1)
        p0 = np.array(row[3:9])
        p1 = p0 + np.array([0.05, 0.04, -0.03, 0.0, 0.0, 0.0])
        send(3, [*p1, 0.2, 1.0], 0)  # movel, synchronous: done once the arm is there
        row = wait_for(lambda r: r[1] == 2)
        assert np.max(np.abs(np.array(row[3:9])[:3] - p1[:3])) < 1e-4
        R_err = se3.rotvec_to_R(np.array(row[6:9])).T @ se3.rotvec_to_R(p1[3:])
        assert se3.rotation_angle(R_err) < 1e-3
        assert max(abs(x) for x in row[9:15]) == 0.0  # at rest
        send(0, [*p1, 0.2, 1.0], 0)
        wait_for(lambda r: r[1] == 1)
        # async movel back, then stopj mid-way
        send(3, [*p0, 0.1, 1.0], 1)
        row = wait_for(lambda r: r[1] == 2)
        assert row[2] & 0x8000  # async operation running
        op = (row[2] >> 24) & 0x7F
        send(0, [*p0, 0.1, 1.0], 0)
        wait_for(lambda r: r[1] == 1)
        L = np.linalg.norm(p1[:3] - p0[:3])
        row = wait_for(lambda r: np.linalg.norm(np.array(r[3:6]) - p1[:3]) > 0.3 * L)
        assert row[2] & 0x8000 and (row[2] >> 24) & 0x7F == op  # progress: still running, same op
        send(34, [2.0, 0, 0, 0, 0, 0, 0, 0], 0)  # stopj, deceleration in double 0
        row = wait_for(lambda r: r[1] == 2)
        row = wait_for(lambda r: not (r[2] & 0x8000))  # the async move is over
        st = sim.control.status()
        assert not st["moving"]
        s = np.linalg.norm(np.array(row[3:6]) - p1[:3]) / L
        assert 0.3 < s < 0.95  # stopped short of p0
        assert st["command_counts"] == {"movel": 2, "stopj": 1}
    finally:
        c.close()
        sim.stop()


def test_script_queries_and_an_unemulated_command_over_raw_registers():
    """is_steady (47) answers in int register 1, get_tcp_offset (40) in doubles 0-5 what set_tcp
    (29) set, each then "done"; a command the emulation lacks (set_std_digital_out, 13) stops the program with its
    name in the runtime error, verbatim."""
    sim = _start()
    c = Rtde(sim.host)
    try:
        _start_control_program(sim)
        outs = ",".join(["output_int_register_24", "output_int_register_25"]
                        + [f"output_double_register_{24 + i}" for i in range(6)]).encode()
        wait_for = _register_session(c, outs, ">B i i 6d", timeout_s=3.0)

        def send(cmd, vals=(0.0,) * 6):
            c.s.sendall(frame(ord("U"), struct.pack(">Bi8di", 1, cmd, *vals, 0.0, 0.0, 0)))

        wait_for(lambda r: r[1] == 1)
        send(47)  # is_steady
        assert wait_for(lambda r: r[1] == 2)[2] == 1  # at rest
        send(0)
        wait_for(lambda r: r[1] == 1)
        send(29, (0.0, 0.01, 0.15, 0.0, 0.0, 0.5))  # set_tcp
        wait_for(lambda r: r[1] == 2)
        send(0)
        wait_for(lambda r: r[1] == 1)
        send(40)  # get_tcp_offset
        row = wait_for(lambda r: r[1] == 2)
        assert row[3:9] == (0.0, 0.01, 0.15, 0.0, 0.0, 0.5)
        send(0)
        wait_for(lambda r: r[1] == 1)
        send(13)  # set_std_digital_out
        deadline = time.monotonic() + 2.0
        while sim.control.status()["runtime_state"] != "STOPPED":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert sim.control.status()["last_error"] == (
            "runtime error in rtde_control: set_std_digital_out is not emulated by the UR simulator (moveJ, moveL, "
            "stopJ/stopL, stopScript, kinematics queries and setters are)")
        assert sim.control.status()["command_counts"] == {"is_steady": 1, "set_tcp": 1, "get_tcp_offset": 1,
                                                        "set_std_digital_out": 1}
    finally:
        c.close()
        sim.stop()
