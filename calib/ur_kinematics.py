"""The Universal Robots kinematics calibration YAML, from a (corrected) URDF. Pure: text in, text out.

``ur_description`` (ROS 1 and 2) builds a UR arm's chain from a ``kinematics:`` YAML, which is also
what the UR ROS drivers' ``ur_calibration`` writes from a controller's factory calibration::

    base_link_inertia --shoulder_pan_joint--> shoulder_link --shoulder_lift_joint--> upper_arm_link
      --elbow_joint--> forearm_link --wrist_1_joint--> wrist_1_link --wrist_2_joint--> wrist_2_link
      --wrist_3_joint--> wrist_3_link --fixed (0, -pi/2, -pi/2)--> flange --fixed (pi/2, 0, pi/2)--> tool0

Each revolute joint has axis z and an ``<origin>`` given by one YAML entry (``shoulder``,
``upper_arm``, ``forearm``, ``wrist_1``, ``wrist_2``, ``wrist_3``), each ``x y z`` (m) and
``roll pitch yaw`` (rad) read as URDF fixed-axis rpy (``R = Rz(yaw) Ry(pitch) Rx(roll)``). The
YAML's base is the controller's (DH) base: ``base_link_inertia`` there, rotated by pi about z from
the REP-103 ``base_link``. There is no joint-offset field and no tool field.

Mapping a corrected URDF onto it (``ur_kinematics``):
- fixed joints between two moving joints fold into the next moving joint's origin;
- a joint whose axis is not z (some URDFs use y) is rotated onto z: with A mapping z to the axis,
  ``Rot(a, q) = A Rz(q) A^T``; A goes into this joint's origin, A^T into the next one's;
- a joint offset d (the calibration's zero error) is a rotation Rz(d) about the joint axis, which
  commutes with Rz(q): ``O Rz(d) Rz(q) = O Rz(q + d)``. ``calib.export.corrected_urdf`` has already
  folded it into the joint's own origin (``O @ exp6(delta) @ Rz(d)``), so it reaches the YAML as
  part of that entry's rpy, and the YAML at the controller's joint reading gives the calibrated pose;
- after wrist_3, the YAML's chain ends with ur_description's fixed flange and tool0 rotations; the
  URDF's wrist_3 -> tool0 may differ from them only by a rotation about and a translation along
  the wrist_3 axis (a screw that commutes with Rz(q6)), which is folded into the ``wrist_3`` entry.
  Anything else (a tool0 off the wrist_3 axis) cannot be expressed and raises ModelError.
The result reproduces the URDF's DH base -> tool0 exactly (to rounding, tested at random joint values).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from calib.errors import ModelError
from calib.export import T_to_urdf_origin, urdf_origin_to_T
from calib.se3 import inv

F64 = NDArray[np.float64]

UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint")
UR_ENTRIES = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
# ur_description's fixed wrist_3_link -> flange -> tool0 (URDF rpy), and base_link -> base_link_inertia.
T_WRIST3_FLANGE = urdf_origin_to_T((0.0, 0.0, 0.0), (0.0, -math.pi / 2, -math.pi / 2))
T_FLANGE_TOOL0 = urdf_origin_to_T((0.0, 0.0, 0.0), (math.pi / 2, 0.0, math.pi / 2))
T_BASELINK_INERTIA = urdf_origin_to_T((0.0, 0.0, 0.0), (0.0, 0.0, math.pi))
DH_BASE_LINK = "base_link_inertia"


@dataclass(frozen=True)
class URKinematics:
    """The six ``kinematics:`` entries: (xyz m, rpy rad) per entry of UR_ENTRIES, in order."""

    entries: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]

    def origins(self) -> F64:
        """(6, 4, 4) the joint origins these entries give."""
        return np.stack([urdf_origin_to_T(xyz, rpy) for xyz, rpy in self.entries])

    def hash(self) -> str:
        """A hash of the values (the ``hash`` entry): ``calib_`` + 20 hex digits of sha256."""
        text = " ".join(repr(float(v)) for xyz, rpy in self.entries for v in (*xyz, *rpy))
        return "calib_" + hashlib.sha256(text.encode()).hexdigest()[:20]


def is_ur_chain(joint_names: Sequence[str]) -> bool:
    """True when the chain's joints are a UR arm's six (any common prefix, e.g. ``ur_``)."""
    if len(joint_names) != 6:
        return False
    prefix = joint_names[0][: len(joint_names[0]) - len(UR_JOINTS[0])]
    return all(j == prefix + u for j, u in zip(joint_names, UR_JOINTS, strict=True))


def _z_to(a: F64) -> F64:
    """A rotation (3, 3) mapping z onto the unit vector a (identity when a is z)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, a))
    v = np.cross(z, a)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    R: F64 = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
    return R


