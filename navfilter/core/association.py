"""Data association: body-frame walls and corners → map landmarks → :class:`Measurement`\\ s.

Landmarks
---------
Every pool wall is a :class:`~navfilter.core.measurement.WallLine` seen from the interior (its
outward line, ``sonar/posefix.py``'s convention; the polygon is counter-clockwise), every obstacle
segment two lines, one per face, and every convex pool corner a
:class:`~navfilter.core.measurement.CornerBody`. Ids: ``"wall:<k>"`` (``k`` indexes
``PoolMap.segments_m``), ``"obstacle:<k>:<face>"`` (``face`` 0 sees the segment from its left,
1 from its right), ``"corner:<i>"`` (``i`` indexes ``PoolMap.corners``).

Gating and assignment
---------------------
Against the belief ``N(x, P)``, an observation ``z`` (noise ``R``) and a landmark with model ``h``
have ``y = z ⊖ h(x)``, ``S = H P Hᵀ + R`` and ``NIS = yᵀ S⁻¹ y``; a pair is a candidate when
``NIS ≤ χ²_k⁻¹(p)``, and for a wall also when the predicted distance is positive (the vehicle is
on the side the face looks at) and the observed extent, mapped into the map frame with the
belief's pose, overlaps the map segment (grown by ``extent_margin_m``): an infinite line must not
capture a wall seen beyond its end.

The assignment is joint compatibility branch and bound (Neira & Tardós 2001): the largest set of
pairings, each map landmark used at most once, whose *joint* innovation (the stacked ``y`` with
its full ``S``, including the correlations through ``P``) passes the χ² gate of its total
dimension; ties go to the lower joint NIS. It rejects a false wall 1 m off that is individually
close, a ghost corner, and two observed walls claiming the same map wall. The search is bounded
by ``max_jcbb_nodes``; past it the best set found so far is used and the reason says so.

Corners that the extractor derived from two walls (``CornerFeature.walls`` non-empty) carry no
information beyond those walls (``sonar/posefix.py``) and are not turned into measurements unless
``use_wall_corners``; independent corners (the paper's pipeline) are.

The rectangle's 180° twin
-------------------------
A rectangular pool looks the same from ``(t, ψ)`` and its image under the 180° turn. Association
is done against the belief, which carries the heading (compass prior), so the twin lies far
outside the gate and cannot be matched; when the belief's heading is too uncertain to tell them
apart (``σ_ψ > max_yaw_sigma_rad``) :func:`associate` refuses and says so rather than guessing.
To initialise from a single-shot fix, :func:`resolve_symmetric` chooses among the fix's best and
alternatives by the heading prior and reports the choice.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from navfilter.core.gating import DEFAULT_GATE_PROBABILITY, chi2_gate
from navfilter.core.measurement import CornerBody, Measurement, WallLine
from navfilter.core.state import Belief, State
from sonar.features import Extraction, PoseFix, PoseHypothesis
from sonar.geometry import rotation, wrap_angle
from sonar.poolmap import PoolMap

__all__ = [
    "Association",
    "AssociationConfig",
    "MapLandmarks",
    "ResolvedPose",
    "associate",
    "map_landmarks",
    "resolve_symmetric",
]


@dataclass(frozen=True)
class AssociationConfig:
    """Gates of :func:`associate`.

    Attributes
    ----------
    gate_probability
        Probability of the individual and joint χ² gates (also the gate put on each
        Measurement for the estimator's own NIS check).
    extent_margin_m
        A wall's observed extent must overlap its map segment grown by this (m).
    use_obstacles
        Match walls to obstacle faces too.
    use_wall_corners
        Turn corners derived from walls into measurements (they double-count those walls).
    max_yaw_sigma_rad
        Refuse to associate when the belief's heading σ exceeds this: the 180° twin of a
        symmetric pool is then not excluded by the prior.
    max_jcbb_nodes
        Bound on the joint-compatibility search (joint tests).
    """

    gate_probability: float = DEFAULT_GATE_PROBABILITY
    extent_margin_m: float = 0.5
    use_obstacles: bool = True
    use_wall_corners: bool = False
    max_yaw_sigma_rad: float = math.radians(30.0)
    max_jcbb_nodes: int = 5000


@dataclass(frozen=True, eq=False)
class MapLandmarks:
    """The map's landmarks: wall faces with their segments, and convex corners."""

    wall_ids: tuple[str, ...]
    walls: tuple[WallLine, ...]
    wall_p0: NDArray[np.float64]  # (L, 2) segment start
    wall_u: NDArray[np.float64]  # (L, 2) unit direction
    wall_length_m: NDArray[np.float64]  # (L,)
    wall_normal: NDArray[np.float64]  # (L, 2) outward normal of the face
    wall_e: NDArray[np.float64]  # (L,) signed offset n·p = e
    wall_is_obstacle: NDArray[np.bool_]
    corner_ids: tuple[str, ...]
    corners: tuple[CornerBody, ...]
    corner_xy: NDArray[np.float64]  # (C, 2)


_CACHE: weakref.WeakKeyDictionary[PoolMap, MapLandmarks] = weakref.WeakKeyDictionary()


def map_landmarks(pool: PoolMap) -> MapLandmarks:
    """Landmarks of ``pool`` (module docstring), computed once per map object."""
    got = _CACHE.get(pool)
    if got is not None:
        return got
    n_walls = len(pool.walls)
    ids: list[str] = []
    lines: list[WallLine] = []
    p0s, us, lens, obst = [], [], [], []
    for k, (p0, p1) in enumerate(pool.segments_m):
        ln = float(np.hypot(*(p1 - p0)))
        if ln < 1e-9:
            continue
        faces = [(f"wall:{k}", WallLine.from_segment(p0, p1))] if k < n_walls else [
            (f"obstacle:{k - n_walls}:0", WallLine.from_segment(p0, p1)),
            (f"obstacle:{k - n_walls}:1", WallLine.from_segment(p1, p0)),
        ]
        for lid, line in faces:
            ids.append(lid)
            lines.append(line)
            p0s.append(p0)
            us.append((p1 - p0) / ln)
            lens.append(ln)
            obst.append(k >= n_walls)
    conv = [c for c in pool.corners if c.convex]
    out = MapLandmarks(
        wall_ids=tuple(ids),
        walls=tuple(lines),
        wall_p0=np.array(p0s, dtype=np.float64).reshape(-1, 2),
        wall_u=np.array(us, dtype=np.float64).reshape(-1, 2),
        wall_length_m=np.array(lens, dtype=np.float64),
        wall_normal=np.array([[math.cos(w.normal_rad), math.sin(w.normal_rad)] for w in lines],
                             dtype=np.float64).reshape(-1, 2),
        wall_e=np.array([w.distance_m for w in lines], dtype=np.float64),
        wall_is_obstacle=np.array(obst, dtype=bool),
        corner_ids=tuple(f"corner:{c.index}" for c in conv),
        corners=tuple(CornerBody((float(c.xy_m[0]), float(c.xy_m[1]))) for c in conv),
        corner_xy=np.array([c.xy_m for c in conv], dtype=np.float64).reshape(-1, 2),
    )
    _CACHE[pool] = out
    return out


@dataclass(frozen=True, eq=False)
class Association:
    """What :func:`associate` made of one extraction.

    Attributes
    ----------
    measurements
        One Measurement per matched wall / used corner, walls first.
    wall_matches, corner_matches
        Per extraction wall / corner, the landmark id it was matched to, or None.
    rejected
        Features not matched: invalid values, outside every gate, or left out by the joint test
        (outliers, multipath ghosts, clutter). Corners skipped as redundant are not counted.
    reasons
        One line per rejected or skipped feature.
    joint_nis
        Joint NIS of the accepted set (0 when empty), with ``dof`` its total dimension.
    reason
        Overall note ("" when nothing special happened).
    """

    measurements: tuple[Measurement, ...]
    wall_matches: tuple[str | None, ...]
    corner_matches: tuple[str | None, ...]
    rejected: int
    reasons: tuple[str, ...]
    joint_nis: float = 0.0
    dof: int = 0
    reason: str = ""


def _spd2(c: NDArray[np.float64]) -> bool:
    if c.shape != (2, 2) or not np.all(np.isfinite(c)):
        return False
    a, b, e, d = (float(v) for v in c.ravel())
    return a > 0 and d > 0 and abs(b - e) <= 1e-9 * (a + d) and a * d - b * e > 0


@dataclass
class _Obs:
    kind: str  # "wall" or "corner"
    index: int  # in the extraction
    z: NDArray[np.float64]
    R: NDArray[np.float64]
    t_ns: int
    cands: list[tuple[int, float]]  # (landmark index, NIS), best first
    best_note: str  # why nothing gated, when cands is empty


def associate(
    belief: Belief,
    pool: PoolMap,
    extraction: Extraction,
    *,
    t_ns: int | None = None,
    config: AssociationConfig = AssociationConfig(),  # noqa: B008 - frozen, immutable default
) -> Association:
    """Match an extraction's body-frame walls and corners to ``pool`` against ``belief``.

    Parameters
    ----------
    belief
        Prior belief at the time of the features (the pose and its covariance are used).
    pool
        The map.
    extraction
        Body-frame walls (``(d, α)`` with covariance) and corners (with covariance).
    t_ns
        Time for features whose own ``t_ns`` is 0 (default: the belief's).
    config
        Gates and options.

    Returns
    -------
    Association
        Measurements ready for an estimator's ``update`` and the bookkeeping of what was left
        out and why (module docstring).
    """
    t_default = belief.t_ns if t_ns is None else int(t_ns)
    n_w, n_c = len(extraction.walls), len(extraction.corners)
    sigma_yaw = belief.std(State.YAW)
    if sigma_yaw > config.max_yaw_sigma_rad:
        msg = (f"belief heading σ {math.degrees(sigma_yaw):.1f}° > "
               f"{math.degrees(config.max_yaw_sigma_rad):.1f}°: the pool's symmetric twin is not "
               f"excluded; re-initialise from a fix (resolve_symmetric) before associating")
        return Association((), (None,) * n_w, (None,) * n_c, n_w + n_c, (msg,), reason=msg)

    lm = map_landmarks(pool)
    x, P = belief.x, belief.P
    ix = [State.X, State.Y, State.YAW]
    P3 = P[np.ix_(ix, ix)]
    t = x[[State.X, State.Y]]
    psi = float(x[State.YAW])
    rot = rotation(psi)
    p = config.gate_probability
    gate2 = chi2_gate(2, p)
    reasons: list[str] = []
    rejected = 0
    obs: list[_Obs] = []

    allowed = np.ones(len(lm.walls), dtype=bool) if config.use_obstacles else ~lm.wall_is_obstacle
    # Predicted (d̂, α̂) of every landmark face and the 2×3 Jacobians over (X, Y, YAW).
    d_hat = lm.wall_e - lm.wall_normal @ t
    a_hat = np.array([w.normal_rad for w in lm.walls]) - psi
    A = np.zeros((len(lm.walls), 2, 3))
    A[:, 0, 0:2] = -lm.wall_normal
    A[:, 1, 2] = -1.0
    APA = np.einsum("lij,jk,lmk->lim", A, P3, A)  # (L, 2, 2)
    for i, w in enumerate(extraction.walls):
        z = np.array([w.distance_m, w.normal_rad], dtype=np.float64)
        R = np.asarray(w.cov, dtype=np.float64)
        if not (np.all(np.isfinite(z)) and _spd2(R)):
            rejected += 1
            reasons.append(f"wall {i}: invalid values d={w.distance_m!r} α={w.normal_rad!r} "
                           f"cov={np.asarray(w.cov).tolist()}")
            continue
        if len(lm.walls) == 0:
            obs.append(_Obs("wall", i, z, R, w.t_ns or t_default, [], "map has no walls"))
            continue
        y = np.stack([z[0] - d_hat, np.asarray(wrap_angle(z[1] - a_hat))], axis=-1)  # (L, 2)
        S = APA + R
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        nis = (S[:, 1, 1] * y[:, 0] ** 2 - 2 * S[:, 0, 1] * y[:, 0] * y[:, 1]
               + S[:, 0, 0] * y[:, 1] ** 2) / det
        ok = (nis <= gate2) & (d_hat > 0) & allowed
        ends = np.asarray(w.endpoints_m, dtype=np.float64)
        if ends.shape == (2, 2) and np.all(np.isfinite(ends)):
            q = t + ends @ rot.T  # endpoints in the map frame (2, 2)
            s = np.einsum("lj,lkj->lk", lm.wall_u, q[None, :, :] - lm.wall_p0[:, None, :])
            lo, hi = s.min(axis=1), s.max(axis=1)
            ok &= (hi >= -config.extent_margin_m) & (lo <= lm.wall_length_m + config.extent_margin_m)
        idx = np.flatnonzero(ok)
        cands = sorted(((int(j), float(nis[j])) for j in idx), key=lambda c: c[1])
        jb = int(np.argmin(np.where(d_hat > 0, nis, np.inf)))
        note = (f"no map wall inside the gate (nearest {lm.wall_ids[jb]} at NIS "
                f"{float(nis[jb]):.1f} > {gate2:.1f} or out of its extent)")
        obs.append(_Obs("wall", i, z, R, w.t_ns or t_default, cands, note))

    corner_models = lm.corners
    for i, c in enumerate(extraction.corners):
        if c.walls and not config.use_wall_corners:
            reasons.append(f"corner {i}: derived from walls {c.walls}, redundant (not used)")
            continue
        z = np.asarray(c.xy_m, dtype=np.float64).reshape(-1)
        R = np.asarray(c.cov, dtype=np.float64)
        if z.shape != (2,) or not (np.all(np.isfinite(z)) and _spd2(R)):
            rejected += 1
            reasons.append(f"corner {i}: invalid values xy={np.asarray(c.xy_m).tolist()} "
                           f"cov={np.asarray(c.cov).tolist()}")
            continue
        cands = []
        best = (math.inf, "")
        for j, cm in enumerate(corner_models):
            H = cm.jacobian(x)[:, ix]
            S = H @ P3 @ H.T + R
            y = z - cm.h(x)
            nis_j = float(y @ np.linalg.solve(S, y))
            if nis_j <= gate2:
                cands.append((j, nis_j))
            if nis_j < best[0]:
                best = (nis_j, lm.corner_ids[j])
        cands.sort(key=lambda cc: cc[1])
        note = (f"no convex map corner inside the gate (nearest {best[1]} at NIS {best[0]:.1f} "
                f"> {gate2:.1f})" if best[1] else "map has no convex corner")
        obs.append(_Obs("corner", i, z, R, c.t_ns or t_default, cands, note))

    pairing, joint, dof, capped = _jcbb(obs, lm, x, P, p, config.max_jcbb_nodes)

    wall_match: list[str | None] = [None] * n_w
    corner_match: list[str | None] = [None] * n_c
    meas_w: list[Measurement] = []
    meas_c: list[Measurement] = []
    for o, j in zip(obs, pairing, strict=True):
        if j < 0:
            rejected += 1
            if o.cands:
                reasons.append(f"{o.kind} {o.index}: individually compatible with "
                               f"{_lid(lm, o.kind, o.cands[0][0])} but left out by the joint "
                               f"compatibility test (outlier or landmark already taken)")
            else:
                reasons.append(f"{o.kind} {o.index}: {o.best_note}")
            continue
        if o.kind == "wall":
            lid = lm.wall_ids[j]
            wall_match[o.index] = lid
            meas_w.append(Measurement(o.t_ns, o.z, o.R, lm.walls[j], lid, gate2))
        else:
            lid = lm.corner_ids[j]
            corner_match[o.index] = lid
            meas_c.append(Measurement(o.t_ns, o.z, o.R, lm.corners[j], lid, gate2))
    note = (f"joint compatibility search stopped after {config.max_jcbb_nodes} tests; best set "
            f"so far used" if capped else "")
    return Association(tuple(meas_w + meas_c), tuple(wall_match), tuple(corner_match), rejected,
                       tuple(reasons), joint, dof, note)


def _lid(lm: MapLandmarks, kind: str, j: int) -> str:
    return lm.wall_ids[j] if kind == "wall" else lm.corner_ids[j]


def _jcbb(
    obs: list[_Obs], lm: MapLandmarks, x: NDArray[np.float64], P: NDArray[np.float64],
    probability: float, max_nodes: int,
) -> tuple[list[int], float, int, bool]:
    """Joint compatibility branch and bound; returns (landmark per obs or −1, joint NIS, dof,
    whether the node budget ran out)."""
    n = len(obs)
    # Per (obs, candidate): Jacobian row block over the full state and the residual.
    blocks: list[dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]] = []
    for o in obs:
        d: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        for j, _ in o.cands:
            model = lm.walls[j] if o.kind == "wall" else lm.corners[j]
            d[j] = (model.jacobian(x), model.residual(o.z, model.h(x)))
        blocks.append(d)

    best: list[int] = [-1] * n
    best_key = (0, 0.0)  # (pairs, −joint NIS): larger is better
    best_joint = 0.0
    nodes = 0
    capped = False

    def joint_nis(assign: list[int]) -> float:
        rows = [(blocks[k][j], obs[k].R) for k, j in enumerate(assign) if j >= 0]
        H = np.vstack([r[0][0] for r in rows])
        y = np.concatenate([r[0][1] for r in rows])
        S = H @ P @ H.T
        o = 0
        for _, R in rows:
            S[o:o + 2, o:o + 2] += R
            o += 2
        return float(y @ np.linalg.solve(S, y))

    def search(k: int, assign: list[int], pairs: int, jn: float) -> None:
        nonlocal best, best_key, best_joint, nodes, capped
        if k == n:
            key = (pairs, -jn)
            if key > best_key:
                best, best_key, best_joint = list(assign), key, jn
            return
        if pairs + (n - k) < best_key[0] or capped:
            return
        kind = obs[k].kind
        used = {j for kk, j in enumerate(assign) if j >= 0 and obs[kk].kind == kind}
        for j, _ in obs[k].cands:
            if j in used:
                continue
            nodes += 1
            if nodes > max_nodes:
                capped = True
                return
            trial = assign + [j]
            jn_new = joint_nis(trial)
            if jn_new <= chi2_gate(2 * (pairs + 1), probability):
                search(k + 1, trial, pairs + 1, jn_new)
        # Leave obs k unpaired, if a set that large could still win.
        if pairs + (n - k - 1) >= best_key[0]:
            search(k + 1, assign + [-1], pairs, jn)

    search(0, [], 0, 0.0)
    return best, best_joint, 2 * best_key[0], capped


