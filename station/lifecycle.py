"""Keeping a cell calibrated: ``station init``, ``station check``, ``station recalibrate``.

check: a short acquisition (fresh views, a new plan seed each time) scored against the current
model; in tolerance only when the mean position and rotation errors are within [acceptance] AND
the errors are what the model's own uncertainty (its parameter covariance) plus the measurement
noise (PnP covariance, the joint-reading noise its fit estimated) predicts — a chi-square test — so
a model that was never as good as it claims is not called in tolerance.

recalibrate: the check (skipped when there is no model yet); if drifted, forced or first, a full
acquisition and a calibration (with the do-no-harm model choice), then the acceptance gates:
solver converged and full rank; enough usable shots; normalised residual variance within its band;
the joint-reading noise the fit needs within bound; no step change of the residuals in acquisition
order; parameter changes from the current model within bounds; and, decisively, the new model beats
the current one on held-out shots neither was identified on (the check's shots and the new
verification shots; paired test), or the current one is out of tolerance and the new one within. A
first model must beat hand-eye-world on nominal kinematics instead. Accepted: published to models/
and ``current`` switched atomically; rejected: published as rejected with the failing gate,
``current`` unchanged. Every run lives in runs/<id>/ with its datasets and verdict.json.
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibrationError
from calib.selection import (
    Consistency,
    NoiseFamily,
    StepChange,
    consistency,
    paired_improvement,
    step_change,
    step_change_noise,
)
from drivers.protocols import JsonObject, JsonValue, Robot
from station.calibadapter import RunFacts, Shot, calibrate_into, facts, min_identification_shots, observe
from station.config import AcceptanceConfig, SimConfig, StationConfig, parse_acceptance, parse_config, parse_sim
from station.errors import ConfigError, StationError
from station.exitcodes import ExitCode
from station.history import (
    ModelKinematics,
    StoredModel,
    current_model,
    model_record,
    new_model_id,
    part_changes,
    publish_model,
)
from station.stationdir import RunFolder, StationDir, StationLock, init_station, iso, localise_config, write_json

if TYPE_CHECKING:  # imported where used: the acquisition and the calibration load the drivers and pipelines
    from station.acquire import AcquireResult, ProgressSink, StopRequest
    from station.dataset import Dataset
    from station.results import Progress

F64 = NDArray[np.float64]
# Any only in _Preflighted.__getattr__: it forwards every other Robot member to the wrapped driver.
Prompt = Callable[[str], bool]

CHECK_VIEWS = 8
FULL_VIEWS = 20
MIN_CHECK_SHOTS = 3
STEP_MIN_SIDE = 4  # shots on either side of a step change, at least
SIM_TABLES = ("sim", "acceptance", "plan")


# ----------------------------------------------------------------------------------------------
# The folder's setup


@dataclass(frozen=True)
class StationSetup:
    """A station folder's config: a real station (config) or a simulated one (sim, with the
    folder's [plan] overrides); the [acceptance] thresholds either way."""

    dir: StationDir
    acceptance: AcceptanceConfig
    config: StationConfig | None = None
    sim: SimConfig | None = None
    plan: Mapping[str, object] = field(default_factory=dict)

    @property
    def source(self) -> str:
        return str(self.dir.toml)


def load_setup(sd: StationDir) -> StationSetup:
    return _setup_from(sd, sd.raw_config())


def _setup_from(sd: StationDir, data: Mapping[str, object]) -> StationSetup:
    """The setup of a folder's config document (ConfigError naming station.toml). A simulated
    folder's world, drift and faults are checked here too, before any run folder is made."""
    src = str(sd.toml)
    if "sim" in data:
        unknown = sorted(set(data) - set(SIM_TABLES))
        if unknown:
            raise ConfigError(f"{src}: [{unknown[0]}] has no meaning in a simulated station folder (tables: "
                              f"{', '.join(SIM_TABLES)})")
        plan = data.get("plan", {})
        if not isinstance(plan, Mapping):
            raise ConfigError(f"{src}: [plan] must be a table")
        sim = parse_sim(data["sim"], src)
        _check_sim(sim, src)
        return StationSetup(sd, parse_acceptance(data.get("acceptance", {}), src), sim=sim, plan=dict(plan))
    cfg = parse_config(data, source=src, base_dir=sd.root)
    return StationSetup(sd, cfg.acceptance, config=cfg)


def _check_sim(sim: SimConfig, src: str) -> None:
    """ConfigError (one line, naming src) for a simulated station that cannot run: an unknown arm or
    a bad seed, a drift of joints the arm does not have, a fault spec that is malformed or does not
    apply to the robot. (The world is built once per process and cached: this costs nothing later.)"""
    from drivers.errors import AddressError
    from station.simulated import fault_specs, folder_world

    if sim.seed < 0:
        raise ConfigError(f"{src}: [sim] seed must be >= 0, got {sim.seed}")
    try:
        folder_world(sim, src)
    except AddressError as e:
        raise ConfigError(f"{src}: [sim] {e}") from e
    try:
        fault_specs(sim.faults, sim.robot)
    except ConfigError as e:
        raise ConfigError(f"{src}: [sim.fault] {e}") from e


