"""Single-shot pose fix: match body-frame walls and corners to the pool map, solve (x, y, yaw).

Measurement model
-----------------
A polygon edge from ``p0`` to ``p1`` (the polygon is counter-clockwise in (x, y), interior to the
left) is seen from inside through its *outward* line ``n_out·p = e`` with
``n_out = (e_y, −e_x)/|e|`` for ``e = p1 − p0``, ``φ = atan2(n_out)`` and ``e = n_out·p0``. From a
pose ``x = (t, ψ)`` (map frame; body → map ``p_map = t + R(ψ) p_body``) it appears in the body
frame as the wall

    d̂ = e − n_out·t  (> 0 when the vehicle is on the interior side),    α̂ = φ − ψ

so that ``∂d̂/∂t = −n_outᵀ`` and ``∂α̂/∂ψ = −1``. An obstacle segment is seen from either side, so
it enters as two such lines, one per face. A convex map corner ``m`` appears at
``ĉ = R(ψ)ᵀ (m − t)`` with ``∂ĉ/∂t = −R(ψ)ᵀ`` and ``∂ĉ/∂ψ = (dR(ψ)ᵀ/dψ)(m − t)``.

Solution
--------
1. Hypotheses. Every pair of body walls at least ``min_pair_angle_rad`` from parallel, matched to
   every ordered pair of map lines with the same relative angle (within ``pair_angle_tol_rad``),
   fixes the pose in closed form: ``ψ = φ_m − α_i`` and ``t`` from the two linear equations
   ``n_m·t = e_m − d_i``. Every pair of body corners matched to a pair of convex map corners at the
   same distance gives the rigid motion of the two point pairs. Poses outside the pool are dropped.
2. For each hypothesis: associate every body wall to the map line it predicts best inside the gates
   (distance, angle, overlap of the observed extent with the map segment), then weighted
   Gauss–Newton on ``(x, y, ψ)`` with residuals ``(d − d̂, wrap(α − α̂))`` weighted by the inverse
   wall covariance, re-associating until the matches settle. Corners that the extractor derived
   from two walls carry no information beyond those walls and only label the match (they must sit
   at the map corner of the walls they were matched to); corners without walls (the paper's
   pipeline) enter as point residuals. The fix covariance is the inverse Gauss–Newton information
   ``(Σ Hᵀ W H)⁻¹``.
3. Checks: the vehicle must be inside the polygon; the echo points must not lie behind a map wall
   or obstacle (a wall that should have been seen in front of them, ray-cast from the pose), beyond
   ``max_free_space_violations`` of them; the matched walls must fix all three degrees of freedom
   (≥ 2 non-parallel walls or ≥ 2 corners).
4. Ranking: ``cost = χ² + unmatched_penalty × (unmatched body walls and independent corners)
   + unexplained_echo_cost × (echo points that the map does not explain at that pose)``.
   The hypotheses that fit the scan about as well as the best (``cost`` within
   ``ambiguity_chi2``), and always the images of the best under the pool's symmetries
   (:attr:`sonar.poolmap.PoolMap.symmetries`: a rectangle's 180° twin fits exactly as well), are
   reported as ``alternatives`` with ``ambiguous=True``. Only the priors choose between them: the
   yaw prior (the autopilot's compass) adds ``(wrap(ψ − ψ_prior)/σ)²`` and the position prior
   ``|t − t_prior|²/σ²`` to the ranking, never to the estimate, so the fix stays independent of
   the filter that may use it. Without priors the best is the lower-cost one and the reason says
   that it was not resolved.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sonar.features import Extraction, PoseFix, PoseHypothesis
from sonar.geometry import rotation, wrap_angle
from sonar.poolmap import PoolMap

__all__ = ["PoseFixConfig", "pose_fix"]


@dataclass(frozen=True)
class PoseFixConfig:
    """Gates and weights of the pose fix.

    Attributes
    ----------
    min_pair_angle_rad
        Two walls at least this far from parallel fix a pose.
    pair_angle_tol_rad
        Tolerance on the relative angle of two walls against the map's (plus 3σ of the walls).
    gate_distance_m, gate_angle_rad
        Association gates of a body wall against a predicted map line (plus 3σ of the wall).
    extent_margin_m, min_extent_overlap
        A wall's observed extent, mapped into the map frame, must overlap the map segment grown by
        the margin over at least this fraction of its length.
    corner_gate_m
        Association gate of a corner (m).
    corner_pair_tol_m
        Two body corners match two map corners when their distances agree within this (m).
    free_space_tol_m, max_free_space_violations
        An echo farther than the ray-cast map range by more than the tolerance lies behind a wall
        that should have been seen; more than this fraction of such echoes rejects the pose.
    unmatched_penalty
        Cost of a body wall or independent corner that matches nothing (χ² units): clutter is
        allowed, but a pose that explains more features wins.
    unexplained_echo_cost
        Cost of an echo point that the map, ray-cast from the pose, does not explain (χ² units):
        a pose that leaves a whole wall's points in open water loses to one that explains them.
    ambiguity_chi2
        Hypotheses within this cost of the best are reported as alternatives.
    duplicate_m, duplicate_rad
        Solved hypotheses closer than both are the same one.
    gn_iterations
        Most Gauss–Newton iterations per association.
    """

    min_pair_angle_rad: float = math.radians(20.0)
    pair_angle_tol_rad: float = math.radians(8.0)
    gate_distance_m: float = 0.4
    gate_angle_rad: float = math.radians(8.0)
    extent_margin_m: float = 0.5
    min_extent_overlap: float = 0.5
    corner_gate_m: float = 0.5
    corner_pair_tol_m: float = 0.5
    free_space_tol_m: float = 0.3
    max_free_space_violations: float = 0.15
    unmatched_penalty: float = 25.0
    unexplained_echo_cost: float = 1.0
    ambiguity_chi2: float = 9.0
    duplicate_m: float = 0.15
    duplicate_rad: float = math.radians(3.0)
    gn_iterations: int = 10


@dataclass(frozen=True)
class _MapLine:
    """One face of a map segment, as the outward line ``n_out·p = e`` (see module docstring)."""

    segment: int  # index into PoolMap.segments_m
    phi: float
    e: float
    n_out: NDArray[np.float64]
    p0: NDArray[np.float64]
    u: NDArray[np.float64]
    length_m: float


@dataclass(frozen=True)
class _BodyWalls:
    d: NDArray[np.float64]
    a: NDArray[np.float64]
    cov: NDArray[np.float64]
    w: NDArray[np.float64]  # inverse covariances
    ends: NDArray[np.float64]  # (B, 2, 2)
    index: NDArray[np.intp]  # index into Extraction.walls


@dataclass(frozen=True)
class _BodyCorners:
    xy: NDArray[np.float64]
    w: NDArray[np.float64]
    walls: tuple[tuple[int, ...], ...]  # positions in _BodyWalls (empty: independent corner)
    index: NDArray[np.intp]


@dataclass
class _Solved:
    pose: NDArray[np.float64]
    cov: NDArray[np.float64]
    chi2: float
    cost: float
    walls: NDArray[np.intp]  # map segment per body wall (−1 unmatched)
    corners: NDArray[np.intp]  # map corner per body corner (−1 unmatched)


def _map_lines(pool: PoolMap) -> list[_MapLine]:
    out = []
    n_walls = len(pool.walls)
    for k, (p0, p1) in enumerate(pool.segments_m):
        e = p1 - p0
        ln = float(math.hypot(e[0], e[1]))
        if ln < 1e-9:
            continue
        u = e / ln
        faces = [np.array([u[1], -u[0]])]
        if k >= n_walls:  # an obstacle reflects on both faces
            faces.append(-faces[0])
        for n_out in faces:
            out.append(_MapLine(k, math.atan2(n_out[1], n_out[0]), float(n_out @ p0), n_out,
                                p0.copy(), u, ln))
    return out


def _finite_pd(c: NDArray[np.float64]) -> bool:
    if c.shape != (2, 2):
        return False
    a, b, e, d = (float(v) for v in c.ravel())
    # Finite (NaN fails every comparison), symmetric and positive definite.
    return (math.isfinite(a + b + e + d) and a > 0 and d > 0 and abs(b - e) <= 1e-9 * (a + d)
            and a * d - b * e > 0)


def _body_features(ext: Extraction) -> tuple[_BodyWalls, _BodyCorners, list[str]]:
    notes: list[str] = []
    keep = []
    for i, w in enumerate(ext.walls):
        cov = np.asarray(w.cov, dtype=np.float64)
        ends = np.asarray(w.endpoints_m, dtype=np.float64)
        if (math.isfinite(w.distance_m) and math.isfinite(w.normal_rad) and _finite_pd(cov)
                and ends.shape == (2, 2) and np.all(np.isfinite(ends))):
            keep.append(i)
    if len(keep) < len(ext.walls):
        notes.append(f"{len(ext.walls) - len(keep)} wall(s) with non-finite or invalid values "
                     f"ignored")
    pos = {i: k for k, i in enumerate(keep)}
    ws = [ext.walls[i] for i in keep]
    covs = np.array([w.cov for w in ws], dtype=np.float64).reshape(-1, 2, 2)
    walls = _BodyWalls(
        d=np.array([w.distance_m for w in ws], dtype=np.float64),
        a=np.array([float(wrap_angle(w.normal_rad)) for w in ws], dtype=np.float64),
        cov=covs,
        w=np.asarray(np.linalg.inv(covs) if len(ws) else covs, dtype=np.float64),
        ends=np.array([w.endpoints_m for w in ws], dtype=np.float64).reshape(-1, 2, 2),
        index=np.array(keep, dtype=np.intp),
    )
    ckeep, cwalls = [], []
    for i, c in enumerate(ext.corners):
        xy = np.asarray(c.xy_m, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)) or not _finite_pd(
            np.asarray(c.cov, dtype=np.float64)
        ):
            continue
        if c.walls and not all(j in pos for j in c.walls):
            continue  # derived from an ignored wall
        ckeep.append(i)
        cwalls.append(tuple(pos[j] for j in c.walls))
    if len(ckeep) < len(ext.corners):
        notes.append(f"{len(ext.corners) - len(ckeep)} corner(s) with invalid values ignored")
    cs = [ext.corners[i] for i in ckeep]
    ccov = np.array([c.cov for c in cs], dtype=np.float64).reshape(-1, 2, 2)
    corners = _BodyCorners(
        xy=np.array([c.xy_m for c in cs], dtype=np.float64).reshape(-1, 2),
        w=np.asarray(np.linalg.inv(ccov) if len(cs) else ccov, dtype=np.float64),
        walls=tuple(cwalls),
        index=np.array(ckeep, dtype=np.intp),
    )
    return walls, corners, notes


def _has_nonparallel_pair(a: NDArray[np.float64], min_angle: float) -> bool:
    for i in range(len(a)):
        for j in range(i + 1, len(a)):
            if abs(math.sin(a[i] - a[j])) >= math.sin(min_angle):
                return True
    return False


def pose_fix(
    extraction: Extraction,
    pool: PoolMap,
    *,
    yaw_prior_rad: float | None = None,
    yaw_prior_sigma_rad: float = math.radians(10.0),
    xy_prior_m: ArrayLike | None = None,
    xy_prior_sigma_m: float | None = None,
    config: PoseFixConfig = PoseFixConfig(),  # noqa: B008 - frozen, immutable default
) -> PoseFix:
    """Vehicle pose ``(x, y, yaw)`` with covariance from one extraction (module docstring).

    Parameters
    ----------
    extraction
        Body-frame walls and corners (and the echo points, for the free-space check).
    pool
        The map.
    yaw_prior_rad, yaw_prior_sigma_rad
        Heading prior (rad, map frame) used only to choose among hypotheses that the scan cannot
        tell apart, and its sigma.
    xy_prior_m, xy_prior_sigma_m
        Position prior (m) for the same purpose; both or neither.

    Returns
    -------
    PoseFix
        ``best`` (None with the ``reason`` when there is no consistent fix), ``alternatives`` and
        ``ambiguous`` (see module docstring). ``PoseHypothesis.matched_walls`` gives, per
        extraction wall, the index into ``pool.segments_m`` (walls, then obstacles) it matched or
        −1; ``matched_corners`` per extraction corner the index of ``pool.corners`` or −1;
        ``cost`` is the scan-only cost (without priors).
    """
    if yaw_prior_rad is not None and not (
        math.isfinite(yaw_prior_rad) and math.isfinite(yaw_prior_sigma_rad)
        and yaw_prior_sigma_rad > 0
    ):
        return PoseFix(None, f"bad yaw prior {yaw_prior_rad!r} ± {yaw_prior_sigma_rad!r} rad")
    xy_prior = None
    if (xy_prior_m is None) != (xy_prior_sigma_m is None):
        return PoseFix(None, "xy_prior_m and xy_prior_sigma_m go together")
    if xy_prior_m is not None and xy_prior_sigma_m is not None:
        xy_prior = np.asarray(xy_prior_m, dtype=np.float64)
        if xy_prior.shape != (2,) or not np.all(np.isfinite(xy_prior)) or not (
            math.isfinite(xy_prior_sigma_m) and xy_prior_sigma_m > 0
        ):
            return PoseFix(None, f"bad position prior {xy_prior_m!r} ± {xy_prior_sigma_m!r} m")

    walls, corners, notes = _body_features(extraction)
    note = ("; " + "; ".join(notes)) if notes else ""
    n_b, n_c = len(walls.d), len(corners.xy)
    if not _has_nonparallel_pair(walls.a, config.min_pair_angle_rad) and n_c < 2:
        if n_b == 0:
            what = "no wall"
        elif n_b == 1:
            what = "1 wall only"
        else:
            what = f"{n_b} walls, all parallel within {math.degrees(config.min_pair_angle_rad):g}°"
        return PoseFix(None, f"need ≥ 2 non-parallel walls or ≥ 2 corners, got {what} and "
                             f"{n_c} corner(s){note}")

    solver = _Solver(pool, walls, corners, extraction.points_m, config)
    seeds = solver.seeds()
    # Solve the seeds that explain the most features first, and stop at the first level that
    # gives a valid pose: a pose explaining fewer features pays ``unmatched_penalty`` for each
    # and cannot come within ``ambiguity_chi2`` of it.
    counts = solver.n_explained(seeds)
    solved: list[_Solved] = []
    for level in sorted(set(counts), reverse=True):
        for s, n in zip(seeds, counts, strict=True):
            if n == level and not any(_close(s, h.pose, config) for h in solved):
                h = solver.solve(s)
                if h is not None:
                    solved = _add_unique(solved, h, config)
        if solved:
            break
    # The pool's symmetric images of every good hypothesis fit as well: make sure they are solved.
    if solved:
        floor = min(h.cost for h in solved)
        for h in [h for h in solved if h.cost <= floor + config.ambiguity_chi2]:
            for twin in _symmetric_poses(pool, h.pose):
                if any(_close(twin, g.pose, config) for g in solved):
                    continue
                g = solver.solve(twin)
                if g is not None:
                    solved = _add_unique(solved, g, config)
    if not solved:
        return PoseFix(None, f"no consistent match of {n_b} wall(s) and {n_c} corner(s) to the "
                             f"map among {len(seeds)} hypotheses ({solver.rejections()}){note}")

    def prior_cost(h: _Solved) -> float:
        c = 0.0
        if yaw_prior_rad is not None:
            c += (float(wrap_angle(h.pose[2] - yaw_prior_rad)) / yaw_prior_sigma_rad) ** 2
        if xy_prior is not None and xy_prior_sigma_m is not None:
            c += float(np.sum((h.pose[:2] - xy_prior) ** 2)) / xy_prior_sigma_m**2
        return c

    floor = min(h.cost for h in solved)
    solved.sort(key=lambda h: (h.cost + prior_cost(h), h.cost))
    best = solved[0]
    twins = [p for p in _symmetric_poses(pool, best.pose)]
    alts = [
        h for h in solved[1:]
        if h.cost <= floor + config.ambiguity_chi2 or any(_close(h.pose, p, config) for p in twins)
    ]
    n_twins = sum(any(_close(h.pose, p, config) for p in twins) for h in alts)
    reason = ""
    if alts:
        parts: list[str] = []
        if n_twins:
            parts.append(f"{n_twins} symmetric twin(s) under the pool's symmetry")
        if len(alts) > n_twins:
            parts.append(f"{len(alts) - n_twins} other pose(s) within Δcost "
                        f"{config.ambiguity_chi2:g}")
        reason = "ambiguous: " + " and ".join(parts) + " fit the scan as well; "
        if yaw_prior_rad is not None or xy_prior is not None:
            used = " and ".join(
                n for n, v in (("yaw prior", yaw_prior_rad), ("position prior", xy_prior))
                if v is not None
            )
            nxt = alts[0]
            reason += (f"chosen by the {used} (next alternative: yaw "
                       f"{math.degrees(nxt.pose[2]):.1f}° at prior cost "
                       f"{prior_cost(nxt):.1f} vs {prior_cost(best):.1f})")
        else:
            reason += "no prior to choose: best is the lower-cost one"
    elif best.cost > floor + config.ambiguity_chi2:
        reason = "the priors chose a pose that fits the scan worse than another"
    return PoseFix(_hypothesis(best, walls, corners, extraction),
                   reason + note, tuple(_hypothesis(h, walls, corners, extraction) for h in alts),
                   bool(alts))


def _hypothesis(h: _Solved, walls: _BodyWalls, corners: _BodyCorners,
                ext: Extraction) -> PoseHypothesis:
    mw = np.full(len(ext.walls), -1, dtype=np.int64)
    mw[walls.index] = h.walls
    mc = np.full(len(ext.corners), -1, dtype=np.int64)
    mc[corners.index] = h.corners
    return PoseHypothesis(
        x_m=float(h.pose[0]), y_m=float(h.pose[1]), yaw_rad=float(wrap_angle(h.pose[2])),
        cov=h.cov, cost=h.cost, matched_walls=tuple(int(v) for v in mw),
        matched_corners=tuple(int(v) for v in mc),
    )


def _symmetric_poses(pool: PoolMap, pose: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    out = []
    for theta, c in pool.symmetries:
        if abs(theta) < 1e-9 and abs(c[0]) < 1e-9 and abs(c[1]) < 1e-9:
            continue  # the identity
        t = rotation(theta) @ pose[:2] + c
        out.append(np.array([t[0], t[1], float(wrap_angle(pose[2] + theta))]))
    return out


def _close(a: NDArray[np.float64], b: NDArray[np.float64], cfg: PoseFixConfig) -> bool:
    return bool(
        math.hypot(a[0] - b[0], a[1] - b[1]) < cfg.duplicate_m
        and abs(float(wrap_angle(a[2] - b[2]))) < cfg.duplicate_rad
    )


def _add_unique(hs: list[_Solved], h: _Solved, cfg: PoseFixConfig) -> list[_Solved]:
    for k, g in enumerate(hs):
        if _close(g.pose, h.pose, cfg):
            if h.cost < g.cost:
                hs[k] = h
            return hs
    hs.append(h)
    return hs


@dataclass(frozen=True, eq=False)
class _MapArrays:
    """The map's lines and convex corners as arrays, computed once per map."""

    lines: list[_MapLine]
    n_out: NDArray[np.float64]
    e: NDArray[np.float64]
    phi: NDArray[np.float64]
    p0u: NDArray[np.float64]
    u: NDArray[np.float64]
    length_m: NDArray[np.float64]
    segment: NDArray[np.intp]
    corners_xy: NDArray[np.float64]
    corner_index: NDArray[np.intp]
    corner_walls: list[frozenset[int]]


