"""ChArUco detection + PnP over a dataset's images, in parallel over the machine's cores.

Each worker process reads its images itself (cv2.imread, grey) so only paths and small results
cross process boundaries, and runs ``calib.observations.observe``. Results keep the input order.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.observations import Observation, Rejection, observe

# Below this many images the pool's start-up costs more than it saves. Measured on the 2-core box
# (tests/benchmarks/bench_detection.py, load ~1): serially ~44 ms per 1080p PNG (read + observe,
# OpenCV using both cores where it can); 2 workers: 20 images x0.94 for the first pool of a
# process (fork server importing numpy + OpenCV, ~0.35 s) and x1.26 for later ones (~0.1 s
# fixed); 60 images x1.31 / x1.42.
SERIAL_BELOW = 24

ShotId = int | str
Item = tuple[ShotId, "str | os.PathLike[str]"]
Result = Observation | Rejection


@dataclass(frozen=True)
class _WorkerState:
    camera: CameraModel
    board: BoardSpec
    min_corners: int


# Per-worker state, set once by the pool initializer.
_worker: _WorkerState | None = None


def usable_cores() -> int:
    """Cores this process may run on (affinity-aware)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_workers() -> int:
    """Workers worth starting: the usable cores not already busy with other processes.

    Uses the 1-minute load average (which counts this process, hence the + 1): on a machine
    whose cores are all taken a pool only adds its start-up and contention (measured: 20 images
    took 1.3 s with 2 workers vs 1.0 s serially at load 5 on 2 cores)."""
    cores = usable_cores()
    try:
        busy = os.getloadavg()[0]
    except (AttributeError, OSError):
        return cores
    return max(1, min(cores, int(cores - busy + 1 + 0.5)))


def _read_and_observe(
    shot_id: ShotId, path: "str | os.PathLike[str]", camera: CameraModel, board: BoardSpec, min_corners: int
) -> Result:
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        why = "file not found" if not p.exists() else "not a readable image"
        return Rejection(shot_id, f"cannot read image {p} ({why})", bad_input=True)
    return observe(img, camera, board, shot_id, min_corners=min_corners)


def _init_worker(camera: CameraModel, board: BoardSpec, min_corners: int) -> None:
    # One OpenCV thread per worker: the pool already fills the cores, nested threads only
    # oversubscribe them (measurably slower on 2 cores).
    cv2.setNumThreads(1)
    global _worker
    _worker = _WorkerState(camera, board, min_corners)


def _work(index: int, shot_id: ShotId, path: str) -> tuple[int, Result]:
    w = _worker
    assert w is not None, "worker initializer did not run"
    return index, _read_and_observe(shot_id, path, w.camera, w.board, w.min_corners)


def _context() -> mp.context.BaseContext:
    # forkserver/spawn start workers from a clean interpreter: safe whatever threads the caller
    # runs (a plain fork of a threaded process can deadlock in the child). The fork server
    # imports numpy, OpenCV and this module once and forks every later worker from there, so
    # only the first pool of a process pays the imports.
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        return ctx
    return mp.get_context("spawn")


def observe_images(
    items: Sequence[Item],
    camera: CameraModel,
    board: BoardSpec,
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    min_corners: int = 8,
) -> list[Result]:
    """Observe every (shot_id, image_path) in ``items``; one Observation or Rejection per item,
    in the same order. An unreadable image gives a Rejection naming the file.

    workers: processes to use (default: ``default_workers()``, the usable cores not busy with
    other processes); 1, or fewer than SERIAL_BELOW images, runs in this process, with OpenCV's
    own threads. progress(done, total) is called in this process after each image.
    """
    items = list(items)
    total = len(items)
    n_workers = default_workers() if workers is None else max(1, int(workers))
    n_workers = min(n_workers, total) if total else 1
    if n_workers == 1 or total < SERIAL_BELOW:
        out: list[Result] = []
        for i, (sid, path) in enumerate(items):
            out.append(_read_and_observe(sid, path, camera, board, min_corners))
            if progress is not None:
                progress(i + 1, total)
        return out
    results: list[Result | None] = [None] * total
    with ProcessPoolExecutor(
        max_workers=n_workers,
        mp_context=_context(),
        initializer=_init_worker,
        initargs=(camera, board, min_corners),
    ) as pool:
        futures = [pool.submit(_work, i, sid, str(path)) for i, (sid, path) in enumerate(items)]
        done = 0
        for fut in as_completed(futures):
            i, res = fut.result()
            results[i] = res
            done += 1
            if progress is not None:
                progress(done, total)
    return [r for r in results if r is not None]  # every future set its slot
