"""Export the identified model as a corrected URDF (pure: URDF text in, URDF text out).

The corrected URDF is the nominal one with
- a new root link ``board`` and a fixed joint ``board -> <root>`` carrying the identified base pose,
- each corrected joint's ``<origin>`` right-multiplied by its correction (which folds the joint
  offset in, so the file at the encoder reading q gives the calibrated pose; no ``<calibration>``),
- a new link ``camera_optical`` on a fixed joint ``<flange> -> camera_optical`` carrying the
  identified hand-eye transform.
Eye-to-hand (``mount="eye-to-hand"``: the camera fixed in the cell, the board on the flange): the
root stays the robot's; ``camera_optical`` hangs on a fixed joint ``<base> -> camera_optical``
carrying the identified T_base_camera, and ``board`` on a fixed joint ``<flange> -> board``
carrying T_flange_board.
Everything else (visuals, collisions, limits, other links, comments) is kept; joint and link names
are unchanged. Numbers are written with ``repr`` of Python floats, which round-trips exactly.

URDF ``rpy`` is fixed-axis roll-pitch-yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; an origin is
``T = [R(rpy), xyz; 0, 1]`` (translate, then rotate).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import ModelError
from calib.se3 import R_to_rpy, inv, is_rigid, make_T, rpy_to_R

F64 = NDArray[np.float64]


def urdf_origin_to_T(xyz: ArrayLike = (0.0, 0.0, 0.0), rpy: ArrayLike = (0.0, 0.0, 0.0)) -> F64:
    """URDF ``<origin xyz rpy>`` (m, rad) -> (4, 4) transform, ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return make_T(rpy_to_R(rpy), np.asarray(xyz, dtype=np.float64).reshape(3))


def T_to_urdf_origin(T: ArrayLike) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(4, 4) rigid transform -> (xyz in m, rpy in rad) with ``urdf_origin_to_T(xyz, rpy) == T``
    (``calib.se3.R_to_rpy``: exact at gimbal lock too; roll, yaw in (-pi, pi], pitch in
    [-pi/2, pi/2])."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite 4x4 transform, got shape {T.shape}")
    xyz = (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]))
    return xyz, R_to_rpy(T[:3, :3])


def _fmt(values: Sequence[float]) -> str:
    # repr of a Python float is the shortest string that parses back to the same double (<= 17 digits).
    return " ".join(repr(float(v) + 0.0) for v in values)


def _parse_floats(text: str | None, what: str) -> F64:
    if text is None:
        return np.zeros(3)
    try:
        v = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError as e:
        raise ModelError(f"URDF {what}: cannot parse {text!r} as three numbers") from e
    if v.shape != (3,):
        raise ModelError(f"URDF {what}: expected three numbers, got {text!r}")
    return v


def _origin_T(elem: ET.Element, what: str) -> F64:
    o = elem.find("origin")
    if o is None:
        return np.eye(4)
    return urdf_origin_to_T(_parse_floats(o.get("xyz"), f"{what} xyz"), _parse_floats(o.get("rpy"), f"{what} rpy"))


def _set_origin(elem: ET.Element, T: F64) -> None:
    xyz, rpy = T_to_urdf_origin(T)
    o = elem.find("origin")
    if o is None:
        o = ET.SubElement(elem, "origin")
    o.set("xyz", _fmt(xyz))
    o.set("rpy", _fmt(rpy))


def _check_T(T: ArrayLike, what: str) -> F64:
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4):
        raise ModelError(f"{what}: expected a 4x4 transform, got shape {A.shape}")
    if not is_rigid(A, tol=1e-9):
        raise ModelError(f"{what}: not a rigid transform (rotation not orthonormal or last row not [0 0 0 1])")
    return A


