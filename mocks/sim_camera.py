"""A simulated camera (drivers.protocols.Camera) that renders the board from the robot's TRUE pose.

The camera does not know which simulator moves the arm: it samples ``q_true_source()`` (the
in-process sim robot's true joints, or a shared-memory mirror of a simulator in another process)
at the start and the end of the exposure and renders the world's board at the mid-exposure pose.
If the arm moved during the exposure the image is blurred by the board centre's travel on the
sensor (a box blur of length L has sigma L / sqrt(12)), as a real rolling/global shutter would
smear it. The Still carries the host time of mid-exposure and, in ``meta``, the simulator's ground
truth (under ``drivers.protocols.TRUTH_KEY``, and ``sim_q_true``) for reports.

Faults on purpose: ``occlude_next(n)`` (the next n frames show no board: someone stands in the
way), ``fail_next(n)`` / ``fail_at_frame(k)`` (captures that raise DriverError), ``freeze()``
(from now on every capture returns the last frame again: a stuck camera). ``world`` may be
replaced while it runs (e.g. by one whose board was bumped).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib import se3
from calib.camera import CameraModel
from drivers.errors import DriverError
from drivers.protocols import TRUTH_KEY, CameraSettings, Still
from mocks.motion import SimClock

F64 = NDArray[np.float64]


class SimCamera:
    """world: a mocks.world.SimWorld (camera model, board, true kinematics);
    q_true_source: () -> (n,) true joint positions, rad; clock: the simulation clock (exposure and
    readout take simulated time); exposure_s / readout_s: simulated seconds per capture;
    blur_sigma_px / noise_std: optical blur and sensor noise of every frame; seed: noise stream."""

    def __init__(
        self,
        address: str,
        world: Any,
        q_true_source: Callable[[], F64],
        *,
        clock: SimClock | None = None,
        exposure_s: float = 0.01,
        readout_s: float = 0.05,
        blur_sigma_px: float = 0.7,
        noise_std: float = 2.0,
        seed: int = 0,
    ) -> None:
        self.address = address
        self.world = world
        self.q_true_source = q_true_source
        self.clock = clock or SimClock(1.0)
        self.exposure_s = float(exposure_s)
        self.readout_s = float(readout_s)
        self.blur_sigma_px = float(blur_sigma_px)
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng([int(seed), 101])
        self.settings = CameraSettings()
        self._open = False
        self._lock = threading.Lock()
        self._occlude = 0
        self._fail = 0
        self._fail_frames: set[int] = set()
        self._frozen = False
        self._last: Still | None = None
        self.frames = 0

    # --- protocol ---------------------------------------------------------------------------

    def open(self) -> None:
        self._open = True

    def configure(self, settings: CameraSettings) -> None:
        self._require_open()
        if settings.exposure_us is not None and settings.exposure_us <= 0:
            raise DriverError(f"camera {self.address}: exposure must be > 0 us, got {settings.exposure_us}")
        self.settings = settings
        if settings.exposure_us is not None:
            self.exposure_s = settings.exposure_us * 1e-6

    def capture(self) -> Still:
        self._require_open()
        with self._lock:
            if self._fail > 0 or (self.frames + 1) in self._fail_frames:
                self._fail = max(0, self._fail - 1)
                self._fail_frames.discard(self.frames + 1)
                raise DriverError(f"camera {self.address}: capture failed (simulated device fault)")
            if self._frozen and self._last is not None:
                return self._last  # a stuck camera: the previous frame again, as it was
            occluded = self._occlude > 0
            if occluded:
                self._occlude -= 1
            self.frames += 1
            frame = self.frames
        q0 = np.asarray(self.q_true_source(), dtype=np.float64).copy()
        t0_host = time.time()
        self.clock.sleep(self.exposure_s)
        q1 = np.asarray(self.q_true_source(), dtype=np.float64).copy()
        t1_host = time.time()
        q_mid = 0.5 * (q0 + q1)
        T_board_camera = self.world.true_T_board_camera(q_mid)
        blur = self._blur_sigma(q0, q1)
        if occluded:
            image = self._occluded_frame()
        else:
            image = self.world.render(q_mid, self.rng, blur_sigma_px=blur, noise_std=self.noise_std)
        self.clock.sleep(self.readout_s)
        meta = {
            "frame": frame,
            TRUTH_KEY: T_board_camera.tolist(),
            "sim_q_true": q_mid.tolist(),
            "sim_motion_blur_px": float(blur),
            "sim_occluded": occluded,
        }
        still = Still(image=image, timestamp_s=0.5 * (t0_host + t1_host), settings=self.settings, meta=meta)
        self._last = still
        return still

    def intrinsics(self) -> CameraModel | None:
        return self.world.camera

    def close(self) -> None:
        self._open = False

    # --- faults -------------------------------------------------------------------------------

    def occlude_next(self, n: int = 1) -> None:
        """The next n frames show no board (an operator's hand, a cable in the way)."""
        with self._lock:
            self._occlude += int(n)

    def fail_next(self, n: int = 1) -> None:
        """The next n captures raise DriverError (a USB hiccup)."""
        with self._lock:
            self._fail += int(n)

    def freeze(self) -> None:
        """From now on every capture returns the last frame taken (image, time stamp and meta), as a
        stuck camera or driver does; before any frame was taken, the next one is taken and kept."""
        with self._lock:
            self._frozen = True

    def fail_at_frame(self, k: int) -> None:
        """The k-th capture from the camera's start (1 = first) raises DriverError."""
        with self._lock:
            self._fail_frames.add(int(k))

    # --- internals ----------------------------------------------------------------------------

    def _require_open(self) -> None:
        if not self._open:
            raise DriverError(f"camera {self.address}: not open; call open() first")

    def _blur_sigma(self, q0: F64, q1: F64) -> float:
        """Optical blur combined with the motion smear of the board centre between q0 and q1."""
        if float(np.max(np.abs(q1 - q0))) < 1e-9:
            return self.blur_sigma_px
        w, h = self.world.board.size_m
        c = np.array([w / 2, h / 2, 0.0, 1.0])
        px = []
        for q in (q0, q1):
            T_camera_board = se3.inv(self.world.true_T_board_camera(q))
            p = T_camera_board @ c
            if p[2] <= 1e-6:
                return self.blur_sigma_px
            px.append(self.world.camera.K[:2, :2] @ (p[:2] / p[2]))
        L = float(np.linalg.norm(px[1] - px[0]))
        return math.sqrt(self.blur_sigma_px**2 + L * L / 12.0)

    def _occluded_frame(self) -> NDArray[np.uint8]:
        cam = self.world.camera
        img = np.full((cam.height, cam.width), 60, np.float32)
        img += np.asarray(self.rng.normal(0.0, max(self.noise_std, 1.0), img.shape), dtype=np.float32)
        return np.clip(img, 0, 255).astype(np.uint8)
