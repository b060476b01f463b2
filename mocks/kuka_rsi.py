"""A loopback KUKA RSI controller: sends real RSI XML every cycle and moves by the corrections it gets.

It plays the KR C4 side of an ros_rsi-style setup (ETHERNET object sending RIst, RSol, AIPos,
ASPos, Delay and IPOC; AXISCORR taking ``<AK A1..A6/>``): every cycle (4 ms #IPO_FAST, 12 ms
#IPO) one ``<Rob Type="KUKA">`` datagram goes to the driver's address, and the reply must come
back with the same IPOC before the next cycle. The corrections *are* the motion: the simulator
integrates them into its joints (absolute: offset from the pose at RSI_ON; relative: increment
per cycle), clamps them to the AXISCORR limits, the KR 6's axis speeds and software limits, and
reports AIPos (true q + encoder noise, deg) and RIst (nominal forward kinematics, mm/deg).
A missing or late reply counts in ``Delay``; the last value is held (``HOLDON``); after
``max_late_packets`` late replies in a row RSI stops and the packets cease, as on the controller.

Faults: send jitter, packet loss either way, a scheduled or on-demand stop (RSI_OFF); ``set_faults``
takes effect at the next cycle of a running session. ``arm_fault(kind, arg)`` arms a one-shot fault
that fires once the arm has been moving for a few cycles (mid-move): "loss" (the next ``arg``
packets to the driver are lost), "off" (RSI_OFF), "late" (from then on every reply reaches the
controller after its deadline, until it stops RSI), "kill" (the controller process dies).
``start_kuka_simulator(...)`` runs it on a thread (default) or in its own process (``process=True``,
for timing measurements without the GIL of the driver's process); ``serve_forever(...)`` runs it
in the foreground for ``station sim kuka``.
"""

from __future__ import annotations

import gc
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from drivers import realtime

F64 = NDArray[np.float64]
DEG = math.pi / 180.0

FIXTURE_URDF = Path(__file__).resolve().parents[1] / "fixtures" / "robots" / "kr6_r900.urdf"

#: KR 6 R900 sixx data sheet: axis software limits (deg) and maximum axis speeds (deg/s).
KR6_LIMITS_DEG = ((-170.0, 170.0), (-190.0, 45.0), (-120.0, 156.0), (-185.0, 185.0), (-120.0, 120.0), (-350.0, 350.0))
KR6_SPEEDS_DEG_S = (360.0, 300.0, 360.0, 381.0, 388.0, 615.0)
#: Nominal KR 6 R900 sixx chain (joint origin xyz in m, axis) as in the usual ROS description,
#: used when fixtures/robots/kr6_r900.urdf is not there. Joint values equal KUKA axis values.
_KR6_CHAIN = (
    ((0.0, 0.0, 0.400), (0.0, 0.0, -1.0)),
    ((0.025, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.455, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, 0.035), (-1.0, 0.0, 0.0)),
    ((0.420, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.080, 0.0, 0.0), (-1.0, 0.0, 0.0)),
)


# ----------------------------------------------------------------------------------------------
# Nominal kinematics for RIst


def _rot(axis: F64, th: float) -> F64:
    x, y, z = axis
    c, s = math.cos(th), math.sin(th)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def _rpy(r: float, p: float, y: float) -> F64:
    return _rot(np.array([0.0, 0.0, 1.0]), y) @ _rot(np.array([0.0, 1.0, 0.0]), p) @ _rot(np.array([1.0, 0.0, 0.0]), r)


