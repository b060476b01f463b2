"""Robot, safety and program states of the simulated controller, as RTDE and the dashboard report them.

The simulator's own names for the numbers of the UR RTDE guide (written here, not shared with
the driver: the simulator is an independent implementation of the controller's side).
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class RobotMode(IntEnum):
    """RTDE ``robot_mode``; the dashboard's "Robotmode: <name>"."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """RTDE ``safety_mode`` (and ``safety_status``); the dashboard's "Safetymode: <name>"."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class ProgramState(IntEnum):
    """RTDE ``runtime_state``; the first word of the dashboard's "programState" reply."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyBit(IntFlag):
    """RTDE ``safety_status_bits``."""

    NORMAL = 1 << 0
    REDUCED = 1 << 1
    PROTECTIVE_STOPPED = 1 << 2
    RECOVERY = 1 << 3
    SAFEGUARD_STOPPED = 1 << 4
    SYSTEM_EMERGENCY_STOPPED = 1 << 5
    ROBOT_EMERGENCY_STOPPED = 1 << 6
    EMERGENCY_STOPPED = 1 << 7
    VIOLATION = 1 << 8
    FAULT = 1 << 9
    STOPPED_DUE_TO_SAFETY = 1 << 10


class JointMode(IntEnum):
    """RTDE ``joint_mode`` (every joint alike) in each robot mode the simulator reports it for.

    Values as in UR's client-interface joint mode table (JOINT_MODE_POWER_OFF 239,
    JOINT_MODE_MOTOR_INITIALISATION 246, JOINT_MODE_RUNNING 253, JOINT_MODE_IDLE 255; 254 was the
    old C API's "initialisation", not a running joint)."""

    POWER_OFF = 239
    POWER_ON = 246  # JOINT_MODE_MOTOR_INITIALISATION: the joints power up
    RUNNING = 253
    IDLE = 255


# The safety modes in which the arm may move, and the emergency stops.
MOVABLE = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})
EMERGENCY_STOPS = frozenset({SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP})
POWERED = frozenset({RobotMode.POWER_ON, RobotMode.IDLE, RobotMode.RUNNING})

# safety_status_bits in each safety mode (0 for the modes not listed).
_STOP = SafetyBit.STOPPED_DUE_TO_SAFETY
SAFETY_BITS: dict[int, int] = {
    SafetyMode.NORMAL: SafetyBit.NORMAL,
    SafetyMode.REDUCED: SafetyBit.REDUCED,
    SafetyMode.PROTECTIVE_STOP: SafetyBit.PROTECTIVE_STOPPED | _STOP,
    SafetyMode.RECOVERY: SafetyBit.RECOVERY,
    SafetyMode.SAFEGUARD_STOP: SafetyBit.SAFEGUARD_STOPPED | _STOP,
    SafetyMode.SYSTEM_EMERGENCY_STOP: SafetyBit.SYSTEM_EMERGENCY_STOPPED | SafetyBit.EMERGENCY_STOPPED | _STOP,
    SafetyMode.ROBOT_EMERGENCY_STOP: SafetyBit.ROBOT_EMERGENCY_STOPPED | SafetyBit.EMERGENCY_STOPPED | _STOP,
    SafetyMode.VIOLATION: SafetyBit.VIOLATION | _STOP,
    SafetyMode.FAULT: SafetyBit.FAULT | _STOP,
}
# joint_mode in each robot mode (POWER_OFF's for the others).
JOINT_MODES: dict[int, JointMode] = {RobotMode.RUNNING: JointMode.RUNNING, RobotMode.IDLE: JointMode.IDLE,
                                     RobotMode.POWER_ON: JointMode.POWER_ON, RobotMode.POWER_OFF: JointMode.POWER_OFF}


def name_of(enum: type[IntEnum], value: int) -> str | None:
    """The name of a state value (None for a number the enum does not define)."""
    try:
        return enum(value).name
    except ValueError:
        return None
