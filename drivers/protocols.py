"""The small Protocols every device sits behind. SI units (rad, m, s) cross these interfaces.

A driver is built from an address string (see ``drivers.registry``) so tests and the simulated
station swap hardware for simulators by address alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from calib.camera import CameraModel

# A JSON document (what json.load returns and json.dump takes). The one alias for JSON across the
# code: defined here, the lowest module that both drivers/ and station/ may import.
JsonValue: TypeAlias = "bool | int | float | str | list[JsonValue] | dict[str, JsonValue] | None"
JsonObject: TypeAlias = "dict[str, JsonValue]"


@dataclass(frozen=True)
class RobotState:
    """A snapshot of the controller's state."""

    connected: bool
    moving: bool
    protective_stop: bool = False
    emergency_stop: bool = False
    program_running: bool = False
    motion_enabled: bool = False
    detail: str = ""


@runtime_checkable
class MotionHandle(Protocol):
    """An asynchronous move under way."""

    def progress(self) -> float:
        """Fraction of the move completed, 0..1."""

    def done(self) -> bool:
        """True once the move is over (arrived, stopped or ended by a fault). A driver that learns
        of a fault while polling (protective stop, lost link, controller not answering) may raise
        its DriverError here at once; ``wait`` raises it too."""

    def wait(self, timeout_s: float) -> None:
        """Block until the move ends; raise DriverError on fault or DriverTimeoutError."""


@runtime_checkable
class Robot(Protocol):
    """A serial arm. Connects read-only; ``enable_motion`` must be called before any move."""

    address: str

    def connect(self) -> None: ...

    def enable_motion(self) -> None: ...

    def joint_names(self) -> tuple[str, ...]: ...

    def read_joints(self) -> NDArray[np.float64]:
        """(n,) joint positions in rad, as the controller reports them now."""

    def read_joint_velocities(self) -> NDArray[np.float64]:
        """(n,) joint velocities in rad/s."""

    def read_flange_pose(self) -> NDArray[np.float64]:
        """(4, 4) T_base_flange as the controller computes it (its own nominal model)."""

    def move_joints(self, q: NDArray[np.float64], speed: float, accel: float, timeout_s: float) -> None:
        """Blocking joint move to q (rad) with speed (rad/s) and acceleration (rad/s^2) caps."""

    def move_joints_async(self, q: NDArray[np.float64], speed: float, accel: float) -> MotionHandle: ...

    def stop(self) -> None:
        """Decelerate to rest now. Safe to call at any time, also when not moving."""

    def state(self) -> RobotState:
        """The controller's state now; ``connected`` is True only when it was read from the
        controller just now (a stop is confirmed only by connected and not moving)."""

    def preflight(self) -> list[str]:
        """What stops an unattended run from taking the arm now, one sentence each (empty: it may be
        taken): e.g. not in remote control, a protective stop, another program running, no RSI
        program waiting. Connects read-only if needed; never moves or changes the controller."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class CameraSettings:
    """Manual capture settings; None leaves the device's automatic control on."""

    exposure_us: int | None = None
    iso: int | None = None
    focus: int | None = None


# The key under which a simulated camera puts its ground truth in ``Still.meta`` (the true (4, 4)
# T_board_camera as nested lists); the acquisition records it in the shot, reports compare to it.
TRUTH_KEY = "sim_true_T_board_camera"


@dataclass(frozen=True, eq=False)
class Still:
    """One captured image. image: (H, W) or (H, W, 3) uint8 (BGR); timestamp_s: device or host time."""

    image: NDArray[np.uint8]
    timestamp_s: float
    settings: CameraSettings = field(default_factory=CameraSettings)
    # Extra facts the device reports with the frame (sensor temperature, frame number...). A simulated
    # camera also puts its ground truth here (under TRUTH_KEY), which the acquisition
    # records in the shot so reports can show the error against the truth.
    meta: Mapping[str, JsonValue] = field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    address: str

    def open(self) -> None: ...

    def configure(self, settings: CameraSettings) -> None: ...

    def capture(self) -> Still: ...

    def intrinsics(self) -> CameraModel | None:
        """Factory intrinsics for the capture resolution, when the device stores them."""

    def close(self) -> None: ...


@runtime_checkable
class Instrument(Protocol):
    """A line-oriented (SCPI-style) serial instrument."""

    address: str

    def request(self, line: str, timeout_s: float = 1.0) -> str:
        """Send one command line and return the reply line (without terminator)."""

    def send(self, line: str) -> None: ...

    def identify(self) -> str: ...

    def close(self) -> None: ...
