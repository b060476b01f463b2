"""Driver errors: part of the station's one hierarchy (root ``calib.errors.StationError``)."""

from __future__ import annotations

from calib.errors import StationError


class DriverError(StationError):
    """A device failed, refused, timed out or reported a fault. The message names device and address.

    ``exit_code``: a device fault that reaches the command line leaves the arm's state unconfirmed
    unless the caller confirmed it stopped (station.exitcodes.ExitCode.FAULT_UNCONFIRMED = 5; the
    acquisition sets 4 when it saw the arm at rest). drivers/ never imports station/: the number.
    """

    exit_code: int = 5


class AddressError(DriverError):
    """A device address or its options are malformed (scheme, form, option): a usage error found
    before any device was contacted, so nothing moved (exit code 2, station.exitcodes.USAGE)."""

    exit_code: int = 2


class ProtectiveStopError(DriverError):
    """The robot controller entered a protective or emergency stop."""


class ConnectionLostError(DriverError):
    """The connection to a device dropped or could not be made."""


class DriverTimeoutError(DriverError):
    """A device did not answer or finish in time."""


class MoveRefusedError(DriverError):
    """The device refused a motion command before anything moved (a target or profile outside what
    it accepts: joint or correction limits, per-cycle change). The arm is where it was; a caller can
    skip that target and go on."""
