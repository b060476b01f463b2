"""The OAK driver without hardware: depthai's own calibration, frames and queues; a fake sensor end.

Hardware tests (``--hardware``) need an OAK on USB: a full-resolution still with exposure applied.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

# No device search in these tests may leave this machine: restrict depthai to USB (set before import).
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")

from drivers import oak
from drivers.errors import ConnectionLostError, DriverError, DriverTimeoutError
from drivers.oak import (
    OakCamera,
    OakLink,
    camera_model_from_calibration,
    dai,
    frame_settings,
    frame_to_image,
    parse_address,
    settings_applied,
    timestamp_s,
    trim_distortion,
)
from drivers.protocols import Camera, CameraSettings
from drivers.registry import open_camera

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "fixtures" / "oak" / "calib_cam_a_imx378_4056x3040.json"
CAM_A = dai.CameraBoardSocket.CAM_A
T = dai.ImgFrame.Type

# The camera block the fixture must yield at the calibrated resolution (fixtures/oak/make_calibration.py).
EXPECTED_BLOCK = {
    "width": 4056,
    "height": 3040,
    "K": [[2962.375, 0.0, 2040.25], [0.0, 2961.875, 1512.75], [0.0, 0.0, 1.0]],
    "dist": [1.7421, -0.5602, 0.00041, -0.00027, -0.0312, 2.1075, -0.4189, -0.1234],
}


def block(m) -> dict:
    return {"width": m.width, "height": m.height, "K": m.K.tolist(), "dist": m.dist.tolist()}


# --- addresses ------------------------------------------------------------------------------
def test_address_parsing():
    assert parse_address("oak://")[0] is None
    target, o = parse_address("oak://14442C108144F1D000?socket=cam_b&fps=5&gate=host&protocol=usb")
    assert target == "14442C108144F1D000"
    assert (o.socket, o.fps, o.gate, o.protocol) == ("CAM_B", 5.0, "host", "usb")
    assert parse_address("oak://192.168.1.44")[0] == "192.168.1.44"
    assert parse_address("oak://?fps=auto")[1].fps is None
    with pytest.raises(DriverError, match="unknown option 'exposure'"):
        parse_address("oak://?exposure=100")
    with pytest.raises(DriverError, match="unknown socket 'CAM_Z'"):
        parse_address("oak://?socket=CAM_Z")
    with pytest.raises(DriverError, match="IP address cannot be reached with protocol=usb"):
        parse_address("oak://192.168.1.44?protocol=usb")
    cam = open_camera("oak://?protocol=usb")
    assert isinstance(cam, OakCamera) and isinstance(cam, Camera)


# --- calibration through depthai's CalibrationHandler -----------------------------------------
def test_fixture_is_what_depthai_writes(tmp_path):
    """The committed JSON is exactly what depthai's eepromToJsonFile makes from the generator."""
    sys.path.insert(0, str(FIXTURE.parent))
    try:
        import make_calibration
    finally:
        sys.path.pop(0)
    out = make_calibration.write(tmp_path / "calib.json")
    assert json.loads(out.read_text()) == json.loads(FIXTURE.read_text())


def test_intrinsics_at_calibrated_resolution():
    h = dai.CalibrationHandler(str(FIXTURE))
    m = camera_model_from_calibration(h, CAM_A, 4056, 3040)
    assert block(m) == EXPECTED_BLOCK  # exact: the fixture's numbers are float32-exact or cleaned


@pytest.mark.parametrize("width, height", [(2028, 1520), (1014, 760), (1352, 1014), (3840, 2160), (1920, 1080)])
def test_intrinsics_scaled_to_capture_resolution(width, height):
    """depthai scales by the limiting side and centre-crops the other (keepAspectRatio)."""
    h = dai.CalibrationHandler(str(FIXTURE))
    m = camera_model_from_calibration(h, CAM_A, width, height)
    (fx, _, cx), (_, fy, cy), _ = EXPECTED_BLOCK["K"]
    s = max(width / 4056, height / 3040)
    crop_x, crop_y = (4056 * s - width) / 2, (3040 * s - height) / 2
    assert (m.width, m.height) == (width, height)
    np.testing.assert_allclose([m.K[0, 0], m.K[1, 1]], [fx * s, fy * s], rtol=2e-6)
    np.testing.assert_allclose([m.K[0, 2], m.K[1, 2]], [cx * s - crop_x, cy * s - crop_y], atol=2e-3)
    assert m.K[0, 1] == 0.0 and m.K[2].tolist() == [0.0, 0.0, 1.0]
    assert m.dist.tolist() == EXPECTED_BLOCK["dist"]  # distortion is resolution-independent


