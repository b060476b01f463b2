"""Benchmark: identification alone (calib.identify) vs SciPy least_squares with finite differences.

Problem: KUKA KR 6 R900 fixture, 30 identifiable parameters, a random truth (0.5 mm / 0.5 mrad
origins, 1.5 mrad offsets), 10 um / 20 urad pose noise and 1e-5 rad encoder noise, started from
nominal kinematics + Shah's hand-eye init. The parameter set is selected once beforehand.

  1. identify(), analytic Jacobian, 20 shots: median of >= 20 runs (target <= 20 ms);
  2. scipy.optimize.least_squares(jac="2-point") on the same residual (standard delta, same
     parameters, same start), with its default method "trf" and with "lm" (MINPACK), measured in
     the same run, interleaved: ratios (target >= 10x);
     and the honest row: least_squares with the same analytic Jacobian as identify() (the model's
     public evaluator + the preconditioner's J_f) and x_scale="jac", trf and lm: what remains is
     the solver itself (its iterations, its SVD/QR per step) and the Python around it;
  3. scaling of identify() with 20 -> 200 -> 2,000 shots (target ~linear, 2,000 <= 1 s).

Run: .venv/bin/python tests/benchmarks/bench_identify.py   (prints a table, exits 0)
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.optimize

from calib import se3
from calib.handeye import shah
from calib.identify import identify, select_identifiable
from calib.model import KinematicModel
from calib.precondition import Measurements, standard

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "fixtures" / "robots" / "kr6_r900.urdf"


def make(model: KinematicModel, N: int, seed: int):
    rng = np.random.default_rng(seed)
    xt = model.zeros()
    for i in range(model.n):
        s = 6 + 7 * i
        xt[s:s + 6] = rng.normal(0, 5e-4, 6)
        xt[s + 6] = rng.normal(0, 1.5e-3)
    Tbb = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1, 3)), rng.normal(0, 0.5, 3))
    Tfc = se3.make_T(se3.rotvec_to_R(rng.normal(0, 1, 3)), rng.normal(0, 0.05, 3))
    lo, hi = np.maximum(model.lower, -np.pi), np.minimum(model.upper, np.pi)
    q_true = lo + (hi - lo) * rng.random((N, model.n))
    T = model.predict(q_true, xt, Tbb, Tfc)
    for k in range(N):
        T[k, :3, :3] = se3.rotvec_to_R(rng.normal(0, 2e-5, 3)) @ T[k, :3, :3]
        T[k, :3, 3] += rng.normal(0, 1e-5, 3)
    q = q_true + rng.normal(0, 1e-5, q_true.shape)
    he = shah(model.fk_base_flange(q), T)
    return q, Measurements(T), he.T_board_base, he.T_flange_camera


def timed(fn, runs: int) -> tuple[float, object]:
    ts, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def scipy_fd(model, q, meas, T0b, T0c, cols, method):
    pre = standard()
    x = model.zeros()

    def fun(z):  # the same residual rows, without the J_f that identify needs and FD does not
        x[cols] = z
        return pre.delta(model.predict(q, x, T0b, T0c), meas).reshape(-1)

    return scipy.optimize.least_squares(fun, np.zeros(len(cols)), jac="2-point", method=method)


def scipy_analytic(model, q, meas, T0b, T0c, cols, method):
    """least_squares on the residual identify() minimises, with identify()'s analytic Jacobian."""
    pre = standard()
    ev = model.evaluator(q, T0b, T0c, cols)
    x = model.zeros()
    N = len(q)

    def fun(z):
        x[cols] = z
        return pre.delta(ev.poses(x), meas).reshape(-1)

    def jac(z):
        x[cols] = z
        T, Jm = ev.poses_and_jacobian(x)
        _, Jf = pre.residual(T, meas)
        return (np.asarray(Jf).reshape(N, -1, 6) @ Jm).reshape(-1, len(cols))

    return scipy.optimize.least_squares(fun, np.zeros(len(cols)), jac=jac, method=method, x_scale="jac")