@dataclass(frozen=True, eq=False)
class SerialChain:
    """Forward kinematics of a serial arm: fixed origins (4, 4) and revolute axes (3,) per joint.

    ``fk(q)`` -> (4, 4) T_base_flange for q (n,) in rad; ``tip`` is a fixed (4, 4) after the last joint.
    """

    origins: tuple[F64, ...]
    axes: tuple[F64, ...]
    tip: F64 = field(default_factory=lambda: np.eye(4))

    def fk(self, q: F64) -> F64:
        T = np.eye(4)
        for Tj, ax, th in zip(self.origins, self.axes, q, strict=True):
            J = Tj.copy()
            J[:3, :3] = Tj[:3, :3] @ _rot(ax, float(th))
            T = T @ J
        return T @ self.tip

    @staticmethod
    def kr6_nominal() -> SerialChain:
        origins = []
        for xyz, _ in _KR6_CHAIN:
            T = np.eye(4)
            T[:3, 3] = xyz
            origins.append(T)
        tip = np.eye(4)
        tip[:3, :3] = _rpy(0.0, math.pi / 2, 0.0)  # KUKA $FLANGE: z out of the flange
        return SerialChain(tuple(origins), tuple(np.array(a) for _, a in _KR6_CHAIN), tip)

    @staticmethod
    def from_urdf(path: str | Path, tip_link: str | None = None) -> SerialChain:
        """Chain of revolute joints from the URDF root to ``tip_link`` (default tool0/flange/last link)."""
        root = ET.parse(str(path)).getroot()
        joints = {}
        for j in root.findall("joint"):
            o = j.find("origin")
            xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
            ax = j.find("axis")
            axis = [float(v) for v in (ax.get("xyz", "1 0 0") if ax is not None else "1 0 0").split()]
            T = np.eye(4)
            T[:3, :3] = _rpy(*rpy)
            T[:3, 3] = xyz
            child, parent = j.find("child"), j.find("parent")
            if child is None or parent is None:
                raise ValueError(f"URDF joint {j.get('name')!r} lacks a <child> or <parent>")
            joints[str(child.get("link"))] = (str(parent.get("link")), j.get("type"), T, np.array(axis))
        children = set(joints)
        if tip_link is None:
            tip_link = next((n for n in ("tool0", "flange") if n in children), None)
            if tip_link is None:
                parents = {v[0] for v in joints.values()}
                leaves = [c for c in children if c not in parents]
                tip_link = str(max(leaves, key=lambda c: _depth(joints, c)))
        chain = []
        link = tip_link
        while link in joints:
            chain.append(joints[link])
            link = joints[link][0]
        chain.reverse()
        origins: list[F64] = []
        axes: list[F64] = []
        pending = np.eye(4)
        for _, jtype, T, joint_axis in chain:
            if jtype in ("revolute", "continuous"):
                origins.append(pending @ T)
                axes.append(joint_axis / np.linalg.norm(joint_axis))
                pending = np.eye(4)
            else:
                pending = pending @ T
        return SerialChain(tuple(origins), tuple(axes), pending)


def _depth(joints: dict, link: str) -> int:
    d = 0
    while link in joints:
        link = joints[link][0]
        d += 1
    return d


def R_to_abc_deg(R: F64) -> tuple[float, float, float]:
    """KUKA A, B, C (deg) of a rotation R = Rz(A) Ry(B) Rx(C)."""
    a = math.atan2(R[1, 0], R[0, 0])
    b = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    c = math.atan2(R[2, 1], R[2, 2])
    return a / DEG, b / DEG, c / DEG


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class RsiFaults:
    """Faults to inject. Probabilities are per cycle; jitter delays each send by U(0, jitter_s)."""

    jitter_s: float = 0.0
    drop_to_driver: float = 0.0  # a controller packet is lost on the way
    drop_from_driver: float = 0.0  # a reply is lost on the way back
    drop_cycles: tuple[int, ...] = ()  # cycles (counted from RSI_ON, 0-based) whose packet is lost
    stop_after_s: float | None = None  # RSI_OFF this long (sim time) after RSI_ON
    replies_late: bool = False  # every reply arrives after the cycle's deadline (counted late)


@dataclass(frozen=True)
class KukaSimConfig:
    """The simulated controller's RSI setup; defaults follow ros_rsi.rsi.xml / ros_rsi_ethernet.xml."""

    cycle_s: float = 0.004
    time_scale: float = 1.0  # >1 runs cycles faster than real time (IPOC still steps by cycle_s)
    seed: int = 0
    q_start_deg: tuple[float, ...] = (0.0, -90.0, 90.0, 0.0, 90.0, 0.0)
    correction_mode: str = "absolute"  # RSI_ON(#ABSOLUTE) or "relative"
    holdon: bool | None = None  # HOLDON of the AK inputs; None = True for absolute, False for relative
    max_late_packets: int = 100  # ETHERNET Timeout: consecutive late replies before RSI stops
    reply_window: float = 1.0  # fraction of the cycle after the send in which a reply counts
    correction_limits_deg: tuple[tuple[float, float], ...] = ((-90.0, 90.0),) * 6  # AXISCORR
    joint_limits_deg: tuple[tuple[float, float], ...] = KR6_LIMITS_DEG
    axis_speeds_deg_s: tuple[float, ...] = KR6_SPEEDS_DEG_S
    encoder_noise_deg: float = 0.0005
    precision: int = 4  # ETHERNET Precision: digits sent after the point
    sensor_type: str = "ImFree"
    correction_tag: str = "AK"
    ipoc_start: int | None = None
    urdf: str | None = None  # nominal model for RIst; default fixtures/robots/kr6_r900.urdf or built-in
    bind_host: str = "127.0.0.1"
    record: int = 1 << 17  # cycles of reply latency kept for benchmarks
    keep_replies: int = 64  # raw replies kept for inspection
    shared_state: str | None = None  # name of a mocks.shared_state block to publish the TRUE joints to
    rt_priority: int = 0  # >0: SCHED_FIFO for the cycle thread, as a real controller is real-time


