"""station.dataset: the station.dataset/1 folder format — round trips, validation messages,
crash tolerance, fingerprints, resuming and atomic writes, all checked on real files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.se3 import exp6
from station.dataset import (
    FORMAT,
    RobotInfo,
    Shot,
    create_dataset,
    load_dataset,
    open_for_append,
)
from station.errors import DatasetError, StationError

ROOT = Path(__file__).resolve().parents[2]
UR5E = ROOT / "fixtures" / "robots" / "ur5e.urdf"
JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
ROBOT = RobotInfo(Path("ur5e.urdf"), "base_link", "tool0", JOINTS)
W, H = 64, 48
CAMERA = CameraModel(
    W, H, np.array([[70.1, 0.0, 31.7], [0.0, 70.3, 23.2], [0.0, 0.0, 1.0]]), np.array([0.1, -0.2, 1e-3, -2e-3, 0.05])
)
BOARD = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100", False)
Q = [0.1, -1.2, 1.3, -0.4, 1.5, 0.25]


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W), dtype=np.uint8)


def _make(tmp_path: Path, n_img: int = 2, n_pose: int = 1, **extra) -> Path:
    """A valid dataset with n_img image shots then n_pose measured-pose shots."""
    folder = tmp_path / "ds"
    with create_dataset(folder, ROBOT, CAMERA, BOARD, extra or {"station": "lab-1"}, urdf_source=UR5E) as w:
        for i in range(n_img):
            rel = w.save_image(i, _image(i))
            w.append(Shot(i, np.array(Q) + 0.01 * i, rel, None, {"temperature_C": 21.0 + i}))
        for k in range(n_pose):
            i = n_img + k
            w.append(Shot(i, np.array(Q) - 0.01 * k, None, exp6([0.1, 0.2, 0.5, 0.01 * k, 0.2, 0.3])))
    return folder


def _meta(folder: Path) -> dict:
    return json.loads((folder / "dataset.json").read_text())


def _write_meta(folder: Path, meta: dict) -> None:
    (folder / "dataset.json").write_text(json.dumps(meta, indent=1))


def _lines(folder: Path) -> list[dict]:
    return [json.loads(ln) for ln in (folder / "shots.jsonl").read_text().splitlines() if ln.strip()]


def _write_lines(folder: Path, objs: list) -> None:
    (folder / "shots.jsonl").write_text("".join((o if isinstance(o, str) else json.dumps(o)) + "\n" for o in objs))


# -- round trip -------------------------------------------------------------------------------------


def test_round_trip_keeps_everything(tmp_path):
    plan = {"views": np.arange(6).reshape(2, 3), "seed": 7}
    folder = tmp_path / "ds"
    T = exp6([0.1, -0.2, 0.4, 0.3, -0.1, 0.2])
    with create_dataset(
        folder, ROBOT, CAMERA, BOARD, {"operator": "ada", "hand_eye_guess": np.eye(4)}, urdf_source=UR5E
    ) as w:
        rel = w.save_image(0, _image(0))
        assert rel == Path("images/000000.png")
        q0 = np.array([0.1 + 1e-13, -1.0 / 3.0, 2.0 ** -40, 0.0, -np.pi, 1.23456789012345678])
        w.append(Shot(0, q0, rel, None, {"temperature_C": 21.25, "t_s": 1712.5}))
        w.append(Shot(1, np.array(Q), None, T, {"note": "tracker"}))
        w.update_extra("plan", plan)
    assert (folder / "ur5e.urdf").read_bytes() == UR5E.read_bytes()

    ds = load_dataset(folder)
    assert ds.warnings == ()
    assert ds.robot == ROBOT
    assert ds.camera.width == W and ds.camera.height == H
    np.testing.assert_array_equal(ds.camera.K, CAMERA.K)
    np.testing.assert_array_equal(ds.camera.dist, CAMERA.dist)
    assert ds.board == BOARD
    assert dict(ds.extra) == {"operator": "ada", "hand_eye_guess": np.eye(4).tolist(), "plan": {"views": [[0, 1, 2], [3, 4, 5]], "seed": 7}}
    s0, s1 = ds.shots
    assert s0.id == 0 and s0.image == Path("images/000000.png") and s0.T_board_camera is None
    np.testing.assert_array_equal(s0.q, q0)  # bit-exact: floats are written with repr
    assert dict(s0.extra) == {"temperature_C": 21.25, "t_s": 1712.5}
    assert s1.image is None and dict(s1.extra) == {"note": "tracker"}
    np.testing.assert_array_equal(s1.T_board_camera, T)
    np.testing.assert_array_equal(cv2.imread(str(ds.image_path(s0)), cv2.IMREAD_UNCHANGED), _image(0))
    assert ds.urdf_text() == UR5E.read_text()
    assert ds.q_matrix().shape == (2, 6)
    assert json.loads((folder / "dataset.json").read_text())["format"] == FORMAT


def test_measured_pose_dataset_needs_no_camera_or_board(tmp_path):
    folder = tmp_path / "ds"
    with create_dataset(folder, ROBOT, None, None, {}, urdf_source=UR5E) as w:
        w.append(Shot(0, np.array(Q), None, np.eye(4)))
        with pytest.raises(DatasetError, match="carries an image but the dataset has no camera/board"):
            (folder / "x.png").write_bytes(b"")
            w.append(Shot(1, np.array(Q), Path("x.png"), None))
    ds = load_dataset(folder)
    assert ds.camera is None and ds.board is None and len(ds.shots) == 1
    assert set(_meta(folder)) == {"format", "robot"}


def test_unknown_keys_survive_update_extra(tmp_path):
    folder = _make(tmp_path)
    meta = _meta(folder)
    meta["camera"]["serial"] = "OAK-123"  # hand-added inside a block
    meta["driver_versions"] = {"ur_rtde": "1.6.5"}
    _write_meta(folder, meta)
    with open_for_append(folder) as w:
        w.update_extra("plan", [1, 2, 3])
    meta2 = _meta(folder)
    assert meta2["camera"]["serial"] == "OAK-123"
    assert meta2["driver_versions"] == {"ur_rtde": "1.6.5"}
    assert meta2["plan"] == [1, 2, 3]
    assert load_dataset(folder).extra["driver_versions"] == {"ur_rtde": "1.6.5"}
    assert not [p for p in folder.iterdir() if ".tmp" in p.name]


def test_update_extra_refuses_reserved_keys_and_nan(tmp_path):
    folder = _make(tmp_path)
    with open_for_append(folder) as w:
        for key in ("format", "robot", "camera", "board"):
            with pytest.raises(DatasetError, match="reserved"):
                w.update_extra(key, 1)
        with pytest.raises(DatasetError, match="cannot be written as JSON"):
            w.update_extra("bad", float("nan"))
    assert "bad" not in _meta(folder)


# -- validation: dataset.json ----------------------------------------------------------------------


def _expect(folder: Path, *parts: str, check_images: bool = True) -> str:
    with pytest.raises(DatasetError) as ei:
        load_dataset(folder, check_images=check_images)
    msg = str(ei.value)
    for p in parts:
        assert p in msg, f"{p!r} not in {msg!r}"
    assert isinstance(ei.value, StationError)
    assert "\n" not in msg
    return msg


def test_missing_files(tmp_path):
    folder = _make(tmp_path)
    (folder / "shots.jsonl").unlink()
    _expect(folder, str(folder / "shots.jsonl"), "missing file")
    (folder / "dataset.json").unlink()
    _expect(folder, str(folder / "dataset.json"), "missing file")
    _expect(tmp_path / "nowhere", "nowhere", "not found")


def test_bad_json_names_file_and_line(tmp_path):
    folder = _make(tmp_path)
    text = (folder / "dataset.json").read_text().splitlines()
    text[3] = text[3] + " oops"
    (folder / "dataset.json").write_text("\n".join(text))
    _expect(folder, "dataset.json line 4: bad JSON")


def _mutate_meta(tmp_path, fn) -> Path:
    folder = _make(tmp_path)
    meta = _meta(folder)
    fn(meta)
    _write_meta(folder, meta)
    return folder


@pytest.mark.parametrize(
    "fn,parts",
    [
        (lambda m: m.update(format="station.dataset/3"), ["field format", "expected 'station.dataset/1'", "station.dataset/3"]),
        # version 2 says its mount: one without the block is not taken for eye-in-hand
        (lambda m: m.update(format="station.dataset/2"), ["field mount", "missing", "station.dataset/2"]),
        (lambda m: m.pop("format"), ["field format: missing"]),
        (lambda m: m.pop("robot"), ["field robot: missing"]),
        (lambda m: m["robot"].pop("joints"), ["field robot.joints: missing"]),
        (lambda m: m["robot"].update(urdf="/abs/ur5e.urdf"), ["field robot.urdf", "must be a path relative"]),
        (lambda m: m["robot"].update(urdf="other.urdf"), ["field robot.urdf", "other.urdf not found"]),
        (lambda m: m["robot"]["joints"].__setitem__(2, "elbow"), ["field robot.joints[2]: 'elbow' is not a joint of ur5e.urdf"]),
        (
            lambda m: m["robot"]["joints"].__setitem__(slice(1, 3), ["elbow_joint", "shoulder_lift_joint"]),
            ["field robot.joints[1]", "out of chain order"],
        ),
        (lambda m: m["robot"]["joints"].pop(), ["field robot.joints: lacks 'wrist_3_joint'"]),
        (lambda m: m["robot"]["joints"].append("flange-tool0"), ["field robot.joints[6]", "is a fixed joint"]),
        (lambda m: m["robot"]["joints"].append("elbow_joint"), ["field robot.joints[6]", "listed twice"]),
        (lambda m: m["robot"].update(flange_frame="hand"), ["field robot.flange_frame: 'hand' is not a link of ur5e.urdf"]),
        (
            lambda m: m["robot"].update(base_frame="forearm_link", flange_frame="upper_arm_link"),
            ["field robot.flange_frame", "not below base_frame 'forearm_link'", "no kinematic chain joins them"],
        ),
        (
            lambda m: m["robot"].update(flange_frame="forearm_link"),
            ["field robot.joints[3]: 'wrist_1_joint' is not on the base_link -> forearm_link chain"],
        ),
        (lambda m: m["camera"]["K"][1].__setitem__(1, float("inf")), ["field camera.K[1][1]: non-finite number inf"]),
        (lambda m: m["camera"]["K"].pop(), ["field camera.K: expected a 3x3 nested list, got shape 2x3"]),
        (lambda m: m["camera"].update(dist=[0.0] * 6), ["field camera.dist: has 6 coefficients", "4, 5, 8, 12 or 14"]),
        (lambda m: m["camera"].update(width=0), ["field camera.width: must be >= 1"]),
        (lambda m: m["camera"].update(height=48.5), ["field camera.height: expected an integer"]),
        (lambda m: m["board"].update(dictionary="DICT_5X5_1001"),
         ["field board.dictionary", "unknown OpenCV ArUco dictionary", "DICT_5X5_1001"]),
        (lambda m: m["board"].update(kind="circles"), ["field board.kind", "circles"]),
        (lambda m: m["board"].update(square_m=20.0), ["field board.square_m", "metres expected"]),
        (lambda m: m["board"].update(marker_m=0.02), ["field board.marker_m", "smaller than square_m"]),
        (lambda m: m["board"].update(squares=[11]), ["field board.squares", "[columns, rows]"]),
        (lambda m: m["board"].pop("legacy"), ["field board.legacy: missing"]),
        (lambda m: m["board"].update(legacy="no"), ["field board.legacy: expected true or false"]),
        (lambda m: m.pop("camera"), ["dataset.json, field camera: missing, but", "shots.jsonl line 1 (shot 0) carries an image"]),
    ],
)
def test_dataset_json_errors(tmp_path, fn, parts):
    folder = _mutate_meta(tmp_path, fn)
    _expect(folder, str(folder / "dataset.json"), *parts)


def test_broken_urdf_is_reported(tmp_path):
    folder = _make(tmp_path)
    (folder / "ur5e.urdf").write_text("<robot name='x'><link name='a'/>")
    _expect(folder, "dataset.json, field robot.urdf", "does not load as a URDF")


# -- validation: shots.jsonl -----------------------------------------------------------------------


def _mutate_line(tmp_path, index: int, fn) -> Path:
    folder = _make(tmp_path)
    objs = _lines(folder)
    r = fn(objs[index])  # mutates in place; a returned list replaces the line
    if isinstance(r, list):
        objs[index] = r
    _write_lines(folder, objs)
    return folder


@pytest.mark.parametrize(
    "index,fn,parts",
    [
        (1, lambda o: o["q"].pop(), ["line 2, field q: has 5 values but robot.joints lists 6 joints"]),
        (1, lambda o: o["q"].append(0.0), ["line 2, field q: has 7 values"]),
        (0, lambda o: o.pop("q") and None, ["line 1, field q: missing"]),
        (0, lambda o: o.pop("id"), ["line 1, field id: missing"]),
        (0, lambda o: o.update(id="3"), ["line 1, field id: expected an integer"]),
        (0, lambda o: o.update(id=-1), ["line 1, field id: must be >= 0"]),
        (0, lambda o: o["q"].__setitem__(3, float("nan")), ["line 1, field q[3]: non-finite number nan"]),
        (0, lambda o: o["q"].__setitem__(3, "1.0"), ["line 1, field q[3]: expected a number"]),
        (2, lambda o: o.update(T_board_camera=o["T_board_camera"][:3]),
         ["line 3, field T_board_camera: expected a 4x4 nested list, got shape 3x4"]),
        (2, lambda o: o["T_board_camera"][0].__setitem__(0, 1.5), ["line 3, field T_board_camera: not a rigid transform"]),
        (2, lambda o: o["T_board_camera"][2].__setitem__(3, float("-inf")), ["line 3, field T_board_camera[2][3]: non-finite"]),
        (0, lambda o: o.update(T_board_camera=np.eye(4).tolist()), ["line 1, field image/T_board_camera", "not both"]),
        (0, lambda o: o.pop("image") and None, ["line 1, field image/T_board_camera", "must carry an image or"]),
        (1, lambda o: o.update(image="images/missing.png"), ["line 2, field image", "missing.png not found"]),
        (1, lambda o: o.update(image="../outside.png"), ["line 2, field image", "must be a path relative"]),
        (1, lambda o: o.update(id=0), ["line 2, field id: duplicate shot id 0 (first on line 1)"]),
        (1, lambda o: [1, 2], ["line 2: expected a JSON object"]),
    ],
)
def test_shot_line_errors(tmp_path, index, fn, parts):
    folder = _mutate_line(tmp_path, index, fn)
    _expect(folder, str(folder / "shots.jsonl"), *parts)


@pytest.mark.parametrize(
    "index,fn,tail",
    [
        (0, lambda o: o.update(q=1.5), "line 1, field q: expected a list of joint positions (rad), got 1.5"),
        (1, lambda o: o.update(image=""), 'line 2, field image: expected a relative path string, got ""'),
        (1, lambda o: o.update(image=7), "line 2, field image: expected a relative path string, got 7"),
        (0, lambda o: o.update(T_board_camera=np.eye(4).tolist()),
         "line 1, field image/T_board_camera: a shot carries either an image or a measured T_board_camera, not both"),
        (0, lambda o: o.pop("image") and None,
         "line 1, field image/T_board_camera: a shot must carry an image or a measured T_board_camera"),
        (2, lambda o: o.update(T_board_camera=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.5, 0, 0, 1]]),
         "line 3, field T_board_camera: not a rigid transform (|R^T R - I| = 0, det R = 1, last row [0.5, 0.0, 0.0, 1.0])"),
        (1, lambda o: '"just a string"', 'line 2: expected a JSON object, got "just a string"'),
    ],
)
def test_shot_line_messages_verbatim(tmp_path, index, fn, tail):
    """The whole message after the file name, as users read it (pins each shot field's check)."""
    folder = _make(tmp_path)
    objs = _lines(folder)
    r = fn(objs[index])
    if isinstance(r, str):
        objs[index] = r
    _write_lines(folder, objs)
    assert _expect(folder) == f"{folder / 'shots.jsonl'} {tail}"


def test_image_shot_without_camera_names_both_files(tmp_path):
    folder = _mutate_meta(tmp_path, lambda m: m.pop("board"))
    assert _expect(folder) == (f"{folder / 'dataset.json'}, field board: missing, but {folder / 'shots.jsonl'} "
                               "line 1 (shot 0) carries an image")


def test_degrees_instead_of_radians_is_named(tmp_path):
    folder = _make(tmp_path, n_img=2, n_pose=5)
    objs = _lines(folder)
    objs[6]["q"][2] = 95.0
    _write_lines(folder, objs)
    msg = _expect(folder)
    assert msg.endswith(
        "shots.jsonl line 7, field q[2]: 95.0 is outside the joint limits of elbow_joint [-3.1416, 3.1416] rad"
        " — were degrees written instead of radians?"
    )
    assert msg.startswith(str(folder / "shots.jsonl"))


def test_unreadable_image(tmp_path):
    folder = _make(tmp_path)
    (folder / "images" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    _expect(folder, "shots.jsonl line 2, field image", "cannot be read as an image (cv2.imread failed)")
    assert len(load_dataset(folder, check_images=False).shots) == 3  # only existence is checked


def test_image_of_the_wrong_size(tmp_path):
    folder = _make(tmp_path)
    cv2.imwrite(str(folder / "images" / "000000.png"), np.zeros((10, 10), np.uint8))
    _expect(folder, "shots.jsonl line 1, field image", "is 10x10 px but camera is 64x48")


def test_bad_middle_line_is_an_error_even_without_newline_at_end(tmp_path):
    folder = _make(tmp_path)
    text = (folder / "shots.jsonl").read_text().splitlines()
    text[1] = text[1][: len(text[1]) // 2]
    (folder / "shots.jsonl").write_text("\n".join(text))  # last line has no newline but is fine
    _expect(folder, "shots.jsonl line 2: bad JSON")


# -- crash tolerance ---------------------------------------------------------------------------------


def test_truncated_last_line_is_skipped_with_a_warning_and_repaired_on_resume(tmp_path):
    folder = _make(tmp_path)
    with open(folder / "shots.jsonl", "ab") as f:
        f.write(b'{"id":3,"q":[0.1,-1.2,1.3,-0.4,1.5,0.2')  # a writer killed mid-line
    ds = load_dataset(folder)
    assert [s.id for s in ds.shots] == [0, 1, 2]
    assert len(ds.warnings) == 1 and "shots.jsonl line 4" in ds.warnings[0] and "truncated" in ds.warnings[0]
    with open_for_append(folder) as w:
        assert any("removed the truncated last line" in x for x in w.warnings)
        assert w.next_id == 3
        w.append(Shot(w.next_id, np.array(Q), None, np.eye(4)))
    ds = load_dataset(folder)
    assert [s.id for s in ds.shots] == [0, 1, 2, 3] and ds.warnings == ()


def test_complete_last_line_without_newline_is_kept(tmp_path):
    folder = _make(tmp_path)
    raw = (folder / "shots.jsonl").read_bytes()
    (folder / "shots.jsonl").write_bytes(raw.rstrip(b"\n"))
    assert len(load_dataset(folder).shots) == 3
    with open_for_append(folder) as w:
        w.append(Shot(3, np.array(Q), None, np.eye(4)))
    assert [s.id for s in load_dataset(folder).shots] == [0, 1, 2, 3]


_KILL_SCRIPT = r"""
import sys, numpy as np
from pathlib import Path
from station.dataset import RobotInfo, Shot, create_dataset
robot = RobotInfo(Path("ur5e.urdf"), "base_link", "tool0", tuple(sys.argv[3].split(",")))
w = create_dataset(Path(sys.argv[1]), robot, None, None, {}, urdf_source=Path(sys.argv[2]))
print("ready", flush=True)
i = 0
while True:
    w.append(Shot(i, np.full(6, 0.001 * (i % 1000)), None, np.eye(4), {"pad": "x" * 3000}))
    i += 1
"""


def test_killed_writer_leaves_a_loadable_dataset(tmp_path):
    folder = tmp_path / "ds"
    p = subprocess.Popen(
        [sys.executable, "-c", _KILL_SCRIPT, str(folder), str(UR5E), ",".join(JOINTS)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    ds = load_dataset(folder)
    ids = [s.id for s in ds.shots]
    assert ids == list(range(len(ids))) and len(ids) > 0
    with open_for_append(folder) as w:
        assert w.next_id == len(ids)


# -- fingerprint, resume, writer rules ---------------------------------------------------------------


def test_fingerprint_changes_with_one_image_byte(tmp_path):
    folder = _make(tmp_path)
    f1 = load_dataset(folder).fingerprint()
    assert f1 == load_dataset(folder).fingerprint() and len(f1) == 64
    img = folder / "images" / "000001.png"
    data = bytearray(img.read_bytes())
    data[-20] ^= 0x01
    img.write_bytes(bytes(data))
    assert load_dataset(folder, check_images=False).fingerprint() != f1
    img.write_bytes(bytes(data[:-20]) + bytes([data[-20] ^ 0x01]) + bytes(data[-19:]))
    assert load_dataset(folder).fingerprint() == f1
    # ... and with a byte of shots.jsonl, dataset.json or the URDF copy.
    for name in ("shots.jsonl", "dataset.json", "ur5e.urdf"):
        p = folder / name
        raw = p.read_bytes()
        p.write_bytes(raw + b"\n")
        assert load_dataset(folder).fingerprint() != f1, name
        p.write_bytes(raw)


def test_append_after_reopen_continues_ids(tmp_path):
    folder = _make(tmp_path, n_img=2, n_pose=1)
    with open_for_append(folder) as w:
        assert w.ids == {0, 1, 2} and w.next_id == 3
        with pytest.raises(DatasetError, match="id 1 is already recorded"):
            w.append(Shot(1, np.array(Q), None, np.eye(4)))
        with pytest.raises(DatasetError, match="shot 2 is already recorded; its image must not change"):
            w.save_image(2, _image(9))
        rel = w.save_image(w.next_id, _image(3))
        w.append(Shot(3, np.array(Q), rel, None))
        assert w.next_id == 4
    ds = load_dataset(folder)
    assert [s.id for s in ds.shots] == [0, 1, 2, 3]
    np.testing.assert_array_equal(cv2.imread(str(ds.image_path(ds.shots[3])), cv2.IMREAD_UNCHANGED), _image(3))


def test_one_writer_at_a_time(tmp_path):
    folder = _make(tmp_path)
    with open_for_append(folder):
        with pytest.raises(DatasetError, match="already open for writing"):
            open_for_append(folder)
    open_for_append(folder).close()  # released


def test_append_validates_before_writing(tmp_path):
    folder = _make(tmp_path)
    before = (folder / "shots.jsonl").read_bytes()
    with open_for_append(folder) as w:
        q = np.array(Q)
        q[2] = 95.0
        with pytest.raises(DatasetError, match=r"shots.jsonl, shot 3, field q\[2\]: 95.0 is outside the joint limits of elbow_joint"):
            w.append(Shot(3, q, None, np.eye(4)))
        with pytest.raises(DatasetError, match="has 5 values"):
            w.append(Shot(3, q[:5], None, np.eye(4)))
        with pytest.raises(DatasetError, match="not found"):
            w.append(Shot(3, np.array(Q), Path("images/000003.png"), None))
        with pytest.raises(DatasetError, match="cannot be written as JSON"):
            w.append(Shot(3, np.array(Q), None, np.eye(4), {"obj": object()}))
    assert (folder / "shots.jsonl").read_bytes() == before
    with pytest.raises(DatasetError, match="exactly one of image or T_board_camera"):
        Shot(3, np.array(Q), None, None)
    with pytest.raises(DatasetError, match="rigid"):
        Shot(3, np.array(Q), None, 2 * np.eye(4))


def test_create_refuses_to_overwrite_unless_asked(tmp_path):
    folder = _make(tmp_path)
    with pytest.raises(DatasetError, match="already holds a dataset; pass overwrite=True"):
        create_dataset(folder, ROBOT, CAMERA, BOARD, {}, urdf_source=UR5E)
    assert len(load_dataset(folder).shots) == 3
    create_dataset(folder, ROBOT, CAMERA, BOARD, {"fresh": True}, urdf_source=UR5E, overwrite=True).close()
    ds = load_dataset(folder)
    assert ds.shots == () and ds.extra == {"fresh": True} and not (folder / "images").exists()


def test_create_validates_robot_against_the_urdf(tmp_path):
    bad = RobotInfo(Path("ur5e.urdf"), "base_link", "tool0", JOINTS[::-1])
    with pytest.raises(DatasetError, match="out of chain order"):
        create_dataset(tmp_path / "ds", bad, CAMERA, BOARD, {}, urdf_source=UR5E)
    assert not (tmp_path / "ds").exists()
    with pytest.raises(DatasetError, match="reserved"):
        create_dataset(tmp_path / "ds", ROBOT, CAMERA, BOARD, {"board": 1}, urdf_source=UR5E)


# -- atomic image writes -----------------------------------------------------------------------------


def test_save_image_is_atomic(tmp_path, monkeypatch):
    folder = tmp_path / "ds"
    w = create_dataset(folder, ROBOT, CAMERA, BOARD, {}, urdf_source=UR5E)
    rel = w.save_image(5, _image(1))
    final = folder / rel
    good = final.read_bytes()
    assert sorted(p.name for p in final.parent.iterdir()) == ["000005.png"]  # no temp left behind

    # A crash between writing and renaming leaves the previous file untouched and no temp file.
    import station.dataset as mod

    def boom(*a, **k):
        raise KeyboardInterrupt("killed before rename")

    monkeypatch.setattr(mod.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        w.save_image(5, _image(2))
    monkeypatch.undo()
    assert final.read_bytes() == good
    assert sorted(p.name for p in final.parent.iterdir()) == ["000005.png"]

    # The bytes only ever appear under the final name complete: the temp name is distinct and in
    # the same folder (so rename is atomic), and the final file decodes.
    seen = []
    real_imwrite = cv2.imwrite

    def spy(path, img, *a):
        seen.append(Path(path))
        assert not Path(path).exists()
        return real_imwrite(path, img, *a)

    monkeypatch.setattr(mod.cv2, "imwrite", spy)
    w.save_image(6, _image(3))
    assert seen[0].parent == final.parent and seen[0].name != "000006.png" and not seen[0].exists()
    np.testing.assert_array_equal(cv2.imread(str(folder / "images/000006.png"), cv2.IMREAD_UNCHANGED), _image(3))

    with pytest.raises(DatasetError, match="image is 10x10 px but camera is 64x48"):
        w.save_image(7, np.zeros((10, 10), np.uint8))
    with pytest.raises(DatasetError, match="uint8/uint16"):
        w.save_image(7, np.zeros((H, W), np.float32))
    w.close()
