"""calib.export: the corrected URDF loads in pinocchio and reproduces the calibrated model exactly."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from calib.errors import ModelError
from calib.export import T_to_urdf_origin, corrected_urdf, urdf_origin_to_T
from calib.se3 import exp6, inv, make_T, rotvec_to_R

ROBOTS = Path(__file__).resolve().parents[2] / "fixtures" / "robots"
CASES = {
    "ur5e": ("base_link", "tool0"),
    "kr6_r900": ("base_link", "flange"),
    "iiwa7": ("iiwa_link_0", "iiwa_link_ee"),
}


def _random_T(rng, scale=1.0) -> np.ndarray:
    return make_T(rotvec_to_R(rng.normal(size=3)), rng.normal(scale=scale, size=3))


def _chain_joints(root: ET.Element, base: str, flange: str) -> list[ET.Element]:
    by_child = {j.find("child").get("link"): j for j in root.iter("joint")}
    out, link = [], flange
    while link != base:
        j = by_child[link]
        out.append(j)
        link = j.find("parent").get("link")
    return out[::-1]


def _random_corrections(urdf: str, base: str, flange: str, rng) -> dict[str, np.ndarray]:
    """exp6(delta) @ rotation(axis, offset) for every moving joint of the chain."""
    out = {}
    for j in _chain_joints(ET.fromstring(urdf), base, flange):
        if j.get("type") == "fixed":
            continue
        a = np.array([float(t) for t in j.find("axis").get("xyz").split()])
        d = rng.uniform(-0.05, 0.05)
        delta = np.concatenate([rng.normal(scale=1e-3, size=3), rng.normal(scale=1e-3, size=3)])
        out[j.get("name")] = exp6(delta) @ make_T(rotvec_to_R(a / np.linalg.norm(a) * d), np.zeros(3))
    return out


def _expected_board_camera(urdf, base, flange, corrections, T_board_base, T_flange_camera, q) -> np.ndarray:
    """Independent reference: right-multiply pinocchio's jointPlacements of the nominal model
    (which fold in any preceding fixed joints, so right-multiplying them is the same as
    right-multiplying the URDF origin)."""
    model = pin.buildModelFromXML(urdf)
    for name, C in corrections.items():
        jid = model.getJointId(name)
        model.jointPlacements[jid] = model.jointPlacements[jid] * pin.SE3(C)
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    T_root_base = data.oMf[model.getFrameId(base)].homogeneous
    T_root_flange = data.oMf[model.getFrameId(flange)].homogeneous
    return T_board_base @ inv(T_root_base) @ T_root_flange @ T_flange_camera


def _fk(model, frame, q):
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[model.getFrameId(frame)].homogeneous


# -- origin helpers ---------------------------------------------------------------------------------


def test_urdf_origin_matches_pinocchio_rpy_convention():
    rng = np.random.default_rng(1)
    for _ in range(50):
        rpy = rng.uniform(-np.pi, np.pi, 3)
        xyz = rng.normal(size=3)
        T = urdf_origin_to_T(xyz, rpy)
        np.testing.assert_allclose(T[:3, :3], pin.rpy.rpyToMatrix(*rpy), atol=1e-15)
        np.testing.assert_array_equal(T[:3, 3], xyz)


@pytest.mark.parametrize("pitch_base", [np.pi / 2, -np.pi / 2, 0.0, 1.0])
@pytest.mark.parametrize("eps", [0.0, 1e-15, -1e-13, 1e-9, -1e-7, 1e-4])
def test_T_to_urdf_origin_round_trips_also_at_gimbal_lock(pitch_base, eps):
    rng = np.random.default_rng(2)
    for _ in range(20):
        roll, yaw = rng.uniform(-np.pi, np.pi, 2)
        T = urdf_origin_to_T(rng.normal(size=3), (roll, pitch_base + eps, yaw))
        xyz, rpy = T_to_urdf_origin(T)
        T2 = urdf_origin_to_T(xyz, rpy)
        np.testing.assert_allclose(T2, T, atol=2e-15, rtol=0)
        assert -np.pi / 2 <= rpy[1] <= np.pi / 2
        if abs(abs(pitch_base) - np.pi / 2) > 0.1:
            np.testing.assert_allclose(rpy, (roll, pitch_base + eps, yaw), atol=1e-12)


def test_T_to_urdf_origin_rejects_non_transforms():
    with pytest.raises(ValueError):
        T_to_urdf_origin(np.eye(3))
    with pytest.raises(ValueError):
        T_to_urdf_origin(np.full((4, 4), np.nan))


# -- the corrected URDF ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CASES))
def test_corrected_urdf_reproduces_calibrated_fk(name):
    base, flange = CASES[name]
    nominal = (ROBOTS / f"{name}.urdf").read_text()
    rng = np.random.default_rng(hash(name) % 2**32)
    corr = _random_corrections(nominal, base, flange, rng)
    T_board_base = _random_T(rng)
    T_flange_camera = _random_T(rng, 0.1)
    out = corrected_urdf(
        nominal,
        base_frame=base,
        flange_frame=flange,
        T_board_base=T_board_base,
        T_flange_camera=T_flange_camera,
        origin_corrections=corr,
    )
    model = pin.buildModelFromXML(out)
    nominal_model = pin.buildModelFromXML(nominal)
    assert list(model.names) == list(nominal_model.names)
    for _ in range(10):
        q = rng.uniform(nominal_model.lowerPositionLimit, nominal_model.upperPositionLimit)
        want = _expected_board_camera(nominal, base, flange, corr, T_board_base, T_flange_camera, q)
        np.testing.assert_allclose(_fk(model, "camera_optical", q), want, atol=1e-12, rtol=0)
        # The base frame sits at T_board_base whatever q is.
        np.testing.assert_allclose(_fk(model, base, q), T_board_base, atol=1e-12, rtol=0)


def test_corrected_urdf_keeps_everything_else():
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    rng = np.random.default_rng(3)
    corr = _random_corrections(nominal, "base_link", "tool0", rng)
    del corr["wrist_3_joint"]  # one joint left uncorrected
    out = corrected_urdf(
        nominal,
        base_frame="base_link",
        flange_frame="tool0",
        T_board_base=_random_T(rng),
        T_flange_camera=_random_T(rng, 0.1),
        origin_corrections=corr,
        comment="calibrated -- test",
    )
    a, b = ET.fromstring(nominal), ET.fromstring(out)  # plain ElementTree parses it
    links_a = [lk.get("name") for lk in a.iter("link")]
    links_b = [lk.get("name") for lk in b.iter("link")]
    assert sorted(links_b) == sorted(links_a + ["board", "camera_optical"])
    joints_a = {j.get("name"): j for j in a.iter("joint")}
    joints_b = {j.get("name"): j for j in b.iter("joint")}
    assert set(joints_b) == set(joints_a) | {"board-base_link", "tool0-camera_optical"}
    assert joints_b["board-base_link"].find("parent").get("link") == "board"
    assert joints_b["board-base_link"].get("type") == "fixed"
    assert joints_b["tool0-camera_optical"].find("child").get("link") == "camera_optical"
    for name, ja in joints_a.items():
        jb = joints_b[name]
        assert jb.get("type") == ja.get("type")
        assert ET.tostring(ja.find("limit")) == ET.tostring(jb.find("limit")) if ja.find("limit") is not None else True
        assert (ja.find("axis") is None) == (jb.find("axis") is None)
        if name not in corr:  # untouched origins keep their exact text
            assert ja.find("origin").attrib == jb.find("origin").attrib
    for link in a.iter("link"):
        lb = next(lk for lk in b.iter("link") if lk.get("name") == link.get("name"))
        assert [ET.tostring(c) for c in link.iter("collision")] == [ET.tostring(c) for c in lb.iter("collision")]
    assert not list(b.iter("calibration"))
    assert "<!-- calibrated - - test -->" in out
    assert "Universal Robots UR5e" in out  # the nominal file's comments are kept


def test_written_numbers_are_full_precision():
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    rng = np.random.default_rng(4)
    corr = _random_corrections(nominal, "base_link", "tool0", rng)
    T_bb, T_fc = _random_T(rng), _random_T(rng, 0.1)
    out = corrected_urdf(
        nominal, base_frame="base_link", flange_frame="tool0", T_board_base=T_bb, T_flange_camera=T_fc, origin_corrections=corr
    )
    joints = {j.get("name"): j for j in ET.fromstring(out).iter("joint")}
    nominal_joints = {j.get("name"): j for j in ET.fromstring(nominal).iter("joint")}

    def parsed(j):
        o = j.find("origin")
        return urdf_origin_to_T([float(t) for t in o.get("xyz").split()], [float(t) for t in o.get("rpy").split()])

    # Parsing the text gives back exactly the doubles T_to_urdf_origin produced.
    np.testing.assert_array_equal(parsed(joints["board-base_link"]), urdf_origin_to_T(*T_to_urdf_origin(T_bb)))
    np.testing.assert_allclose(parsed(joints["tool0-camera_optical"]), T_fc, atol=2e-15, rtol=0)
    for name, C in corr.items():
        np.testing.assert_allclose(parsed(joints[name]), parsed(nominal_joints[name]) @ C, atol=2e-15, rtol=0)
    xyz_text = joints["board-base_link"].find("origin").get("xyz")
    digits = [len(t.lstrip("-").replace(".", "").lstrip("0").split("e")[0]) for t in xyz_text.split()]
    assert max(digits) >= 15  # random doubles need 15-17 significant digits; nothing was rounded


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock_origin_survives_the_round_trip(pitch):
    """A correction that leaves a joint origin at pitch = +-pi/2 still reproduces the FK to 1e-12."""
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    j = next(j for j in ET.fromstring(nominal).iter("joint") if j.get("name") == "shoulder_lift_joint")
    o = j.find("origin")
    T0 = urdf_origin_to_T([float(t) for t in o.get("xyz").split()], [float(t) for t in o.get("rpy").split()])
    target = urdf_origin_to_T([0.001, -0.002, 0.003], [0.3, pitch, -1.1])
    corr = {"shoulder_lift_joint": inv(T0) @ target}
    rng = np.random.default_rng(5)
    T_bb = make_T(rotvec_to_R([0.0, pitch, 0.0]), [0.1, 0.2, 0.3])  # the board joint at gimbal lock too
    T_fc = _random_T(rng, 0.1)
    out = corrected_urdf(
        nominal, base_frame="base_link", flange_frame="tool0", T_board_base=T_bb, T_flange_camera=T_fc, origin_corrections=corr
    )
    model = pin.buildModelFromXML(out)
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 6)
        want = _expected_board_camera(nominal, "base_link", "tool0", corr, T_bb, T_fc, q)
        np.testing.assert_allclose(_fk(model, "camera_optical", q), want, atol=1e-12, rtol=0)


def _wrap_with_world(nominal: str, T_world_pedestal, T_pedestal_base) -> str:
    """The nominal URDF mounted on a pedestal: world -> pedestal -> base_link (two fixed joints)."""
    robot = ET.fromstring(nominal)
    for _k, (parent, child, T) in enumerate(
        [("world", "pedestal", T_world_pedestal), ("pedestal", "base_link", T_pedestal_base)]
    ):
        xyz, rpy = T_to_urdf_origin(T)
        j = ET.Element("joint", {"name": f"{parent}-{child}", "type": "fixed"})
        ET.SubElement(j, "parent", {"link": parent})
        ET.SubElement(j, "child", {"link": child})
        ET.SubElement(j, "origin", {"xyz": " ".join(map(repr, xyz)), "rpy": " ".join(map(repr, rpy))})
        robot.insert(0, j)
        robot.insert(0, ET.Element("link", {"name": parent}))
    return ET.tostring(robot, encoding="unicode")


def test_base_frame_below_the_root_attaches_the_board_to_the_root():
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    rng = np.random.default_rng(6)
    T_wp, T_pb = _random_T(rng), _random_T(rng)
    wrapped = _wrap_with_world(nominal, T_wp, T_pb)
    corr = _random_corrections(wrapped, "base_link", "tool0", rng)
    T_bb, T_fc = _random_T(rng), _random_T(rng, 0.1)
    out = corrected_urdf(
        wrapped, base_frame="base_link", flange_frame="tool0", T_board_base=T_bb, T_flange_camera=T_fc, origin_corrections=corr
    )
    joints = {j.get("name"): j for j in ET.fromstring(out).iter("joint")}
    assert joints["board-world"].find("child").get("link") == "world"
    model = pin.buildModelFromXML(out)
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 6)
        want = _expected_board_camera(wrapped, "base_link", "tool0", corr, T_bb, T_fc, q)
        np.testing.assert_allclose(_fk(model, "camera_optical", q), want, atol=1e-12, rtol=0)
        np.testing.assert_allclose(_fk(model, "base_link", q), T_bb, atol=1e-12, rtol=0)
        np.testing.assert_allclose(_fk(model, "world", q), T_bb @ inv(T_wp @ T_pb), atol=1e-12, rtol=0)


def _kw(**over):
    kw = dict(
        base_frame="base_link",
        flange_frame="tool0",
        T_board_base=np.eye(4),
        T_flange_camera=np.eye(4),
        origin_corrections={},
    )
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    "over,match",
    [
        (dict(base_frame="nope"), "base_frame 'nope' is not a link"),
        (dict(flange_frame="nope"), "flange_frame 'nope' is not a link"),
        (dict(base_frame="forearm_link"), "base_frame 'forearm_link' hangs below the revolute joint 'elbow_joint'"),
        (dict(base_frame="tool0", flange_frame="base_link"), "not below base_frame"),
        (dict(origin_corrections={"nope": np.eye(4)}), "unknown joint 'nope'"),
        (dict(base_frame="upper_arm_link", origin_corrections={"shoulder_pan_joint": np.eye(4)}), "hangs below"),
        (dict(flange_frame="forearm_link", origin_corrections={"wrist_1_joint": np.eye(4)}), "'wrist_1_joint', which is not on"),
        (dict(origin_corrections={"elbow_joint": 2 * np.eye(4)}), "correction of joint 'elbow_joint': not a rigid"),
        (dict(T_board_base=np.eye(3)), "T_board_base: expected a 4x4"),
        (dict(T_flange_camera=np.diag([1.0, 1.0, -1.0, 1.0])), "T_flange_camera: not a rigid"),
        (dict(camera_link="tool0"), "camera_link 'tool0' already exists"),
    ],
)
def test_errors_name_the_culprit(over, match):
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    with pytest.raises(ModelError, match=match):
        corrected_urdf(nominal, **_kw(**over))


def test_malformed_urdf_is_a_model_error():
    with pytest.raises(ModelError, match="not well-formed"):
        corrected_urdf("<robot><link name='a'></robot>", **_kw())