def test_distortion_trimmed_to_opencv_lengths():
    assert trim_distortion(np.r_[[0.1, 0.2, 0.0, 0.0], np.zeros(10)]).size == 4
    assert trim_distortion(np.r_[[0.1, 0.2, 0, 0, 0.3], np.zeros(9)]).size == 5
    assert trim_distortion(np.r_[np.ones(8), np.zeros(6)]).size == 8
    assert trim_distortion(np.r_[np.ones(9), np.zeros(5)]).size == 12
    assert trim_distortion(np.ones(14)).size == 14
    assert trim_distortion(np.zeros(14)).tolist() == [0.0] * 4


def test_missing_or_unsupported_calibration():
    h = dai.CalibrationHandler(str(FIXTURE))
    with pytest.raises(DriverError, match="no factory calibration for CAM_B"):
        camera_model_from_calibration(h, dai.CameraBoardSocket.CAM_B, 1280, 800)
    h.setCameraType(CAM_A, dai.CameraModel.Fisheye)
    with pytest.raises(DriverError, match="Fisheye model"):
        camera_model_from_calibration(h, CAM_A, 4056, 3040)


# --- frames ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bgr():
    # 2x2 blocks of one colour, so NV12's 2x2 chroma subsampling loses nothing.
    rng = np.random.default_rng(5)
    return cv2.resize(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_NEAREST)


@pytest.mark.parametrize("kind", [T.NV12, T.NV21, T.YUV420p, T.BGR888i, T.BGR888p, T.RGB888i, T.RGB888p])
def test_colour_frames_to_bgr(bgr, kind):
    f = dai.ImgFrame()
    f.setCvFrame(bgr, kind)  # depthai's own conversion into the frame type
    img = frame_to_image(f)
    assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
    tol = 0 if kind in (T.BGR888i, T.BGR888p, T.RGB888i, T.RGB888p) else 2  # YUV rounding
    assert np.abs(img.astype(int) - bgr).max() <= tol
    assert np.array_equal(img, f.getCvFrame())  # and what depthai itself would show


def test_gray_frame(bgr):
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    f = dai.ImgFrame()
    f.setCvFrame(gray, T.GRAY8)
    img = frame_to_image(f)
    assert img.shape == (48, 64) and np.array_equal(img, gray)


