"""Synthetic autopilot streams (attitude, IMU, depth) from a kinematic ground truth.

The truth is a function ``t_ns → Kinematics`` (map frame, analytic derivatives). Each stream is
sampled at its own rate with a random phase and a small jitter of the sampling instants; the truth
is evaluated at each sample's exact ``t_ns`` (the timestamps are irregular but exact). All
randomness comes from the injected ``numpy.random.Generator``. Pure: never imports sonar or
navfilter.

Sensor models
-------------
With map yaw ψ, roll φ, pitch θ and ``R = R_z(ψ) R_y(θ) R_x(φ)`` (ZYX, body FRD → map):

* **ATTITUDE** (compass-referenced EKF output)::

      yaw   = wrap(ψ + map_heading_rad + compass_offset_rad + n_ψ),    n_ψ ~ N(0, σ_ψ²)
      roll  = φ + n,  pitch = θ + n,                                    n ~ N(0, σ_tilt²)
      (rollspeed, pitchspeed, yawspeed) = ω_b + b_g + n_g

* **IMU** (SCALED_IMU2)::

      accel = Rᵀ (a − g) + b_a + n_a,     g = (0, 0, g₀) in NED (z down),  n_a ~ N(0, σ_a² I)
      gyro  = ω_b + b_g + n_g,                                             n_g ~ N(0, σ_g² I)

  so a level vehicle at rest reads ``(0, 0, −g₀) + b_a``. The body rates of a vehicle at constant
  roll and pitch turning at ψ̇ are ``ω_b = ψ̇ (−sin θ, sin φ cos θ, cos φ cos θ)`` (roll and pitch
  rates are taken as zero: :class:`Kinematics` does not carry them).

* **Depth** (SCALED_PRESSURE2 via the decoder's pressure law): ``depth = z + n_z``.

Defaults (:class:`ImuSimConfig`)
--------------------------------
Chosen for the MEMS IMUs of a Navigator / Pixhawk (ICM-20602/-20689 class: accelerometer noise
density ≈ 100–300 µg/√Hz, gyro ≈ 0.005–0.01 °/s/√Hz, turn-on bias ≈ ±20–60 mg and ±0.1–1 °/s
before calibration) with the thruster vibration of a small ROV added:

============================  ======================  ==========================================
quantity                      default                 why
============================  ======================  ==========================================
accel white noise per sample  0.03 m/s² (3 mg)        ≈ 250 µg/√Hz over a 20 Hz band + vibration
accel bias                    (0.03, −0.02, 0.04)     after the autopilot's level calibration
gyro white noise per sample   0.15 °/s                density × √bandwidth, plus vibration
gyro bias                     (0.1, −0.1, 0.2) °/s    left over by the autopilot's gyro cal
attitude yaw noise            0.3 °                   EKF compass yaw jitter sample to sample
attitude roll/pitch noise     0.1 °
compass offset                3 °                     magnetic disturbance/declination residual
depth noise                   0.01 m                  Bar30 (0.2 mbar resolution) plus waves
rates                         25 / 50 / 10 Hz         ATTITUDE / SCALED_IMU2 / SCALED_PRESSURE2
timestamp jitter              σ 1 ms (clipped ±3σ)    scheduling of the autopilot's streams
============================  ======================  ==========================================

:meth:`ImuSimConfig.with_random_biases` draws fresh biases (for Monte Carlo runs);
:meth:`ImuSimConfig.ideal` removes every noise, bias and jitter (for checking the kinematics).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from imu.decode import (
    IMU_TYPES,
    PRESSURE_TYPES,
    STANDARD_GRAVITY_MPS2,
    AttitudeSample,
    DecoderConfig,
    DepthSample,
    ImuSample,
    Sample,
    wrap_angle_rad,
)
from imu.errors import ImuConfigError


@dataclass(frozen=True)
class Kinematics:
    """Ground truth of the vehicle at one instant (map frame: x, y horizontal, z down).

    Attributes
    ----------
    x_m, y_m, z_m
        Position (m); ``z_m`` is the depth (positive down).
    yaw_rad
        Map yaw ψ (rad, clockwise from map +x seen from above).
    vx_mps, vy_mps
        Horizontal velocity in the map frame (m/s).
    ax_mps2, ay_mps2
        Horizontal acceleration in the map frame (m/s²): the time derivative of the velocity.
    yaw_rate_rad_s
        ψ̇ (rad/s).
    roll_rad, pitch_rad
        Roll φ and pitch θ (rad), taken as constant in time.
    vz_mps, az_mps2
        Vertical velocity and acceleration (m/s, m/s², positive down).
    """

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    ax_mps2: float
    ay_mps2: float
    yaw_rate_rad_s: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    vz_mps: float = 0.0
    az_mps2: float = 0.0


KinematicTruth = Callable[[int], Kinematics]
"""A function ``t_ns → Kinematics``."""

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuSimConfig:
    """Rates, noise, biases and frame offsets of the simulated autopilot (see the module table).

    Attributes
    ----------
    attitude_rate_hz, imu_rate_hz, depth_rate_hz
        Stream rates (Hz); 0 disables a stream.
    map_heading_rad
        Compass heading of the map's +x axis (rad).
    compass_offset_rad
        Error of the autopilot's heading: ``yaw_compass = ψ + map_heading + compass_offset``.
    attitude_yaw_noise_rad, attitude_tilt_noise_rad
        σ of the white noise on ATTITUDE yaw and on roll/pitch (rad).
    accel_noise_mps2, accel_bias_mps2
        σ of the white accelerometer noise per axis per sample (m/s²) and the constant bias (FRD).
    gyro_noise_rad_s, gyro_bias_rad_s
        σ of the white gyro noise per axis per sample (rad/s) and the constant bias (FRD); both
        also reach ATTITUDE's body rates.
    depth_noise_m
        σ of the white depth noise (m).
    jitter_s
        σ of the offset of each sampling instant from its nominal slot (s), clipped at ±3σ and at
        a quarter of the stream's period so that a stream's times always increase.
    gravity_mps2
        g used for the specific force (m/s²).
    """

    attitude_rate_hz: float = 25.0
    imu_rate_hz: float = 50.0
    depth_rate_hz: float = 10.0
    map_heading_rad: float = 0.0
    compass_offset_rad: float = 3.0 * _DEG
    attitude_yaw_noise_rad: float = 0.3 * _DEG
    attitude_tilt_noise_rad: float = 0.1 * _DEG
    accel_noise_mps2: float = 0.03
    accel_bias_mps2: tuple[float, float, float] = (0.03, -0.02, 0.04)
    gyro_noise_rad_s: float = 0.15 * _DEG
    gyro_bias_rad_s: tuple[float, float, float] = (0.1 * _DEG, -0.1 * _DEG, 0.2 * _DEG)
    depth_noise_m: float = 0.01
    jitter_s: float = 1e-3
    gravity_mps2: float = STANDARD_GRAVITY_MPS2

    def __post_init__(self) -> None:
        for name in ("attitude_rate_hz", "imu_rate_hz", "depth_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1000.0):
                raise ImuConfigError(f"{name} must be in [0, 1000] Hz, got {v!r}")
        for name in (
            "attitude_yaw_noise_rad", "attitude_tilt_noise_rad", "accel_noise_mps2",
            "gyro_noise_rad_s", "depth_noise_m", "jitter_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ImuConfigError(f"{name} must be a finite number ≥ 0, got {v!r}")
        for name in ("map_heading_rad", "compass_offset_rad", "gravity_mps2"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ImuConfigError(f"{name} must be finite, got {v!r}")
        for name in ("accel_bias_mps2", "gyro_bias_rad_s"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ImuConfigError(f"{name} must be 3 finite numbers, got {v!r}")

    def with_random_biases(
        self,
        rng: np.random.Generator,
        accel_bias_sigma_mps2: float = 0.03,
        gyro_bias_sigma_rad_s: float = 0.2 * _DEG,
    ) -> ImuSimConfig:
        """A copy with biases drawn per axis from ``N(0, σ²)`` (the truth for one Monte Carlo run)."""
        ba = rng.normal(0.0, accel_bias_sigma_mps2, 3)
        bg = rng.normal(0.0, gyro_bias_sigma_rad_s, 3)
        return replace(
            self,
            accel_bias_mps2=(float(ba[0]), float(ba[1]), float(ba[2])),
            gyro_bias_rad_s=(float(bg[0]), float(bg[1]), float(bg[2])),
        )

    def ideal(self) -> ImuSimConfig:
        """A copy without noise, biases or jitter (frame offsets and rates kept)."""
        return replace(
            self,
            attitude_yaw_noise_rad=0.0,
            attitude_tilt_noise_rad=0.0,
            accel_noise_mps2=0.0,
            accel_bias_mps2=(0.0, 0.0, 0.0),
            gyro_noise_rad_s=0.0,
            gyro_bias_rad_s=(0.0, 0.0, 0.0),
            depth_noise_m=0.0,
            jitter_s=0.0,
        )


def body_rotation(yaw_rad: float, pitch_rad: float, roll_rad: float) -> NDArray[np.float64]:
    """``R = R_z(ψ) R_y(θ) R_x(φ)``: body FRD → map (NED-aligned), 3×3."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def body_rates_rad_s(k: Kinematics) -> NDArray[np.float64]:
    """Body rates ``ψ̇ (−sin θ, sin φ cos θ, cos φ cos θ)`` (rad/s, FRD) at constant roll/pitch."""
    sp, cp = math.sin(k.pitch_rad), math.cos(k.pitch_rad)
    sr, cr = math.sin(k.roll_rad), math.cos(k.roll_rad)
    w = k.yaw_rate_rad_s
    return np.array([-w * sp, w * sr * cp, w * cr * cp])


