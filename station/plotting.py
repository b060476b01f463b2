"""The report's plots, cheap and off the critical path.

matplotlib costs ~0.5 s to import and the plot ~0.2 s to draw, about as much as detecting all
the images of a 20-shot dataset. ``Plotter`` starts a second process at the beginning of a run
(a fork of the caller where it can, else ``python -m station.plotting``): it imports matplotlib
on the other core while the main process detects and identifies, then draws the plot from a
plain-JSON request and writes the file while the main process writes the others. Without a
plotter (or if it fails) the same renderers run in-process.

Requests are JSON lines on the worker's stdin: {"kind": "errors" | "html", "path": ..., "spec":
...}; the worker answers each with one line on stdout, "ok" or "error: <why>", and exits at the end
of its input. "errors" draws errors.png; "html" draws the figures of report.html (a 3D view of
the cameras, a heat map of corner errors, per-shot residuals, parameter deltas, the station's
history) and writes the page with each figure embedded as a base64 PNG (``station.html_report``
builds the page and the figures' data).
"""

from __future__ import annotations

import gc
import io
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from station.errors import StationError
from station.fileio import atomic_write_bytes


def _figure(w_in: float, h_in: float) -> Any:
    # The object API with the Agg canvas: no pyplot (faster to import, no display needed). Fixed
    # margins instead of tight_layout, which alone took ~0.7 s. Titles are set at y=1.0 (where
    # matplotlib puts them when nothing is above the axes, as in every figure here): otherwise each
    # draw measures every y tick label (the offset text's check) to place them, ~0.1 s with 30 names.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in))
    FigureCanvasAgg(fig)
    return fig


def _log_y(ax: Any) -> None:
    """A log y axis, cheap to draw: labels as plain numbers (0.01, 10, 1000; the default's 10^n
    labels go through mathtext) and no minor ticks (each tick is several artists; together they
    were a quarter of the figures' drawing time)."""
    from matplotlib.ticker import FuncFormatter, NullLocator

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_locator(NullLocator())


def _png(fig: Any, dpi: int = 110) -> bytes:
    import matplotlib

    buf = io.BytesIO()
    # Unhinted glyphs (~10% less drawing time, no visible change at this size) and zlib level 1
    # (~10% larger files, ~40% less encoding time than the default 6).
    with matplotlib.rc_context({"text.hinting": "none"}):
        fig.savefig(buf, format="png", dpi=dpi, pil_kwargs={"compress_level": 1})
    return buf.getvalue()


def render_errors(spec: dict[str, Any], path: Path) -> None:
    """errors.png from ``spec`` (``station.report.error_plot_spec``): per-shot position and rotation
    error (log scale) of each series, verification shots as open squares. Written atomically."""
    fig = _figure(9, 5.5)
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
        _log_y(ax)
        ax.grid(True, which="major", alpha=0.3)
    axes[1].xaxis.get_major_locator().set_params(integer=True)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, ncol=4, loc="lower center", frameon=False)
    fig.suptitle(spec["title"])
    atomic_write_bytes(path, _png(fig))


# ----------------------------------------------------------------------------------------------
# report.html's figures: each takes plain-JSON data (``station.html_report`` makes it) and returns PNG bytes

IDENT_COLOUR, VER_COLOUR, SHAH_COLOUR = "#2f6db5", "#e07b00", "#8c8c8c"


