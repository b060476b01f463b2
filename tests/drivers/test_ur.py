"""drivers/ur.py on the REAL ur_rtde 1.6.5 bindings against mocks/ur_controller.py over loopback.

Every test goes through ur_rtde's C++ clients and the simulator's sockets (dashboard 29999, RTDE
30004, script 30003); the simulator runs in its own process on its own 127.0.0.x address. Truth
(the simulated arm's joints, its program state) comes from the simulator's control channel.
"""

from __future__ import annotations

import random
import time

import numpy as np
import pytest

from calib import se3
from drivers.errors import ConnectionLostError, DriverError, DriverTimeoutError, ProtectiveStopError
from drivers.protocols import MotionHandle, Robot
from drivers.registry import open_robot
from drivers.ur import URConfig, URRobot
from mocks.ur_controller import URFaults, ports_free, start_ur_simulator

TIME_SCALE = 5.0  # simulated seconds per wall second
_rng = random.SystemRandom()
_started = []


def start_sim(**kw):
    """A simulator on a free 127.0.0.x (other suites may hold some addresses)."""
    kw.setdefault("time_scale", TIME_SCALE)
    for _ in range(30):
        host = f"127.0.0.{_rng.randint(60, 250)}"
        if not ports_free(host):
            continue
        try:
            h = start_ur_simulator(host, **kw)
        except RuntimeError:
            continue
        _started.append(h)
        return h
    raise RuntimeError("no free 127.0.0.x address for a UR simulator")


