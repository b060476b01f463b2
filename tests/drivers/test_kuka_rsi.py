"""KUKA RSI driver against raw UDP and against the loopback controller simulator (real RSI XML)."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from drivers.errors import ConnectionLostError, DriverError, MoveRefusedError
from drivers.kuka_rsi import KukaRsiRobot, _RsiCore
from drivers.registry import open_robot
from mocks.kuka_rsi import RsiFaults, start_kuka_simulator
from mocks.motion import Trapezoid

DEG = math.pi / 180.0
HOME_DEG = np.array([0.0, -90.0, 90.0, 0.0, 90.0, 0.0])


def rob_packet(ipoc: int, delay: int = 0, aspos=HOME_DEG, aipos=HOME_DEG) -> bytes:
    ax = lambda v: " ".join(f'A{i + 1}="{x:.4f}"' for i, x in enumerate(v))  # noqa: E731
    return (
        '<Rob Type="KUKA"><RIst X="445.0000" Y="0.0000" Z="810.0000" A="180.0000" B="0.0000" C="180.0000"/>'
        f"<AIPos {ax(aipos)}/><ASPos {ax(aspos)}/><Delay D=\"{delay}\"/><IPOC>{ipoc}</IPOC></Rob>"
    ).encode()


@pytest.fixture
def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    yield s
    s.close()


def exchange(s: socket.socket, port: int, pkt: bytes) -> bytes:
    s.sendto(pkt, ("127.0.0.1", port))
    return s.recv(4096)


def _robot(backend: str = "process", **opts) -> KukaRsiRobot:
    return KukaRsiRobot("kuka-rsi://127.0.0.1:0", backend=backend, **opts)


@pytest.fixture
def rig(request):
    """A driver (own process) and a simulated controller (thread) running RSI at 4 ms."""
    kw = getattr(request, "param", {})
    # Loss is declared after 0.5 s of silence, not 0.1 s: this simulator is not real-time, and a
    # loaded 2-core machine can stall it longer than a real controller ever would.
    robot = _robot(**{"loss_timeout_s": 0.5, **kw.get("driver", {})})
    port = robot.listen()
    sim = start_kuka_simulator(f"127.0.0.1:{port}", seed=3, **kw.get("sim", {}))
    try:
        robot.connect()
        robot.enable_motion()
        yield robot, sim
    finally:
        robot.close()
        sim.close()


# ---------------------------------------------------------------------------------- bytes on the wire


def test_reply_bytes_echo_ipoc_and_format_corrections(udp):
    robot = _robot()
    port = robot.listen()
    try:
        r = exchange(udp, port, rob_packet(123456789))
        assert r == (
            b'<Sen Type="ImFree"><AK A1="0.0000" A2="0.0000" A3="0.0000" A4="0.0000" A5="0.0000" A6="0.0000"/>'
            b"<IPOC>123456789</IPOC></Sen>"
        )
        robot.connect()
        assert np.allclose(robot.read_joints(), HOME_DEG * DEG)
        # A move's corrections are the synchronised trapezoid sampled at whole cycles (cycle count
        # from IPOC), absolute from the RSI start pose: compare with an independent profile.
        robot.enable_motion()
        target = HOME_DEG + [2.0, -1.0, 0.5, 0.0, 0.0, 4.0]
        robot.move_joints_async(target * DEG, speed=0.5, accel=2.0)
        ref = Trapezoid.plan(np.zeros(6), (target - HOME_DEG) * DEG, 0.0, 0.5, 2.0)
        for k in range(1, 6):
            r = exchange(udp, port, rob_packet(123456789 + 4 * k))
            c, _ = ref.sample(k * 0.004)
            want = " ".join(f'A{i + 1}="{x / DEG:.4f}"' for i, x in enumerate(c))
            assert r == f'<Sen Type="ImFree"><AK {want}/><IPOC>{123456789 + 4 * k}</IPOC></Sen>'.encode()
    finally:
        robot.close()


def test_reply_format_follows_configuration(udp):
    robot = _robot(
        "thread", sensor_type="CalibStation", correction_tag="AKorr", decimals=6, extra_reply_xml="<Stop>0</Stop>"
    )
    port = robot.listen()
    try:
        r = exchange(udp, port, rob_packet(42))
        assert r == (
            b'<Sen Type="CalibStation"><AKorr A1="0.000000" A2="0.000000" A3="0.000000" A4="0.000000" '
            b'A5="0.000000" A6="0.000000"/><Stop>0</Stop><IPOC>42</IPOC></Sen>'
        )
    finally:
        robot.close()


def test_relative_mode_sends_increments_that_sum_to_the_move(udp):
    robot = _robot("thread", correction_mode="relative")
    port = robot.listen()
    try:
        exchange(udp, port, rob_packet(1000))
        robot.connect()
        robot.enable_motion()
        target = HOME_DEG + [3.0, 0.0, -1.5, 0.0, 0.0, 0.0]
        h = robot.move_joints_async(target * DEG, speed=1.0, accel=5.0)
        total = np.zeros(6)
        k = 1
        while not h.done() and k < 500:
            r = exchange(udp, port, rob_packet(1000 + 4 * k)).decode()
            vals = [float(r.split(f'A{i}="')[1].split('"')[0]) for i in range(1, 7)]
            total += vals
            assert max(abs(v) for v in vals) <= 0.5 + 1e-9  # per-cycle limit
            k += 1
        assert h.done()
        assert np.allclose(total, target - HOME_DEG, atol=1e-9)
    finally:
        robot.close()


def test_registry_builds_the_driver_from_its_address():
    robot = open_robot("kuka-rsi://127.0.0.1:49999?correction_mode=relative&decimals=5&backend=thread")
    assert isinstance(robot, KukaRsiRobot)
    assert robot.config.correction_mode == "relative" and robot.config.decimals == 5
    assert robot.config.port == 49999 and robot.backend == "thread"
    with pytest.raises(DriverError, match="unknown KUKA RSI option 'bogus'"):
        open_robot("kuka-rsi://127.0.0.1:49999?bogus=1")


# ---------------------------------------------------------------------------------- moves


def test_move_arrives_with_all_axes_finishing_together(rig):
    robot, sim = rig
    start = robot.read_joints()
    target = (HOME_DEG + [20.0, 10.0, -15.0, 30.0, -25.0, 40.0]) * DEG
    t0 = time.monotonic()
    robot.move_joints(target, speed=1.5, accel=6.0, timeout_s=5.0)
    elapsed = time.monotonic() - t0
    assert np.allclose(sim.true_joints(), target, atol=1e-4 * DEG)  # AK quantum is 1e-4 deg
    assert np.allclose(robot.read_joints(), target, atol=0.01 * DEG)
    # The profile the controller executed: every axis at the same path fraction each cycle.
    corr = np.array(sim.corrections())
    d = target / DEG - HOME_DEG  # corrections are absolute from the RSI start pose (ASPos)
    frac = corr / d  # (cycles, 6)
    moving = (frac.min(axis=1) > 1e-3) & (frac.max(axis=1) < 1 - 1e-3)
    assert moving.sum() > 50
    assert np.all(np.ptp(frac[moving], axis=1) < 1e-4 / np.abs(d).min())  # within the 1e-4 deg quantum
    done_at = [int(np.argmax(np.abs(frac[:, i] - 1.0) < 1e-5)) for i in range(6)]
    assert max(done_at) - min(done_at) <= 1
    # Duration is the planned trapezoid's, not stretched: counted in the controller's 4 ms cycles
    # (wall time on a loaded machine says more about the machine than about the profile).
    T = Trapezoid.plan(start, target, 0.0, 1.5, 6.0).t_total
    began = int(np.argmax(frac.max(axis=1) > 0.0))
    assert abs((max(done_at) - began + 1) * 0.004 - T) <= 2 * 0.004
    assert T <= elapsed < T + 5.0  # and the call returned once the arm arrived, not before
    assert not robot.state().moving and robot.state().connected


def test_async_move_reports_progress_and_state(rig):
    robot, _sim = rig
    target = (HOME_DEG + [0.0, 0.0, 0.0, 0.0, 0.0, 30.0]) * DEG
    h = robot.move_joints_async(target, speed=1.0, accel=4.0)  # 0.65 s
    seen = []
    while not h.done():
        seen.append((h.progress(), robot.state().moving))
        time.sleep(0.03)
    h.wait(1.0)
    p = [x for x, _ in seen]
    assert len(p) > 10 and p == sorted(p) and 0.0 <= p[0] < 0.2 and 0.8 < p[-1] <= 1.0
    assert all(m for _, m in seen[:-1]) and h.progress() == 1.0 and not robot.state().moving
    with pytest.raises(DriverError, match="a move is under way"):
        h2 = robot.move_joints_async(HOME_DEG * DEG, 1.0, 4.0)
        robot.move_joints_async(target, 1.0, 4.0)
    h2.wait(2.0)


def test_flange_pose_is_rist_in_metres_and_kuka_abc(rig):
    robot, sim = rig
    q = (HOME_DEG + [35.0, 20.0, -30.0, 40.0, -50.0, 60.0]) * DEG
    robot.move_joints(q, speed=2.0, accel=8.0, timeout_s=5.0)
    T = robot.read_flange_pose()
    T_true = sim._sim.chain.fk(sim.true_joints())  # the simulator's nominal model, as a matrix
    assert np.allclose(T[:3, 3], T_true[:3, 3], atol=2e-7)  # 1e-4 mm on the wire
    assert np.allclose(T[:3, :3], T_true[:3, :3], atol=1e-5)


@pytest.mark.parametrize(
    "target_offset_deg, speed, pattern",
    [
        ([100.0, 0, 0, 0, 0, 0], 1.0, r"axis A1 would need a total correction of 100\.0000 deg"),
        ([0, 0, 0, 0, 0, 0], 1.0, None),  # sanity: a no-op move is accepted
        ([0, 0, -40.0, 0, 0, 0], 3.0, r"axis A3 would change by 0\.6\d+ deg per 4 ms cycle \(limit 0\.5"),
        ([0, 140.0, 0, 0, 0, 0], 1.0, r"axis A2 target 50\.0000 deg outside its joint limits \[-190, 45\]"),
    ],
)
def test_move_beyond_limits_is_refused_before_any_correction(rig, target_offset_deg, speed, pattern):
    robot, sim = rig
    q0 = sim.true_joints()
    target = (HOME_DEG + target_offset_deg) * DEG
    if pattern is None:
        robot.move_joints(target, speed, 4.0, timeout_s=2.0)
        return
    with pytest.raises(DriverError, match=pattern) as e:
        robot.move_joints_async(target, speed=speed, accel=1000.0)
    assert type(e.value) is MoveRefusedError  # a caller may skip the target: nothing moved
    time.sleep(0.05)
    assert np.all(np.array(sim.corrections()) == 0.0)  # nothing but zero corrections went out
    assert np.array_equal(sim.true_joints(), q0)
    assert all(b'A1="0.0000"' in r and b'A3="0.0000"' in r for r in sim.replies())


@pytest.mark.parametrize(
    "rig",
    [
        {"sim": {"faults": RsiFaults(drop_to_driver=0.08, drop_from_driver=0.08)}},
        {"sim": {"faults": RsiFaults(drop_to_driver=0.08, drop_from_driver=0.08), "correction_mode": "relative"},
         "driver": {"correction_mode": "relative"}},
    ],
    indirect=True,
    ids=["absolute", "relative"],
)
def test_packet_loss_does_not_make_the_target_drift(rig):
    robot, sim = rig
    start = sim.true_joints()
    target = (HOME_DEG + [15.0, -12.0, 10.0, -20.0, 18.0, 25.0]) * DEG
    for q in (target, start, target):  # three moves: errors would accumulate
        robot.move_joints(q, speed=1.5, accel=6.0, timeout_s=5.0)
        assert np.allclose(sim.true_joints(), q, atol=1e-4 * DEG)
    s, st = sim.stats(), robot.stats()
    assert s.lost_to_driver > 10 and s.lost_from_driver > 10
    assert st.missed_packets == s.lost_to_driver
    # The driver knew which replies were lost: it learns of a lost reply from the Delay of the
    # controller's NEXT packet, so a loss in the last cycle before the snapshots may not be known yet.
    assert st.replies_not_applied >= s.lost_from_driver - 1
    # No correction step ever exceeded the per-cycle limit, despite the re-sends.
    corr = np.array(sim.corrections())
    assert np.abs(np.diff(corr, axis=0)).max() <= 0.5 + 1e-9
    # ... and the axes stayed on the straight joint-space path while catching up (all three moves
    # run along the same line, so every axis is at the same fraction of it in every cycle).
    d = target / DEG - HOME_DEG
    assert np.ptp(corr / d, axis=1).max() < 1.01e-4 / np.abs(d).min()


# ---------------------------------------------------------------------------------- faults


def test_controller_stop_fails_the_move_naming_the_address(rig):
    robot, sim = rig
    target = (HOME_DEG + [30.0, 0, 0, 0, 0, 0]) * DEG
    h = robot.move_joints_async(target, speed=0.5, accel=2.0)
    time.sleep(0.2)
    sim.stop_rsi()
    with pytest.raises(ConnectionLostError) as e:
        h.wait(3.0)
    assert robot.address in str(e.value) and "stopped sending" in str(e.value)
    st = robot.state()
    assert not st.connected and "RSI stopped by controller" in st.detail
    with pytest.raises(ConnectionLostError, match=robot.address):
        robot.read_joints()
    with pytest.raises(ConnectionLostError, match=robot.address):
        robot.move_joints(target, 0.5, 2.0, 1.0)
    # RSI_ON again: a new session from the pose where it stopped, and moves work again.
    sim.start_rsi()
    robot.connect()
    robot.move_joints(target, speed=1.0, accel=4.0, timeout_s=5.0)
    assert np.allclose(sim.true_joints(), target, atol=1e-4 * DEG)


def test_stop_decelerates_within_limits(rig):
    robot, sim = rig
    start = sim.true_joints()
    target = (HOME_DEG + [60.0, 0, 0, 0, 0, -60.0]) * DEG
    h = robot.move_joints_async(target, speed=1.0, accel=3.0)
    time.sleep(0.5)  # at cruise speed (reached after 0.33 s)
    n0 = len(sim.corrections())
    robot.stop()
    with pytest.raises(DriverError, match="stopped before reaching its target"):
        h.wait(1.0)
    time.sleep(0.05)
    corr = np.array(sim.corrections())
    steps = np.abs(np.diff(corr[:, 0]))  # deg per cycle of A1
    v0, a = steps[n0 - 2], 3.0 / DEG * 0.004**2  # speed when stop() was called, decel in deg/cycle^2
    # Speed only falls after stop(). A reply that is late on a loaded machine makes the controller
    # hold one cycle and catch up the next: leave out exactly those two steps (the simulator
    # records which cycles got no reply in time; step j moves into cycle j + 1).
    late = np.isnan(sim.latencies()[: len(corr)])
    keep = np.ones(len(steps), bool)
    for c in np.flatnonzero(late[1:]):
        keep[c : c + 2] = False
    after = steps[n0 - 2 :][keep[n0 - 2 :]]
    assert after.size > 40 and np.all(np.diff(after) <= 1.01e-4)  # 1e-4 deg: the AK quantum
    assert steps[-5:].max() == 0.0 and steps.max() <= 0.5 + 1e-9  # at rest (we slept 12 cycles)
    braking = abs(corr[-1, 0] - corr[n0 - 1, 0])
    assert braking <= v0**2 / (2 * a) + 10 * v0  # v^2/2a plus a few cycles until the request lands
    q = sim.true_joints()
    assert 0.3 < (q[0] - start[0]) / (target[0] - start[0]) < 0.9  # stopped short, in between
    assert not robot.state().moving


def test_late_replies_are_counted_and_the_controller_stops_after_n(monkeypatch):
    fast_handle = _RsiCore._handle
    slow_mode = [False]

    def late_handle(self, pkt, peer):  # a driver that takes longer than the 4 ms cycle
        if slow_mode[0]:
            time.sleep(0.006)
        return fast_handle(self, pkt, peer)

    monkeypatch.setattr(_RsiCore, "_handle", late_handle)
    slow = _robot("thread")
    port = slow.listen()
    sim = start_kuka_simulator(f"127.0.0.1:{port}", seed=1, max_late_packets=25)
    try:
        slow.connect()
        time.sleep(0.1)
        base = sim.stats().late  # 0, barring a scheduling hiccup on a loaded machine
        assert base <= 2 and sim.stats().running
        slow_mode[0] = True
        assert sim.wait_stopped(3.0)
        s = sim.stats()
        assert s.late == base + 25 and "25 late replies in a row" in s.stop_reason
        deadline = time.monotonic() + 2.0
        while slow.state().connected and time.monotonic() < deadline:
            time.sleep(0.01)
        st = slow.state()
        assert not st.connected and slow.address in st.detail
        assert "replies were late" in st.detail  # the driver saw Delay climbing before the stop
        assert base + 10 <= slow.stats().controller_delay <= base + 25
    finally:
        slow.close()
        sim.close()


def test_joint_envelope_is_the_start_pose_plus_the_correction_limits(rig):
    robot, _sim = rig
    lo, hi = robot.joint_envelope()
    cfg = robot.config
    ref = HOME_DEG  # the simulator's RSI start pose
    corr = np.asarray(cfg.correction_limits_deg)
    lim = np.asarray(cfg.joint_limits_deg)
    assert np.allclose(lo / DEG, np.maximum(lim[:, 0], ref + corr[:, 0]), atol=1e-3)
    assert np.allclose(hi / DEG, np.minimum(lim[:, 1], ref + corr[:, 1]), atol=1e-3)
    # a target just inside is accepted, one just outside is refused before anything moves
    inside = hi.copy()
    inside[[0, 1, 2, 3, 5]] = (HOME_DEG * DEG)[[0, 1, 2, 3, 5]]
    inside[4] = min(hi[4], (HOME_DEG[4] + 20) * DEG)
    robot.move_joints(inside, 1.5, 6.0, timeout_s=5.0)
    outside = robot.read_joints()
    outside[0] = hi[0] + 0.01
    with pytest.raises(MoveRefusedError):
        robot.move_joints_async(outside, 1.0, 4.0)
