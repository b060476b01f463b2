"""Benchmark ChArUco observation on rendered 1920x1080 views of the default A4 board.

Measures, in one run: render time per frame, detection + refinement + PnP per image (median over
N images; target <= 60 ms), the parts of it, pose accuracy vs the rendering truth, and the
wall time of station.observe.observe_images over the same images written as PNG, serial
(workers=1) vs worker threads (one per core).

Run: .venv/bin/python tests/benchmarks/bench_detection.py [--n 20] [--no-dist]
Exit status 1 if the median observe time exceeds 60 ms or the render median exceeds 80 ms (the
lower of wall and CPU time is judged: on a loaded machine wall time includes the neighbours).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import station.observe as so  # noqa: E402
from calib import se3  # noqa: E402
from calib.board import BoardSpec  # noqa: E402
from calib.camera import CameraModel  # noqa: E402
from calib.observations import Observation, detect, estimate_pose, observe, single_thread_blas  # noqa: E402
from mocks.render import look_at_board, render_board  # noqa: E402

OBSERVE_TARGET_MS = 60.0
RENDER_TARGET_MS = 80.0


def load_board() -> BoardSpec:
    d = json.loads((ROOT / "fixtures/boards/charuco_a4.json").read_text())
    return BoardSpec(tuple(d["squares"]), d["square_m"], d["marker_m"], d["dictionary"], d.get("legacy", False))


def views(board: BoardSpec, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n T_camera_board at 0.2-0.3 m, aimed at random board points, tilted up to 35 deg."""
    w, h = board.size_m
    out = []
    for _ in range(n):
        aim = (rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h)
        out.append(
            look_at_board(
                board, aim, rng.uniform(0.2, 0.3), np.deg2rad(rng.uniform(0, 35)), rng.uniform(-np.pi, np.pi),
                rng.uniform(-0.5, 0.5),
            )
        )
    return out


