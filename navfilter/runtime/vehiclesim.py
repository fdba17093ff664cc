"""Whole-vehicle simulation: smooth trajectories, autopilot streams and sonar pings in one event list.

A :class:`Trajectory3` is the ground truth of a run: a smooth function of time with *analytic*
derivatives, giving both :class:`imu.sim.Kinematics` (position, yaw, velocity, acceleration and yaw
rate, map frame) for :func:`imu.sim.simulate_imu` and :class:`sonar.sim.VehiclePose` for
:class:`sonar.sim.SonarSimulator`. Because the IMU is derived from the same derivatives that move the
sonar, dead-reckoning the noise-free IMU reproduces the trajectory (tests/test_vehiclesim.py).

Trajectories
------------
* :class:`StaticTrajectory`: one pose at all times.
* :class:`PathTrajectory`: a path of straight and circular segments parametrised by arc length
  ``s`` and driven along it by a :class:`SpeedProfile` ``s(t)``::

      p(t) = P(s),   v = T(s) ṡ,   a = T(s) s̈ + κ(s) N(s) ṡ²,   ψ = φ(s),   ψ̇ = κ(s) ṡ

  with the unit tangent ``T = (cos φ, sin φ)`` and normal ``N = (−sin φ, cos φ)`` (yaw clockwise
  from +x, y to the right, so ``κ > 0`` turns right). :func:`lawnmower` builds the pool pattern
  from it (legs along x joined by semicircles, periodic), :func:`circle` a constant turn.
* :class:`FigureEightTrajectory`: ``P(θ) = c + (a sin θ, b sin 2θ)`` with ``θ = ω w(t)``, heading
  along the velocity.
* :class:`TurnInPlaceTrajectory`: fixed position, ``ψ = ψ₀ + ω w(t)`` (10 °/s by default).
* :class:`KidnapTrajectory`: another trajectory with its position shifted by ``offset_xy_m`` from
  ``t_jump_ns`` on. Velocity and acceleration are untouched, so the IMU sees nothing.

``w(t)`` and ``s(t)`` come from :class:`SpeedProfile`: at rest for ``hold_s``, then a raised-cosine
ramp over ``ramp_s`` to the cruise speed (acceleration continuous and zero at both ends), so a
run starts from rest the way a real dive does.

Sonar settings
--------------
The scenarios use a 15 m range (``range_settings(15)``: 666 ticks × 1200 samples, 12.5 mm per
sample, 80 µs pulse) with 2-grad steps: a turn is 200 pings at the simulator's default
``23.8 ms + 1.40 ms/m · 15 m + 6 ms`` = 50.8 ms per ping, 10.2 s per turn. In a 25 × 7 m pool at
5 m the vehicle sees only the two long walls for most of the pool, so x is unobservable for long
stretches; at 15 m an end wall (and so both axes) is in view from anywhere in the pool, and a turn
still takes 10 s rather than the 12.4 s of 1-grad steps at 5 m (or 17.9 s at 15 m). The cost is angular
resolution (2 grad = 1.8°, about the 2° beam width, so nothing is lost) and range resolution
(12.5 mm instead of 4.2 mm).

Runs
----
:func:`simulate_run` renders one scenario for one seed: independent random streams (from
``numpy.random.SeedSequence(seed).spawn``) draw the IMU biases, the autopilot noise and the sonar,
so changing one part of a scenario does not reshuffle the others. The events are the imu samples
and the :class:`sonar.ping.Ping` objects, sorted by ``t_ns`` (autopilot samples before a ping at the
same nanosecond). Simulating the sonar dominates the cost (≈ 0.6 ms per ping at 15 m on this
machine: the 120 s lawnmower, 2363 pings and 10 200 autopilot samples, renders in ≈ 1.5 s).
"""

from __future__ import annotations

import bisect
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from imu.decode import AttitudeSample, DepthSample, ImuSample
from imu.sim import ImuSimConfig, Kinematics, simulate_imu
from navfilter.core.likelihood import segment_distance_m
from sonar.geometry import GRAD_PER_TURN, SonarMount
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.sim import SonarSimConfig, SonarSimulator, VehiclePose

NS_PER_S = 1_000_000_000
Event = AttitudeSample | ImuSample | DepthSample | Ping
"""What a simulated run (or a live vehicle) feeds the navigation pipeline."""


