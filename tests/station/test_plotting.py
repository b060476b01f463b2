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
    with Plotter() as p:
        p.plot("errors", SPEC, tmp_path / "e.png")
        p.wait()
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG


def test_an_unused_plotter_ends_its_worker():
    p = Plotter()
    proc = p._proc
    with p:
        pass
    assert proc is not None and proc.poll() is not None
