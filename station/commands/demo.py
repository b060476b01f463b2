"""``station demo``: the whole simulated station end to end, with the error against the truth."""

from __future__ import annotations

from pathlib import Path

import typer

HELP = """Run the whole simulated station: acquire, calibrate, report (no hardware needed).

Acquires N views (default 20) of the board with a simulated robot and camera (a true robot that
differs from its URDF, a board and camera mount the station does not know), calibrates, and
prints the seed-style table (Shah hand-eye-world vs combined calibration) plus the error against
the simulator's truth, which only a simulation can show. It also acquires a few views planned
independently of those (--verify-views, another plan seed) and verifies the model on them too
(`station calibrate --verify-dataset`). DIR gets dataset/, verification/ and calibration/; a
previous demo there is replaced. --mount eye-to-hand runs the other setup: the camera fixed in
the cell, the board on the flange (with any --robot).

The same --seed gives the same world, plan and views; the numbers are not bit-exact from run to
run: the simulated arm runs on a clock that follows wall time (times --time-scale), so where it
is sampled at each exposure and the encoder noise drawn at each joint reading depend on the
machine's timing (results differ by a few micrometres).

\b
Examples:
  station demo
  station demo --views 30 --seed 4 --dir runs/demo
  station demo --verify-views 0   # no independent verification set
  station demo --robot ur        # through ur_rtde and the UR simulator
  station demo --robot kuka -p spherical
  station demo --mount eye-to-hand --robot ur
"""


def register(app: typer.Typer) -> None:
    from station.exitcodes import EXIT_CODES_HELP

    @app.command("demo", help=HELP, epilog=EXIT_CODES_HELP,
                 short_help="The whole simulated station: acquire, calibrate, report, with the error against the truth.")
    def demo(
        directory: Path | None = typer.Option(None, "--dir", help="Where to put the dataset and results (default: a temporary folder)."),
        views: int = typer.Option(20, "--views", "-n", help="Number of views to acquire."),
        seed: int = typer.Option(0, "--seed", help="Seed of the simulated world."),
        robot: str = typer.Option("sim", "--robot", help="sim (in-process controller) | ur (real ur_rtde driver + UR simulator) | kuka (RSI driver + RSI simulator)."),
        arm: str | None = typer.Option(None, "--arm", help="Fixture robot ur5e | kr6_r900 | iiwa7 (default per --robot)."),
        time_scale: float | None = typer.Option(None, "--time-scale", help="Simulated seconds per wall second (default 20; 2 for kuka, whose RSI cycle is real time)."),
        preconditioning: str = typer.Option("auto", "--preconditioning", "-p", help="auto | standard | spherical | weighted."),
        verify_views: int = typer.Option(VERIFY_VIEWS, "--verify-views", help="Views of the independent verification set (another plan seed); 0: none."),
        mount: str = typer.Option("eye-in-hand", "--mount", help="eye-in-hand (the camera on the flange) | eye-to-hand (the camera fixed in the cell, the board on the flange)."),
    ) -> None:
        _run(directory, views, seed, robot, arm, time_scale, preconditioning, verify_views, mount)