# --------------------------------------------------------------------------------------- trajectories


class Trajectory3(ABC):
    """Ground truth ``t_ns → Kinematics`` (map frame) with the matching sonar pose.

    Calling the object gives :meth:`kinematics`, so it is an ``imu.sim.KinematicTruth``; pass
    :meth:`pose` where a ``sonar.sim.Trajectory`` is wanted.
    """

    @abstractmethod
    def kinematics(self, t_ns: int) -> Kinematics:
        """Position, yaw, velocity, acceleration and yaw rate at ``t_ns``."""

    @property
    def jumps_ns(self) -> tuple[int, ...]:
        """Times at which the position is discontinuous (a kidnap); empty for smooth motion."""
        return ()

    def __call__(self, t_ns: int) -> Kinematics:
        return self.kinematics(t_ns)

    def pose(self, t_ns: int) -> VehiclePose:
        """The sonar simulator's pose at ``t_ns``: ``(x, y, yaw, depth)`` of :meth:`kinematics`."""
        k = self.kinematics(t_ns)
        return VehiclePose(k.x_m, k.y_m, k.yaw_rad, k.z_m)


@dataclass(frozen=True)
class SpeedProfile:
    """Distance along a path ``s(t)`` (m, or s of "time" with ``cruise = 1``) and its derivatives.

    At rest until ``hold_s``; then over ``ramp_s`` a raised-cosine speed
    ``ṡ = (v/2)(1 − cos(π τ / T))`` (``τ = t − hold``, ``T = ramp_s``), so
    ``s = (v/2)(τ − (T/π) sin(π τ/T))`` and ``s̈ = (v π / 2T) sin(π τ/T)``; then ``ṡ = v``.
    Times before ``t0_ns`` count as ``t0_ns`` (at rest).
    """

    cruise: float
    hold_s: float = 0.0
    ramp_s: float = 0.0
    t0_ns: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cruise) and self.cruise >= 0):
            raise ValueError(f"cruise speed must be finite and ≥ 0, got {self.cruise!r}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0 and math.isfinite(self.ramp_s)
                and self.ramp_s >= 0):
            raise ValueError(f"hold_s and ramp_s must be ≥ 0, got {self.hold_s!r}, {self.ramp_s!r}")

    def at(self, t_ns: int) -> tuple[float, float, float]:
        """``(s, ṡ, s̈)`` at ``t_ns``."""
        v, T = self.cruise, self.ramp_s
        tau = (t_ns - self.t0_ns) * 1e-9 - self.hold_s
        if tau <= 0.0:
            return 0.0, 0.0, 0.0
        if tau < T:
            x = math.pi * tau / T
            return 0.5 * v * (tau - T / math.pi * math.sin(x)), 0.5 * v * (1 - math.cos(x)), \
                0.5 * v * math.pi / T * math.sin(x)
        return 0.5 * v * T + v * (tau - T), v, 0.0


