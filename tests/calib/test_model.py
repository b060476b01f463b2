"""calib.model: chain extraction, FK against pinocchio, the fixed error parameterisation, the
analytic Jacobian against finite differences and against pinocchio's own frame Jacobian."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from calib import se3
from calib.errors import CalibrationError, ModelError
from calib.model import KinematicModel, Param
from calib.se3 import exp6_batch, right_jacobian_batch
from tests.calib.calib_synth import ROBOTS, load_model, random_q, urdf_text

ROBOT_NAMES = list(ROBOTS)

# A small non-industrial chain: prismatic lift, continuous and unaligned-axis revolute joints, a
# fixed joint between movable ones, and a gripper-finger branch that must be locked away.
ODD_URDF = """<?xml version="1.0"?>
<robot name="odd">
  <link name="world"/>
  <link name="plinth"/>
  <joint name="plinth_fix" type="fixed">
    <parent link="world"/><child link="plinth"/><origin xyz="0.1 -0.2 0.3" rpy="0.1 0.2 0.3"/>
  </joint>
  <link name="carriage"/>
  <joint name="lift" type="prismatic">
    <parent link="plinth"/><child link="carriage"/><origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-0.3" upper="0.4" effort="10" velocity="1"/>
  </joint>
  <link name="turret"/>
  <joint name="spin" type="continuous">
    <parent link="carriage"/><child link="turret"/><origin xyz="0.05 0 0.1" rpy="0 0.3 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="bracket"/>
  <joint name="bracket_fix" type="fixed">
    <parent link="turret"/><child link="bracket"/><origin xyz="0.2 0.01 0" rpy="0.2 0 0.1"/>
  </joint>
  <link name="arm"/>
  <joint name="tilt" type="revolute">
    <parent link="bracket"/><child link="arm"/><origin xyz="0 0.03 0.25" rpy="1.0 0 0"/>
    <axis xyz="0.6 0 0.8"/><limit lower="-2" upper="2" effort="10" velocity="1"/>
  </joint>
  <link name="finger"/>
  <joint name="finger_joint" type="prismatic">
    <parent link="turret"/><child link="finger"/><origin xyz="0 0.1 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>
  </joint>
  <link name="hand"/>
  <joint name="wrist" type="revolute">
    <parent link="arm"/><child link="hand"/><origin xyz="0.3 0 0" rpy="0 -0.4 0"/>
    <axis xyz="0 -1 0"/><limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <link name="tip"/>
  <joint name="tip_fix" type="fixed">
    <parent link="hand"/><child link="tip"/><origin xyz="0.0 0 0.12" rpy="0 0 0.5"/>
  </joint>
