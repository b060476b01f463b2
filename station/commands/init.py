"""``station init``: create a station folder."""

from __future__ import annotations

from pathlib import Path

import typer

from station.exitcodes import EXIT_CODES_HELP

HELP = f"""Create a station folder: DIR/station.toml (the config, its URDF copied into DIR/robot/,
an [acceptance] table with the documented default thresholds), DIR/models/, DIR/runs/. Every
lifecycle command then takes --station DIR. With --sim the folder describes the simulated station
([sim]: robot, seed; [sim.drift] and [sim.fault] to rehearse drift and faults).

\b
Examples:
  station init cells/ur5e-1 --config station.toml
  station init /tmp/simcell --sim
  station init /tmp/simcell-ur --sim --robot ur --seed 3

{EXIT_CODES_HELP}
"""


def register(app: typer.Typer) -> None:
    @app.command("init", help=HELP, short_help="Create a station folder (--config FILE or --sim).")
    def init_cmd(
        directory: Path = typer.Argument(..., help="The station folder to create."),
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config (TOML) to copy in."),
        sim: bool = typer.Option(False, "--sim", help="A simulated station folder."),
        robot: str = typer.Option("sim", "--robot", help="With --sim: sim | ur | kuka."),
        arm: str | None = typer.Option(None, "--arm", help="With --sim: fixture robot ur5e | kr6_r900 | iiwa7."),
        seed: int = typer.Option(0, "--seed", help="With --sim: seed of the simulated world."),
        time_scale: float | None = typer.Option(None, "--time-scale", help="With --sim: simulated seconds per wall second."),
    ) -> None:
        from station.config import SIM_ROBOTS, SimConfig
        from station.errors import StationError
        from station.lifecycle import init_folder
        from station.lifecycle_cli import outcome_handling

        with outcome_handling(False):
            if (config is None) == (not sim):
                raise StationError("give exactly one of --config FILE or --sim (see station init --help)")
            if robot not in SIM_ROBOTS:
                raise StationError(f"--robot must be one of {', '.join(SIM_ROBOTS)}, got {robot!r}")
            if time_scale is not None and not time_scale > 0:
                raise StationError(f"--time-scale must be > 0, got {time_scale}")
            sd = init_folder(directory, config=config,
                             sim=SimConfig(robot=robot, arm=arm, seed=seed, time_scale=time_scale) if sim else None)
            typer.echo(f"station folder {sd.root} created ({sd.toml.name}, models/, runs/)")
            typer.echo(f"next: station recalibrate --station {directory}")
