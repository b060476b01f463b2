"""ChArUco observations: detection, sub-pixel corner refinement, PnP with covariance, rejections.

Pure: every function takes arrays (a grey image, a CameraModel, a BoardSpec) and returns
dataclasses; no file I/O. The station's dataset code reads images and calls ``observe``.

Pose convention (shared with the identification): ``Observation.T_board_camera`` is the camera
pose in the board frame. ``Observation.cov`` (6, 6) is the covariance of a board-aligned twist at
the camera origin: ``T_board_camera_true ~= [exp(w^) R, P + dP]`` with ``(dP, w)``, dP in m and w
in rad, both expressed in the board frame (R, P the estimate's rotation and position).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import ThreadpoolController

from calib import se3
from calib.board import BoardSpec
from calib.camera import CameraModel
from calib.errors import CalibrationError

F64 = NDArray[np.float64]

# Two IPPE solutions that stay distinct after LM refinement and whose reprojection RMS differ by
# less than this ratio (worse / better) leave the board's tilt undecided: the shot is rejected.
# A correct solution at 0.2-0.3 m with a 1080p camera beats the mirrored one by a factor > 10;
# ratios < 1.5 only occur for small, far or nearly fronto-parallel boards under weak perspective.
AMBIGUITY_RATIO = 1.5
# Refined IPPE solutions closer than this (rad, m) are the same minimum, not an ambiguity.
_SAME_ROT_RAD = 1e-4
_SAME_POS_M = 1e-5


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True, eq=False)
class Detection:
    """ChArUco corners found in one image. ids: (M,) int32 ChArUco corner ids (sorted);
    corners_px: (M, 2) float64 pixel coordinates (pixel centres at integers, the OpenCV
    convention), in the original (distorted) image."""

    ids: NDArray[np.int32]
    corners_px: F64
    n_markers: int = 0


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """PnP result. T_board_camera: (4, 4) camera pose in the board frame (m). rms_px: reprojection
    RMS per corner, sqrt(mean_i |r_i|^2) (px). cov: (6, 6), see the module docstring.
    rms_alt_px: RMS of the other IPPE solution after refinement (inf if none or the same minimum).
    ambiguous: see ``estimate_pose``."""

    T_board_camera: F64
    rms_px: float
    cov: F64
    rms_alt_px: float
    ambiguous: bool


@dataclass(frozen=True, eq=False)
class Observation:
    """One accepted shot. corner_ids (M,) int32, corners_px (M, 2) px, T_board_camera (4, 4),
    rms_px reprojection RMS (px per corner), cov (6, 6) board-aligned twist covariance (m, rad)."""

    shot_id: int | str
    corner_ids: NDArray[np.int32]
    corners_px: F64
    T_board_camera: F64
    rms_px: float
    cov: F64
    n_corners: int


@dataclass(frozen=True)
class Rejection:
    """A shot that yields no usable pose, with a one-line human reason. bad_input: the image
    itself is unusable (unreadable, wrong size): a fault of the dataset rather than of the view."""

    shot_id: int | str
    reason: str
    bad_input: bool = False


# --------------------------------------------------------------------------------------------
# Detection


# Images at least this wide are searched for markers at half resolution (one adaptive threshold
# pass): ~4x faster than OpenCV's default three passes at full resolution, and the markers only
# seed the ChArUco interpolation, which runs at full resolution.
_HALF_RES_MIN_WIDTH = 1280
# Fewer ChArUco corners than this from the fast pass: search again with OpenCV's defaults
# (three threshold windows, full resolution) and keep the better result.
_FALLBACK_BELOW = 12


_BoardKey = tuple[tuple[int, ...], float, float, str, bool, str, tuple[tuple[str, Any], ...]]


@dataclass
class _Detectors:
    key: _BoardKey
    fast_markers: cv2.aruco.ArucoDetector
    charuco: cv2.aruco.CharucoDetector  # interpolation from given markers / thorough search


# OpenCV detector objects are not safe to share between threads: one set per thread.
_cache = threading.local()


def _board_key(board: BoardSpec) -> _BoardKey:
    return (tuple(board.squares), board.square_m, board.marker_m, board.dictionary, board.legacy, board.kind,
            board.detection)


def make_detector(board: BoardSpec) -> cv2.aruco.CharucoDetector:
    """A thorough ChArUco detector for ``board`` (OpenCV's default marker search)."""
    dp = cv2.aruco.DetectorParameters()
    # Marker corners only seed the ChArUco interpolation and the chessboard corners are refined
    # afterwards, so the (costly) marker contour refinement is not needed.
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    board.apply_detector_parameters(dp)  # the board's own detection parameters win
    return cv2.aruco.CharucoDetector(board.cv_board(), cv2.aruco.CharucoParameters(), dp)


def _detectors(board: BoardSpec) -> _Detectors:
    key = _board_key(board)
    d = getattr(_cache, "d", None)
    if d is None or d.key != key:
        cb = board.cv_board()
        fp = cv2.aruco.DetectorParameters()
        fp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        fp.adaptiveThreshWinSizeMin = fp.adaptiveThreshWinSizeMax = 13  # one pass (half-res px)
        board.apply_detector_parameters(fp)
        d = _Detectors(key, cv2.aruco.ArucoDetector(cb.getDictionary(), fp), make_detector(board))
        _cache.d = d
    return d


def _to_gray(image: NDArray[Any]) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.ascontiguousarray(img)


def _charuco(
    gray: NDArray[np.uint8], board: BoardSpec, detector: cv2.aruco.CharucoDetector | None
) -> tuple[NDArray[Any] | None, NDArray[Any] | None, int]:
    """(corners (M, 1, 2) | None, ids (M, 1) | None, n_markers) from OpenCV."""
    if detector is not None:
        corners, cids, _, mids = detector.detectBoard(gray)
        return corners, cids, 0 if mids is None else len(mids)
    d = _detectors(board)
    cc: NDArray[Any] | None = None
    ci: NDArray[Any] | None = None
    n_markers = 0
    if gray.shape[1] >= _HALF_RES_MIN_WIDTH:
        small = cv2.resize(gray, (gray.shape[1] // 2, gray.shape[0] // 2), interpolation=cv2.INTER_AREA)
        mc, mi, _ = d.fast_markers.detectMarkers(small)
        if mi is not None and len(mi) > 0:
            # Half-res pixel i covers full-res pixels 2i and 2i+1: its centre is at 2i + 0.5.
            mc = tuple(np.ascontiguousarray(c * 2.0 + 0.5, dtype=np.float32) for c in mc)
            cc, ci, _, _ = d.charuco.detectBoard(gray, markerCorners=mc, markerIds=mi)
            n_markers = len(mi)
    if ci is None or len(ci) < _FALLBACK_BELOW:
        cc2, ci2, _mc2, mi2 = d.charuco.detectBoard(gray)
        if ci2 is not None and (ci is None or len(ci2) > len(ci)):
            cc, ci, n_markers = cc2, ci2, 0 if mi2 is None else len(mi2)
        elif ci is None:
            n_markers = max(n_markers, 0 if mi2 is None else len(mi2))
    return cc, ci, n_markers


def detect(
    image: NDArray[Any],
    board: BoardSpec,
    *,
    camera: CameraModel | None = None,
    detector: cv2.aruco.CharucoDetector | None = None,
    refine: bool = True,
) -> Detection:
    """Find the ChArUco corners of ``board`` in ``image`` ((H, W) uint8 grey, or BGR).

    Markers are searched at half resolution with one threshold pass (falling back to OpenCV's
    thorough search when that finds fewer than _FALLBACK_BELOW corners; a given ``detector``
    is used as is instead); OpenCV interpolates the chessboard corners at full resolution; then
    each corner is refined by fitting its two chessboard lines (``refine_corners``). Pass the
    ``camera`` when it has lens distortion: the refinement then works in undistorted
    coordinates, where the lines are straight. Returns an empty Detection when nothing is found.
    """
    gray = _to_gray(image)
    if board.is_chessboard:
        pts = _chessboard(gray, board)
        if pts is None:
            return Detection(np.zeros(0, np.int32), np.zeros((0, 2)), 0)
        ids = np.arange(len(pts), dtype=np.int32)
        if refine:
            pts = refine_corners(gray, board, ids, pts, camera)
        return Detection(ids, pts, 0)
    cc, ci, n_markers = _charuco(gray, board, detector)
    if ci is None or len(ci) == 0:
        return Detection(np.zeros(0, np.int32), np.zeros((0, 2)), n_markers)
    assert cc is not None  # OpenCV returns corners with their ids
    ids = ci.reshape(-1).astype(np.int32)
    pts = cc.reshape(-1, 2).astype(np.float64)
    order = np.argsort(ids)
    ids, pts = ids[order], pts[order]
    if refine and len(ids) >= 4:
        pts = refine_corners(gray, board, ids, pts, camera)
    return Detection(ids, pts, n_markers)


def _chessboard(gray: NDArray[np.uint8], board: BoardSpec) -> F64 | None:
    """All inner corners (N, 2) px of a plain chessboard in the board's id order, or None.

    cv2.findChessboardCornersSB returns the corners row by row in an order of its own: possibly
    mirrored (rows read right to left) and, the pattern being symmetric in shape, possibly turned
    by half a turn. The mirror shows in the handedness of the corner grid in the image (a camera
    in front of the printed face sees the board's x then y counter-clockwise... i.e. with a
    positive image-plane cross product, y pointing down); the half turn in the colours: the
    interior squares the order says are black must be darker than those it says are white.
    """
    cols, rows = board.squares
    nx, ny = cols - 1, rows - 1
    opts = board.chessboard_options()
    half = opts["half_resolution"] and gray.shape[1] >= _HALF_RES_MIN_WIDTH
    small = cv2.resize(gray, (gray.shape[1] // 2, gray.shape[0] // 2), interpolation=cv2.INTER_AREA) if half else gray
    corners = None
    try:
        found, c = (False, None) if opts["sb"] else cv2.findChessboardCorners(small, (nx, ny), flags=board.chessboard_flags())
        if not found and (opts["sb"] or opts["sb_fallback"]):
            found, c = cv2.findChessboardCornersSB(small, (nx, ny), flags=0)
        if found and c is not None and len(c) == nx * ny:
            corners = c.reshape(-1, 2).astype(np.float64)
    except cv2.error:
        return None
    if corners is None:
        return None
    if half:  # half-res pixel i covers full-res pixels 2i and 2i+1: its centre is at 2i + 0.5
        corners = corners * 2.0 + 0.5
    # OpenCV leaves a corner near the image border unrefined now and then (seen: 9 px off): corners
    # far off the grid's homography restart from its prediction, then one sub-pixel pass at full
    # resolution brings all of them within the line fit's reach.
    j, i = np.mgrid[0:ny, 0:nx]
    grid = np.column_stack([i.ravel(), j.ravel()]).astype(np.float64)
    Hm, _ = cv2.findHomography(grid, corners, cv2.RANSAC, 2.0)
    if Hm is not None:
        pred = _apply_h(np.asarray(Hm, np.float64), grid)
        off = np.linalg.norm(pred - corners, axis=1) > 3.0
        corners[off] = pred[off]
    spacing = float(np.min(np.linalg.norm(np.diff(corners.reshape(ny, nx, 2), axis=1), axis=2)))
    win = int(np.clip(0.2 * spacing, 2, 12))
    corners = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.01)).reshape(-1, 2).astype(np.float64)
    grid_pts: F64 = corners.reshape(ny, nx, 2)
    ex = grid_pts[:, -1].mean(axis=0) - grid_pts[:, 0].mean(axis=0)  # along the rows (board x)
    ey = grid_pts[-1].mean(axis=0) - grid_pts[0].mean(axis=0)  # across the rows (board y)
    if ex[0] * ey[1] - ex[1] * ey[0] < 0:
        grid_pts = grid_pts[:, ::-1]
    pts: F64 = grid_pts.reshape(-1, 2)
    # Interior squares (i, j), 1 <= i <= cols - 2, 1 <= j <= rows - 2, lie between four inner corners:
    # their centres are always in the image. Black when i + j is even.
    def k(i: int, j: int) -> int:  # corner (i, j) of the square grid
        return (j - 1) * nx + (i - 1)

    dark: list[float] = []
    light: list[float] = []
    h, w = gray.shape
    for j in range(1, rows - 1):
        for i in range(1, cols - 1):
            c = 0.25 * (pts[k(i, j)] + pts[k(i + 1, j)] + pts[k(i, j + 1)] + pts[k(i + 1, j + 1)])
            x, y = int(round(c[0])), int(round(c[1]))
            if 1 <= x < w - 1 and 1 <= y < h - 1:
                (dark if (i + j) % 2 == 0 else light).append(float(gray[y - 1:y + 2, x - 1:x + 2].mean()))
    if dark and light and np.mean(dark) > np.mean(light):
        pts = pts[::-1].copy()  # half a turn: corner n -> N - 1 - n
    return pts


def _to_ideal_px(pts: F64, camera: CameraModel) -> F64:
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    n = cv2.undistortPoints(pts.reshape(-1, 1, 2), camera.K, camera.dist, None, None, criteria=crit).reshape(-1, 2)
    return n @ camera.K[:2, :2].T + camera.K[:2, 2]


def _from_ideal_px(q: F64, camera: CameraModel) -> F64:
    n = (q - camera.K[:2, 2]) @ np.linalg.inv(camera.K[:2, :2]).T
    X = np.column_stack([n, np.ones(len(n))])
    p, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), camera.K, camera.dist)
    return np.asarray(p, dtype=np.float64).reshape(-1, 2)


# --------------------------------------------------------------------------------------------
# Sub-pixel refinement

# Pixels within this distance (px) of an edge that is not the line being fitted (marker sides,
# the next squares' sides, the other line at the X junction) are left out: ~3 sigma of a blur up
# to ~1 px plus the 3x3 gradient's reach.
_MASK_MARGIN_PX = 4.0
# Half-length cap of each line's arms (px): longer arms buy little and cost time.
_MAX_HALF_PX = 40
# A refined corner further than this (px) from OpenCV's is a failure (occlusion, clutter):
# it keeps OpenCV's position.
_MAX_SHIFT_PX = 1.5


_blas: ThreadpoolController | None = None
_blas_modules = 0  # len(sys.modules) when _blas was made
_blas_lock = threading.Lock()
_blas_depth = 0
_blas_limiter: Any = None  # threadpoolctl's limiter (untyped) while _blas_depth > 0


@contextmanager
def single_thread_blas() -> Iterator[None]:
    """A context in which numpy's BLAS runs on one thread (threadpoolctl), restored when the
    outermost such context exits (nested uses share one limit). The limit is process-wide: enter
    it in the thread that starts the work (e.g. around a pool of detection threads), not in each
    worker; OpenBLAS does not reliably restore a count set from another thread.

    Use it around ``detect`` / ``observe`` calls (``station.observe.observe_images`` does).

    The refinement's matrix products are small (60 x 5000 x 55): OpenBLAS would split them over
    threads whose wake-up and spinning cost 5-40x the work on two shared cores (measured:
    0.2 ms single-threaded vs 7 ms CPU threaded for a 60 x 5000 x 6 product). The controller
    (which lists the loaded BLAS libraries, ~3 ms) is made again only when modules were imported
    since (one may have loaded another BLAS, scipy's say, which the old list would leave
    unlimited); each use then costs ~30 us."""
    global _blas, _blas_depth, _blas_limiter, _blas_modules
    with _blas_lock:
        if _blas_depth == 0:
            if _blas is None or len(sys.modules) != _blas_modules:
                _blas = ThreadpoolController()
                _blas_modules = len(sys.modules)
            _blas_limiter = _blas.limit(limits=1, user_api="blas")
        _blas_depth += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_depth -= 1
            if _blas_depth == 0:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None


def refine_corners(
    gray: NDArray[np.uint8],
    board: BoardSpec,
    ids: NDArray[np.int32],
    pts: F64,
    camera: CameraModel | None = None,
) -> F64:
    """Refine ChArUco corners (M, 2) px to sub-pixel accuracy; returns (M, 2) px.

    Each corner is the intersection of its two chessboard lines, each line fitted to the edge
    pixels of its two arms (the four adjacent square sides, out to one square or _MAX_HALF_PX):
    the weighted centroid and principal axis of the pixels within the marker-free band along
    the line, weighted by the squared image gradient along the line's normal. The markers, the
    next squares' sides and the other line's pixels at the X junction are masked out, so only
    edges that pass through the corner contribute. The bands are laid out in board coordinates
    through a board->image homography fitted to all corners.

    Why not cv2.cornerSubPix: its gradient-orthogonality estimate weighs every pixel's gradient
    direction, which noise makes poor at long lever arms, and its small square window catches
    marker edges. Measured on rendered 1080p views at 0.2-0.3 m with 2 grey levels of noise:
    0.005 px rms from the truth with this fit, 0.013 px with gradient orthogonality over the
    same masked window, 0.02 px for OpenCV's ChArUco corners (cornerSubPix); pose errors follow.

    With a distorted ``camera`` the fit runs in ideal (undistorted pinhole) coordinates without
    resampling the image (resampling alone costs ~0.02 px): the lines are straight only there,
    and in the raw image their curvature biases windows this size by ~0.2 px. A cubic model of
    the undistortion around each corner gives the fit's moments exactly (through the moments of
    the basis functions); the masks use its affine part and the gradients its Jacobian at the
    corner (they only weight the fit). Without a camera the image is taken
    as distortion-free. Corners whose fit fails keep their input position.
    """
    pts = np.asarray(pts, dtype=np.float64)
    M = len(ids)
    if M < 4:
        return pts
    # the camera when it has lens distortion (then the fit runs in ideal coordinates), else None
    dcam = camera if camera is not None and bool(np.any(camera.dist != 0)) else None
    cols = board.squares[0] - 1
    gi = (ids % cols + 1).astype(np.float64)
    gj = (ids // cols + 1).astype(np.float64)
    grid: F64 = np.column_stack([gi, gj])  # board coordinates in squares
    ideal_pts = _to_ideal_px(pts, dcam) if dcam is not None else pts
    H_found, _ = cv2.findHomography(grid, ideal_pts, cv2.RANSAC, 2.0)
    if H_found is None:
        return pts
    Hm = np.asarray(H_found, dtype=np.float64)
    Hinv = np.linalg.inv(Hm)
    # Image vectors of one square along the board's x and y at each corner.
    ex = _apply_h(Hm, grid + [0.5, 0]) - _apply_h(Hm, grid - [0.5, 0])
    ey = _apply_h(Hm, grid + [0, 0.5]) - _apply_h(Hm, grid - [0, 0.5])
    sq_px = np.minimum(np.linalg.norm(ex, axis=1), np.linalg.norm(ey, axis=1))
    half = int(min(_MAX_HALF_PX, np.ceil(np.max(np.maximum(np.abs(ex), np.abs(ey))))))
    if half < 3:
        return pts
    Himg, Wimg = gray.shape
    off = np.arange(-half, half + 1, dtype=np.float32)
    ox, oy = np.meshgrid(off, off)
    disk = (ox * ox + oy * oy) <= half * half
    ox, oy = ox[disk], oy[disk]  # (P,) pixel offsets in a disc
    c = np.rint(pts).astype(np.int64)  # window centres (px, raw image)
    px = c[:, 0:1] + ox.astype(np.int64)[None, :]  # (M, P)
    py = c[:, 1:2] + oy.astype(np.int64)[None, :]
    inside = (px >= 1) & (px < Wimg - 1) & (py >= 1) & (py < Himg - 1)
    Gx, Gy = _window_gradients(gray, c, half, ox, oy)
    if dcam is not None:
        # Ideal coordinates relative to the ideal image of the window centre: a cubic model per
        # corner, rel = basis(o) @ coef. The masks only need ~1 px, so they use its affine part;
        # the fit's moments use the full model through the basis moments (no per-pixel map).
        centre, coef = _undistortion_model(dcam, c.astype(np.float64), half)
        J = np.stack([coef[:, 1, :], coef[:, 2, :]], axis=2) / half  # J[m, i, j] = d ideal_i/d raw_j
        J32 = J.astype(np.float32)
        rx = J32[:, 0, 0:1] * ox + J32[:, 0, 1:2] * oy + coef[:, 0, 0:1].astype(np.float32)
        ry = J32[:, 1, 0:1] * ox + J32[:, 1, 1:2] * oy + coef[:, 0, 1:2].astype(np.float32)
        Jinv = np.linalg.inv(J)
        basis2 = _basis_products(half)  # (P, 55): products of pairs of cubic basis functions
    else:
        centre = c.astype(np.float64)
        rx = np.broadcast_to(ox, (M, len(ox)))
        ry = np.broadcast_to(oy, (M, len(oy)))
        Jinv = None
        basis2 = _basis_products(half, cubic=False)  # (P, 6): 1, x, y, xx, xy, yy
    # Board coordinates (in squares) of every window pixel relative to the corner's grid point,
    # through the homography at (centre + rel) (float32 on the offsets is exact enough).
    Hc = (Hinv @ np.column_stack([centre, np.ones(M)]).T).T.astype(np.float32)  # (M, 3)
    H32 = Hinv.astype(np.float32)
    hw = Hc[:, 2:3] + H32[2, 0] * rx + H32[2, 1] * ry
    u = np.abs((Hc[:, 0:1] + H32[0, 0] * rx + H32[0, 1] * ry) / hw - gi[:, None].astype(np.float32))
    v = np.abs((Hc[:, 1:2] + H32[1, 0] * rx + H32[1, 1] * ry) / hw - gj[:, None].astype(np.float32))
    mb = (_MASK_MARGIN_PX / np.maximum(sq_px, 1e-9))[:, None].astype(np.float32)  # margin, squares
    arm = np.float32(0.5 * (board.square_m - board.marker_m) / board.square_m)  # band half-width
    base = inside & (np.maximum(u, v) < 1.0 - mb)
    fits = []
    ok = np.ones(M, bool)
    for along, band in ((ex, base & (v < arm - mb) & (u > mb)), (ey, base & (u < arm - mb) & (v > mb))):
        t = along / np.linalg.norm(along, axis=1, keepdims=True)
        n = np.column_stack([-t[:, 1], t[:, 0]])  # the line's normal (ideal image)
        if Jinv is not None:
            n = np.einsum("mij,mj->mi", Jinv, n)  # g_ideal . n = (J^-T g_raw) . n = g_raw . (J^-1 n)
        gn = Gx * n[:, 0:1].astype(np.float32) + Gy * n[:, 1:2].astype(np.float32)
        w = gn * gn * band
        # Weighted moments 1, x, y, xx, xy, yy of the line's pixels (ideal coordinates).
        mom = np.matmul(w, basis2).astype(np.float64)  # (M, K)
        if dcam is not None:
            m = _moments_from_basis(mom, coef)
        else:
            m = mom
        W = m[:, 0]
        good = (W > 0) & (np.count_nonzero(band, axis=1) >= 10)
        Ws = np.where(good, W, 1.0)
        mx, my = m[:, 1] / Ws, m[:, 2] / Ws
        sxx = m[:, 3] / Ws - mx * mx
        sxy = m[:, 4] / Ws - mx * my
        syy = m[:, 5] / Ws - my * my
        th = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # principal axis = the line's direction
        n1, n2 = -np.sin(th), np.cos(th)
        fits.append((n1, n2, n1 * mx + n2 * my))
        ok &= good
    (a1, b1, c1), (a2, b2, c2) = fits
    det = a1 * b2 - b1 * a2
    ok &= np.abs(det) > 0.2  # lines at least ~12 deg apart
    safe = np.where(ok, det, 1.0)
    q = centre + np.column_stack([(c1 * b2 - c2 * b1) / safe, (a1 * c2 - a2 * c1) / safe])
    ok &= np.hypot(q[:, 0] - ideal_pts[:, 0], q[:, 1] - ideal_pts[:, 1]) < _MAX_SHIFT_PX
    if dcam is not None and ok.any():
        q[ok] = _from_ideal_px(q[ok], dcam)
    out = pts.copy()
    out[ok] = q[ok]
    return out


def _window_gradients(
    gray: NDArray[np.uint8], c: NDArray[np.int64], half: int, ox: NDArray[np.float32], oy: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The 3x3 Sobel gradients (cv2.spatialGradient's) at the pixels c[m] + (ox, oy) of every window:
    (M, P) each. Only the windows are differentiated, not the whole image (the windows of ~50
    corners are a sixth of a 1080p frame): their patches, one pixel wider on each side, are
    stacked into one tall image for one spatialGradient call; a patch's first and last rows,
    which the stacking mixes with its neighbours, lie outside the disc of offsets. Inside the
    image the values equal the whole image's; pixels outside it (edge-replicated here) are the
    ones the caller masks out."""
    r = half + 1
    S = 2 * r + 1
    H, W = gray.shape
    # Padding: r, and more for a window centre off the image (then its patch is still exact).
    left, top = r + max(0, -int(c[:, 0].min())), r + max(0, -int(c[:, 1].min()))
    right, bottom = r + max(0, int(c[:, 0].max()) - (W - 1)), r + max(0, int(c[:, 1].max()) - (H - 1))
    padded = cv2.copyMakeBorder(gray, top, bottom, left, right, cv2.BORDER_REPLICATE)
    # image rows c_y - r .. c_y + r are padded rows c_y - r + top ..
    x0, y0 = c[:, 0] - r + left, c[:, 1] - r + top
    tall = np.concatenate([padded[y : y + S, x : x + S] for x, y in zip(x0.tolist(), y0.tolist(), strict=True)])
    gx, gy = cv2.spatialGradient(tall)
    idx = (oy.astype(np.int64) + r) * S + (ox.astype(np.int64) + r)  # (P,) pixel index in a patch
    M = len(c)
    Gx = gx.reshape(M, S * S)[:, idx].astype(np.float32)
    Gy = gy.reshape(M, S * S)[:, idx].astype(np.float32)
    return Gx, Gy


def _cubic_basis(x: F64, y: F64) -> F64:
    """Full 2-D cubic basis (N, 10) at (x, y): 1, x, y, xx, xy, yy, xxx, xxy, xyy, yyy."""
    one = np.ones_like(x)
    return np.stack([one, x, y, x * x, x * y, y * y, x**3, x * x * y, x * y * y, y**3], axis=-1)


_IU = np.triu_indices(10)
_basis_cache: dict[tuple[int, bool], NDArray[np.float32]] = {}


def _basis_products(half: int, cubic: bool = True) -> NDArray[np.float32]:
    """(P, K) per-pixel features of the disc of radius ``half`` whose weighted sums give the
    moments a line fit needs. cubic: the 55 products phi_i phi_j (i <= j) of the cubic basis of
    o / half (see _moments_from_basis); else 1, x, y, xx, xy, yy of the pixel offsets (px)."""
    key = (half, cubic)
    out = _basis_cache.get(key)
    if out is None:
        off = np.arange(-half, half + 1, dtype=np.float64)
        ox, oy = np.meshgrid(off, off)
        disk = (ox * ox + oy * oy) <= half * half
        ox, oy = ox[disk], oy[disk]
        if cubic:
            phi = _cubic_basis(ox / half, oy / half)
            out = (phi[:, _IU[0]] * phi[:, _IU[1]]).astype(np.float32)
        else:
            out = np.stack([np.ones_like(ox), ox, oy, ox * ox, ox * oy, oy * oy], axis=1).astype(np.float32)
        _basis_cache[key] = out
    return out


def _moments_from_basis(mom: F64, coef: F64) -> F64:
    """Moments (M, 6) of 1, x, y, xx, xy, yy for positions rel = phi @ coef (coef (M, 10, 2)),
    from the weighted basis products mom (M, 55): sum w phi_i phi_j. phi_0 = 1, so the weighted
    sums of phi are row 0 of the Gram matrix."""
    M = len(mom)
    G = np.zeros((M, 10, 10))
    G[:, _IU[0], _IU[1]] = mom
    G[:, _IU[1], _IU[0]] = mom
    cx, cy = coef[:, :, 0], coef[:, :, 1]
    Gx = np.einsum("mij,mj->mi", G, cx)
    Gy = np.einsum("mij,mj->mi", G, cy)
    return np.column_stack(
        [
            G[:, 0, 0],
            Gx[:, 0],
            Gy[:, 0],
            np.einsum("mi,mi->m", cx, Gx),
            np.einsum("mi,mi->m", cx, Gy),
            np.einsum("mi,mi->m", cy, Gy),
        ]
    )


_FIT_N = 7  # fit grid of the undistortion model: _FIT_N x _FIT_N points over the window


def _undistortion_model(camera: CameraModel, centres: F64, half: int) -> tuple[F64, F64]:
    """Per-window cubic model of raw px -> ideal px around each centre (M, 2).

    Returns the ideal image of each centre (M, 2) and coefficients (M, 10, 2) such that
    ideal(centre + o) - ideal(centre) ~= basis(o / half) @ coef (error ~1e-3 px at 40 px)."""
    t = np.linspace(-1.0, 1.0, _FIT_N)
    gx, gy = np.meshgrid(t, t)
    fx, fy = gx.ravel(), gy.ravel()
    pinv = np.linalg.pinv(_cubic_basis(fx, fy))  # (10, F)
    M = len(centres)
    sample = centres[:, None, :] + half * np.stack([fx, fy], axis=-1)[None]  # (M, F, 2)
    ideal = _to_ideal_px(np.concatenate([centres, sample.reshape(-1, 2)]), camera)
    cc = ideal[:M]
    rel = ideal[M:].reshape(M, -1, 2) - cc[:, None, :]
    coef = np.einsum("kf,mfi->mki", pinv, rel)
    return cc, coef


def _apply_h(H: F64, p: ArrayLike) -> F64:
    """Points p (M, 2) through the homography H (3, 3)."""
    p = np.asarray(p, dtype=np.float64)
    h = np.column_stack([p, np.ones(len(p))]) @ H.T
    return h[:, :2] / h[:, 2:3]


# --------------------------------------------------------------------------------------------
# Pose

_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _residuals(obj: F64, img: F64, rvec: NDArray[Any], tvec: NDArray[Any], camera: CameraModel) -> tuple[F64, F64]:
    """Residuals (M, 2) px = observed - projected, and the projection's (2M, 3) d(px)/d(X_camera)."""
    proj, jac = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    # d(px)/d(tvec) is d(px)/d(X_camera) for each point (X_camera = R X + t).
    return img - np.asarray(proj, dtype=np.float64).reshape(-1, 2), np.asarray(jac[:, 3:6], dtype=np.float64)


def pose_jacobian(obj: F64, T_board_camera: F64, dpx_dXc: F64) -> F64:
    """(2M, 6) d(projected px)/d(dP, w) for the module's board-aligned twist at the camera.

    With T_board_camera = [R, P] perturbed to [exp(w^) R, P + dP], a board point X seen in the
    camera frame is X_c = R^T exp(-w^) (X - P - dP) ~= X_c - R^T dP + R^T [X - P]x w.
    """
    R = T_board_camera[:3, :3]
    P = T_board_camera[:3, 3]
    M = len(obj)
    Jc = dpx_dXc.reshape(M, 2, 3)
    d = obj - P  # (M, 3)
    S = se3.skew(d)  # [X - P]x w == S @ w
    JP = -Jc @ R.T  # (M, 2, 3)
    Jw = Jc @ R.T @ S  # (M, 2, 3)
    return np.concatenate([JP, Jw], axis=2).reshape(2 * M, 6)


def estimate_pose(det: Detection, camera: CameraModel, board: BoardSpec) -> PoseEstimate:
    """Camera pose from the detected corners: IPPE (both planar solutions), each refined by
    Levenberg-Marquardt (cv2.solvePnPRefineLM), the better one kept.

    rms_px = sqrt(mean_i |r_i|^2) over the M corners. cov = s^2 (J^T J)^-1 with J the (2M, 6)
    reprojection Jacobian in the module's twist convention and s^2 = sum |r|^2 / (2M - 6).
    ambiguous: the other refined IPPE solution is a distinct minimum whose RMS is within
    AMBIGUITY_RATIO of the best one. Raises CalibrationError when fewer than 4 corners are given
    or PnP fails (degenerate layout).
    """

    M = len(det.ids)
    if M < 4:
        raise CalibrationError(f"PnP needs at least 4 corners, got {M}")
    obj = board.corners_board()[det.ids]
    img = np.asarray(det.corners_px, dtype=np.float64).reshape(-1, 2)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error as e:
        raise CalibrationError(f"IPPE failed on {M} corners: {e.msg if hasattr(e, 'msg') else e}") from e
    if not n:
        raise CalibrationError(f"IPPE found no solution for {M} corners")
    sols = []
    for rv, tv in zip(rvecs, tvecs, strict=True):
        rv, tv = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rv.copy(), tv.copy(), criteria=_LM_CRITERIA)
        r, _ = _residuals(obj, img, rv, tv, camera)
        if not np.all(np.isfinite(r)):
            continue
        R_cb, _ = cv2.Rodrigues(rv)
        T_cb = se3.make_T(R_cb, tv.reshape(3))
        if np.linalg.det(R_cb) < 0.5 or tv.reshape(3)[2] <= 0:
            continue  # not a rotation, or board behind the camera
        sols.append((float(np.sqrt(np.mean(np.sum(r * r, axis=1)))), rv, tv, T_cb))
    if not sols:
        raise CalibrationError(f"PnP gave no valid solution for {M} corners")
    sols.sort(key=lambda s: s[0])
    rms, rv, tv, T_cb = sols[0]
    T_bc = se3.inv(T_cb)
    rms_alt = np.inf
    ambiguous = False
    if len(sols) > 1:
        rms_alt, _, _, T_cb2 = sols[1]
        T_bc2 = se3.inv(T_cb2)
        distinct = (
            float(se3.rotation_angle(T_bc2[:3, :3] @ T_bc[:3, :3].T)) > _SAME_ROT_RAD
            or float(np.linalg.norm(T_bc2[:3, 3] - T_bc[:3, 3])) > _SAME_POS_M
        )
        if not distinct:
            rms_alt = np.inf
        else:
            ambiguous = rms_alt < AMBIGUITY_RATIO * rms
    r, dpx = _residuals(obj, img, rv, tv, camera)
    J = pose_jacobian(obj, T_bc, dpx)
    dof = max(2 * M - 6, 1)
    s2 = float(np.sum(r * r)) / dof
    JtJ = J.T @ J
    # Scale the columns (m vs rad) before inverting so the condition test is meaningful.
    d = np.sqrt(np.diag(JtJ))
    if not np.all(d > 0):
        raise CalibrationError(f"PnP is degenerate for {M} corners (a pose direction is unobserved)")
    N = JtJ / np.outer(d, d)
    if np.linalg.cond(N) > 1e12:
        raise CalibrationError(f"PnP is degenerate for {M} corners (corners nearly collinear)")
    cov = np.linalg.inv(N) / np.outer(d, d) * s2
    cov = 0.5 * (cov + cov.T)
    return PoseEstimate(T_bc, rms, cov, float(rms_alt), bool(ambiguous))


# --------------------------------------------------------------------------------------------
# Observation of one shot


def observe(
    image: NDArray[Any],
    camera: CameraModel,
    board: BoardSpec,
    shot_id: int | str,
    *,
    min_corners: int = 8,
) -> Observation | Rejection:
    """Detect the board in ``image`` and estimate the camera pose; a Rejection says why not."""

    img = np.asarray(image)
    if img.ndim < 2 or img.shape[0] != camera.height or img.shape[1] != camera.width:
        shape = "x".join(str(s) for s in img.shape[1::-1]) if img.ndim >= 2 else str(img.shape)
        return Rejection(
            shot_id, f"image is {shape} px but the camera model is {camera.width}x{camera.height}", bad_input=True
        )
    det = detect(img, board, camera=camera)
    n = len(det.ids)
    if board.is_chessboard and n == 0:
        return Rejection(shot_id, f"chessboard not found (all {len(board.corners_board())} inner corners must be in view)")
    if n < min_corners:
        return Rejection(shot_id, f"only {n} ChArUco corners detected (need {min_corners})")
    try:
        pe = estimate_pose(det, camera, board)
    except CalibrationError as e:
        return Rejection(shot_id, f"PnP failed ({e})")
    if pe.ambiguous:
        return Rejection(shot_id, f"ambiguous PnP (IPPE solutions {pe.rms_px:.3g} px vs {pe.rms_alt_px:.3g} px)")
    return Observation(shot_id, det.ids, det.corners_px, pe.T_board_camera, pe.rms_px, pe.cov, n)


# --------------------------------------------------------------------------------------------
# Outliers

# Robust spread floor as a fraction of the median RMS: when all shots agree to a few percent the
# MAD alone would flag ordinary shots.
_SPREAD_FLOOR = 0.1


def reject_outliers(
    observations: Sequence[Observation | Rejection], *, factor: float = 5.0
) -> tuple[list[Observation], list[Rejection]]:
    """Reject shots whose reprojection RMS is far above the others'.

    Rule: rms > median + factor * spread, spread = max(1.4826 * MAD, 0.1 * median) over the
    observations' rms_px (the MAD estimates the standard deviation of well-behaved shots; the
    floor keeps a tight cluster from rejecting shots a few percent worse). With fewer than 3
    observations nothing is rejected. Rejections in the input are passed through. Order kept.
    """
    obs = [o for o in observations if isinstance(o, Observation)]
    rejections = [o for o in observations if isinstance(o, Rejection)]
    if len(obs) < 3:
        return obs, rejections
    rms = np.array([o.rms_px for o in obs])
    med = float(np.median(rms))
    spread = max(1.4826 * float(np.median(np.abs(rms - med))), _SPREAD_FLOOR * med)
    thr = med + factor * spread
    kept = []
    for o in obs:
        if o.rms_px > thr:
            rejections.append(
                Rejection(
                    o.shot_id,
                    f"reprojection RMS {o.rms_px:.4f} px above the outlier threshold {thr:.4f} px "
                    f"(median {med:.4f} px + {factor:g} x spread {spread:.4f} px)",
                )
            )
        else:
            kept.append(o)
    return kept, rejections