@dataclass(frozen=True)
class StaticTrajectory(Trajectory3):
    """A vehicle holding one pose."""

    x_m: float
    y_m: float
    yaw_rad: float = 0.0
    depth_m: float = 1.0

    def kinematics(self, t_ns: int) -> Kinematics:
        return Kinematics(self.x_m, self.y_m, self.depth_m, self.yaw_rad, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class PathSegment:
    """A straight (``curvature_per_m == 0``) or circular piece of a path, from its start point
    ``(x_m, y_m)`` with heading ``heading_rad`` over ``length_m``; ``κ > 0`` turns right (clockwise)."""

    x_m: float
    y_m: float
    heading_rad: float
    length_m: float
    curvature_per_m: float = 0.0

    def at(self, u_m: float) -> tuple[float, float, float]:
        """``(x, y, φ)`` at arc length ``u_m`` from the start."""
        k, phi0 = self.curvature_per_m, self.heading_rad
        if k == 0.0:
            return self.x_m + u_m * math.cos(phi0), self.y_m + u_m * math.sin(phi0), phi0
        phi = phi0 + k * u_m
        return (self.x_m + (math.sin(phi) - math.sin(phi0)) / k,
                self.y_m - (math.cos(phi) - math.cos(phi0)) / k, phi)

    def end(self) -> tuple[float, float, float]:
        return self.at(self.length_m)


def chain(x_m: float, y_m: float, heading_rad: float,
          pieces: Sequence[tuple[float, float]]) -> tuple[PathSegment, ...]:
    """Segments joined end to end from ``(x, y, heading)``; ``pieces`` are ``(length_m, κ)``."""
    out = []
    for length_m, k in pieces:
        seg = PathSegment(x_m, y_m, heading_rad, length_m, k)
        out.append(seg)
        x_m, y_m, heading_rad = seg.end()
    return tuple(out)


@dataclass(frozen=True)
class PathTrajectory(Trajectory3):
    """Motion along ``segments`` (C¹: each starts where the last ended, same heading) at ``speed``.

    ``periodic``: the path is a closed loop travelled again and again (the last segment must end at
    the first one's start and heading); otherwise the vehicle stops dead at the end, which is a jump
    in velocity, so keep the run inside the path. ``s0_m`` shifts the start along the path.
    """

    segments: tuple[PathSegment, ...]
    speed: SpeedProfile
    periodic: bool = True
    s0_m: float = 0.0
    depth_m: float = 1.0
    _starts: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.segments or any(s.length_m <= 0 for s in self.segments):
            raise ValueError(f"a path needs segments of positive length, got {self.segments!r}")
        starts = [0.0]
        for a, b in zip(self.segments[:-1], self.segments[1:], strict=True):
            ex, ey, eh = a.end()
            if math.hypot(ex - b.x_m, ey - b.y_m) > 1e-6 or abs(_wrap(eh - b.heading_rad)) > 1e-9:
                raise ValueError(f"path segments do not join: {a!r} ends at ({ex}, {ey}, {eh}), "
                                 f"next starts at {b!r}")
            starts.append(starts[-1] + a.length_m)
        if self.periodic:
            ex, ey, eh = self.segments[-1].end()
            f = self.segments[0]
            if math.hypot(ex - f.x_m, ey - f.y_m) > 1e-6 or abs(_wrap(eh - f.heading_rad)) > 1e-9:
                raise ValueError(f"a periodic path must close: ends at ({ex}, {ey}, {eh}), "
                                 f"starts at ({f.x_m}, {f.y_m}, {f.heading_rad})")
        object.__setattr__(self, "_starts", tuple(starts))

    @property
    def length_m(self) -> float:
        return self._starts[-1] + self.segments[-1].length_m

    def kinematics(self, t_ns: int) -> Kinematics:
        s, sd, sdd = self.speed.at(t_ns)
        s += self.s0_m
        total = self.length_m
        if self.periodic:
            s = s % total
        elif s >= total:
            s, sd, sdd = total, 0.0, 0.0
        i = max(0, bisect.bisect_right(self._starts, s) - 1)
        seg = self.segments[i]
        x, y, phi = seg.at(s - self._starts[i])
        k = seg.curvature_per_m
        c, sn = math.cos(phi), math.sin(phi)
        return Kinematics(
            x, y, self.depth_m, _wrap(phi),
            c * sd, sn * sd,
            c * sdd - k * sn * sd * sd, sn * sdd + k * c * sd * sd,
            k * sd,
        )


@dataclass(frozen=True)
class FigureEightTrajectory(Trajectory3):
    """``P(θ) = (cx + a sin θ, cy + b sin 2θ)``, ``θ = ω w(t)``, ``ω = 2π/period``; heading along
    ``dP/dθ`` (defined even at rest). ``w`` is a :class:`SpeedProfile` with ``cruise = 1``."""

    center_xy_m: tuple[float, float]
    a_m: float
    b_m: float
    period_s: float
    warp: SpeedProfile = field(default_factory=lambda: SpeedProfile(1.0))
    depth_m: float = 1.0

    def kinematics(self, t_ns: int) -> Kinematics:
        w, wd, wdd = self.warp.at(t_ns)
        om = 2.0 * math.pi / self.period_s
        th, thd, thdd = om * w, om * wd, om * wdd
        a, b = self.a_m, self.b_m
        p1 = (a * math.cos(th), 2 * b * math.cos(2 * th))  # dP/dθ
        p2 = (-a * math.sin(th), -4 * b * math.sin(2 * th))  # d²P/dθ²
        yaw = math.atan2(p1[1], p1[0])
        curv = (p1[0] * p2[1] - p1[1] * p2[0]) / (p1[0] ** 2 + p1[1] ** 2)  # dφ/dθ
        return Kinematics(
            self.center_xy_m[0] + a * math.sin(th), self.center_xy_m[1] + b * math.sin(2 * th),
            self.depth_m, yaw,
            p1[0] * thd, p1[1] * thd,
            p2[0] * thd**2 + p1[0] * thdd, p2[1] * thd**2 + p1[1] * thdd,
            curv * thd,
        )

    def max_speed_mps(self) -> float:
        """``ω √(a² + 4b²)`` bounds the cruise speed (attained only if both cosines peak together)."""
        return 2 * math.pi / self.period_s * math.hypot(self.a_m, 2 * self.b_m)


@dataclass(frozen=True)
class TurnInPlaceTrajectory(Trajectory3):
    """Fixed position, ``ψ = ψ₀ + ω w(t)`` with ``ω = yaw_rate_rad_s`` (10 °/s by default)."""

    x_m: float
    y_m: float
    yaw0_rad: float = 0.0
    yaw_rate_rad_s: float = math.radians(10.0)
    warp: SpeedProfile = field(default_factory=lambda: SpeedProfile(1.0))
    depth_m: float = 1.0

    def kinematics(self, t_ns: int) -> Kinematics:
        w, wd, _ = self.warp.at(t_ns)
        return Kinematics(self.x_m, self.y_m, self.depth_m,
                          _wrap(self.yaw0_rad + self.yaw_rate_rad_s * w), 0.0, 0.0, 0.0, 0.0,
                          self.yaw_rate_rad_s * wd)


@dataclass(frozen=True)
class KidnapTrajectory(Trajectory3):
    """``base`` with its position moved by ``offset_xy_m`` (and yaw by ``yaw_jump_rad``) from
    ``t_jump_ns`` on; velocity, acceleration and yaw rate are the base's: the IMU sees nothing."""

    base: Trajectory3
    t_jump_ns: int
    offset_xy_m: tuple[float, float]
    yaw_jump_rad: float = 0.0

    @property
    def jumps_ns(self) -> tuple[int, ...]:
        return (self.t_jump_ns,)

    @property
    def jump_m(self) -> float:
        return math.hypot(*self.offset_xy_m)

    def kinematics(self, t_ns: int) -> Kinematics:
        k = self.base.kinematics(t_ns)
        if t_ns < self.t_jump_ns:
            return k
        yaw = _wrap(k.yaw_rad + self.yaw_jump_rad) if self.yaw_jump_rad else k.yaw_rad
        return replace(k, x_m=k.x_m + self.offset_xy_m[0], y_m=k.y_m + self.offset_xy_m[1], yaw_rad=yaw)


def lawnmower(
    x_range_m: tuple[float, float],
    y_range_m: tuple[float, float],
    n_legs: int = 3,
    speed_mps: float = 0.3,
    *,
    hold_s: float = 0.0,
    ramp_s: float = 4.0,
    depth_m: float = 1.0,
) -> PathTrajectory:
    """Legs along x joined by semicircles, sweeping y up and back down, repeated forever.

    The whole path (legs *and* turns) lies in the rectangle ``x_range × y_range``: legs at
    ``n_legs`` evenly spaced ``y`` from ``y_range[0]`` to ``y_range[1]`` (spacing ``Δ``), turns of
    radius ``r = Δ/2`` bulging to the rectangle's x limits, so legs run from ``x0 + r`` to
    ``x1 − r``. Leg ``k`` runs +x for even ``k``; the y order is 0, 1, …, n−1, n−2, …, 1, then again.
    Turning rate on the semicircles ``v / r`` (13.8 °/s for 0.3 m/s and r = 1.25 m). Starts at rest
    at ``(x0 + r, y0)`` heading +x.
    """
    if n_legs < 2:
        raise ValueError(f"a lawnmower needs at least 2 legs, got {n_legs}")
    (x0, x1), (y0, y1) = x_range_m, y_range_m
    spacing = (y1 - y0) / (n_legs - 1)
    r = spacing / 2.0
    leg = (x1 - x0) - 2.0 * r
    if spacing <= 0 or leg <= 0:
        raise ValueError(f"lawnmower rectangle x {x_range_m}, y {y_range_m} too small for {n_legs} legs")
    order = list(range(n_legs)) + list(range(n_legs - 2, 0, -1))
    pieces: list[tuple[float, float]] = []
    for i, yi in enumerate(order):
        direction = 1.0 if i % 2 == 0 else -1.0
        up = 1.0 if order[(i + 1) % len(order)] > yi else -1.0
        pieces.append((leg, 0.0))
        pieces.append((math.pi * r, direction * up / r))
    segs = chain(x0 + r, y0, 0.0, pieces)
    return PathTrajectory(segs, SpeedProfile(speed_mps, hold_s, ramp_s), periodic=True, depth_m=depth_m)


def circle(center_xy_m: tuple[float, float], radius_m: float, speed_mps: float, *,
           clockwise: bool = True, ramp_s: float = 4.0, depth_m: float = 1.0) -> PathTrajectory:
    """A circle at constant speed (yaw rate ``±v/r``), starting at rest south (−x) of the centre."""
    k = (1.0 if clockwise else -1.0) / radius_m
    # Start at the −x side heading −y (clockwise) or +y, so the centre is on the turning side.
    heading = -math.pi / 2 if clockwise else math.pi / 2
    segs = (PathSegment(center_xy_m[0] - radius_m, center_xy_m[1], heading, 2 * math.pi * radius_m, k),)
    return PathTrajectory(segs, SpeedProfile(speed_mps, 0.0, ramp_s), periodic=True, depth_m=depth_m)


def clearance_m(pool: PoolMap, traj: Trajectory3, t0_ns: int, t1_ns: int, step_s: float = 0.1) -> float:
    """Smallest distance (m) from the vehicle to any pool wall or obstacle over ``[t0, t1]``,
    sampled every ``step_s``; negative if the vehicle leaves the pool."""
    n = max(2, int((t1_ns - t0_ns) * 1e-9 / step_s) + 1)
    times = np.linspace(t0_ns, t1_ns, n).round().astype(np.int64)
    jumps = [j for j in traj.jumps_ns if t0_ns <= j <= t1_ns]
    times = np.unique(np.concatenate([times, np.array(jumps, dtype=np.int64)]))
    xy = np.array([[k.x_m, k.y_m] for k in (traj.kinematics(int(t)) for t in times)])
    d = segment_distance_m(xy, pool.segments_m).min(axis=1)
    inside = pool.contains(xy)
    return float(np.min(np.where(inside, d, -d)))


# ----------------------------------------------------------------------------------------- scenarios


def _default_sonar() -> SonarSimConfig:
    return SonarSimConfig(range_m=15.0, step_grad=2)


@dataclass(frozen=True)
class VehicleScenario:
    """A pool, a trajectory, the sensors and the duration of one simulated run.

    Attributes
    ----------
    name, description
        Registry key and one line on what it exercises.
    pool
        The pool map (map frame).
    trajectory
        The ground truth.
    duration_s
        Length of the run (s), from ``t = 0``.
    sonar, mount
        Sonar device/model settings and head mount (15 m, 2 grad: see the module docstring).
    sector_grad
        ``None``: continuous clockwise turns. ``(start, stop)``: sector scans sweeping
        clockwise from start to stop, then back, as the Ping360 does in sector mode.
    map_heading_rad, compass_offset_rad
        Compass heading of map +x, and the autopilot's heading error (they override the fields of
        ``imu``).
    imu
        Rates and noise of the autopilot streams.
    random_biases
        Draw accelerometer and gyro biases per seed (``ImuSimConfig.with_random_biases``) instead
        of using ``imu``'s fixed ones.
    min_clearance_m
        The trajectory must keep this distance from every wall over the run (checked by
        :func:`simulate_run`).
    """

    name: str
    pool: PoolMap
    trajectory: Trajectory3
    duration_s: float
    sonar: SonarSimConfig = field(default_factory=_default_sonar)
    mount: SonarMount = field(default_factory=SonarMount)
    sector_grad: tuple[int, int] | None = None
    map_heading_rad: float = 0.0
    compass_offset_rad: float = math.radians(3.0)
    imu: ImuSimConfig = field(default_factory=ImuSimConfig)
    random_biases: bool = True
    min_clearance_m: float = 1.0
    description: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s!r}")
        if self.sector_grad is not None and not all(0 <= a < GRAD_PER_TURN for a in self.sector_grad):
            raise ValueError(f"sector_grad must be two head angles in 0..399, got {self.sector_grad!r}")

    @property
    def imu_config(self) -> ImuSimConfig:
        """``imu`` with this scenario's map heading and compass offset (biases not yet drawn)."""
        return replace(self.imu, map_heading_rad=self.map_heading_rad,
                       compass_offset_rad=self.compass_offset_rad)

    @property
    def turn_period_s(self) -> float:
        """Time of one full sonar turn (s)."""
        return GRAD_PER_TURN // self.sonar.step_grad * self.sonar.interval_s


