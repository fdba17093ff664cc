"""Sonar sectors and their de-skew with the filter's own motion estimate.

Sectors
-------
A Ping360 turn takes about 10–12 s, too long to wait for and too long to treat as taken from one
pose. :class:`SectorCutter` cuts the ping stream into **non-overlapping** sectors (so the filter
gets wall updates every few seconds and no ping is used twice) at fixed head angles
``phase_grad + k · sector_grad``, and also where the head reverses (back-and-forth sweeps), where
the settings change, or where the head jumps by more than ``max_gap_grad``.

Why fixed cut angles with a phase: a vehicle usually travels along a pool's axis, so the walls it
sees face it at head angles 0, 100, 200 and 300 grad. Cutting there (phase 0) splits every wall
seen head-on, often into halves too small to fit; the default phase of 50 grad puts those walls in
the middle of a sector.

De-skew
-------
Every ping of a sector was taken from a different pose. With the estimated pose ``(t_i, ψ_i)`` at
ping ``i``'s time and ``(t_r, ψ_r)`` at the sector's reference time (map frame), the ping's pose
relative to the reference, in the reference body frame, is::

    d_i = R(ψ_r)ᵀ (t_i − t_r),      δψ_i = wrap(ψ_i − ψ_r)

which is what :meth:`sonar.scan.Scan.points_body_m` takes as ``deskew`` to express every echo in
the reference body frame (``p_ref = d_i + R(δψ_i) p_ping``). Only the *relative* motion matters,
so an estimate whose absolute position is still unknown (before the first fix) de-skews as well as
a good one, provided its velocity and yaw rate are right.

:class:`PoseTrack` holds the estimated poses at the history's times and interpolates them
(linearly, the yaw along the shorter arc), clamped at the ends.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sonar.geometry import GRAD_PER_TURN, wrap_angle
from sonar.lines import fit_line_tls
from sonar.ping import Ping
from sonar.scan import Scan

__all__ = [
    "PoseTrack",
    "SectorCutter",
    "deskew_velocity",
    "relative_poses",
    "wall_inliers",
    "wall_velocity_sensitivity",
]


def relative_poses(poses: ArrayLike, reference: ArrayLike) -> NDArray[np.float64]:
    """Poses ``(n, 3)`` of ``(x, y, yaw)`` relative to ``reference`` ``(3,)`` (module docstring).

    Returns ``(n, 3)`` of ``(dx_m, dy_m, dyaw_rad)`` in the reference body frame.
    """
    p = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    r = np.asarray(reference, dtype=np.float64).reshape(3)
    c, s = math.cos(r[2]), math.sin(r[2])
    dx, dy = p[:, 0] - r[0], p[:, 1] - r[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(p[:, 2] - r[2])], axis=-1)


def _step(a: int, b: int) -> int:
    d = (b - a) % GRAD_PER_TURN
    return d - GRAD_PER_TURN if d > GRAD_PER_TURN // 2 else d


@dataclass
class SectorCutter:
    """Cut a ping stream into non-overlapping sectors (module docstring).

    ``feed(ping)`` returns the sectors that ping completes (zero or one; two when a settings change
    or a jump ends a sector the same ping also completes). Pings with no samples, a time earlier
    than the previous ping's or a different setting start are handled as counted below.

    Counters: ``dropped_empty`` (pings without samples), ``dropped_backwards`` (a ping older than
    the previous one), ``sectors_out``.
    """

    sector_grad: int = 100
    max_gap_grad: int = 20
    min_pings: int = 12
    phase_grad: int = 50
    dropped_empty: int = 0
    dropped_backwards: int = 0
    sectors_out: int = 0
    _pings: list[Ping] = field(default_factory=list)
    _travel_grad: int = 0
    _direction: int = 0
    _last_t_ns: int | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.sector_grad <= GRAD_PER_TURN:
            raise ValueError(f"sector_grad must be in 1..400, got {self.sector_grad!r}")
        if self.max_gap_grad < 1 or self.min_pings < 3:
            raise ValueError(f"max_gap_grad ≥ 1 and min_pings ≥ 3 needed, got "
                             f"{self.max_gap_grad!r}, {self.min_pings!r}")

    def feed(self, ping: Ping) -> list[Scan]:
        if ping.n_samples == 0:
            self.dropped_empty += 1
            return []
        if self._last_t_ns is not None and ping.t_ns < self._last_t_ns:
            self.dropped_backwards += 1
            return []
        self._last_t_ns = ping.t_ns
        out: list[Scan] = []
        if self._pings:
            last = self._pings[-1]
            step = _step(last.angle_grad, ping.angle_grad)
            changed = (ping.sample_period_ticks != last.sample_period_ticks
                       or ping.n_samples != last.n_samples)
            if changed or abs(step) > self.max_gap_grad:
                out += self._emit()
            elif step != 0 and self._direction != 0 and (1 if step > 0 else -1) != self._direction:
                out += self._emit()
            elif self._bin(ping.angle_grad) != self._bin(last.angle_grad) or (
                self._travel_grad + abs(step) > self.sector_grad
            ):
                out += self._emit()  # crossed a cut angle: this ping starts the next sector
            if step != 0 and self._pings:
                self._direction = 1 if step > 0 else -1
                self._travel_grad += abs(step)
        self._pings.append(ping)
        return out

    def _bin(self, angle_grad: int) -> int:
        return ((angle_grad - self.phase_grad) % GRAD_PER_TURN) // self.sector_grad

    def flush(self) -> list[Scan]:
        """What is left, as a sector if it has enough pings."""
        return self._emit()

    def reset(self) -> None:
        """Forget the pings of the sector in progress (after a re-initialisation)."""
        self._pings = []
        self._travel_grad = 0
        self._direction = 0

    def _emit(self) -> list[Scan]:
        pings, self._pings = self._pings, []
        self._travel_grad = 0
        self._direction = 0
        if len(pings) < self.min_pings:
            return []
        self.sectors_out += 1
        return [Scan.from_pings(pings, "sector")]


@dataclass
class PoseTrack:
    """Estimated poses ``(x, y, yaw)`` at increasing times, interpolated (module docstring).

    ``append`` adds a pose at a time not before the last; ``truncate_after(t)`` drops the poses
    after ``t`` (a rewind rewrites them); ``drop_before(t)`` keeps the track short.
    """

    _t: list[int] = field(default_factory=list)
    _p: list[NDArray[np.float64]] = field(default_factory=list)
    # The track as arrays, made on the first ``at`` after a change (a sector asks three times).
    _arrays: tuple[NDArray[np.int64], NDArray[np.float64]] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self._t)

    def append(self, t_ns: int, pose: ArrayLike) -> None:
        p = np.asarray(pose, dtype=np.float64).reshape(3)
        if self._t and t_ns < self._t[-1]:
            raise ValueError(f"pose at {t_ns} ns is before the last one at {self._t[-1]} ns")
        self._arrays = None
        if self._t and t_ns == self._t[-1]:
            self._p[-1] = p
            return
        self._t.append(int(t_ns))
        self._p.append(p)

    # bisect on the (sorted) list: converting it to an array per call cost 50 µs per event.
    def truncate_after(self, t_ns: int) -> None:
        i = bisect.bisect_right(self._t, t_ns)
        if i < len(self._t):
            del self._t[i:], self._p[i:]
            self._arrays = None

    def drop_before(self, t_ns: int) -> None:
        """Drop poses before ``t_ns``, keeping the last one before it (for interpolation)."""
        i = bisect.bisect_right(self._t, t_ns) - 1
        if i > 0:
            del self._t[:i], self._p[:i]
            self._arrays = None

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()
        self._arrays = None

    def at(self, t_ns: ArrayLike) -> NDArray[np.float64]:
        """Interpolated poses ``(n, 3)`` at ``t_ns``; raises ``ValueError`` when empty."""
        if not self._t:
            raise ValueError("no pose in the track")
        tq = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if self._arrays is None:
            self._arrays = (np.asarray(self._t, dtype=np.int64), np.stack(self._p))
        t, p = self._arrays
        if len(t) == 1:
            return np.repeat(p, len(tq), axis=0)
        j = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)
        t0, t1 = t[j - 1], t[j]
        w = np.clip((tq - t0).astype(np.float64) / np.maximum(t1 - t0, 1).astype(np.float64),
                    0.0, 1.0)
        p0, p1 = p[j - 1], p[j]
        out = p0 + w[:, None] * (p1 - p0)
        out[:, 2] = wrap_angle(p0[:, 2] + w * wrap_angle(p1[:, 2] - p0[:, 2]))
        return out

    def deskew(self, ping_t_ns: ArrayLike, reference_t_ns: int) -> NDArray[np.float64]:
        """Per-ping poses relative to the pose at ``reference_t_ns`` ``(n, 3)``."""
        return relative_poses(self.at(ping_t_ns), self.at(reference_t_ns)[0])


def deskew_body_velocity(deskew: ArrayLike, dt_s: ArrayLike) -> NDArray[np.float64]:
    """Least squares of ``d_i ≈ v_b Δt_i`` over the pings: the reference body frame's velocity
    ``v_b`` ``(2,)`` that a de-skew's translation implies (m/s; zero for no time span)."""
    d = np.asarray(deskew, dtype=np.float64)[:, :2]
    t = np.asarray(dt_s, dtype=np.float64)
    den = float(t @ t)
    if den <= 0:
        return np.zeros(2)
    vb: NDArray[np.float64] = (t @ d) / den
    return vb


