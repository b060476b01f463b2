"""Optimal measurement configurations (issue 12): views chosen D-optimally / by O1 from a feasible
pool against random non-overlapping views, on one independent verification set per world.

Per seed: a fresh simulated UR5e world; the planner (nominal URDF, the operator's ROUGH board pose
and camera mount) finds a pool of 150 feasible, non-overlapping views; ``calib.design`` picks N of
them (D-optimal, O1); random plans are random N-subsets of the same pool (every one feasible and
non-overlapping, i.e. what ``station plan`` without --optimize gives). The robot is sent to each
chosen view; the shots are simulated detections with the renders' pixel noise (0.0033 px) and the
encoder noise (1e-5 rad); the station's default identification (weighted, encoder noise
estimated) runs on them. The verification set: 30 views planned separately (the world's own
sampler, its own random stream), the same for every plan of the seed. Errors against the truth:
at the joint readings (what the calibrated cell delivers, incl. the readings' own ~7 µm of encoder
noise) and at the true joint values (the model's error).

Targets: at the same N, optimised views cut the mean position error by >= 30 % against random
views, or reach the random-view error with >= 40 % fewer shots; the worst verification view improves.

    .venv/bin/python tests/benchmarks/bench_design.py [--seeds 10] [--views 20] [--random 5] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> int:
    from calib import se3
    from calib.design import DesignOptions, select_views, view_factors
    from calib.handeye import shah
    from calib.identify import identify, select_identifiable
    from calib.model import KinematicModel
    from calib.planning import PlanOptions, plan_views
    from calib.precondition import Measurements, weighted
    from calib.variance import encoder_sigma_unit_variance
    from mocks.corners import simulate_shots
    from mocks.world import SimWorld
    from station.calibrate import encoder_covariance, with_encoder_noise

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--random", type=int, default=5)
    ap.add_argument("--pool", type=int, default=150)
    ap.add_argument("--robot", default="ur5e")
    ap.add_argument("--quick", action="store_true", help="a few minutes: 3 seeds, 3 random plans each")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.random = min(args.seeds, 3), min(args.random, 3)
    N = args.views
    n_few = int(round(0.6 * N))  # 40 % fewer shots
    res: dict[str, list[tuple[float, float, float, float]]] = {}
    idx_gain = {"d": [], "o1": []}
    t_plan = []

    def calibrate(w, model, Q, rng):
        shots = simulate_shots(w, Q, rng)
        q = np.stack([s.q for s in shots])
        T = np.stack([s.T_pnp for s in shots])
        meas = Measurements(T, cov=np.stack([s.cov for s in shots]))
        he = shah(model.fk_base_flange(q), T)
        sel = select_identifiable(model, q, he.T_board_base, he.T_flange_camera)
        if sel.unobservable:
            return None
        s, _ = encoder_sigma_unit_variance(model, q, meas, he.T_board_base, he.T_flange_camera, weighted(), sel)
        mw = with_encoder_noise(meas, encoder_covariance(model, q, he.T_board_base, he.T_flange_camera), s) if s > 0 else meas
        r = identify(model, q, mw, he.T_board_base, he.T_flange_camera, preconditioner=weighted(), params=sel)
        return (r.x, he) if r.success else None

    for seed in range(args.seeds):
        w = SimWorld.create(args.robot, seed)
        model = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
        t = time.perf_counter()
        pool = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                          w.camera, w.board, PlanOptions(n_views=args.pool, order=False, seed=seed,
                                                          max_candidates=40 * args.pool))
        Q = pool.joint_array()
        T0bb, T0fc = se3.inv(w.T_base_board_rough), w.T_flange_camera_rough
        sel0 = select_identifiable(model, Q, T0bb, T0fc)
        plans = {}
        for crit in ("d", "o1"):
            opts = DesignOptions(criterion=crit, n_random=50, seed=seed)
            F = view_factors(model, Q, T0bb, T0fc, sel0.kept, w.camera, w.board.corners_board(), opts)
            d = select_views(F, N, opts, params=sel0.kept)
            plans[f"{crit.upper()}-optimal, {N} views"] = list(d.chosen)
            idx_gain[crit].append(d.index - d.random_median if crit == "d" else d.index / d.random_median)
            if crit == "d":
                plans[f"D-optimal, {n_few} views"] = list(select_views(F, n_few, opts, params=sel0.kept).chosen)
        t_plan.append(time.perf_counter() - t)
        rr = np.random.default_rng([seed, 11])
        for k in range(args.random):
            plans[f"random_{k}"] = list(rr.choice(len(Q), N, replace=False))
        qv_true = w.views(30, np.random.default_rng([seed, 777]))
        rng = np.random.default_rng([seed, 5])
        qv = np.stack([w.encoder_reading(qt, rng) for qt in qv_true])
        Tv = np.stack([w.true_T_board_camera(qt) for qt in qv_true])
        line = []
        for name, sub in plans.items():
            out = calibrate(w, model, Q[sub], np.random.default_rng([seed, 13, len(name)]))
            if out is None:
                print(f"  seed {seed}: {name}: not identifiable, skipped")
                continue
            x, he = out
            vals = []
            for qq in (qv, qv_true):
                Tp = model.predict(qq, x, he.T_board_base, he.T_flange_camera)
                e = np.linalg.norm(Tp[:, :3, 3] - Tv[:, :3, 3], axis=1)
                vals += [float(e.mean()), float(e.max())]
            key = f"random, {N} views" if name.startswith("random") else name
            res.setdefault(key, []).append(tuple(vals))
            line.append(f"{name.split(',')[0]} {vals[0] * 1e6:.1f}")
        print(f"  seed {seed}: pool {len(Q)} views ({t_plan[-1]:.1f} s to plan and choose); mean position µm: "
              + "  ".join(line), flush=True)
    print(f"\nHeld-out error on 30 independent verification views, {args.robot}, {args.seeds} seeds (random: "
          f"{args.random} random {N}-subsets of the same feasible pool per seed); the station's weighted mode:\n")
    print(f"{'views':<24}{'mean µm (readings)':>20}{'worst µm':>10}{'mean µm (model)':>17}{'worst µm':>10}{'vs random':>11}")
    base = np.mean(res[f"random, {N} views"], axis=0)
    for name, v in res.items():
        m = np.mean(v, axis=0)
        print(f"{name:<24}{m[0] * 1e6:>20.2f}{m[1] * 1e6:>10.2f}{m[2] * 1e6:>17.2f}{m[3] * 1e6:>10.2f}{m[0] / base[0]:>10.2f}x")
    d = np.mean(res[f"D-optimal, {N} views"], axis=0)
    o = np.mean(res[f"O1-optimal, {N} views"], axis=0)
    f = np.mean(res[f"D-optimal, {n_few} views"], axis=0)
    print(f"\ndesign index against the random subsets' median: D-optimal log det +{np.mean(idx_gain['d']):.1f} "
          f"(det x{np.exp(np.mean(idx_gain['d'])):.3g}); O1 {np.mean(idx_gain['o1']):.2f}x; pool planning + choice "
          f"{np.median(t_plan):.1f} s median")
    for label, col in (("at the joint readings", 0), ("of the model (true joint values)", 2)):
        cut = 1 - d[col] / base[col]
        few = f[col] <= base[col]
        worst = d[col + 1] < base[col + 1]
        print(f"targets, {label}: D-optimal cuts the mean position error by {cut:.0%} at {N} views (>= 30 %: "
              f"{'met' if cut >= 0.3 else 'NOT met'}); {n_few} D-optimal views {f[col] * 1e6:.2f} µm vs {N} random "
              f"{base[col] * 1e6:.2f} µm ({'met' if few else 'NOT met'}: the random error with 40 % fewer shots); worst view "
              f"{d[col + 1] * 1e6:.1f} vs {base[col + 1] * 1e6:.1f} µm ({'improves' if worst else 'does NOT improve'}); "
              f"O1 cuts it by {1 - o[col] / base[col]:.0%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
