"""Report parts of the maximum-likelihood pipeline (``station.ml``): the predicted uncertainty of
the exported model per verification shot and over the workspace, the robust loss's rejections,
the noise levels the modes estimated, the refined intrinsics and their identifiability.

Called by ``station.report`` (calibration.json, report.md, uncertainty.png); works on a
``station.results.CalibrationRun`` only. Units are converted here (µm, µrad, px)."""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from station.results import CalibrationRun

MAP_POINTS = 400  # configurations of the workspace map


def ml_json(run: CalibrationRun) -> dict[str, Any]:
    """calibration.json keys: "uncertainty" (per verification shot) and "methods_details"."""
    out: dict[str, Any] = {}
    u = run.uncertainty
    if u is not None:
        rp, rr = u.ratio()
        out["uncertainty"] = {
            "source": u.source,
            "encoder_sigma_rad": u.encoder_sigma_rad,
            "achieved_over_predicted": {"position": rp, "rotation": rr,
                                        "against": "truth" if u.truth_position_m is not None else "measured poses"},
            "shots": [
                {"id": i, "predicted_position_m": float(u.predicted_position_m[k]),
                 "predicted_rotation_rad": float(u.predicted_rotation_rad[k]),
                 "model_position_m": float(u.model_position_m[k]), "model_rotation_rad": float(u.model_rotation_rad[k]),
                 "error_position_m": float(u.error_position_m[k]), "error_rotation_rad": float(u.error_rotation_rad[k]),
                 **({"truth_position_m": float(u.truth_position_m[k]), "truth_rotation_rad": float(u.truth_rotation_rad[k])}
                    if u.truth_position_m is not None and u.truth_rotation_rad is not None else {})}
                for k, i in enumerate(u.ids)
            ],
        }
        out["uncertainty_map"] = map_summary(run)
    det = {}
    for m in run.methods:
        d = m.details
        if d is None:
            continue
        rec: dict[str, Any] = {
            "rejections": [{"shot": s, "corner": c, "reason": r} for s, c, r in d.rejections],
            "noise": dict(d.noise),
            "covariance_source": d.covariance_source,
        }
        if d.pose_noise is not None:
            pn = d.pose_noise
            rec["pose_noise"] = {"sigma_position_m": pn.sigma_position_m, "sigma_rotation_rad": pn.sigma_rotation_rad,
                                 "sigma_encoder_rad": pn.sigma_encoder_rad, "L_equivalent_m": pn.L_equivalent_m,
                                 "fallback": pn.fallback or None, "notes": list(pn.notes), "description": pn.describe()}
        if d.intrinsics is not None:
            it = d.intrinsics
            K = it.camera.K
            rec["intrinsics"] = {
                "width": it.camera.width, "height": it.camera.height,
                "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                "dist": [float(v) for v in it.camera.dist],
                "refined": list(it.names), "std": dict(zip(it.names, it.std, strict=True)),
                "prior_std": dict(zip(it.names, it.prior_std, strict=True)),
                "fixed": list(it.fixed), "analysis": list(it.lines),
            }
        det[m.name] = rec
    if det:
        out["methods_details"] = det
    return out


def ml_markdown(run: CalibrationRun) -> list[str]:
    """report.md sections (markdown lines)."""
    out: list[str] = []
    u = run.uncertainty
    if u is not None:
        rp, rr = u.ratio()
        against = "the simulator's truth" if u.truth_position_m is not None else "the measured (PnP) poses"
        out += ["", "## Uncertainty of the exported model", "",
                f"Predicted 1σ (RMS) camera error at each verification shot's joint reading, from the parameter "
                f"covariance ({u.source}) plus the reading's own encoder noise ({u.encoder_sigma_rad * 1e6:.3g} µrad); "
                f"the model part alone is what the calibration leaves at the true joint values. Achieved / predicted "
                f"RMS against {against}: position {rp:.2f}, rotation {rr:.2f} (≈ 1 when the stated uncertainty holds; "
                "against PnP poses the measurement's own error adds).", "",
                "| shot | predicted position µm (model) | predicted rotation µrad (model) | error vs PnP µm / µrad |"
                + (" error vs truth µm / µrad |" if u.truth_position_m is not None else ""),
                "|---|---|---|---|" + ("---|" if u.truth_position_m is not None else "")]
        for k, i in enumerate(u.ids):
            row = (f"| {i} | {u.predicted_position_m[k] * 1e6:.2f} ({u.model_position_m[k] * 1e6:.2f}) | "
                   f"{u.predicted_rotation_rad[k] * 1e6:.1f} ({u.model_rotation_rad[k] * 1e6:.1f}) | "
                   f"{u.error_position_m[k] * 1e6:.2f} / {u.error_rotation_rad[k] * 1e6:.1f} |")
            if u.truth_position_m is not None and u.truth_rotation_rad is not None:
                row += f" {u.truth_position_m[k] * 1e6:.2f} / {u.truth_rotation_rad[k] * 1e6:.1f} |"
            out.append(row)
        out += ["", "![Predicted 1σ camera position error over the workspace](uncertainty.png)"]
    rej = [(m.name, s, c, r) for m in run.methods if m.details is not None for s, c, r in m.details.rejections]
    if run.options.robust:
        out += ["", "## Robust loss: rejected shots and corners", ""]
        out += [f"- {name}: {r}" for name, s, c, r in rej] or ["- nothing rejected by any mode"]
    noise = [(m.name, m.details) for m in run.methods if m.details is not None and m.details.noise]
    if noise:
        out += ["", "## Noise levels the maximum-likelihood modes used", ""]
        for name, d in noise:
            if d.pose_noise is not None:
                out.append(f"- {name}: {d.pose_noise.describe()}")
            else:
                lv = d.noise
                out.append(f"- {name}: corner pixels {lv.get('pixel_sigma_px', float('nan')):.4f} px, joint readings "
                           f"{lv.get('encoder_sigma_rad', float('nan')) * 1e6:.3g} µrad (1σ; estimated from the residuals "
                           "unless given)")
    for m in run.methods:
        it = m.details.intrinsics if m.details is not None else None
        if it is None:
            continue
        from calib.intrinsics import camera_block_toml
        from calib.projection import camera_theta, theta_names

        names = theta_names(it.given.dist.size)
        g, r = camera_theta(it.given), camera_theta(it.camera)
        std = dict(zip(it.names, it.std, strict=True))
        out += ["", f"## Refined intrinsics ({m.name})", "",
                "| intrinsic | given | refined | 1σ | prior 1σ |", "|---|---|---|---|---|"]
        pri = dict(zip(it.names, it.prior_std, strict=True))
        for j, n in enumerate(names):
            if n.startswith("tau"):
                continue
            st = f"{std[n]:.3g}" if n in std else ("fixed" if n in it.fixed else "not refined")
            out.append(f"| {n} | {g[j]:.6g} | {r[j]:.6g} | {st} | {pri.get(n, float('nan')):.3g} |")
        out += ["", "Identifiability of the intrinsics:", ""] + [f"- {line}" for line in it.lines]
        out += ["", "The refined camera block (paste into the station config):", "", "```toml",
                camera_block_toml(it.camera).rstrip(), "```"]
    return out