def corrected_urdf(
    nominal_urdf: str,
    *,
    base_frame: str,
    flange_frame: str,
    T_board_base: ArrayLike,
    T_flange_camera: ArrayLike,
    origin_corrections: Mapping[str, ArrayLike],
    board_link: str = "board",
    camera_link: str = "camera_optical",
    comment: str | None = None,
    mount: str = "eye-in-hand",
) -> str:
    """The calibrated URDF text.

    nominal_urdf: the nominal URDF (text). base_frame, flange_frame: link names; the chain between
    them carries the corrections. T_board_base: (4, 4) identified pose of the base in the board
    frame, m. T_flange_camera: (4, 4) identified camera optical frame in the flange, m.
    origin_corrections: joint name -> (4, 4) correction C; that joint's origin becomes origin @ C
    (for a revolute joint with offset d about axis a and small error twist delta,
    C = exp6(delta) @ rotation(a, d)). Joints must lie on the base -> flange chain.
    board_link, camera_link: names of the two new links (must not exist yet).
    comment: optional text put in an XML comment at the top of the robot element.

    If base_frame is not the URDF's root, the board is attached to the root with
    ``T_board_base @ inv(T_root_base)``, T_root_base from the (fixed-only) root -> base chain.
    mount "eye-to-hand": T_board_base and T_flange_camera are the model's fixed and tool mounts
    T_camera_base and T_flange_board (``calib.model``); the camera link then hangs on base_frame
    (with inv(T_camera_base)) and the board link on the flange (module docstring).
    Raises ModelError for unknown frames/joints, a broken chain, non-rigid transforms or an
    unknown mount.
    """
    if mount not in ("eye-in-hand", "eye-to-hand"):
        raise ModelError(f"unknown mount {mount!r} (choose from eye-in-hand, eye-to-hand)")
    e2h = mount == "eye-to-hand"
    T_bb = _check_T(T_board_base, "T_camera_base" if e2h else "T_board_base")
    T_fc = _check_T(T_flange_camera, "T_flange_board" if e2h else "T_flange_camera")
    robot = _parse_nominal(nominal_urdf)
    links, joints, parent_joint = _tree(robot)
    _check_names(links, base_frame, flange_frame, board_link, camera_link)
    chain = _chain_joints(parent_joint, base_frame, flange_frame)
    # Eye-to-hand nothing hangs on the root, so the root -> base chain is not needed (nor checked).
    root_link, T_root_base = (base_frame, np.eye(4)) if e2h else _root_to_base(parent_joint, base_frame)
    _apply_corrections(joints, set(chain), origin_corrections, base_frame, flange_frame)
    if e2h:
        return _eye_to_hand_links(robot, nominal_urdf, joints, base_frame, flange_frame, T_bb, T_fc,
                                  board_link, camera_link, comment)
    return _eye_in_hand_links(robot, nominal_urdf, joints, root_link, T_root_base, flange_frame, T_bb, T_fc,
                              board_link, camera_link, comment)


def _parse_nominal(nominal_urdf: str) -> ET.Element:
    """The nominal URDF's <robot> element, its comments kept (they often carry provenance)."""
    try:
        parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
        robot = ET.fromstring(nominal_urdf, parser=parser)
    except ET.ParseError as e:
        raise ModelError(f"nominal URDF is not well-formed XML: {e}") from e
    if robot.tag != "robot":
        raise ModelError(f"nominal URDF root element is <{robot.tag}>, expected <robot>")
    return robot


def _tree(robot: ET.Element) -> tuple[dict[str, ET.Element], dict[str, ET.Element], dict[str, ET.Element]]:
    """(link name -> <link>, joint name -> <joint>, child link name -> the <joint> it hangs on)."""
    links = {lk.get("name", ""): lk for lk in robot.findall("link")}
    joints = {j.get("name", ""): j for j in robot.findall("joint")}
    parent_joint: dict[str, ET.Element] = {}
    for name, j in joints.items():
        c, p = j.find("child"), j.find("parent")
        if c is None or p is None:
            raise ModelError(f"URDF joint {name!r} lacks a <parent> or <child>")
        parent_joint[c.get("link", "")] = j
    return links, joints, parent_joint


def _check_names(links: Mapping[str, ET.Element], base_frame: str, flange_frame: str, board_link: str,
                 camera_link: str) -> None:
    """base_frame and flange_frame are links of the URDF; the two new links are not yet."""
    for frame, role in ((base_frame, "base_frame"), (flange_frame, "flange_frame")):
        if frame not in links:
            raise ModelError(f"{role} {frame!r} is not a link of the URDF (links: {', '.join(sorted(links))})")
    for new, role in ((board_link, "board_link"), (camera_link, "camera_link")):
        if new in links:
            raise ModelError(f"{role} {new!r} already exists in the URDF; choose another name")


def _chain_joints(parent_joint: Mapping[str, ET.Element], base_frame: str, flange_frame: str) -> list[str]:
    """The joint names of the base -> flange chain, from the flange up."""
    chain: list[str] = []
    link = flange_frame
    while link != base_frame:
        pj = parent_joint.get(link)
        if pj is None:
            raise ModelError(f"flange_frame {flange_frame!r} is not below base_frame {base_frame!r} in the URDF tree")
        chain.append(pj.get("name", ""))
        link = _parent_link(pj)
    return chain


