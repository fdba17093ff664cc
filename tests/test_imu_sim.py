"""Tests of imu.sim: sensor models at rest, compass offset, dead reckoning of the ideal IMU against
the analytic kinematics, stream rates, determinism and the MAVLink round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from imu.decode import (
    STANDARD_GRAVITY_MPS2,
    AttitudeSample,
    DecoderConfig,
    DepthSample,
    ImuSample,
    MavlinkDecoder,
    wrap_angle_rad,
)
from imu.errors import ImuConfigError
from imu.sim import (
    ImuSimConfig,
    Kinematics,
    body_rotation,
    simulate_imu,
    specific_force_mps2,
    to_mavlink_dict,
)

S = 1_000_000_000
G0 = STANDARD_GRAVITY_MPS2


def at_rest(yaw_rad: float = 0.4, z_m: float = 1.2, roll: float = 0.0, pitch: float = 0.0):
    k = Kinematics(5.0, 3.0, z_m, yaw_rad, 0.0, 0.0, 0.0, 0.0, 0.0, roll, pitch)
    return lambda t_ns: k


def figure_eight(t_ns: int) -> Kinematics:
    """Lemniscate-like x = A sin(ωt), y = B sin(2ωt), yaw along the velocity; analytic derivatives."""
    a, b, w = 3.0, 1.5, 2 * math.pi / 20.0
    t = t_ns * 1e-9
    x, y = 10 + a * math.sin(w * t), 3.5 + b * math.sin(2 * w * t)
    vx, vy = a * w * math.cos(w * t), 2 * b * w * math.cos(2 * w * t)
    ax, ay = -a * w**2 * math.sin(w * t), -4 * b * w**2 * math.sin(2 * w * t)
    yaw = math.atan2(vy, vx)
    yaw_rate = (vx * ay - vy * ax) / (vx**2 + vy**2)
    return Kinematics(x, y, 1.0, yaw, vx, vy, ax, ay, yaw_rate)


def split(samples):
    att = [s for s in samples if isinstance(s, AttitudeSample)]
    imu = [s for s in samples if isinstance(s, ImuSample)]
    dep = [s for s in samples if isinstance(s, DepthSample)]
    return att, imu, dep


def test_at_rest_means_are_gravity_plus_bias() -> None:
    cfg = ImuSimConfig(map_heading_rad=math.radians(30.0), compass_offset_rad=math.radians(3.0))
    out = simulate_imu(at_rest(), 0, 60 * S, cfg, np.random.default_rng(1))
    att, imu, dep = split(out)
    n = len(imu)
    acc = np.array([s.accel_mps2 for s in imu])
    gyro = np.array([s.gyro_rad_s for s in imu])
    tol_a = 4 * cfg.accel_noise_mps2 / math.sqrt(n)  # 4σ of the mean: 0.0022 m/s² for 3000 samples
    np.testing.assert_allclose(acc.mean(0), np.array([0, 0, -G0]) + cfg.accel_bias_mps2, atol=tol_a)
    np.testing.assert_allclose(acc.std(0), cfg.accel_noise_mps2, rtol=0.1)
    tol_g = 4 * cfg.gyro_noise_rad_s / math.sqrt(n)
    np.testing.assert_allclose(gyro.mean(0), cfg.gyro_bias_rad_s, atol=tol_g)
    # Compass: ATTITUDE yaw = map yaw + map heading + offset, within the noise.
    yaw_err = np.array([wrap_angle_rad(s.yaw_rad - (0.4 + math.radians(33.0))) for s in att])
    assert abs(yaw_err.mean()) < 4 * cfg.attitude_yaw_noise_rad / math.sqrt(len(att))
    assert yaw_err.std() == pytest.approx(cfg.attitude_yaw_noise_rad, rel=0.1)
    yawspeed = np.array([s.yawspeed_rad_s for s in att])
    tol_w = 4 * cfg.gyro_noise_rad_s / math.sqrt(len(att))
    assert yawspeed.mean() == pytest.approx(cfg.gyro_bias_rad_s[2], abs=tol_w)
    depth = np.array([s.depth_m for s in dep])
    assert depth.mean() == pytest.approx(1.2, abs=4 * cfg.depth_noise_m / math.sqrt(len(dep)))
    # Rates: 25 / 50 / 10 Hz over 60 s (±1 for the random phase).
    assert abs(len(att) - 1500) <= 1 and abs(n - 3000) <= 1 and abs(len(dep) - 600) <= 1


def test_compass_yaw_wraps() -> None:
    cfg = ImuSimConfig(map_heading_rad=math.radians(170.0), compass_offset_rad=math.radians(5.0)).ideal()
    att, _, _ = split(simulate_imu(at_rest(yaw_rad=math.radians(20.0)), 0, S, cfg, np.random.default_rng(0)))
    for s in att:
        assert math.degrees(s.yaw_rad) == pytest.approx(-165.0, abs=1e-9)


def test_tilted_at_rest_specific_force() -> None:
    roll, pitch = math.radians(10.0), math.radians(-5.0)
    f = specific_force_mps2(at_rest(roll=roll, pitch=pitch)(0))
    expected = G0 * np.array([math.sin(pitch), -math.cos(pitch) * math.sin(roll),
                              -math.cos(pitch) * math.cos(roll)])
    np.testing.assert_allclose(f, expected, atol=1e-12)
    assert np.linalg.norm(f) == pytest.approx(G0, abs=1e-12)
    R = body_rotation(0.7, pitch, roll)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)


def test_dead_reckoning_ideal_imu_reproduces_figure_eight() -> None:
    """Integrating the noise-free, bias-free IMU (gyro for yaw, accel rotated to the map) from the
    true initial state stays within 1 cm of the analytic trajectory over 20 s: the derivatives in
    Kinematics and the specific-force model agree."""
    cfg = ImuSimConfig().ideal()
    _, imu, _ = split(simulate_imu(figure_eight, 0, 20 * S, cfg, np.random.default_rng(3)))
    k0 = figure_eight(imu[0].t_ns)
    yaw, v, p = k0.yaw_rad, np.array([k0.vx_mps, k0.vy_mps]), np.array([k0.x_m, k0.y_m])
    f_prev, w_prev, t_prev = imu[0].accel_mps2, imu[0].gyro_rad_s[2], imu[0].t_ns
    a_prev = (body_rotation(yaw, 0, 0) @ f_prev)[:2]
    worst = 0.0
    for s in imu[1:]:
        dt = (s.t_ns - t_prev) * 1e-9
        yaw_new = yaw + 0.5 * (w_prev + s.gyro_rad_s[2]) * dt
        a_new = (body_rotation(yaw_new, 0, 0) @ s.accel_mps2)[:2]
        v_new = v + 0.5 * (a_prev + a_new) * dt
        p = p + 0.5 * (v + v_new) * dt
        yaw, v, a_prev, w_prev, t_prev = yaw_new, v_new, a_new, s.gyro_rad_s[2], s.t_ns
        k = figure_eight(s.t_ns)
        worst = max(worst, float(np.hypot(p[0] - k.x_m, p[1] - k.y_m)))
        assert s.accel_mps2[2] == pytest.approx(-G0, abs=1e-12)
    print(f"dead-reckoning worst error {worst * 1e3:.3f} mm")
    assert worst < 0.01
    assert max(abs(s.gyro_rad_s[2]) for s in imu) > 0.3  # it really turns


def test_sorted_and_deterministic() -> None:
    cfg = ImuSimConfig()
    a = simulate_imu(figure_eight, 0, 5 * S, cfg, np.random.default_rng(7))
    b = simulate_imu(figure_eight, 0, 5 * S, cfg, np.random.default_rng(7))
    c = simulate_imu(figure_eight, 0, 5 * S, cfg, np.random.default_rng(8))
    t = [s.t_ns for s in a]
    assert t == sorted(t) and t[0] >= 0 and t[-1] < 5 * S
    assert [to_mavlink_dict(s) for s in a] == [to_mavlink_dict(s) for s in b]
    assert [s.t_ns for s in c] != t
    # Jitter: IMU intervals scatter about 20 ms by about 1.4 ms (two 1 ms jitters), never below 10 ms.
    ti = np.diff([s.t_ns for s in a if isinstance(s, ImuSample)]) * 1e-9
    assert ti.mean() == pytest.approx(0.02, abs=5e-4)
    assert 0.0008 < ti.std() < 0.002 and ti.min() > 0.01


def test_random_biases_drawn_per_run() -> None:
    rng = np.random.default_rng(0)
    cfgs = [ImuSimConfig().with_random_biases(rng) for _ in range(400)]
    ba = np.array([c.accel_bias_mps2 for c in cfgs])
    bg = np.array([c.gyro_bias_rad_s for c in cfgs])
    np.testing.assert_allclose(ba.std(0), 0.03, rtol=0.15)
    np.testing.assert_allclose(bg.std(0), math.radians(0.2), rtol=0.15)


def test_mavlink_round_trip() -> None:
    cfg = ImuSimConfig(map_heading_rad=2.0)
    dc = DecoderConfig(surface_pressure_hpa=1005.0, water_density_kg_m3=1025.0)
    dec = MavlinkDecoder(dc)
    samples = simulate_imu(figure_eight, 0, 2 * S, cfg, np.random.default_rng(2))
    mg = 1e-3 * G0
    for s in samples:
        d = to_mavlink_dict(s, dc)
        back = dec.decode(d, s.t_ns)
        assert type(back) is type(s) and back is not None and back.t_ns == s.t_ns
        assert d["time_boot_ms"] == s.t_ns // 1_000_000
        if isinstance(s, AttitudeSample):
            assert back == s
        elif isinstance(s, ImuSample):
            assert isinstance(back, ImuSample) and d["mavpackettype"] == "SCALED_IMU2"
            assert all(isinstance(d[k], int) for k in ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"))
            np.testing.assert_allclose(back.accel_mps2, s.accel_mps2, atol=0.5 * mg + 1e-12)
            np.testing.assert_allclose(back.gyro_rad_s, s.gyro_rad_s, atol=0.5e-3 + 1e-12)
        else:
            assert isinstance(back, DepthSample) and d["mavpackettype"] == "SCALED_PRESSURE2"
            assert back.depth_m == pytest.approx(s.depth_m, abs=1e-9)
    assert dec.decoded == len(samples)


def test_config_validation() -> None:
    with pytest.raises(ImuConfigError, match="imu_rate_hz"):
        ImuSimConfig(imu_rate_hz=-1.0)
    with pytest.raises(ImuConfigError, match="accel_noise_mps2"):
        ImuSimConfig(accel_noise_mps2=math.nan)
    with pytest.raises(ImuConfigError, match="gyro_bias_rad_s"):
        ImuSimConfig(gyro_bias_rad_s=(0.0, 0.0))  # type: ignore[arg-type]
    # A disabled stream yields nothing.
    out = simulate_imu(at_rest(), 0, S, ImuSimConfig(depth_rate_hz=0.0), np.random.default_rng(0))
    assert not any(isinstance(s, DepthSample) for s in out)
