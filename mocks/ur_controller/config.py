"""The UR simulator's ports, identity and process configuration."""

from __future__ import annotations

from dataclasses import dataclass, field

from mocks.ur_controller.faults import URFaults

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SCRIPT_PORT = 30003
CONTROL_PORT = 29990  # the simulator's own test channel (not a UR port)
SERVICE_PORTS = (DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT)

CONTROLLER_VERSION = (5, 15, 2, 124711)  # what RTDE 'v' reports (major, minor, bugfix, build)
SERIAL_NUMBER = "20235500042"
ROBOT_MODEL = "UR5"  # what "get robot model" answers on a UR5e


@dataclass(frozen=True)
class URSimConfig:
    """Everything the simulator process needs (picklable).

    host: the 127.0.0.x address to bind. time_scale: simulated seconds per wall second.
    robot, seed: the SimWorld. powered: start RUNNING (else POWER_OFF). q0: (n,) rad start joints
    (default the world's home). shared_state_name: publish the true joints there (attached; the
    parent creates it). frequency_hz: controller cycle (500 on e-Series). control_port: the
    JSON-lines test channel (0 disables it).
    """

    host: str = "127.0.0.2"
    time_scale: float = 1.0
    robot: str = "ur5e"
    seed: int = 0
    faults: URFaults = field(default_factory=URFaults)
    powered: bool = True
    q0: tuple[float, ...] | None = None
    shared_state_name: str | None = None
    frequency_hz: float = 500.0
    control_port: int = CONTROL_PORT
    verbose: bool = False


# ---------------------------------------------------------------------------------------- controller