def _root_to_base(parent_joint: Mapping[str, ET.Element], base_frame: str) -> tuple[str, F64]:
    """(the URDF's root link, (4, 4) T_root_base, m): fixed joints only between them, so the board
    pose of the root is a constant."""
    T_root_base = np.eye(4)
    link = base_frame
    while link in parent_joint:
        j = parent_joint[link]
        if j.get("type") != "fixed":
            raise ModelError(
                f"base_frame {base_frame!r} hangs below the {j.get('type')} joint {j.get('name')!r}; "
                "the board can only be attached through fixed joints"
            )
        T_root_base = _origin_T(j, f"joint {j.get('name')!r}") @ T_root_base
        link = _parent_link(j)
    return link, T_root_base


def _apply_corrections(joints: Mapping[str, ET.Element], chain: set[str], origin_corrections: Mapping[str, ArrayLike],
                       base_frame: str, flange_frame: str) -> None:
    """Each corrected joint's <origin> <- origin @ C, in place; the joints must be on the chain."""
    for name, C in origin_corrections.items():
        if name not in joints:
            raise ModelError(f"origin correction for unknown joint {name!r}")
        if name not in chain:
            raise ModelError(f"origin correction for joint {name!r}, which is not on the {base_frame} -> {flange_frame} chain")
        C = _check_T(C, f"origin correction of joint {name!r}")
        j = joints[name]
        _set_origin(j, _origin_T(j, f"joint {name!r}") @ C)


def _eye_in_hand_links(robot: ET.Element, nominal_urdf: str, joints: Mapping[str, ET.Element], root_link: str,
                       T_root_base: F64, flange_frame: str, T_board_base: F64, T_flange_camera: F64, board_link: str,
                       camera_link: str, comment: str | None) -> str:
    """The eye-in-hand tail of ``corrected_urdf``: the board as the new root, the camera on the flange."""
    new_joint_names = (f"{board_link}-{root_link}", f"{flange_frame}-{camera_link}")
    for jn in new_joint_names:
        if jn in joints:
            raise ModelError(f"joint {jn!r} already exists in the URDF")

    # New root: board -> root (inserted first so the file reads from the board down).
    board = ET.Element("link", {"name": board_link})
    j_board = ET.Element("joint", {"name": new_joint_names[0], "type": "fixed"})
    ET.SubElement(j_board, "parent", {"link": board_link})
    ET.SubElement(j_board, "child", {"link": root_link})
    _set_origin(j_board, T_board_base @ inv(T_root_base))
    head: list[ET.Element[Any]] = []
    if comment:
        head.append(ET.Comment(f" {comment.replace('--', '- -')} "))
    head += [board, j_board]
    for i, el in enumerate(head):
        robot.insert(i, el)

    j_cam = ET.Element("joint", {"name": new_joint_names[1], "type": "fixed"})
    ET.SubElement(j_cam, "parent", {"link": flange_frame})
    ET.SubElement(j_cam, "child", {"link": camera_link})
    _set_origin(j_cam, T_flange_camera)
    tail = [j_cam, ET.Element("link", {"name": camera_link})]

    # Indent only what we add, so the nominal file's own layout survives byte for byte.
    for el in head + tail:
        ET.indent(el, space="  ", level=1)
        el.tail = "\n  "
    if len(robot) > len(head):
        head[-1].tail = "\n\n  "
        last = robot[-1]
        last.tail = "\n\n  "
    else:
        robot.text = "\n  "
    robot.extend(tail)
    tail[-1].tail = "\n"
    if not (robot.text or "").strip():
        robot.text = "\n  "
    prolog = "".join(f"<!--{c}-->\n" for c in _prolog_comments(nominal_urdf))
    return '<?xml version="1.0"?>\n' + prolog + ET.tostring(robot, encoding="unicode") + "\n"


def _fixed_link(parent: str, child: str, T: F64) -> list[ET.Element]:
    """A fixed joint ``parent-child`` with origin T and the new link ``child``."""
    j = ET.Element("joint", {"name": f"{parent}-{child}", "type": "fixed"})
    ET.SubElement(j, "parent", {"link": parent})
    ET.SubElement(j, "child", {"link": child})
    _set_origin(j, T)
    return [j, ET.Element("link", {"name": child})]


