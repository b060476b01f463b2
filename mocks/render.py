"""A physically honest ChArUco renderer: what a calibrated camera sees of a printed planar board.

For every output pixel (pixel centres at integer coordinates, the OpenCV convention) the renderer
takes the pixel's viewing ray (the exact inverse of the OpenCV distortion model, iterated to
1e-12 px), intersects it with the board plane (z = 0 in the board frame) and samples a
high-resolution texture of the printed board (OpenCV's ``generateImage`` plus a white paper
border; ink and paper reflectances INK_LEVEL, PAPER_LEVEL). Rays that miss the board, meet its
plane behind the camera or see its back show the background.

Image formation: the optics blur the scene before the sensor samples it, so the optical PSF
(Gaussian, ``blur_sigma_px``) and the pixel's area (a Gaussian of the same variance) are applied
to the texture, in texels at the scale the pose maps it to (box mip levels + a Gaussian), and
the image point-samples it (a sharp lens, blur < 0.35 px, gets 4 x 4 sub-samples per pixel).
Then Gaussian sensor noise from a seeded generator, rounding to uint8. The PSF is isotropic on
the board, so it is foreshortened by the board's tilt, and its sigma is quantised (+-9 %).

Geometry is exact up to texture interpolation: on noise-free renders this project's corner
refinement lands 0.002-0.012 px from the projected truth, and detection + PnP recovers the pose
to a few micrometres at 0.2-0.3 m (tests/mocks/test_render.py).

Caches (process-local, LRU): the board texture and its pre-filtered levels (<= 320 MB, the A4
board's finest level is 60 MB), the viewing rays of the last cameras (building them for a
distorted 1920x1080 camera takes ~1 s; a distortion-free camera needs none).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.board import BoardSpec
from calib.camera import CameraModel

# Printed board reflectances (fraction of full scale at illumination 1): laser-printer black is
# not 0, paper is not 255. They set the contrast the detector sees.
INK_LEVEL = 0.08
PAPER_LEVEL = 0.90
# White paper around the printed pattern, in squares (a real print has a border).
BORDER_SQUARES = 1.0
# Texture resolution of the finest mip level: this many texture px per metre (24 px/mm: a
# 0.7 px PSF spans >= 2 texels down to 0.2 m standoff with a 1080p 60 deg camera), capped so
# the largest side stays <= MAX_TEXTURE_PX.
TEXTURE_PX_PER_M = 24_000.0
MAX_TEXTURE_PX = 8192
# Box-filter variance of a square pixel of side 1 (px^2): the area integration of a sensor pixel.
_PIXEL_VAR = 1.0 / 12.0
# The mip level used is the coarsest on which the PSF sigma still spans this many texels:
# bilinear reads of the pre-filtered texture are then accurate. With only 1 texel the
# interpolation error beats with the pixel grid and biases corners by ~0.01 px.
_MIN_SIGMA_TEXELS = 2.0
# PSF sigmas are quantised to 2^(1/_SIGMA_STEPS_PER_OCTAVE) steps (+-9 %) so that views at
# similar scales share a pre-filtered level (blurring the finest level takes ~0.2 s and 60 MB).
_SIGMA_STEPS_PER_OCTAVE = 4

# Textures are uint16 (half the memory of float32; level 0 of the A4 board is 60 MB):
# reflectance 1 is _TEX_SCALE, leaving headroom for the background as a border value.
_TEX_SCALE = 16383.0

_CACHE_TEXTURES = 2
_CACHE_LEVEL_BYTES = 320 * 2**20  # pre-filtered mip levels kept, all boards together
_CACHE_CAMERAS = 2


@dataclass(frozen=True)
class _Texture:
    """Finest texture level (reflectance x _TEX_SCALE, uint16) and its geometry.

    A board point (x, y) in m lands at texture pixel-centre coordinates
    ``(x * px_per_m + margin_px - 0.5, y * px_per_m + margin_px - 0.5)`` at level 0; level k
    is a 2^k box-averaged copy, so its coordinates are ``(c0 + 0.5) / 2^k - 0.5``.
    """

    image: NDArray[np.uint16]
    px_per_m: float
    margin_px: int


_textures: OrderedDict[Any, _Texture] = OrderedDict()
_levels: OrderedDict[Any, NDArray[np.float32]] = OrderedDict()
_cameras: OrderedDict[Any, _Rays] = OrderedDict()


def _lru_get(cache: OrderedDict, key: Any) -> Any:
    val = cache.get(key)
    if val is not None:
        cache.move_to_end(key)
    return val


def _lru_put(cache: OrderedDict, key: Any, val: Any, cap: int) -> None:
    cache[key] = val
    cache.move_to_end(key)
    while len(cache) > cap:
        cache.popitem(last=False)


def _board_key(board: BoardSpec) -> tuple:
    return (tuple(board.squares), board.square_m, board.marker_m, board.dictionary, board.legacy, board.kind)


def _texture(board: BoardSpec) -> _Texture:
    """The finest texture level of ``board`` (cached)."""
    key = _board_key(board)
    tex = _lru_get(_textures, key)
    if tex is not None:
        return tex
    cols, rows = board.squares
    # Integer px per square so every chessboard corner sits exactly on a texture pixel edge.
    px_per_m = min(TEXTURE_PX_PER_M, MAX_TEXTURE_PX / ((max(cols, rows) + 2 * BORDER_SQUARES) * board.square_m))
    pps = max(8, int(round(px_per_m * board.square_m)))
    px_per_m = pps / board.square_m
    if board.is_chessboard:  # square (0, 0) black, as calib.board states
        checker = (np.add.outer(np.arange(rows), np.arange(cols)) % 2 * 255).astype(np.uint8)
        pattern = np.asarray(np.repeat(np.repeat(checker, pps, axis=0), pps, axis=1), dtype=np.uint8)
    else:
        pattern = np.asarray(board.cv_board().generateImage((cols * pps, rows * pps), marginSize=0, borderBits=1),
                             dtype=np.uint8)
    margin = int(round(BORDER_SQUARES * pps))
    # Pad right/bottom so every box-filter mip level halves exactly (up to 2^6).
    h, w = rows * pps + 2 * margin, cols * pps + 2 * margin
    H, W = -(-h // 64) * 64, -(-w // 64) * 64
    paper, ink = round(PAPER_LEVEL * _TEX_SCALE), round(INK_LEVEL * _TEX_SCALE)
    img = np.full((H, W), paper, dtype=np.uint16)
    img[margin : margin + rows * pps, margin : margin + cols * pps] = np.where(pattern > 127, paper, ink)
    tex = _Texture(img, px_per_m, margin)
    _lru_put(_textures, key, tex, _CACHE_TEXTURES)
    return tex


def _level(board: BoardSpec, tex: _Texture, k: int, sigma: float | None) -> NDArray[np.uint16]:
    """Mip level k (2^k box average of level 0), pre-blurred by a Gaussian of ``sigma`` level-k
    texels (None: not blurred). Cached, LRU within _CACHE_LEVEL_BYTES."""
    key = (_board_key(board), k, sigma)
    img = _lru_get(_levels, key)
    if img is not None:
        return img
    if sigma is None:
        if k == 0:
            img = tex.image
        else:
            prev = _level(board, tex, k - 1, None)
            # INTER_AREA on an exact factor 2 is the 2x2 box average (area-exact resampling).
            img = cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
    else:
        base = _level(board, tex, k, None)
        img = cv2.GaussianBlur(base, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    _levels[key] = img
    _levels.move_to_end(key)
    while len(_levels) > 1 and sum(v.nbytes for v in _levels.values()) > _CACHE_LEVEL_BYTES:
        _levels.popitem(last=False)
    return img


@dataclass(frozen=True)
class _Rays:
    """Viewing rays of a camera: normalised undistorted (x, y) per pixel, so ray = (x, y, 1).

    xy: (H*W, 1, 2) float32 or None for a distortion-free camera (then a homography of the pixel
    grid is exact); border: (B, 2) float64 rays of the image border pixels (for the horizon test).
    """

    xy: NDArray[np.float32] | None
    border: NDArray[np.float64]


def _camera_key(camera: CameraModel) -> tuple:
    return (camera.width, camera.height, camera.K.tobytes(), camera.dist.tobytes())


def _undistort(camera: CameraModel, pts_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 2) pixel coordinates -> (N, 2) normalised undistorted coordinates, iterated to 1e-12 px."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(pts_px.reshape(-1, 1, 2), camera.K, camera.dist, None, None, criteria=crit)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _rays(camera: CameraModel) -> _Rays:
    key = _camera_key(camera)
    rays = _lru_get(_cameras, key)
    if rays is not None:
        return rays
    W, H = camera.width, camera.height
    bx = np.arange(W, dtype=np.float64)
    by = np.arange(H, dtype=np.float64)
    border_px = np.concatenate(
        [
            np.stack([bx, np.zeros(W)], 1),
            np.stack([bx, np.full(W, H - 1.0)], 1),
            np.stack([np.zeros(H), by], 1),
            np.stack([np.full(H, W - 1.0), by], 1),
        ]
    )
    if np.all(camera.dist == 0):
        Kinv = np.linalg.inv(camera.K)
        border = border_px @ Kinv[:2, :2].T + Kinv[:2, 2]
        rays = _Rays(None, border)
    else:
        u, v = np.meshgrid(bx, by)
        grid = np.stack([u.ravel(), v.ravel()], 1)
        xy = _undistort(camera, grid).astype(np.float32).reshape(-1, 1, 2)
        rays = _Rays(xy, _undistort(camera, border_px))
    _lru_put(_cameras, key, rays, _CACHE_CAMERAS)
    return rays


_subsample_cache: OrderedDict[Any, list] = OrderedDict()


def _subsamples(camera: CameraModel, rays: _Rays, n: int) -> list:
    """[(dx, dy, xy)]: the n x n sub-pixel offsets (px) and, for a distorted camera, their rays
    ((H*W, 1, 2) float32, first-order from the pixel-centre rays: the error is ~1e-5 px)."""
    offs = [(k + 0.5) / n - 0.5 for k in range(n)]
    if rays.xy is None:
        return [(dx, dy, None) for dy in offs for dx in offs]
    key = (_camera_key(camera), n)
    out = _lru_get(_subsample_cache, key)
    if out is not None:
        return out
    if n == 1:
        out = [(0.0, 0.0, rays.xy)]
    else:
        # (annotated without a fixed rank: numpy's stub of gradient(3-D, axis=k) says a tuple)
        xy: NDArray[np.float32] = rays.xy.reshape(camera.height, camera.width, 2)
        d_du = np.gradient(xy, axis=1)
        d_dv = np.gradient(xy, axis=0)
        out = [
            (dx, dy, (xy + np.float32(dx) * d_du + np.float32(dy) * d_dv).reshape(-1, 1, 2))
            for dy in offs
            for dx in offs
        ]
    _lru_put(_subsample_cache, key, out, 2)
    return out


def _blank(camera: CameraModel, value: float) -> NDArray[np.float32]:
    return np.full((camera.height, camera.width), value, dtype=np.float32)


def render_board(
    camera: CameraModel,
    board: BoardSpec,
    T_camera_board: NDArray[np.float64],
    *,
    blur_sigma_px: float = 0.7,
    noise_std: float = 2.0,
    rng: np.random.Generator | None = None,
    background: int = 90,
    illumination: float = 1.0,
) -> NDArray[np.uint8]:
    """Render what ``camera`` sees of the printed ``board`` at pose ``T_camera_board`` (4, 4), m.

    blur_sigma_px: optical blur (Gaussian sigma, px; 0 = none). noise_std: sensor noise (Gaussian,
    grey levels; 0 = none), drawn from ``rng`` (a fresh unseeded generator if None; pass a seeded
    one for reproducible images). background: grey level (0..255) where rays miss the board or see
    its back. illumination: scales the board's brightness (ink 0.08, paper 0.90 of full scale at 1).
    Returns a (height, width) uint8 grey image.
    """
    T = np.asarray(T_camera_board, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_camera_board must be a finite 4x4 transform, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    bg = float(background)
    gain = 255.0 * float(illumination)
    rays = _rays(camera)
    # Camera centre in the board frame: the printed face (normal -z_board, OpenCV's board frame has
    # z pointing into the board) is visible only from z < 0.
    cam_in_board = -R.T @ t
    # Homography board (x, y, 1) -> ray (x, y, 1) up to scale s > 0: H = [r1 r2 t].
    Hb = np.column_stack([R[:, 0], R[:, 1], t])
    if cam_in_board[2] >= 0 or abs(np.linalg.det(Hb)) < 1e-12 or gain <= 0:
        img: NDArray[np.float32] | NDArray[np.uint16] = _blank(camera, bg)
        scale = 1.0
        n = 1
    else:
        Hinv = np.linalg.inv(Hb)
        # Sign: Hinv @ ray = (x, y, 1) / s with s the ray's depth scale; the ray hits the plane in
        # front of the camera iff the third component is > 0. If some border ray fails, the
        # horizon crosses the image and the other side must be masked.
        third = rays.border @ Hinv[2, :2] + Hinv[2, 2]
        horizon = bool(np.any(third <= 0))
        tex = _texture(board)
        # The optics blur the scene before the sensor samples it, and each pixel integrates it
        # over its area: the whole PSF, the optical Gaussian plus the pixel box (as a Gaussian
        # of the same variance), is applied to the texture in texels at the board's scale and
        # the image point-samples it. Blurring the sampled image instead keeps the aliasing of
        # sharp edges (corners lock onto pixels by up to 0.1 px). For a sharp lens (blur
        # < 0.35 px) the Gaussian stand-in for the box is too crude: 4 x 4 sub-samples then
        # integrate the box.
        n = 1 if blur_sigma_px >= 0.35 else 4
        var_px = float(blur_sigma_px) ** 2 + _PIXEL_VAR / (n * n)
        f = _footprint(camera, Hb, Hinv, board, tex.px_per_m)  # level-0 texels per image px
        sig0 = np.sqrt(var_px) * f
        k = 0
        while k < 6 and sig0 / 2 ** (k + 1) >= _MIN_SIGMA_TEXELS:
            k += 1
        # Quantise the PSF sigma on level k, then take away the level's own box (1 texel).
        steps = round(_SIGMA_STEPS_PER_OCTAVE * np.log2(sig0 / 2**k))
        sig_k = 2.0 ** (steps / _SIGMA_STEPS_PER_OCTAVE)
        sig_g = float(np.sqrt(max(sig_k * sig_k - _PIXEL_VAR, 0.0)))
        level = _level(board, tex, k, sig_g if sig_g > 0.05 else None)
        s = tex.px_per_m / 2**k
        o = tex.margin_px / 2**k - 0.5
        S = np.array([[s, 0.0, o], [0.0, s, o], [0.0, 0.0, 1.0]])
        M = S @ Hinv  # normalised ray -> level-k texture pixel-centre coordinates
        # Border value (texture units) chosen so that, after the gain, missed rays show the
        # background exactly. Interpolation is linear in it, so if it does not fit in uint16
        # (very dim board) two samplings, with borders 0 and 1, give the uncovered fraction.
        border = bg / gain * _TEX_SCALE
        acc: NDArray[np.float32] | NDArray[np.uint16] | None = None
        for dx, dy, xy in _subsamples(camera, rays, n):
            if border <= 65535.0:
                sub = _sample(camera, level, M, xy, dx, dy, border)
            else:
                covered = _sample(camera, level, M, xy, dx, dy, 0.0)
                missed = _sample(camera, np.zeros_like(level), M, xy, dx, dy, 1.0)
                sub = covered + np.float32(border) * missed.astype(np.float32)
            # (n = 1, the usual case, keeps the uint16 sample: no extra pass over the image)
            acc = sub if acc is None else acc.astype(np.float32, copy=False) + sub
        assert acc is not None  # _subsamples yields n * n >= 1 offsets
        img = acc
        if horizon:
            img[_behind_mask(camera, rays, Hinv)] = border * (n * n)
        scale = gain / _TEX_SCALE / (n * n)
    if noise_std > 0:
        rng = np.random.default_rng() if rng is None else rng
        noise: NDArray[np.float32] | NDArray[np.uint16] = np.empty(img.shape, np.float32)
        # cv2.randn is ~5x faster than numpy for 2 Mpx; seeding it from rng keeps determinism.
        cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
        cv2.randn(noise, np.zeros(1), np.full(1, float(noise_std)))  # (mean, std as 1-vectors)
    else:
        noise = img
    # One pass: scale * img + noise, rounded and saturated to uint8.
    out = cv2.addWeighted(img, scale, noise, 1.0 if noise_std > 0 else 0.0, 0.0, dtype=cv2.CV_8U)
    return np.asarray(out, dtype=np.uint8)


def _sample(camera: CameraModel, level, M, xy, dx: float, dy: float, border: float) -> NDArray:
    """Point-sample ``level`` at every pixel (offset by (dx, dy) px); M maps normalised rays to
    level texels. A distortion-free camera is one projective warp; otherwise rays are remapped."""
    if xy is None:
        shift = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])
        return cv2.warpPerspective(
            level,
            M @ np.linalg.inv(camera.K) @ shift,
            (camera.width, camera.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border,
        )
    maps = cv2.perspectiveTransform(xy, M).reshape(camera.height, camera.width, 2)
    return cv2.remap(level, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _footprint(camera: CameraModel, Hb, Hinv, board: BoardSpec, px_per_m: float) -> float:
    """Level-0 texture px per image px near the board's centre (geometric mean of the two axes)."""
    w, h = board.size_m
    c = Hb @ np.array([w / 2, h / 2, 1.0])
    # Ray of the board centre; if it is off-image, clamp to the image (the visible part matters).
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    # (a board centre behind the camera, in a grazing view: take the optical axis instead)
    x, y = (c[0] / c[2], c[1] / c[2]) if c[2] > 1e-9 else (0.0, 0.0)
    xmax, ymax = (camera.width - 1 - cx) / fx, (camera.height - 1 - cy) / fy
    x = float(np.clip(x, -cx / fx, xmax))
    y = float(np.clip(y, -cy / fy, ymax))
    a = Hinv @ np.array([x, y, 1.0])
    # d(board)/d(ray) of (a0/a2, a1/a2), times d(ray)/d(px) = diag(1/fx, 1/fy).
    J = (Hinv[:2, :2] * a[2] - np.outer(a[:2], Hinv[2, :2])) / a[2] ** 2
    J = J @ np.diag([1.0 / fx, 1.0 / fy])
    return float(np.sqrt(abs(np.linalg.det(J)))) * px_per_m


