"""Robust extractor (sonar.lines): detection, TLS walls with covariance, corners, extraction.

Accuracy on the paper's set-up uses the simulator (sonar.sim); the unit tests use small hand-built
profiles and point sets whose truth is known exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from sonar.errors import ScanError
from sonar.geometry import SonarMount, range_settings, rotation, sample_ranges_m
from sonar.lines import (
    BeamDetections,
    LineConfig,
    corner_jacobian,
    detect_ping,
    detect_scan,
    extract_features,
    fit_line_tls,
    incidence_corrected_range_m,
    intersect_walls,
    pose_fix,
)
from sonar.poolmap import PoolMap
from sonar.scan import Scan

SETTINGS = range_settings(5.0)  # 222 ticks × 1200 samples, as the Ping360 at 5 m
RANGES = sample_ranges_m(SETTINGS.number_of_samples, SETTINGS.sample_period_ticks)
DR = float(RANGES[1] - RANGES[0])
CFG = LineConfig()
PAPER_POOL = PoolMap.rectangle(25.0, 7.0)


# ------------------------------------------------------------------------------------------
# Hand-built profiles and scans
# ------------------------------------------------------------------------------------------


def profile(
    rng: np.random.Generator,
    echoes: list[tuple[float, float]],
    floor: float = 30.0,
    noise_sd: float = 8.0,
    tail_m: float = 0.1,
) -> NDArray[np.uint8]:
    """One ping: noise around ``floor``, ring-down up to 0.15 m, and ``(range_m, peak)`` echoes
    that rise at ``range_m`` and fall linearly to the floor over ``tail_m`` (the vertical-beam
    smear)."""
    x = rng.normal(floor, noise_sd, RANGES.size)
    x[RANGES < 0.15] = 255.0
    for r0, peak in echoes:
        on = RANGES >= r0
        shape = np.clip(1.0 - (RANGES - r0) / tail_m, 0.0, 1.0)
        x = np.where(on, np.maximum(x, floor + (peak - floor) * shape), x)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def synthetic_scan(
    pool: PoolMap,
    pose: tuple[float, float, float],
    rng: np.random.Generator,
    mount: SonarMount | None = None,
    range_m: float = 5.0,
) -> Scan:
    """A full turn raycast in ``pool``: a bright echo with an outward tail at each wall hit
    (weaker at oblique incidence), a ghost at 1.6× the range, noise and ring-down."""
    mount = mount or SonarMount()
    x, y, yaw = pose
    angles = np.arange(400, dtype=np.int64)
    head = np.array([x, y]) + rotation(yaw) @ mount.xy_m
    r_hit, _, cos_inc = pool.raycast(head, yaw + mount.bearing_rad(angles), range_m)
    rows = []
    for k in range(400):
        echoes = []
        if np.isfinite(r_hit[k]):
            echoes.append((float(r_hit[k]), 150.0 + 100.0 * float(cos_inc[k])))
            echoes.append((1.6 * float(r_hit[k]), 140.0))
        rows.append(profile(rng, echoes))
    return Scan(
        t_ns=np.arange(400, dtype=np.int64) * 31_000_000,
        angle_grad=angles,
        intensities=np.stack(rows),
        sample_period_ticks=SETTINGS.sample_period_ticks,
        transmit_duration_us=SETTINGS.transmit_duration_us,
        kind="turn",
    )


def wall_near(walls: Any, d_m: float, alpha_rad: float) -> Any:
    """The extracted wall closest in (d, α) to the expected one."""
    return min(walls, key=lambda w: abs(w.distance_m - d_m)
               + abs(math.remainder(w.normal_rad - alpha_rad, 2 * math.pi)))


# ------------------------------------------------------------------------------------------
# Detection
# ------------------------------------------------------------------------------------------


def test_detect_ping_finds_the_leading_edge_not_the_tail_or_the_ghost() -> None:
    rng = np.random.default_rng(1)
    for r0 in (0.8, 2.345, 4.2):
        x = profile(rng, [(r0, 240.0), (1.6 * r0, 200.0)])
        r, s = detect_ping(x, RANGES, CFG)
        assert abs(r - r0) < 2.5 * DR, (r0, r)  # within 1 cm of the wall
        assert s == pytest.approx(240.0, abs=12.0)  # the peak sample, noise ± 8 counts


def test_detect_ping_threshold_follows_the_beams_noise() -> None:
    rng = np.random.default_rng(2)
    # A noisy, high floor: no echo must not be found in it, and an echo above it must be.
    quiet = profile(rng, [], floor=90.0, noise_sd=15.0)
    r, s = detect_ping(quiet, RANGES, CFG)
    assert math.isnan(r) and math.isnan(s)
    loud = profile(rng, [(3.0, 250.0)], floor=90.0, noise_sd=15.0)
    assert abs(detect_ping(loud, RANGES, CFG)[0] - 3.0) < 2.5 * DR
    # A weak echo is found over a quiet floor, although a fixed threshold set for the loud beam
    # (floor 90 + 4σ = 150) would miss it.
    weak = profile(rng, [(2.0, 110.0)], floor=20.0, noise_sd=4.0)
    assert abs(detect_ping(weak, RANGES, CFG)[0] - 2.0) < 2.5 * DR


def test_detect_ping_skips_a_weak_diffuse_return_before_the_wall() -> None:
    rng = np.random.default_rng(3)
    # A floor return (+40 counts over 1 m) ahead of a strong wall at 4 m.
    x = profile(rng, [(4.0, 235.0)], floor=20.0, noise_sd=4.0).astype(float)
    x[(RANGES > 2.0) & (RANGES < 3.0)] += 40.0
    r, _ = detect_ping(np.clip(x, 0, 255).astype(np.uint8), RANGES, CFG)
    assert abs(r - 4.0) < 2.5 * DR


def test_detect_ping_ignores_the_ring_down_and_single_spikes() -> None:
    rng = np.random.default_rng(4)
    x = profile(rng, [(3.5, 230.0)], floor=25.0, noise_sd=5.0)
    x[RANGES < 0.25] = 255  # ring-down longer than usual, still inside the 0.3 m blanking
    x[np.searchsorted(RANGES, 1.0)] = 255  # one-sample spike
    assert abs(detect_ping(x, RANGES, CFG)[0] - 3.5) < 2.5 * DR


def test_detect_ping_echo_only_inside_the_blanking_range_is_no_echo() -> None:
    rng = np.random.default_rng(5)
    x = profile(rng, [(0.2, 250.0)], tail_m=0.05)
    assert math.isnan(detect_ping(x, RANGES, CFG)[0])


def test_detect_scan_equals_detect_ping_row_by_row() -> None:
    rng = np.random.default_rng(6)
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), rng)
    det = detect_scan(scan, CFG)
    assert det.range_m.shape == det.strength.shape == det.noise_floor.shape == (400,)
    assert 150 < det.n_echoes < 400
    per_ping = np.array([detect_ping(row, RANGES, CFG) for row in scan.intensities])
    np.testing.assert_array_equal(per_ping[:, 0], det.range_m)  # exact, NaNs included
    np.testing.assert_array_equal(per_ping[:, 1], det.strength)


def test_detect_rejects_bad_input() -> None:
    x = np.zeros(1200, dtype=np.uint8)
    bad = RANGES.copy()
    bad[10] = np.nan
    with pytest.raises(ScanError, match="finite"):
        detect_ping(x, bad, CFG)
    with pytest.raises(ScanError, match="increasing"):
        detect_ping(x, RANGES[::-1].copy(), CFG)
    with pytest.raises(ScanError, match="shape"):
        detect_ping(x, RANGES[:-1], CFG)
    with pytest.raises(ScanError, match="uint8"):
        detect_ping(x.astype(np.float64), RANGES, CFG)  # type: ignore[arg-type]
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), np.random.default_rng(0))
    with pytest.raises(ScanError, match="speed_of_sound"):
        detect_scan(scan, CFG, speed_of_sound_m_s=math.nan)
    with pytest.raises(ValueError, match="detect_k"):
        LineConfig(detect_k=math.nan)


# ------------------------------------------------------------------------------------------
# Lines and their covariance
# ------------------------------------------------------------------------------------------


def noisy_line_points(
    rng: np.random.Generator, d: float, alpha: float, s: NDArray[np.float64], sigma: float
) -> NDArray[np.float64]:
    n = np.array([math.cos(alpha), math.sin(alpha)])
    u = np.array([-n[1], n[0]])
    return d * n + s[:, None] * u + rng.normal(0.0, sigma, s.size)[:, None] * n


def test_tls_fit_recovers_an_exact_line() -> None:
    s = np.linspace(-1.0, 2.5, 40)
    p = noisy_line_points(np.random.default_rng(0), 3.2, math.radians(-140.0), s, 0.0)
    d, a, cov, sigma = fit_line_tls(p, min_sigma_m=0.0)
    assert d == pytest.approx(3.2, abs=1e-12)
    assert a == pytest.approx(math.radians(-140.0), abs=1e-12)
    assert sigma < 1e-9 and np.all(np.abs(cov) < 1e-15)


def test_tls_covariance_matches_monte_carlo() -> None:
    """Reported cov(d, α) vs the empirical one of 3000 fits: variances within a factor 1.5 and
    the correlation (non-zero: the points are off-centre) within 0.05."""
    rng = np.random.default_rng(7)
    d0, a0, sigma = 3.0, math.radians(40.0), 0.01
    s = np.linspace(0.5, 3.0, 50)  # centroid far from the foot of the perpendicular
    fits = []
    covs = []
    for _ in range(3000):
        d, a, cov, _ = fit_line_tls(noisy_line_points(rng, d0, a0, s, sigma))
        fits.append((d, math.remainder(a - a0, 2 * math.pi)))
        covs.append(cov)
    f = np.array(fits)
    emp = np.cov(f.T)
    rep = np.mean(covs, axis=0)
    assert abs(f[:, 0].mean() - d0) < 1e-3 and abs(f[:, 1].mean()) < 1e-3
    for k in (0, 1):
        assert 1 / 1.5 < emp[k, k] / rep[k, k] < 1.5, (emp, rep)
    corr_emp = emp[0, 1] / math.sqrt(emp[0, 0] * emp[1, 1])
    corr_rep = rep[0, 1] / math.sqrt(rep[0, 0] * rep[1, 1])
    assert abs(corr_rep) > 0.5
    assert abs(corr_emp - corr_rep) < 0.05


def test_tls_fit_rejects_too_few_or_non_finite_points() -> None:
    with pytest.raises(ValueError):
        fit_line_tls(np.zeros((2, 2)))
    p = np.ones((5, 2))
    p[2, 0] = np.nan
    with pytest.raises(ValueError):
        fit_line_tls(p)


# ------------------------------------------------------------------------------------------
# Corners
# ------------------------------------------------------------------------------------------


def test_intersection_of_the_paper_walls() -> None:
    # Body walls of the paper's set-up: ahead at 4 m, right at 4 m, left at 3 m.
    np.testing.assert_allclose(intersect_walls(4.0, 0.0, 4.0, math.pi / 2), [4.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(intersect_walls(4.0, 0.0, 3.0, -math.pi / 2), [4.0, -3.0],
                               atol=1e-12)
    assert intersect_walls(4.0, 0.3, 2.0, 0.3) is None


@pytest.mark.parametrize("params", [(4.0, 0.0, 4.0, math.pi / 2), (2.5, -0.4, 3.1, 1.9),
                                    (1.0, 3.0, 6.0, -2.2)])
def test_corner_jacobian_matches_numerical(params: tuple[float, float, float, float]) -> None:
    j = corner_jacobian(*params)
    num = np.zeros((2, 4))
    h = 1e-6
    for k in range(4):
        up, dn = list(params), list(params)
        up[k] += h
        dn[k] -= h
        pu, pd = intersect_walls(*up), intersect_walls(*dn)  # type: ignore[arg-type]
        assert pu is not None and pd is not None
        num[:, k] = (pu - pd) / (2 * h)
    np.testing.assert_allclose(j, num, rtol=1e-6, atol=1e-8)


def test_corner_covariance_matches_monte_carlo() -> None:
    """Two noisy walls fitted by TLS and intersected 2000 times: the empirical covariance of the
    corner vs the propagated ``J blockdiag(C1, C2) Jᵀ`` (variances within a factor 1.5)."""
    rng = np.random.default_rng(8)
    sigma = 0.01
    s1 = np.linspace(-3.0, 2.5, 60)  # wall ahead at 4 m, corner at its end (y = 4)
    s2 = np.linspace(-3.0, 3.0, 60)  # wall to the right at 4 m (normal +90°)
    corners, covs = [], []
    for _ in range(2000):
        d1, a1, c1, _ = fit_line_tls(noisy_line_points(rng, 4.0, 0.0, s1, sigma))
        d2, a2, c2, _ = fit_line_tls(noisy_line_points(rng, 4.0, math.pi / 2, -s2, sigma))
        p = intersect_walls(d1, a1, d2, a2)
        assert p is not None
        j = corner_jacobian(d1, a1, d2, a2)
        c4 = np.zeros((4, 4))
        c4[:2, :2], c4[2:, 2:] = c1, c2
        corners.append(p)
        covs.append(j @ c4 @ j.T)
    c = np.array(corners)
    emp, rep = np.cov(c.T), np.mean(covs, axis=0)
    np.testing.assert_allclose(c.mean(axis=0), [4.0, 4.0], atol=2e-3)
    for k in (0, 1):
        assert 1 / 1.5 < emp[k, k] / rep[k, k] < 1.5, (emp, rep)


# ------------------------------------------------------------------------------------------
# Extraction on hand-built scans
# ------------------------------------------------------------------------------------------


def test_extract_features_on_a_synthetic_paper_scan() -> None:
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), np.random.default_rng(9))
    ext = extract_features(scan, SonarMount(), CFG)
    assert len(ext.walls) == 3, [(w.distance_m, w.normal_rad) for w in ext.walls]
    for d, a in ((4.0, 0.0), (4.0, math.pi / 2), (3.0, -math.pi / 2)):
        w = wall_near(ext.walls, d, a)
        assert abs(w.distance_m - d) < 0.01
        assert abs(math.remainder(w.normal_rad - a, 2 * math.pi)) < math.radians(0.3)
        assert w.n_points > 50
        assert np.all(np.linalg.eigvalsh(w.cov) > 0)
        assert 0 <= w.t_ns <= int(scan.t_ns[-1])
    xy = sorted((tuple(np.round(c.xy_m, 1)) for c in ext.corners), key=lambda v: -v[1])
    assert xy == [(4.0, 4.0), (4.0, -3.0)]
    for c in ext.corners:
        assert np.all(np.linalg.eigvalsh(c.cov) > 0) and len(c.walls) == 2


def test_extract_features_applies_the_mount_and_a_deskew() -> None:
    mount = SonarMount(mount_yaw_deg=90.0, mount_xyz_m=(0.3, -0.1, 0.2))
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), np.random.default_rng(10), mount)
    ext = extract_features(scan, mount, CFG)
    w = wall_near(ext.walls, 4.0, 0.0)
    assert abs(w.distance_m - 4.0) < 0.01  # body frame: the head offset is taken out
    # A constant de-skew of (0.5 m forward, 0) shifts every point, so the wall ahead moves 0.5 m.
    dk = np.tile([0.5, 0.0, 0.0], (scan.n_pings, 1))
    ext2 = extract_features(scan, mount, CFG, deskew=dk)
    assert abs(wall_near(ext2.walls, 4.5, 0.0).distance_m - 4.5) < 0.01
    with pytest.raises(ScanError, match="deskew"):
        extract_features(scan, mount, CFG, deskew=dk[:-1])
    dk[3, 2] = np.nan
    with pytest.raises(ScanError, match="non-finite"):
        extract_features(scan, mount, CFG, deskew=dk)


def test_extract_features_is_reproducible_and_takes_an_injected_rng() -> None:
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), np.random.default_rng(11))
    det = detect_scan(scan, CFG)
    a = extract_features(scan, SonarMount(), CFG, detections=det)
    b = extract_features(scan, SonarMount(), CFG, detections=det)
    assert [w.distance_m for w in a.walls] == [w.distance_m for w in b.walls]
    c = extract_features(scan, SonarMount(), CFG, detections=det, rng=np.random.default_rng(99))
    for w in c.walls:  # another RANSAC draw, the same walls to within a millimetre
        assert abs(wall_near(a.walls, w.distance_m, w.normal_rad).distance_m - w.distance_m) < 1e-3


def scan_of_points(p: NDArray[np.float64]) -> tuple[Scan, BeamDetections]:
    """A scan and detections whose echo points are ``p`` (bearings quantised to 1 grad)."""
    n = p.shape[0]
    r = np.hypot(p[:, 0], p[:, 1])
    angle = np.mod(np.rint(np.arctan2(p[:, 1], p[:, 0]) * 200 / math.pi), 400).astype(np.int64)
    scan = Scan(np.arange(n, dtype=np.int64), angle, np.zeros((n, 10), np.uint8), 222)
    return scan, BeamDetections(r, np.full(n, 200.0), np.zeros(n), np.ones(n))


def test_lines_that_meet_mid_way_are_not_a_corner_but_a_corner_with_strays_is() -> None:
    rng = np.random.default_rng(17)
    wall = noisy_line_points(rng, 3.0, 0.0, np.linspace(-2.0, 2.0, 60), 0.003)  # x = 3
    stub = noisy_line_points(rng, 1.0, -math.pi / 2, np.linspace(1.0, 2.9, 30), 0.003)  # y = −1
    scan, det = scan_of_points(np.concatenate([wall, stub]))
    ext = extract_features(scan, SonarMount(), CFG, detections=det)
    assert len(ext.walls) == 2 and ext.corners == ()  # (3, −1) is mid-way along x = 3
    # The same wall ending at y = −1, with 3 stray points past the end: a corner.
    end = noisy_line_points(rng, 3.0, 0.0, np.concatenate([np.linspace(-1.0, 2.0, 50),
                                                          [-1.2, -1.3, -1.45]]), 0.003)
    scan, det = scan_of_points(np.concatenate([end, stub]))
    ext = extract_features(scan, SonarMount(), CFG, detections=det)
    assert len(ext.corners) == 1
    np.testing.assert_allclose(ext.corners[0].xy_m, [3.0, -1.0], atol=0.01)


def test_gap_split_drops_an_isolated_collinear_cluster_and_merge_joins_pieces() -> None:
    """Points of one wall in two pieces 1.5 m apart (too far to bridge) plus a 6-point cluster on
    the same line 4 m beyond: the pieces are merged into one wall, the cluster is left out."""
    rng = np.random.default_rng(12)
    s = np.concatenate([np.linspace(-3.0, -0.5, 40), np.linspace(1.0, 3.0, 30),
                        np.linspace(7.0, 7.2, 6)])
    scan, det = scan_of_points(noisy_line_points(rng, 4.0, 0.0, s, 0.003))
    ext = extract_features(scan, SonarMount(), CFG, detections=det)
    assert len(ext.walls) == 1
    w = ext.walls[0]
    assert w.n_points == 70
    ys = sorted(w.endpoints_m[:, 1])
    assert ys[0] == pytest.approx(-3.0, abs=0.1) and ys[1] == pytest.approx(3.0, abs=0.1)


def test_extract_features_with_no_echoes_gives_a_reason_and_no_fix() -> None:
    rng = np.random.default_rng(13)
    rows = np.stack([profile(rng, []) for _ in range(400)])
    scan = Scan(np.arange(400, dtype=np.int64), np.arange(400, dtype=np.int64), rows, 222)
    ext = extract_features(scan, SonarMount(), CFG)
    assert ext.walls == () and ext.corners == () and "no echoes" in ext.reason
    fix = pose_fix(ext, PAPER_POOL, yaw_prior_rad=0.0)
    assert not fix.ok and "need ≥ 2 non-parallel walls or ≥ 2 corners" in fix.reason


def test_one_wall_in_range_gives_no_fix() -> None:
    scan = synthetic_scan(PAPER_POOL, (12.5, 1.5, 0.3), np.random.default_rng(14))
    ext = extract_features(scan, SonarMount(), CFG)
    assert len(ext.walls) == 1 and abs(ext.walls[0].distance_m - 1.5) < 0.01
    fix = pose_fix(ext, PAPER_POOL, yaw_prior_rad=0.3)
    assert fix.best is None and "1 wall only" in fix.reason


def test_two_parallel_walls_give_no_fix() -> None:
    scan = synthetic_scan(PAPER_POOL, (12.5, 3.5, 0.0), np.random.default_rng(15))
    ext = extract_features(scan, SonarMount(), CFG)
    assert len(ext.walls) == 2 and ext.corners == ()
    fix = pose_fix(ext, PAPER_POOL, yaw_prior_rad=0.0)
    assert fix.best is None and "parallel" in fix.reason


def test_nan_detections_are_no_echoes_and_bad_detections_are_rejected() -> None:
    scan = synthetic_scan(PAPER_POOL, (21.0, 3.0, 0.0), np.random.default_rng(16))
    det = detect_scan(scan, CFG)
    r = det.range_m.copy()
    r[::2] = np.nan
    half = extract_features(scan, SonarMount(), CFG,
                            detections=BeamDetections(r, det.strength, det.noise_floor,
                                                      det.noise_sigma))
    assert len(half.walls) == 3
    with pytest.raises(ScanError, match="detections"):
        extract_features(scan, SonarMount(), CFG,
                         detections=BeamDetections(r[:-1], det.strength, det.noise_floor,
                                                   det.noise_sigma))


# ------------------------------------------------------------------------------------------
# The paper's set-up on the simulator
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_runs() -> list[tuple[Any, Any]]:
    sim = pytest.importorskip("sonar.sim")
    out = []
    for seed in range(5):
        s = sim.SonarSimulator(PAPER_POOL, sim.SonarSimConfig(range_m=5.0), SonarMount(),
                               rng=np.random.default_rng(seed))
        scan = s.turn(sim.static_trajectory(21.0, 3.0, 0.0))
        ext = extract_features(scan, SonarMount(), CFG)
        out.append((ext, pose_fix(ext, PAPER_POOL, yaw_prior_rad=0.0)))
    return out


@pytest.mark.slow
def test_paper_setup_walls_and_corners_in_the_body_frame(paper_runs: list[Any]) -> None:
    for ext, _ in paper_runs:
        assert len(ext.walls) == 3
        # y right, bearings clockwise: the long wall at y = 7 is to the right (+90°).
        for d, a in ((4.0, 0.0), (4.0, math.pi / 2), (3.0, -math.pi / 2)):
            w = wall_near(ext.walls, d, a)
            assert abs(w.distance_m - d) < 0.02
            assert abs(math.remainder(w.normal_rad - a, 2 * math.pi)) < math.radians(0.5)
        got = {tuple(np.round(c.xy_m)): c.xy_m for c in ext.corners}
        assert set(got) == {(4.0, 4.0), (4.0, -3.0)}
        np.testing.assert_allclose(got[(4.0, 4.0)], [4.0, 4.0], atol=0.05)
        np.testing.assert_allclose(got[(4.0, -3.0)], [4.0, -3.0], atol=0.05)


@pytest.mark.slow
def test_paper_setup_pose_fix_on_the_simulator(paper_runs: list[Any]) -> None:
    for _, fix in paper_runs:
        assert fix.ok, fix.reason
        b = fix.best
        assert abs(b.x_m - 21.0) <= 0.08 and abs(b.y_m - 3.0) <= 0.08
        assert abs(b.yaw_rad) < math.radians(0.5)
        # The rectangle's half-turn twin is reported, and the compass chose.
        assert fix.ambiguous and "yaw prior" in fix.reason
        twin = fix.alternatives[0]
        assert abs(twin.x_m - 4.0) < 0.08 and abs(twin.y_m - 4.0) < 0.08
        assert abs(abs(twin.yaw_rad) - math.pi) < math.radians(0.5)
        sd = np.sqrt(np.diag(b.cov))
        assert np.all(sd > 0) and np.all(sd[:2] < 0.05)


@pytest.mark.slow
def test_l_pool_on_the_simulator_is_a_unique_fix() -> None:
    sim = pytest.importorskip("sonar.sim")
    pool = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
    yaw = math.radians(-20.0)
    s = sim.SonarSimulator(pool, sim.SonarSimConfig(range_m=5.0), SonarMount(),
                           rng=np.random.default_rng(3))
    ext = extract_features(s.turn(sim.static_trajectory(7.0, 2.2, yaw)), SonarMount(), CFG)
    fix = pose_fix(ext, pool)  # no prior needed: the L has no symmetry
    assert fix.ok and not fix.ambiguous and fix.alternatives == ()
    b = fix.best
    assert abs(b.x_m - 7.0) < 0.05 and abs(b.y_m - 2.2) < 0.05
    assert abs(b.yaw_rad - yaw) < math.radians(0.5)


def test_incidence_correction_removes_the_leading_edges_oblique_bias() -> None:
    """On the simulated Ping360 (the bench scenarios' set-up, still at 3–4 m from three walls),
    the leading edge is short at oblique incidence; the correction with the pipeline's defaults
    leaves every incidence band's median within 1 cm of the ray-cast range."""
    from navfilter.fusion.pipeline import PipelineConfig
    from navfilter.runtime.vehiclesim import get_scenario
    from sonar.sim import SonarSimulator, static_trajectory

    sc = get_scenario("static")
    pool = PoolMap.rectangle(25.0, 7.0)
    sim = SonarSimulator(pool, sc.sonar, sc.mount, rng=np.random.default_rng(11))
    cfg = PipelineConfig(pool)
    angles = np.tile(np.arange(0, 400, 2), 3)
    pings = sim.sweep(static_trajectory(21.0, 3.0, 0.3), 0, angles)
    rows = []
    for p in pings:
        r, _ = detect_ping(p.intensities, sample_ranges_m(p.n_samples, p.sample_period_ticks),
                           cfg.lines)
        truth, _, cos_inc = pool.raycast((21.0, 3.0), 0.3 + sc.mount.bearing_rad(p.angle_grad))
        if math.isfinite(r) and abs(r - truth[0]) < 0.3:
            rows.append((r, truth[0], cos_inc[0]))
    r, truth, cos_inc = np.array(rows).T
    fixed = incidence_corrected_range_m(r, cos_inc, cfg.echo_normal_bias_m,
                                        cfg.echo_shortening_m, cfg.echo_shortening_full_range_m)
    inc_deg = np.degrees(np.arccos(cos_inc))
    bands = [(0, 15), (15, 30), (30, 45), (45, 60)]
    raw = [float(np.median((r - truth)[(inc_deg >= a) & (inc_deg < b)])) for a, b in bands]
    new = [float(np.median((fixed - truth)[(inc_deg >= a) & (inc_deg < b)])) for a, b in bands]
    assert raw[0] > 0.005 and raw[3] < -0.03, raw  # +1 cm square on, −3 cm or worse at 45–60°
    assert max(abs(v) for v in new) < 0.01, new


def test_incidence_corrected_range_formula() -> None:
    r = np.array([1.0, 2.0, 4.0, 4.0, 4.0])
    cos_i = np.cos(np.radians([45.0, 45.0, 45.0, 0.0, 85.0]))
    out = incidence_corrected_range_m(r, cos_i, 0.01, 0.04, 2.0)
    # r − b₀ + a · min(tan i, 2.5) · min(r, 2)/2
    np.testing.assert_allclose(out, [1.0 - 0.01 + 0.04 * 0.5, 2.0 - 0.01 + 0.04,
                                     4.0 - 0.01 + 0.04, 4.0 - 0.01, 4.0 - 0.01 + 0.04 * 2.5],
                               atol=1e-12)
    np.testing.assert_array_equal(incidence_corrected_range_m(r, cos_i, 0.0, 0.0, 2.0), r)
