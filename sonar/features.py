"""What an extractor gives the filter: walls, corners and a single-shot pose fix.

Walls and corners are in the **body frame** (FRD, x forward, y right, origin at the vehicle
reference point, the sonar mount offset already applied). A wall is the line
``n(normal_rad)·p = distance_m`` (``distance_m ≥ 0``) with the 2×2 covariance of
``(distance_m, normal_rad)``; a corner is a point with its 2×2 covariance.

Both extractors (``sonar.paper`` and ``sonar.lines``) return an ``Extraction``, so that the fusion
layer and the benchmarks treat them alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class WallFeature:
    """A wall line seen in one scan (body frame).

    ``cov`` is the covariance of ``(distance_m, normal_rad)``; ``endpoints_m`` the extreme inlier
    points ``(2, 2)``; ``t_ns`` the mean time of its pings.
    """

    distance_m: float
    normal_rad: float
    cov: NDArray[np.float64]
    endpoints_m: NDArray[np.float64]
    n_points: int
    t_ns: int = 0


@dataclass(frozen=True, eq=False)
class CornerFeature:
    """A corner (body frame, m) with its 2×2 covariance; ``walls`` indexes ``Extraction.walls``
    (empty for the paper's pipeline, whose corners come from point sets)."""

    xy_m: NDArray[np.float64]
    cov: NDArray[np.float64]
    walls: tuple[int, ...] = ()
    t_ns: int = 0


@dataclass(frozen=True, eq=False)
class PoseHypothesis:
    """A vehicle pose in the map frame: ``(x_m, y_m, yaw_rad)`` with its 3×3 covariance."""

    x_m: float
    y_m: float
    yaw_rad: float
    cov: NDArray[np.float64]
    cost: float = 0.0
    matched_walls: tuple[int, ...] = ()
    matched_corners: tuple[int, ...] = ()

    @property
    def xy_m(self) -> NDArray[np.float64]:
        return np.array([self.x_m, self.y_m])


@dataclass(frozen=True, eq=False)
class PoseFix:
    """Single-shot fix: the best hypothesis, or none with the reason.

    ``alternatives`` holds the symmetric solutions that fit the walls equally well (a rectangle's
    180°-rotated pose): they are reported, never silently discarded; ``ambiguous`` is true when
    the scan alone cannot tell them apart and the choice rests on the heading prior.
    """

    best: PoseHypothesis | None
    reason: str = ""
    alternatives: tuple[PoseHypothesis, ...] = ()
    ambiguous: bool = False

    @property
    def ok(self) -> bool:
        return self.best is not None


@dataclass(frozen=True, eq=False)
class Extraction:
    """Features of one scan; ``points_m`` are the echo points used (body frame, ``(N, 2)``)."""

    walls: tuple[WallFeature, ...] = ()
    corners: tuple[CornerFeature, ...] = ()
    points_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    fix: PoseFix | None = None
    reason: str = ""
