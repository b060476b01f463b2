"""Benchmark the view planner: planning time for 20 views (target <= 2 s on 2 cores) and the tour
length ordered vs unordered (same views, found in the same search), plus IK timing.

Run: .venv/bin/python tests/benchmarks/bench_planning.py   (or ``make bench``)
Exit status 1 if any 20-view plan takes more than 2 s or ordering does not shorten the tour.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from calib.ik import solve_ik
from calib.planning import PlanningScene, PlanOptions, plan_views
from mocks.world import SimWorld

ROBOTS = ["ur5e", "kr6_r900", "iiwa7"]
SEEDS = [0, 1, 2]
LIMIT_S = 2.0


def bench_ik(w: SimWorld, n: int = 300) -> tuple[float, float, float]:
    """(ms per IK from a nearby seed, ms per IK from the middle of the limits, success fraction far)."""
    s = PlanningScene(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board)
    c = s.chain
    rng = np.random.default_rng(0)
    Q = rng.uniform(np.maximum(c.lower, -np.pi), np.minimum(c.upper, np.pi), (n, c.nq))
    Ts = [c.fk(q) for q in Q]
    t = time.perf_counter()
    for q, T in zip(Q, Ts, strict=True):
        solve_ik(c, T, c.clamp(q + rng.normal(0, 0.2, c.nq)), rng=rng)
    near = (time.perf_counter() - t) / n * 1e3
    mid = 0.5 * (c.lower + c.upper)
    t = time.perf_counter()
    ok = sum(solve_ik(c, T, mid, restarts=12, rng=rng).success for T in Ts)
    far = (time.perf_counter() - t) / n * 1e3
    return near, far, ok / n


def main() -> int:
    bad = []
    print(f"{'robot':9s} {'seed':>4s} {'views':>5s} {'cands':>5s} {'plan s':>7s} {'tour s':>7s} "
          f"{'unord s':>7s} {'ratio':>6s}  rejected")
    for robot in ROBOTS:
        for seed in SEEDS:
            w = SimWorld.create(robot, seed)
            args = (w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                    w.camera, w.board)
            t = time.perf_counter()
            p = plan_views(*args, PlanOptions(n_views=20, seed=seed), q_start=w.q_home)
            dt = time.perf_counter() - t  # includes building the collision scene from the URDF text
            ratio = p.tour_time_s / p.unordered_tour_time_s if p.unordered_tour_time_s else float("nan")
            rej = ", ".join(f"{k} {v}" for k, v in sorted(p.rejected.items()))
            print(f"{robot:9s} {seed:4d} {len(p.views):5d} {p.candidates:5d} {dt:7.3f} {p.tour_time_s:7.2f} "
                  f"{p.unordered_tour_time_s:7.2f} {ratio:6.2f}  {rej}")
            if dt > LIMIT_S or not p.complete or not ratio < 1.0:
                bad.append((robot, seed))
    print("\ntour = sum of synchronised move times max_j |dq_j| / v_max_j from q_home (no accel.);")
    print("unord = the same views in the order the sampler found them (IK already seeded from the previous view).")
    print(f"\n{'robot':9s} {'IK near ms':>10s} {'IK far ms':>10s} {'far ok':>7s}")
    for robot in ROBOTS:
        near, far, ok = bench_ik(SimWorld.create(robot, 0))
        print(f"{robot:9s} {near:10.3f} {far:10.3f} {ok:7.1%}")
    print("IK near: seed = solution + N(0, 0.2 rad); far: seed = middle of the limits, 12 restarts.")
    # A larger request, for scale.
    w = SimWorld.create("ur5e", 0)
    t = time.perf_counter()
    p = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                   w.camera, w.board, PlanOptions(n_views=100), q_start=w.q_home)
    print(f"\nur5e 100 views: {time.perf_counter() - t:.2f} s, {p.candidates} candidates, "
          f"tour {p.tour_time_s:.1f} s vs unordered {p.unordered_tour_time_s:.1f} s")
    if bad:
        print(f"FAILED (> {LIMIT_S} s, incomplete or not shorter): {bad}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
