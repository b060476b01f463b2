"""Robot, safety and program states of the simulated controller, as RTDE and the dashboard report them."""

from __future__ import annotations

ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
STOPPED, PLAYING, PAUSED = 1, 2, 4
# safety_status_bits per safety mode (bit 10: "stopped due to safety").
SAFETY_BITS = {1: 1 << 0, 2: 1 << 1, 3: (1 << 2) | (1 << 10), 4: 1 << 3, 5: (1 << 4) | (1 << 10),
                6: (1 << 5) | (1 << 7) | (1 << 10), 7: (1 << 6) | (1 << 7) | (1 << 10),
                8: (1 << 8) | (1 << 10), 9: (1 << 9) | (1 << 10)}
JOINT_MODE = {RUNNING: 254, IDLE: 255, POWER_ON: 246, POWER_OFF: 239}  # JOINT_RUNNING_MODE etc.
