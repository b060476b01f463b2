"""Eye-to-hand (camera fixed in the cell, board on the flange) in calib/: the model's chain
T_camera_board = T_camera_base @ T_base_flange(q, x) @ T_flange_board against the product built
by hand, its Jacobian against finite differences, Shah's guess and the identification against a
known truth."""

from __future__ import annotations

import numpy as np
import pytest

from calib import se3
from calib.errors import CalibrationError, ModelError
from calib.handeye import shah
from calib.identify import identify, select_identifiable
from calib.model import EYE_TO_HAND, KinematicModel
from calib.precondition import Measurements, standard, weighted
from calib.sanity import check_motion_consistency
from tests.calib.calib_synth import ROBOTS, pose_error, random_q, random_truth, urdf_text
from tests.calib.test_model import _fd_jacobian


def _model(name: str = "ur5e") -> KinematicModel:
    base, flange = ROBOTS[name]
    return KinematicModel.from_urdf(urdf_text(name), base, flange, mount=EYE_TO_HAND)


def _mounts(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A camera ~0.8 m from the base and a board a few cm off the flange (random orientations)."""
    T_camera_base = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1.0, 3)), rng.normal(0, 0.5, 3) + [0, 0, 0.8])
    T_flange_board = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1.0, 3)), rng.normal(0, 0.05, 3))
    return T_camera_base, T_flange_board


def _by_hand(m: KinematicModel, q: np.ndarray, x: np.ndarray, Tcb: np.ndarray, Tfb: np.ndarray) -> np.ndarray:
    """T_board_camera from the chain written out: the mounts' twists applied with se3.exp6."""
    T_camera_board = (Tcb @ se3.exp6(x[:6])) @ m.fk_base_flange(q, x) @ (Tfb @ se3.exp6(x[-6:]))
    return se3.inv(T_camera_board)


def test_the_chain_is_camera_base_flange_board_and_names_say_so():
    m = _model()
    rng = np.random.default_rng(1)
    q = random_q(m, rng, 5)
    x = rng.normal(0, 1e-3, m.n_candidates)
    Tcb, Tfb = _mounts(rng)
    T = m.predict(q, x, Tcb, Tfb)
    assert np.abs(T - _by_hand(m, q, x, Tcb, Tfb)).max() < 1e-12
    assert m.mount == EYE_TO_HAND and (m.fixed_frame, m.tool_frame) == ("camera", "board")
    assert m.names[:6] == tuple(f"base.{k}" for k in ("tx", "ty", "tz", "rx", "ry", "rz"))
    assert m.names[-6:] == tuple(f"board.{k}" for k in ("tx", "ty", "tz", "rx", "ry", "rz"))
    assert {p.group for p in m.candidates} == {"base", "joint", "board"}
    # the chain measurement Shah and the motion check take is T_camera_board
    assert np.allclose(m.chain_poses(T), se3.inv(T))


def test_unknown_mount_is_refused_naming_the_choices():
    base, flange = ROBOTS["ur5e"]
    with pytest.raises(ModelError, match=r"unknown mount 'eye-on-base'.*eye-in-hand, eye-to-hand"):
        KinematicModel.from_urdf(urdf_text("ur5e"), base, flange, mount="eye-on-base")
    with pytest.raises(CalibrationError, match="unknown mount"):
        shah(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)), mount="hand-in-eye")


@pytest.mark.parametrize("name", ["ur5e", "iiwa7"])
def test_eye_to_hand_jacobian_matches_finite_differences(name):
    m = _model(name)
    rng = np.random.default_rng(6)
    q = random_q(m, rng, 4)
    x = rng.normal(0, 1e-2, m.n_candidates)
    Tcb, Tfb = _mounts(rng)
    T, J = m.jacobian(q, x, Tcb, Tfb)
    assert np.abs(T - m.predict(q, x, Tcb, Tfb)).max() < 1e-14
    Jn = _fd_jacobian(m, q, x, Tcb, Tfb)
    for j in range(m.n_candidates):
        err = np.abs(J[:, :, j] - Jn[:, :, j]).max() / max(np.abs(Jn[:, :, j]).max(), 1e-3)
        assert err < 1e-6, (m.candidates[j].name, err)


def _problem(m: KinematicModel, N: int, seed: int, pose_noise: float = 0.0):
    rng = np.random.default_rng(seed)
    x = random_truth(m, rng)
    Tcb, Tfb = _mounts(rng)
    q = random_q(m, rng, N)
    T = _by_hand(m, q, x, Tcb, Tfb)
    if pose_noise:
        for i in range(N):
            T[i] = T[i] @ se3.exp6(rng.normal(0, pose_noise, 6))
    return x, Tcb, Tfb, q, T, random_q(m, rng, 40)


def test_shah_eye_to_hand_recovers_the_camera_and_board_mounts_on_exact_kinematics():
    m = _model()
    rng = np.random.default_rng(3)
    Tcb, Tfb = _mounts(rng)
    q = random_q(m, rng, 12)
    T = _by_hand(m, q, m.zeros(), Tcb, Tfb)
    he = shah(m.fk_base_flange(q), T, mount=EYE_TO_HAND)
    dp, dr = pose_error(he.camera_base[None], Tcb[None])
    assert dp < 1e-9 and dr < 1e-9
    dp, dr = pose_error(he.flange_board[None], Tfb[None])
    assert dp < 1e-9 and dr < 1e-9
    # read as eye-in-hand, the same data do not fit: the roles matter
    wrong = shah(m.fk_base_flange(q), T)
    assert pose_error(wrong.T_flange_camera[None], Tfb[None])[0] > 1e-3


