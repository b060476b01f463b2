"""calib.identify: automatic identifiable set, noise-free and noisy recovery against a known truth,
status/messages on rank-deficient or diverging problems, input validation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from calib import se3
from calib.errors import CalibrationError
from calib.handeye import shah
from calib.identify import (
    STATUS_DIVERGED,
    STATUS_MAX_ITER,
    STATUS_RANK_DEFICIENT,
    DropKind,
    SolverOptions,
    SolverStatus,
    identify,
    select_identifiable,
)
from calib.precondition import Measurements, spherical, standard
from tests.calib.calib_synth import load_model, make_problem, mean_pose_error, pose_error, random_q

EXPECTED = {"ur5e": 30, "kr6_r900": 30, "iiwa7": 34}  # 4 per revolute joint + 6


def _shah(P):
    return shah(P.model.fk_base_flange(P.q), P.T_meas)


# -- identifiability --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(EXPECTED))
def test_identifiable_count_and_reasons(name):
    m = load_model(name)
    rng = np.random.default_rng(10)
    q = random_q(m, rng, 30)
    T0b, T0c = se3.exp6(rng.normal(0, 1, 6)), se3.exp6(rng.normal(0, 0.3, 6))
    idf = select_identifiable(m, q, T0b, T0c)
    k = EXPECTED[name]
    assert len(idf.kept) == idf.rank == k
    assert len(idf.dropped) == m.n_candidates - k
    assert idf.note == ""
    assert idf.names == tuple(m.candidates[i].name for i in idf.kept)
    assert idf.singular_values.shape == (m.n_candidates,)
    # a clear gap at the rank: structural redundancies are exact
    assert idf.singular_values[k - 1] > 1e-3 and idf.singular_values[k] < 1e-10
    names = set(m.names)
    for d in idf.dropped:
        assert d.kind is DropKind.REDUNDANT and d.name == m.candidates[d.index].name
        assert d.message.startswith("redundant with "), (d.name, d.message)
        listed = d.message[len("redundant with "):].split(" and ")[0].split(", ")
        assert listed and all(n in names for n in listed)
        assert list(d.related[:len(listed)]) == listed and set(d.related) <= {m.candidates[i].name for i in idf.kept}
        assert d.index not in idf.kept
    assert idf.unobservable == ()
    # priorities: every joint offset is kept; each origin's rotation about its own joint axis is
    # the offset again and is dropped in its favour
    for j, jn in enumerate(m.joint_names):
        assert m.index(f"{jn}.offset") in idf.kept
        own = f"{jn}.r{'xyz'[int(np.argmax(np.abs(m.axes[j])))]}"
        assert f"{jn}.offset" in idf.reason(m.index(own))
    # deterministic: other poses and mounts, same choice
    q2 = random_q(m, np.random.default_rng(11), 25)
    idf2 = select_identifiable(m, q2, np.eye(4), se3.exp6([0.01, 0.02, 0.1, 0.3, -0.2, 0.1]))
    assert idf2.kept == idf.kept


def test_ur5e_base_yaw_is_the_first_joint_offset():
    m = load_model("ur5e")
    idf = select_identifiable(m, random_q(m, np.random.default_rng(12), 30))
    assert idf.reason(m.index("base.rz")) == "redundant with shoulder_pan_joint.offset"


def test_a_joint_that_never_moves_is_reported_with_what_to_do():
    m = load_model("ur5e")
    q = random_q(m, np.random.default_rng(13), 30)
    q[:, 4] = 0.7  # wrist_2 fixed in every shot
    idf = select_identifiable(m, q)
    assert len(idf.kept) < 30
    wrist2 = [d for d in idf.dropped if m.candidates[d.index].joint == "wrist_2_joint"]
    assert len(wrist2) == 7  # its whole line and offset fold into the neighbours
    for d in wrist2:
        assert d.kind is DropKind.STILL and d.identifiable_with_more_shots
        assert "unobservable from these poses" in d.message and "vary joint wrist_2_joint" in d.message
    assert set(wrist2) <= set(idf.unobservable)
    # identify with the structural set on these shots: status + message, not garbage
    rich = select_identifiable(m, random_q(m, np.random.default_rng(14), 30))
    P = make_problem("ur5e", 30, 15, q=q)
    he = _shah(P)
    res = identify(m, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera, params=rich)
    assert not res.success and res.status == STATUS_RANK_DEFICIENT
    assert "rank-deficient" in res.message and "wrist_2_joint.offset" in res.message
    assert "vary joint wrist_2_joint" in res.message
    assert np.all(res.x == 0) and np.all(np.isnan(res.std))


def test_too_few_poses_are_reported_as_unobservable():
    m = load_model("kr6_r900")
    idf = select_identifiable(m, random_q(m, np.random.default_rng(16), 4))  # 24 equations
    assert len(idf.kept) <= 24
    lost = [d.message for d in idf.dropped if d.message.startswith("unobservable from these poses")]
    assert len(lost) == 30 - len(idf.kept)
    assert all("add shots with more varied joint angles" in why for why in lost)
    assert [d.message for d in idf.dropped if d.kind is DropKind.UNOBSERVABLE] == lost


def test_redundant_request_is_rank_deficient():
    P = make_problem("kr6_r900", 20, 17)
    he = _shah(P)
    res = identify(P.model, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera,
                   params=range(P.model.n_candidates))
    assert res.status == STATUS_RANK_DEFICIENT and not res.success
    assert res.status is SolverStatus.RANK_DEFICIENT and res.status == -1  # an IntEnum: old codes hold
    assert "24 of the 54 requested" in res.message and "redundant with" in res.message


# -- recovery -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(EXPECTED))
@pytest.mark.parametrize("make", [standard, spherical])
def test_noise_free_recovery_from_nominal_plus_shah(name, make):
    P = make_problem(name, 30, 20)
    m = P.model
    he = _shah(P)
    res = identify(m, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera, preconditioner=make())
    assert res.success, res.message
    assert len(res.params) == EXPECTED[name] and res.names == tuple(m.candidates[i].name for i in res.params)
    assert res.cost < 1e-20 and res.cost_history[0] > 1e-8
    assert all(b <= a for a, b in itertools.pairwise(res.cost_history))
    T = m.predict(P.q_test, res.x, he.T_board_base, he.T_flange_camera)
    dp, dr = pose_error(T, P.truth(P.q_test))
    assert dp < 1e-9 and dr < 1e-9
    # the mounts the result reports are the ones its predictions use
    assert np.allclose(res.T_board_base, m.T_board_base(res.x, he.T_board_base), atol=0)
    assert np.allclose(res.T_flange_camera, m.T_flange_camera(res.x, he.T_flange_camera), atol=0)
    dropped = np.setdiff1d(np.arange(m.n_candidates), res.params)
    assert np.all(res.x[dropped] == 0) and np.all(np.isnan(res.std[dropped]))


@pytest.mark.parametrize("name", ["ur5e", "kr6_r900"])
@pytest.mark.parametrize("make", [standard, spherical])
def test_noisy_recovery_beats_shah_on_nominal_kinematics(name, make):
    P = make_problem(name, 40, 21, enc_noise=1e-5, pos_noise=1e-5, rot_noise=2e-5)
    m = P.model
    he = _shah(P)
    res = identify(m, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera, preconditioner=make())
    assert res.success, res.message
    truth = P.truth(P.q_test)
    e_id = mean_pose_error(m.predict(P.q_test, res.x, he.T_board_base, he.T_flange_camera), truth)
    e_shah = mean_pose_error(m.predict(P.q_test, None, he.T_board_base, he.T_flange_camera), truth)
    assert e_shah[0] / e_id[0] >= 20 and e_shah[1] / e_id[1] >= 20, (e_shah, e_id)
    assert e_id[0] < 3e-5  # tens of um at most with 10 um / 20 urad pose noise
    assert np.isfinite(res.cond) and res.cond > 1
    k = len(res.params)
    assert res.corr.shape == (k, k) and np.allclose(np.diag(res.corr), 1.0)
    assert res.n_equations == 6 * 40 and res.sigma2 == pytest.approx(res.cost / (240 - k))


def test_std_matches_the_actual_errors():
    """With a truth that lives on the identified parameters alone, (x_hat - x_true) / std is ~N(0, 1)."""
    m = load_model("ur5e")
    rng = np.random.default_rng(22)
    idf = select_identifiable(m, random_q(m, rng, 30))
    xt = m.zeros()
    xt[list(idf.kept)] = rng.normal(0, 5e-4, len(idf.kept))
    chi = []
    for seed in range(3):
        P = make_problem("ur5e", 40, 30 + seed, pos_noise=1e-5, rot_noise=1e-5, x_true=xt)
        # start at the true mounts, so x_true is exactly the answer (no Shah re-basing)
        res = identify(m, P.q, Measurements(P.T_meas), P.T_board_base, P.T_flange_camera, params=idf)
        assert res.success
        p = list(res.params)
        z = (res.x[p] - xt[p]) / res.std[p]
        chi.append(np.mean(z**2))
    assert 0.2 < np.mean(chi) < 5.0, chi


def test_step_sigma_stop_lands_within_that_fraction_of_the_std_in_fewer_evaluations():
    """SolverOptions.step_sigma_tol: the statistical stopping rule ends the iteration once the next
    Gauss-Newton step is below that many standard deviations; the answer differs from the strict
    default's by less than that (per parameter, in its own std) and takes fewer evaluations."""
    P = make_problem("ur5e", 20, 24, enc_noise=1e-5, pos_noise=1e-5, rot_noise=2e-5)
    m = P.model
    he = _shah(P)
    args = (m, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera)
    strict = identify(*args)
    quick = identify(*args, options=SolverOptions(step_sigma_tol=1e-3))
    assert strict.success and quick.success
    assert quick.status is SolverStatus.STEP_SIGMA and "standard deviations" in quick.message
    p = list(strict.params)
    assert np.max(np.abs(quick.x[p] - strict.x[p]) / strict.std[p]) < 1e-3
    assert len(quick.cost_history) < len(strict.cost_history)
    # a tolerance far above the noise stops at once (no step is smaller than 1e9 std)
    assert identify(*args, options=SolverOptions(step_sigma_tol=1e9)).n_iter == 0