def _map_configurations(run: CalibrationRun, n: int, seed: int = 0) -> np.ndarray:
    """Joint configurations spread over the workspace of the dataset's shots: random convex
    combinations of pairs of shot configurations, plus the shots themselves."""
    Q = np.stack([s.q for s in run.used])
    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, len(Q), n), rng.integers(0, len(Q), n)
    t = rng.uniform(0.0, 1.0, (n, 1))
    return np.concatenate([Q, (1 - t) * Q[a] + t * Q[b]])


_MAPS: dict[int, tuple[weakref.ref[CalibrationRun], Any]] = {}


def uncertainty_map(run: CalibrationRun) -> Any:
    """``_uncertainty_map`` computed once per run (calibration.json's summary and uncertainty.png
    both read it)."""
    hit = _MAPS.get(id(run))
    if hit is not None and hit[0]() is run:
        return hit[1]
    m = _uncertainty_map(run)
    for k in [k for k, (ref, _) in _MAPS.items() if ref() is None]:
        del _MAPS[k]
    _MAPS[id(run)] = (weakref.ref(run), m)
    return m


def _uncertainty_map(run: CalibrationRun) -> Any:
    """The exported model's predicted model error at MAP_POINTS configurations spread over the
    workspace of the shots (``_map_configurations``): (joint values (M, n), camera positions in
    the board frame (M, 3), calib.uncertainty.PoseUncertainty, number of leading rows that are the
    shots themselves). None when the run has no uncertainty."""
    from calib.precondition import Measurements
    from calib.uncertainty import predict_pose_uncertainty
    from station.ml import method_covariance

    u = run.uncertainty
    res = run.chosen.result
    if u is None or res is None:
        return None
    shah = run.methods[0]
    Q = _map_configurations(run, MAP_POINTS)
    ident = [s for s in run.used if s.id in set(run.identification_ids)]
    covs = [s.cov for s in ident if s.cov is not None]
    meas = Measurements(np.stack([s.T_board_camera for s in ident]),
                        cov=np.stack(covs) if len(covs) == len(ident) else None)
    mode = run.options.preconditioning
    pre = None if mode in ("reprojection", "variance") else run.options.preconditioner(mode)
    C, _, _ = method_covariance(run.model, np.stack([s.q for s in ident]), meas, shah.T_board_base,
                                shah.T_flange_camera, res, pre, u.encoder_sigma_rad, run.chosen.details)
    pu = predict_pose_uncertainty(run.model, Q, run.chosen.x, shah.T_board_base, shah.T_flange_camera,
                                  res.params, C)
    P = run.model.predict(Q, run.chosen.x, shah.T_board_base, shah.T_flange_camera)[:, :3, 3]
    return Q, P, pu, len(run.used)


def map_summary(run: CalibrationRun) -> dict[str, Any] | None:
    """calibration.json's "uncertainty_map": the spread of the predicted model error over the workspace."""
    m = uncertainty_map(run)
    if m is None:
        return None
    _, _, pu, ns = m
    v, r = pu.position_m[ns:], pu.rotation_rad[ns:]
    return {"points": int(v.size), "image": "uncertainty.png",
            "position_m": {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())},
            "rotation_rad": {"min": float(r.min()), "median": float(np.median(r)), "max": float(r.max())},
            "note": "predicted model error (at the true joint values) at random joint-space blends of pairs of shots"}


def uncertainty_plot_spec(run: CalibrationRun) -> dict[str, Any] | None:
    """Plain-JSON data of uncertainty.png (``station.plotting.render_uncertainty`` draws it, in the
    plotting process): camera positions in the board frame (mm), the predicted model error (µm),
    how many leading rows are the shots and which of those are verification shots. None when the
    run has no uncertainty."""
    m = uncertainty_map(run)
    if m is None:
        return None
    _, P, pu, ns = m
    ver_ids = set(run.verification_ids)
    return {"xy_mm": (P[:, :2] * 1e3).tolist(), "position_um": (pu.position_m * 1e6).tolist(), "shots": int(ns),
            "verification": [s.id in ver_ids for s in run.used]}

