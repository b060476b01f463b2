"""Safety: targets outside the joint limits or the workspace box (at the target or anywhere along
the joint-space path) are refused BEFORE anything is sent; caps hold; hardware asks first."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.ik import Chain
from mocks.sim_station import build_sim_station
from station.commands.robot import move_robot, parse_joints
from station.config import WorkspaceBox, load_config, parse_config
from station.errors import StationError
from station.safety import SafetyError, SafetyGuard, confirm_motion

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cfg():
    return load_config(ROOT / "fixtures" / "stations" / "sim.toml")


@pytest.fixture(scope="module")
def guard(cfg):
    return SafetyGuard.from_config(cfg)


def _chain(cfg):
    return Chain.from_urdf(Path(cfg.robot.urdf).read_text(), cfg.robot.base_frame, cfg.robot.flange_frame)


def test_limits_are_the_urdf_minus_the_margin(cfg, guard):
    ch = _chain(cfg)
    assert np.allclose(guard.lower, ch.lower + cfg.robot.joint_margin)
    assert np.allclose(guard.upper, ch.upper - cfg.robot.joint_margin)
    q = np.zeros(6)
    q[2] = ch.upper[2] - 0.5 * cfg.robot.joint_margin  # inside the URDF, inside the margin
    with pytest.raises(SafetyError, match=r"elbow_joint = 179.00 deg is outside its allowed range \[-178.00, 178.00\] deg"):
        guard.check_limits(q)
    with pytest.raises(SafetyError, match="has 5 joints, the robot has 6"):
        guard.check_limits(np.zeros(5))
    with pytest.raises(SafetyError, match="not finite"):
        guard.check_limits(np.array([0, 0, np.nan, 0, 0, 0]))


def test_points_follow_the_nominal_model_and_mount(cfg, guard):
    ch = _chain(cfg)
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.5, 0.2])
    flange, camera = guard.points(q)
    T = ch.fk(q)
    assert np.allclose(flange, T[:3, 3]) and np.allclose(camera, (T @ cfg.camera.mount.T)[:3, 3])


def test_target_outside_the_box_is_refused(cfg):
    with build_sim_station("sim", seed=0, time_scale=50) as st:
        q = st.world.q_home
        g = SafetyGuard.from_config(cfg)
        flange, camera = g.points(q)
        low = min(flange[2], camera[2])
        # A box whose floor is above the camera: the home pose itself is outside.
        tight = replace(cfg, workspace=WorkspaceBox((-1, -1, low + 0.05), (1, 1, 1.5)), workspace_margin_m=0.0)
        with pytest.raises(SafetyError, match=r"the (flange|camera) would be at .* mm outside the workspace box"):
            SafetyGuard.from_config(tight).check_move(None, q)
        g.check_move(None, q)  # fine in the fixture's box


def test_path_leaving_the_box_is_refused_even_when_both_ends_are_inside(cfg, guard):
    ch = _chain(cfg)
    # Swing the shoulder pan 180 deg with the arm stretched out: both ends stand at the same
    # height, but half way the flange passes through -y (outside a box that keeps y > -0.3).
    a = np.array([0.0, -1.2, 1.0, -1.4, -1.57, 0.0])
    b = a.copy()
    b[0] = math.pi
    pa, pb = ch.fk(a)[:3, 3], ch.fk(b)[:3, 3]
    mid = ch.fk(0.5 * (a + b))[:3, 3]
    lo = np.minimum(pa, pb) - 0.2
    hi = np.maximum(pa, pb) + 0.2
    lo[2], hi[2] = -0.5, 1.5
    assert not (lo <= mid).all() or not (mid <= hi).all()  # the middle leaves this box
    g = SafetyGuard(ch.fk, guard.lower, guard.upper, np.eye(4), WorkspaceBox(tuple(lo), tuple(hi)), 1.0, 1.0)
    g.check_move(None, a)
    g.check_move(None, b)
    with pytest.raises(SafetyError, match=r"path at \d+%\): the flange would be at"):
        g.check_move(a, b)


def test_caps(guard, cfg):
    assert guard.caps() == (cfg.robot.speed, cfg.robot.accel)
    assert guard.caps(0.5, 1.0) == (0.5, 1.0)
    with pytest.raises(SafetyError, match="exceeds the config cap"):
        guard.caps(cfg.robot.speed * 1.5)
    with pytest.raises(SafetyError, match=r"acceleration .* exceeds"):
        guard.caps(None, cfg.robot.accel * 2)
    with pytest.raises(SafetyError, match="must be > 0"):
        guard.caps(-1.0)


def test_confirmation():
    confirm_motion("x", simulated=True, yes=False, prompt=None)
    confirm_motion("x", simulated=False, yes=True, prompt=None)
    with pytest.raises(SafetyError, match="pass --yes"):
        confirm_motion("x", simulated=False, yes=False, prompt=None)
    asked = []
    with pytest.raises(SafetyError, match="not confirmed"):
        confirm_motion("move it", simulated=False, yes=False, prompt=lambda q: asked.append(q) or False)
    assert "move it" in asked[0]
    confirm_motion("x", simulated=False, yes=False, prompt=lambda q: True)


def _sim_cfg(st, **ws):
    d = st.config
    if ws:
        d = {**d, "workspace": {**d["workspace"], **ws}}
    return parse_config(d, "<sim>")


def test_robot_move_refuses_before_sending_anything():
    with build_sim_station("sim", seed=0, time_scale=50) as st:
        robot = st.sim_robot
        cfg = _sim_cfg(st)
        q0 = st.world.q_home.copy()
        # Outside the joint limits (minus margin).
        bad = q0.copy()
        bad[2] = math.radians(179.0)
        with pytest.raises(SafetyError, match="elbow_joint"):
            move_robot(cfg, robot, bad, clock=st.clock)
        # Inside the limits but the camera would dive under the box floor (the table).
        g = SafetyGuard.from_config(cfg)
        dive = q0.copy()
        dive[1] -= 0.6
        with pytest.raises(SafetyError, match="outside the workspace box"):
            g.check_move(q0, dive)
        with pytest.raises(SafetyError, match="outside the workspace box"):
            move_robot(cfg, robot, dive, clock=st.clock)
        # Too fast for the caps.
        ok = q0 + np.r_[0.1, 0, 0, 0, 0, 0]
        with pytest.raises(SafetyError, match="exceeds the config cap"):
            move_robot(cfg, robot, ok, speed=3.0, clock=st.clock)
        # Hardware (not simulated) without --yes and without a terminal: refused.
        with pytest.raises(SafetyError, match="pass --yes"):
            move_robot(replace(cfg, robot=replace(cfg.robot, address="ur://10.0.0.1")), robot, ok, clock=st.clock)
        assert robot.commands == [] and not robot.state().motion_enabled
        assert np.allclose(robot.true_joints(), q0)
        # A good move goes through, capped.
        q = move_robot(cfg, robot, ok, clock=st.clock)
        assert np.allclose(q, ok, atol=1e-3)
        assert len(robot.commands) == 1 and robot.commands[0][1] == cfg.robot.speed


def test_parse_joints():
    assert np.allclose(parse_joints("0, 90, -45", 3, True), np.radians([0, 90, -45]))
    with pytest.raises(StationError, match="has 2 values, the robot has 3"):
        parse_joints("1,2", 3, False)
    with pytest.raises(StationError, match="comma-separated numbers"):
        parse_joints("1,a", None, False)
