"""The paper's pipeline (sonar.paper): every step on small known inputs, then the paper's set-up.

The set-up of the paper's Section 4: pool 25 × 7 m, vehicle at (21, 3), range 5 m; true corners in
the yaw-corrected frame: top right (4, 4), bottom right (4, −3).

``hand_scan`` builds a turn by ray casting: per beam, 250 at the wall's sample ±2 samples, a noise
floor of 10-30 and three ghost samples of 180-215 beyond the wall (multipath, below ``f_tr``).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from sonar.geometry import SonarMount, range_settings, rotation, sample_ranges_m
from sonar.paper import (
    PaperConfig,
    PaperCorner,
    PaperResult,
    edge_span_m,
    locate_vehicle,
    merge_duplicate_corners,
    position_from_corners,
    run_paper_pipeline,
    step3_filter,
    step4_orientation_correction,
    step5_real_coordinates,
    step6_cluster,
    step7_merge_clusters,
    step7_sector_of,
    step8_case1_close_points,
    step8_case2_virtual_extension,
    step8_class_centre,
    step8_parallel,
    step8_select_edge_points,
)
from sonar.poolmap import PoolMap
from sonar.scan import Scan
from sonar.sim import SonarSimConfig, SonarSimulator, static_trajectory

POOL = PoolMap.rectangle(25, 7)
TRUTH_XY = np.array([21.0, 3.0])
TOP_RIGHT = np.array([4.0, 4.0])
BOTTOM_RIGHT = np.array([4.0, -3.0])


def hand_scan(
    pool: PoolMap,
    xy_m: tuple[float, float],
    yaw_rad: float,
    mount: SonarMount = SonarMount(),  # noqa: B008 (frozen)
    range_m: float = 5.0,
    seed: int = 0,
) -> Scan:
    """A 400-ping turn of a still vehicle, ray cast in ``pool`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    st = range_settings(range_m)
    n = st.number_of_samples
    res_m = float(np.diff(sample_ranges_m(2, st.sample_period_ticks))[0])
    angles = np.arange(400, dtype=np.int64)
    head = np.asarray(xy_m) + rotation(yaw_rad) @ mount.xy_m
    r, _, _ = pool.raycast(head, mount.bearing_rad(angles) + yaw_rad)
    inten = rng.integers(10, 31, size=(400, n)).astype(np.uint8)
    for k in range(400):
        if not np.isfinite(r[k]):
            continue
        i = int(round(r[k] / res_m - 0.5))  # the sample whose centre (i + 0.5) res is nearest
        inten[k, max(i - 2, 0) : min(i + 3, n)] = 250
        if i + 5 < n:
            inten[k, rng.integers(i + 5, n, size=3)] = rng.integers(180, 216, size=3)
    t_ns = np.arange(400, dtype=np.int64) * 10_000_000
    return Scan(t_ns, angles, inten, st.sample_period_ticks, st.transmit_duration_us, "turn")


def nearest_error(corners_m: np.ndarray, target: np.ndarray) -> float:
    if len(corners_m) == 0:
        return math.inf
    return float(np.min(np.linalg.norm(corners_m - target, axis=1)))


# ---------------------------------------------------------------------------------- Steps 3-5


def test_step3_keeps_strictly_above_threshold() -> None:
    o = np.array([[0, 219, 220, 221, 255]], dtype=np.uint8)
    assert step3_filter(o, 220).tolist() == [[False, False, False, True, True]]


def test_step3_drops_the_near_field() -> None:
    o = np.full((2, 6), 255, dtype=np.uint8)
    assert step3_filter(o, 220, first_sample=2).tolist() == [[False] * 2 + [True] * 4] * 2


def test_step4_rotates_by_yaw() -> None:
    p = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, -1.0]])
    out = step4_orientation_correction(p, math.pi / 2)
    np.testing.assert_allclose(out, [[0.0, 1.0], [-2.0, 0.0], [1.0, 3.0]], atol=1e-12)
    yaw = 0.7
    np.testing.assert_allclose(step4_orientation_correction(p, yaw), p @ rotation(yaw).T)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(p, axis=1))


def test_step5_uses_physical_ranges_bearing_and_mount() -> None:
    st = range_settings(5.0)
    inten = np.zeros((2, st.number_of_samples), dtype=np.uint8)
    inten[0, 600] = 250  # head angle 0 → forward
    inten[1, 1199] = 250  # head angle 100 grad → 90° right
    scan = Scan(np.array([0, 1]), np.array([0, 100]), inten, st.sample_period_ticks)
    mount = SonarMount(mount_xyz_m=(0.3, -0.1, 0.2))
    pts, ping = step5_real_coordinates(scan, step3_filter(inten, 220), mount, 1500.0)
    half_step = st.sample_period_ticks * 25e-9 * 1500.0 / 2.0  # r_i = (i + 0.5) T c / 2
    np.testing.assert_allclose(pts[0], [0.3 + 600.5 * half_step, -0.1], atol=1e-12)
    np.testing.assert_allclose(pts[1], [0.3, -0.1 + 1199.5 * half_step], atol=1e-12)
    assert ping.tolist() == [0, 1]
    assert 1199.5 * half_step == pytest.approx(4.993, abs=1e-3)  # not Eq. 10's ρ_scan = 5


# ---------------------------------------------------------------------------------- Steps 6-7


def test_step6_kmeans_is_deterministic_for_a_seed() -> None:
    pts = np.random.default_rng(3).normal(size=(500, 2)) * 3.0
    la, ca = step6_cluster(pts, 10, seed=7)
    lb, cb = step6_cluster(pts, 10, seed=7)
    assert np.array_equal(la, lb) and np.array_equal(ca, cb)
    assert ca.shape == (10, 2) and set(la.tolist()) == set(range(10))
    for j in range(10):  # Eq. 2: each centroid is its cluster's mean
        np.testing.assert_allclose(ca[j], pts[la == j].mean(axis=0), atol=1e-9)


def test_step7_sectors_are_cyclic_half_open() -> None:
    edges = (-60.0, 60.0, 180.0)
    deg = np.array([0.0, 59.9, 60.0, 120.0, 179.9, 180.0, -180.0, -60.1, -60.0, 299.0])
    got = step7_sector_of(np.radians(deg), edges)
    assert got.tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 0, 2]
    # Edges spanning less than 360°: the last sector takes the rest of the circle.
    assert step7_sector_of(np.radians([10.0, 50.0, 200.0]), (0.0, 45.0)).tolist() == [0, 1, 1]


def test_step7_merges_centroids_by_angle() -> None:
    angles = np.radians([0.0, 30.0, -50.0, 70.0, 170.0, -170.0, -70.0])
    centroids = 3.0 * np.column_stack([np.cos(angles), np.sin(angles)])
    merged = step7_merge_clusters(centroids, (-60.0, 60.0, 180.0))
    assert merged == {0: (0, 1, 2), 1: (3, 4), 2: (5, 6)}


def test_step7_separates_right_top_bottom_walls_of_the_paper_scan() -> None:
    res = run_paper_pipeline(hand_scan(POOL, (21.0, 3.0), 0.0), SonarMount(), POOL, 0.0)
    assert [k.sector for k in res.classes] == [0, 1, 2]
    right, top, bottom = (k.edge_m for k in res.classes)
    # Every selected edge point lies on its own wall (the walls are ±2 samples = ±8 mm thick).
    np.testing.assert_allclose(right[:, 0], 4.0, atol=0.02)
    np.testing.assert_allclose(top[:, 1], 4.0, atol=0.02)
    np.testing.assert_allclose(bottom[:, 1], -3.0, atol=0.02)
    # The classes themselves (Step 7) do hold points of the neighbouring walls: Step 8 cleans.
    assert sum(len(k.members_m) for k in res.classes) == len(res.points_m)


# ---------------------------------------------------------------------------------- Step 8


def test_step8_centre_is_the_mean() -> None:
    m = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 0.0]])
    np.testing.assert_allclose(step8_class_centre(m), [3.0, 2.0])


def test_step8_selection_drops_points_seen_away_from_the_centre() -> None:
    right = np.column_stack([np.full(61, 4.0), np.linspace(-3.0, 3.0, 61)])
    bottom = np.column_stack([np.linspace(2.0, 4.0, 21), np.full(21, -3.0)])  # merged by Step 7
    members = np.concatenate([right, bottom])
    eta = step8_class_centre(members)
    keep = step8_select_edge_points(members, eta, math.radians(15.0))
    bearing = np.degrees(np.arctan2(members[:, 1], members[:, 0]))
    expected = np.abs(bearing - math.degrees(math.atan2(eta[1], eta[0]))) < 15.0
    assert np.array_equal(keep, expected)
    assert keep[:61].sum() > 20 and not keep[61:].any()  # right-wall points only


def test_step8_eq13_parallel_or_opposite() -> None:
    tol = math.radians(30.0)
    assert step8_parallel(0.0, math.pi, tol) and step8_parallel(0.1, 0.2, tol)
    assert step8_parallel(math.radians(90), math.radians(-85), tol)
    assert not step8_parallel(0.0, math.pi / 2, tol)
    assert not step8_parallel(math.radians(-10), math.radians(-100), tol)


def test_step8_case1_mean_of_close_points() -> None:
    d = np.arange(1, 40) * 0.05  # the points stop 5 cm short of the corner (4, -3)
    e_p = np.column_stack([np.full_like(d, 4.0), -3.0 + d])
    e_q = np.column_stack([4.0 - d, np.full_like(d, -3.0)])
    out = step8_case1_close_points(e_p, e_q, 0.12)
    assert out is not None
    corner, mp, mq = out
    # Pairs closer than 0.12 m: d_p, d_q in {0.05, 0.10} (0.05-0.05: 0.071, 0.05-0.10: 0.112).
    assert mp.sum() == 2 and mq.sum() == 2
    np.testing.assert_allclose(corner, [(8.0 + 3.95 + 3.9) / 4, (-6.0 - 2.95 - 2.9) / 4])
    assert step8_case1_close_points(e_p, e_q, 0.05) is None  # nearest pair is 0.0707 m apart


def test_step8_case2_meeting_of_virtual_extensions() -> None:
    s = np.linspace(-2.0, 2.0, 41)
    e_p = np.column_stack([np.full_like(s, 4.0), s])  # right wall, corner out of range
    e_q = np.column_stack([s, np.full_like(s, 4.0)])  # top wall
    tol = math.radians(30.0)
    np.testing.assert_allclose(step8_case2_virtual_extension(e_p, e_q, 25.0, tol), [4, 4],
                               atol=1e-9)
    # Tilted, off-centre lists meeting at a known point c.
    c, a, b = np.array([1.0, -2.0]), math.radians(20.0), math.radians(95.0)
    l_p = c + np.outer(np.linspace(3.0, 6.0, 30), [math.cos(a), math.sin(a)])
    l_q = c + np.outer(np.linspace(-5.0, -2.0, 30), [math.cos(b), math.sin(b)])
    np.testing.assert_allclose(step8_case2_virtual_extension(l_p, l_q, 25.0, tol), c, atol=1e-9)
    # The midpoints are 4.5 m and 3.5 m from c: extensions of 4 m do not reach; parallel: none.
    assert step8_case2_virtual_extension(l_p, l_q, 4.0, tol) is None
    assert step8_case2_virtual_extension(e_p, e_p + [1.0, 0.0], 25.0, tol) is None


def test_edge_span_and_duplicate_corners() -> None:
    line = np.column_stack([np.linspace(0.0, 3.0, 31), np.full(31, 2.0)])
    assert edge_span_m(line) == pytest.approx(3.0)
    blob = np.random.default_rng(0).normal(scale=0.02, size=(50, 2)) + [1.0, -1.0]
    assert edge_span_m(blob) < 0.15 and edge_span_m(line[:1]) == 0.0
    corners = [
        PaperCorner(np.array([4.0, 4.0]), 2, (0, 2), 100, 10),
        PaperCorner(np.array([4.0, -3.0]), 2, (0, 1), 100, 20),
        PaperCorner(np.array([4.2, 4.0]), 1, (1, 2), 50, 30),
    ]
    merged = merge_duplicate_corners(corners, 0.5)
    assert len(merged) == 2
    np.testing.assert_allclose(merged[0].xy_m, [4.1, 4.0])
    assert (merged[0].case, merged[0].classes, merged[0].n_points) == (1, (0, 1, 2), 150)
    assert merged[1] is corners[1]
    assert len(merge_duplicate_corners(corners, 0.1)) == 3


# ---------------------------------------------------------------------------------- position


def test_position_from_exact_corners() -> None:
    cands, reason = position_from_corners(np.array([TOP_RIGHT, BOTTOM_RIGHT]), POOL, 1.0)
    assert reason == "" and len(cands) == 1
    np.testing.assert_allclose(cands[0].xy_m, TRUTH_XY, atol=1e-12)
    assert cands[0].map_corners == (2, 1)  # (25, 7) and (25, 0)
    # The paper's own corners give the paper's own position (Table 2: (20.864, 2.692)) up to the
    # averaging of the two corners, which the paper does not spell out.
    paper = np.array([[4.154, 3.938], [4.115, -2.689]])
    cands, _ = position_from_corners(paper, POOL, 1.0)
    np.testing.assert_allclose(cands[0].xy_m, [20.8655, 2.8755], atol=1e-9)
    assert cands[0].spread_m == pytest.approx(math.hypot(0.039, 7 - 6.627), abs=1e-9)


def test_position_rejects_inconsistent_and_ambiguous_corners() -> None:
    cfg = PaperConfig()
    _, xy, reason = locate_vehicle(np.array([TOP_RIGHT, [4.0, -4.5]]), POOL, cfg)
    assert xy is None and "inconsistent" in reason
    _, xy, reason = locate_vehicle(np.array([BOTTOM_RIGHT]), POOL, cfg)
    assert xy is None and "1 corner(s) found, 2 needed" in reason
    _, xy, reason = locate_vehicle(np.zeros((0, 2)), POOL, cfg)
    assert xy is None and "0 corner(s)" in reason
    # One corner of a rectangle fits one place only; with min_corners_for_fix = 1 that is a fix.
    _, xy, _ = locate_vehicle(np.array([BOTTOM_RIGHT]), POOL, PaperConfig(min_corners_for_fix=1))
    assert xy is not None
    np.testing.assert_allclose(xy, TRUTH_XY)
    # An L-shaped pool: the corner (1, 1) fits both convex corners (10, 4) and (4, 8).
    l_pool = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
    cands, xy, reason = locate_vehicle(np.array([[1.0, 1.0]]), l_pool,
                                       PaperConfig(min_corners_for_fix=1))
    assert xy is None and reason.startswith("ambiguous")
    np.testing.assert_allclose(sorted(k.xy_m.tolist() for k in cands), [[3, 7], [9, 3]])


# ---------------------------------------------------------------------------------- the pipeline

# Tolerance on the hand-made scan: its walls are ±2 samples (±8 mm) thick and the selected edge
# lists span ~3 m, so each edge's direction is good to ~3 mrad and a corner extrapolated 4 m away
# to ~2 cm; 5 cm leaves margin. The paper itself was off by up to 0.31 m on real data.
HAND_TOL_M = 0.05


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -135.0])
def test_paper_setup_corners_and_position(yaw_deg: float) -> None:
    yaw = math.radians(yaw_deg)
    mount = SonarMount(mount_yaw_deg=90.0, mount_xyz_m=(0.2, 0.05, 0.1))
    res = run_paper_pipeline(hand_scan(POOL, (21.0, 3.0), yaw, mount), mount, POOL, yaw)
    assert res.reason == ""
    assert len(res.corners) == 2
    assert nearest_error(res.corners_m, TOP_RIGHT) < HAND_TOL_M
    assert nearest_error(res.corners_m, BOTTOM_RIGHT) < HAND_TOL_M
    assert res.vehicle_xy_m is not None
    assert np.linalg.norm(res.vehicle_xy_m - TRUTH_XY) < HAND_TOL_M
    assert set(res.cases) <= {1, 2}
    # The extraction: the same corners in the body frame, the fix in the map frame.
    ext = res.extraction
    body = np.array([c.xy_m for c in ext.corners])
    np.testing.assert_allclose(body @ rotation(yaw).T, res.corners_m, atol=1e-12)
    truth_body = (np.array([TOP_RIGHT, BOTTOM_RIGHT])) @ rotation(yaw)  # R(ψ)ᵀ c per row
    assert nearest_error(body, truth_body[0]) < HAND_TOL_M
    for c in ext.corners:
        assert c.cov.shape == (2, 2) and c.cov[0, 0] == c.cov[1, 1] > 0 and c.cov[0, 1] == 0
    assert ext.fix is not None and ext.fix.best is not None
    best = ext.fix.best
    assert (best.x_m, best.y_m) == tuple(res.vehicle_xy_m) and best.yaw_rad == yaw
    assert sorted(best.matched_corners) == [1, 2]
    assert np.allclose(best.cov, best.cov.T) and np.all(np.linalg.eigvalsh(best.cov) > 0)
    assert len(ext.points_m) == len(res.points_m)


def test_yaw_gives_the_same_map_frame_answer() -> None:
    out = []
    for yaw_deg in (0.0, 50.0, 170.0):
        yaw = math.radians(yaw_deg)
        res = run_paper_pipeline(hand_scan(POOL, (21.0, 3.0), yaw), SonarMount(), POOL, yaw)
        assert res.vehicle_xy_m is not None
        out.append(res.vehicle_xy_m)
    # Different beams hit the walls at each yaw, so the answers differ by the noise only.
    assert np.ptp(np.array(out), axis=0).max() < HAND_TOL_M


def test_wrong_yaw_is_not_reported_as_a_good_fix() -> None:
    # The autopilot heading off by 90°: the walls land in the wrong sectors and the rotated
    # corners fit no map corners consistently.
    scan = hand_scan(POOL, (21.0, 3.0), 0.0)
    res = run_paper_pipeline(scan, SonarMount(), POOL, math.radians(90.0))
    if res.vehicle_xy_m is not None:
        assert np.linalg.norm(res.vehicle_xy_m - TRUTH_XY) < 1.0
    else:
        assert res.reason


def test_deterministic_for_a_seed() -> None:
    scan = hand_scan(POOL, (21.0, 3.0), 0.3, seed=4)
    a = run_paper_pipeline(scan, SonarMount(), POOL, 0.3)
    b = run_paper_pipeline(scan, SonarMount(), POOL, 0.3)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.corners_m, b.corners_m)


# ---------------------------------------------------------------------------------- simulator

# On the simulator (speckle, beam width, echo tails, multipath, clutter, ring-down) over seeds
# 0-9 at yaw 0 and 30° the worst corner coordinate was 0.095 m off and the worst position 0.036 m
# (echo tails put the wall points a few cm outward). Tolerances: 0.15 m per corner coordinate,
# half the paper's own worst (0.31 m); 0.10 m on the position (the paper's was 0.31 m).
SIM_CORNER_TOL_M = 0.15
SIM_POSITION_TOL_M = 0.10


def sim_scan(xy: tuple[float, float], yaw_rad: float, seed: int,
             mount: SonarMount = SonarMount()) -> Scan:  # noqa: B008 (frozen)
    sim = SonarSimulator(POOL, SonarSimConfig(range_m=5.0), mount, rng=np.random.default_rng(seed))
    return sim.turn(static_trajectory(xy[0], xy[1], yaw_rad))


@pytest.mark.parametrize(
    ("yaw_deg", "mount_yaw_deg", "seed"), [(0.0, 0.0, 0), (0.0, 0.0, 1), (30.0, 90.0, 2)]
)
def test_simulated_paper_setup(yaw_deg: float, mount_yaw_deg: float, seed: int) -> None:
    yaw, mount = math.radians(yaw_deg), SonarMount(mount_yaw_deg=mount_yaw_deg)
    res = run_paper_pipeline(sim_scan((21.0, 3.0), yaw, seed, mount), mount, POOL, yaw)
    assert res.reason == "" and len(res.corners) == 2
    for truth in (TOP_RIGHT, BOTTOM_RIGHT):
        k = int(np.argmin(np.linalg.norm(res.corners_m - truth, axis=1)))
        assert np.all(np.abs(res.corners_m[k] - truth) < SIM_CORNER_TOL_M)
    assert res.vehicle_xy_m is not None
    assert np.linalg.norm(res.vehicle_xy_m - TRUTH_XY) < SIM_POSITION_TOL_M
    assert res.extraction.fix is not None and res.extraction.fix.best is not None


def test_simulated_ring_down_is_dropped() -> None:
    scan = sim_scan((21.0, 3.0), 0.0, 3)
    raw = run_paper_pipeline(scan, SonarMount(), POOL, 0.0, PaperConfig(min_range_m=0.0))
    near = np.linalg.norm(raw.points_m, axis=1) < 0.5
    assert near.sum() > 1000  # the transducer's ring-down: most of the points above 220
    res = run_paper_pipeline(scan, SonarMount(), POOL, 0.0)
    assert np.linalg.norm(res.points_m, axis=1).min() >= 0.5
    assert len(res.points_m) == (~near).sum()


# ---------------------------------------------------------------------------------- bad input


def _assert_no_fix(res: PaperResult, contains: str) -> None:
    assert res.vehicle_xy_m is None and res.extraction.fix is None
    assert contains in res.reason and res.extraction.reason == res.reason


def test_nothing_above_threshold() -> None:
    scan = hand_scan(POOL, (21.0, 3.0), 0.0)
    quiet = Scan(scan.t_ns, scan.angle_grad, np.minimum(scan.intensities, 220).astype(np.uint8),
                 scan.sample_period_ticks)
    res = run_paper_pipeline(quiet, SonarMount(), POOL, 0.0)
    _assert_no_fix(res, "0 distinct points above the threshold 220, fewer than K = 10")
    assert len(res.points_m) == 0 and res.corners == ()


def test_fewer_points_than_k() -> None:
    st = range_settings(5.0)
    inten = np.zeros((400, st.number_of_samples), dtype=np.uint8)
    inten[[0, 50, 100, 150, 200, 250], 900] = 250
    scan = Scan(np.arange(400), np.arange(400), inten, st.sample_period_ticks)
    _assert_no_fix(run_paper_pipeline(scan, SonarMount(), POOL, 0.0), "6 distinct points")


def test_no_pings_and_bad_yaw() -> None:
    st = range_settings(5.0)
    empty = Scan(np.zeros(0, np.int64), np.zeros(0, np.int64),
                 np.zeros((0, st.number_of_samples), np.uint8), st.sample_period_ticks)
    _assert_no_fix(run_paper_pipeline(empty, SonarMount(), POOL, 0.0), "no pings")
    scan = hand_scan(POOL, (21.0, 3.0), 0.0)
    _assert_no_fix(run_paper_pipeline(scan, SonarMount(), POOL, math.nan), "not finite")


def test_one_wall_only() -> None:
    big = PoolMap.rectangle(25, 20)  # from (22, 10) only the wall x = 25 is within 5 m
    res = run_paper_pipeline(hand_scan(big, (22.0, 10.0), 0.4), SonarMount(), big, 0.4)
    _assert_no_fix(res, "0 corner(s) found, 2 needed")
    assert len(res.points_m) > 0


def test_one_corner_only_is_not_enough_by_default() -> None:
    big = PoolMap.rectangle(25, 20)  # from (21, 3): the walls x = 25 and y = 0, one corner
    res = run_paper_pipeline(hand_scan(big, (21.0, 3.0), 0.0), SonarMount(), big, 0.0)
    _assert_no_fix(res, "1 corner(s) found, 2 needed")
    assert nearest_error(res.corners_m, BOTTOM_RIGHT) < HAND_TOL_M


def test_clutter_blob_is_no_edge() -> None:
    # Mid-pool, only the two long walls in range: no corner is visible. A compact bright blob
    # 1 m ahead (a fish: 17 beams × 6 samples, ~0.27 m across) gets a class of its own; extended
    # virtually (Case 2) it "meets" both long walls and the two fake corners fit the map's right
    # corners: a fix 13.7 m off when the span test is disabled.
    xy, yaw = (10.34, 3.94), math.radians(-154.7)
    scan = hand_scan(POOL, xy, yaw)
    p = rotation(yaw).T @ np.array([1.0, 0.0])  # body frame
    head = int(round(float(SonarMount().head_angle_grad(math.atan2(p[1], p[0])))))
    i = int(np.searchsorted(scan.ranges_m(), float(np.hypot(*p))))
    inten = scan.intensities.copy()
    for da in range(-8, 9):
        inten[(head + da) % 400, i - 3 : i + 3] = 250
    blob = Scan(scan.t_ns, scan.angle_grad, inten, scan.sample_period_ticks)
    res = run_paper_pipeline(blob, SonarMount(), POOL, yaw)
    _assert_no_fix(res, "edge spans 0.2")
    off = run_paper_pipeline(blob, SonarMount(), POOL, yaw, PaperConfig(min_edge_span_m=1e-4))
    assert off.vehicle_xy_m is not None and np.linalg.norm(off.vehicle_xy_m - xy) > 10.0


def test_everything_above_threshold_gives_no_fix() -> None:
    scan = hand_scan(POOL, (21.0, 3.0), 0.0)
    # A saturated disc of 0.5 m (120 samples, to keep K-means quick): blobs, not edges.
    white = Scan(scan.t_ns, scan.angle_grad, np.full((400, 120), 255, dtype=np.uint8),
                 scan.sample_period_ticks)
    res = run_paper_pipeline(white, SonarMount(), POOL, 0.0)
    assert res.vehicle_xy_m is None and res.extraction.fix is None and res.reason


@pytest.mark.parametrize(
    "kwargs",
    [
        {"threshold": 300},
        {"n_clusters": 0},
        {"sector_edges_deg": (60.0, -60.0)},
        {"sector_edges_deg": (0.0, 400.0)},
        {"corner_close_m": 0.0},
        {"max_edge_length_m": math.nan},
        {"parallel_tolerance_deg": 90.0},
    ],
)
def test_bad_config_raises_with_the_value(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=re.escape(repr(next(iter(kwargs.values()))))):
        PaperConfig(**kwargs)  # type: ignore[arg-type]
