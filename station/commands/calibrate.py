"""``station calibrate``: identify the combined model from a dataset and export it."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from station.plotting import Plotter

HELP = """Calibrate a dataset and export the corrected model.

Detects the ChArUco board in every shot (in parallel), identifies ONE combined model (board->base,
the robot's geometric errors, flange->camera) starting from Shah's hand-eye-world guess, verifies it
on held-out shots and writes corrected.urdf, calibration.json, report.md, errors.png and
report.html into OUT (default DATASET/calibration; files of an earlier run there are replaced, and
said so). report.html opens offline in any browser: the verdict against the [acceptance]
thresholds, per-shot residuals, parameters, warnings, the cameras in 3D and a heat map of corner
errors (`station report OUT` writes it again).

--verify-dataset VDS evaluates the exported model on a separate acquisition of the same station
whose views were planned independently (e.g. `station acquire --sim --plan-seed 7 --views 8`):
per shot the camera error against the PnP pose (and the simulator's truth), the reprojection
error, the predicted 1 sigma and achieved / predicted (z), in every report and in the verdict.
VDS must come from the same robot, camera, board and mount (else exit code 2).

\b
Examples:
  station calibrate runs/2026-12-14
  station calibrate runs/2026-12-14 -p spherical --out /tmp/spherical
  station calibrate DATASET -p weighted --encoder-sigma-rad 1e-5
  station calibrate DATASET -p reprojection --refine-intrinsics --robust
  station calibrate DATASET --verify-fraction 0.3 --seed 7
  station calibrate DATASET --verify-ids 2,7
  station calibrate DATASET --verify-dataset VERIFY_DATASET
  station calibrate DATASET --report md     # text report only, no plot
  station calibrate DATASET --report html   # report.html, no report.md
"""

# What a run writes into OUT; a re-run says which of these it replaced.
OUTPUT_NAMES = ("corrected.urdf", "calibration.json", "report.md", "report.html", "errors.png")


def check_output_folder(out: Path) -> None:
    """StationError unless OUT is (or can be created as) a writable folder. Creates nothing."""
    import os

    from station.errors import StationError

    if out.exists() and not out.is_dir():
        raise StationError(f"--out {out}: exists and is not a folder")
    parent = out if out.is_dir() else out.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise StationError(f"--out {out}: cannot be created: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise StationError(f"--out {out}: {parent} is not writable")


def register(app: typer.Typer) -> None:
    from station.exitcodes import EXIT_CODES_HELP

    @app.command("calibrate", help=HELP, epilog=EXIT_CODES_HELP,
                 short_help="Identify the combined model from a dataset and export corrected.urdf and a report.")
    def calibrate(
        dataset: Path = typer.Argument(..., metavar="DATASET", help="Dataset folder (station.dataset/1)."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Output folder (default: DATASET/calibration)."),
        preconditioning: str = typer.Option(
            "auto", "--preconditioning", "-p",
            help="auto | standard | spherical | weighted (by the PnP pose covariances and the estimated encoder noise) | "
            "reprojection (maximum likelihood on the corner pixels, image shots) | variance (noise levels estimated from "
            "the residuals, measured poses); auto = weighted for image shots, standard for measured poses. The others "
            "are reported beside it.",
        ),
        verify_fraction: float = typer.Option(0.25, "--verify-fraction", help="Share of shots held out for verification."),
        verify_ids: str | None = typer.Option(None, "--verify-ids", help="Comma-separated shot ids to hold out instead."),
        seed: int = typer.Option(0, "--seed", help="Seed of the identification/verification split."),
        lever_m: float | None = typer.Option(None, "--lever-m", help="L of the rotation term, m (default 0.8)."),
        workers: int | None = typer.Option(None, "--workers", help="Detection processes (default: one per core)."),
        compare: bool = typer.Option(True, "--compare/--no-compare", help="Also run the other preconditionings."),
        report: str = typer.Option(
            "all", "--report",
            help="md (report.md alone: text, no plot, no HTML; fastest) | html (report.html alone, figures "
            "embedded) | all (report.md + errors.png + report.html).",
        ),
        encoder_sigma_rad: float | None = typer.Option(
            None, "--encoder-sigma-rad", help="Weighted mode: the robot's joint-reading noise (rad, 1 sigma) added to each shot's covariance (default: estimated from the residuals)."
        ),
        refine_intrinsics: bool = typer.Option(
            False, "--refine-intrinsics", help="Reprojection mode: also refine fx fy cx cy and the distortion, the dataset's intrinsics as the prior."
        ),
        robust: bool = typer.Option(
            False, "--robust", help="Robust loss: reject inconsistent shots (and mis-detected corners), each with its reason."
        ),
        verify_dataset: Path | None = typer.Option(
            None, "--verify-dataset", metavar="VDS",
            help="A separate acquisition of the same station, planned independently: the exported model is verified on it too.",
        ),
    ) -> None:
        import time

        from station.errors import StationError
        from station.plotting import Plotter

        t0 = time.perf_counter()
        if report not in ("md", "html", "all"):  # station.report.REPORTS, checked before importing it
            raise StationError(f"--report must be one of md, html, all, got {report!r}")
        stack = contextlib.ExitStack()
        # The plot's process starts first, before this one imports the pipeline: its matplotlib
        # import overlaps ours and the detection. Leaving the stack ends it.
        plotter = stack.enter_context(Plotter()) if report in ("html", "all") else None
        with stack:
            _calibrate_with(dataset, out, report, plotter, t0, preconditioning=preconditioning,
                            verify_fraction=verify_fraction, verify_ids=verify_ids, seed=seed, lever_m=lever_m,
                            workers=workers, compare=compare, encoder_sigma_rad=encoder_sigma_rad,
                            refine_intrinsics=refine_intrinsics, robust=robust, verify_dataset=verify_dataset)


def _calibrate_with(dataset: Path, out: Path | None, report: str, plotter: Plotter | None, t0: float, *,
                    preconditioning: str, verify_fraction: float, verify_ids: str | None, seed: int,
                    lever_m: float | None, workers: int | None, compare: bool,
                    encoder_sigma_rad: float | None, refine_intrinsics: bool, robust: bool,
                    verify_dataset: Path | None = None) -> None:
    """``station calibrate`` once its plotting process (``plotter``, None for --report md) is
    started: load, calibrate, write, print. t0: when the command started (for the summary)."""
    import logging
    import time

    from station.calibrate import CalibrateOptions, calibrate_dataset
    from station.dataset import load_dataset
    from station.errors import StationError
    from station.log import open_log
    from station.report import write_outputs

    ids = None
    if verify_ids:
        try:
            ids = tuple(int(v) for v in verify_ids.split(",") if v.strip())
        except ValueError as e:
            raise StationError(f"--verify-ids must be comma-separated integers, got {verify_ids!r}") from e
    opts = CalibrateOptions(
        preconditioning=preconditioning,
        verify_fraction=verify_fraction,
        verify_ids=ids,
        seed=seed,
        L_m=lever_m,
        workers=workers,
        compare=compare,
        encoder_sigma_rad=encoder_sigma_rad,
        refine_intrinsics=refine_intrinsics,
        robust=robust,
    )
    if workers is not None and workers < 1:
        raise StationError(f"--workers must be >= 1, got {workers}")
    # Inputs and outputs before any work: the dataset loads, OUT can be written.
    ds = load_dataset(dataset, check_images=False)
    vds = None
    if verify_dataset is not None:
        from station.independent import check_same_station

        vds = load_dataset(verify_dataset, check_images=False)
        check_same_station(ds, vds)
    open_log(dataset)
    out = out if out is not None else dataset / "calibration"
    check_output_folder(out)
    for w in ds.warnings:  # e.g. a truncated last line of shots.jsonl (skipped)
        logging.getLogger("station.calibrate").warning("%s", w)
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    before = {n for n in OUTPUT_NAMES if (out / n).exists()}
    with stage_progress() as progress:
        run = calibrate_dataset(ds, opts, progress, verify_dataset=vds)
    files = write_outputs(run, out, report, plotter)
    print_summary(run, files=files, elapsed_s=time.perf_counter() - t0)
    replaced = sorted(n for n in before if any(Path(f).name == n for f in files.values()))
    if replaced:
        typer.echo(f"replaced the previous run's {', '.join(replaced)} in {out}")
    logging.getLogger("station.calibrate").info("calibrated %s into %s", dataset, out)


STAGE_LABELS = {"detect": "detecting ChArUco", "identify": "identifying"}


@contextlib.contextmanager
def stage_progress() -> Iterator[Callable[[str, int, int], None]]:
    """A transient rich progress bar on stderr, one task per pipeline stage; yields the
    ``progress(stage, done, total)`` callback that ``station.calibrate`` takes."""
    from rich.console import Console

    console = Console(stderr=True)
    if not console.is_terminal:  # no bar (nor blank line) in logs; rich.progress not even imported
        yield lambda stage, done, total: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=console, transient=True,
    ) as bar:
        tasks: dict[str, TaskID] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(STAGE_LABELS.get(stage, stage), total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield progress


def stdout_console():
    """A rich console on stdout; in logs and pipes 150 columns wide so table rows stay on one line."""
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=150)


def print_summary(run, console=None, files=None, elapsed_s=None) -> None:
    """The seed-style table on stdout, then where the files are. run: CalibrationRun; files: what
    ``station.report.write_outputs`` wrote; elapsed_s: the wall time to report (default: the
    pipeline's own)."""
    from rich.table import Table

    from station.report import iterations_text, table_rows

    console = console or stdout_console()
    for split, title in (
        ("verification", "held-out verification shots"),
        ("identification", "identification shots"),
        ("truth", "against the simulator's truth"),
    ):
        rows = table_rows(run, split)
        if all(all(c == "—" for c in r[1:]) for r in rows):
            continue
        t = Table(title=f"Calibration — {title}", title_justify="left")
        t.add_column("", no_wrap=True)
        for m in run.methods:
            t.add_column(m.name, justify="right")
        for r in rows:
            t.add_row(*r)
        console.print(t)
    if run.independent is not None:
        from station.independent import headline

        console.print(headline(run.independent), soft_wrap=True)
    r = run.chosen.result
    console.print(
        f"{len(run.used)}/{len(run.dataset.shots)} shots used "
        f"({len(run.identification_ids)} identification, {len(run.verification_ids)} verification, "
        f"{len(run.excluded)} excluded); {len(run.identifiability.kept)} parameters identified; "
        f"solver: {r.message} {iterations_text(r.n_iter)}; "
        f"{run.timings_s.get('total', 0) if elapsed_s is None else elapsed_s:.2f} s",
        soft_wrap=True,
    )
    for f in (files or {}).values():
        console.print(f"wrote {f}")
