"""``station sim ...``: run one device simulator on this machine, for the operator's whole workflow
without hardware (``station sim ur &``, then status, acquire, calibrate with
``fixtures/stations/ur_sim.toml``) and for trying drivers by hand.

The UR and KUKA simulators come with a simulated camera that sees what their arm does: they
publish their true joints (``mocks.standalone_camera``) and the camera address
``simcam://ur/HOST`` / ``simcam://kuka/HOST:PORT`` renders the same simulated world from them.
``--mount eye-to-hand`` simulates the other setup: the camera fixed in the cell, the board on the
flange (camera ``simcam://ur/HOST?mount=eye-to-hand``; fixtures/stations/*_sim_eye_to_hand.toml).

Other simulators can add their command to ``sim_app`` the same way ``serial`` does.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

import typer

from station.exitcodes import EXIT_CODES_HELP

SIM_HELP = """Run a simulator of one station device on this machine, until Ctrl-C (or kill).

The UR and KUKA simulators come with a simulated camera on their arm (address
simcam://ur/HOST or simcam://kuka/HOST:PORT), so the whole workflow runs without
hardware with fixtures/stations/ur_sim.toml or kuka_sim.toml, as they are. With
--mount eye-to-hand the camera stands fixed in the cell and the board rides on the
flange (camera address ...?mount=eye-to-hand; configs ur_sim_eye_to_hand.toml and
kuka_sim_eye_to_hand.toml).

\b
Ports (loopback only):
  ur      binds HOST (default 127.0.0.2): dashboard 29999, script 30003,
          RTDE 30004, and 29990, the simulator's own test channel (not a UR
          port). Robot address ur://HOST; camera simcam://ur/HOST.
  kuka    sends RSI XML every 4 ms (UDP) to the driver at HOST:PORT (default
          127.0.0.1:49152). Robot address kuka-rsi://HOST:PORT; camera
          simcam://kuka/HOST:PORT.
  serial  a pseudo-terminal /dev/pts/N; address serial:///dev/pts/N.

\b
Examples:
  station sim ur &
  station robot status --config fixtures/stations/ur_sim.toml
  station sim kuka --time-scale 2 &
  station sim ur --mount eye-to-hand &
  station sim serial
