"""``station import``: joint values and camera (or marker) poses measured by another tool, as a
station.dataset/1 folder that ``station calibrate`` takes like any other."""

from __future__ import annotations

from pathlib import Path

import typer

HELP = """Import joint values and measured camera (or marker) poses from a CSV or JSON file into a station.dataset/1 folder, to calibrate data from other systems (`station calibrate DATASET --out DIR`) and compare.

CSV: a header row, then one row per shot. Joint columns are the URDF chain's joint names (or q1..qn, or --joint-columns); the position is x y z; the rotation columns follow --rotation: qw qx qy qz (quat-wxyz, quat-xyzw), rx ry rz (rotvec), roll pitch yaw (rpy, fixed-axis as in URDF), r11..r33 (matrix, row-major). An optional id column numbers the shots; other columns are kept with each shot. JSON: a list of objects with the same keys, or arrays "q", "xyz", "quat" / "rotvec" / "rpy" / "R" (3x3) / "T" (4x4).

--pose T_board_camera: the camera's pose in the board frame; T_camera_board: the board's (marker's) pose in the camera frame, as PnP and marker trackers report it (inverted here). --mount eye-to-hand: the camera was fixed in the cell and the board (marker) on the flange; the folder is then a station.dataset/2 one, calibrated as eye-to-hand. Every bad row is refused naming its row and column; nothing is written then.

\b
Examples:
  station import fixtures/imports/ur5e_poses.csv \\
      --urdf fixtures/robots/ur5e.urdf --out runs/imported \\
      --rotation quat-xyzw --pose T_camera_board --length-unit mm
  station calibrate runs/imported --out runs/imported/calib
  station import fixtures/imports/ur5e_poses.json \\
      --urdf fixtures/robots/ur5e.urdf --base-frame base_link \\
      --flange-frame tool0 --out runs/imported-json \\
      --rotation rpy --angle-unit deg
  station import poses.csv --urdf robot.urdf --out runs/mine \\
      --joint-columns j1,j2,j3,j4,j5,j6 --joint-unit deg --overwrite
  station import tracker.csv --urdf robot.urdf --out runs/fixed-cam \\
      --mount eye-to-hand --pose T_camera_board
"""


def register(app: typer.Typer) -> None:
    @app.command("import", help=HELP)
    def import_(
        source: Path = typer.Argument(..., help="CSV or JSON file of joint values and poses."),
        out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to create."),
        urdf: Path = typer.Option(..., "--urdf", help="The robot's nominal URDF (copied into the dataset)."),
        base_frame: str | None = typer.Option(None, "--base-frame", help="Base link (default: the URDF's root)."),
        flange_frame: str | None = typer.Option(None, "--flange-frame", help="Flange link (default: flange or tool0)."),
        rotation: str = typer.Option("quat-wxyz", "--rotation", help="quat-wxyz | quat-xyzw | rotvec | rpy | matrix."),
        pose: str = typer.Option("T_board_camera", "--pose", help="T_board_camera (camera in board) | T_camera_board (board/marker in camera)."),
        length_unit: str = typer.Option("m", "--length-unit", help="m | mm (positions)."),
        angle_unit: str = typer.Option("rad", "--angle-unit", help="rad | deg (rotvec, rpy angles)."),
        joint_unit: str | None = typer.Option(None, "--joint-unit", help="rad | deg (joint values; default: --angle-unit)."),
        fmt: str | None = typer.Option(None, "--format", help="csv | json (default: by the file's suffix)."),
        joint_columns: str | None = typer.Option(None, "--joint-columns", help="Comma-separated joint column names, in chain order."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a dataset already in --out."),
        mount: str = typer.Option("eye-in-hand", "--mount", help="eye-in-hand (camera on the flange) | eye-to-hand (camera fixed, board/marker on the flange)."),
    ) -> None:
        from station.importer import ImportOptions, import_poses

        opts = ImportOptions(
            rotation=rotation, pose=pose, length_unit=length_unit, angle_unit=angle_unit, joint_unit=joint_unit,
            format=fmt, joint_columns=tuple(c.strip() for c in joint_columns.split(",") if c.strip()) if joint_columns else None,
            mount=mount,
        )
        res = import_poses(source, out, urdf, opts, base_frame=base_frame, flange_frame=flange_frame, overwrite=overwrite)
        typer.echo(f"wrote {res.folder}: {res.n_shots} shots, {res.base_frame} -> {res.flange_frame} "
                   f"(joints from columns {', '.join(res.joint_columns)}); "
                   f"next: station calibrate {res.folder} --out {res.folder}/calib")
