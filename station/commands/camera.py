"""``station camera capture``: take one still and save it (and say whether the board shows)."""

from __future__ import annotations

from pathlib import Path

import typer

CAPTURE_HELP = """Open the camera, apply the config's manual settings, take one still and write it to
FILE (PNG, or any format OpenCV writes by extension). With --config the board is looked for in
the image and the number of ChArUco corners found is printed.

\b
Examples:
  station camera capture --config station.toml --out still.png
  station camera capture --address oak:// --out still.png
  station camera capture --config fixtures/stations/sim.toml --out sim.png
  station camera capture --address simcam://ur/127.0.0.2 --out ur.png
"""

CAMERA_HELP = """Camera checks: take a still (and see whether the board shows).

\b
Examples:
  station camera capture --config station.toml --out still.png
  station camera capture --address oak://192.168.1.44 --out still.png
"""


def register(app: typer.Typer) -> None:
    from station.exitcodes import EXIT_CODES_HELP

    camera_app = typer.Typer(help=CAMERA_HELP, no_args_is_help=True, short_help="Camera checks: take a still.")

    @camera_app.command("capture", help=CAPTURE_HELP, epilog=EXIT_CODES_HELP, short_help="Take one still, save it, and report whether the board shows.")
    def capture(
        out: Path = typer.Option(..., "--out", "-o", help="Image file to write."),
        config: Path | None = typer.Option(None, "--config", "-c", help="Station config (TOML)."),
        address: str | None = typer.Option(None, "--address", "-a", help="Camera address (overrides the config's)."),
    ) -> None:
        from urllib.parse import urlsplit

        import cv2

        from drivers.registry import open_camera
        from station.config import load_config, replace_addresses
        from station.errors import StationError

        if config is None and address is None:
            raise StationError("give --config FILE or --address ADDRESS")
        cfg = None
        if config is not None:
            cfg = load_config(config)
            if address is not None:
                cfg = replace_addresses(cfg, camera=address)
            address = cfg.camera.address
        assert address is not None
        if urlsplit(address).scheme in ("sim", "simcam"):
            from station.simulated import register_sim_schemes

            register_sim_schemes()
        camera = open_camera(address)
        try:
            camera.open()
            if cfg is not None:
                s = cfg.camera.settings
                if s.exposure_us is not None or s.iso is not None or s.focus is not None:
                    camera.configure(s)
            still = camera.capture()
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                ok = cv2.imwrite(str(out), still.image)
            except cv2.error as e:
                raise StationError(f"{out}: cannot write the image: {e}") from e
            if not ok:
                raise StationError(f"{out}: cannot write the image (unknown extension or folder not writable?)")
            h, w = still.image.shape[:2]
            typer.echo(f"camera {address}: {w}x{h} still at t={still.timestamp_s:.3f} s -> {out}")
            if cfg is not None:
                from calib.observations import Observation, observe

                model = cfg.camera.intrinsics or camera.intrinsics()
                if model is None:
                    typer.echo("board check skipped: no intrinsics (give [camera.intrinsics])")
                else:
                    obs = observe(still.image, model, cfg.board.spec, out.stem)
                    if isinstance(obs, Observation):
                        d = float((obs.T_board_camera[:3, 3] ** 2).sum() ** 0.5)
                        typer.echo(f"board detected: {obs.n_corners} corners, reprojection {obs.rms_px:.3f} px, camera {d:.3f} m from the board origin")
                    else:
                        typer.echo(f"board not detected: {obs.reason}")
        finally:
            camera.close()

    app.add_typer(camera_app, name="camera")
