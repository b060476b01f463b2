"""The UR simulator's dashboard server, command by command, in process (no sockets, no cycle).

Every command the dashboard understands, with the reply line and the state it leaves, in each
state where the reply differs: the table was written from the simulator's behaviour before its
dashboard became a dispatch table, so the two answer alike. The replies follow the wording
ur_rtde's DashboardClient parses.
"""

from __future__ import annotations

import pytest

from mocks.ur_controller import CONTROLLER_VERSION, ROBOT_MODEL, SERIAL_NUMBER, URController, URFaults, URSimConfig

# robot_mode, safety_mode and runtime_state numbers (the UR RTDE guide's), written out here
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
STOPPED, PLAYING, PAUSED = 1, 2, 4

CONTROL_PROGRAM = (
    "def rtde_control():\n"
    "    global reg_offset_float = # float register offset\n"
    "0    global reg_offset_int = # int register offset\n"
    "0    textmsg(\"RTDE Control Script Loaded\")\n"
    "end\n"
)


@pytest.fixture
def make():
    made: list[URController] = []

    def _make(**kw) -> URController:
        # time_scale 1000: one (untimed) controller cycle is 2 simulated seconds
        c = URController(URSimConfig(control_port=0, time_scale=1000.0, **kw))
        made.append(c)
        return c

    yield _make
    for c in made:
        c.stop()


def _state(c: URController) -> tuple:
    return (c.robot_mode, c.safety_mode, c.runtime_state, c.loaded_urp, c.program.name if c.program else None)


def _run(c: URController, steps: list[tuple[str, str, tuple | None]]) -> None:
    for cmd, reply, state in steps:
        assert c.dashboard(cmd) == reply, cmd
        if state is not None:
            assert _state(c) == state, cmd


def test_fixed_replies(make):
    c = make()
    v = CONTROLLER_VERSION
    idle = (RUNNING, NORMAL, STOPPED, None, None)
    _run(c, [
        ("PolyscopeVersion", f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Mar 12 2024)", idle),
        ("polyscopeversion", f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Mar 12 2024)", idle),
        ("version", f"{v[0]}.{v[1]}.{v[2]}.{v[3]}", idle),
        ("get serial number", SERIAL_NUMBER, idle),
        ("Get Robot Model", ROBOT_MODEL, idle),
        ("is in remote control", "true", idle),
        ("robotmode", "Robotmode: RUNNING", idle),
        ("safetymode", "Safetymode: NORMAL", idle),
        ("safetystatus", "Safetystatus: NORMAL", idle),
        ("programState", "STOPPED <unnamed>", idle),
        ("running", "Program running: false", idle),
        ("close safety popup", "closing safety popup", idle),
        ("close popup", "closing popup", idle),
        ("popup Hello There", "showing popup", idle),
        ("popup", "could not understand: 'popup'", idle),
        ("get loaded program", "No program loaded", idle),
        ("isProgramSaved", "true <unnamed>", idle),
        ("addToLog Some Text", "Added log message", idle),
        ("setUserRole Programmer ", "Setting user role: Programmer", idle),
        ("load installation Default.installation", "Loading installation: Default.installation", idle),
        ("load installation", "File not found: installation", idle),
        ("load notes.txt", "File not found: notes.txt", idle),
        ("Frobnicate now", "could not understand: 'Frobnicate now'", idle),
        ("", "could not understand: ''", idle),
        ("quit", "Disconnected", idle),
        ("shutdown", "Shutting down", idle),
    ])
    assert make(faults=URFaults(remote_control=False)).dashboard("is in remote control") == "false"


def test_programs(make):
    c = make()
    _run(c, [
        ("play", "Failed to execute: play", (RUNNING, NORMAL, STOPPED, None, None)),
        ("pause", "Failed to execute: pause", (RUNNING, NORMAL, STOPPED, None, None)),
        ("load Cal.urp", "Loading program: /programs/Cal.urp", (RUNNING, NORMAL, STOPPED, "/programs/Cal.urp", None)),
        ("get loaded program", "Loaded program: /programs/Cal.urp", None),
        ("isprogramsaved", "true /programs/Cal.urp", None),
        ("programstate", "STOPPED /programs/Cal.urp", None),
        ("LOAD /data/x.urp", "Loading program: /data/x.urp", (RUNNING, NORMAL, STOPPED, "/data/x.urp", None)),
        ("play", "Starting program", (RUNNING, NORMAL, PLAYING, "/data/x.urp", None)),
        ("running", "Program running: true", None),
        ("programstate", "PLAYING /data/x.urp", None),
        ("pause", "Pausing program", (RUNNING, NORMAL, PAUSED, "/data/x.urp", None)),
        ("stop", "Stopped", (RUNNING, NORMAL, STOPPED, "/data/x.urp", None)),
    ])
    c.run_program("rtde_control", CONTROL_PROGRAM)
    _run(c, [
        ("programstate", "PLAYING rtde_control", (RUNNING, NORMAL, PLAYING, "/data/x.urp", "rtde_control")),
        ("pause", "Pausing program", (RUNNING, NORMAL, PAUSED, "/data/x.urp", "rtde_control")),
        ("programstate", "PAUSED rtde_control", None),
        ("play", "Starting program", (RUNNING, NORMAL, PLAYING, "/data/x.urp", "rtde_control")),
        ("stop", "Stopped", (RUNNING, NORMAL, STOPPED, "/data/x.urp", None)),
        ("power off", "Powering off", (POWER_OFF, NORMAL, STOPPED, "/data/x.urp", None)),
        ("play", "Failed to execute: play", (POWER_OFF, NORMAL, STOPPED, "/data/x.urp", None)),
    ])


