"""The control script ur_rtde uploads, emulated: its command codes, its register handshake
(ready/done in output_int_register_0, async progress in output_int_register_2) and its main loop."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib import se3
from mocks.ur_controller.motion import pose_T

if TYPE_CHECKING:
    from mocks.ur_controller.controller import URController

F64 = NDArray[np.float64]

# ur_rtde's command codes (RTDE::RobotCommand::Type) -> names used in logs and refusal faults.
COMMAND_NAMES = {
    0: "no_cmd", 1: "movej", 2: "movej_ik", 3: "movel", 4: "movel_fk", 6: "force_mode", 7: "force_mode_stop",
    8: "zero_ft_sensor", 9: "speedj", 10: "speedl", 11: "servoj", 12: "servoc", 13: "set_std_digital_out",
    14: "set_tool_digital_out", 15: "speed_stop", 16: "servo_stop", 17: "set_payload", 18: "teach_mode",
    19: "end_teach_mode", 20: "force_mode_set_damping", 21: "force_mode_set_gain_scaling", 22: "set_speed_slider",
    23: "set_std_analog_out", 24: "servol", 25: "tool_contact", 26: "get_steptime",
    27: "get_actual_joint_positions_history", 28: "get_target_waypoint", 29: "set_tcp",
    30: "get_inverse_kinematics_args", 31: "protective_stop", 33: "stopl", 34: "stopj", 35: "set_watchdog",
    36: "is_pose_within_safety_limits", 37: "is_joints_within_safety_limits", 38: "get_joint_torques",
    39: "pose_trans", 40: "get_tcp_offset", 41: "jog_start", 42: "jog_stop", 43: "get_forward_kinematics_default",
    44: "get_forward_kinematics_args", 45: "move_path", 46: "get_inverse_kinematics_default", 47: "is_steady",
    48: "set_conf_digital_out", 51: "move_until_contact", 52: "freedrive_mode", 53: "end_freedrive_mode",
    54: "get_freedrive_status", 55: "set_external_force_torque", 56: "ft_rtde_input_enable",
    57: "enable_external_ft_sensor", 58: "get_actual_tool_flange_pose", 59: "set_gravity",
    60: "get_inverse_kinematics_has_solution_default", 61: "get_inverse_kinematics_has_solution_args",
    62: "start_contact_detection", 63: "stop_contact_detection", 64: "read_contact_detection",
    65: "set_target_payload", 66: "direct_torque", 67: "get_mass_matrix",
    68: "get_coriolis_and_centrifugal_torques", 69: "get_target_joint_accelerations", 70: "get_jacobian",
    71: "get_jacobian_time_derivative", 254: "internal", 255: "stop_script",
}
# The control script's "realtime" commands: processed and answered with ready, never with done.
_REALTIME_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
# Commands the emulation accepts without effect on the simulated arm (66-71 are placeholders in
# the 1.6.5 script too: ur_rtde computes those itself).
_ACCEPTED_NOOPS = {8, 17, 20, 21, 59, 65, 66, 67, 68, 69, 70, 71}


class ProgramKilled(Exception):
    """The running program was stopped or replaced: unwind its thread."""


class ScriptError(Exception):
    """A runtime error in the program: the controller stops it."""


@dataclass
class Program:
    name: str
    kind: str  # "rtde_control" (emulated) or "other"
    text: str
    script: "ControlScript | None" = None


def _int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= (1 << 31) else v


class ControlScript:
    """Emulation of the main loop of ur_rtde's rtde_control.script (the 14.02.2024 version that
    ur_rtde 1.6.5 uploads), on the controller's registers with its register offsets."""

    def __init__(self, ctrl: URController, name: str, int_off: int, float_off: int) -> None:
        self.ctrl = ctrl
        self.name = name
        self.io = int_off
        self.fo = float_off
        self.killed = False
        self.async_wr_count = 0
        self.async_op_id = 0
        self.async_move = False  # a "move_thrd" is running
        self.async_stop = False  # a "stop_thrd" is running
        self._thread = threading.Thread(target=self._main, name=f"urscript-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def kill(self) -> None:
        self.killed = True

    # registers, with the program's offsets
    def rin(self, i: int) -> int:
        return self.ctrl.in_int[i + self.io]

    def fin(self, i: int) -> float:
        return self.ctrl.in_double[i + self.fo]

    def wout(self, i: int, v: int) -> None:
        if self.killed:
            raise ProgramKilled()
        self.ctrl.out_int[i + self.io] = _int32(v)

    def fout(self, i: int, v: float) -> None:
        if self.killed:
            raise ProgramKilled()
        self.ctrl.out_double[i + self.fo] = float(v)

    def sync(self) -> None:
        self.ctrl.wait_cycle(self)
        self._poll_threads()

    def _poll_threads(self) -> None:
        """The script's move/stop threads finish when the arm comes to rest."""
        if (self.async_move or self.async_stop) and not self.ctrl.moving():
            self.async_move = self.async_stop = False
            self.write_async(-1)

    def write_async(self, value: int) -> None:
        """The script's write_async_progress_register (op id, change count, running bit, progress)."""
        self.async_wr_count += 1
        if self.async_wr_count > 127:
            self.async_wr_count = 0
        if value == 0:
            self.async_op_id += 1
            if self.async_op_id > 127:
                self.async_op_id = 0
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.wout(2, reg)

    def _main(self) -> None:
        try:
            self.write_async(-1)  # reset_async_progress
            self.wout(0, 1)  # signal_ready
            executing = False
            keep_running = True
            while keep_running:
                cmd = self.rin(0)
                if cmd in _REALTIME_COMMANDS:
                    keep_running = self.process(cmd)
                    self.wout(0, 1)
                elif cmd == 0:
                    executing = False
                    self.wout(0, 1)
                else:
                    if not executing:
                        keep_running = self.process(cmd)
                    executing = True
                self.sync()
            self.ctrl.program_finished(self, None)
        except ProgramKilled:
            pass
        except ScriptError as e:
            self.ctrl.program_finished(self, str(e))
        except Exception as e:  # a bug in the emulation: stop the program, say why
            self.ctrl.program_finished(self, f"simulator error: {e!r}")

    def _stop_async_move(self) -> None:
        if self.async_move:
            self.async_move = False
            self.write_async(-1)

    def _wait_until_still(self) -> None:
        while self.ctrl.moving():
            self.sync()

    def _q(self, first: int = 0) -> F64:
        return np.array([self.fin(first + i) for i in range(6)])

    def _pose_out(self, pose: F64) -> None:
        for i in range(6):
            self.fout(i, pose[i])

    def process(self, cmd: int) -> bool:
        """One command; returns False for stop script (which ends the program)."""
        ctrl = self.ctrl
        name = COMMAND_NAMES.get(cmd, f"command {cmd}")
        ctrl._log(f"script command {cmd} ({name})")
        ctrl.command_counts[name] += 1
        delay = ctrl.faults.command_delay_s
        if delay > 0:  # a slow controller: the program acts late
            t_end = time.monotonic() + delay
            while time.monotonic() < t_end:
                self.sync()
        if name in ctrl.faults.refuse_commands:
            raise ScriptError(f"{name}: refused by the controller (injected fault)")
        if cmd == 255:
            return False
        if cmd in (1, 2):
            if cmd == 1:
                q = self._q(0)
            else:
                q = ctrl.inverse_kinematics(self._q(0))
            v, a, asynchronous = self.fin(6), self.fin(7), self.rin(1)
            self._stop_async_move()
            ctrl.start_move(q, v, a)
            if asynchronous == 1:
                self.async_move = True
                self.write_async(0)  # the move thread's signal_async_operation_started
            else:
                self._wait_until_still()
        elif cmd in (3, 4):
            pose = self._q(0) if cmd == 3 else ctrl._pose(self._q(0))  # movel_fk: the pose of joints q
            v, a, asynchronous = self.fin(6), self.fin(7), self.rin(1)
            self._stop_async_move()
            if ctrl.moving():  # a new move interrupts the one under way: come to rest first
                ctrl.brake(4.0, reason="movel")
                self._wait_until_still()
            path = ctrl.plan_linear(pose, v, a, name)  # refuses (runtime error) before anything moves
            if path is not None:
                ctrl.start_linear_move(path, v, a)
            if asynchronous == 1:
                self.async_move = True
                self.write_async(0)
            else:
                self._wait_until_still()
        elif cmd in (33, 34):
            decel, asynchronous = self.fin(0), self.rin(1)
            stop_move = True
            if self.async_stop:
                stop_move = False
                self.async_stop = False
                self.write_async(-1)
            if stop_move:
                self._stop_async_move()
            ctrl.brake(decel, reason=name)
            if asynchronous == 1:
                self.async_stop = True
                self.write_async(0)
            else:
                self._wait_until_still()
        elif cmd == 31:
            ctrl.protective_stop("protective_stop() called by the control script")
        elif cmd == 35:
            reg = f"input_int_register_{self.io}"
            min_hz = self.fin(0)
            if min_hz > 0:
                with ctrl._lock:
                    ctrl._in_update_wall.setdefault(reg, time.monotonic())
                    ctrl._watchdog = (reg, min_hz)
        elif cmd == 29:
            ctrl.tcp_offset = self._q(0)
        elif cmd == 40:
            self._pose_out(ctrl.tcp_offset)
        elif cmd == 43:
            self._pose_out(ctrl._pose(ctrl.motion.state()[0]))
        elif cmd == 44:
            self._pose_out(ctrl._pose(self._q(0), self._q(6)))
        elif cmd == 58:
            self._pose_out(ctrl._pose(ctrl.motion.state()[0], np.zeros(6)))
        elif cmd == 47:
            self.wout(1, 0 if ctrl.moving() else 1)
        elif cmd == 26:
            self.fout(0, 1.0 / ctrl.config.frequency_hz)
        elif cmd in (30, 46):
            q = ctrl.inverse_kinematics(self._q(0), self._q(6) if cmd == 30 else None)
            for i in range(6):
                self.fout(i, q[i])
        elif cmd == 39:
            T = pose_T(self._q(0)) @ pose_T(self._q(6))
            self._pose_out(np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])]))
        elif cmd in _ACCEPTED_NOOPS:
            pass
        elif cmd in COMMAND_NAMES:
            raise ScriptError(f"{name} is not emulated by the UR simulator (moveJ, moveL, stopJ/stopL, stopScript, "
                               "kinematics queries and setters are)")
        # an unknown code: the real script has no branch for it and just signals done
        if cmd not in _REALTIME_COMMANDS:
            self.wout(0, 2)  # signal_done_with_cmd
        return True