@dataclass
class SimStats:
    cycles: int = 0
    late: int = 0  # the Delay counter
    consecutive_late: int = 0
    lost_to_driver: int = 0
    lost_from_driver: int = 0
    stale_replies: int = 0  # replies whose IPOC was not the current cycle's
    # Replies the simulator itself only looked at after the deadline (its thread was descheduled)
    # though the kernel had them in time (SO_TIMESTAMPNS): on time, as for a controller whose
    # receive is real-time. Counts the simulator's stalls, not the driver's.
    seen_late_arrived_in_time: int = 0
    bad_replies: int = 0
    overspeed: int = 0
    overruns: int = 0  # cycles the simulator itself started late (> 1 cycle behind)
    running: bool = False
    sessions: int = 0
    stop_reason: str = ""


def _driver_target(addr: Any) -> tuple[str, int]:
    if isinstance(addr, tuple):
        return str(addr[0]), int(addr[1])
    s = str(addr)
    u = urlsplit(s if "://" in s else f"x://{s}")
    host = u.hostname or "127.0.0.1"
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    return host, int(u.port or 49152)


# ----------------------------------------------------------------------------------------------
# The controller


class KukaRsiSimulator:
    """The simulated controller loop. Use ``start_kuka_simulator`` rather than this class directly."""

    def __init__(self, driver_addr: Any, config: KukaSimConfig, faults: RsiFaults | None = None,
                 on_state: Callable[[F64], None] | None = None) -> None:
        self.cfg = config
        self.faults = faults or RsiFaults()
        self.target = _driver_target(driver_addr)
        self.on_state = on_state
        self._in_child = False  # set by the child process's entry: "kill" may kill the process
        self.rng = np.random.default_rng(config.seed)
        urdf = config.urdf or (str(FIXTURE_URDF) if FIXTURE_URDF.exists() else None)
        self.chain = SerialChain.from_urdf(urdf) if urdf else SerialChain.kr6_nominal()
        self.n = len(config.q_start_deg)
        self._q = np.asarray(config.q_start_deg, float) * DEG  # true joints, rad
        self._lock = threading.Lock()
        self.stats = SimStats()
        self.latency = np.full(config.record, np.nan)  # reply latency per cycle, s (nan: late/missing)
        # Per cycle, for benchmarks (see timings()): IPOC, the send instant and the reply's arrival
        # at this socket by the kernel's receive timestamp (CLOCK_REALTIME ns; 0: none in time).
        self.cycle_ipoc = np.zeros(config.record, np.int64)
        self.send_ns = np.zeros(config.record, np.int64)
        self.reply_kernel_ns = np.zeros(config.record, np.int64)
        self.reply_seen_ns = np.zeros(config.record, np.int64)
        self.replies: deque[bytes] = deque(maxlen=config.keep_replies)
        self.corrections: deque[tuple[float, ...]] = deque(maxlen=config.record)
        self._closing = False
        self._want_running = True
        self._armed: list[tuple[str, float]] = []  # one-shot faults waiting for the arm to move
        self._lose_next = 0  # packets to the driver still to be lost (an armed "loss")
        self.fired: list[str] = []  # armed faults that fired, in order
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((config.bind_host, 0))
        self.address = self.sock.getsockname()
        # The kernel stamps each reply on arrival, whenever this thread gets to look at it.
        self._kernel_ts = realtime.enable_rx_timestamps(self.sock)
        self.realtime = realtime.not_requested("the simulated KUKA controller's cycle")
        self._shm = None
        self._shm_owner = False
        if config.shared_state:
            from mocks.shared_state import SharedJointState

            try:
                self._shm = SharedJointState.attach(config.shared_state)
            except FileNotFoundError:
                self._shm = SharedJointState.create(config.shared_state, self.n, self._q)
                self._shm_owner = True
        holdon = config.holdon
        self.holdon = (config.correction_mode == "absolute") if holdon is None else holdon
        p = config.precision
        ax = " ".join(f'A{i + 1}="%.{p}f"' for i in range(self.n))
        cart = " ".join(f'{c}="%.{p}f"' for c in "XYZABC")
        self._tmpl = (
            f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {ax}/><ASPos {ax}/>'
            f'<Delay D="%d"/><IPOC>%d</IPOC></Rob>'
        ).encode()

    # -- public (thread-safe) --
    def true_joints(self) -> F64:
        with self._lock:
            return self._q.copy()

    def stop_rsi(self, reason: str = "RSI_OFF") -> None:
        self._want_running = False
        self._stop_reason_req = reason

    def start_rsi(self) -> None:
        self._want_running = True

    ARMED_KINDS = ("loss", "off", "late", "kill")
    MOVING_CYCLES = 10  # an armed fault fires after the arm has moved this many cycles

    def arm_fault(self, kind: str, arg: float = 0.0) -> None:
        """Arm a one-shot fault (ARMED_KINDS, see the module docstring) for the next move."""
        if kind not in self.ARMED_KINDS:
            raise ValueError(f"unknown armed fault {kind!r} (known: {', '.join(self.ARMED_KINDS)})")
        with self._lock:
            self._armed.append((kind, float(arg)))

    def _fire(self, kind: str, arg: float) -> str | None:
        """Fire an armed fault; returns a reason when it ends the session."""
        self.fired.append(kind)
        if kind == "loss":
            self._lose_next = int(arg)
        elif kind == "late":
            self.faults = replace(self.faults, replies_late=True)
        elif kind == "off":
            return "RSI_OFF (injected fault)"
        elif kind == "kill":
            if self._in_child:
                os.kill(os.getpid(), 9)  # SIGKILL: the controller process dies mid-move
            self._closing = True
            return "controller process killed (injected fault)"
        return None

    def close(self) -> None:
        self._closing = True

    def _pose_xyzabc(self, q: F64) -> tuple[float, ...]:
        T = self.chain.fk(q)
        a, b, c = R_to_abc_deg(T[:3, :3])
        return (T[0, 3] * 1000.0, T[1, 3] * 1000.0, T[2, 3] * 1000.0, a, b, c)

    # -- loop --
    def run(self) -> None:
        cfg = self.cfg
        sock = self.sock
        perf = time.perf_counter
        wall = cfg.cycle_s / cfg.time_scale
        if cfg.rt_priority > 0:  # this thread only; the process's memory locked when it is the simulator's own
            self.realtime = realtime.make_realtime(cfg.rt_priority, "the simulated KUKA controller's cycle",
                                                   lock_memory=self._in_child)
            if not self.realtime.scheduler:
                self.stats.stop_reason = f"rt_priority {cfg.rt_priority} not granted"
        try:
            while not self._closing:
                if not self._want_running:
                    time.sleep(wall)
                    continue
                self._session(sock, perf, wall)
        finally:
            sock.close()
            if self._shm is not None:
                self._shm.close()
                if self._shm_owner:
                    self._shm.unlink()

    def _session(self, sock: socket.socket, perf: Callable[[], float], wall: float) -> None:  # noqa: C901 -- kept whole (issue 10): the branches are the real-time cycle itself (send, reply deadline, axes, stops); steps would add calls to every cycle
        """RSI_ON ... until stopped (late packets, a fault, a limit or stop_rsi())."""
        cfg = self.cfg
        n = self.n
        st = self.stats
        st.sessions += 1
        st.running = True
        st.stop_reason = ""
        st.consecutive_late = 0
        st.late = 0
        q_ref = self.true_joints()  # pose at RSI_ON (ASPos), rad
        ref_deg = q_ref / DEG
        rsol = self._pose_xyzabc(q_ref)
        corr = np.zeros(n)  # total correction held, deg
        last_in = np.zeros(n)  # last correction input (for HOLDON)
        lo = np.array([a for a, _ in cfg.correction_limits_deg])
        hi = np.array([b for _, b in cfg.correction_limits_deg])
        jlo = np.array([a for a, _ in cfg.joint_limits_deg]) * DEG
        jhi = np.array([b for _, b in cfg.joint_limits_deg]) * DEG
        vstep = np.asarray(cfg.axis_speeds_deg_s, float) * DEG * cfg.cycle_s
        ipoc_step = max(1, round(cfg.cycle_s * 1000.0))
        ipoc = cfg.ipoc_start if cfg.ipoc_start is not None else int(self.rng.integers(10**6, 10**9))
        relative = cfg.correction_mode == "relative"
        tag_ak = cfg.correction_tag
        # Warm the per-cycle code paths so RSI_ON's first cycle is not slower than the others.
        self._tmpl % (*self._pose_xyzabc(q_ref), *rsol, *(ref_deg + self.rng.normal(0.0, 1e-9, n)), *ref_deg, 0, 0)
        t_tick = perf()
        t_on = t_tick
        k = 0
        rec = self.latency
        moving_for = 0
        time_ns = time.time_ns
        recv_stamped = self._recv_stamped
        while not self._closing:
            f = self.faults  # read every cycle: set_faults takes effect in a running session
            if not self._want_running:
                self._end(getattr(self, "_stop_reason_req", "RSI_OFF"))
                return
            if f.stop_after_s is not None and (t_tick - t_on) * cfg.time_scale >= f.stop_after_s:
                self._end(f"RSI_OFF after {f.stop_after_s:g} s (scheduled fault)")
                return
            # 1) send this cycle's state at the tick (+ jitter)
            t_send = t_tick + (self.rng.uniform(0.0, f.jitter_s) if f.jitter_s > 0 else 0.0)
            dt = t_send - perf()
            if dt > 0:
                time.sleep(dt)
            with self._lock:
                q = self._q.copy()
            q_meas = q / DEG
            if cfg.encoder_noise_deg > 0:
                q_meas = q_meas + self.rng.normal(0.0, cfg.encoder_noise_deg, n)
            pkt = self._tmpl % (*self._pose_xyzabc(q), *rsol, *q_meas, *ref_deg, st.late, ipoc)
            lost = k in f.drop_cycles or (f.drop_to_driver > 0 and self.rng.random() < f.drop_to_driver)
            if self._lose_next > 0:
                self._lose_next -= 1
                lost = True
            ts = perf()
            ts_ns = time_ns()
            if ts - t_send > 0.25 * wall:  # the simulator itself was late: do not charge it to the driver
                st.overruns += 1
                t_tick += ts - t_send
            if lost:
                st.lost_to_driver += 1
            else:
                try:
                    sock.sendto(pkt, self.target)
                except OSError:
                    pass
            # 2) wait for the reply with this IPOC until the deadline. The deadline is judged by the
            # reply's arrival (the kernel's timestamp), not by when this thread got to look: past it,
            # the replies already in the socket are still read, and those that arrived in time count.
            deadline = t_tick + wall * cfg.reply_window
            deadline_ns = ts_ns + int((deadline - ts) * 1e9)
            got: np.ndarray | None = None
            if k < rec.size:
                self.cycle_ipoc[k], self.send_ns[k] = ipoc, ts_ns
            while True:
                rem = deadline - perf()
                sock.settimeout(rem if rem > 0 else 0.0)
                try:
                    data, t_arr = recv_stamped()
                except (TimeoutError, BlockingIOError):
                    break
                except ConnectionRefusedError:  # ICMP port unreachable: nobody listens yet
                    continue
                tr = perf()
                if t_arr > deadline_ns:
                    continue  # arrived after the deadline: late (the next cycle will not want it either)
                try:
                    r_ipoc, vals = self._parse_reply(data, tag_ak)
                except ValueError:
                    st.bad_replies += 1
                    continue
                if r_ipoc != ipoc:
                    st.stale_replies += 1
                    continue
                if f.drop_from_driver > 0 and self.rng.random() < f.drop_from_driver:
                    st.lost_from_driver += 1
                    continue
                if f.replies_late:  # it arrives, but after the deadline: the controller has moved on
                    continue
                got = vals
                if k < rec.size:
                    rec[k] = tr - ts
                    self.reply_kernel_ns[k], self.reply_seen_ns[k] = t_arr, time_ns()
                if tr > deadline:  # in time, but this thread only got to it after the deadline
                    st.seen_late_arrived_in_time += 1
                self.replies.append(data)
                break
            # 3) the corrections move the axes
            if got is None:
                st.late += 1
                st.consecutive_late += 1
                inp = last_in if self.holdon else np.zeros(n)
            else:
                st.consecutive_late = 0
                inp = got
            last_in = inp
            corr = np.clip(corr + inp if relative else inp.copy(), lo, hi)
            self.corrections.append(tuple(corr))
            q_cmd = q_ref + corr * DEG
            step = np.clip(q_cmd - q, -vstep, vstep)
            if np.any(np.abs(q_cmd - q) > vstep + 1e-12):
                st.overspeed += 1
            q_new = q + step
            bad = np.flatnonzero((q_new < jlo) | (q_new > jhi))
            q_new = np.clip(q_new, jlo, jhi)
            with self._lock:
                self._q = q_new
            if self.on_state is not None:
                self.on_state(q_new)
            if self._shm is not None:
                from mocks.shared_state import FLAG_MOVING, FLAG_POWERED, FLAG_PROGRAM_RUNNING

                moving = bool(np.any(step != 0.0))
                flags = FLAG_POWERED | FLAG_PROGRAM_RUNNING | (FLAG_MOVING if moving else 0)
                self._shm.write(q_new, step / cfg.cycle_s, (t_tick - t_on) * cfg.time_scale, flags)
            st.cycles += 1
            k += 1
            ipoc += ipoc_step
            if self._armed:
                moving_for = moving_for + 1 if bool(np.any(step != 0.0)) else 0
                if moving_for >= self.MOVING_CYCLES:
                    with self._lock:
                        kind, arg = self._armed.pop(0)
                    moving_for = 0
                    why = self._fire(kind, arg)
                    if why:
                        self._end(why)
                        return
            if bad.size:
                i = int(bad[0])
                self._end(f"software limit switch A{i + 1} at {q_new[i] / DEG:.3f} deg: RSI stopped")
                return
            if st.consecutive_late >= cfg.max_late_packets:
                self._end(
                    f"RSI stopped: {st.consecutive_late} late replies in a row from "
                    f"{self.target[0]}:{self.target[1]} (ETHERNET Timeout {cfg.max_late_packets})"
                )
                return
            t_tick += wall
            if perf() - t_tick > wall:  # fell more than a cycle behind: resynchronise
                st.overruns += 1
                t_tick = perf()

    def _recv_stamped(self) -> tuple[bytes, int]:
        """One datagram and its arrival (CLOCK_REALTIME ns: the kernel's timestamp, else now)."""
        if not self._kernel_ts:
            return self.sock.recv(65536), time.time_ns()
        data, anc, _flags, _addr = self.sock.recvmsg(65536, 64)
        if anc:
            sec, nsec = realtime.TIMESPEC.unpack_from(anc[0][2])
            return data, sec * 1_000_000_000 + nsec
        return data, time.time_ns()

    @staticmethod
    def _parse_reply(data: bytes, tag: str) -> tuple[int, np.ndarray]:
        """Parse ``<Sen Type=..><AK A1.. /><IPOC>n</IPOC></Sen>`` strictly (it must be well-formed XML)."""
        try:
            root = ET.fromstring(data)
        except ET.ParseError as e:
            raise ValueError(str(e)) from e
        el = root.find(tag)
        ip = root.find("IPOC")
        if root.tag != "Sen" or el is None or ip is None or ip.text is None:
            raise ValueError("not an RSI reply")
        vals = np.array([float(el.get(f"A{i + 1}", "0")) for i in range(6)])
        return int(ip.text.strip()), vals

    def _end(self, reason: str) -> None:
        self.stats.running = False
        self.stats.stop_reason = reason
        self._want_running = False


