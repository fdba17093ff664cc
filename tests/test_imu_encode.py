"""Tests of imu.encode: map → north-aligned NED, the rotated 21-element covariance, ODOMETRY's body-frame
velocity and quaternion, packing with the real pymavlink, and refusal of bad input."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imu.encode import (
    DIAGONAL_INDICES,
    ROLL_PITCH_VAR_RAD2,
    map_from_ned,
    matrix_from_urt,
    ned_from_map,
    odometry,
    urt_from_matrix,
    vision_position_estimate,
)
from imu.errors import ImuDataError

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from imu.link import MavlinkBytes  # noqa: E402

H30 = math.radians(30.0)
C30, S30 = math.cos(H30), math.sin(H30)
# A map-frame covariance over (x, y, yaw) with every cross term present.
SX2, SY2, SP2 = 0.09, 0.0025, math.radians(2.0) ** 2
SXY, SXP, SYP = 0.004, 0.001, -0.0004
COV_MAP = np.array([[SX2, SXY, SXP], [SXY, SY2, SYP], [SXP, SYP, SP2]])


def vpe_30deg(**kw: Any) -> dict[str, Any]:
    args: dict[str, Any] = dict(usec=1_234_567, x_m=4.0, y_m=2.0, z_m=1.5, yaw_rad=math.radians(10.0),
                                cov_xy_yaw=COV_MAP, var_z_m2=0.04, map_heading_rad=H30)
    args.update(kw)
    return vision_position_estimate(**args)


def test_ned_from_map_known_values_and_inverse() -> None:
    # The map's +x axis points at the map heading: (1, 0) lands at (cos h, sin h) in (north, east).
    n, e, yaw = ned_from_map(1.0, 0.0, 0.0, H30)
    assert (n, e, yaw) == pytest.approx((C30, S30, H30), abs=1e-15)
    # With h = 90° the map +x axis points east and +y (90° clockwise of it) south.
    n, e, yaw = ned_from_map(2.0, 1.0, math.radians(170.0), math.radians(90.0))
    assert (n, e) == pytest.approx((-1.0, 2.0), abs=1e-12)
    assert yaw == pytest.approx(math.radians(-100.0), abs=1e-12)  # 260° wrapped to (−π, π]


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-10, 10), st.floats(-10, 10))
def test_map_ned_round_trip(x: float, y: float, yaw: float, h: float) -> None:
    n, e, yn = ned_from_map(x, y, yaw, h)
    assert math.hypot(n, e) == pytest.approx(math.hypot(x, y), abs=1e-9)
    x2, y2, yaw2 = map_from_ned(n, e, yn, h)
    assert (x2, y2) == pytest.approx((x, y), abs=1e-9)
    assert math.remainder(yaw2 - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_vpe_30deg_heading_pose_and_covariance_by_hand() -> None:
    f = vpe_30deg()
    assert set(f) == {"usec", "x", "y", "z", "roll", "pitch", "yaw", "covariance", "reset_counter"}
    assert f["usec"] == 1_234_567 and f["reset_counter"] == 0
    assert f["x"] == pytest.approx(4 * C30 - 2 * S30, abs=1e-12)  # 2.4641 m north
    assert f["y"] == pytest.approx(4 * S30 + 2 * C30, abs=1e-12)  # 3.7321 m east
    assert f["z"] == 1.5
    assert f["yaw"] == pytest.approx(math.radians(40.0), abs=1e-12)
    # Σ_ned = J Σ Jᵀ written out term by term (c = cos h, s = sin h).
    c, s = C30, S30
    nn = c * c * SX2 + s * s * SY2 - 2 * c * s * SXY
    ee = s * s * SX2 + c * c * SY2 + 2 * c * s * SXY
    ne = c * s * (SX2 - SY2) + (c * c - s * s) * SXY
    npsi = c * SXP - s * SYP
    epsi = s * SXP + c * SYP
    rp = ROLL_PITCH_VAR_RAD2
    expected = [nn, ne, 0, 0, 0, npsi,
                ee, 0, 0, 0, epsi,
                0.04, 0, 0, 0,
                rp, 0, 0,
                rp, 0,
                SP2]
    np.testing.assert_allclose(f["covariance"], expected, rtol=0, atol=1e-15)
    assert [f["covariance"][i] for i in DIAGONAL_INDICES] == pytest.approx([nn, ee, 0.04, rp, rp, SP2])


def test_covariance_major_axis_turns_with_the_map_heading() -> None:
    # Uncertain along map x only: in NED the long axis must point at the map heading (30° east of north).
    f = vpe_30deg(cov_xy_yaw=np.diag([0.09, 0.0025, 1e-4]))
    m = matrix_from_urt(f["covariance"])
    w, v = np.linalg.eigh(m[:2, :2])
    major = v[:, np.argmax(w)]
    ang = math.degrees(math.atan2(major[1], major[0])) % 180.0
    assert ang == pytest.approx(30.0, abs=1e-9)
    assert w.max() == pytest.approx(0.09, abs=1e-15) and w.min() == pytest.approx(0.0025, abs=1e-15)


def test_urt_unpacks_to_symmetric_psd() -> None:
    f = vpe_30deg()
    m = matrix_from_urt(f["covariance"])
    assert np.array_equal(m, m.T)
    assert np.linalg.eigvalsh(m).min() > 0
    # Row-major upper-right layout: element k of row i starts at sum_{r<i}(6 - r).
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    sym = a @ a.T
    u = urt_from_matrix(sym)
    assert u[1] == sym[0, 1] and u[6] == sym[1, 1] and u[7] == sym[1, 2] and u[20] == sym[5, 5]
    np.testing.assert_array_equal(matrix_from_urt(u), sym)


def test_vpe_packs_with_pymavlink_and_decodes_to_the_same_numbers() -> None:
    f = vpe_30deg(roll_rad=0.02, pitch_rad=-0.01, reset_counter=7)
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    buf = mav.vision_position_estimate_encode(**f).pack(mav)
    assert buf[0] == 0xFD  # MAVLink 2: the covariance extension is carried
    m = mavutil.mavlink.MAVLink(None).decode(bytearray(buf))
    assert m.get_type() == "VISION_POSITION_ESTIMATE"
    assert m.usec == f["usec"] and m.reset_counter == 7
    for k in ("x", "y", "z", "roll", "pitch", "yaw"):
        assert getattr(m, k) == float(np.float32(f[k])), k  # exact up to the wire's float32
    np.testing.assert_array_equal(np.array(m.covariance), np.array(f["covariance"], dtype=np.float32))
    # The link's own parser gives the same dict.
    (d,) = MavlinkBytes().feed(buf)
    assert d["covariance"] == list(m.covariance) and d["_srcComponent"] == 197


def test_reset_counter_wraps_as_uint8() -> None:
    assert vpe_30deg(reset_counter=257)["reset_counter"] == 1


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"x_m": math.nan}, "x_m"),
        ({"yaw_rad": math.inf}, "yaw_rad"),
        ({"usec": -1}, "usec"),
        ({"usec": 1.5}, "usec"),
        ({"var_z_m2": -0.1}, "var_z_m2"),
        ({"cov_xy_yaw": np.eye(2)}, "3x3"),
        ({"cov_xy_yaw": np.array([[1.0, 0.5, 0], [0.0, 1, 0], [0, 0, 1]])}, "symmetric"),
        ({"cov_xy_yaw": np.diag([1.0, -0.5, 1.0])}, "positive semi-definite"),
        ({"cov_xy_yaw": np.diag([1.0, math.nan, 1.0])}, "non-finite"),
        ({"map_heading_rad": math.nan}, "map_heading_rad"),
        ({"reset_counter": -1}, "reset_counter"),
    ],
)
def test_vpe_refuses_bad_input(kw: dict, needle: str) -> None:
    with pytest.raises(ImuDataError, match=needle):
        vpe_30deg(**kw)


def odo(**kw: Any) -> dict[str, Any]:
    cov = np.zeros((5, 5))
    cov[:3, :3] = COV_MAP
    cov[3:, 3:] = [[0.01, 0.002], [0.002, 0.0225]]
    args: dict[str, Any] = dict(usec=99, x_m=4.0, y_m=2.0, z_m=1.5, yaw_rad=math.radians(10.0), vx_mps=0.5,
                                vy_mps=-0.2, cov=cov, var_z_m2=0.04, map_heading_rad=H30, quality=80)
    args.update(kw)
    return odometry(**args)


def quat_rotate(q, v):
    """v' = q v q* for a unit quaternion (w, x, y, z), written out (independent of imu.sim)."""
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(v), r


