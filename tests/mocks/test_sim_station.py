"""The simulated station: the in-process controller moves like a UR-style arm on a scaled clock
(timing, read-only until enabled, limits, ringing, stop, protective stop), the camera renders
the TRUE pose (recovered by PnP to sub-mm), and the config fixture matches the world."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from calib import se3
from calib.observations import Observation, observe
from drivers.errors import DriverError, ProtectiveStopError
from drivers.registry import open_camera, open_robot
from mocks.motion import SimClock
from mocks.sim_camera import SimCamera
from mocks.sim_robot import Ringing, SimRobot
from mocks.sim_station import build_sim_station, register_sim_schemes, sim_config_toml, world_for
from station.acquire import move_time_estimate
from station.config import load_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world():
    return world_for("ur5e", 3)


def _robot(world, time_scale=20.0, **kw) -> SimRobot:
    r = SimRobot("sim://ur5e?seed=3", world.joint_names, world.q_home, world.lower, world.upper,
                 clock=SimClock(time_scale), encoder=world.encoder_reading, fk_nominal=world.nominal_T_base_flange, **kw)
    r.connect()
    return r


def test_read_only_until_enable_motion(world):
    r = _robot(world)
    with pytest.raises(DriverError, match="read-only"):
        r.move_joints(world.q_home + 0.1, 1.0, 1.0, 5.0)
    assert r.commands == []
    assert np.allclose(r.true_joints(), world.q_home)
    r.enable_motion()
    r.move_joints(world.q_home + 0.1, 1.0, 1.0, 10.0)
    assert np.allclose(r.true_joints(), world.q_home + 0.1, atol=1e-3)


def test_move_takes_the_trapezoid_time_and_reports_motion_as_it_happens(world):
    r = _robot(world, time_scale=10.0, ringing=Ringing(gain_s2=0.0))
    r.enable_motion()
    target = world.q_home + np.array([0.6, -0.3, 0.2, 0.0, 0.1, 0.4])
    v, a = 1.05, 1.4
    expected = move_time_estimate(0.6, v, a)  # leading joint 0.6 rad -> triangular, 1.31 s
    t0 = r.clock.now()
    h = r.move_joints_async(target, v, a)
    seen = []
    while not h.done():
        seen.append((r.clock.now() - t0, r.read_joints()[0] - world.q_home[0], h.progress()))
        time.sleep(0.005)
    took = r.clock.now() - t0
    h.wait(1.0)
    assert abs(took - expected) < 0.05 * expected + 0.05
    # Intermediate readings: the joint moves monotonically and passes through the middle.
    d = np.array([s[1] for s in seen])
    assert len(d) > 10 and np.all(np.diff(d) > -1e-4)
    assert np.any((d > 0.2) & (d < 0.4))
    # Encoder readings at rest: true + noise (std 1e-5 rad).
    reads = np.array([r.read_joints() for _ in range(200)])
    assert np.allclose(reads.mean(0), target, atol=5e-6)
    assert 0.5e-5 < reads.std(0).mean() < 2e-5


def test_speed_and_accel_are_clamped_to_the_controller_maxima(world):
    r = _robot(world, time_scale=50.0, ringing=Ringing(gain_s2=0.0))
    r.enable_motion()
    h = r.move_joints_async(world.q_home + np.r_[1.0, np.zeros(5)], 100.0, 1000.0)
    assert r.commands[-1][1:] == (r.max_speed, r.max_accel)
    assert abs(h.duration - move_time_estimate(1.0, r.max_speed, r.max_accel)) < 1e-6


def test_controller_refuses_targets_outside_its_limits(world):
    r = _robot(world)
    r.enable_motion()
    q = world.q_home.copy()
    q[2] = world.upper[2] + 0.1
    with pytest.raises(DriverError, match=r"elbow_joint.*outside the controller limits"):
        r.move_joints_async(q, 1.0, 1.0)
    assert r.commands == []


def test_settling_ringing_decays_below_the_threshold(world):
    r = _robot(world, time_scale=10.0)
    r.enable_motion()
    r.move_joints(world.q_home + np.r_[0.5, 0.3, 0, 0, 0, 0], 1.05, 1.4, 10.0)
    # The vibration model is sampled at simulated times after the stop, not at whatever wall time
    # this (possibly loaded) machine reaches the assertions.
    amp = r._ring_amp
    assert np.max(np.abs(r.ringing.at(amp, 0.01)[1])) > 2e-3  # right after the move the arm rings
    assert np.max(np.abs(r.ringing.at(amp, 0.5)[1])) < 2e-4  # and half a second later it is still
    r.clock.sleep(0.5)
    assert np.max(np.abs(r.true_state()[1])) < 2e-4


def test_stop_brakes_along_the_path(world):
    r = _robot(world, time_scale=10.0)
    r.enable_motion()
    target = world.q_home + np.r_[1.0, 0, 0, 0, 0, 0]
    h = r.move_joints_async(target, 1.0, 2.0)
    r.clock.sleep(0.8)  # cruising
    r.stop()
    with pytest.raises(DriverError, match="stopped before reaching"):
        h.wait(5.0)
    q = r.true_joints()
    assert world.q_home[0] + 0.2 < q[0] < target[0] - 0.1
    assert np.allclose(q[1:], world.q_home[1:], atol=1e-3)
    assert not r.state().moving


def test_protective_stop_mid_move(world):
    r = _robot(world, time_scale=10.0)
    r.enable_motion()
    r.inject_protective_stop(at_fraction=0.4)
    target = world.q_home + np.r_[0.8, 0, 0, 0, 0, 0]
    with pytest.raises(ProtectiveStopError, match=r"sim://ur5e.*protective stop"):
        r.move_joints(target, 1.0, 1.4, 10.0)
    assert r.state().protective_stop
    q = r.true_joints()
    assert world.q_home[0] + 0.1 < q[0] < target[0] - 0.1
    with pytest.raises(ProtectiveStopError):
        r.move_joints_async(target, 1.0, 1.4)
    r.unlock_protective_stop()
    r.enable_motion()
    r.move_joints(target, 1.0, 1.4, 10.0)
    assert abs(r.true_joints()[0] - target[0]) < 1e-3


def test_camera_renders_the_true_pose(world):
    r = _robot(world)
    cam = SimCamera("sim://ur5e?seed=3", world, r.true_joints, clock=r.clock, seed=1)
    cam.open()
    assert cam.intrinsics() is world.camera
    s = cam.capture()
    assert s.image.shape == (world.camera.height, world.camera.width)
    obs = observe(s.image, world.camera, world.board, "0")
    assert isinstance(obs, Observation)
    T_true = np.array(s.meta["sim_true_T_board_camera"])
    assert np.allclose(T_true, world.true_T_board_camera(world.q_home), atol=1e-9)
    dp = np.linalg.norm(obs.T_board_camera[:3, 3] - T_true[:3, 3])
    assert dp < 1e-3, dp  # PnP on the rendered image finds the true camera (the nominal one is mm off)
    nominal = se3.inv(world.T_base_board) @ world.nominal_T_base_flange(world.q_home) @ world.T_flange_camera
    assert np.linalg.norm(nominal[:3, 3] - T_true[:3, 3]) > 5 * dp


def test_camera_faults_occlusion_and_failure(world):
    r = _robot(world)
    cam = SimCamera("sim://ur5e?seed=3", world, r.true_joints, clock=r.clock)
    with pytest.raises(DriverError, match="not open"):
        cam.capture()
    cam.open()
    cam.occlude_next(1)
    s = cam.capture()
    assert s.meta["sim_occluded"] and not isinstance(observe(s.image, world.camera, world.board, "0"), Observation)
    assert isinstance(observe(cam.capture().image, world.camera, world.board, "0"), Observation)
    cam.fail_next(1)
    with pytest.raises(DriverError, match="sim://ur5e"):
        cam.capture()


def test_motion_during_exposure_blurs(world):
    r = _robot(world, time_scale=1.0)
    r.enable_motion()
    cam = SimCamera("sim://ur5e?seed=3", world, r.true_joints, clock=r.clock, exposure_s=0.02)
    cam.open()
    r.move_joints_async(world.q_home + np.r_[0, 0, 0, 0.8, 0, 0], 1.0, 4.0)
    time.sleep(0.5)  # cruising at 1 rad/s on the wrist
    s = cam.capture()
    r.stop()
    assert s.meta["sim_motion_blur_px"] > 3.0


def test_sim_addresses_through_the_registry():
    register_sim_schemes()
    robot = open_robot("sim://ur5e?seed=3&time_scale=40")
    cam = open_camera("sim://ur5e?seed=3")
    robot.connect()
    robot.enable_motion()
    cam.open()
    assert robot.clock.time_scale == 40
    q = robot.read_joints() + np.r_[0.05, 0, 0, 0, 0, 0]
    robot.move_joints(q, 1.0, 1.4, 5.0)
    # The camera attached to this robot: it renders where the robot is now.
    s = cam.capture()
    assert np.allclose(s.meta["sim_q_true"], robot.true_joints(), atol=1e-4)  # (it still rings a little)
    assert np.allclose(s.meta["sim_q_true"], q, atol=1e-3)
    with pytest.raises(DriverError, match="time_scale"):
        open_robot("sim://ur5e?seed=3&time_scale=0")


def test_station_builder_and_config_use_rough_values_not_the_truth():
    with build_sim_station("sim", seed=3, time_scale=50) as st:
        from station.config import parse_config

        w = st.world
        c = parse_config(st.config, "<sim>")
        assert np.allclose(c.board.pose.T, w.T_base_board_rough, atol=1e-9)
        assert np.allclose(c.camera.mount.T, w.T_flange_camera_rough, atol=1e-9)
        assert not np.allclose(c.board.pose.T, w.T_base_board, atol=1e-4)
        assert c.simulated and st.robot is st.sim_robot


def test_sim_toml_fixture_matches_the_generator():
    text = (ROOT / "fixtures" / "stations" / "sim.toml").read_text()
    assert text == sim_config_toml(), "regenerate: python -c 'from mocks.sim_station import sim_config_toml; ...'"
    cfg = load_config(ROOT / "fixtures" / "stations" / "sim.toml")
    w = world_for("ur5e", 0)
    assert np.allclose(cfg.board.pose.T, w.T_base_board_rough, atol=1e-6)
    assert cfg.robot.urdf == (ROOT / "fixtures" / "robots" / "ur5e.urdf").resolve()


def test_unknown_kinds_are_refused():
    with pytest.raises(DriverError, match="unknown simulated robot kind"):
        build_sim_station("abb")


@pytest.mark.parametrize("kind, time_scale", [("ur", 20.0), ("kuka", 2.0)])
def test_acquisition_over_the_real_drivers_and_wire_protocols(tmp_path, kind, time_scale):
    """--robot ur|kuka: the station's own drivers (ur_rtde; RSI over UDP) drive the protocol
    simulators; the camera renders the simulators' TRUE joints, which the recorded q matches."""
    from station.dataset import load_dataset
    from station.simulated import acquire_simulated, resume_simulated

    r = acquire_simulated(tmp_path / "ds", robot=kind, views=2, time_scale=time_scale)
    assert r.new_shots == 2
    ds = load_dataset(tmp_path / "ds")
    assert ds.extra["sim"]["robot"] == kind
    assert ds.extra["station_config"]["robot"]["address"].startswith("ur://" if kind == "ur" else "kuka-rsi://")
    for s in ds.shots:
        # Read through the driver (encoder noise, deg on the wire for RSI) vs the simulator's truth.
        assert np.max(np.abs(s.q - np.array(s.extra["sim_q_true"]))) < 1e-4
        assert s.extra["n_corners"] >= 8
    assert resume_simulated(tmp_path / "ds").new_shots == 0  # nothing left: nothing moves
