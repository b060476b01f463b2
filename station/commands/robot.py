"""``station robot status|move``: look at the robot, or move it with the acquisition's checks."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Literal, overload

import typer

if TYPE_CHECKING:  # numpy and the app are imported where used: `station --help` does not need them
    import numpy as np
    from numpy.typing import NDArray

    from drivers.protocols import Robot
    from station.acquire import Clock, StopRequest
    from station.config import StationConfig

STATUS_HELP = """Connect read-only and print the robot's state, joint positions and flange pose.

\b
Examples:
  station robot status --config station.toml
  station robot status --address ur://192.168.1.10
  station robot status --config fixtures/stations/ur_sim.toml
  station robot status --address "sim://ur5e?seed=3"
"""

ROBOT_HELP = """Look at the robot, or move it with the acquisition's safety checks.

\b
Examples:
  station robot status --config station.toml
  station robot move --config station.toml --deg --joints "0,-90,90,-90,-90,0"
"""

MOVE_HELP = """Move the robot to a joint position, with the same checks as `station acquire`: the
target within the URDF joint limits (minus the config's margin), the flange and camera inside the
workspace box along the whole joint-space path, speed and acceleration within the config's caps,
and (on hardware) a confirmation first (--yes skips it). Nothing is sent if a check fails.
Ctrl-C stops the arm.

\b
Examples:
  station robot move --config station.toml -j "0,-1.57,1.57,-1.57,-1.57,0"
  station robot move --config station.toml --deg -j "0,-90,90,-90,-90,0" \\
      --speed 20 --yes
  station robot move --config fixtures/stations/sim.toml \\
      --deg -j "30,-120,-80,110,-90,-160"
"""


@overload
def _config_and_address(config: Path | None, address: str | None,
                        need_config: Literal[True]) -> tuple[StationConfig, str]: ...
@overload
def _config_and_address(config: Path | None, address: str | None,
                        need_config: bool) -> tuple[StationConfig | None, str]: ...
def _config_and_address(config: Path | None, address: str | None,
                        need_config: bool) -> tuple[StationConfig | None, str]:
    from station.config import load_config, replace_addresses
    from station.errors import StationError

    if config is None:
        if address is None:
            raise StationError("give --config FILE or --address ADDRESS")
        if need_config:
            raise StationError("moving needs --config FILE (URDF, limits, workspace box and caps come from it)")
        return None, address
    cfg = load_config(config)
    if address is not None:
        cfg = replace_addresses(cfg, robot=address)
    return cfg, cfg.robot.address


def _open_robot(address: str) -> Robot:
    from urllib.parse import urlsplit

    from drivers.registry import open_robot

    if urlsplit(address).scheme == "sim":
        from station.simulated import register_sim_schemes

        register_sim_schemes()
    return open_robot(address)


def parse_joints(text: str, n: int | None, deg: bool) -> NDArray[np.float64]:
    """"j1,j2,..." -> (n,) rad (degrees when deg)."""
    import numpy as np

    from station.errors import StationError

    try:
        vals = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError as e:
        raise StationError(f"--joints must be comma-separated numbers, got {text!r}") from e
    if n is not None and len(vals) != n:
        raise StationError(f"--joints has {len(vals)} values, the robot has {n} joints")
    q = np.array(vals, dtype=np.float64)
    return np.radians(q) if deg else q


def move_robot(
    cfg: StationConfig,
    robot: Robot,
    target: NDArray[np.float64],
    *,
    speed: float | None = None,
    accel: float | None = None,
    yes: bool = False,
    prompt: Callable[[str], bool] | None = None,
    clock: Clock | None = None,
    stop: StopRequest | None = None,
) -> NDArray[np.float64]:
    """Check and perform one joint move (rad; speed rad/s, accel rad/s^2; None = the config caps).
    Connects the robot read-only first; nothing is sent when a check fails (SafetyError).
    Returns the joints read after the move."""
    import numpy as np

    from station.acquire import POLL_S, RealClock, StopRequest, move_time_estimate
    from station.errors import StationError
    from station.safety import SafetyGuard, confirm_motion

    clock = clock or RealClock()
    stop = stop or StopRequest()
    guard = SafetyGuard.from_config(cfg)
    v, a = guard.caps(speed, accel)
    robot.connect()
    q_now = np.asarray(robot.read_joints(), dtype=np.float64)
    guard.check_move(q_now, target, "target")
    travel = float(np.max(np.abs(target - q_now)))
    confirm_motion(
        f"the robot {robot.address} is about to move {math.degrees(travel):.1f} deg (largest joint) at up to "
        f"{math.degrees(v):.0f} deg/s",
        simulated=cfg.simulated,
        yes=yes,
        prompt=prompt,
    )
    robot.enable_motion()
    timeout = 2.0 * move_time_estimate(travel, v, a) + 5.0
    t0 = clock.now()
    handle = robot.move_joints_async(target, v, a)
    while not handle.done():
        if stop.is_set():
            robot.stop()
            raise KeyboardInterrupt
        if clock.now() - t0 > timeout:
            robot.stop()
            raise StationError(f"robot {robot.address}: move did not finish within {timeout:.1f} s; the arm is stopped")
        clock.sleep(POLL_S)
    handle.wait(max(1.0, timeout))
    return np.asarray(robot.read_joints(), dtype=np.float64)


def _move_or_exit_130(robot: Robot, fn: Callable[[], NDArray[np.float64]]) -> NDArray[np.float64]:
    from station.acquire import stop_and_wait

    try:
        return fn()
    except KeyboardInterrupt:
        stop_and_wait(robot)
        typer.secho(f"interrupted: robot {robot.address} is stopped", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None


def register(app: typer.Typer) -> None:
    from station.exitcodes import EXIT_CODES_HELP

    robot_app = typer.Typer(help=ROBOT_HELP, no_args_is_help=True,
                            short_help="Look at the robot, or move it with the acquisition's safety checks.")

    @robot_app.command("status", help=STATUS_HELP, epilog=EXIT_CODES_HELP, short_help="Print the robot's state, joints and flange pose (read-only).")
    def status(
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config (TOML)."),
        address: str | None = typer.Option(None, "--address", "-a", help="Robot address (overrides the config's)."),
    ) -> None:
        import numpy as np

        from drivers.errors import DriverError

        _, addr = _config_and_address(config, address, need_config=False)
        robot = _open_robot(addr)
        try:
            robot.connect()
            st = robot.state()
            names = robot.joint_names()
            q = np.asarray(robot.read_joints(), dtype=np.float64)
            typer.echo(f"robot {addr}")
            flags = [k for k in ("connected", "moving", "protective_stop", "emergency_stop", "motion_enabled") if getattr(st, k)]
            typer.echo(f"  state: {', '.join(flags) or 'idle'}" + (f" ({st.detail})" if st.detail else ""))
            for name, v in zip(names, q, strict=True):
                typer.echo(f"  {name:>22s} {math.degrees(v):10.4f} deg  {v: .6f} rad")
            try:
                T = np.asarray(robot.read_flange_pose(), dtype=np.float64)
                typer.echo("  flange (controller's model): xyz_m " + " ".join(f"{x: .5f}" for x in T[:3, 3]))
            except DriverError as e:
                typer.echo(f"  flange pose: not available ({e})")
        finally:
            robot.close()

    @robot_app.command("move", help=MOVE_HELP, epilog=EXIT_CODES_HELP, short_help="Move to a joint position with the acquisition's safety checks.")
    def move(
        joints: str = typer.Option(..., "--joints", "-j", help='Target joints "j1,j2,...": rad, or deg with --deg.'),
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config (TOML): URDF, limits, box, caps."),
        address: str | None = typer.Option(None, "--address", "-a", help="Robot address (overrides the config's)."),
        deg: bool = typer.Option(False, "--deg", help="--joints in degrees, --speed in deg/s and --accel in deg/s^2."),
        speed: float | None = typer.Option(None, "--speed", help="Joint speed, rad/s (deg/s with --deg); default: the config's cap."),
        accel: float | None = typer.Option(None, "--accel", help="Joint acceleration, rad/s^2 (deg/s^2 with --deg); default: the cap."),
        yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before moving (hardware)."),
    ) -> None:
        from station.acquire import StopRequest, sigint_stops
        from station.commands.acquire import _clock_for, _prompt

        cfg, addr = _config_and_address(config, address, need_config=True)
        target = parse_joints(joints, None, deg)
        f = math.pi / 180.0 if deg else 1.0
        robot = _open_robot(addr)
        stop = StopRequest()
        try:
            def go() -> NDArray[np.float64]:
                return move_robot(
                    cfg, robot, target,
                    speed=None if speed is None else speed * f,
                    accel=None if accel is None else accel * f,
                    yes=yes, prompt=_prompt(), clock=_clock_for(robot), stop=stop,
                )

            with sigint_stops(robot, stop):
                q = _move_or_exit_130(robot, go)
            typer.echo("reached: " + ", ".join(f"{math.degrees(v):.3f}" for v in q) + " deg")
        finally:
            robot.close()

    app.add_typer(robot_app, name="robot")
