"""observe_images: a dataset's images observed serially or in worker threads, same results in
the same order, unreadable files named in their rejection, progress reported, the BLAS and OpenCV
thread settings restored."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import threadpoolctl

import station.observe as so
from calib.camera import CameraModel
from calib.observations import Observation, Rejection, single_thread_blas
from mocks.render import look_at_board, render_board

ROOT = Path(__file__).resolve().parents[2]


def threadpool_info_blas() -> list[int]:
    return [d["num_threads"] for d in threadpoolctl.threadpool_info() if d["user_api"] == "blas"]


def test_single_thread_blas_nests_and_restores():
    before = threadpool_info_blas()
    with single_thread_blas():
        with single_thread_blas():
            assert threadpool_info_blas() == [1] * len(before)
        assert threadpool_info_blas() == [1] * len(before)  # the outer one still holds
    assert threadpool_info_blas() == before


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    c = CameraModel.ideal(1920, 1080, 60.0)
    return CameraModel(c.width, c.height, c.K, np.array([-0.1, 0.05, 0.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, camera, board):
    """Five shots: three views, one blank image, one corrupt file; plus a missing path."""
    d = tmp_path_factory.mktemp("shots")
    rng = np.random.default_rng(0)
    w, h = board.size_m
    items = []
    for i, (tilt, az) in enumerate([(10, 0), (25, 120), (30, 240)]):
        T = look_at_board(board, (0.5 * w, 0.5 * h), 0.25, np.deg2rad(tilt), np.deg2rad(az), 0.1 * i)
        p = d / f"shot_{i}.png"
        cv2.imwrite(str(p), render_board(camera, board, T, rng=rng))
        items.append((i, p))
    cv2.imwrite(str(d / "blank.png"), np.full((camera.height, camera.width), 90, np.uint8))
    items.append((3, d / "blank.png"))
    (d / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    items.append((4, d / "corrupt.png"))
    items.append((5, d / "missing.png"))
    return items


def _check(results, items):
    assert [r.shot_id for r in results] == [sid for sid, _ in items]
    assert all(isinstance(r, Observation) for r in results[:3])
    assert results[3] == Rejection(3, "only 0 ChArUco corners detected (need 8)")
    assert isinstance(results[4], Rejection) and str(items[4][1]) in results[4].reason
    assert "not a readable image" in results[4].reason
    assert isinstance(results[5], Rejection) and str(items[5][1]) in results[5].reason
    assert "file not found" in results[5].reason


def test_serial_and_parallel_agree_in_order(dataset, camera, board):
    calls = []
    serial = so.observe_images(dataset, camera, board, workers=1, progress=lambda d, t: calls.append((d, t)))
    _check(serial, dataset)
    assert calls == [(i + 1, len(dataset)) for i in range(len(dataset))]
    calls.clear()
    blas_before = threadpool_info_blas()
    cv_before = cv2.getNumThreads()
    parallel = so.observe_images(dataset, camera, board, workers=2, progress=lambda d, t: calls.append((d, t)))
    assert threadpool_info_blas() == blas_before and cv2.getNumThreads() == cv_before  # restored
    _check(parallel, dataset)
    assert sorted(calls) == [(i + 1, len(dataset)) for i in range(len(dataset))]
    for a, b in zip(serial[:3], parallel[:3], strict=True):
        assert np.array_equal(a.corner_ids, b.corner_ids)
        assert np.allclose(a.T_board_camera, b.T_board_camera, atol=1e-12)
        assert np.allclose(a.corners_px, b.corners_px, atol=1e-9)


def test_min_corners_and_empty_input(dataset, camera, board):
    res = so.observe_images(dataset[:1], camera, board, min_corners=500)
    assert res[0].reason.startswith("only ") and res[0].reason.endswith("(need 500)")
    assert so.observe_images([], camera, board) == []
