"""Benchmark of the lifecycle (issue "Keeping a cell calibrated"): station check and recalibrate
wall times on the simulated station; the smallest mount shift and tilt the check detects at 8
views; the check's false-alarm rate over undrifted seeds (target <= 5 %).

    .venv/bin/python tests/benchmarks/bench_lifecycle.py --seeds 20

Per seed: a station folder, a first model (recalibrate, 20 views), then checks of 8 fresh views
on the undrifted world (false alarms) and on worlds drifted by a mount shift alone and a tilt
alone of growing size (detection). Wall times are of the in-process calls (the CLI adds its
~1 s start-up); the baseline for the times is one plain `acquire_simulated` + `calibrate` of the
same 20 views measured in the same run.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from station.config import SimConfig, SimDrift
from station.lifecycle import check_model, init_folder, load_setup, run_check, run_recalibrate

SHIFTS_MM = (0.01, 0.02, 0.05)
TILTS_MRAD = (0.02, 0.05, 0.1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--checks", type=int, default=1, help="undrifted checks per seed")
    ap.add_argument("--time-scale", type=float, default=100.0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-lifecycle-"))
    t_recal, t_check, t_base = [], [], []
    false_alarms, n_null, pvals = 0, 0, []
    detect_shift = {s: 0 for s in SHIFTS_MM}
    detect_tilt = {t: 0 for t in TILTS_MRAD}
    try:
        for seed in range(a.seeds):
            root = tmp / f"s{seed}"
            sd = init_folder(root, sim=SimConfig(seed=seed, time_scale=a.time_scale))
            try:
                load_setup(sd)
                from station.simulated import open_folder_station  # the world's config must parse

                with open_folder_station(load_setup(sd).sim, views=1, plan_seed=0, source="bench") as st:
                    from station.config import parse_config

                    parse_config(st.config)
            except Exception as e:
                print(f"seed {seed}: skipped: {e}")
                continue
            if seed == 0:  # baseline: the plain acquisition + calibration of 20 views
                from station.acquire import acquire_simulated
                from station.calibadapter import calibrate_into

                t = time.perf_counter()
                acquire_simulated(tmp / "base", seed=seed, views=20, time_scale=a.time_scale)
                calibrate_into(tmp / "base", tmp / "base-out")
                t_base.append(time.perf_counter() - t)
            t = time.perf_counter()
            o = run_recalibrate(sd)
            t_recal.append(time.perf_counter() - t)
            if o.verdict != "recalibrated":
                print(f"seed {seed}: first model {o.verdict}: {o.reason}")
                continue
            for _ in range(a.checks):
                t = time.perf_counter()
                c = run_check(sd, views=a.views)
                t_check.append(time.perf_counter() - t)
                n_null += 1
                false_alarms += c.verdict != "in_tolerance"
                cons = next(x for x in c.check["tests"] if x["name"] == "consistency")
                pvals.append(cons["p_value"])
            setup = load_setup(sd)
            from station.history import current_model

            cur = current_model(sd)
            for kind, sizes, counts in (("shift", SHIFTS_MM, detect_shift), ("tilt", TILTS_MRAD, detect_tilt)):
                for v in sizes:
                    drift = SimDrift(mount_shift_m=v * 1e-3) if kind == "shift" else SimDrift(mount_tilt_rad=v * 1e-3)
                    s2 = replace(setup, sim=replace(setup.sim, drift=drift))
                    out = root / f"drift-{kind}-{v}"
                    r = check_model(s2, cur, out, a.views)
                    counts[v] += not r.in_tolerance
                    shutil.rmtree(out, ignore_errors=True)
            print(f"seed {seed}: recalibrate {t_recal[-1]:.1f} s, false alarms so far {false_alarms}/{n_null}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = max(1, len(t_recal))
    print()
    print("| what | measured | target | baseline / ratio |")
    print("|---|---|---|---|")
    print(f"| `station check` ({a.views} views, in process) | {np.median(t_check):.1f} s median, {np.max(t_check):.1f} s max "
          f"| <= 30 s | — |")
    print(f"| `station recalibrate` (first model, 20 views) | {np.median(t_recal):.1f} s median, {np.max(t_recal):.1f} s max "
          f"| — | acquire + calibrate alone {t_base[0]:.1f} s -> {np.median(t_recal) / t_base[0]:.2f}x |")
    print(f"| false alarms (undrifted checks) | {false_alarms}/{n_null} = {100 * false_alarms / max(1, n_null):.1f} % "
          f"| <= 5 % | consistency p-values: {np.mean(np.array(pvals) < 0.05) * 100:.0f} % below 0.05 |")
    print()
    print("| mount shift (mm) | " + " | ".join(f"{s:g}" for s in SHIFTS_MM) + " |")
    print("|---" * (len(SHIFTS_MM) + 1) + "|")
    print("| detected | " + " | ".join(f"{detect_shift[s]}/{n}" for s in SHIFTS_MM) + " |")
    print()
    print("| mount tilt (mrad) | " + " | ".join(f"{s:g}" for s in TILTS_MRAD) + " |")
    print("|---" * (len(TILTS_MRAD) + 1) + "|")
    print("| detected | " + " | ".join(f"{detect_tilt[s]}/{n}" for s in TILTS_MRAD) + " |")


if __name__ == "__main__":
    main()