def main() -> int:
    model = KinematicModel.from_urdf(URDF.read_text(), "base_link", "tool0")
    q, meas, T0b, T0c = make(model, 20, 1)
    sel = select_identifiable(model, q, T0b, T0c)
    cols = list(sel.kept)
    run_id = lambda: identify(model, q, meas, T0b, T0c, preconditioner=standard(), params=sel)  # noqa: E731
    run_lm = lambda: scipy_fd(model, q, meas, T0b, T0c, cols, "lm")  # noqa: E731
    run_trf = lambda: scipy_fd(model, q, meas, T0b, T0c, cols, "trf")  # noqa: E731
    run_alm = lambda: scipy_analytic(model, q, meas, T0b, T0c, cols, "lm")  # noqa: E731
    run_atrf = lambda: scipy_analytic(model, q, meas, T0b, T0c, cols, "trf")  # noqa: E731
    run_id(), run_lm(), run_trf(), run_alm(), run_atrf()  # warm-up
    # interleave so all see the same machine load
    t_id, t_lm, t_trf, t_alm, t_atrf = [], [], [], [], []
    for i in range(40):
        t_id.append(timed(run_id, 1)[0])
        t_alm.append(timed(run_alm, 1)[0])
        t_atrf.append(timed(run_atrf, 1)[0])
        if i % 2 == 0:
            t_lm.append(timed(run_lm, 1)[0])
            t_trf.append(timed(run_trf, 1)[0])
    res, lm, trf, alm, atrf = run_id(), run_lm(), run_trf(), run_alm(), run_atrf()
    m_id, m_lm, m_trf, m_alm, m_atrf = (statistics.median(t) for t in (t_id, t_lm, t_trf, t_alm, t_atrf))
    d_pred = 0.0
    for sp in (lm, trf, alm, atrf):
        x_sp = model.zeros()
        x_sp[cols] = sp.x
        d_pred = max(d_pred, np.abs(model.predict(q, res.x, T0b, T0c) - model.predict(q, x_sp, T0b, T0c)).max())

    rows = [("identify, analytic J (GN/LM)", 20, len(cols), m_id * 1e3, len(t_id), res.n_iter, res.cost),
            ("least_squares trf (default), 2-pt", 20, len(cols), m_trf * 1e3, len(t_trf), trf.nfev, 2 * trf.cost),
            ("least_squares lm, 2-point FD", 20, len(cols), m_lm * 1e3, len(t_lm), lm.nfev, 2 * lm.cost),
            ("least_squares trf, analytic J, x_scale=jac", 20, len(cols), m_atrf * 1e3, len(t_atrf), atrf.nfev, 2 * atrf.cost),
            ("least_squares lm, analytic J, x_scale=jac", 20, len(cols), m_alm * 1e3, len(t_alm), alm.nfev, 2 * alm.cost)]
    scale = []
    for N, runs in ((20, 21), (200, 11), (2000, 5)):
        qN, mN, bN, cN = make(model, N, 2)
        selN = select_identifiable(model, qN, bN, cN)
        # called only within this iteration
        fn = lambda: identify(model, qN, mN, bN, cN, preconditioner=standard(), params=selN)  # noqa: E731, B023
        fn()
        t, r = timed(fn, runs)
        scale.append((N, t, runs, r.n_iter, len(selN.kept)))

    print("Identification benchmark (KR 6 R900, standard delta)")
    print(f"{'method':44s} {'shots':>6s} {'params':>6s} {'median ms':>10s} {'runs':>5s} {'iters/nfev':>10s} {'cost m^2':>10s}")
    for name, N, k, ms, runs, it, cost in rows:
        print(f"{name:44s} {N:6d} {k:6d} {ms:10.2f} {runs:5d} {it:10d} {cost:10.3g}")
    r_trf, r_lm = m_trf / m_id, m_lm / m_id
    print(f"speed-up of identify over least_squares 2-point: {r_trf:.1f}x vs trf (the default method), "
          f"{r_lm:.1f}x vs lm (MINPACK) (target >= 10x)")
    print(f"honest row (same analytic Jacobian, x_scale='jac'): identify is {m_atrf / m_id:.1f}x faster than trf, "
          f"{m_alm / m_id:.1f}x than lm")
    print(f"max |prediction difference| between the solutions: {d_pred:.2g}")
    print()
    print(f"{'scaling: shots':>16s} {'params':>6s} {'median ms':>10s} {'runs':>5s} {'iters':>6s} {'us/shot':>8s} {'vs 20 shots':>12s}")
    base = scale[0][1] / scale[0][0]
    for N, t, runs, it, k in scale:
        print(f"{N:16d} {k:6d} {t * 1e3:10.2f} {runs:5d} {it:6d} {t / N * 1e6:8.1f} {t / N / base:11.2f}x")
    ok = [
        ("20 shots <= 20 ms", m_id <= 0.020),
        ("speed-up >= 10x vs trf", r_trf >= 10),
        ("speed-up >= 10x vs lm", r_lm >= 10),
        ("2,000 shots <= 1 s", scale[-1][1] <= 1.0),
    ]
    print()
    print("targets: " + "; ".join(f"{n}: {'met' if v else 'MISSED'}" for n, v in ok))
    return 0


if __name__ == "__main__":
    sys.exit(main())