def specific_force_mps2(k: Kinematics, gravity_mps2: float = STANDARD_GRAVITY_MPS2) -> NDArray[np.float64]:
    """``f = Rᵀ (a − g)`` (m/s², body FRD) with ``g = (0, 0, g₀)`` in the z-down map frame."""
    a = np.array([k.ax_mps2, k.ay_mps2, k.az_mps2 - gravity_mps2])
    return body_rotation(k.yaw_rad, k.pitch_rad, k.roll_rad).T @ a


def _sample_times(
    t0_ns: int, t1_ns: int, rate_hz: float, jitter_s: float, rng: np.random.Generator
) -> NDArray[np.int64]:
    """Times in ``[t0, t1)``: slots ``t0 + φ + k/rate`` (φ uniform in one period) plus jitter."""
    if rate_hz <= 0.0 or t1_ns <= t0_ns:
        return np.zeros(0, dtype=np.int64)
    period_ns = 1e9 / rate_hz
    phase_ns = rng.uniform(0.0, period_ns)
    n = max(0, math.ceil((t1_ns - t0_ns - phase_ns) / period_ns))
    slots = t0_ns + phase_ns + period_ns * np.arange(n)
    lim = min(3.0 * jitter_s * 1e9, 0.25 * period_ns)
    jit = np.clip(rng.normal(0.0, jitter_s * 1e9, n), -lim, lim) if jitter_s > 0 else np.zeros(n)
    t = np.round(slots + jit).astype(np.int64)
    return t[(t >= t0_ns) & (t < t1_ns)]


