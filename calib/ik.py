"""Inverse kinematics of a serial chain on pinocchio: damped least squares (Levenberg-Marquardt CLIK).

Pure math: a ``Chain`` wraps a pinocchio model with a base frame, a tip frame (the flange) and an
optional rigid tool offset (e.g. ``T_flange_camera``) so the same solver places the flange or the
camera. ``solve_ik`` iterates from a seed, keeps joints inside their limits by clamping, restarts
from random seeds when the first attempt fails, and prefers the solution nearest the seed (also
choosing the nearest 2*pi-equivalent angle of joints whose range exceeds one turn).

Joint offsets: a chain may carry ``q_offset`` (rad) so that the kinematics evaluate at
``q + q_offset``; limits and results stay in the controller's coordinates ``q``. The simulator's
TRUE robot uses this; the station's nominal model does not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from calib.errors import ModelError

F64 = NDArray[np.float64]

_TOOL_FRAME = "__ik_tool__"


class Chain:
    """A base->tool serial chain: pinocchio model + frame ids + tool offset + joint offsets.

    model: pinocchio model whose configuration is the (n,) joint vector (revolute/prismatic
    joints only, nq == nv). base_frame / tip_frame: frame names in the model; the base frame must
    be fixed to the universe. T_tip_tool: (4, 4) tool pose in the tip frame (identity = tip).
    q_offset: (n,) rad added to q before evaluating the kinematics (None = zeros).
    Not thread-safe (it owns one pinocchio Data as scratch space).
    """

    def __init__(
        self,
        model: pin.Model,
        base_frame: str,
        tip_frame: str,
        *,
        T_tip_tool: ArrayLike | None = None,
        q_offset: ArrayLike | None = None,
    ) -> None:
        if model.nq != model.nv:
            raise ModelError(
                f"IK needs revolute/prismatic joints only (nq == nv), model {model.name!r} has "
                f"nq={model.nq}, nv={model.nv} (continuous joints? give them limits as revolute)"
            )
        for name in (base_frame, tip_frame):
            if not model.existFrame(name):
                frames = [f.name for f in model.frames]
                raise ModelError(f"frame {name!r} not in model {model.name!r}; frames are {frames}")
        self.base_frame = base_frame
        self.tip_frame = tip_frame
        self.T_tip_tool = np.eye(4) if T_tip_tool is None else np.asarray(T_tip_tool, dtype=np.float64).copy()
        # Work on a private copy so adding the tool frame never touches the caller's model.
        self.source_model = model
        self.model = pin.Model(model)
        tip_id = self.model.getFrameId(tip_frame)
        tip = self.model.frames[tip_id]
        placement = tip.placement * pin.SE3(self.T_tip_tool)
        # A fresh name: addFrame returns the existing frame when the name is already taken.
        name, k = _TOOL_FRAME, 0
        while self.model.existFrame(name):
            k += 1
            name = f"{_TOOL_FRAME}{k}"
        self.tool_id = self.model.addFrame(
            pin.Frame(name, tip.parentJoint, tip_id, placement, pin.FrameType.OP_FRAME)
        )
        self.data = self.model.createData()
        base_id = self.model.getFrameId(base_frame)
        if self.model.frames[base_id].parentJoint != 0:
            raise ModelError(f"base frame {base_frame!r} moves with joint "
                             f"{self.model.names[self.model.frames[base_id].parentJoint]!r}; it must be fixed")
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        self.oMbase = self.data.oMf[base_id].copy()
        self.T_universe_base = self.oMbase.homogeneous.copy()
        self.baseMo = self.oMbase.inverse()
        n = self.model.nq
        self.q_offset = np.zeros(n) if q_offset is None else np.asarray(q_offset, dtype=np.float64).reshape(n).copy()
        self.lower = np.asarray(self.model.lowerPositionLimit, dtype=np.float64).copy()
        self.upper = np.asarray(self.model.upperPositionLimit, dtype=np.float64).copy()
        self.velocity_limit = np.asarray(self.model.velocityLimit, dtype=np.float64).copy()
        self.joint_names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        # Revolute joints whose range exceeds one turn admit several equivalent angles.
        self.revolute = np.array(
            [self.model.joints[i].shortname().startswith("JointModelR") for i in range(1, self.model.njoints)]
        )

    @classmethod
    def from_urdf(
        cls,
        urdf_text: str,
        base_frame: str | None = None,
        tip_frame: str | None = None,
        **kw: Any,
    ) -> Chain:
        """Build from URDF text. base_frame / tip_frame default to the root link and the last link."""
        model = model_from_urdf(urdf_text)
        b, t = default_frames(model)
        return cls(model, base_frame or b, tip_frame or t, **kw)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    def with_tool(self, T_tip_tool: ArrayLike) -> Chain:
        """The same chain with another tool offset (e.g. the camera mount)."""
        return Chain(self.source_model, self.base_frame, self.tip_frame, T_tip_tool=T_tip_tool, q_offset=self.q_offset)

    def fk(self, q: ArrayLike) -> F64:
        """(n,) rad -> (4, 4) T_base_tool."""
        qi = np.asarray(q, dtype=np.float64) + self.q_offset
        pin.framesForwardKinematics(self.model, self.data, qi)
        return cast(F64, (self.baseMo * self.data.oMf[self.tool_id]).homogeneous)

    def fk_frames(self, q: ArrayLike) -> None:
        """Update self.data (joint and frame placements, universe frame) at q; for callers that
        read several frames or the collision geometry placements afterwards."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64) + self.q_offset)

    def frame_pose(self, name: str) -> F64:
        """(4, 4) T_base_<name> from the last ``fk``/``fk_frames`` call."""
        return cast(F64, (self.baseMo * self.data.oMf[self.model.getFrameId(name)]).homogeneous)

    def clamp(self, q: ArrayLike) -> F64:
        return np.clip(np.asarray(q, dtype=np.float64), self.lower, self.upper)

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def nearest_equivalent(self, q: ArrayLike, q_ref: ArrayLike, lower: ArrayLike | None = None,
                           upper: ArrayLike | None = None) -> F64:
        """Shift revolute joints by multiples of 2*pi towards q_ref while staying within limits."""
        lo = self.lower if lower is None else np.asarray(lower, float)
        hi = self.upper if upper is None else np.asarray(upper, float)
        q = np.asarray(q, dtype=np.float64).copy()
        q_ref = np.asarray(q_ref, dtype=np.float64)
        two_pi = 2.0 * np.pi
        k = np.round((q_ref - q) / two_pi)
        cand = q + k * two_pi
        ok = self.revolute & (cand >= lo) & (cand <= hi)
        q[ok] = cand[ok]
        return q


