"""A calibration run rebuilt from its output folder, for ``station report`` (no re-identification).

calibration.json holds every number the identification produced (each method's candidate vector
x, transforms, metrics and solver record, the exported parameters with their std and
correlations, the split, the exclusions, the do-no-harm choice, the options). What it does not
hold are the measured camera poses and detected corners of the shots: those are detected again
from the dataset's images (the same deterministic detection, in parallel), after checking that
the dataset is byte-for-byte the one calibrated (its sha256 fingerprint). The result is a
``CalibrationRun`` equal to the original for every report, built without any solve.

calibration.json is read as ``station.report`` writes it: a field of another JSON type than it
writes raises TypeError (an internal error), as indexing or converting it would.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from drivers.protocols import JsonObject, JsonValue
from station.errors import DatasetError, StationError
from station.fileio import json_float, json_int, json_list, json_object
from station.results import CalibrateOptions, CalibrationRun, Candidate, MethodResult, Progress, Selection, SplitMetrics

if TYPE_CHECKING:  # imported where used
    from station.independent import IndependentVerification
    from station.ml import MethodDetails, VerificationUncertainty

F64 = NDArray[np.float64]


class OutputFolderError(StationError):
    """An output folder that ``station report`` cannot rebuild a run from. Names the file."""


def _obj(v: JsonValue) -> JsonObject:
    return json_object(v, "calibration.json: ")


def _list(v: JsonValue) -> list[JsonValue]:
    return json_list(v, "calibration.json: ")


def _float(v: JsonValue) -> float:
    return json_float(v, "calibration.json: ")


def _int(v: JsonValue) -> int:
    return json_int(v, "calibration.json: ")


def _number(v: JsonValue) -> float:
    """A JSON number as it was written (an int stays an int)."""
    if not isinstance(v, (int, float)):
        raise TypeError(f"calibration.json: expected a number, got {type(v).__name__}")
    return v


def _number_or_none(v: JsonValue) -> float | None:
    return None if v is None else _number(v)


def read_calibration_json(out_dir: Path) -> JsonObject:
    """OUT/calibration.json, checked to be a station calibration recent enough to rebuild."""
    path = Path(out_dir) / "calibration.json"
    try:
        cj = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise OutputFolderError(f"{path}: no such file (not a `station calibrate` output folder)") from e
    except (OSError, ValueError) as e:
        raise OutputFolderError(f"{path}: cannot read: {e}") from e
    if not isinstance(cj, dict) or cj.get("format") != "station.calibration/1":
        raise OutputFolderError(f"{path}: not a station calibration (format {cj.get('format') if isinstance(cj, dict) else None!r})")
    missing = [k for k in ("options", "exported_method", "residuals") if k not in cj]
    if missing or not all("x" in m for m in cj.get("methods", [])):
        raise OutputFolderError(f"{path}: written by an older station (no {', '.join(missing) or 'methods[].x'}); "
                                "run `station calibrate` again to get a report")
    return cj


def dataset_folder_of(out_dir: Path, cj: JsonObject) -> Path:
    """The dataset a calibration was made from: the folder calibration.json names, else OUT's
    parent (the default OUT is DATASET/calibration)."""
    named = Path(str(_obj(cj.get("dataset", {})).get("folder", "")))
    for cand in (named, Path(out_dir).resolve().parent):
        if str(cand) and (cand / "dataset.json").is_file():
            return cand
    raise OutputFolderError(f"{Path(out_dir) / 'calibration.json'}: its dataset {str(named)!r} is not there (nor is "
                            f"{Path(out_dir).resolve().parent} a dataset); give it with --dataset")


def _split(v: JsonValue) -> SplitMetrics | None:
    if not v:
        return None
    d = _obj(v)

    def f(k: str) -> float:
        x = d.get(k)
        return float("nan") if x is None else _float(x)

    return SplitMetrics(_int(d["n_shots"]), f("fitness"), f("position_m"), f("rotation_rad"), f("z_rotation_rad"),
                        f("reprojection_px"))


def _T(d: JsonValue) -> F64:
    return np.asarray(_obj(d)["T"], dtype=np.float64)


def rebuild_run(out_dir: Path, dataset: Path | None = None, progress: Progress | None = None) -> CalibrationRun:
    """The ``CalibrationRun`` behind OUT (see the module docstring). Raises OutputFolderError for
    a missing or old calibration.json, DatasetError when the dataset changed since."""
    from calib.identify import DropKind, DroppedParameter, Identifiability, IdentificationResult, SolverStatus
    from calib.model import KinematicModel
    from station.calibrate import observe_dataset
    from station.dataset import load_dataset

    out_dir = Path(out_dir)
    cj = read_calibration_json(out_dir)
    folder = Path(dataset) if dataset is not None else dataset_folder_of(out_dir, cj)
    ds = load_dataset(folder, check_images=False)
    fp = ds.fingerprint()
    calibrated = _obj(cj["dataset"])["fingerprint_sha256"]
    if fp != calibrated:
        raise DatasetError(f"{folder}: the dataset changed since {out_dir / 'calibration.json'} was written (sha256 "
                           f"{fp[:12]}…, calibrated {str(calibrated)[:12]}…); run "
                           "`station calibrate` again")
    o = dict(_obj(cj["options"]))
    options = CalibrateOptions(
        preconditioning=str(cj["preconditioning"]), verify_fraction=_float(o["verify_fraction"]), seed=_int(o["seed"]),
        verify_ids=None if o.get("verify_ids") is None else tuple(_int(i) for i in _list(o["verify_ids"])),
        L_m=_number_or_none(o.get("L_m")),
        min_corners=_int(o["min_corners"]), outlier_factor=_float(o["outlier_factor"]), compare=bool(o["compare"]),
        sigma_floor_m=_number_or_none(o.get("sigma_floor_m")), sigma_floor_rad=_number_or_none(o.get("sigma_floor_rad")),
        encoder_sigma_rad=_number_or_none(o.get("encoder_sigma_rad")),
        refine_intrinsics=bool(o.get("refine_intrinsics", False)),
        robust=bool(o.get("robust", False)), min_nested=_int(o.get("min_nested", 0)),
    )
    if options.refine_intrinsics:  # the refined intrinsics' report needs the fit's own objects
        raise OutputFolderError(f"{out_dir / 'calibration.json'}: a --refine-intrinsics run; its report is rebuilt by "
                                "running `station calibrate` again")
    model = KinematicModel.from_urdf(ds.urdf_text(), ds.robot.base_frame, ds.robot.flange_frame, ds.robot.joints,
                                     ds.mount)
    observed, _ = observe_dataset(ds, options, progress)
    by_id = {s.id: s for s in observed}
    shots = _obj(cj["shots"])
    ident_ids = tuple(_int(i) for i in _list(shots["identification_ids"]))
    ver_ids = tuple(_int(i) for i in _list(shots["verification_ids"]))
    wanted = set(ident_ids) | set(ver_ids)
    lost = sorted(wanted - set(by_id))
    if lost:
        raise DatasetError(f"{folder}: shot(s) {lost} that the calibration used are not usable now")
    used = tuple(s for s in observed if s.id in wanted)

    raw_params = _list(cj["parameters"])
    if len(raw_params) != model.n_candidates:
        raise OutputFolderError(f"{out_dir / 'calibration.json'}: {len(raw_params)} parameters, but the dataset's URDF "
                                f"gives {model.n_candidates} candidates")
    params = [_obj(p) for p in raw_params]
    names = tuple(str(p["name"]) for p in params)
    exported = tuple(i for i, p in enumerate(params) if p["status"] == "identified")
    kept = tuple(i for i, p in enumerate(params) if p["status"] == "identified" or "model_selection" in str(p.get("reason")))
    dropped = tuple(DroppedParameter(i, names[i], DropKind.REDUNDANT if "redundant" in str(p.get("reason"))
                                     else DropKind.UNOBSERVABLE, (), str(p.get("reason") or ""))
                    for i, p in enumerate(params) if i not in kept)
    ident = Identifiability(kept, dropped, len(kept), np.zeros(0), 0.0, tuple(names[i] for i in kept))
    std = np.array([np.nan if p["std"] is None else _float(p["std"]) for p in params])
    corr = np.asarray(cj["correlation"] if cj.get("correlation") is not None else np.zeros((0, 0)), dtype=np.float64)

    methods = []
    chosen = None
    details_of = _obj(cj.get("methods_details") or {})
    for m in (_obj(v) for v in _list(cj["methods"])):
        x = np.asarray(m["x"], dtype=np.float64)
        # The model's two mounts (calib.model): eye-to-hand they are T_camera_base and T_flange_board.
        if model.mount == "eye-to-hand":
            Tbb, Tfc = _T(m["T_camera_base"]), _T(m["T_flange_board"])
        else:
            Tbb, Tfc = _T(m["T_board_base"]), _T(m["T_flange_camera"])
        res = None
        sv_raw = m.get("solver")
        if sv_raw is not None:
            sv = _obj(sv_raw)
            is_chosen = m["name"] == cj["exported_method"]
            ps = exported if is_chosen else kept
            res = IdentificationResult(
                x, ps, tuple(names[i] for i in ps), bool(sv["success"]), SolverStatus(_int(sv["status"])),
                str(sv["message"]), _int(sv["iterations"]), _float(sv["cost"]), (),
                std if is_chosen else np.full(len(params), np.nan),
                corr if is_chosen else np.full((len(ps), len(ps)), np.nan),
                _float(sv["condition_number"]) if sv.get("condition_number") is not None else float("nan"), Tbb, Tfc,
                str(sv.get("preconditioner") or ""), _int(sv.get("n_equations") or 0),
                float("nan") if sv.get("sigma2") is None else _float(sv["sigma2"]))
        name = m["name"]
        if not isinstance(name, str):
            raise TypeError(f"calibration.json: a method's name is a {type(name).__name__}")
        mr = MethodResult(name, _split(m.get("identification")), _split(m.get("verification")),
                          _split(m.get("truth")), Tbb, Tfc, x, res, details=_details(details_of.get(name)))
        methods.append(mr)
        if m["name"] == cj["exported_method"]:
            chosen = mr
    if chosen is None:
        raise OutputFolderError(f"{out_dir / 'calibration.json'}: exported method {cj['exported_method']!r} not among its methods")

    selection = None
    sel_raw = cj.get("model_selection")
    if sel_raw:
        sel = _obj(sel_raw)
        cands = tuple(_candidate(_obj(c)) for c in _list(sel["candidates"]))
        cand_names = [c.name for c in cands]
        picked = sel["chosen"]
        selection = Selection(cands, cand_names.index(picked) if isinstance(picked, str) and picked in cand_names
                              else len(cands) - 1,
                              tuple(str(step) for step in _list(sel.get("steps", []))), _int(sel.get("folds") or 0))
    excluded = tuple((_int(e["id"]), str(e["reason"])) for e in (_obj(v) for v in _list(shots.get("excluded", []))))
    timings = {k: _number(v) for k, v in _obj(cj.get("timings_s") or {}).items()}
    return CalibrationRun(ds, fp, options, model, used, excluded, ident_ids, ver_ids, ident, tuple(methods), chosen,
                          timings, encoder_sigma_rad=_number_or_none(cj.get("encoder_sigma_rad")),
                          selection=selection, uncertainty=_uncertainty(cj.get("uncertainty")),
                          independent=_independent(cj.get("independent_verification")))


def _independent(d: JsonValue) -> IndependentVerification | None:
    """station.independent.IndependentVerification from calibration.json (None when absent): its
    numbers are kept as they were computed (the verification dataset is not read again)."""
    if not d:
        return None
    from station.independent import IndependentVerification

    return IndependentVerification.from_json(_obj(d))


def _candidate(c: JsonObject) -> Candidate:
    """A do-no-harm candidate from calibration.json's "model_selection" (params: its indices, or
    as many as n_params said, in files that did not list them)."""
    n_params = _int(c["n_params"])
    params = tuple(_int(i) for i in _list(c["params"])) if "params" in c else tuple(range(n_params))
    return Candidate(str(c["name"]), params, _number_or_none(c.get("cv_position_m")),
                     _number_or_none(c.get("cv_rotation_rad")), _number_or_none(c.get("verification_position_m")),
                     _number_or_none(c.get("verification_rotation_rad")), str(c.get("note") or ""))


def _uncertainty(v: JsonValue) -> VerificationUncertainty | None:
    """station.ml.VerificationUncertainty from calibration.json's "uncertainty" (None when absent)."""
    if not v:
        return None
    from station.ml import VerificationUncertainty

    u = _obj(v)
    shots = [_obj(s) for s in _list(u["shots"])]

    def col(key: str) -> F64:
        return np.array([_float(s[key]) for s in shots], dtype=np.float64)

    truth = bool(shots) and "truth_position_m" in shots[0]
    return VerificationUncertainty(
        tuple(_int(s["id"]) for s in shots), col("predicted_position_m"), col("predicted_rotation_rad"),
        col("model_position_m"), col("model_rotation_rad"), col("error_position_m"), col("error_rotation_rad"),
        col("truth_position_m") if truth else None, col("truth_rotation_rad") if truth else None,
        _float(u["encoder_sigma_rad"]), str(u["source"]))