def wait_still(sim, timeout_s: float = 2.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = sim.control.status()
        if not st["moving"] or time.monotonic() > deadline:
            return st
        time.sleep(0.01)


def truth(sim) -> np.ndarray:
    return np.asarray(sim.control.status()["q"])


@pytest.fixture(scope="module")
def sim():
    h = start_sim()
    h.home_q = truth(h)  # where the arm starts: the moveL tests set off from here
    yield h
    h.stop()


@pytest.fixture
def at_home(sim, robot):
    """The module's arm back at its start pose: the moveL tests' lines are offsets from the pose
    they start at, and the tests before them leave the arm wherever a timed stop caught it (a line
    from there can leave the reach, and the controller then stops the program: seen once, 3 tests)."""
    robot.move_joints(sim.home_q, speed=1.0, accel=1.4, timeout_s=10.0)
    return robot


@pytest.fixture(scope="module")
def robot(sim):
    r = open_robot(sim.address)
    r.connect()
    r.enable_motion()
    yield r
    r.close()


@pytest.fixture
def fresh():
    """Fresh simulators (with faults) and robots; stopped and closed after the test."""
    made = []

    def make(faults=None, robot_options=None, enable=True, **sim_kw):
        h = start_sim(faults=faults, **sim_kw)
        r = URRobot(h.address, **(robot_options or {}))
        made.append((h, r))
        r.connect()
        if enable:
            r.enable_motion()
        return h, r

    yield make
    for h, r in made:
        try:
            r.close()
        finally:
            h.stop()


def test_connect_and_read(sim, robot):
    assert isinstance(robot, Robot)
    q = robot.read_joints()
    st = sim.control.status()
    assert q.shape == (6,)
    # actual_q = true q + encoder noise (1e-5 rad)
    assert np.max(np.abs(q - np.asarray(st["q"]))) < 1e-4
    assert robot.joint_names()[0] == "shoulder_pan_joint"
    assert np.all(robot.read_joint_velocities() == 0.0)
    T = robot.read_flange_pose()
    assert se3.is_rigid(T)
    # The controller's TCP pose is its nominal FK of the reported joints (UR5e, flange = TCP).
    from mocks.world import SimWorld

    T_nominal = SimWorld.create("ur5e", 0).nominal_T_base_flange(robot.read_joints())
    assert np.max(np.abs(T[:3, 3] - T_nominal[:3, 3])) < 1e-4
    assert se3.rotation_angle(T[:3, :3].T @ T_nominal[:3, :3]) < 1e-4
    s = robot.state()
    assert s.connected and not s.moving and not s.protective_stop and s.motion_enabled and s.program_running
    assert "robot_mode RUNNING" in s.detail and "safety_mode NORMAL" in s.detail
    t1 = robot.read_timestamp()
    time.sleep(0.05)
    assert robot.read_timestamp() - t1 == pytest.approx(0.05 * TIME_SCALE, abs=0.1)  # the controller clock, scaled


def test_read_only_connection_refuses_motion(sim):
    r = URRobot(sim.address)
    try:
        r.connect()
        before = truth(sim)
        uploads = sim.control.status()["script_uploads"]
        with pytest.raises(DriverError, match="enable_motion") as e:
            r.move_joints(before + 0.1, 0.5, 0.5, 5.0)
        assert sim.address in str(e.value)
        with pytest.raises(DriverError, match="enable_motion"):
            r.move_joints_async(before + 0.1, 0.5, 0.5)
        r.stop()  # safe and a no-op when read-only
        assert r.state().motion_enabled is False
        st = sim.control.status()
        assert st["script_uploads"] == uploads  # nothing was sent to the script port
        assert np.array_equal(np.asarray(st["q"]), before)
    finally:
        r.close()


def test_movej_arrives_with_trapezoid_duration(sim, robot):
    q0 = robot.read_joints()
    target = q0.copy()
    target[0] += 1.0
    target[3] -= 0.4
    v, a = 1.0, 1.4
    t_wall = time.monotonic()
    m = robot.move_joints_async(target, v, a)
    m.wait(10.0)
    wall = time.monotonic() - t_wall
    assert m.done() and m.progress() == 1.0
    # reported joints within 1e-4 rad of the target; the simulated truth exactly there
    assert np.max(np.abs(robot.read_joints() - target)) < 1e-4
    assert np.max(np.abs(truth(sim) - target)) < 1e-9
    # synchronised trapezoid on the largest joint travel: d/v + v/a (d*a > v^2: it cruises)
    d = float(np.max(np.abs(target - q0)))
    expected = d / v + v / a
    # Controller clock: never faster than the speed/acceleration caps allow. Handshake cycles and
    # the driver's polling (x TIME_SCALE) come on top and grow with machine load, so there is no
    # upper bound: the wait() above already failed if the move never finished.
    assert m.duration_s >= expected - 0.02
    assert wall >= expected / TIME_SCALE - 0.02
    # and the blocking form lands back on the start
    robot.move_joints(q0, v, a, timeout_s=10.0)
    assert np.max(np.abs(truth(sim) - q0)) < 1e-9


def test_async_move_reports_progress_then_stopj_stops_it(sim, robot):
    q0 = robot.read_joints()
    target = q0.copy()
    target[0] += 2.0
    m = robot.move_joints_async(target, 1.0, 1.4)
    assert isinstance(m, MotionHandle)
    seen = []
    while m.progress() < 0.3:
        assert not m.done()
        seen.append(m.progress())
        time.sleep(0.01)
    assert len(seen) >= 3 and np.all(np.diff(seen) >= 0) and 0.0 <= seen[0] < 0.3
    assert robot.state().moving
    robot.stop()
    assert m.done() and m.stopped
    st = sim.control.status()
    assert not st["moving"]
    s = (np.asarray(st["q"])[0] - q0[0]) / 2.0
    assert 0.3 < s < 0.8  # braked mid-way (2 rad/s^2 from <= 1 rad/s: <= 0.25 rad more)
    assert m.progress() == pytest.approx(s, abs=1e-3)
    m.wait(1.0)  # returns at once: the move ended (stopped on request is not a fault)
    robot.move_joints(q0, 1.0, 1.4, 10.0)


def test_stop_script_then_moves_restart_it(sim, robot):
    uploads = sim.control.status()["script_uploads"]
    robot.stop_script()
    st = sim.control.status()
    assert st["runtime_state"] == "STOPPED" and st["program"] is None
    assert robot.state().program_running is False
    q0 = robot.read_joints()
    target = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    robot.move_joints(target, 1.0, 1.4, 10.0)  # the driver re-uploads ur_rtde's control script
    st = sim.control.status()
    assert st["script_uploads"] == uploads + 1 and st["runtime_state"] == "PLAYING"
    assert np.max(np.abs(np.asarray(st["q"]) - target)) < 1e-9
    robot.move_joints(q0, 1.0, 1.4, 10.0)


def test_speed_and_acceleration_caps_are_enforced_in_the_driver(sim, robot):
    q = robot.read_joints()
    movej_before = sim.control.status()["command_counts"].get("movej", 0)
    with pytest.raises(DriverError, match=r"joint speed 2 rad/s refused \(cap 1.05"):
        robot.move_joints(q + 0.1, 2.0, 1.0, 5.0)
    with pytest.raises(DriverError, match="acceleration 5 rad/s\\^2 refused"):
        robot.move_joints_async(q + 0.1, 0.5, 5.0)
    with pytest.raises(DriverError, match="outside the joint range"):
        robot.move_joints(q + 7.0, 0.5, 0.5, 5.0)
    with pytest.raises(DriverError, match="6 finite joint angles"):
        robot.move_joints(q[:5], 0.5, 0.5, 5.0)
    assert sim.control.status()["command_counts"].get("movej", 0) == movej_before  # nothing reached the controller
    assert np.max(np.abs(truth(sim) - q)) < 1e-4
    slow = URRobot(sim.address, max_joint_speed=0.5)
    assert slow.config.max_joint_speed == 0.5


def test_protective_stop_mid_move_then_recovery(fresh):
    sim, robot = fresh(faults=URFaults(protective_stop_at_fraction=0.4))
    q0 = robot.read_joints()
    target = q0.copy()
    target[1] += 1.0
    with pytest.raises(ProtectiveStopError) as e:
        robot.move_joints(target, 1.0, 1.4, 10.0)
    msg = str(e.value)
    assert "PROTECTIVE_STOP" in msg and sim.address in msg and "protective stop" in msg
    st = wait_still(sim)  # the driver reports at once; the arm is still braking then
    s = (np.asarray(st["q"])[1] - q0[1]) / 1.0
    assert 0.4 <= s < 0.6 and not st["moving"]  # stopped where the fault hit (10 rad/s^2 braking)
    assert st["safety_mode"] == "PROTECTIVE_STOP" and st["runtime_state"] == "PAUSED"
    assert robot.state().protective_stop
    with pytest.raises(ProtectiveStopError):  # refused before anything is sent
        robot.move_joints(q0, 1.0, 1.4, 10.0)
    # The controller refuses to unlock within 5 s (controller time) of the stop.
    with pytest.raises(DriverError, match="Cannot unlock protective stop until 5s"):
        robot.unlock_protective_stop()
    time.sleep(5.2 / TIME_SCALE)
    robot.unlock_protective_stop()
    assert sim.control.status()["safety_mode"] == "NORMAL"
    robot.move_joints(target, 1.0, 1.4, 10.0)  # program restarted by the driver
    assert np.max(np.abs(truth(sim) - target)) < 1e-9


def test_dropped_connection_reconnects(fresh):
    sim, robot = fresh(robot_options={"reconnect_delay_s": 0.3})
    q = robot.read_joints()
    sim.control.drop(down_for_s=0.4)  # every socket closed, listeners down for 0.4 s
    time.sleep(0.1)
    q_after = robot.read_joints()  # reconnects within the bounded attempts
    assert np.max(np.abs(q_after - q)) < 1e-4
    assert robot.state().connected
    target = q.copy()
    target[2] += 0.3
    robot.move_joints(target, 1.0, 1.4, 10.0)  # the control interface is back too
    assert np.max(np.abs(truth(sim) - target)) < 1e-9
    assert any("DROP" in e for e in sim.control.status()["events"])


def test_dropped_connection_for_good_raises_connection_lost(fresh):
    sim, robot = fresh(robot_options={"reconnect_attempts": 2, "reconnect_delay_s": 0.2})
    robot.read_joints()
    sim.control.drop(down_for_s=30.0)
    time.sleep(0.1)
    t0 = time.monotonic()
    with pytest.raises(ConnectionLostError) as e:
        robot.read_joints()
    assert time.monotonic() - t0 < 6.0  # bounded: 2 attempts, 0.2 s apart (generous for a loaded machine)
    assert sim.address in str(e.value) and "30004" in str(e.value) and "2 attempts" in str(e.value)
    assert robot.state().connected is False
    with pytest.raises(ConnectionLostError):
        robot.move_joints(np.zeros(6), 0.5, 0.5, 1.0)


def test_drop_mid_move_is_reported(fresh):
    sim, robot = fresh(faults=URFaults(drop_at_fraction=0.3, down_for_s=30.0),
                       robot_options={"reconnect_attempts": 1})
    q0 = robot.read_joints()
    target = q0.copy()
    target[0] += 1.0
    with pytest.raises(ConnectionLostError, match=sim.address):
        robot.move_joints(target, 1.0, 1.4, 10.0)


def test_slow_controller_times_out(fresh):
    sim, robot = fresh(robot_options={"command_timeout_s": 1.0})
    q0 = robot.read_joints()
    sim.control.set_faults(command_delay_s=8.0)  # the control program acts 8 s late on every command
    t0 = time.monotonic()
    with pytest.raises(DriverTimeoutError) as e:
        robot.move_joints(q0 + 0.2, 1.0, 1.4, 10.0)
    elapsed = time.monotonic() - t0
    assert 1.0 <= elapsed < 6.0  # the driver's 1 s, not ur_rtde's 300 s (+ the abort, on a loaded machine)
    assert "did not acknowledge moveJ within 1 s" in str(e.value) and sim.address in str(e.value)
    st = sim.control.status()
    assert st["runtime_state"] == "STOPPED"  # aborted from the dashboard
    assert np.max(np.abs(np.asarray(st["q"]) - q0)) < 1e-4  # and it never moved
    # once the controller is quick again the driver restarts the program and moves
    sim.control.set_faults(command_delay_s=0.0)
    deadline = time.monotonic() + 5.0
    while True:
        try:
            robot.move_joints(q0 + 0.2, 1.0, 1.4, 10.0)
            break
        except DriverError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    assert np.max(np.abs(truth(sim) - (q0 + 0.2))) < 1e-9


def test_slow_dashboard_times_out(fresh):
    sim, robot = fresh(enable=False)
    sim.control.set_faults(dashboard_delay_s=3.0)  # beyond ur_rtde's 2.5 s dashboard read deadline
    t0 = time.monotonic()
    with pytest.raises(DriverTimeoutError, match=f"UR {sim.address}: dashboard unlock protective stop"):
        robot.unlock_protective_stop()
    assert time.monotonic() - t0 < 6.0  # ur_rtde's 2.5 s deadline or the driver's 3 s, whichever first
    sim.control.set_faults(dashboard_delay_s=0.0)
    robot.unlock_protective_stop()  # the dashboard connection is made anew


def test_move_slower_than_its_timeout_is_stopped(sim, robot):
    q0 = robot.read_joints()
    target = q0.copy()
    target[0] += 1.5
    with pytest.raises(DriverTimeoutError, match=r"did not finish within 0\.2 s"):
        robot.move_joints(target, 1.0, 1.4, timeout_s=0.2)  # needs ~0.43 s wall
    st = sim.control.status()
    assert not st["moving"] and abs(np.asarray(st["q"])[0] - target[0]) > 0.1
    robot.move_joints(q0, 1.0, 1.4, 10.0)


def test_late_packages_are_detected_and_recovered(fresh):
    sim, robot = fresh(enable=False, robot_options={"stale_after_s": 0.3, "reconnect_delay_s": 0.2})
    robot.read_joints()
    sim.control.stall(1.0)  # the controller sends no data for 1 s, sockets stay open
    time.sleep(0.5)
    t0 = time.monotonic()
    robot.read_joints()  # stale -> a new receive interface, whose first package comes after the stall
    assert time.monotonic() - t0 < 2.5
    ts = robot.read_timestamp()
    deadline = time.monotonic() + 1.0
    while robot.read_timestamp() <= ts:  # data flows again on the new connection
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_command_refusal_is_a_driver_error(fresh):
    sim, robot = fresh(faults=URFaults(refuse_commands=("movej",)))
    q0 = robot.read_joints()
    with pytest.raises(DriverError) as e:
        robot.move_joints(q0 + 0.1, 0.5, 0.5, 5.0)
    assert type(e.value) is DriverError
    msg = str(e.value)
    # The program state is named (RTDE's runtime_state may lag the dashboard by a cycle or two on a
    # loaded machine, so either source saying STOPPED will do).
    assert "refused moveJ" in msg and "STOPPED" in msg and sim.address in msg
    assert "movej: refused" in sim.control.status()["last_error"]


def test_local_mode_refuses_enable_motion(fresh):
    sim, robot = fresh(faults=URFaults(remote_control=False), enable=False)
    with pytest.raises(DriverError, match="local mode"):
        robot.enable_motion()
    assert sim.control.status()["script_uploads"] == 0
    assert robot.read_joints().shape == (6,)  # read-only still works


def test_power_on_through_the_dashboard(fresh):
    sim, robot = fresh(powered=False, enable=False)
    with pytest.raises(DriverError, match="robot mode is POWER_OFF"):
        robot.enable_motion()
    robot.config = URConfig.from_options(robot.config, power_on=True)
    robot.enable_motion()  # power on, brake release, wait RUNNING, upload the script
    st = sim.control.status()
    assert st["robot_mode"] == "RUNNING" and st["runtime_state"] == "PLAYING"
    q0 = robot.read_joints()
    robot.move_joints(q0 - 0.2, 1.0, 1.4, 10.0)
    assert np.max(np.abs(truth(sim) - (q0 - 0.2))) < 1e-4


def test_address_and_options():
    r = open_robot("ur://127.0.0.9?max_joint_speed=0.5&power_on=1")
    assert isinstance(r, URRobot) and r.host == "127.0.0.9"
    assert r.config.max_joint_speed == 0.5 and r.config.power_on is True
    with pytest.raises(DriverError, match="ports are fixed"):
        URRobot("ur://127.0.0.9:30004")
    with pytest.raises(DriverError, match="unknown UR driver option"):
        URRobot("ur://127.0.0.9", speed=1.0)
    with pytest.raises(DriverError, match="not of the form"):
        URRobot("ur://")


def test_connecting_to_nothing_is_connection_lost():
    host = next(f"127.0.0.{i}" for i in range(251, 255) if ports_free(f"127.0.0.{i}"))
    r = URRobot(f"ur://{host}", connect_timeout_s=1.0)
    with pytest.raises(ConnectionLostError, match=host):
        r.connect()
    r.close()


# ---------------------------------------------------------------------------------------- moveL


def _offset(T, dp, rotvec=(0.0, 0.0, 0.0)):
    """T moved by dp (m, base frame) and turned by rotvec (rad, flange frame)."""
    out = T.copy()
    out[:3, 3] += np.asarray(dp, float)
    out[:3, :3] = T[:3, :3] @ se3.rotvec_to_R(np.asarray(rotvec, float))
    return out


def _segment_distance(p, a, b):
    d = b - a
    s = np.clip((p - a) @ d / (d @ d), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * d)))