"""

sim_app = typer.Typer(
    name="sim",
    help=SIM_HELP,
    short_help="Run a UR, KUKA RSI or serial-instrument simulator on this machine (until Ctrl-C).",
    no_args_is_help=True,
)

UR_HELP = """Run the UR e-Series controller simulator on HOST until Ctrl-C, with a simulated
camera on its arm. The station talks to it through ur_rtde exactly as to a real controller:
robot address ur://HOST, camera address simcam://ur/HOST. A UR controller's ports are fixed
(dashboard 29999, script 30003, RTDE 30004; 29990 is the simulator's test channel), so each
simulator needs its own loopback address (127.0.0.2, 127.0.0.3, ...).
fixtures/stations/ur_sim.toml is the station config for the default HOST, arm and seed;
with --mount eye-to-hand (the camera fixed in the cell, the board on the flange; camera
simcam://ur/HOST?mount=eye-to-hand) fixtures/stations/ur_sim_eye_to_hand.toml.

\b
Examples:
  station sim ur &
  station sim ur --time-scale 10 &
  station sim ur --host 127.0.0.3 --seed 4 -v
  station sim ur --mount eye-to-hand &
"""

KUKA_HELP = """Run the KUKA KR C4 RSI simulator (a KR 6 R900) until Ctrl-C, with a simulated
camera on its arm: it sends RSI XML every 4 ms (divided by --time-scale) over UDP to the driver
at HOST:PORT, where the robot address kuka-rsi://HOST:PORT listens; camera address
simcam://kuka/HOST:PORT. RSI stops after 100 late replies (as on the controller) and this
simulator starts it again 2 s later, as an operator restarting the KRL program would.
fixtures/stations/kuka_sim.toml is the station config for the default HOST, PORT and seed;
with --mount eye-to-hand (the camera fixed in the cell, the board on the flange; camera
simcam://kuka/HOST:PORT?mount=eye-to-hand) fixtures/stations/kuka_sim_eye_to_hand.toml.

\b
Examples:
  station sim kuka &
  station sim kuka --time-scale 2 &
  station sim kuka --host 127.0.0.1 --port 49153 -v
  station sim kuka --mount eye-to-hand --time-scale 2 &
"""


def _not_available(what: str, e: Exception) -> None:
    from station.errors import StationError

    raise StationError(f"the {what} simulator is not available yet ({e})") from e


MOUNTS = ("eye-in-hand", "eye-to-hand")
MOUNT_HELP = "eye-in-hand (the camera on the flange) | eye-to-hand (the camera fixed in the cell, the board on the flange)."


def _check(time_scale: float, arm: str | None = None, mount: str = "eye-in-hand") -> None:
    """Options of every simulator, before anything binds or starts."""
    from station.errors import StationError

    if not time_scale > 0:
        raise StationError(f"--time-scale must be > 0, got {time_scale:g}")
    if mount not in MOUNTS:
        raise StationError(f"--mount must be eye-in-hand or eye-to-hand, got {mount!r}")
    if arm is not None:
        from station.simulated import ROBOTS_DIR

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


@contextlib.contextmanager
def _terminate_cleanly() -> Iterator[None]:
    """SIGTERM (``kill %1`` of ``station sim ur &``) stops the simulator like Ctrl-C, so its
    shared memory and announcement are removed."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _say(text: str) -> None:
    typer.echo(text, err=True)
    sys.stderr.flush()


@sim_app.command("ur", help=UR_HELP, epilog=EXIT_CODES_HELP,
                 short_help="Run the UR e-Series controller simulator, with a camera on its arm.")
def ur(
    host: str = typer.Option("127.0.0.2", "--host", help="Loopback address to bind (the robot address is ur://HOST)."),
    port: int | None = typer.Option(None, "--port", hidden=True, help="Refused: a UR controller's ports are fixed."),
    arm: str = typer.Option("ur5e", "--arm", help="Fixture robot of the simulated world (ur5e, iiwa7, kr6_r900)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated world (the fixture configs are for seed 0)."),
    time_scale: float = typer.Option(1.0, "--time-scale", help="Simulated seconds per wall second (10: ten times faster than life)."),
    mount: str = typer.Option("eye-in-hand", "--mount", help=MOUNT_HELP),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Print the simulator's log (connections, programs, faults)."),
) -> None:
    import logging

    from station.errors import StationError

    if port is not None:
        raise StationError("a UR controller's ports are fixed (29999, 30003, 30004); choose another --host instead of --port")
    _check(time_scale, arm, mount)
    _check_loopback(host)
    try:
        from station.simulated import (
            announce,
            camera_address,
            serve_ur,
            shared_state_name,
            ur_ports_free,
            withdraw,
            world_for,
        )
    except ImportError as e:
        _not_available("UR controller", e)
    if not ur_ports_free(host):
        raise StationError(f"--host {host}: the UR ports (29999, 30003, 30004, 29990) are taken there, "
                           "by another simulator? stop it, or choose another --host (127.0.0.3, ...)")
    name = shared_state_name("ur", host)
    announced: list = []
    # Eye-to-hand: the arm starts at that world's home (the board on the flange in the camera's view).
    q0 = world_for(arm, seed, mount).q_home if mount == "eye-to-hand" else None
    setup = "" if mount == "eye-in-hand" else f", {mount}"

    def ready() -> None:
        announced.append(announce("ur", host, arm=arm, seed=seed, time_scale=time_scale, shared_state=name, mount=mount))
        logging.getLogger("station.sim").info("UR simulator on %s (arm %s, seed %d, time scale %g, %s)", host, arm, seed,
                                              time_scale, mount)
        _say(f"UR simulator on {host}: robot ur://{host}, camera {camera_address('ur', host, mount)} (arm {arm}, "
             f"seed {seed}, time scale {time_scale:g}{setup}); Ctrl-C to stop")

    try:
        with _terminate_cleanly():
            serve_ur(host, time_scale=time_scale, robot=arm, seed=seed, shared_state_name=name,
                          verbose=verbose, ready=ready, q0=q0)
    except OSError as e:  # a port taken between the check and the bind
        raise StationError(f"--host {host}: cannot bind the UR ports: {e}") from e
    finally:
        for p in announced:
            withdraw(p)


@sim_app.command("kuka", help=KUKA_HELP, epilog=EXIT_CODES_HELP,
                 short_help="Run the KUKA RSI controller simulator, with a camera on its arm.")
def kuka(
    host: str = typer.Option("127.0.0.1", "--host", help="The driver's (station's) RSI address."),
    port: int = typer.Option(49152, "--port", help="The driver's RSI UDP port."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated world (the fixture config is for seed 0)."),
    time_scale: float = typer.Option(1.0, "--time-scale", help="Simulated seconds per wall second (keep it <= 2: RSI's cycle is real time)."),
    mount: str = typer.Option("eye-in-hand", "--mount", help=MOUNT_HELP),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Print the RSI state every second."),
) -> None:
    import logging
    import math

    from station.errors import StationError

    if not 1 <= port <= 65535:
        raise StationError(f"--port must be a UDP port 1..65535, got {port}")
    _check(time_scale, mount=mount)
    _check_loopback(host)
    try:
        from station.simulated import (
            DEFAULT_ARM,
            announce,
            camera_address,
            serve_kuka,
            shared_joint_state,
            shared_state_name,
            withdraw,
            world_for,
        )
    except ImportError as e:
        _not_available("KUKA RSI", e)
    key = f"{host}:{port}"
    arm = DEFAULT_ARM["kuka"]
    world = world_for(arm, seed, mount)  # eye-to-hand: RSI starts at that world's home
    name = shared_state_name("kuka", key)
    # The simulator attaches to this block and publishes its true joints there for the camera.
    shm = shared_joint_state(name, world.n_joints, world.q_home)
    path = announce("kuka", key, arm=arm, seed=seed, time_scale=time_scale, shared_state=name, mount=mount)
    log = logging.getLogger("station.sim")
    log.info("KUKA RSI simulator for the driver at %s (arm %s, seed %d, time scale %g, %s)", key, arm, seed, time_scale,
             mount)
    setup = "" if mount == "eye-in-hand" else f", {mount}"
    _say(f"KUKA RSI simulator sending to kuka-rsi://{key}: camera {camera_address('kuka', key, mount)} (arm {arm}, "
         f"seed {seed}, time scale {time_scale:g}{setup}); Ctrl-C to stop")

    def report(line: str) -> None:
        log.debug("%s", line)
        if verbose:
            _say(line)

    try:
        with _terminate_cleanly():
            serve_kuka(f"kuka-rsi://{key}", seed=seed, time_scale=time_scale, print_fn=report,
                          q_start_deg=tuple(math.degrees(v) for v in world.q_home), urdf=str(world.urdf_path),
                          shared_state=name)
    finally:
        withdraw(path)
        shm.close()
        shm.unlink()


SERIAL_HELP = """Simulate the lighting/trigger/temperature instrument on a pseudo-terminal and print
its path and address (serial:///dev/pts/N) for the station's [instrument] address. It answers
*IDN?, LIGHT ON, LIGHT OFF, LIGHT:LEVEL <0..1>, TRIG and MEAS:TEMP?, and runs until Ctrl-C.

\b
Examples:
  station sim serial
  station sim serial --baudrate 9600 --seed 3
"""


@sim_app.command("serial", help=SERIAL_HELP, epilog=EXIT_CODES_HELP,
                 short_help="Simulate the serial lighting/trigger/temperature instrument on a pty.")
def serial(
    baudrate: int = typer.Option(115200, "--baudrate", help="Line speed the simulated instrument expects, bit/s."),
    seed: int = typer.Option(0, "--seed", help="Seed of the temperature drift."),
) -> None:
    from station.errors import StationError

    if baudrate <= 0:
        raise StationError(f"--baudrate must be > 0 bit/s, got {baudrate}")
    from station.simulated import serve_serial

    with _terminate_cleanly():
        serve_serial(baudrate=baudrate, seed=seed)


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="sim")