def init_folder(root: Path, *, config: Path | None = None, sim: SimConfig | None = None) -> StationDir:
    """``station init``: a station folder from a config file (its URDF and board file copied in)
    or for the simulated station."""
    import tomllib

    import tomli_w

    from station.config import load_config

    root = Path(root)
    acc = AcceptanceConfig()
    if config is not None:
        cfg = load_config(config)  # validates everything before anything is written
        with open(config, "rb") as f:
            data = tomllib.load(f)
        data.setdefault("acceptance", cfg.acceptance.to_toml_dict())
        header = f"# Station folder made by `station init` from {Path(config).resolve()}.\n"
        if (root / "station.toml").exists():
            raise StationError(f"{root}: already a station folder (station.toml exists)")
        text = header + _ACCEPTANCE_NOTE + tomli_w.dumps(localise_config(data, Path(config), root))
        sd = init_station(root, text)
        load_setup(sd)  # the copy must read back
        return sd
    if sim is None:
        raise StationError("give --config FILE or --sim (see station init --help)")
    from station.simulated import default_arm

    sim_table: JsonObject = {"robot": sim.robot, "arm": sim.arm or default_arm(sim.robot), "seed": sim.seed}
    if sim.time_scale is not None:
        sim_table["time_scale"] = sim.time_scale
    d: JsonObject = {"sim": sim_table, "acceptance": acc.to_toml_dict()}
    text = (
        "# Simulated station folder (station init --sim). Every command on it starts its simulator.\n"
        "# [sim.drift] (mount_shift_mm, mount_tilt_mrad, link_growth_ppm, joint_offset_mrad = { joint = v })\n"
        "# moves the simulated world on top of the seed; [sim.fault] faults = [\"KIND@VIEW[:ARG]\", ...]\n"
        "# (e.g. \"board-bump@10:1\") fires in every acquisition, VIEW counted from 1.\n"
        + _ACCEPTANCE_NOTE + tomli_w.dumps(d)
    )
    if (root / "station.toml").exists():
        raise StationError(f"{root}: already a station folder (station.toml exists)")
    _setup_from(StationDir(root), tomllib.loads(text))  # refused before anything is written
    sd = init_station(root, text)
    load_setup(sd)
    return sd


_ACCEPTANCE_NOTE = (
    "# [acceptance]: the thresholds of `station check` and of a new model's gates (the one place they live;\n"
    "# defaults written out). max_position_error_mm / max_rotation_error_mrad: mean held-out camera error of a\n"
    "# cell in tolerance; check_alpha / step_alpha / compare_alpha: significance of the consistency, step-change\n"
    "# and paired tests; sigma2_band: normalised residual variance; max_encoder_sigma_mrad; max_change_mm /\n"
    "# max_change_mrad: largest part change from the current model; min_shots: extra usable shots required.\n"
)


# ----------------------------------------------------------------------------------------------
# Acquisition on the folder's station


class PreflightRefused(StationError):
    """The robot may not be taken now (remote control, protective stop, another program...)."""


class _Preflighted:
    """A robot whose connect() also runs the driver's preflight() (when it has one) before anything
    can move: an unattended run refuses with one line and touches nothing."""

    def __init__(self, robot: Robot) -> None:
        self._robot = robot

    def connect(self) -> None:
        self._robot.connect()
        check = getattr(self._robot, "preflight", None)
        problems = list(check()) if callable(check) else []
        if problems:
            raise PreflightRefused(f"robot {self._robot.address}: cannot be taken now: {'; '.join(problems)}; nothing moved")

    def __getattr__(self, name: str) -> Any:  # the wrapped driver's member, whatever its type
        return getattr(self._robot, name)


def acquire_views(setup: StationSetup, out: Path, views: int, *, plan_seed: int, yes: bool = False,
                  prompt: Prompt | None = None, progress: ProgressSink | None = None, stop: StopRequest | None = None,
                  purpose: str = "", optimize: str | None = None) -> AcquireResult:
    """Acquire ``views`` fresh views (plan seed ``plan_seed``) on the folder's station into ``out``;
    optimize: "d" | "o1" picks them for the identification from a feasible pool (calib.design).
    An interrupted or failed acquisition raises as ``station.acquire`` does, but its message says
    the run is not resumed (the next run starts afresh) instead of how to resume the dataset."""
    from station.acquire import AcquisitionFailed, AcquisitionInterrupted

    try:
        return _acquire_views(setup, out, views, plan_seed=plan_seed, yes=yes, prompt=prompt, progress=progress,
                              stop=stop, purpose=purpose, optimize=optimize)
    except AcquisitionInterrupted as e:
        raise AcquisitionInterrupted(_not_resumed(str(e)), e.result) from e
    except AcquisitionFailed as e:
        raise AcquisitionFailed(_not_resumed(str(e)), e.result, stopped=e.stopped) from e


def _not_resumed(message: str) -> str:
    head = message.split("; resume with: ")[0]
    return f"{head}; the run is not resumed: the next station check or recalibrate starts afresh"