</robot>
"""


def odd_model() -> KinematicModel:
    return KinematicModel.from_urdf(ODD_URDF, "world", "tip")


def _pin_relative(model_pin, data, q_pin, base: str, flange: str) -> np.ndarray:
    pin.forwardKinematics(model_pin, data, q_pin)
    pin.updateFramePlacements(model_pin, data)
    Tb = data.oMf[model_pin.getFrameId(base)].homogeneous
    Tf = data.oMf[model_pin.getFrameId(flange)].homogeneous
    return se3.inv(Tb) @ Tf


def _full_q(m: KinematicModel, q: np.ndarray) -> np.ndarray:
    """Configuration of the *full* pinocchio model with the chain joints at q, others neutral."""
    full = m.pin_full_model
    qf = pin.neutral(full)
    for k, nm in enumerate(m.joint_names):
        jm = full.joints[full.getJointId(nm)]
        if jm.nq == 2:
            qf[jm.idx_q:jm.idx_q + 2] = [np.cos(q[k]), np.sin(q[k])]
        else:
            qf[jm.idx_q] = q[k]
    return qf


def _fd_jacobian(m, q, x, T0b, T0c, h=1e-6):
    Jn = np.zeros((q.shape[0], 6, m.n_candidates))
    for j in range(m.n_candidates):
        e = np.zeros_like(x)
        e[j] = h
        Tp, Tm = m.predict(q, x + e, T0b, T0c), m.predict(q, x - e, T0b, T0c)
        Jn[:, :3, j] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        for k in range(q.shape[0]):
            Jn[k, 3:, j] = se3.R_to_rotvec(Tp[k, :3, :3] @ Tm[k, :3, :3].T) / (2 * h)
    return Jn


# -- construction ------------------------------------------------------------------------------


def test_chain_joints_limits_and_candidates():
    m = load_model("ur5e")
    assert m.joint_names == ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                             "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    assert m.lower.shape == m.upper.shape == (6,)
    assert m.upper[2] == pytest.approx(np.pi) and m.lower[0] == pytest.approx(-2 * np.pi)
    c = m.candidates
    assert len(c) == 6 + 7 * 6 + 6 == m.n_candidates
    assert c[0] == Param("base.tx", "base", None, "tx")
    assert c[5].name == "base.rz"
    assert c[6] == Param("shoulder_pan_joint.tx", "joint", "shoulder_pan_joint", "tx")
    assert c[12] == Param("shoulder_pan_joint.offset", "joint", "shoulder_pan_joint", "offset")
    assert c[-1] == Param("camera.rz", "camera", None, "rz")
    assert m.index("elbow_joint.offset") == 6 + 7 * 2 + 6
    iiwa = load_model("iiwa7")
    assert iiwa.n == 7 and iiwa.n_candidates == 6 + 49 + 6


def test_joints_argument_must_match_chain():
    text = urdf_text("ur5e")
    names = list(load_model("ur5e").joint_names)
    assert KinematicModel.from_urdf(text, "base_link", "tool0", joints=names).joint_names == tuple(names)
    with pytest.raises(ModelError, match=r"missing \['wrist_3_joint'\]"):
        KinematicModel.from_urdf(text, "base_link", "tool0", joints=names[:-1])
    with pytest.raises(ModelError, match=r"extra \['gripper'\]"):
        KinematicModel.from_urdf(text, "base_link", "tool0", joints=names + ["gripper"])
    with pytest.raises(ModelError, match="order"):
        KinematicModel.from_urdf(text, "base_link", "tool0", joints=names[::-1])


def test_frames_that_are_not_joined_raise_naming_both():
    text = urdf_text("ur5e")
    with pytest.raises(ModelError, match=r"'tool0'.*'base_link'|'base_link'.*'tool0'"):
        KinematicModel.from_urdf(text, "tool0", "base_link")  # reversed: flange upstream of base
    with pytest.raises(ModelError, match="'no_such_link'"):
        KinematicModel.from_urdf(text, "base_link", "no_such_link")
    # two branches of one tree: the finger is not downstream of the arm
    with pytest.raises(ModelError, match=r"'arm'.*'finger'"):
        KinematicModel.from_urdf(ODD_URDF, "arm", "finger")
    with pytest.raises(ModelError, match="cannot parse URDF"):
        KinematicModel.from_urdf("<robot name='x'><link", "a", "b")


def test_base_frame_need_not_be_root():
    m = KinematicModel.from_urdf(urdf_text("ur5e"), "shoulder_link", "tool0")
    assert m.joint_names[0] == "shoulder_lift_joint" and m.n == 5
    full = load_model("ur5e")
    rng = np.random.default_rng(3)
    q = random_q(full, rng, 5)
    # T_shoulder_tool0 = inv(T_base_shoulder(q1)) @ T_base_tool0(q)
    T_bs = KinematicModel.from_urdf(urdf_text("ur5e"), "base_link", "shoulder_link").fk_base_flange(q[:, :1])
    expect = se3.inv(T_bs) @ full.fk_base_flange(q)
    assert np.abs(m.fk_base_flange(q[:, 1:]) - expect).max() < 1e-12


def test_odd_chain_locks_branch_and_supports_prismatic_continuous_unaligned():
    m = odd_model()
    assert m.joint_names == ("lift", "spin", "tilt", "wrist")
    assert m.joint_types == ("prismatic", "revolute", "revolute", "revolute")
    assert np.allclose(m.axes[2], [0.6, 0, 0.8]) and np.allclose(m.axes[3], [0, -1, 0])
    assert m.lower[1] == pytest.approx(-np.pi) and m.upper[0] == pytest.approx(0.4)
    assert "finger_joint" not in m.pin_model.names


# -- forward kinematics vs pinocchio ------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOT_NAMES + ["odd"])
def test_fk_matches_pinocchio(name):
    m = odd_model() if name == "odd" else load_model(name)
    base, flange = (m.base_frame, m.flange_frame)
    full = m.pin_full_model
    data = full.createData()
    rng = np.random.default_rng(1)
    q = random_q(m, rng, 8)
    T = m.fk_base_flange(q)
    assert T.shape == (8, 4, 4)
    for k in range(8):
        ref = _pin_relative(full, data, _full_q(m, q[k]), base, flange)
        assert np.abs(T[k] - ref).max() < 1e-12
    assert np.abs(m.fk_base_flange(q[0]) - T[0]).max() < 1e-15  # single-shot form


@pytest.mark.parametrize("name", ROBOT_NAMES + ["odd"])
def test_error_parameterisation_matches_modified_pinocchio_model(name):
    """O_i -> O_i @ exp6(x_i[:6]) and q_i -> q_i + x_i[6], done directly on pinocchio's model."""
    m = odd_model() if name == "odd" else load_model(name)
    rng = np.random.default_rng(2)
    x = rng.normal(0, 2e-2, m.n_candidates)
    red = m.pin_model.copy()
    for i in range(m.n):
        s = m.joint_slice(i)
        red.jointPlacements[i + 1] = red.jointPlacements[i + 1] * pin.SE3(se3.exp6(x[s][:6]))
    data = red.createData()
    q = random_q(m, rng, 6)
    offs = np.array([x[m.joint_slice(i)][6] for i in range(m.n)])
    T = m.fk_base_flange(q, x)
    for k in range(6):
        ref = _pin_relative(red, data, m.pin_q(q[k] + offs), m.base_frame, m.flange_frame)
        assert np.abs(T[k] - ref).max() < 1e-12
    # mounts and composition
    T0b, T0c = se3.exp6(rng.normal(0, 1, 6)), se3.exp6(rng.normal(0, 0.3, 6))
    assert np.abs(m.T_board_base(x, T0b) - T0b @ se3.exp6(x[:6])).max() < 1e-14
    assert np.abs(m.T_flange_camera(x, T0c) - T0c @ se3.exp6(x[-6:])).max() < 1e-14
    P = m.predict(q, x, T0b, T0c)
    assert np.abs(P - m.T_board_base(x, T0b) @ T @ m.T_flange_camera(x, T0c)).max() < 1e-13


