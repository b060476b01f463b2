"""report.html: one self-contained, offline page an operator can read (issue 9).

From top to bottom: the verdict in plain words (held-out camera error in mm and mrad against the
[acceptance] thresholds), warnings, the seed-style table with every term explained, the board
pose and camera mount in the config's convention, per-shot residuals, the parameter deltas with
their uncertainty, a 3D view of the cameras around the board, a heat map of corner reprojection
errors over the image, the do-no-harm model choice and, in a station folder, the history of
held-out errors across recalibrations.

No network: the CSS is inline, the fonts are the system's, there is no script, and every figure
is a base64 PNG in a data: URI. ``build_page`` writes the text here and leaves ``@@FIGURE:name@@``
where each figure goes, with the figures' data as plain JSON; ``station.plotting.render_html``
draws them (in the ``Plotter``'s second process, while the main process writes the other files)
and writes the page.

Works on a ``station.results.CalibrationRun`` and its calibration.json dict (``station.report``
makes it and hooks this module into ``write_outputs``); never imports the pipeline or the report.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from station.residuals import ShotResidual, corner_residuals, shot_residuals
from station.results import CalibrationRun

# A delta this large is far beyond what machining, assembly or wear give a joint origin; it is
# more likely a wrong URDF, a wrong unit or a model absorbing something else (a moving board).
PLAUSIBLE_JOINT_M = 2e-3
PLAUSIBLE_JOINT_RAD = 10e-3
# board -> base and flange -> camera start from Shah's closed-form guess; the identification moving
# them this far from it means the data disagree with the nominal kinematics.
PLAUSIBLE_MOUNT_M = 10e-3
PLAUSIBLE_MOUNT_RAD = 20e-3
HIGH_CORRELATION = 0.95
RECOMMENDED_IDENT_SHOTS = 15  # the method's 15 identification / 5 verification split
RECOMMENDED_VER_SHOTS = 5
HEATMAP_COLUMNS = 32

ROWS = (  # (label, JSON key, scale, format, explanation)
    ("Fitness (m²)", "fitness", 1.0, ".3e",
     "mean over the shots of ΔᵀΔ, Δ = (P − P̃, L·MRP(R̃ᵀR)): position and rotation error in one number "
     "(rotation weighed by the lever L); lower is better"),
    ("Position error (µm)", "position_m", 1e6, ".2f", "mean distance between predicted and measured camera position"),
    ("Rotation error (µrad)", "rotation_rad", 1e6, ".1f", "mean angle between predicted and measured camera orientation"),
    ("Optical-axis rotation (µrad)", "z_rotation_rad", 1e6, ".1f", "the part of that rotation about the camera's optical axis"),
    ("Reprojection error (px)", "reprojection_px", 1.0, ".3f",
     "RMS distance of the detected ChArUco corners to the board corners projected with the predicted pose"),
)


@dataclass(frozen=True)
class ReportWarning:
    """One warning of the report: level "warn" | "note", the text (plain, escaped on output)."""

    level: str
    text: str


def _e(v: Any) -> str:
    return html.escape(str(v))


def _num(v: Any, scale: float, spec: str) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "—"
    return format(v * scale, spec)


# ----------------------------------------------------------------------------------------------
# Pieces of text shared with report.md


def board_pose_text(T_board_base: np.ndarray) -> tuple[list[float], list[float]]:
    """(xyz mm, rpy deg) of the board pose in the base frame, T_base_board = inv(T_board_base),
    the transform the config's [board.pose] gives (URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll))."""
    from calib.export import T_to_urdf_origin
    from calib.se3 import inv

    xyz, rpy = T_to_urdf_origin(inv(np.asarray(T_board_base, dtype=np.float64)))
    return [float(v) * 1e3 for v in xyz], [float(np.rad2deg(v)) for v in rpy]


def mount_text(T_flange_camera: np.ndarray) -> tuple[list[float], list[float]]:
    """(xyz mm, rpy deg) of T_flange_camera, the transform the config's [camera.mount] gives."""
    from calib.export import T_to_urdf_origin

    xyz, rpy = T_to_urdf_origin(np.asarray(T_flange_camera, dtype=np.float64))
    return [float(v) * 1e3 for v in xyz], [float(np.rad2deg(v)) for v in rpy]


POSE_CONVENTION = (
    "Board pose: T_base_board, the board's pose in the robot base frame — the transform the config's "
    "[board.pose] gives (xyz, then URDF roll-pitch-yaw: R = Rz(yaw)·Ry(pitch)·Rx(roll)). calibration.json "
    "stores its inverse, T_board_base (the base's pose in the board frame, the one the solver identifies). "
    "Camera mount: T_flange_camera, the camera's (OpenCV optical frame) pose in the flange frame, as "
    "[camera.mount] gives it and as calibration.json stores it."
)


