"""The simulated station of a station folder ([sim] in station.toml): the one place the lifecycle
imports mocks/. Builds the simulated station of the folder's seed with its [sim.drift] applied to
the world, and arms its [sim.fault] specs on every acquisition (VIEW counted from 1 within it).

``board-bump@VIEW:MM`` (the board slides MM millimetres on the table just before view VIEW) is
done here, through the world's ``with_board_moved``; every other kind goes to the simulated
station's own fault injection (mocks.sim_station), so new kinds there work here unchanged.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from drivers.errors import DriverError
from station.config import SimConfig
from station.errors import ConfigError


def default_time_scale(robot: str) -> float:
    from mocks.sim_station import DEFAULT_TIME_SCALE

    return float(DEFAULT_TIME_SCALE.get(robot, 20.0))


def default_arm(robot: str) -> str:
    from mocks.sim_station import DEFAULT_ARM

    return str(DEFAULT_ARM.get(robot, "ur5e"))


def _world(sim: SimConfig, source: str) -> Any:
    from mocks.sim_station import world_for

    arm = sim.arm or default_arm(sim.robot)
    world = world_for(arm, sim.seed)
    d = sim.drift
    if d.any:
        try:
            world = world.with_drift(mount_shift_m=d.mount_shift_m, mount_tilt_rad=d.mount_tilt_rad,
                                     link_growth_ppm=d.link_growth_ppm, joint_offset_rad=dict(d.joint_offset_rad))
        except Exception as e:  # unknown joint names: the folder's config is wrong
            raise ConfigError(f"{source}: [sim.drift] {e}") from e
    return world


@contextlib.contextmanager
def open_sim_station(sim: SimConfig, *, views: int, plan_seed: int, source: str) -> Iterator[Any]:
    """The running simulated station (mocks.sim_station.SimStation) of the folder; closed on exit."""
    from mocks.sim_station import build_sim_station

    ts = sim.time_scale or default_time_scale(sim.robot)
    st = build_sim_station(sim.robot, sim.arm, sim.seed, ts, views=views, plan_seed=plan_seed,
                           world=_world(sim, source))
    try:
        yield st
    finally:
        st.close()


def parse_fault(spec: str) -> tuple[str, int, str | None]:
    """(kind, view from 1, arg or None) of "KIND@VIEW[:ARG]"."""
    kind, _, rest = spec.partition("@")
    view, _, arg = rest.partition(":")
    try:
        v = int(view)
    except ValueError:
        raise ConfigError(f"fault {spec!r}: VIEW must be an integer (KIND@VIEW[:ARG])") from None
    if v < 1:
        raise ConfigError(f"fault {spec!r}: VIEW counts from 1")
    return kind, v, (arg or None)


class FaultProgress:
    """A progress sink that fires the board bumps at the start of their view and passes every call
    on to ``inner`` (the acquisition calls begin(view, k) with k counted from 1 in this run)."""

    def __init__(self, inner: Any, camera: Any, bumps: dict[int, float]) -> None:
        self.inner = inner
        self.camera = camera
        self.bumps = dict(bumps)
        self.fired: list[int] = []

    def start(self, total: int, done: int, planned: int) -> None:
        self.inner.start(total, done, planned)

    def begin(self, view: int, k: int) -> None:
        if k in self.bumps and k not in self.fired:
            self.camera.world = self.camera.world.with_board_moved(self.bumps[k] * 1e-3, k=len(self.fired))
            self.fired.append(k)
        self.inner.begin(view, k)

    def end(self, outcome: Any) -> None:
        self.inner.end(outcome)

    def note(self, text: str) -> None:
        self.inner.note(text)

    def close(self) -> None:
        self.inner.close()


def arm_faults(st: Any, faults: tuple[str, ...], progress: Any) -> Any:
    """Arm the folder's faults on a freshly built station; returns the progress sink to use."""
    from mocks.sim_station import inject_fault

    bumps: dict[int, float] = {}
    for spec in faults:
        kind, view, arg = parse_fault(spec)
        if kind == "board-bump":
            try:
                bumps[view] = float(arg) if arg is not None else 1.0
            except ValueError:
                raise ConfigError(f"fault {spec!r}: board-bump@VIEW:MM takes a distance in mm") from None
            continue
        try:
            inject_fault(st, spec)
        except DriverError as e:
            raise ConfigError(f"[sim.fault] {e}") from e
    return FaultProgress(progress, st.camera, bumps) if bumps else progress


__all__ = ["FaultProgress", "arm_faults", "default_arm", "default_time_scale", "open_sim_station", "parse_fault"]
