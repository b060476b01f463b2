"""The simulated controller: state, control cycle, servers, motion and safety, programs."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from calib import se3
from mocks.motion import CycleClock, JointMotion
from mocks.ur_controller import dashboard as dashboard_server
from mocks.ur_controller.config import (
    DASHBOARD_PORT,
    RTDE_PORT,
    SCRIPT_PORT,
    SERVICE_PORTS,
    URSimConfig,
)
from mocks.ur_controller.faults import URFaults
from mocks.ur_controller.modes import (
    EMERGENCY_STOPS,
    JOINT_MODES,
    MOVABLE,
    POWERED,
    SAFETY_BITS,
    JointMode,
    ProgramState,
    RobotMode,
    SafetyMode,
    name_of,
)
from mocks.ur_controller.motion import Line, LinearPath, TrapezoidProfile, install_trajectory, pose_T
from mocks.ur_controller.net import hard_close
from mocks.ur_controller.rtde import INPUT_TYPES, TYPE_FMT, RtdeSession
from mocks.ur_controller.script import OUT_HANDSHAKE, ControlScript, Handshake, Program, ProgramKilled, ScriptError

if TYPE_CHECKING:
    from calib.ik import Chain
    from mocks.shared_state import SharedJointState

F64 = NDArray[np.float64]


class URController:
    """The simulated controller: state, cycle, servers. Use ``start()``/``stop()`` or ``serve_forever``."""

    def __init__(self, config: URSimConfig) -> None:
        from mocks.world import SimWorld  # heavy import (pinocchio), kept out of module import time

        if not config.robot.startswith("ur"):
            raise ValueError(f"the UR simulator simulates UR robots, not {config.robot!r}")
        self.config = config
        self.faults: URFaults = config.faults
        self.world = SimWorld.create(config.robot, config.seed)
        self.n = self.world.n_joints
        # RTDE timestamps count cycles, as a real controller's do: exactly one period apart.
        self.clock = CycleClock(config.time_scale, 1.0 / config.frequency_hz)
        q0 = np.asarray(config.q0 if config.q0 is not None else self.world.q_home, float)
        self.motion = JointMotion(q0, self.clock)
        self._rng = np.random.default_rng([config.seed, 100])
        self._lock = threading.RLock()
        self._cycle_cv = threading.Condition(self._lock)
        self._cycle = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: dict[int, socket.socket | None] = {}
        self._clients: dict[socket.socket, str] = {}  # connection -> "service" | "control"
        self._rtde_sessions: set[RtdeSession] = set()
        self._down_until = 0.0
        self._stall_until = 0.0
        # Robot and safety state.
        self.robot_mode: int = RobotMode.RUNNING if config.powered else RobotMode.POWER_OFF
        self._mode_target: tuple[int, float] | None = None  # (mode, sim time) of a pending transition
        self._release_after_power_on = False
        self._ik_chain: Chain | None = None
        self._ik_lock = threading.Lock()  # the Chain owns scratch data: one solver at a time
        self.safety_mode: int = SafetyMode.NORMAL
        self._safety_since = 0.0
        self.runtime_state: int = ProgramState.STOPPED
        self.program: Program | None = None
        self.loaded_urp: str | None = None
        self.last_error = ""
        self.speed_slider = 1.0
        self.tcp_offset = np.zeros(6)
        # General purpose registers.
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = 0  # 128 bits as an int
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = 0
        self._in_update_wall: dict[str, float] = {}
        self._watchdog: tuple[str, float] | None = None
        self._claimed_inputs: dict[str, RtdeSession] = {}
        # Moves, for progress-triggered faults and resume after a pause.
        self._move: tuple[F64, F64, float, float] | None = None  # (q0, q1, v, a)
        self._interrupted: tuple[F64, float, float] | None = None
        self._fault_fired: set[str] = set()
        self._move_seq = 0  # moves started so far
        self._faults_set_at = 0  # _move_seq when the faults were (re)set: they apply to later moves
        self.events: deque[str] = deque(maxlen=400)
        self.command_counts: Counter[str] = Counter()  # control-script commands processed, by name
        self.last_script = ""
        self.script_uploads = 0
        self._shared: SharedJointState | None = None
        self._last_snapshot: dict[str, Any] = {}
        self._prev_tcp: tuple[float, F64] | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Bind every port (OSError if one is taken), then start the cycle and the servers."""
        ports = list(SERVICE_PORTS) + ([self.config.control_port] if self.config.control_port else [])
        try:
            for port in ports:
                self._listeners[port] = self._listen(port)
        except OSError:
            self._close_listeners()
            raise
        if self.config.shared_state_name:
            from mocks.shared_state import SharedJointState

            self._shared = SharedJointState.attach(self.config.shared_state_name, timeout_s=5.0)
        handlers = {DASHBOARD_PORT: self._serve_dashboard, RTDE_PORT: self._serve_rtde,
                    SCRIPT_PORT: self._serve_script, self.config.control_port: self._serve_control}
        self._spawn(self._cycle_loop, "ur-sim-cycle")
        for port in ports:
            self._spawn(self._accept_loop, f"ur-sim-accept-{port}", port, handlers[port])
        self._log(f"listening on {self.config.host} ports {ports}")

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            if self.program and self.program.script:
                self.program.script.kill()
            self._cycle_cv.notify_all()
        self._close_listeners()
        self._close_clients()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        if self._shared is not None:
            self._shared.close()
            self._shared = None

    def serve_forever(self, ready: Callable[[], None] | None = None) -> None:
        self.start()
        if ready:
            ready()
        try:
            while not self._stop.wait(0.2):
                pass
        finally:
            self.stop()

    def _spawn(self, fn, name, *args) -> threading.Thread:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.config.host, port))
        s.listen(8)
        s.settimeout(0.1)
        return s

    def _close_listeners(self) -> None:
        for port, s in list(self._listeners.items()):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
            self._listeners[port] = None

    def _close_clients(self, keep_control: bool = False) -> None:
        with self._lock:
            clients = list(self._clients.items())
        for c, kind in clients:
            if keep_control and kind == "control":
                continue
            hard_close(c)

    def _accept_loop(self, port: int, handler) -> None:
        while not self._stop.is_set():
            s = self._listeners.get(port)
            if s is None:
                # Listeners are down (dropped-connection fault): come back when the outage ends.
                if port != self.config.control_port and time.monotonic() >= self._down_until:
                    try:
                        self._listeners[port] = self._listen(port)
                        continue
                    except OSError:
                        pass
                time.sleep(0.02)
                continue
            try:
                conn, _addr = s.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._listeners.get(port) is s:
                    time.sleep(0.02)
                continue
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients[conn] = "control" if port == self.config.control_port else "service"
            threading.Thread(target=self._run_client, args=(handler, conn), daemon=True,
                             name=f"ur-sim-client-{port}").start()

    def _run_client(self, handler, conn: socket.socket) -> None:
        try:
            handler(conn)
        except Exception as e:  # a broken or hostile client must not take the controller down
            self._log(f"client closed: {e!r}")
        finally:
            with self._lock:
                self._clients.pop(conn, None)
            hard_close(conn)

    def _log(self, msg: str) -> None:
        line = f"[{self.clock.now():9.3f}] {msg}"
        self.events.append(line)
        if self.config.verbose:
            print(f"ur-sim {self.config.host}: {line}", flush=True)

    # ------------------------------------------------------------------ cycle

    def _cycle_loop(self) -> None:
        period = 1.0 / self.config.frequency_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_t:
                time.sleep(next_t - now)
            next_t += period
            if time.perf_counter() - next_t > 10 * period:  # fell far behind: skip, do not burst
                next_t = time.perf_counter() + period
            self.clock.tick()
            try:
                snap = self._step()
            except Exception as e:  # keep the controller alive; report what went wrong
                self._log(f"cycle error: {e!r}")
                continue
            wall = time.monotonic()
            if wall >= self._stall_until:
                for sess in list(self._rtde_sessions):
                    sess.on_cycle(snap, wall, self.clock.cycles)
            else:
                for sess in list(self._rtde_sessions):
                    sess.flush(wall)

    def _step(self) -> dict[str, Any]:
        with self._lock:
            t = self.clock.now()
            if self._mode_target is not None and t >= self._mode_target[1]:
                self.robot_mode = self._mode_target[0]
                self._mode_target = None
                if self.robot_mode == RobotMode.IDLE and self._release_after_power_on:
                    self._release_after_power_on = False
                    self._mode_target = (RobotMode.RUNNING, t + 1.0)
            q, qd = self.motion.state()
            moving = self.motion.moving()
            self._check_move_faults(q)
            self._check_watchdog()
            q_act = self.world.encoder_reading(q, self._rng)
            snap = self._snapshot(t, q, qd, q_act, moving)
            self._last_snapshot = snap
            self._cycle += 1
            self._cycle_cv.notify_all()
        if self._shared is not None:
            from mocks import shared_state as ss

            flags = ((ss.FLAG_MOVING * moving)
                     | (ss.FLAG_PROTECTIVE_STOP * (self.safety_mode == SafetyMode.PROTECTIVE_STOP))
                     | (ss.FLAG_EMERGENCY_STOP * (self.safety_mode in EMERGENCY_STOPS))
                     | (ss.FLAG_PROGRAM_RUNNING * (self.runtime_state == ProgramState.PLAYING))
                     | (ss.FLAG_POWERED * (self.robot_mode == RobotMode.RUNNING)))
            self._shared.write(q, qd, t, flags)
        return snap

    def _pose(self, q: F64, tcp: F64 | None = None) -> F64:
        """The controller's TCP pose (x, y, z, rx, ry, rz) for q, from its nominal model."""
        T = self.world.nominal_T_base_flange(q)
        tcp = self.tcp_offset if tcp is None else tcp
        if np.any(tcp):
            T = T @ se3.make_T(se3.rotvec_to_R(tcp[3:]), tcp[:3])
        return np.concatenate([T[:3, 3], se3.R_to_rotvec(T[:3, :3])])

    def _snapshot(self, t: float, q: F64, qd: F64, q_act: F64, moving: bool) -> dict[str, Any]:
        pose_act = self._pose(q_act)
        pose_tgt = self._pose(q)
        tcp_speed = np.zeros(6)
        if self._prev_tcp is not None and t > self._prev_tcp[0]:
            tcp_speed[:3] = (pose_tgt[:3] - self._prev_tcp[1][:3]) / (t - self._prev_tcp[0])
        self._prev_tcp = (t, pose_tgt)
        running = self.robot_mode == RobotMode.RUNNING
        powered = self.robot_mode in POWERED
        status_bits = (1 if powered else 0) | (2 if self.runtime_state == ProgramState.PLAYING else 0)
        return {
            "timestamp": t,
            "target_q": q, "target_qd": qd, "target_qdd": np.zeros(self.n), "actual_q": q_act, "actual_qd": qd,
            "target_current": np.zeros(6), "target_moment": np.zeros(6), "actual_current": np.zeros(6),
            "joint_control_output": np.zeros(6), "actual_TCP_pose": pose_act, "actual_TCP_speed": tcp_speed,
            "actual_TCP_force": np.zeros(6), "target_TCP_pose": pose_tgt, "target_TCP_speed": tcp_speed,
            "joint_temperatures": np.full(6, 31.5), "actual_joint_voltage": np.full(6, 47.9 if powered else 0.0),
            "ft_raw_wrench": np.zeros(6), "payload_inertia": np.zeros(6), "actual_current_as_torque": np.zeros(6),
            "actual_digital_input_bits": 0, "actual_digital_output_bits": 0, "actual_execution_time": 0.09,
            "speed_scaling": 1.0 if (running and self.safety_mode == SafetyMode.NORMAL) else 0.0,
            "target_speed_fraction": self.speed_slider, "actual_momentum": 0.0, "actual_main_voltage": 48.1,
            "actual_robot_voltage": 47.9 if powered else 0.0, "actual_robot_current": 0.6 if powered else 0.0,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0, "standard_analog_output0": 0.0,
            "standard_analog_output1": 0.0, "io_current": 0.0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_current": 0.0, "tool_temperature": 33.0, "tcp_force_scalar": 0.0, "payload": 0.0,
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode, "safety_status": self.safety_mode,
            "tool_output_voltage": 0, "joint_mode": [JOINT_MODES.get(self.robot_mode, JointMode.POWER_OFF)] * 6,
            "actual_tool_accelerometer": np.array([0.0, 0.0, -9.81]), "elbow_position": np.zeros(3),
            "elbow_velocity": np.zeros(3), "payload_cog": np.zeros(3),
            "runtime_state": self.runtime_state, "robot_status_bits": status_bits,
            "safety_status_bits": SAFETY_BITS.get(self.safety_mode, 0), "analog_io_types": 0, "tool_mode": 0,
            "tool_analog_input_types": 0, "script_control_line": 0,
            "output_bit_registers0_to_31": self.out_bits & 0xFFFFFFFF,
            "output_bit_registers32_to_63": (self.out_bits >> 32) & 0xFFFFFFFF,
            "input_bit_registers0_to_31": self.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": (self.in_bits >> 32) & 0xFFFFFFFF,
            "_out_int": list(self.out_int), "_out_double": list(self.out_double), "_out_bits": self.out_bits,
            "_in_int": list(self.in_int), "_in_double": list(self.in_double), "_in_bits": self.in_bits,
            "_moving": moving,
        }

    def _check_move_faults(self, q: F64) -> None:
        if self._move is None or self._move_seq <= self._faults_set_at or not self.motion.moving():
            return
        q0, q1, _v, _a = self._move
        traj = self.motion._traj
        if isinstance(traj, LinearPath):  # a moveL: the fraction of the line
            s = traj.fraction(self.clock.now())
        else:
            dq = q1 - q0
            d2 = float(dq @ dq)
            s = float((q - q0) @ dq / d2) if d2 > 1e-18 else 1.0
        f = self.faults
        if f.protective_stop_at_fraction is not None and "pstop" not in self._fault_fired and s >= f.protective_stop_at_fraction:
            self._fault_fired.add("pstop")
            self.protective_stop(f"injected fault at {s:.2f} of the move")
        if f.drop_at_fraction is not None and "drop" not in self._fault_fired and s >= f.drop_at_fraction:
            self._fault_fired.add("drop")
            threading.Thread(target=self.drop_connections, args=(f.down_for_s,), daemon=True).start()
        if f.stall_at_fraction is not None and "stall" not in self._fault_fired and s >= f.stall_at_fraction:
            self._fault_fired.add("stall")
            self.stall(f.stall_for_s)
        if f.kill_at_fraction is not None and "kill" not in self._fault_fired and s >= f.kill_at_fraction:
            self._fault_fired.add("kill")
            self._log(f"KILLED at {s:.2f} of the move (injected fault)")
            os.kill(os.getpid(), signal.SIGKILL)

    def _check_watchdog(self) -> None:
        if self._watchdog is None or self.runtime_state != ProgramState.PLAYING:
            return
        reg, min_hz = self._watchdog
        last = self._in_update_wall.get(reg, 0.0)
        if time.monotonic() - last > 1.0 / min_hz:
            self._watchdog = None
            self._program_error(f"RTDE watchdog: {reg} not updated at {min_hz:g} Hz; program stopped")

    def wait_cycle(self, script: ControlScript) -> None:
        """The program's sync(): wait for the next cycle; raise if killed; block while paused."""
        with self._lock:
            c = self._cycle
            while not script.killed and (self._cycle == c or self.runtime_state == ProgramState.PAUSED):
                if self._stop.is_set():
                    script.killed = True
                    break
                self._cycle_cv.wait(0.05)
            if script.killed:
                raise ProgramKilled()

    # ------------------------------------------------------------------ motion and safety

    def ready_to_move(self) -> str | None:
        """None when the arm may move, else why not."""
        if self.robot_mode != RobotMode.RUNNING:
            return f"robot mode is {name_of(RobotMode, self.robot_mode)}"
        if self.safety_mode not in MOVABLE:
            return f"safety mode is {name_of(SafetyMode, self.safety_mode)}"
        return None

    def start_move(self, q: F64, v: float, a: float) -> float:
        with self._lock:
            why = self.ready_to_move()
            if why:
                raise ScriptError(f"movej: cannot move, {why}")
            q = np.asarray(q, float)
            if not self.world.within_limits(q):
                raise ScriptError(f"movej: target {np.round(q, 4).tolist()} is outside the joint limits")
            if not (v > 0 and a > 0):
                raise ScriptError(f"movej: speed {v} and acceleration {a} must be > 0")
            cur, _ = self.motion.state()
            self._move = (cur, q.copy(), float(v), float(a))
            self._move_seq += 1
            self._interrupted = None
            dur = self.motion.move_to(q, v, a)
            self._log(f"move to {np.round(q, 4).tolist()} v={v:g} a={a:g}: {dur:.3f} s")
            return dur

    def brake(self, decel: float, reason: str | None = None) -> None:
        """stopj: decelerate every joint at decel rad/s^2 along the current joint path. stopl
        (reason "stopl") during a moveL: decelerate the TCP along its line at decel m/s^2 (rad/s^2
        when the rotation dominates the move); during a joint move stopl brakes the joints."""
        with self._lock:
            decel = max(float(decel), 1e-3)
            traj = self.motion._traj
            now = self.clock.now()
            if reason == "stopl" and isinstance(traj, LinearPath) and now < traj.end_time():
                install_trajectory(self.motion, traj.braking(now, decel), reason)
                self._log(f"stopl: braking along the line at {decel:g}")
            else:
                self.motion.stop(decel, reason=reason)
            self._move = None
            self._interrupted = None

    def moving(self) -> bool:
        return self.motion.moving()

    def protective_stop(self, reason: str) -> None:
        with self._lock:
            if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
                return
            if self._move is not None and self.motion.moving():
                self._interrupted = (self._move[1], self._move[2], self._move[3])
            self.motion.stop(10.0, reason="protective stop")
            self._move = None
            self.safety_mode = SafetyMode.PROTECTIVE_STOP
            self._safety_since = self.clock.now()
            if self.runtime_state == ProgramState.PLAYING:
                self.runtime_state = ProgramState.PAUSED
            self._log(f"PROTECTIVE STOP: {reason}")

    def emergency_stop(self, reason: str) -> None:
        with self._lock:
            self.motion.stop(20.0, reason="emergency stop")
            self._move = self._interrupted = None
            self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
            self._safety_since = self.clock.now()
            self._stop_program("emergency stop")
            self.robot_mode = RobotMode.POWER_OFF
            self._log(f"EMERGENCY STOP: {reason}")

    def _resume(self) -> None:
        with self._lock:
            if self._interrupted is not None:
                q1, v, a = self._interrupted
                self._interrupted = None
                cur, _ = self.motion.state()
                self._move = (cur, q1, v, a)
                self.motion.move_to(q1, v, a)
            self.runtime_state = ProgramState.PLAYING
            self._cycle_cv.notify_all()

    def inverse_kinematics(self, pose: F64, q_near: F64 | None = None) -> F64:
        """The controller's get_inverse_kin: (6,) TCP pose -> (n,) rad near q_near (default: now)."""
        from calib.ik import Chain, solve_ik

        w = self.world
        if self._ik_chain is None:
            self._ik_chain = Chain(w.nominal_model, w.base_frame, w.flange_frame)
        T = pose_T(pose)
        if np.any(self.tcp_offset):
            T = T @ se3.inv(pose_T(self.tcp_offset))
        seed = self.motion.state()[0] if q_near is None or not np.any(q_near) else q_near
        with self._ik_lock:
            res = solve_ik(self._ik_chain, T, seed)
        if not res.success:
            raise ScriptError(f"get_inverse_kin: no solution for pose {np.round(pose, 4).tolist()}")
        return res.q

    def _chain(self):
        from calib.ik import Chain

        if self._ik_chain is None:
            w = self.world
            self._ik_chain = Chain(w.nominal_model, w.base_frame, w.flange_frame)
        return self._ik_chain

    def plan_linear(self, pose: F64, v: float, a: float, what: str = "movel") -> LinearPath | None:
        """Plan a moveL from the arm's current joints to the TCP pose (6,) (m, axis-angle rad).

        The TCP runs a straight line (orientation slerped with the same fraction) on a trapezoid
        of the path length at v m/s, a m/s^2; when the rotation angle needs longer at v rad/s,
        a rad/s^2 it sets the pace instead (URScript's rule). The joints come from the controller's
        nominal IK at every control cycle of that profile, each seeded from the previous one (the
        arm stays on its branch). Raises ScriptError, before anything moves, when the line
        leaves the reach, IK fails, a joint limit or a joint speed limit would be crossed (a
        singularity). None when the TCP is already there. Runs outside the controller lock.
        """
        from calib.ik import solve_ik

        pose = np.asarray(pose, float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise ScriptError(f"{what}: target pose {pose.tolist()} is not 6 finite numbers")
        if not (v > 0 and a > 0):
            raise ScriptError(f"{what}: speed {v} and acceleration {a} must be > 0")
        q0 = self.motion.state()[0]
        T_flange_tcp = pose_T(self.tcp_offset)
        T_tcp_flange = se3.inv(T_flange_tcp)
        T0 = self.world.nominal_T_base_flange(q0) @ T_flange_tcp
        line = Line(T0, pose_T(pose))
        if line.d < 1e-9:
            return None
        prof = TrapezoidProfile(0.0, 1.0, line.d, float(v), float(a))
        n = max(2, int(np.ceil(prof.duration * self.config.frequency_hz)))  # one IK per control cycle
        h = prof.duration / n
        s_grid = np.array([prof.at(k * h)[0] for k in range(n + 1)])
        s_grid[-1] = 1.0
        keep = np.concatenate([[True], np.diff(s_grid) > 1e-15])  # strictly increasing for the lookup
        s_grid = s_grid[keep]
        q_grid = np.empty((s_grid.size, self.n))
        q_grid[0] = q0
        vmax = self.world.velocity_limit
        with self._ik_lock:
            chain = self._chain()
            q_prev = q0
            for k in range(1, s_grid.size):
                T = line.T(s_grid[k]) @ T_tcp_flange
                res = solve_ik(chain, T, q_prev, tol_pos=1e-9, tol_rot=1e-9, max_iter=40, restarts=0)
                where = f"at {s_grid[k]:.3f} of the line to {np.round(pose, 4).tolist()}"
                if not res.success:
                    raise ScriptError(f"{what}: no inverse kinematics solution {where} (out of reach or "
                                       f"singular; residual {res.pos_error_m:.1e} m)")
                if not self.world.within_limits(res.q):
                    raise ScriptError(f"{what}: a joint limit would be crossed {where}")
                # h is the time of one grid step (the deduplicated ones are only shorter in s)
                if np.any(np.abs(res.q - q_prev) > vmax * h * 1.05 + 1e-9):
                    j = int(np.argmax(np.abs(res.q - q_prev) / vmax))
                    raise ScriptError(f"{what}: joint {j} would exceed its speed limit {where} (a singularity, or the "
                                       "edge of the reach)")
                q_grid[k] = q_prev = res.q
        return LinearPath(line, s_grid, q_grid, prof, 0.0, pose.copy())

    def start_linear_move(self, path: LinearPath, v: float, a: float) -> float:
        """Start a planned moveL now (the arm must still be where it was planned from)."""
        with self._lock:
            why = self.ready_to_move()
            if why:
                raise ScriptError(f"movel: cannot move, {why}")
            cur, _ = self.motion.state()
            if np.max(np.abs(cur - path.q_grid[0])) > 1e-9:
                raise ScriptError("movel: the arm moved while the line was planned")
            path = path.started(self.clock.now())
            self._move = (cur, path.q_grid[-1].copy(), float(v), float(a))
            self._move_seq += 1
            self._interrupted = None
            install_trajectory(self.motion, path, None)
            dur = path.profile.duration
            self._log(f"linear move to {np.round(path.target, 4).tolist()} v={v:g} a={a:g}: {dur:.3f} s, "
                      f"{path.s_grid.size} IK points")
            return dur

    # ------------------------------------------------------------------ programs

    def run_program(self, name: str, text: str) -> None:
        """A program arrived on the script port: replace the running one and start it."""
        with self._lock:
            self.script_uploads += 1
            self.last_script = text
            self._stop_program(f"replaced by {name}")
            why = self.ready_to_move()
            if why:
                self.last_error = f"cannot start program {name}: {why}"
                self._log(self.last_error)
                return
            if name == "rtde_control" or "RTDE Control Script" in text:
                # ur_rtde injects the value after the placeholder comment's newline, so the
                # assignment continues on the next line ("= # float register offset\n0    global ...").
                m_f = re.search(r"global reg_offset_float\s*=\s*(?:#[^\n]*\n)?\s*(\S+)", text)
                m_i = re.search(r"global reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\S+)", text)
                try:
                    off_f, off_i = int(m_f.group(1)), int(m_i.group(1))  # type: ignore[union-attr]
                except (AttributeError, ValueError):
                    self.last_error = f"compile error in {name}: register offsets not injected"
                    self._log(self.last_error)
                    return
                prog = Program(name, "rtde_control", text)
                prog.script = ControlScript(self, name, off_i, off_f)
                self.program = prog
                self.runtime_state = ProgramState.PLAYING
                self._watchdog = None
                self._log(f"program {name} started ({len(text)} chars, register offsets int {off_i} float {off_f})")
                prog.script.start()
            else:
                # Any other program (e.g. sendCustomScriptFunction): not interpreted. It is reported as
                # having run to its end, with the start/done handshake ur_rtde's wrapper writes.
                self.program = None
                self.out_int[OUT_HANDSHAKE] = Handshake.DONE
                self.runtime_state = ProgramState.STOPPED
                self.last_error = f"program {name} not interpreted by the simulator (ran as a no-op)"
                self._log(self.last_error)

    def _stop_program(self, reason: str) -> None:
        with self._lock:
            prog = self.program
            if prog is not None and prog.script is not None:
                prog.script.kill()
                self._log(f"program {prog.name} stopped: {reason}")
            self.program = None
            self._watchdog = None
            if self.runtime_state != ProgramState.STOPPED:
                self.runtime_state = ProgramState.STOPPED
            self._interrupted = None
            if self.motion.moving():  # a program stop halts the arm (stop category 2)
                self.motion.stop(4.0, reason=f"program stopped: {reason}")
                self._move = None
            self._cycle_cv.notify_all()

    def program_finished(self, script: ControlScript, error: str | None) -> None:
        with self._lock:
            if self.program is None or self.program.script is not script:
                return
            if error:
                self.last_error = f"runtime error in {script.name}: {error}"
                self._log(self.last_error)
                # A runtime error halts the arm as a program stop does.
                self.motion.stop(4.0, reason="program stopped")
                self._move = None
            else:
                self._log(f"program {script.name} ended")
            self.program = None
            self.runtime_state = ProgramState.STOPPED
            self._watchdog = None

    def _program_error(self, msg: str) -> None:
        with self._lock:
            prog = self.program
            if prog is not None and prog.script is not None:
                prog.script.kill()
                self.program_finished(prog.script, msg)

    # ------------------------------------------------------------------ register I/O

    def apply_inputs(self, names: list[str], values: list[Any]) -> None:
        wall = time.monotonic()
        with self._lock:
            for n, v in zip(names, values, strict=True):
                self._in_update_wall[n] = wall
                if n.startswith("input_int_register_"):
                    self.in_int[int(n.rsplit("_", 1)[1])] = int(v)
                elif n.startswith("input_double_register_"):
                    self.in_double[int(n.rsplit("_", 1)[1])] = float(v)
                elif n.startswith("input_bit_register_"):
                    i = int(n.rsplit("_", 1)[1])
                    self.in_bits = (self.in_bits | (1 << i)) if v else (self.in_bits & ~(1 << i))
                elif n == "input_bit_registers0_to_31":
                    self.in_bits = (self.in_bits & ~0xFFFFFFFF) | int(v)
                elif n == "input_bit_registers32_to_63":
                    self.in_bits = (self.in_bits & ~(0xFFFFFFFF << 32)) | (int(v) << 32)
                elif n == "speed_slider_fraction":
                    self.speed_slider = float(v)
                # other inputs (digital/analog outputs, external wrench) have no simulated effect

    def claim_inputs(self, sess: RtdeSession, names: list[str]) -> list[str]:
        """Types for an input recipe; registers another live session holds answer IN_USE."""
        with self._lock:
            types = []
            for n in names:
                t = INPUT_TYPES.get(n, "NOT_FOUND")
                holder = self._claimed_inputs.get(n)
                if t != "NOT_FOUND" and holder is not None and holder is not sess and not holder.closed:
                    t = "IN_USE"
                types.append(t)
            if all(t in TYPE_FMT for t in types):
                for n in names:
                    self._claimed_inputs[n] = sess
            return types

    def release_inputs(self, sess: RtdeSession) -> None:
        with self._lock:
            for n in [n for n, s in self._claimed_inputs.items() if s is sess]:
                del self._claimed_inputs[n]

    # ------------------------------------------------------------------ faults

    def drop_connections(self, down_for_s: float = 0.0) -> None:
        """Close every service connection; listeners stay down for down_for_s wall seconds."""
        self._log(f"DROP all connections (down for {down_for_s:g} s)")
        self._down_until = time.monotonic() + max(0.0, down_for_s)
        for port in SERVICE_PORTS:
            s = self._listeners.get(port)
            self._listeners[port] = None
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._close_clients(keep_control=True)

    def stall(self, seconds: float) -> None:
        """Send no RTDE data packages for this many wall seconds (a frozen controller)."""
        self._stall_until = time.monotonic() + max(0.0, seconds)
        self._log(f"STALL data packages for {seconds:g} s")

    # ------------------------------------------------------------------ dashboard

    def _serve_dashboard(self, conn: socket.socket) -> None:
        dashboard_server.serve(self, conn)

    def dashboard(self, cmd: str) -> str:
        """The reply line (without newline) to one dashboard command."""
        return dashboard_server.reply(self, cmd)

    # ------------------------------------------------------------------ RTDE

    def _serve_rtde(self, conn: socket.socket) -> None:
        sess = RtdeSession(self, conn)
        with self._lock:
            self._rtde_sessions.add(sess)
        try:
            sess.run()
        finally:
            sess.closed = True
            with self._lock:
                self._rtde_sessions.discard(sess)
            self.release_inputs(sess)

    # ------------------------------------------------------------------ script interface

    def _serve_script(self, conn: socket.socket) -> None:
        buf = ""
        prog_name: str | None = None
        prog_lines: list[str] = []
        while not self._stop.is_set():
            data = conn.recv(65536)
            if not data:
                return
            buf += data.decode(errors="replace")
            while "\n" in buf:
                line, buf = buf.split("\n", 1)
                stripped = line.rstrip()
                if prog_name is None:
                    m = re.match(r"^(def|sec)\s+(\w+)\s*\(\s*\)\s*:", stripped)
                    if m:
                        prog_name, prog_lines = m.group(2), [line]
                    elif stripped:
                        self._primary_command(stripped.strip())
                    continue
                prog_lines.append(line)
                if stripped == "end":  # the program's own end: the only unindented "end"
                    self.run_program(prog_name, "\n".join(prog_lines) + "\n")
                    prog_name, prog_lines = None, []

    def _primary_command(self, line: str) -> None:
        """A single URScript statement sent outside a program (it runs as a one-line program)."""
        self._log(f"script statement: {line[:80]}")
        m = re.match(r"^(stopj|stopl)\(\s*([-+0-9.eE]+)", line)
        if m:
            with self._lock:
                self._stop_program(line)
                self.brake(float(m.group(2)))
        elif line.startswith("protective_stop("):
            self.protective_stop("protective_stop() statement")

    # ------------------------------------------------------------------ control channel

    def _serve_control(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb")
        for raw in f:
            try:
                req = json.loads(raw)
                res = {"ok": True, **(self.control(req) or {})}
            except Exception as e:  # report to the caller, keep serving
                res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            f.write((json.dumps(res) + "\n").encode())
            f.flush()
            if req.get("op") == "shutdown":
                return

    def control(self, req: dict[str, Any]) -> dict[str, Any] | None:
        """Test-channel operations; see URSimControl for the client side."""
        op = req.get("op")
        if op == "status":
            with self._lock:
                q, qd = self.motion.state()
                s = self._last_snapshot
                return {
                    "q": q.tolist(), "qd": qd.tolist(), "t_sim": self.clock.now(),
                    "actual_q": np.asarray(s.get("actual_q", q)).tolist(),
                    "actual_TCP_pose": np.asarray(s.get("actual_TCP_pose", np.zeros(6))).tolist(),
                    "moving": self.motion.moving(), "robot_mode": name_of(RobotMode, self.robot_mode),
                    "safety_mode": name_of(SafetyMode, self.safety_mode),
                    "runtime_state": name_of(ProgramState, self.runtime_state),
                    "program": self.program.name if self.program else None, "last_error": self.last_error,
                    "script_uploads": self.script_uploads, "rtde_sessions": len(self._rtde_sessions),
                    "clients": len(self._clients), "out_int": self.out_int[:4], "in_int": self.in_int[:4],
                    "command_counts": dict(self.command_counts),
                    "events": list(self.events)[-60:],
                }
        if op == "script":
            return {"text": self.last_script}
        if op == "protective_stop":
            self.protective_stop(req.get("reason", "requested over the control channel"))
        elif op == "emergency_stop":
            self.emergency_stop(req.get("reason", "requested over the control channel"))
        elif op == "release_emergency_stop":
            with self._lock:
                if self.safety_mode in EMERGENCY_STOPS:
                    self.safety_mode = SafetyMode.NORMAL
        elif op == "drop":
            threading.Thread(target=self.drop_connections, args=(float(req.get("down_for_s", 0.0)),),
                             daemon=True).start()
        elif op == "stall":
            self.stall(float(req["seconds"]))
        elif op == "set_faults":
            with self._lock:
                fields = {k: v for k, v in req.items() if k != "op"}
                if "refuse_commands" in fields:
                    fields["refuse_commands"] = tuple(fields["refuse_commands"])
                self.faults = dataclasses.replace(self.faults, **fields)
                self._fault_fired.clear()
                self._faults_set_at = self._move_seq
        elif op == "set_q":
            with self._lock:
                if self.motion.moving():
                    raise RuntimeError("set_q while the arm moves")
                self.motion = JointMotion(np.asarray(req["q"], float), self.clock)
        elif op == "power":
            self.dashboard("power on" if req.get("on", True) else "power off")
        elif op == "shutdown":
            threading.Thread(target=self._stop.set, daemon=True).start()
        else:
            raise ValueError(f"unknown op {op!r}")
        return None
