"""``station correct``: joint values that put the camera (or a frame) at a pose through the corrected
model, and the pose the corrected model predicts for joint values (the method's integration step)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from typer.core import TyperCommand

if TYPE_CHECKING:  # numpy and calib are imported where used: `station --help` does not need them
    import numpy as np
    from numpy.typing import NDArray

    from calib.correct import CommandModel
    from drivers.protocols import JsonObject, JsonValue

HELP = """Command the robot through the corrected model: print the joint values that put the camera, or any frame of the corrected URDF, at a pose, to send to a controller that runs its own nominal kinematics. With --joints, the other way: the pose the corrected model predicts.

--model is a calibration output folder (corrected.urdf and calibration.json, as `station calibrate` writes them) or a corrected.urdf. --pose X Y Z RX RY RZ is the target's position (m) and rotation vector (axis times angle, rad) in --frame: the board or the robot's base. An eye-to-hand calibration (camera fixed in the cell, board on the flange) commands the board instead (the default --target), with poses in the camera's frame (the default --frame) or the base's. --mm and --deg read and print positions in mm and angles (rotation vectors, joint values) in deg; --json is always in m and rad.

Several --pose options are answered in order along one continuous IK branch, starting from --near (e.g. the arm's current joint values); --each solves every pose on its own. --nominal also prints what a user without the combined calibration would command: the nominal kinematics with Shah's hand-eye / robot-world transforms (the report's baseline column). A pose out of reach, or reachable only outside the joint limits, is refused in one line (exit code 2).

\b
Examples:
  station demo --dir runs/demo
  station correct --model runs/demo/calibration \\
      --near "0.5,-2.1,-1.4,1.9,-1.6,-2.9" --pose 0.11 0.08 -0.25 0 0 1.36
  station correct -m runs/demo/calibration \\
      --near "0.5,-2.1,-1.4,1.9,-1.6,-2.9" --pose 0.11 0.08 -0.25 0 0 1.36 \\
      --pose 0.12 0.08 -0.24 0.1 0 1.36 --nominal
  station correct -m runs/demo/calibration --mm --deg \\
      --near "28,-123,-77,110,-90,-164" --pose 110 80 -250 0 0 78 --json
  station correct -m runs/demo/calibration/corrected.urdf --frame base \\
      --target tool0 --near "0.5,-2.1,-1.4,1.9,-1.6,-2.9" \\
      --pose 0.48 0.12 0.3 2.47 -1.91 -0.06
  station correct -m runs/demo/calibration \\
      --joints "0.5,-2.1,-1.4,1.9,-1.6,-2.9" --nominal
  station correct -m /tmp/sim-e2h/calibration --frame camera --target board \\
      --joints "0.5,-1.4,-2.2,-2.3,-1.2,1.6"
"""

CAL_FILE = "calibration.json"
URDF_FILE = "corrected.urdf"


@dataclass(frozen=True)
class Models:
    """The corrected model, and the nominal baseline when calibration.json is at hand."""

    corrected: CommandModel
    nominal: CommandModel | None
    source: Path


def load_models(path: Path, *, need_nominal: bool = False) -> Models:
    """Read a calibration output folder or a corrected.urdf (with calibration.json beside it, when
    present). Raises StationError naming the file at fault."""
    import numpy as np

    from calib.correct import CommandModel, nominal_from_corrected
    from station.errors import StationError

    path = Path(path)
    if path.is_dir():
        urdf_path, cal_path = path / URDF_FILE, path / CAL_FILE
    else:
        urdf_path, cal_path = path, path.parent / CAL_FILE
    try:
        urdf_text = urdf_path.read_text()
    except OSError as e:
        raise StationError(f"{urdf_path}: cannot read the corrected URDF: {e.strerror or e}") from e
    cal = None
    if cal_path.exists():
        try:
            cal = json.loads(cal_path.read_text())
        except (OSError, ValueError) as e:
            raise StationError(f"{cal_path}: cannot read the calibration: {e}") from e
    elif need_nominal:
        raise StationError(f"--nominal needs {cal_path} (the calibration beside the corrected URDF)")
    base = flange = None
    if cal is not None:
        try:
            base, flange = str(cal["robot"]["base_frame"]), str(cal["robot"]["flange_frame"])
        except (KeyError, TypeError) as e:
            raise StationError(f"{cal_path}: no robot.base_frame / robot.flange_frame") from e
    try:
        corrected = CommandModel.from_corrected_urdf(urdf_text, base_frame=base, flange_frame=flange)
    except StationError as e:
        raise StationError(f"{urdf_path}: {e}") from e
    nominal = None
    if need_nominal and cal is not None:
        try:
            params = {str(p["name"]): float(p["identified"]) for p in cal["parameters"]}
            shah = next(m for m in cal["methods"] if str(m["name"]).startswith("Shah"))
            mount = str(cal.get("mount", "eye-in-hand"))
            fixed, tool = ("T_camera_base", "T_flange_board") if mount == "eye-to-hand" else ("T_board_base", "T_flange_camera")
            T_bb = np.array(shah[fixed]["T"], dtype=np.float64)
            T_fc = np.array(shah[tool]["T"], dtype=np.float64)
        except (KeyError, TypeError, ValueError, StopIteration) as e:
            raise StationError(f"{cal_path}: no parameters or Shah (baseline) method to rebuild the nominal model from") from e
        try:
            assert base is not None and flange is not None  # read with the calibration above
            nominal = nominal_from_corrected(urdf_text, base, flange, params, T_bb, T_fc, mount=mount)
        except StationError as e:
            raise StationError(f"{cal_path}: {e}") from e
    return Models(corrected, nominal, path)


def pose_to_T(values: tuple[float, ...], mm: bool, deg: bool) -> NDArray[np.float64]:
    """(x, y, z, rx, ry, rz) in m|mm and rad|deg (rotation vector) -> (4, 4)."""
    import numpy as np

    from calib.se3 import make_T, rotvec_to_R

    v = np.asarray(values, dtype=np.float64)
    p = v[:3] * (1e-3 if mm else 1.0)
    w = np.radians(v[3:]) if deg else v[3:]
    return make_T(rotvec_to_R(w), p)


def T_to_pose(T: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(4, 4) -> (xyz m, rotation vector rad)."""
    from calib.se3 import R_to_rotvec

    return T[:3, 3].copy(), R_to_rotvec(T[:3, :3])


def _fmt_vals(v: NDArray[np.float64], digits: int) -> str:
    return " ".join(f"{x: .{digits}f}" for x in v)


def _solve(model: CommandModel, poses: NDArray[np.float64], q_start: NDArray[np.float64] | None, frame: str,
           target: str, given: list[str], path: bool,
           q_each: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(N, n) joint values: one continuous branch through the poses (path), or each pose on its own
    nearest q_start (q_each[i] when given)."""
    import numpy as np

    from calib.correct import UnreachablePoseError
    from station.errors import StationError

    try:
        if path:
            return model.solve_path(poses, q_start, frame=frame, target=target).q
        out = []
        for i, T in enumerate(poses):
            try:
                out.append(model.ik(T, q_start if q_each is None else q_each[i], frame=frame, target=target).q)
            except UnreachablePoseError as e:
                raise UnreachablePoseError(e.reason, index=i) from e
        return np.stack(out)
    except UnreachablePoseError as e:
        i = e.index if e.index is not None else 0
        raise StationError(f"pose {i + 1} ({given[i]}): {e.reason}") from e


class _SixValuePose(TyperCommand):
    """``--pose X Y Z RX RY RZ``, repeatable: typer cannot declare a repeatable option of several
    values, so the six tokens after each ``--pose`` are joined into one value before parsing (the
    option is a repeatable string, split again by ``_parse_pose``)."""

    # Any: typer vendors click privately (typer._click), so the context's type has no public name
    # (typer.Context is a subclass: too narrow for an override).
    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        out: list[str] = []
        i = 0
        while i < len(args):
            a = args[i]
            if a == "--":
                out += args[i:]
                break
            if a == "--pose" and i + 1 < len(args):
                vals: list[str] = []
                j = i + 1
                while j < len(args) and len(vals) < 6 and _is_number(args[j]):
                    vals.append(args[j])
                    j += 1
                out += ["--pose", " ".join(vals) if vals else args[i + 1]]
                i = j if vals else i + 2
                continue
            out.append(a)
            i += 1
        return super().parse_args(ctx, out)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _parse_pose(text: str) -> tuple[float, ...]:
    import numpy as np

    from station.errors import StationError

    parts = text.replace(",", " ").split()
    if len(parts) != 6 or not all(_is_number(p) for p in parts):
        raise StationError(f"--pose needs six numbers X Y Z RX RY RZ, got {text!r}")
    v = tuple(float(p) for p in parts)
    if not all(np.isfinite(v)):
        raise StationError(f"--pose needs finite numbers, got {text!r}")
    return v


def register(app: typer.Typer) -> None:
    @app.command("correct", help=HELP, cls=_SixValuePose)
    def correct(
        model: Path = typer.Option(..., "--model", "-m", help="Calibration output folder, or its corrected.urdf."),
        pose: list[str] | None = typer.Option(
            None, "--pose", metavar="X Y Z RX RY RZ",
            help="Target pose in --frame: position (m) and rotation vector (rad); see --mm/--deg. Repeatable.",
        ),
        joints: list[str] | None = typer.Option(
            None, "--joints", help='Comma-separated joint values (rad; deg with --deg): print the predicted pose instead. Repeatable.'
        ),
        frame: str | None = typer.Option(None, "--frame", help="Frame of the poses: board | base (eye-to-hand: camera | base); default the first."),
        target: str | None = typer.Option(None, "--target", help="camera (optical frame; eye-to-hand: board, the default) or any link of the corrected URDF, e.g. tool0."),
        nominal: bool = typer.Option(False, "--nominal", help="Also print the baseline: nominal kinematics + Shah hand-eye/world."),
        near: str | None = typer.Option(None, "--near", help="Comma-separated joint values to start the IK branch from (e.g. the current position)."),
        path: bool = typer.Option(True, "--path/--each", help="--path: one continuous IK branch through the poses, in order; --each: every pose on its own, nearest --near."),
        mm: bool = typer.Option(False, "--mm", help="Positions in mm (input and output)."),
        deg: bool = typer.Option(False, "--deg", help="Rotation vectors and joint values in deg (input and output)."),
        as_json: bool = typer.Option(False, "--json", help="Print JSON (always SI: m, rad)."),
    ) -> None:
        import numpy as np

        from station.commands.robot import parse_joints
        from station.errors import StationError

        if bool(pose) == bool(joints):
            raise StationError("give --pose (joint values for poses) or --joints (poses for joint values), not both or neither")
        models = load_models(model, need_nominal=nominal)
        corr = models.corrected
        # Eye-to-hand the fixed frame is the camera and the flange carries the board.
        frame = corr.frames[0] if frame is None else frame
        target = corr.tool_target if target is None else target
        if frame not in corr.frames:
            raise StationError(f"--frame must be one of {', '.join(corr.frames)}" + (
                " (an eye-to-hand calibration)" if corr.mount == "eye-to-hand" else "") + f", got {frame!r}")
        names = corr.joint_names
        ang = np.degrees if deg else (lambda a: a)
        lin_unit, ang_unit = ("mm" if mm else "m"), ("deg" if deg else "rad")
        lin = 1e3 if mm else 1.0
        results: list[JsonValue] = []
        out: JsonObject = {
            "model": str(models.source), "frame": frame, "target": target, "joint_names": list(names), "results": results,
        }
        lines: list[str] = []
        if pose:
            values = [_parse_pose(p) for p in pose]
            given = [" ".join(f"{v:g}" for v in p) for p in values]
            Ts = np.stack([pose_to_T(p, mm, deg) for p in values])
            q_start = parse_joints(near, len(names), deg) if near else None
            q_c = _solve(corr, Ts, q_start, frame, target, given, path)
            q_n = None
            if models.nominal is not None:
                # The baseline on the same branch: started at the corrected answers.
                q_n = _solve(models.nominal, Ts, q_c[0], frame, target, given, path, q_each=q_c)
            lines.append(f"joint values ({ang_unit}): {' '.join(names)}")
            width = 9 if nominal else 0
            for i in range(len(Ts)):
                xyz, w = T_to_pose(Ts[i])
                res: JsonObject = {"pose": {"xyz_m": xyz.tolist(), "rotvec_rad": w.tolist()},
                                       "corrected": {"q_rad": q_c[i].tolist()}}
                lines.append(f"pose {i + 1} {'corrected:':<{width + 1}} {_fmt_vals(ang(q_c[i]), 7 if deg else 9)}")
                if q_n is not None:
                    res["nominal"] = {"q_rad": q_n[i].tolist()}
                    d = float(np.max(np.abs(q_n[i] - q_c[i])))
                    lines.append(f"pose {i + 1} {'nominal:':<{width + 1}} {_fmt_vals(ang(q_n[i]), 7 if deg else 9)}"
                                 f"   (largest difference {ang(d):.6f} {ang_unit})")
                results.append(res)
        else:
            for k, text in enumerate(joints or []):
                q = parse_joints(text, len(names), deg)
                res = {"q_rad": q.tolist()}
                where = f"{target} in {frame}"
                for label, m in (("corrected", corr), ("nominal", models.nominal)):
                    if m is None:
                        continue
                    T = m.fk(q, frame=frame, target=target)
                    xyz, w = T_to_pose(T)
                    res[label] = {"xyz_m": xyz.tolist(), "rotvec_rad": w.tolist(), "T": T.tolist()}
                    lines.append(
                        f"joints {k + 1} {label + ':':<11} {where}: xyz ({lin_unit}) = {_fmt_vals(xyz * lin, 6 if mm else 9)}"
                        f"   rotvec ({ang_unit}) = {_fmt_vals(ang(w), 7 if deg else 9)}"
                    )
                results.append(res)
        if as_json:
            typer.echo(json.dumps(out, indent=2))
        else:
            for line in lines:
                typer.echo(line)
