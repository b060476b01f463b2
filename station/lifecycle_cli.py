"""What the lifecycle commands (init, check, recalibrate, models, schedule) share on the command
line: one exit code per outcome (station.exitcodes), --json printing exactly one object on stdout
(progress and notes go to stderr), and one line on stderr for an error."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import typer

from station.exitcodes import ExitCode

if TYPE_CHECKING:  # imported where used: the lifecycle loads the pipelines
    from station.lifecycle import Outcome
    from station.stationdir import StationDir


def exit_code_for(e: BaseException) -> int:
    """The exit code of an exception that ended a lifecycle command."""
    from drivers.errors import DriverError
    from station.acquire import AcquisitionFailed, AcquisitionInterrupted
    from station.errors import StationError
    from station.lifecycle import PreflightRefused

    if isinstance(e, (AcquisitionInterrupted, KeyboardInterrupt)):
        return int(ExitCode.INTERRUPTED)
    code = getattr(e, "exit_code", None)  # a fault that knows whether the arm's stop was confirmed
    if isinstance(code, int) and code in {int(c) for c in ExitCode}:
        return code
    if isinstance(e, AcquisitionFailed):
        confirmed = getattr(e, "stop_confirmed", getattr(e, "confirmed", True))
        return int(ExitCode.FAULT_STOPPED if confirmed else ExitCode.FAULT_UNCONFIRMED)
    if isinstance(e, DriverError):
        return int(ExitCode.FAULT_STOPPED)  # before any motion: nothing moved
    if isinstance(e, PreflightRefused):
        return int(ExitCode.ATTENTION)
    if isinstance(e, StationError):
        return int(ExitCode.USAGE)
    return int(ExitCode.INTERNAL)


def emit_json(obj: object) -> None:
    """The one JSON object of --json, on stdout."""
    from station.fileio import to_jsonable

    sys.stdout.write(json.dumps(to_jsonable(obj), indent=2) + "\n")
    sys.stdout.flush()


def note_fn(as_json: bool) -> Callable[[str], None]:
    def note(text: str) -> None:
        typer.echo(text, err=True)

    return note


@contextlib.contextmanager
def outcome_handling(as_json: bool, station: StationDir | None = None) -> Iterator[None]:
    """Turn an error into one line on stderr (and, with --json, the failed-verdict object on
    stdout) and its exit code."""
    try:
        yield
    except typer.Exit:
        raise
    except (Exception, KeyboardInterrupt) as e:
        from station.errors import StationError

        code = exit_code_for(e)
        if not isinstance(e, (StationError, KeyboardInterrupt)):
            raise  # the CLI's last-resort handler reports it
        msg = str(e) or type(e).__name__
        if isinstance(e, KeyboardInterrupt):
            msg = "interrupted"
        if as_json:
            cur = None
            with contextlib.suppress(Exception):
                cur = station.current_id() if station is not None else None
            emit_json({"verdict": "failed", "current": cur, "reason": msg, "exit_code": code})
        typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code) from None


def prompt_or_none() -> Callable[[str], bool] | None:
    """A yes/no question when a person is at a terminal, else None (then --yes is required)."""
    from station.commands.acquire import _prompt

    ask: Callable[[str], bool] | None = _prompt()
    return ask


def print_outcome(o: Outcome) -> None:
    """A few human lines on stdout for a check / recalibration outcome."""
    e = {k: v for k, v in (o.errors or {}).items() if isinstance(v, (int, float))}  # the check's errors (numbers)
    head = {"in_tolerance": "IN TOLERANCE", "drifted": "DRIFTED", "recalibrated": "RECALIBRATED",
            "rejected": "REJECTED", "failed": "FAILED"}.get(o.verdict, o.verdict)
    typer.echo(f"{head}: {o.reason}")
    if "mean_position_m" in e:
        typer.echo(f"  check: mean error {e['mean_position_m'] * 1e3:.4f} mm, {e['mean_rotation_rad'] * 1e3:.4f} mrad, "
                   f"reprojection {e['reprojection_rms_px']:.3f} px (model's predicted 1-sigma "
                   f"{e['predicted_sigma_position_m'] * 1e3:.4f} mm, {e['predicted_sigma_rotation_rad'] * 1e3:.4f} mrad)")
    for g in o.gates:
        typer.echo(f"  [{'pass' if g.passed else 'FAIL'}] {g.name}: {g.detail}")
    for n in o.notes:
        typer.echo(f"  note: {n}")
    if o.model and o.verdict in ("recalibrated", "rejected"):
        typer.echo(f"  model {o.model} ({'accepted' if o.verdict == 'recalibrated' else 'rejected'}); current: {o.current}")
    elif o.current:
        typer.echo(f"  current model: {o.current}")
    if o.run:
        typer.echo(f"  run: {o.run}")


__all__ = ["emit_json", "exit_code_for", "note_fn", "outcome_handling", "print_outcome", "prompt_or_none"]