def _acquire_views(setup: StationSetup, out: Path, views: int, *, plan_seed: int, yes: bool,
                   prompt: Prompt | None, progress: ProgressSink | None, stop: StopRequest | None, purpose: str,
                   optimize: str | None = None) -> AcquireResult:
    from station.acquire import acquire

    extra: JsonObject = {"station_folder": {"root": str(setup.dir.root), "purpose": purpose, "plan_seed": int(plan_seed)}}
    if setup.sim is not None:
        from station.simulated import arm_folder_faults, open_folder_station

        sim = setup.sim
        with open_folder_station(sim, views=views, plan_seed=plan_seed, source=setup.source) as st:
            d: dict[str, object] = dict(st.config)
            d["plan"] = {**st.config["plan"], **dict(setup.plan), "views": int(views), "seed": int(plan_seed)}
            d["acceptance"] = setup.acceptance.to_dict()
            cfg = parse_config(d, source=f"{setup.source} (simulated {st.kind}, {st.world.robot}, seed {sim.seed})")
            prog = arm_folder_faults(st, sim.faults, progress)
            extra["sim"] = {"robot": st.kind, "arm": st.world.robot, "seed": int(sim.seed),
                            "time_scale": float(st.clock.time_scale), "views": int(views),
                            "drift": {k: v for k, v in sim.drift.__dict__.items()}, "faults": list(sim.faults)}
            return acquire(cfg, _Preflighted(st.robot), st.camera, out, clock=st.clock, simulated=True, progress=prog,
                           stop=stop, extra=extra, instrument=st.instrument, optimize=optimize)
    from station.commands.acquire import _clock_for, _close, open_devices

    assert setup.config is not None
    cfg = setup.config
    cfg = replace(cfg, plan=replace(cfg.plan, views=int(views), seed=int(plan_seed)))
    robot, camera, instrument = open_devices(cfg)
    try:
        return acquire(cfg, _Preflighted(robot), camera, out, instrument=instrument, clock=_clock_for(robot), yes=yes,
                       prompt=prompt, progress=progress, stop=stop, extra=extra, optimize=optimize)
    finally:
        _close(instrument, camera, robot)


# ----------------------------------------------------------------------------------------------
# Scoring a model on shots


def _rotvec(R: F64) -> F64:
    from calib.se3 import R_to_rotvec

    return np.stack([R_to_rotvec(r) for r in R])


@dataclass(frozen=True, eq=False)
class Score:
    """A model against shots. ids (N,); position_m, rotation_rad, reprojection_px (N,) per shot;
    e (N, 6) board-frame pose errors (dP m, rotation vector rad); cov (N, 6, 6) what the model's
    uncertainty plus the measurement noise predicts for them (None: no covariances);
    consistency: the chi-square test of e against cov."""

    ids: tuple[int, ...]
    position_m: F64
    rotation_rad: F64
    reprojection_px: F64
    e: F64
    cov: F64 | None
    consistency: Consistency | None

    @property
    def mean_position_m(self) -> float:
        return float(np.mean(self.position_m))

    @property
    def mean_rotation_rad(self) -> float:
        return float(np.mean(self.rotation_rad))

    @property
    def mean_reprojection_px(self) -> float:
        v = self.reprojection_px[np.isfinite(self.reprojection_px)]
        return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")

    def predicted_sigma(self) -> tuple[float, float]:
        """Mean predicted 1-sigma position (m) and rotation (rad) error norms."""
        if self.cov is None:
            return float("nan"), float("nan")
        tp = np.sqrt(np.trace(self.cov[:, :3, :3], axis1=1, axis2=2))
        tr = np.sqrt(np.trace(self.cov[:, 3:, 3:], axis1=1, axis2=2))
        return float(tp.mean()), float(tr.mean())


def score(T_pred: F64, shots: Sequence[Shot], ds: Dataset | None, kin: ModelKinematics | None = None,
          noise_floor: tuple[float, float] | None = None) -> Score:
    """Errors of predicted poses T_pred (N, 4, 4) against the measured shots; with ``kin`` (the
    model that predicted them) also the predicted error covariance and the consistency test."""
    from calib.metrics import pose_metrics
    from calib.precondition import Measurements, Weighted
    from station.modelselect import pose_errors

    T_meas = np.stack([s.T_board_camera for s in shots])
    dp, dr = pose_errors(T_pred, T_meas)
    if ds is not None and ds.camera is not None and ds.board is not None and all(s.corners is not None for s in shots):
        pm = pose_metrics(T_pred, T_meas, corners=[s.corners for s in shots if s.corners is not None], camera=ds.camera,
                          board_points=ds.board.corners_board())
        rep = np.asarray(pm.reprojection_rms_per_shot_px, dtype=np.float64)
    else:
        rep = np.full(len(shots), np.nan)
    e = np.empty((len(shots), 6))
    e[:, :3] = T_pred[:, :3, 3] - T_meas[:, :3, 3]
    e[:, 3:] = _rotvec(T_pred[:, :3, :3] @ np.swapaxes(T_meas[:, :3, :3], 1, 2))
    cov = cons = None
    if kin is not None and all(s.cov is not None for s in shots):
        q = np.stack([s.q for s in shots])
        fm, fr = noise_floor or (kin.sigma_floor_m, kin.sigma_floor_rad)
        C = Weighted(fm, fr).covariance(Measurements(T_meas, np.stack([s.cov for s in shots if s.cov is not None])))
        cov = C + kin.encoder_cov(q) + kin.prediction_cov(q)
        cons = consistency(e, cov, kin.residual_dof)
    return Score(tuple(s.id for s in shots), dp, dr, rep, e, cov, cons)


@dataclass(frozen=True, eq=False)
class Gate:
    """One test of a check or gate of a new model: its value against its threshold (SI, or as
    ``extras["unit"]`` says), whether it passed, one sentence; extras: the gate's own further
    fields (unit, p_value, parts, ...), written after the five common ones."""

    name: str
    passed: bool
    value: JsonValue
    threshold: JsonValue
    detail: str
    extras: Mapping[str, JsonValue] = field(default_factory=dict)

    def to_json(self) -> JsonObject:
        """The gate as verdict.json and --json write it."""
        return {"name": self.name, "passed": self.passed, "value": self.value, "threshold": self.threshold,
                "detail": self.detail, **self.extras}


