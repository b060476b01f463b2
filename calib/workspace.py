"""The workspace box and the joint-space paths checked against it: one definition for the planner
(calib.planning) and the station's safety guard (station.safety), so that both agree on which
moves are safe.

A synchronised joint move (UR ``movej``, the simulator's trapezoid) follows the joint-space
straight line q(s) = q_from + s (q_to - q_from), s in [0, 1]. It is checked at the points
``path_fractions`` gives: s = k / (m - 1), k = 1 .. m - 1, with m = max(2, ceil(travel / step) + 1)
and travel the largest joint travel, so no joint moves more than step between two checked points.
The start (s = 0) is where the arm already is and is not checked again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

# The guard's path sampling step: the largest joint travel between two checked points, rad.
PATH_STEP_RAD = math.radians(2.0)


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the base frame the flange and camera must stay in. min_m, max_m: (3,) m."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def contains(self, p: ArrayLike) -> bool:
        """True when the (3,) point p (m, base frame) is inside the box (boundary included)."""
        q = np.asarray(p, dtype=np.float64).reshape(3)
        return bool(np.all(q >= np.asarray(self.min_m)) and np.all(q <= np.asarray(self.max_m)))

    def outside_by(self, p: ArrayLike) -> float:
        """How far (m) the (3,) point p lies outside the box; 0 inside."""
        q = np.asarray(p, dtype=np.float64).reshape(3)
        d = np.maximum(np.asarray(self.min_m) - q, 0.0) + np.maximum(q - np.asarray(self.max_m), 0.0)
        return float(np.linalg.norm(d))

    def shrunk(self, margin_m: float) -> WorkspaceBox:
        """The box with every face moved inwards by margin_m (m)."""
        lo = tuple(float(v) + margin_m for v in self.min_m)
        hi = tuple(float(v) - margin_m for v in self.max_m)
        return WorkspaceBox(lo, hi)  # type: ignore[arg-type]  # three floats each

    def to_dict(self) -> dict[str, Any]:
        return {"min_m": [float(v) for v in self.min_m], "max_m": [float(v) for v in self.max_m]}

    @classmethod
    def from_dict(cls, d: Any) -> WorkspaceBox:
        lo = tuple(float(v) for v in d["min_m"])
        hi = tuple(float(v) for v in d["max_m"])
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"a workspace box needs three min_m and three max_m values, got {d!r}")
        return cls(lo, hi)


def path_fractions(q_from: ArrayLike, q_to: ArrayLike, step_rad: float = PATH_STEP_RAD) -> F64:
    """(m - 1,) path parameters s in (0, 1] at which the move q_from -> q_to ((n,) rad each) is
    checked (module docstring); the last is 1.0 (the target)."""
    a = np.asarray(q_from, dtype=np.float64).reshape(-1)
    b = np.asarray(q_to, dtype=np.float64).reshape(-1)
    travel = float(np.max(np.abs(b - a))) if a.size else 0.0
    m = max(2, int(math.ceil(travel / step_rad)) + 1)
    return np.linspace(0.0, 1.0, m)[1:]
