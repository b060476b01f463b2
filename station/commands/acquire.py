"""``station acquire``: plan the views and drive the robot through them, recording a dataset."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import typer
from typer.core import TyperCommand

if TYPE_CHECKING:  # imported where used: the acquisition loads the planner and the drivers
    from drivers.protocols import Camera, Instrument, Robot
    from station.acquire import AcquireResult, Clock, RichProgress, Stoppable, StopRequest, ViewOutcome
    from station.config import StationConfig
    from station.simulated import FaultSpec

HELP = """Acquire a calibration dataset: plan views of the ChArUco board on the nominal model,
move the robot through them (every target checked against the joint limits and the workspace
box first; speed and acceleration capped), wait until the arm settles, capture, check the board
is detected (one retry, then the view is skipped with its reason) and record each shot to
DATASET/shots.jsonl before moving on.

On hardware the station asks before the first motion (--yes skips the question). Without a
terminal (an unattended run) it first checks the robot may be taken (UR: remote control, no
protective stop, no other program running; KUKA: the RSI program waiting) and refuses in one
line otherwise (exit code 3), touching nothing. Ctrl-C stops the arm at once and leaves a valid
dataset; exit code 130 and a line telling how to resume. A device fault stops the arm and names
the device and the cause in one line; what it says about the arm is only what the controller
confirmed: exit code 4 when it saw the arm at rest, 5 when it could not (check the cell). The
dataset can be resumed. Device calls that are safe to repeat (captures, instrument queries,
connecting) are retried per [retries] of the config and the retries reported.

The simulated station (--sim) can rehearse failures through the real clients: --sim-fault
KIND@VIEW[:ARG], repeatable, fires a fault as the acquisition reaches that view (the plan's view
number, from 1); a fault that fired does not fire again on --resume.

With --sim the station is simulated (20 views unless --views says otherwise); --mount
eye-to-hand simulates a camera fixed in the cell looking at the board on the flange (every
--robot; the dataset is a station.dataset/2 folder, which `station calibrate` calibrates as
eye-to-hand). A config says its setup in [camera.mount] kind. The same --seed
gives the same world, plan and views; the numbers are not bit-exact from run to run: the
simulated arm runs on a clock that follows wall time (times --time-scale), so where it is
sampled at each exposure and the encoder noise drawn at each joint reading depend on the
machine's timing (results differ by a few micrometres).

\b
Examples:
  station acquire --config station.toml --out runs/2024-04-04
  station acquire --config station.toml --out runs/2024-04-04 --yes --views 30
  station acquire --sim --out /tmp/sim-ds        # simulated, no config
  station acquire --sim --robot ur --seed 3 --out /tmp/sim-ur
  station acquire --sim --mount eye-to-hand --out /tmp/sim-e2h
  station acquire --sim --robot ur --mount eye-to-hand --out /tmp/ur-e2h
  station acquire --sim --sim-fault pstop@4 --out /tmp/sim-pstop
  station acquire --sim --robot ur --sim-fault drop@3:1 --out /tmp/sim-drop
  station acquire --sim --robot kuka --sim-fault rsi-late@2 --out /tmp/rsi
  station acquire --resume runs/2024-04-04        # go on where it stopped
  station acquire --config station.toml --out runs/opt --optimize d
  station acquire --sim --out /tmp/sim-opt --views 12 --optimize d
  station acquire --sim --plan-seed 7 --views 8 --out /tmp/sim-ver
  station acquire --resume runs/2024-04-04 --config new-ip.toml