def fig_residuals(d: dict[str, Any]) -> bytes:
    """Per-shot position (µm), rotation (µrad) and reprojection (px) error of the exported model,
    bars coloured by split, Shah's guess as grey ticks."""
    panels = [("position_um", "position (µm)"), ("rotation_urad", "rotation (µrad)")]
    if any(v is not None for v in d["reprojection_px"]):
        panels.append(("reprojection_px", "reprojection (px)"))
    fig = _figure(9, 1.0 + 1.7 * len(panels))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    fig.subplots_adjust(left=0.09, right=0.985, top=0.93, bottom=0.1 + 0.05 * (3 - len(panels)), hspace=0.12)
    x = list(range(len(d["ids"])))
    colours = [VER_COLOUR if v else IDENT_COLOUR for v in d["verification"]]
    from matplotlib.collections import PolyCollection

    for ax, (key, label) in zip(axes, panels, strict=True):
        vals = [float("nan") if v is None else v for v in d[key]]
        # The bars as one collection of rectangles (0.7 wide, from 0), not a patch each: ax.bar's
        # 3 x N patches were a fifth of the figure's time.
        bars = [(xi, v, c) for xi, v, c in zip(x, vals, colours, strict=True) if v == v]
        ax.add_collection(PolyCollection([[(xi - 0.35, 0.0), (xi - 0.35, v), (xi + 0.35, v), (xi + 0.35, 0.0)]
                                          for xi, v, _ in bars], facecolors=[c for *_, c in bars], edgecolors="none"))
        ax.sticky_edges.y.append(0.0)
        shah = d.get("shah_" + key)
        if shah is not None:
            ax.plot(x, [float("nan") if v is None else v for v in shah], "_", color=SHAH_COLOUR, ms=14, mew=2)
        ax.set_ylabel(label)
        _log_y(ax)
        ax.grid(True, axis="y", which="major", alpha=0.3)
    axes[-1].set_xticks(x, [str(i) for i in d["ids"]], fontsize=7)
    axes[-1].set_xlabel("shot id")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=IDENT_COLOUR, label="identification shot"), Patch(color=VER_COLOUR, label="verification shot (held out)"),
               Line2D([], [], color=SHAH_COLOUR, marker="_", ms=14, mew=2, ls="none", label="Shah HEW (nominal kinematics)")]
    fig.legend(handles=handles, loc="upper center", ncol=3, fontsize=8, frameon=False)
    return _png(fig)


def fig_parameters(d: dict[str, Any]) -> bytes:
    """Identified parameter deltas with ±2σ bars: lengths (µm) and angles (µrad) in two panels."""
    groups = [(k, lab) for k, lab in (("length", "length parameters (µm)"), ("angle", "angle parameters (µrad)"))
              if d[k]["names"]]
    n = max(len(d[k]["names"]) for k, _ in groups)
    fig = _figure(9, 0.8 + 0.2 * n)
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    fig.subplots_adjust(left=0.16, right=0.985, top=0.93, bottom=0.45 / (0.8 + 0.2 * n) + 0.03, wspace=0.55)
    for ax, (key, label) in zip(axes, groups, strict=True):
        g = d[key]
        y = list(range(len(g["names"])))[::-1]
        err = [2 * s if s is not None else 0.0 for s in g["std"]]
        colours = ["#c0392b" if f else IDENT_COLOUR for f in g["flagged"]]
        ax.errorbar(g["values"], y, xerr=err, fmt="none", ecolor="#444", elinewidth=1, capsize=2)
        ax.scatter(g["values"], y, c=colours, s=14, zorder=3)
        ax.axvline(0, color="#999", lw=0.8)
        ax.set_yticks(y, g["names"], fontsize=7)
        ax.set_ylim(-0.7, len(y) - 0.3)
        ax.set_title(label, fontsize=9, y=1.0)  # y given: see _figure
        ax.grid(True, axis="x", alpha=0.3)
        ax.tick_params(axis="x", labelsize=7)
    return _png(fig)


def fig_cameras(d: dict[str, Any]) -> bytes:
    """3D view in the board frame: the board, the robot base origin, every shot's camera with its
    optical axis, coloured by split."""
    fig = _figure(7.5, 6.2)
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(left=0.0, right=1.0, top=1.0, bottom=0.0)
    w, h = d["board_size_m"]
    ax.plot_trisurf([0, w, w, 0], [0, 0, h, h], [0, 0, 0, 0], color="#bbbbbb", alpha=0.6)
    ax.plot([0, w, w, 0, 0], [0, 0, h, h, 0], [0, 0, 0, 0, 0], color="#333", lw=1.2)
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Line3DCollection  # type: ignore[import-untyped]

    pts = [d["board_origin_m"]]
    L = d["axis_length_m"]
    # One scatter and one line collection per split, not an artist per camera (a third of the
    # figure's time went into 20 scatters' and 20 lines' set-up and 3D projection).
    for verification, col in ((False, IDENT_COLOUR), (True, VER_COLOUR)):
        group = [c for c in d["cameras"] if bool(c["verification"]) == verification]
        if not group:
            continue
        P = np.array([c["position_m"] for c in group], dtype=float)
        A = np.array([c["axis"] for c in group], dtype=float)
        ax.scatter(P[:, 0], P[:, 1], P[:, 2], color=col, s=18, depthshade=False)
        ax.add_collection3d(Line3DCollection(np.stack([P, P + L * A], axis=1), colors=col, linewidths=0.9, alpha=0.8))
    for c in d["cameras"]:
        p = c["position_m"]
        ax.text(p[0], p[1], p[2], f" {c['id']}", fontsize=6, color="#333")
        pts.append(p)
    base = d.get("base_m")
    if base is not None:
        ax.scatter([base[0]], [base[1]], [base[2]], color="#2e8b57", marker="^", s=50, depthshade=False)
        ax.text(base[0], base[1], base[2], "  robot base", fontsize=7, color="#2e8b57")
        pts.append(base)
    P = np.array(pts + [[w, h, 0.0]], dtype=float)
    lo, hi = P.min(axis=0), P.max(axis=0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("board x (m)", fontsize=8)
    ax.set_ylabel("board y (m)", fontsize=8)
    ax.set_zlabel("board z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.view_init(elev=d.get("elev", 25), azim=d.get("azim", -60))
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=IDENT_COLOUR, marker="o", ls="-", label="camera, identification shot"),
               Line2D([], [], color=VER_COLOUR, marker="o", ls="-", label="camera, verification shot"),
               Line2D([], [], color="#2e8b57", marker="^", ls="none", label="robot base origin")]
    ax.legend(handles=handles, loc="upper left", fontsize=7, frameon=False)
    return _png(fig)