def _gate(name: str, passed: bool | np.bool_, value: JsonValue, threshold: JsonValue, detail: str,
          **extras: JsonValue) -> Gate:
    return Gate(name, bool(passed), value, threshold, detail, extras)


def tolerance_tests(sc: Score, acc: AcceptanceConfig) -> list[Gate]:
    """The check's tests: mean position and rotation error within [acceptance], and (when the
    covariances are known) the errors consistent with what the model and the noise predict."""
    tests = [
        _gate("position", sc.mean_position_m <= acc.max_position_error_m, sc.mean_position_m, acc.max_position_error_m,
              f"mean camera position error {sc.mean_position_m * 1e3:.4f} mm (tolerance {acc.max_position_error_m * 1e3:g} mm)",
              unit="m"),
        _gate("rotation", sc.mean_rotation_rad <= acc.max_rotation_error_rad, sc.mean_rotation_rad,
              acc.max_rotation_error_rad,
              f"mean camera rotation error {sc.mean_rotation_rad * 1e3:.4f} mrad (tolerance {acc.max_rotation_error_rad * 1e3:g} mrad)",
              unit="rad"),
    ]
    c = sc.consistency
    if c is not None:
        crit = c.critical_ratio(acc.check_alpha)
        law = (f"F({c.dof}, {c.scale_dof}): the noise level is known from {c.scale_dof} residual dof" if c.scale_dof
               else f"chi-square on {c.dof} dof")
        tests.append(_gate(
            "consistency", c.p_value >= acc.check_alpha, c.ratio, crit,
            f"errors {c.ratio:.2f}x the variance the model's uncertainty and the measurement noise predict "
            f"({law}; p = {c.p_value:.3g}; more than {crit:.2f}x is significant at {acc.check_alpha:g})",
            p_value=c.p_value, alpha=acc.check_alpha, unit="ratio"))
    return tests


# ----------------------------------------------------------------------------------------------
# check


@dataclass(frozen=True, eq=False)
class CheckResult:
    """in_tolerance; tests (every test with value and threshold); score of the current model on
    the check shots; shots; dataset; folder; excluded (id, reason)."""

    in_tolerance: bool
    tests: list[Gate]
    score: Score
    shots: list[Shot]
    dataset: Dataset
    folder: Path
    excluded: list[tuple[int, str]]
    seconds: float
    plan_seed: int

    @property
    def verdict(self) -> str:
        return "in_tolerance" if self.in_tolerance else "drifted"

    def reasons(self) -> list[str]:
        return [t.detail for t in self.tests if not t.passed]

    def to_dict(self) -> JsonObject:
        return {
            "verdict": self.verdict,
            "dataset": str(self.folder),
            "plan_seed": self.plan_seed,
            "shots": len(self.shots),
            "excluded": [{"id": i, "reason": r} for i, r in self.excluded],
            "errors": self.errors(),
            "tests": [t.to_json() for t in self.tests],
            "reasons": list(self.reasons()),
            "seconds": round(self.seconds, 2),
        }

    def errors(self) -> JsonObject:
        """The current model's errors on the check shots: means, predicted 1-sigma, per shot."""
        sc = self.score
        sp, sr = sc.predicted_sigma()
        return {
            "mean_position_m": sc.mean_position_m,
            "mean_rotation_rad": sc.mean_rotation_rad,
            "reprojection_rms_px": sc.mean_reprojection_px,
            "predicted_sigma_position_m": sp,
            "predicted_sigma_rotation_rad": sr,
            "per_shot": [
                {"id": i, "position_m": float(p), "rotation_rad": float(r), "reprojection_px": float(x),
                 **({"chi2": float(c)} if sc.consistency is not None else {})}
                for i, p, r, x, c in zip(sc.ids, sc.position_m, sc.rotation_rad, sc.reprojection_px,
                                         sc.consistency.per_shot if sc.consistency is not None else sc.position_m, strict=True)
            ],
        }


def check_model(setup: StationSetup, model: StoredModel, out: Path, views: int, *, plan_seed: int | None = None,
                yes: bool = False, prompt: Prompt | None = None, progress: ProgressSink | None = None,
                stop: StopRequest | None = None) -> CheckResult:
    """Acquire ``views`` fresh views into ``out`` and score ``model`` on them."""
    t0 = time.monotonic()
    seed = secrets.randbits(31) if plan_seed is None else int(plan_seed)
    acquire_views(setup, out, views, plan_seed=seed, yes=yes, prompt=prompt, progress=progress, stop=stop,
                  purpose="check")
    ds, shots, excluded = observe(out)
    if len(shots) < MIN_CHECK_SHOTS:
        raise CheckFailed(f"{out}: only {len(shots)} usable check shot(s) of {len(ds.shots)} (need at least "
                          f"{MIN_CHECK_SHOTS}): {'; '.join(f'shot {i}: {r}' for i, r in excluded[:3])}")
    kin = model.kinematics()
    q = np.stack([s.q for s in shots])
    sc = score(kin.predict(q), shots, ds, kin)
    tests = tolerance_tests(sc, setup.acceptance)
    return CheckResult(all(t.passed for t in tests), tests, sc, shots, ds, out, excluded, time.monotonic() - t0, seed)