def test_motion_check_passes_on_the_chain_poses_and_catches_a_board_not_on_this_arm():
    m = _model()
    rng = np.random.default_rng(4)
    Tcb, Tfb = _mounts(rng)
    q = random_q(m, rng, 12)
    T = _by_hand(m, q, m.zeros(), Tcb, Tfb)
    ok = check_motion_consistency(m.fk_base_flange(q), m.chain_poses(T), mount=EYE_TO_HAND)
    assert "the board turns as the flange does" in ok.message
    # the joint readings of another arm's shots (shuffled): the board does not follow this flange
    with pytest.raises(CalibrationError, match=r"the board does not move with the arm.*seen from the camera"):
        check_motion_consistency(m.fk_base_flange(q[::-1]), m.chain_poses(T), mount=EYE_TO_HAND)


@pytest.mark.parametrize("make", [standard, weighted])
def test_identification_recovers_the_eye_to_hand_truth(make):
    m = _model()
    x, Tcb, Tfb, q, T, q_test = _problem(m, 30, 20, pose_noise=2e-6)
    he = shah(m.fk_base_flange(q), T, mount=EYE_TO_HAND)
    sel = select_identifiable(m, q, he.T_board_base, he.T_flange_camera)
    assert len(sel.kept) == 30 and not sel.unobservable  # 4 per revolute joint + 6, as eye-in-hand
    cov = np.tile(np.diag([4e-12] * 3 + [4e-12] * 3), (len(q), 1, 1))
    res = identify(m, q, Measurements(T, cov=cov), he.T_board_base, he.T_flange_camera, preconditioner=make(),
                   params=sel)
    assert res.success, res.message
    truth = _by_hand(m, q_test, x, Tcb, Tfb)
    dp, dr = pose_error(m.predict(q_test, res.x, he.T_board_base, he.T_flange_camera), truth)
    dp0, _dr0 = pose_error(m.predict(q_test, None, he.T_board_base, he.T_flange_camera), truth)
    assert dp < 2e-5 and dr < 5e-5, (dp, dr)
    assert dp0 / dp > 20, (dp0, dp)


# -- planning ---------------------------------------------------------------------------------------


def test_eye_to_hand_plan_shows_the_board_on_the_flange_to_the_fixed_camera():
    """Every planned view, re-checked with a fresh pinocchio model and cv2: the joints within the
    limits, the board (nominal FK @ rough board mount) facing the camera within the cone, enough
    corners inside the image with the margin, every corner above the table, the camera body clear
    of every link (coal distance); and the views spread the flange over the workspace."""
    import coal
    import cv2
    import pinocchio as pin

    from calib.planning import PlanOptions, plan_views
    from mocks.world import SimWorld

    w = SimWorld.create("ur5e", 4, mount=EYE_TO_HAND)
    o = PlanOptions(n_views=12, seed=2, standoff_m=0.3, cone_deg=35.0)
    plan = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_camera_rough, w.T_flange_board_rough,
                      w.camera, w.board, o, q_start=w.q_home, mount=EYE_TO_HAND)
    assert len(plan.views) == 12, plan.message
    model = pin.buildModelFromXML(w.urdf_text)
    data = model.createData()
    gm = pin.buildGeomFromUrdfString(model, w.urdf_text, pin.GeometryType.COLLISION)
    gd = pin.GeometryData(gm)
    fid, bid = model.getFrameId(w.flange_frame), model.getFrameId(w.base_frame)
    bx, by, bz = o.camera_body_m
    body = coal.Box(bx, by, bz)
    P = w.board.corners_board()
    flange_positions = []
    for v in plan.views:
        assert np.all(v.q >= w.lower) and np.all(v.q <= w.upper)
        pin.framesForwardKinematics(model, data, v.q)
        pin.updateGeometryPlacements(model, data, gm, gd)
        oMb = data.oMf[bid].homogeneous
        T_base_board = se3.inv(oMb) @ data.oMf[fid].homogeneous @ w.T_flange_board_rough
        assert np.allclose(T_base_board, v.T_base_camera, atol=1e-6)  # the view's tool pose: the board's
        T_cb = se3.inv(w.T_base_camera_rough) @ T_base_board
        # facing: the camera looks along board +z (at the printed face), within the cone
        assert T_cb[:3, 2] @ np.array([0, 0, 1.0]) > np.cos(np.deg2rad(o.cone_deg + 20))
        uv, _ = cv2.projectPoints(P, cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], w.camera.K, w.camera.dist)
        uv = uv.reshape(-1, 2)
        m = o.margin_px
        inside = ((P @ T_cb[:3, :3].T + T_cb[:3, 3])[:, 2] > 0) & (uv[:, 0] >= m) & (uv[:, 0] <= w.camera.width - 1 - m) \
            & (uv[:, 1] >= m) & (uv[:, 1] <= w.camera.height - 1 - m)
        assert inside.sum() >= o.min_corners
        assert (P @ T_base_board[:3, :3].T + T_base_board[:3, 3])[:, 2].min() > o.table_z_m
        Mc = oMb @ w.T_base_camera_rough @ se3.make_T(np.eye(3), [0, 0, -bz / 2])
        for g in range(len(gm.geometryObjects)):
            d = coal.distance(gm.geometryObjects[g].geometry, coal.Transform3s(gd.oMg[g].rotation, gd.oMg[g].translation),
                              body, coal.Transform3s(Mc[:3, :3], Mc[:3, 3]), coal.DistanceRequest(), coal.DistanceResult())
            assert d > 0, gm.geometryObjects[g].name
        flange_positions.append(data.oMf[fid].translation.copy())
    spread = np.ptp(np.array(flange_positions), axis=0)
    assert spread.max() > 0.1, spread  # the flange moves about, not only its wrist
