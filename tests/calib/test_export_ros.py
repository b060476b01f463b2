"""ROS exports: the UR kinematics YAML rebuilt the way ur_description's ur_macro.xacro builds its chain
equals the corrected URDF's base -> tool0; the joint-origin YAML, TF YAML and static TF commands
reproduce the transforms; every fixture's corrected URDF passes urdfdom's check_urdf."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from calib.errors import ModelError
from calib.export import (
    corrected_urdf,
    joint_origins_yaml,
    right_multiply_origins,
    static_transform_commands,
    tf_yaml,
    urdf_origin_to_T,
)
from calib.model import KinematicModel
from calib.se3 import inv, make_T, rotvec_to_R
from calib.ur_kinematics import UR_ENTRIES, is_ur_chain, ur_kinematics, ur_kinematics_yaml

ROBOTS = Path(__file__).resolve().parents[2] / "fixtures" / "robots"
CASES = {"ur5e": ("base_link", "tool0"), "kr6_r900": ("base_link", "flange"), "iiwa7": ("iiwa_link_0", "iiwa_link_ee")}
UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
PI = repr(math.pi)


def _random_T(rng, scale=0.1):
    return make_T(rotvec_to_R(rng.normal(scale=0.5, size=3)), rng.normal(scale=scale, size=3))


def _corrected(nominal: str, base: str, flange: str, seed: int, sigma: float = 1e-3):
    """Corrected URDF text with random joint-origin errors and joint offsets (the calibration's x)."""
    km = KinematicModel.from_urdf(nominal, base, flange)
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=sigma, size=km.n_candidates)
    for i in range(km.n):  # offsets of a few mrad up to 0.05 rad: the rpy must carry them exactly
        x[km.joint_slice(i)][-1:] = rng.uniform(-0.05, 0.05)
        x[6 + 7 * i + 6] = rng.uniform(-0.05, 0.05)
    text = corrected_urdf(nominal, base_frame=base, flange_frame=flange, T_board_base=_random_T(rng, 0.5),
                          T_flange_camera=_random_T(rng, 0.05), origin_corrections=km.origin_corrections(x))
    return text, km, x


def _ur_macro_urdf(kin: dict, prefix: str = "") -> str:
    """The chain ur_description's ur_macro.xacro builds from a kinematics YAML (links and joints of
    the main serial chain only, no meshes): base_link -> base_link_inertia (rpy 0 0 pi) -> six
    revolute joints about z with the YAML's origins -> wrist_3_link -> flange -> tool0."""
    links = ["base_link", "base_link_inertia", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
             "wrist_2_link", "wrist_3_link", "flange", "tool0"]
    out = ['<robot name="ur_from_yaml">'] + [f'<link name="{prefix}{n}"/>' for n in links]
    out.append(f'<joint name="{prefix}base_link-base_link_inertia" type="fixed"><parent link="{prefix}base_link"/>'
               f'<child link="{prefix}base_link_inertia"/><origin xyz="0 0 0" rpy="0 0 {PI}"/></joint>')
    for k, (entry, joint) in enumerate(zip(UR_ENTRIES, UR_JOINTS, strict=True)):
        e = kin[entry]
        out.append(
            f'<joint name="{prefix}{joint}" type="revolute"><parent link="{prefix}{links[k + 1]}"/>'
            f'<child link="{prefix}{links[k + 2]}"/>'
            f'<origin xyz="{e["x"]!r} {e["y"]!r} {e["z"]!r}" rpy="{e["roll"]!r} {e["pitch"]!r} {e["yaw"]!r}"/>'
            f'<axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="150" velocity="3.14"/></joint>')
    out.append(f'<joint name="{prefix}wrist_3-flange" type="fixed"><parent link="{prefix}wrist_3_link"/>'
               f'<child link="{prefix}flange"/><origin xyz="0 0 0" rpy="0 {-math.pi / 2!r} {-math.pi / 2!r}"/></joint>')
    out.append(f'<joint name="{prefix}flange-tool0" type="fixed"><parent link="{prefix}flange"/>'
               f'<child link="{prefix}tool0"/><origin xyz="0 0 0" rpy="{math.pi / 2!r} 0 {math.pi / 2!r}"/></joint>')
    return "\n".join(out + ["</robot>"])