def test_power_and_brakes(make):
    c = make(powered=False)
    _run(c, [
        ("robotmode", "Robotmode: POWER_OFF", (POWER_OFF, NORMAL, STOPPED, None, None)),
        ("power on", "Powering on", (POWER_ON, NORMAL, STOPPED, None, None)),
    ])
    assert c._mode_target == (IDLE, 0.5) and not c._release_after_power_on
    c._step()  # t = 0: the transition is still pending
    assert c.robot_mode == POWER_ON
    c.clock.tick()
    c._step()  # t = 2 s
    assert c.robot_mode == IDLE and c._mode_target is None
    _run(c, [("power on", "Powering on", (IDLE, NORMAL, STOPPED, None, None)),
              ("brake release", "Brake releasing", (IDLE, NORMAL, STOPPED, None, None))])
    assert c._mode_target == (RUNNING, 3.0)
    c.clock.tick()
    c._step()
    assert c.robot_mode == RUNNING
    _run(c, [("robotmode", "Robotmode: RUNNING", None),
              ("power off", "Powering off", (POWER_OFF, NORMAL, STOPPED, None, None))])
    assert c._mode_target is None
    # brake release from POWER_OFF: power on, then release once IDLE
    _run(c, [("brake release", "Brake releasing", (POWER_ON, NORMAL, STOPPED, None, None))])
    assert c._mode_target == (IDLE, 4.5) and c._release_after_power_on
    c.clock.tick()
    c._step()
    assert c.robot_mode == IDLE and c._mode_target == (RUNNING, 7.0) and not c._release_after_power_on
    # brake release while POWER_ON: only the release is queued
    c2 = make(powered=False)
    c2.dashboard("power on")
    _run(c2, [("brake release", "Brake releasing", (POWER_ON, NORMAL, STOPPED, None, None))])
    assert c2._mode_target == (IDLE, 0.5) and c2._release_after_power_on


def test_safety(make):
    c = make()
    c.protective_stop("test")
    _run(c, [
        ("safetymode", "Safetymode: PROTECTIVE_STOP", (RUNNING, PROTECTIVE_STOP, STOPPED, None, None)),
        ("safetystatus", "Safetystatus: PROTECTIVE_STOP", None),
        ("unlock protective stop", "Cannot unlock protective stop until 5s after occurrence. "
                                   "Always inspect cause of protective stop before unlocking",
         (RUNNING, PROTECTIVE_STOP, STOPPED, None, None)),
        ("brake release", "Brake releasing", (RUNNING, PROTECTIVE_STOP, STOPPED, None, None)),
    ])
    for _ in range(3):  # 6 simulated seconds later
        c.clock.tick()
    _run(c, [
        ("unlock protective stop", "Protective stop releasing", (RUNNING, NORMAL, STOPPED, None, None)),
        ("unlock protective stop", "Protective stop releasing", (RUNNING, NORMAL, STOPPED, None, None)),
        ("restart safety", "Restarting safety", (RUNNING, NORMAL, STOPPED, None, None)),
    ])
    c.emergency_stop("test")
    _run(c, [
        ("safetymode", "Safetymode: ROBOT_EMERGENCY_STOP", (POWER_OFF, ROBOT_EMERGENCY_STOP, STOPPED, None, None)),
        ("power on", "Powering on", (POWER_OFF, ROBOT_EMERGENCY_STOP, STOPPED, None, None)),
        ("restart safety", "Restarting safety", (POWER_OFF, NORMAL, STOPPED, None, None)),
        ("power on", "Powering on", (POWER_ON, NORMAL, STOPPED, None, None)),
    ])


def test_every_command_of_the_old_chain_is_in_the_table():
    """The commands the dashboard's if-chain understood, in its order, are the table's, and each
    prefixed one still wins over the ones after it ("load installation x" is not "load x")."""
    from mocks.ur_controller.dashboard import COMMANDS, PREFIXED

    assert set(COMMANDS) == {
        "polyscopeversion", "version", "get serial number", "get robot model", "is in remote control", "robotmode",
        "safetymode", "safetystatus", "programstate", "running", "power on", "power off", "brake release",
        "unlock protective stop", "close safety popup", "close popup", "restart safety", "play", "stop", "pause",
        "get loaded program", "isprogramsaved", "quit", "shutdown"}
    assert [p for p, _ in PREFIXED] == ["popup ", "load installation ", "load ", "addtolog ", "setuserrole "]
