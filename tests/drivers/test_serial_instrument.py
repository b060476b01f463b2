"""The serial instrument driver against the pty simulator: real tty, real termios, real bytes."""

from __future__ import annotations

import os
import select
import threading
import time

import pytest

from drivers.errors import ConnectionLostError, DriverError, DriverTimeoutError
from drivers.protocols import Instrument
from drivers.registry import open_instrument
from drivers.serial_instrument import (
    InstrumentCommands,
    InstrumentReplyError,
    LabInstrument,
    SerialInstrument,
    open_lab_instrument,
    parse_address,
    parse_temperature_c,
)
from mocks.serial_instrument import IDN, start_serial_simulator


@pytest.fixture
def sim():
    s = start_serial_simulator(seed=7)
    yield s
    s.stop()


@pytest.fixture
def inst(sim):
    i = open_instrument(f"serial://{sim.port}?timeout=0.3")
    yield i
    i.close()


def test_address_parsing():
    port, url, o = parse_address("serial:///dev/pts/5?baudrate=9600&timeout=0.5&parity=e&write_terminator=crlf")
    assert (port, url) == ("/dev/pts/5", "/dev/pts/5")
    assert (o.baudrate, o.timeout, o.parity, o.write_terminator, o.bytesize, o.stopbits) == (9600, 0.5, "E", "\r\n", 8, 1)
    assert parse_address("serial://COM3")[0] == "COM3"
    assert parse_address("loop://")[1] == "loop://"
    with pytest.raises(DriverError, match="unknown option 'baud'"):
        parse_address("serial:///dev/ttyUSB0?baud=9600")
    with pytest.raises(DriverError, match="bad value 'fast'"):
        parse_address("serial:///dev/ttyUSB0?baudrate=fast")
    with pytest.raises(DriverError, match="names no port"):
        parse_address("serial://")


def test_identify_over_pty(sim, inst):
    assert isinstance(inst, SerialInstrument) and isinstance(inst, Instrument)
    assert inst.identify() == IDN
    assert sim.lines == [b"*IDN?\n"]


