"""Pinhole camera with OpenCV distortion: the intrinsics the observations and renderer share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

VALID_DIST_LENGTHS = (4, 5, 8, 12, 14)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics of a calibrated camera (calibrated upstream, as in the seed).

    width, height: image size in px. K: (3, 3) camera matrix in px. dist: OpenCV distortion
    coefficients, 4, 5, 8, 12 or 14 of them (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]).
    """

    width: int
    height: int
    K: NDArray[np.float64]
    dist: NDArray[np.float64]

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if dist.size not in VALID_DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise ValueError(f"dist must have 4, 5, 8, 12 or 14 finite coefficients, got {dist.size}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @classmethod
    def ideal(cls, width: int = 1920, height: int = 1080, hfov_deg: float = 60.0) -> CameraModel:
        """A distortion-free camera with the given horizontal field of view (for tests and sims)."""
        f = width / 2.0 / np.tan(np.deg2rad(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, K, np.zeros(5))