def _fk(urdf: str, joints, q, a: str, b: str) -> np.ndarray:
    """T_a_b at joint values q (by name order `joints`) with pinocchio."""
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    qv = pin.neutral(model)
    for name, v in zip(joints, q, strict=True):
        qv[model.joints[model.getJointId(name)].idx_q] = v
    pin.framesForwardKinematics(model, data, qv)
    return inv(data.oMf[model.getFrameId(a)].homogeneous) @ data.oMf[model.getFrameId(b)].homogeneous


def _check_ur_yaml_fk(corrected: str, base: str, dh_base_in_corrected: str, joints, seed: int, prefix: str = ""):
    kin = ur_kinematics(corrected, base, joints)
    doc = yaml.safe_load(ur_kinematics_yaml(kin, comment="test"))
    assert set(doc["kinematics"]) == set(UR_ENTRIES) | {"hash"} and doc["kinematics"]["hash"].startswith("calib_")
    built = _ur_macro_urdf(doc["kinematics"], prefix)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        T_yaml = _fk(built, [prefix + j for j in UR_JOINTS], q, prefix + "base_link_inertia", prefix + "tool0")
        T_urdf = _fk(corrected, joints, q, dh_base_in_corrected, prefix + "tool0")
        np.testing.assert_allclose(T_yaml, T_urdf, atol=1e-9, rtol=0)
    return doc


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ur_yaml_built_like_ur_macro_equals_the_corrected_urdf(seed):
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    text, km, _x = _corrected(nominal, "base_link", "tool0", seed)
    doc = _check_ur_yaml_fk(text, "base_link", "base_link", km.joint_names, seed)
    # The joint offsets are in the entries: the YAML of the nominal URDF differs from it by them.
    nom = yaml.safe_load(ur_kinematics_yaml(ur_kinematics(nominal, "base_link", km.joint_names)))["kinematics"]
    assert abs(doc["kinematics"]["shoulder"]["yaw"] - nom["shoulder"]["yaw"]) > 1e-4
    # Nominal fixture: the entries are ur_description's usual UR5e values (d1 = 0.1625, a2 = -0.425, ...).
    assert nom["shoulder"]["z"] == pytest.approx(0.1625) and nom["forearm"]["x"] == pytest.approx(-0.425)
    assert nom["upper_arm"]["roll"] == pytest.approx(math.pi / 2) and nom["wrist_1"]["z"] == pytest.approx(0.1333)


def test_ur_yaml_of_a_ur_description_style_urdf_with_prefix_and_base_link_inertia():
    """A URDF as ur_description generates it (REP-103 base_link, base_link_inertia = DH base), prefixed."""
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    base_kin = yaml.safe_load(ur_kinematics_yaml(ur_kinematics(nominal, "base_link", UR_JOINTS)))["kinematics"]
    ur_style = _ur_macro_urdf(base_kin, prefix="left_")
    joints = tuple("left_" + j for j in UR_JOINTS)
    assert is_ur_chain(joints) and not is_ur_chain(UR_JOINTS[:5]) and not is_ur_chain(("a",) * 6)
    text, km, _x = _corrected(ur_style, "left_base_link", "left_tool0", 7)
    _check_ur_yaml_fk(text, "left_base_link", "left_base_link_inertia", km.joint_names, 7, prefix="left_")


