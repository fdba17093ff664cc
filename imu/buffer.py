"""Time-indexed attitude history: the autopilot's attitude at any recent time.

A sonar ping or a delayed measurement needs the heading at its own time, between two ATTITUDE
messages. :class:`AttitudeHistory` keeps the samples of the last ``max_age_ns`` in time order and
interpolates linearly between the two neighbours of the query time ``t``::

    w = (t − t₀) / (t₁ − t₀),    ψ(t) = wrap(ψ₀ + w · wrap(ψ₁ − ψ₀))

so the interpolation takes the short way round across ±π. Roll and pitch interpolate the same way,
body rates linearly. Before the first and after the last sample the value is held (clamped), never
extrapolated; :meth:`AttitudeHistory.covers` tells whether a time lies inside the history.
An empty history gives ``nan`` from :meth:`yaw_at` and ``None`` from :meth:`attitude_at`.

Samples may arrive out of order (they are inserted in place); a sample with the time of one already
held replaces it; a sample with a non-finite angle or older than ``newest − max_age_ns`` is dropped
and counted. Pure: no clock; time comes with the samples.
"""

from __future__ import annotations

import bisect
import math

from imu.decode import AttitudeSample, wrap_angle_rad
from imu.errors import ImuConfigError


class AttitudeHistory:
    """Attitude samples of the last ``max_age_ns``, queried by time.

    Parameters
    ----------
    max_age_ns
        How far behind the newest sample the history reaches (ns, > 0).

    Attributes
    ----------
    dropped_old, dropped_nonfinite, replaced
        Counters of samples that were not kept.
    """

    def __init__(self, max_age_ns: int = 10_000_000_000) -> None:
        if isinstance(max_age_ns, bool) or not isinstance(max_age_ns, int) or max_age_ns <= 0:
            raise ImuConfigError(f"max_age_ns must be a positive integer, got {max_age_ns!r}")
        self.max_age_ns = max_age_ns
        self._t: list[int] = []
        self._s: list[AttitudeSample] = []
        self.dropped_old = 0
        self.dropped_nonfinite = 0
        self.replaced = 0

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest(self) -> AttitudeSample | None:
        """The latest sample held, or ``None``."""
        return self._s[-1] if self._s else None

    def span_ns(self) -> tuple[int, int] | None:
        """``(oldest t_ns, newest t_ns)`` held, or ``None`` when empty."""
        return (self._t[0], self._t[-1]) if self._t else None

    def covers(self, t_ns: int) -> bool:
        """Whether ``t_ns`` lies within the held samples (inclusive): no clamping needed."""
        return bool(self._t) and self._t[0] <= t_ns <= self._t[-1]

    def add(self, sample: AttitudeSample) -> bool:
        """Insert ``sample`` in time order; returns whether it was kept."""
        if not all(map(math.isfinite, (sample.roll_rad, sample.pitch_rad, sample.yaw_rad))):
            self.dropped_nonfinite += 1
            return False
        t = int(sample.t_ns)
        ts = self._t
        if ts and t < ts[-1] - self.max_age_ns:
            self.dropped_old += 1
            return False
        if not ts or t > ts[-1]:  # in order: the common case
            ts.append(t)
            self._s.append(sample)
        else:
            k = bisect.bisect_left(ts, t)
            if ts[k] == t:
                self._s[k] = sample
                self.replaced += 1
            else:
                ts.insert(k, t)
                self._s.insert(k, sample)
        # Prune everything older than the window behind the newest sample.
        cut = bisect.bisect_left(ts, ts[-1] - self.max_age_ns) if ts[0] < ts[-1] - self.max_age_ns else 0
        if cut:
            del self._t[:cut]
            del self._s[:cut]
        return True

    def _neighbours(self, t_ns: int) -> tuple[AttitudeSample, AttitudeSample, float] | None:
        """The samples around ``t_ns`` and the weight of the later one (0 or 1 when clamped)."""
        if not self._t:
            return None
        k = bisect.bisect_right(self._t, t_ns)
        if k == 0:
            return self._s[0], self._s[0], 0.0
        if k == len(self._t):
            return self._s[-1], self._s[-1], 0.0
        t0, t1 = self._t[k - 1], self._t[k]
        return self._s[k - 1], self._s[k], (t_ns - t0) / (t1 - t0)

    def yaw_at(self, t_ns: int) -> float:
        """Interpolated yaw (rad, NED, in (−π, π]) at ``t_ns``; clamped at the ends; nan if empty."""
        nb = self._neighbours(t_ns)
        if nb is None:
            return math.nan
        a, b, w = nb
        return _angle_lerp(a.yaw_rad, b.yaw_rad, w)

    def attitude_at(self, t_ns: int) -> AttitudeSample | None:
        """Interpolated attitude at ``t_ns`` (its ``t_ns`` is the query time); ``None`` if empty.

        Angles interpolate the short way round, rates linearly; ``source`` is the earlier
        neighbour's.
        """
        nb = self._neighbours(t_ns)
        if nb is None:
            return None
        a, b, w = nb
        return AttitudeSample(
            int(t_ns),
            _angle_lerp(a.roll_rad, b.roll_rad, w),
            _angle_lerp(a.pitch_rad, b.pitch_rad, w),
            _angle_lerp(a.yaw_rad, b.yaw_rad, w),
            a.rollspeed_rad_s + w * (b.rollspeed_rad_s - a.rollspeed_rad_s),
            a.pitchspeed_rad_s + w * (b.pitchspeed_rad_s - a.pitchspeed_rad_s),
            a.yawspeed_rad_s + w * (b.yawspeed_rad_s - a.yawspeed_rad_s),
            source=a.source,
        )


def _angle_lerp(a_rad: float, b_rad: float, w: float) -> float:
    """``wrap(a + w · wrap(b − a))``: the short way round."""
    if w == 0.0:
        return wrap_angle_rad(a_rad)
    return wrap_angle_rad(a_rad + w * wrap_angle_rad(b_rad - a_rad))
