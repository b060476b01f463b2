"""KUKA RSI (RobotSensorInterface) driver: the station is the RSI *server* on UDP.

Wire protocol (KUKA.RobotSensorInterface, ETHERNET object; the usual ros_rsi-style setup):

- Every interpolation cycle (4 ms for #IPO_FAST, 12 ms for #IPO) the controller sends one
  datagram ``<Rob Type="KUKA"> ... </Rob>`` carrying the actual axis positions
  ``<AIPos A1=".." .. A6=".."/>`` (deg), the axis setpoint without RSI correction
  ``<ASPos .../>`` (deg, constant while RSI_MOVECORR holds the program still), the Cartesian
  actual pose ``<RIst X Y Z A B C/>`` (mm, deg; KUKA ZYX Euler angles), the late-reply counter
  ``<Delay D=".."/>`` and a cycle stamp ``<IPOC>n</IPOC>`` (ms; +4 per 4 ms cycle).
- The server answers within the same cycle with ``<Sen Type="ImFree"><AK A1=".." .. A6=".."/>
  <IPOC>n</IPOC></Sen>``: the axis corrections (deg) and the echoed IPOC. An answer that misses
  the cycle counts as late (``Delay``); after the ETHERNET object's ``Timeout`` late packets
  (100 in ros_rsi.rsi.xml) the controller stops RSI and the packets cease.
- Correction mode is chosen in KRL by ``RSI_ON(#ABSOLUTE)`` (AK = total offset from the pose at
  RSI_ON; the ETHERNET object must hold the last value on a late packet, ``HOLDON="1"``) or
  ``RSI_ON(#RELATIVE)`` (AK = increment applied this cycle; needs ``HOLDON="0"`` so a late packet
  adds nothing). The driver refuses to guess: set ``correction_mode`` to match the KRL program.

Motion model. A move is a synchronised trapezoid (all axes start and finish together) evaluated
at *cycle indices* derived from IPOC, not wall time, so a lost packet neither stretches the move
nor makes the target drift: the driver keeps the correction the controller is known to hold
(``applied``), learns from ``Delay`` whether its previous reply was taken, and re-sends what is
missing. Per-cycle change and total correction are clamped to configured limits on every cycle;
a move whose profile would exceed them (or the joint limits) is refused before it starts.

Process layout: the RSI server (``_RsiCore``) runs by default in a child process of its own
(``python -m drivers.kuka_rsi --serve``), so no CPU-bound Python work in the station's process
can hold the GIL across a 4 ms deadline; ``KukaRsiRobot`` forwards calls to it (~0.1 ms each,
never per cycle). ``backend="thread"`` runs the same core on a thread of the calling process.

Hot path: one receive thread, a preallocated buffer (``recvfrom_into``), ``bytes.find`` scanning
of IPOC and Delay only (AIPos/RIst are parsed lazily when someone reads them), a precompiled
``%``-template reply, no logging, a socket timeout for loss detection. Units: deg/mm on the wire,
rad/m everywhere else; converted only in this module.
"""

from __future__ import annotations

import gc
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypedDict, TypeVar, TypeVarTuple, cast
from urllib.parse import parse_qsl, urlsplit

import numpy as np
from numpy.typing import NDArray

from drivers import realtime
from drivers.errors import AddressError, ConnectionLostError, DriverError, DriverTimeoutError, MoveRefusedError
from drivers.protocols import RobotState
from drivers.registry import register

F64 = NDArray[np.float64]
_R = TypeVar("_R")
_Ts = TypeVarTuple("_Ts")
# Any only for option values (from the address query, keywords or the child's JSON spec) that go by
# field name into RsiConfig: each is checked by the dataclass (TypeError/ValueError -> AddressError).

DEG = math.pi / 180.0

#: KR 6 R900 sixx (Agilus) axis limits in deg, from its data sheet; the default for this station.
KR6_R900_JOINT_LIMITS_DEG: tuple[tuple[float, float], ...] = (
    (-170.0, 170.0),
    (-190.0, 45.0),
    (-120.0, 156.0),
    (-185.0, 185.0),
    (-120.0, 120.0),
    (-350.0, 350.0),
)


@dataclass(frozen=True)
class RsiConfig:
    """Everything that must match the controller's RSI configuration (.rsi / ETHERNET .xml).

    Limits are in the wire's units: deg for axes, deg per cycle for the per-cycle change.
    ``correction_limits_deg`` mirrors the AXISCORR object's LowerLim/UpperLim (total correction
    from the pose at RSI_ON); ``max_step_deg`` bounds the change of correction per cycle.
    """

    host: str = "0.0.0.0"
    port: int = 49152
    sensor_type: str = "ImFree"
    correction_tag: str = "AK"
    axis_attrs: tuple[str, ...] = ("A1", "A2", "A3", "A4", "A5", "A6")
    actual_tag: str = "AIPos"
    setpoint_tag: str = "ASPos"
    cartesian_tag: str = "RIst"
    delay_tag: str = "Delay"
    ipoc_tag: str = "IPOC"
    correction_mode: str = "absolute"  # "absolute" (RSI_ON(#ABSOLUTE)) or "relative"
    decimals: int = 4  # AK digits after the point (1e-4 deg = 1.6 um at 0.9 m reach)
    extra_reply_xml: str = ""  # static elements inserted before <IPOC>, e.g. '<DiO>0</DiO>'
    cycle_s: float = 0.004
    ipoc_step: int = 0  # IPOC increment per cycle; 0 = cycle in ms (4 or 12)
    max_step_deg: float | tuple[float, ...] = 0.5
    correction_limits_deg: tuple[tuple[float, float], ...] = ((-90.0, 90.0),) * 6
    joint_limits_deg: tuple[tuple[float, float], ...] = KR6_R900_JOINT_LIMITS_DEG
    joint_names: tuple[str, ...] = ("joint_a1", "joint_a2", "joint_a3", "joint_a4", "joint_a5", "joint_a6")
    loss_timeout_s: float = 0.1  # no packet for this long: RSI has stopped
    connect_timeout_s: float = 10.0
    settle_tol_deg: float = 0.01  # |AIPos - target| to call a blocking move finished
    settle_timeout_s: float = 1.0
    # >0: SCHED_FIFO priority for the receive thread, and the memory of the process that runs it
    # locked (drivers.realtime; needs privileges, the status says what was granted); 0: normal.
    rt_priority: int = 0
    # With rt_priority > 0 and the process backend: the CPU the receive thread is pinned to, the
    # child's other threads kept off it. -1: the last CPU the process may use (when it may use more
    # than one); -2: no pinning (the kernel places the thread at each wake-up).
    rt_cpu: int = -1

    def __post_init__(self) -> None:
        n = len(self.axis_attrs)
        if self.correction_mode not in ("absolute", "relative"):
            raise DriverError(f"RSI correction_mode must be 'absolute' or 'relative', got {self.correction_mode!r}")
        if len(self.joint_names) != n or len(self.correction_limits_deg) != n or len(self.joint_limits_deg) != n:
            raise DriverError(f"RSI config: {n} axes but joint_names/limits of other lengths")
        if not (0 <= self.decimals <= 9):
            raise DriverError(f"RSI decimals must be 0..9, got {self.decimals}")
        if self.cycle_s <= 0:
            raise DriverError(f"RSI cycle_s must be > 0, got {self.cycle_s}")
        for name in (self.sensor_type, self.correction_tag, *self.axis_attrs, self.actual_tag, self.ipoc_tag):
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.\-]*", name):
                raise DriverError(f"RSI config: {name!r} is not a valid XML name")

    def steps_deg(self) -> tuple[float, ...]:
        m = self.max_step_deg
        return tuple(float(x) for x in m) if isinstance(m, Sequence) else (float(m),) * len(self.axis_attrs)

    def ipoc_per_cycle(self) -> int:
        return self.ipoc_step if self.ipoc_step > 0 else max(1, round(self.cycle_s * 1000.0))


