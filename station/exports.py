"""Exports for the ROS ecosystem, written next to corrected.urdf by ``station calibrate``:

- ``ur_calibration.yaml`` (UR arms only): the kinematics calibration YAML that ``ur_description``
  and the Universal Robots ROS drivers read (``kinematics_parameters_file`` / ``kinematics_config``);
- ``joint_origins.yaml``: every corrected joint ``<origin>`` (and the nominal one, and the
  correction), for xacro users;
- ``transforms.yaml``: board -> base and flange -> camera (eye-to-hand: base -> camera and
  flange -> board) as TransformStamped-like entries;
- ``static_transforms.sh``: the same two as ``static_transform_publisher`` command lines.

The text comes from calib/ (``calib.export``, ``calib.ur_kinematics``); this module only gathers
the run's values and writes the files (atomically).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from calib.export import corrected_urdf, joint_origins_yaml, static_transform_commands, tf_yaml
from calib.ur_kinematics import is_ur_chain, ur_kinematics, ur_kinematics_yaml
from station.errors import StationError
from station.fileio import atomic_write_text

BOARD_LINK = "board"
CAMERA_LINK = "camera_optical"
FILES = {
    "ur_kinematics": "ur_calibration.yaml",
    "joint_origins": "joint_origins.yaml",
    "transforms": "transforms.yaml",
    "static_transforms": "static_transforms.sh",
}


def _write(path: Path, text: str) -> None:
    """Atomically, with the user's umask (``station.fileio``); a shell script also executable
    where the umask lets it be readable."""
    atomic_write_text(path, text)
    if path.suffix == ".sh":
        mask = os.umask(0)
        os.umask(mask)
        path.chmod(0o777 & ~mask)


def export_texts(run: Any) -> dict[str, str]:
    """The export files' texts (key of FILES -> text) for a CalibrationRun; the UR YAML only for
    a UR arm's chain."""
    from station import __version__

    ds = run.dataset
    base, flange = ds.robot.base_frame, ds.robot.flange_frame
    chosen = run.chosen
    corrections = run.model.origin_corrections(chosen.x)
    offsets = {p.joint: float(chosen.x[i]) for i, p in enumerate(run.model.candidates) if p.kind == "offset"}
    head = (f"Written by calibration-station {__version__} (`station calibrate`) from the dataset {ds.folder}\n"
            f"(sha256 {run.fingerprint}); {chosen.name} calibration.")
    nominal = ds.urdf_text()
    e2h = run.model.mount == "eye-to-hand"
    if e2h:  # the fixed mount is T_camera_base, the tool mount T_flange_board (calib.model)
        from calib.se3 import inv

        transforms = [(base, CAMERA_LINK, inv(chosen.T_board_base)), (flange, BOARD_LINK, chosen.T_flange_camera)]
        what = "T_base_camera (base -> camera optical frame) and T_flange_board (flange -> board)"
        static = "base -> camera optical frame and flange -> board"
    else:
        transforms = [(BOARD_LINK, base, chosen.T_board_base), (flange, CAMERA_LINK, chosen.T_flange_camera)]
        what = "T_board_base (board -> base) and T_flange_camera (flange -> camera optical frame)"
        static = "board -> base and flange -> camera optical frame"
    out = {
        "joint_origins": joint_origins_yaml(
            nominal, corrections, offsets_rad=offsets,
            comment=head + "\norigin: the corrected <origin> of each joint (xyz m, rpy rad); nominal @ correction = origin."),
        "transforms": tf_yaml(transforms, comment=head + f"\n{what}; translation m, rotation quaternion."),
        "static_transforms": static_transform_commands(transforms, comment=head + f"\nStatic TFs {static}."),
    }
    if is_ur_chain(run.model.joint_names):
        text = corrected_urdf(nominal, base_frame=base, flange_frame=flange, T_board_base=chosen.T_board_base,
                              T_flange_camera=chosen.T_flange_camera, origin_corrections=corrections,
                              mount=run.model.mount)
        try:
            kin = ur_kinematics(text, base, run.model.joint_names)
        except StationError as e:
            raise StationError(f"UR kinematics export: {e}") from e
        out["ur_kinematics"] = ur_kinematics_yaml(kin, comment=head + (
            "\nur_description / UR ROS driver kinematics (kinematics_parameters_file, kinematics_config): the arm's"
            "\ncalibrated joint origins, base = the controller's base (base_link_inertia), joint offsets folded in."
            "\nThe hash is this file's, not the controller's: the driver will say the calibration differs from"
            "\nthe robot's factory one, as it does."))
    return out


def write_exports(run: Any, out_dir: Path) -> dict[str, Path]:
    """Write the export files into out_dir (existing); returns key -> path of what was written."""
    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    for key, text in export_texts(run).items():
        path = out_dir / FILES[key]
        try:
            _write(path, text)
        except OSError as e:
            raise StationError(f"cannot write {path}: {e.strerror or e}") from e
        written[key] = path
    return written