def _eye_to_hand_links(robot: ET.Element, nominal_urdf: str, joints: Mapping[str, ET.Element], base_frame: str,
                       flange_frame: str, T_camera_base: F64, T_flange_board: F64, board_link: str,
                       camera_link: str, comment: str | None) -> str:
    """The eye-to-hand tail of ``corrected_urdf``: camera on the base, board on the flange."""
    tail = _fixed_link(base_frame, camera_link, inv(T_camera_base)) + _fixed_link(flange_frame, board_link, T_flange_board)
    for el in tail[::2]:
        if el.get("name") in joints:
            raise ModelError(f"joint {el.get('name')!r} already exists in the URDF")
    if comment:
        c = ET.Comment(f" {comment.replace('--', '- -')} ")
        c.tail = "\n  "
        robot.insert(0, c)
    for el in tail:
        ET.indent(el, space="  ", level=1)
        el.tail = "\n  "
    if len(robot):
        robot[-1].tail = "\n\n  "
    if not (robot.text or "").strip():
        robot.text = "\n  "
    robot.extend(tail)
    tail[-1].tail = "\n"
    prolog = "".join(f"<!--{c}-->\n" for c in _prolog_comments(nominal_urdf))
    return '<?xml version="1.0"?>\n' + prolog + ET.tostring(robot, encoding="unicode") + "\n"


def _prolog_comments(text: str) -> list[str]:
    """Comments before the root element (ElementTree drops them; they often carry provenance)."""
    pull: ET.XMLPullParser[Any] = ET.XMLPullParser(events=("comment", "start"))
    pull.feed(text)
    out = []
    for ev in pull.read_events():  # (event, element)
        if ev[0] == "start":
            break
        item = ev[-1]
        if isinstance(item, ET.Element):  # a comment event carries the comment element
            out.append(item.text or "")
    return out


def right_multiply_origins(urdf_text: str, corrections: Mapping[str, ArrayLike]) -> str:
    """The URDF with joint name -> (4, 4) C applied as origin <- origin @ C (every other byte of the
    elements kept; comments dropped). Raises ModelError for unknown joints or non-rigid C."""
    try:
        robot = ET.fromstring(urdf_text)
    except ET.ParseError as e:
        raise ModelError(f"URDF is not well-formed XML: {e}") from e
    joints = {j.get("name"): j for j in robot.findall("joint")}
    for name, C in corrections.items():
        if name not in joints:
            raise ModelError(f"origin correction for unknown joint {name!r}")
        j = joints[name]
        _set_origin(j, _origin_T(j, f"joint {name!r}") @ _check_T(C, f"origin correction of joint {name!r}"))
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


# --------------------------------------------------------------------------------------------------
# Exports for the ROS ecosystem (pure text builders)


def _yaml_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(v) + 0.0) for v in values) + "]"


def _comment_lines(comment: str | None) -> list[str]:
    return [f"# {c}" if c else "#" for c in comment.splitlines()] if comment else []


def joint_origins_yaml(
    nominal_urdf: str,
    origin_corrections: Mapping[str, ArrayLike],
    *,
    offsets_rad: Mapping[str, float] | None = None,
    comment: str | None = None,
) -> str:
    """YAML of the corrected joint origins, for xacro users (``xacro.load_yaml``).

    Per joint of origin_corrections (name -> (4, 4) C, as ``corrected_urdf`` takes them): parent and
    child links, ``origin`` (the corrected ``<origin>``: xyz m, rpy rad, URDF convention),
    ``nominal`` (the URDF's), ``correction`` (C, so origin = nominal @ C) and, when offsets_rad is
    given, ``offset_rad`` (the joint-zero error, already inside correction and origin: the joint
    values a controller reports are used unchanged). Format ``station.joint_origins/1``.
    """
    try:
        robot = ET.fromstring(nominal_urdf)
    except ET.ParseError as e:
        raise ModelError(f"nominal URDF is not well-formed XML: {e}") from e
    joints = {j.get("name"): j for j in robot.findall("joint")}
    lines = _comment_lines(comment) + ["format: station.joint_origins/1", "joints:"]
    for name, C in origin_corrections.items():
        if name not in joints:
            raise ModelError(f"origin correction for unknown joint {name!r}")
        j = joints[name]
        T_nom = _origin_T(j, f"joint {name!r}")
        C = _check_T(C, f"origin correction of joint {name!r}")
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise ModelError(f"URDF joint {name!r} lacks a <parent> or <child>")
        lines += [f"  {name}:", f"    parent: {parent.get('link')}", f"    child: {child.get('link')}"]
        for key, T in (("origin", T_nom @ C), ("nominal", T_nom), ("correction", C)):
            xyz, rpy = T_to_urdf_origin(T)
            lines += [f"    {key}:", f"      xyz: {_yaml_list(xyz)}", f"      rpy: {_yaml_list(rpy)}"]
        if offsets_rad is not None and name in offsets_rad:
            lines.append(f"    offset_rad: {float(offsets_rad[name]) + 0.0!r}")
    return "\n".join(lines) + "\n"


