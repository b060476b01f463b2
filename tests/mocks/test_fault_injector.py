"""mocks.faults.FaultInjector: what each fault kind does to the simulated station's parts, seen on
recording stand-ins for them (the end-to-end rehearsal of every kind is tests/station/test_sim_faults.py)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from mocks.faults import KINDS, FaultInjector, FaultSpec


class _Recorder:
    """Records each method call made on it into log as (part.method, args, kwargs)."""

    def __init__(self, log: list, part: str) -> None:
        self._log, self._part = log, part

    def __getattr__(self, name: str):
        return lambda *a, **k: self._log.append((f"{self._part}.{name}", a, k))


class _World:
    def __init__(self, log: list, moved: tuple = ()) -> None:
        self.log, self.moved = log, moved

    def with_board_moved(self, d_m: float, k: int) -> _World:
        return _World(self.log, (*self.moved, (d_m, k)))


def _station(kind: str) -> tuple[SimpleNamespace, list]:
    log: list = []
    world = _World(log)
    st = SimpleNamespace(kind=kind, sim_robot=_Recorder(log, "sim_robot"),
                         ur_sim=SimpleNamespace(control=_Recorder(log, "ur_control")),
                         kuka_sim=_Recorder(log, "kuka_sim"), serial_sim=_Recorder(log, "serial_sim"),
                         camera=_Recorder(log, "camera"), world=world)
    return st, log


EXPECTED = {
    ("pstop", "sim"): [("sim_robot.inject_protective_stop", (), {"at_fraction": 0.5, "on_move": 1})],
    ("pstop", "ur"): [("ur_control.set_faults", (), {"protective_stop_at_fraction": 0.5})],
    ("drop", "sim"): [("sim_robot.inject_outage", (2.5,), {"at_fraction": 0.5, "on_move": 1})],
    ("drop", "ur"): [("ur_control.set_faults", (), {"drop_at_fraction": 0.5, "down_for_s": 2.5})],
    ("stall", "ur"): [("ur_control.set_faults", (), {"stall_at_fraction": 0.5, "stall_for_s": 2.5})],
    ("slow", "ur"): [("ur_control.set_faults", (), {"command_delay_s": 2.5})],
    ("kill", "ur"): [("ur_control.set_faults", (), {"kill_at_fraction": 0.5})],
    ("kill", "kuka"): [("kuka_sim.arm_fault", ("kill",), {})],
    ("camera", "sim"): [("camera.fail_next", (1,), {})],
    ("camera-stuck", "ur"): [("camera.freeze", (), {})],
    ("rsi-loss", "kuka"): [("kuka_sim.arm_fault", ("loss", 2.5), {})],
    ("rsi-off", "kuka"): [("kuka_sim.arm_fault", ("off",), {})],
    ("rsi-late", "kuka"): [("kuka_sim.arm_fault", ("late",), {})],
    ("serial-garbage", "kuka"): [("serial_sim.fail_next", ("garbage",), {})],
    ("serial-silent", "sim"): [("serial_sim.fail_next", ("no_reply",), {})],
    ("serial-disconnect", "ur"): [("serial_sim.fail_next", ("disconnect",), {})],
    ("board-bump", "sim"): [],  # moves the board instead: test_board_bumps_each_move_the_board_their_own_way
}


def test_every_kind_is_covered():
    assert sorted({k for k, _ in EXPECTED}) == sorted(KINDS)


@pytest.mark.parametrize("kind,robot", sorted(EXPECTED))
def test_each_kind_acts_on_its_part_once(kind, robot):
    st, log = _station(robot)
    inj = FaultInjector(st, [FaultSpec(kind, 3, 2.5 if KINDS[kind].arg else None)])
    inj.at_view(2)
    assert log == [] and inj.fired == []
    inj.at_view(3)
    inj.at_view(3)  # fires once
    assert log == EXPECTED[kind, robot]
    assert [str(s) for s in inj.fired] == [f"{kind}@3" + (":2.5" if KINDS[kind].arg else "")]


def test_board_bumps_each_move_the_board_their_own_way():
    st, log = _station("sim")
    inj = FaultInjector(st, [FaultSpec("board-bump", 2, 3.0), FaultSpec("board-bump", 4, 1.5)])
    inj.at_view(2)
    inj.at_view(4)
    assert st.world.moved == ((0.003, 0), (0.0015, 1))  # mm -> m; the k-th bump its own direction
    assert st.camera.world is st.world and log == []


def test_a_kind_without_an_injector_is_an_error():
    st, _ = _station("sim")
    with pytest.raises(ValueError, match=r"^fault kind 'nonesuch' has no injector$"):
        FaultInjector(st, [])._fire(FaultSpec("nonesuch", 1))
