"""One exit-code table for every ``station`` command (README "Exit codes", and each ``--help``).

The CLI's handler maps what ended a command to one of these; scripts and the scheduled
recalibration branch on them, so their meaning never changes.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Process exit status of a ``station`` command."""

    OK = 0  # success; for check/recalibrate: the cell is in tolerance at the end
    INTERNAL = 1  # an unexpected internal error (the last-resort handler wrote the traceback to the log)
    USAGE = 2  # a usage or input error: bad option, file, config or dataset
    ATTENTION = 3  # the cell needs attention: drift found and not fixed, or a new model rejected
    FAULT_STOPPED = 4  # a device fault; the arm's stop was confirmed from the controller's state
    FAULT_UNCONFIRMED = 5  # a device fault; the arm's state could not be confirmed: check the cell
    INTERRUPTED = 130  # interrupted (Ctrl-C / SIGINT)


EXIT_CODES_HELP = """\b
Exit codes (every station command):
  0    success (check/recalibrate: the cell is in tolerance at the end)
  1    unexpected internal error (one line; the traceback is in station.log)
  2    usage or input error (option, file, config, dataset)
  3    the cell needs attention (drift not fixed, or a new model rejected)
  4    device fault, the arm's stop confirmed
  5    device fault, the arm's state unconfirmed: check the cell
  130  interrupted"""

__all__ = ["EXIT_CODES_HELP", "ExitCode"]