# ----------------------------------------------------------------------------------------------
# Wire format helpers (pure; used by the hot path and by tests/benchmarks)


def reply_template(cfg: RsiConfig) -> bytes:
    """The reply with ``%.<d>f`` slots for the corrections and one ``%s`` slot for the IPOC bytes."""
    slot = f'="%.{cfg.decimals}f"'
    attrs = " ".join(f"{a}{slot}" for a in cfg.axis_attrs)
    xml = (
        f'<Sen Type="{cfg.sensor_type}"><{cfg.correction_tag} {attrs}/>'
        f"{cfg.extra_reply_xml.replace('%', '%%')}<{cfg.ipoc_tag}>%s</{cfg.ipoc_tag}></Sen>"
    )
    return xml.encode("ascii")


def _attr_floats(pkt: bytes | bytearray, tag: bytes, names: Sequence[bytes], end: int | None = None) -> list[float] | None:
    """Floats of attributes ``names`` of the first ``<tag .../>`` in pkt, any attribute order; None if absent."""
    end = len(pkt) if end is None else end
    i = pkt.find(b"<" + tag + b" ", 0, end)
    if i < 0:
        return None
    j = pkt.find(b">", i, end)
    if j < 0:
        return None
    out = []
    for nm in names:
        p = pkt.find(b" " + nm + b'="', i, j)
        if p < 0:
            p = pkt.find(b"\t" + nm + b'="', i, j)
            if p < 0:
                return None
        p += len(nm) + 3
        q = pkt.find(b'"', p, j)
        out.append(float(pkt[p:q]))
    return out