@dataclass(frozen=True, eq=False)
class IKResult:
    """q: (n,) rad (controller coordinates); success: within tolerance and limits; iterations:
    total over all attempts; error: (6,) residual twist (v m, w rad) of the reached pose relative to
    the target; pos_error_m, rot_error_rad: its norms; attempts: seeds tried."""

    q: F64
    success: bool
    iterations: int
    error: F64
    pos_error_m: float
    rot_error_rad: float
    attempts: int = 1


def model_from_urdf(urdf_text: str) -> pin.Model:
    """pinocchio model from URDF text (fixed base), ModelError naming the problem on failure."""
    from calib.urdf import build_model

    try:
        return build_model(urdf_text)
    except ModelError as e:
        raise ModelError(f"cannot build a pinocchio model from the URDF text: {e}") from e


def default_frames(model: pin.Model) -> tuple[str, str]:
    """(base, tip) frame names: the first body frame fixed to the universe and the last frame of
    the chain (a frame named 'flange' or 'tool0' when present, else the last body frame)."""
    bodies = [f for f in model.frames if f.type == pin.FrameType.BODY]
    if not bodies:
        raise ModelError(f"model {model.name!r} has no link frames")
    base = next((f.name for f in bodies if f.parentJoint == 0), bodies[0].name)
    names = [f.name for f in model.frames]
    for pref in ("flange", "tool0"):
        if pref in names:
            return base, pref
    last_joint = model.njoints - 1
    tip = [f.name for f in bodies if f.parentJoint == last_joint]
    return base, (tip[-1] if tip else bodies[-1].name)


def _pose_error(M: pin.SE3, Md: pin.SE3) -> tuple[float, float]:
    dp = float(np.linalg.norm(M.translation - Md.translation))
    R = Md.rotation.T @ M.rotation
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return dp, float(np.arctan2(s, c))


