"""Gyro heading-rate bias tracker: the slope of integrated rate minus compass heading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.fusion.gyrobias import GyroBiasConfig, GyroBiasTracker

MS = 1_000_000


def _feed(tr: GyroBiasTracker, bias: float, seconds: float, rng: np.random.Generator,
          yaw0: float = 0.3, rate_amp: float = 0.2, t0_ms: int = 0) -> float:
    """Feed a turning vehicle (true rate ``rate_amp sin``) for ``seconds``: gyro at 50 Hz with
    bias and 0.15°/s noise, compass at 25 Hz with 0.3° noise. Returns the final true yaw."""
    yaw = yaw0
    for k in range(int(seconds * 50)):
        t = (t0_ms + 20 * k) * MS
        r = rate_amp * math.sin(0.01 * k)
        tr.rate(t, r + bias + rng.normal(0.0, math.radians(0.15)))
        if k % 2 == 0:
            tr.heading(t, math.remainder(yaw + rng.normal(0.0, math.radians(0.3)), 2 * math.pi))
        yaw += r * 0.02
    return yaw


@pytest.mark.parametrize("bias_deg", [-0.4, 0.0, 0.25])
def test_bias_recovered_while_turning(bias_deg: float) -> None:
    tr = GyroBiasTracker()
    _feed(tr, math.radians(bias_deg), 60.0, np.random.default_rng(1), rate_amp=1.0)
    # 0.3° heading noise over 60 s: σ of the slope is a few 1e-4 °/s; 0.01 °/s is ~20σ.
    assert abs(math.degrees(tr.bias_rad_s) - bias_deg) < 0.01
    assert 0.0 < math.degrees(tr.sigma_rad_s) < 0.005
    assert tr.restarts == 0  # the rate of 1 rad/s wraps the heading many times: no false jump


def test_no_estimate_before_min_span() -> None:
    tr = GyroBiasTracker(GyroBiasConfig(min_span_s=8.0))
    _feed(tr, math.radians(0.3), 5.0, np.random.default_rng(2))
    assert tr.bias_rad_s == 0.0 and math.isinf(tr.sigma_rad_s)
    _feed(tr, math.radians(0.3), 10.0, np.random.default_rng(3), t0_ms=5000)
    assert abs(math.degrees(tr.bias_rad_s) - 0.3) < 0.03


def test_heading_jump_and_rate_gap_restart() -> None:
    tr = GyroBiasTracker()
    rng = np.random.default_rng(4)
    _feed(tr, math.radians(0.2), 20.0, rng)
    assert tr.bias_rad_s != 0.0
    tr.heading(20_010 * MS, 2.5)  # the autopilot's heading jumped by ~130°: a reset, not a turn
    assert tr.restarts == 1 and tr.bias_rad_s == 0.0
    _feed(tr, math.radians(0.2), 20.0, rng, t0_ms=20_020)
    tr.rate(45_000 * MS, 0.0)  # a 5 s gap in the rate stream
    assert tr.restarts == 2 and tr.bias_rad_s == 0.0


def test_clamped_and_bad_input_ignored() -> None:
    tr = GyroBiasTracker(GyroBiasConfig(max_bias_rad_s=math.radians(1.0), max_jump_rad=1.0))
    tr.rate(0, math.nan)
    tr.heading(0, math.inf)
    _feed(tr, math.radians(5.0), 20.0, np.random.default_rng(5))
    assert tr.bias_rad_s == pytest.approx(math.radians(1.0))
    with pytest.raises(ValueError, match="window_s"):
        GyroBiasConfig(window_s=0.0)
