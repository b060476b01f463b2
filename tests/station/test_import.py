"""`station import`: poses written by "another tool" in every convention import to the same dataset,
calibrate to the same result, and every bad row is refused naming its row and column."""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.export import T_to_urdf_origin
from calib.se3 import R_to_rotvec, inv
from station.calibrate import CalibrateOptions, calibrate_dataset
from station.dataset import load_dataset
from station.errors import DatasetError
from station.importer import POSES, ROTATIONS, ImportOptions, import_poses
from station.simdata import make_sim_dataset

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "fixtures" / "robots" / "ur5e.urdf"
STATION = [sys.executable, "-m", "station.cli"]


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    root = tmp_path_factory.mktemp("import")
    make_sim_dataset(root / "ds", robot="ur5e", seed=4, n_shots=16, images=False, pose_noise=(5e-6, 2e-5))
    return root, load_dataset(root / "ds")


def _export(ds, path: Path, *, fmt: str, rotation: str, pose: str, mm: bool, deg: bool, names: bool) -> None:
    """What another tool might write: an independent writer (scipy for quaternions, URDF rpy)."""
    joints = list(ds.robot.joints) if names else [f"q{i + 1}" for i in range(len(ds.robot.joints))]
    rot_cols = {"quat-wxyz": ["qw", "qx", "qy", "qz"], "quat-xyzw": ["qx", "qy", "qz", "qw"], "rotvec": ["rx", "ry", "rz"],
                "rpy": ["roll", "pitch", "yaw"], "matrix": [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]}[rotation]
    rows = []
    for s in ds.shots:
        T = s.T_board_camera if pose == "T_board_camera" else inv(s.T_board_camera)
        xyz = T[:3, 3] * (1e3 if mm else 1.0)
        q = np.degrees(s.q) if deg else s.q
        if rotation.startswith("quat"):
            x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
            if s.id % 2:  # -q is the same rotation: the importer must take either sign
                x, y, z, w = -x, -y, -z, -w
            r = [w, x, y, z] if rotation == "quat-wxyz" else [x, y, z, w]
        elif rotation == "rotvec":
            r = R_to_rotvec(T[:3, :3])
        elif rotation == "rpy":
            r = np.array(T_to_urdf_origin(T)[1])
        else:
            r = T[:3, :3].reshape(-1)
        if rotation in ("rotvec", "rpy") and deg:
            r = np.degrees(r)
        rows.append({"id": s.id, **dict(zip(joints, map(float, q), strict=True)), **dict(zip("xyz", map(float, xyz), strict=True)),
                     **dict(zip(rot_cols, map(float, r), strict=True)), "note": f"shot {s.id}"})
    if fmt == "csv":
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            for r in rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    else:
        # JSON with arrays for the joints and the position, flat keys for the rotation (both forms)
        out = [{"id": r["id"], "q": [r[j] for j in joints], "xyz": [r[c] for c in "xyz"],
                **{c: r[c] for c in rot_cols}} for r in rows]
        path.write_text(json.dumps({"shots": out}))


COMBOS = [
    (fmt, rot, pose, mm, deg)
    for fmt, rot, pose, (mm, deg) in itertools.product(("csv", "json"), ROTATIONS, POSES, ((False, False), (True, True)))
]


@pytest.mark.parametrize("fmt,rotation,pose,mm,deg", COMBOS)
def test_every_convention_imports_the_same_shots(original, tmp_path, fmt, rotation, pose, mm, deg):
    _, ds = original
    src = tmp_path / f"poses.{fmt}"
    _export(ds, src, fmt=fmt, rotation=rotation, pose=pose, mm=mm, deg=deg, names=(rotation != "rotvec"))
    opts = ImportOptions(rotation=rotation, pose=pose, length_unit="mm" if mm else "m", angle_unit="deg" if deg else "rad")
    res = import_poses(src, tmp_path / "imp", URDF, opts)
    imp = load_dataset(res.folder)
    assert res.n_shots == len(ds.shots) == len(imp.shots) and imp.robot.joints == ds.robot.joints
    # Default frames: the URDF's root and its `flange` link (calib.ik.default_frames).
    assert (imp.robot.base_frame, imp.robot.flange_frame) == ("base_link", "flange")
    for a, b in zip(ds.shots, imp.shots, strict=True):
        assert a.id == b.id
        np.testing.assert_allclose(b.q, a.q, atol=1e-12, rtol=0)
        np.testing.assert_allclose(b.T_board_camera, a.T_board_camera, atol=1e-12, rtol=0)
    assert imp.extra["import"]["rotation"] == rotation
    if fmt == "csv":
        assert imp.shots[3].extra["import_extra"] == {"note": "shot 3"}