def verdict(cj: dict[str, Any]) -> tuple[str, str]:
    """(status "pass" | "fail" | "none", one sentence): the exported model's held-out camera error
    and, with an independent verification dataset (--verify-dataset), its error there, against the
    [acceptance] thresholds, from calibration.json's "acceptance", methods and
    "independent_verification". In tolerance only when every set that was measured is."""
    acc = cj["acceptance"]
    thr = acc["thresholds"]
    pos_thr, rot_thr = thr["max_position_error_m"], thr["max_rotation_error_rad"]
    where = ("the dataset's [acceptance] thresholds" if acc.get("from") == "acquisition"
             else "the default [acceptance] thresholds")
    chosen = _chosen_method(cj)
    v = chosen.get("verification") if chosen else None
    iv = (cj.get("independent_verification") or {}).get("summary")
    if not v and not iv:
        return "none", ("No verdict: no shot was held out for verification, so nothing measures the model on "
                        "shots it was not fitted to (calibrate with --verify-fraction > 0 or --verify-dataset).")
    sets = []  # (what, position, rotation, n, within)
    if v:
        sets.append(("held-out camera error", v["position_m"], v["rotation_rad"], v["n_shots"], "verification",
                     acc.get("held_out_within_tolerance")))
    if iv:
        sets.append(("independent verification error", iv["position_m"], iv["rotation_rad"], iv["n_shots"],
                     "independent", acc.get("independent_within_tolerance")))
    nums = " and ".join(f"{what} {pos * 1e3:.3f} mm and {rot * 1e3:.3f} mrad (mean over {n} {kind} "
                        f"shot{'s' if n != 1 else ''})" for what, pos, rot, n, kind, _ in sets)
    lim = f"{pos_thr * 1e3:g} mm and {rot_thr * 1e3:g} mrad ({where})"
    if all(ok for *_, ok in sets):
        return "pass", f"In tolerance: {nums}, within {lim}."
    prefix = {"verification": "held-out ", "independent": "independent verification "} if iv and v else \
        {"verification": "", "independent": ""}
    over = [f"{prefix[kind]}{w}" for _, pos, rot, _, kind, ok in sets if not ok
            for w, bad in (("position", pos > pos_thr), ("rotation", rot > rot_thr)) if bad]
    return "fail", (f"Out of tolerance: {nums}; the {' and the '.join(over)} error exceed{'s' if len(over) == 1 else ''} "
                    f"{lim}.")


def _chosen_method(cj: dict[str, Any]) -> dict[str, Any] | None:
    """The exported method's entry of calibration.json's "methods" (the one whose pose is exported)."""
    name = cj.get("exported_method")
    for m in cj["methods"]:
        if m["name"] == name:
            return dict(m)
    return dict(cj["methods"][-1]) if cj["methods"] else None


# ----------------------------------------------------------------------------------------------
# Warnings


def _independent_warnings(cj: dict[str, Any]) -> list[ReportWarning]:
    """Warnings of an independent verification dataset: errors beyond the stated uncertainty
    (chi-square test at the [acceptance] check_alpha), excluded shots."""
    out: list[ReportWarning] = []
    ivj = cj.get("independent_verification")
    if ivj:
        sm = ivj["summary"]
        alpha = float(cj["acceptance"]["thresholds"].get("check_alpha", 0.01))
        bad = [w for w in ("position", "rotation") if sm["chi2"]["p_" + w] < alpha]
        if bad:
            out.append(ReportWarning("warn", f"independent verification: the {' and '.join(bad)} errors are larger than "
                                     "the stated uncertainty predicts (RMS achieved / predicted 1σ "
                                     + ", ".join(f"{w} {sm['z_rms'][w]:.2f}" for w in bad)
                                     + f"; χ² test at α = {alpha:g}): the model does not generalise to these views "
                                     "as its covariance says; add identification views where they are."))
        if ivj.get("excluded"):
            out.append(ReportWarning("note", f"independent verification: {len(ivj['excluded'])} shot(s) excluded "
                                     f"(first: shot {ivj['excluded'][0]['id']}: {ivj['excluded'][0]['reason']})."))
    return out


