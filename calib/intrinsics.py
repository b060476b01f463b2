"""Camera intrinsics from ChArUco images (the step the seed assumes done upstream).

``calibrate_intrinsics`` takes grey images of the board (any poses, no robot), detects the
ChArUco corners (``calib.observations.detect``) and runs OpenCV's calibration
(``cv2.calibrateCameraExtended``, planar target) twice: the first pass without a camera model
(corner refinement on the raw, distorted image), the second with the first pass's model, so the
corner refinement works in undistorted coordinates where the chessboard lines are straight.

Reported: the intrinsics (K, 5 distortion coefficients k1 k2 p1 p2 k3 by default), their 1-sigma
uncertainties (OpenCV's, from the Jacobian and the residual variance), the RMS and per-image
reprojection errors, and the coverage of the image area by detected corners (fraction of the cells
of a COVERAGE_GRID grid that hold a corner, and which image regions are empty).

Quality gates (``IntrinsicsOptions``): too few usable images, corners covering too little of the
image (in particular its borders, where the distortion shows), no tilted views (focal length and
distance trade off on fronto-parallel views), a focal-length uncertainty above the bound, or
blurred / mis-detected images (per-image RMS far above the others) give a ``CalibrationError``
whose message says what to add or retake. The caller can also get the result with the problems
listed instead (``strict=False``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.errors import CalibrationError
from calib.observations import Detection, detect

F64 = NDArray[np.float64]

COVERAGE_GRID = (8, 6)  # columns x rows of image cells for the coverage figure
NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_REGIONS = {(0, 0): "top-left", (1, 0): "top", (2, 0): "top-right", (0, 1): "left", (1, 1): "centre",
            (2, 1): "right", (0, 2): "bottom-left", (1, 2): "bottom", (2, 2): "bottom-right"}


@dataclass(frozen=True)
class IntrinsicsOptions:
    """min_images: usable images needed; min_corners: corners an image needs to count;
    min_coverage: fraction of the COVERAGE_GRID cells that must hold a corner; min_tilt_deg: at
    least two images must see the board tilted by more than this; max_rel_focal_std: refuse when
    sigma(f) / f exceeds it; blur_factor, blur_floor_px: an image whose RMS exceeds both this many
    times the median and this floor is reported as blurred or mis-detected and left out (the floor
    keeps sub-0.1 px differences between sharp images, a matter of view geometry, from counting)."""

    min_images: int = 10
    min_corners: int = 12
    min_coverage: float = 0.7
    min_tilt_deg: float = 15.0
    max_rel_focal_std: float = 2e-3
    blur_factor: float = 4.0
    blur_floor_px: float = 0.1


@dataclass(frozen=True, eq=False)
class ImageReport:
    """One image: name, corners detected, reprojection RMS (px), board tilt (deg) against the
    optical axis, used (False: too few corners or excluded as an outlier), note (why not used)."""

    name: str
    n_corners: int
    rms_px: float
    tilt_deg: float
    used: bool
    note: str = ""


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """camera: the estimate; std: 1 sigma per name in NAMES (px for fx fy cx cy, unit-free for the
    distortion); rms_px: overall reprojection RMS; images: per-image reports (all given images);
    coverage: fraction of covered cells; coverage_grid: (rows, cols) corner counts; empty_regions:
    image regions (of a 3 x 3 split) without any corner; problems: what the quality gates found
    (empty when the set is good)."""

    camera: CameraModel
    std: dict[str, float]
    rms_px: float
    images: tuple[ImageReport, ...]
    coverage: float
    coverage_grid: NDArray[np.int64]
    empty_regions: tuple[str, ...]
    problems: tuple[str, ...]

    @property
    def n_used(self) -> int:
        return sum(1 for i in self.images if i.used)

    def to_dict(self) -> dict[str, Any]:
        """The uncertainty record (plain JSON types) written beside the camera block."""
        K = self.camera.K
        return {
            "format": "calibration-station/intrinsics/1",
            "width": self.camera.width,
            "height": self.camera.height,
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "dist": [float(v) for v in self.camera.dist],
            "std": {k: float(v) for k, v in self.std.items()},
            "rms_px": self.rms_px,
            "coverage": self.coverage,
            "empty_regions": list(self.empty_regions),
            "images": [{"name": i.name, "n_corners": i.n_corners, "rms_px": i.rms_px, "tilt_deg": i.tilt_deg,
                        "used": i.used, **({"note": i.note} if i.note else {})} for i in self.images],
            "problems": list(self.problems),
        }


@dataclass(frozen=True, eq=False)
class _Pass:
    """One OpenCV calibration: rms (px), K (3, 3), dist (5,), rvecs (per image, Rodrigues (3,)),
    std (OpenCV's intrinsic 1 sigma, NAMES order first), per_view (per-image RMS, px)."""

    rms: float
    K: F64
    dist: F64
    rvecs: tuple[F64, ...]
    std: F64
    per_view: F64


def _calibrate(obj: Sequence[NDArray[np.float32]], img: Sequence[NDArray[np.float32]], size: tuple[int, int],
               K0: F64 | None) -> _Pass:
    # no guess: OpenCV initialises K and the distortion itself (empty arrays as outputs)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS if K0 is not None else 0
    K_in = np.eye(3) if K0 is None else K0.copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        rms, K, dist, rvecs, _, std_i, _, per_view = cv2.calibrateCameraExtended(
            obj, img, size, K_in, np.zeros(5), flags=flags, criteria=crit)
    except cv2.error as e:
        raise CalibrationError(f"OpenCV calibration failed: {e}") from e
    return _Pass(float(rms), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64).reshape(-1)[:5],
                 tuple(np.asarray(r, dtype=np.float64).reshape(3) for r in rvecs),
                 np.asarray(std_i, dtype=np.float64).reshape(-1), np.asarray(per_view, dtype=np.float64).reshape(-1))


