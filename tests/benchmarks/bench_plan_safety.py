"""Benchmark: do planned tours pass the safety guard's workspace box when driven as the
acquisition drives them (each refused move skipped, the arm staying where it is)?

Two planners side by side on the same simulated worlds and plan seeds: the station's (the box
passed to calib.planning, every move of the tour checked) and the baseline (the same planner with
the box so large it never binds, i.e. what the planner did before it knew the box). Both tours
are then replayed through the real ``station.safety.SafetyGuard`` built from the station's config.

Run: .venv/bin/python tests/benchmarks/bench_plan_safety.py [--worlds 20] [--plans 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from calib.workspace import WorkspaceBox
from mocks.sim_station import build_sim_station
from station.acquire import plan_acquisition
from station.config import parse_config
from station.safety import SafetyError, SafetyGuard

UNBOUNDED = WorkspaceBox((-100.0, -100.0, -100.0), (100.0, 100.0, 100.0))


def replay(world_seed: int, plan_seed: int, views: int) -> dict[str, tuple[int, int, float]]:
    """{planner: (views planned, views the guard lets through, planning s)} for one world and seed."""
    st = build_sim_station("sim", "ur5e", world_seed, 100.0, views=views, plan_seed=plan_seed)
    try:
        cfg = parse_config(st.config, source=f"sim world {world_seed}")
        guard = SafetyGuard.from_config(cfg)
        st.robot.connect()
        q0 = np.asarray(st.robot.read_joints(), dtype=float)
        out = {}
        for name, c in (("box-aware (station)", cfg), ("box-unaware (baseline)", dataclasses.replace(cfg, workspace=UNBOUNDED))):
            t = time.perf_counter()
            plan = plan_acquisition(c, cfg.camera.intrinsics or st.camera.intrinsics(), q0)
            dt = time.perf_counter() - t
            q, ok = q0, 0
            for i, v in enumerate(plan.views):
                try:
                    guard.check_move(q, v.q, f"view {i}")
                except SafetyError:
                    continue
                ok, q = ok + 1, v.q
            out[name] = (len(plan.views), ok, dt)
        return out
    finally:
        st.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", type=int, default=20, help="world seeds 0..N-1")
    ap.add_argument("--plans", type=int, default=5, help="random plan seeds per world (from default_rng(2026))")
    ap.add_argument("--views", type=int, default=20)
    a = ap.parse_args()
    rng = np.random.default_rng(2026)
    rows: dict[str, list[tuple[int, int, float]]] = {}
    worst: dict[str, tuple[int, int, int]] = {}
    for ws in range(a.worlds):
        for _ in range(a.plans):
            ps = int(rng.integers(0, 2**31))
            for name, (n, ok, dt) in replay(ws, ps, a.views).items():
                rows.setdefault(name, []).append((n, ok, dt))
                if name not in worst or ok < worst[name][0]:
                    worst[name] = (ok, ws, ps)
        print(f"world {ws} done", file=sys.stderr, flush=True)
    print(f"\n{a.worlds} worlds x {a.plans} plan seeds, {a.views} views each, UR5e, replayed through SafetyGuard\n")
    print("| planner | complete plans | views passing | worst plan (world, plan seed) | planning median / max s |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        arr = np.array(r)
        complete = int(np.sum(arr[:, 1] == a.views))
        ok, ws, ps = worst[name]
        print(f"| {name} | {complete}/{len(arr)} | {int(arr[:, 1].sum())}/{a.views * len(arr)} | {ok} of {a.views} "
              f"({ws}, {ps}) | {np.median(arr[:, 2]):.2f} / {arr[:, 2].max():.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
