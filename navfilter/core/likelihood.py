"""Likelihood field of the pool map for per-beam echo points (AMCL's ``likelihood_field`` model).

Model
-----
An echo point ``p_b`` (body frame FRD, m) seen from a pose ``(t, ψ)`` lies at
``p = t + R(ψ) p_b`` in the map frame (:func:`sonar.geometry.rotation`). Its likelihood is the
mixture of a hit on the nearest reflecting segment and a uniform return over the range::

    p(p_b | t, ψ) = z_hit · N(d(p); 0, σ_hit) + z_wide · N(d(p); 0, σ_wide) + z_rand / max_range_m
    N(d; 0, σ)    = exp(−d² / 2σ²) / (√(2π) σ)

with ``d(p)`` the distance from ``p`` to the nearest wall or obstacle segment of the map (all are
densities over one metre of range, so the mixture is a proper density in ``d``). The *wide* hit
term (``z_wide``, default 0: AMCL's model) is for a cloud that has drifted metres off between
sightings of a wall: with the hit term alone every echo of that wall then sits on the flat
``z_rand`` floor for every particle, the update carries no information and the cloud never comes
back; the wide term still says which way the wall is. Points are
treated as independent and their log-likelihoods summed; because neighbouring beams of a scanning
sonar share the same wall and attitude errors, the sum is *tempered* by ``1 / tempering_k``
(``k`` neighbouring echoes count as one independent observation; ``k = 1`` is the plain product).
A point outside the grid (farther than ``max(margin_m, 6 σ_hit, 3 σ_wide)`` outside the pool's
bounding box, where the hit terms have (nearly) vanished) gets the ``z_rand`` floor
``log(z_rand / max_range_m)``.

Grid
----
The field precomputes, on the nodes ``(x0 + i h, y0 + j h)`` of a grid over the pool's bounding box
plus ``margin_m`` (``h = resolution_m``), the *exact* distance to the map's segments (vectorised
point–segment distance, no rasterisation). Two arrays are kept:

* ``signed_distance_m``: the distance to the polygon boundary, positive inside the pool and negative
  outside, plus ``obstacle_distance_m`` (unsigned, ``inf`` with no obstacles). The signed distance
  is smooth across the walls, where echo points concentrate, so bilinear interpolation of it is
  exact on axis-aligned walls and second-order accurate elsewhere; its only kinks lie on the medial
  axis, far from the walls. :meth:`distance_m` returns ``min(|sd|, d_obs)`` interpolated.
* ``log_density``: the mixture's log-density at every node, which :meth:`log_likelihood`
  interpolates bilinearly (or takes from the nearest node). Interpolating the log-density rather
  than the distance saves an ``exp`` and a ``log`` per point × particle; its error is at most
  ``≈ h² / 8σ²`` nats at a wall (``0.03`` nats for ``h = 5 cm``, ``σ = 10 cm``), equivalent to
  widening ``σ`` by a fraction of ``h``.

A rasterised map with ``scipy.ndimage.distance_transform_edt`` was measured as the alternative
(``bench/pf_speed.py`` prints both). At 5 cm it builds in 2–3 ms but is only accurate to about
half a cell (walls snapped to nodes): 99th percentile error within 0.3 m of the walls 25 mm, max
28–33 mm. The exact node distances (per segment, on the grid's rows and columns) and the field
take 60 ms to build at 5 cm for the 25 × 7 m pool and 0.6 s at the tracking field's 1.5 cm
(once, at start-up; measured while the machine also ran a benchmark) and, interpolated, are
within 0.1 mm (rectangle) and 1.1 mm (L-shaped pool) at the 99th percentile near the walls,
11–21 mm at worst (at vertices, where the distance is a cone that bilinear interpolation rounds
off).

Cost
----
``log_likelihood`` is ``O(N M)`` in the ``N`` particles and ``M`` points, all vectorised: the
points are subsampled evenly (in their given order, i.e. over bearing) to at most ``max_points``
(documented cap, ``None`` for no cap), then transformed, looked up and summed in chunks of
particles that bound memory and keep BLAS single-threaded. Measured (``bench/pf_speed.py``,
shared 2-core machine): 200 points × 2 000 / 5 000 / 10 000 particles in ≈ 2.7 / 6.4 / 13 ms
bilinear, ≈ 2 / 5 / 12 ms nearest.

Non-finite points are dropped (and counted in :attr:`LikelihoodField.rejected_points`); a particle
row that is not finite gets ``−inf`` (it explains nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navfilter.core.kernels import bilinear_at, field_log_density_sum
from sonar.poolmap import PoolMap

Interpolation = Literal["bilinear", "nearest"]


def segment_distance_m(points_m: ArrayLike, segments_m: ArrayLike) -> NDArray[np.float64]:
    """Exact Euclidean distance from each point to each segment.

    Parameters
    ----------
    points_m
        ``(P, 2)`` points (m).
    segments_m
        ``(K, 2, 2)`` segments ``(start, end)`` (m).

    Returns
    -------
    ``(P, K)`` distances ``|p − a − τ e|`` with ``e = b − a`` and
    ``τ = clip((p − a)·e / |e|², 0, 1)`` (a zero-length segment is its start point).
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(segments_m, dtype=np.float64).reshape(-1, 2, 2)
    d = [_distance_from_start_m(p[:, 0] - a[0], p[:, 1] - a[1], b - a) for a, b in s]
    return np.stack(d, axis=1) if d else np.zeros((len(p), 0))