@pytest.mark.parametrize("rotation", ROTATIONS)
def test_imported_poses_calibrate_to_the_same_result(original, tmp_path, rotation):
    _root, ds = original
    pose, mm = (POSES[ROTATIONS.index(rotation) % 2], rotation in ("rpy", "matrix"))
    src = tmp_path / "poses.csv"
    _export(ds, src, fmt="csv", rotation=rotation, pose=pose, mm=mm, deg=mm, names=True)
    import_poses(src, tmp_path / "imp", URDF, ImportOptions(rotation=rotation, pose=pose,
                                                          length_unit="mm" if mm else "m", angle_unit="deg" if mm else "rad"),
                 base_frame=ds.robot.base_frame, flange_frame=ds.robot.flange_frame)
    opts = CalibrateOptions(compare=False)
    ref = calibrate_dataset(ds, opts)
    got = calibrate_dataset(tmp_path / "imp", opts)
    np.testing.assert_allclose(got.chosen.x, ref.chosen.x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got.chosen.T_board_base, ref.chosen.T_board_base, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got.chosen.T_flange_camera, ref.chosen.T_flange_camera, atol=1e-9, rtol=0)
    assert got.verification_ids == ref.verification_ids


def _table(tmp_path, rows: list[dict], name="bad.csv") -> Path:
    p = tmp_path / name
    with open(p, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return p


GOOD = {"q1": "0.1", "q2": "-1.5", "q3": "1.2", "q4": "-1.0", "q5": "1.4", "q6": "0.2",
        "x": "0.1", "y": "0.05", "z": "-0.25", "qw": "1", "qx": "0", "qy": "0", "qz": "0"}


@pytest.mark.parametrize("change,where,what", [
    ({"q3": "abc"}, "row 2 (line 3), column q3", "not a number"),
    ({"x": ""}, "row 2 (line 3), column x", "not a number"),
    ({"z": "nan"}, "row 2 (line 3), column z", "not a finite number"),
    ({"qw": "2"}, "row 2 (line 3), column qw/qx/qy/qz", "quaternion norm 2 is not 1"),
    ({"q3": "200"}, "row 2 (line 3), column q3", "outside the limits of elbow_joint"),
])
def test_bad_rows_are_refused_naming_row_and_column(tmp_path, change, where, what):
    src = _table(tmp_path, [GOOD, {**GOOD, **change}, GOOD])
    with pytest.raises(DatasetError) as e:
        import_poses(src, tmp_path / "imp", URDF)
    assert f"{src} {where}: " in str(e.value) and what in str(e.value), str(e.value)
    assert not (tmp_path / "imp").exists()  # nothing written


def test_more_refusals(tmp_path):
    def refuse(rows, match, **kw):
        src = _table(tmp_path, rows)
        with pytest.raises(DatasetError, match=match):
            import_poses(src, tmp_path / "imp", URDF, ImportOptions(**kw))

    no_qz = {k: v for k, v in GOOD.items() if k != "qz"}
    refuse([no_qz], r"row 1 \(line 2\), column qz: missing")
    refuse([{**GOOD, "id": "1"}, {**GOOD, "id": "1"}], r"row 2 \(line 3\), column id: shot id 1 repeats row 1")
    refuse([{**GOOD, "id": "-3"}], r"row 1 \(line 2\), column id: expected a non-negative integer")
    m = {k: v for k, v in GOOD.items() if not k.startswith("q") or k[1:].isdigit()}
    m.update({f"r{i}{j}": ("1" if i == j else "0") for i in (1, 2, 3) for j in (1, 2, 3)})
    refuse([m, {**m, "r12": "0.5"}], r"row 2 \(line 3\), column r11..r33: not a rotation matrix", rotation="matrix")
    refuse([{**GOOD, "q1": "10"}], r"outside the limits.*degrees\? use --joint-unit deg")
    p = tmp_path / "short.csv"
    p.write_text("q1,q2\n1\n")
    with pytest.raises(DatasetError, match=r"short.csv row 1 \(line 2\): 1 values for 2 columns"):
        import_poses(p, tmp_path / "imp", URDF)
    j = tmp_path / "bad.json"
    j.write_text(json.dumps([{"q": [0.1, -1.5, 1.2, -1.0, 1.4, 0.2], "xyz": [0.1, 0.0], "quat": [1, 0, 0, 0]}]))
    with pytest.raises(DatasetError, match=r"bad.json row 1, column xyz: expected a list of 3 numbers"):
        import_poses(j, tmp_path / "imp", URDF)
    j.write_text(json.dumps([{"q": [0.1, -1.5, 1.2, -1.0, 1.4, "x"], "xyz": [0.1, 0.0, 0.2], "quat": [1, 0, 0, 0]}]))
    with pytest.raises(DatasetError, match=r"bad.json row 1, column q\[5\]: not a number"):
        import_poses(j, tmp_path / "imp", URDF)
    with pytest.raises(DatasetError, match="unknown rotation 'euler'"):
        ImportOptions(rotation="euler")


def test_refusals_verbatim(tmp_path):
    """Whole messages, as users read them (pins each input check of import_poses)."""
    def message(call) -> str:
        with pytest.raises(DatasetError) as e:
            call()
        return str(e.value)

    src = _table(tmp_path, [GOOD, {**GOOD, "q3": "200"}])
    assert message(lambda: import_poses(src, tmp_path / "imp", URDF)) == (
        f"{src} row 2 (line 3), column q3: 200 rad is outside the limits of elbow_joint [-3.1416, 3.1416]"
        " (degrees? use --joint-unit deg)")
    assert message(lambda: import_poses(src, tmp_path / "imp", URDF, ImportOptions(joint_unit="deg"))) == (
        f"{src} row 2 (line 3), column q3: 3.49066 rad is outside the limits of elbow_joint [-3.1416, 3.1416]")
    assert message(lambda: import_poses(src, tmp_path / "imp", URDF, ImportOptions(joint_columns=("q1", "q2")))) == (
        "2 joint columns given (q1, q2) for the 6 joints of base_link -> flange (shoulder_pan_joint, "
        "shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint)")
    src = _table(tmp_path, [{**GOOD, "id": "4"}, {**GOOD, "id": "4"}])
    assert message(lambda: import_poses(src, tmp_path / "imp", URDF)) == (
        f"{src} row 2 (line 3), column id: shot id 4 repeats row 1")
    src = _table(tmp_path, [{**GOOD, "id": "1.5"}])
    assert message(lambda: import_poses(src, tmp_path / "imp", URDF)) == (
        f"{src} row 1 (line 2), column id: expected a non-negative integer, got '1.5'")
    j = tmp_path / "ids.json"
    j.write_text(json.dumps([{"q": [0.1, -1.5, 1.2, -1.0, 1.4, 0.2], "xyz": [0.1, 0.0, 0.2], "quat": [1, 0, 0, 0],
                              "id": True}]))
    assert message(lambda: import_poses(j, tmp_path / "imp", URDF)) == (
        f"{j} row 1, column id: expected a non-negative integer, got True")
    empty = tmp_path / "empty.csv"
    empty.write_text("q1,q2\n")
    assert message(lambda: import_poses(empty, tmp_path / "imp", URDF)) == f"{empty}: no rows"
    (tmp_path / "held").mkdir()
    (tmp_path / "held" / "dataset.json").write_text("{}")
    assert message(lambda: import_poses(src, tmp_path / "held", URDF)) == (
        f"{tmp_path / 'held'}: already holds a dataset (overwrite it with --overwrite)")


def test_cli_imports_the_fixture_and_refuses_in_one_line(tmp_path):
    fx = ROOT / "fixtures" / "imports"
    r = subprocess.run(STATION + ["import", str(fx / "ur5e_poses.csv"), "--urdf", str(URDF), "--out", str(tmp_path / "a"),
                                  "--rotation", "quat-xyzw", "--pose", "T_camera_board", "--length-unit", "mm"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "20 shots" in r.stdout, r.stderr
    r = subprocess.run(STATION + ["import", str(fx / "ur5e_poses.json"), "--urdf", str(URDF), "--out", str(tmp_path / "b"),
                                  "--rotation", "rpy", "--angle-unit", "deg"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = load_dataset(tmp_path / "a"), load_dataset(tmp_path / "b")
    for sa, sb in zip(a.shots, b.shots, strict=True):  # the two example files hold the same shots
        np.testing.assert_allclose(sa.T_board_camera, sb.T_board_camera, atol=1e-9)
        np.testing.assert_allclose(sa.q, sb.q, atol=1e-12)
    # Quaternion columns read as a rotation vector: refused, naming the missing column.
    r = subprocess.run(STATION + ["import", str(fx / "ur5e_poses.csv"), "--urdf", str(URDF), "--out", str(tmp_path / "c"),
                                  "--rotation", "rotvec"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "row 1 (line 2), column rx: missing" in r.stderr and not (tmp_path / "c").exists()


def test_eye_to_hand_poses_import_as_version_2_and_calibrate_like_the_original(tmp_path):
    """A fixed camera's tracker output (the board on the flange, T_camera_board) imported with
    --mount eye-to-hand: a station.dataset/2 folder that calibrates exactly as the original."""
    make_sim_dataset(tmp_path / "ds", robot="ur5e", seed=4, n_shots=14, images=False, pose_noise=(5e-6, 2e-5),
                     mount="eye-to-hand", standoff_m=0.3)
    ds = load_dataset(tmp_path / "ds")
    src = tmp_path / "tracker.csv"
    _export(ds, src, fmt="csv", rotation="rotvec", pose="T_camera_board", mm=True, deg=False, names=True)
    from station import cli

    assert cli.run(["import", str(src), "--urdf", str(URDF), "--out", str(tmp_path / "imp"), "--rotation", "rotvec",
                    "--pose", "T_camera_board", "--length-unit", "mm", "--mount", "eye-to-hand",
                    "--flange-frame", "tool0"]) == 0
    imp = load_dataset(tmp_path / "imp")
    assert imp.mount == "eye-to-hand" and json.loads((tmp_path / "imp" / "dataset.json").read_text())["format"] == \
        "station.dataset/2"
    opts = CalibrateOptions(compare=False)
    ref, got = calibrate_dataset(ds, opts), calibrate_dataset(imp, opts)
    assert got.model.mount == "eye-to-hand"
    np.testing.assert_allclose(got.chosen.x, ref.chosen.x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got.chosen.T_board_base, ref.chosen.T_board_base, atol=1e-9, rtol=0)  # T_camera_base
    np.testing.assert_allclose(got.chosen.T_flange_camera, ref.chosen.T_flange_camera, atol=1e-9, rtol=0)  # T_flange_board
    # imported as eye-in-hand, the same poses fit no eye-in-hand model: refused, not calibrated
    import_poses(src, tmp_path / "wrong", URDF, ImportOptions(rotation="rotvec", pose="T_camera_board", length_unit="mm"),
                 flange_frame="tool0")
    from station.errors import CalibrationError

    with pytest.raises(CalibrationError):
        calibrate_dataset(tmp_path / "wrong", opts)
