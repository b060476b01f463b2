"""A camera that replays image files: re-run an acquisition or a detector on recorded data.

Addresses (see ``drivers.registry``)::

    replay:///data/session-3/images        # a folder of images, in natural name order
    replay:///data/ds1                     # a station.dataset/1 folder: its shots, in shots.jsonl order
    replay:///data/ds1/dataset.json        # the same
    replay://./relative/folder?loop=1      # start again after the last image
    replay:///data/imgs?start=10           # skip the first 10

Each ``capture()`` returns the next image as a ``Still``. Its timestamp is the shot record's
``timestamp_s`` (or ``t_capture_s`` / ``timestamp``) when the dataset has one, else the file's
modification time (s since the epoch). Its settings are the shot's recorded ``exposure_us`` /
``iso`` / ``focus`` when present, else the ones last passed to ``configure()``. ``intrinsics()``
is the ``camera`` block of a ``dataset.json`` in the folder, when there is one.

Everything that goes wrong (missing, empty or unreadable folder, a bad shots line, an image that
does not decode or has the wrong size, running out of images) raises DriverError naming the
folder or file.
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, unquote, urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.camera import CameraModel
from drivers.errors import DriverError
from drivers.protocols import CameraSettings, JsonObject, JsonValue, Still
from drivers.registry import register

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
TIMESTAMP_KEYS = ("timestamp_s", "t_capture_s", "timestamp")


@dataclass(frozen=True)
class ReplayItem:
    """One image to replay. path: absolute file; timestamp_s: recorded time or None (use mtime);
    settings: recorded capture settings or None; meta: the shot's id and other facts."""

    path: Path
    timestamp_s: float | None = None
    settings: CameraSettings | None = None
    meta: JsonObject | None = None


def _natural_key(name: str) -> list[int | str]:
    """img2.png before img10.png: digit runs compare as numbers."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def parse_camera_block(block: JsonValue, where: str) -> CameraModel:
    """A dataset.json ``camera`` block ({width, height, K, dist}) as a CameraModel.

    Raises DriverError naming ``where`` (the file) and the field at fault.
    """
    if not isinstance(block, dict):
        raise DriverError(f"{where}: 'camera' must be an object with width, height, K and dist")
    for key in ("width", "height", "K", "dist"):
        if key not in block:
            raise DriverError(f"{where}: camera block lacks {key!r}")
    try:
        width, height = block["width"], block["height"]
        if not (isinstance(width, int) and isinstance(height, int)) or isinstance(width, bool):
            raise ValueError(f"width and height must be integers, got {width!r} x {height!r}")
        K = np.array(block["K"], dtype=np.float64)
        dist = np.array(block["dist"], dtype=np.float64)
        return CameraModel(width, height, K, dist)
    except (TypeError, ValueError) as e:
        raise DriverError(f"{where}: bad camera block: {e}") from e


def _int_or_none(v: JsonValue) -> int | None:
    if v is None:
        return None
    if not isinstance(v, (int, float, str)):
        raise TypeError(f"not a number: {v!r}")
    return int(v)


def _settings_from(record: JsonObject) -> CameraSettings | None:
    vals = [record.get(k) for k in ("exposure_us", "iso", "focus")]
    if all(v is None for v in vals):
        return None
    try:
        exposure_us, iso, focus = (_int_or_none(v) for v in vals)
    except (TypeError, ValueError):
        return None
    return CameraSettings(exposure_us=exposure_us, iso=iso, focus=focus)


def _read_json(path: Path) -> JsonValue:
    try:
        doc: JsonValue = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise DriverError(f"{path}: cannot read: {e}") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DriverError(f"{path}: not valid JSON: {e}") from e
    return doc


def scan_dataset(folder: Path) -> list[ReplayItem]:
    """The image shots of a dataset folder in shots.jsonl order (shots with a measured pose and
    no image are skipped). A truncated last line is tolerated, as the dataset reader does."""
    shots_file = folder / "shots.jsonl"
    try:
        lines = shots_file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DriverError(f"{shots_file}: cannot read: {e}") from e
    items: list[ReplayItem] = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            if n == len(lines):  # a writer killed mid-line
                break
            raise DriverError(f"{shots_file} line {n}: not valid JSON: {e}") from e
        if not isinstance(rec, dict):
            raise DriverError(f"{shots_file} line {n}: expected a JSON object")
        image = rec.get("image")
        if image is None:
            continue
        if not isinstance(image, str) or not image:
            raise DriverError(f"{shots_file} line {n}, field image: expected a relative path, got {image!r}")
        path = (folder / image).resolve()
        if folder.resolve() not in path.parents:
            raise DriverError(f"{shots_file} line {n}, field image: {image!r} lies outside {folder}")
        ts = next((rec[k] for k in TIMESTAMP_KEYS if isinstance(rec.get(k), (int, float)) and not isinstance(rec.get(k), bool)), None)
        meta = {"shot_id": rec.get("id"), "line": n}
        items.append(ReplayItem(path, None if ts is None else float(ts), _settings_from(rec), meta))
    return items


def scan_folder(folder: Path) -> list[ReplayItem]:
    """The image files directly in folder, in natural name order."""
    try:
        names = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    except OSError as e:
        raise DriverError(f"replay folder {folder}: cannot list: {e}") from e
    return [ReplayItem(p.resolve()) for p in sorted(names, key=lambda p: _natural_key(p.name))]


def read_image(path: Path) -> NDArray[np.uint8]:
    """An image file as (H, W) grey or (H, W, 3) BGR uint8. DriverError naming the file otherwise."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)  # no silent None from a missing file
    except OSError as e:
        raise DriverError(f"replay image {path}: cannot read: {e}") from e
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DriverError(f"replay image {path}: does not decode as an image ({data.size} bytes)")
    if img.dtype != np.uint8:
        raise DriverError(f"replay image {path}: {img.dtype} pixels; the station takes 8-bit images")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    return np.ascontiguousarray(img)


