"""``station intrinsics``: camera intrinsics from ChArUco images, with their uncertainties."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from station.exitcodes import EXIT_CODES_HELP

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

HELP = """Calibrate the camera's intrinsics (fx, fy, cx, cy and the distortion k1 k2 p1 p2 k3) from
images of the ChArUco board taken at varied poses (OpenCV, two passes: the corner refinement
of the second pass works in undistorted coordinates). Prints the per-parameter uncertainty, the
per-image reprojection error and how much of the image the corners cover.

Writes the [camera.intrinsics] block of a station config to --out (a new file; paste it into the
config), or prints it when --out is not given, and the uncertainties, per-image errors and
coverage as JSON beside it (--json, default OUT with the suffix .uncertainty.json). IMAGES is a
folder of images, image files, or a dataset folder (read only: a dataset is never rewritten and
nothing may be written inside it).

A poor set (too few images, corners not reaching the image borders, no tilted views, blurred
images, an uncertain focal length) is refused with what to add or retake (exit code 2).

\b
Examples:
  station intrinsics -i shots/ -b fixtures/boards/charuco_a4.json -o cam.toml
  station intrinsics --images runs/2024-04-04 --config station.toml
  station intrinsics -i a.png -i b.png -b board.json --json intr.json

""" + EXIT_CODES_HELP


def register(app: typer.Typer) -> None:
    @app.command("intrinsics", help=HELP, short_help="Camera intrinsics from ChArUco images: a [camera.intrinsics] block and its uncertainties.")
    def intrinsics_cmd(
        images: list[Path] = typer.Option(..., "--images", "-i", help="Image folder, image file or dataset folder (repeatable)."),
        board: Path | None = typer.Option(None, "--board", "-b", help="Board file (JSON), e.g. fixtures/boards/charuco_a4.json."),
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config whose [board] is used."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Write the [camera.intrinsics] block to this new file."),
        json_out: Path | None = typer.Option(None, "--json", help="Uncertainty/coverage JSON (default: beside --out)."),
        force: bool = typer.Option(False, "--force", help="Overwrite existing output files."),
    ) -> None:
        run_intrinsics(images, board=board, config=config, out=out, json_out=json_out, force=force)


def _dataset_root(p: Path) -> Path | None:
    """The dataset folder p is in (a folder holding dataset.json), or None."""
    p = p.resolve()
    for d in [p] + list(p.parents):
        if (d / "dataset.json").is_file():
            return d
    return None


def collect_images(paths: list[Path]) -> list[Path]:
    """Image files from folders, files and dataset folders (a dataset: its shots' images)."""
    from station.errors import StationError

    files: list[Path] = []
    for p in paths:
        if p.is_dir() and (p / "dataset.json").is_file():
            from station.dataset import load_dataset

            ds = load_dataset(p, check_images=False)
            files += [ds.image_path(s) for s in ds.shots if s.image is not None]
        elif p.is_dir():
            files += sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            files.append(p)
        else:
            raise StationError(f"{p}: no such file or folder")
    if not files:
        raise StationError(f"no images in {', '.join(str(p) for p in paths)} (looked for {', '.join(IMAGE_SUFFIXES)})")
    return files


def run_intrinsics(images: list[Path], *, board: Path | None, config: Path | None, out: Path | None,
                   json_out: Path | None, force: bool) -> None:
    import cv2
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from calib.intrinsics import NAMES, calibrate_intrinsics, camera_block_toml
    from station.errors import StationError

    if config is not None and board is None:
        from station.config import load_config

        spec = load_config(config).board.spec
    elif board is not None and config is None:
        from station.config import _board_file

        spec = _board_file(board, "--board")
    else:
        raise StationError("give exactly one of --board FILE or --config FILE (for the board)")
    if out is not None and json_out is None:
        json_out = out.with_suffix(".uncertainty.json")
    for target in (out, json_out):
        if target is None:
            continue
        root = _dataset_root(target.parent if not target.exists() else target)
        if root is not None:
            raise StationError(f"{target}: inside the dataset {root}; a dataset is never rewritten, write elsewhere")
        if target.exists() and not force:
            raise StationError(f"{target}: exists (use --force to overwrite)")
    files = collect_images(images)
    loaded = []
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise StationError(f"{f}: cannot read the image")
        loaded.append((f.name, im))
    console = Console(stderr=True)
    if console.is_terminal:
        with Progress(TextColumn("detecting"), BarColumn(), MofNCompleteColumn(), console=console, transient=True) as pb:
            task = pb.add_task("detect", total=2 * len(loaded))
            res = calibrate_intrinsics(loaded, spec, progress=lambda d, t: pb.update(task, completed=d, total=t))
    else:  # no terminal (a pipe, a log): no bar, so stderr keeps one line per error
        res = calibrate_intrinsics(loaded, spec)
    cam = res.camera
    typer.echo(f"{res.n_used} of {len(loaded)} images used, reprojection RMS {res.rms_px:.4f} px, corners cover "
               f"{res.coverage:.0%} of the image")
    typer.echo("  " + "  ".join(f"{n} {v:.6g} ± {res.std[n]:.2g}" for n, v in zip(
        NAMES, [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], *cam.dist[:5]], strict=True)))
    worst = sorted((i for i in res.images if i.used), key=lambda i: -i.rms_px)[:3]
    typer.echo("  worst images: " + ", ".join(f"{i.name} {i.rms_px:.4f} px" for i in worst))
    for i in res.images:
        if not i.used:
            typer.echo(f"  left out: {i.name}: {i.note}")
    block = camera_block_toml(cam)
    header = (f"# camera intrinsics from {res.n_used} ChArUco images (station intrinsics); RMS {res.rms_px:.4f} px;\n"
              f"# 1-sigma: " + ", ".join(f"{n} {res.std[n]:.3g}" for n in NAMES) + "\n")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(header + block)
        typer.echo(f"camera block -> {out}")
    else:
        typer.echo("\n" + header + block)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(res.to_dict(), indent=1) + "\n")
        typer.echo(f"uncertainties, per-image errors and coverage -> {json_out}")
