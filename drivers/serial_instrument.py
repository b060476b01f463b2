"""Line-oriented (SCPI-style) serial instruments: the lighting / trigger / temperature box.

``SerialInstrument`` implements ``drivers.protocols.Instrument`` over pyserial's
``serial_for_url``, so a real tty, a pseudo-terminal and pyserial's ``loop://`` all work.
``LabInstrument`` is the station-facing facade (identify, lights, trigger, temperature, and a
context manager that keeps the lights on only around a capture).

Addresses (see ``drivers.registry``)::

    serial:///dev/ttyUSB0                          # 115200 8N1, 1 s reply timeout
    serial:///dev/pts/5?baudrate=9600&timeout=0.5  # query options, see SerialOptions
    serial://COM3                                  # a Windows port name
    loop://                                        # pyserial's loopback (echoes what is written)

Errors: no reply in time -> ``DriverTimeoutError``; bytes that do not form a valid reply line
(garbage, non-UTF-8, no terminator, does not parse) -> ``InstrumentReplyError`` (a ``DriverError``)
naming the port, the command and the bytes received; the port vanishing -> ``ConnectionLostError``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import serial

from drivers.errors import AddressError, ConnectionLostError, DriverError, DriverTimeoutError
from drivers.protocols import Instrument
from drivers.registry import register

# Any only for option values (from the address query or keyword options) that go by field name into
# SerialOptions (constructor, dataclasses.replace): mypy cannot match a **mapping to the fields.

log = logging.getLogger(__name__)

try:  # a vanished pty or USB adapter also surfaces as termios.error (no OSError subclass)
    import termios

    _IO_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # Windows
    _IO_ERRORS = (serial.SerialException, OSError)
# Opening a port: pyserial also raises ValueError for a bad setting.
_OPEN_ERRORS: tuple[type[BaseException], ...] = (*_IO_ERRORS, ValueError)

# Longest reply line accepted; a stream of garbage with no terminator is cut off here.
MAX_LINE_BYTES = 4096
# pyserial read timeout: how often the reply loop re-checks its own deadline.
_POLL_S = 0.02


class InstrumentReplyError(DriverError):
    """A reply arrived but is not a valid line: garbage, not UTF-8, unterminated or unparsable."""


@dataclass(frozen=True)
class SerialOptions:
    """Serial line settings. Address query keys have the same names (``?baudrate=9600&parity=E``).

    baudrate: bit/s; bytesize: 5..8 data bits; parity: N, E, O, M or S; stopbits: 1, 1.5 or 2;
    timeout: default reply timeout in s; write_timeout: s (None blocks); xonxoff, rtscts: flow
    control; write_terminator / read_terminator: line ends (a CR before the read terminator is
    tolerated, as many instruments end lines with CRLF); encoding: of command and reply lines.
    """

    baudrate: int = 115200
    bytesize: int = 8
    parity: str = "N"
    stopbits: float = 1
    timeout: float = 1.0
    write_timeout: float | None = 1.0
    xonxoff: bool = False
    rtscts: bool = False
    write_terminator: str = "\n"
    read_terminator: str = "\n"
    encoding: str = "utf-8"

    def __post_init__(self) -> None:
        if self.baudrate <= 0:
            raise ValueError(f"baudrate must be > 0, got {self.baudrate}")
        if self.bytesize not in (5, 6, 7, 8):
            raise ValueError(f"bytesize must be 5..8, got {self.bytesize}")
        if self.parity not in ("N", "E", "O", "M", "S"):
            raise ValueError(f"parity must be one of N E O M S, got {self.parity!r}")
        if self.stopbits not in (1, 1.5, 2):
            raise ValueError(f"stopbits must be 1, 1.5 or 2, got {self.stopbits}")
        if self.timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {self.timeout}")
        if not self.write_terminator or not self.read_terminator:
            raise ValueError("line terminators must not be empty")


_BOOL = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False, "off": False}


def _coerce(name: str, raw: str) -> int | float | bool | str | None:
    """Convert one address query value to the SerialOptions field type."""
    if name in ("baudrate", "bytesize"):
        return int(raw)
    if name in ("timeout", "stopbits"):
        return float(raw)
    if name == "write_timeout":
        return None if raw.lower() in ("none", "") else float(raw)
    if name in ("xonxoff", "rtscts"):
        return _BOOL[raw.lower()]
    if name == "parity":
        return raw.upper()
    if name in ("write_terminator", "read_terminator"):
        # Escapes so a terminator fits in a URL: ?write_terminator=\r\n or =crlf
        return {"cr": "\r", "lf": "\n", "crlf": "\r\n"}.get(raw.lower(), raw.encode().decode("unicode_escape"))
    return raw


def parse_address(address: str) -> tuple[str, str, SerialOptions]:
    """Split an instrument address into (port name for messages, pyserial URL or path, options).

    ``serial:///dev/pts/5?baudrate=9600`` -> ("/dev/pts/5", "/dev/pts/5", SerialOptions(9600, ...)).
    ``loop://`` -> ("loop://", "loop://", defaults). Raises DriverError naming the address.
    """
    parts = urlsplit(address)
    if parts.scheme == "serial":
        port = parts.netloc + parts.path  # serial:///dev/x -> /dev/x ; serial://COM3 -> COM3
        url = port
    elif parts.scheme == "loop":
        port = url = "loop://"
    else:
        raise AddressError(f"instrument address {address!r}: scheme must be 'serial' or 'loop'")
    if not port:
        raise AddressError(f"instrument address {address!r} names no port (expected e.g. 'serial:///dev/ttyUSB0')")
    known = {f.name for f in fields(SerialOptions)}
    values: dict[str, Any] = {}
    for key, raw in parse_qsl(parts.query, keep_blank_values=True):
        if key not in known:
            raise AddressError(f"instrument address {address!r}: unknown option {key!r} (known: {', '.join(sorted(known))})")
        try:
            values[key] = _coerce(key, raw)
        except (ValueError, KeyError) as e:
            raise AddressError(f"instrument address {address!r}: bad value {raw!r} for {key!r}") from e
    try:
        opts = SerialOptions(**values)
    except ValueError as e:
        raise AddressError(f"instrument address {address!r}: {e}") from e
    return port, url, opts


class SerialInstrument:
    """One SCPI-style instrument on a serial line: one command line out, one reply line back.

    Not opened by the constructor; ``open()`` (or the first request) opens the port. Thread-safe:
    a lock keeps each request and its reply together. Keyword options override the address query.
    """

    def __init__(self, address: str, **options: Any) -> None:
        self.address = address
        self.port, self._url, opts = parse_address(address)
        try:
            self.options = replace(opts, **options)
        except (TypeError, ValueError) as e:
            raise AddressError(f"instrument {address!r}: bad options {options}: {e}") from e
        self._ser: serial.SerialBase | None = None
        self._buf = bytearray()
        self._lock = threading.RLock()
        self._wterm = self.options.write_terminator.encode(self.options.encoding)
        self._rterm = self.options.read_terminator.encode(self.options.encoding)

    # --- connection -------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port with the configured line settings. ConnectionLostError if it cannot be."""
        with self._lock:
            if self._ser is not None and self._ser.is_open:
                return
            o = self.options
            try:
                self._ser = serial.serial_for_url(
                    self._url,
                    baudrate=o.baudrate,
                    bytesize=o.bytesize,
                    parity=o.parity,
                    stopbits=o.stopbits,
                    timeout=_POLL_S,
                    write_timeout=o.write_timeout,
                    xonxoff=o.xonxoff,
                    rtscts=o.rtscts,
                    # A second process on the same tty would steal reply bytes: lock it.
                    **({"exclusive": True} if self._url != "loop://" else {}),
                )
            except _OPEN_ERRORS as e:
                errno = getattr(e, "errno", None) or getattr(e.__context__, "errno", None)
                why = os.strerror(errno) if isinstance(errno, int) else str(e)
                raise ConnectionLostError(f"instrument {self.port}: the port could not be opened: {why}") from e
            self._buf.clear()
            log.debug("opened %s at %d baud", self.port, o.baudrate)

    def close(self) -> None:
        """Close the port; safe to call more than once."""
        with self._lock:
            ser, self._ser = self._ser, None
            if ser is not None:
                with contextlib.suppress(Exception):
                    ser.close()

    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._ser.is_open

    def __enter__(self) -> SerialInstrument:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- Instrument protocol ----------------------------------------------------------------
    def send(self, line: str) -> None:
        """Write one command line (terminator appended); expect no reply."""
        with self._lock:
            self._write(line)

    def request(self, line: str, timeout_s: float | None = None) -> str:
        """Write one command line and return the reply line, without terminator.

        timeout_s: reply deadline in s (default: the address's ``timeout``). Bytes left over from
        an earlier, abandoned reply are discarded first so they cannot pass for this reply.
        """
        timeout = self.options.timeout if timeout_s is None else float(timeout_s)
        with self._lock:
            self._discard_stale(line)
            self._write(line)
            raw = self._read_line(line, timeout)
            return self._decode(line, raw)

    def identify(self) -> str:
        """The ``*IDN?`` reply (SCPI: maker,model,serial,firmware)."""
        return _check_identity(self, "*IDN?", self.request("*IDN?"))

    # --- framing ----------------------------------------------------------------------------
    def _port(self) -> serial.SerialBase:
        if self._ser is None or not self._ser.is_open:
            self.open()
        assert self._ser is not None
        return self._ser

    def _write(self, line: str) -> None:
        if any(t in line for t in ("\r", "\n")):
            raise ValueError(f"command {line!r} must be one line without terminators")
        data = line.encode(self.options.encoding) + self._wterm
        ser = self._port()
        try:
            ser.write(data)
            ser.flush()
        except serial.SerialTimeoutException as e:
            raise DriverTimeoutError(f"instrument {self.port}: writing command {line!r} timed out ({e})") from e
        except _IO_ERRORS as e:
            self.close()
            raise ConnectionLostError(f"instrument {self.port}: connection lost writing command {line!r}: {e}") from e

    def _read_some(self, command: str) -> bytes:
        ser = self._port()
        try:
            data: bytes = ser.read(max(1, ser.in_waiting))
            return data
        except _IO_ERRORS as e:
            self.close()
            raise ConnectionLostError(f"instrument {self.port}: connection lost awaiting reply to {command!r}: {e}") from e

    def _discard_stale(self, command: str) -> None:
        ser = self._port()
        try:
            stale = bytes(self._buf) + (ser.read(ser.in_waiting) if ser.in_waiting else b"")
        except _IO_ERRORS as e:
            self.close()
            raise ConnectionLostError(f"instrument {self.port}: connection lost before command {command!r}: {e}") from e
        self._buf.clear()
        if stale:
            log.warning("instrument %s: discarded %r before command %r", self.port, stale, command)

    def _read_line(self, command: str, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while True:
            idx = self._buf.find(self._rterm)
            if idx >= 0:
                line = bytes(self._buf[:idx])
                del self._buf[: idx + len(self._rterm)]
                return line
            if len(self._buf) > MAX_LINE_BYTES:
                got = bytes(self._buf)
                self._buf.clear()
                raise InstrumentReplyError(
                    f"instrument {self.port}: reply to {command!r} exceeds {MAX_LINE_BYTES} bytes with no "
                    f"terminator {self._rterm!r}; received {got[:64]!r}..."
                )
            if time.monotonic() >= deadline:
                break
            self._buf += self._read_some(command)
        got = bytes(self._buf)
        self._buf.clear()
        if got:
            raise InstrumentReplyError(
                f"instrument {self.port}: reply to {command!r} has no terminator {self._rterm!r} "
                f"within {timeout_s:g} s; received {got!r}"
            )
        raise DriverTimeoutError(f"instrument {self.port}: no reply to {command!r} within {timeout_s:g} s")

    def _decode(self, command: str, raw: bytes) -> str:
        try:
            text = raw.decode(self.options.encoding)
        except UnicodeDecodeError as e:
            raise InstrumentReplyError(
                f"instrument {self.port}: reply to {command!r} is not valid {self.options.encoding}; received {raw!r}"
            ) from e
        if text.endswith("\r"):
            text = text[:-1]
        if not text.isprintable():
            # NULs, escapes, bell...: line noise or a baud-rate mismatch, never a reply.
            raise InstrumentReplyError(
                f"instrument {self.port}: reply to {command!r} holds control characters; received {raw!r}"
            )
        return text


def _port_name(inst: Instrument) -> str:
    return getattr(inst, "port", None) or inst.address


def _check_identity(inst: Instrument, command: str, reply: str) -> str:
    if not reply.strip():
        raise InstrumentReplyError(f"instrument {_port_name(inst)}: empty reply to {command!r}")
    return reply.strip()


# --- the station's lab instrument -----------------------------------------------------------
@dataclass(frozen=True)
class InstrumentCommands:
    """The command vocabulary of one instrument model (defaults: the station's LabIO box).

    light_level: a template formatted with ``level`` (0..1) and ``percent`` (0..100).
    ack: the reply that confirms a setting command; None for instruments that reply nothing
    to settings (commands are then sent blind). Replies starting with error_prefix are refusals.
    temperature: a query answered by a number with an optional unit (C, K or F; C if none).
    """

    identify: str = "*IDN?"
    lights_on: str = "LIGHT ON"
    lights_off: str = "LIGHT OFF"
    light_level: str = "LIGHT:LEVEL {level:.3f}"
    trigger: str = "TRIG"
    temperature: str = "MEAS:TEMP?"
    ack: str | None = "OK"
    error_prefix: str = "ERR"

    def __post_init__(self) -> None:
        try:
            self.light_level.format(level=0.5, percent=50.0)
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"light_level template {self.light_level!r} must use only {{level}} and {{percent}}") from e