# Keyed by the (immutable) map object itself; an entry goes when its map does.
_MAP_CACHE: weakref.WeakKeyDictionary[PoolMap, _MapArrays] = weakref.WeakKeyDictionary()


def _map_arrays(pool: PoolMap) -> _MapArrays:
    cached = _MAP_CACHE.get(pool)
    if cached is not None:
        return cached
    ls = _map_lines(pool)
    conv = [c for c in pool.corners if c.convex]
    out = _MapArrays(
        lines=ls,
        n_out=np.array([lm.n_out for lm in ls]).reshape(-1, 2),
        e=np.array([lm.e for lm in ls], dtype=np.float64),
        phi=np.array([lm.phi for lm in ls], dtype=np.float64),
        p0u=np.array([float(lm.p0 @ lm.u) for lm in ls], dtype=np.float64),
        u=np.array([lm.u for lm in ls]).reshape(-1, 2),
        length_m=np.array([lm.length_m for lm in ls], dtype=np.float64),
        segment=np.array([lm.segment for lm in ls], dtype=np.intp),
        corners_xy=np.array([c.xy_m for c in conv], dtype=np.float64).reshape(-1, 2),
        corner_index=np.array([c.index for c in conv], dtype=np.intp),
        corner_walls=[frozenset(c.walls) for c in conv],
    )
    _MAP_CACHE[pool] = out
    return out


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wrap to [−π, π) (array form, cheaper than ``wrap_angle`` on the hot path)."""
    return np.asarray(np.remainder(a + math.pi, 2.0 * math.pi) - math.pi, dtype=np.float64)


class _Solver:
    """Hypothesis seeding, association and Gauss–Newton for one extraction and one map.

    The map lines are held as arrays (``N`` outward normals, ``E`` offsets, ``PHI`` angles,
    segment origin, direction and length) so that associating every body wall with every line is
    a handful of array operations.
    """

    def __init__(self, pool: PoolMap, walls: _BodyWalls, corners: _BodyCorners,
                 points_m: NDArray[np.float64], cfg: PoseFixConfig) -> None:
        self.pool, self.walls, self.corners, self.cfg = pool, walls, corners, cfg
        m = _map_arrays(pool)
        self.lines = m.lines
        self.N, self.E, self.PHI, self.P0U, self.U, self.LEN, self.SEG = (
            m.n_out, m.e, m.phi, m.p0u, m.u, m.length_m, m.segment)
        self.map_corners, self.map_corner_index, self.map_corner_walls = (
            m.corners_xy, m.corner_index, m.corner_walls)
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = r > 1e-6
        self.point_r = r[keep]
        self.point_bearing = np.arctan2(pts[keep, 1], pts[keep, 0])
        self.wall_sig = np.sqrt(np.maximum(walls.cov[:, [0, 1], [0, 1]], 0.0)).reshape(-1, 2)
        self.gate_d = cfg.gate_distance_m + 3.0 * self.wall_sig[:, 0]
        self.gate_a = cfg.gate_angle_rad + 3.0 * self.wall_sig[:, 1]
        self.indep = np.array([not w for w in corners.walls], dtype=bool)
        self.rejected = {"outside the pool": 0, "echoes behind map walls": 0,
                         "under-determined match": 0}

    def rejections(self) -> str:
        return ", ".join(f"{k}: {v}" for k, v in self.rejected.items())

    # -- seeding ------------------------------------------------------------------------------

    def seeds(self) -> list[NDArray[np.float64]]:
        """Closed-form poses from wall pairs and corner pairs, inside the pool, one per pose."""
        w, cfg = self.walls, self.cfg
        out: list[NDArray[np.float64]] = []
        sin_min = math.sin(cfg.min_pair_angle_rad)
        for i in range(len(w.d)):
            for j in range(i + 1, len(w.d)):
                if abs(math.sin(w.a[i] - w.a[j])) < sin_min:
                    continue
                tol = cfg.pair_angle_tol_rad + 3.0 * math.hypot(self.wall_sig[i, 1],
                                                                self.wall_sig[j, 1])
                # Line m takes wall i (fixing ψ), line k must then face wall j.
                psi = _wrap(self.PHI - w.a[i])  # (L,)
                mis = np.abs(_wrap(self.PHI[None, :] - psi[:, None] - w.a[j]))  # (L_m, L_k)
                mm, kk = np.nonzero((mis <= tol) & (self.SEG[:, None] != self.SEG[None, :]))
                for m, k in zip(mm.tolist(), kk.tolist(), strict=True):
                    nn = np.array([self.N[m], self.N[k]])
                    det = nn[0, 0] * nn[1, 1] - nn[0, 1] * nn[1, 0]
                    if abs(det) < 1e-9:
                        continue
                    b0, b1 = self.E[m] - w.d[i], self.E[k] - w.d[j]
                    tx = (b0 * nn[1, 1] - b1 * nn[0, 1]) / det
                    ty = (b1 * nn[0, 0] - b0 * nn[1, 0]) / det
                    out.append(np.array([tx, ty, psi[m]]))
        # Corners derived from two walls give the poses of those walls again: only independent
        # corners (the paper's pipeline) seed.
        c, mc = self.corners.xy[self.indep], self.map_corners
        for a in range(len(c)):
            for b in range(len(c)):
                if a == b:
                    continue
                vb = c[b] - c[a]
                db = math.hypot(vb[0], vb[1])
                if db < 1e-6:
                    continue
                for u in range(len(mc)):
                    for v in range(len(mc)):
                        if u == v:
                            continue
                        vm = mc[v] - mc[u]
                        if abs(math.hypot(vm[0], vm[1]) - db) > cfg.corner_pair_tol_m:
                            continue
                        psi_c = math.atan2(vm[1], vm[0]) - math.atan2(vb[1], vb[0])
                        t = mc[u] - rotation(psi_c) @ c[a]
                        out.append(np.array([t[0], t[1], float(wrap_angle(psi_c))]))
        if not out:
            return out
        arr = np.array(out)
        arr = arr[self.pool.contains(arr[:, :2])]
        uniq: list[NDArray[np.float64]] = []
        for s in arr:
            if not any(_close(s, q, cfg) for q in uniq):
                uniq.append(s)
        return uniq

    def n_explained(self, poses: list[NDArray[np.float64]]) -> list[int]:
        """Walls and independent corners that associate at each pose (cheap pre-ranking)."""
        if not poses:
            return []
        arr = np.array(poses)
        n = np.count_nonzero(self._associate_many(arr) >= 0, axis=1)
        if np.any(self.indep):
            for k, p in enumerate(arr):
                corners = self._associate_corners(p, self._segments(self._associate(p)))
                n[k] += int(np.count_nonzero((corners >= 0) & self.indep))
        return [int(v) for v in n]

    # -- association --------------------------------------------------------------------------

    def _associate(self, pose: NDArray[np.float64]) -> NDArray[np.intp]:
        """Map line (index into ``self.lines``) per body wall, −1 when none is inside the gates."""
        return self._associate_many(pose[None, :])[0]

    def _associate_many(self, poses: NDArray[np.float64]) -> NDArray[np.intp]:
        """:meth:`_associate` for ``P`` poses at once, ``(P, B)``: distance and angle gates, the
        vehicle in front of the line, and the wall's observed extent overlapping the segment."""
        w, cfg = self.walls, self.cfg
        n_p, n_b = poses.shape[0], len(w.d)
        if n_b == 0:
            return np.zeros((n_p, 0), dtype=np.intp)
        t, psi = poses[:, :2], poses[:, 2]
        d_hat = self.E[None, :] - t @ self.N.T  # (P, L)
        dd = w.d[None, :, None] - d_hat[:, None, :]  # (P, B, L)
        da = _wrap(w.a[None, :, None] - (self.PHI[None, None, :] - psi[:, None, None]))
        gd, ga = self.gate_d[None, :, None], self.gate_a[None, :, None]
        c, s = np.cos(psi), np.sin(psi)
        ex, ey = w.ends[None, :, :, 0], w.ends[None, :, :, 1]  # (1, B, 2)
        mx = t[:, None, None, 0] + c[:, None, None] * ex - s[:, None, None] * ey  # (P, B, 2)
        my = t[:, None, None, 1] + s[:, None, None] * ex + c[:, None, None] * ey
        pos = (mx[..., None] * self.U[:, 0] + my[..., None] * self.U[:, 1]) - self.P0U  # (P,B,2,L)
        lo, hi = pos.min(axis=2), pos.max(axis=2)
        overlap = np.minimum(hi, self.LEN + cfg.extent_margin_m) - np.maximum(
            lo, -cfg.extent_margin_m)
        ok = ((np.abs(dd) < gd) & (np.abs(da) < ga) & (d_hat[:, None, :] > 0)
              & (overlap >= cfg.min_extent_overlap * np.maximum(hi - lo, 1e-3)))
        score = np.where(ok, (dd / gd) ** 2 + (da / ga) ** 2, np.inf)
        best = np.argmin(score, axis=2)  # (P, B)
        found = np.isfinite(np.take_along_axis(score, best[..., None], axis=2)[..., 0])
        return np.where(found, best, -1).astype(np.intp)

    def _associate_corners(self, pose: NDArray[np.float64],
                           wall_seg: NDArray[np.intp]) -> NDArray[np.intp]:
        """Position in ``self.map_corners`` per body corner, −1 when unmatched."""
        c = self.corners
        out = np.full(len(c.xy), -1, dtype=np.intp)
        if len(c.xy) == 0 or len(self.map_corners) == 0:
            return out
        pred = (self.map_corners - pose[:2]) @ rotation(float(pose[2]))  # rows R(ψ)ᵀ (m − t)
        diff = pred[None, :, :] - c.xy[:, None, :]
        dist = np.hypot(diff[..., 0], diff[..., 1])  # (C, M)
        near = np.argmin(dist, axis=1)
        for k in range(len(c.xy)):
            u = int(near[k])
            if dist[k, u] > self.cfg.corner_gate_m:
                continue
            if c.walls[k]:
                segs = {int(wall_seg[j]) for j in c.walls[k]}
                if -1 in segs or segs != set(self.map_corner_walls[u]):
                    continue  # a corner must join the walls its two body walls matched
            out[k] = u
        return out

    # -- Gauss–Newton ------------------------------------------------------------------------

    def _gauss_newton(
        self, pose: NDArray[np.float64], lines: NDArray[np.intp], corners: NDArray[np.intp]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float] | None:
        """Weighted Gauss–Newton on ``(x, y, ψ)``. The wall model is linear in the pose (its
        Jacobian is constant), so with walls alone one step lands on the minimum."""
        w, c = self.walls, self.corners
        kw = np.flatnonzero(lines >= 0)
        li = lines[kw]
        n_w, e_w, phi_w = self.N[li], self.E[li], self.PHI[li]
        ww, d_w, a_w = w.w[kw], w.d[kw], w.a[kw]
        h_w = np.zeros((len(kw), 2, 3))
        h_w[:, 0, :2] = -n_w
        h_w[:, 1, 2] = -1.0
        htw_w = np.einsum("kij,kil->kjl", h_w, ww)
        info_w = np.einsum("kjl,klm->jm", htw_w, h_w)
        kc = np.flatnonzero((corners >= 0) & self.indep)
        m_c = self.map_corners[corners[kc]]
        z_c, wc = c.xy[kc], c.w[kc]
        x = pose.astype(np.float64).copy()
        info = info_w
        chi2 = math.inf
        converged = False
        for it in range(self.cfg.gn_iterations + 1):
            r_w = np.stack([d_w - (e_w - n_w @ x[:2]), _wrap(a_w - (phi_w - x[2]))], axis=1)
            grad = np.einsum("kjl,kl->j", htw_w, r_w)
            chi2 = float(np.einsum("ki,kij,kj->", r_w, ww, r_w))
            info = info_w
            if len(kc):
                cs, sn = math.cos(x[2]), math.sin(x[2])
                rt = np.array([[cs, sn], [-sn, cs]])
                drt = np.array([[-sn, cs], [-cs, -sn]])
                q = m_c - x[:2]
                r_c = z_c - q @ rt.T
                h_c = np.zeros((len(kc), 2, 3))
                h_c[:, :, :2] = -rt
                h_c[:, :, 2] = q @ drt.T
                htw_c = np.einsum("kij,kil->kjl", h_c, wc)
                info = info_w + np.einsum("kjl,klm->jm", htw_c, h_c)
                grad = grad + np.einsum("kjl,kl->j", htw_c, r_c)
                chi2 += float(np.einsum("ki,kij,kj->", r_c, wc, r_c))
            if converged or it == self.cfg.gn_iterations:
                break
            try:
                step = np.linalg.solve(info, grad)
            except np.linalg.LinAlgError:
                return None
            x = x + step
            x[2] = float(_wrap(np.array(x[2])))
            # One more pass evaluates χ² (and the information) at the converged pose.
            converged = bool(np.max(np.abs(step)) < 1e-10) or len(kc) == 0
        ev = np.linalg.eigvalsh(info)
        if not np.all(np.isfinite(ev)) or ev[0] <= 1e-12 * max(ev[-1], 1e-300):
            return None
        cov = np.linalg.inv(info)
        return x, 0.5 * (cov + cov.T), chi2

    # -- one hypothesis ----------------------------------------------------------------------

    def solve(self, seed: NDArray[np.float64]) -> _Solved | None:
        cfg = self.cfg
        pose = np.asarray(seed, dtype=np.float64).copy()
        lines = self._associate(pose)
        seg = self._segments(lines)
        corners = self._associate_corners(pose, seg)
        result = None
        for _ in range(4):
            if not self._determined(lines, corners):
                self.rejected["under-determined match"] += 1
                return None
            result = self._gauss_newton(pose, lines, corners)
            if result is None:
                self.rejected["under-determined match"] += 1
                return None
            pose = result[0]
            new_lines = self._associate(pose)
            new_seg = self._segments(new_lines)
            new_corners = self._associate_corners(pose, new_seg)
            if np.array_equal(new_lines, lines) and np.array_equal(new_corners, corners):
                break
            lines, seg, corners = new_lines, new_seg, new_corners
        if result is None or not self._determined(lines, corners):
            return None
        pose, cov, chi2 = result
        if not bool(self.pool.contains(pose[:2])):
            self.rejected["outside the pool"] += 1
            return None
        behind, unexplained = self._echo_check(pose)
        if behind > cfg.max_free_space_violations:
            self.rejected["echoes behind map walls"] += 1
            return None
        n_unmatched = int(np.count_nonzero(lines < 0)
                          + np.count_nonzero((corners < 0) & self.indep))
        cost = chi2 + cfg.unmatched_penalty * n_unmatched + cfg.unexplained_echo_cost * unexplained
        map_corner = np.where(corners >= 0, self.map_corner_index[np.maximum(corners, 0)], -1)
        return _Solved(pose, cov, chi2, cost, seg, map_corner.astype(np.intp))

    def _segments(self, lines: NDArray[np.intp]) -> NDArray[np.intp]:
        return np.where(lines >= 0, self.SEG[np.maximum(lines, 0)], -1).astype(np.intp)

    def _determined(self, lines: NDArray[np.intp], corners: NDArray[np.intp]) -> bool:
        a = self.walls.a[lines >= 0]
        ok_walls = _has_nonparallel_pair(a, self.cfg.min_pair_angle_rad)
        return ok_walls or int(np.count_nonzero(corners >= 0)) >= 2

    def _echo_check(self, pose: NDArray[np.float64]) -> tuple[float, int]:
        """Fraction of echoes behind a map segment, and the number the map does not explain.

        Each echo is ray-cast from the pose along its own bearing: farther than the map's first
        hit by ``free_space_tol_m`` means a wall that should have been seen was not; nearer (or
        no hit) means the map does not explain it (clutter, or a wrong pose).
        """
        r = self.point_r
        if len(r) == 0:
            return 0.0, 0
        r_map, _, _ = self.pool.raycast(pose[:2], pose[2] + self.point_bearing,
                                        float(r.max()) + 1.0)
        tol = self.cfg.free_space_tol_m
        behind = r > r_map + tol
        unexplained = np.count_nonzero(~(np.abs(r - r_map) <= tol))
        return float(np.mean(behind)), int(unexplained)