def deskew_velocity(deskew: ArrayLike, dt_s: ArrayLike, reference_yaw_rad: float) -> NDArray[
    np.float64
]:
    """The map-frame velocity ``(2,)`` that a de-skew implies: :func:`deskew_body_velocity`
    rotated to the map, ``v0 = R(ψ_r) v_b`` (m/s)."""
    vb = deskew_body_velocity(deskew, dt_s)
    c, s = math.cos(reference_yaw_rad), math.sin(reference_yaw_rad)
    return np.array([c * vb[0] - s * vb[1], s * vb[0] + c * vb[1]])


def wall_inliers(points_m: NDArray[np.float64], distance_m: float, normal_rad: float,
                 endpoints_m: NDArray[np.float64], band_m: float) -> NDArray[np.intp]:
    """Indices of the points within ``band_m`` of the wall ``n(α)·p = d`` and between its observed
    endpoints (a wall's inliers, recovered from its parameters)."""
    n = np.array([math.cos(normal_rad), math.sin(normal_rad)])
    u = np.array([-n[1], n[0]])
    p = np.asarray(points_m, dtype=np.float64)
    ends = np.asarray(endpoints_m, dtype=np.float64) @ u
    s = p @ u
    near = np.abs(p @ n - distance_m) <= band_m
    inside = (s >= ends.min() - band_m) & (s <= ends.max() + band_m)
    return np.flatnonzero(near & inside)


