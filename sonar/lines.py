"""Robust wall lines and corners with covariance from one sonar sweep.

The pipeline has three stages, each pure and each usable alone.

Detection (per beam, streaming)
-------------------------------
Each ping is one beam of ``S`` samples. Beyond the blanking range (the transducer ring-down) the
beam's own noise floor ``f`` and spread ``σ`` are estimated robustly,

    f = median(x),      σ = max(σ_min, (q75(x) − q25(x)) / 1.349)

(the inter-quartile range of Gaussian noise is 1.349 σ), so that the threshold follows the gain and
the water of that beam instead of one global value. The wall is the **first strong return**: the
first run of ``min_echo_samples`` samples above

    θ = max(f + k σ,  min_strength,  f + ρ (max(x) − f))

(``ρ`` = ``relative_strength`` skips diffuse floor and surface returns that are much weaker than the
beam's strongest echo). Its range is the **leading edge**: the echo is box-smoothed over about one
pulse length (speckle), and the edge is where it first comes within ``edge_drop_db`` (6 dB, half
amplitude) of its smoothed peak, interpolated linearly between samples.

Why the leading edge of the first return: the 25° vertical beam smears a wall echo outward (its
tail reaches ``d / cos 12.5°``) and multipath ghosts arrive later than the direct echo, so the
earliest strong energy is the wall itself. Why 6 dB below the peak and not half-way in counts: the
display is logarithmic (~5 counts per dB), so half-way from floor to peak in counts is ~24 dB down,
deep in the skirt of the 2° horizontal beam. At incidence ``i`` that skirt reaches the wall
``r tan i · Δφ`` earlier than the beam axis does, a bias of several centimetres at 30° (measured
on the simulator: −4 cm at 20–30°). The 6 dB edge is biased too, by less, and the bias is
smooth enough to undo when the incidence is known (from the map at the estimated pose):
:func:`incidence_corrected_range_m` (simulated, 15 702 echoes of 11 runs, medians at 2–4 m:
+1.1 cm at 0–15°, −1.8 at 30–45°, −4.6 at 45–60°, −9 at 60–68°; corrected, within ±1 cm in
every cell of range 1–15 m and incidence up to 68°).

Lines (per sweep)
-----------------
Echo points ``p_k`` (body frame, :meth:`sonar.scan.Scan.points_body_m`) are grouped into walls by
sequential RANSAC: each round draws ``H`` point pairs at once (half of them near each other in ping
order, where two points most likely lie on the same wall), scores every hypothesis on every point
in one array operation with the MSAC cost ``Σ min(r², τ²)``, refines the best one by total least
squares on its inliers (twice, tightening the inlier band to ``3σ``), splits the inliers at gaps
along the line and removes them. Near-collinear walls are merged at the end.

The total-least-squares line through ``N`` points with centroid ``c``, direction ``u`` and normal
``n(α) = (cos α, sin α)`` is ``n·p = d``, ``d = n·c ≥ 0``. With the residual variance
``σ² = Σ r² / (N − 2)`` and the spread ``S = Σ ((p − c)·u)²`` the standard line-fit covariance is
``var(δ) = σ²/N`` for the offset at the centroid and ``var(α) = σ²/S``, independent. Moved to the
origin, ``d = n(α)·c + δ``, so with ``t(α) = (−sin α, cos α)``::

    J = [[1, t·c], [0, 1]],     cov(d, α) = J diag(σ²/N, σ²/S) Jᵀ

Corners
-------
Two walls whose normals differ by at least ``min_corner_angle_rad`` (and by at most 180° minus it)
meet at ``p = A⁻¹ (d1, d2)``, ``A = [n(α1); n(α2)]``. The intersection is kept as a corner when it
lies at an end of both walls' observed extents (within ``corner_extension_m`` beyond it, since a
corner is often beyond the sonar's range: in the paper's set-up both are at ≥ 5 m with a 5 m range,
and at most ``corner_end_fraction`` of a wall's inliers beyond it) and each wall lies on the
vehicle's side of the other (a convex corner seen from inside). Its
covariance comes from the Jacobian of ``p`` in ``(d1, α1, d2, α2)``::

    ∂p/∂d_k = A⁻¹ e_k,      ∂p/∂α_k = −A⁻¹ e_k (t(α_k)·p)

with the two walls independent (their points are disjoint).

The single-shot pose fix from these features lives in :mod:`sonar.posefix` and is re-exported here
as :func:`pose_fix`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sonar.errors import ScanError
from sonar.features import CornerFeature, Extraction, WallFeature
from sonar.geometry import DEFAULT_SPEED_OF_SOUND_M_S, SonarMount
from sonar.posefix import PoseFixConfig, pose_fix
from sonar.scan import Scan

__all__ = [
    "BeamDetections",
    "LineConfig",
    "PoseFixConfig",
    "corner_jacobian",
    "detect_ping",
    "detect_scan",
    "extract_features",
    "fit_line_tls",
    "incidence_corrected_range_m",
    "intersect_walls",
    "pose_fix",
]

_IQR_TO_SIGMA = 1.0 / 1.349


@dataclass(frozen=True)
class LineConfig:
    """Settings of the robust extractor (defaults suit a Ping360 in a pool at 5–20 m range).

    Detection
    ---------
    blanking_m
        Samples nearer than this are ignored (transducer ring-down; a Ping360 saturates the first
        ~0.2 m) (m).
    detect_k
        Noise-adaptive factor: an echo must exceed the beam's floor by ``detect_k`` robust sigmas.
    min_strength
        Absolute minimum echo strength (uint8 counts).
    relative_strength
        An echo must also reach this fraction of the way from the floor to the beam's strongest
        sample; skips diffuse floor/surface returns well below the wall echo. 0 disables it.
    min_noise_sigma
        Floor on the robust noise sigma (counts): uint8 noise often has a zero inter-quartile range.
    min_echo_samples
        Consecutive samples above the threshold that make a return (rejects single-sample spikes;
        a Ping360 pulse spans several samples).
    smooth_samples
        Box smoothing (samples, about one pulse length) of the echo before its edge is located;
        tames the speckle.
    edge_drop_db, display_counts_per_db
        The leading edge is where the smoothed echo first comes within ``edge_drop_db`` of its
        peak (−6 dB: half amplitude), on a display of ``display_counts_per_db`` counts per dB
        (a Ping360 spreads about 50 dB over 0..255). Never below half-way from floor to peak.
    peak_window_m
        How far beyond the first crossing the peak of that return is searched (m).
    edge_search_m
        How far before the first crossing the leading-edge crossing may lie (m).

    Lines
    -----
    ransac_hypotheses
        Line hypotheses drawn per RANSAC round (all scored in one array operation).
    ransac_inlier_m
        Inlier band of a RANSAC hypothesis (m).
    refine_min_inlier_m, refine_sigmas
        After a TLS fit the band tightens to ``clip(refine_sigmas·σ, refine_min_inlier_m,
        ransac_inlier_m)``.
    min_inliers
        Fewest points of a wall (per gap-free segment).
    max_walls
        Most RANSAC rounds (walls) per sweep.
    min_pair_separation_m
        Two points closer than this do not define a hypothesis (m).
    local_pair_max_offset
        Half the pairs join points at most this many pings apart.
    max_gap_m
        Inliers farther apart than this along a line start a new segment (m).
    merge_angle_rad, merge_distance_m
        Walls closer than both tolerances in ``(α, d)`` are refitted as one.
    min_sigma_m
        Floor on a wall's residual sigma (m), so that a perfect fit does not claim infinite
        precision (range quantisation is ~4 mm at 5 m).

    Corners
    -------
    min_corner_angle_rad
        Smallest angle between two walls that makes a corner.
    corner_extension_m
        How far beyond a wall's observed end its corner may lie (m).
    corner_end_fraction
        Largest fraction of a wall's inliers that may lie beyond its corner (stray points past a
        corner are tolerated; lines that cross mid-way do not make a corner).

    seed
        Seed of the default RNG when ``extract_features`` gets none (results are reproducible).
    """

    blanking_m: float = 0.3
    detect_k: float = 4.0
    min_strength: float = 30.0
    relative_strength: float = 0.3
    min_noise_sigma: float = 1.0
    min_echo_samples: int = 3
    smooth_samples: int = 5
    edge_drop_db: float = 6.0
    display_counts_per_db: float = 5.1
    peak_window_m: float = 0.15
    edge_search_m: float = 0.1
    ransac_hypotheses: int = 128
    ransac_inlier_m: float = 0.08
    refine_min_inlier_m: float = 0.02
    refine_sigmas: float = 3.0
    min_inliers: int = 12
    max_walls: int = 8
    min_pair_separation_m: float = 0.3
    local_pair_max_offset: int = 25
    max_gap_m: float = 0.6
    merge_angle_rad: float = math.radians(3.0)
    merge_distance_m: float = 0.1
    min_sigma_m: float = 0.003
    min_corner_angle_rad: float = math.radians(30.0)
    corner_extension_m: float = 2.5
    corner_end_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        positive = {
            "detect_k": self.detect_k,
            "min_noise_sigma": self.min_noise_sigma,
            "edge_drop_db": self.edge_drop_db,
            "display_counts_per_db": self.display_counts_per_db,
            "peak_window_m": self.peak_window_m,
            "ransac_inlier_m": self.ransac_inlier_m,
            "refine_min_inlier_m": self.refine_min_inlier_m,
            "refine_sigmas": self.refine_sigmas,
            "max_gap_m": self.max_gap_m,
            "min_sigma_m": self.min_sigma_m,
        }
        non_negative = {
            "blanking_m": self.blanking_m,
            "min_strength": self.min_strength,
            "edge_search_m": self.edge_search_m,
            "min_pair_separation_m": self.min_pair_separation_m,
            "merge_angle_rad": self.merge_angle_rad,
            "merge_distance_m": self.merge_distance_m,
            "corner_extension_m": self.corner_extension_m,
        }
        for name, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"LineConfig.{name} must be positive and finite, got {v!r}")
        for name, v in non_negative.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"LineConfig.{name} must be ≥ 0 and finite, got {v!r}")
        if not 0.0 <= self.relative_strength < 1.0:
            raise ValueError(f"LineConfig.relative_strength must be in [0, 1), got "
                             f"{self.relative_strength!r}")
        if not 0.0 <= self.corner_end_fraction < 0.5:
            raise ValueError(f"LineConfig.corner_end_fraction must be in [0, 0.5), got "
                             f"{self.corner_end_fraction!r}")
        if not 0.0 < self.min_corner_angle_rad < math.pi / 2:
            raise ValueError(f"LineConfig.min_corner_angle_rad must be in (0, π/2), got "
                             f"{self.min_corner_angle_rad!r}")
        ints = {
            "min_echo_samples": (self.min_echo_samples, 1),
            "smooth_samples": (self.smooth_samples, 1),
            "ransac_hypotheses": (self.ransac_hypotheses, 1),
            "min_inliers": (self.min_inliers, 3),
            "max_walls": (self.max_walls, 1),
            "local_pair_max_offset": (self.local_pair_max_offset, 2),
        }
        for name, (v, lo) in ints.items():
            if v < lo:
                raise ValueError(f"LineConfig.{name} must be ≥ {lo}, got {v!r}")


@dataclass(frozen=True, eq=False)
class BeamDetections:
    """The first strong return of every ping of a scan.

    Attributes
    ----------
    range_m
        Leading-edge range of the return (m), ``nan`` where a ping has none; shape ``(n,)``.
    strength
        Peak of that return (uint8 counts, ``nan`` where none).
    noise_floor, noise_sigma
        The beam's robust noise floor and spread (counts) beyond the blanking range.
    """

    range_m: NDArray[np.float64]
    strength: NDArray[np.float64]
    noise_floor: NDArray[np.float64]
    noise_sigma: NDArray[np.float64]

    @property
    def n_echoes(self) -> int:
        """How many pings have a return."""
        return int(np.count_nonzero(np.isfinite(self.range_m)))


# --------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------


def _detect_rows(
    x: NDArray[np.uint8], ranges_m: NDArray[np.float64], cfg: LineConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Detection of every row of ``x`` ``(n, S)``; one code path serves one ping and a scan.

    Written as few whole-array operations as possible: one ping (a 1-row call) must stay in the
    tens of microseconds.
    """
    n, s_all = x.shape
    rng_out = np.full(n, np.nan)
    strength = np.full(n, np.nan)
    b0 = int(np.searchsorted(ranges_m, cfg.blanking_m))
    m = s_all - b0
    k_run = cfg.min_echo_samples
    if n == 0 or m < max(4, k_run + 1):
        return rng_out, strength, np.full(n, np.nan), np.full(n, np.nan)
    xs = x[:, b0:]
    # The median and both quartiles of each uint8 row, as order statistics read off the rows'
    # cumulative histograms: the same values as np.partition's, 4x faster on a sector's rows
    # (0.17 vs 0.72 ms for 50 x 1150).
    cols = [(m - 1) // 2, m // 2, (m - 1) // 4, (3 * (m - 1)) // 4]
    cum = np.bincount((xs + (np.arange(n) * 256)[:, None]).ravel(),
                      minlength=n * 256).reshape(n, 256).cumsum(axis=1)
    pf = np.stack([(cum > c).argmax(axis=1) for c in cols], axis=1).astype(np.float64)
    floor = 0.5 * (pf[:, 0] + pf[:, 1])
    sigma = np.maximum((pf[:, 3] - pf[:, 2]) * _IQR_TO_SIGMA, cfg.min_noise_sigma)
    top = xs.max(axis=1).astype(np.float64)
    thr = np.maximum(floor + cfg.detect_k * sigma, floor + cfg.relative_strength * (top - floor))
    np.maximum(thr, cfg.min_strength, out=thr)
    above = xs > thr[:, None]
    n_run = m - k_run + 1
    run = above[:, :n_run] & above[:, 1 : n_run + 1] if k_run > 1 else above[:, :n_run]
    for k in range(2, k_run):
        run &= above[:, k : n_run + k]
    first_all = np.argmax(run, axis=1)  # first sample (from b0) of the first strong run
    fi = np.flatnonzero(run[np.arange(n), first_all])
    if fi.size == 0:
        return rng_out, strength, floor, sigma
    f = first_all[fi]
    dr = float(ranges_m[-1] - ranges_m[0]) / (s_all - 1)
    w_peak = max(k_run, int(math.ceil(cfg.peak_window_m / dr)))
    w_back = int(math.ceil(cfg.edge_search_m / dr)) + 1
    box = cfg.smooth_samples
    hs = box // 2
    span = w_back + w_peak
    # Samples around the first strong run: w_back before it, w_peak from it, hs of margin.
    pos = f[:, None] + np.arange(-w_back - hs, w_peak + hs)
    np.clip(pos, 0, m - 1, out=pos)
    raw = xs[fi[:, None], pos]
    # Box smoothing over about one pulse length tames the speckle before the edge is located:
    # sm[:, q] is the mean of the box centred on sample f − w_back + q (from b0).
    cs = np.zeros((fi.size, raw.shape[1] + 1))
    np.cumsum(raw, axis=1, dtype=np.float64, out=cs[:, 1:])
    sm = (cs[:, box : box + span] - cs[:, :span]) * (1.0 / box)
    ri = np.arange(fi.size)
    ip = w_back + np.argmax(sm[:, w_back:], axis=1)
    peak_sm = sm[ri, ip]
    drop = cfg.edge_drop_db * cfg.display_counts_per_db
    level = np.maximum(peak_sm - drop, 0.5 * (floor[fi] + peak_sm))
    # The leading edge: the last smoothed sample below the level before the peak, not before b0.
    q = np.arange(span)
    lo_q = np.maximum(w_back - f, 0)
    below = (sm < level[:, None]) & (q < ip[:, None]) & (q >= lo_q[:, None])
    jr = np.argmax(below[:, ::-1], axis=1)
    has = below[ri, span - 1 - jr]
    j = np.where(has, span - 1 - jr, lo_q)
    v0, v1 = sm[ri, j], sm[ri, np.minimum(j + 1, span - 1)]
    frac = np.where(has, (level - v0) / np.where(has, v1 - v0, 1.0), 0.0)
    i0 = np.minimum(f - w_back + j + b0, s_all - 2)
    # No sample below the level before the peak: the return was already high where the blanked
    # zone ends, so its leading edge cannot be seen. That is what a ring-down tail longer than the
    # blanking looks like (the in-air recording: every beam "echoes" at the blanking range, and
    # those points make a false pool around the head), so it is no echo.
    ok = fi[has]
    rng_out[ok] = (ranges_m[i0] + frac * (ranges_m[i0 + 1] - ranges_m[i0]))[has]
    strength[ok] = raw[:, hs + w_back : hs + span].max(axis=1)[has]
    return rng_out, strength, floor, sigma


def _detect_one(
    x: NDArray[np.uint8], ranges_m: NDArray[np.float64], cfg: LineConfig
) -> tuple[float, float]:
    """:func:`_detect_rows` for one ping, step for step, in scalars where the rows version uses
    per-row arrays (a 1-row call of the rows version costs ~100 µs in call overheads alone).
    Every value is computed by the same floating-point operations in the same order, so the two
    agree exactly (``tests/test_lines.py`` checks it)."""
    s_all = x.shape[0]
    b0 = int(np.searchsorted(ranges_m, cfg.blanking_m))
    m = s_all - b0
    k_run = cfg.min_echo_samples
    if m < max(4, k_run + 1):
        return math.nan, math.nan
    xs = x[b0:]
    cols = [(m - 1) // 2, m // 2, (m - 1) // 4, (3 * (m - 1)) // 4]
    part = np.partition(xs, sorted(set(cols)))
    floor = 0.5 * (float(part[cols[0]]) + float(part[cols[1]]))
    sigma = max((float(part[cols[3]]) - float(part[cols[2]])) * _IQR_TO_SIGMA,
                cfg.min_noise_sigma)
    top = float(xs.max())
    thr = max(floor + cfg.detect_k * sigma, floor + cfg.relative_strength * (top - floor))
    thr = max(thr, cfg.min_strength)
    above = xs > thr
    n_run = m - k_run + 1
    run = above[:n_run] & above[1 : n_run + 1] if k_run > 1 else above[:n_run]
    for k in range(2, k_run):
        run &= above[k : n_run + k]
    f = int(np.argmax(run))
    if not run[f]:
        return math.nan, math.nan
    dr = float(ranges_m[-1] - ranges_m[0]) / (s_all - 1)
    w_peak = max(k_run, int(math.ceil(cfg.peak_window_m / dr)))
    w_back = int(math.ceil(cfg.edge_search_m / dr)) + 1
    box = cfg.smooth_samples
    hs = box // 2
    span = w_back + w_peak
    lo, hi = f - w_back - hs, f + w_peak + hs
    raw = xs[lo:hi] if lo >= 0 and hi <= m else xs[np.clip(np.arange(lo, hi), 0, m - 1)]
    cs = np.zeros(raw.shape[0] + 1)
    np.cumsum(raw, dtype=np.float64, out=cs[1:])
    sm = (cs[box : box + span] - cs[:span]) * (1.0 / box)
    ip = w_back + int(np.argmax(sm[w_back:]))
    peak_sm = float(sm[ip])
    level = max(peak_sm - cfg.edge_drop_db * cfg.display_counts_per_db, 0.5 * (floor + peak_sm))
    lo_q = max(w_back - f, 0)
    below = np.flatnonzero(sm[lo_q:ip] < level)
    if not below.size:  # no visible leading edge: a ring-down tail, not an echo (see above)
        return math.nan, math.nan
    j = lo_q + int(below[-1])
    v0, v1 = float(sm[j]), float(sm[min(j + 1, span - 1)])
    frac = (level - v0) / (v1 - v0)
    i0 = min(f - w_back + j + b0, s_all - 2)
    r0 = float(ranges_m[i0])
    return r0 + frac * (float(ranges_m[i0 + 1]) - r0), float(raw[hs + w_back : hs + span].max())


def _check_ranges(ranges_m: NDArray[np.float64], n_samples: int) -> None:
    if ranges_m.shape != (n_samples,):
        raise ScanError(f"ranges_m has shape {ranges_m.shape}, expected ({n_samples},)")
    # Increasing is checked on the differences, which are NaN (and fail) for non-finite ranges.
    if n_samples > 1 and not bool((ranges_m[1:] - ranges_m[:-1] > 0).all()) or not math.isfinite(
        float(ranges_m[0]) if n_samples else 0.0
    ):
        raise ScanError(
            f"ranges_m must be finite and strictly increasing; bad samples at "
            f"{np.flatnonzero(~np.isfinite(ranges_m))[:5].tolist() or 'decreasing steps'}"
        )


def detect_ping(
    intensities: NDArray[np.uint8], ranges_m: NDArray[np.float64], config: LineConfig
) -> tuple[float, float]:
    """First strong return of one ping: ``(range_m, strength)``, both ``nan`` if none.

    Streaming form of :func:`detect_scan` (the same arithmetic, exactly the same result), for
    pings as they arrive.

    Parameters
    ----------
    intensities
        uint8 samples of the ping, first nearest the head, shape ``(S,)``.
    ranges_m
        Centre range of every sample (m), strictly increasing, shape ``(S,)``
        (:func:`sonar.geometry.sample_ranges_m`).

    Raises
    ------
    ScanError
        Wrong dtype or shape, or ranges that are not finite and increasing.
    """
    x = np.asarray(intensities)
    r = np.asarray(ranges_m, dtype=np.float64)
    if x.dtype != np.uint8 or x.ndim != 1:
        raise ScanError(f"intensities must be a 1-D uint8 array, got {x.dtype} {x.shape}")
    _check_ranges(r, x.shape[0])
    return _detect_one(x, r, config)


def detect_scan(
    scan: Scan, config: LineConfig, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S
) -> BeamDetections:
    """First strong return of every ping of ``scan`` (vectorised :func:`detect_ping`)."""
    if not (math.isfinite(speed_of_sound_m_s) and speed_of_sound_m_s > 0):
        raise ScanError(f"speed_of_sound_m_s must be positive and finite, got "
                        f"{speed_of_sound_m_s!r}")
    ranges = scan.ranges_m(speed_of_sound_m_s)
    r, s, f, sig = _detect_rows(scan.intensities, ranges, config)
    return BeamDetections(r, s, f, sig)


def incidence_corrected_range_m(
    range_m: NDArray[np.float64], cos_incidence: NDArray[np.float64], normal_bias_m: float,
    shortening_m: float, full_range_m: float, max_tan: float = 2.5,
) -> NDArray[np.float64]:
    """Leading-edge ranges ``r`` (m) freed of their bias at incidence ``i`` on the wall::

        r_true = r − b₀ + a · min(tan i, max_tan) · min(r, r_a) / r_a

    ``b₀ = normal_bias_m`` is the edge's offset at normal incidence (pulse and sample averaging);
    ``a = shortening_m`` the shortening per unit ``tan i`` of the 2° beam's near edge, which meets
    an oblique wall first. It grows with range only up to ``r_a = full_range_m``: farther, the
    weaker echo crosses its threshold nearer the beam's axis. ``max_tan`` (68°) bounds it where
    grazing echoes are no longer a line's. Zero ``b₀`` and ``a`` leave the ranges as they are.
    """
    r = np.asarray(range_m, dtype=np.float64)
    c = np.clip(np.asarray(cos_incidence, dtype=np.float64), 1e-9, 1.0)
    tan_i = np.minimum(np.sqrt(1.0 - c * c) / c, max_tan)
    return r - normal_bias_m + shortening_m * tan_i * np.minimum(r, full_range_m) / full_range_m


# --------------------------------------------------------------------------------------------
# Line fitting
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Fit:
    normal_rad: float
    distance_m: float
    centroid: NDArray[np.float64]
    sigma2: float  # residual variance (m²)
    spread: float  # Σ s², s along the line (m²)
    n: int


def fit_line_tls(points_m: NDArray[np.float64], min_sigma_m: float = 0.0) -> tuple[
    float, float, NDArray[np.float64], float
]:
    """Total-least-squares line through ``points_m`` ``(N ≥ 3, 2)``.

    Returns ``(distance_m, normal_rad, cov, sigma_m)``: the line ``n(α)·p = d`` (``d ≥ 0``), the
    2×2 covariance of ``(d, α)`` (module docstring) and the residual sigma, floored at
    ``min_sigma_m``.
    """
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"need ≥ 3 finite points (N, 2), got shape {p.shape}")
    f = _tls(p)
    cov = _wall_cov(f, min_sigma_m)
    return f.distance_m, f.normal_rad, cov, math.sqrt(max(f.sigma2, min_sigma_m**2))


def _tls(p: NDArray[np.float64]) -> _Fit:
    n = p.shape[0]
    c = p.sum(axis=0) / n
    q = p - c
    m = q.T @ q
    sxx, syy, sxy = float(m[0, 0]), float(m[1, 1]), float(m[0, 1])
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # direction of the largest spread
    alpha = theta + 0.5 * math.pi
    ca, sa = math.cos(alpha), math.sin(alpha)
    d = ca * c[0] + sa * c[1]
    if d < 0:
        alpha, d = alpha + math.pi, -d
    # Eigenvalues of the scatter matrix: the residual and along-line sums of squares.
    half_tr, disc = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    lam_min, lam_max = max(half_tr - disc, 0.0), half_tr + disc
    sigma2 = lam_min / max(n - 2, 1)
    return _Fit(math.remainder(alpha, 2.0 * math.pi), d, c, sigma2, lam_max, n)


def _wall_cov(f: _Fit, min_sigma_m: float) -> NDArray[np.float64]:
    s2 = max(f.sigma2, min_sigma_m**2)
    var_off = s2 / f.n
    var_a = s2 / max(f.spread, 1e-12)
    tc = -math.sin(f.normal_rad) * f.centroid[0] + math.cos(f.normal_rad) * f.centroid[1]
    return np.array([[var_off + tc * tc * var_a, tc * var_a], [tc * var_a, var_a]])


def _residuals(p: NDArray[np.float64], f: _Fit) -> NDArray[np.float64]:
    return np.abs(p[:, 0] * math.cos(f.normal_rad) + p[:, 1] * math.sin(f.normal_rad)
                  - f.distance_m)


@dataclass
class _Segment:
    idx: NDArray[np.intp]  # indices into the sweep's points
    fit: _Fit


def _draw_pairs(
    m: int, cfg: LineConfig, rng: np.random.Generator
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    h = cfg.ransac_hypotheses
    i = rng.integers(0, m, size=h)
    h_local = h // 2
    off = rng.integers(2, max(3, min(cfg.local_pair_max_offset, m - 1) + 1), size=h_local)
    j = np.empty(h, dtype=np.intp)
    j[:h_local] = (i[:h_local] + off) % m
    j[h_local:] = rng.integers(0, m, size=h - h_local)
    return i.astype(np.intp), j


def _ransac_segments(
    pts: NDArray[np.float64], cfg: LineConfig, rng: np.random.Generator
) -> list[_Segment]:
    remaining = np.arange(pts.shape[0])
    out: list[_Segment] = []
    tau2 = cfg.ransac_inlier_m**2
    for _ in range(cfg.max_walls):
        m = remaining.shape[0]
        if m < cfg.min_inliers:
            break
        p = pts[remaining]
        i, j = _draw_pairs(m, cfg, rng)
        u = p[j] - p[i]
        ln = np.hypot(u[:, 0], u[:, 1])
        ok = ln > cfg.min_pair_separation_m
        if not np.any(ok):
            break
        i, u, ln = i[ok], u[ok], ln[ok]
        nrm = np.stack([-u[:, 1], u[:, 0]], axis=0) / ln  # (2, H)
        d = np.einsum("ij,ji->i", p[i], nrm)  # n·p_i per hypothesis
        r = p @ nrm - d  # (m, H)
        r *= r
        np.minimum(r, tau2, out=r)
        best = int(np.argmin(r.sum(axis=0)))
        inl = np.flatnonzero(r[:, best] < tau2)
        if inl.shape[0] < cfg.min_inliers:
            break
        fit = _tls(p[inl])
        for _ in range(2):
            tol = min(max(cfg.refine_sigmas * math.sqrt(fit.sigma2), cfg.refine_min_inlier_m),
                      cfg.ransac_inlier_m)
            new = np.flatnonzero(_residuals(p, fit) < tol)
            if new.shape[0] < 3:
                break
            inl = new
            fit = _tls(p[inl])
        out += _split_on_gaps(remaining[inl], pts, fit, cfg)
        remaining = np.delete(remaining, inl)
    return out


def _split_on_gaps(
    idx: NDArray[np.intp], pts: NDArray[np.float64], fit: _Fit, cfg: LineConfig
) -> list[_Segment]:
    u = np.array([-math.sin(fit.normal_rad), math.cos(fit.normal_rad)])
    s = pts[idx] @ u
    order = np.argsort(s)
    cuts = np.flatnonzero(np.diff(s[order]) > cfg.max_gap_m) + 1
    out = []
    for part in np.split(order, cuts):
        if part.shape[0] >= cfg.min_inliers:
            sel = idx[part]
            out.append(_Segment(sel, _tls(pts[sel]) if len(cuts) else fit))
    return out


def _same_line(a: _Fit, b: _Fit, cfg: LineConfig) -> bool:
    da = abs(math.remainder(a.normal_rad - b.normal_rad, 2.0 * math.pi))
    if da < cfg.merge_angle_rad and abs(a.distance_m - b.distance_m) < cfg.merge_distance_m:
        return True
    # Lines through the origin: (d, α) and (−d, α + π) are the same line.
    da_flip = abs(math.remainder(a.normal_rad - b.normal_rad - math.pi, 2.0 * math.pi))
    return bool(da_flip < cfg.merge_angle_rad and a.distance_m + b.distance_m < cfg.merge_distance_m)


def _merge(segs: list[_Segment], pts: NDArray[np.float64], cfg: LineConfig) -> list[_Segment]:
    merged = True
    while merged and len(segs) > 1:
        merged = False
        for a in range(len(segs)):
            for b in range(a + 1, len(segs)):
                if _same_line(segs[a].fit, segs[b].fit, cfg):
                    idx = np.concatenate([segs[a].idx, segs[b].idx])
                    segs[a] = _Segment(idx, _tls(pts[idx]))
                    del segs[b]
                    merged = True
                    break
            if merged:
                break
    return segs


def _wall_feature(
    seg: _Segment, pts: NDArray[np.float64], t_ns: NDArray[np.int64], cfg: LineConfig
) -> WallFeature:
    f = seg.fit
    u = np.array([-math.sin(f.normal_rad), math.cos(f.normal_rad)])
    s = (pts[seg.idx] - f.centroid) @ u
    # The TLS line passes through the centroid: the extreme inliers projected onto the line.
    ends = f.centroid + np.array([[s.min()], [s.max()]]) * u
    return WallFeature(
        distance_m=f.distance_m,
        normal_rad=f.normal_rad,
        cov=_wall_cov(f, cfg.min_sigma_m),
        endpoints_m=ends,
        n_points=int(seg.idx.shape[0]),
        t_ns=int(round(float(t_ns[seg.idx].sum()) / seg.idx.shape[0])),
    )


def _normal(a: float) -> NDArray[np.float64]:
    return np.array([math.cos(a), math.sin(a)])


# --------------------------------------------------------------------------------------------
# Corners
# --------------------------------------------------------------------------------------------


def intersect_walls(
    d1: float, a1: float, d2: float, a2: float
) -> NDArray[np.float64] | None:
    """Intersection of ``n(a1)·p = d1`` and ``n(a2)·p = d2`` (None when parallel within 1e-9)."""
    det = math.sin(a2 - a1)  # det [[cos a1, sin a1], [cos a2, sin a2]]
    if abs(det) < 1e-9:
        return None
    x = (d1 * math.sin(a2) - d2 * math.sin(a1)) / det
    y = (d2 * math.cos(a1) - d1 * math.cos(a2)) / det
    return np.array([x, y])


def corner_jacobian(d1: float, a1: float, d2: float, a2: float) -> NDArray[np.float64]:
    """Jacobian ``∂p/∂(d1, α1, d2, α2)`` ``(2, 4)`` of the walls' intersection (module docstring)."""
    p = intersect_walls(d1, a1, d2, a2)
    if p is None:
        raise ValueError(f"parallel walls have no intersection: α1={a1!r}, α2={a2!r}")
    c1, s1, c2, s2 = math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2)
    det = c1 * s2 - s1 * c2
    inv0, inv1 = (s2 / det, -c2 / det), (-s1 / det, c1 / det)  # columns of A⁻¹
    t1 = -s1 * p[0] + c1 * p[1]
    t2 = -s2 * p[0] + c2 * p[1]
    return np.array([[inv0[0], -inv0[0] * t1, inv1[0], -inv1[0] * t2],
                     [inv0[1], -inv0[1] * t1, inv1[1], -inv1[1] * t2]])


def _corners(walls: list[WallFeature], along: list[NDArray[np.float64]],
             centroids: list[NDArray[np.float64]], cfg: LineConfig) -> list[CornerFeature]:
    """Corners of every pair of walls; ``along`` holds each wall's sorted inlier positions
    ``p·t(α)`` along the line and ``centroids`` its inlier centroid."""
    out: list[CornerFeature] = []
    for a in range(len(walls)):
        for b in range(a + 1, len(walls)):
            wa, wb = walls[a], walls[b]
            ang = abs(math.remainder(wa.normal_rad - wb.normal_rad, 2.0 * math.pi))
            if not cfg.min_corner_angle_rad <= ang <= math.pi - cfg.min_corner_angle_rad:
                continue
            p = intersect_walls(wa.distance_m, wa.normal_rad, wb.distance_m, wb.normal_rad)
            if p is None or not (_at_an_end(p, wa, along[a], cfg)
                                 and _at_an_end(p, wb, along[b], cfg)):
                continue
            # Convex corner seen from inside: each wall lies on the vehicle's side of the other.
            if not (_in_front(centroids[a], wb) and _in_front(centroids[b], wa)):
                continue
            j = corner_jacobian(wa.distance_m, wa.normal_rad, wb.distance_m, wb.normal_rad)
            c4 = np.zeros((4, 4))
            c4[:2, :2], c4[2:, 2:] = wa.cov, wb.cov
            cov = j @ c4 @ j.T
            out.append(CornerFeature(p, 0.5 * (cov + cov.T), (a, b),
                                     int(round(0.5 * (wa.t_ns + wb.t_ns)))))
    return out


def _at_an_end(p: NDArray[np.float64], w: WallFeature, s_sorted: NDArray[np.float64],
               cfg: LineConfig) -> bool:
    """Whether ``p`` ends the wall: at most ``corner_end_fraction`` of its inliers lie beyond it
    (a few stray points past a corner do not hide it; two lines that cross do not make one), and
    it is at most ``corner_extension_m`` beyond the farthest inlier."""
    s = float(p[0] * -math.sin(w.normal_rad) + p[1] * math.cos(w.normal_rad))
    n = s_sorted.shape[0]
    if s < float(s_sorted[0]) - cfg.corner_extension_m or (
        s > float(s_sorted[-1]) + cfg.corner_extension_m
    ):
        return False
    k = int(np.searchsorted(s_sorted, s))
    return min(k, n - k) <= cfg.corner_end_fraction * n


def _in_front(point: NDArray[np.float64], other: WallFeature) -> bool:
    return bool(float(point @ _normal(other.normal_rad)) < other.distance_m)


# --------------------------------------------------------------------------------------------
# The extractor
# --------------------------------------------------------------------------------------------


def extract_features(
    scan: Scan,
    mount: SonarMount,
    config: LineConfig = LineConfig(),  # noqa: B008 - frozen, immutable default
    *,
    detections: BeamDetections | None = None,
    deskew: NDArray[np.float64] | None = None,
    rng: np.random.Generator | None = None,
    speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S,
) -> Extraction:
    """Walls and corners of one sweep, in the body frame (module docstring).

    Parameters
    ----------
    scan, mount
        The sweep and where the head sits (its offset is applied to the points).
    detections
        Per-ping returns from :func:`detect_scan` (or collected live from :func:`detect_ping`);
        computed here with ``speed_of_sound_m_s`` when omitted.
    deskew
        Per-ping pose relative to the reference pose, ``(n_pings, 3)``
        (:meth:`sonar.scan.Scan.points_body_m`).
    rng
        Generator for RANSAC; a fixed-seed one (``config.seed``) when omitted, so a scan always
        gives the same features.

    Returns
    -------
    Extraction
        ``walls`` (largest first), ``corners`` (indexing ``walls``), the echo points used, and a
        ``reason`` when nothing was found. ``fix`` is None: see :func:`pose_fix`.

    Raises
    ------
    ScanError
        Detections or de-skew that do not fit the scan, or non-finite de-skew.
    """
    det = detections if detections is not None else detect_scan(scan, config, speed_of_sound_m_s)
    if det.range_m.shape != (scan.n_pings,):
        raise ScanError(f"detections cover {det.range_m.shape} pings, the scan has {scan.n_pings}")
    if deskew is not None:
        dk = np.asarray(deskew, dtype=np.float64)
        if dk.shape != (scan.n_pings, 3) or not np.all(np.isfinite(dk)):
            raise ScanError(f"deskew must be finite with shape ({scan.n_pings}, 3), got "
                            f"{dk.shape}" + ("" if dk.shape != (scan.n_pings, 3) else
                                             " with non-finite values"))
    r = det.range_m
    with np.errstate(invalid="ignore"):
        idx = np.flatnonzero(np.isfinite(r) & (r > 0))
    if idx.shape[0] == 0:
        return Extraction(reason=f"no echoes in {scan.n_pings} pings")
    pts = scan.points_body_m(idx, r[idx], mount, deskew)
    t_ns = scan.t_ns[idx]
    if idx.shape[0] < config.min_inliers:
        return Extraction(points_m=pts, reason=f"only {idx.shape[0]} echoes, a wall needs "
                                               f"{config.min_inliers}")
    gen = rng if rng is not None else np.random.default_rng(config.seed)
    segs = _merge(_ransac_segments(pts, config, gen), pts, config)
    segs.sort(key=lambda s: -s.idx.shape[0])
    walls = [_wall_feature(s, pts, t_ns, config) for s in segs]
    along = [np.sort(pts[sg.idx] @ np.array([-math.sin(w.normal_rad), math.cos(w.normal_rad)]))
             for sg, w in zip(segs, walls, strict=True)]
    corners = _corners(walls, along, [sg.fit.centroid for sg in segs], config)
    reason = "" if walls else f"no wall of ≥ {config.min_inliers} points among {len(idx)} echoes"
    return Extraction(tuple(walls), tuple(corners), pts, None, reason)