def simulate_imu(
    kin: KinematicTruth,
    t0_ns: int,
    t1_ns: int,
    config: ImuSimConfig,
    rng: np.random.Generator,
) -> list[Sample]:
    """Attitude, IMU and depth samples in ``[t0_ns, t1_ns)`` sorted by ``t_ns`` (see the module).

    Samples at equal times keep the order attitude, IMU, depth. Deterministic for a given ``rng``
    state. The returned samples carry ``source`` ``"ATTITUDE"``, ``"SCALED_IMU2"`` and
    ``"SCALED_PRESSURE2"``, the messages :func:`to_mavlink_dict` writes.
    """
    c = config
    t_att = _sample_times(t0_ns, t1_ns, c.attitude_rate_hz, c.jitter_s, rng)
    t_imu = _sample_times(t0_ns, t1_ns, c.imu_rate_hz, c.jitter_s, rng)
    t_dep = _sample_times(t0_ns, t1_ns, c.depth_rate_hz, c.jitter_s, rng)
    ba = np.asarray(c.accel_bias_mps2, dtype=np.float64)
    bg = np.asarray(c.gyro_bias_rad_s, dtype=np.float64)
    yaw_off = c.map_heading_rad + c.compass_offset_rad

    out: list[tuple[int, int, Sample]] = []
    n_att = rng.normal(0.0, 1.0, (t_att.size, 6))
    for i, t in enumerate(t_att):
        k = kin(int(t))
        w = body_rates_rad_s(k) + bg + c.gyro_noise_rad_s * n_att[i, 3:]
        s_att = AttitudeSample(
            int(t),
            k.roll_rad + c.attitude_tilt_noise_rad * n_att[i, 0],
            k.pitch_rad + c.attitude_tilt_noise_rad * n_att[i, 1],
            wrap_angle_rad(k.yaw_rad + yaw_off + c.attitude_yaw_noise_rad * n_att[i, 2]),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            source="ATTITUDE",
        )
        out.append((int(t), 0, s_att))
    n_imu = rng.normal(0.0, 1.0, (t_imu.size, 6))
    for i, t in enumerate(t_imu):
        k = kin(int(t))
        f = specific_force_mps2(k, c.gravity_mps2) + ba + c.accel_noise_mps2 * n_imu[i, :3]
        w = body_rates_rad_s(k) + bg + c.gyro_noise_rad_s * n_imu[i, 3:]
        out.append((int(t), 1, ImuSample(int(t), _xyz(f), _xyz(w), source="SCALED_IMU2")))
    n_dep = rng.normal(0.0, 1.0, t_dep.size)
    for i, t in enumerate(t_dep):
        k = kin(int(t))
        out.append((int(t), 2, DepthSample(int(t), k.z_m + c.depth_noise_m * float(n_dep[i]),
                                           source="SCALED_PRESSURE2")))
    out.sort(key=lambda e: (e[0], e[1]))
    return [s for _, _, s in out]


