"""``station schedule``: unattended recalibration (systemd timer, or cron where systemd is absent)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from station.exitcodes import EXIT_CODES_HELP

if TYPE_CHECKING:
    from drivers.protocols import JsonObject

HELP = f"""Run `station recalibrate --station DIR --yes --json` unattended: a systemd timer and
service (a cron line where systemd is absent) that append each run's JSON outcome to
DIR/schedule.log. Before its first motion an unattended run checks the robot may be taken and
refuses with one line otherwise; without a terminal it never waits for an answer.

\b
Examples:
  station schedule install --station cells/ur5e-1 --every 7d --at 02:00
  station schedule install --station cells/ur5e-1 --every 1d --at 03:30 --user
  station schedule install --station /tmp/simcell --every 7d --dry-run
  station schedule show --station cells/ur5e-1
  station schedule remove --station cells/ur5e-1

{EXIT_CODES_HELP}
"""

schedule_app = typer.Typer(name="schedule", help=HELP, no_args_is_help=True, add_completion=False)
StationOpt = typer.Option(..., "--station", "-s", help="Station folder (station init).")


@schedule_app.command("install", help=f"""Install the timer (systemd) or the cron line.

\b
Examples:
  station schedule install --station cells/ur5e-1 --every 7d --at 02:00
  station schedule install --station cells/ur5e-1 --every 12h --user
  station schedule install --station /tmp/simcell --every 1d --dry-run

{EXIT_CODES_HELP}
""")
def install_cmd(
    station: Path = StationOpt,
    every: str = typer.Option(..., "--every", help="Nh, Nd or 7d/1w (e.g. 7d)."),
    at: str = typer.Option("02:00", "--at", help="Time of day HH:MM (minute only, for Nh)."),
    user: bool = typer.Option(False, "--user", help="A user timer (~/.config/systemd/user), not a system one."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print what would be written and run; change nothing."),
    backend: str = typer.Option("auto", "--backend", help="auto | systemd | cron (auto: systemd when it runs)."),
    units_in: Path | None = typer.Option(None, "--unit-dir", hidden=True, help="Write the units here and run no systemctl."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else."),
) -> None:
    from station.lifecycle_cli import emit_json, outcome_handling
    from station.schedule import install, plan_install
    from station.stationdir import StationDir

    with outcome_handling(as_json):
        sd = StationDir.open(station)
        plan = plan_install(sd, every, at, user=user, backend=backend, units_in=units_in)
        obj: JsonObject
        if dry_run:
            obj = {**plan.to_dict(), "dry_run": True, "contents": dict(plan.files)}
        else:
            obj = install(sd, plan)
    if as_json:
        emit_json(obj)
        return
    if dry_run:
        for path, text in plan.files.items():
            typer.echo(f"# would write {path}:\n{text}")
        if plan.cron:
            typer.echo(f"# would add to the crontab:\n{plan.cron}")
        for cmd in plan.commands:
            typer.echo(f"# would run: {' '.join(cmd)}")
        return
    typer.echo(f"installed ({plan.backend}): recalibrate {sd.root} every {plan.every.text}"
               + (f" at {at}" if plan.every.unit != "h" else ""))
    for f in plan.files:
        typer.echo(f"  wrote {f}")
    if plan.cron:
        typer.echo(f"  crontab: {plan.cron}")
    typer.echo(f"  outcomes: {sd.root / 'schedule.log'}")


@schedule_app.command("show", help=f"""What is installed for the folder, the timer's state and the last outcomes.

\b
Examples:
  station schedule show --station cells/ur5e-1
  station schedule show --station cells/ur5e-1 --json

{EXIT_CODES_HELP}
""")
def show_cmd(station: Path = StationOpt,
             as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else.")) -> None:
    from station.lifecycle_cli import emit_json, outcome_handling
    from station.schedule import record_strings, show
    from station.stationdir import StationDir

    with outcome_handling(as_json):
        sd = StationDir.open(station)
        rec = show(sd)
    if as_json:
        emit_json({"installed": rec is not None, **(rec or {})})
        return
    if rec is None:
        typer.echo(f"nothing scheduled for {sd.root}; see station schedule install --help")
        return
    typer.echo(f"{rec['backend']}: {rec['name']} every {rec['every']} at {rec['at']}")
    for f in record_strings(rec, "files"):
        typer.echo(f"  {f}")
    if rec.get("cron"):
        typer.echo(f"  {rec['cron']}")
    if rec.get("status"):
        typer.echo(rec["status"])
    for line in record_strings(rec, "last_outcomes"):
        typer.echo(f"  last: {line[:200]}")


@schedule_app.command("remove", help=f"""Disable and remove the folder's timer (or cron line).

\b
Examples:
  station schedule remove --station cells/ur5e-1

{EXIT_CODES_HELP}
""")
def remove_cmd(station: Path = StationOpt,
               as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else.")) -> None:
    from station.lifecycle_cli import emit_json, outcome_handling
    from station.schedule import remove
    from station.stationdir import StationDir

    with outcome_handling(as_json):
        sd = StationDir.open(station)
        rec = remove(sd)
    if as_json:
        emit_json({"removed": rec is not None, **(rec or {})})
    elif rec is None:
        typer.echo(f"nothing scheduled for {sd.root}")
    else:
        typer.echo(f"removed {rec['backend']} schedule {rec['name']}")


def register(app: typer.Typer) -> None:
    app.add_typer(schedule_app, name="schedule", short_help="Unattended recalibration: install, show, remove.")
