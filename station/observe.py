"""ChArUco detection + PnP over a dataset's images, on every core.

Worker threads (not processes): OpenCV (imread, the detectors, PnP) and the large numpy products
of the corner refinement release the GIL, so threads use the cores without a process pool's
start-up (a fork server importing numpy and OpenCV costs ~0.35 s, as much as 8 images take).
Each thread reads its images itself (cv2.imread, grey). Results keep the input order.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path

import cv2

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.observations import Observation, Rejection, observe, single_thread_blas

ShotId = int | str
Item = tuple[ShotId, "str | os.PathLike[str]"]
Result = Observation | Rejection


def usable_cores() -> int:
    """Cores this process may run on (affinity-aware)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_workers() -> int:
    """Detection threads to run: one per usable core. (Threads cost nothing to start, so unlike a
    process pool they are worth it for a handful of images and on a busy machine too.)"""
    return usable_cores()


def _read_and_observe(
    shot_id: ShotId, path: str | os.PathLike[str], camera: CameraModel, board: BoardSpec, min_corners: int
) -> Result:
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        why = "file not found" if not p.exists() else "not a readable image"
        return Rejection(shot_id, f"cannot read image {p} ({why})", bad_input=True)
    return observe(img, camera, board, shot_id, min_corners=min_corners)


@contextmanager
def _one_opencv_thread() -> Iterator[None]:
    """OpenCV's own thread pool down to one thread while our threads fill the cores (nested
    threads only oversubscribe them); restored afterwards."""
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(n)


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

    workers: threads to use (default: ``default_workers()``, one per usable core); 1 runs in the
    calling thread with OpenCV's own threads. progress(done, total) is called in the calling
    thread after each image.
    """
    items = list(items)
    total = len(items)
    n_workers = default_workers() if workers is None else max(1, int(workers))
    n_workers = min(n_workers, total) if total else 1
    if n_workers == 1:
        out: list[Result] = []
        with single_thread_blas():
            for i, (sid, path) in enumerate(items):
                out.append(_read_and_observe(sid, path, camera, board, min_corners))
                if progress is not None:
                    progress(i + 1, total)
        return out
    results: list[Result | None] = [None] * total
    # One BLAS thread (the refinement's products are small), set here in the calling thread for
    # the whole pool: the limit is process-wide.
    with single_thread_blas(), _one_opencv_thread(), ThreadPoolExecutor(n_workers, "observe") as pool:
        futures = {pool.submit(_read_and_observe, sid, path, camera, board, min_corners): i
                   for i, (sid, path) in enumerate(items)}
        for done, fut in enumerate(as_completed(futures), 1):
            results[futures[fut]] = fut.result()
            if progress is not None:
                progress(done, total)
    return [r for r in results if r is not None]  # every future set its slot