class CheckFailed(StationError):
    """The check could not be made (too few usable shots)."""


# ----------------------------------------------------------------------------------------------
# Gates


@dataclass(frozen=True, eq=False)
class StepInputs:
    """The new model on ``shots`` in acquisition order: residual rows e (N, 6) (position m, rotation
    vector rad), their Jacobian J (N, 6, p) w.r.t. its parameters, the columns (N, 6, 6) of a
    board -> base and of a flange -> camera jump; with image shots the covariance family of e:
    base (N, 6, 6) the PnP covariance with its floors, extra (N, 6, 6) Jq Jq^T, what a joint-
    reading noise variance of 1 rad^2 adds (None for measured poses)."""

    e: F64
    J: F64
    jumps: dict[str, F64]
    base: F64 | None
    extra: F64 | None
    L: float

    def whitened(self, encoder_sigma: float) -> tuple[F64, F64, dict[str, F64]]:
        """e, J and the jumps whitened by the noise model with joint noise ``encoder_sigma`` (rad);
        measured poses: position in m, rotation weighed by the lever (as the standard delta)."""
        if self.base is not None and self.extra is not None:
            W = np.linalg.inv(np.linalg.cholesky(self.base + encoder_sigma**2 * self.extra))
        else:
            W = np.broadcast_to(np.diag([1, 1, 1, self.L / 4, self.L / 4, self.L / 4]), (len(self.e), 6, 6))
        return (W @ self.e[:, :, None])[:, :, 0], W @ self.J, {k: W @ c for k, c in self.jumps.items()}


def step_inputs(f: RunFacts, shots: Sequence[Shot]) -> StepInputs:
    """The step-change test's inputs of a new model on ``shots`` (see StepInputs)."""
    from calib.precondition import Measurements, Weighted

    q = np.stack([s.q for s in shots])
    n_c = f.model.n_candidates
    cols = list(f.params) + list(range(6)) + list(range(n_c - 6, n_c))
    T, Jall = f.model.jacobian(q, f.x, f.T0_board_base, f.T0_flange_camera, cols=cols)
    p = len(f.params)
    J, Jb, Jc = Jall[:, :, :p], Jall[:, :, p:p + 6], Jall[:, :, p + 6:]
    T_meas = np.stack([s.T_board_camera for s in shots])
    e = np.empty((len(shots), 6))
    e[:, :3] = T[:, :3, 3] - T_meas[:, :3, 3]
    e[:, 3:] = _rotvec(T[:, :3, :3] @ np.swapaxes(T_meas[:, :3, :3], 1, 2))
    base = extra = None
    if all(s.cov is not None for s in shots):
        shot_cov = np.stack([s.cov for s in shots if s.cov is not None])
        base = Weighted(f.sigma_floor_m, f.sigma_floor_rad).covariance(Measurements(T_meas, shot_cov))
        offsets = [c for c, pp in enumerate(f.model.candidates) if pp.kind == "offset"]
        _, Jq = f.model.jacobian(q, f.x, f.T0_board_base, f.T0_flange_camera, cols=offsets)
        extra = Jq @ np.swapaxes(Jq, 1, 2)
    return StepInputs(e, J, {"board": Jb, "camera mount": Jc}, base, extra, f.L)


