"""What ``station calibrate`` writes: corrected.urdf, calibration.json, report.md, errors.png,
report.html (``station.html_report``), and the summary table the CLI prints. Units are converted here
(µm, µrad, px, mm, deg) and nowhere else.

Works on a ``station.results.CalibrationRun``; never imports the pipeline (``station.calibrate``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calib.export import T_to_urdf_origin, corrected_urdf
from station.errors import StationError
from station.fileio import atomic_write_text, dumps, to_jsonable
from station.html_report import POSE_CONVENTION, board_pose_text, html_spec, mount_text, verdict
from station.ml_report import ml_json, ml_markdown, uncertainty_plot_spec
from station.plotting import RENDERERS, Plotter, render_errors
from station.residuals import residuals_json
from station.results import CalibrationRun, MethodResult, SplitMetrics

ROWS = (
    ("Fitness score (m²)", "fitness", 1.0, ".3e"),
    ("Average position error (µm)", "position_m", 1e6, ".2f"),
    ("Average rotation error (µrad)", "rotation_rad", 1e6, ".1f"),
    ("z-axis (optical) rotation error (µrad)", "z_rotation_rad", 1e6, ".1f"),
    ("Reprojection error (px)", "reprojection_px", 1.0, ".3f"),
)


def corrected_urdf_text(run: CalibrationRun) -> str:
    """The nominal URDF with the chosen calibration folded in (see ``calib.export``)."""
    ds = run.dataset
    return corrected_urdf(
        ds.urdf_text(),
        base_frame=ds.robot.base_frame,
        flange_frame=ds.robot.flange_frame,
        T_board_base=run.chosen.T_board_base,
        T_flange_camera=run.chosen.T_flange_camera,
        origin_corrections=run.model.origin_corrections(run.chosen.x),
        mount=run.model.mount,
    )


def named_mounts(run: CalibrationRun, m: MethodResult | None = None) -> list[tuple[str, str, np.ndarray]]:
    """The identified mounts of a method (default: the chosen one) as (label, key, T (4, 4)), named
    by the setup: eye-in-hand T_board_base and T_flange_camera; eye-to-hand T_base_camera (the
    fixed camera in the base frame), its inverse T_camera_base and T_flange_board."""
    m = run.chosen if m is None else m
    if run.model.mount == "eye-to-hand":
        from calib.se3 import inv

        return [("base → camera", "T_base_camera", inv(m.T_board_base)),
                ("camera → base", "T_camera_base", m.T_board_base),
                ("flange → board", "T_flange_board", m.T_flange_camera)]
    return [("board → base", "T_board_base", m.T_board_base), ("flange → camera", "T_flange_camera", m.T_flange_camera)]


def _fmt(m: SplitMetrics | None, attr: str, scale: float, spec: str) -> str:
    if m is None:
        return "—"
    v = getattr(m, attr) * scale
    return "—" if not np.isfinite(v) else format(v, spec)


def table_rows(run: CalibrationRun, split: str) -> list[list[str]]:
    """Rows of the seed's table for one split ("identification" | "verification" | "truth")."""
    return [
        [label] + [_fmt(getattr(m, split), attr, scale, spec) for m in run.methods]
        for label, attr, scale, spec in ROWS
        if not (split == "truth" and attr in ("fitness", "reprojection_px"))
    ]


def _pose_dict(T: np.ndarray) -> dict[str, Any]:
    xyz, rpy = T_to_urdf_origin(T)
    return {"T": T, "xyz_m": xyz, "rpy_rad": rpy}