# ----------------------------------------------------------------------------------------------
# Handles


class KukaSimHandle:
    """A running simulator on a thread of this process."""

    def __init__(self, sim: KukaRsiSimulator) -> None:
        self._sim = sim
        self.address = sim.address
        self._thread = threading.Thread(target=sim.run, name="kuka-rsi-sim", daemon=True)
        self._thread.start()

    def true_joints(self) -> F64:
        """(6,) true joint positions in rad."""
        return self._sim.true_joints()

    def stats(self) -> SimStats:
        return replace(self._sim.stats)

    def latencies(self) -> F64:
        """Reply latency (s) per cycle since RSI_ON of the current session; nan where late or missing."""
        return self._sim.latency[: min(self._sim.stats.cycles, self._sim.latency.size)].copy()

    def timings(self) -> dict[str, np.ndarray]:
        """Per cycle of the current session (int64 arrays): ``ipoc``, ``send_ns`` (the packet about
        to be sent), ``reply_kernel_ns`` (the reply's arrival at this socket, kernel timestamp; 0
        where none came in time) and ``reply_seen_ns`` (when the simulator's thread read it).
        CLOCK_REALTIME ns, comparable with the driver's ``RsiStats`` timestamps."""
        n = min(self._sim.stats.cycles, self._sim.latency.size)
        s = self._sim
        return {"ipoc": s.cycle_ipoc[:n].copy(), "send_ns": s.send_ns[:n].copy(),
                "reply_kernel_ns": s.reply_kernel_ns[:n].copy(), "reply_seen_ns": s.reply_seen_ns[:n].copy(),
                "kernel_timestamps": np.array([s._kernel_ts])}

    def realtime_status(self) -> dict[str, object]:
        """What the cycle thread's real-time request (``rt_priority``) got."""
        return self._sim.realtime.to_dict()

    def replies(self) -> list[bytes]:
        """The last raw replies received in time (oldest first)."""
        return list(self._sim.replies)

    def corrections(self) -> list[tuple[float, ...]]:
        """Total correction held after each cycle, deg."""
        return list(self._sim.corrections)

    def stop_rsi(self, reason: str = "RSI_OFF") -> None:
        """Stop RSI now: the packets cease (like RSI_OFF or a controller error)."""
        self._sim.stop_rsi(reason)

    def start_rsi(self) -> None:
        """RSI_ON again from the current pose (a new session: corrections restart at zero)."""
        self._sim.start_rsi()

    def set_faults(self, faults: RsiFaults) -> None:
        """New faults, in effect from the next cycle (also in a running session)."""
        self._sim.faults = faults

    def arm_fault(self, kind: str, arg: float = 0.0) -> None:
        """A one-shot fault mid-move (KukaRsiSimulator.arm_fault)."""
        self._sim.arm_fault(kind, arg)

    def fired(self) -> list[str]:
        return list(self._sim.fired)

    def wait_stopped(self, timeout_s: float) -> bool:
        t = time.monotonic() + timeout_s
        while time.monotonic() < t:
            if self._sim.stats.sessions and not self._sim.stats.running:
                return True
            time.sleep(0.005)
        return False

    def close(self) -> None:
        self._sim.close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> KukaSimHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _child_main(fd: int, spec: str) -> None:
    """Entry of the simulator's child process: serve the handle's methods over the inherited socket."""
    conn = Connection(fd)
    kw = json.loads(spec)
    sim = KukaRsiSimulator(tuple(kw["driver"]), KukaSimConfig(**_tuplify(kw["cfg"])), RsiFaults(**_tuplify(kw["faults"])))
    sim._in_child = True
    if sim.cfg.rt_priority > 1:  # the pipe thread shares the GIL with the cycle thread: no inversion
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sim.cfg.rt_priority - 1))
        except (OSError, AttributeError):
            pass
    gc.freeze()  # the imports' objects out of the collector's sight (a full collection: 5-20 ms)
    h = KukaSimHandle(sim)
    conn.send(("ready", h.address))
    while True:
        try:
            cmd, args = conn.recv()
        except (EOFError, OSError):
            break
        if cmd == "close":
            h.close()
            conn.send(None)
            break
        if cmd == "set_faults":
            h.set_faults(RsiFaults(**args[0]))
            conn.send(None)
        else:
            conn.send(getattr(h, cmd)(*args))
    h.close()


