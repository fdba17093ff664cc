"""navfilter.fusion.history: input accumulation, rewind and replay against processing on time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.core.ekf import EkfEstimator
from navfilter.core.measurement import CompassHeading, Measurement, WallLine
from navfilter.core.motion import ImuDrivenPlanar, ImuMotionNoise, MotionInput
from navfilter.core.state import DIM, Belief, State
from navfilter.fusion.estimators import EkfAdapter
from navfilter.fusion.history import History, InputAccumulator
from sonar.poolmap import PoolMap

MS = 1_000_000
RECT = PoolMap.rectangle(25.0, 7.0)
WALL = WallLine.from_segment(RECT.walls[0].p0, RECT.walls[0].p1)  # y = 0, seen from inside


def belief0() -> Belief:
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW, State.VX]] = [10.0, 3.0, 0.2, 0.3]
    P = np.diag([0.3, 0.3, 0.05, 0.1, 0.1, 0.05, 0.02, 0.02, 0.5]) ** 2
    return Belief(0, x, P)


def adapter() -> EkfAdapter:
    return EkfAdapter(EkfEstimator(ImuDrivenPlanar(ImuMotionNoise()), belief0()))


def inputs(n: int) -> list[MotionInput]:
    rng = np.random.default_rng(5)
    return [MotionInput(rng.normal(0, 0.05, 2), float(rng.normal(0, 0.02))) for _ in range(n)]


def wall_measurement(t_ns: int) -> Measurement:
    return Measurement(t_ns, np.array([3.05, -math.pi / 2 - 0.19]),
                       np.diag([0.02**2, math.radians(1.0) ** 2]), WALL, "wall:0", 1e9)


def compass(t_ns: int) -> Measurement:
    return Measurement(t_ns, np.array([0.25]), np.array([[0.01**2]]), CompassHeading(0.0),
                       "compass", 1e9)


def test_input_accumulator_mean_and_hold_expiry() -> None:
    acc = InputAccumulator(0, max_hold_ns=500 * MS)
    a = MotionInput(np.array([1.0, -2.0]), 0.1)
    acc.hold(a, 0)
    assert acc.take(20 * MS) is a  # constant over the interval: exactly the held input
    acc.hold(MotionInput(np.array([3.0, 0.0]), 0.3), 30 * MS)
    u = acc.take(40 * MS)  # 10 ms of a, 10 ms of the new one
    np.testing.assert_allclose(u.accel_body_mps2, [2.0, -1.0], rtol=1e-12)
    assert u.yaw_rate_rad_s == pytest.approx(0.2)
    # A 2 s gap: the input held since 30 ms counts until 530 ms (0.49 s of it), then zero.
    u = acc.take(2040 * MS)
    np.testing.assert_allclose(u.accel_body_mps2, [3.0 * 0.49 / 2.0, 0.0], rtol=1e-12)


def run_on_time(measurement_at: int, n: int = 200) -> Belief:
    """50 Hz steps; ``measurement_at`` an index where a wall (and a compass) arrive on time,
    either at an existing step time (even index) or between two steps (odd index → own step)."""
    ad = adapter()
    h = History(max_age_ns=5_000 * MS)
    h.begin(ad)
    us = inputs(n)
    for k in range(1, n):
        t = 20 * MS * k
        if k == measurement_at:
            h.step(ad, us[k - 1], t - 10 * MS, [wall_measurement(t - 10 * MS)])
        h.step(ad, us[k - 1], t, [compass(t)] if k % 10 == 0 else [])
    return ad.belief()


def run_delayed(measurement_at: int, n: int = 200, snapshot_period_ns: int = 0) -> Belief:
    ad = adapter()
    h = History(max_age_ns=5_000 * MS, snapshot_period_ns=snapshot_period_ns)
    h.begin(ad)
    us = inputs(n)
    for k in range(1, n):
        t = 20 * MS * k
        h.step(ad, us[k - 1], t, [compass(t)] if k % 10 == 0 else [])
        if k == measurement_at + 50:  # one second late
            m = wall_measurement(20 * MS * measurement_at - 10 * MS)
            res = h.insert(ad, m.t_ns, lambda _ad, m=m: [m])
            assert not res.late and res.replayed >= 50 and res.reports[0].accepted
    return ad.belief()


@pytest.mark.parametrize("snapshot_period_ns", [0, 200 * MS])
def test_delayed_measurement_equals_on_time_to_1e9(snapshot_period_ns: int) -> None:
    on_time = run_on_time(73)
    late = run_delayed(73, snapshot_period_ns=snapshot_period_ns)
    np.testing.assert_allclose(late.x, on_time.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(late.P, on_time.P, rtol=0, atol=1e-9)
    # And the measurement mattered: without it the result differs by far more.
    ad = adapter()
    h = History(max_age_ns=5_000 * MS)
    h.begin(ad)
    us = inputs(200)
    for k in range(1, 200):
        h.step(ad, us[k - 1], 20 * MS * k, [compass(20 * MS * k)] if k % 10 == 0 else [])
    assert np.max(np.abs(ad.belief().x - on_time.x)) > 1e-3


def test_measurement_at_an_existing_entry_time_and_too_old() -> None:
    ad = adapter()
    h = History(max_age_ns=1_000 * MS)
    h.begin(ad)
    for k in range(1, 101):
        h.step(ad, MotionInput.zero(), 20 * MS * k, [])
    assert h.start_ns is not None and h.start_ns >= 1_000 * MS  # trimmed to the last second
    res = h.insert(ad, 20 * MS * 90, lambda _ad: [compass(20 * MS * 90)])
    assert not res.late and res.replayed == 11  # entry 90 itself, then 91..100
    late = h.insert(ad, 100 * MS, lambda _ad: [compass(100 * MS)])
    assert late.late and late.reports == ()
    with pytest.raises(ValueError, match="after the history's end"):
        h.insert(ad, 10_000 * MS, lambda _ad: [])


def test_make_sees_the_estimator_at_the_measurement_time() -> None:
    ad = adapter()
    h = History(max_age_ns=5_000 * MS)
    h.begin(ad)
    for k in range(1, 51):
        h.step(ad, MotionInput.zero(), 20 * MS * k, [])
    seen: list[int] = []

    def make(a: EkfAdapter) -> list[Measurement]:
        seen.append(a.t_ns)
        return []

    h.insert(ad, 20 * MS * 30 + 7 * MS, make)
    assert seen == [20 * MS * 30 + 7 * MS]
    assert ad.t_ns == 20 * MS * 50  # back at the present after the replay


def test_replace_at_replays_later_entries() -> None:
    ad = adapter()
    h = History(max_age_ns=5_000 * MS)
    h.begin(ad)
    for k in range(1, 51):
        h.step(ad, MotionInput(np.array([0.1, 0.0]), 0.0), 20 * MS * k, [])
    b = belief0()
    new = Belief(20 * MS * 25, b.x + np.r_[1.0, np.zeros(DIM - 1)], b.P)
    seen: list[int] = []
    n = h.replace_at(ad, new.t_ns, lambda a: (seen.append(a.t_ns), a.set_belief(new)))
    assert seen == [new.t_ns]  # set_state sees the estimator at the fix's time
    assert n == 25 and ad.t_ns == 20 * MS * 50
    assert h.start_ns == new.t_ns
    assert h.replace_at(ad, 10**15, lambda a: None) == -1