def calibration_json(run: CalibrationRun) -> dict[str, Any]:
    """Every parameter, the metrics, exclusions, solver status, dataset fingerprint, version."""
    from station import __version__

    res = run.chosen.result
    kept = set(int(i) for i in run.identifiability.kept)
    dropped = {d.index: d.message for d in run.identifiability.dropped}
    if res is not None and set(res.params) != kept:  # the do-no-harm choice fitted a nested subset
        for i in kept - set(res.params):
            dropped[i] = "not exported: the held-out evidence does not support it (model_selection)"
        kept = set(int(i) for i in res.params)
    params = []
    for i, p in enumerate(run.model.candidates):
        unit = "rad" if run.model.angular[i] else "m"  # rotations and revolute offsets
        params.append(
            {
                "name": p.name,
                "group": p.group,
                "joint": p.joint,
                "kind": p.kind,
                "unit": unit,
                "nominal": 0.0,
                "identified": float(run.chosen.x[i]),
                "std": float(res.std[i]) if res is not None and i in kept else None,
                "status": "identified" if i in kept else "dropped",
                "reason": dropped.get(i),
            }
        )

    def method(m: MethodResult) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": m.name,
            "identification": m.identification.__dict__ if m.identification else None,
            "verification": m.verification.__dict__ if m.verification else None,
            "truth": m.truth.__dict__ if m.truth else None,
            **{key: _pose_dict(T) for _, key, T in named_mounts(run, m)},
            "x": m.x,  # the candidate vector, relative to Shah's guess (methods[0]'s transforms)
        }
        if m.result is not None:
            r = m.result
            d["solver"] = {
                "success": r.success,
                "status": int(r.status),
                "message": r.message,
                "iterations": r.n_iter,
                "cost": r.cost,
                "condition_number": r.cond,
                # residual variance: m² (standard), mixed (spherical), unit-free ~1 if the weighted
                # mode's covariances are right
                "sigma2": r.sigma2,
                "preconditioner": r.preconditioner,
                "n_equations": r.n_equations,
            }
        return d

    return {
        "format": "station.calibration/1",
        "software": {"name": "calibration-station", "version": __version__},
        "dataset": {"folder": str(run.dataset.folder), "fingerprint_sha256": run.fingerprint},
        "preconditioning": run.options.preconditioning,
        "encoder_sigma_rad": run.encoder_sigma_rad,
        "L_m": run.options.L,
        "mount": run.model.mount,
        "robot": {
            "base_frame": run.dataset.robot.base_frame,
            "flange_frame": run.dataset.robot.flange_frame,
            "joints": list(run.model.joint_names),
        },
        **{key: _pose_dict(T) for _, key, T in named_mounts(run)},
        "parameters": params,
        "n_identified": len(kept),
        "correlation": res.corr if res is not None else None,
        "shots": {
            "total": len(run.dataset.shots),
            "used": len(run.used),
            "identification_ids": list(run.identification_ids),
            "verification_ids": list(run.verification_ids),
            "excluded": [{"id": i, "reason": r} for i, r in run.excluded],
        },
        "methods": [method(m) for m in run.methods],
        "exported_method": run.chosen.name,
        # per-shot errors (m, rad, px) of the exported model and of Shah's guess, by shot id
        "residuals": residuals_json(run),
        "options": _options(run),
        "model_selection": run.selection.to_dict() if run.selection is not None else None,
        "acceptance": _acceptance(run),
        "timings_s": run.timings_s,
        **ml_json(run),  # uncertainty per verification shot, rejections, noise levels, refined intrinsics
        # the exported model on a separate, independently planned acquisition (--verify-dataset)
        "independent_verification": run.independent.to_json() if run.independent is not None else None,
    }


def _options(run: CalibrationRun) -> dict[str, Any]:
    """The run's options as given (``station report`` rebuilds the run from them)."""
    o = run.options
    return {"verify_fraction": o.verify_fraction, "seed": o.seed,
            "verify_ids": None if o.verify_ids is None else list(o.verify_ids), "L_m": o.L_m,
            "min_corners": o.min_corners, "outlier_factor": o.outlier_factor, "compare": o.compare,
            "sigma_floor_m": o.sigma_floor_m, "sigma_floor_rad": o.sigma_floor_rad,
            "encoder_sigma_rad": o.encoder_sigma_rad, "refine_intrinsics": o.refine_intrinsics, "robust": o.robust,
            "min_nested": o.min_nested}


def _acceptance(run: CalibrationRun) -> dict[str, Any]:
    """The [acceptance] thresholds (the dataset's copy or the defaults) and the exported model's
    held-out errors against them."""
    from station.config import dataset_acceptance
    from station.independent import within_tolerance

    acc, where = dataset_acceptance(run.dataset.extra, str(run.dataset.folder / "dataset.json"))
    v = run.chosen.verification
    within = None if v is None else bool(v.position_m <= acc.max_position_error_m and v.rotation_rad <= acc.max_rotation_error_rad)
    iv = run.independent
    ind = None if iv is None else within_tolerance(iv, acc.max_position_error_m, acc.max_rotation_error_rad)
    return {"thresholds": acc.to_dict(), "from": where, "held_out_within_tolerance": within,
            "independent_within_tolerance": ind}


