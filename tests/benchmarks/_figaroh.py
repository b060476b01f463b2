"""FIGAROH (pip package ``figaroh``, an optional bench dependency: ``pip install -e '.[bench]'``) fed
the same data as the station: the nominal URDF, the joint readings and the PnP camera poses in
the board frame, used through its documented calibration workflow (a unified YAML config, a CSV
of measurements, ``BaseCalibration.initialize()`` / ``solve()``).

Mapping: FIGAROH's measurement (world) frame = the board; its unknown base frame (``base_*``
parameters) = board -> robot base; its kinematic chain = base frame -> flange, ``full_params``
(6 geometric errors per joint placement, reduced to the identifiable base parameters by its QR
analysis); its unknown tool/marker frame (``pEE*``/``phiEE*``) = flange -> camera; all six pose
components measured (x y z and roll-pitch-yaw of the camera). The cost function is FIGAROH's
default (SE(3) log-map residuals, body-frame position, its default weights 1/1 mm and 1/0.01 rad),
the solver its own (scipy ``least_squares``, LM, finite differences; its outlier rounds with the
default threshold). Not a benchmark itself (no bench_ prefix)."""

from __future__ import annotations

import logging
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def available() -> str | None:
    """FIGAROH's version, or None when it is not installed."""
    try:
        from importlib.metadata import version

        import figaroh  # noqa: F401

        return version("figaroh")
    except Exception:
        return None


_CONFIG = """robot:
  name: {name}
tasks:
  calibration:
    enabled: true
    type: calibration
    kinematics:
      base_frame: {base}
      tool_frame: {tool}
    measurements:
      markers:
        - ref_joint: {last_joint}
          measurable_dof: [true, true, true, true, true, true]
    parameters:
      calibration_level: full_params
      include_non_geometric: false
    data:
      source_file: {csv}
      number_of_samples: {n}
"""


class FigarohFit:
    """One FIGAROH calibration. predict(q) -> (N, 4, 4) T_board_camera; solve_s: the time of its
    ``solve()`` call as a user makes it (its closed-form base / tool frame guess, the least-squares
    fits with the outlier rounds, then its evaluation, statistics, provenance records — git
    subprocesses — and quality report); solver_s: the least-squares fits alone (``least_squares``,
    LM with finite differences, every outlier round), the part that does what our identification
    does; fits: how many rounds ran; init_s: its set-up (config, data, parameter selection: the QR
    analysis our ``select_identifiable`` does, untimed on our side too); n_params.
    ``time_solver(reps)``: the medians (wall, CPU) of ``reps`` more runs of the least-squares fits
    alone from the same start."""

    def __init__(self, urdf_path: str, base_frame: str, flange_frame: str, joint_names, q: np.ndarray,
                 T_board_camera: np.ndarray) -> None:
        import pinocchio as pin
        from figaroh.calibration import BaseCalibration

        logging.getLogger("figaroh").setLevel(logging.ERROR)
        logging.getLogger("calibration").setLevel(logging.ERROR)
        self.pin = pin
        robot = pin.RobotWrapper.BuildFromURDF(str(urdf_path))
        self.robot = robot
        self.joint_names = list(joint_names)
        self._tmp = tempfile.TemporaryDirectory()
        d = Path(self._tmp.name)
        csv = d / "data.csv"
        self._write_csv(csv, q, T_board_camera)
        cfg = d / "config.yaml"
        cfg.write_text(_CONFIG.format(name=robot.model.name or "robot", base=base_frame, tool=flange_frame,
                                      last_joint=self.joint_names[-1], csv=str(csv), n=len(q)))

        class _Calib(BaseCalibration):
            pass

        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = _Calib(robot, str(cfg))
            c.calib_config["known_baseframe"] = False  # the board -> base transform is unknown
            c.calib_config["known_tipframe"] = False  # so is the camera mount
            c.initialize()
            self.init_s = time.perf_counter() - t
            inner = c._optimize_with_outlier_removal  # the least-squares rounds: timed on their own
            self._calls: list[tuple[np.ndarray, float]] = []

            def timed(var_init, *a, **k):
                t0 = time.perf_counter()
                out = inner(var_init, *a, **k)
                self._calls.append((np.array(var_init, dtype=float), time.perf_counter() - t0))
                return out

            import figaroh.calibration.base_calibration as bc

            lsq = bc.least_squares
            self.fits = 0

            def counted(*a, **k):
                self.fits += 1
                return lsq(*a, **k)

            c._optimize_with_outlier_removal = timed
            bc.least_squares = counted
            try:
                t = time.perf_counter()
                c.solve(enable_logging=False)
                self.solve_s = time.perf_counter() - t
            finally:
                c._optimize_with_outlier_removal = inner
                bc.least_squares = lsq
        self.solver_s = float(sum(dt for _, dt in self._calls))
        self._inner = inner
        self.calib = c
        self.x = np.array(c.LM_result.x)
        self.n_params = len(self.x)
        self.success = bool(getattr(c.LM_result, "success", True))

    def time_solver(self, reps: int = 3) -> tuple[float, float]:
        """Medians (wall s, CPU s of this process) of ``reps`` re-runs of FIGAROH's least-squares fits
        (all outlier rounds) from the start its ``solve()`` used; the fit it keeps is not changed."""
        var0 = self._calls[0][0]
        wall, cpu = [], []
        saved = getattr(self.calib, "_excluded_rows", None)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(reps):
                t, c = time.perf_counter(), time.process_time()
                self._inner(var0.copy())
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
        self.calib._excluded_rows = saved
        return float(np.median(wall)), float(np.median(cpu))

    def _write_csv(self, path: Path, q: np.ndarray, T: np.ndarray) -> None:
        pin = self.pin
        cols = ["x1", "y1", "z1", "phix1", "phiy1", "phiz1"] + self.joint_names
        rows = []
        for qi, Ti in zip(q, T, strict=True):
            rpy = pin.rpy.matrixToRpy(Ti[:3, :3])
            rows.append(list(Ti[:3, 3]) + list(rpy) + list(qi))
        path.write_text(",".join(cols) + "\n" + "\n".join(",".join(f"{v:.17g}" for v in r) for r in rows) + "\n")

    def predict(self, q: np.ndarray) -> np.ndarray:
        """T_board_camera (N, 4, 4) of the calibrated FIGAROH model at joint values q (N, n)."""
        from figaroh.calibration.calibration_tools import calc_updated_fkm

        pin, c = self.pin, self.calib
        cfg = dict(c.calib_config)
        Q = np.tile(np.array(cfg["q0"], dtype=float), (len(q), 1))
        Q[:, cfg["config_idx"]] = q
        cfg["NbSample"] = len(q)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            flat = calc_updated_fkm(c.model, c.data, self.x, Q, cfg)
        v = np.asarray(flat).reshape(6, len(q))  # component-major: x over samples, then y, ...
        out = np.zeros((len(q), 4, 4))
        for i in range(len(q)):
            out[i, :3, :3] = pin.rpy.rpyToMatrix(v[3:, i])
            out[i, :3, 3] = v[:3, i]
            out[i, 3, 3] = 1.0
        return out
