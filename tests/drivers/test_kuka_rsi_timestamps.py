"""The RSI reply latency measured on the kernel's receive timestamps (SO_TIMESTAMPNS), on both sides
of the link: the driver records, per cycle, when the controller's packet reached its socket, when
its thread had it and when its reply left; the simulated controller judges the deadline by when a
reply reached *its* socket, so a stall of the simulator's own thread is not charged to the driver."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers import realtime
from drivers.kuka_rsi import KukaRsiRobot
from mocks.kuka_rsi import KukaRsiSimulator, KukaSimConfig, KukaSimHandle, start_kuka_simulator

pytestmark = pytest.mark.skipif(not realtime.SO_TIMESTAMPNS, reason="kernel receive timestamps are Linux-only here")


def test_per_cycle_timestamps_line_up_across_both_processes():
    robot = KukaRsiRobot("kuka-rsi://127.0.0.1:0", backend="process", loss_timeout_s=1.0)
    sim = None
    try:
        port = robot.listen()
        sim = start_kuka_simulator(f"127.0.0.1:{port}", process=True, seed=3, max_late_packets=10**9)
        robot.connect()
        time.sleep(0.6)
        tim = sim.timings()
        st = robot.stats()
    finally:
        robot.close()
        if sim is not None:
            sim.close()
    assert st.kernel_timestamps and bool(tim["kernel_timestamps"][0])
    ipoc = np.frombuffer(st.cycle_ipoc, np.int64)
    rx_k, rx_u, sent = (np.frombuffer(a, np.int64) for a in (st.rx_kernel_ns, st.rx_user_ns, st.sent_ns))
    assert ipoc.size == st.packets > 50
    assert np.all(np.diff(ipoc) == 4)  # oldest first, one per 4 ms cycle, nothing lost on loopback
    assert np.all(rx_k <= rx_u) and np.all(rx_u <= sent)  # arrival, then the thread has it, then the reply
    # The same cycles on the controller's side (joined on IPOC): the packet left the controller
    # before it reached the driver, and the reply reached the controller after the driver's thread
    # had the packet (on loopback it arrives within the driver's sendto, so before that returns).
    got = tim["reply_kernel_ns"] > 0
    common, i_sim, i_drv = np.intersect1d(tim["ipoc"][got], ipoc, return_indices=True)
    assert common.size > 0.9 * got.sum() > 40
    assert np.all(tim["send_ns"][got][i_sim] <= rx_k[i_drv])
    assert np.all(tim["reply_kernel_ns"][got][i_sim] >= rx_u[i_drv])
    assert np.all(tim["reply_seen_ns"][got][i_sim] >= tim["reply_kernel_ns"][got][i_sim])
    wire_ms = (tim["reply_kernel_ns"][got][i_sim] - rx_k[i_drv]) / 1e6
    assert 0.0 < np.median(wire_ms) < 4.0


def test_a_stall_of_the_simulator_itself_is_not_a_late_reply():
    """The simulated controller's thread is held up before it looks for the reply (as when the
    machine deschedules it); the driver, in its own process, has answered in time meanwhile. The
    reply counts as on time (it reached the controller's socket in time) and is counted as the
    simulator's own stall, while the latency seen by its thread says > 4 ms."""
    robot = KukaRsiRobot("kuka-rsi://127.0.0.1:0", backend="process", loss_timeout_s=1.0)
    sim = None
    try:
        port = robot.listen()
        core = KukaRsiSimulator(f"127.0.0.1:{port}", KukaSimConfig(seed=4, max_late_packets=10**9))
        real = core._recv_stamped
        stalls: list[int] = []

        def stalled_recv() -> tuple[bytes, int]:
            if core.stats.cycles in (60, 90) and len(stalls) < 2 and core.stats.cycles not in stalls:
                stalls.append(core.stats.cycles)
                time.sleep(0.006)  # past this cycle's deadline (4 ms after its send)
            return real()

        core._recv_stamped = stalled_recv  # type: ignore[method-assign]
        sim = KukaSimHandle(core)  # on a thread of this process
        robot.connect()
        deadline = time.monotonic() + 10.0
        while core.stats.cycles < 120 and time.monotonic() < deadline:
            time.sleep(0.05)
        st = sim.stats()
        lat = sim.latencies()
        tim = sim.timings()
    finally:
        robot.close()
        if sim is not None:
            sim.close()
    assert stalls == [60, 90]
    assert st.seen_late_arrived_in_time >= 2  # the two stalls, and any the machine added
    for k in stalls:
        assert lat[k] > 0.004  # what the stalled thread saw ...
        assert 0 < tim["reply_kernel_ns"][k] - tim["send_ns"][k] < 4_000_000  # ... the reply was there in time
    assert st.late <= st.cycles - np.isfinite(lat).sum()  # Delay counts only cycles without a reply in time
    assert np.isfinite(lat[stalls]).all()
