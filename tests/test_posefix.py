"""Single-shot pose fix (sonar.posefix) on exact and noisy synthetic walls and corners."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from sonar.features import CornerFeature, Extraction, WallFeature
from sonar.geometry import rotation, wrap_angle
from sonar.lines import corner_jacobian, intersect_walls
from sonar.poolmap import Line, PoolMap
from sonar.posefix import PoseFixConfig, pose_fix

RECT = PoolMap.rectangle(25.0, 7.0)
L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
SIG_D, SIG_A = 0.005, math.radians(0.1)


def exact_extraction(
    pool: PoolMap,
    pose: tuple[float, float, float],
    rng: np.random.Generator | None = None,
    range_m: float = 5.0,
    min_hits: int = 12,
    with_corners: bool = True,
) -> Extraction:
    """What a perfect extractor sees from ``pose``: one wall per segment hit by ≥ ``min_hits`` of
    400 rays within ``range_m`` (body frame, Hesse form, covariance diag(SIG_D², SIG_A²)), the
    corners of every pair of those walls at a convex map corner, and the hit points. With
    ``rng``, the walls are perturbed by draws from their covariance."""
    x, y, yaw = pose
    t = np.array([x, y])
    bearings = np.arange(400) * (2 * math.pi / 400)
    r, seg, _ = pool.raycast(t, yaw + bearings, range_m)
    hit = np.isfinite(r)
    pts = np.stack([r[hit] * np.cos(bearings[hit]), r[hit] * np.sin(bearings[hit])], axis=-1)
    seg_hit = seg[hit]
    walls: list[WallFeature] = []
    wall_seg: list[int] = []
    cov = np.diag([SIG_D**2, SIG_A**2])
    for k in np.unique(seg_hit):
        p = pts[seg_hit == k]
        if len(p) < min_hits:
            continue
        p0, p1 = pool.segments_m[k]
        line = Line.through(p0, p1).in_body(t, yaw)
        d, a = line.distance_m, line.normal_rad
        if rng is not None:
            d, a = rng.multivariate_normal([d, a], cov)
        u = np.array([-math.sin(a), math.cos(a)])
        s = p @ u
        foot = d * np.array([math.cos(a), math.sin(a)])
        ends = np.stack([foot + s.min() * u, foot + s.max() * u])
        walls.append(WallFeature(float(d), float(wrap_angle(a)), cov.copy(), ends, len(p), 0))
        wall_seg.append(int(k))
    corners: list[CornerFeature] = []
    if with_corners:
        for c in pool.corners:
            if not c.convex or not set(c.walls) <= set(wall_seg):
                continue
            i, j = wall_seg.index(c.walls[0]), wall_seg.index(c.walls[1])
            wi, wj = walls[i], walls[j]
            xy = intersect_walls(wi.distance_m, wi.normal_rad, wj.distance_m, wj.normal_rad)
            assert xy is not None
            jac = corner_jacobian(wi.distance_m, wi.normal_rad, wj.distance_m, wj.normal_rad)
            c4 = np.zeros((4, 4))
            c4[:2, :2], c4[2:, 2:] = wi.cov, wj.cov
            corners.append(CornerFeature(xy, jac @ c4 @ jac.T, (i, j)))
    return Extraction(tuple(walls), tuple(corners), pts)


def pose_err(h: object, pose: tuple[float, float, float]) -> NDArray[np.float64]:
    return np.array([h.x_m - pose[0], h.y_m - pose[1],  # type: ignore[attr-defined]
                     float(wrap_angle(h.yaw_rad - pose[2]))])  # type: ignore[attr-defined]


def twin_of(pool: PoolMap, pose: tuple[float, float, float]) -> tuple[float, float, float]:
    theta, c = pool.symmetries[1]
    t = rotation(theta) @ np.array(pose[:2]) + c
    return float(t[0]), float(t[1]), float(wrap_angle(pose[2] + theta))


# ------------------------------------------------------------------------------------------
# Exact walls
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose", [(21.0, 3.0, 0.0), (3.0, 2.0, 0.7), (21.0, 4.5, -2.0),
                                  (22.5, 3.5, 3.0), (4.0, 3.5, math.radians(30.0))])
def test_rectangle_exact_walls_give_the_pose_and_its_half_turn_twin(
    pose: tuple[float, float, float],
) -> None:
    ext = exact_extraction(RECT, pose)
    assert len(ext.walls) >= 2
    fix = pose_fix(ext, RECT, yaw_prior_rad=pose[2])
    assert fix.ok, fix.reason
    np.testing.assert_allclose(pose_err(fix.best, pose), 0.0, atol=1e-6)
    # The twin is reported (and fits as well), the choice is the compass's.
    assert fix.ambiguous and "yaw prior" in fix.reason
    twin = twin_of(RECT, pose)
    assert any(np.all(np.abs(pose_err(a, twin)) < 1e-6) for a in fix.alternatives)
    assert all(m >= 0 for m in fix.best.matched_walls)
    assert np.all(np.linalg.eigvalsh(fix.best.cov) > 0)


def test_without_a_prior_the_rectangle_is_ambiguous_and_the_prior_picks_either_twin() -> None:
    pose = (21.0, 3.0, 0.0)
    ext = exact_extraction(RECT, pose)
    free = pose_fix(ext, RECT)
    assert free.ambiguous and "no prior" in free.reason
    both = [free.best, *free.alternatives]
    assert any(np.all(np.abs(pose_err(h, pose)) < 1e-6) for h in both)
    assert any(np.all(np.abs(pose_err(h, (4.0, 4.0, math.pi))) < 1e-6) for h in both)
    assert free.alternatives[0].cost == pytest.approx(free.best.cost, abs=1e-6)
    for prior, want in ((0.2, pose), (math.pi - 0.2, (4.0, 4.0, math.pi))):
        fix = pose_fix(ext, RECT, yaw_prior_rad=prior)
        np.testing.assert_allclose(pose_err(fix.best, want), 0.0, atol=1e-6)
        assert fix.ambiguous and len(fix.alternatives) == 1
    # A position prior also decides.
    fix = pose_fix(ext, RECT, xy_prior_m=(5.0, 4.0), xy_prior_sigma_m=2.0)
    np.testing.assert_allclose(pose_err(fix.best, (4.0, 4.0, math.pi)), 0.0, atol=1e-6)
    assert "position prior" in fix.reason


@pytest.mark.parametrize("pose", [(7.0, 2.2, math.radians(-20.0)), (2.0, 1.5, 1.0),
                                  (8.5, 2.5, -2.5), (2.5, 5.0, math.radians(95.0))])
def test_l_pool_exact_walls_give_a_unique_fix(pose: tuple[float, float, float]) -> None:
    ext = exact_extraction(L_POOL, pose)
    fix = pose_fix(ext, L_POOL)  # no prior: the L has no symmetry to resolve
    assert fix.ok, fix.reason
    np.testing.assert_allclose(pose_err(fix.best, pose), 0.0, atol=1e-6)
    assert not fix.ambiguous and fix.alternatives == () and fix.reason == ""


def test_l_pool_arm_ends_look_alike_and_are_reported_as_such() -> None:
    """At (2, 6) facing up the vertical arm, the scan looks exactly like one at (8, 2) facing the
    end of the horizontal arm (a 4 m wide corridor ending in a wall): no symmetry of the map, but
    a local ambiguity, reported as an alternative and resolved only by the prior."""
    pose = (2.0, 6.0, math.radians(100.0))
    ext = exact_extraction(L_POOL, pose)
    free = pose_fix(ext, L_POOL)
    assert free.ambiguous and "other pose" in free.reason
    both = [free.best, *free.alternatives]
    assert any(np.all(np.abs(pose_err(h, pose)) < 1e-6) for h in both)
    assert any(np.all(np.abs(pose_err(h, (8.0, 2.0, math.radians(10.0)))) < 1e-6) for h in both)
    fix = pose_fix(ext, L_POOL, yaw_prior_rad=pose[2])
    np.testing.assert_allclose(pose_err(fix.best, pose), 0.0, atol=1e-6)


def test_pool_with_an_obstacle_matches_its_face_and_keeps_the_fix() -> None:
    # A 3 m platform edge in a 12 × 8 pool, seen from below at 1.5 m.
    pool = PoolMap.from_points([[0, 0], [12, 0], [12, 8], [0, 8]], [[[6.0, 5.0], [9.0, 5.0]]])
    pose = (8.0, 3.5, 0.4)
    ext = exact_extraction(pool, pose)
    assert len(ext.walls) == 3  # right wall, bottom wall, the obstacle (top wall occluded)
    fix = pose_fix(ext, pool)
    assert fix.ok, fix.reason
    np.testing.assert_allclose(pose_err(fix.best, pose), 0.0, atol=1e-6)
    assert 4 in fix.best.matched_walls  # segment 4: the obstacle, after the 4 walls


def test_corners_only_as_from_the_papers_pipeline() -> None:
    pose = (21.0, 3.0, 0.1)
    full = exact_extraction(RECT, pose, range_m=7.0)
    corners = tuple(CornerFeature(c.xy_m, np.diag([1e-4, 1e-4])) for c in full.corners)
    assert len(corners) == 2
    fix = pose_fix(Extraction((), corners), RECT, yaw_prior_rad=0.0)
    assert fix.ok, fix.reason
    np.testing.assert_allclose(pose_err(fix.best, pose), 0.0, atol=1e-6)
    assert sorted(fix.best.matched_corners) == [1, 2]
    assert fix.ambiguous  # the twin sees the same two corners


def test_corners_from_walls_label_the_match_without_double_counting() -> None:
    pose = (21.0, 3.0, 0.0)
    with_c = pose_fix(exact_extraction(RECT, pose), RECT, yaw_prior_rad=0.0)
    without = pose_fix(exact_extraction(RECT, pose, with_corners=False), RECT, yaw_prior_rad=0.0)
    assert sorted(with_c.best.matched_corners) == [1, 2]
    # The corners are functions of the walls: the information (so the covariance) is the same.
    np.testing.assert_allclose(with_c.best.cov, without.best.cov, rtol=1e-9)


# ------------------------------------------------------------------------------------------
# Noisy walls: the covariance is honest
# ------------------------------------------------------------------------------------------


def test_fix_covariance_is_consistent_under_wall_noise() -> None:
    """Walls drawn from their covariance 300 times: the mean NEES of the fix is ~3 (3 DoF)."""
    rng = np.random.default_rng(0)
    pose = (21.0, 3.0, 0.0)
    nees = []
    for _ in range(300):
        fix = pose_fix(exact_extraction(RECT, pose, rng), RECT, yaw_prior_rad=0.0)
        assert fix.ok
        e = pose_err(fix.best, pose)
        nees.append(float(e @ np.linalg.solve(fix.best.cov, e)))
    assert 2.5 < np.mean(nees) < 3.5


# ------------------------------------------------------------------------------------------
# Bad input: no fix with a reason, never a wrong one reported as good
# ------------------------------------------------------------------------------------------


def test_too_few_features_give_no_fix_with_the_reason() -> None:
    assert "no wall" in pose_fix(Extraction(), RECT).reason
    ext = exact_extraction(RECT, (21.0, 3.0, 0.0))
    one = Extraction(ext.walls[:1])
    r = pose_fix(one, RECT)
    assert r.best is None and "1 wall only" in r.reason
    par = tuple(w for w in ext.walls if abs(math.sin(w.normal_rad)) > 0.9)
    r = pose_fix(Extraction(par), RECT)
    assert len(par) == 2 and r.best is None and "parallel" in r.reason


def test_non_finite_features_are_ignored_and_said_so() -> None:
    ext = exact_extraction(RECT, (21.0, 3.0, 0.0))
    w = ext.walls
    bad = (WallFeature(math.nan, w[0].normal_rad, w[0].cov, w[0].endpoints_m, 10),
           WallFeature(w[1].distance_m, w[1].normal_rad, np.full((2, 2), np.nan),
                       w[1].endpoints_m, 10), *w[2:])
    r = pose_fix(Extraction(bad), RECT, yaw_prior_rad=0.0)
    assert r.best is None and "2 wall(s) with non-finite or invalid values ignored" in r.reason
    # With the good walls kept the fix is still right, and the note stays in the reason.
    r = pose_fix(Extraction(bad + w[:2]), RECT, yaw_prior_rad=0.0)
    assert r.ok and "ignored" in r.reason
    np.testing.assert_allclose(pose_err(r.best, (21.0, 3.0, 0.0)), 0.0, atol=1e-6)


def test_bad_priors_give_no_fix() -> None:
    ext = exact_extraction(RECT, (21.0, 3.0, 0.0))
    assert "yaw prior" in pose_fix(ext, RECT, yaw_prior_rad=math.nan).reason
    assert "yaw prior" in pose_fix(ext, RECT, yaw_prior_rad=0.0, yaw_prior_sigma_rad=0.0).reason
    assert "together" in pose_fix(ext, RECT, xy_prior_m=(1.0, 2.0)).reason
    assert not pose_fix(ext, RECT, xy_prior_m=(np.nan, 2.0), xy_prior_sigma_m=1.0).ok


def test_walls_that_fit_no_place_in_the_map_give_no_fix() -> None:
    # Two walls 60° apart: a rectangle has only right angles.
    cov = np.diag([SIG_D**2, SIG_A**2])
    ends = np.array([[2.0, -1.0], [2.0, 1.0]])
    walls = (WallFeature(2.0, 0.0, cov, ends, 40),
             WallFeature(2.5, math.radians(60.0), cov,
                         np.array([[0.4, 2.6], [2.2, 1.6]]), 40))
    r = pose_fix(Extraction(walls), RECT, yaw_prior_rad=0.0)
    assert r.best is None and "no consistent match" in r.reason


def test_echoes_behind_map_walls_reject_a_hypothesis() -> None:
    """Exact walls of the true pose, plus echo points of a wall 2 m beyond the map's wall ahead:
    every pose must then put echoes behind a wall, so there is no fix rather than a bad one."""
    pose = (21.0, 3.0, 0.0)
    ext = exact_extraction(RECT, pose)
    far = np.stack([np.full(200, 6.0), np.linspace(-2.5, 3.5, 200)], axis=-1)
    pts = np.concatenate([ext.points_m, far])
    r = pose_fix(Extraction(ext.walls, ext.corners, pts), RECT, yaw_prior_rad=0.0,
                 config=PoseFixConfig(max_free_space_violations=0.15))
    assert r.best is None and "echoes behind map walls" in r.reason
