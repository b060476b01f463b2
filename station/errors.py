"""The station's one error hierarchy, gathered for the app. The CLI prints these as one line."""

from __future__ import annotations

from calib.errors import CalibrationError, ModelError, StationError
from drivers.errors import ConnectionLostError, DriverError, DriverTimeoutError, ProtectiveStopError


class DatasetError(StationError):
    """A dataset folder is missing, malformed or inconsistent. Names the file, line and field."""


class ConfigError(StationError):
    """A station config file is missing or wrong. Names the file and key."""


__all__ = [
    "CalibrationError",
    "ConfigError",
    "ConnectionLostError",
    "DatasetError",
    "DriverError",
    "DriverTimeoutError",
    "ModelError",
    "ProtectiveStopError",
    "StationError",
]
