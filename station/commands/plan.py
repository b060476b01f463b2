"""``station plan``: plan the acquisition's views offline, optionally chosen for the identification."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from station.exitcodes import EXIT_CODES_HELP

if TYPE_CHECKING:
    from calib.camera import CameraModel
    from station.config import StationConfig

HELP = """Plan the views of an acquisition without moving anything and write the plan (the format
`station acquire` saves in its dataset) to PLAN.json. The planner works on the nominal URDF with
the config's rough board pose and camera mount; every view passes its checks (reach, joint limits,
corners in the image, no overlap, no collision, clear line of sight, inside the [workspace] box),
and so does every move between consecutive views (the safety guard's path check).

With --optimize the views are chosen for the identification from a large feasible pool (default
150 or 6 x the views): d = D-optimal (largest determinant of the parameters' Fisher information
under the station's noise model: corner pixels and joint readings), o1 = observability index O1
of the scaled identification Jacobian. Greedy choice, then exchanges; the plan reports its index
against random subsets of the same pool. The camera intrinsics come from [camera.intrinsics], or
from the camera itself (it is opened, nothing moves).

\b
Examples:
  station plan --config station.toml --out plan.json --views 20
  station plan --config station.toml --out plan.json --views 15 --optimize d
  station plan -c fixtures/stations/sim.toml -o /tmp/plan.json \\
      --views 12 --optimize o1

""" + EXIT_CODES_HELP


def register(app: typer.Typer) -> None:
    @app.command("plan", help=HELP, short_help="Plan the views offline (random or chosen for the identification) into PLAN.json.")
    def plan_cmd(
        config: Path = typer.Option(..., "--config", "-c", help="Station config (TOML)."),
        out: Path = typer.Option(..., "--out", "-o", help="Plan file to write (JSON)."),
        views: int | None = typer.Option(None, "--views", "-n", help="Views to plan (default: the config's [plan] views)."),
        optimize: str | None = typer.Option(None, "--optimize", help="d (D-optimal) or o1 (observability index); default random views."),
        pool: int | None = typer.Option(None, "--pool", help="With --optimize: feasible views to choose from (default max(150, 6 x views))."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing PLAN.json."),
    ) -> None:
        from station.errors import StationError

        if views is not None and views < 1:
            raise StationError(f"--views must be >= 1, got {views}")
        if optimize is not None and optimize not in ("d", "o1"):
            raise StationError(f"--optimize must be d or o1, got {optimize!r}")
        if pool is not None and optimize is None:
            raise StationError("--pool needs --optimize")
        if out.exists() and not force:
            raise StationError(f"{out}: exists (use --force to overwrite)")
        run_plan(config, out, views=views, optimize=optimize, pool=pool)


def camera_model_of(cfg: StationConfig) -> CameraModel:
    """The config's intrinsics, else the camera's factory intrinsics (the device is opened and closed)."""
    from station.errors import ConfigError

    if cfg.camera.intrinsics is not None:
        return cfg.camera.intrinsics
    from station.commands.acquire import _close, open_devices

    robot, camera, instrument = open_devices(cfg)
    try:
        camera.open()
        model = camera.intrinsics()
    finally:
        _close(instrument, camera, robot)
    if model is None:
        raise ConfigError(f"{cfg.source}: camera {cfg.camera.address} stores no factory intrinsics; give them in [camera.intrinsics]")
    return model


def run_plan(config: Path, out: Path, *, views: int | None, optimize: str | None, pool: int | None) -> None:
    """`station plan`: load the config, plan, write the plan, print its summary."""
    from dataclasses import replace

    from rich.console import Console

    from station.acquire import plan_acquisition
    from station.config import load_config
    from station.errors import ConfigError, StationError

    cfg = load_config(config)
    if views is not None:
        cfg = replace(cfg, plan=replace(cfg.plan, views=views))
    if cfg.board.pose is None:
        raise ConfigError(f"{cfg.source}: planning offline needs the rough board pose [board.pose] "
                          "(`station acquire` can estimate it from a first detection instead)")
    console = Console(stderr=True)
    model = camera_model_of(cfg)
    what = f"choosing {cfg.plan.views} views ({optimize.upper()}-optimal) from a feasible pool" if optimize else \
        f"planning {cfg.plan.views} views"
    with console.status(what + " ..."):
        plan = plan_acquisition(cfg, model, None, optimize=optimize, pool_size=pool)
    if not plan.views:
        raise StationError(f"{cfg.source}: no view can be planned: {plan.message}")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        out.write_text(json.dumps(plan.to_dict(), indent=1) + "\n")
    except OSError as e:
        raise StationError(f"{out}: cannot write the plan: {e}") from e
    typer.echo(f"{plan.message}")
    typer.echo(f"tour {plan.tour_time_s:.1f} s at the URDF speed limits -> {out}")
