"""A UR e-Series controller simulator that speaks what ur_rtde 1.6.5 really uses, over loopback.

Ports (fixed by ur_rtde, so each simulator binds its own 127.0.0.x address):

- 29999 dashboard server: welcome line, then one reply line per command line, in the wording
  ur_rtde's DashboardClient parses ("Protective stop releasing", "Starting program", ...).
- 30004 RTDE (protocol v2): version negotiation, controller version, text messages, output and
  input recipe setup (types per variable, NOT_FOUND for unknown names, IN_USE for input
  registers another client holds), start/pause, data packages at up to 500 Hz; big-endian frames
  ``uint16 size (incl. header), uint8 type, payload``, read with partial reads and several frames
  per read handled. Outputs are sent without ever blocking the controller cycle; a client that
  stops reading is disconnected, as the real controller does when its buffer overflows.
- 30003 script interface: accepts URScript programs. The control program ur_rtde uploads
  (``def rtde_control(): ... end``) is not interpreted line by line: the simulator recognises it,
  reads the injected register offsets and runs an emulation of its main loop — it reads the
  command from input_int_register_0, parameters from the input registers, signals ready (1) and
  done (2) in output_int_register_0 and async progress in output_int_register_2, with ur_rtde's
  command codes (movej 1, movel 3, movel_fk 4, stopl 33, stopj 34, stop script 255, ...).
  moveL is a straight TCP line (trapezoid on the path length, orientation slerped with it; the
  rotation angle paces it when it dominates), the joints from the controller's nominal IK at every
  control cycle, planned and checked (reach, IK, joint limits, joint speeds) before the arm moves;
  stopL brakes along the line, stopJ in joint space.
- 29990 (not a UR port) a JSON-lines control channel for tests: inject faults, read the truth.

Kinematics come from ``mocks.world.SimWorld`` (same robot and seed => the same world as every
other simulator): joints move with ``mocks.motion.JointMotion`` on a scaled clock; actual_q =
true q + encoder noise; actual_TCP_pose is the controller's NOMINAL forward kinematics of
actual_q (axis-angle, m) with its TCP offset. The true joints are published each cycle into an
optional ``mocks.shared_state.SharedJointState`` so a simulated camera can render the truth.

Run it in its own process (ur_rtde's constructors hold the GIL while they wait for the
controller): ``start_ur_simulator(host, ...)`` or ``python -m mocks.ur_controller --host ...``.

Modules: ``controller`` (state, cycle, servers, motion and safety, programs), ``rtde`` (framing,
recipes, sessions), ``dashboard`` (its dispatch table), ``script`` (the emulated control script,
its command codes and register handshake), ``motion`` (moveL paths), ``modes`` (robot, safety and
program states), ``faults``, ``config``, ``process`` (the simulator's own process). They share no
codec, enum or conversion with drivers/ur.py: the simulator is an independent implementation.
"""

from mocks.ur_controller.config import (
    CONTROL_PORT,
    CONTROLLER_VERSION,
    DASHBOARD_PORT,
    ROBOT_MODEL,
    RTDE_PORT,
    SCRIPT_PORT,
    SERIAL_NUMBER,
    SERVICE_PORTS,
    URSimConfig,
)
from mocks.ur_controller.controller import URController
from mocks.ur_controller.faults import URFaults
from mocks.ur_controller.process import URSimControl, URSimHandle, main, ports_free, serve_forever, start_ur_simulator
from mocks.ur_controller.rtde import INPUT_TYPES, OUTPUT_TYPES, FrameBuffer, frame, recipe_struct, text_message
from mocks.ur_controller.script import COMMAND_NAMES

__all__ = [
    "COMMAND_NAMES", "CONTROLLER_VERSION", "CONTROL_PORT", "DASHBOARD_PORT", "INPUT_TYPES", "OUTPUT_TYPES",
    "ROBOT_MODEL", "RTDE_PORT", "SCRIPT_PORT", "SERIAL_NUMBER", "SERVICE_PORTS", "FrameBuffer", "URController",
    "URFaults", "URSimConfig", "URSimControl", "URSimHandle", "frame", "main", "ports_free", "recipe_struct",
    "serve_forever", "start_ur_simulator", "text_message",
]
