"""Tests of imu.decode: unit conversions per message type, rejection counters, real pymavlink dicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from imu.decode import (
    ARDUSUB_ACCEPT,
    STANDARD_GRAVITY_MPS2,
    AttitudeSample,
    DecoderConfig,
    DepthSample,
    ImuSample,
    MavlinkDecoder,
    wrap_angle_rad,
)
from imu.errors import ImuConfigError, ImuDataError

G0 = STANDARD_GRAVITY_MPS2


def imu_msg(mtype: str = "SCALED_IMU2", **kw: object) -> dict[str, object]:
    d: dict[str, object] = {"mavpackettype": mtype, "time_boot_ms": 5, "xacc": 1000, "yacc": -500,
                            "zacc": -1000, "xgyro": 10, "ygyro": -20, "zgyro": 300,
                            "xmag": 0, "ymag": 0, "zmag": 0, "temperature": 0}
    d.update(kw)
    return d


ATT = {"mavpackettype": "ATTITUDE", "time_boot_ms": 5, "roll": 0.01, "pitch": -0.02, "yaw": 3.0,
       "rollspeed": 0.001, "pitchspeed": -0.002, "yawspeed": 0.1745}


def test_attitude_fields_and_time() -> None:
    dec = MavlinkDecoder()
    s = dec.decode(ATT, 123_456_789)
    assert isinstance(s, AttitudeSample)
    assert s.t_ns == 123_456_789  # the receipt time, not time_boot_ms
    assert (s.roll_rad, s.pitch_rad, s.yaw_rad) == (0.01, -0.02, 3.0)
    assert (s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s) == (0.001, -0.002, 0.1745)
    assert s.has_rates and s.source == "ATTITUDE"
    assert dec.decoded == 1 and dec.counters.by_type == {"ATTITUDE": 1}


def test_attitude_yaw_wrapped_to_pi() -> None:
    s = MavlinkDecoder().decode({**ATT, "yaw": 3.5}, 0)
    assert isinstance(s, AttitudeSample)
    assert s.yaw_rad == pytest.approx(3.5 - 2 * math.pi, abs=1e-12)


def test_ahrs2_has_angles_and_no_rates() -> None:
    msg = {"mavpackettype": "AHRS2", "roll": 0.1, "pitch": 0.2, "yaw": -1.0, "altitude": -1.5,
           "lat": 0, "lng": 0}
    s = MavlinkDecoder().decode(msg, 7)
    assert isinstance(s, AttitudeSample)
    assert (s.roll_rad, s.pitch_rad, s.yaw_rad) == (0.1, 0.2, -1.0)
    assert math.isnan(s.yawspeed_rad_s) and not s.has_rates and s.source == "AHRS2"


@pytest.mark.parametrize("mtype", ["SCALED_IMU2", "SCALED_IMU", "SCALED_IMU3", "RAW_IMU"])
def test_imu_units_mg_and_mrad(mtype: str) -> None:
    s = MavlinkDecoder().decode(imu_msg(mtype), 1)
    assert isinstance(s, ImuSample) and s.source == mtype
    # 1000 mG = 9.80665 m/s², 1 mrad/s = 1e-3 rad/s
    np.testing.assert_allclose(s.accel_mps2, [9.80665, -4.903325, -9.80665], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.gyro_rad_s, [0.010, -0.020, 0.300], rtol=0, atol=1e-15)
    assert not s.accel_mps2.flags.writeable


def test_pressure_to_depth() -> None:
    cfg = DecoderConfig(surface_pressure_hpa=1000.0, water_density_kg_m3=1000.0)
    dec = MavlinkDecoder(cfg)
    # 1 m of fresh water (ρ = 1000) is 98.0665 hPa.
    for mtype in ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"):
        s = dec.decode({"mavpackettype": mtype, "time_boot_ms": 1, "press_abs": 1098.0665,
                        "press_diff": 0.0, "temperature": 2000}, 2)
        assert isinstance(s, DepthSample) and s.source == mtype
        assert s.depth_m == pytest.approx(1.0, abs=1e-9)
    # Default: 1013.25 hPa surface, 997 kg/m³: 2 m is 195.545 hPa above the surface.
    s = MavlinkDecoder().decode({"mavpackettype": "SCALED_PRESSURE2", "press_abs": 1013.25 + 195.5446},
                                0)
    assert isinstance(s, DepthSample)
    assert s.depth_m == pytest.approx(2.0, abs=1e-5)
    assert cfg.depth_from_pressure_m(cfg.pressure_from_depth_hpa(3.7)) == pytest.approx(3.7, abs=1e-12)


def test_vfr_hud_alt_is_minus_depth() -> None:
    s = MavlinkDecoder().decode({"mavpackettype": "VFR_HUD", "airspeed": 0.0, "groundspeed": 0.0,
                                 "heading": 10, "throttle": 0, "alt": -1.25, "climb": 0.0}, 3)
    assert isinstance(s, DepthSample) and s.depth_m == 1.25 and s.source == "VFR_HUD"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_fields_rejected_and_counted(bad: float) -> None:
    dec = MavlinkDecoder()
    assert dec.decode({**ATT, "yaw": bad}, 0) is None
    assert dec.decode(imu_msg(zgyro=bad), 0) is None
    assert dec.decode({"mavpackettype": "SCALED_PRESSURE2", "press_abs": bad}, 0) is None
    assert dec.decode({"mavpackettype": "VFR_HUD", "alt": bad}, 0) is None
    assert dec.rejected_nonfinite == 4 and dec.decoded == 0
    assert "yaw" in dec.counters.last_reject or "alt" in dec.counters.last_reject


def test_unknown_and_malformed_counted_never_raise() -> None:
    dec = MavlinkDecoder()
    assert dec.decode({"mavpackettype": "HEARTBEAT", "type": 6}, 0) is None
    assert dec.decode({"no_type": 1}, 0) is None
    assert dec.decode("not a mapping", 0) is None  # type: ignore[arg-type]
    assert dec.unknown_type == 3
    assert dec.decode({"mavpackettype": "ATTITUDE", "roll": 0.0}, 0) is None  # missing fields
    assert dec.decode({**ATT, "roll": "0.1"}, 0) is None  # a string
    assert dec.decode({**ATT, "roll": None}, 0) is None
    assert dec.decode({**ATT, "roll": True}, 0) is None
    assert dec.malformed == 4
    assert dec.decode(ATT, 1.5) is None  # type: ignore[arg-type]  # t_ns must be an integer
    assert dec.bad_time == 1
    assert dec.decoded == 0
    assert dec.decode(ATT, np.int64(9)) is not None  # numpy integers are fine
    assert dec.decode({**ATT, "yaw": np.float32(0.5)}, 10) is not None


def test_accept_filters_duplicate_streams() -> None:
    dec = MavlinkDecoder(DecoderConfig(accept=ARDUSUB_ACCEPT))
    assert dec.decode(imu_msg("RAW_IMU"), 0) is None
    assert dec.decode({"mavpackettype": "SCALED_PRESSURE", "press_abs": 1013.0}, 0) is None
    assert dec.not_accepted == 2
    assert isinstance(dec.decode(imu_msg("SCALED_IMU2"), 0), ImuSample)
    with pytest.raises(ImuConfigError, match="HEARTBEAT"):
        DecoderConfig(accept=frozenset({"HEARTBEAT"}))
    with pytest.raises(ImuConfigError, match="5000"):
        DecoderConfig(water_density_kg_m3=5000.0)


def test_imu_sample_shape_checked() -> None:
    with pytest.raises(ImuDataError, match="shape"):
        ImuSample(0, np.zeros(2), np.zeros(3))


def test_imu_sample_pickles_to_the_same_sample() -> None:
    import pickle

    s = ImuSample(7, (0.1, -0.2, -9.8), (1e-3, 2e-3, -3e-3), source="RAW_IMU")
    back = pickle.loads(pickle.dumps(s))
    assert back.t_ns == 7 and back.source == "RAW_IMU"
    assert np.array_equal(back.accel_mps2, s.accel_mps2) and np.array_equal(back.gyro_rad_s, s.gyro_rad_s)
    assert not back.accel_mps2.flags.writeable


def test_wrap_angle() -> None:
    for a, w in [(math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi), (0.5, 0.5),
                 (-7.0, -7.0 + 2 * math.pi)]:
        assert wrap_angle_rad(a) == pytest.approx(w, abs=1e-12)


def test_real_pymavlink_dicts() -> None:
    """Messages packed and parsed by pymavlink itself (float32 on the wire)."""
    mav_mod = pytest.importorskip("pymavlink.dialects.v20.ardupilotmega")
    mav = mav_mod.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        mav_mod.MAVLink_attitude_message(1000, 0.1, -0.2, 2.5, 0.01, 0.02, 0.03),
        mav_mod.MAVLink_scaled_imu2_message(1000, 12, -7, -1003, 4, -5, 60, 0, 0, 0, 3000),
        mav_mod.MAVLink_scaled_pressure2_message(1000, 1113.0, 0.0, 2100, 0),
    ]
    dec = MavlinkDecoder()
    out = []
    for m in msgs:
        parsed = mav.parse_char(m.pack(mav))
        out.append(dec.decode(parsed.to_dict(), 42))
    att, imu, dep = out
    assert isinstance(att, AttitudeSample) and att.yaw_rad == pytest.approx(2.5, abs=1e-6)
    assert isinstance(imu, ImuSample)
    np.testing.assert_allclose(imu.accel_mps2, np.array([12, -7, -1003]) * 1e-3 * G0, atol=1e-12)
    np.testing.assert_allclose(imu.gyro_rad_s, [0.004, -0.005, 0.060], atol=1e-12)
    assert isinstance(dep, DepthSample)
    assert dep.depth_m == pytest.approx((1113.0 - 1013.25) * 100 / (997.0 * G0), abs=1e-9)
    assert dec.decoded == 3
