"""Step 1 of the method: the combined robot + camera model, built from a serial-chain URDF.

Pinocchio parses the URDF and builds the model; joints that are not on the base -> flange chain are
locked (``buildReducedModel``). The kinematics used during identification are then evaluated in
numpy, vectorised over shots, from the joint placements and axes pinocchio extracted (one batched
product per joint instead of one pinocchio call per shot); tests cross-check them against
pinocchio's ``forwardKinematics`` / ``updateFramePlacements``.

Error parameterisation (FIXED: ``calib.export`` relies on it). ``x`` is the candidate vector, zeros
meaning nominal; its layout is ``candidates``: 6 base, then 7 per movable joint in chain order, then
6 camera. Twists are ``(v, w)`` as in ``calib.se3``.

    T_board_base    = T0_board_base @ exp6(x_base)
    joint i         : URDF origin O_i -> O_i @ exp6(x_i[:6]);  joint value q_i -> q_i + x_i[6]
    T_flange_camera = T0_flange_camera @ exp6(x_cam)
    T_board_camera(q, x) = T_board_base @ T_base_flange(q, x) @ T_flange_camera

The offset ``x_i[6]`` is in rad for revolute joints and m for prismatic ones. Right-multiplication is
local to the joint's own URDF origin, so fixed joints between movable ones do not matter.

Mounts (``MOUNTS``). Eye-in-hand (the default) is the chain above: the board fixed in the cell,
the camera on the flange. Eye-to-hand (the camera fixed in the cell, the board on the flange) is
the same algebra with the two roles swapped: the chain measures

    T_camera_board(q, x) = T_camera_base @ T_base_flange(q, x) @ T_flange_board,
    T_camera_base = T0_camera_base @ exp6(x_base),  T_flange_board = T0_flange_board @ exp6(x_board),

so the "fixed mount" argument of every method (``T0_board_base`` by name) is T0_camera_base and
the "tool mount" (``T0_flange_camera``) is T0_flange_board; the last six candidates are named
``board.*`` (group "board"). ``predict`` and ``jacobian`` still return the camera pose in the
board frame, T_board_camera = inv(T_camera_board), with the Jacobian in the convention below, so
measurements, preconditioners, covariances and metrics are the same for both mounts.

Jacobian convention (``jacobian``): rows 0-2 are dP/dx, P the camera origin in the board frame (m);
rows 3-5 the angular velocity of the camera frame expressed in the board frame (rad), i.e. a
board-aligned twist at the camera origin. A perturbation of T_board_camera then reads
``R -> (I + [w]x) R``, ``P -> P + dP``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError, ModelError
from calib.se3 import exp6_and_right_jacobian, exp6_batch, inv, skew

F64 = NDArray[np.float64]

POSE_KINDS = ("tx", "ty", "tz", "rx", "ry", "rz")
EYE_IN_HAND = "eye-in-hand"  # board fixed in the cell, camera on the flange
EYE_TO_HAND = "eye-to-hand"  # camera fixed in the cell, board on the flange
MOUNTS = (EYE_IN_HAND, EYE_TO_HAND)
JOINT_KINDS = POSE_KINDS + ("offset",)


@dataclass(frozen=True)
class Param:
    """One candidate error parameter. name e.g. "base.tx", "elbow_joint.offset", "camera.ry";
    group "base" | "joint" | "camera" (eye-to-hand: "board", the board on the flange); joint the
    joint name for group "joint", else None;
    kind one of tx ty tz rx ry rz (components of the twist (v, w)) or offset."""

    name: str
    group: str
    joint: str | None
    kind: str


# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------


def _find_frame(model: Any, name: str) -> int:  # model: pinocchio.Model (pinocchio ships no types)
    """Frame id for a link (preferred) or joint/frame name, or -1."""
    import pinocchio as pin

    best = -1
    rank = {pin.FrameType.BODY: 0, pin.FrameType.FIXED_JOINT: 1, pin.FrameType.JOINT: 2, pin.FrameType.OP_FRAME: 3}
    best_rank = 99
    for i, f in enumerate(model.frames):
        if f.name == name and rank.get(f.type, 4) < best_rank:
            best, best_rank = i, rank.get(f.type, 4)
    return best


class KinematicModel:
    """The combined model of one serial chain (base_frame -> flange_frame) plus board and camera.

    Attributes: ``joint_names`` (n,) movable chain joints in order; ``lower``/``upper`` (n,) limits
    (rad or m; continuous joints get -pi..pi); ``joint_types`` ("revolute" | "prismatic");
    ``axes`` (n, 3) unit joint axes in each joint's frame; ``candidates`` (6 + 7 n + 6 Params);
    ``angular`` (n_candidates,) bool, True for parameters in rad (rotations, revolute offsets);
    ``pin_model`` the reduced pinocchio model (chain joints only, ids 1..n) and ``pin_full_model``;
    ``mount`` one of MOUNTS (see the module docstring). Build with ``from_urdf``.
    """

    def __init__(self) -> None:  # use from_urdf
        raise TypeError("use KinematicModel.from_urdf(urdf_text, base_frame, flange_frame)")

    # -- construction --------------------------------------------------------------------------

    @classmethod
    def from_urdf(
        cls,
        urdf_text: str,
        base_frame: str,
        flange_frame: str,
        joints: Sequence[str] | None = None,
        mount: str = EYE_IN_HAND,
    ) -> KinematicModel:
        """Build from URDF text. base_frame/flange_frame: link (or frame) names; base_frame need not
        be the URDF root. joints: if given, must equal the chain's movable joints, in order.
        mount: "eye-in-hand" | "eye-to-hand" (see the module docstring).
        Raises ModelError (bad URDF, unknown frames, no chain between them, joint mismatch, unknown
        mount)."""
        import pinocchio as pin

        if mount not in MOUNTS:
            raise ModelError(f"unknown mount {mount!r} (choose from {', '.join(MOUNTS)})")

        from calib.urdf import build_model

        try:
            full = build_model(urdf_text)
        except ModelError as e:
            raise ModelError(f"cannot parse URDF: {e}") from e
        fb, ff = _find_frame(full, base_frame), _find_frame(full, flange_frame)
        missing = [n for n, f in ((base_frame, fb), (flange_frame, ff)) if f < 0]
        if missing:
            raise ModelError(
                f"URDF has no frame named {', '.join(repr(m) for m in missing)} "
                f"(base_frame={base_frame!r}, flange_frame={flange_frame!r})"
            )
        jb, jf = full.frames[fb].parentJoint, full.frames[ff].parentJoint
        support = list(full.supports[jf])
        if jb not in support:
            raise ModelError(
                f"no serial chain joins base_frame {base_frame!r} to flange_frame {flange_frame!r}: "
                f"{flange_frame!r} is not downstream of {base_frame!r} in the URDF tree"
            )
        chain_ids = support[support.index(jb) + 1:]
        if not chain_ids:
            raise ModelError(
                f"no movable joint between base_frame {base_frame!r} and flange_frame {flange_frame!r}"
            )
        chain_names = [full.names[j] for j in chain_ids]
        for j, nm in zip(chain_ids, chain_names, strict=True):
            jm = full.joints[j]
            if jm.nv != 1 or jm.nq not in (1, 2):
                raise ModelError(
                    f"joint {nm!r} on the chain {base_frame!r} -> {flange_frame!r} is a "
                    f"{jm.shortname()} (only revolute, continuous and prismatic joints are supported)"
                )
        if joints is not None:
            want = list(joints)
            if want != chain_names:
                miss = [j for j in chain_names if j not in want]
                extra = [j for j in want if j not in chain_names]
                detail = []
                if miss:
                    detail.append(f"missing {miss}")
                if extra:
                    detail.append(f"extra {extra}")
                if not detail:
                    detail.append(f"order differs: chain order is {chain_names}")
                raise ModelError(
                    f"joints given for chain {base_frame!r} -> {flange_frame!r} do not match the URDF: "
                    + "; ".join(detail)
                )
        lock = [j for j in range(1, full.njoints) if j not in chain_ids]
        red = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full.copy()
        self = object.__new__(cls)
        self._init_from_reduced(full, red, base_frame, flange_frame, chain_names, mount)
        return self

    def _init_from_reduced(self, full: Any, red: Any, base_frame: str, flange_frame: str, names: list[str],
                           mount: str = EYE_IN_HAND) -> None:
        # full, red: the full and the reduced pinocchio.Model
        import pinocchio as pin

        ids = [red.getJointId(nm) for nm in names]
        if ids != list(range(1, len(names) + 1)):
            raise ModelError(f"unexpected reduced model joint order {ids} for {names}")
        n = len(names)
        self.pin_full_model = full
        self.pin_model = red
        self.mount = mount
        self._eye_to_hand = mount == EYE_TO_HAND
        self.base_frame = base_frame
        self.flange_frame = flange_frame
        self.joint_names: tuple[str, ...] = tuple(names)
        self.n = n
        data = red.createData()
        q0 = pin.neutral(red)
        pin.forwardKinematics(red, data, q0)
        pin.updateFramePlacements(red, data)
        pin.computeJointJacobians(red, data, q0)
        fb, ff = _find_frame(red, base_frame), _find_frame(red, flange_frame)
        if red.frames[fb].parentJoint != 0 or red.frames[ff].parentJoint != n:
            raise ModelError(f"unexpected frame parents after reducing the chain {base_frame!r} -> {flange_frame!r}")
        self._T_base_world = inv(data.oMf[fb].homogeneous)  # world: the reduced model's root
        self._T_last_flange = np.array(red.frames[ff].placement.homogeneous)
        self._A = np.stack([red.jointPlacements[j].homogeneous for j in ids])  # (n, 4, 4)
        axes, types = [], []
        lower, upper = np.empty(n), np.empty(n)
        self._nq = []
        for k, j in enumerate(ids):
            S = np.asarray(pin.getJointJacobian(red, data, j, pin.LOCAL)).reshape(6, -1)[:, red.joints[j].idx_v]
            lin, ang = S[:3], S[3:]
            if np.linalg.norm(ang) > 0.5:
                types.append("revolute")
                axes.append(ang / np.linalg.norm(ang))
            else:
                types.append("prismatic")
                axes.append(lin / np.linalg.norm(lin))
            jm = red.joints[j]
            self._nq.append(jm.nq)
            if jm.nq == 2:  # continuous: (cos, sin) in pinocchio, an angle here
                lower[k], upper[k] = -np.pi, np.pi
            else:
                lower[k] = red.lowerPositionLimit[jm.idx_q]
                upper[k] = red.upperPositionLimit[jm.idx_q]
        self.axes = np.array(axes)
        self.joint_types: tuple[str, ...] = tuple(types)
        self._revolute = np.array([t == "revolute" for t in types])
        self.lower = lower
        self.upper = upper
        self._K = skew(self.axes)  # (n, 3, 3)
        self._K2 = self._K @ self._K
        # 4x4 motion generators: revolute I + s K + (1-c) K^2, prismatic I + t K (translation).
        # joint screws in their own frames (twist (v, w)); candidate -> column of the 7-wide blocks
        self._screws = np.zeros((n, 6))
        for k in range(n):
            if self._revolute[k]:
                self._screws[k, 3:] = self.axes[k]
            else:
                self._screws[k, :3] = self.axes[k]
        self._all_revolute = bool(np.all(self._revolute))
        self._offset_idx = np.array([12 + 7 * k for k in range(n)])
        self._twist_idx = np.array(  # gathers x into the (n + 2, 6) twists: base, joints, camera
            [list(range(6))] + [list(range(6 + 7 * k, 12 + 7 * k)) for k in range(n)]
            + [list(range(6 + 7 * n, 12 + 7 * n))]
        )
        self._colmap = np.array(list(range(6)) + list(range(7, 7 + 7 * n)) + list(range(7 * (n + 1), 7 * (n + 1) + 6)))
        self._G1 = np.zeros((n, 4, 4))
        self._G2 = np.zeros((n, 4, 4))
        for k in range(n):
            if self._revolute[k]:
                self._G1[k, :3, :3] = self._K[k]
                self._G2[k, :3, :3] = self._K2[k]
            else:
                self._G1[k, :3, 3] = self.axes[k]
        cands = [Param(f"base.{k}", "base", None, k) for k in POSE_KINDS]
        for nm in names:
            cands += [Param(f"{nm}.{k}", "joint", nm, k) for k in JOINT_KINDS]
        tool = self.tool_frame
        cands += [Param(f"{tool}.{k}", tool, None, k) for k in POSE_KINDS]
        self.candidates: tuple[Param, ...] = tuple(cands)
        self.n_candidates = len(cands)
        # True where the candidate is an angle (rad): rotations and revolute-joint offsets
        self.angular = np.array([
            p.kind.startswith("r")
            or (p.kind == "offset" and p.joint is not None and types[names.index(p.joint)] == "revolute")
            for p in cands
        ])
        self._index = {p.name: i for i, p in enumerate(cands)}

    # -- bookkeeping ---------------------------------------------------------------------------

    def index(self, name: str) -> int:
        """Candidate index of a parameter name such as "elbow_joint.offset"."""
        try:
            return self._index[name]
        except KeyError as e:
            raise CalibrationError(f"unknown parameter {name!r}") from e

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.candidates)

    @property
    def fixed_frame(self) -> str:
        """What is fixed in the cell: "board" (eye-in-hand) or "camera" (eye-to-hand)."""
        return "camera" if self._eye_to_hand else "board"

    @property
    def tool_frame(self) -> str:
        """What the flange carries: "camera" (eye-in-hand) or "board" (eye-to-hand)."""
        return "board" if self._eye_to_hand else "camera"

    def chain_poses(self, T_board_camera: ArrayLike) -> F64:
        """The measured camera poses (..., 4, 4) as the chain fixed frame -> tool frame sees them:
        T_board_camera itself (eye-in-hand), T_camera_board = its inverse (eye-to-hand). What
        Shah's method and the motion check take (they are written for the chain)."""
        T = np.asarray(T_board_camera, dtype=np.float64)
        return inv(T) if self._eye_to_hand else T

    def joint_slice(self, i: int) -> slice:
        """Slice of joint i's 7 candidates (6 origin twist + offset) in x."""
        return slice(6 + 7 * i, 13 + 7 * i)

    def zeros(self) -> F64:
        """The nominal candidate vector."""
        return np.zeros(self.n_candidates)

    def _x(self, x: ArrayLike | None) -> F64:
        if x is None:
            return np.zeros(self.n_candidates)
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.n_candidates,):
            raise CalibrationError(f"x must have shape ({self.n_candidates},), got {x.shape}")
        return x

    def _q(self, q: ArrayLike) -> tuple[F64, bool]:
        q = np.asarray(q, dtype=np.float64)
        single = q.ndim == 1
        q2 = q.reshape(1, -1) if single else q
        if q2.ndim != 2 or q2.shape[1] != self.n:
            raise CalibrationError(f"q must have shape ({self.n},) or (N, {self.n}), got {q.shape}")
        return q2, single

    def pin_q(self, q: ArrayLike) -> F64:
        """Joint values (n,) -> the reduced pinocchio model's configuration vector (cos/sin for
        continuous joints)."""
        q = np.asarray(q, dtype=np.float64).reshape(self.n)
        out = []
        for k in range(self.n):
            out += [np.cos(q[k]), np.sin(q[k])] if self._nq[k] == 2 else [q[k]]
        return np.array(out)

    # -- kinematics ----------------------------------------------------------------------------
    #
    # Joint i contributes M_i(t) = B_i @ motion_i(t), B_i = A_i @ exp6(x_i[:6]) its corrected origin.
    # For a revolute joint motion(t) = I + sin(t) K + (1 - cos(t)) K^2 (K the axis generator), for a
    # prismatic one I + t K (K the 4x4 translation generator), so M_i(t) = C0 + c1(t) C1 + c2(t) C2
    # with constant C's: all joints of all shots come out of one small matrix product, and the
    # chain is then n batched 4x4 products. Constant end factors are folded into the first/last.

    def _consts(self, x: F64, with_jr: bool = False) -> tuple[F64, F64, F64, F64 | None]:
        """exp6 of every twist block (n + 2, 4, 4) (base, joints, camera), corrected origins B
        (n, 4, 4), the stacked coefficient matrices C (n, 3, 16) and, with_jr, the right
        Jacobians (n + 2, 6, 6) of the same twists (else None)."""
        n = self.n
        E, Jr = exp6_and_right_jacobian(x[self._twist_idx], with_jr)
        B = self._A @ E[1:n + 1]
        C = np.concatenate([B, B @ self._G1, B @ self._G2], axis=1).reshape(n, 3, 16)
        return E, B, C, Jr

    def _motions(self, q: F64, x: F64, C: F64) -> F64:
        """(n, N, 4, 4) joint transforms M_i(q_i + offset_i) for every shot."""
        thT = (q + x[self._offset_idx]).T  # (n, N)
        coef = np.empty((self.n, q.shape[0], 3))
        coef[:, :, 0] = 1.0
        if self._all_revolute:
            coef[:, :, 1] = np.sin(thT)
            coef[:, :, 2] = 1.0 - np.cos(thT)
        else:
            rev = self._revolute[:, None]
            coef[:, :, 1] = np.where(rev, np.sin(thT), thT)
            coef[:, :, 2] = np.where(rev, 1.0 - np.cos(thT), 0.0)
        return (coef @ C).reshape(self.n, q.shape[0], 4, 4)

    def _chain(self, q: F64, x: F64, C: F64, left: F64, right: F64, keep: bool) -> tuple[F64, F64 | None]:
        """left @ prod_i M_i @ right for every shot (N, 4, 4); with keep, also the stacked frames
        in front of each joint's *corrected origin* ("prefixes", (n, N, 4, 4)), else None."""
        M = self._motions(q, x, C)
        n = self.n
        prefixes = []
        cur = left @ M[0]
        if keep:
            prefixes.append(np.broadcast_to(left, cur.shape))
        for i in range(1, n):
            if keep:
                prefixes.append(cur)
            cur = cur @ M[i]
        T = cur @ right
        return T, (np.stack(prefixes) if keep else None)

    def fk_base_flange(self, q: ArrayLike, x: ArrayLike | None = None) -> F64:
        """T_base_flange for q (n,) -> (4, 4) or q (N, n) -> (N, 4, 4); x the candidate vector
        (only the joint entries matter here; None = nominal)."""
        q2, single = self._q(q)
        x = self._x(x)
        _, _, C, _ = self._consts(x)
        T, _ = self._chain(q2, x, C, self._T_base_world, self._T_last_flange, keep=False)
        out: F64 = T[0] if single else T
        return out

    def T_board_base(self, x: ArrayLike | None, T0_board_base: ArrayLike) -> F64:
        """T0_board_base @ exp6(x_base), (4, 4)."""
        x = self._x(x)
        E: F64 = exp6_batch(x[:6])[0]
        return np.asarray(T0_board_base, dtype=np.float64) @ E

    def T_flange_camera(self, x: ArrayLike | None, T0_flange_camera: ArrayLike) -> F64:
        """T0_flange_camera @ exp6(x_cam), (4, 4)."""
        x = self._x(x)
        E: F64 = exp6_batch(x[-6:])[0]
        return np.asarray(T0_flange_camera, dtype=np.float64) @ E

    def predict(
        self, q: ArrayLike, x: ArrayLike | None, T0_board_base: ArrayLike, T0_flange_camera: ArrayLike
    ) -> F64:
        """T_board_camera (N, 4, 4) for q (N, n) (or (4, 4) for q (n,)). Eye-to-hand: the mounts
        are T0_camera_base and T0_flange_board (see the module docstring)."""
        q2, single = self._q(q)
        T = self._predict(q2, self._x(x), np.asarray(T0_board_base, dtype=np.float64),
                          np.asarray(T0_flange_camera, dtype=np.float64))
        out: F64 = T[0] if single else T
        return out

    def _predict(self, q: F64, x: F64, T0bb: F64, T0fc: F64) -> F64:
        """predict without input checks (q (N, n), x (n_candidates,), T0s (4, 4) float arrays)."""
        E, _, C, _ = self._consts(x)
        T = self._chain(q, x, C, T0bb @ E[0] @ self._T_base_world, self._T_last_flange @ T0fc @ E[-1],
                        keep=False)[0]
        return inv(T) if self._eye_to_hand else T

    def jacobian(
        self,
        q: ArrayLike,
        x: ArrayLike | None,
        T0_board_base: ArrayLike,
        T0_flange_camera: ArrayLike,
        cols: Sequence[int] | None = None,
    ) -> tuple[F64, F64]:
        """Predicted T_board_camera (N, 4, 4) and its analytic Jacobian (N, 6, k) w.r.t. x[cols]
        (all candidates if cols is None). Rows: dP (m) then board-frame angular velocity (rad) of the
        camera (see module docstring).

        Chain rule: every parameter enters as a right-multiplied twist at some frame G of the chain
        (T = T_board_G @ exp6(eps) @ T_G_camera), whose effect on the camera is the twist Ad(G) eps:
        dP = R_G v + (R_G w) x (P - p_G), w_board = R_G w. Base, origin and camera twists enter
        through the SE(3) right Jacobian of exp6 at the current x (G = the base frame, the frame right
        after the joint's corrected origin, the camera frame); a joint offset is the joint's own
        screw (axis a_G through p_G) at that same frame.
        """
        q2, _ = self._q(q)
        idx = self._colmap if cols is None else self._colmap[np.asarray(cols, dtype=int)]
        return self._jacobian(q2, self._x(x), np.asarray(T0_board_base, dtype=np.float64),
                              np.asarray(T0_flange_camera, dtype=np.float64), idx)

    def _jacobian(self, q2: F64, x: F64, T0bb: F64, T0fc: F64, idx: NDArray[np.int64]) -> tuple[F64, F64]:
        """jacobian without input checks; idx = self._colmap[cols] selects the columns."""
        n = self.n
        N = q2.shape[0]
        E, B, C, Jr = self._consts(x, with_jr=True)  # Jr: (n+2, 6, 6), blocks [[J3, Q], [0, J3]]
        assert Jr is not None  # asked for
        Tbb = T0bb @ E[0]
        T, pre = self._chain(q2, x, C, Tbb @ self._T_base_world, self._T_last_flange @ T0fc @ E[-1], keep=True)
        assert pre is not None  # kept
        Pc = T[:, :3, 3]
        # Frames G: base (constant), each joint right after its corrected origin, camera.
        G = np.empty((n + 2, N, 4, 4))
        G[0] = Tbb
        G[1:n + 1] = pre @ B[:, None]
        G[n + 1] = T
        RG = G[:, :, :3, :3]
        d = Pc[None] - G[:, :, :3, 3]  # (n+2, N, 3) lever arms to the camera origin
        # Ad-type blocks [[R_G, -[d]x R_G], [0, R_G]]: a local twist at G -> the camera's twist.
        Bk = np.zeros((n + 2, N, 6, 6))
        Bk[:, :, :3, :3] = RG
        Bk[:, :, 3:, 3:] = RG
        Bk[:, :, :3, 3:] = -(skew(d) @ RG)
        # One product for every column: each frame's 6 twist columns go through its right Jacobian,
        # a joint's 7th (offset) column is its screw S = (0, axis) or (axis, 0) at that frame.
        Jr7 = np.zeros((n + 2, 6, 7))
        Jr7[:, :, :6] = Jr
        Jr7[1:n + 1, :, 6] = self._screws
        Jall = (Bk @ Jr7[:, None]).transpose(1, 2, 0, 3).reshape(N, 6, 7 * (n + 2))
        J = Jall[:, :, idx]
        if self._eye_to_hand:
            # The chain gave T_camera_board and its camera-aligned twist at the board origin; the
            # inverse T_board_camera = [R, P] moves by the twist [[-R, [P]x R], [0, -R]] @ (dP', w').
            Ti = inv(T)
            R, P = Ti[:, :3, :3], Ti[:, :3, 3]
            Jb = np.empty_like(J)
            Jb[:, :3] = -(R @ J[:, :3]) + skew(P) @ (R @ J[:, 3:])
            Jb[:, 3:] = -(R @ J[:, 3:])
            return Ti, Jb
        return T, J

    def evaluator(
        self,
        q: ArrayLike,
        T0_board_base: ArrayLike,
        T0_flange_camera: ArrayLike,
        cols: Sequence[int] | None = None,
    ) -> PoseEvaluator:
        """A ``PoseEvaluator`` of these shots q (N, n), nominal mounts (4, 4) and candidate columns
        (all if None): the inputs are checked once here, not at every evaluation."""
        return PoseEvaluator(self, q, T0_board_base, T0_flange_camera, cols)

    def origin_corrections(self, x: ArrayLike) -> dict[str, F64]:
        """Per joint name, the (4, 4) matrix C_i to right-multiply into that joint's URDF <origin>
        so the corrected joint reads O_i @ C_i with the joint value q unchanged:
        C_i = exp6(x_i[:6]) @ motion_i(x_i[6]) (rotation about / translation along the axis)."""
        x = self._x(x)
        n = self.n
        xj = x[6:6 + 7 * n].reshape(n, 7)
        E = exp6_batch(xj[:, :6])
        out = {}
        for i, nm in enumerate(self.joint_names):
            M = np.eye(4)
            o = xj[i, 6]
            if self._revolute[i]:
                M[:3, :3] = np.eye(3) + np.sin(o) * self._K[i] + (1 - np.cos(o)) * self._K2[i]
            else:
                M[:3, 3] = self.axes[i] * o
            out[nm] = E[i] @ M
        return out