"""


def _help() -> str:
    from station.exitcodes import EXIT_CODES_HELP

    try:
        from station.simulated import FAULT_HELP
    except ImportError:  # the simulators are not installed: no fault list
        FAULT_HELP = ""
    return HELP + ("\n\b\n" + FAULT_HELP + "\n" if FAULT_HELP else "") + "\n" + EXIT_CODES_HELP



class _LazyHelp(TyperCommand):
    """Builds its help text when it is shown: the fault list comes from the simulators, whose import
    (pinocchio, the simulated world) would otherwise weigh on every start-up of ``station``."""

    # Any: typer vendors click privately (typer._click), so its Context and HelpFormatter have no public name
    def format_help(self, ctx: Any, formatter: Any) -> None:
        self.help = _help()
        super().format_help(ctx, formatter)


def register(app: typer.Typer) -> None:
    @app.command("acquire", cls=_LazyHelp, help=HELP, short_help="Plan views, move the robot through them and record a dataset (--config, --sim or --resume).")
    def acquire_cmd(
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config (TOML)."),
        out: Path | None = typer.Option(None, "--out", "-o", help="New dataset folder."),
        resume_dir: Path | None = typer.Option(None, "--resume", help="Continue the dataset in this folder."),
        sim: bool = typer.Option(False, "--sim", help="Use the simulated station (no config needed)."),
        robot: str = typer.Option("sim", "--robot", help="With --sim: sim (in-process) | ur (UR RTDE simulator) | kuka (KUKA RSI simulator)."),
        arm: str | None = typer.Option(None, "--arm", help="With --sim: fixture robot ur5e | kr6_r900 | iiwa7 (default per --robot)."),
        views: int | None = typer.Option(None, "--views", "-n", help="Views to plan (default: the config's [plan] views; 20 with --sim)."),
        seed: int = typer.Option(0, "--seed", help="With --sim: seed of the simulated world."),
        time_scale: float | None = typer.Option(None, "--time-scale", help="With --sim: simulated seconds per wall second (default 20; 2 for kuka)."),
        yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before the first motion (hardware)."),
        fault: list[str] | None = typer.Option(None, "--sim-fault", help="With --sim: fire a fault KIND@VIEW[:ARG] (repeatable; kinds below)."),
        optimize: str | None = typer.Option(None, "--optimize", help="Choose the views for the identification from a large feasible pool: d (D-optimal) or o1 (observability index); default random views."),
        mount: str = typer.Option("eye-in-hand", "--mount", help="With --sim: eye-in-hand (camera on the flange) | eye-to-hand (camera fixed, board on the flange)."),
        plan_seed: int | None = typer.Option(None, "--plan-seed", help="Seed of the view planner (default: the config's [plan] seed; 0 with --sim). Another seed plans other views of the same station: an independent verification set (station calibrate --verify-dataset)."),
    ) -> None:
        from station.errors import StationError

        _check_options(config=config, out=out, sim=sim, resume_dir=resume_dir, robot=robot, arm=arm, seed=seed,
                       fault=fault, mount=mount, views=views, optimize=optimize, time_scale=time_scale,
                       plan_seed=plan_seed)
        if resume_dir is not None:  # checked first: --resume DATASET --config FILE is a resume
            run_resume(resume_dir, config=config, yes=yes, time_scale=time_scale)
            return
        if sim:
            from station.simulated import ROBOT_KINDS, fault_specs

            if robot not in ROBOT_KINDS:
                raise StationError(f"--robot must be one of {' | '.join(ROBOT_KINDS)}, got {robot!r}")
            specs = fault_specs(fault or [], robot)
        # Outputs before anything is planned, started or moved.
        from station.dataset import check_new_dataset_folder

        assert out is not None
        check_new_dataset_folder(out)
        if sim:
            from station.config import DEFAULT_VIEWS
            from station.simulated import DEFAULT_TIME_SCALE

            ts = time_scale or DEFAULT_TIME_SCALE.get(robot, 20.0)
            run_sim(out, robot=robot, arm=arm, views=views or DEFAULT_VIEWS, seed=seed, time_scale=ts, faults=specs,
                    optimize=optimize, mount=mount, plan_seed=plan_seed or 0)
        else:
            assert config is not None
            run_config(config, out, views=views, yes=yes, optimize=optimize, plan_seed=plan_seed)


def _check_options(*, config: Path | None, out: Path | None, sim: bool, resume_dir: Path | None, robot: str,
                   arm: str | None, seed: int, fault: list[str] | None, mount: str, views: int | None,
                   optimize: str | None, time_scale: float | None, plan_seed: int | None) -> None:
    """StationError (exit 2) naming the first option `station acquire` cannot run with, before
    anything is planned, started or moved."""
    from station.errors import StationError

    modes = [on for on in (config is not None and resume_dir is None, sim, resume_dir is not None) if on]
    rules = (  # (refused, why), in the order an operator reads the options
        (len(modes) != 1, "give exactly one of --config FILE, --sim or --resume DATASET (see station acquire --help)"),
        (sim and config is not None, "--sim needs no --config (the simulated station makes its own)"),
        (not sim and (robot != "sim" or arm is not None or seed != 0 or fault is not None or mount != "eye-in-hand"),
         "--robot, --arm, --seed, --mount and --sim-fault apply to --sim only (a config names its "
         "devices and says its setup in [camera.mount] kind)"),
        (mount not in ("eye-in-hand", "eye-to-hand"), f"--mount must be eye-in-hand or eye-to-hand, got {mount!r}"),
        (resume_dir is not None and out is not None, "--resume continues the dataset where it is: drop --out"),
        (resume_dir is None and out is None, "--out DATASET is required for a new acquisition"),
        (views is not None and views < 1, f"--views must be >= 1, got {views}"),
        (optimize is not None and optimize not in ("d", "o1"), f"--optimize must be d or o1, got {optimize!r}"),
        (optimize is not None and resume_dir is not None,
         "--optimize plans a new acquisition; a resumed one keeps the plan saved in its dataset"),
        (time_scale is not None and not time_scale > 0, f"--time-scale must be > 0, got {time_scale}"),
        (plan_seed is not None and resume_dir is not None,
         "--plan-seed plans a new acquisition; a resumed one keeps the plan saved in its dataset"),
        (plan_seed is not None and plan_seed < 0, f"--plan-seed must be >= 0, got {plan_seed}"),
    )
    for refused, why in rules:
        if refused:
            raise StationError(why)


# ----------------------------------------------------------------------------------------------


def _prompt() -> Callable[[str], bool] | None:
    """typer.confirm when a person is at a terminal, else None (then --yes is required)."""
    if sys.stdin is not None and sys.stdin.isatty():
        from station.acquire import default_sigint

        def ask(question: str) -> bool:
            with default_sigint():  # Ctrl-C at the question aborts, nothing has moved
                return bool(typer.confirm(question, default=False, err=True))

        return ask
    return None


def logged_progress(folder: Path | None) -> RichProgress:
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

        def end(self, outcome: ViewOutcome) -> None:
            logger.info("view %s: %s%s (%.2f s)", outcome.view, outcome.status,
                        f": {outcome.reason}" if outcome.reason else "", outcome.seconds)
            super().end(outcome)

        def note(self, text: str) -> None:
            logger.info("%s", text)
            super().note(text)

    return _Logged()


def _unattended() -> bool:
    """No one at a terminal to answer: the run checks the robot may be taken before anything else."""
    return _prompt() is None


def _finish(fn: Callable[[StopRequest], AcquireResult], robot: Stoppable) -> None:
    """Run an acquisition, turning an interrupt into exit code 130 and a device fault into one
    line and exit code 4 (the arm's stop confirmed) or 5 (not), and printing the summary."""
    from station.acquire import (
        AcquisitionFailed,
        AcquisitionInterrupted,
        PreflightRefused,
        StopRequest,
        sigint_stops,
        summary_lines,
    )

    stop = StopRequest()
    try:
        with sigint_stops(robot, stop):
            result = fn(stop)
    except AcquisitionInterrupted as e:
        typer.secho(str(e), fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    except (AcquisitionFailed, PreflightRefused) as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(int(e.exit_code)) from None
    except KeyboardInterrupt:
        from station.acquire import _safe_stop

        _safe_stop(robot)
        typer.secho("interrupted: the arm is stopped", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    import logging

    for line in summary_lines(result):
        logging.getLogger("station.acquire").info("%s", line)
        typer.echo(line)


def views_needed(urdf: Path, base_frame: str, flange_frame: str) -> tuple[int, int] | None:
    """(parameters, fewest views) for which `station calibrate` with its default 25 % held out can
    identify the model (calib.sanity's rule); None when the URDF does not load (the acquisition
    itself reports a bad URDF, with its own message)."""
    from calib.errors import ModelError
    from calib.model import KinematicModel
    from calib.sanity import min_identification_shots, structural_parameter_count

    try:
        model = KinematicModel.from_urdf(Path(urdf).read_text(), base_frame, flange_frame)
    except (OSError, ModelError):
        return None
    p = structural_parameter_count(model)
    need = min_identification_shots(p)
    enough = next(n for n in range(need, 4 * need + 8) if n - int(round(0.25 * n)) >= need)
    return p, enough


def warn_if_too_few_views(views: int, urdf: Path, base_frame: str, flange_frame: str) -> None:
    """A warning line (before anything moves) when `station calibrate` with its default 25 %
    held out could not identify the model from this many views (calib.sanity's rule)."""
    import logging

    needed = views_needed(urdf, base_frame, flange_frame)
    if needed is None or views >= needed[1]:
        return
    p, enough = needed
    ident = views - int(round(0.25 * views))
    msg = (f"{views} views give {ident} identification shots with calibrate's default 25 % held out; "
           f"{p} parameters need more: ask for at least {enough} views")
    logging.getLogger("station.acquire").warning("%s", msg)
    typer.secho(f"warning: {msg}", fg=typer.colors.YELLOW, err=True)


def run_sim(out: Path, *, robot: str, arm: str | None, views: int, seed: int, time_scale: float,
            faults: Iterable[str | FaultSpec] = (), optimize: str | None = None, mount: str = "eye-in-hand", plan_seed: int = 0) -> None:
    """`station acquire --sim`: build the simulated station and acquire into out (faults: specs)."""
    from station.simulated import DEFAULT_ARM, acquire_simulated, world_for

    if robot in DEFAULT_ARM:
        world = world_for(arm or DEFAULT_ARM[robot], seed, mount)
        warn_if_too_few_views(views, world.urdf_path, world.base_frame, world.flange_frame)
    progress = logged_progress(out)

    def go(stop: StopRequest) -> AcquireResult:
        return acquire_simulated(out, robot=robot, arm=arm, seed=seed, views=views, time_scale=time_scale,
                                 progress=progress, stop=stop, faults=faults, preflight=_unattended(),
                                 optimize=optimize, mount=mount, plan_seed=plan_seed)

    _finish(go, _ByStopRequest())


class _ByStopRequest:
    """The robot of a simulated station is built inside the acquisition, so Ctrl-C cannot stop it
    directly: the acquisition polls the stop request (every 10 ms of robot time while it moves)
    and stops its robot itself."""

    def stop(self) -> None:
        pass


def open_devices(cfg: StationConfig) -> tuple[Robot, Camera, Instrument | None]:
    """(robot, camera, instrument or None) from the config's addresses (sim:// registers the
    simulator schemes: the simulated station is the only reason station imports mocks)."""
    from drivers.registry import open_camera, open_instrument, open_robot

    addrs = [cfg.robot.address, cfg.camera.address] + ([cfg.instrument.address] if cfg.instrument else [])
    if any(urlsplit(a).scheme in ("sim", "simcam") for a in addrs):
        from station.simulated import register_sim_schemes

        register_sim_schemes()
    options = {"realtime_priority": cfg.robot.realtime_priority} if cfg.robot.realtime_priority > 0 else {}
    robot = open_robot(cfg.robot.address, **options)
    camera = open_camera(cfg.camera.address)
    instrument = open_instrument(cfg.instrument.address) if cfg.instrument else None
    return robot, camera, instrument


def _close(*devices: Robot | Camera | Instrument | None) -> None:
    for d in devices:
        if d is None:
            continue
        try:
            d.close()
        except Exception:  # closing is best effort on the way out
            pass


def _clock_for(robot: Robot) -> Clock:
    from station.acquire import RealClock

    clock: Clock | None = getattr(robot, "clock", None)  # a simulator brings its own time base
    return clock if clock is not None and hasattr(clock, "now") and hasattr(clock, "sleep") else RealClock()


def run_config(config: Path, out: Path, *, views: int | None, yes: bool, optimize: str | None = None,
               plan_seed: int | None = None) -> None:
    """`station acquire --config FILE --out DATASET`."""
    from dataclasses import replace

    from station.acquire import acquire
    from station.config import load_config

    cfg = load_config(config)
    if views is not None:
        cfg = replace(cfg, plan=replace(cfg.plan, views=views))
    if plan_seed is not None:
        cfg = replace(cfg, plan=replace(cfg.plan, seed=plan_seed))
    warn_if_too_few_views(cfg.plan.views, cfg.robot.urdf, cfg.robot.base_frame, cfg.robot.flange_frame)
    robot, camera, instrument = open_devices(cfg)
    try:
        progress = logged_progress(out)
        _finish(
            lambda stop: acquire(
                cfg, robot, camera, out, instrument=instrument, clock=_clock_for(robot), yes=yes, prompt=_prompt(),
                progress=progress, stop=stop, preflight=_unattended(), optimize=optimize,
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
        from station.simulated import resume_simulated

        _finish(lambda stop: resume_simulated(folder, time_scale=time_scale, progress=progress, stop=stop,
                                              preflight=_unattended()), _ByStopRequest())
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
                prompt=_prompt(), progress=progress, stop=stop, preflight=_unattended(),
            ),
            robot,
        )
    finally:
        _close(instrument, camera, robot)