def calibration_json_light(run: CalibrationRun) -> dict[str, Any]:
    """What ``station.html_report.verdict`` reads of calibration.json: methods' metrics, the
    exported method and the acceptance, without the per-shot work."""
    def split(m: SplitMetrics | None) -> dict[str, Any] | None:
        return None if m is None else dict(m.__dict__)

    iv = run.independent
    return {"methods": [{"name": m.name, "identification": split(m.identification),
                         "verification": split(m.verification), "truth": split(m.truth)} for m in run.methods],
            "exported_method": run.chosen.name, "acceptance": _acceptance(run),
            "independent_verification": None if iv is None else {"summary": iv.summary(),
                                                                  "dataset": {"folder": iv.folder}}}


def report_markdown(run: CalibrationRun, plot: bool = True) -> str:
    """An operator-readable report: what was used, the seed's table, parameters, exclusions;
    plot: link errors.png (written beside it by ``write_outputs``)."""
    heads = [m.name for m in run.methods]
    out = _md_summary(run) + _md_tables(run, heads)
    if plot:
        out += ["", "![Per-shot errors](errors.png)"]
    out += _md_mounts(run) + _md_parameters(run) + _md_selection(run) + _md_excluded(run)
    out += ml_markdown(run)
    out += _md_independent(run, heads)
    out += [
        "",
        "Fitness: mean over shots of Δᵀ·Δ, Δ = (P − P̃, L·MRP(R̃ᵀR)) in m. Position and rotation errors are "
        "means over shots of |P − P̃| and the angle of R̃ᵀR; the z-axis error is the rotation about the "
        "camera's optical axis; reprojection is the RMS distance of the detected ChArUco corners to the "
        "board corners projected with the calibrated pose.",
        "",
    ]
    return "\n".join(out)


def _md_summary(run: CalibrationRun) -> list[str]:
    """report.md's title, verdict and the run's facts (dataset, setup, shots, solver, noise)."""
    ds = run.dataset
    _status, sentence = verdict(calibration_json_light(run))
    out = [
        "# Calibration report",
        "",
        f"**{sentence}**",
        "",
        f"- Dataset: `{ds.folder}` (sha256 `{run.fingerprint[:16]}…`)",
        f"- Robot: {len(run.model.joint_names)} joints, `{ds.robot.base_frame}` → `{ds.robot.flange_frame}`",
        "- Setup: " + ("eye-to-hand (camera fixed in the cell, board on the flange)" if run.model.mount == "eye-to-hand"
                       else "eye-in-hand (camera on the flange, board fixed in the cell)"),
        f"- Shots: {len(ds.shots)} in the dataset, {len(run.used)} usable, "
        f"{len(run.identification_ids)} for identification, {len(run.verification_ids)} for verification",
        f"- Exported model: combined calibration with **{run.options.preconditioning}** preconditioning "
        f"(L = {run.options.L:g} m) → `corrected.urdf`",
        f"- Parameters: {len(run.identifiability.kept)} identified of {run.model.n_candidates} candidates",
    ]
    r = run.chosen.result
    if r is not None:
        out.append(f"- Solver: {r.message} ({iterations_text(r.n_iter)}, condition number {r.cond:.3g})")
    if run.encoder_sigma_rad is not None:
        given = run.options.encoder_sigma_rad is not None
        out.append(f"- Encoder noise used by the weighted mode: {run.encoder_sigma_rad * 1e6:.2f} µrad "
                   f"({'given' if given else 'estimated from the residuals'})")
        if r is not None and r.preconditioner == "weighted":
            out.append(f"- Residual variance σ̂² = {r.sigma2:.3g} (whitened by the PnP covariances; ≈ 1 when they "
                       "and the floors account for all the noise, > 1: noise they do not contain)")
    return out


