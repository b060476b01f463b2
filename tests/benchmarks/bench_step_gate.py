"""Benchmark of the recalibration's step-change gate: its false-alarm rate on undisturbed cells
with random and D-optimal plans, and its power on a board bumped 1 mm at view 10 of 20.

    .venv/bin/python tests/benchmarks/bench_step_gate.py --seeds 10 --bumps 4

Per world seed and plan (random views; `--optimize d`): 20 views acquired on the simulated station
of a station folder (as `station recalibrate` does), calibrated with the station's defaults, then
the gate's test on the residuals in acquisition order: the station's test (the joint-reading noise
estimated under each alternative, ``station.lifecycle.step_test``) against the fixed-noise test it
replaced, with the fit's joint noise and with half of it (the former gate whitened with the lower of
the current model's and the new fit's estimate: a noisy estimate a little low is what a second
recalibration met). The baseline of the times is the fixed-noise test on the same inputs.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from calib.selection import step_change
from station.acquire import NullProgress
from station.calibadapter import calibrate_into, facts
from station.config import AcceptanceConfig, SimConfig
from station.lifecycle import STEP_MIN_SIDE, acquire_views, init_folder, load_setup, step_inputs, step_test

ALPHA = AcceptanceConfig().step_alpha


def one(tmp: Path, seed: int, plan: str, bump: bool, time_scale: float) -> tuple[float, float, float, int, float, float]:
    """(p new, p fixed at the fit's noise, p fixed at half of it, the new test's split, its time,
    the fixed test's time) of one acquisition."""
    root = tmp / f"{'b' if bump else 's'}{seed}-{plan}"
    sd = init_folder(root / "cell", sim=SimConfig(seed=seed, time_scale=time_scale))
    if bump:
        sd.toml.write_text(sd.toml.read_text() + '\n[sim.fault]\nfaults = ["board-bump@10:1"]\n')
    acquire_views(load_setup(sd), root / "acq", 20, plan_seed=1000 + seed, yes=True,
                  optimize=None if plan == "random" else plan, progress=NullProgress())
    f = facts(calibrate_into(root / "acq", None)[0])
    inp = step_inputs(f, sorted(f.shots, key=lambda s: s.id))
    e = float(f.encoder_sigma_rad or 0.0)
    ms = max(STEP_MIN_SIDE, len(inp.e) // 5)
    t = time.perf_counter()
    new = step_test(inp, AcceptanceConfig())
    t_new = time.perf_counter() - t
    t = time.perf_counter()
    fixed = step_change(*inp.whitened(e), min_side=ms)
    t_fixed = time.perf_counter() - t
    half = step_change(*inp.whitened(0.5 * e), min_side=ms)
    shutil.rmtree(root, ignore_errors=True)
    return new.p_value, fixed.p_value, half.p_value, new.split, t_new, t_fixed


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10, help="world seeds of the undisturbed cells (each plan)")
    ap.add_argument("--bumps", type=int, default=4, help="world seeds with the board bumped at view 10 (each plan)")
    ap.add_argument("--time-scale", type=float, default=100.0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-step-"))
    rows: dict[tuple[str, bool], list[tuple[float, float, float, int, float, float]]] = {}
    try:
        for bump, n in ((False, a.seeds), (True, a.bumps)):
            for seed in range(n):
                for plan in ("random", "d"):
                    try:
                        r = one(tmp, seed, plan, bump, a.time_scale)
                    except Exception as e:  # a seed the simulated station cannot run: said, skipped
                        print(f"seed {seed} {plan}{' bump' if bump else ''}: skipped: {e}", flush=True)
                        continue
                    rows.setdefault((plan, bump), []).append(r)
                    print(f"seed {seed} {plan}{' bump' if bump else ''}: p new {r[0]:.3g} (split {r[3]}), fixed "
                          f"{r[1]:.3g}, fixed at half the noise {r[2]:.3g}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(f"step_alpha = {ALPHA:g}; 20 views, time scale {a.time_scale:g}")
    print()
    print("| cells | plan | n | new: p < alpha | fixed, fit's noise | fixed, half of it | new: min p | new / fixed time |")
    print("|---|---|---|---|---|---|---|---|")
    for (plan, bump), rs in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        v = np.array([r[:3] for r in rs])
        tn, tf = np.median([r[4] for r in rs]), np.median([r[5] for r in rs])
        what = "board bumped 1 mm at view 10" if bump else "undisturbed"
        extra = f"; split at view 10: {sum(r[3] == 9 for r in rs)}/{len(rs)}" if bump else ""
        print(f"| {what} | {plan} | {len(rs)} | {int((v[:, 0] < ALPHA).sum())}{extra} | {int((v[:, 1] < ALPHA).sum())} | "
              f"{int((v[:, 2] < ALPHA).sum())} | {v[:, 0].min():.2g} | {tn * 1e3:.0f} ms / {tf * 1e3:.0f} ms = "
              f"{tn / tf:.0f}x |")


if __name__ == "__main__":
    main()