@dataclass(frozen=True, eq=False)
class SimulatedRun:
    """One rendered scenario.

    Attributes
    ----------
    scenario, seed
        What was simulated.
    t0_ns, t1_ns
        The run covers ``[t0_ns, t1_ns)``.
    events
        Autopilot samples and pings sorted by ``t_ns``.
    imu_config
        The autopilot model as realised (the drawn biases are the truth for bias estimates).
    """

    scenario: VehicleScenario
    seed: int
    t0_ns: int
    t1_ns: int
    events: tuple[Event, ...]
    imu_config: ImuSimConfig

    @property
    def truth(self) -> Trajectory3:
        """Ground truth ``t_ns → Kinematics`` (``.pose(t_ns)`` for the sonar pose)."""
        return self.scenario.trajectory

    @property
    def pool(self) -> PoolMap:
        return self.scenario.pool

    @property
    def pings(self) -> list[Ping]:
        return [e for e in self.events if isinstance(e, Ping)]

    @property
    def autopilot_samples(self) -> list[AttitudeSample | ImuSample | DepthSample]:
        return [e for e in self.events if not isinstance(e, Ping)]

    def truth_xy_yaw(self, t_ns: int) -> NDArray[np.float64]:
        """``(x_m, y_m, yaw_rad)`` of the truth at ``t_ns``."""
        k = self.scenario.trajectory.kinematics(t_ns)
        return np.array([k.x_m, k.y_m, k.yaw_rad])


