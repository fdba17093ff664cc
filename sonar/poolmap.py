"""The known map: a pool polygon with optional obstacle segments, in the map frame.

Frames: the map frame is NED-aligned (x, y horizontal, z down); a yaw is clockwise from +x seen from
above, so body → map is ``p_map = t + R(ψ) p_body`` with ``R`` the ordinary 2-D rotation.

Lines are kept in Hesse normal form relative to an origin ``o``: the points ``p`` with
``n(α)·(p − o) = d``, ``n(α) = (cos α, sin α)``, ``d ≥ 0``. A map wall seen from a pose
``(t, ψ)`` has body parameters::

    d_b = n(α_m)·(o_m − t) + d_m   (then flipped to d_b ≥ 0, α_b += π if it was negative)
    α_b = α_m − ψ
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sonar.geometry import rotation, wrap_angle


@dataclass(frozen=True)
class Line:
    """A line in Hesse normal form: ``n(normal_rad)·p = distance_m`` with ``distance_m ≥ 0``."""

    normal_rad: float
    distance_m: float

    @staticmethod
    def through(p0: ArrayLike, p1: ArrayLike, origin: ArrayLike = (0.0, 0.0)) -> Line:
        """The line through ``p0`` and ``p1``, relative to ``origin``."""
        a, b, o = (np.asarray(v, dtype=np.float64) for v in (p0, p1, origin))
        u = b - a
        n = np.array([-u[1], u[0]]) / math.hypot(u[0], u[1])
        d = float(n @ (a - o))
        if d < 0:
            n, d = -n, -d
        return Line(math.atan2(n[1], n[0]), d)

    @property
    def normal(self) -> NDArray[np.float64]:
        return np.array([math.cos(self.normal_rad), math.sin(self.normal_rad)])

    def in_body(self, xy_m: ArrayLike, yaw_rad: float) -> Line:
        """This map-frame line as seen from a vehicle at ``xy_m`` with yaw ``yaw_rad``."""
        d = self.distance_m - float(self.normal @ np.asarray(xy_m, dtype=np.float64))
        a = self.normal_rad - yaw_rad
        if d < 0:
            d, a = -d, a + math.pi
        return Line(float(wrap_angle(a)), d)

    def intersect(self, other: Line) -> NDArray[np.float64] | None:
        """Intersection point, or None when the lines are parallel within 1e-9."""
        a = np.array([self.normal, other.normal])
        if abs(np.linalg.det(a)) < 1e-9:
            return None
        return np.linalg.solve(a, np.array([self.distance_m, other.distance_m]))


@dataclass(frozen=True)
class MapWall:
    """Polygon edge ``index`` from vertex ``index`` to vertex ``index + 1`` (map frame)."""

    index: int
    p0: NDArray[np.float64]
    p1: NDArray[np.float64]
    line: Line

    @property
    def length_m(self) -> float:
        return float(np.hypot(*(self.p1 - self.p0)))


@dataclass(frozen=True)
class MapCorner:
    """Polygon vertex ``index``, where wall ``index − 1`` meets wall ``index``.

    ``convex`` is true when the interior angle is below 180° (a corner the sonar sees from inside
    as the meeting of two walls facing it).
    """

    index: int
    xy_m: NDArray[np.float64]
    walls: tuple[int, int]
    convex: bool


@dataclass(frozen=True, eq=False)
class PoolMap:
    """A simple polygon (metres, map frame) with optional obstacle segments ``(M, 2, 2)``."""

    polygon_m: NDArray[np.float64]
    obstacles_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2, 2)))

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygon_m, dtype=np.float64)
        obs = np.asarray(self.obstacles_m, dtype=np.float64).reshape(-1, 2, 2)
        if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
            raise ValueError(f"pool polygon needs ≥ 3 vertices of (x, y), got shape {poly.shape}")
        if not (np.all(np.isfinite(poly)) and np.all(np.isfinite(obs))):
            raise ValueError("pool polygon and obstacles must be finite")
        if _signed_area(poly) < 0:  # keep one orientation: counter-clockwise in (x, y)
            poly = poly[::-1].copy()
        if abs(_signed_area(poly)) < 1e-6:
            raise ValueError("pool polygon has zero area")
        object.__setattr__(self, "polygon_m", poly)
        object.__setattr__(self, "obstacles_m", obs)

    @staticmethod
    def rectangle(length_m: float, width_m: float) -> PoolMap:
        """Rectangle with corners (0, 0), (length, 0), (length, width), (0, width)."""
        return PoolMap(np.array([[0, 0], [length_m, 0], [length_m, width_m], [0, width_m]], float))

    @staticmethod
    def from_points(polygon: Sequence[Sequence[float]], obstacles: ArrayLike = ()) -> PoolMap:
        return PoolMap(np.asarray(polygon, dtype=np.float64), np.asarray(obstacles, dtype=float))

    @cached_property
    def walls(self) -> tuple[MapWall, ...]:
        p = self.polygon_m
        n = len(p)
        return tuple(
            MapWall(i, p[i], p[(i + 1) % n], Line.through(p[i], p[(i + 1) % n])) for i in range(n)
        )

    @cached_property
    def corners(self) -> tuple[MapCorner, ...]:
        p = self.polygon_m
        n = len(p)
        out = []
        for i in range(n):
            u = p[i] - p[i - 1]
            v = p[(i + 1) % n] - p[i]
            out.append(MapCorner(i, p[i], ((i - 1) % n, i), bool(u[0] * v[1] - u[1] * v[0] > 0)))
        return tuple(out)

    @cached_property
    def segments_m(self) -> NDArray[np.float64]:
        """All reflecting segments, walls first then obstacles, shape ``(K, 2, 2)``."""
        p = self.polygon_m
        walls = np.stack([p, np.roll(p, -1, axis=0)], axis=1)
        return np.concatenate([walls, self.obstacles_m], axis=0)

    def contains(self, xy_m: ArrayLike) -> NDArray[np.bool_]:
        """Whether points ``(..., 2)`` lie inside the polygon (even-odd rule)."""
        q = np.asarray(xy_m, dtype=np.float64)
        x, y = q[..., 0, None], q[..., 1, None]
        a, b, dx, dy = self._edges
        crosses = (a[:, 1] > y) != (b[:, 1] > y)
        xi = a[:, 0] + (y - a[:, 1]) * dx / dy
        return np.asarray(np.count_nonzero(crosses & (x < xi), axis=-1) % 2 == 1)

    @cached_property
    def _edges(self) -> tuple[NDArray[np.float64], ...]:
        """The polygon's edges ``a → b`` (the walls of :attr:`segments_m`) and their ``dx``,
        ``dy`` (1 for a level edge, which never crosses), made once: the pipeline asks
        :meth:`contains` every 0.5 s."""
        walls = self.segments_m[: len(self.polygon_m)]
        a, b = walls[:, 0], walls[:, 1]
        dy = b[:, 1] - a[:, 1]
        return a, b, b[:, 0] - a[:, 0], np.where(dy == 0.0, 1.0, dy)

    def raycast(
        self, origin_m: ArrayLike, bearing_rad: ArrayLike, max_range_m: float = np.inf
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """First hit of rays from ``origin_m`` (map frame) along map bearings ``bearing_rad``.

        ``origin_m`` is one origin ``(2,)`` for every ray or one per ray ``(R, 2)``. Returns
        ``(range_m, segment, cos_incidence)`` per ray: range (``inf`` if nothing within
        ``max_range_m``), index into :attr:`segments_m` (−1 when no hit) and ``|cos|`` of the angle
        between the ray and the segment normal.
        """
        o = np.asarray(origin_m, dtype=np.float64)
        b = np.atleast_1d(np.asarray(bearing_rad, dtype=np.float64))
        if o.shape != (2,) and o.shape != (len(b), 2):
            raise ValueError(f"origin_m must have shape (2,) or ({len(b)}, 2), got {o.shape}")
        d = np.stack([np.cos(b), np.sin(b)], axis=-1)  # (R, 2)
        s0 = self.segments_m[:, 0]
        e = self.segments_m[:, 1] - s0  # (K, 2)
        w = s0[None] - o.reshape(-1, 1, 2)  # (1 or R, K, 2)
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (R, K)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
            u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
        ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1) & (t <= max_range_m)
        t = np.where(ok, t, np.inf)
        seg = np.argmin(t, axis=1)
        rng = t[np.arange(len(b)), seg]
        seg = np.where(np.isfinite(rng), seg, -1)
        el = np.linalg.norm(e, axis=1)
        cos_inc = np.abs(den[np.arange(len(b)), np.maximum(seg, 0)]) / el[np.maximum(seg, 0)]
        return rng, seg.astype(np.int64), np.where(seg >= 0, cos_inc, 0.0)

    @cached_property
    def symmetries(self) -> tuple[tuple[float, NDArray[np.float64]], ...]:
        """Rigid motions ``(rotation_rad, translation)`` that map the polygon onto itself.

        Always includes the identity ``(0, 0)``; a rectangle adds the 180° turn about its centre.
        A pose ``(t, ψ)`` and ``(R t + c, ψ + θ)`` then see the same walls.
        """
        p = self.polygon_m
        n = len(p)
        out: list[tuple[float, NDArray[np.float64]]] = []
        for k in range(n):
            q = np.roll(p, -k, axis=0)
            u0, v0 = p[1] - p[0], q[1] - q[0]
            theta = math.atan2(v0[1], v0[0]) - math.atan2(u0[1], u0[0])
            r = rotation(theta)
            c = q[0] - r @ p[0]
            if np.allclose(p @ r.T + c, q, atol=1e-6):
                out.append((float(wrap_angle(theta)), c))
        return tuple(out)


def _signed_area(p: NDArray[np.float64]) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