def test_ur_yaml_rotates_joint_axes_that_are_not_z():
    """The same arm written with shoulder_lift and wrist_2 about y: the YAML (all about z) still matches."""
    nominal = (ROBOTS / "ur5e.urdf").read_text()
    robot = ET.fromstring(nominal)
    joints = {j.get("name"): j for j in robot.findall("joint")}
    B = make_T(rotvec_to_R([-math.pi / 2, 0, 0]), np.zeros(3))  # maps z onto y
    order = [j.get("name") for j in robot.findall("joint")]
    from calib.export import T_to_urdf_origin

    def set_origin(j, T):
        xyz, rpy = T_to_urdf_origin(T)
        j.find("origin").set("xyz", " ".join(map(repr, xyz)))
        j.find("origin").set("rpy", " ".join(map(repr, rpy)))

    for name in ("shoulder_lift_joint", "wrist_2_joint"):
        j = joints[name]
        nxt = joints[order[order.index(name) + 1]]
        set_origin(j, urdf_origin_to_T([float(v) for v in j.find("origin").get("xyz").split()],
                                       [float(v) for v in j.find("origin").get("rpy").split()]) @ inv(B))
        set_origin(nxt, B @ urdf_origin_to_T([float(v) for v in nxt.find("origin").get("xyz").split()],
                                             [float(v) for v in nxt.find("origin").get("rpy").split()]))
        j.find("axis").set("xyz", "0 1 0")
    rotated = ET.tostring(robot, encoding="unicode")
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = rng.uniform(-3, 3, 6)
        np.testing.assert_allclose(_fk(rotated, UR_JOINTS, q, "base_link", "tool0"),
                                   _fk(nominal, UR_JOINTS, q, "base_link", "tool0"), atol=1e-12)
    text, km, _x = _corrected(rotated, "base_link", "tool0", 4)
    _check_ur_yaml_fk(text, "base_link", "base_link", km.joint_names, 4)


def test_ur_yaml_refuses_a_tool0_off_the_wrist_axis():
    nominal = (ROBOTS / "ur5e.urdf").read_text()

    def tool0_at(xyz: str, rpy: str = "1.5707963267948966 0 1.5707963267948966") -> str:
        out = re.sub(r'(<joint name="flange-tool0".*?<origin )xyz="0 0 0" rpy="[^"]*"', rf'\g<1>xyz="{xyz}" rpy="{rpy}"',
                     nominal, flags=re.S)
        assert out != nominal
        return out

    # The flange's x is the wrist_3 axis: tool0 shifted sideways (flange y) cannot be expressed...
    with pytest.raises(ModelError, match="cannot express"):
        ur_kinematics(tool0_at("0 0.01 0"), "base_link", UR_JOINTS)
    # ... shifted along the axis and turned about it, it can (folded into the wrist_3 entry).
    from calib.export import T_to_urdf_origin

    T = make_T(rotvec_to_R([0.1, 0, 0]), [0.01, 0, 0]) @ urdf_origin_to_T([0, 0, 0], [math.pi / 2, 0, math.pi / 2])
    xyz, rpy = T_to_urdf_origin(T)
    along = tool0_at(" ".join(map(repr, xyz)), " ".join(map(repr, rpy)))
    _check_ur_yaml_fk(along, "base_link", "base_link", UR_JOINTS, 2)
    with pytest.raises(ModelError, match="not a UR arm"):
        ur_kinematics(nominal, "base_link", UR_JOINTS[::-1])


