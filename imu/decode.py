"""MAVLink message dicts → attitude, IMU and depth samples in SI units.

Input is what pymavlink's ``msg.to_dict()`` gives, e.g.
``{"mavpackettype": "ATTITUDE", "time_boot_ms": 1234, "roll": 0.01, ...}``, plus the receipt time
``t_ns`` of the caller's monotonic clock (the autopilot's ``time_boot_ms`` is another clock and is
not used as the sample time). This module does no I/O and never imports pymavlink.

Conversions (PROTOCOLS.md §2.1)
-------------------------------
=====================================  =========================================================
ATTITUDE                               roll, pitch, yaw (rad; yaw NED, clockwise from north),
                                       rollspeed, pitchspeed, yawspeed (rad/s, body FRD)
AHRS2                                  roll, pitch, yaw (rad); no rates: they are NaN in the sample
SCALED_IMU2 / SCALED_IMU / RAW_IMU     x/y/zacc (mG) → ``a = v · 1e-3 · g₀`` (m/s², g₀ = 9.80665);
                                       x/y/zgyro (mrad/s) → ``ω = v · 1e-3`` (rad/s); body FRD
SCALED_PRESSURE / 2 / 3                press_abs (hPa) → ``depth = (p − p_surface) · 100 / (ρ g₀)``
VFR_HUD                                alt (m, negative submerged) → ``depth = −alt``
=====================================  =========================================================

The accelerometer reports *specific force* (acceleration minus gravity) in FRD, so a level vehicle
at rest reads ``(0, 0, −g₀)``: z points down and the reaction to gravity points up.

Robustness
----------
:meth:`MavlinkDecoder.decode` never raises on bad data. A message whose type is not handled is
counted in ``unknown_type``; a missing or non-numeric field in ``malformed``; a NaN or infinite
field in ``rejected_nonfinite``; a handled type left out of :attr:`DecoderConfig.accept` in
``not_accepted``. All of them return ``None``.

Which streams to accept
-----------------------
ArduSub sends several copies of the same physical quantity: RAW_IMU and SCALED_IMU are the same
IMU on ArduPilot, SCALED_IMU2 is a second one; SCALED_PRESSURE is usually the autopilot's internal
barometer (air in the enclosure, depth ≈ 0), SCALED_PRESSURE2 the external Bar30 on most Navigator
and Pixhawk set-ups (board dependent, PROTOCOLS.md §2.2), VFR_HUD.alt the EKF's own altitude.
Feeding two copies to a filter double-counts the information, and the internal barometer gives a
wrong depth, so a live set-up should pass ``DecoderConfig(accept=ARDUSUB_ACCEPT)`` (one stream of
each kind) or its own choice. The default accepts every handled type; each sample's ``source``
names the message it came from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from imu.errors import ImuConfigError, ImuDataError

STANDARD_GRAVITY_MPS2 = 9.80665
"""g₀ (m/s²): the MAVLink milli-g unit and the depth conversion both use it."""
DEFAULT_SURFACE_PRESSURE_HPA = 1013.25
"""Standard atmosphere (hPa); calibrate at the surface for a real dive."""
DEFAULT_WATER_DENSITY_KG_M3 = 997.0
"""Fresh water at 25 °C (kg/m³); salt water ≈ 1025 (ArduSub's BARO_SPEC_GRAV 1.0 means 1000)."""

ATTITUDE_TYPES = frozenset({"ATTITUDE", "AHRS2"})
IMU_TYPES = frozenset({"SCALED_IMU2", "SCALED_IMU", "RAW_IMU", "SCALED_IMU3"})
PRESSURE_TYPES = frozenset({"SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"})
DEPTH_TYPES = PRESSURE_TYPES | {"VFR_HUD"}
HANDLED_TYPES = ATTITUDE_TYPES | IMU_TYPES | DEPTH_TYPES
"""Every message type the decoder understands."""
ARDUSUB_ACCEPT = frozenset({"ATTITUDE", "SCALED_IMU2", "SCALED_PRESSURE2"})
"""One stream of each kind on a typical ArduSub vehicle (Bar30 on the second barometer)."""

_ATTITUDE_FIELDS = ("roll", "pitch", "yaw")
_RATE_FIELDS = ("rollspeed", "pitchspeed", "yawspeed")
_ACC_FIELDS = ("xacc", "yacc", "zacc")
_GYRO_FIELDS = ("xgyro", "ygyro", "zgyro")


@dataclass(frozen=True)
class AttitudeSample:
    """Autopilot attitude at ``t_ns``.

    Attributes
    ----------
    t_ns
        Sample time (ns, the receiver's monotonic clock).
    roll_rad, pitch_rad
        ZYX Euler roll and pitch (rad).
    yaw_rad
        ZYX Euler yaw (rad, NED: clockwise from north seen from above), in (−π, π]. Relates to the
        map yaw ψ by ``yaw_rad = ψ + map_heading_rad + compass offset``.
    rollspeed_rad_s, pitchspeed_rad_s, yawspeed_rad_s
        Body angular rates about FRD x, y, z (rad/s). NaN when the message carries none (AHRS2).
    source
        The MAVLink message type it was decoded from.
    """

    t_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float = 0.0
    pitchspeed_rad_s: float = 0.0
    yawspeed_rad_s: float = 0.0
    source: str = "ATTITUDE"

    @property
    def has_rates(self) -> bool:
        """Whether the body rates are present (finite)."""
        return all(
            math.isfinite(v) for v in (self.rollspeed_rad_s, self.pitchspeed_rad_s, self.yawspeed_rad_s)
        )


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One accelerometer and gyroscope reading (body FRD).

    Attributes
    ----------
    t_ns
        Sample time (ns).
    accel_frd_mps2
        Specific force ``f = Rᵀ(a − g)`` (m/s², three floats) in FRD; at rest and level
        ≈ (0, 0, −9.81). Built from any 3-vector (array, list, tuple).
    gyro_frd_rad_s
        Angular rate about FRD x, y, z (rad/s, three floats).
    source
        The MAVLink message type it was decoded from.

    The components are floats, not arrays: the filter reads them as floats at 50 Hz, and a
    replay's decoding process sends them to the pipeline's (``accel_mps2`` and ``gyro_rad_s``
    give read-only arrays).
    """

    t_ns: int
    accel_frd_mps2: tuple[float, float, float]
    gyro_frd_rad_s: tuple[float, float, float]
    source: str = "SCALED_IMU2"

    def __post_init__(self) -> None:
        for name in ("accel_frd_mps2", "gyro_frd_rad_s"):
            v = getattr(self, name)
            # Three float tests written out: a generator here cost the decoding process 2 µs a
            # sample, 50 times a second.
            if not (type(v) is tuple and len(v) == 3 and type(v[0]) is float
                    and type(v[1]) is float and type(v[2]) is float):
                a = np.array(v, dtype=np.float64).reshape(-1)
                if a.shape != (3,):
                    raise ImuDataError(f"ImuSample.{name} must have 3 components, got shape {a.shape}")
                object.__setattr__(self, name, tuple(a.tolist()))

    @property
    def accel_mps2(self) -> NDArray[np.float64]:
        """:attr:`accel_frd_mps2` as a read-only array, shape (3,)."""
        return _frozen(self.accel_frd_mps2)

    @property
    def gyro_rad_s(self) -> NDArray[np.float64]:
        """:attr:`gyro_frd_rad_s` as a read-only array, shape (3,)."""
        return _frozen(self.gyro_frd_rad_s)


def _frozen(v: tuple[float, float, float]) -> NDArray[np.float64]:
    a = np.array(v, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class DepthSample:
    """Depth of the pressure sensor below the surface at ``t_ns`` (m, positive down)."""

    t_ns: int
    depth_m: float
    source: str = "SCALED_PRESSURE2"


Sample = AttitudeSample | ImuSample | DepthSample
"""Anything the decoder (or :mod:`imu.sim`) produces."""


@dataclass(frozen=True)
class DecoderConfig:
    """Settings of :class:`MavlinkDecoder`.

    Attributes
    ----------
    surface_pressure_hpa
        Absolute pressure at the water surface (hPa), subtracted before converting to depth.
    water_density_kg_m3
        ρ of the water (kg/m³).
    accept
        Message types turned into samples; other handled types are counted in ``not_accepted``.
    """

    surface_pressure_hpa: float = DEFAULT_SURFACE_PRESSURE_HPA
    water_density_kg_m3: float = DEFAULT_WATER_DENSITY_KG_M3
    accept: frozenset[str] = HANDLED_TYPES

    def __post_init__(self) -> None:
        if not (math.isfinite(self.surface_pressure_hpa) and 0 < self.surface_pressure_hpa < 2000):
            raise ImuConfigError(
                f"surface_pressure_hpa must be in (0, 2000) hPa, got {self.surface_pressure_hpa!r}"
            )
        if not (math.isfinite(self.water_density_kg_m3) and 900 <= self.water_density_kg_m3 <= 1100):
            raise ImuConfigError(
                f"water_density_kg_m3 must be in [900, 1100], got {self.water_density_kg_m3!r}"
            )
        unknown = set(self.accept) - HANDLED_TYPES
        if unknown:
            raise ImuConfigError(
                f"accept names unhandled message types {sorted(unknown)}; "
                f"handled: {sorted(HANDLED_TYPES)}"
            )

    def depth_from_pressure_m(self, press_abs_hpa: float) -> float:
        """``(p − p_surface) · 100 / (ρ g₀)`` (m, positive down) for an absolute pressure (hPa)."""
        return (press_abs_hpa - self.surface_pressure_hpa) * 100.0 / (
            self.water_density_kg_m3 * STANDARD_GRAVITY_MPS2
        )

    def pressure_from_depth_hpa(self, depth_m: float) -> float:
        """Inverse of :meth:`depth_from_pressure_m` (hPa)."""
        return self.surface_pressure_hpa + depth_m * self.water_density_kg_m3 * STANDARD_GRAVITY_MPS2 / 100.0


class _Reject(Exception):
    """Internal: why a message was dropped (``"malformed"`` or ``"nonfinite"``)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(detail)
        self.kind = kind


def _number(msg: Mapping[str, Any], name: str) -> float:
    """Field ``name`` as a finite float, or :class:`_Reject`."""
    v = msg.get(name)
    if type(v) is float or type(v) is int:  # what pymavlink gives: the common case first
        if math.isfinite(v):
            return float(v)
        raise _Reject("nonfinite", f"field {name!r} is {v!r}")
    try:
        v = msg[name]
    except KeyError:
        raise _Reject("malformed", f"missing field {name!r}") from None
    # bool is an int subclass but never a MAVLink numeric field.
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise _Reject("malformed", f"field {name!r} is not a number: {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise _Reject("nonfinite", f"field {name!r} is {f!r}")
    return f


@dataclass
class DecoderCounters:
    """How many messages went where (mutable, owned by one decoder)."""

    decoded: int = 0
    rejected_nonfinite: int = 0
    malformed: int = 0
    unknown_type: int = 0
    not_accepted: int = 0
    bad_time: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    """Decoded samples per message type."""
    last_reject: str = ""
    """Reason for the most recent rejection (for logs)."""


class MavlinkDecoder:
    """Turn pymavlink message dicts into :data:`Sample` objects; count everything it drops.

    Parameters
    ----------
    config
        Surface pressure, water density and the accepted message types.

    Attributes
    ----------
    counters
        :class:`DecoderCounters`; ``decoded``, ``rejected_nonfinite``, ``malformed``,
        ``unknown_type``, ``not_accepted`` and ``bad_time`` are also readable as attributes of the
        decoder itself.
    """

    def __init__(self, config: DecoderConfig | None = None) -> None:
        self.config = config if config is not None else DecoderConfig()
        self.counters = DecoderCounters()

    # Flat counter access, as the interface spec names them.
    @property
    def decoded(self) -> int:
        return self.counters.decoded

    @property
    def rejected_nonfinite(self) -> int:
        return self.counters.rejected_nonfinite

    @property
    def malformed(self) -> int:
        return self.counters.malformed

    @property
    def unknown_type(self) -> int:
        return self.counters.unknown_type

    @property
    def not_accepted(self) -> int:
        return self.counters.not_accepted

    @property
    def bad_time(self) -> int:
        return self.counters.bad_time

    def decode(self, msg: Mapping[str, Any], t_ns: int | np.integer[Any]) -> Sample | None:
        """One message dict at receipt time ``t_ns`` → a sample, or ``None`` (counted) if dropped."""
        c = self.counters
        mtype = msg.get("mavpackettype") if type(msg) is dict or isinstance(msg, Mapping) else None
        if not isinstance(mtype, str) or mtype not in HANDLED_TYPES:
            c.unknown_type += 1
            c.last_reject = f"unknown message type {mtype!r}"
            return None
        if mtype not in self.config.accept:
            c.not_accepted += 1
            c.last_reject = f"{mtype} not accepted"
            return None
        if type(t_ns) is not int and (isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer)):
            c.bad_time += 1
            c.last_reject = f"{mtype}: t_ns must be an integer, got {t_ns!r}"
            return None
        t = int(t_ns)
        try:
            sample = self._convert(mtype, msg, t)
        except _Reject as e:
            if e.kind == "nonfinite":
                c.rejected_nonfinite += 1
            else:
                c.malformed += 1
            c.last_reject = f"{mtype}: {e}"
            return None
        c.decoded += 1
        c.by_type[mtype] = c.by_type.get(mtype, 0) + 1
        return sample

    def _convert(self, mtype: str, msg: Mapping[str, Any], t_ns: int) -> Sample:
        if mtype == "ATTITUDE":
            g = msg.get
            v: tuple[Any, ...] = (g("roll"), g("pitch"), g("yaw"), g("rollspeed"),
                                  g("pitchspeed"), g("yawspeed"))
            # What pymavlink gives: six floats (float32 range: their sum cannot overflow, and
            # it is NaN or infinite when one of them is). Anything else: field by field.
            if all(type(f) is float for f in v) and math.isfinite(sum(v)):
                r, p, y, wr, wp, wy = v
            else:
                r, p, y = (_number(msg, k) for k in _ATTITUDE_FIELDS)
                wr, wp, wy = (_number(msg, k) for k in _RATE_FIELDS)
            return AttitudeSample(t_ns, r, p, wrap_angle_rad(y), wr, wp, wy, source=mtype)
        if mtype == "AHRS2":
            r, p, y = (_number(msg, k) for k in _ATTITUDE_FIELDS)
            return AttitudeSample(t_ns, r, p, wrap_angle_rad(y), math.nan, math.nan, math.nan, source=mtype)
        if mtype in IMU_TYPES:
            # mg → m/s², mrad/s → rad/s on floats: the sample makes its arrays once.
            k = 1e-3 * STANDARD_GRAVITY_MPS2
            g = msg.get
            w: tuple[Any, ...] = (g("xacc"), g("yacc"), g("zacc"), g("xgyro"), g("ygyro"),
                                  g("zgyro"))
            acc: tuple[float, ...]
            gyro: tuple[float, ...]
            if all(type(f) is int for f in w):  # pymavlink's int16 fields: always finite
                acc = (w[0] * k, w[1] * k, w[2] * k)
                gyro = (w[3] * 1e-3, w[4] * 1e-3, w[5] * 1e-3)
            else:
                acc = tuple(_number(msg, f) * k for f in _ACC_FIELDS)
                gyro = tuple(_number(msg, f) * 1e-3 for f in _GYRO_FIELDS)
            return ImuSample(t_ns, acc, gyro, source=mtype)  # type: ignore[arg-type]
        if mtype in PRESSURE_TYPES:
            depth = self.config.depth_from_pressure_m(_number(msg, "press_abs"))
            return DepthSample(t_ns, depth, source=mtype)
        # VFR_HUD: altitude is positive up, negative when submerged.
        return DepthSample(t_ns, -_number(msg, "alt"), source=mtype)


def wrap_angle_rad(a_rad: float) -> float:
    """Wrap an angle (rad) to (−π, π] (the imu package's own copy: it may not import sonar)."""
    return math.pi - (math.pi - a_rad) % (2.0 * math.pi)