@dataclass(frozen=True, eq=False)
class ResolvedPose(PoseHypothesis):
    """A :class:`PoseHypothesis` chosen by :func:`resolve_symmetric`, with why.

    ``reason`` states the choice; ``flipped`` is true when it is not the fix's ``best``;
    ``prior_nis`` is ``(wrap(ψ − ψ_prior)/σ)²`` of the chosen pose and ``consistent`` whether it
    passes the 1-D χ² gate.
    """

    reason: str = ""
    flipped: bool = False
    prior_nis: float = 0.0
    consistent: bool = True


def resolve_symmetric(
    fix: PoseFix, heading_prior_rad: float, sigma: float,
    probability: float = DEFAULT_GATE_PROBABILITY,
) -> ResolvedPose:
    """Choose among ``fix.best`` and ``fix.alternatives`` the pose nearest the heading prior.

    The cost of a candidate is ``(wrap(ψ − heading_prior_rad)/sigma)²`` (the scan cost breaks
    ties); the choice is never silent: ``reason`` names the candidates and their costs, and
    ``consistent`` is false when even the chosen pose is outside the prior's χ² gate.

    Raises
    ------
    ValueError
        When the fix has no pose, or the prior is not finite with ``sigma > 0``.
    """
    if fix.best is None:
        raise ValueError(f"no pose to resolve: {fix.reason}")
    if not (math.isfinite(heading_prior_rad) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"bad heading prior {heading_prior_rad!r} ± {sigma!r} rad")
    cands = (fix.best, *fix.alternatives)
    costs = [(float(wrap_angle(h.yaw_rad - heading_prior_rad)) / sigma) ** 2 for h in cands]
    k = min(range(len(cands)), key=lambda i: (costs[i], cands[i].cost))
    h = cands[k]
    gate = chi2_gate(1, probability)
    if len(cands) == 1:
        reason = (f"single pose (no alternative); heading prior cost {costs[0]:.1f}")
    else:
        others = ", ".join(f"yaw {math.degrees(c.yaw_rad):.1f}° at {costs[i]:.1f}"
                           for i, c in enumerate(cands) if i != k)
        reason = (f"chose yaw {math.degrees(h.yaw_rad):.1f}° (prior cost {costs[k]:.1f}) over "
                  f"{others} by the heading prior {math.degrees(heading_prior_rad):.1f}° ± "
                  f"{math.degrees(sigma):.1f}°" + ("; differs from the fix's best" if k else ""))
    if costs[k] > gate:
        reason += f"; inconsistent with the prior (cost {costs[k]:.1f} > {gate:.1f})"
    return ResolvedPose(h.x_m, h.y_m, h.yaw_rad, np.array(h.cov, dtype=np.float64), h.cost,
                        h.matched_walls, h.matched_corners, reason, k != 0, costs[k],
                        costs[k] <= gate)