def _tuplify(d: dict) -> dict:
    """JSON turns tuples into lists: turn them back (the configs are frozen, hashable dataclasses)."""
    def tup(v: Any) -> Any:
        return tuple(tup(x) for x in v) if isinstance(v, list) else v
    return {k: tup(v) for k, v in d.items()}


class KukaSimProcess:
    """A running simulator in a child process (same methods as KukaSimHandle, over a socket pair).

    The child is ``python -m mocks.kuka_rsi`` (not multiprocessing's spawn, which would re-run the
    caller's main script), so it has its own GIL and scheduler slot, like a real controller.
    """

    def __init__(self, driver_addr: Any, cfg: KukaSimConfig, faults: RsiFaults) -> None:
        a, b = socket.socketpair()
        spec = json.dumps({"driver": list(_driver_target(driver_addr)), "cfg": asdict(cfg), "faults": asdict(faults)})
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "mocks.kuka_rsi", "--child", str(b.fileno()), spec],
            pass_fds=(b.fileno(),), env=env, cwd=root,
        )
        b.close()
        self._sock = a
        self._conn = Connection(os.dup(a.fileno()))
        a.close()
        if not self._conn.poll(30.0):
            self._proc.kill()
            raise RuntimeError("KUKA RSI simulator process did not start")
        _tag, self.address = self._conn.recv()
        self._plock = threading.Lock()

    def _call(self, cmd: str, *args: Any) -> Any:
        with self._plock:
            self._conn.send((cmd, args))
            return self._conn.recv()

    def true_joints(self) -> F64:
        return self._call("true_joints")

    def stats(self) -> SimStats:
        return self._call("stats")

    def latencies(self) -> F64:
        return self._call("latencies")

    def replies(self) -> list[bytes]:
        return self._call("replies")

    def timings(self) -> dict[str, np.ndarray]:
        return self._call("timings")

    def realtime_status(self) -> dict[str, object]:
        return self._call("realtime_status")

    def corrections(self) -> list[tuple[float, ...]]:
        return self._call("corrections")

    def stop_rsi(self, reason: str = "RSI_OFF") -> None:
        self._call("stop_rsi", reason)

    def start_rsi(self) -> None:
        self._call("start_rsi")

    def set_faults(self, faults: RsiFaults) -> None:
        self._call("set_faults", asdict(faults))

    def arm_fault(self, kind: str, arg: float = 0.0) -> None:
        self._call("arm_fault", kind, arg)

    def fired(self) -> list[str]:
        return self._call("fired")

    def alive(self) -> bool:
        return self._proc.poll() is None

    def wait_stopped(self, timeout_s: float) -> bool:
        return self._call("wait_stopped", timeout_s)

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._call("close")
            except (EOFError, OSError):
                pass
        else:
            self._proc.wait()
            try:
                self._proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._conn.close()

    def __enter__(self) -> KukaSimProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_kuka_simulator(
    driver_addr: Any,
    *,
    cycle_s: float = 0.004,
    time_scale: float = 1.0,
    seed: int = 0,
    faults: RsiFaults | None = None,
    process: bool = False,
    on_state: Callable[[F64], None] | None = None,
    **config: Any,
) -> KukaSimHandle | KukaSimProcess:
    """Start a simulated KR C4 sending RSI to ``driver_addr`` ("kuka-rsi://host:port", "host:port" or a tuple).

    RSI starts at once (the driver should already listen). ``config`` takes the other
    ``KukaSimConfig`` fields (q_start_deg, correction_mode, max_late_packets, ...). ``process=True``
    runs it in a child process (``on_state`` is then not available).
    """
    cfg = KukaSimConfig(cycle_s=cycle_s, time_scale=time_scale, seed=seed, **config)
    faults = faults or RsiFaults()
    if process:
        if on_state is not None:
            raise ValueError("on_state needs process=False (use a shared-memory state across processes)")
        return KukaSimProcess(driver_addr, cfg, faults)
    return KukaSimHandle(KukaRsiSimulator(driver_addr, cfg, faults, on_state))