def step_test(inp: StepInputs, acc: AcceptanceConfig) -> StepChange:
    """The step-change gate's test: with image shots the joint-reading noise is estimated under
    each alternative (up to the acceptance bound, ``step_change_noise``); measured poses keep the
    fixed weighting. A jump must be borne by at least a fifth of the shots (4 or more) on either
    side: the tour is ordered, so its last or first 3 views are neighbours in pose space, and 6
    free jump parameters on 3 shots fit a local mis-fit of that corner of the workspace as well as
    a jump (a false "the board moved" on an undisturbed cell, seen on the simulator); the variance
    and held-out gates judge such shots."""
    min_side = max(STEP_MIN_SIDE, len(inp.e) // 5)
    if inp.base is not None and inp.extra is not None:
        return step_change_noise(inp.e, inp.J, inp.jumps, NoiseFamily(inp.base, inp.extra, acc.max_encoder_sigma_rad**2),
                                 min_side=min_side)
    return step_change(*inp.whitened(0.0), min_side=min_side)


def kinematics_of(f: RunFacts) -> ModelKinematics:
    return ModelKinematics(f.model, f.x, f.params, f.cov, f.T0_board_base, f.T0_flange_camera,
                           float(f.encoder_sigma_rad or 0.0), f.sigma_floor_m, f.sigma_floor_rad, f.L, f.residual_dof)


def _nested_class(model: StoredModel | None) -> int:
    """The do-no-harm class (index of its nested candidates, simplest first) of a stored model's
    export, from its calibration.json; 0 when there is none or it cannot be read."""
    if model is None:
        return 0
    try:
        sel = json.loads((model.folder / "calibration.json").read_text()).get("model_selection") or {}
        names = [c["name"] for c in sel.get("candidates", [])]
        return names.index(sel["chosen"]) if sel.get("chosen") in names else 0
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def evaluate_gates(f: RunFacts, acc: AcceptanceConfig, current: StoredModel | None,
                   check: CheckResult | None) -> list[Gate]:
    """Every acceptance gate of a new model (see the module docstring), in order."""
    gates: list[Gate] = []
    ok = f.success and not f.rank_deficient
    gates.append(_gate("solver", ok, f.solver_message, "converged, full rank", f"solver: {f.solver_message}"))
    n_id = len(f.identification_ids)
    need = max(min_identification_shots(len(f.params)), acc.min_shots)
    gates.append(_gate("usable_shots", n_id >= need, n_id, need,
                       f"{n_id} usable identification shots for {len(f.params)} parameters (need at least {need})"))
    lo, hi = acc.sigma2_band
    gates.append(_gate("residual_variance", lo <= f.sigma2 <= hi, f.sigma2, [lo, hi],
                       f"normalised residual variance {f.sigma2:.3g} (band [{lo:g}, {hi:g}])"))
    if f.encoder_sigma_rad is not None:
        gates.append(_gate("joint_noise", f.encoder_sigma_rad <= acc.max_encoder_sigma_rad, f.encoder_sigma_rad,
                           acc.max_encoder_sigma_rad,
                           f"the fit needs {f.encoder_sigma_rad * 1e3:.4f} mrad of joint-reading noise to explain its "
                           f"residuals (at most {acc.max_encoder_sigma_rad * 1e3:g} mrad)", unit="rad"))
    # Residuals in acquisition order (shot ids are the plan's views, done in order). The joint
    # noise of their covariance is estimated with each jump in the model (step_test), neither the
    # fit's (a jump inflates it and hides itself) nor the current model's (the lower of two noisy
    # estimates made a D-optimal plan's far-out views look like a jump on an undisturbed cell).
    order = sorted(f.shots, key=lambda s: s.id)
    st = step_test(step_inputs(f, order), acc)
    if st.p_value < acc.step_alpha:
        k = st.split
        detail = (f"step change in the residuals between shot {order[k - 1].id} and shot {order[k].id} (views {k} and "
                  f"{k + 1} of the acquisition): a jump of the "
                  f"{st.what} explains them (F = {st.statistic:.1f}, p = {st.p_value:.2g}); the {st.what} probably "
                  "moved during the acquisition")
    else:
        detail = f"no step change in the residuals in acquisition order (p = {st.p_value:.2g})"
    gates.append(_gate("step_change", st.p_value >= acc.step_alpha, st.p_value, acc.step_alpha, detail,
                       split_after_shot=order[st.split - 1].id if st.split else None, cause=st.what or None,
                       unit="p"))
    new_kin = kinematics_of(f)
    if current is not None:
        ch = part_changes(current.kinematics(), new_kin)
        worst_t = max(ch, key=lambda c: c["translation_m"])
        worst_r = max(ch, key=lambda c: c["rotation_rad"])
        passed = worst_t["translation_m"] <= acc.max_change_m and worst_r["rotation_rad"] <= acc.max_change_rad
        gates.append(_gate(
            "parameter_change", passed, {"translation_m": worst_t["translation_m"], "rotation_rad": worst_r["rotation_rad"]},
            {"translation_m": acc.max_change_m, "rotation_rad": acc.max_change_rad},
            f"largest change from model {current.id}: {worst_t['part']} {worst_t['translation_m'] * 1e3:.3f} mm, "
            f"{worst_r['part']} {worst_r['rotation_rad'] * 1e3:.3f} mrad (bounds {acc.max_change_m * 1e3:g} mm, "
            f"{acc.max_change_rad * 1e3:g} mrad)",
            parts=[{"part": c["part"], "translation_m": c["translation_m"], "rotation_rad": c["rotation_rad"]} for c in ch]))
    gates.append(_held_out_gate(f, acc, current, check, new_kin))
    return gates


def _held_out_gate(f: RunFacts, acc: AcceptanceConfig, current: StoredModel | None, check: CheckResult | None,
                   new_kin: ModelKinematics) -> Gate:
    """The decisive gate: the new model against the current one (or hand-eye-world for a first
    model) on held-out shots neither was identified on."""
    held = f.split(f.verification_ids)
    ds = f.dataset
    if current is not None and check is not None:
        held_sets = [(held, ds), (check.shots, check.dataset)]
        ref_name = f"current model {current.id}"
        ref_kin = current.kinematics()

        def ref_pred(shots: Sequence[Shot]) -> F64:
            return ref_kin.predict(np.stack([s.q for s in shots]))
    else:
        held_sets = [(held, ds)]
        ref_name = "hand-eye-world on nominal kinematics"

        def ref_pred(shots: Sequence[Shot]) -> F64:
            return f.model.predict(np.stack([s.q for s in shots]), f.model.zeros(), f.T0_board_base, f.T0_flange_camera)
    ref_p, ref_r, new_p, new_r = [], [], [], []
    for shots, d in held_sets:
        if not shots:
            continue
        a = score(ref_pred(shots), shots, d)
        b = score(new_kin.predict(np.stack([s.q for s in shots])), shots, d)
        ref_p.append(a.position_m)
        ref_r.append(a.rotation_rad)
        new_p.append(b.position_m)
        new_r.append(b.rotation_rad)
    if not ref_p:
        return _gate("held_out", False, None, None, "no held-out shots to compare the models on")
    rp, rr, np_, nr = (np.concatenate(v) for v in (ref_p, ref_r, new_p, new_r))
    tp = paired_improvement(rp, np_, acc.compare_alpha)
    tr = paired_improvement(rr, nr, acc.compare_alpha)
    ref_in = rp.mean() <= acc.max_position_error_m and rr.mean() <= acc.max_rotation_error_rad
    new_in = np_.mean() <= acc.max_position_error_m and nr.mean() <= acc.max_rotation_error_rad
    better = tp.significant and tr.significant
    rescue = current is not None and not ref_in and new_in
    passed = better or rescue
    value: JsonObject = {"n": int(rp.size), "reference_position_m": float(rp.mean()), "new_position_m": float(np_.mean()),
             "reference_rotation_rad": float(rr.mean()), "new_rotation_rad": float(nr.mean()),
             "p_position": tp.p_value, "p_rotation": tr.p_value}
    what = (f"on {rp.size} held-out shots the new model has {np_.mean() * 1e3:.4f} mm / {nr.mean() * 1e3:.4f} mrad "
            f"against {rp.mean() * 1e3:.4f} mm / {rr.mean() * 1e3:.4f} mrad for the {ref_name} "
            f"(paired test p = {tp.p_value:.2g} position, {tr.p_value:.2g} rotation)")
    if better:
        detail = f"beats the {ref_name}: {what}"
    elif rescue:
        detail = f"the {ref_name} is out of tolerance and the new model within: {what}"
    else:
        detail = f"does not beat the {ref_name} by more than the shot-to-shot noise: {what}"
    return _gate("held_out", passed, value, {"alpha": acc.compare_alpha, "reference": ref_name}, detail,
                 new_in_tolerance=bool(new_in))


# ----------------------------------------------------------------------------------------------
# Outcomes


@dataclass
class Outcome:
    """What a check or recalibration ended with; ``to_json`` is the one object --json prints."""

    verdict: str  # in_tolerance | drifted | recalibrated | rejected | failed
    current: str | None
    run: str | None = None
    model: str | None = None  # the new model (accepted or rejected)
    previous: str | None = None
    reason: str = ""
    check: JsonObject | None = None
    gates: list[Gate] = field(default_factory=list)
    errors: JsonObject = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    exit_code: int = int(ExitCode.OK)
    seconds: float = 0.0

    def to_json(self) -> JsonObject:
        return {
            "verdict": self.verdict, "current": self.current, "model": self.model, "previous": self.previous,
            "reason": self.reason, "run": self.run, "errors": self.errors, "check": self.check,
            "gates": [g.to_json() for g in self.gates],
            "notes": list(self.notes), "exit_code": self.exit_code, "seconds": round(self.seconds, 2),
        }


def _begin(sd: StationDir, lock: StationLock) -> list[str]:
    notes = []
    msg = lock.stale_message()
    if msg:
        notes.append(msg)
    for rid in sd.mark_abandoned_runs():
        notes.append(f"run {rid} did not finish (killed?): marked incomplete, not resumed")
    return notes


def run_check(sd: StationDir, *, views: int = CHECK_VIEWS, yes: bool = False, prompt: Prompt | None = None,
              progress: ProgressSink | None = None, stop: StopRequest | None = None,
              note: Callable[[str], None] | None = None) -> Outcome:
    """``station check``: the lock, a run folder, the check, its verdict.json."""
    t0 = time.monotonic()
    with sd.lock("station check") as lock:
        notes = _begin(sd, lock)
        for n in notes:
            note and note(n)
        setup = load_setup(sd)
        cur = current_model(sd)
        if cur is None:
            raise StationError(f"{sd.root}: no model yet; make the first one with `station recalibrate --station {sd.root}`")
        run = sd.new_run("check")
        try:
            res = check_model(setup, cur, run.path / "check", views, yes=yes, prompt=prompt, progress=progress, stop=stop)
        except BaseException as e:
            run.update(status="failed", ended=iso(), error=str(e) or type(e).__name__)
            raise
        out = Outcome(res.verdict, cur.id, run=str(run.path), reason="; ".join(res.reasons()) or "every test passed",
                      check=res.to_dict(), errors=res.errors(), notes=notes,
                      exit_code=int(ExitCode.OK if res.in_tolerance else ExitCode.ATTENTION))
        out.seconds = time.monotonic() - t0
        write_json(run.path / "verdict.json", _jsonable(out.to_json()))
        run.update(status="complete", ended=iso(), verdict=out.verdict, model=cur.id)
        return out


def run_recalibrate(sd: StationDir, *, views: int = FULL_VIEWS, check_views: int = CHECK_VIEWS, force: bool = False,
                    yes: bool = False, prompt: Prompt | None = None, progress: ProgressSink | None = None,
                    stop: StopRequest | None = None, calib_progress: Progress | None = None,
                    note: Callable[[str], None] | None = None,
                    optimize: str | None = None, plan_seed: int | None = None) -> Outcome:
    """``station recalibrate`` (see the module docstring); optimize: "d" | "o1" chooses the full
    acquisition's views for the identification (the check's stay random fresh views); plan_seed:
    the full acquisition's plan seed (default a new random one; every run records its own)."""
    t0 = time.monotonic()
    say = note or (lambda s: None)
    with sd.lock("station recalibrate") as lock:
        notes = _begin(sd, lock)
        for n in notes:
            say(n)
        setup = load_setup(sd)
        cur = current_model(sd)
        run = sd.new_run("recalibrate")
        try:
            out = _recalibrate(sd, setup, cur, run, views, check_views, force, yes, prompt, progress, stop,
                               calib_progress, say, optimize, plan_seed)
        except BaseException as e:
            run.update(status="failed", ended=iso(), error=str(e) or type(e).__name__)
            raise
        out.notes = notes + out.notes
        out.seconds = time.monotonic() - t0
        write_json(run.path / "verdict.json", _jsonable(out.to_json()))
        run.update(status="complete", ended=iso(), verdict=out.verdict, model=out.model, current=out.current)
        return out


def _recalibrate(sd: StationDir, setup: StationSetup, cur: StoredModel | None, run: RunFolder, views: int,
                 check_views: int, force: bool, yes: bool, prompt: Prompt | None, progress: ProgressSink | None,
                 stop: StopRequest | None, calib_progress: Progress | None, say: Callable[[str], None],
                 optimize: str | None = None, plan_seed: int | None = None) -> Outcome:
    acc = setup.acceptance
    check = None
    check_d: JsonObject | None = None
    if cur is not None:
        say(f"checking the current model {cur.id} on {check_views} fresh views")
        check = check_model(setup, cur, run.path / "check", check_views, yes=yes, prompt=prompt, progress=progress,
                            stop=stop)
        check_d = check.to_dict()
        if check.in_tolerance and not force:
            return Outcome("in_tolerance", cur.id, run=str(run.path), reason="the check passed: " + "; ".join(
                t.detail for t in check.tests), check=check_d, errors=check.errors())
        say(("drift: " + "; ".join(check.reasons())) if not check.in_tolerance else "in tolerance, recalibrating anyway (--force)")
    else:
        say("no model yet: acquiring and calibrating the first one")
    acq = run.path / "acquisition"
    seed = secrets.randbits(31) if plan_seed is None else int(plan_seed)
    run.update(plan_seed=seed)
    got = acquire_views(setup, acq, views, plan_seed=seed, yes=yes, prompt=prompt, progress=progress, stop=stop,
                        purpose="recalibration", optimize=optimize)
    short = _short_acquisition(got, views)
    for n in short:
        say(n)
    calib_dir = run.path / "calibration"
    try:
        cal, files = calibrate_into(acq, calib_dir, progress=calib_progress, min_nested=_nested_class(cur))
    except CalibrationError as e:
        return Outcome("failed", cur.id if cur else None, run=str(run.path), reason=f"calibration failed: {e}",
                       check=check_d, exit_code=int(ExitCode.ATTENTION))
    f = facts(cal, files)
    gates = evaluate_gates(f, acc, cur, check)
    failed = [g for g in gates if not g.passed]
    accepted = not failed
    mid = new_model_id(sd)
    rel_run = str(run.path.relative_to(sd.root))
    record = model_record(f, mid, rel_run, str(acq.relative_to(sd.root)))
    held = next(g for g in gates if g.name == "held_out")
    if accepted:
        reason = held.detail
    else:
        # the step change says most about what happened; else the first failing gate
        first = next((g for g in failed if g.name == "step_change"), failed[0])
        reason = f"rejected by the {first.name} gate: {first.detail}"
    verdict: JsonObject = {"verdict": "accepted" if accepted else "rejected", "reason": reason,
               "failed_gates": [g.name for g in failed], "gates": [g.to_json() for g in gates],
               "compared_with": cur.id if cur else None,
               "run": rel_run, "created": iso(), "check": check_d}
    outputs = [p for p in f.files.values()]
    publish_model(sd, mid, record, _jsonable(verdict), f.dataset.urdf_text(), outputs)
    errors: JsonObject = {"held_out": held.value, **({"truth": record["truth"]} if "truth" in record else {})}
    if accepted:
        sd.set_current(mid, f"recalibration {run.id}: {reason}", previous=cur.id if cur else None)
        in_tol = bool(held.extras.get("new_in_tolerance", True))
        return Outcome("recalibrated", mid, run=str(run.path), model=mid, previous=cur.id if cur else None, reason=reason,
                       check=check_d, gates=gates, errors=errors,
                       exit_code=int(ExitCode.OK if in_tol else ExitCode.ATTENTION),
                       notes=short + ([] if in_tol else ["the new model is better but still outside the [acceptance] tolerance"]))
    return Outcome("rejected", cur.id if cur else None, run=str(run.path), model=mid, previous=cur.id if cur else None,
                   reason=reason, check=check_d, gates=gates, errors=errors, exit_code=int(ExitCode.ATTENTION),
                   notes=short)


def _short_acquisition(result: AcquireResult, views: int) -> list[str]:
    """A note when the full acquisition recorded fewer views than asked (views skipped as unsafe,
    not detected, refused): the model then rests on fewer shots, which an unattended run must say."""
    skipped = [o for o in getattr(result, "outcomes", ()) if o.status != "shot"]
    n = int(getattr(result, "new_shots", views))
    if n >= views or not skipped:
        return []
    first = skipped[0]
    return [f"only {n} of {views} planned views were recorded ({len(skipped)} skipped; first, view {first.view}: "
            f"{first.reason})"]


def _jsonable(v: JsonObject) -> JsonObject:
    """v with numpy scalars and arrays as plain JSON types, non-finite numbers None."""
    from station.fileio import to_jsonable

    plain: JsonObject = to_jsonable(v)
    return plain


__all__ = [
    "CHECK_VIEWS",
    "FULL_VIEWS",
    "CheckResult",
    "Gate",
    "Outcome",
    "PreflightRefused",
    "Score",
    "StationSetup",
    "acquire_views",
    "check_model",
    "evaluate_gates",
    "init_folder",
    "load_setup",
    "run_check",
    "run_recalibrate",
    "score",
    "tolerance_tests",
]
