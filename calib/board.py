"""ChArUco board description (the dataset's ``board`` block) and its OpenCV object."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board. squares: (columns, rows); square_m, marker_m: side lengths in m;
    dictionary: OpenCV predefined dictionary name such as "DICT_5X5_100"; legacy: OpenCV's legacy
    layout (pre-4.6 boards with an even number of rows start with a marker, not a square)."""

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str
    legacy: bool = False

    def __post_init__(self) -> None:
        cols, rows = self.squares
        if cols < 2 or rows < 2:
            raise ValueError(f"a ChArUco board needs at least 2x2 squares, got {cols}x{rows}")
        if not (0 < self.marker_m < self.square_m):
            raise ValueError(f"need 0 < marker_m < square_m, got {self.marker_m} and {self.square_m}")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")

    def to_dict(self) -> dict[str, Any]:
        """The dataset's ``board`` block (also the board files in fixtures/boards/), plain JSON types."""
        return {
            "kind": "charuco",
            "squares": [int(self.squares[0]), int(self.squares[1])],
            "square_m": float(self.square_m),
            "marker_m": float(self.marker_m),
            "dictionary": self.dictionary,
            "legacy": bool(self.legacy),
        }

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        """A fresh OpenCV CharucoBoard (its object frame is the station's ``board`` frame)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)
        b.setLegacyPattern(self.legacy)
        return b

    def corners_board(self) -> NDArray[np.float64]:
        """(N, 3) inner chessboard corners in the board frame, m, indexed by ChArUco corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def size_m(self) -> tuple[float, float]:
        """Board extent (width along x, height along y) in m."""
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m