def serve_forever(driver_addr: Any = "kuka-rsi://127.0.0.1:49152", *, restart_after_s: float | None = 2.0,
                  report_every_s: float = 1.0, print_fn: Callable[[str], None] = print, **kwargs: Any) -> None:
    """Run the simulator in the foreground (``station sim kuka``) until Ctrl-C.

    When RSI stops (late replies, a limit) it is started again after ``restart_after_s``, as an
    operator restarting the KRL program would; None leaves it stopped.
    """
    h = start_kuka_simulator(driver_addr, **kwargs)
    target = _driver_target(driver_addr)
    print_fn(f"KUKA RSI simulator {h.address[0]}:{h.address[1]} -> driver {target[0]}:{target[1]}, "
             f"cycle {kwargs.get('cycle_s', 0.004) * 1000:g} ms")
    stopped_at: float | None = None
    try:
        while True:
            time.sleep(report_every_s)
            s = h.stats()
            q = h.true_joints() / DEG
            print_fn(f"cycles {s.cycles}  Delay {s.late}  running {s.running}  q_deg "
                     + " ".join(f"{x:8.3f}" for x in q) + (f"  [{s.stop_reason}]" if s.stop_reason else ""))
            if not s.running and restart_after_s is not None:
                stopped_at = stopped_at or time.monotonic()
                if time.monotonic() - stopped_at >= restart_after_s:
                    h.start_rsi()
                    stopped_at = None
    except KeyboardInterrupt:
        pass
    finally:
        h.close()


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        # Run from the importable module, not __main__, so pickled results name mocks.kuka_rsi classes.
        from mocks.kuka_rsi import _child_main as child_main

        child_main(int(sys.argv[2]), sys.argv[3])
    else:
        addr = sys.argv[1] if len(sys.argv) > 1 else "kuka-rsi://127.0.0.1:49152"
        serve_forever(addr)
