"""A simulated LabIO instrument (lighting, camera trigger, temperature) on a pseudo-terminal.

The driver opens the real slave tty (``/dev/pts/N``) with a real ``serial.Serial``; this thread
reads and answers on the master side. Like a real serial line, a driver whose line settings do
not match the simulator's (baud, 8N1) gets garbled bytes back instead of replies.

Commands (one per line, LF or CRLF): ``*IDN?``, ``LIGHT ON``, ``LIGHT OFF``, ``LIGHT?``,
``LIGHT:LEVEL <0..1>``, ``TRIG``, ``MEAS:TEMP?`` (``"23.412 C"``, a slow seeded drift). Settings
reply ``OK``, bad ones ``ERR <why>``.

Faults for tests: ``fail_next("garbage" | "non_utf8" | "no_reply" | "no_terminator" |
"disconnect")`` spoils the next reply; ``disconnect()`` closes the master now, as an unplugged
USB adapter would.

    sim = start_serial_simulator(seed=1); addr = f"serial://{sim.port}"; ...; sim.stop()
    python -m mocks.serial_instrument          # serve_forever: prints the pty path
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

FAULTS = ("garbage", "non_utf8", "no_reply", "no_terminator", "disconnect")
IDN = "CalStation,LabIO-Sim,SN0001,1.0"


@dataclass
class InstrumentState:
    """What the simulated instrument is doing; read it from tests (under ``sim.lock``)."""

    light_on: bool = False
    level: float = 1.0
    triggers: list[float] = field(default_factory=list)  # monotonic times of TRIG commands
    light_log: list[tuple[float, bool, float]] = field(default_factory=list)  # (t, on, level)
    temperature_c: float = 22.5


class SerialSimulator:
    """The instrument on a pty. ``port`` is the slave path the driver opens.

    baudrate, bytesize, parity ("N", "E", "O"), stopbits (1, 2): the line settings the
    instrument expects. seed: the temperature drift's random stream. drift_c_per_s: mean drift.
    reply_delay_s: processing time before each reply. terminator: the reply line end.
    """

    def __init__(
        self,
        baudrate: int = 115200,
        bytesize: int = 8,
        parity: str = "N",
        stopbits: int = 1,
        seed: int = 0,
        drift_c_per_s: float = 0.002,
        reply_delay_s: float = 0.0,
        terminator: bytes = b"\n",
        idn: str = IDN,
    ) -> None:
        self.baudrate, self.bytesize, self.parity, self.stopbits = baudrate, bytesize, parity, stopbits
        self.drift_c_per_s = drift_c_per_s
        self.reply_delay_s = reply_delay_s
        self.terminator = terminator
        self.idn = idn
        self.state = InstrumentState()
        self.lock = threading.Lock()
        self.rx = bytearray()  # every byte the driver wrote, as read on the master side
        self.lines: list[bytes] = []  # each received line with its terminator bytes
        self._faults: list[str] = []
        self._rng = np.random.default_rng(seed)
        self._t_last = time.monotonic()
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        # Raw from the start: no echo, no CR/LF translation, before any driver configures it.
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        speed = _speed_const(baudrate)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._run, name=f"serial-sim {self.port}", daemon=True)
        self.connected = True

    # --- control from tests -----------------------------------------------------------------
    def start(self) -> SerialSimulator:
        self._thread.start()
        return self

    def fail_next(self, fault: str, count: int = 1) -> None:
        """Spoil the next ``count`` replies with ``fault`` (one of FAULTS)."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; known: {', '.join(FAULTS)}")
        with self.lock:
            self._faults.extend([fault] * count)

    def disconnect(self) -> None:
        """Close the master side now (an unplugged adapter): the driver's next I/O fails."""
        with self.lock:
            self._close_fds()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        with self.lock:
            self._close_fds()

    def __enter__(self) -> SerialSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the instrument ---------------------------------------------------------------------
    def _close_fds(self) -> None:
        if not self.connected:
            return
        self.connected = False
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _line_ok(self) -> bool:
        """Do the tty's current settings (set by whoever opened it) match the instrument's?"""
        try:
            _iflag, _oflag, cflag, _lflag, _ispeed, ospeed, _cc = termios.tcgetattr(self._slave)
        except (termios.error, OSError):
            return False
        size = {5: termios.CS5, 6: termios.CS6, 7: termios.CS7, 8: termios.CS8}[self.bytesize]
        parity_ok = {
            "N": not cflag & termios.PARENB,
            "E": bool(cflag & termios.PARENB) and not cflag & termios.PARODD,
            "O": bool(cflag & termios.PARENB) and bool(cflag & termios.PARODD),
        }[self.parity]
        stop_ok = bool(cflag & termios.CSTOPB) == (self.stopbits == 2)
        return ospeed == _speed_const(self.baudrate) and (cflag & termios.CSIZE) == size and parity_ok and stop_ok

    def _temperature(self) -> float:
        now = time.monotonic()
        dt, self._t_last = now - self._t_last, now
        # Slow seeded random walk around a mean drift (lab air warming up).
        self.state.temperature_c += self.drift_c_per_s * dt + float(self._rng.normal(0.0, 0.003))
        return self.state.temperature_c

    def answer(self, line: str) -> str | None:
        """The reply to one command line (None: no reply). Call with ``lock`` held."""
        cmd = line.strip()
        up = cmd.upper()
        s = self.state
        if up == "*IDN?":
            return self.idn
        if up == "LIGHT ON" or up == "LIGHT OFF":
            s.light_on = up.endswith("ON")
            s.light_log.append((time.monotonic(), s.light_on, s.level))
            return "OK"
        if up == "LIGHT?":
            return f"{'ON' if s.light_on else 'OFF'} {s.level:.3f}"
        if up.startswith("LIGHT:LEVEL "):
            try:
                level = float(cmd.split(None, 1)[1])
            except ValueError:
                return f"ERR bad level {cmd.split(None, 1)[1]!r}"
            if not 0.0 <= level <= 1.0:
                return f"ERR level {level} out of range 0..1"
            s.level = level
            s.light_log.append((time.monotonic(), s.light_on, s.level))
            return "OK"
        if up == "TRIG":
            s.triggers.append(time.monotonic())
            return "OK"
        if up == "MEAS:TEMP?":
            return f"{self._temperature():.3f} C"
        return f"ERR unknown command {cmd!r}"

    def _reply_bytes(self, reply: str, fault: str | None) -> bytes | None:
        body = reply.encode()
        if fault == "no_reply":
            return None
        if fault == "garbage":
            # Line noise: control bytes, never CR or LF, so it arrives as one bad line.
            noise = self._rng.choice(np.array([b for b in range(1, 32) if b not in (10, 13)], dtype=np.uint8), 12)
            return bytes(noise) + self.terminator
        if fault == "non_utf8":
            return b"\xff\xfe" + body + self.terminator
        if fault == "no_terminator":
            return body
        return body + self.terminator

    def _handle(self, raw_line: bytes) -> None:
        if self.reply_delay_s:
            time.sleep(self.reply_delay_s)
        with self.lock:
            if not self.connected:
                return
            fault = self._faults.pop(0) if self._faults else None
            if fault == "disconnect":
                self._close_fds()
                return
            if not self._line_ok():
                # Wrong baud or framing: what arrives is noise and what goes back is noise too.
                out: bytes | None = bytes(self._rng.integers(128, 256, size=8, dtype=np.uint8)) + self.terminator
            else:
                try:
                    text = raw_line.decode("ascii")
                except UnicodeDecodeError:
                    text = ""
                reply = self.answer(text) if text else "ERR undecodable command"
                out = None if reply is None else self._reply_bytes(reply, fault)
            if out:
                with contextlib.suppress(OSError):
                    os.write(self._master, out)

    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            with self.lock:
                if not self.connected:
                    return
                master = self._master
            try:
                ready, _, _ = select.select([master], [], [], 0.05)
                if not ready:
                    continue
                chunk = os.read(master, 4096)
            except (OSError, ValueError):
                # EIO when no process holds the slave open: wait for the next driver.
                time.sleep(0.01)
                continue
            with self.lock:
                self.rx += chunk
            buf += chunk
            while (i := buf.find(b"\n")) >= 0:
                raw = bytes(buf[: i + 1])
                del buf[: i + 1]
                with self.lock:
                    self.lines.append(raw)
                self._handle(raw.rstrip(b"\r\n"))


def _speed_const(baudrate: int) -> int:
    try:
        return getattr(termios, f"B{baudrate}")
    except AttributeError:
        raise ValueError(f"baud rate {baudrate} is not a termios speed") from None


def start_serial_simulator(**kwargs: object) -> SerialSimulator:
    """Start a simulator thread (see SerialSimulator for options); ``.port`` is the tty to open."""
    return SerialSimulator(**kwargs).start()  # type: ignore[arg-type]


def serve_forever(baudrate: int = 115200, seed: int = 0, out=None) -> None:
    """Run the simulator until interrupted, printing the pty path and a ready-made address."""
    out = out or sys.stdout
    sim = start_serial_simulator(baudrate=baudrate, seed=seed)
    print(f"serial instrument simulator on {sim.port}", file=out)
    print(f"address: serial://{sim.port}?baudrate={baudrate}", file=out, flush=True)
    try:
        while sim.connected:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=serve_forever.__doc__)
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    serve_forever(a.baudrate, a.seed)
