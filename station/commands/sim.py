"""``station sim ...``: run one device simulator on this machine, for trying drivers by hand.

Other simulators can add their command to ``sim_app`` the same way ``serial`` does.
"""

from __future__ import annotations

from typing import Optional

import typer

sim_app = typer.Typer(
    name="sim",
    help="Run a simulator of one station device on this machine (until Ctrl-C).",
    no_args_is_help=True,
)

UR_HELP = """Run the UR e-Series controller simulator (dashboard 29999, RTDE 30004, script 30003) on
HOST until Ctrl-C; point a config's robot address at ur://HOST. UR ports are fixed, so each
simulator needs its own loopback address (127.0.0.2, 127.0.0.3, ...).

\b
Examples:
  station sim ur
  station sim ur --host 127.0.0.3 --seed 4 --time-scale 5
"""

KUKA_HELP = """Run the KUKA KR C4 RSI simulator: it sends RSI XML every 4 ms to the driver at
HOST:PORT (where `kuka-rsi://HOST:PORT` listens) until Ctrl-C.

\b
Examples:
  station sim kuka
  station sim kuka --host 127.0.0.1 --port 49152 --time-scale 2
"""


def _not_available(what: str, e: Exception) -> None:
    from station.errors import StationError

    raise StationError(f"the {what} simulator is not available yet ({e})") from e


def _check(time_scale: float, arm: str | None = None) -> None:
    """Options of every simulator, before anything binds or starts."""
    from station.errors import StationError

    if not time_scale > 0:
        raise StationError(f"--time-scale must be > 0, got {time_scale:g}")
    if arm is not None:
        from mocks.world import ROBOTS_DIR

        known = sorted(p.stem for p in ROBOTS_DIR.glob("*.urdf"))
        if arm not in known:
            raise StationError(f"--arm: no fixture robot {arm!r} (known: {', '.join(known)})")


def _check_loopback(host: str, option: str = "--host") -> None:
    import ipaddress

    from station.errors import StationError

    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = host == "localhost"
    if not ok:
        raise StationError(f"{option} {host}: a simulator binds a loopback address only (127.0.0.x)")


@sim_app.command("ur", help=UR_HELP, short_help="Run the UR e-Series controller simulator on a loopback address.")
def ur(
    host: str = typer.Option("127.0.0.2", "--host", help="Loopback address to bind (the robot address is ur://HOST)."),
    port: Optional[int] = typer.Option(None, "--port", help="Not used: a UR controller's ports are fixed."),
    arm: str = typer.Option("ur5e", "--arm", help="Fixture robot of the simulated world."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated world."),
    time_scale: float = typer.Option(1.0, "--time-scale", help="Simulated seconds per wall second."),
) -> None:
    from station.errors import StationError

    if port is not None:
        raise StationError("a UR controller's ports are fixed (29999, 30003, 30004); choose another --host instead of --port")
    _check(time_scale, arm)
    _check_loopback(host)
    try:
        from mocks.ur_controller import serve_forever
    except ImportError as e:
        _not_available("UR controller", e)
    typer.echo(f"UR simulator on {host} (robot address ur://{host}); Ctrl-C to stop", err=True)
    serve_forever(host, time_scale=time_scale, robot=arm, seed=seed)


@sim_app.command("kuka", help=KUKA_HELP, short_help="Run the KUKA RSI controller simulator.")
def kuka(
    host: str = typer.Option("127.0.0.1", "--host", help="The driver's (station's) RSI address."),
    port: int = typer.Option(49152, "--port", help="The driver's RSI UDP port."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated encoder noise."),
    time_scale: float = typer.Option(1.0, "--time-scale", help="Simulated seconds per wall second."),
) -> None:
    from station.errors import StationError

    if not 1 <= port <= 65535:
        raise StationError(f"--port must be a UDP port 1..65535, got {port}")
    _check(time_scale)
    _check_loopback(host)
    try:
        from mocks.kuka_rsi import serve_forever
    except ImportError as e:
        _not_available("KUKA RSI", e)
    serve_forever(f"kuka-rsi://{host}:{port}", seed=seed, time_scale=time_scale)


SERIAL_HELP = """Simulate the lighting/trigger/temperature instrument on a pseudo-terminal and print its path and address (serial:///dev/pts/N) for the station's instrument setting. It answers *IDN?, LIGHT ON, LIGHT OFF, LIGHT:LEVEL <0..1>, TRIG and MEAS:TEMP?, and runs until Ctrl-C.

\b
Examples:
  station sim serial
  station sim serial --baudrate 9600 --seed 3
"""


@sim_app.command("serial", help=SERIAL_HELP)
def serial(
    baudrate: int = typer.Option(115200, "--baudrate", help="Line speed the simulated instrument expects, bit/s."),
    seed: int = typer.Option(0, "--seed", help="Seed of the temperature drift."),
) -> None:
    from station.errors import StationError

    if baudrate <= 0:
        raise StationError(f"--baudrate must be > 0 bit/s, got {baudrate}")
    from mocks.serial_instrument import serve_forever

    serve_forever(baudrate=baudrate, seed=seed)


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="sim")