def rotation_to_quaternion_xyzw(R: ArrayLike) -> tuple[float, float, float, float]:
    """(3, 3) rotation -> unit quaternion (x, y, z, w) with w >= 0 (ROS order)."""
    from calib.se3 import R_to_rotvec

    # From the rotation vector (angle in [0, pi]) so that w = cos(angle / 2) >= 0; no scipy import.
    w = R_to_rotvec(np.asarray(R, dtype=np.float64))
    th = float(np.linalg.norm(w))
    xyz = w * (np.sin(th / 2.0) / th) if th > 1e-12 else w / 2.0
    x, y, z = (float(v) + 0.0 for v in xyz)
    return x, y, z, float(np.cos(th / 2.0)) + 0.0


def static_transform_commands(transforms: Sequence[tuple[str, str, ArrayLike]], *, comment: str | None = None) -> str:
    """A POSIX shell script publishing each (parent, child, (4, 4) T_parent_child) as a static TF
    with ROS 2's ``static_transform_publisher`` (named arguments --x .. --qw, --frame-id,
    --child-frame-id; all in the background, then ``wait``), and the ROS 1 / positional form
    (x y z qx qy qz qw parent child) in comments. Translation m, rotation quaternion."""
    lines = ["#!/bin/sh"] + _comment_lines(comment)
    ros1 = []
    for parent, child, T in transforms:
        T = _check_T(T, f"transform {parent} -> {child}")
        x, y, z = (repr(float(v) + 0.0) for v in T[:3, 3])
        qx, qy, qz, qw = (repr(v) for v in rotation_to_quaternion_xyzw(T[:3, :3]))
        lines.append(f"ros2 run tf2_ros static_transform_publisher --x {x} --y {y} --z {z} --qx {qx} --qy {qy} "
                     f"--qz {qz} --qw {qw} --frame-id {parent} --child-frame-id {child} &")
        ros1.append(f"# rosrun tf2_ros static_transform_publisher {x} {y} {z} {qx} {qy} {qz} {qw} {parent} {child}")
    return "\n".join(lines + ["wait", "", "# ROS 1 (positional: x y z qx qy qz qw parent child):"] + ros1) + "\n"


def tf_yaml(transforms: Sequence[tuple[str, str, ArrayLike]], *, comment: str | None = None) -> str:
    """YAML list of transforms shaped like geometry_msgs/TransformStamped (header.frame_id,
    child_frame_id, transform.translation x y z in m, transform.rotation x y z w), plus the
    URDF-style xyz / rpy of each, under ``transforms:``. Format ``station.transforms/1``."""
    lines = _comment_lines(comment) + ["format: station.transforms/1", "transforms:"]
    for parent, child, T in transforms:
        T = _check_T(T, f"transform {parent} -> {child}")
        x, y, z = (repr(float(v) + 0.0) for v in T[:3, 3])
        qx, qy, qz, qw = (repr(v) for v in rotation_to_quaternion_xyzw(T[:3, :3]))
        xyz, rpy = T_to_urdf_origin(T)
        lines += [
            f"  - header: {{frame_id: {parent}}}",
            f"    child_frame_id: {child}",
            "    transform:",
            f"      translation: {{x: {x}, y: {y}, z: {z}}}",
            f"      rotation: {{x: {qx}, y: {qy}, z: {qz}, w: {qw}}}",
            f"    xyz: {_yaml_list(xyz)}",
            f"    rpy: {_yaml_list(rpy)}",
        ]
    return "\n".join(lines) + "\n"


def _parent_link(joint: ET.Element) -> str:
    """The parent link name of a URDF joint element (checked to have a <parent>)."""
    p = joint.find("parent")
    return "" if p is None else p.get("link", "")
