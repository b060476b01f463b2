"""Uncertainty you can trust (issue 12): predicted vs achieved camera-pose errors, and the
reprojection mode against the Cramér–Rao bound.

Per seed: a fresh simulated UR5e world, 20 rendered 1920x1080 identification shots detected as the
station does (ChArUco + refinement + PnP), and 30 verification views planned independently (own
random stream: other board points and directions). Each mode identifies; its predicted 1-sigma
error at every verification view comes from its parameter covariance (``calib.uncertainty``):
the ML modes' own (weighted, reprojection); for standard and spherical the covariance of their
estimator under the estimated noise model (PnP covariances + the encoder noise the reprojection
mode estimates). Achieved / predicted = sqrt(mean |e|^2) / sqrt(mean sigma^2) over all seeds and
views, for the model alone (predicted at the TRUE joint values) and for the prediction at the
joint READINGS (which adds the reading's own encoder noise). Target: in [0.8, 1.25] for every mode.
"z": the RMS over views of each view's model error in units of its own predicted sigma (the same
check, weighing every view alike rather than the views with the largest errors).
The views of one seed are not independent samples: their model errors all come from the same
estimation error of x, so they move together. Two statistics account for that:
  - chi2: per seed, the stacked model errors of the 30 views (rotation alone, and position +
    rotation) against their predicted joint covariance J C J^T (pseudo-inverse, dof = its rank),
    summed over the seeds; p = P(chi2 >= observed) when the stated covariance is right.
  - the pooled ratio's own spread: a Monte Carlo of the pooled RMS ratio with model errors drawn
    from each seed's stated covariance (the same views and Jacobians), i.e. what the pooled ratio
    does when the covariance is exactly right. Its weight is sigma^2, so a seed whose verification
    views lie where sigma is large (e.g. on the other wrist branch, sigma 5x) carries it alone: its
    90 % range is wide, and a value outside [0.8, 1.25] is not by itself evidence of a wrong covariance.
  - the other wrist branch (UR arms): the same verification views with the wrist flipped
    (q4 + pi, -q5, q6 + pi, wrapped into the joint range), far in joint space from every
    identification view: the stated covariance must hold there too.
Cramér–Rao: the reprojection model's inverse Fisher information at its estimate with the TRUE
noise levels: the pixel noise measured on the renders (detected minus true corner pixels) and the
simulator's encoder noise (1e-5 rad). Target: reprojection within 10 % of it.

    .venv/bin/python tests/benchmarks/bench_uncertainty.py [--seeds 30] [--shots 20] [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _simbench import errors, make_case


def main() -> int:
    from calib.identify import identify
    from calib.precondition import spherical, standard, weighted
    from calib.reprojection import identify_reprojection, information_covariance
    from calib.uncertainty import estimator_covariance, predict_pose_uncertainty, shot_noise_covariance
    from station.calibrate import encoder_covariance, estimate_encoder_sigma, with_encoder_noise

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--shots", type=int, default=20)
    ap.add_argument("--robot", default="ur5e")
    ap.add_argument("--quick", action="store_true", help="a few minutes: 5 seeds")
    args = ap.parse_args()
    if args.quick:
        args.seeds = min(args.seeds, 5)
    modes = ("standard", "spherical", "weighted", "reprojection")
    acc = {m: {k: [] for k in ("ep_m", "sp_m", "er_m", "sr_m", "ep_r", "sp_r", "er_r", "sr_r")} for m in modes}
    stacked = {m: [] for m in modes}  # per seed: (model errors (V, 6) at the true q, J (V, 6, k), C)
    flipped = {m: [] for m in modes}  # the same on the other wrist branch (UR arms)
    crb = {"sp": [], "sr": [], "pred_p": [], "pred_r": []}
    px_noise = []
    sig_q_est = []
    for seed in range(args.seeds):
        c = make_case(args.robot, seed, args.shots)
        px_noise.append(c.pixel_noise_px)
        m, q, meas, he, sel = c.model, c.q, c.meas, c.he, c.sel
        Tbb, Tfc = he.T_board_base, he.T_flange_camera
        rr = identify_reprojection(m, q, meas, Tbb, Tfc, params=sel)
        sq = rr.encoder_sigma_rad
        sig_q_est.append(sq)
        noise = shot_noise_covariance(m, q, rr.x, Tbb, Tfc, meas.cov, sq)
        fits = {}
        for name, pre in (("standard", standard()), ("spherical", spherical())):
            r = identify(m, q, meas, Tbb, Tfc, preconditioner=pre, params=sel)
            fits[name] = (r.x, estimator_covariance(m, q, meas, r.x, Tbb, Tfc, sel.kept, pre, noise), sq)
        sw = estimate_encoder_sigma(m, q, meas, Tbb, Tfc, weighted(), sel)
        mw = with_encoder_noise(meas, encoder_covariance(m, q, Tbb, Tfc), sw) if sw > 0 else meas
        r = identify(m, q, mw, Tbb, Tfc, preconditioner=weighted(), params=sel)
        fits["weighted"] = (r.x, r.corr * np.outer(r.std[list(r.params)], r.std[list(r.params)]), sw)
        fits["reprojection"] = (rr.x, rr.covariance, sq)
        for name, (x, C, s_q) in fits.items():
            a = acc[name]
            for tag, at_true, sig in (("m", True, 0.0), ("r", False, s_q)):
                dp, dr = errors(c, x, at_true_q=at_true)
                u = predict_pose_uncertainty(m, c.q_ver_true if at_true else c.q_ver, x, Tbb, Tfc, sel.kept, C,
                                             encoder_sigma_rad=sig)
                a["ep_" + tag] += list(np.sum(dp**2, axis=1))
                a["sp_" + tag] += list(u.position_m**2)
                a["er_" + tag] += list(np.sum(dr**2, axis=1))
                a["sr_" + tag] += list(u.rotation_rad**2)
                if at_true:
                    _, J = m.jacobian(c.q_ver_true, x, Tbb, Tfc, cols=list(sel.kept))
                    stacked[name].append((np.concatenate([dp, dr], axis=1), J, C))
                    if args.robot.startswith("ur"):
                        flipped[name].append(_flipped_wrist(c, x, C, sel.kept))
        # Cramér–Rao at the reprojection estimate, true noise levels
        Ccrb = information_covariance(m, q, meas, Tbb, Tfc, sel.kept, rr.x, pixel_sigma_px=c.pixel_noise_px,
                                      encoder_sigma_rad=c.world.encoder_noise_rad)
        u = predict_pose_uncertainty(m, c.q_ver_true, rr.x, Tbb, Tfc, sel.kept, Ccrb)
        crb["sp"] += list(u.position_m**2)
        crb["sr"] += list(u.rotation_rad**2)
        up = predict_pose_uncertainty(m, c.q_ver_true, rr.x, Tbb, Tfc, sel.kept, rr.covariance)
        crb["pred_p"] += list(up.position_m**2)
        crb["pred_r"] += list(up.rotation_rad**2)
        a = acc["reprojection"]
        print(f"seed {seed}: reprojection model error {np.sqrt(np.mean(a['ep_m'][-30:])) * 1e6:.2f} µm / "
              f"{np.sqrt(np.mean(a['er_m'][-30:])) * 1e6:.1f} µrad rms, predicted {np.sqrt(np.mean(a['sp_m'][-30:])) * 1e6:.2f} "
              f"µm / {np.sqrt(np.mean(a['sr_m'][-30:])) * 1e6:.1f} µrad; pixel noise {c.pixel_noise_px:.4f} px, "
              f"sigma_q {sq * 1e6:.2f} µrad", flush=True)
    rt = lambda v: float(np.sqrt(np.mean(v)))  # noqa: E731
    print(f"\nAchieved / predicted camera-pose error, {args.seeds} seeds x 30 independent verification views "
          f"({args.robot}, {args.shots} rendered identification shots):\n")
    print(f"{'mode':<14}{'model pos µm':>14}{'pred':>8}{'ratio':>7}{'model rot µrad':>16}{'pred':>8}{'ratio':>7}"
          f"{'at reading pos':>16}{'pred':>8}{'ratio':>7}{'rot ratio':>10}{'z pos':>7}{'z rot':>7}")
    ok = ok_z = True
    for name in modes:
        a = acc[name]
        rows = [(rt(a["ep_m"]), rt(a["sp_m"])), (rt(a["er_m"]), rt(a["sr_m"])), (rt(a["ep_r"]), rt(a["sp_r"])),
                (rt(a["er_r"]), rt(a["sr_r"]))]
        ratios = [e / p for e, p in rows]
        ok &= all(0.8 <= r <= 1.25 for r in ratios)
        # z: each view's model error in units of its own predicted sigma, RMS over all views (1 when the
        # stated uncertainty holds; views far from the identification's workspace do not dominate it)
        zp = rt(np.array(a["ep_m"]) / np.array(a["sp_m"]))
        zr = rt(np.array(a["er_m"]) / np.array(a["sr_m"]))
        ok_z &= 0.8 <= zp <= 1.25 and 0.8 <= zr <= 1.25
        print(f"{name:<14}{rows[0][0] * 1e6:>14.2f}{rows[0][1] * 1e6:>8.2f}{ratios[0]:>7.2f}{rows[1][0] * 1e6:>16.1f}"
              f"{rows[1][1] * 1e6:>8.1f}{ratios[1]:>7.2f}{rows[2][0] * 1e6:>16.2f}{rows[2][1] * 1e6:>8.2f}"
              f"{ratios[2]:>7.2f}{ratios[3]:>10.2f}{zp:>7.2f}{zr:>7.2f}")
    print("\nThe same, accounting for the views of a seed sharing one estimation error (stacked chi-square over the "
          "seeds; the pooled rotation ratio against its spread when the stated covariance is right, Monte Carlo):\n")
    print(f"{'mode':<14}{'chi2 rot/dof':>14}{'p':>7}{'chi2 all/dof':>16}{'p':>7}{'pooled rot':>12}{'if right: median':>18}"
          f"{'90 % range':>14}{'P(>=)':>8}")
    ok_chi = True
    for name in modes:
        (cr, kr), (ca, ka) = _stacked_chi2(stacked[name], slice(3, 6)), _stacked_chi2(stacked[name], slice(0, 6))
        pr, pa = float(chi2.sf(cr, kr)), float(chi2.sf(ca, ka))
        ok_chi &= pr > 0.01 and pa > 0.01
        obs, mc = _pooled_spread(stacked[name], slice(3, 6), np.random.default_rng(0))
        print(f"{name:<14}{f'{cr:.0f}/{kr}':>14}{pr:>7.2f}{f'{ca:.0f}/{ka}':>16}{pa:>7.2f}{obs:>12.2f}"
              f"{np.median(mc):>18.2f}{f'{np.percentile(mc, 5):.2f}-{np.percentile(mc, 95):.2f}':>14}"
              f"{np.mean(mc >= obs):>8.3f}")
        heavy = _heaviest_seed(stacked[name], slice(3, 6))
        print(f"{'':<14}the heaviest seed carries {heavy[1] * 100:.0f} % of the predicted rotation variance "
              f"(seed {heavy[0]}); without it the pooled rotation ratio is {heavy[2]:.2f}")
    if any(flipped.values()):
        print("\nThe other wrist branch (the verification views with q4 + pi, -q5, q6 + pi; far from every "
              "identification view):\n")
        print(f"{'mode':<14}{'rot ratio':>10}{'if right: 90 %':>16}{'z rot':>7}{'chi2 rot/dof':>14}{'p':>7}"
              f"{'pos ratio':>11}{'z pos':>7}")
        for name in modes:
            obs, mc = _pooled_spread(flipped[name], slice(3, 6), np.random.default_rng(1))
            obs_p, _ = _pooled_spread(flipped[name], slice(0, 3), np.random.default_rng(1), n=1)
            cr, kr = _stacked_chi2(flipped[name], slice(3, 6))
            ok_chi &= float(chi2.sf(cr, kr)) > 0.01
            zs = []
            for blk in (slice(3, 6), slice(0, 3)):
                zz = [np.sum(e[:, blk] ** 2, 1) / np.einsum("vij,jk,vik->v", J[:, blk, :], C, J[:, blk, :])
                      for e, J, C in flipped[name]]
                zs.append(float(np.sqrt(np.mean(np.concatenate(zz)))))
            print(f"{name:<14}{obs:>10.2f}{f'{np.percentile(mc, 5):.2f}-{np.percentile(mc, 95):.2f}':>16}{zs[0]:>7.2f}"
                  f"{f'{cr:.0f}/{kr}':>14}{float(chi2.sf(cr, kr)):>7.2f}{obs_p:>11.2f}{zs[1]:>7.2f}")
    a = acc["reprojection"]
    print(f"\nCramér–Rao bound (pixel noise measured on the renders {np.mean(px_noise):.4f} px per axis, "
          f"encoder 10 µrad; the reprojection mode estimated {np.mean(sig_q_est) * 1e6:.2f} µrad on average):")
    print(f"  position: CRB {rt(crb['sp']) * 1e6:.2f} µm; reprojection predicted {rt(crb['pred_p']) * 1e6:.2f} µm "
          f"({rt(crb['pred_p']) / rt(crb['sp']):.3f}x), achieved {rt(a['ep_m']) * 1e6:.2f} µm "
          f"({rt(a['ep_m']) / rt(crb['sp']):.3f}x)")
    print(f"  rotation: CRB {rt(crb['sr']) * 1e6:.1f} µrad; reprojection predicted {rt(crb['pred_r']) * 1e6:.1f} µrad "
          f"({rt(crb['pred_r']) / rt(crb['sr']):.3f}x), achieved {rt(a['er_m']) * 1e6:.1f} µrad "
          f"({rt(a['er_m']) / rt(crb['sr']):.3f}x)")
    within = abs(rt(crb["pred_p"]) / rt(crb["sp"]) - 1) <= 0.1 and abs(rt(a["ep_m"]) / rt(crb["sp"]) - 1) <= 0.1
    print(f"targets: achieved/predicted in [0.8, 1.25] for every mode: pooled RMS ratios {'met' if ok else 'NOT met'}, "
          f"per-view z {'met' if ok_z else 'NOT met'}; stacked chi-square p > 0.01 {'met' if ok_chi else 'NOT met'}; "
          f"reprojection within 10 % of the CRB (predicted and achieved position): {'met' if within else 'NOT met'}")
    return 0


def _flipped_wrist(c, x, C, params):
    """(model errors (V, 6), J (V, 6, k), C) at the case's verification views with the UR wrist
    flipped (q4 + pi, -q5, q6 + pi, wrapped to [-pi, pi)), true joint values."""
    from calib.se3 import R_to_rotvec

    qf = c.q_ver_true.copy()
    qf[:, 3] += np.pi
    qf[:, 4] = -qf[:, 4]
    qf[:, 5] += np.pi
    qf = (qf + np.pi) % (2 * np.pi) - np.pi
    Tp, J = c.model.jacobian(qf, x, c.he.T_board_base, c.he.T_flange_camera, cols=list(params))
    Tt = np.stack([c.world.true_T_board_camera(q) for q in qf])
    dr = np.array([R_to_rotvec(Tp[i, :3, :3] @ Tt[i, :3, :3].T) for i in range(len(qf))])
    return np.concatenate([Tp[:, :3, 3] - Tt[:, :3, 3], dr], axis=1), J, C


def _stacked_chi2(per_seed, blk: slice) -> tuple[float, int]:
    """Sum over seeds of e^T (J C J^T)^+ e of the stacked errors (rows blk of every view) and the
    sum of the ranks: chi-square distributed with that many dof when C is right."""
    tot, dof = 0.0, 0
    for e, J, C in per_seed:
        A = J[:, blk, :].reshape(-1, J.shape[2])
        w, V = np.linalg.eigh(A @ C @ A.T)
        keep = w > w.max() * 1e-10
        proj = V[:, keep].T @ e[:, blk].reshape(-1)
        tot += float(np.sum(proj**2 / w[keep]))
        dof += int(keep.sum())
    return tot, dof


def _pooled_spread(per_seed, blk: slice, rng, n: int = 4000) -> tuple[float, np.ndarray]:
    """(observed pooled RMS ratio, n draws of it with the errors drawn from the stated covariances)."""
    num, den, obs = np.zeros(n), 0.0, 0.0
    for e, J, C in per_seed:
        L = np.linalg.cholesky(0.5 * (C + C.T) + 1e-30 * np.eye(len(C)))
        d = np.einsum("vik,rk->rvi", J[:, blk, :], rng.standard_normal((n, len(C))) @ L.T)
        num += np.sum(d**2, axis=(1, 2))
        den += float(np.einsum("vij,jk,vik->", J[:, blk, :], C, J[:, blk, :]))
        obs += float(np.sum(e[:, blk] ** 2))
    return float(np.sqrt(obs / den)), np.sqrt(num / den)


def _heaviest_seed(per_seed, blk: slice) -> tuple[int, float, float]:
    """(index of the seed with the largest share of the predicted variance, that share, the pooled
    ratio without it)."""
    var = [float(np.einsum("vij,jk,vik->", J[:, blk, :], C, J[:, blk, :])) for _, J, C in per_seed]
    err = [float(np.sum(e[:, blk] ** 2)) for e, _, _ in per_seed]
    i = int(np.argmax(var))
    rest = float(np.sqrt((sum(err) - err[i]) / (sum(var) - var[i])))
    return i, var[i] / sum(var), rest


if __name__ == "__main__":
    raise SystemExit(main())