def test_joint_origins_yaml_gives_the_corrected_origins():
    nominal = (ROBOTS / "kr6_r900.urdf").read_text()
    base, flange = CASES["kr6_r900"]
    text, km, x = _corrected(nominal, base, flange, 5)
    C = km.origin_corrections(x)
    offsets = {nm: float(x[6 + 7 * i + 6]) for i, nm in enumerate(km.joint_names)}
    doc = yaml.safe_load(joint_origins_yaml(nominal, C, offsets_rad=offsets, comment="a\nb"))
    assert doc["format"] == "station.joint_origins/1" and list(doc["joints"]) == list(km.joint_names)
    # A xacro user substitutes the origins into the nominal file: the kinematics become the corrected ones.
    subst = {}
    for name, e in doc["joints"].items():
        T_orig = urdf_origin_to_T(e["origin"]["xyz"], e["origin"]["rpy"])
        N = urdf_origin_to_T(e["nominal"]["xyz"], e["nominal"]["rpy"])
        np.testing.assert_allclose(T_orig, N @ urdf_origin_to_T(e["correction"]["xyz"], e["correction"]["rpy"]), atol=1e-12)
        subst[name] = inv(N) @ T_orig
        assert e["offset_rad"] == offsets[name]
    rebuilt = right_multiply_origins(nominal, subst)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-1, 1, km.n)
        np.testing.assert_allclose(_fk(rebuilt, km.joint_names, q, base, flange), _fk(text, km.joint_names, q, base, flange),
                                   atol=1e-12)


def test_tf_yaml_and_static_transform_commands_reproduce_the_transforms():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(9)
    tfs = [("board", "base_link", _random_T(rng, 0.5)), ("tool0", "camera_optical", _random_T(rng, 0.05))]
    doc = yaml.safe_load(tf_yaml(tfs, comment="x"))
    for e, (parent, child, T) in zip(doc["transforms"], tfs, strict=True):
        assert e["header"]["frame_id"] == parent and e["child_frame_id"] == child
        t, r = e["transform"]["translation"], e["transform"]["rotation"]
        R = Rotation.from_quat([r["x"], r["y"], r["z"], r["w"]]).as_matrix()
        np.testing.assert_allclose(make_T(R, [t["x"], t["y"], t["z"]]), T, atol=1e-12)
        np.testing.assert_allclose(urdf_origin_to_T(e["xyz"], e["rpy"]), T, atol=1e-12)
    sh = static_transform_commands(tfs, comment="y")
    assert sh.startswith("#!/bin/sh\n")
    cmds = [ln for ln in sh.splitlines() if ln.startswith("ros2 run tf2_ros static_transform_publisher")]
    assert len(cmds) == 2
    for cmd, (parent, child, T) in zip(cmds, tfs, strict=True):
        a = dict(re.findall(r"--([a-z-]+) (\S+)", cmd))
        assert a["frame-id"] == parent and a["child-frame-id"] == child and cmd.endswith(" &")
        R = Rotation.from_quat([float(a[k]) for k in ("qx", "qy", "qz", "qw")]).as_matrix()
        np.testing.assert_allclose(make_T(R, [float(a[k]) for k in "xyz"]), T, atol=1e-12)
    ros1 = [ln.split()[3:] for ln in sh.splitlines() if ln.startswith("# rosrun")]
    assert [r[-2:] for r in ros1] == [[p, c] for p, c, _ in tfs]
    if os.name == "posix" and shutil.which("sh"):
        assert subprocess.run(["sh", "-n"], input=sh, text=True).returncode == 0  # valid shell syntax


CHECK_URDF = shutil.which("check_urdf")


@pytest.mark.skipif(CHECK_URDF is None and not os.environ.get("CI"),
                    reason="check_urdf not installed (Debian liburdfdom-tools; .ci/run installs it)")
@pytest.mark.parametrize("robot", sorted(CASES))
def test_corrected_urdf_passes_check_urdf(robot, tmp_path):
    assert CHECK_URDF is not None, "check_urdf missing: install liburdfdom-tools"
    base, flange = CASES[robot]
    text, _km, _x = _corrected((ROBOTS / f"{robot}.urdf").read_text(), base, flange, 11)
    path = tmp_path / "corrected.urdf"
    path.write_text(text)
    r = subprocess.run([CHECK_URDF, str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Successfully Parsed XML" in r.stdout and "root Link: board" in r.stdout
    assert "camera_optical" in r.stdout
    # And a broken one is refused (so the test can fail).
    path.write_text(re.sub(r'<link name="camera_optical"\s*/>', "", text))
    assert subprocess.run([CHECK_URDF, str(path)], capture_output=True, text=True).returncode != 0