def _int16(v: float) -> int:
    return int(np.clip(round(v), -32768, 32767))


def to_mavlink_dict(sample: Sample, decoder_config: DecoderConfig | None = None) -> dict[str, Any]:
    """The autopilot's message for ``sample``, shaped like pymavlink's ``msg.to_dict()``.

    AttitudeSample → ATTITUDE (AHRS2 if its ``source`` says so); ImuSample → SCALED_IMU2 (or its
    SCALED_IMU / SCALED_IMU3 / RAW_IMU source) with accelerations rounded to int16 mG and rates to
    int16 mrad/s, as the wire carries them; DepthSample → SCALED_PRESSURE2 (or its pressure source)
    with ``press_abs`` from ``decoder_config``'s surface pressure and density, or VFR_HUD.
    ``time_boot_ms = t_ns // 10⁶`` (``time_usec`` for RAW_IMU). So
    ``MavlinkDecoder(decoder_config).decode(to_mavlink_dict(s), s.t_ns)`` gives ``s`` back up to the
    integer quantisation (0.5 mG, 0.5 mrad/s).
    """
    dc = decoder_config if decoder_config is not None else DecoderConfig()
    t_ms = int(sample.t_ns // 1_000_000)
    if isinstance(sample, AttitudeSample):
        if sample.source == "AHRS2":
            return {"mavpackettype": "AHRS2", "roll": sample.roll_rad, "pitch": sample.pitch_rad,
                    "yaw": sample.yaw_rad, "altitude": 0.0, "lat": 0, "lng": 0}
        return {
            "mavpackettype": "ATTITUDE", "time_boot_ms": t_ms,
            "roll": sample.roll_rad, "pitch": sample.pitch_rad, "yaw": sample.yaw_rad,
            "rollspeed": sample.rollspeed_rad_s, "pitchspeed": sample.pitchspeed_rad_s,
            "yawspeed": sample.yawspeed_rad_s,
        }
    if isinstance(sample, ImuSample):
        mtype = sample.source if sample.source in IMU_TYPES else "SCALED_IMU2"
        acc_mg = sample.accel_mps2 / STANDARD_GRAVITY_MPS2 * 1e3
        gyro_mrad = sample.gyro_rad_s * 1e3
        d: dict[str, Any] = {"mavpackettype": mtype}
        if mtype == "RAW_IMU":
            d["time_usec"] = int(sample.t_ns // 1000)
        else:
            d["time_boot_ms"] = t_ms
        d.update({
            "xacc": _int16(acc_mg[0]), "yacc": _int16(acc_mg[1]), "zacc": _int16(acc_mg[2]),
            "xgyro": _int16(gyro_mrad[0]), "ygyro": _int16(gyro_mrad[1]), "zgyro": _int16(gyro_mrad[2]),
            "xmag": 0, "ymag": 0, "zmag": 0,
        })
        if mtype == "RAW_IMU":
            d["id"] = 0
        d["temperature"] = 0
        return d
    if sample.source == "VFR_HUD":
        return {"mavpackettype": "VFR_HUD", "airspeed": 0.0, "groundspeed": 0.0, "heading": 0,
                "throttle": 0, "alt": -sample.depth_m, "climb": 0.0}
    mtype = sample.source if sample.source in PRESSURE_TYPES else "SCALED_PRESSURE2"
    return {
        "mavpackettype": mtype, "time_boot_ms": t_ms,
        "press_abs": dc.pressure_from_depth_hpa(sample.depth_m), "press_diff": 0.0,
        "temperature": 2000, "temperature_press_diff": 0,
    }


# Per-sample models (for a live emulator that samples the truth at its own clock). They are the
# equations simulate_imu applies, with the standard-normal draws passed in, so that a caller can
# draw them one sample at a time; simulate_imu itself is left unchanged.


def attitude_sample_at(
    k: Kinematics, t_ns: int, config: ImuSimConfig, noise: NDArray[np.float64]
) -> AttitudeSample:
    """ATTITUDE model of the module doc for the truth ``k`` at ``t_ns``.

    ``noise`` is 6 standard normals: tilt (roll, pitch), yaw, then the three gyro axes.
    """
    c = config
    n = np.asarray(noise, dtype=np.float64).reshape(6)
    bg = np.asarray(c.gyro_bias_rad_s, dtype=np.float64)
    yaw_off = c.map_heading_rad + c.compass_offset_rad
    w = body_rates_rad_s(k) + bg + c.gyro_noise_rad_s * n[3:]
    return AttitudeSample(
        int(t_ns),
        k.roll_rad + c.attitude_tilt_noise_rad * n[0],
        k.pitch_rad + c.attitude_tilt_noise_rad * n[1],
        wrap_angle_rad(k.yaw_rad + yaw_off + c.attitude_yaw_noise_rad * n[2]),
        float(w[0]),
        float(w[1]),
        float(w[2]),
        source="ATTITUDE",
    )


def imu_sample_at(k: Kinematics, t_ns: int, config: ImuSimConfig, noise: NDArray[np.float64]) -> ImuSample:
    """SCALED_IMU2 model of the module doc; ``noise`` is 6 standard normals (accel xyz, gyro xyz)."""
    c = config
    n = np.asarray(noise, dtype=np.float64).reshape(6)
    ba = np.asarray(c.accel_bias_mps2, dtype=np.float64)
    bg = np.asarray(c.gyro_bias_rad_s, dtype=np.float64)
    f = specific_force_mps2(k, c.gravity_mps2) + ba + c.accel_noise_mps2 * n[:3]
    w = body_rates_rad_s(k) + bg + c.gyro_noise_rad_s * n[3:]
    return ImuSample(int(t_ns), _xyz(f), _xyz(w), source="SCALED_IMU2")


def _xyz(v: NDArray[np.float64]) -> tuple[float, float, float]:
    x, y, z = v.tolist()
    return x, y, z


def depth_sample_at(k: Kinematics, t_ns: int, config: ImuSimConfig, noise: float) -> DepthSample:
    """Depth model of the module doc (``depth = z + σ_z n``); ``noise`` is one standard normal."""
    return DepthSample(int(t_ns), k.z_m + config.depth_noise_m * float(noise), source="SCALED_PRESSURE2")
