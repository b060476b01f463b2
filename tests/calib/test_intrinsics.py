"""calib.intrinsics: intrinsics from rendered ChArUco images against the renderer's true camera,
their stated uncertainty, and the refusals of poor image sets."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.intrinsics import calibrate_intrinsics, camera_block_toml
from mocks.render import look_at_board, render_board
from mocks.world import default_board, default_camera


def small_camera() -> CameraModel:
    """The world's camera at half resolution (renders 4x faster; same field of view and distortion)."""
    c = default_camera()
    K = c.K.copy()
    K[:2] *= 0.5
    K[:2, 2] += 0.25  # pixel centres at integers: (c + 0.5) / 2 - 0.5
    K[:2, 2] -= 0.5
    return CameraModel(960, 540, K, c.dist)


@cache
def rendered_set(n: int = 12, seed: int = 0, tilt_deg: float = 40.0, standoff=(0.22, 0.35)):
    """n renders of the default board from varied poses: (camera, [(name, image)])."""
    cam, board = small_camera(), default_board()
    rng = np.random.default_rng(seed)
    w, h = board.size_m
    out = []
    for k in range(n):
        T = look_at_board(board, (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(*standoff),
                          np.deg2rad(rng.uniform(0.0, tilt_deg)), rng.uniform(0, 2 * np.pi), rng.uniform(-np.pi, np.pi))
        out.append((f"img{k:02d}.png", render_board(cam, board, T, blur_sigma_px=0.6, noise_std=2.0, rng=rng)))
    return cam, tuple(out)


def test_recovers_the_true_intrinsics_within_the_stated_uncertainty():
    cam, ims = rendered_set()
    r = calibrate_intrinsics(list(ims), default_board())
    assert r.problems == () and r.n_used >= 10
    est = [r.camera.K[0, 0], r.camera.K[1, 1], r.camera.K[0, 2], r.camera.K[1, 2]]
    true = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]]
    for n, e, t in zip(("fx", "fy", "cx", "cy"), est, true, strict=True):
        assert abs(e - t) < 4 * r.std[n] + 0.01, (n, e, t, r.std[n])
        assert r.std[n] < 0.1  # px
    for j, n in enumerate(("k1", "k2", "p1", "p2", "k3")):
        assert abs(r.camera.dist[j] - cam.dist[j]) < 4 * r.std[n] + 1e-4, (n, r.camera.dist[j], cam.dist[j], r.std[n])
    assert r.rms_px < 0.02 and r.coverage >= 0.7
    assert all(i.rms_px > 0 if i.used else "corners" in i.note for i in r.images)
    d = r.to_dict()
    assert set(d["std"]) >= {"fx", "fy", "cx", "cy", "k1"} and len(d["images"]) == len(ims)
    assert "[camera.intrinsics]" in camera_block_toml(r.camera)


def test_too_few_images_are_refused_with_what_to_add():
    _cam, ims = rendered_set()
    with pytest.raises(CalibrationError, match=r"usable images \(need 10\): add \d+ more"):
        calibrate_intrinsics(list(ims[:5]), default_board())


def test_fronto_parallel_views_are_refused_for_tilted_ones():
    _cam, ims = rendered_set(n=10, seed=1, tilt_deg=4.0)
    r = calibrate_intrinsics(list(ims), default_board(), strict=False)
    assert any("tilted" in p for p in r.problems)


def test_a_blurred_image_is_left_out_and_named():
    cam, ims = rendered_set()
    board = default_board()
    T = look_at_board(board, (0.1, 0.08), 0.28, np.deg2rad(25), 1.0, 0.3)
    blurred = render_board(cam, board, T, blur_sigma_px=4.0, noise_std=2.0, rng=np.random.default_rng(5))
    r = calibrate_intrinsics(list(ims) + [("blurred.png", blurred)], board, strict=False)
    rep = {i.name: i for i in r.images}
    if rep["blurred.png"].n_corners >= 12:  # detected at all: then it must be flagged
        assert not rep["blurred.png"].used and "blurred" in rep["blurred.png"].note
        assert any("blurred.png" in p for p in r.problems)
