"""Independent verification (issue 12, "Generalisation"): the exported model on a SEPARATE
acquisition of the same station, planned independently of the identification views (other board
points, other directions, other IK branches where the arm has them).

Held-out shots of one plan share that plan's region of joint space, so their error says little
about the rest of the workspace; an independent plan does. ``station calibrate DATASET
--verify-dataset VDS`` detects VDS's shots like the dataset's, predicts each camera pose with the
identified model at the shot's joint reading, and reports per shot: the position and rotation error
against the PnP measurement (and against the simulator's truth when the shots carry it), the
reprojection error, the predicted 1 sigma from the parameter covariance (``calib.uncertainty``)
and the z statistic achieved / predicted, with a chi-square test of the whole set.

What is compared with what. Against the truth the predicted 1 sigma is the model part plus the
reading's own encoder noise (what separates the prediction from the true pose). Against the PnP
measurement the measurement's own covariance adds (the PnP covariance of the shot); the z values
use the truth when it is known, else the measurement.

This module holds the data, the station check (``check_same_station``) and the report pieces;
``station.calibrate`` computes it, ``station.report`` / ``station.html_report`` show it,
``station.reload`` reads it back from calibration.json. No pipeline imports here.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict, cast

import numpy as np
from numpy.typing import NDArray

from drivers.protocols import JsonObject, JsonValue
from station.dataset import Dataset
from station.errors import DatasetError
from station.fileio import json_float, json_int, json_list, json_object

if TYPE_CHECKING:  # station.results imports this module for its annotations; imported where used
    from station.results import SplitMetrics

F64 = NDArray[np.float64]

# What makes two datasets "the same station": the same robot (URDF copy, frames, joints), camera
# (size, intrinsics, distortion), board (layout, sizes, dictionary) and mount, and for simulated
# acquisitions the same simulated world (arm and world seed). The board's place in the cell and
# the camera's on the flange are what the calibration identifies: a board moved between the two
# acquisitions shows as a large verification error, which is what the report is for.
STATION_PARTS = ("robot", "camera", "board", "mount", "world")


class _Robot(TypedDict):
    urdf_sha256: str
    base: str
    flange: str
    joints: list[str]


class _Camera(TypedDict):
    width: int
    height: int
    K: list[list[float]]
    dist: list[float]


class _World(TypedDict):
    arm: str
    seed: int
    mount: str


class _StationParts(TypedDict):
    """The plain data of each of STATION_PARTS (its keys)."""

    robot: _Robot
    camera: _Camera | None
    board: dict[str, object] | None  # calib.board.BoardSpec.to_dict()
    mount: str
    world: _World | None


def _sha(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _station_parts(ds: Dataset) -> _StationParts:
    """The plain data of each of STATION_PARTS for a dataset (None where a part is absent)."""
    try:
        urdf = hashlib.sha256(ds.urdf_path.read_bytes()).hexdigest()
    except OSError as e:
        raise DatasetError(f"{ds.urdf_path}: cannot read the dataset's URDF: {e}") from e
    cam = ds.camera
    sim = ds.extra.get("sim")  # a simulated acquisition (station acquire --sim, station demo)
    made = ds.extra.get("station")  # a dataset made straight from the world (station.simdata)
    world: _World | None = None
    if isinstance(sim, dict):
        world = {"arm": str(sim.get("arm")), "seed": _int(sim.get("seed", 0)), "mount": str(sim.get("mount", ds.mount))}
    elif isinstance(made, dict) and made.get("kind") == "simulated":
        world = {"arm": str(made.get("robot")), "seed": _int(made.get("seed", 0)), "mount": ds.mount}
    return {
        "robot": {"urdf_sha256": urdf, "base": ds.robot.base_frame, "flange": ds.robot.flange_frame,
                  "joints": list(ds.robot.joints)},
        "camera": None if cam is None else {"width": int(cam.width), "height": int(cam.height),
                                            "K": np.asarray(cam.K, dtype=float).tolist(),
                                            "dist": np.asarray(cam.dist, dtype=float).tolist()},
        "board": None if ds.board is None else ds.board.to_dict(),
        "mount": ds.mount,
        "world": world,
    }


_int, _float, _obj, _list = json_int, json_float, json_object, json_list  # the JSON narrowing (station.fileio)


def station_fingerprint(ds: Dataset) -> str:
    """sha256 (hex) of the station a dataset was acquired on (STATION_PARTS): equal for two
    acquisitions of the same station, whatever their shots."""
    parts = _station_parts(ds)  # exactly the keys STATION_PARTS
    return _sha(parts)


def _what_differs(a: _StationParts, b: _StationParts) -> list[str]:
    out = []
    ra, rb = a["robot"], b["robot"]
    if ra["urdf_sha256"] != rb["urdf_sha256"]:
        out.append("the robot's URDF")
    for label, va, vb in (("base frame", ra["base"], rb["base"]), ("flange frame", ra["flange"], rb["flange"]),
                          ("joints", ra["joints"], rb["joints"])):
        if va != vb:
            out.append(f"the robot's {label} ({va!r} vs {vb!r})")
    ca, cb = a["camera"], b["camera"]
    if (ca is None) != (cb is None):
        out.append("the shots (images in one, measured poses in the other)")
    elif ca is not None and cb is not None:
        if (ca["width"], ca["height"]) != (cb["width"], cb["height"]):
            out.append(f"the camera's image size ({ca['width']}x{ca['height']} vs {cb['width']}x{cb['height']})")
        elif not (np.allclose(ca["K"], cb["K"], rtol=1e-9, atol=1e-9) and len(ca["dist"]) == len(cb["dist"])
                  and np.allclose(ca["dist"], cb["dist"], rtol=1e-9, atol=1e-12)):
            ka, kb = np.asarray(ca["K"]), np.asarray(cb["K"])
            out.append(f"the camera intrinsics (fx {ka[0, 0]:.6g} vs {kb[0, 0]:.6g}, cx {ka[0, 2]:.6g} vs "
                       f"{kb[0, 2]:.6g}, or the distortion)")
    if a["board"] != b["board"]:
        out.append("the board")
    if a["mount"] != b["mount"]:
        out.append(f"the mount ({a['mount']} vs {b['mount']})")
    if a["world"] != b["world"]:
        wa, wb = a["world"], b["world"]
        if wa is None or wb is None:
            out.append("the station (one acquisition is simulated, the other not)")
        else:
            out.append(f"the simulated world ({wa['arm']} seed {wa['seed']} vs {wb['arm']} seed {wb['seed']})")
    return out


def check_same_station(ds: Dataset, vds: Dataset) -> None:
    """DatasetError (one line: what differs) unless vds is a separate acquisition of ds's station."""
    if Path(ds.folder).resolve() == Path(vds.folder).resolve():
        raise DatasetError(f"--verify-dataset {vds.folder}: it is the dataset being calibrated; give a separate "
                           "acquisition of the same station (e.g. station acquire ... --plan-seed N)")
    diff = _what_differs(_station_parts(ds), _station_parts(vds))
    if diff:
        raise DatasetError(f"--verify-dataset {vds.folder}: not an acquisition of the station of {ds.folder}: "
                           f"{'; '.join(diff)} differ{'s' if len(diff) == 1 else ''}")