def abc_deg_to_R(a_deg: float, b_deg: float, c_deg: float) -> F64:
    """KUKA A, B, C (deg): R = Rz(A) @ Ry(B) @ Rx(C)."""
    a, b, c = a_deg * DEG, b_deg * DEG, c_deg * DEG
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array(
        [
            [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
            [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
            [-sb, cb * sc, cb * cc],
        ]
    )


def rist_to_T(xyzabc: Sequence[float]) -> F64:
    """RIst (X, Y, Z mm; A, B, C deg) -> (4, 4) T_base_flange in metres."""
    T = np.eye(4)
    T[:3, :3] = abc_deg_to_R(xyzabc[3], xyzabc[4], xyzabc[5])
    T[:3, 3] = np.asarray(xyzabc[:3], float) / 1000.0
    return T


# ----------------------------------------------------------------------------------------------
# Motion: a synchronised trapezoid in cycles, in correction space (deg)


class _Move:
    """One move inside the core: a synchronised trapezoid in cycles, in correction space (deg).

    Created by ``_RsiCore.plan_move`` (any thread), then owned by the receive thread, which sets
    ``k0`` on its first packet and evaluates ``law(tau)`` every cycle.
    """

    def __init__(self, mid: int, c0: list[float], c1: list[float], ta: float, T: float):
        self.mid = mid
        self.c0 = c0
        self.dc = [b - a for a, b in zip(c0, c1, strict=True)]
        self.ta, self.T = ta, T
        self.vn = 1.0 / (T - ta) if T > 0 else 0.0  # normalised peak speed, per cycle
        self.an = self.vn / ta if ta > 0 else 0.0  # normalised acceleration, per cycle^2
        self.k0 = 0
        self.s = 0.0
        self.law_done = T <= 0
        self.brake: tuple[float, float, float] | None = None  # (tau_b, s_b, sd_b)
        self.finished = False
        self.stopped = False
        self.error: tuple[str, str] | None = None  # (error class name, message)
        self.ev = threading.Event()

    def _nominal(self, tau: float) -> tuple[float, float]:
        ta, T, vn, an = self.ta, self.T, self.vn, self.an
        if tau >= T:
            return 1.0, 0.0
        if tau <= 0:
            return 0.0, 0.0
        if tau < ta:
            return 0.5 * an * tau * tau, an * tau
        if tau < T - ta:
            return 0.5 * an * ta * ta + vn * (tau - ta), vn
        r = T - tau
        return 1.0 - 0.5 * an * r * r, an * r

    def law(self, tau: float) -> float:
        """Path fraction 0..1 at tau cycles after the start; sets law_done at the end."""
        if self.brake is None:
            s, _ = self._nominal(tau)
            if tau >= self.T:
                self.law_done = True
            return s
        tb, sb, sdb = self.brake
        t = tau - tb
        t_stop = sdb / self.an if self.an > 0 else 0.0
        if t >= t_stop:
            self.law_done = True
            t = t_stop
        return min(1.0, sb + sdb * t - 0.5 * self.an * t * t)

    def begin_brake(self, tau: float) -> None:
        """Decelerate along the path at the move's own acceleration from the state at tau."""
        if self.brake is None and not self.law_done:
            s, sd = self._nominal(tau)
            self.brake = (tau, s, sd)
            self.stopped = True  # only a move cut short counts as stopped

    def finish(self, error: tuple[str, str] | None = None) -> None:
        if not self.finished:
            self.error = error
            self.finished = True
            self.ev.set()

    def status(self) -> tuple[bool, float, bool, tuple[str, str] | None]:
        return self.finished, self.s, self.stopped, self.error


@dataclass
class RsiStats:
    """Counters of the current RSI session (``KukaRsiRobot.stats()``)."""

    packets: int = 0
    missed_packets: int = 0  # IPOC gaps: controller packets that never arrived
    controller_delay: int = 0  # the controller's Delay D (late replies it counted)
    replies_not_applied: int = 0  # our replies the controller did not take (deduced from Delay)
    sessions: int = 0
    bad_packets: int = 0  # datagrams that could not be parsed (not answered)
    proc_times_s: list[float] = field(default_factory=list)  # receive-to-sent time per cycle, s
    # Per cycle, oldest first (the last _RsiCore._PROC_RING cycles): the packet's IPOC, when it
    # reached the driver's socket (the kernel's receive timestamp, SO_TIMESTAMPNS; the thread's own
    # clock where the kernel gives none), when the receive thread had it, and when its reply was
    # handed to the kernel (sendto returned). CLOCK_REALTIME ns, comparable with the controller
    # simulator's own kernel timestamps (mocks.kuka_rsi): the driver's whole share of the reply
    # latency is sent_ns - rx_kernel_ns.
    kernel_timestamps: bool = False
    cycle_ipoc: array[int] = field(default_factory=lambda: array("q"))
    rx_kernel_ns: array[int] = field(default_factory=lambda: array("q"))
    rx_user_ns: array[int] = field(default_factory=lambda: array("q"))
    sent_ns: array[int] = field(default_factory=lambda: array("q"))


class RsiSnapshot(TypedDict):
    """The session's state at one instant (``_RsiCore.snapshot()``; a plain dict across the process)."""

    session: bool  # the controller's first packet arrived
    lost: str | None  # why the controller stopped RSI (None while it runs)
    enabled: bool  # enable_motion() was called
    moving: bool
    delay: int  # RsiStats.controller_delay
    missed: int  # RsiStats.missed_packets
    not_applied: int  # RsiStats.replies_not_applied
    peer: tuple[str, int] | None  # the controller's (host, port), once it sent
    last_bad: str  # the last datagram that could not be parsed, as text ("" for none)
    address: str
    ref_deg: list[float]  # axis pose at RSI_ON (ASPos), deg
    packets: int  # RsiStats.packets
    realtime: dict[str, object]  # realtime_status()


_CART = (b"X", b"Y", b"Z", b"A", b"B", b"C")
_floor = math.floor
_ERRORS: dict[str, type[DriverError]] = {
    c.__name__: c for c in (DriverError, ConnectionLostError, DriverTimeoutError, MoveRefusedError)
}


def _raise(err: tuple[str, str]) -> None:
    raise _ERRORS.get(err[0], DriverError)(err[1])


class _RsiCore:
    """The RSI server proper: socket, receive thread (the hot path), moves, counters.

    Lives in whichever process runs it (a child process by default, see ``_CoreProcess``).
    Every public method is safe to call from other threads; values cross as plain Python data
    (deg, cycles, bytes) so they can also cross a process boundary.
    """

    _PROC_RING = 1 << 14

    def __init__(self, cfg: RsiConfig, lock_memory: bool = False, rt_cpu: int | None = None) -> None:
        self.cfg = cfg
        self.lock_memory = lock_memory  # mlockall with rt_priority: only in a process of its own
        self.rt_cpu = rt_cpu  # the CPU the receive thread is pinned to with rt_priority (None: not pinned)
        self.address = f"kuka-rsi://{cfg.host}:{cfg.port}"
        self._n = len(cfg.axis_attrs)
        self._tmpl = reply_template(cfg)
        self._dec = cfg.decimals
        self._half_quantum = 0.5 * 10.0 ** (-cfg.decimals)
        self._scale = 10.0**cfg.decimals
        self._steps = cfg.steps_deg()
        self._clo = [lo for lo, _ in cfg.correction_limits_deg]
        self._chi = [hi for _, hi in cfg.correction_limits_deg]
        self._relative = cfg.correction_mode == "relative"
        self._ipoc_step = cfg.ipoc_per_cycle()
        self._b_ipoc0 = f"<{cfg.ipoc_tag}>".encode()
        self._b_ipoc1 = f"</{cfg.ipoc_tag}>".encode()
        self._b_delay = f'<{cfg.delay_tag} D="'.encode()
        self._b_names = [a.encode() for a in cfg.axis_attrs]
        self._b_actual = cfg.actual_tag.encode()
        self._b_setpoint = cfg.setpoint_tag.encode()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = False
        self._session = threading.Event()
        self._lock = threading.Lock()
        self._enabled = False
        self._next_id = 1
        self._moves: dict[int, _Move] = {}
        # Session state: written by the receive thread; others read whole references.
        self._peer: tuple[str, int] | None = None
        self._latest: bytes = b""
        self._ring: list[tuple[int, bytes]] = [(0, b"")] * 8
        self._ring_i = 0
        self._t_last_rx = 0.0
        self._lost: str | None = None
        self._ref_deg: list[float] = [0.0] * self._n  # axis pose at RSI_ON (ASPos), deg
        self._applied: list[float] = [0.0] * self._n  # correction the controller holds, deg
        self._sent: list[float] = [0.0] * self._n  # correction our last reply asks for, deg
        self._k_last = -1
        self._ipoc_last = 0
        self._delay_last = 0
        self._pending: _Move | None = None
        self._move: _Move | None = None
        self._stop_req = False
        self._stats = RsiStats()
        self._last_bad = ""
        self._late_run = 0  # consecutive packets whose Delay says our previous reply was late
        self._rx_k = array("q", bytes(8 * self._PROC_RING))  # per-cycle rings, see RsiStats
        self._rx_u = array("q", bytes(8 * self._PROC_RING))
        self._tx = array("q", bytes(8 * self._PROC_RING))
        self._ipocs = array("q", bytes(8 * self._PROC_RING))
        self._kernel_ts = False
        self._realtime = realtime.not_requested(f"the KUKA RSI loop on {self.address}")
        self._rt_ready = threading.Event()

    # ------------------------------------------------------------------ control (any thread)
    def start(self) -> int:
        """Bind the UDP socket and start the receive thread; returns the bound port."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.cfg.host, self.cfg.port))
        except OSError as e:
            s.close()
            raise ConnectionLostError(f"cannot listen for KUKA RSI on {self.address}: {e}") from e
        s.settimeout(self.cfg.loss_timeout_s)
        # The kernel stamps each datagram on arrival: the driver's latency then includes its wake-up.
        self._kernel_ts = realtime.enable_rx_timestamps(s)
        self._sock = s
        port: int = s.getsockname()[1]  # (host, port) for AF_INET
        self.address = f"kuka-rsi://{self.cfg.host}:{port}"
        self._thread = threading.Thread(target=self._loop, name=f"rsi-{port}", daemon=True)
        self._thread.start()
        return port

    def wait_session(self, timeout_s: float) -> bool:
        return self._session.wait(timeout_s)

    def enable(self) -> None:
        self._enabled = True

    def plan_move(self, q_deg: list[float], speed: float, accel: float) -> int:
        """Check and queue a move to q_deg (deg) at speed (rad/s), accel (rad/s^2); returns its id.

        Raises DriverError naming the axis and value if the target leaves the joint limits or the
        correction limits, or if the profile's change per cycle would exceed max_step_deg.
        """
        cfg = self.cfg
        names = cfg.axis_attrs
        q_deg = [float(x) for x in q_deg]  # plain floats: numpy scalars make the hot path ~10x slower
        if len(q_deg) != self._n:
            raise DriverError(f"KUKA RSI move on {self.address}: {len(q_deg)} axis targets for {self._n} axes")
        with self._lock:
            self._check_alive()
            if not self._enabled:
                raise DriverError(f"KUKA RSI on {self.address}: call enable_motion() before moving")
            cur = self._move or self._pending
            if cur is not None and not cur.finished:
                raise DriverError(f"KUKA RSI on {self.address}: a move is under way; wait for it or stop() first")
            for i, (lo, hi) in enumerate(cfg.joint_limits_deg):
                if not lo <= q_deg[i] <= hi:
                    raise MoveRefusedError(
                        f"KUKA RSI move on {self.address} refused: axis {names[i]} target {q_deg[i]:.4f} deg "
                        f"outside its joint limits [{lo:g}, {hi:g}] deg"
                    )
            c1 = [q_deg[i] - self._ref_deg[i] for i in range(self._n)]
            for i in range(self._n):
                if not self._clo[i] <= c1[i] <= self._chi[i]:
                    raise MoveRefusedError(
                        f"KUKA RSI move on {self.address} refused: axis {names[i]} would need a total correction of "
                        f"{c1[i]:.4f} deg from its RSI start pose {self._ref_deg[i]:.4f} deg "
                        f"(correction limits [{self._clo[i]:g}, {self._chi[i]:g}] deg)"
                    )
            c0 = list(self._sent)
            dt = cfg.cycle_s
            d = max(abs(b - a) for a, b in zip(c0, c1, strict=True))
            vmax = speed / DEG * dt  # deg per cycle
            amax = accel / DEG * dt * dt  # deg per cycle^2
            if d < self._half_quantum:
                ta, T = 0.0, 0.0
            elif d * amax <= vmax * vmax:  # triangular: never reaches vmax
                ta = math.sqrt(d / amax)
                T = 2.0 * ta
            else:
                ta = vmax / amax
                T = d / vmax + ta
            mv = _Move(self._next_id, c0, c1, ta, T)
            for i in range(self._n):
                step = abs(mv.dc[i]) * mv.vn
                if step > self._steps[i] + 1e-12:
                    raise MoveRefusedError(
                        f"KUKA RSI move on {self.address} refused: axis {names[i]} would change by {step:.4f} deg per "
                        f"{dt * 1000:g} ms cycle (limit {self._steps[i]:g} deg/cycle); lower the speed or acceleration"
                    )
            self._next_id += 1
            self._moves = {k: m for k, m in self._moves.items() if not m.finished}
            self._moves[mv.mid] = mv
            self._pending = mv
            return mv.mid

    def stop(self, wait_s: float) -> None:
        """Brake the current move to rest; block up to wait_s until it is at rest."""
        mv = self._move or self._pending
        if mv is None or mv.finished:
            return
        self._stop_req = True
        if self._lost is None:
            mv.ev.wait(wait_s)

    def move_status(self, mid: int) -> tuple[bool, float, bool, tuple[str, str] | None]:
        mv = self._moves.get(mid)
        if mv is None:
            return True, 1.0, False, None
        return mv.status()

    def wait_move(self, mid: int, timeout_s: float) -> tuple[bool, float, bool, tuple[str, str] | None]:
        mv = self._moves.get(mid)
        if mv is not None:
            mv.ev.wait(timeout_s)
        return self.move_status(mid)

    def packets(self) -> tuple[bytes, tuple[int, bytes], tuple[int, bytes]]:
        """(latest datagram, (cycle, newest), (cycle, oldest of the last 8)); raises if no live session."""
        self._check_alive()
        i = self._ring_i
        return self._latest, self._ring[i], self._ring[(i + 1) & 7]

    def snapshot(self) -> RsiSnapshot:
        mv = self._move or self._pending
        return {
            "session": self._session.is_set(),
            "lost": self._lost,
            "enabled": self._enabled,
            "moving": mv is not None and not mv.finished,
            "delay": self._stats.controller_delay,
            "missed": self._stats.missed_packets,
            "not_applied": self._stats.replies_not_applied,
            "peer": self._peer,
            "last_bad": self._last_bad,
            "address": self.address,
            "ref_deg": list(self._ref_deg),
            "packets": self._stats.packets,
            "realtime": self.realtime_status(),
        }

    def realtime_status(self) -> dict[str, object]:
        """What the receive thread's real-time request got (drivers.realtime.RealtimeStatus as a dict)."""
        self._rt_ready.wait(2.0)
        return self._realtime.to_dict()

    def stats(self) -> RsiStats:
        s = replace(self._stats)
        total = self._stats.packets
        n, R = min(total, self._PROC_RING), self._PROC_RING

        def ordered(a: array[int]) -> array[int]:  # the ring, oldest cycle first
            if total <= R:
                return a[:n]
            i = total & (R - 1)
            return a[i:] + a[:i]

        s.kernel_timestamps = self._kernel_ts
        s.cycle_ipoc, s.rx_kernel_ns = ordered(self._ipocs), ordered(self._rx_k)
        s.rx_user_ns, s.sent_ns = ordered(self._rx_u), ordered(self._tx)
        s.proc_times_s = [(b - a) * 1e-9 for a, b in zip(s.rx_user_ns, s.sent_ns, strict=True)]
        return s

    def close(self) -> None:
        self._closing = True
        mv = self._move or self._pending
        if mv is not None:
            mv.finish(("DriverError", f"KUKA RSI driver on {self.address} closed during a move"))
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def _check_alive(self) -> None:
        if self._lost is not None:
            raise ConnectionLostError(self._lost)
        if not self._session.is_set():
            raise ConnectionLostError(f"no KUKA RSI session on {self.address} (call connect() and start RSI)")

    # ------------------------------------------------------------------ receive thread
    def _loop(self) -> None:
        sock = self._sock
        assert sock is not None
        buf = bytearray(65536)
        bufs = [buf]
        view = memoryview(buf)
        recv = sock.recvfrom_into
        recvmsg = sock.recvmsg_into
        send = sock.sendto
        now_ns = time.time_ns
        unpack_ts = realtime.TIMESPEC.unpack_from
        kernel_ts = self._kernel_ts
        rx_k, rx_u, tx, ipocs = self._rx_k, self._rx_u, self._tx, self._ipocs
        mask = self._PROC_RING - 1
        handle = self._handle
        self._realtime = realtime.make_realtime(self.cfg.rt_priority, f"the KUKA RSI loop on {self.address}",
                                                lock_memory=self.lock_memory, cpu=self.rt_cpu)
        self._rt_ready.set()
        t_k = 0
        while not self._closing:
            try:
                if kernel_ts:
                    n, anc, _flags, peer = recvmsg(bufs, 64)
                    t_u = now_ns()
                    if anc:
                        sec, nsec = unpack_ts(anc[0][2])
                        t_k = sec * 1_000_000_000 + nsec
                    else:
                        t_k = t_u
                else:
                    n, peer = recv(buf)
                    t_k = t_u = now_ns()
            except TimeoutError:
                self._on_silence()
                continue
            except OSError:
                break  # socket closed by close()
            pkt = bytes(view[:n])
            try:
                reply = handle(pkt, peer)
            except Exception as e:  # malformed datagram: not answerable, keep serving
                self._stats.bad_packets += 1
                self._last_bad = f"{e!r} in {pkt[:120]!r}"
                continue
            try:
                send(reply, peer)
            except OSError:
                if self._closing:
                    break
                continue
            t_s = now_ns()
            st = self._stats
            i = st.packets
            j = i & mask
            rx_k[j], rx_u[j], tx[j], ipocs[j] = t_k, t_u, t_s, self._ipoc_last
            st.packets = i + 1

    def _handle(self, pkt: bytes, peer: tuple[str, int]) -> bytes:
        """One cycle: IPOC and Delay out of the datagram, the move one cycle on, the reply out. Hot path."""
        i = pkt.find(self._b_ipoc0)
        j = pkt.find(self._b_ipoc1, i)
        ipoc_b = pkt[i + len(self._b_ipoc0) : j].strip()
        ipoc = int(ipoc_b)
        p = pkt.find(self._b_delay)
        if p >= 0:
            p += len(self._b_delay)
            delay = int(pkt[p : pkt.find(b'"', p)])
        else:
            delay = 0
        self._t_last_rx = time.monotonic()
        if self._k_last < 0 or peer != self._peer:
            self._new_session(pkt, ipoc, delay, peer)
        # Which cycle is this, and did the controller take our previous reply? Every controller
        # packet we never saw was a late cycle for it (counted in Delay); any further increment
        # of Delay means our last reply missed its cycle, so the controller still holds `applied`.
        di = ipoc - self._ipoc_last
        step = self._ipoc_step
        gap = di // step - 1 if di > 0 and di % step == 0 else 0
        k = self._k_last + 1 + gap
        dd = delay - self._delay_last if delay >= self._delay_last else delay
        applied = self._applied
        sent = self._sent
        st = self._stats
        if dd - gap >= 1:
            st.replies_not_applied += 1
            self._late_run += 1
        else:
            applied[:] = sent
            self._late_run = 0
        if gap > 0:
            st.missed_packets += gap
        st.controller_delay = delay
        self._k_last, self._ipoc_last, self._delay_last = k, ipoc, delay
        ri = self._ring_i = (self._ring_i + 1) & 7
        self._ring[ri] = (k, pkt)
        self._latest = pkt
        mv = self._move
        if mv is None and self._pending is not None:
            mv = self._move = self._pending
            self._pending = None
            mv.k0 = k
        if mv is not None:
            tau = k - mv.k0 + 1
            if self._stop_req:
                self._stop_req = False
                mv.begin_brake(tau - 1)
            s = mv.law(tau)
            mv.s = s
            sc = self._scale
            want = [c + s * d for c, d in zip(mv.c0, mv.dc, strict=True)]
            # Per-cycle change is measured from what the controller holds (after a late reply it
            # lags the profile); an over-long step is shortened as a whole, so the axes stay on
            # the move's straight joint-space path and keep finishing together while catching up.
            r = max([abs(w - p) / m for w, p, m in zip(want, applied, self._steps, strict=True)])
            if r > 1.0:
                want = [p + (w - p) / r for w, p in zip(want, applied, strict=True)]
            # Clamp to the total-correction limits and quantise to the wire's decimals: floor(.)/sc
            # is the double the controller parses from the '%.<d>f' text, so tracking stays exact.
            sent[:] = [
                _floor((lo if w < lo else hi if w > hi else w) * sc + 0.5) / sc
                for w, lo, hi in zip(want, self._clo, self._chi, strict=True)
            ]
            if mv.law_done and r <= 1.0:
                hq = self._half_quantum
                if all([abs(x - p) <= hq for x, p in zip(sent, applied, strict=True)]):
                    self._move = None  # the controller holds the final correction: done
                    mv.finish()
        else:
            sent[:] = applied
        if self._relative:
            sc = self._scale
            vals = tuple([_floor((x - p) * sc + 0.5) / sc for x, p in zip(sent, applied, strict=True)])
            # The controller adds the quantised increment: track exactly what it will hold.
            sent[:] = [p + v for p, v in zip(applied, vals, strict=True)]
        else:
            vals = tuple(sent)
        return self._tmpl % (*vals, ipoc_b)

    def _new_session(self, pkt: bytes, ipoc: int, delay: int, peer: tuple[str, int]) -> None:
        """First packet after RSI_ON: the reference pose is ASPos (AIPos if absent); corrections start at 0."""
        ref = _attr_floats(pkt, self._b_setpoint, self._b_names) or _attr_floats(pkt, self._b_actual, self._b_names)
        if ref is None:
            raise DriverError(
                f"first KUKA RSI packet from {peer} has neither <{self.cfg.setpoint_tag}> nor <{self.cfg.actual_tag}>"
            )
        old = self._move or self._pending
        if old is not None:
            old.finish(("DriverError", f"KUKA RSI session on {self.address} restarted during a move"))
        self._move = self._pending = None
        self._stop_req = False
        self._ref_deg = ref
        self._applied = [0.0] * self._n
        self._sent = [0.0] * self._n
        self._peer = peer
        self._k_last = -1
        self._ipoc_last = ipoc - self._ipoc_step
        self._delay_last = delay
        self._stats = RsiStats(sessions=self._stats.sessions + 1)
        self._ring = [(0, pkt)] * 8
        self._late_run = 0
        self._lost = None
        self._session.set()

    def _on_silence(self) -> None:
        """Socket timeout: no packet for loss_timeout_s. The controller has stopped RSI."""
        if self._k_last < 0 or self._lost is not None:
            return
        quiet = time.monotonic() - self._t_last_rx
        if quiet < self.cfg.loss_timeout_s:
            return
        late, run = self._stats.controller_delay, self._late_run
        if run >= 3:
            why = (f"; our last {run} replies were late for it (Delay {late}): it stops RSI after the "
                   "ETHERNET object's Timeout late packets")
        else:
            why = f" (Delay {late}: RSI_OFF, a controller error or a broken link)"
        peer = f"{self._peer[0]}:{self._peer[1]}" if self._peer else "?"
        msg = (
            f"KUKA RSI controller {peer} stopped sending to {self.address}: "
            f"no packet for {quiet * 1000:.0f} ms after IPOC {self._ipoc_last}{why}"
        )
        self._lost = msg
        self._session.clear()  # connect() now waits for the next RSI_ON
        self._k_last = -1
        mv = self._move or self._pending
        if mv is not None:
            mv.finish(("ConnectionLostError", msg))
        self._move = self._pending = None


# ----------------------------------------------------------------------------------------------
# The core in its own process


def _serve_child(fd: int, spec: str) -> None:
    """Child process: run an _RsiCore and answer its methods over the inherited socket."""
    import sys

    sys.setswitchinterval(0.0005)  # the RPC thread must never hold the GIL long against the hot path
    conn = Connection(fd)
    cfg = _config_from_json(spec)
    rt_cpu = _rt_cpu(cfg)
    core = _RsiCore(cfg, lock_memory=True, rt_cpu=rt_cpu)
    if rt_cpu is not None:
        # This (RPC) thread and the others already here (numpy's BLAS pool) keep off the receive
        # thread's CPU, so none competes with it there, holding the GIL or not; the receive thread
        # pins itself when it starts, threads started later inherit the rest.
        others = os.sched_getaffinity(0) - {rt_cpu} or {rt_cpu}
        for tid in [0, *(int(t) for t in os.listdir("/proc/self/task") if int(t) != threading.get_native_id())]:
            try:
                os.sched_setaffinity(tid, others)
            except OSError:
                pass
    if core.cfg.rt_priority > 1:
        # This thread takes the GIL to answer calls: if it were preempted holding it, the real-time
        # receive thread would wait behind ordinary load (priority inversion). Run it just below.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(core.cfg.rt_priority - 1))
        except (OSError, AttributeError):
            pass
    # Everything imported so far is permanent: out of the cyclic collector's sight, so a full
    # collection (5-20 ms over the ~22,000 objects of the imports, measured) cannot stall a reply.
    gc.freeze()
    try:
        port = core.start()
    except DriverError as e:
        conn.send(("err", (type(e).__name__, str(e))))
        return
    conn.send(("ok", port))
    while True:
        try:
            name, args = conn.recv()
        except (EOFError, OSError):  # parent gone: stop answering, the controller will stop RSI
            break
        try:
            res: tuple[str, object] = ("ok", getattr(core, name)(*args))
        except DriverError as e:
            res = ("err", (type(e).__name__, str(e)))
        except Exception as e:  # a bug: report it rather than hang the parent
            res = ("err", ("DriverError", f"KUKA RSI core on {core.address}: {e!r}"))
        conn.send(res)
        if name == "close":
            break
    core.close()


def _rt_cpu(cfg: RsiConfig) -> int | None:
    """The CPU the real-time receive thread is pinned to (RsiConfig.rt_cpu), None for none."""
    if cfg.rt_priority <= 0 or cfg.rt_cpu < -1 or not hasattr(os, "sched_getaffinity"):
        return None
    if cfg.rt_cpu >= 0:
        return cfg.rt_cpu
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if len(allowed) > 1 else None


def _config_to_json(cfg: RsiConfig) -> str:
    return json.dumps({f.name: getattr(cfg, f.name) for f in fields(RsiConfig)})


def _config_from_json(spec: str) -> RsiConfig:
    def tup(v: object) -> Any:  # JSON arrays back to the config's tuples
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    return RsiConfig(**{k: tup(v) for k, v in json.loads(spec).items()})


class _CoreProcess:
    """An _RsiCore in a child process (``python -m drivers.kuka_rsi --serve``), so the station's GIL
    (image processing, calibration) can never make a reply late. Methods are forwarded over a
    socket pair; a call costs ~0.1 ms, nothing on the hot path."""

    def __init__(self, cfg: RsiConfig) -> None:
        self.cfg = cfg
        self.address = f"kuka-rsi://{cfg.host}:{cfg.port}"
        a, b = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.kuka_rsi", "--serve", str(b.fileno()), _config_to_json(cfg)],
            pass_fds=(b.fileno(),), env=env, cwd=root,
        )
        b.close()
        self._conn = Connection(os.dup(a.fileno()))
        a.close()
        self._lock = threading.Lock()
        self._broken = ""

    def _call(self, method: Callable[[_RsiCore, *_Ts], _R], *args: *_Ts, timeout_s: float = 30.0) -> _R:
        """Run ``_RsiCore.<method>(*args)`` in the child; its result (pickled) or its DriverError."""
        name = method.__name__
        with self._lock:
            if self._broken:
                raise ConnectionLostError(self._broken)
            try:
                self._conn.send((name, args))
                if not self._conn.poll(timeout_s):
                    # A late answer would be read by the next call: this channel is done for.
                    self._broken = f"KUKA RSI core process for {self.address} did not answer {name}() in {timeout_s:g} s"
                    self._proc.kill()
                    raise DriverTimeoutError(self._broken)
                tag, val = self._conn.recv()
            except (EOFError, OSError) as e:
                self._broken = f"KUKA RSI core process for {self.address} is gone ({e!r})"
                raise ConnectionLostError(self._broken) from e
        if tag == "err":
            _raise(val)
        return cast(_R, val)  # the child ran the same method: what it returned, unpickled

    def start(self) -> int:
        if not self._conn.poll(30.0):
            self._proc.kill()
            raise DriverTimeoutError(f"KUKA RSI core process for {self.address} did not start")
        tag, val = self._conn.recv()
        if tag == "err":
            self._proc.wait(timeout=5.0)
            _raise(val)
        self.address = f"kuka-rsi://{self.cfg.host}:{val}"
        return int(val)

    def wait_session(self, timeout_s: float) -> bool:
        return bool(self._call(_RsiCore.wait_session, timeout_s, timeout_s=timeout_s + 30.0))

    def enable(self) -> None:
        self._call(_RsiCore.enable)

    def plan_move(self, q_deg: list[float], speed: float, accel: float) -> int:
        return int(self._call(_RsiCore.plan_move, q_deg, speed, accel))

    def stop(self, wait_s: float) -> None:
        self._call(_RsiCore.stop, wait_s, timeout_s=wait_s + 30.0)

    def move_status(self, mid: int) -> tuple[bool, float, bool, tuple[str, str] | None]:
        return self._call(_RsiCore.move_status, mid)

    def packets(self) -> tuple[bytes, tuple[int, bytes], tuple[int, bytes]]:
        return self._call(_RsiCore.packets)

    def snapshot(self) -> RsiSnapshot:
        return self._call(_RsiCore.snapshot)

    def stats(self) -> RsiStats:
        return self._call(_RsiCore.stats)

    def realtime_status(self) -> dict[str, object]:
        return self._call(_RsiCore.realtime_status)

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._call(_RsiCore.close, timeout_s=5.0)
            except DriverError:
                pass
            try:
                self._proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._conn.close()


# ----------------------------------------------------------------------------------------------
# The Robot


class _MoveHandle:
    """MotionHandle of one move (progress from the core's cycle count)."""

    def __init__(self, robot: KukaRsiRobot, mid: int, q_target: F64) -> None:
        self._robot = robot
        self.mid = mid
        self.q_target = q_target
        self._final: tuple[bool, float, bool, tuple[str, str] | None] | None = None

    def _status(self) -> tuple[bool, float, bool, tuple[str, str] | None]:
        if self._final is None:
            core = self._robot._core
            if core is None:  # closed while the move was under way
                raise DriverError(f"KUKA RSI move on {self._robot.address}: the driver was closed during the move")
            st = core.move_status(self.mid)
            if st[0]:
                self._final = st
            return st
        return self._final

    def progress(self) -> float:
        finished, s, stopped, err = self._status()
        return 1.0 if finished and err is None and not stopped else s

    def done(self) -> bool:
        return self._status()[0]

    def wait(self, timeout_s: float) -> None:
        """Block until the move ends; DriverError if stopped or faulted, DriverTimeoutError on timeout."""
        core = self._robot._core
        deadline = time.monotonic() + timeout_s
        if isinstance(core, _RsiCore):
            st = core.wait_move(self.mid, timeout_s)
        else:  # poll: a blocking call would hold the pipe against stop() from another thread
            while True:
                st = self._status()
                if st[0] or time.monotonic() >= deadline:
                    break
                time.sleep(0.004)
        finished, s, stopped, err = st
        if not finished:
            raise DriverTimeoutError(
                f"KUKA RSI move on {self._robot.address} not finished after {timeout_s:.3g} s (progress {s:.2f})"
            )
        if err is not None:
            _raise(err)
        if stopped:
            raise DriverError(f"KUKA RSI move on {self._robot.address} was stopped before reaching its target")


class KukaRsiRobot:
    """``drivers.protocols.Robot`` over KUKA RSI. ``address``: ``kuka-rsi://HOST:PORT`` to listen on.

    Options (keyword arguments, or the address's query string) are the fields of ``RsiConfig``,
    plus ``backend``: ``"process"`` (default; the RSI server runs in a child process with its own
    GIL) or ``"thread"`` (in this process: only where nothing else here keeps the CPU busy; a busy
    Python thread makes most replies late, see tests/benchmarks/bench_rsi.py).
    """

    def __init__(self, address: str = "kuka-rsi://0.0.0.0:49152", *, backend: str = "process", **options: Any) -> None:
        u = urlsplit(address)
        if u.scheme and u.scheme != "kuka-rsi":
            raise AddressError(f"KUKA RSI address {address!r} must use the kuka-rsi:// scheme")
        opts: dict[str, Any] = {}
        for k, v in parse_qsl(u.query):
            if k == "backend":
                backend = v
                continue
            if k == "realtime_priority":
                k = "rt_priority"
            if k not in RsiConfig.__dataclass_fields__:
                raise AddressError(f"unknown KUKA RSI option {k!r} in {address!r}")
            opts[k] = _coerce(v, RsiConfig.__dataclass_fields__[k].default)
        opts.update(options)
        if "realtime_priority" in opts:  # the station's name for it (every driver takes it)
            opts["rt_priority"] = int(opts.pop("realtime_priority"))
        if backend not in ("process", "thread"):
            raise AddressError(f"KUKA RSI backend must be 'process' or 'thread', got {backend!r} ({address!r})")
        try:
            host = u.hostname or RsiConfig.host
            port = u.port if u.port is not None else RsiConfig.port
            self.config = replace(RsiConfig(), host=host, port=port, **opts)
        except (TypeError, ValueError) as e:
            raise AddressError(f"bad KUKA RSI address or option in {address!r}: {e}") from e
        self.backend = backend
        self.address = f"kuka-rsi://{self.config.host}:{self.config.port}"
        self._core: _RsiCore | _CoreProcess | None = None
        self._n = len(self.config.axis_attrs)
        self._b_names = [a.encode() for a in self.config.axis_attrs]
        self._b_actual = self.config.actual_tag.encode()
        self._b_cart = self.config.cartesian_tag.encode()

    # ------------------------------------------------------------------ lifecycle
    def listen(self) -> int:
        """Bind and start answering without waiting for the controller; returns the bound port.

        ``connect()`` afterwards waits for the first packet. Port 0 binds a free port.
        """
        if self._core is None:
            core = _RsiCore(self.config) if self.backend == "thread" else _CoreProcess(self.config)
            try:
                port = core.start()
            except BaseException:
                core.close()
                raise
            self._core = core
            self.config = replace(self.config, port=port)
            self.address = f"kuka-rsi://{self.config.host}:{port}"
        return self.config.port

    def connect(self) -> None:
        """Listen on the address and wait for the controller's first packet (RSI_ON)."""
        self.listen()
        assert self._core is not None
        if not self._core.wait_session(self.config.connect_timeout_s):
            raise DriverTimeoutError(
                f"no KUKA RSI packet on {self.address} within {self.config.connect_timeout_s:.3g} s "
                "(is the KRL program running RSI_ON/RSI_MOVECORR with this IP and port?)"
            )
        lost = self._core.snapshot()["lost"]
        if lost:
            raise ConnectionLostError(lost)

    def enable_motion(self) -> None:
        self._require().enable()

    def close(self) -> None:
        if self._core is not None:
            self._core.close()
            self._core = None

    def __enter__(self) -> KukaRsiRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require(self) -> _RsiCore | _CoreProcess:
        if self._core is None:
            raise ConnectionLostError(f"KUKA RSI driver on {self.address} is not connected (call connect())")
        return self._core

    # ------------------------------------------------------------------ reading
    def joint_names(self) -> tuple[str, ...]:
        return self.config.joint_names

    def _attrs(self, pkt: bytes, tag: bytes, names: Sequence[bytes]) -> list[float]:
        vals = _attr_floats(pkt, tag, names)
        if vals is None:
            raise DriverError(f"KUKA RSI packet on {self.address} has no complete <{tag.decode()}> element: {pkt[:160]!r}")
        return vals

    def joint_envelope(self) -> tuple[F64, F64]:
        """(lower, upper) (n,) rad: the axis positions this session can reach, i.e. the joint limits
        intersected with the RSI start pose plus the correction limits (AXISCORR LowerLim/UpperLim).
        A planner that keeps its targets inside never has a move refused for its correction."""
        snap = self._require().snapshot()
        if not snap.get("session"):
            raise DriverError(f"KUKA RSI on {self.address}: no RSI session yet (start the RSI program first)")
        ref = np.asarray(snap["ref_deg"], dtype=np.float64)
        corr = np.asarray(self.config.correction_limits_deg, dtype=np.float64)
        lim = np.asarray(self.config.joint_limits_deg, dtype=np.float64)
        lo = np.maximum(lim[:, 0], ref + corr[:, 0])
        hi = np.minimum(lim[:, 1], ref + corr[:, 1])
        return lo * DEG, hi * DEG

    def read_joints(self) -> F64:
        """(n,) actual axis positions (AIPos) in rad."""
        pkt = self._require().packets()[0]
        return np.asarray(self._attrs(pkt, self._b_actual, self._b_names)) * DEG

    def read_joint_velocities(self) -> F64:
        """(n,) rad/s: finite difference of AIPos over the last 8 packets (RSI sends no velocity)."""
        _, (k1, p1), (k0, p0) = self._require().packets()
        if k1 <= k0:
            return np.zeros(self._n)
        a1 = np.asarray(self._attrs(p1, self._b_actual, self._b_names))
        a0 = np.asarray(self._attrs(p0, self._b_actual, self._b_names))
        v: F64 = (a1 - a0) * DEG / ((k1 - k0) * self.config.cycle_s)
        return v

    def read_flange_pose(self) -> F64:
        """(4, 4) T_base_flange from RIst: the controller's own nominal model (with its $TOOL/$BASE)."""
        pkt = self._require().packets()[0]
        return rist_to_T(self._attrs(pkt, self._b_cart, _CART))

    def latest_packet(self) -> bytes:
        """The last raw datagram from the controller (diagnostics)."""
        return self._require().packets()[0]

    def stats(self) -> RsiStats:
        return self._require().stats()

    def realtime_status(self) -> realtime.RealtimeStatus:
        """What the RSI loop's real-time request (``rt_priority``) got: SCHED_FIFO, memory locking."""
        return realtime.RealtimeStatus.from_dict(self._require().realtime_status())

    def preflight(self, window_s: float = 1.0) -> list[str]:
        """What stops the station from taking the arm now (empty: it may be taken): the RSI program
        must be running and waiting for corrections (packets arriving, answered in time, no move
        under way). Starts listening and waits for RSI like ``connect()``; moves nothing. (Late
        replies are not a refusal: the controller tolerates up to its ETHERNET Timeout in a row.)"""
        try:
            self.connect()
        except DriverError as e:
            return [f"{e}"]
        core = self._require()
        s0 = s1 = core.snapshot()
        deadline = time.monotonic() + window_s
        while s1["packets"] <= s0["packets"] and not s1["lost"] and time.monotonic() < deadline:
            time.sleep(0.01)
            s1 = core.snapshot()
        problems = []
        if s1["lost"] or not s1["session"]:
            problems.append(s1["lost"] or f"no KUKA RSI session on {self.address}: start the RSI program")
        elif s1["packets"] <= s0["packets"]:
            problems.append(f"KUKA RSI on {self.address}: no packet from the controller for {window_s * 1000:.0f} ms; "
                            "is the RSI program waiting at RSI_MOVECORR?")
        if s1["moving"]:
            problems.append(f"KUKA RSI on {self.address}: a move is under way")
        return problems

    def state(self) -> RobotState:
        if self._core is None:
            return RobotState(connected=False, moving=False, detail=f"not listening on {self.address}")
        snap = self._core.snapshot()
        connected = bool(snap["session"]) and not snap["lost"]
        peer = snap["peer"]  # set before the session is (by the receive thread)
        if snap["lost"]:
            detail = f"RSI stopped by controller: {snap['lost']}"
        elif not snap["session"] or peer is None:
            detail = f"waiting for RSI packets on {self.address}"
        else:
            detail = (
                f"{self.config.correction_mode} corrections from {peer[0]}:{peer[1]}; "
                f"controller Delay={snap['delay']}, missed packets={snap['missed']}, "
                f"replies not applied={snap['not_applied']}"
            )
        return RobotState(
            connected=connected,
            moving=connected and bool(snap["moving"]),
            protective_stop=False,
            emergency_stop=False,
            program_running=connected,
            motion_enabled=connected and bool(snap["enabled"]),
            detail=detail,
        )

    # ------------------------------------------------------------------ moving
    def move_joints_async(self, q: F64, speed: float, accel: float) -> _MoveHandle:
        """Start a synchronised joint move to q (rad) capped at speed (rad/s) and accel (rad/s^2).

        Refused with DriverError, before any correction changes, if the target leaves the joint
        limits or the correction limits, or the profile's change per cycle exceeds max_step_deg.
        """
        core = self._require()
        if not (math.isfinite(speed) and math.isfinite(accel) and speed > 0 and accel > 0):
            raise DriverError(f"KUKA RSI move on {self.address}: speed and accel must be > 0, got {speed}, {accel}")
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self._n,) or not np.all(np.isfinite(q)):
            raise DriverError(f"KUKA RSI move on {self.address}: target must be {self._n} finite angles (rad), got {q}")
        mid = core.plan_move([float(x) / DEG for x in q], float(speed), float(accel))
        return _MoveHandle(self, mid, q.copy())

    def move_joints(self, q: F64, speed: float, accel: float, timeout_s: float) -> None:
        """Blocking move; returns once the controller holds the target and AIPos is within settle_tol_deg."""
        t0 = time.monotonic()
        h = self.move_joints_async(q, speed, accel)
        h.wait(timeout_s)
        self._settle(h.q_target, max(0.0, min(self.config.settle_timeout_s, timeout_s - (time.monotonic() - t0))))

    def _settle(self, q_target: F64, timeout_s: float) -> None:
        tol = self.config.settle_tol_deg * DEG
        deadline = time.monotonic() + timeout_s
        while True:
            q = self.read_joints()
            err = np.abs(q - q_target)
            if float(err.max()) <= tol:
                return
            if time.monotonic() >= deadline:
                i = int(np.argmax(err))
                raise DriverTimeoutError(
                    f"KUKA RSI on {self.address}: axis {self.config.axis_attrs[i]} at {q[i] / DEG:.4f} deg is "
                    f"{err[i] / DEG:.4f} deg from its target after the move (tolerance {self.config.settle_tol_deg:g} deg)"
                )
            time.sleep(self.config.cycle_s)

    def stop(self) -> None:
        """Decelerate the current move to rest at its own acceleration; returns once at rest."""
        if self._core is not None:
            self._core.stop(5.0)


def _coerce(v: str, default: object) -> object:
    if isinstance(default, bool):
        return v.lower() in ("1", "true", "yes")
    if isinstance(default, int):
        return int(v)
    if isinstance(default, float):
        return float(v)
    if isinstance(default, tuple) and default and isinstance(default[0], tuple):  # "lo:hi,lo:hi,..."
        return tuple(tuple(float(y) for y in x.split(":")) for x in v.split(","))
    if isinstance(default, tuple):
        return tuple(x if isinstance(default[0], str) else float(x) for x in v.split(","))
    return v


def _factory(address: str, *, backend: str = "process", **options: object) -> KukaRsiRobot:
    return KukaRsiRobot(address, backend=backend, **options)


register("robot", "kuka-rsi", _factory)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--serve":
        # Import by name so pickled results name drivers.kuka_rsi classes, not __main__ ones.
        from drivers.kuka_rsi import _serve_child as serve_child

        serve_child(int(sys.argv[2]), sys.argv[3])