def _coverage(points: Sequence[F64], width: int, height: int) -> tuple[float, NDArray[np.int64], tuple[str, ...]]:
    """(fraction of COVERAGE_GRID cells holding a corner, (rows, cols) counts, empty 3 x 3 regions)."""
    cols, rows = COVERAGE_GRID
    grid = np.zeros((rows, cols), dtype=np.int64)
    reg = np.zeros((3, 3), dtype=np.int64)
    for p in points:
        if len(p) == 0:
            continue
        cx = np.clip((p[:, 0] / width * cols).astype(int), 0, cols - 1)
        cy = np.clip((p[:, 1] / height * rows).astype(int), 0, rows - 1)
        np.add.at(grid, (cy, cx), 1)
        np.add.at(reg, (np.clip((p[:, 1] / height * 3).astype(int), 0, 2), np.clip((p[:, 0] / width * 3).astype(int), 0, 2)), 1)
    empty = tuple(_REGIONS[(i, j)] for j in range(3) for i in range(3) if reg[j, i] == 0)
    return float(np.count_nonzero(grid)) / grid.size, grid, empty


_Points = tuple[list[NDArray[np.float32]], list[NDArray[np.float32]]]


def _points(P: F64, dets: Sequence[tuple[str, Detection]], idx: Sequence[int], which: Mapping[int, F64]) -> _Points:
    """(object points (m, 1, 3) m, image points (m, 1, 2) px) of images idx, float32 for OpenCV;
    which: image index -> (m, 2) corners, px."""
    obj = [P[dets[i][1].ids].astype(np.float32).reshape(-1, 1, 3) for i in idx]
    img = [which[i].astype(np.float32).reshape(-1, 1, 2) for i in idx]
    return obj, img


def _detect_each(images: Sequence[tuple[str, NDArray[Any]]], board: BoardSpec,
                 progress: Callable[[int, int], None] | None, total: int) -> list[tuple[str, Detection]]:
    """(name, detection) per image, on the raw image (first pass; progress after each)."""
    dets = []
    for name, im in images:
        dets.append((name, detect(im, board)))
        if progress:
            progress(len(dets), total)
    return dets