def _run(directory: Path | None, views: int, seed: int, robot: str, arm: str | None, time_scale: float | None,
         preconditioning: str, verify_views: int, mount: str) -> None:
    """`station demo`: acquire (and the independent verification set), calibrate, report."""
    import tempfile
    import time

    from station.calibrate import CalibrateOptions, calibrate_dataset
    from station.commands.acquire import logged_progress
    from station.commands.calibrate import print_summary, stage_progress, stdout_console
    from station.dataset import check_new_dataset_folder
    from station.errors import StationError
    from station.log import open_log
    from station.plotting import Plotter
    from station.report import write_outputs
    from station.simulated import DEFAULT_TIME_SCALE, acquire_simulated

    # Every option and the output folder before anything is built or started.
    _check_options(views, verify_views, robot, arm, seed, time_scale, preconditioning, mount)
    console = stdout_console()
    if directory is not None and directory.exists() and not directory.is_dir():
        raise StationError(f"--dir {directory}: exists and is not a folder")
    root = directory or Path(tempfile.mkdtemp(prefix="station-demo-"))
    ds_dir, out_dir, ver_dir = root / "dataset", root / "calibration", root / "verification"
    replaced = _previous_demo(ds_dir)
    if not replaced:
        check_new_dataset_folder(ds_dir)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StationError(f"--dir {root}: cannot create the folder: {e.strerror or e}") from e
    open_log(root)
    if replaced:
        import shutil

        shutil.rmtree(ds_dir)
        shutil.rmtree(out_dir, ignore_errors=True)
        if _previous_demo(ver_dir):
            shutil.rmtree(ver_dir)
        console.print(f"replacing the previous demo in {root} (its dataset/, verification/ and calibration/)")
    if verify_views:
        check_new_dataset_folder(ver_dir)

    t0 = time.perf_counter()
    acq = acquire_simulated(
        ds_dir, robot=robot, arm=arm, seed=seed, views=views,
        time_scale=time_scale or DEFAULT_TIME_SCALE.get(robot, 20.0),
        progress=logged_progress(None), mount=mount,
    )
    if acq.skipped:
        console.print(f"{len(acq.skipped)} view(s) skipped: " + "; ".join(f"{o.view}: {o.reason}" for o in acq.skipped))
    vacq = None
    if verify_views:  # the same station, another plan: views the identification did not choose
        vacq = acquire_simulated(
            ver_dir, robot=robot, arm=arm, seed=seed, views=verify_views,
            time_scale=time_scale or DEFAULT_TIME_SCALE.get(robot, 20.0),
            progress=logged_progress(None), plan_seed=VERIFY_PLAN_SEED, mount=mount,
        )
    t_acq = time.perf_counter() - t0
    t_cal = time.perf_counter()
    with Plotter() as plotter:  # imports matplotlib in a second process while we detect
        with stage_progress() as progress:
            run = calibrate_dataset(ds_dir, CalibrateOptions(preconditioning=preconditioning), progress,
                                    verify_dataset=ver_dir if vacq is not None and vacq.new_shots else None)
        files = write_outputs(run, out_dir, plotter=plotter)
    t_cal = time.perf_counter() - t_cal
    console.print(
        f"simulated acquisition ({robot}{'' if mount == 'eye-in-hand' else ', ' + mount}): {acq.new_shots} of {acq.planned} planned views"
        + (f" + {vacq.new_shots} of {vacq.planned} independent verification views" if vacq is not None else "")
        + f" in {t_acq:.1f} s → {ds_dir}" + (f", {ver_dir}" if vacq is not None else "")
    )
    print_summary(run, console, files=files, elapsed_s=t_cal)
    shah, comb = run.methods[0].truth, run.chosen.truth
    if shah is not None and comb is not None and comb.position_m > 0:
        console.print(
            f"held-out camera position error against the truth: Shah {shah.position_m * 1e6:.1f} µm, "
            f"combined {comb.position_m * 1e6:.1f} µm ({shah.position_m / comb.position_m:.0f}x better)"
        )
    console.print(f"demo finished in {time.perf_counter() - t0:.1f} s; results in {root}")



def _check_options(views: int, verify_views: int, robot: str, arm: str | None, seed: int,
                   time_scale: float | None, preconditioning: str, mount: str) -> None:
    """StationError (exit 2) for an option the demo cannot run with, before anything is built."""
    from station.calibrate import CalibrateOptions
    from station.commands.acquire import views_needed
    from station.errors import StationError
    from station.simulated import ROBOT_KINDS, default_arm, world_for

    if robot not in ROBOT_KINDS:
        raise StationError(f"--robot must be one of {', '.join(ROBOT_KINDS)}, got {robot!r}")
    if views < 1:
        raise StationError(f"--views must be >= 1, got {views}")
    if verify_views < 0:
        raise StationError(f"--verify-views must be >= 0, got {verify_views}")
    if time_scale is not None and not time_scale > 0:
        raise StationError(f"--time-scale must be > 0, got {time_scale}")
    if mount not in ("eye-in-hand", "eye-to-hand"):
        raise StationError(f"--mount must be eye-in-hand or eye-to-hand, got {mount!r}")
    CalibrateOptions(preconditioning=preconditioning)  # validates the name
    # The demo calibrates what it acquires: refuse, before anything moves, a count it cannot use.
    world = world_for(arm or default_arm(robot), seed, mount)
    needed = views_needed(world.urdf_path, world.base_frame, world.flange_frame)
    if needed is not None and views < needed[1]:
        raise StationError(f"--views {views}: too few to calibrate {needed[0]} parameters with 25 % of the "
                           f"shots held out; ask for at least {needed[1]}")


VERIFY_VIEWS = 5  # the independent verification set: a few views keep the demo fast
VERIFY_PLAN_SEED = 1  # the identification views are plan seed 0's


def _previous_demo(ds_dir: Path) -> bool:
    """True when ds_dir holds a dataset a simulated acquisition made (a "sim" block): a previous
    demo in the same --dir, which a new demo replaces. Anything else there is refused."""
    import json

    try:
        meta = json.loads((ds_dir / "dataset.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("sim"), dict)
