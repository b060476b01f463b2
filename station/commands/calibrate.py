"""``station calibrate``: identify the combined model from a dataset and export it."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Optional

import typer

HELP = """Calibrate a dataset and export the corrected model (corrected.urdf, calibration.json, report.md).

Detects the ChArUco board in every shot (in parallel), identifies ONE combined model (board->base,
the robot's geometric errors, flange->camera) starting from Shah's hand-eye-world guess, verifies it
on held-out shots and writes OUT/corrected.urdf, OUT/calibration.json and OUT/report.md.

\b
Examples:
  station calibrate runs/2026-12-14 --out runs/2026-12-14/calib
  station calibrate DATASET --out OUT --preconditioning spherical
  station calibrate DATASET --out OUT -p weighted --encoder-sigma-rad 1e-5
  station calibrate DATASET --out OUT --verify-fraction 0.3 --seed 7
  station calibrate DATASET --out OUT --verify-ids 3,8,12
"""


def register(app: typer.Typer) -> None:
    @app.command("calibrate", help=HELP)
    def calibrate(
        dataset: Path = typer.Argument(..., help="Dataset folder (station.dataset/1)."),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (created)."),
        preconditioning: str = typer.Option(
            "auto", "--preconditioning", "-p",
            help="auto | standard | spherical | weighted (by the PnP pose covariances and the estimated encoder noise); "
            "auto = weighted for image shots, standard for measured poses. The others are reported beside it.",
        ),
        verify_fraction: float = typer.Option(0.25, "--verify-fraction", help="Share of shots held out for verification."),
        verify_ids: Optional[str] = typer.Option(None, "--verify-ids", help="Comma-separated shot ids to hold out instead."),
        seed: int = typer.Option(0, "--seed", help="Seed of the identification/verification split."),
        lever_m: Optional[float] = typer.Option(None, "--lever-m", help="L of the rotation term, m (default 0.8)."),
        workers: Optional[int] = typer.Option(None, "--workers", help="Detection processes (default: one per core)."),
        compare: bool = typer.Option(True, "--compare/--no-compare", help="Also run the other preconditionings."),
        encoder_sigma_rad: Optional[float] = typer.Option(
            None, "--encoder-sigma-rad", help="Weighted mode: the robot's joint-reading noise (rad, 1 sigma) added to each shot's covariance (default: estimated from the residuals)."
        ),
    ) -> None:
        import time

        from station.calibrate import CalibrateOptions, calibrate_dataset
        from station.errors import StationError
        from station.report import preload_plotting, write_outputs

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
        )
        t0 = time.perf_counter()
        preload_plotting()  # the plot's imports overlap the detection
        with stage_progress() as progress:
            run = calibrate_dataset(dataset, opts, progress)
        files = write_outputs(run, out)
        print_summary(run, files=files, elapsed_s=time.perf_counter() - t0)


STAGE_LABELS = {"detect": "detecting ChArUco", "identify": "identifying"}


@contextlib.contextmanager
def stage_progress() -> Iterator[Callable[[str, int, int], None]]:
    """A transient rich progress bar on stderr, one task per pipeline stage; yields the
    ``progress(stage, done, total)`` callback that ``station.calibrate`` takes."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=Console(stderr=True), transient=True,
    ) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(STAGE_LABELS.get(stage, stage), total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield progress


def stdout_console():  # noqa: ANN201 - rich.console.Console, imported lazily
    """A rich console on stdout; in logs and pipes 150 columns wide so table rows stay on one line."""
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=150)


def print_summary(run, console=None, files=None, elapsed_s=None) -> None:  # noqa: ANN001 - lazily imported types
    """The seed-style table on stdout, then where the files are. run: CalibrationRun; files: what
    ``station.report.write_outputs`` wrote; elapsed_s: the wall time to report (default: the
    pipeline's own)."""
    from rich.table import Table

    from station.report import table_rows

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
    r = run.chosen.result
    console.print(
        f"{len(run.used)}/{len(run.dataset.shots)} shots used "
        f"({len(run.identification_ids)} identification, {len(run.verification_ids)} verification, "
        f"{len(run.excluded)} excluded); {len(run.identifiability.kept)} parameters identified; "
        f"solver: {r.message} in {r.n_iter} iterations; "
        f"{run.timings_s.get('total', 0) if elapsed_s is None else elapsed_s:.2f} s"
    )
    for f in (files or {}).values():
        console.print(f"wrote {f}")