def _solve_once(
    chain: Chain,
    Md: pin.SE3,
    q0: F64,
    lo: F64,
    hi: F64,
    tol_pos: float,
    tol_rot: float,
    max_iter: int,
    max_step: float,
) -> tuple[F64, bool, int, F64, float, float]:
    model, data, fid, off = chain.model, chain.data, chain.tool_id, chain.q_offset
    q = np.clip(q0, lo, hi)
    n = q.size
    eye_n = np.eye(n)
    prev = np.inf
    stall = 0
    it = 0
    e = np.zeros(6)
    dp = dr = np.inf
    for it in range(1, max_iter + 1):
        qi = q + off
        pin.framesForwardKinematics(model, data, qi)
        M = data.oMf[fid]
        dMi = Md.actInv(M)  # current tool in the target frame
        e = pin.log6(dMi).vector
        dp, dr = _pose_error(M, Md)
        if dp <= tol_pos and dr <= tol_rot:
            return q, True, it, e, dp, dr
        J = pin.computeFrameJacobian(model, data, qi, fid, pin.ReferenceFrame.LOCAL)
        Je = pin.Jlog6(dMi) @ J
        en = float(e @ e)
        # Levenberg-Marquardt damping: large far from the target (robust near singularities),
        # vanishing close to it (quadratic convergence).
        lam = 1e-3 * en + 1e-10
        H = Je.T @ Je + lam * eye_n
        dq = -np.linalg.solve(H, Je.T @ e)
        m = float(np.max(np.abs(dq)))
        if m > max_step:
            dq *= max_step / m
        q = np.clip(q + dq, lo, hi)
        cost = dp + 0.1 * dr
        if cost > 0.999 * prev:
            stall += 1
            if stall >= 6:  # stuck (a limit, a singularity or a local minimum): give up early
                break
        else:
            stall = 0
        prev = min(prev, cost)
    # Final evaluation at the last q.
    pin.framesForwardKinematics(model, data, q + off)
    M = data.oMf[fid]
    dMi = Md.actInv(M)
    e = pin.log6(dMi).vector
    dp, dr = _pose_error(M, Md)
    return q, bool(dp <= tol_pos and dr <= tol_rot), it, e, dp, dr


def solve_ik(
    chain: Chain,
    T_base_target: ArrayLike,
    q_seed: ArrayLike,
    *,
    lower: ArrayLike | None = None,
    upper: ArrayLike | None = None,
    tol_pos: float = 1e-6,
    tol_rot: float = 1e-6,
    max_iter: int = 60,
    restarts: int = 8,
    n_solutions: int = 1,
    max_step: float = 0.6,
    rng: np.random.Generator | None = None,
) -> IKResult:
    """Place the chain's tool at T_base_target.

    T_base_target: (4, 4) in the chain's base frame. q_seed: (n,) rad, first starting point and
    the configuration solutions should stay near. lower / upper: (n,) rad limits (default the
    model's). tol_pos (m) / tol_rot (rad): convergence thresholds. max_iter: per attempt.
    restarts: extra attempts from random seeds (half near q_seed, half uniform within limits) when
    fewer than n_solutions have converged. Among converged solutions the one nearest q_seed (after
    choosing 2*pi-equivalent angles) is returned; on failure, the attempt with the smallest error.
    rng: generator for the restarts (default a fixed seed, so results are reproducible).
    """
    lo = chain.lower if lower is None else np.asarray(lower, dtype=np.float64)
    hi = chain.upper if upper is None else np.asarray(upper, dtype=np.float64)
    q_seed = np.asarray(q_seed, dtype=np.float64).reshape(chain.nq)
    Md = chain.oMbase * pin.SE3(np.asarray(T_base_target, dtype=np.float64))
    rng = np.random.default_rng(0) if rng is None else rng
    # Uniform restarts inside [-pi, pi] where the range is wider: wide ranges only add aliases.
    ulo = np.where(chain.revolute, np.maximum(lo, -np.pi), lo)
    uhi = np.where(chain.revolute, np.minimum(hi, np.pi), hi)
    found: list[tuple[float, F64, F64, float, float]] = []
    best_fail: tuple[float, F64, F64, float, float] | None = None
    total_it = 0
    attempts = 0
    for k in range(restarts + 1):
        if k == 0:
            q0 = q_seed
        elif k % 2 == 1:
            q0 = q_seed + rng.normal(0.0, 0.5, chain.nq)
        else:
            q0 = rng.uniform(ulo, uhi)
        attempts += 1
        q, ok, it, e, dp, dr = _solve_once(chain, Md, q0, lo, hi, tol_pos, tol_rot, max_iter, max_step)
        total_it += it
        if ok:
            q = chain.nearest_equivalent(q, q_seed, lo, hi)
            found.append((float(np.sum((q - q_seed) ** 2)), q, e, dp, dr))
            if len(found) >= n_solutions:
                break
        else:
            score = dp + 0.1 * dr
            if best_fail is None or score < best_fail[0]:
                best_fail = (score, q, e, dp, dr)
    if found:
        _, q, e, dp, dr = min(found, key=lambda t: t[0])
        return IKResult(q, True, total_it, e, dp, dr, attempts)
    assert best_fail is not None
    _, q, e, dp, dr = best_fail
    return IKResult(q, False, total_it, e, dp, dr, attempts)