def wall_velocity_sensitivity(
    points_m: NDArray[np.float64],
    dt_s: NDArray[np.float64],
    reference_yaw_rad: float,
    step_mps: float = 0.01,
) -> NDArray[np.float64] | None:
    """``G = ∂(d, α)/∂v`` ``(2, 2)``: how a wall fitted to de-skewed points moves when the map-frame
    velocity used for the de-skew changes.

    With the de-skew's velocity off by ``δv``, each point moves by ``R(ψ_r)ᵀ δv Δt_i`` in the
    reference body frame (``Δt_i`` its ping's time from the reference); the wall is refitted by
    total least squares (:func:`sonar.lines.fit_line_tls`) for a step along each map axis, and the
    differences (angle wrapped) give ``G``. None when there are fewer than 3 points.

    A wall fitted with the de-skew velocity ``v0`` then measures
    ``z ≈ h_wall(x) + G (v0 − v)``: the velocity error shows up as a wall error, which is how
    :class:`navfilter.fusion.features.DeskewedWall` lets the update correct the velocity too.
    """
    p = np.asarray(points_m, dtype=np.float64)
    t = np.asarray(dt_s, dtype=np.float64)
    if p.shape[0] < 3:
        return None
    d0, a0, _, _ = fit_line_tls(p)
    c, s = math.cos(reference_yaw_rad), math.sin(reference_yaw_rad)
    rt = np.array([[c, s], [-s, c]])  # R(ψ_r)ᵀ
    G = np.zeros((2, 2))
    for k in range(2):
        e = np.zeros(2)
        e[k] = step_mps
        shift = rt @ e
        d1, a1, _, _ = fit_line_tls(p + t[:, None] * shift[None, :])
        G[0, k] = (d1 - d0) / step_mps
        G[1, k] = float(wrap_angle(a1 - a0)) / step_mps
    return G
