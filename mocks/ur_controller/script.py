"""The control script ur_rtde uploads, emulated: its command codes, its register handshake
(ready/done in output_int_register_0, async progress in output_int_register_2) and its main loop."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib import se3
from mocks.ur_controller.motion import pose_T

if TYPE_CHECKING:
    from mocks.ur_controller.controller import URController

F64 = NDArray[np.float64]

class Command(IntEnum):
    """ur_rtde's command codes (RTDE::RobotCommand::Type), read from input_int_register_0; the
    lower-case names are the ones logs and the refuse_commands fault use ("movej")."""

    NO_CMD = 0
    MOVEJ = 1
    MOVEJ_IK = 2
    MOVEL = 3
    MOVEL_FK = 4
    FORCE_MODE = 6
    FORCE_MODE_STOP = 7
    ZERO_FT_SENSOR = 8
    SPEEDJ = 9
    SPEEDL = 10
    SERVOJ = 11
    SERVOC = 12
    SET_STD_DIGITAL_OUT = 13
    SET_TOOL_DIGITAL_OUT = 14
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    TEACH_MODE = 18
    END_TEACH_MODE = 19
    FORCE_MODE_SET_DAMPING = 20
    FORCE_MODE_SET_GAIN_SCALING = 21
    SET_SPEED_SLIDER = 22
    SET_STD_ANALOG_OUT = 23
    SERVOL = 24
    TOOL_CONTACT = 25
    GET_STEPTIME = 26
    GET_ACTUAL_JOINT_POSITIONS_HISTORY = 27
    GET_TARGET_WAYPOINT = 28
    SET_TCP = 29
    GET_INVERSE_KINEMATICS_ARGS = 30
    PROTECTIVE_STOP = 31
    STOPL = 33
    STOPJ = 34
    SET_WATCHDOG = 35
    IS_POSE_WITHIN_SAFETY_LIMITS = 36
    IS_JOINTS_WITHIN_SAFETY_LIMITS = 37
    GET_JOINT_TORQUES = 38
    POSE_TRANS = 39
    GET_TCP_OFFSET = 40
    JOG_START = 41
    JOG_STOP = 42
    GET_FORWARD_KINEMATICS_DEFAULT = 43
    GET_FORWARD_KINEMATICS_ARGS = 44
    MOVE_PATH = 45
    GET_INVERSE_KINEMATICS_DEFAULT = 46
    IS_STEADY = 47
    SET_CONF_DIGITAL_OUT = 48
    MOVE_UNTIL_CONTACT = 51
    FREEDRIVE_MODE = 52
    END_FREEDRIVE_MODE = 53
    GET_FREEDRIVE_STATUS = 54
    SET_EXTERNAL_FORCE_TORQUE = 55
    FT_RTDE_INPUT_ENABLE = 56
    ENABLE_EXTERNAL_FT_SENSOR = 57
    GET_ACTUAL_TOOL_FLANGE_POSE = 58
    SET_GRAVITY = 59
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT = 60
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS = 61
    START_CONTACT_DETECTION = 62
    STOP_CONTACT_DETECTION = 63
    READ_CONTACT_DETECTION = 64
    SET_TARGET_PAYLOAD = 65
    DIRECT_TORQUE = 66
    GET_MASS_MATRIX = 67
    GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES = 68
    GET_TARGET_JOINT_ACCELERATIONS = 69
    GET_JACOBIAN = 70
    GET_JACOBIAN_TIME_DERIVATIVE = 71
    INTERNAL = 254
    STOP_SCRIPT = 255


# code -> lower-case name
COMMAND_NAMES = {c.value: c.name.lower() for c in Command}
_C = Command
# The control script's "realtime" commands: processed and answered with ready, never with done.
_REALTIME_COMMANDS = frozenset({_C.SERVOL, _C.SERVOJ, _C.SPEEDJ, _C.SPEEDL, _C.FORCE_MODE, _C.TOOL_CONTACT,
                                _C.GET_STEPTIME, _C.GET_ACTUAL_JOINT_POSITIONS_HISTORY, _C.GET_JOINT_TORQUES,
                                _C.GET_ACTUAL_TOOL_FLANGE_POSE, _C.DIRECT_TORQUE, _C.GET_MASS_MATRIX,
                                _C.GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES, _C.GET_TARGET_JOINT_ACCELERATIONS,
                                _C.GET_JACOBIAN, _C.GET_JACOBIAN_TIME_DERIVATIVE})
# Commands the emulation accepts without effect on the simulated arm (direct_torque .. jacobian
# are placeholders in the 1.6.5 script too: ur_rtde computes those itself).
_ACCEPTED_NOOPS = frozenset({_C.ZERO_FT_SENSOR, _C.SET_PAYLOAD, _C.FORCE_MODE_SET_DAMPING,
                             _C.FORCE_MODE_SET_GAIN_SCALING, _C.SET_GRAVITY, _C.SET_TARGET_PAYLOAD, _C.DIRECT_TORQUE,
                             _C.GET_MASS_MATRIX, _C.GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES,
                             _C.GET_TARGET_JOINT_ACCELERATIONS, _C.GET_JACOBIAN, _C.GET_JACOBIAN_TIME_DERIVATIVE})


class Handshake(IntEnum):
    """What the script writes to output_int_register_0 (its signal_ready / signal_done_with_cmd)."""

    READY = 1
    DONE = 2


# The script's registers (int registers, from the program's int offset).
IN_COMMAND = 0  # input: the command code
IN_ASYNC = 1  # input: 1 = run the move asynchronously
OUT_HANDSHAKE = 0  # output: Handshake
OUT_RESULT = 1  # output: an int answer (is_steady)
OUT_ASYNC_PROGRESS = 2  # output: the async progress register


class ProgramKilled(Exception):
    """The running program was stopped or replaced: unwind its thread."""


class ScriptError(Exception):
    """A runtime error in the program: the controller stops it."""


@dataclass
class Program:
    name: str
    kind: str  # "rtde_control" (emulated) or "other"
    text: str
    script: ControlScript | None = None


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
        self.wout(OUT_ASYNC_PROGRESS, reg)

    def _main(self) -> None:
        try:
            self.write_async(-1)  # reset_async_progress
            self.wout(OUT_HANDSHAKE, Handshake.READY)  # signal_ready
            executing = False
            keep_running = True
            while keep_running:
                cmd = self.rin(IN_COMMAND)
                if cmd in _REALTIME_COMMANDS:
                    keep_running = self.process(cmd)
                    self.wout(OUT_HANDSHAKE, Handshake.READY)
                elif cmd == Command.NO_CMD:
                    executing = False
                    self.wout(OUT_HANDSHAKE, Handshake.READY)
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
        """One command; returns False for stop script (which ends the program). The command's
        handler comes from _HANDLERS; a named command without one is a runtime error."""
        ctrl = self.ctrl
        name = COMMAND_NAMES.get(cmd, f"command {cmd}")
        ctrl._log(f"script command {cmd} ({name})")
        ctrl.command_counts[name] += 1
        self._act_late()
        if name in ctrl.faults.refuse_commands:
            raise ScriptError(f"{name}: refused by the controller (injected fault)")
        if cmd == Command.STOP_SCRIPT:
            return False
        handler = _HANDLERS.get(cmd)
        if handler is not None:
            handler(self, cmd, name)
        elif cmd in COMMAND_NAMES:
            raise ScriptError(f"{name} is not emulated by the UR simulator (moveJ, moveL, stopJ/stopL, stopScript, "
                               "kinematics queries and setters are)")
        # an unknown code: the real script has no branch for it and just signals done
        if cmd not in _REALTIME_COMMANDS:
            self.wout(OUT_HANDSHAKE, Handshake.DONE)  # signal_done_with_cmd
        return True

    def _act_late(self) -> None:
        """A slow controller (the command_delay_s fault): the program acts that much later."""
        delay = self.ctrl.faults.command_delay_s
        if delay > 0:
            t_end = time.monotonic() + delay
            while time.monotonic() < t_end:
                self.sync()

    def _finish_move(self, asynchronous: int) -> None:
        """An asynchronous move runs on (its move thread signals started); else wait for rest."""
        if asynchronous == 1:
            self.async_move = True
            self.write_async(0)  # the move thread's signal_async_operation_started
        else:
            self._wait_until_still()

    # -- one handler per command: (the script, the command code, its name)
    def _movej(self, cmd: int, name: str) -> None:
        """movej (joints in doubles 0-5) / movej_ik (a pose there); speed 6, acceleration 7."""
        ctrl = self.ctrl
        if cmd == Command.MOVEJ:
            q = self._q(0)
        else:
            q = ctrl.inverse_kinematics(self._q(0))
        v, a, asynchronous = self.fin(6), self.fin(7), self.rin(IN_ASYNC)
        self._stop_async_move()
        ctrl.start_move(q, v, a)
        self._finish_move(asynchronous)

    def _movel(self, cmd: int, name: str) -> None:
        """movel (a pose in doubles 0-5) / movel_fk (the pose of joints there); speed 6, acceleration 7."""
        ctrl = self.ctrl
        pose = self._q(0) if cmd == Command.MOVEL else ctrl._pose(self._q(0))  # movel_fk: the pose of joints q
        v, a, asynchronous = self.fin(6), self.fin(7), self.rin(IN_ASYNC)
        self._stop_async_move()
        if ctrl.moving():  # a new move interrupts the one under way: come to rest first
            ctrl.brake(4.0, reason="movel")
            self._wait_until_still()
        path = ctrl.plan_linear(pose, v, a, name)  # refuses (runtime error) before anything moves
        if path is not None:
            ctrl.start_linear_move(path, v, a)
        self._finish_move(asynchronous)

    def _stop(self, cmd: int, name: str) -> None:
        """stopl / stopj: brake at the deceleration in double 0 (asynchronously: a stop thread)."""
        decel, asynchronous = self.fin(0), self.rin(IN_ASYNC)
        stop_move = True
        if self.async_stop:
            stop_move = False
            self.async_stop = False
            self.write_async(-1)
        if stop_move:
            self._stop_async_move()
        self.ctrl.brake(decel, reason=name)
        if asynchronous == 1:
            self.async_stop = True
            self.write_async(0)
        else:
            self._wait_until_still()

    def _protective_stop(self, cmd: int, name: str) -> None:
        self.ctrl.protective_stop("protective_stop() called by the control script")

    def _set_watchdog(self, cmd: int, name: str) -> None:
        """The command register must be written at >= double 0 Hz from now on."""
        ctrl = self.ctrl
        reg = f"input_int_register_{self.io}"
        min_hz = self.fin(0)
        if min_hz > 0:
            with ctrl._lock:
                ctrl._in_update_wall.setdefault(reg, time.monotonic())
                ctrl._watchdog = (reg, min_hz)

    def _set_tcp(self, cmd: int, name: str) -> None:
        self.ctrl.tcp_offset = self._q(0)

    def _get_tcp_offset(self, cmd: int, name: str) -> None:
        self._pose_out(self.ctrl.tcp_offset)

    def _fk_default(self, cmd: int, name: str) -> None:
        ctrl = self.ctrl
        self._pose_out(ctrl._pose(ctrl.motion.state()[0]))

    def _fk_args(self, cmd: int, name: str) -> None:
        self._pose_out(self.ctrl._pose(self._q(0), self._q(6)))

    def _flange_pose(self, cmd: int, name: str) -> None:
        ctrl = self.ctrl
        self._pose_out(ctrl._pose(ctrl.motion.state()[0], np.zeros(6)))

    def _is_steady(self, cmd: int, name: str) -> None:
        self.wout(OUT_RESULT, 0 if self.ctrl.moving() else 1)

    def _get_steptime(self, cmd: int, name: str) -> None:
        self.fout(0, 1.0 / self.ctrl.config.frequency_hz)

    def _ik(self, cmd: int, name: str) -> None:
        """Joints for the pose in doubles 0-5 (near the joints in doubles 6-11 for the _args form)."""
        q = self.ctrl.inverse_kinematics(self._q(0), self._q(6) if cmd == Command.GET_INVERSE_KINEMATICS_ARGS else None)
        for i in range(6):
            self.fout(i, q[i])

    def _pose_trans(self, cmd: int, name: str) -> None:
        T = pose_T(self._q(0)) @ pose_T(self._q(6))
        self._pose_out(np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])]))

    def _accept(self, cmd: int, name: str) -> None:
        """_ACCEPTED_NOOPS: accepted without effect on the simulated arm."""


# Command code -> its ControlScript handler (codes without one: named ones are a runtime error,
# unknown ones only signal done).
_HANDLERS: dict[int, Callable[[ControlScript, int, str], None]] = {
    **{c: ControlScript._accept for c in _ACCEPTED_NOOPS},
    _C.MOVEJ: ControlScript._movej,
    _C.MOVEJ_IK: ControlScript._movej,
    _C.MOVEL: ControlScript._movel,
    _C.MOVEL_FK: ControlScript._movel,
    _C.STOPL: ControlScript._stop,
    _C.STOPJ: ControlScript._stop,
    _C.PROTECTIVE_STOP: ControlScript._protective_stop,
    _C.SET_WATCHDOG: ControlScript._set_watchdog,
    _C.SET_TCP: ControlScript._set_tcp,
    _C.GET_TCP_OFFSET: ControlScript._get_tcp_offset,
    _C.GET_FORWARD_KINEMATICS_DEFAULT: ControlScript._fk_default,
    _C.GET_FORWARD_KINEMATICS_ARGS: ControlScript._fk_args,
    _C.GET_ACTUAL_TOOL_FLANGE_POSE: ControlScript._flange_pose,
    _C.IS_STEADY: ControlScript._is_steady,
    _C.GET_STEPTIME: ControlScript._get_steptime,
    _C.GET_INVERSE_KINEMATICS_ARGS: ControlScript._ik,
    _C.GET_INVERSE_KINEMATICS_DEFAULT: ControlScript._ik,
    _C.POSE_TRANS: ControlScript._pose_trans,
}