def _md_tables(run: CalibrationRun, heads: list[str]) -> list[str]:
    """The seed's table per split of shots (identification, verification, truth) that has figures."""
    out: list[str] = []
    for split, title in (
        ("identification", "Identification shots"),
        ("verification", "Verification shots (held out)"),
        ("truth", "Against the simulator's truth (verification shots)"),
    ):
        rows = table_rows(run, split)
        if all(all(c == "—" for c in row[1:]) for row in rows):
            continue
        out += ["", f"## {title}", "", "| | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
        out += ["| " + " | ".join(row) + " |" for row in rows]
    return out


def _md_mounts(run: CalibrationRun) -> list[str]:
    """The identified fixed and tool mounts, named by the setup."""
    if run.model.mount == "eye-to-hand":
        out = ["", "## Identified transforms", ""]
        for name, _, T in named_mounts(run):
            exyz, erpy = T_to_urdf_origin(T)
            out.append(
                f"- {name}: xyz = ({', '.join(f'{v * 1e3:.4f}' for v in exyz)}) mm, "
                f"rpy = ({', '.join(f'{np.rad2deg(v):.5f}' for v in erpy)}) deg"
            )
        return out
    out = ["", "## Board pose and camera mount", ""]
    for name, (xyz, rpy) in (("board in base, T_base_board ([board.pose])", board_pose_text(run.chosen.T_board_base)),
                             ("camera in flange, T_flange_camera ([camera.mount])", mount_text(run.chosen.T_flange_camera))):
        out.append(f"- {name}: xyz = ({', '.join(f'{v:.4f}' for v in xyz)}) mm, "
                   f"rpy = ({', '.join(f'{v:.5f}' for v in rpy)}) deg")
    return out + ["", POSE_CONVENTION]


def _md_parameters(run: CalibrationRun) -> list[str]:
    """Every candidate parameter: identified value and std (µm / µrad), or why it was dropped."""
    r = run.chosen.result
    out = ["", "## Parameters", "", "| parameter | identified | std | status |", "|---|---|---|---|"]
    kept = set(int(i) for i in run.identifiability.kept)
    dropped = {d.index: d.message for d in run.identifiability.dropped}
    for i, p in enumerate(run.model.candidates):
        if i in kept:
            scale, unit = (1e6, "µrad") if p.kind.startswith("r") or p.kind == "offset" else (1e6, "µm")
            if p.kind == "offset" and run.model.joint_types[run.model.joint_names.index(p.joint)] != "revolute":
                unit = "µm"
            std = r.std[i] * scale if r is not None else float("nan")
            out.append(f"| {p.name} | {run.chosen.x[i] * scale:.2f} {unit} | {std:.2f} {unit} | identified |")
        else:
            out.append(f"| {p.name} | — | — | dropped: {dropped.get(i, '')} |")
    return out


def _md_selection(run: CalibrationRun) -> list[str]:
    """Do no harm: every nested candidate's held-out errors and the choice's steps (none if not made)."""
    sel = run.selection
    if sel is None:
        return []
    out = ["", "## Model choice (do no harm)", "", f"Exported: **{sel.chosen_name}**. "
           f"{sel.folds}-fold cross-validation over the identification shots, then never worse than "
           "hand-eye-world on the verification shots.", "",
           "| candidate | parameters | CV position (µm) | CV rotation (µrad) | verification position (µm) "
           "| verification rotation (µrad) |",
           "|---|---|---|---|---|---|"]

    def f(v: float | None) -> str:
        return "—" if v is None else f"{v * 1e6:.2f}"

    for c in sel.candidates:
        out.append(f"| {c.name} | {len(c.params)} | {f(c.cv_position_m)} | {f(c.cv_rotation_rad)} | "
                   f"{f(c.verification_position_m)} | {f(c.verification_rotation_rad)} |")
    return out + [f"- {s}" for s in sel.steps]


def _md_excluded(run: CalibrationRun) -> list[str]:
    if not run.excluded:
        return []
    return ["", "## Excluded shots", "", "| shot | reason |", "|---|---|"] + [f"| {i} | {why} |" for i, why in run.excluded]


def _md_independent(run: CalibrationRun, heads: list[str]) -> list[str]:
    """The independent verification dataset's section (``station.independent.markdown``), if any."""
    if run.independent is None:
        return []
    from station.config import dataset_acceptance
    from station.independent import markdown as independent_markdown

    acc, _ = dataset_acceptance(run.dataset.extra, str(run.dataset.folder / "dataset.json"))
    return independent_markdown(run.independent, heads, acc.check_alpha)


def per_shot_errors(run: CalibrationRun, method: MethodResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shot ids, position errors m, rotation errors rad) of a method against the measured poses,
    for every used shot, in dataset order."""
    from calib.se3 import rotation_angle

    shah = run.methods[0]
    q = np.stack([s.q for s in run.used])
    T_meas = np.stack([s.T_board_camera for s in run.used])
    T_pred = run.model.predict(q, method.x, shah.T_board_base, shah.T_flange_camera)
    dp = np.linalg.norm(T_pred[:, :3, 3] - T_meas[:, :3, 3], axis=1)
    dr = rotation_angle(np.swapaxes(T_meas[:, :3, :3], 1, 2) @ T_pred[:, :3, :3])
    return np.array([s.id for s in run.used]), dp, dr


def error_plot_spec(run: CalibrationRun) -> dict[str, Any]:
    """The data of errors.png, plain JSON (``station.plotting.render_errors`` draws it): per-shot
    position (µm) and rotation (µrad) error against the measured poses of Shah and of the
    exported combined calibration, verification shots flagged."""
    ver = set(run.verification_ids)
    series = []
    for m, colour in ((run.methods[0], "tab:gray"), (run.chosen, "tab:blue")):
        ids, dp, dr = per_shot_errors(run, m)
        series.append({
            "name": m.name, "colour": colour, "ids": [int(i) for i in ids],
            "verification": [int(i) in ver for i in ids],
            "position_um": (dp * 1e6).tolist(), "rotation_urad": (dr * 1e6).tolist(),
        })
    return {"title": "Per-shot error against the measured camera pose", "series": series}


def plot_errors(run: CalibrationRun, path: Path) -> None:
    """errors.png, drawn in this process (see ``station.plotting`` for the second-process way)."""
    render_errors(error_plot_spec(run), path)


REPORTS = ("md", "html", "all")
"""``write_outputs``'s report choices: "md" report.md alone (text, no plot, no HTML: the fast
choice); "html" report.html alone (with its figures embedded); "all" (default) every report:
report.md with errors.png, and report.html."""


def iterations_text(n: int) -> str:
    """"in N iterations", or what 0 means: the solver's warm start (for the weighted mode, the fit
    its encoder-noise estimate ended on) already met the stopping rule."""
    if n == 0:
        return "at its start (already within tolerance: no iteration needed)"
    return f"in {n} iteration{'s' if n != 1 else ''}"


def write_outputs(run: CalibrationRun, out_dir: Path | str, report: str = "all",
                  plotter: Plotter | None = None, *, models: bool = True) -> dict[str, Path]:
    """Write corrected.urdf and calibration.json, and the reports chosen by ``report`` (see
    REPORTS), into out_dir, each file atomically; models=False: the reports alone (``station
    report`` rewriting them beside an existing calibration). The plot is drawn by ``plotter`` (a
    ``station.plotting.Plotter`` started at the beginning of the run, so matplotlib's import
    overlapped the detection) while the other files are written, else in this process. Returns
    {kind: path} of what was written."""
    if report not in REPORTS:
        raise StationError(f"unknown report {report!r} (choose from {', '.join(REPORTS)})")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StationError(f"cannot create output folder {out_dir}: {e}") from e
    plot = report == "all"
    html = report in ("html", "all")
    files = {"urdf": out_dir / "corrected.urdf", "json": out_dir / "calibration.json"} if models else {}
    requests: list[tuple[str, dict[str, Any], Path]] = []  # drawn by the plotter while we write the rest

    def request(kind: str, spec: dict[str, Any], path: Path) -> None:
        requests.append((kind, spec, path))
        if plotter is not None:  # sent at once: the plotter draws it while the next spec is made
            plotter.plot(kind, spec, path)

    if plot:
        files["plot"] = out_dir / "errors.png"
        request("errors", error_plot_spec(run), files["plot"])
    cj = calibration_json(run)
    if plot:
        umap = uncertainty_plot_spec(run)  # the workspace map of the predicted error (station.ml_report)
        if umap is not None:
            files["uncertainty_map"] = out_dir / "uncertainty.png"
            request("uncertainty", umap, files["uncertainty_map"])
    if html:
        files["html"] = out_dir / "report.html"
        request("html", html_spec(run, to_jsonable(cj)), files["html"])
    if models:
        atomic_write_text(files["urdf"], corrected_urdf_text(run))
        atomic_write_text(files["json"], dumps(cj) + "\n")
    if report in ("md", "all"):
        files["report"] = out_dir / "report.md"
        atomic_write_text(files["report"], report_markdown(run, plot=plot))
    if models:
        from station.exports import write_exports  # ROS exports next to corrected.urdf (issue 11)

        files.update(write_exports(run, out_dir))
    if plotter is not None:  # last: the figures are drawn while this process writes the rest
        plotter.wait()
    else:
        for kind, spec, path in requests:
            RENDERERS[kind](spec, path)
    return files
