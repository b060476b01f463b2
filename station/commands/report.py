"""``station report``: write report.md and report.html again, from an existing calibration."""

from __future__ import annotations

import contextlib
from pathlib import Path

import typer

HELP = """Write report.md and report.html again from an existing calibration.

TARGET is either an output folder of `station calibrate` (it holds calibration.json) or a dataset
folder. For an output folder the reports are rebuilt from calibration.json and the dataset it
names, without identifying again: the shots' images are detected again for the residuals and
figures, after checking the dataset is unchanged (its sha256). corrected.urdf, calibration.json
and the exports are left as they are. For a dataset folder, its DATASET/calibration is used when
it holds a calibration; otherwise the dataset is calibrated with the defaults of `station
calibrate` and every output is written there (or into --out).

The reports go to --out (default: the output folder itself).

\b
Examples:
  station report runs/2026-12-14/calibration
  station report runs/2026-12-14         # its calibration/ (or calibrates it)
  station report OUT --out /tmp/report   # the reports elsewhere
  station report OUT --report html       # report.html only
  station report OUT --dataset /data/ds  # a dataset that was moved
"""


def register(app: typer.Typer) -> None:
    from station.exitcodes import EXIT_CODES_HELP

    @app.command("report", help=HELP, epilog=EXIT_CODES_HELP,
                 short_help="Write report.md and report.html again from an existing calibration (or make one).")
    def report(
        target: Path = typer.Argument(..., metavar="TARGET", help="An output folder (calibration.json) or a dataset folder."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Where the reports go (default: the output folder)."),
        dataset: Path | None = typer.Option(None, "--dataset", help="The dataset, when it is no longer where calibration.json says."),
        report_kind: str = typer.Option("all", "--report", help="md (report.md) | html (report.html) | all (both, and errors.png)."),
    ) -> None:
        import logging
        import time

        from station.commands.calibrate import check_output_folder, print_summary, stage_progress
        from station.errors import StationError
        from station.log import open_log
        from station.plotting import Plotter
        from station.report import REPORTS, write_outputs

        if report_kind not in REPORTS:
            raise StationError(f"--report must be one of {', '.join(REPORTS)}, got {report_kind!r}")
        if not target.exists():
            raise StationError(f"{target}: no such folder")
        if not target.is_dir():
            raise StationError(f"{target}: not a folder (give an output folder or a dataset folder)")
        if dataset is not None and not (dataset / "dataset.json").is_file():
            raise StationError(f"--dataset {dataset}: not a dataset folder (no dataset.json)")
        t0 = time.perf_counter()
        calibrate_first = False
        if (target / "calibration.json").is_file():
            out_dir = target
        elif (target / "dataset.json").is_file():
            out_dir = target / "calibration"
            calibrate_first = not (out_dir / "calibration.json").is_file()
            if dataset is None:
                dataset = target
        else:
            raise StationError(f"{target}: neither an output folder (no calibration.json) nor a dataset folder "
                               "(no dataset.json)")
        dest = out if out is not None else out_dir
        check_output_folder(dest)
        if dataset is None:  # the dataset calibration.json names: the log goes there, as calibrate's does
            from station.reload import dataset_folder_of, read_calibration_json

            dataset = dataset_folder_of(out_dir, read_calibration_json(out_dir))
        open_log(dataset)
        log = logging.getLogger("station.report")
        with Plotter() if report_kind in ("html", "all") else contextlib.nullcontext() as plotter:
            with stage_progress() as progress:
                if calibrate_first:
                    from station.calibrate import CalibrateOptions, calibrate_dataset

                    assert dataset is not None
                    typer.echo(f"no calibration in {out_dir} yet: calibrating {dataset} into {dest} "
                               "(station calibrate's defaults)")
                    run = calibrate_dataset(dataset, CalibrateOptions(), progress)
                else:
                    from station.reload import rebuild_run

                    run = rebuild_run(out_dir, dataset, progress)
            # a new calibration writes every output (into --out when given); a rebuilt one the reports alone
            files = write_outputs(run, dest, report_kind, plotter, models=calibrate_first)
        if calibrate_first:
            print_summary(run, files=files, elapsed_s=time.perf_counter() - t0)
        else:
            for f in files.values():
                typer.echo(f"wrote {f}")
        log.info("report of %s into %s", out_dir, dest)
