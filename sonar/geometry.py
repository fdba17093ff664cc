"""Ping360 geometry: sample index → range, range → device settings, head angle → body bearing.

Ranges
------
A sample period of ``sample_period_ticks`` ticks lasts ``T = ticks × 25 ns``. Sample ``i`` (0-based,
first nearest the head) covers the echo time ``[i T, (i+1) T)`` after transmission, so its centre
range is::

    r_i = (i + 0.5) · T · c / 2            (one-way, metres)

and the full range of ``N`` samples is ``R = N · T · c / 2``. Ping Viewer scales ``i`` over
``0..R`` (PROTOCOLS.md §1.3); the half-sample centre differs from that by ``T c / 4`` (1 mm at 5 m)
and is what the simulator uses, so both sides agree.

Bearings
--------
The body frame is FRD: x forward, y right, z down; a bearing is measured clockwise from forward seen
from above. The head angle is in gradians (400 per turn). With the mount's ``mount_yaw_deg`` (the body
bearing in which head angle 0 points) and ``clockwise`` (whether the head angle grows clockwise seen
from above; false when the head is mounted upside down)::

    bearing = mount_yaw + s · angle_grad · 2π / 400,     s = +1 if clockwise else −1

A point at range ``r`` on that bearing lies at ``mount_xy + r (cos bearing, sin bearing)`` in the
body frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

TICK_S = 25e-9
"""Duration of one sample-period tick (s)."""
GRAD_PER_TURN = 400
DEFAULT_SPEED_OF_SOUND_M_S = 1500.0
MIN_SAMPLE_PERIOD_TICKS = 80
MAX_SAMPLES = 1200
MIN_TRANSMIT_DURATION_US = 5
MAX_TRANSMIT_DURATION_US = 500


def sample_period_s(sample_period_ticks: int) -> float:
    """Sample period in seconds: ``ticks × 25 ns``."""
    return sample_period_ticks * TICK_S


def sample_ranges_m(
    n_samples: int, sample_period_ticks: int, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S
) -> NDArray[np.float64]:
    """Centre range of every sample, ``r_i = (i + 0.5) T c / 2`` (m), shape ``(n_samples,)``."""
    half_step_m = sample_period_s(sample_period_ticks) * speed_of_sound_m_s / 2.0
    return (np.arange(n_samples, dtype=np.float64) + 0.5) * half_step_m


def range_resolution_m(
    sample_period_ticks: int, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S
) -> float:
    """One-way range covered by one sample, ``T c / 2`` (m)."""
    return sample_period_s(sample_period_ticks) * speed_of_sound_m_s / 2.0


def max_range_m(
    n_samples: int, sample_period_ticks: int, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S
) -> float:
    """Full one-way range of a ping, ``R = N T c / 2`` (m)."""
    return n_samples * range_resolution_m(sample_period_ticks, speed_of_sound_m_s)


@dataclass(frozen=True)
class RangeSettings:
    """Device settings that realise a requested range, as Ping Viewer computes them."""

    sample_period_ticks: int
    number_of_samples: int
    transmit_duration_us: int

    def range_m(self, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S) -> float:
        """The range these settings actually cover (m)."""
        return max_range_m(self.number_of_samples, self.sample_period_ticks, speed_of_sound_m_s)


def range_settings(
    range_m: float, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S
) -> RangeSettings:
    """Settings for a requested one-way range, following Ping Viewer (PROTOCOLS.md §1.3).

    ``sample_period = trunc(2R / (N c 25 ns))`` with ``N = 1200``, decrementing ``N`` while the period
    is below the firmware minimum of 80 ticks; then ``td = round(8000 R / c)`` µs, clamped to
    ``[5, min(500, 1.6 × sample_period_ticks)]``. Ping Viewer's ``2.5 × sample interval`` floor is
    effectively zero there (a units bug) and is likewise left out here, so the figures match it.
    """
    if not (math.isfinite(range_m) and range_m > 0):
        raise ValueError(f"range_m must be a positive finite number, got {range_m!r}")
    if not (math.isfinite(speed_of_sound_m_s) and speed_of_sound_m_s > 0):
        raise ValueError(f"speed_of_sound_m_s must be positive, got {speed_of_sound_m_s!r}")

    def period(n: int) -> int:
        return math.trunc(2.0 * range_m / (n * speed_of_sound_m_s * TICK_S))

    n = MAX_SAMPLES
    ticks = period(n)
    while ticks < MIN_SAMPLE_PERIOD_TICKS and n > 1:
        n -= 1
        ticks = period(n)
    if ticks > 40000:
        raise ValueError(f"range_m={range_m} needs a sample period above the device's 40000 ticks")
    td_us = round(8000.0 * range_m / speed_of_sound_m_s)
    td_max = min(MAX_TRANSMIT_DURATION_US, ticks * 1.6)
    td_us = int(min(max(td_us, MIN_TRANSMIT_DURATION_US), td_max))
    return RangeSettings(ticks, n, td_us)


@dataclass(frozen=True)
class SonarMount:
    """Where the sonar head sits on the vehicle.

    Attributes
    ----------
    mount_yaw_deg
        Body-frame bearing (degrees clockwise from forward, seen from above) in which head angle 0
        points.
    clockwise
        Whether the head angle grows clockwise seen from above (false when mounted upside down).
    mount_xyz_m
        Head position in the body frame FRD (m).
    """

    mount_yaw_deg: float = 0.0
    clockwise: bool = True
    mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (self.mount_yaw_deg, *self.mount_xyz_m)
        if len(self.mount_xyz_m) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"bad sonar mount: yaw {self.mount_yaw_deg!r}, xyz {self.mount_xyz_m!r}")

    @property
    def xy_m(self) -> NDArray[np.float64]:
        """Horizontal offset of the head in the body frame (m)."""
        return np.array(self.mount_xyz_m[:2], dtype=np.float64)

    def bearing_rad(self, angle_grad: ArrayLike) -> NDArray[np.float64]:
        """Body bearing (rad, clockwise from forward, wrapped to (−π, π]) of head angles (grad)."""
        a = np.asarray(angle_grad, dtype=np.float64)
        if np.any((a < 0) | (a >= GRAD_PER_TURN)) or not np.all(np.isfinite(a)):
            raise ValueError(f"head angle must be in [0, 400) grad, got {a[(a < 0) | (a >= 400)]}")
        sign = 1.0 if self.clockwise else -1.0
        return wrap_angle(math.radians(self.mount_yaw_deg) + sign * a * (2.0 * math.pi / 400.0))

    def head_angle_grad(self, bearing_rad: ArrayLike) -> NDArray[np.float64]:
        """Inverse of :meth:`bearing_rad`: head angle in [0, 400) grad for a body bearing (rad)."""
        sign = 1.0 if self.clockwise else -1.0
        b = np.asarray(bearing_rad, dtype=np.float64) - math.radians(self.mount_yaw_deg)
        return np.mod(sign * b * (400.0 / (2.0 * math.pi)), 400.0)

    def points_body_m(
        self, bearing_rad: ArrayLike, range_m: ArrayLike
    ) -> NDArray[np.float64]:
        """Body-frame x/y (m) of echoes at ``range_m`` along ``bearing_rad``; shape ``(..., 2)``."""
        b = np.asarray(bearing_rad, dtype=np.float64)
        r = np.asarray(range_m, dtype=np.float64)
        return np.stack([r * np.cos(b), r * np.sin(b)], axis=-1) + self.xy_m


_TAU = 2.0 * np.pi
_MASKED_WRAP_MIN = 512
"""Elements from which :func:`wrap_angle` takes the ``mod`` only where needed: below about 300
the masks cost more than the ``mod`` they save (50 angles: 2.0 µs plain, 3.9 µs masked; 5 000:
37 µs plain, 6 µs masked)."""


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (rad) to (−π, π]: ``π − mod(π − a, 2π)``, as a new array.

    A large array (a particle cloud's angles) takes the ``mod`` (~9 ns an element, the costly
    part) only where ``t = π − a`` lies outside ``[0, 2π)``: inside, ``mod(t, 2π)`` is ``t``
    exactly, so the bits are the plain formula's. NaN and ±inf take the ``mod`` (NaN out).
    """
    x = np.asarray(a, dtype=np.float64)
    if x.size < _MASKED_WRAP_MIN:
        return np.pi - np.mod(np.pi - x, _TAU)
    t = np.pi - x
    outside = ~((t >= 0.0) & (t < _TAU))
    if outside.any():
        t[outside] = np.mod(t[outside], _TAU)
    return np.subtract(np.pi, t, out=t)


def rotation(yaw_rad: float) -> NDArray[np.float64]:
    """2×2 rotation body → map for a yaw clockwise-from-above in NED (x north, y east)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])
