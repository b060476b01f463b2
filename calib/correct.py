"""Commanding the robot through a calibrated model (the method's integration step). Pure math.

A controller runs its own NOMINAL kinematics: it moves its joints to the values it is sent. To put
the camera (or any frame) at a pose, we therefore solve the inverse kinematics of the CORRECTED
model and send the resulting joint values; the controller's own forward kinematics are never
involved. A ``CommandModel`` is what that needs: a URDF chain ``base -> flange`` (joint origins,
axes, limits), the board -> base transform and the flange -> camera transform.

Two models come out of a calibration:
- the corrected one (``from_corrected_urdf``): the exported ``corrected.urdf`` carries everything
  (joint corrections folded into the origins, a root link ``board``, a ``camera_optical`` link);
- the baseline a user without the combined calibration would command (``nominal_from_corrected``):
  the nominal joint origins with Shah's hand-eye / robot-world transforms (the report's first
  column). The nominal origins are recovered from the corrected URDF by undoing the identified
  corrections, so the calibration output folder alone suffices.

Eye-to-hand (the camera fixed in the cell, the board on the flange): the corrected URDF carries a
``camera_optical`` link on the base and a ``board`` link on the flange; the command model's fixed
frame is then the camera (poses given in ``"camera"`` or ``"base"``) and its default target the
board (``mount="eye-to-hand"``; ``from_corrected_urdf`` tells the two layouts apart).

Whole paths (``CommandModel.solve_path``) follow one continuous IK branch: every pose is solved from
the previous solution, and a segment whose target moves more than a small step is tracked through
intermediate poses on the SE(3) geodesic, so the arm never jumps to another branch between two
neighbouring poses.

Units: m, rad; transforms 4x4 ``T_a_b``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from calib.errors import ModelError
from calib.ik import Chain, IKResult, model_from_urdf, solve_ik
from calib.se3 import exp6, inv, is_rigid, log6

F64 = NDArray[np.float64]

FRAMES = ("board", "base")  # eye-in-hand; eye-to-hand ("camera", "base") (CommandModel.frames)
CAMERA = "camera"  # the target name of the camera optical frame (T_flange_camera)
BOARD = "board"  # eye-to-hand: the target name of the board on the flange (T_flange_board)
BOARD_LINK = "board"  # link names calib.export.corrected_urdf adds
CAMERA_LINK = "camera_optical"

# IK tolerances well below any calibration accuracy (µm, µrad), so solving adds no error.
TOL_POS_M = 1e-9
TOL_ROT_RAD = 1e-9
# Joint ranges used to tell "outside the joint limits" from "out of reach" (a revolute joint
# beyond +-2 turns is equivalent to one inside them).
_WIDE_RAD = 4.0 * np.pi


class UnreachablePoseError(ModelError):
    """No joint values inside the limits put the target at the pose. reason: why (beyond the joint
    limits, with the joint at fault, or out of reach, with the closest miss); index: the pose's
    0-based index in a path (None for a single pose)."""

    def __init__(self, reason: str, index: int | None = None) -> None:
        super().__init__(reason if index is None else f"pose {index}: {reason}")
        self.reason = reason
        self.index = index


@dataclass(frozen=True, eq=False)
class PathSolution:
    """Joint values of a whole path. q: (N, n) rad (controller coordinates, in ``joint_names``
    order); pos_error_m, rot_error_rad: (N,) residual of each pose according to the model the
    path was solved with; substeps: (N,) intermediate poses tracked to reach each pose from the
    previous one (0 when solved directly); max_jump_rad: (N,) largest joint change from the
    previous pose (from q_start for the first)."""

    q: F64
    pos_error_m: F64
    rot_error_rad: F64
    substeps: NDArray[np.int64]
    max_jump_rad: F64
    joint_names: tuple[str, ...]


def _check_T(T: ArrayLike, what: str) -> F64:
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4) or not is_rigid(A, tol=1e-6):
        raise ModelError(f"{what}: expected a (4, 4) rigid transform")
    return A


def _chain_joint_ids(model: pin.Model, base_frame: str, flange_frame: str) -> list[int]:
    for name in (base_frame, flange_frame):
        if not model.existFrame(name):
            raise ModelError(f"frame {name!r} not in the URDF (frames: {', '.join(f.name for f in model.frames)})")
    jb = model.frames[model.getFrameId(base_frame)].parentJoint
    jf = model.frames[model.getFrameId(flange_frame)].parentJoint
    support = list(model.supports[jf])
    if jb != 0:
        raise ModelError(f"base frame {base_frame!r} moves with joint {model.names[jb]!r}; it must be fixed")
    ids = support[1:]
    if not ids:
        raise ModelError(f"no movable joint between {base_frame!r} and {flange_frame!r}")
    return ids



def _frame_placements(urdf_text: str, frames: Sequence[str]) -> dict[str, F64]:
    """(4, 4) world placement of each named frame of the URDF at the neutral configuration
    (the fixed links' relative transforms do not depend on q). ModelError for a missing frame."""
    model = model_from_urdf(urdf_text)
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    for f in frames:
        if not model.existFrame(f):
            raise ModelError(f"frame {f!r} not in the corrected URDF")
    return {f: np.asarray(data.oMf[model.getFrameId(f)].homogeneous, dtype=np.float64) for f in frames}

class CommandModel:
    """Joint values for poses, and poses for joint values, through one kinematic model.

    urdf_text: a URDF whose base_frame -> flange_frame chain has the kinematics to command through
    (joints not on that chain are locked at zero). T_board_base: (4, 4) base in the board frame, m.
    T_flange_camera: (4, 4) camera optical frame in the flange frame, m. name: for messages
    ("corrected", "nominal"). Targets: ``"camera"`` or any frame (link) of the URDF; poses are given
    in the ``"board"`` or the ``"base"`` frame. mount "eye-to-hand": T_board_base and
    T_flange_camera are T_camera_base and T_flange_board, the default target is ``"board"`` and
    poses are given in ``"camera"`` or ``"base"`` (``frames``; the default frame is the first).
    Not thread-safe (pinocchio scratch data).
    """

    def __init__(
        self,
        urdf_text: str,
        base_frame: str,
        flange_frame: str,
        T_board_base: ArrayLike,
        T_flange_camera: ArrayLike,
        name: str = "model",
        mount: str = "eye-in-hand",
    ) -> None:
        if mount not in ("eye-in-hand", "eye-to-hand"):
            raise ModelError(f"unknown mount {mount!r} (choose from eye-in-hand, eye-to-hand)")
        self.mount = mount
        e2h = mount == "eye-to-hand"
        self.tool_target = BOARD if e2h else CAMERA  # what the flange carries
        self.frames: tuple[str, ...] = (CAMERA, "base") if e2h else FRAMES  # the fixed frame first
        self.name = name
        self.urdf_text = urdf_text
        self.base_frame = base_frame
        self.flange_frame = flange_frame
        self.T_board_base = _check_T(T_board_base, f"{name} model: T_board_base")
        self.T_flange_camera = _check_T(T_flange_camera, f"{name} model: T_flange_camera")
        full = model_from_urdf(urdf_text)
        ids = _chain_joint_ids(full, base_frame, flange_frame)
        lock = [j for j in range(1, full.njoints) if j not in ids]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        self._chains: dict[str, Chain] = {}
        flange = self.chain(flange_frame)
        self.joint_names: tuple[str, ...] = flange.joint_names
        self.lower = flange.lower.copy()
        self.upper = flange.upper.copy()

    # ------------------------------------------------------------------ construction from a calibration

    @classmethod
    def from_corrected_urdf(
        cls,
        corrected_urdf_text: str,
        *,
        base_frame: str | None = None,
        flange_frame: str | None = None,
        board_link: str = BOARD_LINK,
        camera_link: str = CAMERA_LINK,
    ) -> CommandModel:
        """The corrected model from the text ``calib.export.corrected_urdf`` wrote.

        base_frame: default the child of the board's joint (the nominal URDF's root);
        flange_frame: default the parent of the camera link. T_board_base and T_flange_camera are
        read from the file's board and camera joints. An eye-to-hand file (the board link hangs
        on the flange, the camera link on the base) gives an eye-to-hand model: base_frame
        default the camera link's parent, flange_frame the board link's.
        """
        links = _links_and_joints(corrected_urdf_text)
        by_child = {c: (p, j) for j, p, c in links}
        board_children = [c for j, p, c in links if p == board_link]
        if camera_link in by_child and board_link in by_child:  # eye-to-hand
            base = base_frame or by_child[camera_link][0]
            flange = flange_frame or by_child[board_link][0]
            oM = _frame_placements(corrected_urdf_text, (base, flange, board_link, camera_link))
            return cls(corrected_urdf_text, base, flange, inv(oM[camera_link]) @ oM[base],
                       inv(oM[flange]) @ oM[board_link], name="corrected", mount="eye-to-hand")
        if camera_link not in by_child or not board_children:
            raise ModelError(
                f"the URDF has no {board_link!r} root link or no {camera_link!r} link: "
                "not a corrected URDF written by `station calibrate`"
            )
        base = base_frame or board_children[0]
        flange = flange_frame or by_child[camera_link][0]
        oM = _frame_placements(corrected_urdf_text, (base, flange, board_link, camera_link))
        T_board_base = inv(oM[board_link]) @ oM[base]
        T_flange_camera = inv(oM[flange]) @ oM[camera_link]
        return cls(corrected_urdf_text, base, flange, T_board_base, T_flange_camera, name="corrected")

    # ------------------------------------------------------------------ chains

    def chain(self, target: str | None = None) -> Chain:
        """The IK chain base -> target (cached). target: "camera" (eye-to-hand "board": the
        flange's load, the default) or a frame of the URDF."""
        target = self.tool_target if target is None else target
        c = self._chains.get(target)
        if c is None:
            if target == self.tool_target:
                c = Chain(self.model, self.base_frame, self.flange_frame, T_tip_tool=self.T_flange_camera)
            elif target == CAMERA and self.mount == "eye-to-hand":
                raise ModelError(f"the {self.name} model is eye-to-hand: the camera is fixed in the cell, it cannot be "
                                 "moved; command the board (target board) or a link of the robot")
            else:
                if not self.model.existFrame(target):
                    frames = sorted({f.name for f in self.model.frames if f.type == pin.FrameType.BODY})
                    raise ModelError(f"target {target!r} is not a frame of the {self.name} model "
                                     f"(choose {self.tool_target} or one of: {', '.join(frames)})")
                c = Chain(self.model, self.base_frame, target)
            self._chains[target] = c
        return c

    def T_frame_base(self, frame: str | None = None) -> F64:
        """(4, 4) the base in ``frame`` (one of ``frames``: "board" or "base"; eye-to-hand
        "camera" or "base"; None: the fixed frame, the first)."""
        frame = self.frames[0] if frame is None else frame
        if frame == self.frames[0]:
            return self.T_board_base
        if frame == "base":
            return np.eye(4)
        raise ModelError(f"unknown frame {frame!r} for the {self.mount} {self.name} model "
                         f"(choose from {', '.join(self.frames)})")

    @property
    def nq(self) -> int:
        return len(self.joint_names)

    # ------------------------------------------------------------------ forward / inverse

    def fk(self, q: ArrayLike, *, frame: str | None = None, target: str | None = None) -> F64:
        """(n,) rad -> (4, 4) T_<frame>_<target> according to this model."""
        q = self._q(q, "q")
        return self.T_frame_base(frame) @ self.chain(target).fk(q)

    def ik(
        self,
        T_frame_target: ArrayLike,
        q_seed: ArrayLike | None = None,
        *,
        frame: str | None = None,
        target: str | None = None,
        restarts: int = 12,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """Joint values that put ``target`` at ``T_frame_target`` (4, 4): with q_seed (n,) rad, the
        solution the solver reaches from there (the seed's IK branch when it is near); without, the
        one nearest zeros of up to 8 found from random starts. Raises UnreachablePoseError naming
        why: beyond the joint limits (with the joint at fault) or out of reach (with the closest
        miss)."""
        T = _check_T(T_frame_target, "target pose")
        chain = self.chain(target)
        n_solutions = 1
        if q_seed is None:
            q_seed, n_solutions, restarts = np.zeros(self.nq), 8, max(restarts, 32)
        q_seed = self._q(q_seed, "q_seed")
        T_base_target = inv(self.T_frame_base(frame)) @ T
        r = solve_ik(chain, T_base_target, q_seed, tol_pos=TOL_POS_M, tol_rot=TOL_ROT_RAD, max_iter=100,
                     restarts=restarts, n_solutions=n_solutions, rng=rng)
        if r.success:
            return r
        inside, reason = self._search(chain, T_base_target, q_seed, r)
        if inside is not None:  # the restarts missed it; the wider search found one within the limits
            return inside
        raise UnreachablePoseError(reason)

    def _search(self, chain: Chain, T_base_target: F64, q_seed: F64, r: IKResult,
                attempts: int = 32) -> tuple[IKResult | None, str]:
        """A harder look after a failed solve: IK from many starts with the limits widened to +-2
        turns. (a solution inside the real limits, nearest q_seed, or None; the reason there is
        none: the joint a solution would put outside its limits, or the closest miss)."""
        lo, hi = chain.lower, chain.upper
        wide_lo = np.where(chain.revolute, -_WIDE_RAD, lo - 10.0)
        wide_hi = np.where(chain.revolute, _WIDE_RAD, hi + 10.0)
        rng = np.random.default_rng(1)
        best_in: tuple[float, IKResult] | None = None
        best_out: tuple[float, F64] | None = None
        closest = r
        for k in range(attempts):
            q0 = q_seed if k == 0 else rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi))
            w = solve_ik(chain, T_base_target, q0, lower=wide_lo, upper=wide_hi, tol_pos=TOL_POS_M,
                         tol_rot=TOL_ROT_RAD, max_iter=100, restarts=0)
            if not w.success:
                if w.pos_error_m + 0.1 * w.rot_error_rad < closest.pos_error_m + 0.1 * closest.rot_error_rad:
                    closest = w
                continue
            q = chain.nearest_equivalent(w.q, q_seed, lo, hi)
            violation = float(np.max(np.maximum(lo - q, q - hi)))
            if violation <= 0.0:
                d = float(np.sum((q - q_seed) ** 2))
                if best_in is None or d < best_in[0]:
                    best_in = (d, IKResult(q, True, w.iterations, w.error, w.pos_error_m, w.rot_error_rad, k + 1))
            elif best_out is None or violation < best_out[0]:
                best_out = (violation, q)
        if best_in is not None:
            return best_in[1], ""
        if best_out is not None:
            q = best_out[1]
            j = int(np.argmax(np.maximum(lo - q, q - hi)))
            return None, (f"outside the joint limits of the {self.name} model: {chain.joint_names[j]} would be at "
                          f"{q[j]:.4f} rad, limits [{lo[j]:.4f}, {hi[j]:.4f}]")
        return None, (f"out of reach of the {self.name} model (closest found: {closest.pos_error_m * 1e3:.3f} mm, "
                      f"{np.rad2deg(closest.rot_error_rad):.3f} deg away)")

    def solve_path(
        self,
        T_frame_targets: ArrayLike,
        q_start: ArrayLike | None = None,
        *,
        frame: str | None = None,
        target: str | None = None,
        max_step_m: float = 0.02,
        max_step_rad: float = 0.1,
    ) -> PathSolution:
        """Joint values for a sequence of poses (N, 4, 4), on one continuous IK branch.

        q_start: (n,) rad, where the arm is (the branch to stay on); default: the first pose is
        solved from zeros with restarts (nearest zeros) and the rest continue from it. Each later
        pose is reached from the previous solution; when the target moves more than max_step_m /
        max_step_rad, the segment is tracked through evenly spaced intermediate poses on the SE(3)
        geodesic. Raises UnreachablePoseError naming the pose index (0-based) at fault.
        """
        Ts = np.asarray(T_frame_targets, dtype=np.float64)
        if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
            raise ModelError(f"poses must have shape (N, 4, 4), got {Ts.shape}")
        chain = self.chain(target)
        T_fb_inv = inv(self.T_frame_base(frame))
        N = Ts.shape[0]
        q_out = np.empty((N, self.nq))
        dp, dr, jump = np.empty(N), np.empty(N), np.empty(N)
        subs = np.zeros(N, dtype=np.int64)
        q_prev = None if q_start is None else self._q(q_start, "q_start")
        T_prev = None if q_prev is None else chain.fk(q_prev)
        for i in range(N):
            T_goal = T_fb_inv @ _check_T(Ts[i], f"pose {i}")
            try:
                if q_prev is None:
                    r = self.ik(T_goal, None, frame="base", target=target)
                    q_ref = np.zeros(self.nq)
                else:
                    q_ref = q_prev
                    assert T_prev is not None  # set with q_prev
                    r, subs[i] = self._track(chain, T_prev, T_goal, q_prev, max_step_m, max_step_rad)
            except UnreachablePoseError as e:
                raise UnreachablePoseError(e.reason, index=i) from e
            q_out[i] = r.q
            dp[i], dr[i] = r.pos_error_m, r.rot_error_rad
            jump[i] = float(np.max(np.abs(r.q - q_ref)))
            q_prev, T_prev = r.q, T_goal
        return PathSolution(q_out, dp, dr, subs, jump, self.joint_names)

    def _track(self, chain: Chain, T_a: F64, T_b: F64, q_a: F64, max_step_m: float,
               max_step_rad: float) -> tuple[IKResult, int]:
        """Follow the geodesic T_a -> T_b from q_a; (result at T_b, number of intermediate poses)."""
        xi = log6(inv(T_a) @ T_b)
        dist = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
        k = max(1, int(np.ceil(max(dist / max_step_m, float(np.linalg.norm(xi[3:])) / max_step_rad))))
        q = q_a
        for s in range(1, k + 1):
            T_s = T_b if s == k else T_a @ exp6(xi * (s / k))
            # No random restarts mid-path: they could land on another branch.
            r = solve_ik(chain, T_s, q, tol_pos=TOL_POS_M, tol_rot=TOL_ROT_RAD, max_iter=100, restarts=0)
            if not r.success:
                inside, reason = self._search(chain, T_b, q_a, r)
                if inside is None:
                    raise UnreachablePoseError(reason)
                raise UnreachablePoseError(
                    f"not reachable on the IK branch of the previous pose (the branch runs into a joint limit or "
                    f"a singularity at step {s}/{k} of the way); another branch reaches it: solve it on its own "
                    "or add poses in between"
                )
            q = r.q
        return r, k - 1

    def _q(self, q: ArrayLike, what: str) -> F64:
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (self.nq,) or not np.all(np.isfinite(a)):
            raise ModelError(f"{what}: expected {self.nq} finite joint values ({', '.join(self.joint_names)}), "
                             f"got shape {a.shape}")
        return a


