"""The faults the UR simulator injects: what a test or ``--sim-fault`` asks of the controller."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class URFaults:
    """Faults the simulator injects (also settable at run time over the control channel).

    protective_stop_at_fraction: the first move that passes this fraction of its path triggers a
        protective stop (safety mode PROTECTIVE_STOP, the arm brakes, the program pauses).
    drop_at_fraction: likewise, but every connection is closed and the listeners go down for
        ``down_for_s`` wall seconds (a pulled cable / rebooting controller).
    stall_at_fraction: likewise, but the controller sends no RTDE data for ``stall_for_s`` wall
        seconds (a frozen controller; the sockets stay open).
    kill_at_fraction: likewise, but the controller process dies (SIGKILL) there.
    The fraction faults fire once, on a move started after they were set.
    command_delay_s: the control program takes this long (wall) before it acts on each command
        (a slow controller: ready/done come late).
    dashboard_delay_s: every dashboard reply comes this late (wall).
    package_delay_s: every RTDE data package leaves this late (wall).
    refuse_commands: control-script command names (COMMAND_NAMES values, e.g. "movej") the
        controller refuses: the program stops with a runtime error, as it does on an illegal move.
    remote_control: what "is in remote control" answers (ur_rtde refuses to control a robot in
        local mode).
    """

    protective_stop_at_fraction: float | None = None
    drop_at_fraction: float | None = None
    down_for_s: float = 0.0
    stall_at_fraction: float | None = None
    stall_for_s: float = 0.0
    kill_at_fraction: float | None = None
    command_delay_s: float = 0.0
    dashboard_delay_s: float = 0.0
    package_delay_s: float = 0.0
    refuse_commands: tuple[str, ...] = ()
    remote_control: bool = True

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> URFaults:
        d = dict(d)
        if "refuse_commands" in d:
            d["refuse_commands"] = tuple(d["refuse_commands"])
        return cls(**d)
