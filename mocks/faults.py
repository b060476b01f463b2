"""Faults of the simulated station, to rehearse failures and to test them through the real clients.

A fault spec is ``KIND@VIEW[:ARG]``: VIEW is the plan's view number counted from 1 within the
acquisition (the fault fires as that view begins, most of them part-way through the move to
it); ARG is the kind's argument (seconds, cycles or millimetres). ``station acquire --sim
--sim-fault SPEC`` (repeatable) and a simulated station folder's ``[sim.fault] faults = [...]``
use the same specs. Each fault fires once per dataset: a resumed acquisition does not repeat one
that fired.

``parse_fault_specs(["pstop@4", "drop@6:2"])`` -> ``(FaultSpec("pstop", 4), FaultSpec("drop", 6, 2.0))``;
``check_applicable(specs, robot)`` refuses, in one line, a kind that makes no sense for the robot;
``FaultInjector(station, specs).at_view(view)`` fires them on a running ``mocks.sim_station.SimStation``.
Parse errors are ValueError (a usage error: the caller turns it into its own error type).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

ROBOTS = ("sim", "ur", "kuka")


@dataclass(frozen=True)
class FaultKind:
    """One kind of fault. robots: the simulated robots it applies to; arg: the argument's name and
    unit ("" when it takes none); what: one line for the help text."""

    name: str
    robots: tuple[str, ...]
    arg: str
    what: str


KINDS: dict[str, FaultKind] = {
    k.name: k
    for k in (
        FaultKind("pstop", ("sim", "ur"), "", "protective stop half-way through the move to VIEW"),
        FaultKind("drop", ("sim", "ur"), "S", "connection to the controller down for S s from half-way through the move"),
        FaultKind("stall", ("ur",), "S", "the controller sends no data for S s from half-way through the move"),
        FaultKind("slow", ("ur",), "S", "from VIEW on, the controller acts on every command S s late"),
        FaultKind("kill", ("ur", "kuka"), "", "the controller process dies half-way through the move"),
        FaultKind("camera", ROBOTS, "", "the first capture at VIEW fails"),
        FaultKind("camera-stuck", ROBOTS, "", "from VIEW on, the camera returns its previous frame"),
        FaultKind("rsi-loss", ("kuka",), "N", "N RSI cycles without packets, during the move"),
        FaultKind("rsi-off", ("kuka",), "", "the RSI program ends during the move"),
        FaultKind("rsi-late", ("kuka",), "", "from the move on, the driver's replies reach the controller too late"),
        FaultKind("serial-garbage", ROBOTS, "", "the instrument's reply at VIEW is line noise"),
        FaultKind("serial-silent", ROBOTS, "", "the instrument does not answer at VIEW"),
        FaultKind("serial-disconnect", ROBOTS, "", "the instrument's serial line goes away at VIEW"),
        FaultKind("board-bump", ROBOTS, "MM", "the board moves by MM mm before the capture at VIEW"),
    )
}

_SPEC = re.compile(r"^\s*([a-z][a-z-]*)@(\d+)(?::([-+0-9.eE]+))?\s*$")


@dataclass(frozen=True)
class FaultSpec:
    """kind: a KINDS name; view: the plan's view number, from 1; arg: the argument (s, cycles or
    mm) or None."""

    kind: str
    view: int
    arg: float | None = None

    def __str__(self) -> str:
        return f"{self.kind}@{self.view}" + ("" if self.arg is None else f":{self.arg:g}")


def parse_fault_spec(text: str) -> FaultSpec:
    """One ``KIND@VIEW[:ARG]`` spec; ValueError (one line, naming the spec) when it is malformed."""
    m = _SPEC.match(str(text))
    known = ", ".join(KINDS)
    if m is None:
        raise ValueError(f"bad fault spec {text!r}: expected KIND@VIEW[:ARG], e.g. pstop@4 or drop@6:2 (kinds: {known})")
    kind, view, arg = m.group(1), int(m.group(2)), m.group(3)
    k = KINDS.get(kind)
    if k is None:
        raise ValueError(f"bad fault spec {text!r}: unknown kind {kind!r} (kinds: {known})")
    if view < 1:
        raise ValueError(f"bad fault spec {text!r}: VIEW counts from 1")
    if k.arg and arg is None:
        raise ValueError(f"bad fault spec {text!r}: {kind} needs its argument {k.arg} ({kind}@{view}:{k.arg})")
    if not k.arg and arg is not None:
        raise ValueError(f"bad fault spec {text!r}: {kind} takes no argument")
    value = None if arg is None else float(arg)
    if value is not None:
        if not np.isfinite(value) or (k.arg in ("S", "N") and value <= 0):
            raise ValueError(f"bad fault spec {text!r}: {k.arg} must be a positive number")
        if k.arg == "N" and value != int(value):
            raise ValueError(f"bad fault spec {text!r}: N counts cycles (a whole number)")
    return FaultSpec(kind, view, value)


def parse_fault_specs(texts: Iterable[str]) -> tuple[FaultSpec, ...]:
    """Every spec of texts, in order (see ``parse_fault_spec``)."""
    return tuple(parse_fault_spec(t) for t in texts)


def check_applicable(specs: Iterable[FaultSpec], robot: str) -> None:
    """ValueError (one line) for the first spec whose kind does not apply to the simulated robot."""
    for s in specs:
        k = KINDS[s.kind]
        if robot not in k.robots:
            raise ValueError(f"fault {s} does not apply to the simulated robot {robot!r} "
                             f"({s.kind} applies to --robot {' | '.join(k.robots)})")


def describe() -> str:
    """The kinds, one line each, for --help."""
    lines = []
    for k in KINDS.values():
        spec = f"{k.name}@VIEW" + (f":{k.arg}" if k.arg else "")
        lines.append(f"  {spec:<24} {k.what} [{', '.join(k.robots)}]")
    return "\n".join(lines)


class FaultInjector:
    """Fires fault specs on a running simulated station (``mocks.sim_station.SimStation``) as the
    acquisition reaches their view. ``fired``: the specs that fired, in order."""

    def __init__(self, station: Any, specs: Iterable[FaultSpec]) -> None:
        self.station = station
        self.specs = tuple(specs)
        check_applicable(self.specs, station.kind)
        if any(s.kind.startswith("serial-") for s in self.specs) and station.serial_sim is None:
            raise ValueError("serial faults need the simulated station's serial instrument")
        self.fired: list[FaultSpec] = []
        self._lock = threading.Lock()

    def at_view(self, view: int) -> None:
        """The acquisition begins view ``view`` (counted from 1): fire its faults."""
        for spec in self.specs:
            if spec.view == view and spec not in self.fired:
                self._fire(spec)
                with self._lock:
                    self.fired.append(spec)

    def _fire(self, s: FaultSpec) -> None:
        """Fire one spec: its kind's injector from _INJECTORS."""
        injector = _INJECTORS.get(s.kind)
        if injector is None:  # KINDS and _INJECTORS change together
            raise ValueError(f"fault kind {s.kind!r} has no injector")
        injector(self, 0.0 if s.arg is None else float(s.arg))  # parse_fault_specs gives every kind needing one its ARG

    # -- one injector per kind: (the injector, ARG or 0.0)
    def _pstop(self, arg: float) -> None:
        st = self.station
        if st.kind == "sim":
            st.sim_robot.inject_protective_stop(at_fraction=0.5, on_move=1)
        else:
            st.ur_sim.control.set_faults(protective_stop_at_fraction=0.5)

    def _drop(self, arg: float) -> None:
        st = self.station
        if st.kind == "sim":
            st.sim_robot.inject_outage(arg, at_fraction=0.5, on_move=1)
        else:
            st.ur_sim.control.set_faults(drop_at_fraction=0.5, down_for_s=arg)

    def _stall(self, arg: float) -> None:
        self.station.ur_sim.control.set_faults(stall_at_fraction=0.5, stall_for_s=arg)

    def _slow(self, arg: float) -> None:
        self.station.ur_sim.control.set_faults(command_delay_s=arg)

    def _kill(self, arg: float) -> None:
        st = self.station
        if st.kind == "ur":
            st.ur_sim.control.set_faults(kill_at_fraction=0.5)
        else:
            st.kuka_sim.arm_fault("kill")

    def _camera_fail(self, arg: float) -> None:
        self.station.camera.fail_next(1)

    def _camera_stuck(self, arg: float) -> None:
        self.station.camera.freeze()

    def _rsi_loss(self, arg: float) -> None:
        self.station.kuka_sim.arm_fault("loss", arg)

    def _rsi_off(self, arg: float) -> None:
        self.station.kuka_sim.arm_fault("off")

    def _rsi_late(self, arg: float) -> None:
        self.station.kuka_sim.arm_fault("late")

    def _serial_garbage(self, arg: float) -> None:
        self.station.serial_sim.fail_next("garbage")

    def _serial_silent(self, arg: float) -> None:
        self.station.serial_sim.fail_next("no_reply")

    def _serial_disconnect(self, arg: float) -> None:
        self.station.serial_sim.fail_next("disconnect")

    def _board_bump(self, arg: float) -> None:
        st = self.station
        bumps = sum(1 for f in self.fired if f.kind == "board-bump")  # each bump its own direction
        st.world = st.world.with_board_moved(arg * 1e-3, k=bumps)
        st.camera.world = st.world


# Fault kind -> its FaultInjector method (called with the spec's ARG, 0.0 when it takes none).
_INJECTORS: dict[str, Callable[[FaultInjector, float], None]] = {
    "pstop": FaultInjector._pstop,
    "drop": FaultInjector._drop,
    "stall": FaultInjector._stall,
    "slow": FaultInjector._slow,
    "kill": FaultInjector._kill,
    "camera": FaultInjector._camera_fail,
    "camera-stuck": FaultInjector._camera_stuck,
    "rsi-loss": FaultInjector._rsi_loss,
    "rsi-off": FaultInjector._rsi_off,
    "rsi-late": FaultInjector._rsi_late,
    "serial-garbage": FaultInjector._serial_garbage,
    "serial-silent": FaultInjector._serial_silent,
    "serial-disconnect": FaultInjector._serial_disconnect,
    "board-bump": FaultInjector._board_bump,
}