def _sim_nominal_flange(sim):
    from mocks.world import SimWorld

    return SimWorld.create("ur5e", 0).nominal_T_base_flange(truth(sim))


def test_movel_arrives_on_a_straight_line(sim, robot, at_home):
    T0 = robot.read_flange_pose()
    target = _offset(T0, [0.08, -0.06, 0.05], [0.0, 0.1, 0.05])
    L = float(np.linalg.norm(target[:3, 3] - T0[:3, 3]))
    v, a = 0.1, 0.5
    m = robot.move_linear_async(target, v, a)
    samples = []
    while not m.done():
        samples.append(robot.read_flange_pose())
        time.sleep(0.002)
    m.wait(5.0)
    assert len(samples) >= 20  # the move lasts ~0.33 s wall
    P = np.array([T[:3, 3] for T in samples])
    dist = [_segment_distance(p, T0[:3, 3], target[:3, 3]) for p in P]
    assert max(dist) < 1e-3  # on the line (in fact ~1e-5: encoder noise)
    s = (P - T0[:3, 3]) @ (target[:3, 3] - T0[:3, 3]) / L**2
    assert s[0] < 0.3 and s[-1] > 0.7 and np.all(np.diff(s) > -1e-3)  # sampled along it, forwards
    # the orientation is slerped with the same fraction
    w = se3.R_to_rotvec(T0[:3, :3].T @ target[:3, :3])
    for T, si in zip(samples, s, strict=True):
        R_line = T0[:3, :3] @ se3.rotvec_to_R(np.clip(si, 0, 1) * w)
        assert se3.rotation_angle(R_line.T @ T[:3, :3]) < 2e-3
    T = robot.read_flange_pose()
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 1e-4
    assert se3.rotation_angle(T[:3, :3].T @ target[:3, :3]) < 1e-3
    T_true = _sim_nominal_flange(sim)  # the simulated joints themselves, no encoder noise
    assert np.linalg.norm(T_true[:3, 3] - target[:3, 3]) < 1e-6
    # trapezoid on the path length: L/v + v/a when it cruises (L*a > v^2); no upper bound (CI load)
    expected = L / v + v / a
    assert m.duration_s >= expected - 0.02
    assert sim.control.status()["command_counts"].get("movel", 0) >= 1
    robot.move_linear(T0, 0.25, 1.2, timeout_s=10.0)  # the blocking form, back to the start
    T = robot.read_flange_pose()
    assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) < 1e-4
    assert se3.rotation_angle(T[:3, :3].T @ T0[:3, :3]) < 1e-3