_NUMBER_UNIT = re.compile(
    r"^\s*(?P<num>[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*(?P<unit>°?C|CEL|K|°?F|FAR)?\s*$",
    re.IGNORECASE,
)


def parse_temperature_c(reply: str) -> float:
    """A temperature reply ("23.41 C", "+2.341E+01", "296.56 K", "74.1F") in degrees Celsius.

    Raises ValueError when it does not parse or lies below absolute zero.
    """
    m = _NUMBER_UNIT.match(reply)
    if m is None:
        raise ValueError(f"not a temperature: {reply!r}")
    value = float(m.group("num"))
    unit = (m.group("unit") or "C").upper().lstrip("°")
    if unit == "K":
        value -= 273.15
    elif unit in ("F", "FAR"):
        value = (value - 32.0) * 5.0 / 9.0
    if value < -273.15:
        raise ValueError(f"temperature {reply!r} is below absolute zero")
    return value


class LabInstrument:
    """The station's lighting / trigger / temperature instrument behind any ``Instrument``.

    ``with lab.lit_for_capture(): still = camera.capture()`` keeps the lights on only while
    capturing, and switches them off even when the capture raises.
    """

    def __init__(self, instrument: Instrument, commands: InstrumentCommands | None = None, timeout_s: float = 1.0) -> None:
        self.instrument = instrument
        self.commands = commands or InstrumentCommands()
        self.timeout_s = float(timeout_s)

    @property
    def address(self) -> str:
        return self.instrument.address

    def _setting(self, command: str) -> None:
        """Send a setting command and check its acknowledgement."""
        c = self.commands
        if c.ack is None:
            self.instrument.send(command)
            return
        reply = self.instrument.request(command, self.timeout_s)
        if reply == c.ack:
            return
        if c.error_prefix and reply.startswith(c.error_prefix):
            raise DriverError(f"instrument {_port_name(self.instrument)} refused {command!r}: {reply!r}")
        raise InstrumentReplyError(
            f"instrument {_port_name(self.instrument)}: reply to {command!r} is {reply!r}, expected {c.ack!r}"
        )

    def identify(self) -> str:
        """The identification string (SCPI ``*IDN?``)."""
        c = self.commands.identify
        return _check_identity(self.instrument, c, self.instrument.request(c, self.timeout_s))

    def lights(self, on: bool, level: float | None = None) -> None:
        """Switch the lighting on or off; level (0..1) sets the intensity first when given."""
        if level is not None:
            if not 0.0 <= level <= 1.0:
                raise ValueError(f"light level must be in 0..1, got {level}")
            self._setting(self.commands.light_level.format(level=level, percent=100.0 * level))
        self._setting(self.commands.lights_on if on else self.commands.lights_off)

    def trigger(self) -> None:
        """Fire the camera's hardware trigger line once."""
        self._setting(self.commands.trigger)

    def temperature_c(self) -> float:
        """The instrument's temperature read-out in degrees Celsius."""
        c = self.commands.temperature
        reply = self.instrument.request(c, self.timeout_s)
        try:
            return parse_temperature_c(reply)
        except ValueError as e:
            raise InstrumentReplyError(
                f"instrument {_port_name(self.instrument)}: reply to {c!r} is not a temperature; received {reply!r}"
            ) from e

    @contextlib.contextmanager
    def lit_for_capture(self, level: float | None = None, settle_s: float = 0.0) -> Iterator[LabInstrument]:
        """Lights on (at level, after settle_s for the lamp to stabilise) for the block, off after.

        The lights go off even when the block raises; if switching off then fails too, the
        block's error propagates with a note about the lights.
        """
        self.lights(True, level)
        if settle_s > 0:
            time.sleep(settle_s)
        try:
            yield self
        except BaseException as e:
            try:
                self.lights(False)
            except Exception as off_error:  # keep the capture's error, the root cause
                e.add_note(f"also failed to switch the lights off: {off_error}")
            raise
        else:
            self.lights(False)

    def close(self) -> None:
        self.instrument.close()

    def __enter__(self) -> LabInstrument:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_lab_instrument(address: str, commands: InstrumentCommands | None = None, **options: object) -> LabInstrument:
    """A LabInstrument over the SerialInstrument at address (opened)."""
    inst = SerialInstrument(address, **options)
    inst.open()
    return LabInstrument(inst, commands, timeout_s=inst.options.timeout)


register("instrument", "serial", SerialInstrument)
register("instrument", "loop", SerialInstrument)