@pytest.mark.parametrize(("roll", "pitch"), [(0.0, 0.0), (0.1, -0.05)])
def test_odometry_frames_quaternion_and_body_velocity(roll: float, pitch: float) -> None:
    f = odo(roll_rad=roll, pitch_rad=pitch, vz_mps=0.1)
    assert (f["frame_id"], f["child_frame_id"], f["estimator_type"], f["quality"]) == (20, 12, 3, 80)
    v = vpe_30deg(roll_rad=roll, pitch_rad=pitch)
    assert (f["x"], f["y"], f["z"]) == (v["x"], v["y"], v["z"])
    assert f["pose_covariance"] == v["covariance"]
    q = f["q"]
    assert math.fsum(c * c for c in q) == pytest.approx(1.0, abs=1e-12)
    w, x, y, z = q
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert yaw == pytest.approx(math.radians(40.0), abs=1e-12)
    assert math.asin(2 * (w * y - z * x)) == pytest.approx(pitch, abs=1e-12)
    assert math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)) == pytest.approx(roll, abs=1e-12)
    # ArduPilot rotates the body velocity back with q: that must give the NED velocity.
    v_ned, r = quat_rotate(q, [f["vx"], f["vy"], f["vz"]])
    np.testing.assert_allclose(v_ned, [0.5 * C30 + 0.2 * S30, 0.5 * S30 - 0.2 * C30, 0.1], atol=1e-12)
    # ... and the body velocity covariance rotated back is the map one rotated by the heading.
    vc = matrix_from_urt(f["velocity_covariance"])
    back = r @ vc[:3, :3] @ r.T
    jh = np.array([[C30, -S30], [S30, C30]])
    sv_map = np.array([[0.01, 0.002], [0.002, 0.0225]])
    np.testing.assert_allclose(back[:2, :2], jh @ sv_map @ jh.T, atol=1e-15)
    assert back[2, 2] == pytest.approx(0.01)
    assert all(math.isnan(f[k]) for k in ("rollspeed", "pitchspeed", "yawspeed"))
    assert all(math.isnan(vc[i, i]) for i in (3, 4, 5))


def test_odometry_packs_with_pymavlink_and_refuses_bad_input() -> None:
    f = odo(body_rates_rad_s=(0.0, 0.01, -0.2), time_usec=5, usec=None)
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    m = mavutil.mavlink.MAVLink(None).decode(bytearray(mav.odometry_encode(**f).pack(mav)))
    assert (m.time_usec, m.frame_id, m.child_frame_id, m.quality, m.estimator_type) == (5, 20, 12, 80, 3)
    assert m.yawspeed == float(np.float32(-0.2))
    np.testing.assert_array_equal(np.array(m.q), np.array(f["q"], dtype=np.float32))
    vc = np.array(f["velocity_covariance"], np.float32)
    np.testing.assert_array_equal(np.array(m.velocity_covariance), vc)
    for kw, needle in (({"quality": 101}, "quality"), ({"quality": True}, "quality"),
                       ({"time_usec": 5}, "exactly one"), ({"cov": np.eye(3)}, "5x5"),
                       ({"vx_mps": math.nan}, "vx_mps"), ({"var_vz_m2_s2": -1.0}, "var_vz")):
        with pytest.raises(ImuDataError, match=needle):
            odo(**kw)