def test_rotation_dominated_movel_is_paced_in_rad_per_s(sim, robot, at_home):
    T0 = robot.read_flange_pose()
    target = _offset(T0, [0.005, 0.0, 0.0], [0.0, 0.0, 0.6])  # 5 mm, 0.6 rad
    v, a = 0.2, 1.0
    m = robot.move_linear_async(target, v, a)
    m.wait(10.0)
    expected = 0.6 / v + v / a  # the angle paces it (by the length it would take 0.2 s)
    assert m.duration_s >= expected - 0.02
    T = robot.read_flange_pose()
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 1e-4
    assert se3.rotation_angle(T[:3, :3].T @ target[:3, :3]) < 1e-3
    robot.move_linear(T0, 0.25, 1.2, timeout_s=10.0)


def test_async_movel_progress_then_stopl_stops_on_the_line(sim, robot, at_home):
    T0 = robot.read_flange_pose()
    target = _offset(T0, [-0.1, 0.12, 0.0])
    L = float(np.linalg.norm(target[:3, 3] - T0[:3, 3]))
    counts = sim.control.status()["command_counts"]
    m = robot.move_linear_async(target, 0.2, 1.0)
    assert isinstance(m, MotionHandle)
    seen = []
    while m.progress() < 0.3:
        assert not m.done()
        seen.append(m.progress())
        time.sleep(0.005)
    assert len(seen) >= 3 and np.all(np.diff(seen) >= -1e-3)
    assert robot.state().moving
    robot.stop()  # stopL at linear_stop_decel (1 m/s^2)
    assert m.done() and m.stopped
    st = wait_still(sim)
    assert not st["moving"]
    after = st["command_counts"]
    assert after.get("stopl", 0) == counts.get("stopl", 0) + 1 and after.get("stopj", 0) == counts.get("stopj", 0)
    T = robot.read_flange_pose()
    assert _segment_distance(T[:3, 3], T0[:3, 3], target[:3, 3]) < 1e-3  # braked along the line
    s = float((T[:3, 3] - T0[:3, 3]) @ (target[:3, 3] - T0[:3, 3]) / L**2)
    # from <= 0.2 m/s at 1 m/s^2: at most 0.02 m (0.13 of the line) beyond where it was stopped
    assert 0.3 < s < 0.3 + 0.02 / L + 0.15
    assert m.progress() == pytest.approx(s, abs=2e-3)
    robot.move_linear(T0, 0.25, 1.2, timeout_s=10.0)


