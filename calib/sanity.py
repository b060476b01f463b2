"""Checks on calibration data before anything is solved, so that bad data is said in words instead
of failing deep inside a solver (an empty stack, OpenCV's "determinant(R) is null").

Enough shots. Every shot gives 6 equations (a camera pose); identifying P parameters needs more
equations than parameters, with at least one shot to spare so the residual variance (and the
parameter uncertainties drawn from it) is defined:

    M = ceil(P / 6) + 1        (P = 30 for a 6-axis arm -> 6 shots; P = 34 for 7 axes -> 7)

``min_identification_shots(P)`` is that rule, ``check_identification_shots`` raises with it, and
``structural_parameter_count(model)`` gives P for a model (the parameters well-spread poses
identify: 4 per revolute joint + 6 for a serial arm).

Board poses that move with the joints. The camera rides on the flange, so between any two shots
i, j the flange's motion A = T_base_flange_i^-1 T_base_flange_j and the camera's motion measured
from the board B = T_board_camera_i^-1 T_board_camera_j satisfy A X = X B (X = T_flange_camera,
the board fixed in the base). Conjugate rotations turn by the same angle, so

    angle(A) = angle(B)

for every pair, whatever the mount and board pose, up to the nominal model's and the
measurement's errors (milliradians). A frozen or stale image, or a camera that is not on this
arm, breaks it at once (the flange turns by tens of degrees, the camera by nothing or by
something else). ``check_motion_consistency`` compares the two angles over pairs of shots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError
from calib.model import KinematicModel
from calib.se3 import make_T, rotation_angle, rotvec_to_R

F64 = NDArray[np.float64]

EQUATIONS_PER_SHOT = 6
MIN_SHOTS = 4  # Shah's hand-eye-world start needs rotations about two axes: 3 shots, one to spare
INFORMATIVE_RAD = math.radians(3.0)  # pairs whose flange turns less carry little information
MISMATCH_RAD = math.radians(1.0)  # |angle(A) - angle(B)| beyond this + MISMATCH_REL * angle(A)
MISMATCH_REL = 0.1
MAX_BAD_FRACTION = 0.5  # more mismatching pairs than this: the data does not follow the arm
FROZEN_RAD = math.radians(0.5)  # the camera turning less than this over every pair: frozen
STUCK_RAD = 1e-6  # a joint whose readings span less than this never moved (or its reading is stuck)


def min_identification_shots(n_parameters: int) -> int:
    """Fewest identification shots for n_parameters: ceil(P / 6) + 1, and at least 4."""
    if n_parameters < 0:
        raise ValueError(f"n_parameters must be >= 0, got {n_parameters}")
    return max(MIN_SHOTS, math.ceil(n_parameters / EQUATIONS_PER_SHOT) + 1)


def check_identification_shots(n_shots: int, n_parameters: int, hint: str = "") -> None:
    """Raise CalibrationError "only N identification shots for P parameters: need at least M" when
    n_shots < min_identification_shots(n_parameters). hint: what to do, appended after "; "."""
    need = min_identification_shots(n_parameters)
    if n_shots < need:
        raise CalibrationError(
            f"only {n_shots} identification shot{'s' if n_shots != 1 else ''} for {n_parameters} parameters: "
            f"need at least {need}" + (f"; {hint}" if hint else "")
        )


def structural_parameter_count(model: KinematicModel, tol: float = 1e-6) -> int:
    """P: how many of the model's candidate parameters well-spread poses identify, e.g. 30 for a
    6-axis arm: the numerical rank (relative tolerance tol, as ``calib.identify.DEFAULT_TOL``) of
    the column-normalised identification Jacobian stacked over seeded random poses. The rank does
    not depend on how rows or columns are scaled, so the plain pose Jacobian serves. Deterministic."""
    rng = np.random.default_rng(7)
    lo = np.where(np.isfinite(model.lower), np.maximum(model.lower, -np.pi), -np.pi)
    hi = np.where(np.isfinite(model.upper), np.minimum(model.upper, np.pi), np.pi)
    q = lo + (hi - lo) * rng.random((max(30, model.n_candidates // 6 + 10), model.n))
    # Generic mounts (no special alignment that could hide a parameter).
    T_bb = make_T(rotvec_to_R([0.3, -0.2, 0.1]), [0.4, -0.1, 0.05])
    T_fc = make_T(rotvec_to_R([0.1, 0.2, -0.3]), [0.01, 0.05, 0.04])
    _, J = model.jacobian(q, None, T_bb, T_fc)
    A = J.reshape(-1, J.shape[-1])
    nrm = np.linalg.norm(A, axis=0)
    A = A[:, nrm > 1e-12 * max(float(nrm.max()), 1e-300)]
    A = A / np.linalg.norm(A, axis=0)
    sv = np.linalg.svd(A, compute_uv=False)
    return int(np.count_nonzero(sv > tol * sv[0])) if sv.size else 0


@dataclass(frozen=True)
class MotionCheck:
    """What ``motion_consistency`` found. pairs: pairs compared (flange turning >= 3 deg);
    mismatched: of them, pairs whose camera angle differs; max_flange_rad / max_camera_rad: the
    largest rotations seen; worst: (shot i, shot j, flange angle rad, camera angle rad) of the worst
    pair, or None; ok: True unless more than half of the pairs mismatch; message: words for it."""

    pairs: int
    mismatched: int
    max_flange_rad: float
    max_camera_rad: float
    worst: tuple[int, int, float, float] | None
    ok: bool
    message: str


def _pairs(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    if n <= 64:
        i, j = np.triu_indices(n, k=1)
        return i, j
    k = np.arange(n - 1)
    i = np.r_[k, k[: n - n // 2]]
    j = np.r_[k + 1, (k[: n - n // 2] + n // 2)]
    return i, j


def motion_consistency(T_base_flange: ArrayLike, T_board_camera: ArrayLike, ids: Sequence[int] | None = None, *,
                       q: ArrayLike | None = None, joint_names: Sequence[str] | None = None,
                       mount: str = "eye-in-hand") -> MotionCheck:
    """Compare the flange's and the camera's rotation between pairs of shots (see the module
    docstring). T_base_flange: (N, 4, 4) nominal forward kinematics of the shots' joints;
    T_board_camera: (N, 4, 4) measured camera poses in the board frame; ids: shot ids (messages);
    q (N, n) rad and joint_names (n,): when given, a failed check names the joints whose readings
    never change (a stuck encoder reading explains a camera that turns more than the flange).
    mount "eye-to-hand": the poses given are the chain's, T_camera_board
    (``KinematicModel.chain_poses``), and the messages speak of the board seen from the camera."""
    F = np.asarray(T_base_flange, dtype=np.float64)
    C = np.asarray(T_board_camera, dtype=np.float64)
    if F.shape != C.shape or F.ndim != 3 or F.shape[1:] != (4, 4):
        raise CalibrationError(f"motion check: (N, 4, 4) flange and camera poses expected, got {F.shape} and {C.shape}")
    n = F.shape[0]
    ids = list(range(n)) if ids is None else [int(v) for v in ids]
    i, j = _pairs(n)
    if i.size == 0:
        return MotionCheck(0, 0, 0.0, 0.0, None, True, "fewer than two shots")
    RA = np.swapaxes(F[i, :3, :3], 1, 2) @ F[j, :3, :3]
    RB = np.swapaxes(C[i, :3, :3], 1, 2) @ C[j, :3, :3]
    a, b = rotation_angle(RA), rotation_angle(RB)
    info = a >= INFORMATIVE_RAD
    n_pairs = int(info.sum())
    max_a = float(a.max())
    max_b = float(b.max())
    thing, seen = ("board", "camera") if mount == "eye-to-hand" else ("camera", "board")
    if n_pairs == 0:
        return MotionCheck(0, 0, max_a, max_b, None, True,
                           f"the flange turns at most {math.degrees(max_a):.1f} deg between shots: nothing to compare")
    diff = np.abs(a - b)
    bad = info & (diff > MISMATCH_RAD + MISMATCH_REL * a)
    n_bad = int(bad.sum())
    k = int(np.argmax(np.where(info, diff, -1.0)))
    worst = (ids[int(i[k])], ids[int(j[k])], float(a[k]), float(b[k]))
    ok = n_bad <= MAX_BAD_FRACTION * n_pairs
    if ok:
        msg = (f"{n_pairs - n_bad} of {n_pairs} pairs of shots: the {thing} turns as the flange does "
               f"(worst: shots {worst[0]} and {worst[1]}, flange {math.degrees(worst[2]):.2f} deg, "
               f"{thing} {math.degrees(worst[3]):.2f} deg)")
    elif float(b[info].max()) < FROZEN_RAD:
        where = ("a camera that does not see this arm's board" if mount == "eye-to-hand"
                 else "a camera that is not the one on this arm's flange")
        msg = (f"the {thing} does not move with the arm: between the shots the flange turns by up to "
               f"{math.degrees(float(a[info].max())):.1f} deg but the {thing}, as seen from the {seen}, by at most "
               f"{math.degrees(float(b[info].max())):.2f} deg; the images do not follow the arm (a frozen or stale "
               f"camera, or {where}): check the camera address")
    else:
        where = "a board that is not on this arm" if mount == "eye-to-hand" else "a camera that is not on this arm"
        msg = (f"the {thing} does not move with the arm: in {n_bad} of {n_pairs} pairs of shots the {thing}'s rotation "
               f"seen from the {seen} differs from the flange's by more than {math.degrees(MISMATCH_RAD):.0f} deg "
               f"(e.g. shots {worst[0]} and {worst[1]}: flange {math.degrees(worst[2]):.1f} deg, {thing} "
               f"{math.degrees(worst[3]):.1f} deg); {where}, or joint readings that are "
               "not this arm's (wrong joint order, units or dataset)")
    if not ok and q is not None:
        qq = np.asarray(q, dtype=np.float64).reshape(n, -1)
        names = list(joint_names) if joint_names is not None else [f"joint {k}" for k in range(qq.shape[1])]
        stuck = [f"{names[k]} reads {qq[0, k]:.4g} in every shot" for k in range(qq.shape[1]) if np.ptp(qq[:, k]) < STUCK_RAD]
        if stuck:
            msg += "; " + ", ".join(stuck) + " (a stuck joint reading, or joints recorded in the wrong order)"
    return MotionCheck(n_pairs, n_bad, max_a, max_b, worst, ok, msg)


def check_motion_consistency(T_base_flange: ArrayLike, T_board_camera: ArrayLike, ids: Sequence[int] | None = None, *,
                             q: ArrayLike | None = None, joint_names: Sequence[str] | None = None,
                             mount: str = "eye-in-hand") -> MotionCheck:
    """``motion_consistency``, raising CalibrationError with its message when the check fails."""
    res = motion_consistency(T_base_flange, T_board_camera, ids, q=q, joint_names=joint_names, mount=mount)
    if not res.ok:
        raise CalibrationError(res.message)
    return res


__all__ = [
    "MotionCheck",
    "check_identification_shots",
    "check_motion_consistency",
    "min_identification_shots",
    "motion_consistency",
    "structural_parameter_count",
]