@pytest.mark.parametrize("name", ["ur5e", "odd"])
def test_origin_corrections_fold_offsets_into_the_origins(name):
    m = odd_model() if name == "odd" else load_model(name)
    rng = np.random.default_rng(4)
    x = rng.normal(0, 3e-2, m.n_candidates)
    corr = m.origin_corrections(x)
    assert set(corr) == set(m.joint_names)
    red = m.pin_model.copy()
    for i, nm in enumerate(m.joint_names):
        assert se3.is_rigid(corr[nm], 1e-12)
        red.jointPlacements[i + 1] = red.jointPlacements[i + 1] * pin.SE3(corr[nm])
    data = red.createData()
    q = random_q(m, rng, 5)
    T = m.fk_base_flange(q, x)
    for k in range(5):  # q unchanged: the offsets now live in the origins
        assert np.abs(T[k] - _pin_relative(red, data, m.pin_q(q[k]), m.base_frame, m.flange_frame)).max() < 1e-12


# -- SE(3) batch helpers -----------------------------------------------------------------------


def test_exp6_batch_and_right_jacobian():
    rng = np.random.default_rng(5)
    xi = rng.normal(0, 0.7, (6, 6))
    xi[1, 3:] *= 1e-5  # small-angle branches
    xi[2, 3:] = 0.0
    xi[3, 3:] *= 3e-3
    E = exp6_batch(xi)
    Jr = right_jacobian_batch(xi)
    h = 1e-5
    for i in range(6):
        M = np.zeros((4, 4))
        M[:3, :3], M[:3, 3] = se3.skew(xi[i, 3:]), xi[i, :3]
        assert np.abs(E[i] - scipy.linalg.expm(M)).max() < 2e-15  # the matrix exponential itself
        assert np.abs(E[i] - pin.exp6(pin.Motion(xi[i])).homogeneous).max() < 1e-13  # pinocchio: ~2e-14 near 1e-3 rad
        # calib.se3.exp6 is the same map but loses ~1e-11 to cancellation at angles ~1e-6 rad
        assert np.abs(E[i] - se3.exp6(xi[i])).max() < 1e-10
        assert np.abs(Jr[i] - pin.Jexp6(pin.Motion(xi[i]))).max() < 1e-8  # pinocchio's series differ ~1e-9
        # exp6(xi + d) = exp6(xi) exp6(Jr d)
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            # pinocchio's exp6/log6 here: calib.se3's lose digits at angles between 1e-8 and ~1e-4 rad
            col = pin.log6(pin.exp6(pin.Motion(xi[i] - d)).inverse() * pin.exp6(pin.Motion(xi[i] + d))).vector / (2 * h)
            assert np.abs(col - Jr[i][:, j]).max() < 1e-8