def test_nv12_with_row_and_plane_padding(bgr):
    ref = dai.ImgFrame()
    ref.setCvFrame(bgr, T.NV12)
    nv12 = np.asarray(ref.getData()).reshape(72, 64)
    stride, plane_h = 80, 56  # as an ISP aligns rows and planes
    buf = np.full(stride * plane_h * 3 // 2, 99, np.uint8)
    buf[: stride * 48].reshape(48, stride)[:, :64] = nv12[:48]
    buf[stride * plane_h : stride * plane_h + stride * 24].reshape(24, stride)[:, :64] = nv12[48:]
    f = dai.ImgFrame()
    f.setType(T.NV12)
    f.setSize(64, 48)
    f.setStride(stride)
    spec = f.fb
    spec.p2Offset = stride * plane_h
    f.fb = spec
    f.setData(buf)
    assert (f.getStride(), f.getPlaneHeight()) == (stride, plane_h)
    assert np.array_equal(frame_to_image(f), frame_to_image(ref))


def test_unsupported_frame_type():
    f = dai.ImgFrame()
    f.setType(T.RAW10)
    f.setSize(8, 8)
    f.setData(np.zeros(80, np.uint8))
    with pytest.raises(DriverError, match="unsupported OAK frame type RAW10"):
        frame_to_image(f)


def test_timestamp_and_settings_metadata():
    f = dai.ImgFrame()
    f.setTimestamp(dt.timedelta(seconds=1234.5))  # depthai stamps the end of exposure
    f.cam.exposureTimeUs = 10_000
    f.cam.sensitivityIso = 400
    f.cam.lensPosition = 130
    assert timestamp_s(f) == pytest.approx(1234.495, abs=1e-9)  # middle of the exposure
    assert frame_settings(f) == CameraSettings(exposure_us=10_000, iso=400, focus=130)
    opts = parse_address("oak://")[1]
    assert settings_applied(frame_settings(f), CameraSettings(10_100, 410, 131), opts)
    assert not settings_applied(frame_settings(f), CameraSettings(11_000, None, None), opts)
    assert not settings_applied(frame_settings(f), CameraSettings(None, 500, None), opts)
    assert not settings_applied(frame_settings(f), CameraSettings(None, None, 135), opts)
    assert settings_applied(frame_settings(f), CameraSettings(), opts)


def test_depthai_clock_is_the_host_monotonic_clock():
    t0 = time.monotonic()
    t = dai.Clock.now().total_seconds()
    assert t0 - 1e-3 <= t <= time.monotonic() + 1e-3


# --- the still gate, against a fake sensor end of the link -----------------------------------
class FakeSensor:
    """The camera end of an OakLink on depthai's own host queues: a sensor streaming at fps that
    applies each CameraControl `latency` frames late, caps exposure at the frame period, and
    either streams every frame (host gate) or answers one frame per request (device gate)."""

    AUTO = (8000, 200, 120)

    def __init__(self, gate: str, fps: float = 60.0, latency: int = 3, has_autofocus: bool = True):
        self.frames = dai.MessageQueue("frames", 4, False)
        self.control = dai.MessageQueue("control", 16, False)
        self.request = dai.MessageQueue("request", 16, False) if gate == "device" else None
        self.period = 1.0 / fps
        self.latency = latency
        self.exp, self.iso, self.lens = self.AUTO
        self.pending: list[tuple[int, dai.CameraControl]] = []
        self.delivered: list[tuple[int, CameraSettings, float]] = []  # (seq, settings, exposure start)
        self.applied_at: dict[tuple, int] = {}
        self.seq = 0
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def link(self, calibration=None) -> OakLink:
        return OakLink(frames=self.frames, control=self.control, request=self.request, calibration=calibration,
                       has_autofocus=self.has_autofocus, sensor="IMX378-fake")

    has_autofocus = True

    def _apply(self, c: dai.CameraControl) -> None:
        C = dai.CameraControl.Command
        if c.getCommand(C.AE_MANUAL):
            self.exp = int(c.getExposureTime().total_seconds() * 1e6)
            self.iso = c.getSensitivity()
        elif c.getCommand(C.AE_AUTO):
            self.exp, self.iso = self.AUTO[:2]
        if c.getCommand(C.MOVE_LENS):
            self.lens = c.getLensPosition()

    def _run(self) -> None:
        wanted = False
        while not self._stop.is_set():
            for c in self.control.tryGetAll():
                self.pending.append((self.seq + self.latency, c))
            for item in [p for p in self.pending if p[0] <= self.seq]:
                self._apply(item[1])
                self.pending.remove(item)
            exp = min(self.exp, int(self.period * 1e6) - 100)
            time.sleep(self.period)  # the exposure ends now
            f = dai.ImgFrame()
            img = np.full((48, 64, 3), min(255, exp * self.iso // 40_000), np.uint8)
            img[0, 0] = self.seq % 256
            f.setCvFrame(img, T.NV12)
            f.setTimestamp(dai.Clock.now())
            f.setSequenceNum(self.seq)
            f.cam.exposureTimeUs, f.cam.sensitivityIso, f.cam.lensPosition = exp, self.iso, self.lens
            key = (exp, self.iso, self.lens)
            with self.lock:
                self.applied_at.setdefault(key, self.seq)
            if self.request is not None:
                if self.request.tryGetAll():
                    wanted = True
                    self.seq += 1
                    continue  # like the gate script: drop the frame that was waiting, send the next
                if not wanted:
                    self.seq += 1
                    continue
                wanted = False
            with self.lock:
                self.delivered.append((self.seq, frame_settings(f), oak.exposure_start_s(f)))
            self.frames.send(f)
            self.seq += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture(params=["device", "host"])
def sensor(request):
    s = FakeSensor(request.param)
    yield s
    s.stop()


def _camera(sensor: FakeSensor, **opts) -> OakCamera:
    cam = OakCamera(f"oak://?gate={'host' if sensor.request is None else 'device'}&fps=60&capture_timeout=3", **opts)
    cam.attach(sensor.link(dai.CalibrationHandler(str(FIXTURE))))
    return cam


def test_capture_keeps_first_frame_with_settings_applied(sensor):
    cam = _camera(sensor)
    assert cam.size == (64, 48)
    want = CameraSettings(exposure_us=12_000, iso=400, focus=90)
    cam.configure(want)
    t_call = time.monotonic()
    still = cam.capture()
    assert still.settings == want
    assert still.image.shape == (48, 64, 3) and still.image.dtype == np.uint8
    assert still.meta["sequence"] % 256 == int(still.image[0, 0, 0]) and still.meta["sensor"] == "IMX378-fake"
    json.dumps(dict(still.meta))  # goes into the shot record as is
    seq = int(still.image[0, 0, 0])  # the sensor wrote the sequence number into the frame
    with sensor.lock:
        offered = [d for d in sensor.delivered if d[2] >= t_call]
        first_applied = sensor.applied_at[(12_000, 400, 90)]
    # Frames with the old settings were offered first (they lag `latency` frames) and refused...
    assert offered[0][1] != want
    # ...and the still is the first offered frame with the settings applied: with the host gate
    # the very first such frame; the device gate may drop the one frame waiting at a request.
    first_match = next(d for d in offered if d[1] == want)
    assert seq == first_match[0] % 256
    assert first_match[0] == first_applied if sensor.request is None else first_match[0] - first_applied <= 1
    # Mid-exposure time on the host monotonic clock, after the call.
    assert t_call <= still.timestamp_s - 0.006 and still.timestamp_s <= time.monotonic()
    # Later captures are fresh frames (exposed after each call), settings held.
    t2 = time.monotonic()
    again = cam.capture()
    assert again.settings == want and again.timestamp_s - 0.006 >= t2
    cam.close()


def test_exposure_only_holds_the_auto_iso(sensor):
    cam = _camera(sensor)
    cam.configure(CameraSettings(exposure_us=5_000))
    still = cam.capture()
    assert still.settings.exposure_us == 5_000 and still.settings.iso == FakeSensor.AUTO[1]
    cam.configure(CameraSettings())  # back to automatic: nothing in the metadata to wait for,
    time.sleep(0.2)  # so give the sensor its few frames
    assert cam.capture().settings.exposure_us == FakeSensor.AUTO[0]
    cam.close()


def test_settings_that_never_apply_time_out_clearly(sensor):
    cam = _camera(sensor, capture_timeout=0.6)
    cam.configure(CameraSettings(exposure_us=50_000, iso=400))  # above the 60 fps frame period
    t0 = time.monotonic()
    with pytest.raises(DriverTimeoutError) as ei:
        cam.capture()
    assert time.monotonic() - t0 < 1.5
    msg = str(ei.value)
    assert "exposure 50000 us, ISO 400" in msg and "last frame had exposure 16566 us" in msg
    assert "exposures above 16667 us cannot apply" in msg and cam.address in msg
    cam.close()


def test_frames_exposed_before_the_call_are_never_returned():
    s = FakeSensor("host")
    try:
        cam = _camera(s)
        cam.configure(CameraSettings(exposure_us=9_000, iso=300, focus=100))
        time.sleep(0.3)  # the settings are applied now; the queue holds frames from before the call
        t_call = time.monotonic()
        still = cam.capture()
        assert still.timestamp_s - 0.0045 >= t_call
        cam.close()
    finally:
        s.stop()


def test_focus_on_fixed_focus_camera_refused():
    s = FakeSensor("device")
    s.has_autofocus = False
    try:
        cam = _camera(s)
        with pytest.raises(DriverError, match="fixed focus"):
            cam.configure(CameraSettings(focus=100))
        with pytest.raises(DriverError, match=r"lens position must be 0\.\.255"):
            cam.configure(CameraSettings(focus=300))
        cam.close()
    finally:
        s.stop()


def test_intrinsics_at_the_still_size(sensor):
    cam = _camera(sensor)
    m = cam.intrinsics()
    ref = camera_model_from_calibration(dai.CalibrationHandler(str(FIXTURE)), CAM_A, 64, 48)
    assert block(m) == block(ref) and (m.width, m.height) == (64, 48)
    cam.close()
    with pytest.raises(DriverError, match="not open"):
        cam.capture()


def test_lost_stream_is_connection_lost(sensor):
    cam = _camera(sensor)
    sensor.stop()
    sensor.frames.close()
    with pytest.raises(ConnectionLostError, match="frame stream lost"):
        cam.capture()


# --- no device ------------------------------------------------------------------------------
_NO_DEVICE = """
import time
from drivers.oak import OakCamera, list_devices
from drivers.errors import DriverError
print("devices", list_devices("usb"))
for address in ("oak://?protocol=usb&search_timeout=1.5", "oak://14442C108144F1D000?protocol=usb&search_timeout=1.5"):
    t0 = time.monotonic()
    try:
        OakCamera(address).open()
    except DriverError as e:
        print(f"{type(e).__name__}|{time.monotonic() - t0:.2f}|{e}")
"""


def test_no_device_fails_fast_and_clearly():
    """Runs in a child without network (unshare -n where allowed): a search must never leave the box."""
    cmd = [sys.executable, "-c", _NO_DEVICE]
    if shutil.which("unshare") and subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0:
        cmd = ["unshare", "-n", *cmd]
    env = {**os.environ, "DEPTHAI_PROTOCOL": "usb", "PYTHONPATH": str(REPO)}
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=REPO)
    assert time.monotonic() - t0 < 30
    assert "devices []" in out.stdout, out.stdout + out.stderr
    lines = [ln.split("|", 2) for ln in out.stdout.splitlines() if "|" in ln]
    assert len(lines) == 2, out.stdout + out.stderr
    for (kind, seconds, msg), what in zip(lines, ("any OAK device", "OAK device '14442C108144F1D000'"), strict=True):
        assert kind == "ConnectionLostError"
        assert float(seconds) < 5.0
        assert f"could not find {what} over USB" in msg or f"could not connect to {what} over USB" in msg
        assert "oak://" in msg


# --- real hardware --------------------------------------------------------------------------
@pytest.mark.hardware
def test_hardware_full_resolution_still_with_exposure_applied():
    with OakCamera("oak://?fps=5&capture_timeout=5") as cam:
        w, h = cam.size
        assert w >= 1920 and h >= 1080
        model = cam.intrinsics()
        if model is not None:
            assert (model.width, model.height) == (w, h)
        cam.configure(CameraSettings(exposure_us=4_000, iso=200))
        dark = cam.capture()
        cam.configure(CameraSettings(exposure_us=16_000, iso=200))
        bright = cam.capture()
        assert dark.image.shape[:2] == (h, w)
        assert abs(dark.settings.exposure_us - 4_000) <= 100 and abs(bright.settings.exposure_us - 16_000) <= 320
        assert bright.image.mean() > dark.image.mean() or bright.image.mean() > 250
        assert bright.timestamp_s > dark.timestamp_s


def test_default_search_stays_off_the_network():
    from drivers.oak import parse_address

    assert parse_address("oak://")[1].protocol == "usb"
    assert parse_address("oak://14442C108144F1D000")[1].protocol == "usb"
    assert parse_address("oak://192.168.1.44")[1].protocol == "tcpip"  # direct, no discovery broadcast
    assert parse_address("oak://?protocol=any")[1].protocol == "any"  # network discovery only if asked
