"""The report's plots, cheap and off the critical path.

matplotlib costs ~0.5 s to import and the plot ~0.2 s to draw, about as much as detecting all
the images of a 20-shot dataset. ``Plotter`` starts ``python -m station.plotting`` as a second
process at the beginning of a run: it imports matplotlib on the other core while the main
process detects and identifies, then draws the plot from a plain-JSON request and writes the
file while the main process writes the others. Without a plotter (or if it fails) the same
``render_errors`` runs in-process.

A request is one JSON line on the worker's stdin: {"kind": "errors", "path": ..., "spec": ...};
the worker answers with one line on stdout, "ok" or "error: <why>", and exits.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from station.errors import StationError
from station.fileio import atomic_write_bytes


def render_errors(spec: dict[str, Any], path: Path) -> None:
    """errors.png from ``spec`` (``station.report.error_plot_spec``): per-shot position and rotation
    error (log scale) of each series, verification shots as open squares. Written atomically."""
    # The object API with the Agg canvas: no pyplot (faster to import, no display needed). Fixed
    # margins instead of tight_layout, which alone took ~0.7 s.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 1, sharex=True)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.16, hspace=0.08)
    for s in spec["series"]:
        ids, ver = s["ids"], s["verification"]
        for ax, values in ((axes[0], s["position_um"]), (axes[1], s["rotation_urad"])):
            ax.plot(ids, values, "-", color=s["colour"], alpha=0.4, lw=1)
            ident = [(i, v) for i, v, is_v in zip(ids, values, ver, strict=True) if not is_v]
            held = [(i, v) for i, v, is_v in zip(ids, values, ver, strict=True) if is_v]
            if ident:
                ax.plot(*zip(*ident, strict=True), "o", color=s["colour"], ms=4, label=f"{s['name']} (identification)")
            if held:
                ax.plot(*zip(*held, strict=True), "s", color=s["colour"], ms=6, mfc="none",
                        label=f"{s['name']} (verification)")
    axes[0].set_ylabel("position error (µm)")
    axes[1].set_ylabel("rotation error (µrad)")
    axes[1].set_xlabel("shot id")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[1].xaxis.get_major_locator().set_params(integer=True)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, ncol=4, loc="lower center", frameon=False)
    fig.suptitle(spec["title"])
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


RENDERERS = {"errors": render_errors}


class Plotter:
    """A plotting process, started at once (it imports matplotlib while the caller works).

    ``plot(kind, spec, path)`` sends one request; ``wait()`` returns when the file is written and
    raises StationError if the worker failed. One request per plotter. Use as a context manager:
    leaving it ends the worker (killed if it was never asked or did not finish)."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[str] | None = subprocess.Popen(
            [sys.executable, "-m", "station.plotting"],
            # stderr is not kept: on any failure the parent renders in-process, which says why
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        self._pending: tuple[str, dict[str, Any], Path] | None = None

    def plot(self, kind: str, spec: dict[str, Any], path: Path) -> None:
        """Ask for plot ``kind`` (a key of RENDERERS) of ``spec`` into ``path``; returns at once."""
        if kind not in RENDERERS:
            raise StationError(f"unknown plot {kind!r}")
        self._pending = (kind, spec, Path(path))
        proc = self._proc
        if proc is None or proc.stdin is None:
            return
        try:
            proc.stdin.write(json.dumps({"kind": kind, "path": str(path), "spec": spec}) + "\n")
            proc.stdin.close()
        except OSError:  # the worker is gone: wait() renders in-process
            self._stop()

    def wait(self) -> None:
        """Block until the requested plot is written: by the worker, or in this process when the
        worker could not do it (then an error of the in-process rendering propagates)."""
        if self._pending is None:
            return
        kind, spec, path = self._pending
        self._pending = None
        proc, self._proc = self._proc, None
        if proc is not None and proc.stdout is not None:
            out = proc.stdout.read()  # one line, then EOF when the worker exits
            proc.stdout.close()
            if proc.wait() == 0 and out.strip() == "ok":
                return
        RENDERERS[kind](spec, path)

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for f in (proc.stdin, proc.stdout):
            if f is not None and not f.closed:
                f.close()

    def __enter__(self) -> Plotter:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop()


def _worker() -> int:
    """The plotting process: import the plotting library first, then serve one request."""
    try:
        import matplotlib.backends.backend_agg  # noqa: F401  (the import is the point: done before the request)
        import matplotlib.figure  # noqa: F401
    except Exception as e:  # the parent renders in-process and reports the error itself
        print(f"error: {e}", flush=True)
        return 1
    line = sys.stdin.readline()
    if not line.strip():  # the parent did not need a plot after all
        return 0
    try:
        req = json.loads(line)
        RENDERERS[req["kind"]](req["spec"], Path(req["path"]))
    except Exception as e:  # one line for the parent, which retries in-process
        print(f"error: {type(e).__name__}: {e}", flush=True)
        return 1
    print("ok", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_worker())
