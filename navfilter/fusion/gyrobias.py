"""Heading-rate bias of the gyro, tracked against the autopilot's drift-free heading.

Why here and not a state
------------------------
The simulated (and real) gyro carries a turn-on bias of a few tenths of a degree per second
that the autopilot's gyro calibration leaves over. Integrated, it makes the filter's yaw lag the
compass by ``b_g / K`` (``K`` the compass gain, about 0.4–0.6 /s here: 0.5–1° for 0.2–0.4 °/s),
which bends every wall 10 m away by 9–17 cm and pushes the NEES far out of its band. The
autopilot's heading (ATTITUDE yaw) does not drift: it is the true heading plus a slowly varying
offset (the compass offset state ``b_ψ``) plus white noise. So the bias is the slope of

    e(t) = ∫ r_gyro dt − yaw_compass(t) = b_g · t + const + noise

which this tracker fits by least squares with exponential forgetting (time constant
``window_s``), and the pipeline subtracts from the heading rate it feeds the filter. This keeps
the filter's state layout (``navfilter.core.state``, which the onboard process builds on)
unchanged; the residual bias uncertainty is what the motion model's heading noise covers.

Fit
---
With weights ``w_i = exp(−(t_now − t_i)/τ)`` over the pairs ``(t_i, e_i)``::

    b = (S_w S_te − S_t S_e) / (S_w S_tt − S_t²),    σ_b² = σ_e² S_w / (S_w S_tt − S_t²)

(weighted least squares for a line; ``σ_e`` the heading noise per sample). The times are taken
relative to a reference that moves with the data, so the sums stay well conditioned. No estimate
(0) until the pairs span ``min_span_s``; the estimate is clamped to ``±max_bias_rad_s`` (a larger
value is not a bias but a broken input). A gap in the rate stream longer than ``max_gap_s`` or a
heading jump (reset of the autopilot's heading) restarts the fit.

Pure: no clock, no I/O; times are the events' ``t_ns``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GyroBiasConfig", "GyroBiasTracker"]

NS = 1_000_000_000


@dataclass(frozen=True)
class GyroBiasConfig:
    """Settings of :class:`GyroBiasTracker` (module docstring).

    Attributes
    ----------
    window_s
        Forgetting time constant τ of the fit (s).
    min_span_s
        Time the pairs must span before the estimate is used (s).
    heading_sigma_rad
        White noise of one heading sample (rad): only the reported σ of the estimate uses it.
    max_bias_rad_s
        Clamp of the estimate (rad/s).
    max_gap_s
        A gap in the rate stream longer than this restarts the fit (s).
    max_jump_rad
        A heading change between samples larger than the integrated rate explains by this much
        restarts the fit (rad).
    """

    window_s: float = 60.0
    min_span_s: float = 8.0
    heading_sigma_rad: float = math.radians(0.3)
    max_bias_rad_s: float = math.radians(2.0)
    max_gap_s: float = 1.0
    max_jump_rad: float = math.radians(20.0)

    def __post_init__(self) -> None:
        for name in ("window_s", "min_span_s", "heading_sigma_rad", "max_bias_rad_s", "max_gap_s",
                     "max_jump_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"GyroBiasConfig.{name} must be positive and finite, got {v!r}")


class GyroBiasTracker:
    """Least-squares slope of integrated heading rate minus compass heading (module docstring).

    Feed the heading rate (``rate``) as it arrives and the compass heading (``heading``);
    :attr:`bias_rad_s` is the current estimate (0 until the fit spans ``min_span_s``).
    """

    def __init__(self, config: GyroBiasConfig | None = None) -> None:
        self.config = config if config is not None else GyroBiasConfig()
        self.restarts = 0
        self._reset()

    def _reset(self) -> None:
        self._rate: float | None = None
        self._rate_t: int | None = None
        self._integral = 0.0
        self._last_heading: float | None = None
        self._unwrapped = 0.0
        self._last_e_t: int | None = None
        self._last_integral = 0.0
        self._ref_ns: int | None = None
        self._bias: float | None = None  # bias_rad_s, until the next heading sample
        self._first_ns: int | None = None
        self._sw = self._st = self._se = self._stt = self._ste = 0.0
        self._e0: float | None = None

    def restart(self) -> None:
        """Forget everything (counted in :attr:`restarts`)."""
        self.restarts += 1
        self._reset()

    # Input ---------------------------------------------------------------------------------

    def _integrate_to(self, t_ns: int) -> None:
        if self._rate is None or self._rate_t is None:
            return
        if t_ns > self._rate_t:
            self._integral += self._rate * (t_ns - self._rate_t) * 1e-9
            self._rate_t = t_ns

    def rate(self, t_ns: int, rate_rad_s: float) -> None:
        """The (uncorrected) heading rate in force from ``t_ns`` on."""
        if not math.isfinite(rate_rad_s):
            return
        if self._rate_t is not None and t_ns < self._rate_t:
            return  # out of order: ignore
        if self._rate_t is not None and (t_ns - self._rate_t) > self.config.max_gap_s * NS:
            self.restart()
        self._integrate_to(t_ns)
        self._rate, self._rate_t = float(rate_rad_s), t_ns

    def heading(self, t_ns: int, yaw_rad: float) -> None:
        """A compass heading sample (rad, any reference: only its changes matter)."""
        if not math.isfinite(yaw_rad) or self._rate_t is None or t_ns < self._rate_t:
            return
        self._integrate_to(t_ns)
        if self._last_heading is None:
            self._last_heading = yaw_rad
            self._unwrapped = 0.0
        else:
            d = math.remainder(yaw_rad - self._last_heading, 2.0 * math.pi)
            expected = self._integral - self._last_integral
            if abs(d - expected) > self.config.max_jump_rad:
                rate = self._rate if self._rate is not None else 0.0
                self.restart()
                self.rate(t_ns, rate)
                return
            self._unwrapped += d
            self._last_heading = yaw_rad
        self._last_integral = self._integral
        self._add(t_ns, self._integral - self._unwrapped)

    def _add(self, t_ns: int, e: float) -> None:
        c = self.config
        if self._ref_ns is None or self._e0 is None:
            self._ref_ns, self._first_ns, self._e0 = t_ns, t_ns, e
        if self._last_e_t is not None and t_ns > self._last_e_t:
            decay = math.exp(-(t_ns - self._last_e_t) * 1e-9 / c.window_s)
            self._sw *= decay
            self._st *= decay
            self._se *= decay
            self._stt *= decay
            self._ste *= decay
        self._last_e_t = t_ns
        self._bias = None
        # Re-centre the time reference now and then (sums shift exactly: t → t − Δ).
        t = (t_ns - self._ref_ns) * 1e-9
        if t > c.window_s:
            self._shift(t)
            t = 0.0
        y = e - self._e0
        self._sw += 1.0
        self._st += t
        self._se += y
        self._stt += t * t
        self._ste += t * y

    def _shift(self, dt_s: float) -> None:
        """Move the time reference forward by ``dt_s``: t' = t − dt."""
        sw, st = self._sw, self._st
        self._stt = self._stt - 2.0 * dt_s * st + dt_s * dt_s * sw
        self._ste = self._ste - dt_s * self._se
        self._st = st - dt_s * sw
        assert self._ref_ns is not None
        self._ref_ns += round(dt_s * NS)

    # Output --------------------------------------------------------------------------------

    @property
    def span_s(self) -> float:
        if self._first_ns is None or self._last_e_t is None:
            return 0.0
        return (self._last_e_t - self._first_ns) * 1e-9

    def _fit(self) -> tuple[float, float] | None:
        den = self._sw * self._stt - self._st * self._st
        if self.span_s < self.config.min_span_s or not den > 0:
            return None
        b = (self._sw * self._ste - self._st * self._se) / den
        var = self.config.heading_sigma_rad**2 * self._sw / den
        return b, math.sqrt(max(var, 0.0))

    @property
    def bias_rad_s(self) -> float:
        """The heading-rate bias to subtract from the gyro (rad/s), 0 while unknown."""
        if self._bias is None:  # asked at the IMU rate, changed at the compass rate
            f = self._fit()
            m = self.config.max_bias_rad_s
            self._bias = 0.0 if f is None or not math.isfinite(f[0]) else min(max(f[0], -m), m)
        return self._bias

    @property
    def sigma_rad_s(self) -> float:
        """σ of :attr:`bias_rad_s` from the fit (inf while unknown)."""
        f = self._fit()
        return math.inf if f is None else f[1]
