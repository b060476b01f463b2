"""Board description (the dataset's ``board`` block): a ChArUco board, or a plain chessboard, and
the board's own detection parameters.

A plain chessboard has no markers: it is found only as a whole (every inner corner in view), and
its orientation comes from its colours, so it needs an odd number of squares along one side and an
even number along the other (then a half-turn does not map the pattern onto itself); square
(0, 0), at the board origin, is black. Its corner ids and coordinates follow the ChArUco
convention (row-major, x fastest, corner (i, j) at ((i + 1) s, (j + 1) s, 0)).

Detection parameters (``detection``): for ChArUco, overrides of OpenCV's
``cv2.aruco.DetectorParameters`` fields by name (e.g. ``adaptiveThreshWinSizeMax``,
``minMarkerPerimeterRate``); for a chessboard, the options in CHESSBOARD_OPTIONS (booleans: the
``cv2.findChessboardCorners`` flags and the search strategy, defaults CHESSBOARD_DEFAULTS).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

KINDS = ("charuco", "chessboard")
# Chessboard detection options a board file may set (booleans): cv2.findChessboardCorners flags,
# and the search strategy: half_resolution (search a half-size image; the corners are refined at
# full resolution afterwards), sb (search with cv2.findChessboardCornersSB instead: slower, more
# robust to blur and clutter; the classic search can take seconds on a large image without the
# board), sb_fallback (try findChessboardCornersSB when the classic search fails).
CHESSBOARD_FLAGS = {
    "adaptive_thresh": cv2.CALIB_CB_ADAPTIVE_THRESH,
    "normalize_image": cv2.CALIB_CB_NORMALIZE_IMAGE,
    "filter_quads": cv2.CALIB_CB_FILTER_QUADS,
    "fast_check": cv2.CALIB_CB_FAST_CHECK,
}
CHESSBOARD_DEFAULTS = {"adaptive_thresh": True, "normalize_image": True, "filter_quads": False, "fast_check": True,
                       "half_resolution": True, "sb": False, "sb_fallback": True}
CHESSBOARD_OPTIONS = tuple(CHESSBOARD_DEFAULTS)


def _charuco_parameter_names() -> frozenset[str]:
    dp = cv2.aruco.DetectorParameters()
    return frozenset(n for n in dir(dp) if not n.startswith("_") and not callable(getattr(dp, n)))


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board, or (kind "chessboard", see ``BoardSpec.chessboard``) a plain chessboard.
    squares: (columns, rows); square_m, marker_m: side lengths in m (marker_m 0 for a chessboard);
    dictionary: OpenCV predefined dictionary name such as "DICT_5X5_100" ("" for a chessboard);
    legacy: OpenCV's legacy ChArUco layout (pre-4.6 boards with an even number of rows start with a
    marker, not a square); kind: "charuco" | "chessboard"; detection: the board's detection
    parameters, (name, value) pairs (a mapping is accepted and stored sorted; see the module
    docstring)."""

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str
    legacy: bool = False
    kind: str = "charuco"
    detection: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def chessboard(cls, squares: tuple[int, int], square_m: float,
                   detection: Mapping[str, Any] | None = None) -> BoardSpec:
        """A plain chessboard of squares (columns, rows), square_m m each."""
        return cls((int(squares[0]), int(squares[1])), square_m, 0.0, "", False, "chessboard",
                   tuple((detection or {}).items()))

    def __post_init__(self) -> None:
        cols, rows = self.squares
        if self.kind not in KINDS:
            raise ValueError(f"unknown board kind {self.kind!r} (choose from {', '.join(KINDS)})")
        det = self.detection
        items = list(det.items()) if isinstance(det, Mapping) else [tuple(p) for p in det]
        object.__setattr__(self, "detection", tuple(sorted((str(k), v) for k, v in items)))
        if self.kind == "chessboard":
            self._check_chessboard(cols, rows)
        else:
            self._check_charuco(cols, rows)

    def _check_chessboard(self, cols: int, rows: int) -> None:
        if cols < 3 or rows < 3:
            raise ValueError(f"a chessboard needs at least 3x3 squares, got {cols}x{rows}")
        if (cols + rows) % 2 == 0:
            raise ValueError(f"a chessboard needs an odd number of squares along one side and an even number along "
                             f"the other, so that its orientation is unambiguous; got {cols}x{rows}")
        if not self.square_m > 0:
            raise ValueError(f"need square_m > 0, got {self.square_m}")
        if self.marker_m != 0 or self.dictionary or self.legacy:
            raise ValueError("a chessboard has no markers: marker_m 0, no dictionary, legacy false")
        for k, v in self.detection:
            if k not in CHESSBOARD_OPTIONS:
                raise ValueError(f"unknown chessboard detection option {k!r} (choose from "
                                 f"{', '.join(CHESSBOARD_OPTIONS)})")
            if not isinstance(v, bool):
                raise ValueError(f"chessboard detection option {k}: expected true or false, got {v!r}")

    def _check_charuco(self, cols: int, rows: int) -> None:
        if cols < 2 or rows < 2:
            raise ValueError(f"a ChArUco board needs at least 2x2 squares, got {cols}x{rows}")
        if not (0 < self.marker_m < self.square_m):
            raise ValueError(f"need 0 < marker_m < square_m, got {self.marker_m} and {self.square_m}")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")
        names = _charuco_parameter_names()
        for k, v in self.detection:
            if k not in names:
                raise ValueError(f"unknown ChArUco detection parameter {k!r} (OpenCV DetectorParameters fields, "
                                 f"e.g. adaptiveThreshWinSizeMax, minMarkerPerimeterRate)")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"ChArUco detection parameter {k}: expected a number, got {v!r}")

    @property
    def is_chessboard(self) -> bool:
        return self.kind == "chessboard"

    def to_dict(self) -> dict[str, Any]:
        """The dataset's ``board`` block (also the board files in fixtures/boards/), plain JSON types."""
        if self.is_chessboard:
            d: dict[str, Any] = {"kind": "chessboard", "squares": [int(self.squares[0]), int(self.squares[1])],
                       "square_m": float(self.square_m)}
        else:
            d = {
                "kind": "charuco",
                "squares": [int(self.squares[0]), int(self.squares[1])],
                "square_m": float(self.square_m),
                "marker_m": float(self.marker_m),
                "dictionary": self.dictionary,
                "legacy": bool(self.legacy),
            }
        if self.detection:
            d["detection"] = dict(self.detection)
        return d

    def apply_detector_parameters(self, dp: cv2.aruco.DetectorParameters) -> cv2.aruco.DetectorParameters:
        """Set this ChArUco board's detection overrides on OpenCV DetectorParameters (returned)."""
        for k, v in self.detection:
            cur = getattr(dp, k)
            setattr(dp, k, int(v) if isinstance(cur, (int, bool)) and not isinstance(cur, float) else float(v))
        return dp

    def chessboard_options(self) -> dict[str, bool]:
        """The chessboard detection options: the station's defaults with this board's values."""
        return {**CHESSBOARD_DEFAULTS, **dict(self.detection)}

    def chessboard_flags(self) -> int:
        """cv2.findChessboardCorners flags from ``chessboard_options``."""
        opts = self.chessboard_options()
        flags = 0
        for k, flag in CHESSBOARD_FLAGS.items():
            if opts[k]:
                flags |= flag
        return flags

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """A fresh OpenCV CharucoBoard (its object frame is the station's ``board`` frame)."""
        if self.is_chessboard:
            raise ValueError("a plain chessboard has no OpenCV CharucoBoard")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)
        b.setLegacyPattern(self.legacy)
        return b

    def corners_board(self) -> NDArray[np.float64]:
        """(N, 3) inner chessboard corners in the board frame, m, indexed by ChArUco corner id."""
        if self.is_chessboard:
            cols, rows = self.squares
            j, i = np.mgrid[1:rows, 1:cols]
            return np.column_stack([i.ravel() * self.square_m, j.ravel() * self.square_m,
                                    np.zeros(i.size)]).astype(np.float64)
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def size_m(self) -> tuple[float, float]:
        """Board extent (width along x, height along y) in m."""
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m
