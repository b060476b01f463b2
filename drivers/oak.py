"""Luxonis OAK cameras (depthai v3) as the station's ``Camera``: full-resolution stills on demand.

Addresses (see ``drivers.registry``)::

    oak://                               # the first device found (on USB)
    oak://14442C108144F1D000             # a device id (MX id), on USB
    oak://192.168.1.44                   # a PoE camera by IP (TCP/IP, no discovery broadcast)
    oak://?protocol=any&search_timeout=2 # options, see OakOptions

The default protocol (``auto``) searches USB only unless the target is an IP address: depthai's
network discovery broadcasts UDP on every interface, which a station should do only when asked
(``protocol=any`` or ``tcpip``).

How a still is taken: the v3 ``Camera`` node has no still output, so the driver requests the
sensor's full-resolution stream and gates it. With ``gate=device`` (default) a small Script node
on the camera forwards one frame per host request, so 12 MP frames only cross the link when
asked for; with ``gate=host`` the stream flows and the host drops what it does not want.
Either way ``capture()`` keeps the first frame that (1) started exposing after ``capture()`` was
called, so it cannot show the scene before the robot settled, and (2) carries metadata showing
the requested exposure, ISO and lens position applied (the sensor takes a few frames to apply
a new control). The wait is bounded by ``capture_timeout``.

Timestamps: ``Still.timestamp_s`` is the middle of the exposure on depthai's host-synchronised
clock, which is the host's monotonic clock (``time.monotonic()`` on Linux).

Offline by default: depthai's telemetry, crash-dump upload and model-zoo internet checks are
switched off through their environment variables unless the user has set them.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.camera import VALID_DIST_LENGTHS, CameraModel
from drivers.errors import AddressError, ConnectionLostError, DriverError, DriverTimeoutError
from drivers.protocols import CameraSettings, JsonObject, Still
from drivers.registry import register

# Any only for option values (from the address query or keyword options) that go by field name into
# OakOptions (constructor, dataclasses.replace): mypy cannot match a **mapping to the fields.

# The station runs on lab machines that must not phone home; the user's own setting wins.
for _k, _v in {
    "DEPTHAI_TELEMETRY": "0",
    "DEPTHAI_DISABLE_CRASHDUMP_COLLECTION": "1",
    "DEPTHAI_DISABLE_STARTUP_NOTIFICATIONS": "1",
    "DEPTHAI_ZOO_INTERNET_CHECK": "0",
}.items():
    os.environ.setdefault(_k, _v)

import depthai as dai  # noqa: E402  (after the environment above)

log = logging.getLogger(__name__)

_PROTOCOLS = {
    "any": None,
    "usb": dai.XLinkProtocol.X_LINK_USB_VSC,
    "tcpip": dai.XLinkProtocol.X_LINK_TCP_IP,
}
# Errors depthai raises when a link or queue dies (QueueException is no RuntimeError).
_LINK_ERRORS = (RuntimeError, dai.MessageQueue.QueueException)
_IPV4 = re.compile(r"^\d{1,3}(\.\d{1,3}){3}$")


@dataclass(frozen=True)
class OakOptions:
    """Driver options; address query keys have the same names (``oak://?socket=CAM_A&fps=5``).

    socket: board socket of the camera (CAM_A is the colour camera). protocol: auto (USB, or TCP/IP
    for an IP address target), any, usb or tcpip (restricts the device search; any and tcpip
    without an IP broadcast a discovery request on the network). search_timeout: s to find the device.
    capture_timeout: s for a still whose settings are applied. fps: stream rate (lower allows
    longer exposures; None lets depthai choose). highest: use the sensor's largest mode even
    above 5000x4000. gate: device or host (see module doc). exposure_rel_tol / exposure_abs_us:
    accepted exposure error (the sensor quantises exposure to its line time); iso_rel_tol;
    focus_tol: lens-position steps.
    """

    socket: str = "CAM_A"
    protocol: str = "usb"
    search_timeout: float = 3.0
    capture_timeout: float = 3.0
    fps: float | None = 10.0
    highest: bool = False
    gate: str = "device"
    exposure_rel_tol: float = 0.02
    exposure_abs_us: float = 50.0
    iso_rel_tol: float = 0.05
    focus_tol: int = 1

    def __post_init__(self) -> None:
        if self.socket not in dai.CameraBoardSocket.__members__:
            raise ValueError(f"unknown socket {self.socket!r} (e.g. CAM_A, CAM_B, CAM_C)")
        if self.protocol not in _PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(_PROTOCOLS)}, got {self.protocol!r}")
        if self.gate not in ("device", "host"):
            raise ValueError(f"gate must be 'device' or 'host', got {self.gate!r}")
        if self.search_timeout <= 0 or self.capture_timeout <= 0:
            raise ValueError("timeouts must be > 0 s")
        if self.fps is not None and self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")

    @property
    def board_socket(self) -> dai.CameraBoardSocket:
        sock: dai.CameraBoardSocket = dai.CameraBoardSocket.__members__[self.socket]
        return sock


def parse_address(address: str) -> tuple[str | None, OakOptions]:
    """Split ``oak://[id-or-ip][?options]`` into (device id / IP or None for the first, options)."""
    parts = urlsplit(address)
    if parts.scheme != "oak":
        raise AddressError(f"camera address {address!r}: scheme must be 'oak'")
    target = (parts.netloc + parts.path).strip("/") or None
    types = {f.name: f.type for f in fields(OakOptions)}
    values: dict[str, Any] = {}
    for key, raw in parse_qsl(parts.query, keep_blank_values=True):
        if key not in types:
            raise AddressError(f"camera address {address!r}: unknown option {key!r} (known: {', '.join(types)})")
        try:
            if key == "fps":
                values[key] = None if raw.lower() in ("", "none", "auto") else float(raw)
            elif key == "highest":
                values[key] = raw.lower() in ("1", "true", "yes", "on")
            elif key == "focus_tol":
                values[key] = int(raw)
            elif key in ("socket", "protocol", "gate"):
                values[key] = raw.upper() if key == "socket" else raw.lower()
            else:
                values[key] = float(raw)
        except ValueError as e:
            raise AddressError(f"camera address {address!r}: bad value {raw!r} for {key!r}") from e
    if values.get("protocol", "auto") == "auto":
        values["protocol"] = "tcpip" if target is not None and _IPV4.match(target) else "usb"
    try:
        opts = OakOptions(**values)
    except ValueError as e:
        raise AddressError(f"camera address {address!r}: {e}") from e
    if target is not None and _IPV4.match(target) and opts.protocol == "usb":
        raise AddressError(f"camera address {address!r}: an IP address cannot be reached with protocol=usb")
    return target, opts


@contextlib.contextmanager
def _env(**values: str | None) -> Iterator[None]:
    """Set environment variables for the duration (depthai reads its search settings from them)."""
    old = {k: os.environ.get(k) for k in values}
    try:
        for k, v in values.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --- pure conversions (tested without hardware) ---------------------------------------------
def timestamp_s(frame: dai.ImgFrame) -> float:
    """Middle of the frame's exposure on the host monotonic clock, s."""
    return frame.getTimestamp(dai.CameraExposureOffset.MIDDLE).total_seconds()


def exposure_start_s(frame: dai.ImgFrame) -> float:
    return frame.getTimestamp(dai.CameraExposureOffset.START).total_seconds()


def frame_settings(frame: dai.ImgFrame) -> CameraSettings:
    """The settings a frame was taken with, from its metadata (exposure us, ISO, lens position)."""
    exp_us = round(frame.getExposureTime().total_seconds() * 1e6)
    return CameraSettings(exposure_us=int(exp_us), iso=int(frame.getSensitivity()), focus=int(frame.getLensPosition()))


def settings_applied(got: CameraSettings, want: CameraSettings, opts: OakOptions) -> bool:
    """Do a frame's settings match the requested ones within the options' tolerances?"""
    if want.exposure_us is not None:
        tol = max(opts.exposure_abs_us, opts.exposure_rel_tol * want.exposure_us)
        if got.exposure_us is None or abs(got.exposure_us - want.exposure_us) > tol:
            return False
    if want.iso is not None:
        if got.iso is None or abs(got.iso - want.iso) > max(1.0, opts.iso_rel_tol * want.iso):
            return False
    if want.focus is not None:
        if got.focus is None or abs(got.focus - want.focus) > opts.focus_tol:
            return False
    return True


def _plane(data: NDArray[np.uint8], offset: int, rows: int, stride: int, width: int) -> NDArray[np.uint8]:
    """rows x width bytes of a plane that starts at offset with stride bytes per row."""
    need = offset + (rows - 1) * stride + width
    if data.size < need:
        raise DriverError(f"frame data has {data.size} bytes, a {width}x{rows} plane at {offset} needs {need}")
    return np.lib.stride_tricks.as_strided(data[offset:], shape=(rows, width), strides=(stride, 1))


def frame_to_image(frame: dai.ImgFrame) -> NDArray[np.uint8]:
    """A depthai frame as an OpenCV image: (H, W, 3) uint8 BGR, or (H, W) uint8 for grey/raw8.

    Handles NV12, NV21, YUV420p, BGR/RGB interleaved and planar, GRAY8, YUV400p and RAW8, with
    row strides and plane heights larger than the image (padding is dropped).
    """
    T = dai.ImgFrame.Type
    kind = frame.getType()
    w, h = frame.getWidth(), frame.getHeight()
    data = np.asarray(frame.getData(), dtype=np.uint8).reshape(-1)
    stride = frame.getStride() or w
    if w <= 0 or h <= 0:
        raise DriverError(f"frame has no size ({w}x{h})")
    if kind in (T.GRAY8, T.RAW8, T.YUV400p):
        return np.ascontiguousarray(_plane(data, 0, h, stride, w))
    if kind in (T.BGR888i, T.RGB888i):
        img = _plane(data, 0, h, stride, 3 * w).reshape(h, w, 3)
        return np.ascontiguousarray(img[..., ::-1] if kind == T.RGB888i else img)
    plane_h = frame.getPlaneHeight() or h
    if kind in (T.BGR888p, T.RGB888p):
        planes = [_plane(data, i * stride * plane_h, h, stride, w) for i in range(3)]
        img = np.stack(planes if kind == T.BGR888p else planes[::-1], axis=-1)
        return np.ascontiguousarray(img)
    if kind in (T.NV12, T.NV21):
        if w % 2 or h % 2:
            raise DriverError(f"{kind.name} frame size {w}x{h} must be even")
        y = _plane(data, 0, h, stride, w)
        uv = _plane(data, stride * plane_h, h // 2, stride, w)
        yuv = np.concatenate([y, uv], axis=0)
        code = cv2.COLOR_YUV2BGR_NV12 if kind == T.NV12 else cv2.COLOR_YUV2BGR_NV21
        return np.asarray(cv2.cvtColor(yuv, code), dtype=np.uint8)
    if kind == T.YUV420p:
        if w % 2 or h % 2:
            raise DriverError(f"YUV420p frame size {w}x{h} must be even")
        cstride = stride // 2
        u_off = stride * plane_h
        v_off = u_off + cstride * (plane_h // 2)
        planes = [
            _plane(data, 0, h, stride, w),
            _plane(data, u_off, h // 2, cstride, w // 2),
            _plane(data, v_off, h // 2, cstride, w // 2),
        ]
        # OpenCV wants I420 as one (3H/2, W) block: Y, then U and V packed flat.
        i420 = np.concatenate([np.ascontiguousarray(p).reshape(-1) for p in planes]).reshape(h * 3 // 2, w)
        return np.asarray(cv2.cvtColor(i420, cv2.COLOR_YUV2BGR_I420), dtype=np.uint8)
    raise DriverError(f"unsupported OAK frame type {kind.name} ({w}x{h}); request NV12, BGR888i or GRAY8")


def _f32(x: float) -> float:
    """The shortest decimal that round-trips a float32 (the EEPROM stores float32)."""
    return float(str(np.float32(x)))


def trim_distortion(coeffs: NDArray[np.float64]) -> NDArray[np.float64]:
    """The shortest valid OpenCV coefficient vector (4, 5, 8, 12 or 14) that keeps every non-zero."""
    d = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    if d.size > 14:
        if np.any(d[14:] != 0):
            raise DriverError(f"{d.size} distortion coefficients, more than OpenCV's 14")
        d = d[:14]
    nz = np.flatnonzero(d)
    last = int(nz[-1]) + 1 if nz.size else 0
    for n in VALID_DIST_LENGTHS:
        if n >= last and n <= max(d.size, 4):
            out = np.zeros(n)
            out[: min(n, d.size)] = d[:n]
            return out
    raise DriverError(f"cannot represent {d.size} distortion coefficients as OpenCV's")


def camera_model_from_calibration(
    calib: dai.CalibrationHandler, socket: dai.CameraBoardSocket, width: int, height: int, source: str = "device"
) -> CameraModel:
    """The factory intrinsics of one camera as the station's CameraModel at width x height px.

    depthai scales (and, for another aspect ratio, centre-crops) the calibrated matrix to the
    requested size. Only the perspective (OpenCV rational/thin-prism/tilt) model maps onto
    CameraModel; a fisheye or other model raises DriverError, as does a missing calibration.
    """
    try:
        if not calib.hasCameraCalibration(socket):
            raise DriverError(f"{source}: no factory calibration for {socket.name}")
        K = np.array(calib.getCameraIntrinsics(socket, int(width), int(height)), dtype=np.float64)
        model = calib.getDistortionModel(socket)
        dist = np.array([_f32(c) for c in calib.getDistortionCoefficients(socket)], dtype=np.float64)
    except RuntimeError as e:
        raise DriverError(f"{source}: cannot read the calibration of {socket.name}: {e}") from e
    if model != dai.CameraModel.Perspective:
        raise DriverError(
            f"{source}: {socket.name} is calibrated with the {model.name} model; the station needs Perspective (OpenCV)"
        )
    K = np.vectorize(_f32)(K)
    K[2] = (0.0, 0.0, 1.0)
    try:
        return CameraModel(int(width), int(height), K, trim_distortion(dist))
    except ValueError as e:
        raise DriverError(f"{source}: calibration of {socket.name} is unusable: {e}") from e


# --- the device link ------------------------------------------------------------------------
_GATE_SCRIPT = """
# One frame out per request in: the newest frame that arrives after the request.
while True:
    node.inputs['request'].get()
    node.inputs['frames'].tryGet()
    node.outputs['still'].send(node.inputs['frames'].get())
"""


@dataclass
class OakLink:
    """What an open OAK pipeline gives the driver: queues, calibration, camera features.

    frames: host queue of ImgFrames; control: queue taking CameraControl; request: queue taking
    a Buffer per wanted frame (device gate) or None (host gate); calibration: CalibrationHandler
    or None; has_autofocus: the camera has a focus motor. Tests build one from host queues.
    """

    frames: dai.MessageQueue
    control: dai.InputQueue | dai.MessageQueue
    request: dai.InputQueue | dai.MessageQueue | None = None
    calibration: dai.CalibrationHandler | None = None
    has_autofocus: bool = True
    sensor: str = ""
    device_id: str = ""
    pipeline: dai.Pipeline | None = None
    device: dai.Device | None = None

    def close(self) -> None:
        _stop_quietly(self.pipeline, self.device)


def _stop_quietly(pipeline: dai.Pipeline | None, device: dai.Device | None) -> None:
    """Stop the pipeline, then close the device; errors ignored (the link is going anyway)."""
    if pipeline is not None:
        with contextlib.suppress(Exception):
            pipeline.stop()
    if device is not None:
        with contextlib.suppress(Exception):
            device.close()


def _describe_search(target: str | None, opts: OakOptions) -> str:
    what = "any OAK device" if target is None else f"OAK device {target!r}"
    via = "any link" if opts.protocol == "any" else opts.protocol.upper()
    return f"{what} over {via} within {opts.search_timeout:g} s"


def _find_device(address: str, target: str | None, opts: OakOptions) -> dai.Device:
    """Connect to the device, failing with a DriverError within about the search timeout."""
    proto = _PROTOCOLS[opts.protocol]
    env = {
        "DEPTHAI_SEARCH_TIMEOUT": str(int(opts.search_timeout * 1000)),
        "DEPTHAI_PROTOCOL": None if proto is None else opts.protocol,
    }
    if proto is None:
        env.pop("DEPTHAI_PROTOCOL")  # keep the user's own restriction, if any
    hint = "is it plugged in and powered, and (USB on Linux) is the udev rule for 03e7 installed?"
    with _env(**env):
        if target is None:
            try:
                found, info = dai.Device.getAnyAvailableDevice(_dt.timedelta(seconds=opts.search_timeout))
            except RuntimeError as e:  # raised at once when no link of that kind works at all
                raise ConnectionLostError(f"camera {address}: could not find {_describe_search(target, opts)} ({e}); {hint}") from e
            if not found:
                raise ConnectionLostError(f"camera {address}: could not find {_describe_search(target, opts)}; {hint}")
        else:
            info = dai.DeviceInfo(target)
            if proto is not None:
                info.protocol = proto  # else depthai also searches the other links
        try:
            return dai.Device(info)
        except RuntimeError as e:
            raise ConnectionLostError(f"camera {address}: could not connect to {_describe_search(target, opts)}: {e}") from e


def open_link(address: str, target: str | None, opts: OakOptions) -> OakLink:
    """Connect, build and start the full-resolution pipeline for one camera socket."""
    device = _find_device(address, target, opts)
    device_id = ""
    pipeline: dai.Pipeline | None = None
    try:
        device_id = device.getDeviceId()
        socket = opts.board_socket
        features = {f.socket: f for f in device.getConnectedCameraFeatures()}
        if socket not in features:
            have = ", ".join(s.name for s in features) or "none"
            raise DriverError(f"camera {address}: device {device_id} has no camera on {socket.name} (has {have})")
        has_autofocus = bool(features[socket].hasAutofocus)
        sensor = str(features[socket].sensorName)
        calibration: dai.CalibrationHandler | None = None
        try:
            calibration = device.readCalibration()
        except RuntimeError as e:
            log.warning("camera %s: no readable factory calibration: %s", address, e)
        pipeline = dai.Pipeline(device)
        cam = pipeline.create(dai.node.Camera).build(socket)
        out = cam.requestFullResolutionOutput(fps=opts.fps, useHighestResolution=opts.highest)
        if opts.gate == "device":
            script = pipeline.create(dai.node.Script)
            script.setScript(_GATE_SCRIPT, "still_gate")
            out.link(script.inputs["frames"])
            script.inputs["frames"].setBlocking(False)
            script.inputs["frames"].setMaxSize(1)
            request: dai.InputQueue | None = script.inputs["request"].createInputQueue()
            frames = script.outputs["still"].createOutputQueue(4, False)
        else:
            request = None
            frames = out.createOutputQueue(2, False)
        control = cam.inputControl.createInputQueue()
        pipeline.start()
        return OakLink(frames=frames, control=control, request=request, calibration=calibration,
                       has_autofocus=has_autofocus, sensor=sensor,
                       device_id=device_id, pipeline=pipeline, device=device)
    except DriverError:
        _stop_quietly(pipeline, device)
        raise
    except RuntimeError as e:
        _stop_quietly(pipeline, device)
        raise DriverError(f"camera {address}: could not start the capture pipeline on {device_id}: {e}") from e


class OakCamera:
    """An OAK camera socket as ``drivers.protocols.Camera``. See the module doc for the still path."""

    def __init__(self, address: str = "oak://", **options: Any) -> None:
        self.address = address
        self.target, opts = parse_address(address)
        try:
            self.options = replace(opts, **options)
        except (TypeError, ValueError) as e:
            raise AddressError(f"camera {address!r}: bad options {options}: {e}") from e
        self._link: OakLink | None = None
        self._want = CameraSettings()
        self._size: tuple[int, int] | None = None
        self._last: CameraSettings | None = None
        self._lock = threading.RLock()

    # --- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        """Find and open the device, start the stream, and take one frame to learn its size."""
        with self._lock:
            if self._link is not None:
                return
            self.attach(open_link(self.address, self.target, self.options))

    def attach(self, link: OakLink) -> None:
        """Use an already open link (``open()`` builds one; tests pass host queues)."""
        with self._lock:
            self._link = link
            try:
                frame = self._wait_frame(CameraSettings(), self.options.capture_timeout)
            except DriverError:
                self.close()
                raise
            self._size = (frame.getWidth(), frame.getHeight())

    def close(self) -> None:
        with self._lock:
            link, self._link = self._link, None
            if link is not None:
                link.close()

    def __enter__(self) -> OakCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require(self) -> OakLink:
        if self._link is None:
            raise DriverError(f"camera {self.address} is not open (call open() first)")
        return self._link

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) of the stills in px, known once open."""
        return self._size

    # --- Camera protocol --------------------------------------------------------------------
    def configure(self, settings: CameraSettings) -> None:
        """Apply manual exposure (us), ISO and lens position (0..255); None leaves that one automatic.

        The sensor sets exposure and ISO together: when only one is given, the other is held at
        the value the auto-exposure last chose. Manual values are what ``capture()`` waits to see
        applied; automatic ones leave nothing to check, so the first fresh frame is taken.
        """
        with self._lock:
            link = self._require()
            if settings.exposure_us is not None and settings.exposure_us <= 0:
                raise DriverError(f"camera {self.address}: exposure must be > 0 us, got {settings.exposure_us}")
            if settings.iso is not None and settings.iso <= 0:
                raise DriverError(f"camera {self.address}: ISO must be > 0, got {settings.iso}")
            if settings.focus is not None:
                if not 0 <= settings.focus <= 255:
                    raise DriverError(f"camera {self.address}: lens position must be 0..255, got {settings.focus}")
                if not link.has_autofocus:
                    raise DriverError(f"camera {self.address}: {self.options.socket} ({link.sensor}) has fixed focus")
            exp, iso = settings.exposure_us, settings.iso
            if (exp is None) != (iso is None):
                last = self._last or frame_settings(self._wait_frame(CameraSettings(), self.options.capture_timeout))
                exp = exp if exp is not None else last.exposure_us
                iso = iso if iso is not None else last.iso
            ctrl = dai.CameraControl()
            if exp is not None and iso is not None:
                ctrl.setManualExposure(int(exp), int(iso))
            else:
                ctrl.setAutoExposureEnable()
            if settings.focus is not None:
                ctrl.setManualFocus(int(settings.focus))
            elif link.has_autofocus:
                ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.CONTINUOUS_PICTURE)
            self._send(link.control, ctrl, "camera control")
            self._want = CameraSettings(exposure_us=exp, iso=iso, focus=settings.focus)

    def capture(self) -> Still:
        """A full-resolution still exposed after this call, with the configured settings applied."""
        with self._lock:
            frame = self._wait_frame(self._want, self.options.capture_timeout)
            return Still(
                image=frame_to_image(frame),
                timestamp_s=timestamp_s(frame),
                settings=frame_settings(frame),
                meta=self._frame_meta(frame),
            )

    def _frame_meta(self, frame: dai.ImgFrame) -> JsonObject:
        """JSON-friendly per-frame facts for the shot record."""
        link = self._require()
        meta: JsonObject = {
            "camera": "oak",
            "device_id": link.device_id,
            "sensor": link.sensor,
            "socket": self.options.socket,
            "sequence": int(frame.getSequenceNum()),
            "exposure_start_s": exposure_start_s(frame),
            "wb_color_temp_k": int(frame.getColorTemperature()),
        }
        with contextlib.suppress(*_LINK_ERRORS, AttributeError):
            t = frame.getSensorTemperature()
            if t is not None:
                meta["sensor_temperature_c"] = float(t)
        return meta

    def intrinsics(self) -> CameraModel | None:
        """Factory intrinsics at the still resolution, or None when the device stores none."""
        with self._lock:
            link = self._require()
            if link.calibration is None or self._size is None:
                return None
            sock = self.options.board_socket
            try:
                if not link.calibration.hasCameraCalibration(sock):
                    return None
            except RuntimeError:
                return None
            return camera_model_from_calibration(link.calibration, sock, *self._size, source=f"camera {self.address}")

    # --- the gate ---------------------------------------------------------------------------
    def _send(self, queue: dai.InputQueue | dai.MessageQueue, msg: dai.ADatatype, what: str) -> None:
        try:
            queue.send(msg)
        except _LINK_ERRORS as e:
            raise ConnectionLostError(f"camera {self.address}: sending {what} failed (device gone?): {e}") from e

    def _wait_frame(self, want: CameraSettings, timeout_s: float) -> dai.ImgFrame:
        """The first frame exposed after now whose metadata matches ``want``; bounded by timeout_s."""
        link = self._require()
        # (a static method; depthai's stub declares it as an instance method)
        t_request = dai.Clock.now().total_seconds()  # type: ignore[call-arg]
        deadline = time.monotonic() + timeout_s
        with contextlib.suppress(*_LINK_ERRORS):
            link.frames.tryGetAll()  # leftovers from before this request
        stale = mismatched = 0
        pending = False
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if link.request is not None and not pending:
                self._send(link.request, dai.Buffer(), "still request")
                pending = True
            try:
                msg = link.frames.get(_dt.timedelta(seconds=min(remaining, 0.5)))
            except _LINK_ERRORS as e:
                raise ConnectionLostError(f"camera {self.address}: frame stream lost: {e}") from e
            if msg is None:
                pending = False  # ask again: the request or its frame may have been dropped
                continue
            pending = False
            if not isinstance(msg, dai.ImgFrame):
                continue
            got = frame_settings(msg)
            self._last = got
            if exposure_start_s(msg) < t_request:
                stale += 1
                continue
            if not settings_applied(got, want, self.options):
                mismatched += 1
                continue
            return msg
        last = self._last
        raise DriverTimeoutError(
            f"camera {self.address}: no frame with {_fmt(want)} applied within {timeout_s:g} s "
            f"({stale} older frames, {mismatched} with other settings; last frame had "
            f"{_fmt(last) if last else 'none'})"
            + (f"; at fps={self.options.fps:g} exposures above {1e6 / self.options.fps:.0f} us cannot apply"
               if self.options.fps and want.exposure_us and want.exposure_us > 1e6 / self.options.fps else "")
        )


def _fmt(s: CameraSettings) -> str:
    parts = [f"exposure {s.exposure_us} us" if s.exposure_us is not None else "auto exposure"]
    if s.iso is not None:
        parts.append(f"ISO {s.iso}")
    parts.append(f"lens {s.focus}" if s.focus is not None else "auto focus")
    return ", ".join(parts)


def list_devices(protocol: str = "usb") -> list[tuple[str, str, str]]:
    """(device id, name, state) of every reachable OAK device over the given link kind."""
    restrict = {} if _PROTOCOLS[protocol] is None else {"DEPTHAI_PROTOCOL": protocol}
    with _env(**restrict):
        try:
            infos = dai.Device.getAllAvailableDevices()
        except RuntimeError:
            return []
    return [(i.getDeviceId(), i.name, i.state.name) for i in infos]


register("camera", "oak", OakCamera)
