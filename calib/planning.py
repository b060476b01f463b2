"""View planning for the acquisition (seed, Step 2): where to put the camera, in which order.

Pure math on the NOMINAL model (the station does not know the truth): candidate views aim the
camera at random points of the board from a fixed standoff, within a cone about the board normal
and with a random roll about the optical axis. A candidate is kept when
  - the board shows enough corners inside the image with a margin (projected with the camera model),
  - it does not repeat an accepted view (direction AND target both close),
  - IK on the nominal model converges within the joint limits,
  - no link hits itself, the table or the board, the camera body hits nothing, and no link
    enters the camera's view of the board (the pyramid from the camera to its visible corners),
checked with coal through pinocchio's collision API on the URDF's collision primitives.
The accepted views are then ordered to keep joint travel short (greedy nearest neighbour + 2-opt,
move time = max over joints of |dq| / v_max) and each IK solution is re-seeded from its
predecessor. With a workspace box (``PlanOptions.workspace``, the station's safety box) every view
keeps the flange and the tool inside it, and so does every move of the tour (the joint-space
straight line from the start to the first view and between consecutive views, sampled as the
station's guard samples it: calib.workspace): an unsafe move is reordered away, or its view solved
again on the IK branch nearest its predecessor, or the view dropped (``Plan.dropped`` says why) and
replaced by further candidates.

Eye-to-hand (``mount="eye-to-hand"``: the camera fixed in the cell, the board on the flange): the
same views, seen from the board: a candidate is a camera pose relative to the board (target,
direction, roll and standoff as above, the target also off the optical axis by up to a quarter
of the field of view and the standoff varied by +-20 % so that the flange's positions spread),
which the fixed camera turns into the board pose the arm must reach; the collision model then
has the board on the flange and the camera body fixed in the cell.

Board frame (OpenCV's ChArUco object frame): corners on z = 0, the printed face seen from the
-z side; a camera looking straight at it has its optical z along board +z. A "direction" is the
unit viewing direction (camera -> target) in the board frame, so d . z_board > 0.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import coal
import cv2
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from calib import se3
from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.errors import CalibrationError, ModelError
from calib.ik import Chain, model_from_urdf, solve_ik
from calib.workspace import PATH_STEP_RAD, WorkspaceBox, path_fractions

if TYPE_CHECKING:  # imported at run time inside plan_optimal_views, the one user
    from calib.design import DesignOptions

F64 = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# Geometry shared with the simulator (mocks/world.py) and the tests
# --------------------------------------------------------------------------------------------


def sample_cone(rng: np.random.Generator, cone_deg: float, n: int | None = None) -> F64:
    """Unit directions uniformly distributed (by solid angle) within cone_deg (half-angle) of +z.

    Returns (3,) or (n, 3).
    """
    m = 1 if n is None else n
    c = rng.uniform(np.cos(np.deg2rad(cone_deg)), 1.0, m)
    s = np.sqrt(np.maximum(0.0, 1.0 - c * c))
    phi = rng.uniform(0.0, 2.0 * np.pi, m)
    d = np.stack([s * np.cos(phi), s * np.sin(phi), c], axis=-1)
    return d[0] if n is None else d


def aim_camera(
    T_base_board: ArrayLike,
    target_board: ArrayLike,
    direction_board: ArrayLike,
    standoff_m: float,
    roll_rad: float = 0.0,
    up_base: ArrayLike | None = None,
) -> F64:
    """(4, 4) T_base_camera of a camera standoff_m away from target_board (3,) m, looking along
    direction_board (3,) (unit, camera -> target, board frame), rolled by roll_rad about its axis.

    Roll 0: the top of the image (camera -y) points along up_base (3,) projected normal to the
    axis; default: horizontally away from the base's z axis through the target ("top of the image
    away from the robot"), falling back to the board's x when that is degenerate.
    """
    T = np.asarray(T_base_board, dtype=np.float64)
    R_bb, p_bb = T[:3, :3], T[:3, 3]
    t_base = R_bb @ np.asarray(target_board, dtype=np.float64) + p_bb
    z = R_bb @ np.asarray(direction_board, dtype=np.float64)
    z = z / np.linalg.norm(z)
    c = t_base - standoff_m * z
    if up_base is None:
        up = np.array([t_base[0], t_base[1], 0.0])
    else:
        up = np.asarray(up_base, dtype=np.float64).copy()
    up = up - z * (up @ z)
    if np.linalg.norm(up) < 1e-6:
        up = R_bb[:, 0] - z * (R_bb[:, 0] @ z)
    up = up / np.linalg.norm(up)
    y = -up
    x = np.cross(y, z)
    R0 = np.stack([x, y, z], axis=1)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    Rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    out = np.eye(4)
    out[:3, :3] = R0 @ Rz
    out[:3, 3] = c
    return out


def project(camera: CameraModel, T_camera_board: ArrayLike, pts_board: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
    """Project (N, 3) board points (m) into the image with the camera's distortion model.

    Returns (uv (N, 2) px, valid (N,) bool). valid is False for points behind the camera or so
    far outside the field of view that the distortion polynomial would fold them back in.
    """
    T = np.asarray(T_camera_board, dtype=np.float64)
    P = np.asarray(pts_board, dtype=np.float64).reshape(-1, 3)
    pc = P @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    valid = z > 1e-4
    zs = np.where(valid, z, 1.0)
    xn = pc[:, 0] / zs
    yn = pc[:, 1] / zs
    K = camera.K
    # Generous normalised-coordinate bound: 1.5x the undistorted half-extent of the image.
    bx = 1.5 * max(K[0, 2] + 1.0, camera.width - K[0, 2]) / K[0, 0]
    by = 1.5 * max(K[1, 2] + 1.0, camera.height - K[1, 2]) / K[1, 1]
    valid &= (np.abs(xn) < bx) & (np.abs(yn) < by)
    uv = np.full((P.shape[0], 2), np.nan)
    if np.any(valid):
        img, _ = cv2.projectPoints(pc[valid].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, camera.dist)
        uv[valid] = img.reshape(-1, 2)
    return uv, valid


def corners_in_image(
    camera: CameraModel, T_camera_board: ArrayLike, corners_board: ArrayLike, margin_px: float = 0.0
) -> NDArray[np.bool_]:
    """(N,) mask of the board corners that project inside the image with margin_px to spare and
    lie on the printed face seen by the camera (the camera is on the board's -z side)."""
    T = np.asarray(T_camera_board, dtype=np.float64)
    uv, valid = project(camera, T, corners_board)
    # Camera centre in the board frame must be on the printed side (z < 0).
    cam_in_board = -T[:3, :3].T @ T[:3, 3]
    if cam_in_board[2] >= 0.0:
        return np.zeros(len(uv), dtype=bool)
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (
            (u >= margin_px)
            & (u <= camera.width - 1 - margin_px)
            & (v >= margin_px)
            & (v <= camera.height - 1 - margin_px)
        )
    return valid & inside


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------

REASONS = (
    "too_few_corners",
    "overlaps_accepted",
    "out_of_reach",
    "ik_failed",
    "collision_self",
    "collision_table",
    "collision_board",
    "collision_camera",
    "line_of_sight",
    "outside_workspace",
    "path_outside_workspace",
)
_HINTS = {
    "too_few_corners": "lower min_corners / margin_px or raise standoff_m",
    "overlaps_accepted": "lower min_separation_deg / min_target_separation_m, widen cone_deg, or ask for fewer views",
    "out_of_reach": "the board is too far from the robot: move it closer or lower standoff_m",
    "ik_failed": "the camera poses are out of reach or beyond the joint limits: move the board or narrow cone_deg",
    "collision_self": "narrow cone_deg / roll_range_deg",
    "collision_table": "raise standoff_m or narrow cone_deg",
    "collision_board": "raise standoff_m",
    "collision_camera": "check camera_body_m and the camera mount",
    "line_of_sight": "the arm hides the board: narrow cone_deg or move the board",
    "outside_workspace": "the views put the flange or the camera outside the workspace box: widen [workspace] or move the board",
    "path_outside_workspace": ("the joint-space paths between views leave the workspace box: widen [workspace], "
                               "narrow cone_deg or ask for fewer views"),
}


@dataclass(frozen=True)
class PlanOptions:
    """How to choose the views.

    n_views: views wanted. standoff_m: camera-to-target distance. cone_deg: half-angle of the cone
    of viewing directions about the board normal. roll_range_deg: roll about the optical axis,
    relative to "top of the image away from the robot". min_corners: ChArUco corners that must
    project inside the image with margin_px to spare; min_visible_fraction: the same as a
    fraction of the board's corners (the stricter applies). min_separation_deg and
    min_target_separation_m: a candidate overlaps an accepted view when BOTH its direction is
    within min_separation_deg and its target within min_target_separation_m of that view.
    table_z_m: table plane height in the base frame (None: no table). check_collisions: self,
    table, board and camera-body collisions with collision_margin_m of clearance;
    check_line_of_sight: no link inside the pyramid from the camera (from los_near_m ahead of
    the lens) to its visible corners. camera_body_m: (x, y, z) box of the camera body, behind the
    lens along -z. max_candidates: candidates to try (default 60 per view, at least 300).
    ik_restarts: random restarts per IK, ik_max_iter: iterations per attempt; ik_branches: IK
    solutions tried when one collides. time_budget_s: stop searching after this long (None: no
    limit; a limit makes the result depend on the machine's speed). order: reorder for short
    joint travel. seed: the sampler's seed.
    workspace: the box (base frame, m) the flange origin and the tool's origin (the camera's;
    eye-to-hand the board's) must stay in at every view AND along every move of the tour (the
    joint-space straight line between consecutive views, and from q_start to the first view),
    sampled as the station's safety guard samples it (calib.workspace.path_fractions with
    path_step_rad); None: no box. workspace_clearance_m: kept from the box's faces on top (the
    arm starts each move where it settled, not exactly at the planned joints).
    """

    n_views: int = 20
    standoff_m: float = 0.2
    cone_deg: float = 40.0
    roll_range_deg: tuple[float, float] = (-90.0, 90.0)
    min_corners: int = 20
    min_visible_fraction: float = 0.0
    margin_px: float = 30.0
    min_separation_deg: float = 8.0
    min_target_separation_m: float = 0.03
    table_z_m: float | None = 0.0
    check_collisions: bool = True
    collision_margin_m: float = 0.005
    check_line_of_sight: bool = True
    los_near_m: float = 0.02
    camera_body_m: tuple[float, float, float] = (0.06, 0.045, 0.03)
    max_candidates: int | None = None
    ik_restarts: int = 4
    ik_max_iter: int = 40
    ik_branches: int = 3
    time_budget_s: float | None = None
    order: bool = True
    seed: int = 0
    workspace: WorkspaceBox | None = None
    workspace_clearance_m: float = 0.001
    path_step_rad: float = PATH_STEP_RAD

    def __post_init__(self) -> None:
        if self.n_views < 1:
            raise ValueError(f"n_views must be >= 1, got {self.n_views}")
        if not (0.0 <= self.cone_deg < 90.0):
            raise ValueError(f"cone_deg must be in [0, 90), got {self.cone_deg}")
        if self.standoff_m <= 0:
            raise ValueError(f"standoff_m must be > 0, got {self.standoff_m}")
        lo, hi = self.roll_range_deg
        if lo > hi:
            raise ValueError(f"roll_range_deg must be (low, high), got {self.roll_range_deg}")
        if not self.path_step_rad > 0:
            raise ValueError(f"path_step_rad must be > 0, got {self.path_step_rad}")
        if self.workspace is not None:
            b = self.workspace.shrunk(self.workspace_clearance_m)
            if any(a > c for a, c in zip(b.min_m, b.max_m, strict=True)):
                raise ValueError(f"the workspace box {self.workspace} leaves no room with "
                                 f"workspace_clearance_m = {self.workspace_clearance_m}")

    def candidates(self) -> int:
        return self.max_candidates if self.max_candidates is not None else max(300, 60 * self.n_views)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["roll_range_deg"] = list(self.roll_range_deg)
        d["camera_body_m"] = list(self.camera_body_m)
        d["workspace"] = None if self.workspace is None else self.workspace.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlanOptions:
        d = dict(d)
        d["roll_range_deg"] = tuple(d["roll_range_deg"])
        d["camera_body_m"] = tuple(d["camera_body_m"])
        if d.get("workspace") is not None:
            d["workspace"] = WorkspaceBox.from_dict(d["workspace"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class PlannedView:
    """One view: q (n,) rad on the nominal model; T_base_camera (4, 4) the pose of the flange's load
    it gives through the rough mount: the camera's (eye-in-hand) or, eye-to-hand, the board's
    T_base_board (the camera being fixed); target_board (3,) m the aimed board point; direction (3,) unit
    viewing direction in the board frame; roll_rad about the optical axis; n_corners predicted
    visible with the margin."""

    q: F64
    T_base_camera: F64
    target_board: F64
    direction: F64
    roll_rad: float = 0.0
    n_corners: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "q": [float(x) for x in self.q],
            "T_base_camera": np.asarray(self.T_base_camera, float).tolist(),
            "target_board": [float(x) for x in self.target_board],
            "direction": [float(x) for x in self.direction],
            "roll_rad": float(self.roll_rad),
            "n_corners": int(self.n_corners),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlannedView:
        return cls(
            q=np.asarray(d["q"], dtype=np.float64),
            T_base_camera=np.asarray(d["T_base_camera"], dtype=np.float64).reshape(4, 4),
            target_board=np.asarray(d["target_board"], dtype=np.float64).reshape(3),
            direction=np.asarray(d["direction"], dtype=np.float64).reshape(3),
            roll_rad=float(d.get("roll_rad", 0.0)),
            n_corners=int(d.get("n_corners", 0)),
        )


@dataclass(frozen=True, eq=False)
class Plan:
    """The planned views in execution order.

    requested: views asked for; rejected: candidates rejected per reason (first failing check,
    checks in the order of REASONS); message: one line for the operator (how many, and why not
    more); q_start: (n,) rad the tour starts from, or None; tour_time_s: sum over the moves of
    max_j |dq_j| / v_max_j (from q_start when given); unordered_tour_time_s: the same in the
    order the views were found; candidates: candidates tried; options: the PlanOptions used.
    dropped: views taken out because no safe tour through them was found (options.workspace),
    each {"q", "target_board", "direction", "reason"}; resolved: views whose IK was solved again
    on another branch so that the moves to and from them stay inside the box.
    """

    views: tuple[PlannedView, ...]
    requested: int
    rejected: Mapping[str, int]
    message: str
    q_start: F64 | None = None
    tour_time_s: float = 0.0
    unordered_tour_time_s: float = 0.0
    candidates: int = 0
    options: PlanOptions | None = None
    design: Mapping[str, Any] | None = None  # optimal selection record (plan_optimal_views), else None
    dropped: tuple[Mapping[str, Any], ...] = ()
    resolved: int = 0

    @property
    def complete(self) -> bool:
        return len(self.views) >= self.requested

    def joint_array(self) -> F64:
        """(n_views, n) rad, in execution order."""
        return np.array([v.q for v in self.views])

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "calibration-station/plan/1",
            "requested": int(self.requested),
            "message": self.message,
            "rejected": {k: int(v) for k, v in self.rejected.items()},
            "q_start": None if self.q_start is None else [float(x) for x in self.q_start],
            "tour_time_s": float(self.tour_time_s),
            "unordered_tour_time_s": float(self.unordered_tour_time_s),
            "candidates": int(self.candidates),
            "options": None if self.options is None else self.options.to_dict(),
            "views": [v.to_dict() for v in self.views],
            **({"design": dict(self.design)} if self.design is not None else {}),
            **({"dropped": [dict(x) for x in self.dropped]} if self.dropped else {}),
            **({"resolved": int(self.resolved)} if self.resolved else {}),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Plan:
        try:
            return cls(
                views=tuple(PlannedView.from_dict(v) for v in d["views"]),
                requested=int(d["requested"]),
                rejected={str(k): int(v) for k, v in d["rejected"].items()},
                message=str(d["message"]),
                q_start=None if d.get("q_start") is None else np.asarray(d["q_start"], dtype=np.float64),
                tour_time_s=float(d.get("tour_time_s", 0.0)),
                unordered_tour_time_s=float(d.get("unordered_tour_time_s", 0.0)),
                candidates=int(d.get("candidates", 0)),
                options=None if d.get("options") is None else PlanOptions.from_dict(d["options"]),
                design=None if d.get("design") is None else dict(d["design"]),
                dropped=tuple(dict(x) for x in d.get("dropped", ())),
                resolved=int(d.get("resolved", 0)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"malformed plan: {e!r}") from e

    def to_json(self, indent: int | None = 1) -> str:
        """Plain JSON (floats written with repr precision, so from_json round-trips exactly)."""
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_json(cls, text: str) -> Plan:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"plan is not valid JSON: {e}") from e
        return cls.from_dict(d)


# --------------------------------------------------------------------------------------------
# The planning scene: nominal robot + table + board + camera body, for every check
# --------------------------------------------------------------------------------------------


def _tf(M: pin.SE3) -> coal.Transform3s:
    return coal.Transform3s(M.rotation, M.translation)


class _BatchFK:
    """T_base_tool of a Chain at many configurations at once (for the path checks: a path is a
    hundred or so configurations, one pinocchio call each is most of the planning time), through
    the calibration model's batched chain (``KinematicModel.fk_base_flange`` at the nominal
    parameters) times the chain's tool. ``ok`` is False when that model cannot be built for the
    chain or disagrees with Chain.fk (the caller then loops over Chain.fk)."""

    def __init__(self, chain: Chain, urdf_text: str, base_frame: str, flange_frame: str) -> None:
        from calib.model import KinematicModel

        self.chain = chain
        try:
            self.model: KinematicModel | None = KinematicModel.from_urdf(urdf_text, base_frame, flange_frame)
        except (ModelError, CalibrationError):
            self.model, self.ok = None, False
            return
        rng = np.random.default_rng(0)
        Q = rng.uniform(np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi), (5, chain.nq))
        ref = np.array([chain.fk(q) for q in Q])
        self.ok = self.model.n == chain.nq and bool(np.allclose(self.fk(Q), ref, atol=1e-9))

    def fk(self, Q: ArrayLike) -> F64:
        """(m, n) rad -> (m, 4, 4) T_base_tool."""
        assert self.model is not None  # ok
        Qa = np.atleast_2d(np.asarray(Q, dtype=np.float64)) + self.chain.q_offset
        out: F64 = self.model.fk_base_flange(Qa) @ self.chain.T_tip_tool
        return out


class PlanningScene:
    """Everything the checks need, built once: the nominal chain with the flange's load (camera,
    or eye-to-hand the board) as tool, the collision model (URDF primitives + table + board +
    camera body) and the board corners.

    urdf_text: nominal URDF; base_frame / flange_frame: frame names; T_base_board (4, 4) and
    T_flange_camera (4, 4): the (rough) board pose and camera mount, i.e. the fixed and the tool
    mount; for mount "eye-to-hand" these two are T_base_camera (the fixed camera) and
    T_flange_board (the board on the flange). camera, board: intrinsics and board. table_z_m:
    table plane in the base frame (None: no table). camera_body_m: camera box size, behind the
    lens. collision_margin_m: clearance required for every pair.
    Not thread-safe (shared pinocchio/coal scratch data).
    """

    def __init__(
        self,
        urdf_text: str,
        base_frame: str,
        flange_frame: str,
        T_base_board: ArrayLike,
        T_flange_camera: ArrayLike,
        camera: CameraModel,
        board: BoardSpec,
        *,
        table_z_m: float | None = 0.0,
        camera_body_m: tuple[float, float, float] = (0.06, 0.045, 0.03),
        collision_margin_m: float = 0.005,
        disable_always_colliding: bool = True,
        mount: str = "eye-in-hand",
    ) -> None:
        """The scene, step by step: the frames and mounts, the chain, the collision geometry
        (_add_environment), the collision pairs (_collision_pairs), the reach bound (_set_reach)."""
        if mount not in ("eye-in-hand", "eye-to-hand"):
            raise CalibrationError(f"unknown mount {mount!r} (choose from eye-in-hand, eye-to-hand)")
        self.mount = mount
        self.eye_to_hand = mount == "eye-to-hand"
        self.urdf_text = urdf_text
        T_fixed = np.asarray(T_base_board, dtype=np.float64).copy()
        T_tool = np.asarray(T_flange_camera, dtype=np.float64).copy()
        # Eye-in-hand: the board is fixed and the camera is the tool; eye-to-hand the reverse.
        self.T_base_board = T_fixed
        self.T_flange_camera = T_tool
        if self.eye_to_hand:
            self.T_base_camera, self.T_flange_board = T_fixed, T_tool
        self.T_board_base = se3.inv(self.T_base_board)
        self.camera = camera
        self.board = board
        self.table_z_m = table_z_m
        self.corners = board.corners_board()
        model = model_from_urdf(urdf_text)
        self.chain = Chain(model, base_frame, flange_frame, T_tip_tool=T_tool)
        # Move-time weights: URDF velocity limits (1 rad/s where the URDF gives none).
        v = self.chain.velocity_limit
        self.vmax = np.where(np.isfinite(v) & (v > 0), v, 1.0)
        try:
            gm = pin.buildGeomFromUrdfString(self.chain.model, urdf_text, pin.GeometryType.COLLISION)
        except Exception as e:
            raise ModelError(f"cannot read the URDF collision geometry: {e}") from e
        self.robot_geoms = list(range(len(gm.geometryObjects)))
        self.gmodel = gm
        self._add_environment(flange_frame, T_fixed, T_tool, table_z_m, camera_body_m)
        self._set_pairs(self._collision_pairs(), collision_margin_m)
        if disable_always_colliding:
            self._drop_always_colliding()
        self._check_static(gm.geometryObjects)
        self._set_reach(flange_frame)
        self.T_camera_flange = se3.inv(T_tool)  # the tool's (eye-to-hand: the board's) flange pose
        self._batch = _BatchFK(self.chain, urdf_text, base_frame, flange_frame)

    def _add_environment(self, flange_frame: str, T_fixed: F64, T_tool: F64, table_z_m: float | None,
                         camera_body_m: tuple[float, float, float]) -> None:
        """Add to self.gmodel the table (self.env["table"], when table_z_m is given), the object
        fixed in the cell (self.env["board"]: the board, or eye-to-hand the camera body) and the
        flange's load (self.camera_geom: the camera body, or eye-to-hand the board), as boxes.
        T_fixed, T_tool: (4, 4) fixed and tool mounts, m; camera_body_m: the camera box, m."""
        m, gm = self.chain.model, self.gmodel
        oMb = self.chain.oMbase
        # Environment objects hang on the universe joint (0).
        self.env: dict[str, int] = {}
        if table_z_m is not None:
            th = 0.05
            M = oMb * pin.SE3(np.eye(3), np.array([0.0, 0.0, table_z_m - th / 2.0]))
            self.env["table"] = gm.addGeometryObject(pin.GeometryObject("__table__", 0, 0, M, coal.Box(4.0, 4.0, th)))
        w, h = self.board.size_m
        bt = 0.004  # board thickness, below the printed face (board +z points into the board)
        board_box = pin.SE3(np.eye(3), np.array([w / 2.0, h / 2.0, bt / 2.0]))
        bx, by, bz = camera_body_m
        camera_box = pin.SE3(np.eye(3), np.array([0.0, 0.0, -bz / 2.0]))
        tip = m.frames[m.getFrameId(flange_frame)]
        self.camera_joint = tip.parentJoint  # the joint the tool (camera or board) hangs on
        tool_M = tip.placement * pin.SE3(T_tool) * (board_box if self.eye_to_hand else camera_box)
        tool_shape = coal.Box(w, h, bt) if self.eye_to_hand else coal.Box(bx, by, bz)
        fixed_M = oMb * pin.SE3(T_fixed) * (camera_box if self.eye_to_hand else board_box)
        fixed_shape = coal.Box(bx, by, bz) if self.eye_to_hand else coal.Box(w, h, bt)
        fixed_name, tool_name = ("__camera_body__", "__board__") if self.eye_to_hand else ("__board__", "__camera_body__")
        self.env["board"] = gm.addGeometryObject(pin.GeometryObject(fixed_name, 0, 0, fixed_M, fixed_shape))
        self.camera_geom = gm.addGeometryObject(
            pin.GeometryObject(tool_name, self.camera_joint, m.getFrameId(flange_frame), tool_M, tool_shape)
        )
        # The reason the flange's load reports: what it hits.
        self._tool_reason = "collision_board" if self.eye_to_hand else "collision_camera"

    def _collision_pairs(self) -> list[tuple[int, int, str]]:
        """Every pair to check, tagged with the reason it reports: the robot against itself (not
        adjacent links), the table, the fixed object and the flange's load; the load against the
        table and the fixed object."""
        fixed_reason = "collision_camera" if self.eye_to_hand else "collision_board"
        tool_reason = self._tool_reason
        parents = list(self.chain.model.parents)

        def adjacent(ja: int, jb: int) -> bool:
            return ja == jb or parents[ja] == jb or parents[jb] == ja

        objs = self.gmodel.geometryObjects
        pairs: list[tuple[int, int, str]] = []
        for a in self.robot_geoms:
            for b in self.robot_geoms:
                if b > a and not adjacent(objs[a].parentJoint, objs[b].parentJoint):
                    pairs.append((a, b, "collision_self"))
        for a in self.robot_geoms:
            if "table" in self.env and objs[a].parentJoint != 0:
                pairs.append((a, self.env["table"], "collision_table"))
            pairs.append((a, self.env["board"], fixed_reason))
        for a in self.robot_geoms:
            if objs[a].parentJoint != self.camera_joint:
                pairs.append((a, self.camera_geom, tool_reason))
        for k in ("table", "board"):
            if k in self.env:
                pairs.append((self.camera_geom, self.env[k], tool_reason))
        return pairs

    def _set_reach(self, flange_frame: str) -> None:
        """Reach bound (triangle inequality): the flange is never further from the first joint's
        origin (self.reach_origin, m) than the sum of the link offsets after it (self.reach_m, m)."""
        m = self.chain.model
        tip = m.frames[m.getFrameId(flange_frame)]
        jp = [m.jointPlacements[j].translation for j in range(1, m.njoints)]
        pin.framesForwardKinematics(m, self.chain.data, pin.neutral(m))
        self.reach_origin = (self.chain.baseMo * self.chain.data.oMi[1]).translation.copy() if m.njoints > 1 else np.zeros(3)
        self.reach_m = float(sum(np.linalg.norm(p) for p in jp[1:]) + np.linalg.norm(tip.placement.translation))

    def _check_static(self, objs: Any) -> None:  # objs: pinocchio GeometryModel.geometryObjects
        """Fixed robot geometry (on the universe) against the board (eye-to-hand: the camera
        body): a config error, not a view."""
        req, res = coal.CollisionRequest(), coal.CollisionResult()
        b = self.env["board"]
        oMb = _tf(self.gmodel.geometryObjects[b].placement)
        for g in self.robot_geoms:
            if objs[g].parentJoint != 0:
                continue
            res.clear()
            if coal.collide(objs[g].geometry, _tf(objs[g].placement), objs[b].geometry, oMb, req, res):
                if self.eye_to_hand:
                    raise CalibrationError(
                        f"the camera (pose {np.round(self.T_base_camera[:3, 3], 3).tolist()} m in the base frame) "
                        f"intersects the robot's fixed geometry {objs[g].name!r}: check the camera pose"
                    )
                raise CalibrationError(
                    f"the board (pose {np.round(self.T_base_board[:3, 3], 3).tolist()} m in the base frame) "
                    f"intersects the robot's fixed geometry {objs[g].name!r}: check the board pose"
                )

    def reachable(self, T_base_camera: ArrayLike) -> bool:
        """False when the flange for this tool pose (the camera's; eye-to-hand the board's) is
        certainly beyond the arm's reach."""
        p = (np.asarray(T_base_camera, dtype=np.float64) @ self.T_camera_flange)[:3, 3]
        return bool(np.linalg.norm(p - self.reach_origin) <= self.reach_m + 1e-6)

    # ---- collision model

    def _set_pairs(self, pairs: list[tuple[int, int, str]], margin: float) -> None:
        gm = self.gmodel
        gm.removeAllCollisionPairs()
        for a, b, _ in pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        self.pairs = pairs
        self.pair_reason = [r for _, _, r in pairs]
        self.gdata = pin.GeometryData(gm)
        self.margin = margin
        for req in self.gdata.collisionRequests:
            req.security_margin = margin
            req.enable_contact = False

    def _drop_always_colliding(self, n_samples: int = 100) -> None:
        """Remove self/camera pairs that collide in >= 95 % of random configurations: crude
        primitives that overlap by design (MoveIt's "always in collision" rule)."""
        rng = np.random.default_rng(12345)
        lo = np.maximum(self.chain.lower, -np.pi)
        hi = np.minimum(self.chain.upper, np.pi)
        hits = np.zeros(len(self.pairs))
        m, d = self.chain.model, self.chain.data
        for _ in range(n_samples):
            q = rng.uniform(lo, hi)
            self.chain.fk_frames(q)
            pin.updateGeometryPlacements(m, d, self.gmodel, self.gdata)
            pin.computeCollisions(self.gmodel, self.gdata, False)
            hits += [r.isCollision() for r in self.gdata.collisionResults]
        droppable = ("collision_self", self._tool_reason)
        keep = [p for p, h in zip(self.pairs, hits, strict=True) if not (p[2] in droppable and h >= 0.95 * n_samples)]
        self.dropped_pairs = [
            (self.gmodel.geometryObjects[a].name, self.gmodel.geometryObjects[b].name)
            for (a, b, r), h in zip(self.pairs, hits, strict=True)
            if r in droppable and h >= 0.95 * n_samples
        ]
        self._set_pairs(keep, self.margin)

    def collision(self, q: ArrayLike) -> str | None:
        """The reason of the first colliding pair at q (n,) rad, or None when everything is clear."""
        m, d = self.chain.model, self.chain.data
        self.chain.fk_frames(q)
        pin.updateGeometryPlacements(m, d, self.gmodel, self.gdata)
        if not pin.computeCollisions(self.gmodel, self.gdata, True):
            return None
        # Results after the first hit are stale; the first hit is the first True in pair order.
        for k, r in enumerate(self.gdata.collisionResults):
            if r.isCollision():
                return self.pair_reason[k]
        return "collision_self"

    def colliding_pairs(self, q: ArrayLike) -> list[tuple[str, str]]:
        """Names of every colliding pair at q (diagnostics)."""
        m, d = self.chain.model, self.chain.data
        self.chain.fk_frames(q)
        pin.updateGeometryPlacements(m, d, self.gmodel, self.gdata)
        pin.computeCollisions(self.gmodel, self.gdata, False)
        objs = self.gmodel.geometryObjects
        return [
            (objs[a].name, objs[b].name)
            for (a, b, _), r in zip(self.pairs, self.gdata.collisionResults, strict=True)
            if r.isCollision()
        ]

    # ---- camera checks

    def _camera_and_board(self, T_tool: ArrayLike) -> tuple[F64, F64]:
        """(T_base_camera, T_base_board) when the flange's load is at T_tool (4, 4) in the base."""
        T = np.asarray(T_tool, dtype=np.float64)
        return (self.T_base_camera, T) if self.eye_to_hand else (T, self.T_base_board)

    def view_pose(self, rng: np.random.Generator, target: F64, direction: F64, standoff_m: float,
                  roll_rad: float) -> F64:
        """The tool pose (4, 4) in the base frame of a view aimed at target (3,) m of the board
        along direction (3,) (board frame) from standoff_m, rolled by roll_rad: the camera's
        (``aim_camera``) or, eye-to-hand, the board's that puts the fixed camera there, with the
        target off the optical axis and the standoff varied (drawn from rng; module docstring)."""
        if not self.eye_to_hand:
            return aim_camera(self.T_base_board, target, direction, standoff_m, roll_rad)
        scale = rng.uniform(0.8, 1.2)
        T_board_camera = aim_camera(np.eye(4), target, direction, standoff_m * scale, roll_rad)
        # Turn the camera about its own x and y so the target lands off the image centre.
        half = np.arctan2(0.25 * np.array([self.camera.height, self.camera.width]),
                          np.array([self.camera.K[1, 1], self.camera.K[0, 0]]))
        tilt = rng.uniform(-half, half)
        T_board_camera = T_board_camera @ se3.make_T(se3.rotvec_to_R([tilt[0], tilt[1], 0.0]), np.zeros(3))
        return self.T_base_camera @ se3.inv(T_board_camera)

    def visible(self, T_base_camera: ArrayLike, margin_px: float) -> NDArray[np.bool_]:
        """(N,) corners seen with margin_px with the flange's load at T_base_camera (4, 4): the
        camera pose (eye-in-hand) or the board pose (eye-to-hand)."""
        cam, brd = self._camera_and_board(T_base_camera)
        T_camera_board = se3.inv(cam) @ brd
        return corners_in_image(self.camera, T_camera_board, self.corners, margin_px)

    def line_of_sight_clear(self, q: ArrayLike, T_base_camera: ArrayLike, visible: NDArray[np.bool_], near_m: float = 0.02) -> bool:
        """True when no robot link enters the pyramid from the camera (starting near_m ahead of
        the lens) to the convex hull of the visible corners, at q (n,) rad; T_base_camera: the
        flange's load pose (eye-to-hand: the board's, as ``visible``)."""
        P = self.corners[visible]
        if len(P) < 3:
            return True
        hull = cv2.convexHull(P[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
        Pb = np.c_[hull, np.zeros(len(hull))]
        T, T_bb = self._camera_and_board(T_base_camera)
        oMb = self.chain.oMbase.homogeneous
        far = (Pb @ T_bb[:3, :3].T + T_bb[:3, 3]) @ oMb[:3, :3].T + oMb[:3, 3]
        c = oMb[:3, :3] @ T[:3, 3] + oMb[:3, 3]
        rays = far - c
        dist = np.linalg.norm(rays, axis=1, keepdims=True)
        u = rays / dist
        near = c + near_m * u
        far = far - 1e-3 * u  # stop just short of the board surface
        pts = coal.StdVec_Vec3s()
        pts.extend([p for p in np.vstack([near, far])])
        frustum = coal.Convex.convexHull(pts, False, "")
        identity = coal.Transform3s()
        m, d = self.chain.model, self.chain.data
        self.chain.fk_frames(q)
        pin.updateGeometryPlacements(m, d, self.gmodel, self.gdata)
        req = coal.CollisionRequest()
        res = coal.CollisionResult()
        objs = self.gmodel.geometryObjects
        for g in self.robot_geoms:
            res.clear()
            if coal.collide(frustum, identity, objs[g].geometry, _tf(self.gdata.oMg[g]), req, res):
                return False
        return True

    # ---- travel

    def move_time(self, qa: ArrayLike, qb: ArrayLike) -> float:
        """Synchronised joint move time, s, at the velocity limits (ignores acceleration)."""
        return float(np.max(np.abs(np.asarray(qb) - np.asarray(qa)) / self.vmax))

    def tour_time(self, qs: Sequence[ArrayLike], q_start: ArrayLike | None = None) -> float:
        Q = [np.asarray(q) for q in qs]
        t = 0.0 if q_start is None or not Q else self.move_time(q_start, Q[0])
        return t + sum(self.move_time(a, b) for a, b in itertools.pairwise(Q))

    # ---- workspace box (what station.safety's guard checks)

    def box_points(self, q: ArrayLike) -> tuple[F64, F64]:
        """(flange origin, tool origin) (3,) m in the base frame at q (n,) rad: the two points the
        safety guard keeps in the workspace box (the tool: the camera; eye-to-hand the board)."""
        T = self.chain.fk(q)
        return T[:3, :3] @ self.T_camera_flange[:3, 3] + T[:3, 3], T[:3, 3].copy()

    def _point_fault(self, points: Sequence[F64], box: WorkspaceBox, where: str) -> str | None:
        for name, p in zip(("flange", "board" if self.eye_to_hand else "camera"), points, strict=True):
            if not box.contains(p):
                return (f"{where}the {name} would be at {np.round(p, 3).tolist()} m, {box.outside_by(p) * 1000:.0f} mm "
                        f"outside the workspace box {np.round(box.min_m, 3).tolist()}..{np.round(box.max_m, 3).tolist()} m")
        return None

    def pose_fault(self, T_tool: ArrayLike, box: WorkspaceBox) -> str | None:
        """Why the flange's load at T_tool (4, 4, base frame) puts the flange or the tool origin
        outside box, or None (no IK needed: the flange follows from the tool pose)."""
        T = np.asarray(T_tool, dtype=np.float64)
        return self._point_fault(((T @ self.T_camera_flange)[:3, 3], T[:3, 3]), box, "")

    def segment_fault(self, qa: ArrayLike, qb: ArrayLike, box: WorkspaceBox, step_rad: float = PATH_STEP_RAD) -> str | None:
        """Why the joint-space straight move qa -> qb ((n,) rad) leaves box, or None when every point
        the safety guard checks on it (``calib.workspace.path_fractions``, either direction) is
        inside. When the travel is within 1 % of a sample-count boundary both counts are checked:
        the guard starts from the joints it reads, which differ from the plan's by a hair."""
        a, b = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
        fr = [np.zeros(1), path_fractions(a, b, step_rad)]
        ratio = float(np.max(np.abs(b - a))) / step_rad if a.size else 0.0
        if abs(ratio - round(ratio)) < 0.01 * max(ratio, 1.0):
            fr += [path_fractions(a, b, step_rad * 0.99), path_fractions(a, b, step_rad * 1.01)]
        S = np.unique(np.concatenate(fr))
        if self._batch.ok:
            T = self._batch.fk(a + S[:, None] * (b - a))
            P = np.stack([T[:, :3, :3] @ self.T_camera_flange[:3, 3] + T[:, :3, 3], T[:, :3, 3]], axis=1)
        else:
            P = np.array([self.box_points(a + sv * (b - a)) for sv in S])  # (m, 2, 3): flange, tool
        lo, hi = np.asarray(box.min_m), np.asarray(box.max_m)
        out = np.nonzero(np.any((P < lo) | (P > hi), axis=(1, 2)))[0]
        if out.size == 0:
            return None
        i = int(out[0])
        return self._point_fault(list(P[i]), box, f"at {S[i] * 100:.0f}% of the path: ")

    # ---- planning

    def plan(self, options: PlanOptions = PlanOptions(), q_start: ArrayLike | None = None,
             avoid: Sequence[PlannedView] = ()) -> Plan:
        """Plan options.n_views views; see the module docstring and PlanOptions."""
        return _plan(self, options, None if q_start is None else np.asarray(q_start, dtype=np.float64), avoid=avoid)


def plan_views(
    urdf_text: str,
    base_frame: str,
    flange_frame: str,
    T_base_board: ArrayLike,
    T_flange_camera: ArrayLike,
    camera: CameraModel,
    board: BoardSpec,
    options: PlanOptions = PlanOptions(),
    *,
    q_start: ArrayLike | None = None,
    joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
    mount: str = "eye-in-hand",
    avoid: Sequence[PlannedView] = (),
) -> Plan:
    """Plan the acquisition views on the NOMINAL model.

    urdf_text: nominal URDF (collision primitives used for the checks); base_frame, flange_frame:
    frame names; T_base_board (4, 4): rough board pose in the base frame; T_flange_camera (4, 4):
    rough camera mount; camera, board: intrinsics and board. q_start (n,) rad: where the robot is
    (the tour starts there and the first IK is seeded from it); None: the middle of the limits.
    joint_limits: (lower (n,), upper (n,)) rad narrower than the URDF's, e.g. what a driver can
    reach this session (a KUKA RSI correction envelope); intersected with the URDF limits.
    mount: "eye-to-hand" for a fixed camera and the board on the flange; T_base_board and
    T_flange_camera are then the rough T_base_camera and T_flange_board (``PlanningScene``).
    avoid: views the new ones must not overlap (same rule as between the new ones), e.g. the
    views an acquisition already recorded when it plans replacements for skipped ones.
    Returns a Plan (fewer views than asked when not enough are feasible: see plan.message).
    """
    scene = PlanningScene(
        urdf_text, base_frame, flange_frame, T_base_board, T_flange_camera, camera, board,
        table_z_m=options.table_z_m, camera_body_m=options.camera_body_m,
        collision_margin_m=options.collision_margin_m, mount=mount,
    )
    if joint_limits is not None:
        lo = np.maximum(scene.chain.lower, np.asarray(joint_limits[0], dtype=np.float64))
        hi = np.minimum(scene.chain.upper, np.asarray(joint_limits[1], dtype=np.float64))
        if lo.shape != scene.chain.lower.shape or np.any(lo > hi):
            raise CalibrationError(f"joint_limits {joint_limits!r} leave no range for some joint within the URDF limits")
        scene.chain.lower, scene.chain.upper = lo, hi
    return scene.plan(options, q_start, avoid)


# --------------------------------------------------------------------------------------------
# Sampling, checking, ordering
# --------------------------------------------------------------------------------------------


class _Sampler:
    """Random candidate views, each checked (module docstring) and accepted or counted under the
    reason it failed: ``next()`` returns the next accepted view, or None when the candidate budget
    (or the time budget) is spent. Accepted views never overlap one another."""

    def __init__(self, scene: PlanningScene, o: PlanOptions, q_start: F64 | None,
                 avoid: Sequence[PlannedView] = ()) -> None:
        self.scene, self.o = scene, o
        self.avoid = list(avoid)  # views already taken elsewhere: new ones must not overlap them either
        self.rng = np.random.default_rng(o.seed)
        chain = scene.chain
        corners = scene.corners
        self.need = max(int(o.min_corners), int(np.ceil(o.min_visible_fraction * len(corners))))
        lo_xy, hi_xy = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
        if scene.board.is_chessboard:
            # A plain chessboard is detected only whole: every corner in view, so aim near its centre.
            self.need = len(corners)
            mid, span = 0.5 * (lo_xy + hi_xy), 0.25 * (hi_xy - lo_xy)
            lo_xy, hi_xy = mid - span / 2, mid + span / 2
        self.lo_xy, self.hi_xy = lo_xy, hi_xy
        self.cos_sep = np.cos(np.deg2rad(o.min_separation_deg))
        self.rejected = {r: 0 for r in REASONS}
        self.accepted: list[PlannedView] = []
        self.q_prev = chain.clamp(0.5 * (chain.lower + chain.upper)) if q_start is None else q_start
        self.n_cand = 0
        self.budget = o.candidates()
        self.box = None if o.workspace is None else o.workspace.shrunk(o.workspace_clearance_m)
        self.valid = _validity(scene, o)
        self.t_end = None if o.time_budget_s is None else time.perf_counter() + o.time_budget_s
        self.timed_out = False

    def next(self) -> PlannedView | None:
        o, scene, rng, chain, rejected = self.o, self.scene, self.rng, self.scene.chain, self.rejected
        while self.n_cand < self.budget:
            if self.t_end is not None and time.perf_counter() > self.t_end:
                self.timed_out = True
                return None
            self.n_cand += 1
            target = np.r_[rng.uniform(self.lo_xy, self.hi_xy), 0.0]
            d = sample_cone(rng, o.cone_deg)
            roll = float(np.deg2rad(rng.uniform(*o.roll_range_deg)))
            T = scene.view_pose(rng, target, d, o.standoff_m, roll)
            # Cheap checks first: the camera pose alone decides visibility and overlap.
            vis = scene.visible(T, o.margin_px)
            if vis.sum() < self.need:
                rejected["too_few_corners"] += 1
                continue
            if any(float(d @ v.direction) > self.cos_sep and np.linalg.norm(target - v.target_board) < o.min_target_separation_m
                   for v in itertools.chain(self.avoid, self.accepted)):
                rejected["overlaps_accepted"] += 1
                continue
            if not scene.reachable(T):
                rejected["out_of_reach"] += 1
                continue
            if self.box is not None and scene.pose_fault(T, self.box) is not None:
                rejected["outside_workspace"] += 1
                continue
            r = solve_ik(chain, T, self.q_prev, restarts=o.ik_restarts, max_iter=o.ik_max_iter, rng=rng)
            if not r.success:
                rejected["ik_failed"] += 1
                continue
            reason = self.valid(r.q, T, vis)
            q_ok = r.q if reason is None else None
            # Another IK branch may be clear where this one collides.
            for _ in range(o.ik_branches - 1 if reason is not None else 0):
                seed = rng.uniform(np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi))
                rb = solve_ik(chain, T, seed, restarts=1, max_iter=o.ik_max_iter, rng=rng)
                if rb.success and self.valid(rb.q, T, vis) is None:
                    q_ok = rb.q
                    break
            if q_ok is None:
                assert reason is not None  # q_ok is set whenever a branch is valid
                rejected[reason] += 1
                continue
            v = PlannedView(q_ok, T, target, d, roll, int(vis.sum()))
            self.accepted.append(v)
            self.q_prev = q_ok
            return v
        return None


def _plan(scene: PlanningScene, o: PlanOptions, q_start: F64 | None, *, tour: bool = True,
          avoid: Sequence[PlannedView] = ()) -> Plan:
    """The views of ``o`` (module docstring). tour: order them and, with ``o.workspace``, make every
    move of the tour stay inside the box, dropping views and sampling replacements as needed;
    False: the feasible views as found (a pool to choose from). avoid: views the new ones must not
    overlap (e.g. those already recorded, when topping an acquisition up)."""
    sampler = _Sampler(scene, o, q_start, avoid)
    accepted: list[PlannedView] = []
    while len(accepted) < o.n_views:
        v = sampler.next()
        if v is None:
            break
        accepted.append(v)
    unordered = scene.tour_time([v.q for v in accepted], q_start)
    views = accepted
    dropped: list[dict[str, Any]] = []
    resolved = 0
    if tour:
        if o.order and len(accepted) > 1:
            views = _order_and_reseed(scene, accepted, q_start, o, sampler.valid)
        if o.workspace is not None:
            views, dropped, resolved = _safe_tour(scene, views, q_start, o, iter(sampler.next, None), o.n_views,
                                                  sampler.rejected)
    tour_s = scene.tour_time([v.q for v in views], q_start)
    k = len(views)
    rejected, n_cand = sampler.rejected, sampler.n_cand
    msg = f"planned {k} of {o.n_views} views from {n_cand} candidates"
    if k < o.n_views:
        why = sorted(((c, r) for r, c in rejected.items() if c), reverse=True)
        parts = [f"{r} {c}" for c, r in why]
        hint = f" (most common: {why[0][1]}: {_hint(why[0][1], scene, o)})" if why else ""
        msg += f"; only {k} feasible, rejected: " + ", ".join(parts) + hint
        if sampler.timed_out:
            msg += f"; stopped by time_budget_s={o.time_budget_s}"
    msg += _tour_note(dropped, resolved)
    return Plan(tuple(views), o.n_views, {r: c for r, c in rejected.items() if c}, msg, q_start,
                tour_s, unordered, n_cand, o, dropped=tuple(dropped), resolved=resolved)


def _tour_note(dropped: Sequence[Mapping[str, Any]], resolved: int) -> str:
    """The message's words on what keeping the moves inside the workspace box took ("" if nothing)."""
    parts = []
    if resolved:
        parts.append(f"{resolved} view(s) solved again on a neighbouring IK branch")
    if dropped:
        parts.append(f"{len(dropped)} view(s) dropped (first: {dropped[0]['reason']})")
    return ("; to keep every move inside the workspace box: " + ", ".join(parts)) if parts else ""


# Penalty (s) of an unsafe move in the ordering cost: larger than any tour, so the 2-opt never
# trades a safe move for an unsafe one.
_UNSAFE_COST = 1e6


def _safe_tour(  # noqa: C901 -- repair, refill and reorder share the memoised move checks
    scene: PlanningScene,
    views: list[PlannedView],
    q_start: F64 | None,
    o: PlanOptions,
    spares: Iterator[PlannedView],
    target: int,
    rejected: dict[str, int],
) -> tuple[list[PlannedView], list[dict[str, Any]], int]:
    """Views in an order whose every move (q_start -> first, then view to view) stays inside
    o.workspace (``PlanningScene.segment_fault``). An unsafe move is repaired by, in turn:
    reordering (greedy + 2-opt on move times with unsafe moves penalised), solving the view's IK
    again seeded from its predecessor or the nearest views (another branch of the same pose),
    and dropping the view. Then spares (views checked like any other) are inserted where both
    their moves are safe, cheapest first, until target views. Returns (views, dropped (records
    with the reason), number of views solved again); rejected["path_outside_workspace"] counts
    the views dropped and the spares that fit nowhere."""
    assert o.workspace is not None
    box = o.workspace.shrunk(o.workspace_clearance_m)
    valid = _validity(scene, o)
    memo: dict[tuple[bytes, bytes], str | None] = {}

    def seg(a: F64, b: F64) -> str | None:
        ka, kb = a.tobytes(), b.tobytes()
        key = (ka, kb) if ka <= kb else (kb, ka)  # the check is symmetric (both ends included)
        if key not in memo:
            memo[key] = scene.segment_fault(a, b, box, o.path_step_rad)
        return memo[key]

    def nodes(path: Sequence[PlannedView]) -> list[F64]:
        return ([] if q_start is None else [q_start]) + [v.q for v in path]

    def unsafe(path: Sequence[PlannedView]) -> list[int]:
        """Indices k of the views whose incoming move is unsafe."""
        qs = nodes(path)
        off = 0 if q_start is None else 1
        return [i + 1 - off for i in range(len(qs) - 1) if seg(qs[i], qs[i + 1]) is not None]

    def reorder(path: list[PlannedView]) -> list[PlannedView]:
        n = len(path)
        if n < 2:
            return path
        Q = np.array([v.q for v in path])
        cost = np.max(np.abs(Q[:, None, :] - Q[None, :, :]) / scene.vmax, axis=2)
        for i, j in itertools.combinations(range(n), 2):
            if seg(Q[i], Q[j]) is not None:
                cost[i, j] = cost[j, i] = cost[i, j] + _UNSAFE_COST
        start = None
        if q_start is not None:
            start = np.max(np.abs(Q - q_start) / scene.vmax, axis=1)
            start += np.array([_UNSAFE_COST if seg(q_start, q) is not None else 0.0 for q in Q])
        return [path[i] for i in order_tour(cost, start)]

    def resolve(v: PlannedView, seeds: Sequence[F64], ok: Callable[[PlannedView], bool]) -> PlannedView | None:
        """v's pose on the IK branch nearest to each seed in turn: the first that passes the view's
        checks (collisions, line of sight) and ok."""
        vis = scene.visible(v.T_base_camera, o.margin_px)
        seen = [v.q]
        for q0 in seeds:
            r = solve_ik(scene.chain, v.T_base_camera, q0, restarts=0, max_iter=o.ik_max_iter)
            if not r.success or any(np.allclose(r.q, x, atol=1e-6) for x in seen):
                continue
            seen.append(r.q)
            if valid(r.q, v.T_base_camera, vis) is None:
                alt = PlannedView(r.q, v.T_base_camera, v.target_board, v.direction, v.roll_rad, v.n_corners)
                if ok(alt):
                    return alt
        return None

    def nearest(q: F64, among: Sequence[F64], k: int = 4) -> list[F64]:
        return sorted(among, key=lambda x: scene.move_time(q, x))[:k]

    path = list(views)
    dropped: list[dict[str, Any]] = []
    resolved = 0
    # Each step lowers (unsafe moves, -index of the first unsafe move, views) lexicographically:
    # a reorder removes unsafe moves, a re-solved view makes its incoming move safe (its outgoing
    # one may turn unsafe: the repair moves on along the tour), a drop removes a view. So it ends.
    fresh = True  # a reorder is worth trying (at first and after a drop; it checks every pair)
    while True:
        bad = unsafe(path)
        if not bad:
            break
        if fresh:  # safety first: an unsafe move is reordered away even when options.order is False
            fresh = False
            cand = reorder(path)
            if len(unsafe(cand)) < len(bad):
                path = cand
                continue
        k = bad[0]
        v = path[k]
        prev = q_start if k == 0 else path[k - 1].q
        assert prev is not None  # k == 0 is unsafe only from q_start

        def reached(alt: PlannedView, prev: F64 = prev) -> bool:
            return seg(prev, alt.q) is None

        # Seeds near the predecessor first: a branch of this pose the arm can move to from there.
        others = [u.q for u in path if u is not v] + ([] if q_start is None else [q_start])
        alt = resolve(v, [prev, *nearest(prev, [x for x in others if x is not prev])], reached)
        if alt is not None:
            path[k] = alt
            resolved += 1
            continue
        why = seg(prev, v.q)
        dropped.append({"q": [float(x) for x in v.q], "target_board": [float(x) for x in v.target_board],
                        "direction": [float(x) for x in v.direction],
                        "reason": f"the move to it leaves the workspace box: {why}"})
        rejected["path_outside_workspace"] = rejected.get("path_outside_workspace", 0) + 1
        del path[k]
        fresh = True

    def insert(v: PlannedView) -> bool:
        qs = nodes(path)
        off = 0 if q_start is None else 1
        opts: list[tuple[float, int]] = []
        for pos in range(len(path) + 1):  # v goes before path[pos]
            i = pos + off  # its successor in qs
            a = qs[i - 1] if i - 1 >= 0 else None
            b = qs[i] if i < len(qs) else None
            d = ((0.0 if a is None else scene.move_time(a, v.q)) + (0.0 if b is None else scene.move_time(v.q, b))
                 - (scene.move_time(a, b) if a is not None and b is not None else 0.0))
            opts.append((d, pos))
        for _, pos in sorted(opts):
            i = pos + off
            a = qs[i - 1] if i - 1 >= 0 else None
            b = qs[i] if i < len(qs) else None
            if (a is None or seg(a, v.q) is None) and (b is None or seg(v.q, b) is None):
                path.insert(pos, v)
                return True
        return False

    while len(path) < target:
        sp = next(spares, None)
        if sp is None:
            break
        if insert(sp):
            continue
        if resolve(sp, nearest(sp.q, nodes(path)), insert) is not None:
            resolved += 1
            continue
        rejected["path_outside_workspace"] = rejected.get("path_outside_workspace", 0) + 1
    if o.order and len(path) > 1 and (dropped or resolved or len(path) > len(views)):
        cand = reorder(path)
        if not unsafe(cand) and scene.tour_time([v.q for v in cand], q_start) < scene.tour_time([v.q for v in path], q_start):
            path = cand
    assert not unsafe(path)
    return path, dropped, resolved


def _hint(reason: str, scene: PlanningScene, o: PlanOptions) -> str:
    """What to change for the most common rejection. Too few corners is told apart: a board larger
    than the image at the standoff (a size in the wrong unit, or too close) is not helped by
    lowering min_corners."""
    if reason == "too_few_corners":
        cam = scene.camera
        fov = sorted((o.standoff_m * cam.width / cam.K[0, 0], o.standoff_m * cam.height / cam.K[1, 1]))
        ext = sorted(np.ptp(scene.corners[:, :2], axis=0).tolist())
        if ext[0] > fov[0] or ext[1] > fov[1]:
            return (f"the board ({ext[1]:.3g} x {ext[0]:.3g} m) is larger than the image at standoff_m = "
                    f"{o.standoff_m:g} m (about {fov[1]:.3g} x {fov[0]:.3g} m there): check the board's size "
                    "(square size in metres), or raise standoff_m")
    return _HINTS[reason]


def order_tour(cost: F64, start_cost: F64 | None = None) -> list[int]:
    """Open-path order of n nodes with small total cost: greedy nearest neighbour then 2-opt.

    cost: (n, n) symmetric move costs; start_cost: (n,) cost from the start configuration to
    each node (None: the path may start anywhere). Returns a permutation of range(n).
    """
    n = cost.shape[0]
    if n <= 1:
        return list(range(n))
    s = np.zeros(n) if start_cost is None else np.asarray(start_cost, dtype=np.float64)

    def greedy(first: int) -> list[int]:
        path, left = [first], set(range(n)) - {first}
        while left:
            last = path[-1]
            nxt = min(left, key=lambda j: cost[last, j])
            path.append(nxt)
            left.remove(nxt)
        return path

    def length(p: list[int]) -> float:
        return float(s[p[0]] + sum(cost[a, b] for a, b in itertools.pairwise(p)))

    firsts = [int(np.argmin(s))] if start_cost is not None else range(n)
    path = min((greedy(f) for f in firsts), key=length)
    # 2-opt on the open path: reverse path[i..j]; node -1 is the start (cost s), past-the-end costs 0.
    improved = True
    while improved:
        improved = False
        for i in range(n - 1):
            a_cost = s[path[i]] if i == 0 else cost[path[i - 1], path[i]]
            for j in range(i + 1, n):
                b_cost = 0.0 if j == n - 1 else cost[path[j], path[j + 1]]
                new_a = s[path[j]] if i == 0 else cost[path[i - 1], path[j]]
                new_b = 0.0 if j == n - 1 else cost[path[i], path[j + 1]]
                if new_a + new_b < a_cost + b_cost - 1e-12:
                    path[i : j + 1] = path[i : j + 1][::-1]
                    improved = True
                    a_cost = s[path[i]] if i == 0 else cost[path[i - 1], path[i]]
    return path


def _order_and_reseed(scene: PlanningScene, views: list[PlannedView], q_start: F64 | None, o: PlanOptions,
                      valid: Callable[[F64, F64, NDArray[np.bool_]], str | None]) -> list[PlannedView]:
    """Order for short travel, then re-solve each view's IK from its predecessor when that shortens
    the tour and keeps every check, then order again."""
    chain = scene.chain
    for _ in range(2):
        Q = np.array([v.q for v in views])
        # Pairwise synchronised move times: max_j |dq_j| / vmax_j.
        cost = np.max(np.abs(Q[:, None, :] - Q[None, :, :]) / scene.vmax, axis=2)
        start = None if q_start is None else np.max(np.abs(Q - q_start) / scene.vmax, axis=1)
        views = [views[i] for i in order_tour(cost, start)]
        changed = False
        for k in range(len(views)):
            prev = q_start if k == 0 else views[k - 1].q
            if prev is None:
                continue
            v = views[k]
            r = solve_ik(chain, v.T_base_camera, prev, restarts=0)
            if not r.success or np.allclose(r.q, v.q, atol=1e-9):
                continue
            nxt = views[k + 1].q if k + 1 < len(views) else None
            old = scene.move_time(prev, v.q) + (0.0 if nxt is None else scene.move_time(v.q, nxt))
            new = scene.move_time(prev, r.q) + (0.0 if nxt is None else scene.move_time(r.q, nxt))
            if new < old - 1e-9:
                vis = scene.visible(v.T_base_camera, o.margin_px)
                if valid(r.q, v.T_base_camera, vis) is None:
                    views[k] = PlannedView(r.q, v.T_base_camera, v.target_board, v.direction, v.roll_rad, v.n_corners)
                    changed = True
        if not changed:
            break
    return views


# --------------------------------------------------------------------------------------------
# Optimal measurement configurations (calib.design on a feasible pool)
# --------------------------------------------------------------------------------------------


def _validity(scene: PlanningScene, o: PlanOptions) -> Callable[[F64, F64, NDArray[np.bool_]], str | None]:
    """The planner's collision and line-of-sight check as a function (q, T, visible) -> reason | None."""

    def valid(q: F64, T: F64, vis: NDArray[np.bool_]) -> str | None:
        if o.check_collisions:
            r = scene.collision(q)
            if r is not None:
                return r
        if o.check_line_of_sight and not scene.line_of_sight_clear(q, T, vis, o.los_near_m):
            return "line_of_sight"
        return None

    return valid


def plan_optimal_views(
    urdf_text: str,
    base_frame: str,
    flange_frame: str,
    T_base_board: ArrayLike,
    T_flange_camera: ArrayLike,
    camera: CameraModel,
    board: BoardSpec,
    options: PlanOptions = PlanOptions(),
    design: DesignOptions | None = None,
    *,
    pool_size: int | None = None,
    q_start: ArrayLike | None = None,
    joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
) -> Plan:
    """Plan ``options.n_views`` views chosen for the identification from a large feasible pool.

    The pool is a plan of pool_size views (default max(150, 6 n_views)) with every constraint of
    ``options`` (reach, corners, overlap, collisions, line of sight; the overlap rule holds between
    any two pool views, so every subset is non-overlapping); ``calib.design.select_views`` picks
    n_views of them by the criterion of ``design`` (a ``calib.design.DesignOptions``; default
    D-optimal) on the nominal model with the rough mounts; the chosen views are then ordered like
    any plan. ``Plan.design`` records the criterion, the index of the choice and the indices of
    random subsets of the pool of the same size (the plan's message quotes them)."""
    from dataclasses import replace

    from calib.design import DesignOptions, select_views, view_factors
    from calib.identify import select_identifiable
    from calib.model import KinematicModel

    design = DesignOptions() if design is None else design
    n = options.n_views
    P = int(pool_size) if pool_size is not None else max(150, 6 * n)
    if P < n:
        raise CalibrationError(f"pool_size {P} is smaller than the {n} views wanted")
    scene = PlanningScene(
        urdf_text, base_frame, flange_frame, T_base_board, T_flange_camera, camera, board,
        table_z_m=options.table_z_m, camera_body_m=options.camera_body_m,
        collision_margin_m=options.collision_margin_m,
    )
    if joint_limits is not None:
        lo = np.maximum(scene.chain.lower, np.asarray(joint_limits[0], dtype=np.float64))
        hi = np.minimum(scene.chain.upper, np.asarray(joint_limits[1], dtype=np.float64))
        if lo.shape != scene.chain.lower.shape or np.any(lo > hi):
            raise CalibrationError(f"joint_limits {joint_limits!r} leave no range for some joint within the URDF limits")
        scene.chain.lower, scene.chain.upper = lo, hi
    qs = None if q_start is None else np.asarray(q_start, dtype=np.float64)
    budget = options.max_candidates if options.max_candidates is not None else max(300, 40 * P)
    pool = _plan(scene, replace(options, n_views=P, order=False, max_candidates=budget), qs, tour=False)
    views = list(pool.views)
    spares: list[PlannedView] = []
    rec: dict[str, Any] = {"criterion": design.criterion, "pool": len(views), "pool_requested": P,
                           "pixel_sigma_px": design.pixel_sigma_px, "encoder_sigma_rad": design.encoder_sigma_rad}
    if len(views) > n:
        model = KinematicModel.from_urdf(urdf_text, base_frame, flange_frame)
        T0bb = se3.inv(np.asarray(T_base_board, dtype=np.float64))
        Q = np.array([v.q for v in views])
        sel = select_identifiable(model, Q, T0bb, T_flange_camera)
        F = view_factors(model, Q, T0bb, T_flange_camera, sel.kept, camera, board.corners_board(), design)
        d = select_views(F, n, design, params=sel.kept)
        chosen = {int(i) for i in d.chosen}
        spares = [v for i, v in enumerate(views) if i not in chosen]  # pool order: replacements for dropped views
        views = [views[i] for i in d.chosen]
        rec.update({"index": d.index, "random_median": d.random_median, "random_best": d.random_best,
                    "n_random": int(d.random_index.size), "parameters": len(sel.kept), "exchanges": d.exchanges,
                    "pool_indices": [int(i) for i in d.chosen], "summary": d.summary()})
        msg = (f"planned {n} views chosen {design.criterion.upper()}-optimally from a pool of {len(pool.views)} feasible "
               f"views ({pool.candidates} candidates): {d.summary()}")
    else:
        rec["summary"] = f"the pool holds only {len(views)} feasible views: all taken, nothing to choose"
        msg = pool.message + "; " + rec["summary"]
    unordered = scene.tour_time([v.q for v in views], qs)
    if options.order and len(views) > 1:
        views = _order_and_reseed(scene, views, qs, options, _validity(scene, options))
    dropped: list[dict[str, Any]] = []
    resolved = 0
    rejected = dict(pool.rejected)
    if options.workspace is not None:
        # The moves between the chosen views must stay inside the box too: a dropped view is
        # replaced by the pool's next one that fits (not chosen for the criterion: said below).
        views, dropped, resolved = _safe_tour(scene, views, qs, options, iter(spares), n, rejected)
        if dropped:
            rec["path_dropped"] = len(dropped)
            msg += f"; {len(dropped)} chosen view(s) replaced from the pool in pool order"
    msg += _tour_note(dropped, resolved)
    tour = scene.tour_time([v.q for v in views], qs)
    return Plan(tuple(views), n, {r: c for r, c in rejected.items() if c}, msg, qs, tour, unordered, pool.candidates,
                options, rec, dropped=tuple(dropped), resolved=resolved)