def warnings_of(run: CalibrationRun, cj: dict[str, Any]) -> list[ReportWarning]:
    """High correlations, few shots, implausibly large deltas, exclusions, solver and dataset notes."""
    out: list[ReportWarning] = []
    ds = run.dataset
    for w in ds.warnings:
        out.append(ReportWarning("warn", f"dataset: {w}"))
    n_id, n_ver = len(run.identification_ids), len(run.verification_ids)
    k = int(cj.get("n_identified", 0))
    if n_id < RECOMMENDED_IDENT_SHOTS:
        out.append(ReportWarning("warn", f"few identification shots: {n_id} for {k} parameters ({6 * n_id} equations); "
                                    f"the method uses {RECOMMENDED_IDENT_SHOTS} or more — acquire more views."))
    if n_ver == 0:
        out.append(ReportWarning("warn", "no verification shots: the model was not tested on shots it was not fitted to."))
    elif n_ver < RECOMMENDED_VER_SHOTS:
        out.append(ReportWarning("warn", f"few verification shots: {n_ver}; the held-out errors rest on little evidence "
                                    f"(the method holds out {RECOMMENDED_VER_SHOTS})."))
    out += _independent_warnings(cj)
    r = run.chosen.result
    if r is not None:
        if not r.success:
            out.append(ReportWarning("warn", f"solver: {r.message}"))
        names = [run.model.candidates[i].name for i in r.params]
        corr = np.asarray(r.corr, dtype=np.float64)
        if corr.shape == (len(names), len(names)):
            pairs = [(abs(corr[a, b]), names[a], names[b], corr[a, b]) for a in range(len(names))
                     for b in range(a + 1, len(names)) if np.isfinite(corr[a, b]) and abs(corr[a, b]) >= HIGH_CORRELATION]
            pairs.sort(reverse=True)
            for _, a, b, c in pairs[:8]:
                out.append(ReportWarning("warn", f"high correlation {c:+.3f} between {a} and {b}: the data hardly tell them "
                                            "apart (add views that move these joints differently)."))
            if len(pairs) > 8:
                out.append(ReportWarning("warn", f"… and {len(pairs) - 8} more pairs with |correlation| ≥ {HIGH_CORRELATION}."))
    for p in cj["parameters"]:
        if p["status"] != "identified":
            continue
        v = abs(float(p["identified"]))
        joint = p["group"] == "joint"
        lim = (PLAUSIBLE_JOINT_RAD if p["unit"] == "rad" else PLAUSIBLE_JOINT_M) if joint else \
            (PLAUSIBLE_MOUNT_RAD if p["unit"] == "rad" else PLAUSIBLE_MOUNT_M)
        if v > lim:
            shown, unit, lim_s = ((v * 1e3, "mrad", lim * 1e3) if p["unit"] == "rad" else (v * 1e3, "mm", lim * 1e3))
            what = ("far more than machining, assembly or wear give a joint origin" if joint
                    else "far from Shah's closed-form guess")
            out.append(ReportWarning("warn", f"{p['name']} = {shown:.3g} {unit}: {what} (> {lim_s:g} {unit}); check the "
                                        "URDF, the units and that the board did not move."))
    if run.excluded:
        out.append(ReportWarning("note", f"{len(run.excluded)} shot(s) excluded (listed at the end)."))
    return out


def _flagged(p: dict[str, Any]) -> bool:
    v = abs(float(p["identified"]))
    if p["group"] == "joint":
        return v > (PLAUSIBLE_JOINT_RAD if p["unit"] == "rad" else PLAUSIBLE_JOINT_M)
    return v > (PLAUSIBLE_MOUNT_RAD if p["unit"] == "rad" else PLAUSIBLE_MOUNT_M)


# ----------------------------------------------------------------------------------------------
# Figures' data (plain JSON for station.plotting)


def _residuals_data(res: list[ShotResidual], shah: list[ShotResidual]) -> dict[str, Any]:
    def rp(v: float) -> float | None:
        return v if np.isfinite(v) else None

    return {
        "ids": [r.id for r in res], "verification": [r.split == "verification" for r in res],
        "position_um": [r.position_m * 1e6 for r in res], "rotation_urad": [r.rotation_rad * 1e6 for r in res],
        "reprojection_px": [rp(r.reprojection_px) for r in res],
        "shah_position_um": [r.position_m * 1e6 for r in shah], "shah_rotation_urad": [r.rotation_rad * 1e6 for r in shah],
        "shah_reprojection_px": [rp(r.reprojection_px) for r in shah],
    }


def _parameters_data(cj: dict[str, Any]) -> dict[str, Any] | None:
    groups: dict[str, dict[str, list[Any]]] = {k: {"names": [], "values": [], "std": [], "flagged": []}
                                              for k in ("length", "angle")}
    for p in cj["parameters"]:
        if p["status"] != "identified":
            continue
        g = groups["angle" if p["unit"] == "rad" else "length"]
        g["names"].append(p["name"])
        g["values"].append(float(p["identified"]) * 1e6)
        g["std"].append(None if p["std"] is None else float(p["std"]) * 1e6)
        g["flagged"].append(_flagged(p))
    return groups if any(g["names"] for g in groups.values()) else None


def _cameras_data(run: CalibrationRun) -> dict[str, Any] | None:
    ds = run.dataset
    if not run.used:
        return None
    ver = set(run.verification_ids)
    cams = [{"id": int(s.id), "verification": s.id in ver, "position_m": [float(v) for v in s.T_board_camera[:3, 3]],
             "axis": [float(v) for v in s.T_board_camera[:3, 2]]} for s in run.used]
    dist = float(np.median(np.linalg.norm(np.array([s.T_board_camera[:3, 3] for s in run.used]), axis=1)))
    size = list(ds.board.size_m) if ds.board is not None else [0.2, 0.15]
    return {"cameras": cams, "board_size_m": size, "board_origin_m": [0.0, 0.0, 0.0],
            "base_m": [float(v) for v in run.chosen.T_board_base[:3, 3]], "axis_length_m": 0.25 * dist}


