"""Model history of a station folder: every model, accepted or rejected, with its data.

DIR/models/<id>/ holds
    model.json       the identified model in machine form (nominal URDF reference, candidate vector x
                     relative to the Shah guess T0, identified parameters and their covariance,
                     noise model), the dataset fingerprint, the run folder holding the dataset,
                     creation time, software version; ``ModelKinematics`` predicts from it
    nominal.urdf     the nominal URDF the model corrects (so the folder stands alone)
    corrected.urdf, calibration.json, report.md, errors.png, report.html   as ``station calibrate`` writes them
    verdict.json     accepted or rejected, every gate with its value and threshold, the reason

A model folder is written under models/.incoming-<id>-<pid>/ and renamed into place when complete,
so models/ never shows half a model; a crash leaves only an .incoming folder, ignored by ``list``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NotRequired, TypedDict

import numpy as np
from numpy.typing import NDArray

from calib.model import KinematicModel
from drivers.protocols import JsonObject, JsonValue
from station.fileio import fsync_dir, json_float, json_int
from station.stationdir import StationDir, StationDirError, iso, read_json, utc_now, write_json

if TYPE_CHECKING:
    from station.calibadapter import RunFacts

F64 = NDArray[np.float64]

MODEL_JSON = "model.json"
VERDICT_JSON = "verdict.json"
NOMINAL_URDF = "nominal.urdf"
MODEL_FORMAT = "station.model/1"
COPIED_OUTPUTS = ("corrected.urdf", "calibration.json", "report.md", "errors.png", "report.html")


class ModelStoreError(StationDirError):
    """A model folder is missing or corrupted. Names the folder and the file at fault."""


def _arr(d: Mapping[str, object], key: str, shape: tuple[int, ...] | None, where: Path) -> F64:
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except KeyError as e:
        raise ModelStoreError(f"{where}: field {key!r} missing") from e
    except (TypeError, ValueError) as e:
        raise ModelStoreError(f"{where}: field {key!r} is not numeric: {e}") from e
    if shape is not None and a.shape != shape:
        raise ModelStoreError(f"{where}: field {key!r} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ModelStoreError(f"{where}: field {key!r} has non-finite values")
    return a


@dataclass(frozen=True, eq=False)
class ModelKinematics:
    """A stored model ready to predict. x (n_candidates,) relative to T0_board_base /
    T0_flange_camera; params the identified indices, cov (k, k) their covariance (SI);
    encoder_sigma_rad the joint-reading noise its fit used (0 if none); sigma floors as the
    weighted mode adds them to every PnP covariance."""

    model: KinematicModel
    x: F64
    params: tuple[int, ...]
    cov: F64
    T0_board_base: F64
    T0_flange_camera: F64
    encoder_sigma_rad: float
    sigma_floor_m: float
    sigma_floor_rad: float
    L: float
    residual_dof: int | None = None  # of the fit: how well its noise level (sigma^2, joint noise) is known

    def predict(self, q: F64) -> F64:
        """T_board_camera (N, 4, 4) at joint readings q (N, n) rad."""
        return self.model.predict(np.atleast_2d(q), self.x, self.T0_board_base, self.T0_flange_camera)

    def prediction_cov(self, q: F64) -> F64:
        """(N, 6, 6) covariance of the predicted camera pose (board-aligned twist: dP m, rotation rad)
        from the parameter covariance: J C J^T, J the model Jacobian of the identified parameters."""
        _, J = self.model.jacobian(np.atleast_2d(q), self.x, self.T0_board_base, self.T0_flange_camera,
                                   cols=list(self.params))
        return J @ self.cov @ np.swapaxes(J, 1, 2)

    def encoder_cov(self, q: F64) -> F64:
        """(N, 6, 6) pose covariance of the joint-reading noise: sigma^2 J_q J_q^T."""
        q = np.atleast_2d(q)
        if self.encoder_sigma_rad <= 0:
            return np.zeros((q.shape[0], 6, 6))
        offsets = [c for c, p in enumerate(self.model.candidates) if p.kind == "offset"]
        _, Jq = self.model.jacobian(q, self.x, self.T0_board_base, self.T0_flange_camera, cols=offsets)
        return self.encoder_sigma_rad**2 * (Jq @ np.swapaxes(Jq, 1, 2))

    def T_board_base(self) -> F64:
        return self.model.T_board_base(self.x, self.T0_board_base)

    def T_flange_camera(self) -> F64:
        return self.model.T_flange_camera(self.x, self.T0_flange_camera)

    def parts(self) -> dict[str, F64]:
        """Every physical part the model places, as (4, 4): board -> base, each joint's origin
        correction (offset folded in), flange -> camera."""
        out = {"board->base": self.T_board_base()}
        out.update({f"joint {k}": v for k, v in self.model.origin_corrections(self.x).items()})
        out["flange->camera"] = self.T_flange_camera()
        return out


@dataclass(frozen=True)
class StoredModel:
    """One model folder, read and checked. data: model.json; verdict: verdict.json."""

    id: str
    folder: Path
    data: JsonObject
    verdict: JsonObject

    @property
    def accepted(self) -> bool:
        return self.verdict.get("verdict") == "accepted"

    def held_out(self) -> JsonObject:
        """model.json's held-out errors: n, position_m, rotation_rad ({} when absent)."""
        ho = self.data.get("held_out")
        return dict(ho) if isinstance(ho, dict) else {}

    def dataset_field(self, key: str) -> JsonValue:
        """A field of model.json's "dataset" record (fingerprint_sha256, run, folder); None when absent."""
        ds = self.data.get("dataset")
        return ds.get(key) if isinstance(ds, dict) else None

    def kinematics(self) -> ModelKinematics:
        where = self.folder / MODEL_JSON
        d = self.data
        rb = d.get("robot")
        if not isinstance(rb, dict):
            raise ModelStoreError(f"{where}: field 'robot' missing")
        urdf = self.folder / str(rb.get("nominal_urdf", NOMINAL_URDF))
        try:
            text = urdf.read_text()
        except OSError as e:
            raise ModelStoreError(f"{urdf}: cannot read the model's nominal URDF: {e}") from e
        try:
            joints = rb.get("joints") or []
            if not isinstance(joints, list):
                raise TypeError(f"joints {joints!r} is not a list")
            model = KinematicModel.from_urdf(text, str(rb["base_frame"]), str(rb["flange_frame"]),
                                             tuple(str(j) for j in joints) or None)
        except (KeyError, Exception) as e:  # a URDF pinocchio cannot read is a corrupted folder here
            raise ModelStoreError(f"{urdf}: cannot build the model: {e}") from e
        x = _arr(d, "x", (model.n_candidates,), where)
        try:
            raw = d["params"]
            if not isinstance(raw, list):
                raise TypeError(f"params {raw!r} is not a list")
            params = tuple(_int(i) for i in raw)
        except (KeyError, TypeError, ValueError) as e:
            raise ModelStoreError(f"{where}: field 'params' missing or malformed") from e
        if any(not 0 <= i < model.n_candidates for i in params):
            raise ModelStoreError(f"{where}: field 'params' has indices out of range")
        cov = _arr(d, "cov", (len(params), len(params)), where)
        return ModelKinematics(
            model, x, params, cov, _arr(d, "T0_board_base", (4, 4), where), _arr(d, "T0_flange_camera", (4, 4), where),
            _float(d.get("encoder_sigma_rad") or 0.0), _float(d.get("sigma_floor_m", 1e-6)),
            _float(d.get("sigma_floor_rad", 5e-6)), _float(d.get("L_m", 0.8)),
            dof if isinstance(dof := d.get("residual_dof"), int) else None,
        )

    def summary(self, current: str | None) -> JsonObject:
        """One row of ``station models list``: id, verdict, reason, created, current, held-out errors,
        method, run."""
        ho = self.held_out()
        return {
            "id": self.id,
            "verdict": self.verdict.get("verdict"),
            "reason": self.verdict.get("reason"),
            "created": self.data.get("created"),
            "current": self.id == current,
            "held_out_position_m": ho.get("position_m"),
            "held_out_rotation_rad": ho.get("rotation_rad"),
            "held_out_shots": ho.get("n"),
            "method": self.data.get("method"),
            "run": self.dataset_field("run"),
        }