# --------------------------------------------------------------------------------------------------
# The result


class PositionRotation(TypedDict):
    """One figure for the camera position and one for its rotation (dimensionless ratios)."""

    position: float
    rotation: float


class Chi2(TypedDict):
    """The chi-square test of the whole set: dof (3 per shot), the statistics and their p values."""

    dof: int
    position: float
    rotation: float
    p_position: float
    p_rotation: float


class Summary(TypedDict):
    """``IndependentVerification.summary()``: the figures the verdict and the reports quote (SI
    units; means over the shots; reprojection_px the RMS, None for measured-pose shots; truth_*
    None without the simulator's truth; against: what z and chi2 compare with)."""

    n_shots: int
    position_m: float
    rotation_rad: float
    max_position_m: float
    max_rotation_rad: float
    reprojection_px: float | None
    truth_position_m: float | None
    truth_rotation_rad: float | None
    against: str
    achieved_over_predicted: PositionRotation
    z_rms: PositionRotation
    z_max: PositionRotation
    chi2: Chi2


@dataclass(frozen=True, eq=False)
class IndependentVerification:
    """The exported model on an independent verification dataset (module docstring).

    folder, fingerprint (sha256 of the dataset), station (``station_fingerprint``); n_shots: shots
    in the dataset; ids (V,) the usable ones; excluded: (id, reason) of the others.
    position_m / rotation_rad (V,): error against the PnP measurement; reprojection_px (V,): RMS
    corner reprojection error with the predicted pose (NaN for measured-pose shots);
    truth_position_m / truth_rotation_rad (V,) or None: against the simulator's truth.
    predicted_position_m / predicted_rotation_rad (V,): predicted 1 sigma (RMS) of the camera pose
    at the reading (model + the reading's encoder noise: the error against the truth);
    predicted_meas_* (V,): the same plus the PnP covariance (the error against the measurement);
    chi2_position / chi2_rotation: sum over the shots of e^T Sigma^-1 e (3 dof per shot) with the
    same reference and covariance as z; nearest_q_rad (V,): joint-space distance (rad, revolute
    joints wrapped to (-pi, pi]) to the nearest identification shot; nearest_m (V,): distance of the
    camera position to the nearest identification shot's; methods: (name, metrics against the
    measurement as station.results.SplitMetrics, metrics against the truth or None) of every
    method of the run; encoder_sigma_rad, source: where the prediction's covariance comes from."""

    folder: str
    fingerprint: str
    station: str
    n_shots: int
    ids: tuple[int, ...]
    excluded: tuple[tuple[int, str], ...]
    position_m: F64
    rotation_rad: F64
    reprojection_px: F64
    truth_position_m: F64 | None
    truth_rotation_rad: F64 | None
    predicted_position_m: F64
    predicted_rotation_rad: F64
    predicted_meas_position_m: F64
    predicted_meas_rotation_rad: F64
    chi2_position: float
    chi2_rotation: float
    nearest_q_rad: F64
    nearest_m: F64
    methods: tuple[tuple[str, SplitMetrics | None, SplitMetrics | None], ...]
    encoder_sigma_rad: float
    source: str

    @property
    def against(self) -> str:
        """What the z values and the chi-square compare with: "truth" or "measured poses"."""
        return "truth" if self.truth_position_m is not None else "measured poses"

    def z(self) -> tuple[F64, F64]:
        """Per shot achieved / predicted 1 sigma (position, rotation): against the truth when known
        (prediction: model + reading), else against the measurement (prediction + PnP)."""
        if self.truth_position_m is not None and self.truth_rotation_rad is not None:
            return (self.truth_position_m / np.maximum(self.predicted_position_m, 1e-300),
                    self.truth_rotation_rad / np.maximum(self.predicted_rotation_rad, 1e-300))
        return (self.position_m / np.maximum(self.predicted_meas_position_m, 1e-300),
                self.rotation_rad / np.maximum(self.predicted_meas_rotation_rad, 1e-300))

    def summary(self) -> Summary:
        """The figures the verdict and the reports quote (SI units)."""
        # The chi-square tail scipy.stats' chi2.sf computes, without that module's ~0.45 s import.
        from scipy.special import chdtrc

        from calib.metrics import rms

        zp, zr = self.z()
        ep = self.truth_position_m if self.truth_position_m is not None else self.position_m
        er = self.truth_rotation_rad if self.truth_rotation_rad is not None else self.rotation_rad
        sp = self.predicted_position_m if self.truth_position_m is not None else self.predicted_meas_position_m
        sr = self.predicted_rotation_rad if self.truth_position_m is not None else self.predicted_meas_rotation_rad
        rp = self.reprojection_px[np.isfinite(self.reprojection_px)]
        dof = 3 * len(self.ids)
        return {
            "n_shots": len(self.ids),
            "position_m": float(np.mean(self.position_m)),
            "rotation_rad": float(np.mean(self.rotation_rad)),
            "max_position_m": float(np.max(self.position_m)),
            "max_rotation_rad": float(np.max(self.rotation_rad)),
            "reprojection_px": rms(rp) if rp.size else None,
            "truth_position_m": None if self.truth_position_m is None else float(np.mean(self.truth_position_m)),
            "truth_rotation_rad": None if self.truth_rotation_rad is None else float(np.mean(self.truth_rotation_rad)),
            "against": self.against,
            # RMS achieved over RMS predicted (pooled: the views with the largest errors weigh most)
            "achieved_over_predicted": {"position": rms(ep) / max(rms(sp), 1e-300),
                                        "rotation": rms(er) / max(rms(sr), 1e-300)},
            # RMS over the shots of each shot's achieved / predicted (every view weighs alike)
            "z_rms": {"position": rms(zp), "rotation": rms(zr)},
            "z_max": {"position": float(np.max(zp)), "rotation": float(np.max(zr))},
            "chi2": {"dof": dof, "position": self.chi2_position, "rotation": self.chi2_rotation,
                     "p_position": float(chdtrc(dof, self.chi2_position)),
                     "p_rotation": float(chdtrc(dof, self.chi2_rotation))},
        }

    def to_json(self) -> JsonObject:
        """calibration.json's "independent_verification" (read back by ``from_json``)."""
        def col(v: F64 | None) -> list[JsonValue] | None:
            return None if v is None else [float(x) if np.isfinite(x) else None for x in v]

        def split(m: SplitMetrics | None) -> JsonObject | None:
            return None if m is None else {"n_shots": m.n_shots, "fitness": m.fitness, "position_m": m.position_m,
                                           "rotation_rad": m.rotation_rad, "z_rotation_rad": m.z_rotation_rad,
                                           "reprojection_px": m.reprojection_px}

        return {
            "dataset": {"folder": self.folder, "fingerprint_sha256": self.fingerprint, "station_sha256": self.station,
                        "shots": self.n_shots},
            "excluded": [{"id": i, "reason": r} for i, r in self.excluded],
            "source": self.source,
            "encoder_sigma_rad": self.encoder_sigma_rad,
            # A TypedDict of JSON values; mypy does not take a TypedDict for a dict[str, JsonValue].
            "summary": cast(JsonObject, self.summary()),
            "methods": [{"name": n, "measured": split(m), "truth": split(t)} for n, m, t in self.methods],
            "shots": {
                "ids": list(self.ids), "position_m": col(self.position_m), "rotation_rad": col(self.rotation_rad),
                "reprojection_px": col(self.reprojection_px), "truth_position_m": col(self.truth_position_m),
                "truth_rotation_rad": col(self.truth_rotation_rad),
                "predicted_position_m": col(self.predicted_position_m),
                "predicted_rotation_rad": col(self.predicted_rotation_rad),
                "predicted_meas_position_m": col(self.predicted_meas_position_m),
                "predicted_meas_rotation_rad": col(self.predicted_meas_rotation_rad),
                "z_position": col(self.z()[0]), "z_rotation": col(self.z()[1]),
                "nearest_identification_q_rad": col(self.nearest_q_rad),
                "nearest_identification_m": col(self.nearest_m),
            },
        }

    @classmethod
    def from_json(cls, d: JsonObject) -> IndependentVerification:
        """The inverse of ``to_json`` (``station report`` rebuilding a run). TypeError / KeyError /
        ValueError for an entry of the wrong kind (``station.reload`` reports them with the file)."""
        from station.results import SplitMetrics

        s = _obj(d["shots"])

        def col(k: str) -> F64 | None:
            v = s.get(k)
            return None if v is None else np.array([np.nan if x is None else _float(x) for x in _list(v)],
                                                   dtype=np.float64)

        def split(v: JsonValue) -> SplitMetrics | None:
            if not v:
                return None
            m = _obj(v)
            def f(k: str) -> float:
                return float("nan") if m.get(k) is None else _float(m[k])

            return SplitMetrics(_int(m["n_shots"]), f("fitness"), f("position_m"), f("rotation_rad"),
                                f("z_rotation_rad"), f("reprojection_px"))

        ds, chi2 = _obj(d["dataset"]), _obj(_obj(d["summary"])["chi2"])
        def need(k: str) -> F64:
            v = col(k)
            return v if v is not None else np.zeros(0)

        methods = [_obj(m) for m in _list(d["methods"])]
        excluded = [_obj(e) for e in _list(d["excluded"])]
        return cls(str(ds["folder"]), str(ds["fingerprint_sha256"]), str(ds["station_sha256"]), _int(ds["shots"]),
                   tuple(_int(i) for i in _list(s["ids"])), tuple((_int(e["id"]), str(e["reason"])) for e in excluded),
                   need("position_m"), need("rotation_rad"), need("reprojection_px"), col("truth_position_m"),
                   col("truth_rotation_rad"), need("predicted_position_m"), need("predicted_rotation_rad"),
                   need("predicted_meas_position_m"), need("predicted_meas_rotation_rad"),
                   _float(chi2["position"]), _float(chi2["rotation"]),
                   need("nearest_identification_q_rad"), need("nearest_identification_m"),
                   tuple((str(m["name"]), split(m.get("measured")), split(m.get("truth"))) for m in methods),
                   _float(d["encoder_sigma_rad"]), str(d["source"]))