def _head_angles(scenario: VehicleScenario, n_pings: int) -> list[list[int]]:
    """Head angles of the run, one list per sweep (the simulator draws clutter per sweep)."""
    step = scenario.sonar.step_grad
    if scenario.sector_grad is None:
        per = GRAD_PER_TURN // step
        first = [(k * step) % GRAD_PER_TURN for k in range(per)]
        cycle = [first]
    else:
        a, b = scenario.sector_grad
        span = (b - a) % GRAD_PER_TURN
        fwd = [(a + k * step) % GRAD_PER_TURN for k in range(span // step + 1)]
        # The head reverses at each end without repeating the end ping: a..b, b-1..a, a+1..b, ...
        first, cycle = fwd, ([fwd[-2::-1], fwd[1:]] if len(fwd) > 1 else [fwd])
    out: list[list[int]] = []
    n = 0
    i = -1
    while n < n_pings:
        s = first if i < 0 else cycle[i % len(cycle)]
        s = s[: n_pings - n]
        out.append(s)
        n += len(s)
        i += 1
    return out


def simulate_run(
    scenario: VehicleScenario | str,
    seed: int = 0,
    *,
    duration_s: float | None = None,
    t0_ns: int = 0,
) -> SimulatedRun:
    """Render ``scenario`` (or its registry name) for ``seed`` over ``duration_s`` (default the
    scenario's). Deterministic for a seed; raises ValueError if the trajectory comes closer than
    ``min_clearance_m`` to a wall."""
    if isinstance(scenario, str):
        scenario = get_scenario(scenario)
    dur_s = scenario.duration_s if duration_s is None else duration_s
    if not (math.isfinite(dur_s) and dur_s > 0):
        raise ValueError(f"duration_s must be positive, got {dur_s!r}")
    t1_ns = t0_ns + round(dur_s * NS_PER_S)
    traj = scenario.trajectory
    clear = clearance_m(scenario.pool, traj, t0_ns, t1_ns)
    if clear < scenario.min_clearance_m - 1e-9:  # legs exactly at the margin are fine
        raise ValueError(f"scenario {scenario.name!r}: the trajectory comes within {clear:.3f} m of a "
                         f"wall (minimum {scenario.min_clearance_m} m)")
    ss_bias, ss_imu, ss_sonar = np.random.SeedSequence(seed).spawn(3)
    imu_cfg = scenario.imu_config
    if scenario.random_biases:
        imu_cfg = imu_cfg.with_random_biases(np.random.default_rng(ss_bias))
    samples = simulate_imu(traj, t0_ns, t1_ns, imu_cfg, np.random.default_rng(ss_imu))

    sim = SonarSimulator(scenario.pool, scenario.sonar, scenario.mount, rng=np.random.default_rng(ss_sonar))
    interval_ns = scenario.sonar.interval_s * NS_PER_S
    n_pings = max(0, math.ceil((t1_ns - t0_ns) / interval_ns))
    pings: list[Ping] = []
    k = 0
    for angles in _head_angles(scenario, n_pings):
        pings.extend(sim.sweep(traj.pose, t0_ns + round(k * interval_ns), angles))
        k += len(angles)
    pings = [p for p in pings if p.t_ns < t1_ns]

    tagged: list[tuple[int, int, Event]] = [(s.t_ns, 0, s) for s in samples]
    tagged += [(p.t_ns, 1, p) for p in pings]
    tagged.sort(key=lambda e: (e[0], e[1]))
    return SimulatedRun(scenario, seed, t0_ns, t1_ns, tuple(e for _, _, e in tagged), imu_cfg)


def _wrap(a_rad: float) -> float:
    return math.pi - (math.pi - a_rad) % (2.0 * math.pi)


# ------------------------------------------------------------------------------------------ registry

POOL_25X7 = PoolMap.rectangle(25.0, 7.0)
L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
KIDNAP_AT_S = 30.0

VEHICLE_SCENARIOS: dict[str, VehicleScenario] = {
    "static": VehicleScenario(
        "static", POOL_25X7, StaticTrajectory(21.0, 3.0, 0.0), 60.0,
        description="the paper's pose (21, 3), yaw 0, held still",
    ),
    "lawnmower": VehicleScenario(
        "lawnmower", POOL_25X7, lawnmower((1.0, 24.0), (1.0, 6.0), 3, 0.3), 120.0,
        description="3 legs along the pool at 0.3 m/s (y = 1, 3.5, 6), semicircle turns of 1.25 m",
    ),
    "l-pool": VehicleScenario(
        "l-pool", L_POOL,
        FigureEightTrajectory((5.0, 2.0), 3.0, 1.0, 60.0, SpeedProfile(1.0, 0.0, 4.0)), 90.0,
        description="figure-eight (±3 m × ±1 m, 60 s period, ≤ 0.38 m/s, ≤ 14.5 °/s), L-pool long arm",
    ),
    "rotated-map": VehicleScenario(
        "rotated-map", POOL_25X7, lawnmower((1.0, 24.0), (1.0, 6.0), 3, 0.3), 120.0,
        map_heading_rad=math.radians(30.0), compass_offset_rad=math.radians(3.0),
        description="the lawnmower in a pool whose map +x points 30° from north, compass 3° off",
    ),
    "kidnap": VehicleScenario(
        "kidnap", POOL_25X7,
        KidnapTrajectory(StaticTrajectory(7.0, 3.5, math.radians(20.0)), round(KIDNAP_AT_S * NS_PER_S),
                         (6.0, -1.0)),
        75.0,
        description="still at (7, 3.5), moved 6.08 m to (13, 2.5) at 30 s without any IMU signal",
    ),
    "figure-eight": VehicleScenario(
        "figure-eight", POOL_25X7,
        FigureEightTrajectory((12.5, 3.5), 6.0, 2.0, 120.0, SpeedProfile(1.0, 0.0, 4.0)), 120.0,
        description="figure-eight (±6 m × ±2 m, 120 s period, ≤ 0.38 m/s, ≤ 7.2 °/s) mid-pool",
    ),
    "turn": VehicleScenario(
        "turn", POOL_25X7, TurnInPlaceTrajectory(12.5, 3.5, 0.0, math.radians(10.0)), 60.0,
        description="turning in place at 10 °/s mid-pool (a full vehicle turn per 36 s)",
    ),
}
"""Named whole-vehicle scenarios (``simulate_run(name, seed)``)."""


def get_scenario(name: str) -> VehicleScenario:
    """The registered scenario ``name``; KeyError listing the known names otherwise."""
    try:
        return VEHICLE_SCENARIOS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; known: {sorted(VEHICLE_SCENARIOS)}") from None
