"""station.plotting: the plot drawn by a second process, and in-process when that fails."""

from __future__ import annotations

import sys

import station.plotting as plotting
from station.plotting import Plotter

SPEC = {
    "title": "t",
    "series": [{"name": "a", "colour": "tab:blue", "ids": [0, 1, 2], "verification": [False, True, False],
                "position_um": [1.0, 2.0, 3.0], "rotation_urad": [4.0, 5.0, 6.0]}],
}
PNG = b"\x89PNG\r\n\x1a\n"


def test_the_worker_process_draws_it(tmp_path, monkeypatch):
    in_process = []
    monkeypatch.setitem(plotting.RENDERERS, "errors", lambda spec, path: in_process.append(path))
    with Plotter() as p:
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.wait()
    assert in_process == []  # this process did not draw it
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG


def test_a_failed_worker_falls_back_to_this_process(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the worker exits at once, with status 1
    with Plotter(fork=False) as p:
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.wait()
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG


def test_both_kinds_of_worker_draw_it_whatever_this_process_stdout_is(tmp_path, monkeypatch, capsys):
    """A forked worker answers on its pipe, not on the sys.stdout it inherits (here pytest's
    capture); a new-interpreter worker the same; neither leaves anything on this stdout."""
    in_process = []
    monkeypatch.setitem(plotting.RENDERERS, "errors", lambda spec, path: in_process.append(path))
    for fork in (True, False):
        with Plotter(fork=fork) as p:
            assert isinstance(p._proc, plotting._ForkedWorker) == fork
            p.plot("errors", SPEC, tmp_path / f"e{fork}.png")
            p.wait()
        assert (tmp_path / f"e{fork}.png").read_bytes()[:8] == PNG
    assert in_process == []
    assert capsys.readouterr().out == ""


def test_a_failed_forked_worker_falls_back_to_this_process(tmp_path, monkeypatch):
    def broken() -> int:
        raise ImportError("no matplotlib here")

    monkeypatch.setattr(plotting, "_worker", broken)  # the fork inherits it: exits with status 1
    with Plotter(fork=True) as p:
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.wait()
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG


def test_a_threaded_process_starts_a_new_interpreter(monkeypatch):
    """A fork copies only the calling thread; with others running the worker is not a fork."""
    import threading

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        with Plotter() as p:
            assert not isinstance(p._proc, plotting._ForkedWorker)
    finally:
        stop.set()
        t.join()


def test_an_unused_plotter_ends_its_worker():
    p = Plotter()
    proc = p._proc
    with p:
        pass
    assert proc is not None and proc.poll() is not None


HEATMAP = {"mean_px": [[0.1, None], [0.3, 0.4]], "width": 640, "height": 480, "cell_px": 320, "n_corners": 12,
           "n_shots": 2}
HISTORY = {"labels": ["a", "b"], "position_um": [3.0, 2.0], "rotation_urad": [5.0, None], "accepted": [True, False],
           "this": [False, True], "max_position_um": 10.0, "max_rotation_urad": 20.0}


def test_the_worker_draws_the_page_and_the_plot_together_in_request_order(tmp_path, monkeypatch):
    """Several requests in flight (each figure drawn in a forked child of the worker): the
    page assembled with every figure, the answers in request order, nothing drawn here."""
    in_process = []
    for kind in ("errors", "html"):
        monkeypatch.setitem(plotting.RENDERERS, kind, lambda spec, path: in_process.append(path))
    page = {"html": "<p>@@FIGURE:h@@</p><p>@@FIGURE:t@@</p>",
            "figures": {"h": {"kind": "heatmap", "data": HEATMAP, "alt": "heat <map>"},
                        "t": {"kind": "history", "data": HISTORY}}}
    with Plotter() as p:
        p.plot("html", page, tmp_path / "r.html")
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.wait()
    assert in_process == []
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG
    text = (tmp_path / "r.html").read_text()
    assert "@@FIGURE" not in text and text.count('<img src="data:image/png;base64,') == 2
    assert 'alt="heat &lt;map&gt;"' in text


def test_a_figure_the_worker_cannot_draw_is_drawn_here(tmp_path):
    """A bad figure fails in the worker's child; the parent re-renders that request in-process,
    which raises the renderer's own error (and the good request stays the worker's)."""
    import pytest

    bad = {"html": "@@FIGURE:x@@", "figures": {"x": {"kind": "heatmap", "data": {"mean_px": []}}}}
    with Plotter() as p:
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.plot("html", bad, tmp_path / "r.html")
        with pytest.raises(KeyError):
            p.wait()
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG
    assert not (tmp_path / "r.html").exists()