def test_unreachable_line_is_refused_before_moving(sim, robot, at_home):
    T0 = robot.read_flange_pose()
    q_before = truth(sim)
    far = _offset(T0, [1.0, 0.0, 0.0])  # beyond the UR5e's 0.85 m reach
    with pytest.raises(DriverError) as e:
        robot.move_linear(far, 0.25, 1.2, timeout_s=10.0)
    assert type(e.value) is DriverError
    assert "refused moveL" in str(e.value) and sim.address in str(e.value)
    st = sim.control.status()
    assert "movel:" in st["last_error"] and st["runtime_state"] == "STOPPED"  # a runtime error, as on a real one
    assert np.array_equal(np.asarray(st["q"]), q_before)  # not one joint moved
    # the driver restarts the control program for the next move
    near = _offset(T0, [0.0, 0.0, 0.03])
    robot.move_linear(near, 0.25, 1.2, timeout_s=10.0)
    assert np.linalg.norm(robot.read_flange_pose()[:3, 3] - near[:3, 3]) < 1e-4
    robot.move_linear(T0, 0.25, 1.2, timeout_s=10.0)


def test_line_through_the_base_is_refused_although_both_ends_are_reachable(sim, robot, at_home):
    """Both poses are reachable, the straight line between them passes the shoulder axis."""
    from calib.ik import Chain, solve_ik
    from mocks.world import SimWorld

    T0 = robot.read_flange_pose()
    other = T0.copy()
    other[:2, 3] = -T0[:2, 3]  # the mirror position across the base axis (same height, orientation)
    w = SimWorld.create("ur5e", 0)
    chain = Chain(w.nominal_model, w.base_frame, w.flange_frame)
    assert solve_ik(chain, other, truth(sim), restarts=20).success  # reachable on its own
    q_before = truth(sim)
    with pytest.raises(DriverError, match="refused moveL"):
        robot.move_linear(other, 0.25, 1.2, timeout_s=10.0)
    assert np.array_equal(truth(sim), q_before)
    assert "movel:" in sim.control.status()["last_error"]


