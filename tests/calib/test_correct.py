"""calib.correct: IK through a model, the nominal baseline rebuilt from a corrected URDF, refusals,
and continuous paths."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from calib.correct import CommandModel, UnreachablePoseError, nominal_from_corrected, pose_errors
from calib.export import corrected_urdf
from calib.ik import Chain
from calib.model import KinematicModel
from calib.se3 import make_T, rotvec_to_R

ROBOTS = Path(__file__).resolve().parents[2] / "fixtures" / "robots"
CASES = {"ur5e": ("base_link", "tool0"), "kr6_r900": ("base_link", "flange"), "iiwa7": ("iiwa_link_0", "iiwa_link_ee")}


def _random_T(rng, scale=0.1):
    return make_T(rotvec_to_R(rng.normal(scale=0.5, size=3)), rng.normal(scale=scale, size=3))


def _corrected(robot: str, seed: int = 0):
    """(nominal text, corrected text, candidate x, T_board_base, T_flange_camera) with random errors."""
    base, flange = CASES[robot]
    nominal = (ROBOTS / f"{robot}.urdf").read_text()
    km = KinematicModel.from_urdf(nominal, base, flange)
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=1e-3, size=km.n_candidates)
    T_bb, T_fc = _random_T(rng, 0.5), _random_T(rng, 0.05)
    text = corrected_urdf(nominal, base_frame=base, flange_frame=flange, T_board_base=km.T_board_base(x, T_bb),
                          T_flange_camera=km.T_flange_camera(x, T_fc), origin_corrections=km.origin_corrections(x))
    return nominal, text, km, x, T_bb, T_fc


def _q_inside(m: CommandModel, rng, margin=0.3):
    lo = np.maximum(m.lower, -np.pi) + margin
    hi = np.minimum(m.upper, np.pi) - margin
    return rng.uniform(lo, hi)


@pytest.mark.parametrize("robot", sorted(CASES))
def test_corrected_model_matches_calibrated_prediction_and_ik_inverts_it(robot):
    _, text, km, x, T_bb, T_fc = _corrected(robot)
    m = CommandModel.from_corrected_urdf(text, base_frame=CASES[robot][0])
    assert m.flange_frame == CASES[robot][1] and m.joint_names == km.joint_names
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = _q_inside(m, rng)
        # The corrected URDF's camera pose is the calibrated model's prediction (the same x).
        np.testing.assert_allclose(m.fk(q), km.predict(q, x, T_bb, T_fc), atol=1e-12)
        T = m.fk(q)
        r = m.ik(T, q + rng.normal(scale=0.05, size=q.size))
        dp, dr = pose_errors(m.fk(r.q), T)
        assert dp < 1e-9 and dr < 1e-9
        assert np.all(r.q >= m.lower - 1e-12) and np.all(r.q <= m.upper + 1e-12)
        # In the base frame, and for a frame of the URDF as target.
        T_b = m.fk(q, frame="base", target=CASES[robot][1])
        r = m.ik(T_b, q + 0.02, frame="base", target=CASES[robot][1])
        assert max(pose_errors(m.fk(r.q, frame="base", target=CASES[robot][1]), T_b)) < 1e-9


@pytest.mark.parametrize("robot", sorted(CASES))
def test_nominal_rebuilt_from_corrected_urdf_is_the_nominal_kinematics(robot):
    nominal, text, km, x, T_bb, T_fc = _corrected(robot, seed=3)
    base, flange = CASES[robot]
    params = dict(zip(km.names, x.tolist(), strict=True))
    m = nominal_from_corrected(text, base, flange, params, T_bb, T_fc)
    ref = Chain.from_urdf(nominal, base, flange, T_tip_tool=T_fc)
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = _q_inside(m, rng)
        np.testing.assert_allclose(m.fk(q), T_bb @ ref.fk(q), atol=1e-12)
        np.testing.assert_allclose(m.fk(q), km.predict(q, None, T_bb, T_fc), atol=1e-12)
    with pytest.raises(Exception, match="not parameters"):
        nominal_from_corrected(text, base, flange, {"nonsense.tx": 1.0}, T_bb, T_fc)


def test_refusals_name_the_joint_or_the_miss():
    _nominal, text, _km, _x, _T_bb, _T_fc = _corrected("ur5e")
    m = CommandModel.from_corrected_urdf(text)
    with pytest.raises(UnreachablePoseError, match=r"out of reach of the corrected model \(closest found: [\d.]+ mm"):
        m.ik(make_T(np.eye(3), [0.0, 0.0, 3.0]), frame="base")
    # Narrow the elbow's limits: a pose that needs the elbow at 2 rad is refused naming it.
    narrow = re.sub(r'(<joint name="elbow_joint".*?<limit[^>]*?)lower="[^"]*" upper="[^"]*"',
                    r'\1lower="-1.0" upper="1.0"', text, flags=re.S)
    assert narrow != text
    mn = CommandModel.from_corrected_urdf(narrow)
    q = np.array([0.3, -1.2, 2.0, -1.0, 1.2, 0.4])
    with pytest.raises(UnreachablePoseError, match=r"outside the joint limits .*elbow_joint would be at"):
        mn.ik(m.fk(q), q)
    q_in = np.array([0.3, -1.2, 0.5, -1.0, 1.2, 0.4])
    with pytest.raises(UnreachablePoseError, match="pose 1: outside the joint limits") as e:
        mn.solve_path(np.stack([mn.fk(q_in), m.fk(q)]), q_in)
    assert e.value.index == 1
    with pytest.raises(Exception, match="not a frame"):
        m.ik(m.fk(q), q, target="no_such_link")


def test_path_stays_on_one_branch():
    _, text, _km, _x, _T_bb, _T_fc = _corrected("ur5e", seed=5)
    m = CommandModel.from_corrected_urdf(text)
    q0 = np.array([0.2, -1.3, 1.6, -1.9, -1.5, 0.3])  # elbow up, wrist_2 negative: one of 8 branches
    T0 = m.fk(q0)
    # A circle of the camera (radius 8 cm, 24 poses) with a slow spin about the optical axis.
    poses = [T0 @ make_T(rotvec_to_R([0, 0, 0.4 * np.sin(t)]), [0.08 * np.cos(t) - 0.08, 0.08 * np.sin(t), 0.0])
             for t in np.linspace(0, 2 * np.pi, 24)]
    sol = m.solve_path(np.stack(poses), q0)
    assert sol.q.shape == (24, 6) and np.all(sol.pos_error_m < 1e-9) and np.all(sol.rot_error_rad < 1e-9)
    for q, T in zip(sol.q, poses, strict=True):
        assert max(pose_errors(m.fk(q), T)) < 1e-9
    assert np.all(np.sign(sol.q[:, 2]) == np.sign(q0[2])) and np.all(np.sign(sol.q[:, 4]) == np.sign(q0[4]))
    assert np.max(np.abs(np.diff(sol.q, axis=0))) < 0.3, "a joint jumped between neighbouring poses"
    # The circle closes: back at the start, the same joint values (no 2 pi or branch drift).
    np.testing.assert_allclose(sol.q[-1], sol.q[0], atol=1e-6)
    # A far second pose is tracked through intermediate poses and stays on the branch.
    far = m.fk(q0 + np.array([0.8, 0.3, -0.4, 0.2, 0.3, -0.6]))
    sol = m.solve_path(np.stack([T0, far]), q0)
    assert sol.substeps[1] > 0 and np.sign(sol.q[1, 2]) == np.sign(q0[2])
    np.testing.assert_allclose(sol.q[1], q0 + np.array([0.8, 0.3, -0.4, 0.2, 0.3, -0.6]), atol=1e-6)


def test_bad_inputs_are_model_errors():
    _, text, *_ = _corrected("ur5e")
    m = CommandModel.from_corrected_urdf(text)
    with pytest.raises(Exception, match="expected 6 finite joint values"):
        m.fk([0.0, 1.0])
    with pytest.raises(Exception, match="rigid"):
        m.ik(np.ones((4, 4)))
    with pytest.raises(Exception, match="unknown frame"):
        m.fk(np.zeros(6), frame="world")
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    with pytest.raises(Exception, match="not a corrected URDF"):
        CommandModel.from_corrected_urdf(nominal)
