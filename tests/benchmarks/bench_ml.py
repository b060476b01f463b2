"""Identification modes side by side, against FIGAROH and scipy, on the simulator (issue 12).

Per arm and seed: a fresh simulated world, N identification shots (rendered 1920x1080 images,
detected as the station does: ChArUco + refinement + PnP; --synthetic: simulated detections with
the renders' pixel noise, much faster) and 30 verification views planned independently (own random
stream). Every method gets the same joint readings and PnP poses; reprojection also the corners.
Errors against the simulator's TRUTH on the 30 verification views, two definitions side by side:
"at readings" = mean over views of the camera pose predicted at the joint READINGS (what a
calibrated cell delivers: it includes the readings' own encoder noise, ~7 µm / 24 µrad on the
UR5e, which the row "(truth at the readings: the floor)" — the true robot fed the readings —
measures); "at true q" = predicted at the TRUE joint values: the model's own error, the one a
calibration can be judged by. "reproj" = RMS over the verification views' corners (simulated
detections at the true pose) against their projection with the pose predicted at the readings.
Times: the identification alone (after detection and Shah's guess, which FIGAROH's timed part
excludes too: its least-squares fits with every outlier round; its whole solve() call is printed
beside), medians of 3 runs per seed, median over seeds.

Methods: Shah (hand-eye-world on nominal kinematics, the seed's baseline); the combined model
with standard / spherical (the seed's deltas), weighted (the station's default for images:
PnP covariances + the encoder noise estimated from the residuals), reprojection (maximum
likelihood on the corner pixels, joint readings as errors in variables); scipy least_squares on
the weighted residual with the same analytic Jacobian and x_scale="jac"; FIGAROH (when installed:
``pip install -e '.[bench]'``) on the same PnP poses and nominal URDF.

    .venv/bin/python tests/benchmarks/bench_ml.py [--seeds 10] [--robots ur5e,iiwa7] [--shots 20]
        [--long-shots 60] [--long-seeds 10] [--synthetic] [--skip-intrinsics] [--skip-timing]
        [--skip-seed-claims] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _simbench import errors, make_case


def _fit_all(c, with_figaroh: bool):
    """{method: (x or predictor, identification time s)} for one case."""
    from scipy.optimize import least_squares

    from calib.identify import identify
    from calib.precondition import spherical, standard, weighted
    from calib.reprojection import identify_reprojection
    from calib.variance import encoder_sigma_unit_variance
    from station.calibrate import encoder_covariance, estimate_encoder_sigma, with_encoder_noise

    m, q, meas, he, sel = c.model, c.q, c.meas, c.he, c.sel
    Tbb, Tfc = he.T_board_base, he.T_flange_camera
    out = {"Shah HEW (nominal)": (m.zeros(), 0.0)}
    for name, pre in (("standard", standard()), ("spherical", spherical())):
        t = time.perf_counter()
        r = identify(m, q, meas, Tbb, Tfc, preconditioner=pre, params=sel)
        out[name] = (r.x, time.perf_counter() - t)
    def weighted_mode():  # the station's weighted mode: encoder noise estimated, then the fit
        sw, fw = encoder_sigma_unit_variance(m, q, meas, Tbb, Tfc, weighted(), sel)
        mw = with_encoder_noise(meas, encoder_covariance(m, q, Tbb, Tfc), sw) if sw > 0 else meas
        # the station takes the estimate's last fit as the weighted fit (the same covariances)
        rw = fw if fw.success else identify(m, q, mw, Tbb, Tfc, preconditioner=weighted(), params=sel)
        return mw, rw

    wall, cpu = [], []
    for _ in range(3):  # median of 3 (the first, cold, call included), as FIGAROH's solver below
        t, tc = time.perf_counter(), time.process_time()
        mw, rw = weighted_mode()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - tc)
    out["weighted"] = (rw.x, float(np.median(wall)))
    # CPU time too: on a loaded machine a few-ms job's wall time is mostly waiting for the core
    out["_weighted_cpu"] = (None, float(np.median(cpu)))
    out["_weighted_bisection"] = (None, _time(lambda: estimate_encoder_sigma(m, q, meas, Tbb, Tfc, weighted(), sel), reps=1))
    t = time.perf_counter()
    rr = identify_reprojection(m, q, meas, Tbb, Tfc, params=sel)
    out["reprojection"] = (rr.x, time.perf_counter() - t)
    # scipy least_squares: the same weighted residual and analytic Jacobian, x_scale="jac"
    pre = weighted()
    cols = list(sel.kept)

    def full(z):
        x = m.zeros()
        x[cols] = z
        return x

    def fun(z):
        return pre.delta(m.predict(q, full(z), Tbb, Tfc), mw).ravel()

    def jac(z):
        T, J = m.jacobian(q, full(z), Tbb, Tfc, cols=cols)
        _, Jf = pre.residual(T, mw)
        return (Jf @ J).reshape(-1, len(cols))

    t = time.perf_counter()
    ls = least_squares(fun, np.zeros(len(cols)), jac=jac, x_scale="jac", method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    out["scipy least_squares (weighted, analytic J)"] = (full(ls.x), time.perf_counter() - t + 0.0)
    out["_scipy_excl_sigma"] = (None, time.perf_counter() - t)
    out["_weighted_solve_only"] = (None, _time(lambda: identify(m, q, mw, Tbb, Tfc, preconditioner=weighted(), params=sel)))
    if with_figaroh:
        from _figaroh import FigarohFit

        w = c.world
        with contextlib.redirect_stdout(io.StringIO()):
            f = FigarohFit(w.urdf_path, w.base_frame, w.flange_frame, m.joint_names, q, meas.T_board_camera)
        # like for like: its least-squares fits (every outlier round) against our identification; its
        # solve() call as a whole (frame guess, fits, evaluation, provenance, report) beside it
        fw_wall, fw_cpu = f.time_solver(3)
        out["FIGAROH"] = (f, fw_wall)
        out["_figaroh_cpu"] = (None, fw_cpu)
        out["_figaroh_solve_call"] = (None, f.solve_s)
        out["_figaroh_fits"] = (None, float(f.fits))
    out[FLOOR] = (_TruthAtReadings(c.world), 0.0)
    return out


FLOOR = "(truth at the readings: the floor)"


class _TruthAtReadings:
    """The simulator's TRUE kinematics evaluated at the joint readings: what a perfect model
    delivers when it is fed the readings (its error is the readings' own encoder noise)."""

    def __init__(self, world) -> None:
        self.world = world

    def predict(self, q):
        return np.stack([self.world.true_T_board_camera(qi) for qi in q])


def _time(fn, reps: int = 3) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _metrics(c, x, rng) -> dict[str, float]:
    from calib.metrics import project
    from calib.se3 import inv
    from mocks.corners import detect_corners

    if hasattr(x, "predict"):  # FIGAROH
        Tp, Tt = x.predict(c.q_ver), x.predict(c.q_ver_true)
        dp, dpt = Tp[:, :3, 3] - c.T_ver[:, :3, 3], Tt[:, :3, 3] - c.T_ver[:, :3, 3]
        from calib.se3 import R_to_rotvec

        dr = np.array([R_to_rotvec(Tp[i, :3, :3] @ c.T_ver[i, :3, :3].T) for i in range(len(Tp))])
        drt = np.array([R_to_rotvec(Tt[i, :3, :3] @ c.T_ver[i, :3, :3].T) for i in range(len(Tt))])
    else:
        dp, dr = errors(c, x)
        dpt, drt = errors(c, x, at_true_q=True)
        Tp = c.model.predict(c.q_ver, x, c.he.T_board_base, c.he.T_flange_camera)
    sq, n = 0.0, 0
    P = c.world.board.corners_board()
    for i, qt in enumerate(c.q_ver_true):
        ids, px = c.extra.setdefault(("det", i), detect_corners(c.world, qt, rng))
        e = project(c.world.camera, Tp[i], P[ids]) - px
        sq += float(np.sum(e * e))
        n += len(ids)
    del inv
    return {"pos": float(np.mean(np.linalg.norm(dp, axis=1))), "rot": float(np.mean(np.linalg.norm(dr, axis=1))),
            "model_pos": float(np.mean(np.linalg.norm(dpt, axis=1))), "model_rot": float(np.mean(np.linalg.norm(drt, axis=1))),
            "reproj": float(np.sqrt(sq / n)), "worst": float(np.max(np.linalg.norm(dp, axis=1)))}


def run_block(robot: str, seeds: int, shots: int, render: bool, with_figaroh: bool):
    rows: dict[str, dict[str, list[float]]] = {}
    times: dict[str, list[float]] = {}
    for seed in range(seeds):
        c = make_case(robot, seed, shots, render=render)
        rng = np.random.default_rng([seed, 31])
        fits = _fit_all(c, with_figaroh)
        for name, (x, dt) in fits.items():
            times.setdefault(name, []).append(dt)
            if name.startswith("_"):
                continue
            met = _metrics(c, x, rng)
            r = rows.setdefault(name, {k: [] for k in met})
            for k, v in met.items():
                r[k].append(v)
        line = "  ".join(f"{n.split(' ')[0]} {rows[n]['pos'][-1] * 1e6:.1f}" for n in rows)
        print(f"  {robot} seed {seed} ({shots} shots, pixel noise {c.pixel_noise_px:.4f} px): position µm  {line}", flush=True)
    return rows, times


def print_block(title: str, rows, times) -> None:
    print(f"\n{title}\n")
    print("  at readings: the camera pose predicted at the verification views' joint READINGS (what a")
    print("  calibrated cell delivers; includes those readings' own encoder noise, see the floor row);")
    print("  at true q: predicted at the TRUE joint values (the model's own error). Both against the truth.")
    print(f"{'':<44}{'--- at readings ---':>26}{'--- at true q ---':>21}")
    print(f"{'method':<44}{'position µm':>12}{'rotation µrad':>14}{'pos. µm':>10}{'rot. µrad':>11}{'reproj px':>10}"
          f"{'worst µm':>10}{'vs Shah':>9}{'ident s':>10}")
    base = np.mean(rows["Shah HEW (nominal)"]["pos"])
    for name, r in rows.items():
        t = np.median(times[name]) if name in times else float("nan")
        ts = "—" if name.startswith(("Shah", "(")) else f"{t:.4f}"
        print(f"{name:<44}{np.mean(r['pos']) * 1e6:>12.2f}{np.mean(r['rot']) * 1e6:>14.1f}{np.mean(r['model_pos']) * 1e6:>10.2f}"
              f"{np.mean(r['model_rot']) * 1e6:>11.1f}{np.mean(r['reproj']):>10.4f}{np.mean(r['worst']) * 1e6:>10.1f}"
              f"{base / np.mean(r['pos']):>8.1f}x{ts:>10}")


def verdicts(robot: str, shots: int, rows, times, with_figaroh: bool) -> list[str]:
    out = []
    mean = lambda n, k: float(np.mean(rows[n][k]))  # noqa: E731
    med = lambda n: float(np.median(times[n]))  # noqa: E731
    default = "weighted"
    if with_figaroh:
        for tag, kp, kr in (("at readings", "pos", "rot"), ("at true q", "model_pos", "model_rot")):
            fp, fr = mean("FIGAROH", kp), mean("FIGAROH", kr)
            dp, dr = mean(default, kp), mean(default, kr)
            out.append(f"{robot} {shots} shots: default ({default}) <= FIGAROH ({tag}) in position {dp * 1e6:.2f} vs "
                       f"{fp * 1e6:.2f} µm: {'met' if dp <= fp else 'NOT met'}; rotation {dr * 1e6:.1f} vs "
                       f"{fr * 1e6:.1f} µrad: {'met' if dr <= fr else 'NOT met'}")
        ours, theirs, call = med(default), med("FIGAROH"), med("_figaroh_solve_call")
        out.append(f"{robot} {shots} shots: identification {ours * 1e3:.1f} ms (weighted incl. the encoder-noise "
                   f"estimate; {med('_weighted_solve_only') * 1e3:.1f} ms for one weighted solve) vs FIGAROH's "
                   f"least-squares fits {theirs * 1e3:.0f} ms ({np.median(times['_figaroh_fits']):.0f} fit(s), "
                   f"outlier rounds included): {theirs / ours:.0f}x faster ({'met' if theirs / ours >= 10 else 'NOT met'},"
                   f" target >= 10x; wall time, medians of 3 runs each, neither side's initial guess or parameter "
                   f"selection timed); CPU time {med('_weighted_cpu') * 1e3:.1f} vs {med('_figaroh_cpu') * 1e3:.0f} ms: "
                   f"{med('_figaroh_cpu') / med('_weighted_cpu'):.0f}x; its whole solve() call {call * 1e3:.0f} ms "
                   f"({call / ours:.0f}x)")
    sc = "scipy least_squares (weighted, analytic J)"
    out.append(f"{robot} {shots} shots: weighted solve {med('_weighted_solve_only') * 1e3:.2f} ms vs scipy "
               f"least_squares with the same analytic Jacobian {med('_scipy_excl_sigma') * 1e3:.2f} ms "
               f"({med('_scipy_excl_sigma') / med('_weighted_solve_only'):.1f}x); accuracy "
               f"{mean('weighted', 'pos') * 1e6:.2f} vs {mean(sc, 'pos') * 1e6:.2f} µm")
    others = [n for n in rows if n not in ("reprojection", "Shah HEW (nominal)", FLOOR)]
    for k, label in (("pos", "position at readings"), ("rot", "rotation at readings"),
                     ("model_pos", "position at true q"), ("model_rot", "rotation at true q"),
                     ("reproj", "reprojection")):
        best = min(others, key=lambda n, k=k: mean(n, k))
        a, b = mean("reprojection", k), mean(best, k)
        unit = 1 if k == "reproj" else 1e6
        # paired over the seeds (same worlds, same shots): is the difference larger than its noise?
        d = np.asarray(rows["reprojection"][k]) / np.asarray(rows[best][k]) - 1.0
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
        sig = ("too few seeds to tell" if d.size < 5 else "significant" if abs(float(np.mean(d))) > 2 * se
               else "not significant: a tie within the seeds' noise")
        out.append(f"{robot} {shots} shots: reprojection <= every other mode in {label}: "
                   f"{'met' if a <= b else 'NOT met'} ({a * unit:.4g} vs best other, {best}, {b * unit:.4g}: "
                   f"{100 * (a / b - 1):+.2f} %; paired per seed {100 * float(np.mean(d)):+.2f} ± {100 * se:.2f} % (SE), "
                   f"better on {int(np.sum(d < 0))}/{d.size} seeds, {sig})")
    shah = mean("Shah HEW (nominal)", "pos")
    out.append(f"{robot} {shots} shots: the seed's claims as ratios (at readings): combined (standard) vs Shah-only "
               f"position {shah / mean('standard', 'pos'):.1f}x better (talk: 2.9x); spherical vs standard "
               f"{mean('standard', 'pos') / mean('spherical', 'pos'):.2f}x (talk: 1.73x better); best mode "
               f"(reprojection) vs Shah {shah / mean('reprojection', 'pos'):.1f}x, vs spherical "
               f"{mean('spherical', 'pos') / mean('reprojection', 'pos'):.2f}x")
    if shots >= 60:
        mp, mm = mean("reprojection", "pos"), mean("reprojection", "model_pos")
        fl = mean(FLOOR, "pos")
        out.append(f"{robot} {shots} shots: reprojection <= 4 µm mean held-out position error against the truth: "
                   f"the model's error (predicted at the TRUE joint values of the verification views) {mm * 1e6:.2f} µm: "
                   f"{'met' if mm <= 4e-6 else 'NOT met'}; at the joint READINGS {mp * 1e6:.2f} µm: "
                   f"{'met' if mp <= 4e-6 else 'NOT met'} — the readings' own encoder noise alone gives "
                   f"{fl * 1e6:.2f} µm there (the true robot at the readings), which no model removes")
    return out


def intrinsics_block(seeds: int, shots: int, render: bool) -> list[str]:
    from calib.camera import CameraModel
    from calib.handeye import shah
    from calib.observations import Detection, estimate_pose
    from calib.precondition import Measurements
    from calib.reprojection import ReprojectionOptions, identify_reprojection
    from station.ml import default_intrinsics_prior

    e = {"true": [], "wrong": [], "refined": []}
    for seed in range(seeds):
        c = make_case("ur5e", seed, shots, render=render)
        w, m, q = c.world, c.model, c.q
        K = w.camera.K.copy()
        K[0, 0] *= 1.01
        K[1, 1] *= 1.01
        K[0, 2] += 3.0
        K[1, 2] -= 3.0
        bad = CameraModel(w.camera.width, w.camera.height, K, w.camera.dist)
        T = np.stack([estimate_pose(Detection(np.asarray(i, np.int32), px), bad, w.board).T_board_camera
                      for i, px in c.meas.corners])
        mb = Measurements(T, corners=c.meas.corners, camera=bad, board_points=c.meas.board_points)
        hb = shah(m.fk_base_flange(q), T)
        r_true = identify_reprojection(m, q, c.meas, c.he.T_board_base, c.he.T_flange_camera, params=c.sel)
        r_bad = identify_reprojection(m, q, mb, hb.T_board_base, hb.T_flange_camera)
        t = time.perf_counter()
        r_ref = identify_reprojection(m, q, mb, hb.T_board_base, hb.T_flange_camera,
                                      options=ReprojectionOptions(intrinsics=default_intrinsics_prior(bad)))
        dt = time.perf_counter() - t
        e["true"].append([np.mean(np.linalg.norm(v, axis=1)) for v in errors(c, r_true.x)])
        e["wrong"].append([np.mean(np.linalg.norm(v, axis=1)) for v in errors(c, r_bad.x, hb.T_board_base, hb.T_flange_camera)])
        e["refined"].append([np.mean(np.linalg.norm(v, axis=1)) for v in errors(c, r_ref.x, hb.T_board_base, hb.T_flange_camera)])
        print(f"  intrinsics seed {seed}: true {e['true'][-1][0] * 1e6:.2f} µm, wrong {e['wrong'][-1][0] * 1e6:.0f} µm, "
              f"refined {e['refined'][-1][0] * 1e6:.2f} µm ({dt:.2f} s)", flush=True)
    t, b, r = (np.mean(e[k], axis=0) for k in ("true", "wrong", "refined"))
    ok = r[0] <= 1.2 * t[0] and r[1] <= 1.2 * t[1]
    return [f"--refine-intrinsics from 1 % focal / 3 px principal point off, UR5e {shots} shots x {seeds} seeds: held-out "
            f"position {r[0] * 1e6:.2f} µm / rotation {r[1] * 1e6:.1f} µrad against {t[0] * 1e6:.2f} µm / {t[1] * 1e6:.1f} "
            f"µrad with the true intrinsics ({r[0] / t[0]:.3f}x / {r[1] / t[1]:.3f}x; target <= 1.2x: "
            f"{'met' if ok else 'NOT met'}); without refinement {b[0] * 1e6:.0f} µm / {b[1] * 1e6:.0f} µrad"]


def seed_claims_block(seeds: int, robot: str = "kr6_r900") -> list[str]:
    """The talk's spherical-vs-standard comparison under the talk's own conditions: a 6-axis KUKA
    (the KR6 R900 fixture), 20 shots of one plan split 15 identification / 5 verification, Shah's
    hand-eye-world start from the identification shots, the position error of the 5 verification
    shots against their PnP poses (the only reference on a real cell, as in the talk) and against
    the simulator's truth; simulated detections at the renders' pixel noise and at noisier,
    real-camera-like levels, and PnP through intrinsics off by 1 % in focal length and 3 px in
    principal point (a real cell's largest error, which biases the PnP distance: what a weighting
    that trusts the line of sight less than the directions across it could profit from). Both
    readings of the talk's rotation rows: L x MRP (as in its standard delta) and L x the rotation
    angle (its "Euler angles", 4x the MRP's weight: lever 4 L)."""
    from calib.camera import CameraModel
    from calib.handeye import shah
    from calib.identify import identify, select_identifiable
    from calib.model import KinematicModel
    from calib.observations import Detection, estimate_pose
    from calib.precondition import DEFAULT_L, Measurements, spherical, standard
    from mocks.corners import RENDER_PIXEL_SIGMA_PX, detect_corners
    from mocks.world import SimWorld

    pres = {"standard": standard(), "spherical": spherical(), "spherical (L x angle)": spherical(4 * DEFAULT_L)}
    out = []
    for spx, dfocal, dpp in ((RENDER_PIXEL_SIGMA_PX, 0.0, 0.0), (0.05, 0.0, 0.0), (0.15, 0.0, 0.0),
                             (RENDER_PIXEL_SIGMA_PX, 0.01, 3.0)):
        e: dict[str, list[tuple[float, float]]] = {n: [] for n in ["Shah", *pres]}
        aniso = []
        for seed in range(seeds):
            w = SimWorld.create(robot, seed)
            K = w.camera.K.copy()  # the intrinsics PnP uses (off by dfocal, dpp px when asked)
            K[0, 0] *= 1.0 + dfocal
            K[1, 1] *= 1.0 + dfocal
            K[0, 2] += dpp
            K[1, 2] -= dpp
            cam = CameraModel(w.camera.width, w.camera.height, K, w.camera.dist)
            m = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
            rng = np.random.default_rng([seed, 99])
            qt = w.views(20, rng)
            q = np.stack([w.encoder_reading(x, rng) for x in qt])
            poses = []
            for x in qt:
                ids, px = detect_corners(w, x, rng, spx)
                poses.append(estimate_pose(Detection(ids.astype(np.int32), px), cam, w.board))
            T = np.stack([p.T_board_camera for p in poses])
            for p in poses:  # PnP position noise along / across the line from the board origin
                u = p.T_board_camera[:3, 3] / np.linalg.norm(p.T_board_camera[:3, 3])
                rad = float(u @ p.cov[:3, :3] @ u)
                aniso.append(np.sqrt((np.trace(p.cov[:3, :3]) - rad) / 2 / rad))
            Ttrue = np.stack([w.true_T_board_camera(x) for x in qt])
            ident, ver = slice(0, 15), slice(15, 20)
            he = shah(m.fk_base_flange(q[ident]), T[ident])
            sel = select_identifiable(m, q[ident], he.T_board_base, he.T_flange_camera)
            xs = {"Shah": m.zeros()}
            for name, pre in pres.items():
                xs[name] = identify(m, q[ident], Measurements(T[ident]), he.T_board_base, he.T_flange_camera,
                                    preconditioner=pre, params=sel).x
            for name, x in xs.items():
                Tp = m.predict(q[ver], x, he.T_board_base, he.T_flange_camera)
                e[name].append((float(np.mean(np.linalg.norm(Tp[:, :3, 3] - T[ver, :3, 3], axis=1))),
                                float(np.mean(np.linalg.norm(Tp[:, :3, 3] - Ttrue[ver, :3, 3], axis=1)))))
        M = {n: np.mean(v, axis=0) for n, v in e.items()}
        st = np.array(e["standard"])
        parts = []
        for name in ("spherical", "spherical (L x angle)"):
            sp = np.array(e[name])
            parts.append(f"{name} {M[name][0] * 1e6:.2f} / {M[name][1] * 1e6:.2f} µm: {M['standard'][0] / M[name][0]:.2f}x"
                         f" / {M['standard'][1] / M[name][1]:.2f}x, better on {int(np.sum(sp[:, 0] < st[:, 0]))}/{seeds}")
        out.append(f"seed claims under the talk's conditions ({robot}, 20 shots = 15 identification + 5 verification, "
                   f"{seeds} seeds, pixel noise {spx:g} px"
                   + (f", PnP intrinsics off by {dfocal:.0%} focal / {dpp:g} px principal point" if dfocal or dpp else "")
                   + f"; verification position error against PnP / against the "
                   f"truth): Shah {M['Shah'][0] * 1e6:.1f} / {M['Shah'][1] * 1e6:.1f} µm, standard "
                   f"{M['standard'][0] * 1e6:.2f} / {M['standard'][1] * 1e6:.2f} µm (combined vs Shah "
                   f"{M['Shah'][0] / M['standard'][0]:.1f}x against PnP; talk 2.9x); spherical vs standard (talk: "
                   f"1.73x better against PnP): " + "; ".join(parts)
                   + f"; PnP position noise across / along the line from the board origin: {np.median(aniso):.2f}x (median)")
    return out


def timing_block() -> list[str]:
    from calib.handeye import shah
    from calib.identify import select_identifiable
    from calib.model import KinematicModel
    from calib.precondition import Measurements
    from calib.reprojection import identify_reprojection
    from mocks.corners import simulate_shots
    from mocks.world import SimWorld

    w = SimWorld.create("ur5e", 0)
    m = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
    rng = np.random.default_rng(5)
    shots = simulate_shots(w, w.views(200, rng), rng)
    out = []
    for N, target in ((20, 0.3), (200, 3.0)):
        sh = shots[:N]
        q = np.stack([s.q for s in sh])
        T = np.stack([s.T_pnp for s in sh])
        meas = Measurements(T, corners=tuple((s.ids, s.px) for s in sh), camera=w.camera, board_points=w.board.corners_board())
        he = shah(m.fk_base_flange(q), T)
        sel = select_identifiable(m, q, he.T_board_base, he.T_flange_camera)
        # the lambda is timed within this iteration
        t = _time(lambda: identify_reprojection(m, q, meas, he.T_board_base, he.T_flange_camera, params=sel), reps=5)  # noqa: B023
        ncorn = np.mean([len(s.ids) for s in sh])
        out.append(f"reprojection identification, {N} shots x {ncorn:.0f} corners: {t:.3f} s median of 5 "
                   f"(target <= {target:g} s: {'met' if t <= target else 'NOT met'})")
    return out


def main() -> int:
    from _figaroh import available

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--robots", default="ur5e,iiwa7")
    ap.add_argument("--shots", type=int, default=20)
    ap.add_argument("--long-shots", type=int, default=60)
    ap.add_argument("--long-seeds", type=int, default=10)
    ap.add_argument("--synthetic", action="store_true", help="simulated detections instead of rendered images")
    ap.add_argument("--skip-intrinsics", action="store_true")
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--skip-seed-claims", action="store_true",
                    help="leave out the spherical-vs-standard comparison under the talk's conditions")
    ap.add_argument("--quick", action="store_true",
                    help="a few minutes: 3 seeds per arm, 2 seeds of the long block, 3 for the intrinsics")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.long_seeds = min(args.seeds, 3), min(args.long_seeds, 2)
    fig = available()
    print(f"FIGAROH: {fig or 'not installed (pip install -e .[bench]); its rows are left out'}")
    lines: list[str] = []
    render = not args.synthetic
    blocks = [(r, args.seeds, args.shots) for r in args.robots.split(",")]
    if args.long_seeds > 0:
        blocks.append(("ur5e", args.long_seeds, args.long_shots))
    for robot, seeds, shots in blocks:
        rows, times = run_block(robot, seeds, shots, render, fig is not None)
        print_block(f"{robot}, {shots} {'rendered' if render else 'simulated-detection'} identification shots, {seeds} "
                    "seeds, 30 independent verification views each (means over seeds):", rows, times)
        lines += verdicts(robot, shots, rows, times, fig is not None)
    if not args.skip_intrinsics:
        lines += intrinsics_block(min(args.seeds, 10), args.shots, render)
    if not args.skip_seed_claims:
        lines += seed_claims_block(min(args.seeds, 10))
    if not args.skip_timing:
        lines += timing_block()
    print("\nTargets and claims:")
    for s in lines:
        print(" - " + s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