# --------------------------------------------------------------------------------------------------
# The nominal baseline


def _links_and_joints(urdf_text: str) -> list[tuple[str, str, str]]:
    """(joint, parent link, child link) of every joint of the URDF."""
    try:
        robot = ET.fromstring(urdf_text)
    except ET.ParseError as e:
        raise ModelError(f"URDF is not well-formed XML: {e}") from e
    out: list[tuple[str, str, str]] = []
    for j in robot.findall("joint"):
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            raise ModelError(f"URDF joint {j.get('name')!r} lacks a <parent> or <child>")
        out.append((j.get("name", ""), p.get("link", ""), c.get("link", "")))
    return out


def nominal_from_corrected(
    corrected_urdf_text: str,
    base_frame: str,
    flange_frame: str,
    parameters: Mapping[str, float],
    T_board_base: ArrayLike,
    T_flange_camera: ArrayLike,
    mount: str = "eye-in-hand",
) -> CommandModel:
    """The baseline: nominal kinematics with the given (Shah's) board -> base and flange -> camera
    (eye-to-hand: camera -> base and flange -> board).

    The nominal joint origins are the corrected URDF's with the identified corrections undone:
    origin_nominal = origin_corrected @ inv(C), C = exp6(twist) @ motion(offset) as
    ``calib.model.KinematicModel.origin_corrections`` builds it. parameters: every candidate
    parameter name (e.g. ``"elbow_joint.rx"``, ``"elbow_joint.offset"``) -> identified value
    (SI); missing names count as 0 (not identified).
    """
    from calib.export import right_multiply_origins
    from calib.model import KinematicModel

    km = KinematicModel.from_urdf(corrected_urdf_text, base_frame, flange_frame, mount=mount)
    unknown = sorted(set(parameters) - set(km.names))
    if unknown:
        raise ModelError(f"calibration parameters {unknown[:3]} are not parameters of the {base_frame} -> "
                         f"{flange_frame} chain of this URDF")
    x = np.array([float(parameters.get(n, 0.0)) for n in km.names])
    undo = {name: inv(C) for name, C in km.origin_corrections(x).items()}
    nominal_text = right_multiply_origins(corrected_urdf_text, undo)
    return CommandModel(nominal_text, base_frame, flange_frame, T_board_base, T_flange_camera, name="nominal",
                        mount=mount)


def pose_errors(T_a: ArrayLike, T_b: ArrayLike) -> tuple[F64, F64]:
    """(position m, rotation rad) distances between (N, 4, 4) pose stacks (or single poses)."""
    from calib.se3 import rotation_angle

    A = np.asarray(T_a, dtype=np.float64)
    B = np.asarray(T_b, dtype=np.float64)
    dp = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    dr = rotation_angle(np.swapaxes(A[..., :3, :3], -1, -2) @ B[..., :3, :3])
    return dp, dr


__all__ = [
    "BOARD",
    "CAMERA",
    "FRAMES",
    "CommandModel",
    "PathSolution",
    "UnreachablePoseError",
    "nominal_from_corrected",
    "pose_errors",
]
