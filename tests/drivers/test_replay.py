"""The replay camera on tiny generated images: folders, datasets, and every way it can run dry."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.board import BoardSpec
from calib.camera import CameraModel
from drivers.errors import DriverError
from drivers.protocols import Camera, CameraSettings
from drivers.registry import open_camera
from drivers.replay import ReplayCamera, parse_camera_block

W, H = 8, 6
CAMERA_BLOCK = {
    "width": W,
    "height": H,
    "K": [[10.0, 0.0, 3.5], [0.0, 10.5, 2.5], [0.0, 0.0, 1.0]],
    "dist": [0.01, -0.02, 0.0001, -0.0002, 0.003],
}


def _img(value: int, colour: bool = True) -> np.ndarray:
    img = np.full((H, W, 3) if colour else (H, W), value, np.uint8)
    img[0, 0] = 255 - value  # not a flat image, so a wrong decode would show
    return img


def _write(path: Path, img: np.ndarray, mtime: float | None = None) -> None:
    assert cv2.imwrite(str(path), img)
    if mtime is not None:
        os.utime(path, (mtime, mtime))


@pytest.fixture
def folder(tmp_path) -> Path:
    """img1, img2, img10 (natural order 1, 2, 10; plain sort would put img10 second) + a stray file."""
    d = tmp_path / "imgs"
    d.mkdir()
    for i, (name, value) in enumerate([("img10.png", 30), ("img2.png", 20), ("img1.png", 10)]):
        _write(d / name, _img(value), mtime=1_700_000_000.0 + i)
    (d / "notes.txt").write_text("not an image")
    return d


def test_folder_in_natural_name_order(folder):
    cam = open_camera(f"replay://{folder}")
    assert isinstance(cam, ReplayCamera) and isinstance(cam, Camera)
    cam.open()
    assert len(cam) == 3 and cam.intrinsics() is None
    stills = [cam.capture() for _ in range(3)]
    assert [int(s.image[1, 1, 0]) for s in stills] == [10, 20, 30]
    assert [Path(s.meta["file"]).name for s in stills] == ["img1.png", "img2.png", "img10.png"]
    assert stills[0].image.shape == (H, W, 3) and stills[0].image.dtype == np.uint8
    assert np.array_equal(stills[1].image, _img(20))  # PNG: lossless
    # Timestamps from the files' modification times.
    assert [s.timestamp_s for s in stills] == [1_700_000_002.0, 1_700_000_001.0, 1_700_000_000.0]
    with pytest.raises(DriverError, match=rf"replay folder {folder}: all 3 images replayed"):
        cam.capture()
    cam.close()


def test_loop_start_and_rewind(folder):
    cam = ReplayCamera(f"replay://{folder}?loop=1&start=2")
    cam.open()
    assert [int(cam.capture().image[1, 1, 0]) for _ in range(4)] == [30, 10, 20, 30]
    cam.rewind(1)
    assert int(cam.capture().image[1, 1, 0]) == 20
    with pytest.raises(DriverError, match="no image 5"):
        cam.rewind(5)


def test_settings_are_reported_back(folder):
    cam = ReplayCamera(f"replay://{folder}")
    cam.open()
    cam.configure(CameraSettings(exposure_us=1000, iso=100))
    assert cam.capture().settings == CameraSettings(exposure_us=1000, iso=100)


def test_grey_and_alpha_images(tmp_path):
    _write(tmp_path / "a.png", _img(40, colour=False))
    bgra = np.dstack([_img(50), np.full((H, W), 128, np.uint8)])
    _write(tmp_path / "b.png", bgra)
    cam = ReplayCamera(f"replay://{tmp_path}")
    cam.open()
    grey, colour = cam.capture(), cam.capture()
    assert grey.image.shape == (H, W) and int(grey.image[1, 1]) == 40
    assert colour.image.shape == (H, W, 3) and np.array_equal(colour.image, _img(50))


def _dataset(tmp_path: Path, shots: list[dict], camera: dict | None = CAMERA_BLOCK) -> Path:
    d = tmp_path / "ds"
    (d / "images").mkdir(parents=True)
    meta = {"format": "station.dataset/1", "robot": {"urdf": "robot.urdf"}}
    if camera is not None:
        meta["camera"] = camera
    (d / "dataset.json").write_text(json.dumps(meta))
    (d / "shots.jsonl").write_text("".join(json.dumps(s) + "\n" for s in shots))
    return d


def test_dataset_in_shots_order_with_camera_block(tmp_path):
    shots = [
        {"id": 0, "q": [0.0], "image": "images/000002.png", "timestamp_s": 12.5, "exposure_us": 8000, "iso": 200},
        {"id": 1, "q": [0.1], "T_board_camera": np.eye(4).tolist()},  # a measured pose: no image to replay
        {"id": 2, "q": [0.2], "image": "images/000000.png"},
    ]
    d = _dataset(tmp_path, shots)
    _write(d / "images" / "000002.png", _img(70), mtime=1_600_000_000.0)
    _write(d / "images" / "000000.png", _img(80), mtime=1_600_000_123.0)
    for address in (f"replay://{d}", f"replay://{d / 'dataset.json'}"):
        cam = ReplayCamera(address)
        cam.open()
        m = cam.intrinsics()
        assert isinstance(m, CameraModel)
        assert (m.width, m.height, m.K.tolist(), m.dist.tolist()) == (W, H, CAMERA_BLOCK["K"], CAMERA_BLOCK["dist"])
        a, b = cam.capture(), cam.capture()
        assert (int(a.image[1, 1, 0]), int(b.image[1, 1, 0])) == (70, 80)  # shots.jsonl order, not names
        assert (a.timestamp_s, b.timestamp_s) == (12.5, 1_600_000_123.0)  # recorded, else mtime
        assert a.settings == CameraSettings(exposure_us=8000, iso=200) and a.meta["shot_id"] == 0
        assert b.meta["shot_id"] == 2
        with pytest.raises(DriverError, match=rf"{d}: all 2 images replayed"):
            cam.capture()


def test_recorded_settings_are_read_as_integers_and_unusable_ones_dropped(tmp_path):
    # Numbers (and numeric strings) become ints; a record with an unusable value reports none at all,
    # so the still carries the settings last configured instead.
    shots = [
        {"id": 0, "q": [0.0], "image": "images/000000.png", "exposure_us": 8000.7, "iso": "200"},
        {"id": 1, "q": [0.0], "image": "images/000001.png", "focus": 12},
        {"id": 2, "q": [0.0], "image": "images/000002.png", "exposure_us": [8000], "iso": 200},
        {"id": 3, "q": [0.0], "image": "images/000003.png", "exposure_us": "fast"},
    ]
    d = _dataset(tmp_path, shots)
    for i in range(4):
        _write(d / "images" / f"{i:06d}.png", _img(10 * i))
    cam = ReplayCamera(f"replay://{d}")
    cam.open()
    cam.configure(CameraSettings(exposure_us=500))
    got = [cam.capture().settings for _ in range(4)]
    assert got == [CameraSettings(exposure_us=8000, iso=200), CameraSettings(focus=12),
                   CameraSettings(exposure_us=500), CameraSettings(exposure_us=500)]


def test_dataset_written_by_the_station_replays(tmp_path):
    ds = pytest.importorskip("station.dataset")
    repo = Path(__file__).resolve().parents[2]
    joints = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    camera = parse_camera_block(CAMERA_BLOCK, "test")
    robot = ds.RobotInfo(Path("ur5e.urdf"), "base_link", "tool0", joints)
    board = BoardSpec((11, 8), 0.02, 0.015, "DICT_5X5_100")
    with ds.create_dataset(tmp_path / "ds", robot, camera, board, urdf_source=repo / "fixtures" / "robots" / "ur5e.urdf") as w:
        for value in (90, 100):
            rel = w.save_image(w.next_id, _img(value))
            w.append(ds.Shot(w.next_id, np.zeros(6), rel, None, {"timestamp_s": float(value)}))
    cam = ReplayCamera(f"replay://{tmp_path / 'ds'}")
    cam.open()
    assert cam.intrinsics().K.tolist() == CAMERA_BLOCK["K"]
    stills = [cam.capture(), cam.capture()]
    assert [int(s.image[1, 1, 0]) for s in stills] == [90, 100]
    assert [s.timestamp_s for s in stills] == [90.0, 100.0]
    assert ds.load_dataset(tmp_path / "ds").camera.K.tolist() == cam.intrinsics().K.tolist()


def test_truncated_last_shot_line_is_tolerated(tmp_path):
    d = _dataset(tmp_path, [{"id": 0, "q": [0.0], "image": "images/a.png"}])
    _write(d / "images" / "a.png", _img(5))
    with open(d / "shots.jsonl", "a") as f:
        f.write('{"id": 1, "q": [0.')  # writer killed mid-line
    cam = ReplayCamera(f"replay://{d}")
    cam.open()
    assert len(cam) == 1


def test_errors_name_the_folder_or_file(tmp_path, folder):
    missing = tmp_path / "nope"
    with pytest.raises(DriverError, match=rf"replay folder {missing} does not exist"):
        ReplayCamera(f"replay://{missing}").open()
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.md").write_text("x")
    with pytest.raises(DriverError, match=rf"replay folder {empty} holds no images"):
        ReplayCamera(f"replay://{empty}").open()
    with pytest.raises(DriverError, match="start=3 but it holds only 3 images"):
        ReplayCamera(f"replay://{folder}?start=3").open()
    with pytest.raises(DriverError, match="unknown option"):
        ReplayCamera(f"replay://{folder}?speed=2")
    with pytest.raises(DriverError, match="not open"):
        ReplayCamera(f"replay://{folder}").capture()
    # A file that is no image.
    (folder / "img0.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    cam = ReplayCamera(f"replay://{folder}")
    cam.open()
    with pytest.raises(DriverError, match=rf"replay image {folder / 'img0.png'}: does not decode"):
        cam.capture()


def test_dataset_errors(tmp_path):
    d = _dataset(tmp_path, [{"id": 0, "q": [0.0], "image": "images/missing.png"}])
    cam = ReplayCamera(f"replay://{d}")
    cam.open()
    with pytest.raises(DriverError, match=r"missing.png: (cannot read|does not decode)"):
        cam.capture()
    d2 = _dataset(tmp_path / "b", [{"id": 0, "q": [0.0], "image": "../../outside.png"}])
    with pytest.raises(DriverError, match=r"shots.jsonl line 1, field image: '../../outside.png' lies outside"):
        ReplayCamera(f"replay://{d2}").open()
    d3 = _dataset(tmp_path / "c", [{"id": 0, "q": [0.0], "T_board_camera": np.eye(4).tolist()}])
    with pytest.raises(DriverError, match=r"holds no image shots in shots.jsonl"):
        ReplayCamera(f"replay://{d3}").open()
    d4 = _dataset(tmp_path / "d", [{"id": 0, "q": [0.0], "image": "images/a.png"}],
                  camera={"width": W, "height": H, "K": [[1, 0]], "dist": [0.0] * 5})
    with pytest.raises(DriverError, match=r"dataset.json: bad camera block"):
        ReplayCamera(f"replay://{d4}").open()
    d5 = _dataset(tmp_path / "e", [{"id": 0, "q": [0.0], "image": "images/a.png"}], camera={**CAMERA_BLOCK, "width": 16})
    _write(d5 / "images" / "a.png", _img(1))
    cam = ReplayCamera(f"replay://{d5}")
    cam.open()
    with pytest.raises(DriverError, match=r"a.png: 8x6 px, but the camera block says 16x6"):
        cam.capture()
    (d5 / "shots.jsonl").write_text('{"id": 0\n{"id": 1, "image": "images/a.png"}\n')
    with pytest.raises(DriverError, match=r"shots.jsonl line 1: not valid JSON"):
        ReplayCamera(f"replay://{d5}").open()


def test_relative_address(tmp_path, folder, monkeypatch):
    monkeypatch.chdir(folder.parent)
    cam = ReplayCamera(f"replay://./{folder.name}")
    cam.open()
    assert len(cam) == 3
