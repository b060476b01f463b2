"""Commanding through the corrected model (issue 11, `station correct`): where the TRUE camera lands.

For each robot and seed: a simulated world (true robot != URDF, unknown board pose and camera
mount), N rendered 1920x1080 shots, `station calibrate`; then P random reachable camera poses (views
of the board from random directions, found on the TRUE robot, none of them a calibration view),
each solved (from the home position) through
  - the corrected model (corrected.urdf, as `station correct` does), and
  - the baseline, what a user without the combined calibration commands: the nominal kinematics
    with Shah's hand-eye / robot-world transforms (the report's first column),
and sent to the simulated controller, which moves its joints to the values sent: the camera lands
where the TRUE kinematics put it. Error = true camera pose vs the pose asked for. Target: the
corrected model's mean position and rotation errors >= 20x smaller than the baseline's.

    .venv/bin/python tests/benchmarks/bench_correct.py [--robots ur5e,kr6_r900,iiwa7] [--seeds 2] [--shots 30] [--poses 60]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    from calib.correct import pose_errors
    from station.calibrate import CalibrateOptions, calibrate_dataset
    from station.commands.correct import load_models
    from station.errors import DatasetError
    from station.report import write_outputs
    from station.simdata import make_sim_dataset

    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", default="ur5e,kr6_r900,iiwa7")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--shots", type=int, default=30)
    ap.add_argument("--poses", type=int, default=60)
    args = ap.parse_args()
    rows = []
    print(f"{'robot':<10}{'seed':>5}{'poses':>6}{'corrected µm':>14}{'µrad':>8}{'nominal+Shah µm':>17}{'µrad':>8}"
          f"{'ratio pos':>11}{'ratio rot':>11}{'max µm':>9}{'IK ms/pose':>12}")
    for robot in args.robots.split(","):
        done, seed = 0, -1
        while done < args.seeds:
            seed += 1
            with tempfile.TemporaryDirectory() as d:
                try:
                    world = make_sim_dataset(Path(d) / "ds", robot=robot, seed=seed, n_shots=args.shots)
                except DatasetError as e:  # a simulator quirk, not what is measured here: say so, take the next seed
                    print(f"{robot:<10}{seed:>5}  skipped: the simulated dataset is invalid: {e}", flush=True)
                    continue
                write_outputs(calibrate_dataset(Path(d) / "ds", CalibrateOptions()), Path(d) / "cal")
                models = load_models(Path(d) / "cal", need_nominal=True)
            done += 1
            rng = np.random.default_rng([seed, 1011])
            targets = np.stack([world.true_T_board_camera(q) for q in world.views(args.poses, rng)])
            t = time.perf_counter()
            q_c = np.stack([models.corrected.ik(T, world.q_home).q for T in targets])
            t_ik = (time.perf_counter() - t) / len(targets)
            # The baseline on the same IK branch: started at the corrected answer.
            q_n = np.stack([models.nominal.ik(T, q).q for T, q in zip(targets, q_c, strict=True)])
            e_c = np.array([pose_errors(world.true_T_board_camera(q), T) for q, T in zip(q_c, targets, strict=True)])
            e_n = np.array([pose_errors(world.true_T_board_camera(q), T) for q, T in zip(q_n, targets, strict=True)])
            (pc, rc), (pn, rn) = e_c.mean(axis=0), e_n.mean(axis=0)
            rows.append((pc, rc, pn, rn))
            print(f"{robot:<10}{seed:>5}{len(targets):>6}{pc * 1e6:>14.2f}{rc * 1e6:>8.1f}{pn * 1e6:>17.1f}{rn * 1e6:>8.1f}"
                  f"{pn / pc:>11.1f}{rn / rc:>11.1f}{e_c[:, 0].max() * 1e6:>9.1f}{t_ik * 1e3:>12.1f}", flush=True)
    a = np.array(rows)
    pc, rc, pn, rn = a.mean(axis=0)
    worst_pos, worst_rot = float(np.min(a[:, 2] / a[:, 0])), float(np.min(a[:, 3] / a[:, 1]))
    print(f"\nmean over {len(rows)} runs: corrected {pc * 1e6:.2f} µm / {rc * 1e6:.1f} µrad, nominal+Shah "
          f"{pn * 1e6:.1f} µm / {rn * 1e6:.1f} µrad; ratio {pn / pc:.1f}x position, {rn / rc:.1f}x rotation "
          f"(worst run {worst_pos:.1f}x / {worst_rot:.1f}x; target >= 20x)")
    return 0 if min(worst_pos, worst_rot) >= 20 else 1


if __name__ == "__main__":
    raise SystemExit(main())
