"""Ping360 geometry: ranges, Ping Viewer's range settings, mount bearings."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sonar.geometry import (
    SonarMount,
    max_range_m,
    range_settings,
    rotation,
    sample_ranges_m,
    wrap_angle,
)

# PROTOCOLS.md §1.3, replicating Ping Viewer; 2/20/50 m match Blue Robotics' posted values.
PING_VIEWER_TABLE = [
    (1, 666, 80, 5),
    (2, 1200, 88, 11),
    (5, 1200, 222, 27),
    (10, 1200, 444, 53),
    (20, 1200, 888, 107),
    (50, 1200, 2222, 267),
]


@pytest.mark.parametrize(("range_m", "samples", "ticks", "td_us"), PING_VIEWER_TABLE)
def test_range_settings_match_ping_viewer(range_m, samples, ticks, td_us):
    s = range_settings(range_m)
    assert (s.number_of_samples, s.sample_period_ticks, s.transmit_duration_us) == (
        samples,
        ticks,
        td_us,
    )
    assert s.range_m() == pytest.approx(range_m, rel=0.011)  # trunc() loses up to 1 %


def test_sample_ranges_at_5m():
    r = sample_ranges_m(1200, 222)
    step = 222 * 25e-9 * 1500 / 2
    assert r[0] == pytest.approx(0.5 * step)
    assert r[-1] == pytest.approx(1199.5 * step)
    assert max_range_m(1200, 222) == pytest.approx(4.995)
    # A slower speed of sound scales ranges proportionally.
    assert sample_ranges_m(1200, 222, 1450.0)[-1] == pytest.approx(r[-1] * 1450 / 1500)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_range_settings_rejects_bad_range(bad):
    with pytest.raises(ValueError, match="range_m"):
        range_settings(bad)


def test_mount_bearings():
    m = SonarMount()
    np.testing.assert_allclose(
        m.bearing_rad([0, 100, 300]), [0.0, math.pi / 2, -math.pi / 2], atol=1e-12
    )
    # Upside down: the head angle grows anticlockwise seen from above.
    flipped = SonarMount(mount_yaw_deg=180.0, clockwise=False)
    np.testing.assert_allclose(flipped.bearing_rad([0, 100]), [math.pi, math.pi / 2], atol=1e-12)
    # The housing arrow forward (Ping Viewer's 200 offset).
    np.testing.assert_allclose(SonarMount(mount_yaw_deg=180.0).bearing_rad([200]), [0.0], atol=1e-12)


def test_mount_points_include_offset():
    m = SonarMount(mount_xyz_m=(0.2, -0.1, 0.05))
    p = m.points_body_m(np.array([0.0, math.pi / 2]), np.array([1.0, 2.0]))
    np.testing.assert_allclose(p, [[1.2, -0.1], [0.2, 1.9]], atol=1e-12)


@pytest.mark.parametrize("bad", [400, -1, 1000])
def test_mount_rejects_angle_out_of_range(bad):
    with pytest.raises(ValueError, match="head angle"):
        SonarMount().bearing_rad([bad])


def test_mount_rejects_non_finite():
    with pytest.raises(ValueError, match="mount"):
        SonarMount(mount_yaw_deg=math.nan)


@given(
    st.floats(-720, 720),
    st.booleans(),
    st.integers(0, 399),
)
def test_head_angle_round_trip(mount_yaw_deg, clockwise, angle):
    m = SonarMount(mount_yaw_deg=mount_yaw_deg, clockwise=clockwise)
    back = m.head_angle_grad(m.bearing_rad([angle]))[0]
    assert min(abs(back - angle), 400 - abs(back - angle)) < 1e-6


@given(st.floats(-100, 100))
def test_wrap_angle(a):
    w = float(wrap_angle(a))
    assert -math.pi - 1e-12 <= w <= math.pi + 1e-12
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


def test_rotation_is_clockwise_yaw_in_ned():
    # Yaw +90° (facing east, y): body forward maps to map +y.
    np.testing.assert_allclose(rotation(math.pi / 2) @ [1.0, 0.0], [0.0, 1.0], atol=1e-12)