def _details(v: JsonValue) -> MethodDetails | None:
    """station.ml.MethodDetails from calibration.json's "methods_details" entry (None when absent):
    what the reports show (rejections, noise levels, the variance mode's noise model)."""
    if not v:
        return None
    from calib.variance import PoseNoise
    from station.ml import MethodDetails

    d = _obj(v)
    pn_raw = d.get("pose_noise")
    pose_noise = None
    if pn_raw:
        pn = _obj(pn_raw)
        # describe() reads these fields only; redundancy and iterations are not in the report
        pose_noise = PoseNoise(_float(pn["sigma_position_m"]), _float(pn["sigma_rotation_rad"]),
                               _float(pn["sigma_encoder_rad"]), (0.0, 0.0, 0.0), 0, str(pn.get("fallback") or ""),
                               tuple(str(n) for n in _list(pn.get("notes") or [])))
    return MethodDetails(
        tuple((_int(r["shot"]), None if r.get("corner") is None else _int(r["corner"]), str(r["reason"]))
              for r in (_obj(x) for x in _list(d.get("rejections", [])))),
        {str(k): _float(x) for k, x in _obj(d.get("noise") or {}).items()}, pose_noise,
        covariance_source=str(d.get("covariance_source") or ""))


__all__ = ["OutputFolderError", "dataset_folder_of", "read_calibration_json", "rebuild_run"]