def _float(v: JsonValue) -> float:
    return json_float(v, "model.json: ")


def _int(v: JsonValue) -> int:
    return json_int(v, "model.json: ")


# ----------------------------------------------------------------------------------------------
# Reading


def load_model(sd: StationDir, model_id: str) -> StoredModel:
    """Read models/<id>/ (ModelStoreError naming the file when missing or corrupted)."""
    if not model_id or "/" in model_id or model_id.startswith("."):
        raise ModelStoreError(f"{sd.models_dir}: {model_id!r} is not a model id")
    folder = sd.models_dir / model_id
    if not folder.is_dir():
        known = ", ".join(model_ids(sd)[-5:]) or "none yet"
        raise ModelStoreError(f"{folder}: no such model (latest: {known}; see `station models list --station {sd.root}`)")
    try:
        data = read_json(folder / MODEL_JSON, "model record")
        verdict = read_json(folder / VERDICT_JSON, "verdict")
    except StationDirError as e:
        raise ModelStoreError(f"model {model_id} is corrupted: {e}") from e
    if data.get("format") != MODEL_FORMAT:
        raise ModelStoreError(f"model {model_id} is corrupted: {folder / MODEL_JSON}: format {data.get('format')!r}, "
                              f"expected {MODEL_FORMAT!r}")
    if verdict.get("verdict") not in ("accepted", "rejected"):
        raise ModelStoreError(f"model {model_id} is corrupted: {folder / VERDICT_JSON}: verdict "
                              f"{verdict.get('verdict')!r} (expected accepted or rejected)")
    return StoredModel(model_id, folder, data, verdict)


