"""The reference paper's pipeline, Steps 3-8 and the position from the corners.

Kayır & Baydarakçı, "Detecting the borders of a pool-like environment by using scanning sonar data
for AUVs" (``shared/reference/000_76cfad711f74f2e3.txt``), Section 3. Steps 1 (level the vehicle)
and 2 (acquire a turn) happen before this module: its input is one :class:`~sonar.scan.Scan`.

The steps, as implemented here (each is a small public function named after the paper's step):

Step 3: filtering (Eq. 5-6)
    Keep the samples with intensity ``o > f_tr`` (strictly; ``f_tr = 220``), drop the others, and
    (an addition) the near-field ring-down within ``min_range_m`` of the head.
Step 4: orientation correction (Eq. 7-8)
    Rotate by the vehicle yaw ``ψ`` (an input: the autopilot's heading relative to the map) so that
    the data is map-aligned: ``p = R(ψ) p_body``. The paper rotates the bearings ``φ_i``; rotating
    the Cartesian points of Step 5 is the same rotation and also carries the head's mount offset.
    The result is the paper's yaw-corrected frame {R}: origin on the vehicle, axes the map's.
Step 5: real coordinates (Eq. 9)
    **Not** the paper's Eq. 10 (an image mapping that puts the vehicle at sample ``L/2``): every
    kept sample gets its physical range ``r_i = (i + 0.5) T c / 2`` and its ping's bearing, and
    ``p_body = mount_xy + r_i (cos b, sin b)`` (:meth:`Scan.points_body_m`).
Step 6: clustering
    ``sklearn.cluster.KMeans(n_clusters=K, random_state=seed, n_init=n)`` on the points, ``K = 10``.
Step 7: cluster merging
    A cluster ``C_j`` joins class ``Edge_p`` when the angle of its centroid seen from the vehicle,
    ``θ_j = atan2(μ_jy, μ_jx)``, lies in sector ``p``: ``θ_p1 ≤ θ_j < θ_p2``. The sectors are the
    cyclic intervals between consecutive ``sector_edges_deg``.
Step 8: edges and corners (Eq. 11-13, Cases 1 and 2)
    Class centre ``η_p`` (Eq. 11); edge list ``E_p`` = the members seen within
    ``edge_angle_threshold_deg`` of ``η_p``'s bearing (:func:`step8_select_edge_points` states
    this reading); for every pair of classes whose edge-centre angles pass Eq. 13, Case 1 (the mean
    of the points of ``E_p`` and ``E_q`` closer than ``corner_close_m``,
    :func:`step8_case1_close_points`) or else Case 2 (the meeting point of both lists extended
    from their midpoints, :func:`step8_case2_virtual_extension`). Because ``E_p`` keeps the part
    of a wall seen around its centre, Case 1 needs a wall short enough to lie in that cone up to
    the corner; in the paper's set-up both corners come from Case 2.
Position
    Each corner ``c_k`` (yaw-corrected frame, relative to the vehicle) is matched to a map corner
    ``M_a(k)``; the vehicle is ``t = mean_k (M_a(k) − c_k)`` (:func:`position_from_corners`).

Additions to the paper, each for a failure seen on simulated turns: the near-field ring-down
is dropped in Step 3 (``min_range_m``); an edge list must span ``min_edge_span_m`` (a clutter
blob is no edge); two edge lists that run parallel share no corner even when their centres pass
Eq. 13 (one wall split over two sectors), and the corners they both make with a third wall are
merged (``corner_merge_m``); a fix needs two corners (the paper's Section 1) whose implied
positions agree, lie inside the pool and admit one place only.

Reading of Fig. 8 (the figure is not in the text we have): three 120° sectors in the yaw-corrected
frame, ``[−60°, 60°)`` ahead of the vehicle along +x (the "right" wall of the 25 m × 7 m pool seen
from (21, 3)), ``[60°, 180°)`` toward +y (the "top" wall) and ``[180°, 300°) = [−180°, −60°)``
toward −y (the "bottom" wall). The sectors are configurable.

Angles in the yaw-corrected frame follow the map's convention: ``atan2(y, x)``, i.e. clockwise from
+x seen from above in the NED-aligned map frame. All lengths in metres.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from sklearn.cluster import KMeans

from sonar.features import CornerFeature, Extraction, PoseFix, PoseHypothesis
from sonar.geometry import SonarMount, rotation, wrap_angle
from sonar.poolmap import PoolMap
from sonar.scan import Scan

_MAX_ASSIGNMENTS = 200_000
"""Cap on the corner-to-map assignments tried (permutations); beyond it, no fix with a reason."""


@dataclass(frozen=True)
class PaperConfig:
    """Parameters of the paper's pipeline (the paper's symbol in brackets).

    Attributes
    ----------
    threshold
        Step 3 ``f_tr``: keep samples with intensity strictly above it (paper: 220).
    min_range_m
        Step 3 addition: samples nearer than this are dropped. The transducer rings after the
        pulse, saturating the first ~0.1 m of every ping above ``f_tr`` (thousands of points per
        turn, the "white circle in the middle" of the paper's Fig. 4, which the paper reads as the
        vehicle's place rather than data); left in, it forms a cluster at the vehicle whose points
        swamp the class it is merged into. 0.5 m is where the ring-down has reached the noise floor.
    n_clusters
        Step 6 ``K`` (paper: 10).
    kmeans_seed
        ``random_state`` of K-means, so that a scan always gives the same clusters.
    kmeans_n_init
        K-means restarts (the best inertia is kept).
    sector_edges_deg
        Step 7 sector boundaries ``θ_p1, θ_p2, ...`` (deg, yaw-corrected frame), increasing, spanning
        at most 360°; sector ``p`` is ``[e_p, e_p+1)`` and the last one wraps to ``e_0 + 360``.
    edge_angle_threshold_deg
        Step 8 edge-point selection: the largest angle, seen from the vehicle, between the class
        centre ``η_p`` and a point (see :func:`step8_select_edge_points`).
    parallel_tolerance_deg
        Eq. 13 ``|θ_p − θ_q| ≠ 180° k`` with a tolerance: centre angles closer than this to a
        multiple of 180° count as parallel (no corner). Also applied to the edge directions.
    min_edge_points, min_edge_span_m
        An edge list ``E_p`` with fewer points, or spanning less than this along its direction,
        defines no edge. The span test is an addition: the paper's premise is that edge points
        "are located on a line", and a clutter blob (a fish, a few centimetres across) that
        K-means gives a cluster of its own has no direction to extend in Case 2.
    corner_close_m
        Step 8 Case 1: points of ``E_p`` and ``E_q`` closer than this are "in the close neighbourhood".
    max_edge_length_m
        Step 8 Case 2: the virtual extension from each midpoint reaches at most this far (the pool's
        longest edge, 25 m).
    corner_merge_m
        Corners closer than this are one corner seen twice (see :func:`merge_duplicate_corners`).
    min_corners_for_fix
        Corners needed for a position. The paper (Section 1) needs "at least three edges or two
        corner points"; one corner of a rectangle is often unambiguous but a spurious one is not
        detectable, so the default follows the paper.
    max_corner_mismatch_m
        Largest spread (max pairwise distance) of the vehicle positions implied by the matched
        corners; above it the corners are inconsistent and there is no fix. For two corners it is
        the error of their separation (the paper's own was 0.373 m).
    corner_sigma_case1_m, corner_sigma_case2_m
        Isotropic standard deviation (m) given to a Case 1 / Case 2 corner. The paper gives none.
        Documented constants, from the paper's own Table 2 on real data (corner errors 0.06-0.31
        m per coordinate, RMS 0.18 m) rather than from the simulator (RMS ~0.03 m, max 0.095 m
        over 10 seeds), which is cleaner than a real pool: 0.15 m for Case 1 (its bias is bounded
        by ``corner_close_m``), 0.2 m for Case 2 (an extrapolation).
    yaw_sigma_rad
        Standard deviation of the given yaw (an autopilot heading, not estimated here); it enters
        the fix covariance with its lever arm.
    speed_of_sound_m_s
        Speed of sound for the sample ranges (Eq. 14, paper: 1500 m/s).
    """

    threshold: int = 220
    min_range_m: float = 0.5
    n_clusters: int = 10
    kmeans_seed: int = 0
    kmeans_n_init: int = 10
    sector_edges_deg: tuple[float, ...] = (-60.0, 60.0, 180.0)
    edge_angle_threshold_deg: float = 15.0
    parallel_tolerance_deg: float = 30.0
    min_edge_points: int = 10
    min_edge_span_m: float = 0.5
    corner_close_m: float = 0.2
    max_edge_length_m: float = 25.0
    corner_merge_m: float = 0.5
    min_corners_for_fix: int = 2
    max_corner_mismatch_m: float = 1.0
    corner_sigma_case1_m: float = 0.15
    corner_sigma_case2_m: float = 0.2
    yaw_sigma_rad: float = math.radians(2.0)
    speed_of_sound_m_s: float = 1500.0

    def __post_init__(self) -> None:
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold must be in 0..255, got {self.threshold!r}")
        if self.n_clusters < 1 or self.kmeans_n_init < 1:
            raise ValueError(
                f"n_clusters and kmeans_n_init must be >= 1, got {self.n_clusters!r}, "
                f"{self.kmeans_n_init!r}"
            )
        e = np.asarray(self.sector_edges_deg, dtype=np.float64)
        if (
            e.ndim != 1
            or len(e) < 2
            or not np.all(np.isfinite(e))
            or np.any(np.diff(e) <= 0)
            or e[-1] - e[0] > 360.0
        ):
            raise ValueError(
                "sector_edges_deg must be >= 2 finite increasing angles spanning <= 360 deg, "
                f"got {self.sector_edges_deg!r}"
            )
        positive = {
            "edge_angle_threshold_deg": self.edge_angle_threshold_deg,
            "corner_close_m": self.corner_close_m,
            "min_edge_span_m": self.min_edge_span_m,
            "corner_merge_m": self.corner_merge_m,
            "max_edge_length_m": self.max_edge_length_m,
            "max_corner_mismatch_m": self.max_corner_mismatch_m,
            "corner_sigma_case1_m": self.corner_sigma_case1_m,
            "corner_sigma_case2_m": self.corner_sigma_case2_m,
            "speed_of_sound_m_s": self.speed_of_sound_m_s,
        }
        for name, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not 0 < self.parallel_tolerance_deg < 90:
            raise ValueError(
                f"parallel_tolerance_deg must be in (0, 90), got {self.parallel_tolerance_deg!r}"
            )
        if not (math.isfinite(self.min_range_m) and self.min_range_m >= 0):
            raise ValueError(f"min_range_m must be >= 0, got {self.min_range_m!r}")
        if not (math.isfinite(self.yaw_sigma_rad) and self.yaw_sigma_rad >= 0):
            raise ValueError(f"yaw_sigma_rad must be >= 0, got {self.yaw_sigma_rad!r}")
        if self.min_edge_points < 2 or self.min_corners_for_fix < 1:
            raise ValueError(
                f"min_edge_points must be >= 2 and min_corners_for_fix >= 1, got "
                f"{self.min_edge_points!r}, {self.min_corners_for_fix!r}"
            )


@dataclass(frozen=True, eq=False)
class EdgeClass:
    """One Step 7 class ``Edge_p`` and its Step 8 edge list ``E_p`` (yaw-corrected frame).

    Attributes
    ----------
    sector
        Index of the Step 7 sector.
    clusters
        K-means cluster indices merged into the class.
    members_m
        All points of those clusters, ``(n, 2)``.
    centre_m
        Class centre ``η_p`` (Eq. 11), the mean of the members.
    edge_m
        The selected edge points ``E_p``, ``(m, 2)``.
    edge_angle_rad
        ``θ_p = atan2(η_y, η_x)`` of the centre of ``E_p`` (Eq. 12), used by Eq. 13.
    """

    sector: int
    clusters: tuple[int, ...]
    members_m: NDArray[np.float64] = field(repr=False)
    centre_m: NDArray[np.float64]
    edge_m: NDArray[np.float64] = field(repr=False)
    edge_angle_rad: float
    member_ping_index: NDArray[np.intp] = field(repr=False)
    edge_ping_index: NDArray[np.intp] = field(repr=False)

    @property
    def n_edge_points(self) -> int:
        return int(self.edge_m.shape[0])


@dataclass(frozen=True, eq=False)
class PaperCorner:
    """A Step 8 corner (yaw-corrected frame, m, relative to the vehicle).

    ``case`` is 1 (mean of close points) or 2 (meeting of virtual extensions); ``classes`` the
    indices into :attr:`PaperResult.classes` of the edges that meet there (more than two when
    duplicates were merged, see :func:`merge_duplicate_corners`); ``n_points`` the points averaged
    (Case 1) or the points of both edge lists (Case 2).
    """

    xy_m: NDArray[np.float64]
    case: int
    classes: tuple[int, ...]
    n_points: int
    t_ns: int = 0


@dataclass(frozen=True, eq=False)
class PositionCandidate:
    """A corner-to-map assignment: ``map_corners[k]`` is the map corner index of detected corner
    ``k``; ``xy_m`` the implied vehicle position; ``spread_m`` the max pairwise distance between the
    per-corner positions."""

    map_corners: tuple[int, ...]
    xy_m: NDArray[np.float64]
    spread_m: float


@dataclass(frozen=True, eq=False)
class PaperResult:
    """Everything the pipeline computed, for plots and tests.

    Attributes
    ----------
    points_m
        Steps 3-5: kept samples in the yaw-corrected frame, ``(N, 2)``.
    labels, centroids
        Step 6: cluster of every point ``(N,)`` and the centroids ``(K, 2)``; empty when skipped.
    classes
        Steps 7-8: the classes with their edge lists.
    corners
        Step 8 corners (yaw-corrected frame).
    candidates
        Every consistent corner-to-map assignment, best first.
    extraction
        The same corners in the body frame with covariances, and the fix.
    vehicle_xy_m
        Vehicle position in the map frame, or None (see ``reason``).
    reason
        Why there is no fix (empty when there is one); notes on dropped pairs otherwise.
    """

    points_m: NDArray[np.float64] = field(repr=False)
    labels: NDArray[np.intp] = field(repr=False)
    centroids: NDArray[np.float64]
    classes: tuple[EdgeClass, ...]
    corners: tuple[PaperCorner, ...]
    candidates: tuple[PositionCandidate, ...]
    extraction: Extraction
    vehicle_xy_m: NDArray[np.float64] | None
    reason: str = ""

    @property
    def corners_m(self) -> NDArray[np.float64]:
        """Corners as an ``(M, 2)`` array (yaw-corrected frame)."""
        return np.array([c.xy_m for c in self.corners], dtype=np.float64).reshape(-1, 2)

    @property
    def cases(self) -> tuple[int, ...]:
        """Step 8 case (1 or 2) of every corner."""
        return tuple(c.case for c in self.corners)


# --------------------------------------------------------------------------------------------
# Steps 3-5


def step3_filter(
    intensities: NDArray[np.uint8], threshold: int, first_sample: int = 0
) -> NDArray[np.bool_]:
    """Step 3: filtering (Eq. 5-6): the mask of samples kept, ``o_ir > f_tr``.

    Eq. 6 keeps ``|o| > f_tr`` and zeroes ``|o| < f_tr``; a sample equal to ``f_tr`` is dropped.
    Samples before ``first_sample`` (the transducer's near-field ring-down, see
    :attr:`PaperConfig.min_range_m`) are dropped too.
    """
    keep = np.asarray(intensities, dtype=np.int64) > threshold
    keep[:, :first_sample] = False
    return keep


def step4_orientation_correction(
    points_m: NDArray[np.float64], yaw_rad: float
) -> NDArray[np.float64]:
    """Step 4: orientation correction (Eq. 7-8): ``p = R(ψ) p_body``, map-aligned, ``(N, 2)``.

    ``ψ`` is the vehicle yaw relative to the map (clockwise from +x seen from above); ``R`` the
    ordinary 2-D rotation (:func:`sonar.geometry.rotation`). The origin stays on the vehicle.
    """
    return np.asarray(points_m, dtype=np.float64).reshape(-1, 2) @ rotation(yaw_rad).T


def step5_real_coordinates(
    scan: Scan, keep: NDArray[np.bool_], mount: SonarMount, speed_of_sound_m_s: float
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Step 5: real coordinates (Eq. 9) of the kept samples, in the body frame.

    Physically correct ranges instead of the paper's Eq. 10: sample ``i`` is at
    ``r_i = (i + 0.5) T c / 2`` (:meth:`Scan.ranges_m`) along its ping's body bearing, offset by the
    head's mount position (:meth:`Scan.points_body_m`). Returns the points ``(N, 2)`` and the ping
    index of each.
    """
    ping_index, sample_index = np.nonzero(keep)
    ranges = scan.ranges_m(speed_of_sound_m_s)[sample_index]
    return scan.points_body_m(ping_index, ranges, mount), ping_index.astype(np.intp)


# --------------------------------------------------------------------------------------------
# Steps 6-7


def step6_cluster(
    points_m: NDArray[np.float64], n_clusters: int, seed: int, n_init: int = 10
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Step 6: K-means clustering (Eq. 1-2) into ``K`` clusters; returns labels and centroids.

    ``sklearn.cluster.KMeans(n_clusters=K, random_state=seed, n_init=n_init)``: deterministic for a
    seed. The caller ensures at least ``K`` distinct points.
    """
    km = KMeans(n_clusters=n_clusters, random_state=seed, n_init=n_init)
    labels = km.fit_predict(np.asarray(points_m, dtype=np.float64))
    return labels.astype(np.intp), np.asarray(km.cluster_centers_, dtype=np.float64)


def step7_sector_of(angle_rad: NDArray[np.float64], sector_edges_deg: tuple[float, ...]) -> (
    NDArray[np.intp]
):
    """Step 7: the sector of each angle (rad), ``θ_p1 ≤ θ < θ_p2`` on the cyclic sector list.

    Sector ``p`` is ``[e_p, e_p+1)`` for ``p < m − 1``; the last is ``[e_m−1, e_0 + 360°)``. When the
    edges span less than 360° the last sector takes the rest of the circle.
    """
    e = np.asarray(sector_edges_deg, dtype=np.float64)
    a = np.mod(np.degrees(np.asarray(angle_rad, dtype=np.float64)) - e[0], 360.0)
    return (np.searchsorted(e - e[0], a, side="right") - 1).astype(np.intp)


def step7_merge_clusters(
    centroids_m: NDArray[np.float64], sector_edges_deg: tuple[float, ...]
) -> dict[int, tuple[int, ...]]:
    """Step 7: cluster merging: ``{sector: clusters}`` by the centroid angle ``θ_j`` seen from the
    vehicle (the origin), ``θ_j = atan2(μ_jy, μ_jx)``. Sectors with no cluster are left out."""
    c = np.asarray(centroids_m, dtype=np.float64).reshape(-1, 2)
    sectors = step7_sector_of(np.arctan2(c[:, 1], c[:, 0]), sector_edges_deg)
    out: dict[int, tuple[int, ...]] = {}
    for j, s in enumerate(sectors):
        out[int(s)] = (*out.get(int(s), ()), j)
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------------------------
# Step 8


def step8_class_centre(members_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Step 8: class centre ``η_p = (1/|Edge_p|) Σ v_i`` (Eq. 11), the mean of the class members."""
    return np.asarray(members_m, dtype=np.float64).reshape(-1, 2).mean(axis=0)


def step8_select_edge_points(
    members_m: NDArray[np.float64], centre_m: NDArray[np.float64], threshold_rad: float
) -> NDArray[np.bool_]:
    """Step 8: edge-point selection: the mask of class members ``v_i`` added to ``E_p``.

    The paper: "the points forming the same edge within a class will be located on a line. If the
    angle ``θ_p`` between the class center ``η_p`` and a point ``v_i`` in ``Edge_p`` is less than a
    certain threshold value, this point is added to the ``E_p`` edge list, and other points are
    ignored." Our reading: ``θ_p`` is the angle at the vehicle (the origin) between the vectors
    ``η_p`` and ``v_i``, the difference of their bearings, as every ``θ`` of Steps 7-8 is an angle
    seen from the vehicle (Eq. 12)::

        θ_i = |wrap(atan2(v_iy, v_ix) − atan2(η_py, η_px))| < threshold

    It keeps the part of the class seen around its centre's bearing, which lies on the one edge the
    class is about, and drops the points of neighbouring walls that Step 7 merged into the class
    (they are seen toward the sector's ends). No fitting. (The other reading, the direction of the
    segment ``η_p → v_i`` compared with an edge direction, needs a reference direction the paper
    does not give, and fails when merged points pull ``η_p`` off the edge.)
    """
    m = np.asarray(members_m, dtype=np.float64).reshape(-1, 2)
    b = math.atan2(float(centre_m[1]), float(centre_m[0]))
    return np.asarray(np.abs(wrap_angle(np.arctan2(m[:, 1], m[:, 0]) - b)) < threshold_rad)


def step8_parallel(theta_p_rad: float, theta_q_rad: float, tolerance_rad: float) -> bool:
    """Eq. 13 with a tolerance: true when ``|θ_p − θ_q|`` is within ``tolerance`` of ``180° k``."""
    d = abs(float(wrap_angle(theta_p_rad - theta_q_rad)))
    return d < tolerance_rad or d > math.pi - tolerance_rad


def step8_case1_close_points(
    edge_p_m: NDArray[np.float64], edge_q_m: NDArray[np.float64], close_m: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]] | None:
    """Step 8 Case 1: points of ``E_p`` and ``E_q`` in each other's close neighbourhood.

    The points of ``E_p`` within ``close_m`` (Euclidean) of some point of ``E_q``, and those of
    ``E_q`` within ``close_m`` of ``E_p``: "the average of these points is calculated as the corner
    point". Returns ``(corner, mask_p, mask_q)``, or None when no pair is that close.
    """
    p = np.asarray(edge_p_m, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(edge_q_m, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0 or len(q) == 0:
        return None
    dp, _ = cKDTree(q).query(p, k=1, distance_upper_bound=close_m)
    dq, _ = cKDTree(p).query(q, k=1, distance_upper_bound=close_m)
    mp, mq = np.isfinite(dp), np.isfinite(dq)
    if not mp.any():
        return None
    return np.concatenate([p[mp], q[mq]]).mean(axis=0), mp, mq


def edge_midpoint_and_direction(
    edge_m: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Midpoint (the mean) of an edge list and its direction (unit principal axis of the points)."""
    e = np.asarray(edge_m, dtype=np.float64).reshape(-1, 2)
    mid = e.mean(axis=0)
    _, _, vt = np.linalg.svd(e - mid, full_matrices=False)
    return mid, vt[0]


def edge_span_m(edge_m: NDArray[np.float64]) -> float:
    """Extent (m) of an edge list along its direction (max − min of the projections)."""
    e = np.asarray(edge_m, dtype=np.float64).reshape(-1, 2)
    if len(e) < 2:
        return 0.0
    mid, u = edge_midpoint_and_direction(e)
    s = (e - mid) @ u
    return float(s.max() - s.min())


def step8_case2_virtual_extension(
    edge_p_m: NDArray[np.float64],
    edge_q_m: NDArray[np.float64],
    max_edge_length_m: float,
    parallel_tolerance_rad: float,
) -> NDArray[np.float64] | None:
    """Step 8 Case 2: the meeting point of the two edge lists extended virtually.

    "The ``E_p`` and ``E_q`` edge lists are virtually extended by additional points starting from
    their midpoints up to the maximum pool edge length": each list is extended from its midpoint
    ``m`` (mean) along its direction ``u`` (principal axis) to ``m + s u``, ``|s| ≤ L_max``. The
    corner is where the two extensions meet, the limit of the paper's virtual points as their
    spacing goes to zero: ``m_p + s u_p = m_q + t u_q`` with ``|s|, |t| ≤ L_max``. Returns None when
    the directions are within ``parallel_tolerance`` of parallel or the extensions do not reach.
    """
    mp, up = edge_midpoint_and_direction(edge_p_m)
    mq, uq = edge_midpoint_and_direction(edge_q_m)
    cross = up[0] * uq[1] - up[1] * uq[0]
    if abs(cross) < math.sin(parallel_tolerance_rad):
        return None
    a = np.column_stack([up, -uq])
    s, t = np.linalg.solve(a, mq - mp)
    if abs(s) > max_edge_length_m or abs(t) > max_edge_length_m:
        return None
    return np.asarray(mp + s * up, dtype=np.float64)


def merge_duplicate_corners(corners: list[PaperCorner], merge_m: float) -> list[PaperCorner]:
    """One corner for each group of corners closer than ``merge_m`` to each other (an addition).

    When one wall is split over two sectors, both halves meet the next wall at the same corner;
    the group's mean replaces them (case 1 if any member is case 1), so that the position step
    does not try to match one corner twice. Groups are the connected components of the
    ``distance < merge_m`` graph.
    """
    if len(corners) < 2:
        return list(corners)
    xy = np.array([c.xy_m for c in corners])
    group = list(range(len(corners)))
    for a, b in itertools.combinations(range(len(corners)), 2):
        if np.linalg.norm(xy[a] - xy[b]) < merge_m:
            ga, gb = group[a], group[b]
            group = [ga if g == gb else g for g in group]
    out: list[PaperCorner] = []
    for g in dict.fromkeys(group):
        members = [c for c, k in zip(corners, group, strict=True) if k == g]
        if len(members) == 1:
            out.append(members[0])
            continue
        out.append(PaperCorner(
            xy_m=np.mean([c.xy_m for c in members], axis=0),
            case=min(c.case for c in members),
            classes=tuple(sorted({i for c in members for i in c.classes})),
            n_points=sum(c.n_points for c in members),
            t_ns=int(round(np.mean([c.t_ns for c in members]))),
        ))
    return out


# --------------------------------------------------------------------------------------------
# Position


def position_from_corners(
    corners_m: NDArray[np.float64], pool: PoolMap, max_mismatch_m: float
) -> tuple[tuple[PositionCandidate, ...], str]:
    """Vehicle position from corners in the yaw-corrected frame and the known map.

    Every injective assignment ``a`` of the detected corners ``c_k`` to the map's convex corners
    ``M`` (corners seen from inside are convex) implies per-corner positions ``t_k = M_a(k) − c_k``
    and the position ``t = mean_k t_k``. An assignment is a candidate when every ``t_k`` lies inside
    the pool polygon and their spread (max pairwise distance) is at most ``max_mismatch_m``.
    Returns the candidates sorted by spread (best first) and a reason when there are none. The
    choice between several candidates is left to the caller.
    """
    c = np.asarray(corners_m, dtype=np.float64).reshape(-1, 2)
    if len(c) == 0:
        return (), "no corner"
    convex = [k.index for k in pool.corners if k.convex]
    if len(c) > len(convex):
        return (), f"{len(c)} corners detected but the map has only {len(convex)} convex corners"
    n_perm = math.perm(len(convex), len(c))
    if n_perm > _MAX_ASSIGNMENTS:
        return (), f"{n_perm} corner assignments to try, more than the cap {_MAX_ASSIGNMENTS}"
    xy = pool.polygon_m
    out: list[PositionCandidate] = []
    best_spread = math.inf
    n_inside = 0
    for perm in itertools.permutations(convex, len(c)):
        t = xy[list(perm)] - c
        if not np.all(pool.contains(t)):
            continue
        n_inside += 1
        spread = float(np.max(np.linalg.norm(t[:, None] - t[None], axis=-1)))
        best_spread = min(best_spread, spread)
        if spread <= max_mismatch_m:
            out.append(PositionCandidate(tuple(perm), t.mean(axis=0), spread))
    out.sort(key=lambda k: k.spread_m)
    if out:
        return tuple(out), ""
    if n_inside == 0:
        return (), "no assignment of the corners to the map puts the vehicle inside the pool"
    return (), (
        f"inconsistent corners: best spread of implied positions {best_spread:.3f} m > "
        f"{max_mismatch_m} m"
    )


def locate_vehicle(
    corners_m: NDArray[np.float64], pool: PoolMap, config: PaperConfig
) -> tuple[tuple[PositionCandidate, ...], NDArray[np.float64] | None, str]:
    """The vehicle position (map frame) from the Step 8 corners, or None with the reason.

    Needs ``min_corners_for_fix`` corners and consistent candidates
    (:func:`position_from_corners`). When candidates at distinct places (further apart than
    ``max_corner_mismatch_m``) remain, the corners alone cannot tell where the vehicle is: no fix,
    the places are named in the reason and all candidates returned.
    """
    c = np.asarray(corners_m, dtype=np.float64).reshape(-1, 2)
    if len(c) < config.min_corners_for_fix:
        return (), None, f"{len(c)} corner(s) found, {config.min_corners_for_fix} needed"
    candidates, reason = position_from_corners(c, pool, config.max_corner_mismatch_m)
    if not candidates:
        return (), None, reason
    best = candidates[0]
    distinct = [k for k in candidates[1:]
                if np.linalg.norm(k.xy_m - best.xy_m) > config.max_corner_mismatch_m]
    if distinct:
        places = ", ".join(f"({k.xy_m[0]:.2f}, {k.xy_m[1]:.2f})" for k in (best, *distinct))
        return candidates, None, f"ambiguous: the corners fit the map at {places}"
    return candidates, best.xy_m, ""


# --------------------------------------------------------------------------------------------
# The pipeline


def _empty_result(points_m: NDArray[np.float64], points_body_m: NDArray[np.float64],
                  reason: str) -> PaperResult:
    return PaperResult(
        points_m=points_m,
        labels=np.zeros(0, dtype=np.intp),
        centroids=np.zeros((0, 2)),
        classes=(),
        corners=(),
        candidates=(),
        extraction=Extraction(points_m=points_body_m, reason=reason),
        vehicle_xy_m=None,
        reason=reason,
    )


def run_paper_pipeline(
    scan: Scan,
    mount: SonarMount,
    pool: PoolMap,
    yaw_rad: float,
    config: PaperConfig = PaperConfig(),  # noqa: B008 (frozen, so a shared default is safe)
) -> PaperResult:
    """Run Steps 3-8 on one scan and locate the vehicle in ``pool``.

    Parameters
    ----------
    scan
        One turn (or sector) of pings; the vehicle is assumed still during it (no de-skew).
    mount
        Head mount on the vehicle.
    pool
        The known map (map frame).
    yaw_rad
        Vehicle yaw relative to the map (rad), for Step 4; it is not estimated.
    config
        Parameters.

    Returns
    -------
    PaperResult
        All intermediates; ``extraction`` holds the corners in the **body** frame
        (``c_body = R(ψ)ᵀ c``) and ``fix`` the map-frame pose ``(t, ψ)``, or None with the reason.

    Notes
    -----
    Covariances (the paper gives none). A corner gets ``σ² I`` with ``σ = corner_sigma_case1_m``
    or ``corner_sigma_case2_m``, documented constants (see :class:`PaperConfig`). The fix is
    ``t = mean_k (M_k − R(ψ) c_k)``; with ``n`` matched corners treated as independent and the
    given yaw's variance ``σ_ψ²``::

        Σ_t = mean_k(σ_k²) / n · I + σ_ψ² g gᵀ,   g = ∂t/∂ψ = −J c̄,   J = [[0, −1], [1, 0]]
        cov(t, ψ) = σ_ψ² g,   var(ψ) = σ_ψ²

    with ``c̄`` the mean corner in the yaw-corrected frame.

    A fix is reported only with at least ``min_corners_for_fix`` corners whose implied positions
    agree (:func:`position_from_corners`) and exactly one distinct candidate position; otherwise
    ``vehicle_xy_m`` is None and ``reason`` says why. Nothing here raises on bad data.
    """
    if not math.isfinite(yaw_rad):
        return _empty_result(np.zeros((0, 2)), np.zeros((0, 2)),
                             f"yaw_rad is not finite: {yaw_rad!r}")
    if scan.n_pings == 0:
        return _empty_result(np.zeros((0, 2)), np.zeros((0, 2)), "the scan has no pings")
    body, ping_index = paper_points(scan, mount, config)
    return paper_features(scan, body, ping_index, pool, yaw_rad, config)


def paper_points(
    scan: Scan, mount: SonarMount, config: PaperConfig = PaperConfig()  # noqa: B008 (frozen)
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Steps 3 and 5 (threshold, real coordinates): the kept samples in the body frame and their
    ping index. Row by row, so it can run as each ping arrives."""
    c_s = config.speed_of_sound_m_s
    first = int(np.searchsorted(scan.ranges_m(c_s), config.min_range_m))
    keep = step3_filter(scan.intensities, config.threshold, first)  # Step 3
    return step5_real_coordinates(scan, keep, mount, c_s)  # Step 5


def paper_features(
    scan: Scan,
    body: NDArray[np.float64],
    ping_index: NDArray[np.intp],
    pool: PoolMap,
    yaw_rad: float,
    config: PaperConfig = PaperConfig(),  # noqa: B008 (frozen)
) -> PaperResult:
    """Steps 4 and 6-8 and the position, on the body-frame points of :func:`paper_points`."""
    pts = step4_orientation_correction(body, yaw_rad)  # Step 4 (same rotation, on points)
    n_distinct = len(np.unique(np.round(pts, 9), axis=0)) if len(pts) else 0
    if n_distinct < config.n_clusters:
        return _empty_result(
            pts,
            body,
            f"{n_distinct} distinct points above the threshold {config.threshold}, fewer than "
            f"K = {config.n_clusters}",
        )

    labels, centroids = step6_cluster(pts, config.n_clusters, config.kmeans_seed,
                                      config.kmeans_n_init)  # Step 6
    merged = step7_merge_clusters(centroids, config.sector_edges_deg)  # Step 7

    notes: list[str] = []
    classes: list[EdgeClass] = []
    thr = math.radians(config.edge_angle_threshold_deg)
    for sector, clusters in merged.items():  # Step 8: edges
        in_class = np.isin(labels, clusters)
        members = pts[in_class]
        eta = step8_class_centre(members)
        sel = step8_select_edge_points(members, eta, thr)
        edge = members[sel]
        centre_e = edge.mean(axis=0) if len(edge) else eta
        classes.append(
            EdgeClass(
                sector=sector,
                clusters=clusters,
                members_m=members,
                centre_m=eta,
                edge_m=edge,
                edge_angle_rad=math.atan2(centre_e[1], centre_e[0]),  # Eq. 12
                member_ping_index=ping_index[in_class],
                edge_ping_index=ping_index[in_class][sel],
            )
        )

    usable: list[int] = []
    for i, k in enumerate(classes):
        if k.n_edge_points < config.min_edge_points:
            notes.append(f"class {i} (sector {k.sector}) has {k.n_edge_points} edge points")
        elif (span := edge_span_m(k.edge_m)) < config.min_edge_span_m:
            notes.append(f"class {i} (sector {k.sector}): edge spans {span:.2f} m only")
        else:
            usable.append(i)

    tol = math.radians(config.parallel_tolerance_deg)
    corners: list[PaperCorner] = []
    for i, j in itertools.combinations(usable, 2):  # Step 8: corners
        p, q = classes[i], classes[j]
        if step8_parallel(p.edge_angle_rad, q.edge_angle_rad, tol):  # Eq. 13
            continue
        _, up = edge_midpoint_and_direction(p.edge_m)
        _, uq = edge_midpoint_and_direction(q.edge_m)
        # Guard beyond Eq. 13: two halves of one wall split by a sector edge pass Eq. 13 (their
        # centres are apart) yet run parallel and share no corner.
        if abs(up[0] * uq[1] - up[1] * uq[0]) < math.sin(tol):
            notes.append(f"classes {i}, {j}: edges parallel, no corner")
            continue
        case1 = step8_case1_close_points(p.edge_m, q.edge_m, config.corner_close_m)
        if case1 is not None:
            xy, mp, mq = case1
            t_used = np.concatenate([p.edge_ping_index[mp], q.edge_ping_index[mq]])
            corners.append(PaperCorner(xy, 1, (i, j), int(mp.sum() + mq.sum()),
                                       _mean_t_ns(scan, t_used)))
            continue
        xy2 = step8_case2_virtual_extension(p.edge_m, q.edge_m, config.max_edge_length_m, tol)
        if xy2 is None:
            notes.append(f"classes {i}, {j}: virtual extensions do not meet")
            continue
        t_used = np.concatenate([p.edge_ping_index, q.edge_ping_index])
        corners.append(PaperCorner(xy2, 2, (i, j), p.n_edge_points + q.n_edge_points,
                                   _mean_t_ns(scan, t_used)))

    corners = merge_duplicate_corners(corners, config.corner_merge_m)
    corners_m = np.array([c.xy_m for c in corners]).reshape(-1, 2)
    sigmas = np.array([config.corner_sigma_case1_m if c.case == 1 else config.corner_sigma_case2_m
                       for c in corners])
    r_back = rotation(yaw_rad).T
    features = tuple(
        CornerFeature(r_back @ c.xy_m, s**2 * np.eye(2), (), c.t_ns)
        for c, s in zip(corners, sigmas, strict=True)
    )

    fix: PoseFix | None = None
    candidates, vehicle, reason = locate_vehicle(corners_m, pool, config)
    if vehicle is not None:
        cov = _fix_covariance(corners_m, sigmas, config.yaw_sigma_rad)
        best = candidates[0]
        hyp = PoseHypothesis(float(vehicle[0]), float(vehicle[1]), float(yaw_rad), cov,
                             cost=best.spread_m, matched_corners=best.map_corners)
        fix = PoseFix(hyp)
    notes_txt = ""
    if vehicle is None:  # the reason, then what Step 8 dropped on the way
        notes_txt = "; ".join([f"{reason} ({len(usable)} usable edge(s))", *notes])
    extraction = Extraction(walls=(), corners=features, points_m=body, fix=fix, reason=notes_txt)
    return PaperResult(
        points_m=pts,
        labels=labels,
        centroids=centroids,
        classes=tuple(classes),
        corners=tuple(corners),
        candidates=candidates,
        extraction=extraction,
        vehicle_xy_m=vehicle,
        reason=notes_txt,
    )


def _mean_t_ns(scan: Scan, ping_index: NDArray[np.intp]) -> int:
    if len(ping_index) == 0:
        return 0
    return int(np.round(np.mean(scan.t_ns[ping_index].astype(np.float64))))


def _fix_covariance(
    corners_m: NDArray[np.float64], sigmas_m: NDArray[np.float64], yaw_sigma_rad: float
) -> NDArray[np.float64]:
    """3×3 covariance of ``(x, y, ψ)`` for ``t = mean_k(M_k − R(ψ) c_k)`` (see the pipeline)."""
    n = len(corners_m)
    c_bar = corners_m.mean(axis=0)
    g = -np.array([-c_bar[1], c_bar[0]])  # ∂t/∂ψ = −∂(R c)/∂ψ = −J c̄
    var_psi = yaw_sigma_rad**2
    cov = np.zeros((3, 3))
    cov[:2, :2] = float(np.mean(sigmas_m**2)) / n * np.eye(2) + var_psi * np.outer(g, g)
    cov[:2, 2] = cov[2, :2] = var_psi * g
    cov[2, 2] = var_psi
    return cov