def _heatmap_data(run: CalibrationRun) -> dict[str, Any] | None:
    ds = run.dataset
    if ds.camera is None:
        return None
    uv, err = corner_residuals(run)
    if not len(err):
        return None
    W, H = int(ds.camera.width), int(ds.camera.height)
    cell = max(8, int(round(W / HEATMAP_COLUMNS)))
    nx, ny = math.ceil(W / cell), math.ceil(H / cell)
    ix = np.clip((uv[:, 0] // cell).astype(int), 0, nx - 1)
    iy = np.clip((uv[:, 1] // cell).astype(int), 0, ny - 1)
    s = np.zeros((ny, nx))
    c = np.zeros((ny, nx))
    np.add.at(s, (iy, ix), err)
    np.add.at(c, (iy, ix), 1)
    mean = [[(float(s[j, i] / c[j, i]) if c[j, i] else None) for i in range(nx)] for j in range(ny)]
    return {"mean_px": mean, "width": W, "height": H, "cell_px": cell, "n_corners": int(len(err)),
            "n_shots": sum(1 for s_ in run.used if s_.corner_ids is not None)}


def find_station_folder(dataset_folder: Path) -> Path | None:
    """The station folder a dataset lives in (DIR/runs/<id>/acquisition), or None."""
    from station.stationdir import STATION_TOML

    p = Path(dataset_folder).resolve()
    for d in list(p.parents)[:4]:
        if (d / STATION_TOML).is_file() and (d / "models").is_dir():
            return d
    return None


def history_of(run: CalibrationRun, cj: dict[str, Any]) -> list[dict[str, Any]]:
    """The models of the station folder the dataset lives in, oldest first, each {id, created,
    accepted, current, position_m, rotation_rad, this}; this run's model last unless already
    published (same dataset fingerprint). Empty outside a station folder."""
    # model.json / verdict.json read here, not through station.history (which reaches the pipeline)
    import json

    from station.stationdir import StationDir, StationDirError

    root = find_station_folder(run.dataset.folder)
    if root is None:
        return []
    try:
        sd = StationDir.open(root)
        cur = sd.current_id()
    except StationDirError:
        return []
    out: list[dict[str, Any]] = []
    fp = cj["dataset"]["fingerprint_sha256"]
    folders = sorted(p for p in sd.models_dir.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if sd.models_dir.is_dir() else []
    for folder in folders:
        try:
            data = json.loads((folder / "model.json").read_text())
            verd = json.loads((folder / "verdict.json").read_text())
        except (OSError, ValueError):
            continue  # a corrupted model: `station models list` says what is wrong with it
        if not isinstance(data, dict) or not isinstance(verd, dict):
            continue
        ho_raw = data.get("held_out")
        ho: dict[str, Any] = ho_raw if isinstance(ho_raw, dict) else {}
        this = (data.get("dataset") or {}).get("fingerprint_sha256") == fp
        out.append({"id": folder.name, "created": data.get("created"), "accepted": verd.get("verdict") == "accepted",
                    "current": folder.name == cur, "position_m": ho.get("position_m"),
                    "rotation_rad": ho.get("rotation_rad"), "this": this})
    if not any(h["this"] for h in out):
        v = (_chosen_method(cj) or {}).get("verification") or {}
        out.append({"id": "this calibration", "created": None, "accepted": bool(cj["acceptance"].get("held_out_within_tolerance")),
                    "current": False, "position_m": v.get("position_m"), "rotation_rad": v.get("rotation_rad"), "this": True})
    return out


# ----------------------------------------------------------------------------------------------
# The page

CSS = """
:root { --ink:#1d2330; --muted:#5b6473; --line:#d9dee7; --bg:#f6f7f9; --blue:#2f6db5; --amber:#e07b00; }
* { box-sizing: border-box; }
body { margin:0; background:var(--bg); color:var(--ink); font:15px/1.5 system-ui,-apple-system,"Segoe UI",
       Roboto,"DejaVu Sans",sans-serif; }
main { max-width:1080px; margin:0 auto; padding:24px 28px 48px; background:#fff; min-height:100vh; }
h1 { font-size:26px; margin:0 0 4px; }
h2 { font-size:19px; margin:34px 0 8px; padding-bottom:4px; border-bottom:2px solid var(--line); }
h3 { font-size:15px; margin:18px 0 6px; }
p, li { max-width:78ch; }
.sub { color:var(--muted); margin:0 0 18px; font-size:13px; overflow-wrap:anywhere; }
.verdict { border-radius:8px; padding:16px 20px; margin:16px 0 10px; font-size:18px; border:2px solid; }
.verdict b { display:block; font-size:24px; margin-bottom:4px; }
.pass { background:#e9f6ee; border-color:#2e8b57; color:#17512f; }
.fail { background:#fdecea; border-color:#c0392b; color:#7a1f16; }
.none { background:#fff6e5; border-color:var(--amber); color:#6b3d00; }
.facts { display:grid; grid-template-columns:repeat(auto-fit,minmax(230px,1fr)); gap:8px 18px; margin:14px 0;
         padding:0; list-style:none; }
.facts li { background:var(--bg); border-radius:6px; padding:8px 12px; font-size:13.5px; }
.facts li span { display:block; color:var(--muted); font-size:12px; }
.warn { background:#fff6e5; border-left:4px solid var(--amber); padding:7px 12px; margin:6px 0; font-size:14px; }
.note { background:#eef3fb; border-left:4px solid var(--blue); padding:7px 12px; margin:6px 0; font-size:14px; }
table { border-collapse:collapse; margin:8px 0 12px; font-size:13.5px; }
th, td { padding:5px 10px; border-bottom:1px solid var(--line); text-align:right; white-space:nowrap; }
th { background:var(--bg); font-weight:600; white-space:normal; vertical-align:bottom; }
td:first-child, th:first-child { text-align:left; }
td.l, th.l { text-align:left; white-space:normal; }
tr.exported td { font-weight:600; }
td.ver { color:var(--amber); } td.id { color:var(--blue); }
.scroll { overflow-x:auto; }
img { max-width:100%; height:auto; display:block; margin:8px 0; }
dl.terms { display:grid; grid-template-columns:max-content 1fr; gap:4px 16px; font-size:13.5px; }
dl.terms dt { font-weight:600; } dl.terms dd { margin:0; color:var(--muted); }
.flag { color:#c0392b; font-weight:600; }
footer { margin-top:36px; color:var(--muted); font-size:12.5px; }
code { background:var(--bg); padding:1px 4px; border-radius:3px; font-size:0.92em; }
"""


def _table(head: list[str], rows: list[list[str]], cls: list[str] | None = None, raw: bool = False) -> str:
    """An HTML table; cells are escaped unless raw (then the caller escaped them)."""
    f = (lambda v: v) if raw else _e
    h = "".join(f"<th>{_e(c)}</th>" for c in head)
    body = "".join(
        f"<tr{(' class=' + chr(34) + cls[i] + chr(34)) if cls and cls[i] else ''}>" + "".join(f"<td>{f(c)}</td>" for c in r) + "</tr>"
        for i, r in enumerate(rows))
    return f'<div class="scroll"><table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table></div>'


Figures = dict[str, dict[str, Any]]  # {name: {"kind", "data", "alt"}}: what the @@FIGURE:name@@ placeholders show


def build_page(run: CalibrationRun, cj: dict[str, Any]) -> tuple[str, Figures]:
    """(page text with @@FIGURE:name@@ placeholders, {name: {"kind", "data", "alt"}}) for report.html."""
    figures: Figures = {}  # filled by the sections in page order
    status, sentence = verdict(cj)
    head_word = {"pass": "In tolerance", "fail": "Out of tolerance", "none": "No verdict"}[status]
    b = _head_section(run, cj, status, sentence, head_word)
    b += _warnings_section(run, cj)
    b += _errors_section(run, cj)
    b += _poses_section(run)
    b += _shots_section(run, figures)
    b += _parameters_section(cj, figures)
    b += _cameras_section(run, figures)
    b += _heatmap_section(run, figures)
    b += _selection_section(cj)
    b += _history_section(run, cj, figures)
    b += _excluded_section(run)
    b.append("<footer>Written by <code>station calibrate</code> (or <code>station report</code>) next to "
             "calibration.json, which holds every number on this page; report.md is the same in text. "
             "This page is one file: it loads nothing from the network.</footer>")
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>Calibration report — {_e(head_word)}</title><style>{CSS}</style></head>"
            "<body><main>\n" + "\n".join(b) + "\n</main></body></html>\n")
    return page, figures


def _head_section(run: CalibrationRun, cj: dict[str, Any], status: str, sentence: str, head_word: str) -> list[str]:
    """Title, the verdict box, the truth sentence (simulations) and the run's facts."""
    from station import __version__

    ds = run.dataset
    chosen = _chosen_method(cj) or {}
    b: list[str] = []
    b.append("<h1>Calibration report</h1>")
    b.append(f'<p class="sub">Dataset <code>{_e(ds.folder)}</code> · sha256 {_e(run.fingerprint[:16])}… · '
             f"calibration-station {_e(__version__)}</p>")
    detail = sentence.split(": ", 1)[-1]
    b.append(f'<div class="verdict {status}" id="verdict"><b>{head_word}</b>{_e(detail[0].upper() + detail[1:])}</div>')
    truth = chosen.get("truth")
    if truth:
        b.append(f"<p>Against the simulator's truth (which only a simulation knows), the exported model's camera "
                 f"error is {truth['position_m'] * 1e3:.4f} mm and {truth['rotation_rad'] * 1e3:.4f} mrad.</p>")
    r = run.chosen.result
    facts = [
        ("Exported model", f"{chosen.get('name', run.chosen.name)} → corrected.urdf"),
        ("Shots", f"{len(ds.shots)} in the dataset, {len(run.used)} usable: {len(run.identification_ids)} "
                  f"identification, {len(run.verification_ids)} verification"),
        ("Parameters", f"{cj['n_identified']} identified of {run.model.n_candidates} candidates"),
        ("Robot", f"{len(run.model.joint_names)} joints, {ds.robot.base_frame} → {ds.robot.flange_frame}"),
    ]
    if r is not None:
        facts.append(("Solver", f"{r.message}; {r.n_iter} iterations, condition number {r.cond:.3g}"))
    if run.encoder_sigma_rad is not None:
        given = run.options.encoder_sigma_rad is not None
        facts.append(("Encoder noise (weighted mode)", f"{run.encoder_sigma_rad * 1e6:.2f} µrad "
                                                       f"({'given' if given else 'estimated from the residuals'})"))
    b.append('<ul class="facts">' + "".join(f"<li><span>{_e(k)}</span>{_e(v)}</li>" for k, v in facts) + "</ul>")

    return b


def _warnings_section(run: CalibrationRun, cj: dict[str, Any]) -> list[str]:
    warns = warnings_of(run, cj)
    b = ["<h2 id='warnings'>Warnings</h2>"]
    if warns:
        b += [f'<div class="{w.level}">{_e(w.text)}</div>' for w in warns]
    else:
        b.append('<p>None: enough shots, no high correlation, every parameter within physical plausibility.</p>')
    return b


def _errors_section(run: CalibrationRun, cj: dict[str, Any]) -> list[str]:
    """The seed-style table of every method per split, the independent verification dataset's
    section and the glossary of the terms."""
    chosen = _chosen_method(cj) or {}
    b: list[str] = []
    b.append("<h2 id='errors'>Errors of each method</h2>")
    b.append("<p>Each column is one way of calibrating the same shots; the exported one is marked ★. Errors compare "
             "the camera pose each method predicts from the joint readings with the pose measured on the image.</p>")
    names = [m["name"] for m in cj["methods"]]
    heads = [""] + [n + (" ★" if n == chosen.get("name") else "") for n in names]
    for split, title in (("verification", "Verification shots (held out: not used for fitting)"),
                         ("identification", "Identification shots (used for fitting)"),
                         ("truth", "Against the simulator's truth (verification shots)")):
        rows = []
        for label, key, scale, spec, _ in ROWS:
            if split == "truth" and key in ("fitness", "reprojection_px"):
                continue
            cells = [_num((m.get(split) or {}).get(key), scale, spec) for m in cj["methods"]]
            if all(c == "—" for c in cells):
                continue
            rows.append([label] + cells)
        if rows:
            b.append(f"<h3>{_e(title)}</h3>" + _table(heads, rows))
    ivj = cj.get("independent_verification")
    if ivj:
        b += _independent_section(ivj, names, heads)
    terms = [
        ("Shah HEW (nominal)", "Shah's closed-form robot-world / hand-eye solution: it finds board → base and "
                               "flange → camera, taking the robot's kinematics as the URDF says (no robot errors). "
                               "The starting point and the baseline."),
        ("combined standard / spherical / weighted", "one model identified at once: board → base, the robot's "
         "geometric errors (joint origins and offsets) and flange → camera, by Gauss-Newton from Shah's guess. "
         "The word is the preconditioning, i.e. how position and rotation errors are weighed: standard = metres with "
         "rotation × L, spherical = the same on the unit sphere, weighted = whitened by each shot's PnP covariance "
         "and the joint-reading noise."),
        ("full identifiable set, + joint offsets…", "a nested model chosen by the do-no-harm rule (below)."),
    ] + [(label.rsplit(" (", 1)[0], expl) for label, _, _, _, expl in ROWS] + [
        ("L (lever)", f"{run.options.L:g} m: how much a rotation error weighs against a position error in the fitness."),
    ]
    b.append('<dl class="terms">' + "".join(f"<dt>{_e(t)}</dt><dd>{_e(d)}</dd>" for t, d in terms) + "</dl>")
    return b


def _poses_section(run: CalibrationRun) -> list[str]:
    """The exported mounts in the config's convention."""
    b: list[str] = []
    b.append("<h2 id='poses'>Board pose and camera mount</h2>")
    bx, br = board_pose_text(run.chosen.T_board_base)
    cx, cr = mount_text(run.chosen.T_flange_camera)
    b.append(_table(["transform", "xyz (mm)", "rpy (deg)", "as in the config"], [
        ["T_base_board (board in base)", ", ".join(f"{v:.3f}" for v in bx), ", ".join(f"{v:.4f}" for v in br), "[board.pose]"],
        ["T_flange_camera (camera in flange)", ", ".join(f"{v:.3f}" for v in cx), ", ".join(f"{v:.4f}" for v in cr), "[camera.mount]"],
    ]))
    b.append(f"<p>{_e(POSE_CONVENTION)}</p>")
    return b


def _shots_section(run: CalibrationRun, figures: Figures) -> list[str]:
    """Per-shot residuals of the exported model beside Shah's: the figure and the table."""
    b: list[str] = []
    res = shot_residuals(run)
    shah = shot_residuals(run, run.methods[0])
    b.append("<h2 id='shots'>Per-shot residuals</h2>")
    b.append(f"<p>The exported model ({_e(run.chosen.name)}) on every usable shot: bars, blue for identification "
             "shots, orange for the held-out verification shots; grey ticks: Shah HEW on nominal kinematics.</p>")
    figures["residuals"] = {"kind": "residuals", "data": _residuals_data(res, shah), "alt": "per-shot residuals"}
    b.append("@@FIGURE:residuals@@")
    rows, cls = [], []
    by_id = {s.id: s for s in shah}
    for x in res:
        rows.append([str(x.id), x.split, f"{x.position_m * 1e6:.2f}", f"{x.rotation_rad * 1e6:.1f}",
                     _num(x.reprojection_px, 1.0, ".3f"), f"{by_id[x.id].position_m * 1e6:.2f}",
                     f"{by_id[x.id].rotation_rad * 1e6:.1f}"])
        cls.append("v" if x.split == "verification" else "")
    body = _table(["shot", "split", "position (µm)", "rotation (µrad)", "reprojection (px)", "Shah position (µm)",
                   "Shah rotation (µrad)"], rows, cls)
    body = body.replace("<tr class=\"v\"><td>", "<tr class=\"v\"><td class=\"ver\">")
    b.append(f"<details><summary>Table of the {len(rows)} shots (also in calibration.json, \"residuals\")</summary>"
             f'<div id="shot-table">{body}</div></details>')
    return b


def _parameters_section(cj: dict[str, Any], figures: Figures) -> list[str]:
    """The identified corrections (figure) and every candidate parameter (table)."""
    b: list[str] = []
    pdata = _parameters_data(cj)
    b.append("<h2 id='parameters'>Parameter deltas</h2>")
    b.append("<p>Each identified correction with its ±2σ bar (σ from the fit's covariance); red: larger than "
             "physically plausible. Joint parameters correct the URDF's joint origins (tx…rz) and zero offsets; "
             "base.* and camera.* correct Shah's board → base and flange → camera.</p>")
    if pdata is not None:
        figures["parameters"] = {"kind": "parameters", "data": pdata, "alt": "parameter deltas"}
        b.append("@@FIGURE:parameters@@")
    prow, pcls = [], []
    for p in cj["parameters"]:
        unit = "µrad" if p["unit"] == "rad" else "µm"
        if p["status"] == "identified":
            flag = _flagged(p)
            prow.append([_e(p["name"]), f"{p['identified'] * 1e6:.2f}", _num(p["std"], 1e6, ".2f"), unit,
                         '<span class="flag">implausibly large</span>' if flag else "identified"])
            pcls.append("")
        else:
            prow.append([_e(p["name"]), "—", "—", unit, f'<span title="{_e(p.get("reason") or "")}">dropped</span>'])
            pcls.append("")
    b.append("<details><summary>All " + str(len(prow)) + " candidate parameters</summary>"
             + _table(["parameter", "delta", "σ", "unit", "status"], prow, pcls, raw=True) + "</details>")
    return b


def _cameras_section(run: CalibrationRun, figures: Figures) -> list[str]:
    b: list[str] = []
    cams = _cameras_data(run)
    if cams is not None:
        b.append("<h2 id='cameras'>Where the camera was</h2>")
        b.append("<p>Every usable shot's measured camera position in the board frame, with its optical axis, and "
                 "the robot base origin as calibrated. Views spread around the board observe the model best.</p>")
        figures["cameras"] = {"kind": "cameras", "data": cams, "alt": "3D view of the camera positions"}
        b.append("@@FIGURE:cameras@@")
    return b


def _heatmap_section(run: CalibrationRun, figures: Figures) -> list[str]:
    b: list[str] = []
    heat = _heatmap_data(run)
    if heat is not None:
        b.append("<h2 id='heatmap'>Corner reprojection error over the image</h2>")
        b.append("<p>The mean distance (px) between each detected corner and where the exported model projects it, "
                 "per image cell, over all usable shots. A pattern (large errors at the edges) points at the lens "
                 "distortion model; blank cells saw no corner.</p>")
        figures["heatmap"] = {"kind": "heatmap", "data": heat, "alt": "heat map of corner reprojection errors"}
        b.append("@@FIGURE:heatmap@@")
    return b


def _selection_section(cj: dict[str, Any]) -> list[str]:
    """The do-no-harm model choice (calibration.json's "model_selection"), if made."""
    b: list[str] = []
    sel = cj.get("model_selection")
    if sel:
        b.append("<h2 id='model-choice'>Model choice (do no harm)</h2>")
        b.append(f"<p>Exported: <b>{_e(sel['chosen'])}</b>. Rule: {_e(sel['rule'])}.</p>")
        srows, scls = [], []
        for c in sel["candidates"]:
            srows.append([c["name"], str(c["n_params"]), _num(c["cv_position_m"], 1e6, ".2f"),
                          _num(c["cv_rotation_rad"], 1e6, ".1f"), _num(c["verification_position_m"], 1e6, ".2f"),
                          _num(c["verification_rotation_rad"], 1e6, ".1f")])
            scls.append("exported" if c["name"] == sel["chosen"] else "")
        b.append(_table(["candidate", "parameters", "CV position (µm)", "CV rotation (µrad)",
                         "verification position (µm)", "verification rotation (µrad)"], srows, scls))
        if sel.get("steps"):
            b.append("<ul>" + "".join(f"<li>{_e(s)}</li>" for s in sel["steps"]) + "</ul>")
    return b


def _history_section(run: CalibrationRun, cj: dict[str, Any], figures: Figures) -> list[str]:
    """Held-out errors of every model of the station folder (none outside one)."""
    b: list[str] = []
    hist = history_of(run, cj)
    if hist:
        thr = cj["acceptance"]["thresholds"]
        b.append("<h2 id='history'>History of this station</h2>")
        b.append("<p>Held-out error of every model of the station folder, oldest first; filled: accepted, open: "
                 "rejected, diamond: this calibration; dashed: the [acceptance] thresholds.</p>")
        figures["history"] = {"kind": "history", "alt": "history of held-out errors", "data": {
            "labels": [h["id"] for h in hist], "accepted": [h["accepted"] for h in hist], "this": [h["this"] for h in hist],
            "position_um": [None if h["position_m"] is None else h["position_m"] * 1e6 for h in hist],
            "rotation_urad": [None if h["rotation_rad"] is None else h["rotation_rad"] * 1e6 for h in hist],
            "max_position_um": thr["max_position_error_m"] * 1e6, "max_rotation_urad": thr["max_rotation_error_rad"] * 1e6}}
        b.append("@@FIGURE:history@@")
        b.append(_table(["model", "verdict", "held-out position (µm)", "held-out rotation (µrad)", ""], [
            [h["id"], "accepted" if h["accepted"] else "rejected", _num(h["position_m"], 1e6, ".2f"),
             _num(h["rotation_rad"], 1e6, ".1f"), ("current" if h["current"] else "") + (" this" if h["this"] else "")]
            for h in hist]))
    return b


def _excluded_section(run: CalibrationRun) -> list[str]:
    if not run.excluded:
        return []
    return ["<h2 id='excluded'>Excluded shots</h2>",
            _table(["shot", "reason"], [[str(i), why] for i, why in run.excluded])]


def _independent_section(ivj: dict[str, Any], names: list[str], heads: list[str]) -> list[str]:
    """The report.html section of an independent verification dataset (calibration.json's
    "independent_verification", ``station.independent``)."""
    sm = ivj["summary"]
    b = ["<h3 id='independent'>Independent verification dataset (planned separately from the identification views)</h3>"]
    b.append(f"<p><code>{_e(ivj['dataset']['folder'])}</code>: {ivj['dataset']['shots']} shots, {sm['n_shots']} usable. "
             "The exported model predicts each camera pose from the joint reading; the station and its camera, "
             "board and robot are the same as the calibrated dataset's (checked).</p>")
    by = {m["name"]: m for m in ivj["methods"]}
    rows = []
    for label, key, scale, spec, _ in ROWS:
        if key == "fitness":
            continue
        cells = [_num(((by.get(n) or {}).get("measured") or {}).get(key), scale, spec) for n in names]
        if any(c != "—" for c in cells):
            rows.append([label] + cells)
        if key in ("position_m", "rotation_rad"):
            cells = [_num(((by.get(n) or {}).get("truth") or {}).get(key), scale, spec) for n in names]
            if any(c != "—" for c in cells):
                rows.append([label.replace(" (", " vs truth (")] + cells)
    b.append(_table(heads, rows))
    z, chi = sm["z_rms"], sm["chi2"]
    against = "the simulator's truth" if sm["against"] == "truth" else "the measured (PnP) poses"
    b.append(f"<p>Stated uncertainty on these shots (against {_e(against)}): achieved / predicted 1σ, RMS over the "
             f"shots, {z['position']:.2f} in position and {z['rotation']:.2f} in rotation (1 when the stated "
             f"uncertainty holds; largest {sm['z_max']['position']:.2f} and {sm['z_max']['rotation']:.2f}); χ² over "
             f"{chi['dof']} degrees of freedom: position {chi['position']:.1f} (p = {chi['p_position']:.3g}), "
             f"rotation {chi['rotation']:.1f} (p = {chi['p_rotation']:.3g}).</p>")
    sh = ivj["shots"]
    truth = sh.get("truth_position_m") is not None
    head = ["shot", "position (µm)", "rotation (µrad)", "reprojection (px)"] + (
        ["vs truth (µm)", "vs truth (µrad)"] if truth else []) + [
        "predicted 1σ (µm)", "predicted 1σ (µrad)", "z position", "z rotation", "nearest identification shot (rad)"]
    prow = []
    for k, i in enumerate(sh["ids"]):
        sp = sh["predicted_position_m" if truth else "predicted_meas_position_m"][k]
        sr = sh["predicted_rotation_rad" if truth else "predicted_meas_rotation_rad"][k]
        prow.append([str(i), _num(sh["position_m"][k], 1e6, ".2f"), _num(sh["rotation_rad"][k], 1e6, ".1f"),
                     _num(sh["reprojection_px"][k], 1.0, ".3f")]
                    + ([_num(sh["truth_position_m"][k], 1e6, ".2f"), _num(sh["truth_rotation_rad"][k], 1e6, ".1f")]
                       if truth else [])
                    + [_num(sp, 1e6, ".2f"), _num(sr, 1e6, ".1f"), _num(sh["z_position"][k], 1.0, ".2f"),
                       _num(sh["z_rotation"][k], 1.0, ".2f"), _num(sh["nearest_identification_q_rad"][k], 1.0, ".2f")])
    b.append(f"<details><summary>Table of the {len(prow)} independent verification shots</summary>"
             + _table(head, prow) + "</details>")
    return b


def html_spec(run: CalibrationRun, cj: dict[str, Any]) -> dict[str, Any]:
    """The "html" request of ``station.plotting`` (page and figures' data)."""
    page, figures = build_page(run, cj)
    return {"html": page, "figures": figures}


__all__ = ["POSE_CONVENTION", "board_pose_text", "build_page", "find_station_folder", "history_of", "html_spec",
           "mount_text", "verdict", "warnings_of"]