def model_ids(sd: StationDir) -> list[str]:
    """Ids of the model folders, oldest first (ids sort by creation time)."""
    if not sd.models_dir.is_dir():
        return []
    return sorted(p.name for p in sd.models_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


def list_models(sd: StationDir) -> list[tuple[str, StoredModel | None, str]]:
    """(id, model or None, error) for every model folder: a corrupted one is listed with its error
    and does not stop the others from being listed."""
    out: list[tuple[str, StoredModel | None, str]] = []
    for mid in model_ids(sd):
        try:
            out.append((mid, load_model(sd, mid), ""))
        except ModelStoreError as e:
            out.append((mid, None, str(e)))
    return out


def current_model(sd: StationDir) -> StoredModel | None:
    """The model ``current`` names (None when there is none yet); ModelStoreError when it is
    corrupted, with what to do."""
    cid = sd.current_id()
    if cid is None:
        return None
    try:
        m = load_model(sd, cid)
        m.kinematics()
    except ModelStoreError as e:
        raise ModelStoreError(f"the current model cannot be used: {e}; roll back with "
                              f"`station models use ID --station {sd.root}`") from e
    return m


# ----------------------------------------------------------------------------------------------
# Writing


def new_model_id(sd: StationDir) -> str:
    base = f"{utc_now():%Y%m%d-%H%M%S}"
    taken = set(model_ids(sd))
    if base not in taken:
        return base
    n = 2
    while f"{base}-{n}" in taken:
        n += 1
    return f"{base}-{n}"


def model_record(facts: RunFacts, model_id: str, run_rel: str, dataset_rel: str) -> JsonObject:
    """model.json for the exported model of a calibration (``station.calibadapter.RunFacts``)."""
    from station import __version__
    from station.fileio import to_jsonable

    f = facts
    ver = f.split(f.verification_ids)
    held: dict[str, float] = {"n": len(ver)}
    if ver:
        from station.modelselect import pose_errors

        T = f.model.predict(np.stack([s.q for s in ver]), f.x, f.T0_board_base, f.T0_flange_camera)
        dp, dr = pose_errors(T, np.stack([s.T_board_camera for s in ver]))
        held.update(position_m=float(dp.mean()), rotation_rad=float(dr.mean()))
    ds = f.dataset
    rec: dict[str, object] = {
        "format": MODEL_FORMAT,
        "id": model_id,
        "created": iso(),
        "software": {"name": "calibration-station", "version": __version__},
        "dataset": {"fingerprint_sha256": f.fingerprint, "run": run_rel, "folder": dataset_rel},
        "robot": {"nominal_urdf": NOMINAL_URDF, "base_frame": ds.robot.base_frame,
                  "flange_frame": ds.robot.flange_frame, "joints": list(f.model.joint_names)},
        "method": f.name,
        "preconditioning": f.preconditioning,
        "L_m": f.L,
        "sigma_floor_m": f.sigma_floor_m,
        "sigma_floor_rad": f.sigma_floor_rad,
        "encoder_sigma_rad": f.encoder_sigma_rad or 0.0,
        "x": f.x,
        "params": list(f.params),
        "param_names": [f.model.candidates[i].name for i in f.params],
        "std": [float(f.std[i]) for i in f.params],
        "cov": f.cov,
        "T0_board_base": f.T0_board_base,
        "T0_flange_camera": f.T0_flange_camera,
        "T_board_base": f.model.T_board_base(f.x, f.T0_board_base),
        "T_flange_camera": f.model.T_flange_camera(f.x, f.T0_flange_camera),
        "sigma2": f.sigma2,
        "residual_dof": f.residual_dof,
        "held_out": held,
        "selection": f.selection,
    }
    if f.truth_position_m is not None:
        rec["truth"] = {"position_m": f.truth_position_m, "rotation_rad": f.truth_rotation_rad}
    plain: JsonObject = to_jsonable(rec)
    return plain


def publish_model(sd: StationDir, model_id: str, record: Mapping[str, object], verdict: Mapping[str, object],
                  urdf_text: str, outputs: Sequence[Path] = ()) -> StoredModel:
    """Write models/<id>/ completely under a temporary name, then rename it into place."""
    sd.models_dir.mkdir(parents=True, exist_ok=True)
    final = sd.models_dir / model_id
    if final.exists():
        raise ModelStoreError(f"{final}: already exists")
    tmp = sd.models_dir / f".incoming-{model_id}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        for p in outputs:
            p = Path(p)
            if p.is_file():
                shutil.copy2(p, tmp / p.name)
        (tmp / NOMINAL_URDF).write_text(urdf_text)
        write_json(tmp / MODEL_JSON, record)
        write_json(tmp / VERDICT_JSON, verdict)
        for p in tmp.iterdir():  # every file durable before the folder appears
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
        fsync_dir(tmp)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(sd.models_dir)
    return load_model(sd, model_id)


# ----------------------------------------------------------------------------------------------
# Comparing


def _rot_angle(R: F64) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class PartChange(TypedDict):
    """The change of one physical part (``ModelKinematics.parts``) between two models."""

    part: str
    translation_m: float
    rotation_rad: float


class ParameterChange(TypedDict):
    """One identified parameter's change between two models, in ``unit`` (m or rad), with the std
    of the change and how many of them it is (None without an uncertainty); flag: beyond 3 sigma."""

    name: str
    unit: str
    change: float
    std: float
    sigmas: float | None
    flag: bool


class CameraPoseChange(TypedDict):
    """How far the camera pose predicted by two models differs at a set of views (m, rad)."""

    views: int
    mean_position_m: float
    max_position_m: float
    mean_rotation_rad: float
    max_rotation_rad: float


class ModelDiff(TypedDict):
    """``diff_models``: model ids a -> b, parameter and part changes, camera pose change at views."""

    a: str
    b: str
    parameters: list[ParameterChange]
    parts: list[PartChange]
    camera_pose_change: NotRequired[CameraPoseChange]
    views_from: NotRequired[str]  # set by `station models diff`: where the views came from


def part_changes(a: ModelKinematics, b: ModelKinematics) -> list[PartChange]:
    """Per physical part, the change from a to b: translation (m) and rotation (rad)."""
    pa, pb = a.parts(), b.parts()
    out: list[PartChange] = []
    for name in pa:
        if name not in pb:
            continue
        D = np.linalg.inv(pa[name]) @ pb[name]
        out.append({"part": name, "translation_m": float(np.linalg.norm(D[:3, 3])), "rotation_rad": _rot_angle(D[:3, :3])})
    return out


def diff_models(a: StoredModel, b: StoredModel, q_views: F64 | None = None) -> ModelDiff:
    """Parameter changes from a to b with their uncertainties (|change| > 3 sigma flagged), the
    change of every physical part, and the camera pose change at the views q_views (N, n)."""
    from calib.se3 import log6

    ka, kb = a.kinematics(), b.kinematics()
    if ka.model.candidates != kb.model.candidates:
        raise ModelStoreError(f"models {a.id} and {b.id} are of different robots: cannot compare their parameters")
    sa = dict(zip(ka.params, np.sqrt(np.maximum(np.diag(ka.cov), 0.0)), strict=True))
    sb = dict(zip(kb.params, np.sqrt(np.maximum(np.diag(kb.cov), 0.0)), strict=True))
    rows = []
    cand = ka.model.candidates
    # base and camera twists are relative to each run's own Shah guess: compare the transforms
    for group, Ta, Tb in (("base", ka.T_board_base(), kb.T_board_base()), ("camera", ka.T_flange_camera(), kb.T_flange_camera())):
        xi = log6(np.linalg.inv(Ta) @ Tb)
        idx = [i for i, p in enumerate(cand) if p.group == group]
        for k, i in enumerate(idx):
            rows.append((cand[i], float(xi[k]), sa.get(i), sb.get(i)))
    for i, p in enumerate(cand):
        if p.group == "joint" and (i in sa or i in sb):
            rows.append((p, float(kb.x[i] - ka.x[i]), sa.get(i), sb.get(i)))
    params: list[ParameterChange] = []
    for p, d, s1, s2 in rows:
        if s1 is None and s2 is None:
            continue
        s = float(np.sqrt((s1 or 0.0) ** 2 + (s2 or 0.0) ** 2))
        angular = p.kind.startswith("r") or (p.kind == "offset" and ka.model.joint_types[ka.model.joint_names.index(p.joint)] == "revolute")
        params.append({"name": p.name, "unit": "rad" if angular else "m", "change": d, "std": s,
                       "sigmas": abs(d) / s if s > 0 else None, "flag": bool(s > 0 and abs(d) > 3 * s)})
    out: ModelDiff = {"a": a.id, "b": b.id, "parameters": params, "parts": part_changes(ka, kb)}
    if q_views is not None and len(q_views):
        from station.modelselect import pose_errors

        dp, dr = pose_errors(ka.predict(q_views), kb.predict(q_views))
        out["camera_pose_change"] = {"views": int(len(q_views)), "mean_position_m": float(dp.mean()),
                                     "max_position_m": float(dp.max()), "mean_rotation_rad": float(dr.mean()),
                                     "max_rotation_rad": float(dr.max())}
    return out


def dumps(obj: object) -> str:
    from station.fileio import to_jsonable

    return json.dumps(to_jsonable(obj), indent=2)


__all__ = [
    "CameraPoseChange",
    "ModelDiff",
    "ModelKinematics",
    "ModelStoreError",
    "ParameterChange",
    "PartChange",
    "StoredModel",
    "current_model",
    "diff_models",
    "list_models",
    "load_model",
    "model_ids",
    "model_record",
    "new_model_id",
    "part_changes",
    "publish_model",
]