def _grid_segment_distance_m(xs_m: NDArray[np.float64], ys_m: NDArray[np.float64],
                             segment_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`segment_distance_m` from the nodes ``(xs[i], ys[j])`` of a grid to one segment, as
    an ``(nx, ny)`` array, on broadcast rows and columns (a 1.5 cm grid of the 25 × 7 m pool:
    1.08 s → 0.15 s against the nodes as a point list, side by side)."""
    a = segment_m[0]
    return _distance_from_start_m((xs_m - a[0])[:, None], (ys_m - a[1])[None, :],
                                  segment_m[1] - a)


def _distance_from_start_m(wx: NDArray[np.float64], wy: NDArray[np.float64],
                           e: NDArray[np.float64]) -> NDArray[np.float64]:
    """``|w − τ e|``, ``τ = clip(w·e / |e|², 0, 1)``, for offsets ``w = (wx, wy)`` (broadcastable)
    of points from a segment's start and its extent ``e`` (zero length: the start point)."""
    ee = float(e @ e)
    tau = np.clip((wx * e[0] + wy * e[1]) / ee, 0.0, 1.0) if ee > 0 else 0.0
    return np.asarray(np.hypot(wx - tau * e[0], wy - tau * e[1]))


@dataclass(frozen=True, eq=False)
class LikelihoodField:
    """Precomputed likelihood field of ``pool`` for echo points (see the module docstring).

    Parameters
    ----------
    pool
        The map; its walls and obstacles are the reflecting segments.
    resolution_m
        Grid spacing ``h`` (m). Keep it at or below ``sigma_hit_m``.
    sigma_hit_m
        Standard deviation ``σ_hit`` of an echo's distance from the wall it hit (m).
    z_hit, z_rand
        Mixture weights of the hit and uniform components (``z_hit + z_rand`` need not be 1;
        only their ratio and the resulting log-likelihood scale matter).
    z_wide, sigma_wide_m
        Weight and standard deviation (m) of the wide hit component (0: none).
    max_range_m
        Sonar range (m) over which the uniform component spreads.
    margin_m
        Grid extent beyond the pool's bounding box (m); beyond it the floor applies.
    tempering_k
        The summed log-likelihood is divided by this (``≥ 1``; 1 = independent points).
    max_points
        Cap on the points used per evaluation (evenly subsampled), ``None`` for all.
    interpolation
        ``"bilinear"`` (default) or ``"nearest"`` lookup of the log-density grid.

    Attributes
    ----------
    origin_m
        Map position of node ``(0, 0)`` (m).
    shape
        Node counts ``(nx, ny)``; arrays are indexed ``[i, j]`` with ``x = x0 + i h``.
    signed_distance_m
        Signed distance to the polygon boundary at the nodes (m, positive inside).
    obstacle_distance_m
        Distance to the nearest obstacle segment at the nodes (m, ``inf`` without obstacles).
    log_density
        Mixture log-density at the nodes (log of 1/m).
    log_floor
        Log-density of a point that explains nothing, ``log(z_rand / max_range_m)``.
    rejected_points
        Non-finite echo points dropped so far (the one mutable figure).
    """

    pool: PoolMap
    resolution_m: float = 0.05
    sigma_hit_m: float = 0.10
    z_hit: float = 0.9
    z_rand: float = 0.1
    z_wide: float = 0.0
    sigma_wide_m: float = 1.0
    max_range_m: float = 5.0
    margin_m: float = 1.0
    tempering_k: float = 1.0
    max_points: int | None = 256
    interpolation: Interpolation = "bilinear"
    origin_m: NDArray[np.float64] = field(init=False, repr=False)
    shape: tuple[int, int] = field(init=False)
    signed_distance_m: NDArray[np.float64] = field(init=False, repr=False)
    obstacle_distance_m: NDArray[np.float64] = field(init=False, repr=False)
    has_obstacles: bool = field(init=False, repr=False)
    log_floor: float = field(init=False, repr=False)
    log_density: NDArray[np.float64] = field(init=False, repr=False)
    _flat: NDArray[np.float32] = field(init=False, repr=False)
    _patches: NDArray[np.float32] = field(init=False, repr=False)
    _rejected: list[int] = field(init=False, repr=False, default_factory=lambda: [0])

    @property
    def rejected_points(self) -> int:
        """Non-finite echo points dropped so far."""
        return self._rejected[0]

    def __post_init__(self) -> None:
        checks = {
            "resolution_m": self.resolution_m,
            "sigma_hit_m": self.sigma_hit_m,
            "sigma_wide_m": self.sigma_wide_m,
            "max_range_m": self.max_range_m,
        }
        for name, v in checks.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.z_hit) and self.z_hit >= 0):
            raise ValueError(f"z_hit must be ≥ 0, got {self.z_hit!r}")
        if not (math.isfinite(self.z_wide) and self.z_wide >= 0):
            raise ValueError(f"z_wide must be ≥ 0, got {self.z_wide!r}")
        if not (math.isfinite(self.z_rand) and self.z_rand > 0):
            raise ValueError(f"z_rand must be > 0 (it is the floor), got {self.z_rand!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f"margin_m must be ≥ 0, got {self.margin_m!r}")
        if not (math.isfinite(self.tempering_k) and self.tempering_k >= 1):
            raise ValueError(f"tempering_k must be ≥ 1, got {self.tempering_k!r}")
        if self.max_points is not None and self.max_points < 1:
            raise ValueError(f"max_points must be ≥ 1 or None, got {self.max_points!r}")
        if self.interpolation not in ("bilinear", "nearest"):
            raise ValueError(
                f"interpolation must be 'bilinear' or 'nearest', got {self.interpolation!r}"
            )

        h = self.resolution_m
        segs = self.pool.segments_m
        # The outer rings hold the floor, so the grid must reach where the hit terms have vanished
        # (the wide one to 3 σ, 1 % of its peak).
        wide = 3.0 * self.sigma_wide_m if self.z_wide > 0 else 0.0
        margin = max(self.margin_m, 6.0 * self.sigma_hit_m, wide) + 2.0 * h
        lo = segs.reshape(-1, 2).min(axis=0) - margin
        hi = segs.reshape(-1, 2).max(axis=0) + margin
        shape = np.ceil((hi - lo) / h).astype(int) + 1
        if int(shape[0]) * int(shape[1]) > 50_000_000:
            raise ValueError(
                f"likelihood grid of {shape} nodes is too large; raise resolution_m={h}"
            )
        nx, ny = int(shape[0]), int(shape[1])
        xs = lo[0] + h * np.arange(nx)
        ys = lo[1] + h * np.arange(ny)
        nodes = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        n_walls = len(self.pool.polygon_m)
        wall_grid = np.full((nx, ny), np.inf)
        obs_grid = np.full((nx, ny), np.inf)
        for k, seg in enumerate(segs):
            nearest = wall_grid if k < n_walls else obs_grid
            np.minimum(nearest, _grid_segment_distance_m(xs, ys, seg), out=nearest)
        wall_d, obs_d = wall_grid.ravel(), obs_grid.ravel()
        inside = self.pool.contains(nodes)
        log_floor = math.log(self.z_rand / self.max_range_m)
        log_density = self._mixture_log_density(np.minimum(wall_d, obs_d)).reshape(nx, ny)
        # Two outer rings at exactly the floor: clipped off-grid coordinates read the floor.
        g = log_density.astype(np.float32)
        g[:2, :] = g[-2:, :] = g[:, :2] = g[:, -2:] = log_floor
        a = g[:-1, :-1]
        cross = g[1:, 1:] - g[1:, :-1] - g[:-1, 1:] + a
        patches = np.stack([a, g[:-1, 1:] - a, g[1:, :-1] - a, cross], -1).reshape(-1, 4)
        values = {
            "origin_m": lo,
            "shape": (nx, ny),
            "signed_distance_m": np.where(inside, wall_d, -wall_d).reshape(nx, ny),
            "obstacle_distance_m": obs_d.reshape(nx, ny),
            "has_obstacles": len(segs) > n_walls,
            "log_floor": log_floor,
            "log_density": log_density,
            "_flat": np.ascontiguousarray(g.ravel()),
            "_patches": np.ascontiguousarray(patches),
        }
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ per-point queries
    def _mixture_log_density(self, d_m: NDArray[np.float64]) -> NDArray[np.float64]:
        dens = np.full(np.shape(d_m), self.z_rand / self.max_range_m)
        for z, s in ((self.z_hit, self.sigma_hit_m), (self.z_wide, self.sigma_wide_m)):
            if z > 0:
                dens = dens + z * np.exp(-0.5 * (d_m / s) ** 2) / (math.sqrt(2.0 * math.pi) * s)
        return np.asarray(np.log(dens))

    def exact_log_density(self, points_map_m: ArrayLike) -> NDArray[np.float64]:
        """The mixture log-density at map points from the exact segment distance (no grid)."""
        p = np.asarray(points_map_m, dtype=np.float64).reshape(-1, 2)
        d = segment_distance_m(p, self.pool.segments_m).min(axis=1)
        return self._mixture_log_density(d)

    def distance_m(self, points_map_m: ArrayLike) -> NDArray[np.float64]:
        """Distance (m) from map points ``(..., 2)`` to the nearest segment, interpolated bilinearly
        from the grid; ``nan`` outside the grid and for non-finite points."""
        p = np.asarray(points_map_m, dtype=np.float64)
        flat = p.reshape(-1, 2)
        sd, ok = self._bilinear(self.signed_distance_m, flat)
        d = np.abs(sd)
        if self.has_obstacles:
            od, _ = self._bilinear(self.obstacle_distance_m, flat)
            d = np.minimum(d, od)
        return np.where(ok, d, np.nan).reshape(p.shape[:-1])

    def log_density_at(self, points_map_m: ArrayLike) -> NDArray[np.float64]:
        """Grid log-density at map points ``(..., 2)`` (the floor outside the grid)."""
        q = np.asarray(points_map_m, dtype=np.float64)
        p = q.reshape(-1, 2)
        v = bilinear_at(self.log_density, float(self.origin_m[0]), float(self.origin_m[1]),
                        self.resolution_m, self.log_floor, np.ascontiguousarray(p[:, 0]),
                        np.ascontiguousarray(p[:, 1]))
        return v.reshape(q.shape[:-1])

    def _bilinear(
        self, grid: NDArray[np.float64], p: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        h = self.resolution_m
        nx, ny = self.shape
        with np.errstate(invalid="ignore"):
            gx = (p[:, 0] - self.origin_m[0]) / h
            gy = (p[:, 1] - self.origin_m[1]) / h
            ok = (gx >= 0) & (gx <= nx - 1) & (gy >= 0) & (gy <= ny - 1)
        gx = np.where(ok, gx, 0.0)
        gy = np.where(ok, gy, 0.0)
        i = np.minimum(gx.astype(np.intp), nx - 2)
        j = np.minimum(gy.astype(np.intp), ny - 2)
        fx, fy = gx - i, gy - j
        v = (1 - fx) * ((1 - fy) * grid[i, j] + fy * grid[i, j + 1]) + fx * (
            (1 - fy) * grid[i + 1, j] + fy * grid[i + 1, j + 1]
        )
        return np.asarray(v), np.asarray(ok)

    # ------------------------------------------------------------------ the PF's entry point
    def select_points(self, points_body_m: ArrayLike) -> NDArray[np.float64]:
        """The finite points that :meth:`log_likelihood` uses: non-finite rows dropped (counted),
        then at most ``max_points`` evenly spaced ones kept, ``(M', 2)``."""
        q = np.asarray(points_body_m, dtype=np.float64)
        if q.size == 0:
            return np.zeros((0, 2))
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"points_body_m must have shape (M, 2), got {q.shape}")
        good = np.all(np.isfinite(q), axis=1)
        self._rejected[0] += int(np.count_nonzero(~good))
        q = q[good]
        if self.max_points is not None and len(q) > self.max_points:
            # Even spacing keeps the angular coverage of a sector (points come in bearing order).
            q = q[np.linspace(0, len(q) - 1, self.max_points).round().astype(np.intp)]
        return q

    def log_likelihood(
        self, points_body_m: ArrayLike, particles_xyyaw: ArrayLike
    ) -> NDArray[np.float64]:
        """Tempered log-likelihood of the echo points for every particle pose.

        Parameters
        ----------
        points_body_m
            ``(M, 2)`` echo points in the body frame (m); non-finite rows are dropped (counted).
        particles_xyyaw
            ``(N, 3)`` or ``(N, ≥3)`` poses ``(x_m, y_m, yaw_rad)`` in the map frame (extra
            columns ignored).

        Returns
        -------
        ``(N,)``: ``(1/k) Σ_m log p(p_b,m | particle)``; zeros when no point is usable; ``−inf``
        for a non-finite particle.

        Notes
        -----
        One compiled pass (:func:`navfilter.core.kernels.field_log_density_sum`): each point in
        grid coordinates ``(R(ψ) p + t − origin) / h``, clipped to the grid, whose two outer
        rings of nodes hold exactly the floor, so a point off the grid reads the floor without
        a mask; each cell's bilinear patch ``v = a + b f_y + c f_x + d f_x f_y`` is stored as
        four float32.
        """
        pts = self.select_points(points_body_m)
        x = np.asarray(particles_xyyaw, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] < 3:
            raise ValueError(f"particles must have shape (N, ≥3), got {x.shape}")
        if len(pts) == 0 or len(x) == 0:
            return np.zeros(len(x))
        nx, ny = self.shape
        out = field_log_density_sum(np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(pts),
                                    self._patches, self._flat, float(self.origin_m[0]),
                                    float(self.origin_m[1]), 1.0 / self.resolution_m, nx, ny,
                                    self.interpolation == "nearest")
        return out / self.tempering_k
