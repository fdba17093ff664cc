"""Synthetic Ping360 echo profiles for a vehicle moving in a polygon pool.

The simulator turns a :class:`~sonar.poolmap.PoolMap` (walls and optional obstacle segments, map
frame), a trajectory ``t_ns → VehiclePose`` and the head angles into :class:`~sonar.ping.Ping`
records with ``uint8`` intensities, as the device reports them. Every ping is rendered at the pose
of its own time, so a turn taken while the vehicle moves is skewed exactly as a real one is. All
randomness comes from the injected ``numpy.random.Generator``: a seed fixes every byte.

Signal model
------------
Everything is first computed as a received *power* ``P`` relative to the device's full scale
(``P = 1`` displays as 255), then mapped to counts like a log display::

    u = clip(round(255 + s · 10 log10(P · G)), 0, 255),     s = 255 / dynamic_range_db

with ``G`` the gain of ``gain_setting``. ``P`` is the sum of

1. **Wall and obstacle echoes.** The horizontal beam is a Gaussian two-way pattern
   ``w_h(φ) = exp(−φ²/2σ_h²)``, ``σ_h = FWHM/2.355`` (−3 dB at ±FWHM/2), integrated over
   ``n_subrays`` sub-rays across ±2.5 σ_h. Each sub-ray is cast with :meth:`PoolMap.raycast` from
   the sonar head (``t + R(ψ) mount_xy``, map frame) along map bearing ``ψ + bearing(angle)``.
   Every reflecting segment (walls *and* obstacles) is a vertical surface from the water surface
   (z = 0) to the floor (z = ``water_depth_m``). Seen from the head depth ``z_h`` at horizontal
   distance ``d`` it is sampled in elevation ``β`` (``n_elevation`` midpoints over the part of the
   wall inside ±3 σ_v of the vertical beam); the element at ``β`` lies at slant range
   ``r = d / cos β`` and contributes::

       dP = L · w_h(φ) · w_v(β) · Δβ · g(θ) · (1 m / r)² · 10^(−2 α r / 10)

   ``w_v(β) = exp(−(β − tilt)²/2σ_v²)`` is the vertical pattern (elevations positive down, axis
   tilted by ``tilt_deg``), ``θ`` the 3-D incidence angle on the wall
   (``cos θ = cos i_h · cos β``, ``i_h`` the horizontal incidence from the ray cast), ``α`` the
   absorption of fresh water, and ``g`` the backscatter per unit solid angle::

       g(θ) = cos^k θ  (diffuse)   +   10^(specular_db/10) · exp(−θ² / 2 σ_s²)   (specular)

   Because ``dr/dβ → 0`` at ``β = 0``, the echo has a sharp leading edge at the horizontal
   distance ``d`` and a tail out to about ``d / cos(vertical half-beam)``, shortened when the wall
   ends (surface or floor) earlier: the physical smear that biases a naive threshold outward.
   At oblique incidence the sub-rays hit at different ``d``, which spreads (and weakens) the echo.
2. **Floor and surface returns.** Lambertian backscatter (``σ₀ = μ sin² β``) from the horizontal
   planes at vertical distance ``h`` (floor ``water_depth − z_h``, surface ``z_h``): at slant range
   ``r > h``, ``β = asin(h/r)`` and ``dP/dr = L μ w_v(β) sin β tan β / r³`` for the part of the beam
   whose wall lies farther than the horizontal distance ``√(r² − h²)`` (no floor behind a wall).
   The return starts near ``h / sin(vertical half-beam)``, where the beam edge meets the plane.
3. **Multipath ghosts**, paths that arrive later than the direct wall echo:
   - via the surface and via the floor: the wall seen from the head's image in the surface
     (depth ``−z_h``) and in the floor (``2 D − z_h``), with power reflection losses;
   - wall to wall: the sub-ray reflected specularly at its first hit and cast again; the second
     wall's echo arrives at the horizontal path length ``d₁ + d₂``;
   - the wall–surface and wall–floor junctions: right-angle dihedrals that retro-reflect in the
     vertical plane, a mirror-like echo at ``√(d² + h²)`` on beams near normal incidence
     (``_edge_deposits``), 0.12 m behind a wall 4 m away with the head 1 m from both planes.
   Each ghost path's strength fluctuates from ping to ping by ``multipath_jitter_db`` (moving
   surface, imperfect specular reflection).
4. **Clutter**: a few suspended blobs per turn (particles, fish): point targets with ``1/r⁴``
   spreading, log-normal strength, a few centimetres of range extent, fixed in the map frame for
   the duration of one sweep.
5. **Near-field ring-down** of the transducer, in counts: ``255 exp(−(r − r_sat) / ring_decay_m)``
   with a per-sample jitter, above full scale (so saturated) inside ``r_sat = ring_saturated_m``.
6. **Receiver noise**: exponentially distributed power whose mean displays as ``noise_floor_u8``.

Pulse and sampling
------------------
Ranges are true geometric slant ranges; with ``water_speed_of_sound_m_s`` set, an echo from true
range ``r`` is displayed at ``r · c_assumed / c_true`` (the device converts time with the assumed
speed). Powers 1–4 are deposited on a fine range grid (``FINE`` cells per sample) at their exact slant
ranges. The diffuse part is given complex circular Gaussian amplitudes (fully developed speckle,
``|a|²`` exponential), convolved with the transmit pulse (a boxcar of ``c · td / 2`` in range: an
echo from range ``r`` fills ``[r, r + c td/2)``), squared and averaged over each sample period; the
specular part is convolved without speckle (a coherent mirror return fluctuates little). So the
speckle is correlated over the pulse length, as in the device, and the echo's leading edge is at the
true range.

Constants
---------
The ring-down (saturated to 0.07 m, then ``exp(−Δr / 0.15 m)`` in counts, ±3.5 dB jitter) was fitted
to the real pool recording ``pool-sector-5m.bin`` (mean and spread of every sample index over its
pings at 222 ticks; gain 0, 5 m): 255 ± 0.3 at 0.02 m, 227 at 0.085 m, 99 at 0.21 m, 53 at 0.31 m,
23 at 0.46 m, i.e. saturation ends nearer than the often-quoted 0.2 m. The display scale (50 dB over
0..255, about 5 counts per dB) is consistent with the spread of the real noise and floor returns
under exponential speckle. The noise floor (mean power at 15 counts: samples median 7, 95th
percentile 39) sits a little above the real recording's (median 0–10, 95th percentile 10–50).
Echo levels are judgement, not measurement, set for these defaults (5 m, gain 0, head 1 m below
the surface in 2 m of water; medians of the peak over 40 pings):

==========  =====  =====  =====  =====
incidence   2 m    3 m    4 m    4.8 m
==========  =====  =====  =====  =====
0°          255    255    255    255
10°         255    254    240    222
30°         255    239    224    208
45°         251    228    211    194
70°         207    185    172    157
==========  =====  =====  =====  =====

Floor returns (medians 40–60, 95th percentile below 90 at 1.5–3.5 m) are moderate. In the paper's
set-up, beyond the direct echo's vertical tail and the junction echo (``√(d² + 1 m²) + 4 cm``) the
brightest ghost sample of a beam has median 165 and 90th percentile 190 (94 and 151 without
multipath), and about 0.1 % of those samples at or above 150 exceed 220: the 150–220 band the paper
reports. The junction echoes themselves reach 200–230 on near-normal beams.
The Ping360's internal gain law is not published; the gain steps are an assumption.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sonar.geometry import (
    GRAD_PER_TURN,
    SonarMount,
    range_resolution_m,
    range_settings,
    rotation,
    sample_ranges_m,
)
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.scan import Scan

FINE = 4
"""Fine range cells per sample: deposits land at ~1 mm (5 m range) before pulse and sampling."""
FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
"""σ of a Gaussian from its full width at half maximum (1/2.355)."""


@dataclass(frozen=True)
class VehiclePose:
    """Pose of the vehicle reference point (map frame: x, y horizontal, yaw clockwise, depth down)."""

    x_m: float
    y_m: float
    yaw_rad: float
    depth_m: float = 1.0


Trajectory = Callable[[int], VehiclePose]
"""A function ``t_ns → VehiclePose``."""


def static_trajectory(x_m: float, y_m: float, yaw_rad: float, depth_m: float = 1.0) -> Trajectory:
    """A vehicle that holds one pose at all times."""
    pose = VehiclePose(x_m, y_m, yaw_rad, depth_m)

    def trajectory(t_ns: int) -> VehiclePose:
        return pose

    return trajectory


def constant_velocity_trajectory(
    start: VehiclePose,
    velocity_m_s: tuple[float, float] = (0.0, 0.0),
    yaw_rate_rad_s: float = 0.0,
    t0_ns: int = 0,
) -> Trajectory:
    """Straight-line motion at a constant map-frame velocity and yaw rate from ``start`` at ``t0``::

        p(t) = p0 + v (t − t0),    ψ(t) = ψ0 + ω (t − t0)
    """

    def trajectory(t_ns: int) -> VehiclePose:
        dt_s = (t_ns - t0_ns) * 1e-9
        return VehiclePose(
            start.x_m + velocity_m_s[0] * dt_s,
            start.y_m + velocity_m_s[1] * dt_s,
            start.yaw_rad + yaw_rate_rad_s * dt_s,
            start.depth_m,
        )

    return trajectory


def hovering_trajectory(
    x_m: float,
    y_m: float,
    yaw_rad: float,
    depth_m: float = 1.0,
    *,
    rng: np.random.Generator,
    drift_m: float = 0.05,
    yaw_drift_rad: float = math.radians(1.0),
    period_s: tuple[float, float] = (4.0, 30.0),
    n_terms: int = 4,
) -> Trajectory:
    """A vehicle holding station imperfectly: a smooth random wander about a set pose.

    Each of x, y and yaw is its set value plus ``Σ_k a_k sin(2π t / T_k + φ_k)`` over ``n_terms``
    terms with periods ``T_k`` log-uniform in ``period_s``, phases uniform and amplitudes scaled so
    that the RMS offset is ``drift_m`` (x and y each) and ``yaw_drift_rad``. The randomness is drawn
    once, here; the returned function of ``t_ns`` is deterministic. Depth is held.
    """
    if n_terms < 1 or drift_m < 0 or yaw_drift_rad < 0 or not 0 < period_s[0] <= period_s[1]:
        raise ValueError(
            f"bad hovering drift: n_terms {n_terms}, drift {drift_m} m, yaw {yaw_drift_rad} rad, "
            f"periods {period_s} s"
        )
    lo, hi = math.log(period_s[0]), math.log(period_s[1])
    omega = 2.0 * math.pi / np.exp(rng.uniform(lo, hi, size=(3, n_terms)))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, n_terms))
    amp = rng.rayleigh(1.0, size=(3, n_terms))
    rms = np.array([drift_m, drift_m, yaw_drift_rad])
    amp *= (rms / np.sqrt(0.5 * np.sum(amp**2, axis=1)))[:, None]

    def trajectory(t_ns: int) -> VehiclePose:
        off = np.sum(amp * np.sin(omega * (t_ns * 1e-9) + phase), axis=1)
        return VehiclePose(x_m + off[0], y_m + off[1], yaw_rad + off[2], depth_m)

    return trajectory


@dataclass(frozen=True)
class SonarSimConfig:
    """Device settings and the physical and noise constants of the simulator.

    Attributes
    ----------
    range_m
        Requested range (m); sample period, sample count and transmit duration follow
        :func:`sonar.geometry.range_settings` (5 m → 222 ticks × 1200 samples, 27 µs).
    speed_of_sound_m_s
        Speed of sound (m/s), used for the device settings and the echo times alike.
    step_grad
        Head step between pings (grad), 1..200; a turn has ``400 // step_grad`` pings.
    ping_interval_s
        Time between pings (s). ``None``: the fit to Blue Robotics' measurements
        (PROTOCOLS.md §1.4), ``23.8 ms + 1.40 ms/m × range + 6.0 ms × (step_grad − 1)``
        (31 ms at 5 m and 1 grad: 12.4 s per turn).
    water_depth_m
        Depth of the floor (m); the surface is at 0.
    horizontal_beam_deg, vertical_beam_deg
        −3 dB full widths of the two-way beam (Ping360: 2° × 25°).
    tilt_deg
        Elevation of the beam axis below the horizontal (deg, positive down): a head mounted
        tilted or a vehicle trimmed nose-down. 0 for the paper's levelled vehicle.
    water_speed_of_sound_m_s
        The true speed of sound in the pool (m/s) when it differs from the ``speed_of_sound_m_s``
        the device and the processing assume (fresh water: 1482 m/s at 20 °C, 1497 m/s at 25 °C).
        An echo from true range ``r`` then appears at ``r · c_assumed / c_true``. ``None``: equal.
    gain_setting
        Device gain 0 (low), 1 (normal), 2 (high); adds ``gain_setting × gain_step_db``.
    gain_step_db
        Gain added per gain step (dB). Assumed; the firmware's values are not published.
    dynamic_range_db
        Power range spread over 0..255 on the log display (dB).
    noise_floor_u8
        Display value of the mean receiver-noise power (counts); exponential power fluctuation
        puts most noise samples at 0–40.
    wall_level_db
        ``L`` of the wall echo (dB re full scale at 1 m, see the module docstring).
    incidence_exponent
        ``k`` of the diffuse ``cos^k θ`` law (1 is Lambert per unit solid angle; 2 fits smooth
        pool walls, which scatter more towards the normal).
    specular_db, specular_width_deg
        Strength (dB re the diffuse law at normal incidence) and angular σ of the specular lobe.
    absorption_db_per_m
        One-way absorption (dB/m): fresh water at 750 kHz, ~25 °C (Francois–Garrison pure-water
        term, ≈ 0.1 dB/m).
    floor_backscatter_db, surface_backscatter_db
        Lambert coefficients ``μ`` of the floor and the (calm) surface (dB, same reference as the
        wall level).
    surface_mirror_loss_db, floor_mirror_loss_db, wall_mirror_loss_db
        Two-way power losses of the multipath paths via the surface, the floor and a wall (dB); a
        calm water surface from below is a near-perfect but rippled mirror, concrete or tiles
        reflect about half the power at 750 kHz.
    edge_surface_loss_db, edge_floor_loss_db
        Loss (dB) of the retro-reflection at the wall–surface and wall–floor junctions relative to
        the normal-incidence mirror echo: 6 dB for the apex ray's half amplitude plus the plane's
        one-bounce loss (rippled surface 1.5 dB, floor 3.5 dB).
    multipath
        Whether ghost paths (images, wall mirrors, junction echoes) are rendered.
    multipath_jitter_db
        σ of the per-ping log-normal fluctuation of every ghost path (dB); 5 dB because a bounce
        off a rippled surface at 750 kHz (λ = 2 mm) fades like a Rayleigh channel (5.6 dB).
    speckle
        Whether diffuse echoes get Rayleigh speckle (False: expected powers, for debugging).
    clutter_blobs_per_turn
        Mean number of suspended blobs per 400 grad of sweep (Poisson).
    clutter_level_db, clutter_level_std_db
        Mean and σ of a blob's strength (dB re full scale at 1 m on the beam axis, 1/r⁴ spreading).
    clutter_size_m
        Range extent (uniform between the two values, m) of a blob.
    ring_saturated_m, ring_decay_m, ring_jitter_db
        Near-field ring-down: saturated to ``ring_saturated_m``, then exponential in counts with
        scale ``ring_decay_m``, with per-sample jitter σ (dB).
    n_subrays, n_elevation
        Quadrature points across the horizontal beam and down the wall.
    """

    range_m: float = 5.0
    speed_of_sound_m_s: float = 1500.0
    step_grad: int = 1
    ping_interval_s: float | None = None
    water_depth_m: float = 2.0
    horizontal_beam_deg: float = 2.0
    vertical_beam_deg: float = 25.0
    tilt_deg: float = 0.0
    water_speed_of_sound_m_s: float | None = None
    gain_setting: int = 0
    gain_step_db: float = 6.0
    dynamic_range_db: float = 50.0
    noise_floor_u8: float = 15.0
    wall_level_db: float = 16.0
    incidence_exponent: float = 2.0
    specular_db: float = 10.0
    specular_width_deg: float = 2.0
    absorption_db_per_m: float = 0.1
    floor_backscatter_db: float = -6.0
    surface_backscatter_db: float = -16.0
    surface_mirror_loss_db: float = 3.0
    floor_mirror_loss_db: float = 6.0
    wall_mirror_loss_db: float = 6.0
    edge_surface_loss_db: float = 7.5
    edge_floor_loss_db: float = 9.5
    multipath: bool = True
    multipath_jitter_db: float = 5.0
    speckle: bool = True
    clutter_blobs_per_turn: float = 4.0
    clutter_level_db: float = -12.0
    clutter_level_std_db: float = 6.0
    clutter_size_m: tuple[float, float] = (0.02, 0.08)
    ring_saturated_m: float = 0.07
    ring_decay_m: float = 0.15
    ring_jitter_db: float = 3.5
    n_subrays: int = 9
    n_elevation: int = 48

    def __post_init__(self) -> None:
        if not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"range_m must be a positive finite number, got {self.range_m!r}")
        if not (math.isfinite(self.speed_of_sound_m_s) and self.speed_of_sound_m_s > 0):
            raise ValueError(f"speed_of_sound_m_s must be positive, got {self.speed_of_sound_m_s!r}")
        if not 1 <= self.step_grad <= GRAD_PER_TURN // 2:
            raise ValueError(f"step_grad must be in 1..200, got {self.step_grad!r}")
        if self.ping_interval_s is not None and not (
            math.isfinite(self.ping_interval_s) and self.ping_interval_s > 0
        ):
            raise ValueError(f"ping_interval_s must be positive or None, got {self.ping_interval_s!r}")
        if self.water_speed_of_sound_m_s is not None and not (
            math.isfinite(self.water_speed_of_sound_m_s) and self.water_speed_of_sound_m_s > 0
        ):
            raise ValueError(
                f"water_speed_of_sound_m_s must be positive or None, "
                f"got {self.water_speed_of_sound_m_s!r}"
            )
        if not (math.isfinite(self.tilt_deg) and abs(self.tilt_deg) < 60.0):
            raise ValueError(f"tilt_deg must be within ±60°, got {self.tilt_deg!r}")
        if not (math.isfinite(self.water_depth_m) and self.water_depth_m > 0):
            raise ValueError(f"water_depth_m must be positive, got {self.water_depth_m!r}")
        for name in ("horizontal_beam_deg", "vertical_beam_deg", "dynamic_range_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        if self.gain_setting not in (0, 1, 2):
            raise ValueError(f"gain_setting must be 0, 1 or 2, got {self.gain_setting!r}")
        if self.n_subrays < 1 or self.n_elevation < 2:
            raise ValueError(
                f"need n_subrays ≥ 1 and n_elevation ≥ 2, got {self.n_subrays}, {self.n_elevation}"
            )
        lo, hi = self.clutter_size_m
        if not 0 < lo <= hi or self.clutter_blobs_per_turn < 0:
            raise ValueError(
                f"bad clutter settings: size {self.clutter_size_m!r}, "
                f"rate {self.clutter_blobs_per_turn!r}"
            )
        if self.ring_saturated_m < 0 or self.ring_decay_m <= 0:
            raise ValueError(
                f"bad ring-down: saturated {self.ring_saturated_m!r} m, decay {self.ring_decay_m!r} m"
            )

    @property
    def interval_s(self) -> float:
        """Time between two pings (s)."""
        if self.ping_interval_s is not None:
            return self.ping_interval_s
        return 23.8e-3 + 1.40e-3 * self.range_m + 6.0e-3 * (self.step_grad - 1)


@dataclass(frozen=True)
class _Clutter:
    """Blobs fixed in the map frame for one sweep: ``xyz_m (B, 3)``, ``size_m``, ``power``."""

    xyz_m: NDArray[np.float64]
    size_m: NDArray[np.float64]
    power: NDArray[np.float64]


class SonarSimulator:
    """Render Ping360 pings in a pool (see the module docstring for the model).

    Parameters
    ----------
    pool
        The pool polygon and obstacle segments (map frame).
    config
        Device settings and model constants.
    mount
        Where the head sits on the vehicle; its ``z`` adds to the vehicle depth.
    rng
        The only source of randomness.
    """

    def __init__(
        self,
        pool: PoolMap,
        config: SonarSimConfig = SonarSimConfig(),  # noqa: B008 (frozen, so sharing is safe)
        mount: SonarMount = SonarMount(),  # noqa: B008
        *,
        rng: np.random.Generator,
    ) -> None:
        self.pool = pool
        self.config = config
        self.mount = mount
        self.rng = rng
        c = config
        self.settings = range_settings(c.range_m, c.speed_of_sound_m_s)
        self.n_samples = self.settings.number_of_samples
        self.sample_m = range_resolution_m(self.settings.sample_period_ticks, c.speed_of_sound_m_s)
        self.fine_m = self.sample_m / FINE
        pulse_m = c.speed_of_sound_m_s * self.settings.transmit_duration_us * 1e-6 / 2.0
        self.pulse_cells = max(1, round(pulse_m / self.fine_m))
        self.ranges_m = sample_ranges_m(
            self.n_samples, self.settings.sample_period_ticks, c.speed_of_sound_m_s
        )
        self.counts_per_db = 255.0 / c.dynamic_range_db
        self.sigma_h_rad = math.radians(c.horizontal_beam_deg) * FWHM_TO_SIGMA
        self.sigma_v_rad = math.radians(c.vertical_beam_deg) * FWHM_TO_SIGMA
        self.tilt_rad = math.radians(c.tilt_deg)
        c_true = c.water_speed_of_sound_m_s or c.speed_of_sound_m_s
        # Displayed range per true metre: the device converts time with the assumed speed.
        self.range_scale = c.speed_of_sound_m_s / c_true
        self.sigma_s_rad = math.radians(c.specular_width_deg)
        if c.n_subrays == 1:
            self.sub_offsets_rad = np.zeros(1)
        else:
            self.sub_offsets_rad = np.linspace(-2.5, 2.5, c.n_subrays) * self.sigma_h_rad
        w = np.exp(-0.5 * (self.sub_offsets_rad / self.sigma_h_rad) ** 2)
        self.sub_weights = w / w.sum()
        # Ring-down in counts is the same for every ping; only its jitter is random.
        r = self.ranges_m
        # The exponential continues above full scale inside the saturated zone, so that the jitter
        # cannot pull the first centimetres below 255 (the real profile is 255 ± 0.3 there).
        self.ring_u8 = 255.0 * np.exp(-(r - c.ring_saturated_m) / c.ring_decay_m)
        self.ring_n = int(np.count_nonzero(self.ring_u8 >= 0.5))

    # ------------------------------------------------------------------ public API

    def ping(self, pose: VehiclePose, angle_grad: int, t_ns: int) -> Ping:
        """One ping at head angle ``angle_grad`` from ``pose`` at time ``t_ns``."""
        angles = np.array([angle_grad], dtype=np.int64)
        clutter = self._make_clutter([pose], angles)
        u8 = self._render([pose], angles, clutter)
        return self._make_ping(int(t_ns), int(angle_grad), u8[0])

    def sweep(
        self, trajectory: Trajectory, t0_ns: int, angles_grad: Sequence[int]
    ) -> list[Ping]:
        """Pings at ``t0 + k · interval`` for the given head angles, each at its own time's pose."""
        angles = np.asarray(angles_grad, dtype=np.int64).reshape(-1)
        if angles.size == 0:
            return []
        if np.any((angles < 0) | (angles >= GRAD_PER_TURN)):
            raise ValueError(f"head angles must be in 0..399 grad, got {angles.min()}..{angles.max()}")
        interval_ns = self.config.interval_s * 1e9
        times = [int(t0_ns) + round(k * interval_ns) for k in range(angles.size)]
        poses = [trajectory(t) for t in times]
        clutter = self._make_clutter(poses, angles)
        u8 = self._render(poses, angles, clutter)
        return [self._make_ping(t, int(a), u8[k]) for k, (t, a) in enumerate(zip(times, angles, strict=True))]

    def turn(
        self,
        trajectory: Trajectory,
        t0_ns: int = 0,
        start_angle_grad: int = 0,
        clockwise: bool = True,
    ) -> Scan:
        """A full turn: ``400 // step_grad`` pings from ``start_angle_grad``, kind ``"turn"``."""
        _check_angle(start_angle_grad)
        step = self.config.step_grad if clockwise else -self.config.step_grad
        n = GRAD_PER_TURN // self.config.step_grad
        angles = [(start_angle_grad + k * step) % GRAD_PER_TURN for k in range(n)]
        return Scan.from_pings(self.sweep(trajectory, t0_ns, angles), kind="turn")

    def sector(
        self,
        trajectory: Trajectory,
        t0_ns: int,
        start_angle_grad: int,
        stop_angle_grad: int,
        *,
        clockwise: bool = True,
    ) -> Scan:
        """One sweep from ``start`` to ``stop`` (inclusive when on the step grid), kind ``"sector"``.

        The head moves towards growing angles (``clockwise``, wrapping 399 → 0) or falling ones.
        """
        _check_angle(start_angle_grad)
        _check_angle(stop_angle_grad)
        sign = 1 if clockwise else -1
        span = (sign * (stop_angle_grad - start_angle_grad)) % GRAD_PER_TURN
        n = span // self.config.step_grad + 1
        angles = [
            (start_angle_grad + sign * k * self.config.step_grad) % GRAD_PER_TURN for k in range(n)
        ]
        return Scan.from_pings(self.sweep(trajectory, t0_ns, angles), kind="sector")

    # ------------------------------------------------------------------ model

    def _make_ping(self, t_ns: int, angle_grad: int, u8: NDArray[np.uint8]) -> Ping:
        return Ping(
            t_ns=t_ns,
            angle_grad=angle_grad,
            sample_period_ticks=self.settings.sample_period_ticks,
            intensities=u8,
            transmit_duration_us=self.settings.transmit_duration_us,
            transmit_frequency_khz=750,
            gain_setting=self.config.gain_setting,
            mode=1,
        )

    def _head(self, poses: Sequence[VehiclePose]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Head positions (n, 2) in the map frame and head depths (n,); validates the poses."""
        xy = np.empty((len(poses), 2))
        z = np.empty(len(poses))
        mxy = self.mount.xy_m
        for i, p in enumerate(poses):
            vals = (p.x_m, p.y_m, p.yaw_rad, p.depth_m)
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"pose must be finite, got {p!r}")
            xy[i] = np.array([p.x_m, p.y_m]) + rotation(p.yaw_rad) @ mxy
            z[i] = p.depth_m + self.mount.mount_xyz_m[2]
        inside = self.pool.contains(xy)
        if not np.all(inside):
            k = int(np.argmin(inside))
            raise ValueError(
                f"sonar head at ({xy[k, 0]:.3f}, {xy[k, 1]:.3f}) m is outside the pool "
                f"(pose {poses[k]!r})"
            )
        bad = (z <= 0) | (z >= self.config.water_depth_m)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(
                f"sonar head depth {z[k]:.3f} m is outside the water column "
                f"(0, {self.config.water_depth_m}) m (pose {poses[k]!r})"
            )
        return xy, z

    def _make_clutter(self, poses: Sequence[VehiclePose], angles: NDArray[np.int64]) -> _Clutter:
        """Blobs for one sweep: Poisson count ∝ swept angle, uniform in area within range."""
        c = self.config
        rng = self.rng
        xy, _ = self._head(poses[:1])
        span_grad = max(len(angles) * c.step_grad, 3)
        n = int(rng.poisson(c.clutter_blobs_per_turn * min(span_grad, 400) / 400.0))
        bear = poses[0].yaw_rad + self.mount.bearing_rad(angles)
        idx = rng.integers(0, len(angles), size=n)
        b = bear[idx] + rng.uniform(-0.5, 0.5, size=n) * math.radians(c.step_grad * 0.9)
        rmin = 0.3 / c.range_m
        r = c.range_m * np.sqrt(rng.uniform(rmin**2, 1.0, size=n))
        pts = xy[0] + np.stack([r * np.cos(b), r * np.sin(b)], axis=-1)
        z = rng.uniform(0.05, 0.95, size=n) * c.water_depth_m
        size = rng.uniform(c.clutter_size_m[0], c.clutter_size_m[1], size=n)
        level = rng.normal(c.clutter_level_db, c.clutter_level_std_db, size=n)
        keep = self.pool.contains(pts) if n else np.zeros(0, dtype=bool)
        return _Clutter(
            np.column_stack([pts, z])[keep], size[keep], 10.0 ** (level[keep] / 10.0)
        )

    def _wv(self, beta_rad: NDArray[np.float64]) -> NDArray[np.float64]:
        """Two-way vertical beam weight at elevation ``β`` (rad, positive down)."""
        return np.exp(-0.5 * ((beta_rad - self.tilt_rad) / self.sigma_v_rad) ** 2)

    def _cell(self, r_true_m: NDArray[np.float64]) -> NDArray[np.intp]:
        """Fine-grid cell of an echo from true one-way range ``r`` (displayed at ``r · scale``)."""
        return np.floor(r_true_m * (self.range_scale / self.fine_m)).astype(np.intp)

    def _g(self, cos_theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Diffuse and specular backscatter per unit solid angle at incidence ``θ``."""
        c = self.config
        ct = np.clip(cos_theta, 0.0, 1.0)
        theta = np.arccos(ct)
        diffuse = ct**c.incidence_exponent
        specular = 10.0 ** (c.specular_db / 10.0) * np.exp(-0.5 * (theta / self.sigma_s_rad) ** 2)
        return diffuse, specular

    def _wall_deposits(
        self,
        ping_idx: NDArray[np.intp],
        d_m: NDArray[np.float64],
        cos_h: NDArray[np.float64],
        head_z_m: NDArray[np.float64],
        gain: NDArray[np.float64],
    ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
        """Elevation quadrature of vertical walls, one row per (ping, sub-ray, path).

        Returns flat fine-grid indices ``ping · n_fine + cell`` with diffuse and specular powers.
        """
        c = self.config
        n_el = c.n_elevation
        # Elevations (positive down) of the wall inside ±3 σ_v of the beam axis.
        bmax = 3.0 * self.sigma_v_rad
        lo = np.maximum(np.arctan2(0.0 - head_z_m, d_m), self.tilt_rad - bmax)
        hi = np.minimum(np.arctan2(c.water_depth_m - head_z_m, d_m), self.tilt_rad + bmax)
        ok = (hi > lo) & np.isfinite(d_m) & (gain > 0)
        lo, hi, d, ch, g0, pi = lo[ok], hi[ok], d_m[ok], cos_h[ok], gain[ok], ping_idx[ok]
        db = (hi - lo) / n_el
        beta = lo[:, None] + (np.arange(n_el) + 0.5)[None, :] * db[:, None]  # (rows, n_el)
        cb = np.cos(beta)
        r = d[:, None] / cb
        wv = self._wv(beta)
        diff, spec = self._g(ch[:, None] * cb)
        loss = 10.0 ** (-2.0 * c.absorption_db_per_m * r / 10.0) / r**2
        base = (10.0 ** (c.wall_level_db / 10.0)) * (g0 * db)[:, None] * wv * loss
        n_fine = self.n_samples * FINE
        cell = self._cell(r)
        inr = cell < n_fine
        flat = (pi[:, None] * n_fine + cell)[inr]
        return flat, (base * diff)[inr], (base * spec)[inr]

    def _render(
        self, poses: Sequence[VehiclePose], angles: NDArray[np.int64], clutter: _Clutter
    ) -> NDArray[np.uint8]:
        c = self.config
        rng = self.rng
        n = len(poses)
        n_sub = self.sub_offsets_rad.size
        n_fine = self.n_samples * FINE
        head_xy, head_z = self._head(poses)
        yaw = np.array([p.yaw_rad for p in poses])
        beam = yaw + self.mount.bearing_rad(angles)  # map bearing of every beam (n,)
        sub_bear = beam[:, None] + self.sub_offsets_rad[None, :]  # (n, n_sub)

        # Primary rays: the pool's own ray cast, each from its ping's head position.
        t1, seg1, cos1 = self.pool.raycast(np.repeat(head_xy, n_sub, axis=0), sub_bear.ravel())
        t1, seg1, cos1 = t1.reshape(n, n_sub), seg1.reshape(n, n_sub), cos1.reshape(n, n_sub)
        w = np.broadcast_to(self.sub_weights, (n, n_sub))
        pidx = np.broadcast_to(np.arange(n)[:, None], (n, n_sub))

        rows_p = [pidx.ravel()]
        rows_d = [t1.ravel()]
        rows_c = [cos1.ravel()]
        rows_z = [np.broadcast_to(head_z[:, None], (n, n_sub)).ravel()]
        rows_g = [w.ravel()]
        if c.multipath:
            jit = lambda: 10.0 ** (  # noqa: E731
                rng.normal(0.0, c.multipath_jitter_db, size=(n, 1)) / 10.0
            )
            depth = c.water_depth_m
            for z_img, loss_db in (
                (-head_z, c.surface_mirror_loss_db),
                (2.0 * depth - head_z, c.floor_mirror_loss_db),
            ):
                rows_p.append(pidx.ravel())
                rows_d.append(t1.ravel())
                rows_c.append(cos1.ravel())
                rows_z.append(np.broadcast_to(z_img[:, None], (n, n_sub)).ravel())
                rows_g.append((w * 10.0 ** (-loss_db / 10.0) * jit()).ravel())
            # Wall → wall: mirror the sub-ray at its first hit and cast again.
            dirs = np.stack([np.cos(sub_bear), np.sin(sub_bear)], axis=-1).reshape(-1, 2)
            hit = head_xy.repeat(n_sub, axis=0) + t1.reshape(-1, 1) * dirs
            segs = self.pool.segments_m
            e = segs[seg1.ravel(), 1] - segs[seg1.ravel(), 0]
            nrm = np.stack([-e[:, 1], e[:, 0]], axis=-1) / np.linalg.norm(e, axis=1)[:, None]
            refl = dirs - 2.0 * np.sum(dirs * nrm, axis=1)[:, None] * nrm
            t2, _, cos2 = _raycast_many(segs, hit + 1e-7 * refl, refl)
            rows_p.append(pidx.ravel())
            rows_d.append(t1.ravel() + t2)
            rows_c.append(cos2)
            rows_z.append(np.broadcast_to(head_z[:, None], (n, n_sub)).ravel())
            rows_g.append((w * 10.0 ** (-c.wall_mirror_loss_db / 10.0) * jit()).ravel())

        flat, p_diff, p_spec = self._wall_deposits(
            np.concatenate(rows_p),
            np.concatenate(rows_d),
            np.concatenate(rows_c),
            np.concatenate(rows_z),
            np.concatenate(rows_g),
        )
        if c.multipath:
            e_flat, e_pow = self._edge_deposits(pidx.ravel(), t1.ravel(), cos1.ravel(), head_z, w)
            flat = np.concatenate([flat, e_flat])
            p_diff = np.concatenate([p_diff, np.zeros_like(e_pow)])
            p_spec = np.concatenate([p_spec, e_pow])
        size = n * n_fine
        diffuse = _accumulate(flat, p_diff, size).reshape(n, n_fine)
        specular = _accumulate(flat, p_spec, size).reshape(n, n_fine)
        if clutter.power.size:
            diffuse += self._clutter_power(clutter, head_xy, head_z, beam)
        # Per true metre → per fine cell of displayed range.
        plane = self._plane_power(head_z, t1, w) * (self.fine_m / self.range_scale)
        diffuse += np.repeat(plane, FINE, axis=1)

        # Pulse and sampling: speckle on the diffuse part, then a boxcar of the pulse length.
        if c.speckle:
            amp = np.sqrt(diffuse * 0.5)
            a = amp * rng.standard_normal((n, n_fine)) + 1j * (amp * rng.standard_normal((n, n_fine)))
            power = np.abs(_boxcar(a, self.pulse_cells)) ** 2
        else:
            power = _boxcar(diffuse, self.pulse_cells)
        power = power + _boxcar(specular, self.pulse_cells)
        p = power.reshape(n, self.n_samples, FINE).mean(axis=2)

        # Receiver noise (exponential power) and the ring-down, then the log display.
        p_noise = 10.0 ** ((c.noise_floor_u8 - 255.0) / (10.0 * self.counts_per_db))
        p = p + p_noise * rng.standard_exponential((n, self.n_samples))
        k = self.ring_n
        ring_u8 = self.ring_u8[None, :k] + self.counts_per_db * rng.normal(
            0.0, c.ring_jitter_db, size=(n, k)
        )
        p[:, :k] += 10.0 ** ((ring_u8 - 255.0) / (10.0 * self.counts_per_db))
        gain_db = c.gain_setting * c.gain_step_db
        with np.errstate(divide="ignore"):
            u = 255.0 + self.counts_per_db * (10.0 * np.log10(p) + gain_db)
        return np.clip(np.rint(u), 0, 255).astype(np.uint8)

    def _edge_deposits(
        self,
        ping_idx: NDArray[np.intp],
        d_m: NDArray[np.float64],
        cos_h: NDArray[np.float64],
        head_z: NDArray[np.float64],
        w: NDArray[np.float64],
    ) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Retro-reflections of the wall–surface and wall–floor junctions, one per sub-ray.

        In the vertical plane the junction is a right-angle dihedral: a ray that meets both faces
        returns parallel to itself, so the head sees its own image in the edge at one-way range
        ``√(d² + h²)`` whatever the elevation (``h``: head height below the surface or above the
        floor). Horizontally the wall is still a mirror, so the return needs near-normal incidence
        like the specular lobe. Its power is ``10^(−edge_loss/10)`` × the normal-incidence mirror
        echo (the apex ray's half amplitude and the plane's reflection loss), weighted by the
        vertical beam at the edge's elevation ``atan(h / d)``.
        """
        c = self.config
        n = head_z.size
        n_sub = w.shape[1]
        i_h = np.arccos(np.clip(cos_h, 0.0, 1.0))
        mirror = (
            10.0 ** ((c.wall_level_db + c.specular_db) / 10.0)
            * math.sqrt(2.0 * math.pi)
            * self.sigma_s_rad
            * w.ravel()
            * np.exp(-0.5 * (i_h / self.sigma_s_rad) ** 2)
        )
        n_fine = self.n_samples * FINE
        flats, pows = [], []
        for h, sign, loss_db in (
            (head_z, -1.0, c.edge_surface_loss_db),
            (c.water_depth_m - head_z, 1.0, c.edge_floor_loss_db),
        ):
            hh = np.repeat(h, n_sub)
            r = np.hypot(d_m, hh)
            beta = sign * np.arctan2(hh, d_m)
            jitter = np.repeat(
                10.0 ** (self.rng.normal(0.0, c.multipath_jitter_db, size=n) / 10.0), n_sub
            )
            pw = (
                mirror
                * 10.0 ** (-loss_db / 10.0)
                * jitter
                * self._wv(beta)
                * 10.0 ** (-2.0 * c.absorption_db_per_m * r / 10.0)
                / r**2
            )
            ok = np.isfinite(r)
            cell = self._cell(r[ok])
            inr = cell < n_fine
            flats.append(ping_idx[ok][inr] * n_fine + cell[inr])
            pows.append(pw[ok][inr])
        return np.concatenate(flats), np.concatenate(pows)

    def _plane_power(
        self, head_z: NDArray[np.float64], t1: NDArray[np.float64], w: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Floor and surface backscatter power per metre of range, ``(n, n_samples)``."""
        c = self.config
        r_true = self.ranges_m / self.range_scale
        r = r_true[None, :]
        out = np.zeros((head_z.size, self.n_samples))
        for h, sign, mu_db in (
            (c.water_depth_m - head_z, 1.0, c.floor_backscatter_db),
            (head_z, -1.0, c.surface_backscatter_db),
        ):
            hh = h[:, None]
            valid = r > hh
            sb = np.where(valid, np.minimum(hh / r, 1.0), 0.0)  # sin β
            beta = np.arcsin(sb)
            cb = np.sqrt(1.0 - sb**2)
            # Fraction of the horizontal beam whose first wall lies beyond the patch: sub-ray j
            # sees the plane while √(r² − h²) < d_j, i.e. r < √(d_j² + h²). A step of −w_j at that
            # sample, summed along range, gives it in O(n · N) rather than O(n · n_sub · N).
            stop = np.searchsorted(r_true, np.hypot(t1, hh))  # (n, n_sub)
            steps = np.zeros((head_z.size, self.n_samples + 1))
            np.add.at(steps, (np.arange(head_z.size)[:, None], stop), -w)
            seen = np.maximum(1.0 + np.cumsum(steps[:, :-1], axis=1), 0.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                dens = (
                    10.0 ** ((c.wall_level_db + mu_db) / 10.0)
                    * self._wv(sign * beta)
                    * sb
                    * np.where(cb > 0, sb / cb, 0.0)
                    / r**3
                    * 10.0 ** (-2.0 * c.absorption_db_per_m * r / 10.0)
                )
            out += np.where(valid, dens * seen, 0.0)
        return out

    def _clutter_power(
        self,
        clutter: _Clutter,
        head_xy: NDArray[np.float64],
        head_z: NDArray[np.float64],
        beam: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """Fine-grid power of the blobs, ``(n, n_fine)``: beam-weighted, Gaussian in range."""
        n = head_xy.shape[0]
        n_fine = self.n_samples * FINE
        dxy = clutter.xyz_m[None, :, :2] - head_xy[:, None, :]  # (n, B, 2)
        dz = clutter.xyz_m[None, :, 2] - head_z[:, None]
        rh = np.hypot(dxy[..., 0], dxy[..., 1])
        r = np.hypot(rh, dz)
        phi = np.angle(np.exp(1j * (np.arctan2(dxy[..., 1], dxy[..., 0]) - beam[:, None])))
        beta = np.arctan2(dz, rh)
        wgt = np.exp(-0.5 * (phi / self.sigma_h_rad) ** 2) * self._wv(beta)
        tot = clutter.power[None, :] * wgt / np.maximum(r, 0.05) ** 4  # (n, B)
        k = np.linspace(-2.0, 2.0, 9)
        kw = np.exp(-0.5 * k**2)
        kw /= kw.sum()
        rr = r[..., None] + k * (clutter.size_m[None, :, None] / 4.0)  # (n, B, 9)
        cell = self._cell(rr)
        pw = np.broadcast_to(tot[..., None] * kw, cell.shape)
        ok = (cell >= 0) & (cell < n_fine) & (pw > 1e-12)
        flat = (np.arange(n)[:, None, None] * n_fine + cell)[ok]
        return _accumulate(flat, pw[ok], n * n_fine).reshape(n, n_fine)


def _accumulate(
    index: NDArray[np.intp], weights: NDArray[np.float64], size: int
) -> NDArray[np.float64]:
    """Sum ``weights`` into ``size`` cells by ``index`` (``np.bincount``, typed as float)."""
    return np.asarray(np.bincount(index, weights=weights, minlength=size), dtype=np.float64)


def _boxcar(x: NDArray[np.generic], length: int) -> NDArray[np.generic]:
    """Causal running sum over ``length`` cells along the last axis: ``y[j] = Σ x[j−length+1..j]``."""
    cs = np.cumsum(x, axis=-1)
    out = cs.copy()
    out[..., length:] = cs[..., length:] - cs[..., :-length]
    return out


def _raycast_many(
    segments_m: NDArray[np.float64], origins_m: NDArray[np.float64], dirs: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """:meth:`PoolMap.raycast` for rays with their own origins: ``(range_m, segment, |cos|)``."""
    s0 = segments_m[:, 0]
    e = segments_m[:, 1] - s0  # (K, 2)
    w = s0[None, :, :] - origins_m[:, None, :]  # (R, K, 2)
    d = dirs[:, None, :]
    den = d[..., 0] * e[None, :, 1] - d[..., 1] * e[None, :, 0]  # (R, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf)
    seg = np.argmin(t, axis=1)
    rows = np.arange(origins_m.shape[0])
    rng = t[rows, seg]
    el = np.linalg.norm(e, axis=1)
    cos_inc = np.abs(den[rows, seg]) / el[seg]
    hit = np.isfinite(rng)
    return rng, np.where(hit, seg, -1).astype(np.int64), np.where(hit, cos_inc, 0.0)


def _check_angle(angle_grad: int) -> None:
    if not 0 <= angle_grad < GRAD_PER_TURN:
        raise ValueError(f"head angle must be in 0..399 grad, got {angle_grad!r}")
