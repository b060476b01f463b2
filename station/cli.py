"""The ``station`` command line. Every user error becomes one clear line and a non-zero exit."""

from __future__ import annotations

import sys

import typer

from station.errors import StationError

app = typer.Typer(
    name="station",
    help="Robot-camera calibration station: acquire ChArUco views, calibrate one combined model, export a corrected URDF.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Robot-camera calibration station. Typical session: `station acquire`, then `station calibrate`."""


@app.command()
def version() -> None:
    """Print the station's version.

    Example: station version
    """
    from station import __version__

    typer.echo(__version__)


from station.commands import calibrate as _calibrate  # noqa: E402

from station.commands import demo as _demo  # noqa: E402
from station.commands import sim as _sim  # noqa: E402
from station.commands import acquire as _acquire_cmd  # noqa: E402
from station.commands import camera as _camera_cmd  # noqa: E402
from station.commands import robot as _robot_cmd  # noqa: E402
from station.commands import plan as _plan_cmd  # noqa: E402
from station.commands import intrinsics as _intrinsics_cmd  # noqa: E402

_calibrate.register(app)
_demo.register(app)
_sim.register(app)
_acquire_cmd.register(app)
_robot_cmd.register(app)
_camera_cmd.register(app)
_plan_cmd.register(app)
_intrinsics_cmd.register(app)


def main() -> None:
    """Console-script entry point: run the app, turning StationErrors into one line on stderr."""
    try:
        app()  # standalone: click prints usage errors itself and exits non-zero
    except StationError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
