"""Benchmark of the lifecycle (issue "Keeping a cell calibrated"): `station check` and `station
recalibrate` wall times on the simulated station; the smallest camera-mount shift and tilt the
check detects at 8 views; the check's false-alarm rate over undrifted seeds (target <= 5 %).

    .venv/bin/python tests/benchmarks/bench_lifecycle.py --seeds 20 --busy

Per seed (seeds the simulated station cannot run are skipped and said, until --seeds have run):
a station folder, a first model (`run_recalibrate`, 20 views), then --checks checks of 8 fresh
views on the undrifted world (false alarms) and one on worlds drifted by a mount shift alone and
by a mount tilt alone, of growing size (detection). --busy keeps one core busy with a spinning
process the whole time (an unattended check on a busy cell must not cry wolf). Wall times are of
the in-process calls; once, the real `station check` command is timed too (with its start-up).
The baseline for the times is one plain simulated acquisition + calibration of the same 20 views
(`acquire_simulated` + `calibrate_into`) measured in the same run.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from station.config import SimConfig, SimDrift
from station.lifecycle import CHECK_VIEWS, check_model, init_folder, load_setup, run_check, run_recalibrate

SHIFTS_MM = (0.01, 0.02, 0.05, 0.1)
TILTS_MRAD = (0.02, 0.05, 0.1, 0.2)


def _usable(sd) -> str | None:
    """None when the seed's simulated station can run (its config parses), else why not."""
    from station.config import parse_config
    from station.simulated import open_folder_station

    try:
        with open_folder_station(load_setup(sd).sim, views=1, plan_seed=0, source="bench") as st:
            parse_config(st.config)
    except Exception as e:
        return str(e)
    return None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20, help="usable seeds to run")
    ap.add_argument("--views", type=int, default=CHECK_VIEWS)
    ap.add_argument("--checks", type=int, default=1, help="undrifted checks per seed")
    ap.add_argument("--time-scale", type=float, default=100.0)
    ap.add_argument("--busy", action="store_true", help="keep one core busy while measuring")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-lifecycle-"))
    busy = subprocess.Popen([sys.executable, "-c", "while 1: pass"]) if a.busy else None
    t_recal: list[float] = []
    t_check: list[float] = []
    t_base = t_cli = float("nan")
    false_alarms, n_null, pvals = 0, 0, []
    detect_shift = {s: 0 for s in SHIFTS_MM}
    detect_tilt = {t: 0 for t in TILTS_MRAD}
    n = 0
    seed = -1
    try:
        while n < a.seeds:
            seed += 1
            root = tmp / f"s{seed}"
            sd = init_folder(root, sim=SimConfig(seed=seed, time_scale=a.time_scale))
            why = _usable(sd)
            if why is not None:
                print(f"seed {seed}: skipped: {why}", flush=True)
                continue
            if np.isnan(t_base):  # baseline: the plain acquisition + calibration of 20 views
                from station.calibadapter import calibrate_into
                from station.simulated import acquire_simulated

                t = time.perf_counter()
                acquire_simulated(tmp / "base", seed=seed, views=20, time_scale=a.time_scale)
                calibrate_into(tmp / "base", tmp / "base-out")
                t_base = time.perf_counter() - t
            t = time.perf_counter()
            o = run_recalibrate(sd)
            t_recal.append(time.perf_counter() - t)
            if o.verdict != "recalibrated":
                print(f"seed {seed}: first model {o.verdict}: {o.reason}", flush=True)
                continue
            n += 1
            if np.isnan(t_cli):  # the real command once, start-up included
                t = time.perf_counter()
                subprocess.run([str(Path(sys.executable).parent / "station"), "check", "--station", str(root),
                                "--views", str(a.views), "--json"], capture_output=True, check=False)
                t_cli = time.perf_counter() - t
            for _ in range(a.checks):
                t = time.perf_counter()
                c = run_check(sd, views=a.views)
                t_check.append(time.perf_counter() - t)
                n_null += 1
                false_alarms += c.verdict != "in_tolerance"
                cons = next(x for x in c.check["tests"] if x["name"] == "consistency")
                pvals.append(cons["p_value"])
                if c.verdict != "in_tolerance":
                    print(f"seed {seed}: FALSE ALARM: {c.reason}", flush=True)
            setup = load_setup(sd)
            from station.history import current_model

            cur = current_model(sd)
            assert cur is not None and setup.sim is not None
            found = []
            for kind, sizes, counts in (("shift", SHIFTS_MM, detect_shift), ("tilt", TILTS_MRAD, detect_tilt)):
                for v in sizes:
                    drift = SimDrift(mount_shift_m=v * 1e-3) if kind == "shift" else SimDrift(mount_tilt_rad=v * 1e-3)
                    s2 = replace(setup, sim=replace(setup.sim, drift=drift))
                    out = root / f"drift-{kind}-{v}"
                    r = check_model(s2, cur, out, a.views)
                    counts[v] += not r.in_tolerance
                    found.append(f"{v:g}{'mm' if kind == 'shift' else 'mrad'}:{'D' if not r.in_tolerance else '-'}")
                    shutil.rmtree(out, ignore_errors=True)
            print(f"seed {seed}: recalibrate {t_recal[-1]:.1f} s, check {t_check[-1]:.1f} s, false alarms so far "
                  f"{false_alarms}/{n_null}; drift {' '.join(found)}", flush=True)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    pv = np.array(pvals)
    print()
    print(f"{n} seeds, {a.views}-view checks, time scale {a.time_scale:g}" + (", one core kept busy" if a.busy else ""))
    print()
    print("| what | measured | target | baseline / ratio |")
    print("|---|---|---|---|")
    print(f"| `station check` ({a.views} views, in process) | {np.median(t_check):.1f} s median, {np.max(t_check):.1f} s max "
          f"| <= 30 s | the command with its start-up: {t_cli:.1f} s |")
    print(f"| `station recalibrate` (first model, 20 views) | {np.median(t_recal):.1f} s median, {np.max(t_recal):.1f} s max "
          f"| — | acquire + calibrate alone {t_base:.1f} s -> {np.median(t_recal) / t_base:.2f}x |")
    print(f"| false alarms (undrifted checks) | {false_alarms}/{n_null} = {100 * false_alarms / max(1, n_null):.1f} % "
          f"| <= 5 % | consistency p < 0.05: {np.mean(pv < 0.05) * 100:.0f} %, < 0.01: {np.mean(pv < 0.01) * 100:.0f} % |")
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