class ReplayCamera:
    """Replays the images of a folder or dataset, one per ``capture()``, as ``Camera``."""

    def __init__(self, address: str, loop: bool | None = None, start: int | None = None) -> None:
        self.address = address
        parts = urlsplit(address)
        if parts.scheme != "replay":
            raise DriverError(f"camera address {address!r}: scheme must be 'replay'")
        raw = unquote(parts.netloc + parts.path)
        if not raw:
            raise DriverError(f"camera address {address!r} names no folder (expected 'replay:///path/to/images')")
        opts = dict(parse_qsl(parts.query))
        unknown = set(opts) - {"loop", "start"}
        if unknown:
            raise DriverError(f"camera address {address!r}: unknown option(s) {', '.join(sorted(unknown))} (known: loop, start)")
        try:
            self.loop = loop if loop is not None else opts.get("loop", "0").lower() in ("1", "true", "yes", "on")
            self.start = start if start is not None else int(opts.get("start", "0"))
        except ValueError as e:
            raise DriverError(f"camera address {address!r}: bad start {opts.get('start')!r}") from e
        if self.start < 0:
            raise DriverError(f"camera address {address!r}: start must be >= 0, got {self.start}")
        path = Path(raw).expanduser()
        self.folder = path.parent if path.name == "dataset.json" else path
        self._items: list[ReplayItem] | None = None
        self._model: CameraModel | None = None
        self._index = 0
        self._settings = CameraSettings()
        self._lock = threading.Lock()
        self.kind = ""

    # --- Camera protocol --------------------------------------------------------------------
    def open(self) -> None:
        """Scan the folder (or dataset). DriverError if it is missing, unreadable or has no image."""
        with self._lock:
            folder = self.folder
            if not folder.is_dir():
                raise DriverError(f"replay folder {folder} does not exist or is not a folder ({self.address})")
            meta_file = folder / "dataset.json"
            if (folder / "shots.jsonl").is_file():
                items, self.kind = scan_dataset(folder), "dataset"
            else:
                items, self.kind = scan_folder(folder), "folder"
            model = None
            if meta_file.is_file():
                meta = _read_json(meta_file)
                if isinstance(meta, dict) and meta.get("camera") is not None:
                    model = parse_camera_block(meta["camera"], str(meta_file))
            if not items:
                what = "image shots in shots.jsonl" if self.kind == "dataset" else f"images ({', '.join(IMAGE_SUFFIXES)})"
                raise DriverError(f"replay folder {folder} holds no {what}")
            if self.start >= len(items):
                raise DriverError(f"replay folder {folder}: start={self.start} but it holds only {len(items)} images")
            self._items, self._model, self._index = items, model, self.start

    def configure(self, settings: CameraSettings) -> None:
        """Recorded images cannot change; the settings are only reported back on stills without
        recorded ones."""
        self._settings = settings

    def capture(self) -> Still:
        """The next image. DriverError naming the folder when none is left (unless loop)."""
        with self._lock:
            if self._items is None:
                raise DriverError(f"replay camera {self.address} is not open (call open() first)")
            if self._index >= len(self._items):
                if not self.loop:
                    raise DriverError(f"replay folder {self.folder}: all {len(self._items)} images replayed")
                self._index = 0
            item = self._items[self._index]
            index = self._index
            self._index += 1
        image = read_image(item.path)
        m = self._model
        if m is not None and image.shape[:2] != (m.height, m.width):
            raise DriverError(
                f"replay image {item.path}: {image.shape[1]}x{image.shape[0]} px, but the camera block says {m.width}x{m.height}"
            )
        if item.timestamp_s is not None:
            ts = item.timestamp_s
        else:
            try:
                ts = item.path.stat().st_mtime
            except OSError as e:
                raise DriverError(f"replay image {item.path}: cannot stat: {e}") from e
        meta = {"camera": "replay", "file": str(item.path), "index": index, **(item.meta or {})}
        return Still(image=image, timestamp_s=float(ts), settings=item.settings or self._settings, meta=meta)

    def intrinsics(self) -> CameraModel | None:
        """The dataset.json camera block, if the folder has one (after open())."""
        return self._model

    def close(self) -> None:
        with self._lock:
            self._items = None

    # --- extras -----------------------------------------------------------------------------
    @property
    def remaining(self) -> int:
        """Images left before the replay runs out (ignores loop)."""
        return 0 if self._items is None else len(self._items) - self._index

    def __len__(self) -> int:
        return 0 if self._items is None else len(self._items)

    def rewind(self, index: int = 0) -> None:
        """Replay from image ``index`` (0-based) on the next capture."""
        with self._lock:
            n = len(self._items or ())
            if not 0 <= index < max(n, 1):
                raise DriverError(f"replay folder {self.folder}: no image {index} (holds {n})")
            self._index = index

    def __enter__(self) -> ReplayCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


register("camera", "replay", ReplayCamera)

__all__ = ["ReplayCamera", "ReplayItem", "parse_camera_block", "read_image", "scan_dataset", "scan_folder"]