class PoseEvaluator:
    """Predicted camera poses and their Jacobian w.r.t. a fixed subset of the candidates, for
    fixed shots and nominal mounts: what a solver evaluates at every iterate. Build with
    ``KinematicModel.evaluator``; the inputs are validated once there, so each evaluation only
    checks the shape of x.

    Attributes: model; q (N, n) joint values; T0_board_base, T0_flange_camera (4, 4); cols
    (k,) the candidate indices the Jacobian columns stand for, in that order."""

    __slots__ = ("T0_board_base", "T0_flange_camera", "_idx", "cols", "model", "q")

    def __init__(self, model: KinematicModel, q: ArrayLike, T0_board_base: ArrayLike, T0_flange_camera: ArrayLike,
                 cols: Sequence[int] | None = None) -> None:
        q2, _ = model._q(q)
        T0bb = np.array(T0_board_base, dtype=np.float64)
        T0fc = np.array(T0_flange_camera, dtype=np.float64)
        for name, T in (("T0_board_base", T0bb), ("T0_flange_camera", T0fc)):
            if T.shape != (4, 4):
                raise CalibrationError(f"{name} must be a (4, 4) transform, got shape {T.shape}")
        c = tuple(range(model.n_candidates)) if cols is None else tuple(int(i) for i in cols)
        bad = [i for i in c if not 0 <= i < model.n_candidates]
        if bad:
            raise CalibrationError(f"candidate indices {bad} out of range 0..{model.n_candidates - 1}")
        self.model = model
        self.q = q2
        self.T0_board_base = T0bb
        self.T0_flange_camera = T0fc
        self.cols = c
        self._idx = model._colmap[np.asarray(c, dtype=np.int64)]

    @property
    def n_shots(self) -> int:
        return int(self.q.shape[0])

    def _check_x(self, x: F64) -> F64:
        if x.shape != (self.model.n_candidates,):
            raise CalibrationError(f"x must have shape ({self.model.n_candidates},), got {x.shape}")
        return x

    def poses(self, x: F64) -> F64:
        """T_board_camera (N, 4, 4) at the full candidate vector x (n_candidates,) float64."""
        return self.model._predict(self.q, self._check_x(x), self.T0_board_base, self.T0_flange_camera)

    def poses_and_jacobian(self, x: F64) -> tuple[F64, F64]:
        """T_board_camera (N, 4, 4) and its Jacobian (N, 6, k) w.r.t. x[cols] (rows as
        ``KinematicModel.jacobian``: dP in m, then the board-frame angular velocity in rad)."""
        return self.model._jacobian(self.q, self._check_x(x), self.T0_board_base, self.T0_flange_camera, self._idx)

    def mounts(self, x: F64) -> tuple[F64, F64]:
        """(T_board_base, T_flange_camera) (4, 4) each at x: the nominal mounts with x's base and
        camera twists applied."""
        E = exp6_batch(self._check_x(x)[self.model._twist_idx[[0, -1]]])
        return self.T0_board_base @ E[0], self.T0_flange_camera @ E[1]
