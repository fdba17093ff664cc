"""Tests of imu.buffer.AttitudeHistory: wrap-aware interpolation, clamping, pruning, bad samples."""

from __future__ import annotations

import math

import pytest

from imu.buffer import AttitudeHistory
from imu.decode import AttitudeSample
from imu.errors import ImuConfigError

S = 1_000_000_000


def att(t_ns: int, yaw: float, roll: float = 0.0, yawspeed: float = 0.0) -> AttitudeSample:
    return AttitudeSample(t_ns, roll, 0.0, yaw, 0.0, 0.0, yawspeed)


def test_empty_history() -> None:
    h = AttitudeHistory(S)
    assert math.isnan(h.yaw_at(0))
    assert h.attitude_at(0) is None and len(h) == 0 and h.span_ns() is None
    assert not h.covers(0)


def test_yaw_interpolation_across_pi() -> None:
    h = AttitudeHistory(10 * S)
    h.add(att(0, math.radians(170.0)))
    h.add(att(S, math.radians(-170.0)))  # +20° the short way, across ±180°
    assert h.yaw_at(S // 2) == pytest.approx(math.pi, abs=1e-12)
    assert math.degrees(h.yaw_at(S // 4)) == pytest.approx(175.0, abs=1e-9)
    assert math.degrees(h.yaw_at(3 * S // 4)) == pytest.approx(-175.0, abs=1e-9)
    # And back the other way.
    h2 = AttitudeHistory(10 * S)
    h2.add(att(0, math.radians(-175.0)))
    h2.add(att(S, math.radians(165.0)))  # −20°
    assert abs(math.degrees(h2.yaw_at(S // 4))) == pytest.approx(180.0, abs=1e-9)
    assert math.degrees(h2.yaw_at(S // 2)) == pytest.approx(175.0, abs=1e-9)


def test_linear_values_and_clamping() -> None:
    h = AttitudeHistory(10 * S)
    h.add(att(S, 0.1, roll=0.02, yawspeed=0.2))
    h.add(att(2 * S, 0.3, roll=0.04, yawspeed=0.4))
    a = h.attitude_at(S + S // 4)
    assert a is not None and a.t_ns == S + S // 4
    assert a.yaw_rad == pytest.approx(0.15, abs=1e-12)
    assert a.roll_rad == pytest.approx(0.025, abs=1e-12)
    assert a.yawspeed_rad_s == pytest.approx(0.25, abs=1e-12)
    assert h.yaw_at(0) == pytest.approx(0.1) and h.yaw_at(5 * S) == pytest.approx(0.3)  # held
    assert h.covers(S) and h.covers(2 * S) and not h.covers(2 * S + 1)
    assert h.yaw_at(2 * S) == pytest.approx(0.3, abs=1e-15)


def test_out_of_order_insert_replace_and_prune() -> None:
    h = AttitudeHistory(2 * S)
    h.add(att(2 * S, 0.2))
    h.add(att(0, 0.0))
    h.add(att(S, 0.1))  # inserted between
    assert h.span_ns() == (0, 2 * S) and len(h) == 3
    assert h.yaw_at(S // 2) == pytest.approx(0.05, abs=1e-12)
    h.add(att(S, 0.5))  # same time: replaces
    assert h.replaced == 1 and len(h) == 3 and h.yaw_at(S) == pytest.approx(0.5)
    h.add(att(3 * S, 0.3))  # prunes t = 0 (older than 3 s − 2 s)
    assert h.span_ns() == (S, 3 * S)
    assert not h.add(att(S // 2, 0.0)) and h.dropped_old == 1
    assert not h.add(att(4 * S, math.nan)) and h.dropped_nonfinite == 1
    assert h.newest is not None and h.newest.t_ns == 3 * S


def test_bad_max_age() -> None:
    with pytest.raises(ImuConfigError, match="-5"):
        AttitudeHistory(-5)