def fig_heatmap(d: dict[str, Any]) -> bytes:
    """Mean corner reprojection error (px) per image cell over every used shot; empty cells blank."""
    import numpy as np

    grid = np.array([[np.nan if v is None else v for v in row] for row in d["mean_px"]], dtype=float)
    W, H = d["width"], d["height"]
    fig = _figure(9, 9 * H / W * 0.92 + 0.6)
    ax = fig.subplots()
    fig.subplots_adjust(left=0.07, right=0.9, top=0.93, bottom=0.09)
    im = ax.imshow(grid, extent=(0, W, H, 0), cmap="viridis", interpolation="nearest", vmin=0,
                   vmax=float(np.nanmax(grid)) if np.isfinite(grid).any() else 1.0)
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_facecolor("#f2f2f2")
    ax.set_xlabel("u (px)", fontsize=8)
    ax.set_ylabel("v (px)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(f"{d['n_corners']} corners of {d['n_shots']} shots, {d['cell_px']} px cells", fontsize=9, y=1.0)
    cax = fig.add_axes((0.915, 0.09, 0.02, 0.84))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("mean reprojection error (px)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    return _png(fig)


def fig_history(d: dict[str, Any]) -> bytes:
    """Held-out position (µm) and rotation (µrad) error of every model of a station folder, in
    order, accepted ones filled, with the acceptance thresholds as dashed lines."""
    fig = _figure(9, 3.4)
    axes = fig.subplots(1, 2)
    fig.subplots_adjust(left=0.08, right=0.985, top=0.9, bottom=0.3, wspace=0.25)
    x = list(range(len(d["labels"])))
    for ax, key, thr, label in ((axes[0], "position_um", d["max_position_um"], "held-out position (µm)"),
                                (axes[1], "rotation_urad", d["max_rotation_urad"], "held-out rotation (µrad)")):
        vals = [float("nan") if v is None else v for v in d[key]]
        ax.plot(x, vals, "-", color="#999", lw=1)
        for xi, v, acc, this in zip(x, vals, d["accepted"], d["this"], strict=True):
            ax.plot([xi], [v], "D" if this else "o", ms=8 if this else 6, color=IDENT_COLOUR if acc else "#c0392b",
                    mfc=(IDENT_COLOUR if acc else "white"), mew=1.5)
        ax.axhline(thr, color="#c0392b", ls="--", lw=1)
        ax.set_ylabel(label, fontsize=8)
        _log_y(ax)
        ax.set_xticks(x, d["labels"], rotation=30, ha="right", fontsize=7)
        ax.grid(True, axis="y", alpha=0.3)
        ax.tick_params(axis="y", labelsize=7)
    return _png(fig)


FIGURES = {"residuals": fig_residuals, "parameters": fig_parameters, "cameras": fig_cameras,
           "heatmap": fig_heatmap, "history": fig_history}


def render_html(spec: dict[str, Any], path: Path) -> None:
    """report.html from ``spec`` = {"html": page text, "figures": {name: {"kind", "data", "alt"}}}: each
    figure drawn and put where the page says ``@@FIGURE:name@@``, as an <img> with a base64 PNG
    data: URI (the page stays one offline file). Written atomically."""
    pngs = {name: FIGURES[fig["kind"]](fig["data"]) for name, fig in spec["figures"].items()}
    atomic_write_bytes(path, _html_page(spec, pngs).encode("utf-8"))


def _html_page(spec: dict[str, Any], pngs: dict[str, bytes]) -> str:
    """report.html's text: ``spec["html"]`` with each ``@@FIGURE:name@@`` replaced by its PNG."""
    import base64
    import html as _html

    page: str = spec["html"]
    for name, fig in spec["figures"].items():
        tag = (f'<img src="data:image/png;base64,{base64.b64encode(pngs[name]).decode("ascii")}" '
               f'alt="{_html.escape(fig.get("alt", name))}">')
        page = page.replace(f"@@FIGURE:{name}@@", tag)
    return page


def render_uncertainty(spec: dict[str, Any], path: Path) -> None:
    """uncertainty.png from ``spec`` (``station.ml_report.uncertainty_plot_spec``): the predicted
    1σ camera position error of the exported model over the workspace of the shots (camera
    positions seen from above the board, coloured by the error), the shots marked. Atomically."""
    import numpy as np

    P, pu, ns = np.asarray(spec["xy_mm"]), np.asarray(spec["position_um"]), int(spec["shots"])
    ver = np.asarray(spec["verification"], dtype=bool)
    fig = _figure(7, 5.5)
    ax = fig.subplots()
    sc = ax.scatter(P[ns:, 0], P[ns:, 1], c=pu[ns:], s=12, cmap="viridis")
    ax.scatter(P[:ns][~ver, 0], P[:ns][~ver, 1], marker="o", facecolors="none", edgecolors="k", s=40,
               label="identification shots")
    ax.scatter(P[:ns][ver, 0], P[:ns][ver, 1], marker="s", facecolors="none", edgecolors="r", s=50,
               label="verification shots")
    fig.colorbar(sc, ax=ax, label="predicted 1σ position error of the model (µm)")
    ax.set_xlabel("camera x in the board frame (mm)")
    ax.set_ylabel("camera y in the board frame (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    ax.set_title("Predicted model error over the workspace of the shots (at the true joint values)", fontsize=10, y=1.0)
    # Fixed margins, what tight_layout gave for millimetre tick labels of up to four characters:
    # tight_layout measured every tick label for it and was ~40% of the figure's time.
    fig.subplots_adjust(left=0.105, right=0.978, top=0.937, bottom=0.106)
    atomic_write_bytes(path, _png(fig, dpi=100))


# File renderers: one request writes one file (the worker runs them as one task each).
FILE_RENDERERS = {"errors": render_errors, "uncertainty": render_uncertainty}
RENDERERS = {**FILE_RENDERERS, "html": render_html}


class Plotter:
    """A plotting process, started at once (it imports matplotlib while the caller works).

    ``plot(kind, spec, path)`` sends a request (several may be sent); ``wait()`` returns when every
    requested file is written, and re-renders in this process whatever the worker could not do
    (an error of that rendering propagates). Use as a context manager: leaving it ends the worker
    (killed if it was never asked or did not finish)."""

    def __init__(self, fork: bool | None = None) -> None:
        """fork: the worker is a fork of this process (True), a new ``python -m station.plotting``
        (False), or (None) a fork where the system can and this process runs one thread only."""
        if fork is None:
            fork = hasattr(os, "fork") and threading.active_count() == 1
        self._proc: subprocess.Popen[str] | _ForkedWorker | None = _ForkedWorker() if fork else subprocess.Popen(
            [sys.executable, "-m", "station.plotting"],
            # stderr is not kept: on any failure the parent renders in-process, which says why
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        self._pending: list[tuple[str, dict[str, Any], Path]] = []

    def plot(self, kind: str, spec: dict[str, Any], path: Path) -> None:
        """Ask for plot ``kind`` (a key of RENDERERS) of ``spec`` into ``path``; returns at once."""
        if kind not in RENDERERS:
            raise StationError(f"unknown plot {kind!r}")
        self._pending.append((kind, spec, Path(path)))
        proc = self._proc
        if proc is None or proc.stdin is None:
            return
        try:
            proc.stdin.write(json.dumps({"kind": kind, "path": str(path), "spec": spec}) + "\n")
            proc.stdin.flush()
        except OSError:  # the worker is gone: wait() renders in-process
            self._stop()

    def wait(self) -> None:
        """Block until every requested plot is written: by the worker, or in this process for
        those the worker could not do."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        answers: list[str] = []
        proc, self._proc = self._proc, None
        if proc is not None and proc.stdin is not None and proc.stdout is not None:
            try:
                proc.stdin.close()  # end of requests: the worker exits after the last one
            except OSError:
                pass
            answers = proc.stdout.read().splitlines()  # one line per request, then EOF
            proc.stdout.close()
            proc.wait()
        for k, (kind, spec, path) in enumerate(pending):
            if k < len(answers) and answers[k].strip() == "ok":
                continue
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
                try:
                    f.close()
                except OSError:
                    pass

    def __enter__(self) -> Plotter:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop()


class _ForkedWorker:
    """The plotting worker as a fork of this process, with the interface of the subprocess.Popen
    it replaces (stdin, stdout as text pipes; poll, kill, wait). A fork skips the new
    interpreter's start and its numpy import (~0.17 s CPU, a sixth of the detection's): the
    child has them already and imports matplotlib only. Only a single-threaded process may fork
    (``Plotter`` checks): no lock can be held by a thread that the child would not have."""

    def __init__(self) -> None:
        req_r, req_w = os.pipe()
        ans_r, ans_w = os.pipe()
        for f in (sys.stdout, sys.stderr):  # nothing buffered here is written twice
            try:
                f.flush()
            except (OSError, ValueError, AttributeError):
                pass
        pid = os.fork()
        if pid == 0:  # the child: never returns
            code = 1
            try:
                os.close(req_w)
                os.close(ans_r)
                devnull = os.open(os.devnull, os.O_RDWR)
                os.dup2(req_r, 0)
                os.dup2(ans_w, 1)
                os.dup2(devnull, 2)  # as the subprocess's stderr: the parent says what failed
                for fd in (req_r, ans_w, devnull):
                    os.close(fd)
                # The answers go to fd 1 whatever sys.stdout was here (a test's capture, say);
                # the old objects are kept referenced, never flushed or closed into the pipe.
                _inherited.extend((sys.stdin, sys.stdout, sys.stderr))
                sys.stdout = open(1, "w", buffering=1, closefd=False)  # lives until _exit
                sys.stderr = open(2, "w", buffering=1, closefd=False)
                code = _worker()
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(req_r)
        os.close(ans_w)
        self.pid = pid
        self.returncode: int | None = None
        self.stdin: io.TextIOWrapper | None = open(req_w, "w")  # closed by Plotter
        self.stdout: io.TextIOWrapper | None = open(ans_r)

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def wait(self) -> int:
        if self.returncode is None:
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode


_inherited: list[Any] = []  # a forked worker's inherited standard streams (see _ForkedWorker)


def _worker_count() -> int:
    """Rendering processes to run at once: one per usable core (affinity-aware)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _run_task(task: tuple[str, Any, Any]) -> bytes:
    """One unit of a request: (a FILE_RENDERERS kind, spec, path) writes that file (returns b""); ("figure",
    kind, data) returns one report.html figure's PNG."""
    what, a, b = task
    if what in FILE_RENDERERS:
        FILE_RENDERERS[what](a, Path(b))
        return b""
    return FIGURES[a](b)


class _Request:
    """A request being served: its tasks' results as they come, or the first error."""

    def __init__(self, line: str) -> None:
        self.error: str | None = None
        self.results: dict[str, bytes] = {}
        self.tasks: dict[str, tuple[str, Any, Any]] = {}
        try:
            req = json.loads(line)
            self.kind, self.path, self.spec = req["kind"], Path(req["path"]), req["spec"]
            if self.kind in FILE_RENDERERS:
                self.tasks[self.kind] = (self.kind, self.spec, str(self.path))
            elif self.kind == "html":
                self.tasks = {name: ("figure", f["kind"], f["data"]) for name, f in self.spec["figures"].items()}
            else:
                raise StationError(f"unknown plot {self.kind!r}")
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
        self.left = set(self.tasks)

    def done(self, name: str, ok: bool, payload: bytes) -> None:
        self.left.discard(name)
        if ok:
            self.results[name] = payload
        elif self.error is None:
            self.error = payload.decode("utf-8", "replace")

    def finish(self) -> str:
        """Write what only the whole request can (the page); the answer line."""
        if self.error is None and self.kind == "html":
            try:
                atomic_write_bytes(self.path, _html_page(self.spec, self.results).encode("utf-8"))
            except Exception as e:
                self.error = f"{type(e).__name__}: {e}"
        return "ok" if self.error is None else f"error: {self.error}"


def _fork_task(task: tuple[str, Any, Any]) -> tuple[int, int]:
    """Run ``task`` in a forked child (matplotlib is imported already: the fork copies it for
    free); returns (pid, read end of the pipe carrying b"ok" + PNG or b"er" + the error)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        status = 0
        try:
            # No garbage collection in a child that lives for one figure: its collections would
            # walk (and so copy, page by page) the heap it shares with the worker, for nothing.
            gc.disable()
            os.close(r)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)  # the parent's answers stay the worker's own; its EOF is not held up
            try:
                payload = b"ok" + _run_task(task)
            except Exception as e:
                payload = b"er" + f"{type(e).__name__}: {e}".encode()
            view = memoryview(payload)
            while view:
                view = view[os.write(w, view):]
        except BaseException:
            status = 1
        finally:
            os._exit(status)
    os.close(w)
    return pid, r


def _serve(workers: int) -> int:
    """Serve the requests on stdin: every figure of every request rendered in its own forked
    child, up to ``workers`` at once (so the figures of report.html and errors.png are drawn on
    every core), each request answered in order once its figures are done."""
    import selectors
    from collections import deque

    sel = selectors.DefaultSelector()
    sel.register(0, selectors.EVENT_READ, None)
    requests: list[_Request] = []
    queue: deque[tuple[_Request, str]] = deque()
    running: dict[int, tuple[int, _Request, str, bytearray]] = {}  # fd -> (pid, request, task, data)
    buf, eof, answered, status = b"", False, 0, 0
    while not eof or queue or running:
        while queue and len(running) < workers:
            req, name = queue.popleft()
            pid, fd = _fork_task(req.tasks[name])
            running[fd] = (pid, req, name, bytearray())
            sel.register(fd, selectors.EVENT_READ, fd)
        for key, _ in sel.select():
            if key.data is None:  # stdin: requests, one JSON line each
                chunk = os.read(0, 1 << 16)
                if not chunk:
                    eof = True
                    sel.unregister(0)
                    chunk = b"\n"
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line.strip():
                        req = _Request(line.decode("utf-8", "replace"))
                        requests.append(req)
                        queue.extend((req, name) for name in req.tasks if req.error is None)
                continue
            fd = key.data
            data = os.read(fd, 1 << 16)
            if data:
                running[fd][3].extend(data)
                continue
            sel.unregister(fd)
            os.close(fd)
            pid, req, name, payload = running.pop(fd)
            _, code = os.waitpid(pid, 0)
            if code == 0 and payload[:2] in (b"ok", b"er"):
                req.done(name, payload[:2] == b"ok", bytes(payload[2:]))
            else:
                req.done(name, False, f"the process drawing {name} ended with wait status {code}".encode())
        while answered < len(requests) and (requests[answered].error is not None or not requests[answered].left):
            answer = requests[answered].finish()
            status = status or int(answer != "ok")
            print(answer, flush=True)
            answered += 1
    return status


def _warm_up() -> None:
    """Draw a throw-away figure with the report's elements (text, a log axis, markers, a PNG),
    while the caller is still detecting: the font cache, the mathtext parser of log-axis labels
    and the PNG encoder are then loaded once, here, and every forked child inherits them instead
    of loading them again for each figure (~0.15 s of CPU in all)."""
    try:
        fig = _figure(2, 1.5)
        ax = fig.subplots()
        ax.plot([1, 2], [1.0, 100.0], "o-", label="µm")
        _log_y(ax)
        ax.set_xlabel("shot id")
        fig.legend(fontsize=7)
        _png(fig, dpi=30)
    except Exception:  # the real requests will say what is wrong
        pass


def _worker() -> int:
    """The plotting process: import the plotting library first, then serve the requests, one
    answer line each, until the end of the input; in forked children on every core where the
    system can fork, else one after the other here."""
    try:
        import matplotlib.backends.backend_agg
        import matplotlib.figure  # noqa: F401
    except Exception as e:  # the parent renders in-process and reports the error itself
        print(f"error: {e}", flush=True)
        return 1
    if hasattr(os, "fork"):
        _warm_up()
        gc.freeze()  # what is imported and warmed up stays out of every collection (children's too)
        return _serve(_worker_count())
    status = 0
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            RENDERERS[req["kind"]](req["spec"], Path(req["path"]))
        except Exception as e:  # one line for the parent, which retries in-process
            print(f"error: {type(e).__name__}: {e}", flush=True)
            status = 1
            continue
        print("ok", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(_worker())