def _behind_mask(camera: CameraModel, rays: _Rays, Hinv) -> NDArray[np.bool_]:
    """(H, W) True where the pixel's ray meets the board plane behind the camera (or never)."""
    if rays.xy is None:
        Kinv = np.linalg.inv(camera.K)
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        x = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
        y = Kinv[1, 1] * v + Kinv[1, 2]
    else:
        xy = rays.xy.reshape(camera.height, camera.width, 2)
        x, y = xy[..., 0], xy[..., 1]
    return (Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]) <= 0


def clear_caches() -> None:
    """Drop cached textures and camera rays (frees memory; the next render rebuilds them)."""
    _textures.clear()
    _levels.clear()
    _cameras.clear()
    _subsample_cache.clear()


def look_at_board(
    board: BoardSpec,
    aim_board_m: tuple[float, float],
    standoff_m: float,
    tilt_rad: float = 0.0,
    azimuth_rad: float = 0.0,
    roll_rad: float = 0.0,
) -> NDArray[np.float64]:
    """T_camera_board (4, 4) of a camera aimed at board point (x, y) (m, z = 0) from standoff_m.

    The optical axis makes angle tilt_rad with the board normal, leaning towards azimuth_rad
    (measured in the board plane from +x); roll_rad turns the camera about its optical axis
    (0: image x roughly along board x). For tests, benchmarks and simulated views.
    """
    del board  # the pose does not depend on the board; kept for a uniform call site
    aim = np.array([aim_board_m[0], aim_board_m[1], 0.0])
    # Direction from the aim point to the camera: the printed face looks along -z_board.
    st, ct = np.sin(tilt_rad), np.cos(tilt_rad)
    to_cam = np.array([st * np.cos(azimuth_rad), st * np.sin(azimuth_rad), -ct])
    z = -to_cam
    x0 = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x0) < 1e-9:
        x0 = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    x, y = cr * x0 + sr * y0, -sr * x0 + cr * y0
    T_board_camera = np.eye(4)
    T_board_camera[:3, :3] = np.column_stack([x, y, z])
    T_board_camera[:3, 3] = aim + standoff_m * to_cam
    R = T_board_camera[:3, :3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ T_board_camera[:3, 3]
    return T