# --------------------------------------------------------------------------------------------------
# Report pieces


def within_tolerance(iv: IndependentVerification, max_position_m: float, max_rotation_rad: float) -> bool:
    """The [acceptance] rule the held-out shots follow, on the independent set: mean errors
    against the measured poses within the thresholds."""
    s = iv.summary()
    return bool(s["position_m"] <= max_position_m and s["rotation_rad"] <= max_rotation_rad)


def headline(iv: IndependentVerification) -> str:
    """One line: the independent verification error and how it compares with the prediction."""
    s = iv.summary()
    z = s["z_rms"]
    line = (f"independent verification ({s['n_shots']} shots of {Path(iv.folder).name}): camera error "
            f"{s['position_m'] * 1e6:.1f} µm / {s['rotation_rad'] * 1e6:.1f} µrad mean against PnP")
    tp, tr = s["truth_position_m"], s["truth_rotation_rad"]
    if tp is not None and tr is not None:  # both or neither
        line += f", {tp * 1e6:.1f} µm / {tr * 1e6:.1f} µrad against the truth"
    return line + f"; achieved / predicted 1σ (RMS z) {z['position']:.2f} position, {z['rotation']:.2f} rotation"


def markdown(iv: IndependentVerification, heads: list[str], alpha: float) -> list[str]:
    """report.md section (markdown lines); heads: the run's method names (the table's columns);
    alpha: the [acceptance] check_alpha of the chi-square test."""
    s = iv.summary()
    chi = s["chi2"]
    against = "the simulator's truth" if iv.truth_position_m is not None else "the measured (PnP) poses"
    out = ["", "## Independent verification dataset", "",
           f"`{iv.folder}` (sha256 `{iv.fingerprint[:16]}…`, the same station): {iv.n_shots} shots, {len(iv.ids)} usable"
           + (f", {len(iv.excluded)} excluded" if iv.excluded else "")
           + ". Planned independently of the identification views: the exported model predicts each camera pose "
           "from the joint reading.", ""]
    by = {n: (m, t) for n, m, t in iv.methods}
    rows = [("Position error (µm)", "position_m", 1e6, ".2f"), ("Rotation error (µrad)", "rotation_rad", 1e6, ".1f"),
            ("Reprojection error (px)", "reprojection_px", 1.0, ".3f")]
    out += ["| | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for label, key, sc, spec in rows:
        cells = []
        for h in heads:
            m = by.get(h, (None, None))[0]
            v = None if m is None else getattr(m, key)
            cells.append("—" if v is None or not np.isfinite(v) else format(v * sc, spec))
        if any(c != "—" for c in cells):
            out.append(f"| {label} | " + " | ".join(cells) + " |")
    if iv.truth_position_m is not None:
        for label, key, sc, spec in rows[:2]:
            cells = []
            for h in heads:
                t = by.get(h, (None, None))[1]
                cells.append("—" if t is None else format(getattr(t, key) * sc, spec))
            out.append(f"| {label.replace(' (', ' vs truth (')} | " + " | ".join(cells) + " |")
    def ok(p: float) -> str:
        return "consistent" if p >= alpha else "NOT consistent"

    out += ["", f"Stated uncertainty of the exported model on these shots (against {against}; {iv.source}, encoder "
            f"noise {iv.encoder_sigma_rad * 1e6:.3g} µrad): achieved / predicted 1σ, RMS over the shots (z) "
            f"{s['z_rms']['position']:.2f} position, {s['z_rms']['rotation']:.2f} rotation (largest "
            f"{s['z_max']['position']:.2f}, {s['z_max']['rotation']:.2f}); pooled RMS ratio "
            f"{s['achieved_over_predicted']['position']:.2f}, {s['achieved_over_predicted']['rotation']:.2f}; "
            f"χ² ({chi['dof']} dof) position {chi['position']:.1f} (p = {chi['p_position']:.3g}, {ok(chi['p_position'])}), "
            f"rotation {chi['rotation']:.1f} (p = {chi['p_rotation']:.3g}, {ok(chi['p_rotation'])}) at α = {alpha:g}.", ""]
    truth = iv.truth_position_m is not None
    out += ["| shot | position µm | rotation µrad | reprojection px |" + (" vs truth µm / µrad |" if truth else "")
            + " predicted 1σ µm / µrad | z pos / rot | nearest identification shot (rad / mm) |",
            "|---|---|---|---|" + ("---|" if truth else "") + "---|---|---|"]
    zp, zr = iv.z()
    for k, i in enumerate(iv.ids):
        sp = iv.predicted_position_m[k] if truth else iv.predicted_meas_position_m[k]
        sr = iv.predicted_rotation_rad[k] if truth else iv.predicted_meas_rotation_rad[k]
        rp = iv.reprojection_px[k]
        row = (f"| {i} | {iv.position_m[k] * 1e6:.2f} | {iv.rotation_rad[k] * 1e6:.1f} | "
               f"{'—' if not np.isfinite(rp) else format(rp, '.3f')} |")
        if truth and iv.truth_position_m is not None and iv.truth_rotation_rad is not None:
            row += f" {iv.truth_position_m[k] * 1e6:.2f} / {iv.truth_rotation_rad[k] * 1e6:.1f} |"
        row += (f" {sp * 1e6:.2f} / {sr * 1e6:.1f} | {zp[k]:.2f} / {zr[k]:.2f} | "
                f"{iv.nearest_q_rad[k]:.2f} / {iv.nearest_m[k] * 1e3:.0f} |")
        out.append(row)
    if iv.excluded:
        out += ["", "Excluded shots of the verification dataset:", ""] + [f"- shot {i}: {r}" for i, r in iv.excluded]
    return out


__all__ = ["STATION_PARTS", "IndependentVerification", "check_same_station", "headline", "markdown",
           "station_fingerprint", "within_tolerance"]
