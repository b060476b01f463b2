"""ONE simulated world: a true robot that differs from its URDF, a board on the table, a camera.

Every simulator (in-process sim, UR RTDE and KUKA RSI simulators) and every calibration test
builds its world with ``SimWorld.create(robot, seed)``; the same (robot, seed) gives the very same
world in any process, so a simulator and a test can agree on the truth without sharing files.

The TRUE kinematics are built here, directly on pinocchio, independently of ``calib/model.py``
(the station's calibration model), so recovering them is a meaningful test:
  - every movable joint's origin (``jointPlacements``) is perturbed by a Gaussian twist
    (~0.5 mm, ~0.5 mrad per axis), and
  - every joint has an offset (~1.5 mrad): the kinematics evaluate at ``q + offset`` where q is
    the controller's joint position.
The board lies on the table (z = table_z_m in the base frame, the robot standing on the table) in
front of the robot; the camera is mounted on the flange looking roughly along flange z. The
world also offers ROUGH board and camera poses, as an operator's config would give them.

Eye-to-hand (``mount="eye-to-hand"``): the camera stands fixed in the cell in front of the robot,
0.3 m from a point 0.35 m above the table, looking back at the robot and slightly down; the board
is screwed onto the flange, printed face outwards. Its truth is ``T_base_camera`` and
``T_flange_board`` (and their rough values); the eye-in-hand fields ``T_base_board`` and
``T_flange_camera`` are NaN there, so a simulator that uses them by mistake fails at once.

Randomness: each ingredient draws from its own stream ``default_rng([seed, k])`` so adding an
ingredient later does not change the others.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from calib import se3
from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.errors import ModelError
from calib.ik import Chain, solve_ik
from calib.planning import PlanningScene, aim_camera, corners_in_image, sample_cone

F64 = NDArray[np.float64]

ROOT = Path(__file__).resolve().parents[1]
ROBOTS_DIR = ROOT / "fixtures" / "robots"
BOARDS_DIR = ROOT / "fixtures" / "boards"

# (base frame, flange frame) per fixture robot; the flange frame has z out of the flange.
ROBOT_FRAMES: dict[str, tuple[str, str]] = {
    "ur5e": ("base_link", "tool0"),
    "kr6_r900": ("base_link", "tool0"),
    "iiwa7": ("iiwa_link_0", "iiwa_link_ee"),
}
# Horizontal distance (m) from the base axis to the board centre: comfortably inside the reach
# with the camera 0.2 m above the board.
BOARD_DISTANCE_M: dict[str, float] = {"ur5e": 0.45, "kr6_r900": 0.50, "iiwa7": 0.50}

# Independent random streams (see module docstring).
_S_JOINTS, _S_OFFSETS, _S_BOARD, _S_MOUNT, _S_ROUGH_BOARD, _S_ROUGH_MOUNT, _S_HOME = range(1, 8)
_S_DRIFT, _S_BOARD_MOVE = 8, 9  # drift directions (with_drift, with_board_moved)
_S_E2H_CAMERA, _S_E2H_BOARD, _S_E2H_ROUGH_CAMERA, _S_E2H_ROUGH_BOARD = range(10, 14)
EYE_IN_HAND, EYE_TO_HAND = "eye-in-hand", "eye-to-hand"
MOUNTS = (EYE_IN_HAND, EYE_TO_HAND)
# Eye-to-hand: the fixed camera's distance to the point it looks at, and that point's height.
E2H_CAMERA_DISTANCE_M = 0.3
E2H_FOCUS_HEIGHT_M = 0.35


def default_camera() -> CameraModel:
    """1920x1080, 60 deg horizontal field of view, small realistic distortion, off-centre point."""
    base = CameraModel.ideal(1920, 1080, 60.0)
    K = base.K.copy()
    K[0, 2] += 6.5
    K[1, 2] -= 4.0
    K[1, 1] *= 1.0004  # slightly non-square pixels, as a calibrated camera reports
    return CameraModel(1920, 1080, K, np.array([-0.062, 0.081, 0.0004, -0.0003, -0.021]))


def default_board() -> BoardSpec:
    """The fixture board (fixtures/boards/charuco_a4.json) when present, else 11x8 x 20 mm 5X5_100."""
    path = BOARDS_DIR / "charuco_a4.json"
    if path.exists():
        d = json.loads(path.read_text())
        return BoardSpec(tuple(d["squares"]), float(d["square_m"]), float(d["marker_m"]),
                         str(d["dictionary"]), bool(d.get("legacy", False)))
    return BoardSpec((11, 8), 0.020, 0.015, "DICT_5X5_100")


def _rot(axis: str, a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
    raise ValueError(axis)


def _jitter(T: F64, rng: np.random.Generator, sigma_m: float, sigma_rad: float) -> F64:
    """T @ exp(xi), xi ~ N(0, diag(sigma_m^2 I3, sigma_rad^2 I3))."""
    xi = np.concatenate([rng.normal(0.0, sigma_m, 3), rng.normal(0.0, sigma_rad, 3)])
    return T @ se3.exp6(xi)


@dataclass(frozen=True)
class WorldTruth:
    """What the station has to recover (and what it is told roughly). Arrays in SI units.

    joint_origin_twists: (n, 6) (v m, w rad) with T_true = T_nominal @ exp6(twist) for each movable
    joint's origin; joint_offsets_rad: (n,), kinematics at q + offset; T_base_board, T_flange_camera:
    (4, 4) true poses; *_rough: what the operator's config says. Eye-to-hand: T_base_camera and
    T_flange_board (and *_rough) instead (the eye-in-hand ones are NaN).
    """

    robot: str
    seed: int
    base_frame: str
    flange_frame: str
    joint_names: tuple[str, ...]
    joint_origin_twists: F64
    joint_offsets_rad: F64
    T_base_board: F64
    T_flange_camera: F64
    T_base_board_rough: F64
    T_flange_camera_rough: F64
    table_z_m: float
    mount: str = EYE_IN_HAND
    T_base_camera: F64 | None = None
    T_flange_board: F64 | None = None
    T_base_camera_rough: F64 | None = None
    T_flange_board_rough: F64 | None = None


@dataclass(frozen=True, eq=False)
class SimWorld:
    """The simulated world; build it with ``SimWorld.create``. Thread-safe (one lock for the FK)."""

    robot: str
    seed: int
    urdf_path: Path
    urdf_text: str
    base_frame: str
    flange_frame: str
    joint_names: tuple[str, ...]
    camera: CameraModel
    board: BoardSpec
    table_z_m: float
    encoder_noise_rad: float
    joint_origin_twists: F64
    joint_offsets_rad: F64
    T_base_board: F64
    T_flange_camera: F64
    T_base_board_rough: F64
    T_flange_camera_rough: F64
    lower: F64
    upper: F64
    velocity_limit: F64
    q_home: F64
    nominal_model: pin.Model = field(repr=False)
    true_model: pin.Model = field(repr=False)
    _true_flange: Chain = field(repr=False)
    _true_camera: Chain = field(repr=False)
    _nominal_flange: Chain = field(repr=False)
    _scene: PlanningScene = field(repr=False)
    _lock: Any = field(repr=False, default_factory=threading.Lock)
    # Eye-to-hand (see the module docstring); None for eye-in-hand.
    mount: str = EYE_IN_HAND
    T_base_camera: F64 | None = None
    T_flange_board: F64 | None = None
    T_base_camera_rough: F64 | None = None
    T_flange_board_rough: F64 | None = None
    _true_board: Chain | None = field(repr=False, default=None)

    @property
    def eye_to_hand(self) -> bool:
        return self.mount == EYE_TO_HAND

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(
        cls,
        robot: str = "ur5e",
        seed: int = 0,
        *,
        camera: CameraModel | None = None,
        board: BoardSpec | None = None,
        encoder_noise_rad: float = 1e-5,
        origin_sigma_m: float = 0.5e-3,
        origin_sigma_rad: float = 0.5e-3,
        offset_sigma_rad: float = 1.5e-3,
        rough_sigma_m: float = 3e-3,
        rough_sigma_rad: float = np.deg2rad(1.0),
        table_z_m: float = 0.0,
        mount: str = EYE_IN_HAND,
    ) -> SimWorld:
        """Build the world of (robot, seed) deterministically.

        robot: a fixture name (fixtures/robots/<robot>.urdf). camera / board: default
        ``default_camera()`` / ``default_board()``. encoder_noise_rad: std of the reported joint
        positions. origin_sigma_m / origin_sigma_rad: std per axis of the joint-origin
        perturbation; offset_sigma_rad: std of the joint offsets. rough_sigma_m / rough_sigma_rad:
        std per axis of the error of the rough board pose and camera mount. table_z_m: table
        height in the base frame (the robot stands on it). mount: "eye-in-hand" or "eye-to-hand"
        (camera fixed, board on the flange; see the module docstring).
        """
        if mount not in MOUNTS:
            raise ModelError(f"unknown mount {mount!r} (choose from {', '.join(MOUNTS)})")
        urdf_path = ROBOTS_DIR / f"{robot}.urdf"
        if not urdf_path.exists():
            known = sorted(p.stem for p in ROBOTS_DIR.glob("*.urdf"))
            raise ModelError(f"no fixture robot {robot!r} ({urdf_path} missing); known: {known}")
        urdf_text = urdf_path.read_text()
        try:
            nominal = pin.buildModelFromUrdf(str(urdf_path))
        except Exception as e:
            raise ModelError(f"cannot build a pinocchio model from {urdf_path}: {e}") from e
        frames = ROBOT_FRAMES.get(robot)
        if frames is None:
            from calib.ik import default_frames

            frames = default_frames(nominal)
        base_frame, flange_frame = frames
        n = nominal.nq
        camera = default_camera() if camera is None else camera
        board = default_board() if board is None else board

        def stream(k: int) -> np.random.Generator:
            return np.random.default_rng([int(seed), k])

        # TRUE robot: perturbed joint origins and joint offsets.
        true = pin.Model(nominal)
        rj = stream(_S_JOINTS)
        twists = np.zeros((n, 6))
        for j in range(1, true.njoints):
            xi = np.concatenate([rj.normal(0.0, origin_sigma_m, 3), rj.normal(0.0, origin_sigma_rad, 3)])
            twists[j - 1] = xi
            true.jointPlacements[j] = true.jointPlacements[j] * pin.exp6(pin.Motion(xi))
        offsets = stream(_S_OFFSETS).normal(0.0, offset_sigma_rad, n)

        # Board on the table in front of the robot, printed face up (board z points down).
        rb = stream(_S_BOARD)
        dist = BOARD_DISTANCE_M.get(robot, 0.5)
        az = rb.uniform(-np.deg2rad(15), np.deg2rad(15))
        centre = np.array([dist * np.cos(az), dist * np.sin(az), table_z_m]) + np.r_[rb.normal(0, 0.02, 2), 0.0]
        yaw = az + rb.uniform(-np.deg2rad(30), np.deg2rad(30))
        w, h = board.size_m
        T_base_board = se3.make_T(_rot("z", yaw) @ _rot("x", np.pi), centre) @ se3.make_T(
            np.eye(3), [-w / 2, -h / 2, 0.0]
        )

        # Camera mount: lens a few cm off the flange axis and in front of the flange face, optical
        # axis within ~1.5 deg of flange z, image x roughly along flange x.
        rm = stream(_S_MOUNT)
        p_mount = np.array([0.0, 0.055, 0.035]) + rm.normal(0.0, 0.003, 3)
        R_mount = se3.rotvec_to_R(rm.normal(0.0, np.deg2rad(1.0), 3))
        T_flange_camera = se3.make_T(R_mount, p_mount)

        T_base_board_rough = _jitter(T_base_board, stream(_S_ROUGH_BOARD), rough_sigma_m, rough_sigma_rad)
        T_flange_camera_rough = _jitter(T_flange_camera, stream(_S_ROUGH_MOUNT), rough_sigma_m, rough_sigma_rad)

        true_flange = Chain(true, base_frame, flange_frame, q_offset=offsets)
        true_camera = true_flange.with_tool(T_flange_camera)
        nominal_flange = Chain(nominal, base_frame, flange_frame)
        if mount == EYE_TO_HAND:
            return cls._create_eye_to_hand(
                robot, seed, urdf_path, urdf_text, base_frame, flange_frame, camera, board, table_z_m,
                encoder_noise_rad, twists, offsets, nominal, true, true_flange, nominal_flange, stream,
                rough_sigma_m, rough_sigma_rad)

        # Collision model (URDF primitives, table, board, camera body) at the true board and
        # mount; evaluated on the nominal kinematics, which are within mm of the truth (the 5 mm
        # clearance covers that).
        scene = PlanningScene(urdf_text, base_frame, flange_frame, T_base_board, T_flange_camera, camera, board,
                              table_z_m=table_z_m)

        # Home: camera 0.25 m straight above the board centre (a start pose every sim shares).
        T_home = aim_camera(T_base_board, [w / 2, h / 2, 0.0], [0.0, 0.0, 1.0], 0.25)
        q_home = _home_ik(true_camera, T_home, stream(_S_HOME), scene)

        return cls(
            robot=robot,
            seed=int(seed),
            urdf_path=urdf_path,
            urdf_text=urdf_text,
            base_frame=base_frame,
            flange_frame=flange_frame,
            joint_names=true_flange.joint_names,
            camera=camera,
            board=board,
            table_z_m=float(table_z_m),
            encoder_noise_rad=float(encoder_noise_rad),
            joint_origin_twists=twists,
            joint_offsets_rad=offsets,
            T_base_board=T_base_board,
            T_flange_camera=T_flange_camera,
            T_base_board_rough=T_base_board_rough,
            T_flange_camera_rough=T_flange_camera_rough,
            lower=true_flange.lower.copy(),
            upper=true_flange.upper.copy(),
            velocity_limit=true_flange.velocity_limit.copy(),
            q_home=q_home,
            nominal_model=nominal,
            true_model=true,
            _true_flange=true_flange,
            _true_camera=true_camera,
            _nominal_flange=nominal_flange,
            _scene=scene,
        )

    @classmethod
    def _create_eye_to_hand(cls, robot: str, seed: int, urdf_path: Path, urdf_text: str, base_frame: str,
                            flange_frame: str, camera: CameraModel, board: BoardSpec, table_z_m: float,
                            encoder_noise_rad: float, twists: F64, offsets: F64, nominal: pin.Model,
                            true: pin.Model, true_flange: Chain, nominal_flange: Chain, stream: Any,
                            rough_sigma_m: float, rough_sigma_rad: float) -> SimWorld:
        """The eye-to-hand world: the same true robot, a fixed camera and the board on the flange."""
        # Camera: looking at a point in front of the robot from further out and a little above,
        # the top of the image up (camera -y along base +z).
        rc = stream(_S_E2H_CAMERA)
        dist = BOARD_DISTANCE_M.get(robot, 0.5)
        az = rc.uniform(-np.deg2rad(15), np.deg2rad(15))
        focus = np.array([dist * np.cos(az), dist * np.sin(az), table_z_m + E2H_FOCUS_HEIGHT_M])
        el = np.deg2rad(20.0) + rc.normal(0.0, np.deg2rad(2.0))
        out = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # focus -> camera
        T_base_camera = aim_camera(np.eye(4), focus, -out, E2H_CAMERA_DISTANCE_M, rc.normal(0.0, 0.02),
                                   up_base=[0.0, 0.0, 1.0])
        # Board: centred on the flange axis 12 mm out, printed face outwards (board z into the
        # flange), a random turn about the flange axis.
        rb = stream(_S_E2H_BOARD)
        w, h = board.size_m
        R = _rot("z", rb.uniform(-np.pi, np.pi)) @ _rot("x", np.pi) @ se3.rotvec_to_R(rb.normal(0.0, 0.01, 3))
        T_flange_board = se3.make_T(R, np.array([0.0, 0.0, 0.012]) + rb.normal(0.0, 0.002, 3)) @ se3.make_T(
            np.eye(3), [-w / 2, -h / 2, 0.0])
        T_base_camera_rough = _jitter(T_base_camera, stream(_S_E2H_ROUGH_CAMERA), rough_sigma_m, rough_sigma_rad)
        T_flange_board_rough = _jitter(T_flange_board, stream(_S_E2H_ROUGH_BOARD), rough_sigma_m, rough_sigma_rad)
        true_board = true_flange.with_tool(T_flange_board)
        scene = PlanningScene(urdf_text, base_frame, flange_frame, T_base_camera, T_flange_board, camera, board,
                              table_z_m=table_z_m, mount=EYE_TO_HAND)
        # Home: the board's centre on the optical axis, square to the camera or, where that needs a
        # straight (singular, self-colliding) wrist, tilted by 25 deg.
        rh = stream(_S_HOME)
        dirs = [np.array([0.0, 0.0, 1.0])] + [
            np.array([np.sin(np.deg2rad(25)) * np.cos(a), np.sin(np.deg2rad(25)) * np.sin(a), np.cos(np.deg2rad(25))])
            for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]
        q_home = None
        for d in dirs:
            T_board_camera_home = aim_camera(np.eye(4), [w / 2, h / 2, 0.0], d, E2H_CAMERA_DISTANCE_M)
            try:
                q_home = _home_ik(true_board, T_base_camera @ se3.inv(T_board_camera_home), rh, scene)
                break
            except ModelError:
                continue
        if q_home is None:
            raise ModelError(f"no IK solution for the eye-to-hand home pose of {robot!r}")
        nan = np.full((4, 4), np.nan)
        return cls(
            robot=robot, seed=int(seed), urdf_path=urdf_path, urdf_text=urdf_text, base_frame=base_frame,
            flange_frame=flange_frame, joint_names=true_flange.joint_names, camera=camera, board=board,
            table_z_m=float(table_z_m), encoder_noise_rad=float(encoder_noise_rad), joint_origin_twists=twists,
            joint_offsets_rad=offsets, T_base_board=nan, T_flange_camera=nan, T_base_board_rough=nan,
            T_flange_camera_rough=nan, lower=true_flange.lower.copy(), upper=true_flange.upper.copy(),
            velocity_limit=true_flange.velocity_limit.copy(), q_home=q_home, nominal_model=nominal,
            true_model=true, _true_flange=true_flange, _true_camera=true_board, _nominal_flange=nominal_flange,
            _scene=scene, mount=EYE_TO_HAND, T_base_camera=T_base_camera, T_flange_board=T_flange_board,
            T_base_camera_rough=T_base_camera_rough, T_flange_board_rough=T_flange_board_rough,
            _true_board=true_board,
        )

    # ------------------------------------------------------------------ kinematics

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def true_T_base_flange(self, q: ArrayLike) -> F64:
        """(4, 4) true flange pose in the base frame at the controller's true joint position q (n,) rad."""
        with self._lock:
            return self._true_flange.fk(q).copy()

    def true_T_base_camera(self, q: ArrayLike) -> F64:
        """(4, 4) true camera (optical frame) pose in the base frame at q (n,) rad (eye-to-hand:
        the fixed camera's, whatever q)."""
        if self.T_base_camera is not None:
            return self.T_base_camera.copy()
        with self._lock:
            return self._true_camera.fk(q).copy()

    def true_T_base_board(self, q: ArrayLike) -> F64:
        """(4, 4) true board pose in the base frame at q (n,) rad (eye-in-hand: the fixed board's)."""
        if self._true_board is None:
            return self.T_base_board.copy()
        with self._lock:
            return self._true_board.fk(q).copy()

    def true_T_board_camera(self, q: ArrayLike) -> F64:
        """(4, 4) true camera pose in the board frame at q (n,) rad."""
        return se3.inv(self.true_T_base_board(q)) @ self.true_T_base_camera(q)

    def nominal_T_base_flange(self, q: ArrayLike) -> F64:
        """(4, 4) flange pose the controller itself computes from q (its nominal model, no offsets)."""
        with self._lock:
            return self._nominal_flange.fk(q).copy()

    def encoder_reading(self, q: ArrayLike, rng: np.random.Generator) -> F64:
        """What the controller reports for the true joint position q: q + N(0, encoder_noise_rad)."""
        q = np.asarray(q, dtype=np.float64)
        return q + rng.normal(0.0, self.encoder_noise_rad, q.shape)

    def within_limits(self, q: ArrayLike) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def collision(self, q: ArrayLike) -> str | None:
        """What the arm hits at q (n,) rad ("collision_self", "collision_table", "collision_board",
        "collision_camera"), or None; URDF primitives + table, board and camera body with 5 mm of
        clearance (the nominal geometry, within mm of the truth). For simulators that want to
        protective-stop on a collision."""
        with self._lock:
            return self._scene.collision(q)

    # ------------------------------------------------------------------ camera

    def visible_corners(self, q: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """(N,) mask of the board's ChArUco corners the true camera sees at q inside the image."""
        T_camera_board = se3.inv(self.true_T_board_camera(q))
        return corners_in_image(self.camera, T_camera_board, self.board.corners_board(), margin_px)

    def render(
        self,
        q: ArrayLike,
        rng: np.random.Generator,
        *,
        blur_sigma_px: float = 0.7,
        noise_std: float = 2.0,
    ) -> NDArray[np.uint8]:
        """(H, W) uint8 image the camera takes at the true joint position q (blur and noise on)."""
        from mocks.render import render_board  # imported late: rendering pulls the texture caches

        T_camera_board = se3.inv(self.true_T_board_camera(q))
        return render_board(
            self.camera, self.board, T_camera_board, blur_sigma_px=blur_sigma_px, noise_std=noise_std, rng=rng
        )

    # ------------------------------------------------------------------ views

    def views(
        self,
        n: int,
        rng: np.random.Generator,
        standoff_m: float = 0.2,
        cone_deg: float = 40.0,
        *,
        roll_range_deg: tuple[float, float] = (-90.0, 90.0),
        min_corners: int = 20,
        margin_px: float = 20.0,
        table_clearance_m: float = 0.03,
        collision_free: bool = True,
        max_tries: int | None = None,
    ) -> F64:
        """(n, n_joints) TRUE joint configurations (rad) whose camera aims at random board points.

        Each view: a random target on the board's corner area, a direction within cone_deg
        (half-angle) of the board normal, a roll in roll_range_deg about the optical axis, the
        camera standoff_m from the target; IK on the TRUE model within the joint limits, at least
        min_corners corners inside the image with margin_px, every joint origin and the camera at
        least table_clearance_m above the table and, with collision_free, no self/table/board
        collision of the URDF primitives and camera body (5 mm clearance) and no link between the
        camera and the corners it sees. A simple sampler for
        tests (no overlap check, no ordering); the station plans with calib.planning.
        Raises ModelError if n views cannot be found in max_tries candidates.
        """
        corners = self.board.corners_board()
        lo_xy = corners[:, :2].min(axis=0)
        hi_xy = corners[:, :2].max(axis=0)
        if self.board.is_chessboard:  # seen only whole: every corner in view, aim near the centre
            min_corners = len(corners)
            mid, span = 0.5 * (lo_xy + hi_xy), 0.25 * (hi_xy - lo_xy)
            lo_xy, hi_xy = mid - span / 2, mid + span / 2
        out: list[F64] = []
        q_prev = self.q_home.copy()
        tries = 0
        max_tries = 30 * n + 50 if max_tries is None else max_tries
        if self.eye_to_hand:
            return self._views_eye_to_hand(n, rng, standoff_m, cone_deg, roll_range_deg, min_corners, margin_px,
                                           table_clearance_m, collision_free, max_tries, lo_xy, hi_xy)
        T_board_base = se3.inv(self.T_base_board)
        while len(out) < n and tries < max_tries:
            tries += 1
            target = np.r_[rng.uniform(lo_xy, hi_xy), 0.0]
            d = sample_cone(rng, cone_deg)
            roll = np.deg2rad(rng.uniform(*roll_range_deg))
            T_bc = aim_camera(self.T_base_board, target, d, standoff_m, roll)
            if corners_in_image(self.camera, se3.inv(T_board_base @ T_bc), corners, margin_px).sum() < min_corners:
                continue
            with self._lock:
                r = solve_ik(self._true_camera, T_bc, q_prev, tol_pos=1e-9, tol_rot=1e-9, max_iter=80,
                             restarts=6, rng=rng)
                if not r.success:
                    continue
                self._true_camera.fk_frames(r.q)
                z_joints = np.array([(self._true_camera.baseMo * M).translation[2]
                                     for M in self._true_camera.data.oMi[1:]])
            if np.min(z_joints) < self.table_z_m + table_clearance_m or T_bc[2, 3] < self.table_z_m + table_clearance_m:
                continue
            if collision_free:
                with self._lock:
                    if self._scene.collision(r.q) is not None:
                        continue
                    vis = corners_in_image(self.camera, se3.inv(T_board_base @ T_bc), corners, 0.0)
                    if not self._scene.line_of_sight_clear(r.q, T_bc, vis):
                        continue
            out.append(r.q)
            q_prev = r.q
        if len(out) < n:
            raise ModelError(
                f"SimWorld({self.robot!r}, seed={self.seed}).views: found {len(out)} of {n} views "
                f"in {tries} tries (standoff {standoff_m} m, cone {cone_deg} deg)"
            )
        return np.array(out)

    # ------------------------------------------------------------------ drift

    def with_drift(
        self,
        *,
        mount_shift_m: float = 0.0,
        mount_tilt_rad: float = 0.0,
        link_growth_ppm: float = 0.0,
        joint_offset_rad: dict[str, float] | None = None,
    ) -> SimWorld:
        """The same world after months on the shop floor: the camera mount shifted by
        mount_shift_m (m) and tilted by mount_tilt_rad (rad), every joint origin's translation grown
        by link_growth_ppm (1e-6), and joint_offset_rad {joint name: rad} added to those joints'
        offsets. Magnitudes are given; the directions are drawn from the world's seed (their own
        stream), so the same drift of the same world is the same in every process."""
        if self.eye_to_hand:
            raise ModelError("drift: not simulated for an eye-to-hand world yet (its camera is in the cell)")
        offs = dict(joint_offset_rad or {})
        unknown = sorted(set(offs) - set(self.joint_names))
        if unknown:
            raise ModelError(f"drift: unknown joint(s) {unknown} of {self.robot} (joints: {', '.join(self.joint_names)})")
        rng = np.random.default_rng([int(self.seed), _S_DRIFT])
        u, v = rng.normal(size=3), rng.normal(size=3)
        xi = np.r_[float(mount_shift_m) * u / np.linalg.norm(u), float(mount_tilt_rad) * v / np.linalg.norm(v)]
        T_fc = self.T_flange_camera @ se3.exp6(xi)
        true = pin.Model(self.true_model)
        scale = 1.0 + float(link_growth_ppm) * 1e-6
        for j in range(1, true.njoints):
            M = true.jointPlacements[j]
            true.jointPlacements[j] = pin.SE3(M.rotation, M.translation * scale)
        offsets = self.joint_offsets_rad.copy()
        for i, name in enumerate(self.joint_names):
            offsets[i] += float(offs.get(name, 0.0))
        flange = Chain(true, self.base_frame, self.flange_frame, q_offset=offsets)
        from dataclasses import replace

        return replace(self, T_flange_camera=T_fc, true_model=true, joint_offsets_rad=offsets,
                       _true_flange=flange, _true_camera=flange.with_tool(T_fc), _lock=threading.Lock())

    def with_board_moved(self, shift_m: float, k: int = 0) -> SimWorld:
        """The same world with the board slid by shift_m (m) on the table, in a horizontal direction
        drawn from the seed (k: which bump, for several). Eye-in-hand only (eye-to-hand the board
        is on the flange)."""
        if self.eye_to_hand:
            raise ModelError("with_board_moved: the board of an eye-to-hand world is on the flange")
        rng = np.random.default_rng([int(self.seed), _S_BOARD_MOVE, int(k)])
        a = rng.uniform(0.0, 2.0 * np.pi)
        from dataclasses import replace

        # the board's x-y plane is the table plane (its z points down into the table)
        T = self.T_base_board @ se3.make_T(np.eye(3), [shift_m * np.cos(a), shift_m * np.sin(a), 0.0])
        return replace(self, T_base_board=T, _lock=threading.Lock())

    def _views_eye_to_hand(self, n: int, rng: np.random.Generator, standoff_m: float, cone_deg: float,
                           roll_range_deg: tuple[float, float], min_corners: int, margin_px: float,
                           table_clearance_m: float, collision_free: bool, max_tries: int, lo_xy: F64,
                           hi_xy: F64) -> F64:
        """``views`` for the eye-to-hand world: the board on the flange shown to the fixed camera
        (the planner's candidate views, ``PlanningScene.view_pose``), IK of the TRUE board chain."""
        assert self._true_board is not None and self.T_base_camera is not None
        corners = self.board.corners_board()
        T_camera_base = se3.inv(self.T_base_camera)
        out: list[F64] = []
        q_prev = self.q_home.copy()
        tries = 0
        while len(out) < n and tries < max_tries:
            tries += 1
            target = np.r_[rng.uniform(lo_xy, hi_xy), 0.0]
            d = sample_cone(rng, cone_deg)
            roll = np.deg2rad(rng.uniform(*roll_range_deg))
            with self._lock:
                T_bb = self._scene.view_pose(rng, target, d, standoff_m, roll)
            vis = corners_in_image(self.camera, T_camera_base @ T_bb, corners, margin_px)
            if vis.sum() < min_corners:
                continue
            with self._lock:
                r = solve_ik(self._true_board, T_bb, q_prev, tol_pos=1e-9, tol_rot=1e-9, max_iter=80,
                             restarts=6, rng=rng)
                # not at a joint limit either: the noisy encoder reading must stay inside it
                if not r.success or np.any(r.q < self.lower + 1e-3) or np.any(r.q > self.upper - 1e-3):
                    continue
                self._true_board.fk_frames(r.q)
                z_joints = np.array([(self._true_board.baseMo * M).translation[2] for M in self._true_board.data.oMi[1:]])
            board_z = (T_bb[:3, :3] @ corners.T + T_bb[:3, 3:4])[2]
            if np.min(z_joints) < self.table_z_m + table_clearance_m or board_z.min() < self.table_z_m + table_clearance_m:
                continue
            if collision_free:
                with self._lock:
                    if self._scene.collision(r.q) is not None:
                        continue
                    vis0 = corners_in_image(self.camera, T_camera_base @ T_bb, corners, 0.0)
                    if not self._scene.line_of_sight_clear(r.q, T_bb, vis0):
                        continue
            out.append(r.q)
            q_prev = r.q
        if len(out) < n:
            raise ModelError(
                f"SimWorld({self.robot!r}, seed={self.seed}, eye-to-hand).views: found {len(out)} of {n} views "
                f"in {tries} tries (standoff {standoff_m} m, cone {cone_deg} deg)"
            )
        return np.array(out)

    # ------------------------------------------------------------------ truth for reports

    def truth(self) -> WorldTruth:
        return WorldTruth(
            robot=self.robot,
            seed=self.seed,
            base_frame=self.base_frame,
            flange_frame=self.flange_frame,
            joint_names=self.joint_names,
            joint_origin_twists=self.joint_origin_twists.copy(),
            joint_offsets_rad=self.joint_offsets_rad.copy(),
            T_base_board=self.T_base_board.copy(),
            T_flange_camera=self.T_flange_camera.copy(),
            T_base_board_rough=self.T_base_board_rough.copy(),
            T_flange_camera_rough=self.T_flange_camera_rough.copy(),
            table_z_m=self.table_z_m,
            mount=self.mount,
            T_base_camera=None if self.T_base_camera is None else self.T_base_camera.copy(),
            T_flange_board=None if self.T_flange_board is None else self.T_flange_board.copy(),
            T_base_camera_rough=None if self.T_base_camera_rough is None else self.T_base_camera_rough.copy(),
            T_flange_board_rough=None if self.T_flange_board_rough is None else self.T_flange_board_rough.copy(),
        )

    def true_joint_placements(self) -> F64:
        """(n, 4, 4) true joint origins (parent link -> joint frame at q = 0) of the movable joints."""
        return np.array([self.true_model.jointPlacements[j].homogeneous for j in range(1, self.true_model.njoints)])

    def nominal_joint_placements(self) -> F64:
        """(n, 4, 4) nominal joint origins from the URDF."""
        return np.array(
            [self.nominal_model.jointPlacements[j].homogeneous for j in range(1, self.nominal_model.njoints)]
        )

    def to_dict(self) -> dict[str, Any]:
        """The truth and the rough config as plain JSON types (lists of floats), for reports."""
        cam = self.camera
        if self.eye_to_hand:
            assert self.T_base_camera is not None and self.T_flange_board is not None
            assert self.T_base_camera_rough is not None and self.T_flange_board_rough is not None
            truth: dict[str, Any] = {"T_base_camera": self.T_base_camera.tolist(),
                                     "T_flange_board": self.T_flange_board.tolist()}
            rough = {"T_base_camera": self.T_base_camera_rough.tolist(),
                     "T_flange_board": self.T_flange_board_rough.tolist()}
        else:
            truth = {"T_base_board": self.T_base_board.tolist(), "T_flange_camera": self.T_flange_camera.tolist()}
            rough = {"T_base_board": self.T_base_board_rough.tolist(),
                     "T_flange_camera": self.T_flange_camera_rough.tolist()}
        return {
            "mount": self.mount,
            "robot": self.robot,
            "seed": self.seed,
            "urdf": str(self.urdf_path.relative_to(ROOT)) if self.urdf_path.is_relative_to(ROOT) else str(self.urdf_path),
            "base_frame": self.base_frame,
            "flange_frame": self.flange_frame,
            "joint_names": list(self.joint_names),
            "table_z_m": self.table_z_m,
            "encoder_noise_rad": self.encoder_noise_rad,
            "camera": {"width": cam.width, "height": cam.height, "K": cam.K.tolist(), "dist": cam.dist.tolist()},
            "board": self.board.to_dict(),
            "truth": {
                **truth,
                "joint_offsets_rad": self.joint_offsets_rad.tolist(),
                "joint_origin_twists": self.joint_origin_twists.tolist(),
                "joint_origins_true": self.true_joint_placements().tolist(),
            },
            "rough": rough,
            "q_home": self.q_home.tolist(),
        }


def _home_ik(chain: Chain, T_base_camera: F64, rng: np.random.Generator, scene: PlanningScene) -> F64:
    """A well-conditioned IK solution for the home pose: of many random starts, the collision-free
    one furthest from the joint limits (normalised), so the sims start in a comfortable pose."""
    mid = 0.5 * (chain.lower + chain.upper)
    best, best_score = None, -np.inf
    half = 0.5 * (chain.upper - chain.lower)
    for _ in range(24):
        q0 = rng.uniform(np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi))
        r = solve_ik(chain, T_base_camera, q0, tol_pos=1e-9, tol_rot=1e-9, restarts=0, rng=rng)
        if not r.success:
            continue
        q = chain.nearest_equivalent(r.q, np.zeros(chain.nq))
        chain.fk_frames(q)
        z = min((chain.baseMo * M).translation[2] for M in chain.data.oMi[1:])
        if z < 0.02 or scene.collision(q) is not None:  # a joint below the table top, a collision
            continue
        score = float(np.min(1.0 - np.abs(q - mid) / half))
        if score > best_score:
            best, best_score = q, score
    if best is None:
        raise ModelError(f"no IK solution for the home pose of {chain.model.name!r}")
    return best
