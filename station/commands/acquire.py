"""``station acquire``: plan the views and drive the robot through them, recording a dataset."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Optional
from urllib.parse import urlsplit

import typer

HELP = """Acquire a calibration dataset: plan views of the ChArUco board on the nominal model,
move the robot through them (every target checked against the joint limits and the workspace
box first; speed and acceleration capped), wait until the arm settles, capture, check the board
is detected (one retry, then the view is skipped with its reason) and record each shot to
DATASET/shots.jsonl before moving on.

On hardware the station asks before the first motion (--yes skips the question). Ctrl-C stops
the arm at once and leaves a valid dataset; exit code 130 and a line telling how to resume.
A device fault stops the arm too and names the device; the dataset can be resumed.

With --sim the station is simulated (20 views unless --views says otherwise). The same --seed
gives the same world, plan and views; the numbers are not bit-exact from run to run: the
simulated arm runs on a clock that follows wall time (times --time-scale), so where it is
sampled at each exposure and the encoder noise drawn at each joint reading depend on the
machine's timing (results differ by a few micrometres).

\b
Examples:
  station acquire --config station.toml --out runs/2024-04-04
  station acquire --config station.toml --out runs/2024-04-04 --yes --views 30
  station acquire --config station.toml --out runs/opt --views 15 --optimize d   # views chosen for the identification
  station acquire --sim --out /tmp/sim-ds                   # simulated station, no config needed
  station acquire --sim --robot ur --views 20 --seed 3 --out /tmp/sim-ur
  station acquire --resume runs/2024-04-04                  # continue where it stopped
  station acquire --resume runs/2024-04-04 --config new-ip.toml