# -- failures -----------------------------------------------------------------------------------


def test_diverging_start_and_iteration_cap_are_reported():
    P = make_problem("ur5e", 30, 23)
    m = P.model
    he = _shah(P)
    far = he.T_flange_camera @ se3.make_T(se3.rotvec_to_R([1.2, 0, 0]), [0, 0, 0])
    res = identify(m, P.q, Measurements(P.T_meas), he.T_board_base, far)
    assert res.status == STATUS_DIVERGED and not res.success
    assert "diverged" in res.message and "camera.rx" in res.message
    res = identify(m, P.q, Measurements(P.T_meas), he.T_board_base, he.T_flange_camera,
                   options=SolverOptions(max_iter=1))
    assert res.status == STATUS_MAX_ITER and not res.success and "max_iter" in res.message


def test_bad_inputs_raise_calibration_error_naming_the_field():
    P = make_problem("ur5e", 12, 24)
    m = P.model
    meas = Measurements(P.T_meas)
    I4 = np.eye(4)
    with pytest.raises(CalibrationError, match=r"q must be \(N, 6\)"):
        identify(m, P.q[:, :5], meas, I4, I4)
    q = P.q.copy()
    q[3, 2] = np.nan
    with pytest.raises(CalibrationError, match=r"q has non-finite joint values at shot\(s\) \[3\]"):
        identify(m, q, meas, I4, I4)
    with pytest.raises(CalibrationError, match="q has 11 shots but meas has 12"):
        identify(m, P.q[:11], meas, I4, I4)
    bad = I4.copy()
    bad[0, 3] = np.inf
    with pytest.raises(CalibrationError, match="T0_board_base"):
        identify(m, P.q, meas, bad, I4)
    with pytest.raises(CalibrationError, match="T0_flange_camera"):
        identify(m, P.q, meas, I4, 2 * I4)
    with pytest.raises(CalibrationError, match=r"params: indices \[99\]"):
        identify(m, P.q, meas, I4, I4, params=[0, 99])
    with pytest.raises(CalibrationError, match="duplicate"):
        identify(m, P.q, meas, I4, I4, params=[1, 1])
    with pytest.raises(CalibrationError, match="x0"):
        identify(m, P.q, meas, I4, I4, x0=np.zeros(3))
    with pytest.raises(CalibrationError, match="meas must be"):
        identify(m, P.q, P.T_meas, I4, I4)
    rich = select_identifiable(m, random_q(m, np.random.default_rng(25), 30))
    with pytest.raises(CalibrationError, match="4 shots give 24 equations for 30 parameters: need at least 6 shots"):
        identify(m, P.q[:4], Measurements(P.T_meas[:4]), I4, I4, params=rich)
