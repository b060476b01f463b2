"""calib.sanity: the shot-count rule, and data whose camera does not follow the arm."""

from __future__ import annotations

import numpy as np
import pytest

from calib import se3
from calib.errors import CalibrationError
from calib.sanity import (
    check_identification_shots,
    check_motion_consistency,
    min_identification_shots,
    motion_consistency,
    structural_parameter_count,
)
from tests.calib.calib_synth import load_model, make_problem, random_q


def test_shot_rule():
    assert [min_identification_shots(p) for p in (0, 6, 30, 34, 35, 36)] == [4, 4, 6, 7, 7, 7]
    check_identification_shots(6, 30)
    with pytest.raises(CalibrationError, match=r"^only 5 identification shots for 30 parameters: need at least 6; add views$"):
        check_identification_shots(5, 30, hint="add views")
    with pytest.raises(CalibrationError, match="only 1 identification shot for"):
        check_identification_shots(1, 30)


@pytest.mark.parametrize("robot, p", [("ur5e", 30), ("kr6_r900", 30), ("iiwa7", 34)])
def test_structural_count_is_the_identifiable_set(robot, p):
    assert structural_parameter_count(load_model(robot)) == p


def test_the_rule_is_enough_for_the_identification():
    """At the minimum every structural parameter is identifiable (and one shot fewer is refused)."""
    from calib.identify import select_identifiable

    prob = make_problem("ur5e", min_identification_shots(30), seed=4)
    sel = select_identifiable(prob.model, prob.q, prob.T_board_base, prob.T_flange_camera)
    assert len(sel.kept) == 30 and not sel.unobservable


def _flange(prob, q):
    return prob.model.fk_base_flange(q)


def test_good_data_passes_with_noise_and_model_errors():
    prob = make_problem("ur5e", 20, seed=1, enc_noise=1e-5, pos_noise=2e-4, rot_noise=2e-3)
    res = check_motion_consistency(_flange(prob, prob.q), prob.T_meas)
    assert res.ok and res.mismatched == 0 and res.pairs > 100


def test_frozen_camera_is_said_in_words():
    prob = make_problem("ur5e", 12, seed=2)
    frozen = np.repeat(prob.T_meas[:1], 12, axis=0)
    with pytest.raises(CalibrationError, match=r"the camera does not move with the arm.*frozen or stale camera"):
        check_motion_consistency(_flange(prob, prob.q), frozen, ids=range(100, 112))


def test_a_camera_on_another_arm_is_caught():
    prob = make_problem("ur5e", 12, seed=3)
    other = make_problem("ur5e", 12, seed=5)  # the images of another arm's motion
    res = motion_consistency(_flange(prob, prob.q), other.T_meas, ids=range(12))
    assert not res.ok and res.mismatched > res.pairs / 2
    assert "a camera that is not on this arm" in res.message


def test_a_stuck_joint_reading_is_named():
    prob = make_problem("ur5e", 12, seed=6)
    q = prob.q.copy()
    q[:, 5] = 0.3  # wrist 3 reads the same while the images say the camera rolled
    res = motion_consistency(_flange(prob, q), prob.T_meas, q=q, joint_names=prob.model.joint_names)
    assert not res.ok and "wrist_3_joint reads 0.3 in every shot" in res.message


def test_an_arm_that_hardly_turns_is_left_to_the_identifiability_check():
    model = load_model("ur5e")
    q = np.repeat(random_q(model, np.random.default_rng(0), 1), 5, axis=0)
    q[:, 0] += np.linspace(0, 0.01, 5)
    T = np.repeat(se3.make_T(np.eye(3), [0, 0, 0.3])[None], 5, axis=0)
    res = motion_consistency(model.fk_base_flange(q), T)
    assert res.ok and res.pairs == 0
