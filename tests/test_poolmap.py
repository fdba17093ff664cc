"""Pool map: lines, corners, ray casting, symmetry."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sonar.poolmap import Line, PoolMap

L_POOL = [[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]]


def test_rectangle_walls_and_corners():
    m = PoolMap.rectangle(25, 7)
    assert [round(w.length_m, 9) for w in m.walls] == [25, 7, 25, 7]
    assert all(c.convex for c in m.corners)
    np.testing.assert_allclose(m.corners[2].xy_m, [25, 7])


def test_l_pool_has_one_reflex_corner_and_no_symmetry():
    m = PoolMap.from_points(L_POOL)
    assert [c.convex for c in m.corners].count(False) == 1
    assert len(m.symmetries) == 1  # identity only


def test_rectangle_symmetry_is_the_half_turn_about_the_centre():
    m = PoolMap.rectangle(25, 7)
    assert len(m.symmetries) == 2
    theta, c = m.symmetries[1]
    assert abs(abs(theta) - math.pi) < 1e-9
    np.testing.assert_allclose(c, [25, 7], atol=1e-9)


def test_square_has_four_symmetries():
    assert len(PoolMap.rectangle(5, 5).symmetries) == 4


def test_raycast_hits_the_right_walls():
    m = PoolMap.rectangle(25, 7)
    r, seg, cos_inc = m.raycast((21, 3), np.radians([0, 90, -90, 45]), 10.0)
    np.testing.assert_allclose(r, [4, 4, 3, 4 * math.sqrt(2)])
    assert list(seg) == [1, 2, 0, 1]
    np.testing.assert_allclose(cos_inc, [1, 1, 1, math.cos(math.pi / 4)])
    r, seg, _ = m.raycast((21, 3), [math.pi], 10.0)
    assert math.isinf(r[0]) and seg[0] == -1


def test_raycast_with_one_origin_per_ray_matches_one_call_per_ray():
    m = PoolMap.from_points([[0, 0], [25, 0], [25, 7], [0, 7]], [[[22, 4.5], [22, 5.5]]])
    rng = np.random.default_rng(3)
    origins = rng.uniform((1, 1), (24, 6), size=(50, 2))
    bearings = rng.uniform(-math.pi, math.pi, 50)
    r, seg, cos_inc = m.raycast(origins, bearings, 12.0)
    for k in range(50):
        r1, s1, c1 = m.raycast(origins[k], bearings[k : k + 1], 12.0)
        assert (r[k], seg[k], cos_inc[k]) == (r1[0], s1[0], c1[0])
    assert np.any(~np.isfinite(r)) and np.any(seg == 4)  # some beyond 12 m, some on the plate
    with pytest.raises(ValueError, match="origin_m must have shape"):
        m.raycast(origins[:3], bearings)


def test_raycast_sees_obstacles_first():
    m = PoolMap(PoolMap.rectangle(25, 7).polygon_m, np.array([[[23, 2], [23, 4]]]))
    r, seg, _ = m.raycast((21, 3), [0.0])
    assert r[0] == pytest.approx(2.0) and seg[0] == 4


def test_contains():
    m = PoolMap.from_points(L_POOL)
    assert list(m.contains(np.array([[1, 1], [8, 6], [2, 7], [11, 1]]))) == [True, False, True, False]


def test_bad_polygons_are_refused():
    with pytest.raises(ValueError, match="3 vertices"):
        PoolMap.from_points([[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="finite"):
        PoolMap.from_points([[0, 0], [1, math.nan], [0, 1]])
    with pytest.raises(ValueError, match="zero area"):
        PoolMap.from_points([[0, 0], [1, 1], [2, 2]])


@given(
    st.floats(1, 24), st.floats(1, 6), st.floats(-math.pi, math.pi), st.integers(0, 3)
)
def test_line_in_body_matches_ray_geometry(x, y, yaw, wall):
    """A wall's body-frame line, cast from the body, lands at the map-frame ray range."""
    m = PoolMap.rectangle(25, 7)
    body = m.walls[wall].line.in_body((x, y), yaw)
    r, seg, _ = m.raycast((x, y), [yaw + body.normal_rad])
    assert seg[0] == wall
    assert r[0] == pytest.approx(body.distance_m, abs=1e-9)


def test_line_intersection():
    a = Line.through((4, -5), (4, 5))
    b = Line.through((-5, 4), (5, 4))
    np.testing.assert_allclose(a.intersect(b), [4, 4])
    assert a.intersect(Line.through((6, 0), (6, 1))) is None
