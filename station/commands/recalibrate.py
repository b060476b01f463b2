"""``station recalibrate``: check, and recalibrate when needed; accept only a better model."""

from __future__ import annotations

from pathlib import Path

import typer

from station.exitcodes import EXIT_CODES_HELP

HELP = f"""Keep the cell calibrated: run the check (--check-views); if the cell drifted (or with
--force, or when there is no model yet) acquire a full set (--views) and calibrate. The new model
must pass every acceptance gate (solver converged and full rank; enough usable shots; residual
variance and joint noise within bounds; no step change of the residuals during the acquisition;
parameter changes within bounds) and beat the current model on held-out shots neither was
identified on (a first model: beat hand-eye-world on nominal kinematics). Accepted: DIR/current
switches to it atomically. Rejected: kept in DIR/models/ with the failing gate; current unchanged.
A killed run is not resumed: the next run starts afresh and marks it incomplete.

\b
Examples:
  station recalibrate --station cells/ur5e-1
  station recalibrate --station cells/ur5e-1 --yes --json   # unattended
  station recalibrate --station /tmp/simcell --force --views 30
  station recalibrate --station /tmp/simcell --force --optimize d

{EXIT_CODES_HELP}
"""


def register(app: typer.Typer) -> None:
    @app.command("recalibrate", help=HELP, short_help="Check; recalibrate if drifted; accept only a better model.")
    def recalibrate_cmd(
        station: Path = typer.Option(..., "--station", "-s", help="Station folder (station init)."),
        force: bool = typer.Option(False, "--force", help="Recalibrate even when the check passes."),
        views: int = typer.Option(20, "--views", "-n", min=4, help="Views of the full acquisition."),
        check_views: int = typer.Option(8, "--check-views", min=1, help="Views of the check."),
        yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before the first motion (hardware; needed without a terminal)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else."),
        plan_seed: int | None = typer.Option(None, "--plan-seed", help="Plan seed of the full acquisition (default: a new one each run; run.json records it, so a run can be repeated)."),
        optimize: str | None = typer.Option(None, "--optimize", help="Choose the full acquisition's views for the identification from a large feasible pool: d (D-optimal) or o1 (observability index); default random views."),
    ) -> None:
        from station.lifecycle_cli import emit_json, note_fn, outcome_handling, print_outcome, prompt_or_none

        if optimize is not None and optimize not in ("d", "o1"):
            from station.errors import StationError

            raise StationError(f"--optimize must be d or o1, got {optimize!r}")
        sd = None
        with outcome_handling(as_json, None):  # Ctrl-C while loading: one line, and the --json object
            from station.acquire import RichProgress
            from station.commands.calibrate import stage_progress
            from station.lifecycle import run_recalibrate
            from station.stationdir import StationDir
            sd = StationDir.open(station)
        with outcome_handling(as_json, sd), stage_progress() as calib_progress:
            o = run_recalibrate(sd, views=views, check_views=check_views, force=force, yes=yes, prompt=prompt_or_none(),
                                progress=RichProgress(), calib_progress=calib_progress, note=note_fn(as_json),
                                optimize=optimize, plan_seed=plan_seed)
        if as_json:
            emit_json(o.to_json())
        else:
            print_outcome(o)
        raise typer.Exit(o.exit_code)
