"""calib/ik: damped-least-squares IK on the fixture robots, limits, restarts, tool offsets, speed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from calib import se3
from calib.errors import ModelError
from calib.ik import Chain, default_frames, solve_ik

ROBOTS = Path(__file__).resolve().parents[2] / "fixtures" / "robots"
FRAMES = {"ur5e": ("base_link", "tool0"), "kr6_r900": ("base_link", "tool0"), "iiwa7": ("iiwa_link_0", "iiwa_link_ee")}


def chain(robot: str, **kw) -> Chain:
    b, t = FRAMES[robot]
    return Chain.from_urdf((ROBOTS / f"{robot}.urdf").read_text(), b, t, **kw)


def random_q(c: Chain, rng, n: int):
    lo = np.maximum(c.lower, -np.pi)
    hi = np.minimum(c.upper, np.pi)
    return rng.uniform(lo, hi, (n, c.nq))


def pose_err(A, B):
    d = se3.inv(A) @ B
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), se3.rotation_angle(d[:3, :3])


@pytest.mark.parametrize("robot", list(FRAMES))
def test_fk_matches_pinocchio_directly(robot):
    c = chain(robot)
    m = pin.buildModelFromUrdf(str(ROBOTS / f"{robot}.urdf"))
    d = m.createData()
    b, t = FRAMES[robot]
    for q in random_q(c, np.random.default_rng(0), 5):
        pin.framesForwardKinematics(m, d, q)
        T = (d.oMf[m.getFrameId(b)].inverse() * d.oMf[m.getFrameId(t)]).homogeneous
        assert np.allclose(c.fk(q), T, atol=1e-12)


@pytest.mark.parametrize("robot", list(FRAMES))
def test_round_trip_from_nearby_and_far_seeds(robot):
    c = chain(robot)
    rng = np.random.default_rng(1)
    Q = random_q(c, rng, 60)
    near_ok = far_ok = 0
    for q in Q:
        T = c.fk(q)
        r = solve_ik(c, T, c.clamp(q + rng.normal(0, 0.3, c.nq)), rng=rng)
        if r.success:
            near_ok += 1
            dp, dr = pose_err(c.fk(r.q), T)
            assert dp <= 1e-6 and dr <= 1e-6
            assert r.pos_error_m <= 1e-6 and r.rot_error_rad <= 1e-6
            assert c.within_limits(r.q)
        r = solve_ik(c, T, 0.5 * (c.lower + c.upper), restarts=12, rng=rng)
        far_ok += r.success
        if r.success:
            assert pose_err(c.fk(r.q), T)[0] <= 1e-6 and c.within_limits(r.q)
    assert near_ok == len(Q)
    assert far_ok >= 0.95 * len(Q)


def test_tight_tolerances_are_reached():
    c = chain("ur5e")
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.4])
    r = solve_ik(c, c.fk(q), q + 0.2, tol_pos=1e-10, tol_rot=1e-10)
    assert r.success and r.pos_error_m < 1e-10 and r.rot_error_rad < 1e-10


def test_solution_stays_near_the_seed_among_2pi_aliases():
    c = chain("ur5e")  # +-2 pi on all but the elbow: every target has 2 pi aliases
    q = np.array([-1.0, -1.2, 1.4, 1.7, -1.5, 0.4])
    seed = q + np.array([2 * np.pi, 0, 0, -2 * np.pi, 0, -2 * np.pi]) + 0.05
    assert c.within_limits(seed)
    r = solve_ik(c, c.fk(q), seed)
    assert r.success and r.attempts == 1
    assert np.max(np.abs(r.q - seed)) < 0.2
    # A seed whose nearest alias is the other turn: still the nearest within the limits.
    r = solve_ik(c, c.fk(q), q + 0.05)
    assert np.max(np.abs(r.q - q)) < 0.2


def test_joint_limits_are_honoured_and_reported():
    c = chain("kr6_r900")
    q = np.array([0.2, -1.4, 1.6, 0.3, 0.9, -0.5])
    T = c.fk(q)
    # Limits that exclude the only nearby solution for joint 5 (a5 = 0.9 rad).
    lo, hi = c.lower.copy(), c.upper.copy()
    hi[4] = 0.5
    r = solve_ik(c, T, q, lower=lo, upper=hi, restarts=6)
    assert np.all(r.q <= hi + 1e-12) and np.all(r.q >= lo - 1e-12)
    if r.success:  # another branch (wrist flip) may reach it inside the narrowed range
        assert pose_err(c.fk(r.q), T)[0] <= 1e-6
        assert r.q[4] <= 0.5
    # Unreachable target: failure, with the residual and the attempts reported.
    far = se3.make_T(np.eye(3), [3.0, 0.0, 0.5])
    r = solve_ik(c, far, q, restarts=3)
    assert not r.success and r.attempts == 4 and r.pos_error_m > 1.5
    assert c.within_limits(r.q)


def test_tool_offset_and_joint_offsets():
    T_tool = se3.make_T(se3.rotvec_to_R([0.01, -0.02, 0.3]), [0.01, 0.055, 0.035])
    base = chain("ur5e")
    cam = base.with_tool(T_tool)
    q = np.array([0.5, -1.0, 1.2, -1.8, -1.4, 0.2])
    assert np.allclose(cam.fk(q), base.fk(q) @ T_tool, atol=1e-12)
    r = solve_ik(cam, cam.fk(q), q + 0.1)
    assert r.success and np.allclose(cam.fk(r.q), cam.fk(q), atol=1e-6)
    off = np.array([1e-3, -2e-3, 1.5e-3, 0.0, 2e-3, -1e-3])
    shifted = chain("ur5e", q_offset=off)
    assert np.allclose(shifted.fk(q), base.fk(q + off), atol=1e-12)
    r = solve_ik(shifted, base.fk(q), q)
    assert r.success and np.allclose(r.q, q - off, atol=1e-6)


def test_frames_and_errors():
    text = (ROBOTS / "ur5e.urdf").read_text()
    c = Chain.from_urdf(text)
    assert c.base_frame == "base_link" and c.tip_frame in ("flange", "tool0")
    assert c.joint_names[0] == "shoulder_pan_joint" and c.nq == 6
    assert default_frames(pin.buildModelFromXML(text))[0] == "base_link"
    with pytest.raises(ModelError, match="no_such_frame"):
        Chain.from_urdf(text, "base_link", "no_such_frame")
    with pytest.raises(ModelError, match="moves with joint"):
        Chain.from_urdf(text, "wrist_1_link", "tool0")


def test_speed_near_seed():
    """The planner calls IK thousands of times: from a nearby seed it takes well under 1 ms."""
    c = chain("ur5e")
    rng = np.random.default_rng(3)
    Q = random_q(c, rng, 200)
    Ts = [c.fk(q) for q in Q]
    seeds = [c.clamp(q + rng.normal(0, 0.2, 6)) for q in Q]
    t = time.perf_counter()
    ok = sum(solve_ik(c, T, s, rng=rng).success for T, s in zip(Ts, seeds, strict=True))
    dt = (time.perf_counter() - t) / len(Q)
    assert ok == len(Q)
    assert dt < 3e-3, f"{dt * 1e3:.2f} ms per IK"  # ~0.3 ms measured; loose for a shared CPU