def _redetect(images: Sequence[tuple[str, NDArray[Any]]], board: BoardSpec, cam: CameraModel, ok: Sequence[int],
              progress: Callable[[int, int], None] | None) -> dict[int, Detection]:
    """Second-pass detections of images ok, refined in undistorted coordinates with cam (progress
    counts on from the first pass's len(images), then reports done)."""
    total = 2 * len(images)
    dets2 = {}
    for n_done, i in enumerate(ok):
        dets2[i] = detect(images[i][1], board, camera=cam)
        if progress:
            progress(len(images) + n_done + 1, total)
    if progress:
        progress(total, total)
    return dets2


def _leave_out_blurred(P: F64, dets: Sequence[tuple[str, Detection]], ok2: list[int], px: Mapping[int, F64],
                       second: _Pass, size: tuple[int, int],
                       options: IntrinsicsOptions) -> tuple[list[int], list[int], _Pass, float]:
    """(used, bad, final pass, median per-image RMS px of the second pass): images whose RMS exceeds
    blur_factor x the median and blur_floor_px are bad and left out of a third solve, unless fewer
    than 4 would remain (then all of ok2 are used and the second pass is final)."""
    per = second.per_view
    med = float(np.median(per))
    thr = max(options.blur_factor * med, options.blur_floor_px)
    bad = [ok2[j] for j in range(len(ok2)) if per[j] > thr]
    used = [i for i in ok2 if i not in bad]
    if bad and len(used) >= 4:
        return used, bad, _calibrate(*_points(P, dets, used, px), size, second.K), med
    return ok2, bad, second, med


def _tilts(final: _Pass, used: Sequence[int]) -> dict[int, float]:
    """Image index -> the board's tilt against the optical axis, deg, from the final pass."""
    tilt = {}
    for j, i in enumerate(used):
        R, _ = cv2.Rodrigues(final.rvecs[j])
        tilt[i] = float(np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0.0, 1.0))))
    return tilt


def _image_reports(dets: Sequence[tuple[str, Detection]], used: Sequence[int], bad: Sequence[int],
                   rms_map: Mapping[int, float], tilt: Mapping[int, float], med: float,
                   min_corners: int) -> list[ImageReport]:
    """One report per given image: used, left out as blurred, or too few corners."""
    reports = []
    for i, (name, d) in enumerate(dets):
        if i in used:
            reports.append(ImageReport(name, len(d.ids), rms_map[i], tilt[i], True))
        elif i in bad:
            reports.append(ImageReport(name, len(d.ids), rms_map[i], float("nan"), False,
                                       f"reprojection {rms_map[i]:.3g} px, {rms_map[i] / med:.1f}x the median: blurred or "
                                       "mis-detected"))
        else:
            reports.append(ImageReport(name, len(d.ids), float("nan"), float("nan"), False,
                                       f"only {len(d.ids)} corners (need {min_corners})"))
    return reports


def _quality_problems(options: IntrinsicsOptions, used: Sequence[int], cov: float, empty: tuple[str, ...],
                      tilt: Mapping[int, float], stds: Mapping[str, float], K: F64,
                      reports: Sequence[ImageReport]) -> list[str]:
    """The quality gates (module docstring), each failed one saying what to add or retake."""
    problems: list[str] = []
    if len(used) < options.min_images:
        problems.append(f"{len(used)} usable images (need {options.min_images}): add {options.min_images - len(used)} "
                        "more, with the whole board in view")
    if cov < options.min_coverage or empty:
        where = f" (nothing in the {', '.join(empty)} of the image)" if empty else ""
        problems.append(f"corners cover {cov:.0%} of the image (need {options.min_coverage:.0%}){where}: add views with "
                        "the board near those image borders and corners")
    tilted = sum(1 for i in used if tilt[i] > options.min_tilt_deg)
    if tilted < 2:
        problems.append(f"only {tilted} image(s) see the board tilted by more than {options.min_tilt_deg:g} deg: add views "
                        "tilted by 20-45 deg about different axes (focal length and distance cannot be told apart "
                        "on fronto-parallel views)")
    rel = max(stds["fx"] / float(K[0, 0]), stds["fy"] / float(K[1, 1]))
    if rel > options.max_rel_focal_std:
        problems.append(f"focal length uncertain to {rel:.2%} (need <= {options.max_rel_focal_std:.2%}): add tilted views "
                        "and views closer to the board")
    blurred = [r.name for r in reports if r.note.startswith("reprojection")]
    if blurred:
        problems.append(f"{len(blurred)} image(s) blurred or mis-detected ({', '.join(blurred[:5])}"
                        f"{'...' if len(blurred) > 5 else ''}): retake them sharp, or leave them out")
    return problems


