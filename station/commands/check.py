"""``station check``: is the cell still in tolerance?"""

from __future__ import annotations

from pathlib import Path

import typer

from station.exitcodes import EXIT_CODES_HELP

HELP = f"""Check the cell against its current model: a short acquisition of fresh views (planned anew
each time, so none the model was identified on), scored per shot and on average (position,
rotation, reprojection), with a verdict against the [acceptance] thresholds AND against what the
model's own uncertainty plus the measurement noise predicts (a model that was never as good as it
claims is not called in tolerance). The run, its dataset and verdict.json go to DIR/runs/.

\b
Examples:
  station check --station cells/ur5e-1
  station check --station cells/ur5e-1 --views 12 --yes
  station check --station /tmp/simcell --json

{EXIT_CODES_HELP}
"""


def register(app: typer.Typer) -> None:
    @app.command("check", help=HELP, short_help="Score the current model on a few fresh views: in tolerance or drifted.")
    def check_cmd(
        station: Path = typer.Option(..., "--station", "-s", help="Station folder (station init)."),
        views: int = typer.Option(8, "--views", "-n", min=1, help="Views to acquire."),
        yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before the first motion (hardware)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else."),
    ) -> None:
        from station.acquire import RichProgress
        from station.lifecycle import run_check
        from station.lifecycle_cli import emit_json, note_fn, outcome_handling, print_outcome, prompt_or_none
        from station.stationdir import StationDir

        sd = None
        with outcome_handling(as_json, None):
            sd = StationDir.open(station)
        with outcome_handling(as_json, sd):
            o = run_check(sd, views=views, yes=yes, prompt=prompt_or_none(), progress=RichProgress(),
                          note=note_fn(as_json))
        if as_json:
            emit_json(o.to_json())
        else:
            print_outcome(o)
        raise typer.Exit(o.exit_code)
