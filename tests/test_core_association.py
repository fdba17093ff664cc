"""navfilter.core.association: gating, joint compatibility, outliers, the symmetric twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.core.association import (
    AssociationConfig,
    associate,
    map_landmarks,
    resolve_symmetric,
)
from navfilter.core.gating import chi2_gate
from navfilter.core.measurement import CornerBody, WallLine
from navfilter.core.state import DIM, Belief, State
from sonar.features import CornerFeature, Extraction, PoseFix, PoseHypothesis, WallFeature
from sonar.geometry import rotation, wrap_angle
from sonar.poolmap import Line, PoolMap
from sonar.posefix import pose_fix

RECT = PoolMap.rectangle(25.0, 7.0)
TRUTH = (21.0, 3.0, 0.0)
SIG_D, SIG_A = 0.01, math.radians(0.3)
WALL_COV = np.diag([SIG_D**2, SIG_A**2])


def belief_at(pose: tuple[float, float, float], sigma_xy: float = 0.05,
              sigma_yaw: float = math.radians(2.0)) -> Belief:
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW]] = pose
    P = np.diag([sigma_xy**2, sigma_xy**2, sigma_yaw**2, 0.01, 0.01, 0.01, 1e-3, 1e-3, 1.0])
    return Belief(0, x, P)


def wall_seen(pool: PoolMap, k: int, pose: tuple[float, float, float],
              shift_m: float = 0.0) -> WallFeature:
    """Map segment ``k`` as the extractor sees it from ``pose`` (exact), optionally moved
    ``shift_m`` nearer; its endpoints are the visible part of the segment within 5 m."""
    t = np.array(pose[:2])
    p0, p1 = pool.segments_m[k]
    line = Line.through(p0, p1).in_body(t, pose[2])
    d, a = line.distance_m - shift_m, line.normal_rad
    r = rotation(pose[2])
    s = np.linspace(0.0, 1.0, 201)[:, None]
    pts = (p0 + s * (p1 - p0) - t) @ r  # body frame
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= 5.0]
    u = np.array([-math.sin(a), math.cos(a)])
    foot = d * np.array([math.cos(a), math.sin(a)])
    proj = pts @ u
    ends = np.stack([foot + proj.min() * u, foot + proj.max() * u])
    return WallFeature(float(d), float(wrap_angle(a)), WALL_COV.copy(), ends, len(pts), 0)


def exact_walls(pose: tuple[float, float, float] = TRUTH) -> tuple[WallFeature, ...]:
    # From (21, 3): bottom (segment 0, y=0, 3 m), right (1, x=25, 4 m), top (2, y=7, 4 m).
    return tuple(wall_seen(RECT, k, pose) for k in (0, 1, 2))


def test_map_landmarks_are_the_outward_lines_of_the_counter_clockwise_polygon() -> None:
    lm = map_landmarks(RECT)
    assert lm.wall_ids == ("wall:0", "wall:1", "wall:2", "wall:3")
    x = belief_at(TRUTH).x
    # Interior pose: every face predicts a positive distance; the values are the pool's.
    d = [w.h(x)[0] for w in lm.walls]
    np.testing.assert_allclose(d, [3.0, 4.0, 4.0, 21.0], atol=1e-12)
    assert lm.corner_ids == ("corner:0", "corner:1", "corner:2", "corner:3")
    assert map_landmarks(RECT) is lm  # cached per map


def test_exact_walls_match_their_map_walls_and_predict_the_observation() -> None:
    b = belief_at(TRUTH)
    ext = Extraction(exact_walls())
    a = associate(b, RECT, ext)
    assert a.wall_matches == ("wall:0", "wall:1", "wall:2")
    assert a.rejected == 0 and len(a.measurements) == 3
    for m, w in zip(a.measurements, ext.walls, strict=True):
        assert isinstance(m.model, WallLine)
        np.testing.assert_allclose(m.model.h(b.x), [w.distance_m, w.normal_rad], atol=1e-9)
        np.testing.assert_array_equal(m.R, w.cov)
        assert m.gate_chi2 == pytest.approx(chi2_gate(2))
    assert a.dof == 6 and a.joint_nis == pytest.approx(0.0, abs=1e-9)


def test_a_false_wall_one_metre_off_is_rejected_and_the_true_ones_accepted() -> None:
    b = belief_at(TRUTH)  # σ 5 cm: a wall 1 m off is 20σ away
    ghost = wall_seen(RECT, 1, TRUTH, shift_m=1.0)
    a = associate(b, RECT, Extraction((*exact_walls(), ghost)))
    assert a.wall_matches == ("wall:0", "wall:1", "wall:2", None)
    assert a.rejected == 1
    assert any(r.startswith("wall 3: no map wall inside the gate") for r in a.reasons)


def test_two_walls_cannot_take_the_same_map_wall_the_better_one_wins() -> None:
    # With σ_xy 0.5 m the ghost 1 m off is individually inside the gate of the right wall;
    # only one observation may have it, and the joint test keeps the compatible one.
    b = belief_at(TRUTH, sigma_xy=0.5)
    ghost = wall_seen(RECT, 1, TRUTH, shift_m=1.0)
    a = associate(b, RECT, Extraction((ghost, *exact_walls())))
    assert a.wall_matches == (None, "wall:0", "wall:1", "wall:2")
    assert a.rejected == 1
    assert "left out by the joint compatibility test" in a.reasons[0]


def test_a_multipath_ghost_corner_is_rejected_and_the_true_corner_kept() -> None:
    b = belief_at(TRUTH, sigma_xy=0.1)
    cov = np.diag([0.02**2, 0.02**2])
    true_c = CornerFeature(np.array([4.0, 4.0]), cov)  # map (25, 7) in the body frame
    ghost = CornerFeature(np.array([5.2, 4.9]), cov)  # a second-bounce echo beyond it
    a = associate(b, RECT, Extraction((), (true_c, ghost)))
    assert a.corner_matches == ("corner:2", None)
    assert a.rejected == 1 and len(a.measurements) == 1
    assert isinstance(a.measurements[0].model, CornerBody)
    np.testing.assert_allclose(a.measurements[0].model.h(b.x), [4.0, 4.0], atol=1e-12)


def test_corners_derived_from_walls_are_redundant_not_rejected() -> None:
    b = belief_at(TRUTH)
    walls = exact_walls()
    c = CornerFeature(np.array([4.0, -3.0]), np.eye(2) * 1e-4, (0, 1))
    a = associate(b, RECT, Extraction(walls, (c,)))
    assert a.rejected == 0 and a.corner_matches == (None,)
    assert len(a.measurements) == 3 and "redundant" in a.reasons[0]
    a2 = associate(b, RECT, Extraction(walls, (c,)), config=AssociationConfig(use_wall_corners=True))
    assert a2.corner_matches == ("corner:1",) and len(a2.measurements) == 4


def test_the_twin_pose_does_not_capture_the_walls_when_the_belief_has_the_heading() -> None:
    # The extraction from the truth seen by a belief at the truth: matched as the truth's walls,
    # never as the twin's (at (4, 4, π) the same body walls are segments 2, 3, 0).
    a = associate(belief_at(TRUTH), RECT, Extraction(exact_walls()))
    assert a.wall_matches == ("wall:0", "wall:1", "wall:2")
    # A belief at the twin matches the twin's segments: association follows the belief.
    twin = (4.0, 4.0, math.pi)
    a2 = associate(belief_at(twin), RECT, Extraction(exact_walls()))
    assert a2.wall_matches == ("wall:2", "wall:3", "wall:0")


def test_a_belief_without_a_usable_heading_refuses_to_associate() -> None:
    b = belief_at(TRUTH, sigma_yaw=math.radians(90.0))
    a = associate(b, RECT, Extraction(exact_walls()))
    assert a.measurements == () and a.rejected == 3
    assert "symmetric twin is not excluded" in a.reason


def test_invalid_features_are_counted_and_the_rest_still_used() -> None:
    b = belief_at(TRUTH)
    w = exact_walls()
    bad = WallFeature(float("nan"), 0.0, WALL_COV.copy(), np.zeros((2, 2)), 10)
    bad_cov = WallFeature(4.0, 0.0, np.array([[1.0, 2.0], [2.0, 1.0]]), np.zeros((2, 2)), 10)
    bad_c = CornerFeature(np.array([np.inf, 0.0]), np.eye(2))
    a = associate(b, RECT, Extraction((*w, bad, bad_cov), (bad_c,)))
    assert a.wall_matches == ("wall:0", "wall:1", "wall:2", None, None)
    assert a.rejected == 3 and sum("invalid values" in r for r in a.reasons) == 3


def test_a_wall_beyond_the_end_of_its_map_segment_is_not_matched() -> None:
    # A T-shaped obstacle stub: the segment from (15, 3) to (15, 4) (a pillar face); a wall
    # observed on the same infinite line but 2 m away along it must not match it.
    pool = PoolMap.from_points([[0, 0], [25, 0], [25, 7], [0, 7]], [[[18, 2], [18, 3]]])
    pose = (21.0, 5.5, 0.0)
    lm = map_landmarks(pool)
    assert lm.wall_ids[-2:] == ("obstacle:0:0", "obstacle:0:1")
    b = belief_at(pose)
    # The obstacle line x = 18 seen from x = 21 (the face towards +x), extent y in [5, 6]:
    # on the line, but beyond the segment's end y = 3 by 2 m.
    d, a_rad = 3.0, math.pi
    ends = np.array([[-3.0, 0.5], [-3.0, -0.5]])  # body frame, yaw 0: map y 6 and 5
    far = WallFeature(d, a_rad, WALL_COV.copy(), ends, 20)
    assert associate(b, pool, Extraction((far,))).wall_matches == (None,)
    near_pose = (21.0, 2.5, 0.0)
    near = WallFeature(d, a_rad, WALL_COV.copy(), np.array([[-3.0, 0.4], [-3.0, -0.4]]), 20)
    got = associate(belief_at(near_pose), pool, Extraction((near,))).wall_matches
    assert got == ("obstacle:0:1",)


# ------------------------------------------------------------------------------------------
# resolve_symmetric
# ------------------------------------------------------------------------------------------


def _walls_fix() -> PoseFix:
    fix = pose_fix(Extraction(exact_walls()), RECT)  # no prior: ambiguous between the twins
    assert fix.ambiguous and fix.best is not None
    return fix


def test_resolve_symmetric_picks_the_twin_the_heading_prior_supports() -> None:
    fix = _walls_fix()
    best = fix.best
    assert best is not None
    for prior, want in ((math.radians(5.0), TRUTH), (math.pi - 0.1, (4.0, 4.0, math.pi))):
        h = resolve_symmetric(fix, prior, math.radians(10.0))
        assert (h.x_m, h.y_m) == pytest.approx(want[:2], abs=1e-6)
        assert float(wrap_angle(h.yaw_rad - want[2])) == pytest.approx(0.0, abs=1e-6)
        assert h.consistent and "by the heading prior" in h.reason
        assert h.flipped == (math.hypot(h.x_m - best.x_m, h.y_m - best.y_m) > 1.0)


def test_resolve_symmetric_flips_a_wrong_best_and_says_so() -> None:
    cov = np.diag([1e-4, 1e-4, 1e-5])
    wrong = PoseHypothesis(4.0, 4.0, math.pi, cov, 0.0)
    right = PoseHypothesis(21.0, 3.0, 0.0, cov, 0.0)
    fix = PoseFix(wrong, "ambiguous", (right,), True)
    h = resolve_symmetric(fix, math.radians(3.0), math.radians(5.0))
    assert (h.x_m, h.y_m, h.yaw_rad) == (21.0, 3.0, 0.0)
    assert h.flipped and "differs from the fix's best" in h.reason
    # A prior that fits neither is reported as inconsistent, not hidden.
    h2 = resolve_symmetric(fix, math.radians(90.0), math.radians(5.0))
    assert not h2.consistent and "inconsistent with the prior" in h2.reason
    with pytest.raises(ValueError, match="no pose"):
        resolve_symmetric(PoseFix(None, "no walls"), 0.0, 0.1)
    with pytest.raises(ValueError, match="bad heading prior"):
        resolve_symmetric(fix, float("nan"), 0.1)