def calibrate_intrinsics(
    images: Sequence[tuple[str, NDArray[Any]]],
    board: BoardSpec,
    options: IntrinsicsOptions = IntrinsicsOptions(),
    *,
    strict: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> IntrinsicsResult:
    """Intrinsics from (name, grey or BGR image) pairs of one camera (module docstring). All
    images must have the same size. strict: raise CalibrationError listing the problems (what to
    add or retake) when a quality gate fails; else return them in ``problems``. progress(done,
    total): called after each detection (two passes: total = 2 x images)."""
    if not images:
        raise CalibrationError("no images given")
    shapes = {np.asarray(im).shape[:2] for _, im in images}
    if len(shapes) != 1:
        raise CalibrationError(f"images of different sizes: {sorted(shapes)}")
    h, w = shapes.pop()
    P = board.corners_board()
    dets = _detect_each(images, board, progress, 2 * len(images))
    ok = [i for i, (_, d) in enumerate(dets) if len(d.ids) >= options.min_corners]
    if len(ok) < 4:
        raise CalibrationError(
            f"poor intrinsics image set: {len(ok)} of {len(images)} images show >= {options.min_corners} ChArUco "
            f"corners, too few to calibrate: add at least {options.min_images - len(ok)} images with the whole board "
            "in view")
    first = _calibrate(*_points(P, dets, ok, {i: dets[i][1].corners_px for i in ok}), (w, h), None)
    # second pass: refinement in undistorted coordinates with the first model; outliers out
    dets2 = _redetect(images, board, CameraModel(w, h, first.K, first.dist), ok, progress)
    ok2 = [i for i in ok if len(dets2[i].ids) >= options.min_corners]
    px = {i: dets2[i].corners_px for i in ok2}
    for i in ok2:
        dets[i] = (dets[i][0], dets2[i])
    second = _calibrate(*_points(P, dets, ok2, px), (w, h), first.K)
    used, bad, final, med = _leave_out_blurred(P, dets, ok2, px, second, (w, h), options)
    cam = CameraModel(w, h, final.K, final.dist)
    rms_map = {i: float(second.per_view[j]) for j, i in enumerate(ok2)}
    rms_map.update({i: float(final.per_view[j]) for j, i in enumerate(used)})
    tilt = _tilts(final, used)
    reports = _image_reports(dets, used, bad, rms_map, tilt, med, options.min_corners)
    stds = {n: float(v) for n, v in zip(NAMES, final.std[:9], strict=True)}
    cov, grid, empty = _coverage([px[i] for i in used], w, h)
    problems = _quality_problems(options, used, cov, empty, tilt, stds, final.K, reports)
    res = IntrinsicsResult(cam, stds, final.rms, tuple(reports), cov, grid, empty, tuple(problems))
    if strict and problems:
        raise CalibrationError("poor intrinsics image set: " + "; ".join(problems))
    return res


def camera_block_toml(camera: CameraModel) -> str:
    """The ``[camera.intrinsics]`` block of a station config (station.config reads it back)."""
    K = camera.K
    d = ", ".join(f"{v:.10g}" for v in camera.dist)
    return (
        "[camera.intrinsics]\n"
        f"width = {camera.width}\n"
        f"height = {camera.height}\n"
        f"fx = {K[0, 0]:.10g}\n"
        f"fy = {K[1, 1]:.10g}\n"
        f"cx = {K[0, 2]:.10g}\n"
        f"cy = {K[1, 2]:.10g}\n"
        f"dist = [{d}]\n"
    )