def ms(x: float) -> str:
    return f"{x * 1e3:7.1f} ms"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--no-dist", action="store_true", help="distortion-free camera (default: k1=-0.1, k2=0.05)")
    args = ap.parse_args()
    load = os.getloadavg()
    board = load_board()
    ideal = CameraModel.ideal(1920, 1080, 60.0)
    dist = np.zeros(5) if args.no_dist else np.array([-0.10, 0.05, 0.0003, -0.0002, -0.01])
    camera = CameraModel(ideal.width, ideal.height, ideal.K, dist)
    rng = np.random.default_rng(7)
    Ts = views(board, args.n, rng)

    t0 = time.perf_counter()
    render_board(camera, board, Ts[0], rng=rng)
    first_render = time.perf_counter() - t0
    imgs, t_render, c_render = [], [], []
    for T in Ts:
        t0, c0 = time.perf_counter(), time.process_time()
        imgs.append(render_board(camera, board, T, rng=rng))
        t_render.append(time.perf_counter() - t0)
        c_render.append(time.process_time() - c0)

    observe(imgs[0], camera, board, "warm-up")  # builds the detector
    t_obs, c_obs, t_det, t_raw, t_pose, pos_err, rot_err, ncorn, rms = [], [], [], [], [], [], [], [], []
    blas = single_thread_blas()  # as station.observe.observe_images runs it
    blas.__enter__()
    for i, (img, T) in enumerate(zip(imgs, Ts, strict=True)):
        t0, c0 = time.perf_counter(), time.process_time()
        o = observe(img, camera, board, i)
        t_obs.append(time.perf_counter() - t0)
        c_obs.append(time.process_time() - c0)
        t0 = time.perf_counter()
        detect(img, board, camera=camera, refine=False)
        t_raw.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        d = detect(img, board, camera=camera)
        t_det.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        estimate_pose(d, camera, board)
        t_pose.append(time.perf_counter() - t0)
        if isinstance(o, Observation):
            Tt = se3.inv(T)
            pos_err.append(np.linalg.norm(o.T_board_camera[:3, 3] - Tt[:3, 3]))
            rot_err.append(se3.rotation_angle(o.T_board_camera[:3, :3] @ Tt[:3, :3].T))
            ncorn.append(o.n_corners)
            rms.append(o.rms_px)
        else:
            print(f"  shot {i} rejected: {o.reason}")
    blas.__exit__(None, None, None)

    workers = so.usable_cores()
    with tempfile.TemporaryDirectory() as tmp:
        items = []
        for i, img in enumerate(imgs):
            p = Path(tmp) / f"shot_{i:03d}.png"
            cv2.imwrite(str(p), img)
            items.append((i, p))
        t_serial, t_par = [], []
        for _ in range(3):  # alternate, so both see the same load
            t0 = time.perf_counter()
            serial = so.observe_images(items, camera, board, workers=1)
            t_serial.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            parallel = so.observe_images(items, camera, board, workers=workers)
            t_par.append(time.perf_counter() - t0)
        same = all(
            type(a) is type(b) and (not isinstance(a, Observation) or np.allclose(a.T_board_camera, b.T_board_camera))
            for a, b in zip(serial, parallel, strict=True)
        )

    med = lambda x: float(np.median(x))  # noqa: E731
    print(f"camera 1920x1080 HFOV 60 deg, dist={np.round(dist, 4).tolist()}; board {board.squares} "
          f"{board.square_m * 1e3:g} mm; {len(imgs)} views 0.2-0.3 m, tilt <= 35 deg; cores {os.cpu_count()}")
    print(f"default_workers() now: {so.default_workers()}; load average at start {load[0]:.2f} (1 min), "
          f"{load[1]:.2f} (5 min): wall times include "
          "other processes' use of the cores; CPU times are this process's own (all threads)")
    print(f"{'measure':44s} {'median':>10s} {'max':>10s}")
    rows = [
        ("render (first call, builds caches)", first_render, first_render),
        ("render per frame, wall", med(t_render), max(t_render)),
        ("render per frame, CPU", med(c_render), max(c_render)),
        ("observe = detect + refine + PnP + cov, wall", med(t_obs), max(t_obs)),
        ("observe, CPU", med(c_obs), max(c_obs)),
        ("  detect, OpenCV only (no refinement)", med(t_raw), max(t_raw)),
        ("  detect incl. line-fit refinement", med(t_det), max(t_det)),
        ("  estimate_pose (IPPE x2 + LM + cov)", med(t_pose), max(t_pose)),
    ]
    for name, a, b in rows:
        print(f"{name:44s} {ms(a):>10s} {ms(b):>10s}")
    if pos_err:
        print(f"{'pose error, camera position (um)':44s} {med(pos_err) * 1e6:10.1f} {max(pos_err) * 1e6:10.1f}")
        print(f"{'pose error, rotation (urad)':44s} {med(rot_err) * 1e6:10.1f} {max(rot_err) * 1e6:10.1f}")
        print(f"{'corners per view / reprojection RMS (px)':44s} {med(ncorn):10.0f} {med(rms):10.4f}")
    print(f"observe_images, {len(items)} PNGs (median of 3 alternating runs): serial {med(t_serial):.2f} s; "
          f"{workers} threads {med(t_par):.2f} s (x{med(t_serial) / med(t_par):.2f}); results identical: {same}")
    # On a loaded machine wall time measures the neighbours too; CPU time (this process, all
    # threads) is the cost on an idle one, so the lower of the two is judged.
    ok = (min(med(t_obs), med(c_obs)) * 1e3 <= OBSERVE_TARGET_MS
          and min(med(t_render), med(c_render)) * 1e3 <= RENDER_TARGET_MS)
    print("PASS" if ok else "FAIL", f"(targets: observe <= {OBSERVE_TARGET_MS:g} ms, render <= {RENDER_TARGET_MS:g} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
