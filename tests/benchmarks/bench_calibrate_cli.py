"""Benchmark: the `station calibrate` command against the plain-OpenCV floor, side by side.

One dataset of 20 rendered 1920x1080 PNG views (``station.simdata.make_sim_dataset``, UR5e, seed
3). Each repetition runs, in a fresh process each and alternating so all see the same load:

  floor    one serial Python process, imports included: for every image cv2.imread (grey),
           cv2.aruco.CharucoDetector.detectBoard, cv2.cornerSubPix, cv2.solvePnP;
  default  `station calibrate DS --out OUT` (every default output);
  md       `station calibrate DS --out OUT --report md` (no plot, no HTML);
  help     `station --help` (start-up and imports alone).

Then, each --slow-reps times (default 3) in a fresh process, with the floor's ratio taken against
the floor's median above: `station demo --dir D` (acquire 20 simulated views -> calibrate ->
report) and, on a simulated station folder (`station init F --sim`, `station recalibrate
--station F --plan-seed 11` once, untimed), `station check --station F` (8 fresh views, checked against the
model). Both are dominated by the simulated acquisition (rendering and the simulated arm's
motion), not by the calibration.

Prints the median wall time of each, the median of the per-repetition ratios to the floor
(targets: default <= 2x, md <= 1.5x), the median CPU time (user + sys of the process and its
children: what a busy machine's cores must give each; the wall ratio tends to it as the load
grows) and, for the precision the refinement must keep, the
camera-pose error of the station's own detection against the renderer's truth next to the
floor's (OpenCV cornerSubPix) on the same images, as tests/benchmarks/bench_detection.py does.

Run: .venv/bin/python tests/benchmarks/bench_calibrate_cli.py [--reps 5] [--n 20] [--slow-reps 3]
Exit status 0 (a table), also when a target is missed (the table says so).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

FLOOR = r'''
import json, sys
from pathlib import Path
import cv2
import numpy as np

ds = Path(sys.argv[1])
meta = json.loads((ds / "dataset.json").read_text())
cam, b = meta["camera"], meta["board"]
K, dist = np.array(cam["K"], dtype=np.float64), np.array(cam["dist"], dtype=np.float64)
board = cv2.aruco.CharucoBoard(tuple(b["squares"]), b["square_m"], b["marker_m"],
                               cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b["dictionary"])))
board.setLegacyPattern(b["legacy"])
detector = cv2.aruco.CharucoDetector(board)
obj_all = board.getChessboardCorners()
crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
out = {}
for line in (ds / "shots.jsonl").read_text().splitlines():
    shot = json.loads(line)
    img = cv2.imread(str(ds / shot["image"]), cv2.IMREAD_GRAYSCALE)
    cc, ci, _, _ = detector.detectBoard(img)
    if ci is None or len(ci) < 6:
        continue
    cc = cv2.cornerSubPix(img, cc, (5, 5), (-1, -1), crit)
    ok, rvec, tvec = cv2.solvePnP(obj_all[ci.reshape(-1)], cc, K, dist)
    if ok:
        out[shot["id"]] = [rvec.reshape(3).tolist(), tvec.reshape(3).tolist()]
if len(sys.argv) > 2:
    Path(sys.argv[2]).write_text(json.dumps(out))
'''


CPU: dict[tuple[str, ...], list[float]] = {}  # command -> CPU seconds (user + sys, its children included) per run


def run(cmd: list[str]) -> float:
    """Wall time of one run of ``cmd``; its CPU time is appended to CPU[cmd]."""
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    dt = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr}")
    CPU.setdefault(tuple(cmd), []).append(c1.ru_utime - c0.ru_utime + c1.ru_stime - c0.ru_stime)
    return dt


def pose_errors(ds: Path, poses: dict[int, object]) -> tuple[list[float], list[float]]:
    """Position (m) and rotation (rad) errors of camera poses against the shots' truth."""
    from calib import se3

    shots = {json.loads(s)["id"]: json.loads(s) for s in (ds / "shots.jsonl").read_text().splitlines()}
    dp, dr = [], []
    for sid, T in poses.items():
        Tt = np.array(shots[int(sid)]["sim_true_T_board_camera"])
        T = np.asarray(T)
        dp.append(float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])))
        dr.append(float(se3.rotation_angle(T[:3, :3] @ Tt[:3, :3].T)))
    return dp, dr


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5, help="alternating repetitions (>= 5)")
    ap.add_argument("--n", type=int, default=20, help="images")
    ap.add_argument("--slow-reps", type=int, default=3, help="runs of station demo and station check (0: skip)")
    args = ap.parse_args()
    from calib import se3
    from station.simdata import make_sim_dataset

    py = sys.executable
    station = [py, "-m", "station.cli"]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ds = tmp / "ds"
        make_sim_dataset(ds, robot="ur5e", seed=3, n_shots=args.n)
        floor_py = tmp / "floor.py"
        floor_py.write_text(FLOOR)
        cmds = {
            "floor": [py, str(floor_py), str(ds)],
            "default": [*station, "calibrate", str(ds), "--out", str(tmp / "out_default")],
            "md": [*station, "calibrate", str(ds), "--out", str(tmp / "out_md"), "--report", "md"],
            "help": [*station, "--help"],
        }
        # The project's bytecode compiled first, as an installed package has it: an editable
        # checkout run with PYTHONDONTWRITEBYTECODE=1 would otherwise recompile ~50 of its modules
        # in every timed run (the floor script has no such cost).
        subprocess.run([py, "-m", "compileall", "-q", "calib", "drivers", "station", "mocks"], cwd=ROOT,
                       check=True, capture_output=True)
        for c in cmds.values():  # warm the page cache
            run(c)
        CPU.clear()  # the warm-up runs' are not counted
        t: dict[str, list[float]] = {k: [] for k in cmds}
        load0 = os.getloadavg()[0]
        for _ in range(args.reps):
            for k, c in cmds.items():
                t[k].append(run(c))
        load1 = os.getloadavg()[0]
        # demo and check: slow (simulated acquisition), fewer runs, after the alternating pairs
        slow: dict[str, list[float]] = {"demo": [], "check": []}
        if args.slow_reps > 0:
            cell = tmp / "cell"
            run([*station, "init", str(cell), "--sim"])
            # A fixed plan: some random plans' paths leave the safety box, the acquisition then
            # skips most views and the first model can be rejected (exit 3), leaving check nothing.
            run([*station, "recalibrate", "--station", str(cell), "--plan-seed", "11"])
            for i in range(args.slow_reps):
                slow["demo"].append(run([*station, "demo", "--dir", str(tmp / f"demo{i}")]))
                slow["check"].append(run([*station, "check", "--station", str(cell)]))

        # Precision: the station's refinement vs the floor's cornerSubPix, same images, same truth.
        run([py, str(floor_py), str(ds), str(tmp / "floor.json")])
        floor_T = {}
        for sid, (rv, tv) in json.loads((tmp / "floor.json").read_text()).items():
            import cv2

            R, _ = cv2.Rodrigues(np.array(rv))
            floor_T[int(sid)] = se3.inv(se3.make_T(R, tv))
        cal = json.loads((tmp / "out_default" / "calibration.json").read_text())
        from station.calibrate import observe_dataset
        from station.dataset import load_dataset
        from station.results import CalibrateOptions

        used, _ = observe_dataset(load_dataset(ds), CalibrateOptions(workers=1))
        ours_T = {s.id: s.T_board_camera for s in used}
        files = sorted(p.name for p in (tmp / "out_default").iterdir())
        files_md = sorted(p.name for p in (tmp / "out_md").iterdir())
        fp, fr = pose_errors(ds, floor_T)
        op, orr = pose_errors(ds, ours_T)

    med = statistics.median
    ratio = {k: med([a / b for a, b in zip(t[k], t["floor"], strict=True)]) for k in ("default", "md", "help")}
    print(f"station calibrate vs the OpenCV floor: {args.n} rendered 1920x1080 PNGs, {args.reps} alternating "
          f"repetitions, {os.cpu_count()} cores, load average {load0:.2f} -> {load1:.2f}")
    cpu = {k: med(CPU[tuple(c)]) for k, c in cmds.items()}
    print(f"{'run':40s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'x floor (median of ratios)':>27s} {'target':>7s} "
          f"{'CPU s':>6s} {'CPU x floor':>11s}")
    rows = [("floor (imread+CharucoDetector+cornerSubPix+solvePnP)", "floor", None),
            ("station calibrate (default outputs)", "default", 2.0),
            ("station calibrate --report md", "md", 1.5),
            ("station --help (start-up)", "help", None)]
    for label, k, target in rows:
        r = "1.00" if k == "floor" else f"{ratio[k]:.2f}"
        tg = "" if target is None else f"<= {target:g}"
        print(f"{label[:40]:40s} {med(t[k]):9.3f} {min(t[k]):7.3f} {max(t[k]):7.3f} {r:>27s} {tg:>7s} "
              f"{cpu[k]:6.2f} {cpu[k] / cpu['floor']:11.2f}")
    for label, k in (("station demo (20 views, sim)", "demo"), ("station check --station (8 views, sim)", "check")):
        if slow[k]:
            v = slow[k]
            print(f"{label[:40]:40s} {med(v):9.3f} {min(v):7.3f} {max(v):7.3f} {med(v) / med(t['floor']):>27.2f} "
                  f"{'(' + str(len(v)) + ' runs)':>7s}")
    print(f"default outputs: {', '.join(files)}; --report md: {', '.join(files_md)}")
    print(f"identified {cal['n_identified']} parameters; timings inside the run (s): "
          + ", ".join(f"{k} {v:.3f}" for k, v in cal["timings_s"].items()))
    print(f"camera pose vs the render's truth, median (max) over {len(op)} / {len(fp)} images: "
          f"station {med(op) * 1e6:.2f} ({max(op) * 1e6:.2f}) um, {med(orr) * 1e6:.1f} ({max(orr) * 1e6:.1f}) urad; "
          f"floor (cornerSubPix) {med(fp) * 1e6:.2f} ({max(fp) * 1e6:.2f}) um, {med(fr) * 1e6:.1f} ({max(fr) * 1e6:.1f}) urad")
    ok = ratio["default"] <= 2.0 and ratio["md"] <= 1.5
    print("targets: " + ("met" if ok else "MISSED") + f" (default {ratio['default']:.2f}x <= 2, md {ratio['md']:.2f}x <= 1.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