"""


def register(app: typer.Typer) -> None:
    @app.command("acquire", help=HELP, short_help="Plan views, move the robot through them and record a dataset (--config, --sim or --resume).")
    def acquire_cmd(
        config: Optional[Path] = typer.Option(None, "--config", "-c", help="Station config (TOML)."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="New dataset folder."),
        resume_dir: Optional[Path] = typer.Option(None, "--resume", help="Continue the dataset in this folder."),
        sim: bool = typer.Option(False, "--sim", help="Use the simulated station (no config needed)."),
        robot: str = typer.Option("sim", "--robot", help="With --sim: sim (in-process) | ur (UR RTDE simulator) | kuka (KUKA RSI simulator)."),
        arm: Optional[str] = typer.Option(None, "--arm", help="With --sim: fixture robot ur5e | kr6_r900 | iiwa7 (default per --robot)."),
        views: Optional[int] = typer.Option(None, "--views", "-n", help="Views to plan (default: the config's [plan] views; 20 with --sim)."),
        seed: int = typer.Option(0, "--seed", help="With --sim: seed of the simulated world."),
        time_scale: Optional[float] = typer.Option(None, "--time-scale", help="With --sim: simulated seconds per wall second (default 20; 2 for kuka)."),
        yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before the first motion (hardware)."),
        fault: Optional[str] = typer.Option(None, "--sim-fault", hidden=True, help="With --sim: inject pstop@K or camera@K."),
        optimize: Optional[str] = typer.Option(None, "--optimize", help="Choose the views for the identification from a large feasible pool: d (D-optimal) or o1 (observability index); default random views."),
    ) -> None:
        from station.errors import StationError

        modes = [m for m, on in (("--config", config is not None and resume_dir is None), ("--sim", sim), ("--resume", resume_dir is not None)) if on]
        if len(modes) != 1:
            raise StationError("give exactly one of --config FILE, --sim or --resume DATASET (see station acquire --help)")
        if sim and config is not None:
            raise StationError("--sim needs no --config (the simulated station makes its own)")
        if resume_dir is not None and out is not None:
            raise StationError("--resume continues the dataset where it is: drop --out")
        if resume_dir is None and out is None:
            raise StationError("--out DATASET is required for a new acquisition")
        if views is not None and views < 1:
            raise StationError(f"--views must be >= 1, got {views}")
        if optimize is not None and optimize not in ("d", "o1"):
            raise StationError(f"--optimize must be d or o1, got {optimize!r}")
        if optimize is not None and config is None:
            raise StationError("--optimize needs --config (a new acquisition from a station config)")
        if time_scale is not None and not time_scale > 0:
            raise StationError(f"--time-scale must be > 0, got {time_scale}")
        if resume_dir is not None:  # checked first: --resume DATASET --config FILE is a resume
            run_resume(resume_dir, config=config, yes=yes, time_scale=time_scale)
            return
        # Outputs before anything is planned, started or moved.
        from station.dataset import check_new_dataset_folder

        assert out is not None
        check_new_dataset_folder(out)
        if sim:
            from mocks.sim_station import DEFAULT_TIME_SCALE
            from station.config import DEFAULT_VIEWS

            ts = time_scale or DEFAULT_TIME_SCALE.get(robot, 20.0)
            run_sim(out, robot=robot, arm=arm, views=views or DEFAULT_VIEWS, seed=seed, time_scale=ts, fault=fault)
        else:
            assert config is not None
            run_config(config, out, views=views, yes=yes, optimize=optimize)


# ----------------------------------------------------------------------------------------------


def _prompt() -> Any:
    """typer.confirm when a person is at a terminal, else None (then --yes is required)."""
    if sys.stdin is not None and sys.stdin.isatty():
        from station.acquire import default_sigint

        def ask(question: str) -> bool:
            with default_sigint():  # Ctrl-C at the question aborts, nothing has moved
                return bool(typer.confirm(question, default=False, err=True))

        return ask
    return None


def logged_progress(folder: Path | None) -> Any:
    """The acquisition's rich progress bar that also records to station.log: the log moves into
    the dataset folder as soon as the acquisition has created it (``start`` is called then), so a
    run refused before that leaves no file behind."""
    import logging

    from station.acquire import RichProgress

    logger = logging.getLogger("station.acquire")

    class _Logged(RichProgress):
        def start(self, total: int, done: int, planned: int) -> None:
            if folder is not None:
                from station.log import open_log

                open_log(folder)
            logger.info("acquiring %d views (%d of %d planned already recorded)", total, done, planned)
            super().start(total, done, planned)

        def end(self, outcome: Any) -> None:
            logger.info("view %s: %s%s (%.2f s)", outcome.view, outcome.status,
                        f": {outcome.reason}" if outcome.reason else "", outcome.seconds)
            super().end(outcome)

        def note(self, text: str) -> None:
            logger.info("%s", text)
            super().note(text)

    return _Logged()


def _finish(fn: Any, robot: Any) -> None:
    """Run an acquisition, turning an interrupt into exit code 130 and printing the summary."""
    from station.acquire import AcquisitionInterrupted, StopRequest, sigint_stops, summary_lines

    stop = StopRequest()
    try:
        with sigint_stops(robot, stop):
            result = fn(stop)
    except AcquisitionInterrupted as e:
        typer.secho(str(e), fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    except KeyboardInterrupt:
        from station.acquire import _safe_stop

        _safe_stop(robot)
        typer.secho("interrupted: the arm is stopped", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    import logging

    for line in summary_lines(result):
        logging.getLogger("station.acquire").info("%s", line)
        typer.echo(line)


def run_sim(out: Path, *, robot: str, arm: str | None, views: int, seed: int, time_scale: float, fault: str | None = None) -> None:
    """`station acquire --sim`: build the simulated station and acquire into out."""
    from station.acquire import acquire_simulated

    progress = logged_progress(out)

    def go(stop: Any) -> Any:
        return acquire_simulated(out, robot=robot, arm=arm, seed=seed, views=views, time_scale=time_scale,
                                 progress=progress, stop=stop, fault=fault)

    _finish(go, _ByStopRequest())


class _ByStopRequest:
    """The robot of a simulated station is built inside the acquisition, so Ctrl-C cannot stop it
    directly: the acquisition polls the stop request (every 10 ms of robot time while it moves)
    and stops its robot itself."""

    def stop(self) -> None:
        pass


def open_devices(cfg: Any) -> tuple[Any, Any, Any]:
    """(robot, camera, instrument or None) from the config's addresses (sim:// registers the
    simulator schemes: the simulated station is the only reason station imports mocks)."""
    from drivers.registry import open_camera, open_instrument, open_robot

    addrs = [cfg.robot.address, cfg.camera.address] + ([cfg.instrument.address] if cfg.instrument else [])
    if any(urlsplit(a).scheme == "sim" for a in addrs):
        from mocks.sim_station import register_sim_schemes

        register_sim_schemes()
    robot = open_robot(cfg.robot.address)
    camera = open_camera(cfg.camera.address)
    instrument = open_instrument(cfg.instrument.address) if cfg.instrument else None
    return robot, camera, instrument


def _close(*devices: Any) -> None:
    for d in devices:
        if d is None:
            continue
        try:
            d.close()
        except Exception:  # closing is best effort on the way out
            pass


def _clock_for(robot: Any) -> Any:
    from station.acquire import RealClock

    clock = getattr(robot, "clock", None)  # a simulator brings its own time base
    return clock if clock is not None and hasattr(clock, "now") and hasattr(clock, "sleep") else RealClock()


def run_config(config: Path, out: Path, *, views: int | None, yes: bool, optimize: str | None = None) -> None:
    """`station acquire --config FILE --out DATASET`."""
    from dataclasses import replace

    from station.acquire import acquire
    from station.config import load_config

    cfg = load_config(config)
    if views is not None:
        cfg = replace(cfg, plan=replace(cfg.plan, views=views))
    robot, camera, instrument = open_devices(cfg)
    try:
        progress = logged_progress(out)
        _finish(
            lambda stop: acquire(
                cfg, robot, camera, out, instrument=instrument, clock=_clock_for(robot), yes=yes, prompt=_prompt(),
                progress=progress, stop=stop, optimize=optimize,
            ),
            robot,
        )
    finally:
        _close(instrument, camera, robot)


def run_resume(folder: Path, *, config: Path | None = None, yes: bool, time_scale: float | None) -> None:
    """`station acquire --resume DATASET [--config FILE]`: rebuild the devices (or the simulated
    station) and go on; --config replaces the config saved in the dataset (new addresses...)."""
    from station.acquire import resume, saved_config
    from station.dataset import load_dataset
    from station.log import open_log

    ds = load_dataset(folder, check_images=False)
    open_log(folder)
    for w in ds.warnings:  # a truncated last line: cut off before appending
        import logging

        logging.getLogger("station.acquire").warning("%s", w)
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    progress = logged_progress(None)
    if isinstance(ds.extra.get("sim"), dict) and config is None:
        from station.acquire import resume_simulated

        _finish(lambda stop: resume_simulated(folder, time_scale=time_scale, progress=progress, stop=stop), _ByStopRequest())
        return
    if config is not None:
        from station.config import load_config

        cfg = load_config(config)
    else:
        cfg = saved_config(folder)
    robot, camera, instrument = open_devices(cfg)
    try:
        _finish(
            lambda stop: resume(
                folder, robot, camera, cfg=cfg, instrument=instrument, clock=_clock_for(robot), yes=yes,
                prompt=_prompt(), progress=progress, stop=stop,
            ),
            robot,
        )
    finally:
        _close(instrument, camera, robot)