def ur_kinematics(urdf_text: str, base_frame: str, joint_names: Sequence[str], tool_frame: str | None = None,
                  *, dh_base_frame: str | None = None, tol: float = 1e-9) -> URKinematics:
    """The UR kinematics entries reproducing the URDF's DH base -> tool_frame chain.

    base_frame: the chain's base link. dh_base_frame: the controller's (DH) base, the YAML's base;
    default ``<prefix>base_link_inertia`` when the URDF has it, else base_frame (the station's UR
    fixture's ``base_link`` is the controller's base). joint_names: the six moving joints, base to
    tip (``<prefix>shoulder_pan_joint`` ...). tool_frame: the URDF's tool0 (default ``<prefix>tool0``).
    tol: largest allowed non-screw part (m, rad) of the wrist_3 ->
    tool0 difference from ur_description's. Raises ModelError when the chain cannot be expressed.
    """
    if not is_ur_chain(joint_names):
        raise ModelError(f"not a UR arm's joints: {list(joint_names)} (expected {list(UR_JOINTS)}, optionally prefixed)")
    from calib.urdf import build_model

    try:
        model = build_model(urdf_text)
    except ModelError as e:
        raise ModelError(f"cannot parse the URDF: {e}") from e
    prefix = joint_names[0][: len(joint_names[0]) - len(UR_JOINTS[0])]
    tool_frame = tool_frame or prefix + "tool0"
    if dh_base_frame is None:
        dh_base_frame = prefix + DH_BASE_LINK if model.existFrame(prefix + DH_BASE_LINK) else base_frame
    for f in (dh_base_frame, tool_frame):
        if not model.existFrame(f):
            raise ModelError(f"frame {f!r} not in the URDF")
    ids = []
    for name in joint_names:
        if not model.existJointName(name):
            raise ModelError(f"joint {name!r} not in the URDF")
        j = model.getJointId(name)
        if not model.joints[j].shortname().startswith("JointModelR"):
            raise ModelError(f"joint {name!r} is a {model.joints[j].shortname()}, not revolute")
        ids.append(j)
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    # Joint frames at q = 0 (after each origin, before the motion) and their axes.
    T_j = [data.oMi[j].homogeneous for j in ids]
    axes = [_axis_of(model, j) for j in ids]
    T_base = data.oMf[model.getFrameId(dh_base_frame)].homogeneous
    T_tool = data.oMf[model.getFrameId(tool_frame)].homogeneous
    if model.frames[model.getFrameId(tool_frame)].parentJoint != ids[-1]:
        raise ModelError(f"{tool_frame!r} does not move with {joint_names[-1]!r} alone")
    A = []
    for a in axes:
        R = np.eye(4)
        R[:3, :3] = _z_to(a)
        A.append(R)
    # DH base -> tool(q) = inv(T_base) T_j1 R1 P2 R2 ... P6 R6 X0 with R_i = A_i Rz(q_i) A_i^T and
    # P_i = inv(T_j(i-1)) T_ji (at q = 0), so the YAML origins are K_1 = inv(T_base) T_j1 A_1 and
    # K_i = A_(i-1)^T inv(T_j(i-1)) T_ji A_i; `prev` carries the left factor.
    origins = []
    prev = inv(T_base)
    for i in range(6):
        origins.append(prev @ T_j[i] @ A[i])
        prev = inv(T_j[i] @ A[i])
    # Tail: the URDF's (A_6-rotated) wrist_3 frame -> tool0, against ur_description's.
    X = prev @ T_tool
    Y = T_WRIST3_FLANGE @ T_FLANGE_TOOL0
    Z = X @ inv(Y)
    # Z must be a screw about z: rotation about z and translation along z only.
    off = max(abs(Z[0, 3]), abs(Z[1, 3]), abs(Z[2, 2] - 1.0), abs(Z[0, 2]), abs(Z[1, 2]), abs(Z[2, 0]), abs(Z[2, 1]))
    if off > tol:
        raise ModelError(
            f"{tool_frame!r} is not where ur_description puts it after {joint_names[-1]!r} (off by {off:.3g} "
            "beyond a turn about / shift along the wrist_3 axis): the UR kinematics YAML cannot express this URDF"
        )
    origins[-1] = origins[-1] @ Z
    entries = tuple(T_to_urdf_origin(K) for K in origins)
    return URKinematics(entries)


def _axis_of(model: pin.Model, j: int) -> F64:
    """Unit rotation axis (3,) of revolute joint j in its own frame."""
    data = model.createData()
    q = pin.neutral(model)
    pin.computeJointJacobians(model, data, q)
    S = np.asarray(pin.getJointJacobian(model, data, j, pin.LOCAL))[:, model.joints[j].idx_v]
    w: F64 = S[3:] / np.linalg.norm(S[3:])
    return w


def ur_kinematics_yaml(kin: URKinematics, *, comment: str | None = None) -> str:
    """The YAML text (``kinematics:`` with the six entries and ``hash``). Numbers with repr (exact)."""
    lines = []
    if comment:
        lines += [f"# {c}" if c else "#" for c in comment.splitlines()]
    lines.append("kinematics:")
    for name, (xyz, rpy) in zip(UR_ENTRIES, kin.entries, strict=True):
        lines.append(f"  {name}:")
        for k, v in zip(("x", "y", "z", "roll", "pitch", "yaw"), (*xyz, *rpy), strict=True):
            lines.append(f"    {k}: {float(v) + 0.0!r}")
    lines.append(f"  hash: {kin.hash()}")
    return "\n".join(lines) + "\n"


__all__ = ["UR_ENTRIES", "UR_JOINTS", "URKinematics", "is_ur_chain", "ur_kinematics", "ur_kinematics_yaml"]