def test_bytes_on_the_wire_exact_terminators():
    """Read the master side of a bare pty: the driver writes the command and the terminator only."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        got = {}

        def reply_once(expect_len):
            buf = b""
            while len(buf) < expect_len:
                r, _, _ = select.select([master], [], [], 2.0)
                assert r, "driver wrote nothing"
                buf += os.read(master, 100)
            got["bytes"] = buf
            os.write(master, b"ACME,PSU,42,2.1\r\n")

        for term, wire in (("lf", b"*IDN?\n"), ("crlf", b"*IDN?\r\n"), ("cr", b"*IDN?\r")):
            t = threading.Thread(target=reply_once, args=(len(wire),))
            t.start()
            with SerialInstrument(f"serial://{path}?write_terminator={term}&timeout=1") as inst:
                assert inst.identify() == "ACME,PSU,42,2.1"  # CRLF reply: the CR is dropped
            t.join()
            assert got["bytes"] == wire
        # A blind send writes exactly one line.
        with SerialInstrument(f"serial://{path}") as inst:
            inst.send("LIGHT OFF")
            _r, _, _ = select.select([master], [], [], 2.0)
            assert os.read(master, 100) == b"LIGHT OFF\n"
            with pytest.raises(ValueError, match="one line"):
                inst.send("A\nB")
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(
    "fault, error, pattern",
    [
        ("no_reply", DriverTimeoutError, r"no reply to '\*IDN\?' within 0.3 s"),
        ("garbage", InstrumentReplyError, r"reply to '\*IDN\?' holds control characters; received b'\\x"),
        ("non_utf8", InstrumentReplyError, r"reply to '\*IDN\?' is not valid utf-8; received b'\\xff\\xfeCalStation"),
        ("no_terminator", InstrumentReplyError, r"no terminator b'\\n' within 0.3 s; received b'CalStation,LabIO-Sim"),
    ],
)
def test_faults_name_port_command_and_bytes(sim, inst, fault, error, pattern):
    assert inst.identify() == IDN
    sim.fail_next(fault)
    t0 = time.monotonic()
    with pytest.raises(error, match=pattern) as ei:
        inst.identify()
    assert sim.port in str(ei.value)
    assert time.monotonic() - t0 < 1.0
    if fault != "no_reply":
        assert not isinstance(ei.value, DriverTimeoutError)
    # The next exchange is clean again: stale bytes never pass for a reply.
    assert inst.identify() == IDN


def test_late_reply_is_not_taken_for_the_next(sim):
    """A reply that arrives after its timeout is discarded, not returned to the next command."""
    sim.reply_delay_s = 0.25
    lab = open_lab_instrument(f"serial://{sim.port}?timeout=0.1")
    try:
        with pytest.raises(DriverTimeoutError):
            lab.identify()
        time.sleep(0.3)  # the late *IDN? reply is now waiting in the tty
        sim.reply_delay_s = 0.0
        assert 20.0 < lab.temperature_c() < 25.0  # would fail to parse if it got the IDN line
    finally:
        lab.close()


def test_disconnect_raises_connection_lost(sim, inst):
    assert inst.identify() == IDN
    sim.disconnect()
    with pytest.raises(ConnectionLostError, match=rf"{sim.port}.*'\*IDN\?'"):
        inst.identify()
    # The pty is gone: reopening fails clearly, naming the port.
    with pytest.raises(ConnectionLostError, match=rf"instrument {sim.port}: the port could not be opened"):
        inst.identify()


def test_disconnect_mid_request(sim, inst):
    sim.fail_next("disconnect")
    with pytest.raises(ConnectionLostError, match=sim.port):
        inst.request("MEAS:TEMP?")


def test_missing_port():
    with pytest.raises(ConnectionLostError, match="/dev/does-not-exist"):
        open_instrument("serial:///dev/does-not-exist").identify()


def test_baud_mismatch_is_a_framing_error(sim):
    with SerialInstrument(f"serial://{sim.port}?baudrate=9600&timeout=0.3") as inst:
        with pytest.raises(InstrumentReplyError, match=r"received b'\\x"):
            inst.identify()
    with SerialInstrument(f"serial://{sim.port}?baudrate=115200&timeout=0.3") as inst:
        assert inst.identify() == IDN


def test_lab_instrument_commands(sim):
    lab = open_lab_instrument(f"serial://{sim.port}?timeout=0.3")
    try:
        assert lab.identify() == IDN
        lab.lights(True, level=0.25)
        assert sim.state.light_on and sim.state.level == 0.25
        lab.trigger()
        lab.trigger()
        assert len(sim.state.triggers) == 2
        lab.lights(False)
        assert not sim.state.light_on
        assert sim.lines[1:] == [b"LIGHT:LEVEL 0.250\n", b"LIGHT ON\n", b"TRIG\n", b"TRIG\n", b"LIGHT OFF\n"]
        with pytest.raises(ValueError):
            lab.lights(True, level=1.5)
        # A refusal names the port and the command.
        with pytest.raises(DriverError, match=rf"{sim.port} refused 'LIGHT:LEVEL 0.5x': .*ERR bad level"):
            LabInstrument(lab.instrument, InstrumentCommands(light_level="LIGHT:LEVEL {level:.1f}x")).lights(True, 0.5)
    finally:
        lab.close()


def test_temperature_parsed_and_drifting(sim):
    lab = open_lab_instrument(f"serial://{sim.port}?timeout=0.3")
    try:
        temps = [lab.temperature_c() for _ in range(5)]
    finally:
        lab.close()
    assert all(isinstance(t, float) for t in temps)
    assert all(abs(t - 22.5) < 0.1 for t in temps)  # slow drift around the start value
    assert len(set(temps)) > 1
    # The reply strings themselves are what was parsed.
    assert sim.lines == [b"MEAS:TEMP?\n"] * 5


def test_temperature_seeded():
    runs = []
    for _ in range(2):
        s = start_serial_simulator(seed=3, drift_c_per_s=0.0)
        lab = open_lab_instrument(f"serial://{s.port}")
        runs.append([lab.temperature_c() for _ in range(3)])
        lab.close()
        s.stop()
    assert runs[0] == runs[1]


@pytest.mark.parametrize(
    "reply, value",
    [("23.41 C", 23.41), ("+2.341E+01", 23.41), ("296.56 K", 23.41), ("74.138F", 23.41), ("23.41°C", 23.41), ("-5 CEL", -5.0)],
)
def test_parse_temperature(reply, value):
    assert parse_temperature_c(reply) == pytest.approx(value, abs=1e-3)


@pytest.mark.parametrize("reply", ["", "hot", "23.4 bananas", "1,2", "-300 C"])
def test_parse_temperature_rejects(reply):
    with pytest.raises(ValueError):
        parse_temperature_c(reply)


def test_unparsable_temperature_reply_names_bytes(sim, inst):
    lab = LabInstrument(inst, InstrumentCommands(temperature="*IDN?"))  # a reply that is no number
    with pytest.raises(InstrumentReplyError, match=rf"{sim.port}: reply to '\*IDN\?' is not a temperature; received 'CalStation"):
        lab.temperature_c()


class _CaptureFailed(RuntimeError):
    pass


def test_lights_off_after_capture_even_on_error(sim):
    lab = open_lab_instrument(f"serial://{sim.port}?timeout=0.3")
    try:
        with lab.lit_for_capture(level=0.8):
            assert sim.state.light_on and sim.state.level == 0.8
        assert not sim.state.light_on
        with pytest.raises(_CaptureFailed):
            with lab.lit_for_capture():
                assert sim.state.light_on
                raise _CaptureFailed("camera timed out")
        assert not sim.state.light_on
        assert [on for _, on, _ in sim.state.light_log] == [False, True, False, True, False]
    finally:
        lab.close()


def test_capture_error_kept_when_lights_off_also_fails(sim):
    lab = open_lab_instrument(f"serial://{sim.port}?timeout=0.2")
    try:
        with pytest.raises(_CaptureFailed) as ei:
            with lab.lit_for_capture():
                sim.fail_next("no_reply")  # the LIGHT OFF goes unanswered
                raise _CaptureFailed("camera timed out")
        assert any("switch the lights off" in n and "LIGHT OFF" in n for n in ei.value.__notes__)
    finally:
        lab.close()


def test_loop_url():
    inst = open_instrument("loop://?timeout=0.2")
    try:
        assert inst.request("HELLO") == "HELLO"  # pyserial's loopback echoes the command line
    finally:
        inst.close()


def test_station_sim_serial_command():
    """`station sim serial` prints an address the driver can use, and stops cleanly on Ctrl-C."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", "from station.cli import main; main()", "sim", "serial", "--seed", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        address = None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and address is None:
            line = proc.stdout.readline()
            if line.startswith("address: "):
                address = line.split(": ", 1)[1].strip()
        assert address and address.startswith("serial:///dev/")
        lab = open_lab_instrument(address)
        try:
            assert lab.identify() == IDN
            with lab.lit_for_capture(level=0.5):
                lab.trigger()
            assert 20.0 < lab.temperature_c() < 25.0
        finally:
            lab.close()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
