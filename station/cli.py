"""The ``station`` command line. Every user error becomes one clear line and a non-zero exit.

``main()`` is the console script. It runs the typer app without click's own error handling
(``standalone_mode=False``) so that every way a command can end is mapped here, once, to one line
on stderr and a code of ``station.exitcodes.ExitCode``:

- a usage error (unknown option, bad value, missing argument): ``error: ...`` and 2;
- a ``StationError`` (bad file, config, dataset; a device fault): ``error: ...`` and the error's
  ``exit_code`` attribute when it has one (device faults: 4 or 5), else 2;
- Ctrl-C: 130 (commands that move the arm print their own line about its state first);
- anything else is a defect: ``internal error ...`` naming the exception, where it was raised and
  the log file holding the full traceback, and 1.

Every run is recorded in ``station.log`` (see ``station.log``).

New command modules expose ``register(app)``; add one line to ``_COMMANDS`` below.
"""

from __future__ import annotations

import sys
import traceback
from importlib import import_module
from typing import Protocol, TypeGuard

import typer

from station.errors import StationError
from station.exitcodes import EXIT_CODES_HELP, ExitCode

HELP = f"""Robot-camera calibration station: acquire ChArUco views, calibrate one combined model
(board -> base, the robot's geometric errors, flange -> camera), export a corrected URDF.

\b
Examples:
  station demo                          # the simulated station, end to end
  station acquire --sim --out /tmp/ds   # a simulated dataset (20 views)
  station calibrate /tmp/ds             # writes /tmp/ds/calibration
  station acquire --config station.toml --out runs/cell-1 --yes
  station robot status --config station.toml
  station sim ur --help

{EXIT_CODES_HELP}
"""

app = typer.Typer(
    name="station",
    help=HELP,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # plain help: no boxes, no <bool> placeholders, examples kept as written
    context_settings={"max_content_width": 100},
)


def _version(value: bool) -> None:
    if value:
        from station import __version__

        typer.echo(f"station {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool | None = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the station's version and exit."
    ),
) -> None:
    """Robot-camera calibration station. Typical session: `station acquire`, then `station calibrate`."""


@app.command(epilog=EXIT_CODES_HELP)
def version() -> None:
    """Print the station's version.

    \b
    Example:
      station version
    """
    from station import __version__

    typer.echo(__version__)


# Each module's register(app) adds its command(s). Order = order in `station --help`.
_COMMANDS = (
    "station.commands.demo",
    "station.commands.acquire",
    "station.commands.calibrate",
    "station.commands.report",
    "station.commands.robot",
    "station.commands.camera",
    "station.commands.sim",
    "station.commands.correct",
    "station.commands.import_",
    "station.commands.init",
    "station.commands.check",
    "station.commands.recalibrate",
    "station.commands.models",
    "station.commands.schedule",
    "station.commands.plan",
    "station.commands.intrinsics",
)
for _name in _COMMANDS:
    import_module(_name).register(app)


# ----------------------------------------------------------------------------------------------
# The console script


def _one_line(text: str) -> str:
    """Messages may carry newlines (library errors); the operator gets one line."""
    return " ".join(str(text).split())


class _ClickError(Protocol):
    """What the station uses of a click exception (usage errors, NoArgsIsHelpError)."""

    exit_code: int

    def format_message(self) -> str: ...


def _is_click_error(e: BaseException) -> TypeGuard[_ClickError]:
    # typer vendors click; its exceptions are recognised by their interface, not imported privately.
    return hasattr(e, "exit_code") and hasattr(e, "format_message") and hasattr(e, "show")


def _command_path(e: _ClickError, argv: list[str]) -> str:
    ctx = getattr(e, "ctx", None)
    if ctx is not None and getattr(ctx, "command_path", None):
        return str(ctx.command_path)
    words = [a for a in argv[:2] if not a.startswith("-")]
    return " ".join(["station", *words[:1]])


def _where(e: BaseException) -> str:
    """file:line of the innermost frame of the project's own code (else the innermost frame)."""
    frames = traceback.extract_tb(e.__traceback__)
    if not frames:
        return "?"
    ours = [f for f in frames if any(f"/{p}/" in f.filename for p in ("station", "calib", "drivers", "mocks"))]
    f = (ours or frames)[-1]
    parts = f.filename.replace("\\", "/").split("/")
    return f"{'/'.join(parts[-2:])}:{f.lineno}"


def _error(text: str) -> None:
    typer.secho(_one_line(text), fg=typer.colors.RED, err=True)


def run(argv: list[str] | None = None) -> int:
    """Run one ``station`` command line; return its exit code (see the module docstring)."""
    from station import log

    argv = list(sys.argv[1:] if argv is None else argv)
    log.start(argv)
    code = int(ExitCode.INTERNAL)
    try:
        code = _run(argv)
    finally:
        log.finish(code)
    return code


def _run(argv: list[str]) -> int:
    import logging

    from station import log

    logger = logging.getLogger("station")
    try:
        # The click command behind the app, invoked directly: typer's own runner would turn Ctrl-C
        # into a silent exit code and print usage errors on several lines.
        command = typer.main.get_command(app)
        with command.make_context("station", list(argv)) as ctx:
            command.invoke(ctx)
        return int(ExitCode.OK)
    except StationError as e:
        code = int(getattr(e, "exit_code", ExitCode.USAGE))
        logger.error("%s (exit code %d)", e, code, exc_info=True)
        _error(f"error: {e}")
        return code
    except KeyboardInterrupt:
        logger.warning("interrupted")
        _error("interrupted")
        return int(ExitCode.INTERRUPTED)
    except SystemExit as e:  # a command that exits on its own
        return e.code if isinstance(e.code, int) else (0 if e.code is None else int(ExitCode.INTERNAL))
    except Exception as e:
        if type(e).__name__ == "Exit":  # typer.Exit / --help / --version: the command's own code
            return int(getattr(e, "exit_code", 0) or 0)
        # `station robot` alone: show the group's help
        if type(e).__name__ == "NoArgsIsHelpError" and _is_click_error(e):
            typer.echo(e.format_message(), err=True)
            return int(ExitCode.USAGE)
        if type(e).__name__ == "Abort":  # Ctrl-C or end of input at a question
            _error("aborted at the question: nothing was done")
            return int(ExitCode.INTERRUPTED)
        if _is_click_error(e):
            path = _command_path(e, argv)
            msg = e.format_message()
            logger.error("%s: %s", path, msg)
            _error(f"error: {path}: {msg} (see: {path} --help)")
            return int(getattr(e, "exit_code", ExitCode.USAGE))
        if isinstance(e, BrokenPipeError):  # `station ... | head`: the reader left
            return int(ExitCode.OK)
        where = _where(e)
        log_file = log.log_exception(f"internal error: {type(e).__name__}: {e} at {where}")
        tail = f"the full traceback is in {log_file}" if log_file else "no log file could be written"
        _error(f"internal error (a defect of the station, please report it): {type(e).__name__}: {e} "
               f"at {where}; {tail}")
        return int(ExitCode.INTERNAL)


def main() -> None:
    """Console-script entry point."""
    sys.exit(run())


if __name__ == "__main__":
    main()