def test_linear_caps_are_enforced_in_the_driver(sim, robot, at_home):
    T0 = robot.read_flange_pose()
    target = _offset(T0, [0.0, 0.0, 0.02])
    st = sim.control.status()
    before = st["command_counts"].get("movel", 0), st["script_uploads"]
    with pytest.raises(DriverError, match=r"linear speed 0.5 m/s refused \(cap 0.25 m/s\)"):
        robot.move_linear(target, 0.5, 1.0, 5.0)
    with pytest.raises(DriverError, match=r"linear acceleration 5 m/s\^2 refused"):
        robot.move_linear_async(target, 0.1, 5.0)
    with pytest.raises(DriverError, match="rigid"):
        robot.move_linear(target * 1.01, 0.1, 1.0, 5.0)
    with pytest.raises(DriverError, match="linear speed"):
        robot.move_linear(target, -0.1, 1.0, 5.0)
    st = sim.control.status()
    assert (st["command_counts"].get("movel", 0), st["script_uploads"]) == before  # nothing was sent
    assert URRobot(sim.address, max_linear_speed=0.1).config.max_linear_speed == 0.1


def test_simulator_processes_are_gone_and_ports_free():
    """Every simulator this module started has exited and released its ports."""
    for h in _started:
        h.stop()
        assert not h.alive() and h.process.returncode is not None
    for h in _started:
        assert ports_free(h.host), h.host


VANISH = r"""
import sys, time
from drivers.errors import ConnectionLostError
from drivers.ur import URRobot
from mocks.ur_controller import start_ur_simulator
h = start_ur_simulator(sys.argv[1], time_scale=5.0)
r = URRobot(h.address, reconnect_attempts=1)
r.connect(); r.enable_motion(); r.read_joints()
h.stop()                     # the controller vanishes under a connected, motion-enabled driver
time.sleep(0.3)
try:
    r.read_joints()
    print("no error")
except ConnectionLostError as e:
    print("lost:", e)
r.close()
leftover = URRobot(h.address)  # never closed: the exit hook closes it
print("clean")
"""


def test_controller_vanishing_never_aborts_the_process():
    """ur_rtde's destructors abort the process (std::terminate) on a dead link; the driver
    disposes of its interfaces so a station survives its controller disappearing."""
    import subprocess
    import sys

    host = next(f"127.0.0.{i}" for i in (_rng.randint(60, 250) for _ in range(50)) if ports_free(f"127.0.0.{i}"))
    out = subprocess.run([sys.executable, "-c", VANISH, host], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "lost: UR ur://" + host in out.stdout and out.stdout.strip().endswith("clean")

