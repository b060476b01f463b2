"""Accuracy and end-to-end speed of `station calibrate` on the simulator (issue: calibration core).

For each of >= 10 seeds: a fresh simulated world (true robot != URDF, unknown board pose and camera
mount), 20 rendered 1920x1080 shots (15 identification / 5 verification), the whole calibration
with every preconditioning side by side (``compare``: standard, spherical, weighted).
Errors are against the simulator's TRUTH on the held-out verification shots (as in the seed: the
shots of the same acquisition that the identification did not use). Baseline: Shah's hand-eye-world calibration on nominal kinematics,
measured in the same run. Targets: combined mean position error <= 15 µm and >= 25x better than
Shah; whole calibrate on 20 images <= 3 s. sigma² is the solver's residual variance (m² for
standard, rad-mixed for spherical, unit-free for weighted: ~1 when the PnP covariances are right).

    .venv/bin/python tests/benchmarks/bench_accuracy.py [--seeds 10] [--shots 20] [--mount eye-to-hand]

--mount eye-to-hand: the camera fixed in the cell and the board on the flange (station.dataset/2,
viewed from 0.3 m); the errors are still those of the camera pose in the board frame.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    from calib.se3 import rotation_angle
    from station.calibrate import CalibrateOptions, calibrate_dataset
    from station.simdata import make_sim_dataset

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--shots", type=int, default=20)
    ap.add_argument("--robot", default="ur5e")
    ap.add_argument("--mount", default="eye-in-hand", choices=("eye-in-hand", "eye-to-hand"))
    ap.add_argument("--preconditioning", default="auto", help="the exported mode (the others are compared)")
    ap.add_argument("--encoder-sigma", type=float, default=None,
                    help="rad; let the weighted mode model the encoder noise (the simulator's is 1e-5 rad)")
    args = ap.parse_args()
    rows: dict[str, dict[str, list[float]]] = {}  # method name -> metric -> per-seed values
    times = []
    sigmas = []
    for seed in range(args.seeds):
        with tempfile.TemporaryDirectory() as d:
            make_sim_dataset(Path(d) / "ds", robot=args.robot, seed=seed, n_shots=args.shots, mount=args.mount,
                             standoff_m=0.3 if args.mount == "eye-to-hand" else 0.2)
            t = time.perf_counter()
            opts = CalibrateOptions(preconditioning=args.preconditioning, encoder_sigma_rad=args.encoder_sigma)
            run = calibrate_dataset(Path(d) / "ds", opts)
            times.append(time.perf_counter() - t)
            if run.encoder_sigma_rad is not None:
                sigmas.append(run.encoder_sigma_rad)
        ver = [s for s in run.used if s.id in set(run.verification_ids)]
        q_all = np.stack([s.q for s in ver])
        T_all = np.stack([s.T_true for s in ver])
        shah = run.methods[0]
        for m in run.methods:
            r = rows.setdefault(m.name, {"pos": [], "rot": [], "rz": [], "reproj": [], "sigma2": []})
            T_pred = run.model.predict(q_all, m.x, shah.T_board_base, shah.T_flange_camera)
            E = np.swapaxes(T_all[:, :3, :3], 1, 2) @ T_pred[:, :3, :3]
            r["pos"].append(np.mean(np.linalg.norm(T_pred[:, :3, 3] - T_all[:, :3, 3], axis=1)))
            r["rot"].append(np.mean(rotation_angle(E)))
            r["rz"].append(m.truth.z_rotation_rad)
            r["reproj"].append(m.verification.reprojection_px)
            r["sigma2"].append(m.result.sigma2 if m.result is not None else float("nan"))
        per = "   ".join(f"{m.name.replace('combined ', '')} {rows[m.name]['pos'][-1] * 1e6:6.2f} µm" for m in run.methods)
        print(f"seed {seed}: position error vs truth  {per}   calibrate {times[-1]:.2f} s", flush=True)
    print(f"\nHeld-out error against the truth, mean over {args.seeds} seeds ({args.robot}, {args.mount}, {args.shots} shots, "
          "5 held-out verification shots per seed):\n")
    print(f"{'method':<22}{'position µm':>13}{'rotation µrad':>15}{'z-rot µrad':>12}{'reproj px':>11}{'vs Shah':>9}"
          f"{'wins':>6}{'sigma²':>11}")
    names = list(rows)
    base = np.mean(rows[names[0]]["pos"])
    pos = np.array([rows[n]["pos"] for n in names[1:]])  # (methods, seeds)
    wins = np.bincount(np.argmin(pos, axis=0), minlength=len(names) - 1) if pos.size else []
    for i, name in enumerate(names):
        r = rows[name]
        p = np.mean(r["pos"])
        label = "Shah HEW (baseline)" if i == 0 else name
        w = f"{wins[i - 1]:>6d}" if i else f"{'':>6}"
        s2 = np.mean(r["sigma2"])
        s2s = f"{s2:>11.3g}" if np.isfinite(s2) else f"{'—':>11}"
        print(f"{label:<22}{p * 1e6:>13.2f}{np.mean(r['rot']) * 1e6:>15.1f}{np.mean(r['rz']) * 1e6:>12.1f}"
              f"{np.mean(r['reproj']):>11.3f}{base / p:>8.1f}x{w}{s2s}")
    med = statistics.median(times)
    print(f"\n'wins': seeds on which the method has the lowest held-out position error among the combined ones."
          f"\nwhole calibrate on {args.shots} images (detection in parallel, all preconditionings): "
          f"median {med:.2f} s, max {max(times):.2f} s (target <= 3 s)")
    if sigmas:
        print(f"encoder noise used by the weighted mode: mean {np.mean(sigmas) * 1e6:.2f} µrad, range "
              f"{min(sigmas) * 1e6:.2f}-{max(sigmas) * 1e6:.2f} µrad (the simulator's: "
              f"{'given' if args.encoder_sigma is not None else 'estimated'}; true 10 µrad)")
    chosen = f"combined {run.options.preconditioning}"  # what "auto" resolved to
    p = np.mean(rows[chosen]["pos"])
    print(f"targets ({chosen}): mean position <= 15 µm: {'met' if p <= 15e-6 else 'NOT met'} ({p * 1e6:.2f} µm); "
          f">= 25x Shah: {'met' if base / p >= 25 else 'NOT met'} ({base / p:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
