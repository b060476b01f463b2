"""Benchmark the simulated acquisition: wall time per view at time scale 1 (real-life motion: the
moves the plan asks for at the station's caps, settling, capture, detection, recording), for the
ordered plan (nearest neighbour + 2-opt) and the same planner without ordering.

Run: .venv/bin/python tests/benchmarks/bench_acquire.py [--views 10] [--seed 0] [--time-scale 1] [--reps 2]
(or ``make bench``). Exit status 1 if the ordered plan does not need less motion per view.
"move" and "settle" are robot time (deterministic at time scale 1: what the plan asks for);
"capture+" is this machine's compute (render, detection, PNG, fsync) and varies with its load.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mocks.sim_station import build_sim_station
from station.acquire import acquire
from station.config import parse_config
from station.dataset import load_dataset


def run(order: bool, views: int, seed: int, time_scale: float, folder: Path) -> dict[str, float]:
    with build_sim_station("sim", seed=seed, time_scale=time_scale, views=views) as st:
        cfg = parse_config(st.config, "<sim>")
        cfg = replace(cfg, plan=replace(cfg.plan, views=views, order=order))
        t0 = time.perf_counter()
        r = acquire(cfg, st.robot, st.camera, folder, clock=st.clock)
        wall = time.perf_counter() - t0  # includes connecting and planning (once per run)
    ds = load_dataset(folder)
    n = len(ds.shots)
    move = np.array([s.extra["move_s"] for s in ds.shots]) / time_scale  # clock s -> wall s
    settle = np.array([s.extra["settle_s"] for s in ds.shots]) / time_scale
    per_view = np.array([o.seconds for o in r.outcomes if o.status == "shot"])
    return {
        "shots": n,
        "tour_s": float(ds.extra["plan"]["tour_time_s"]),
        "wall_s": wall,
        "per_view_s": float(per_view.mean()),
        "move_s": float(move.mean()),
        "settle_s": float(settle.mean()),
        "other_s": float(per_view.mean() - move.mean() - settle.mean()),
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--reps", type=int, default=2, help="interleaved repetitions per plan (best is kept)")
    a = ap.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench-acquire-") as tmp:
        # Warm-up at high speed: the renderer's and detector's caches fill on first use, which
        # would otherwise bill the first plan measured.
        for order in (True, False):
            run(order, a.views, a.seed, 50.0, Path(tmp) / f"warm-{order}")
        # Interleaved repetitions, best of each: this machine's other load only ever adds time.
        for rep in range(a.reps):
            for name, order in (("ordered", True), ("unordered", False)):
                r = run(order, a.views, a.seed, a.time_scale, Path(tmp) / f"{name}-{rep}")
                if name not in rows or r["per_view_s"] < rows[name]["per_view_s"]:
                    rows[name] = r
    print(f"simulated acquisition, ur5e seed {a.seed}, {a.views} views, time scale {a.time_scale:g} "
          f"(caps 1.05 rad/s, 1.4 rad/s^2; wall seconds, best of {a.reps})")
    print(f"{'plan':10s} {'shots':>5s} {'tour@vmax':>9s} {'total':>7s} {'per view':>8s} {'move':>6s} "
          f"{'settle':>6s} {'capture+':>8s}")
    for name, r in rows.items():
        print(f"{name:10s} {r['shots']:5d} {r['tour_s']:9.2f} {r['wall_s']:7.2f} {r['per_view_s']:8.3f} "
              f"{r['move_s']:6.3f} {r['settle_s']:6.3f} {r['other_s']:8.3f}")
    o, u = rows["ordered"], rows["unordered"]
    print(f"ratio unordered/ordered: per view {u['per_view_s'] / o['per_view_s']:.2f}x, "
          f"motion {u['move_s'] / o['move_s']:.2f}x, total {u['wall_s'] / o['wall_s']:.2f}x")
    print("(capture+ = capture, detection check, image write and fsync'ed shot line)")
    return 0 if o["move_s"] < u["move_s"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