# -- Jacobian ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOT_NAMES + ["odd"])
def test_analytic_jacobian_matches_finite_differences(name):
    m = odd_model() if name == "odd" else load_model(name)
    rng = np.random.default_rng(6)
    q = random_q(m, rng, 4)
    x = rng.normal(0, 1e-2, m.n_candidates)  # away from zero: exercises the exp6 right Jacobians
    T0b, T0c = se3.exp6(rng.normal(0, 1, 6)), se3.exp6(rng.normal(0, 0.3, 6))
    T, J = m.jacobian(q, x, T0b, T0c)
    assert J.shape == (4, 6, m.n_candidates)
    assert np.abs(T - m.predict(q, x, T0b, T0c)).max() < 1e-14
    Jn = _fd_jacobian(m, q, x, T0b, T0c)
    for j in range(m.n_candidates):
        err = np.abs(J[:, :, j] - Jn[:, :, j]).max() / max(np.abs(Jn[:, :, j]).max(), 1e-3)
        assert err < 1e-6, (m.candidates[j].name, err)
    cols = [0, 7, 12, m.n_candidates - 1]
    _, Jc = m.jacobian(q, x, T0b, T0c, cols=cols)
    assert np.array_equal(Jc, J[:, :, cols])


def test_pose_evaluator_matches_the_checked_api():
    """The solver's evaluator (inputs checked once) gives the same poses, Jacobian columns and
    mounts as the per-call API, and refuses a wrong-sized x or out-of-range columns."""
    m = odd_model()
    rng = np.random.default_rng(8)
    q = random_q(m, rng, 5)
    x = rng.normal(0, 1e-2, m.n_candidates)
    T0b, T0c = se3.exp6(rng.normal(0, 1, 6)), se3.exp6(rng.normal(0, 0.3, 6))
    cols = [1, 9, 13, m.n_candidates - 2]
    ev = m.evaluator(q, T0b, T0c, cols)
    assert ev.n_shots == 5 and ev.cols == tuple(cols)
    assert np.array_equal(ev.poses(x), m.predict(q, x, T0b, T0c))
    T, J = ev.poses_and_jacobian(x)
    T_ref, J_ref = m.jacobian(q, x, T0b, T0c, cols=cols)
    assert np.array_equal(T, T_ref) and np.array_equal(J, J_ref)
    Tbb, Tfc = ev.mounts(x)
    assert np.allclose(Tbb, m.T_board_base(x, T0b), atol=1e-15)
    assert np.allclose(Tfc, m.T_flange_camera(x, T0c), atol=1e-15)
    assert m.evaluator(q, T0b, T0c).cols == tuple(range(m.n_candidates))
    with pytest.raises(CalibrationError, match="x must have shape"):
        ev.poses(x[:-1])
    with pytest.raises(CalibrationError, match="out of range"):
        m.evaluator(q, T0b, T0c, [m.n_candidates])


def test_offset_columns_equal_pinocchio_frame_jacobian():
    """At x = 0 with identity mounts the offset columns are pinocchio's joint columns of the
    flange's LOCAL_WORLD_ALIGNED frame Jacobian (velocity of the flange origin, world axes)."""
    for name in ROBOT_NAMES:
        m = load_model(name)
        red = m.pin_model
        data = red.createData()
        fid = red.getFrameId(m.flange_frame)
        R_bw = se3.inv(data.oMf[red.getFrameId(m.base_frame)].homogeneous)
        q = random_q(m, np.random.default_rng(7), 3)
        _, J = m.jacobian(q, None, np.eye(4), np.eye(4), cols=[12 + 7 * i for i in range(m.n)])
        pin.framesForwardKinematics(red, data, m.pin_q(q[0]))
        R_bw = se3.inv(data.oMf[red.getFrameId(m.base_frame)].homogeneous)[:3, :3]
        for k in range(3):
            qp = m.pin_q(q[k])
            pin.computeJointJacobians(red, data, qp)
            pin.updateFramePlacements(red, data)
            Jp = pin.getFrameJacobian(red, data, fid, pin.LOCAL_WORLD_ALIGNED)
            assert np.abs(J[k, :3] - R_bw @ Jp[:3]).max() < 1e-12
            assert np.abs(J[k, 3:] - R_bw @ Jp[3:]).max() < 1e-12


def test_parameterisation_matches_the_independent_simulated_world():
    """mocks.world builds its TRUE robot directly on pinocchio (origin @ exp6(twist), q + offset);
    the model with the same x must reproduce its camera poses."""
    from mocks.world import SimWorld

    w = SimWorld.create("kr6_r900", seed=3)
    m = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
    x = m.zeros()
    for i in range(m.n):
        x[6 + 7 * i:12 + 7 * i] = w.joint_origin_twists[i]
        x[12 + 7 * i] = w.joint_offsets_rad[i]
    q = random_q(m, np.random.default_rng(8), 6)
    T = m.predict(q, x, se3.inv(w.T_base_board), w.T_flange_camera)
    for k in range(6):
        assert np.abs(T[k] - w.true_T_board_camera(q[k])).max() < 1e-12
