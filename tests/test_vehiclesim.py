"""Tests of navfilter.runtime.vehiclesim: analytic derivatives of every trajectory, dead reckoning of
the ideal IMU, the pool margin and speed of the lawnmower, the kidnap jump, and the rendered runs
(sorted events, ping timing and angles, determinism, echoes at the true pose)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from imu.decode import AttitudeSample, ImuSample, wrap_angle_rad
from imu.sim import ImuSimConfig, Kinematics, body_rotation, simulate_imu
from navfilter.runtime.vehiclesim import (
    L_POOL,
    POOL_25X7,
    VEHICLE_SCENARIOS,
    FigureEightTrajectory,
    KidnapTrajectory,
    SpeedProfile,
    StaticTrajectory,
    Trajectory3,
    TurnInPlaceTrajectory,
    VehicleScenario,
    circle,
    clearance_m,
    get_scenario,
    lawnmower,
    simulate_run,
)
from sonar.geometry import sample_ranges_m
from sonar.ping import Ping

S = 1_000_000_000
LAWNMOWER = lawnmower((1.0, 24.0), (1.0, 6.0), 3, 0.3)  # as the "lawnmower" scenario

TRAJECTORIES: dict[str, Trajectory3] = {
    "lawnmower": LAWNMOWER,
    "l-pool eight": VEHICLE_SCENARIOS["l-pool"].trajectory,
    "figure-eight": FigureEightTrajectory((12.5, 3.5), 6.0, 2.0, 40.0, SpeedProfile(1.0, 1.0, 3.0)),
    "turn": TurnInPlaceTrajectory(5.0, 3.0, 1.0, math.radians(10.0), SpeedProfile(1.0, 0.5, 2.0)),
    "circle": circle((12.0, 3.5), 2.0, 0.3, clockwise=False),
    "kidnap": KidnapTrajectory(LAWNMOWER, 50 * S, (0.0, 1.0)),
}


def _num(traj: Trajectory3, t_ns: int, h_ns: int = 1_000_000) -> tuple[np.ndarray, np.ndarray, float]:
    """Central differences: velocity from position, acceleration from velocity, yaw rate from yaw."""
    a, b = traj.kinematics(t_ns - h_ns), traj.kinematics(t_ns + h_ns)
    dt = 2 * h_ns * 1e-9
    v = np.array([b.x_m - a.x_m, b.y_m - a.y_m]) / dt
    acc = np.array([b.vx_mps - a.vx_mps, b.vy_mps - a.vy_mps]) / dt
    return v, acc, wrap_angle_rad(b.yaw_rad - a.yaw_rad) / dt


@pytest.mark.parametrize("name", list(TRAJECTORIES))
def test_analytic_derivatives_match_finite_differences(name: str) -> None:
    traj = TRAJECTORIES[name]
    rng = np.random.default_rng(0)
    # Random times, avoiding the instants where a path's curvature (so its acceleration) jumps.
    for t_ns in rng.integers(0, 150 * S, 60):
        t = int(t_ns)
        if any(abs(t - j) < 10_000_000 for j in traj.jumps_ns):
            continue
        k = traj.kinematics(t)
        v, acc, w = _num(traj, t)
        np.testing.assert_allclose(v, [k.vx_mps, k.vy_mps], atol=1e-6)
        np.testing.assert_allclose(w, k.yaw_rate_rad_s, atol=1e-6)
        # (The seeded times miss the lawnmower's line/arc junctions, where the acceleration jumps.)
        np.testing.assert_allclose(acc, [k.ax_mps2, k.ay_mps2], atol=1e-4)


@pytest.mark.parametrize(
    "traj",
    [
        FigureEightTrajectory((12.5, 3.5), 6.0, 2.0, 40.0, SpeedProfile(1.0, 0.0, 3.0)),
        # Start 15 m along the lawnmower: the end of the first leg and the first semicircle turn.
        replace(LAWNMOWER, s0_m=15.0),
    ],
    ids=["figure-eight", "lawnmower-turn"],
)
def test_dead_reckoning_ideal_imu_within_1cm(traj: Trajectory3) -> None:
    """The noise-free IMU (gyro z integrated for yaw, accelerometer rotated to the map and
    integrated twice, trapezoidal at 50 Hz) follows the truth within 1 cm over 20 s."""
    out = simulate_imu(traj, 0, 20 * S, ImuSimConfig().ideal(), np.random.default_rng(1))
    imu = [s for s in out if isinstance(s, ImuSample)]
    k0 = traj.kinematics(imu[0].t_ns)
    yaw, v, p = k0.yaw_rad, np.array([k0.vx_mps, k0.vy_mps]), np.array([k0.x_m, k0.y_m])
    a_prev = (body_rotation(yaw, 0, 0) @ imu[0].accel_mps2)[:2]
    w_prev, t_prev = imu[0].gyro_rad_s[2], imu[0].t_ns
    worst, travelled = 0.0, 0.0
    for s in imu[1:]:
        dt = (s.t_ns - t_prev) * 1e-9
        yaw += 0.5 * (w_prev + s.gyro_rad_s[2]) * dt
        a_new = (body_rotation(yaw, 0, 0) @ s.accel_mps2)[:2]
        v_new = v + 0.5 * (a_prev + a_new) * dt
        p = p + 0.5 * (v + v_new) * dt
        travelled += float(np.linalg.norm(v_new)) * dt
        v, a_prev, w_prev, t_prev = v_new, a_new, s.gyro_rad_s[2], s.t_ns
        k = traj.kinematics(s.t_ns)
        worst = max(worst, math.hypot(p[0] - k.x_m, p[1] - k.y_m))
    assert worst < 0.01
    assert travelled > 4.0  # it really moved (≥ 4 m in 20 s)


def test_lawnmower_margin_speed_and_coverage() -> None:
    traj = LAWNMOWER
    assert VEHICLE_SCENARIOS["lawnmower"].trajectory == traj
    period_s = traj.length_m / 0.3 + 4.0
    clear = clearance_m(POOL_25X7, traj, 0, round(2 * period_s * S), step_s=0.05)
    assert clear == pytest.approx(1.0, abs=1e-9)  # the legs at y = 1 and 6; turns end 1 m from the ends
    ts = np.arange(4.0, 2 * period_s, 0.37)
    ks = [traj.kinematics(round(t * S)) for t in ts]
    speed = np.array([math.hypot(k.vx_mps, k.vy_mps) for k in ks])
    np.testing.assert_allclose(speed, 0.3, atol=1e-12)  # cruise after the 4 s ramp
    xy = np.array([[k.x_m, k.y_m] for k in ks])
    assert xy[:, 0].min() < 3.0 and xy[:, 0].max() > 22.0  # legs span the pool length
    assert xy[:, 1].min() == pytest.approx(1.0, abs=0.01) and xy[:, 1].max() == pytest.approx(6.0, abs=0.01)
    # Yaw follows the track; turning rate on the semicircles is v / r = 0.3 / 1.25 rad/s.
    assert max(abs(k.yaw_rate_rad_s) for k in ks) == pytest.approx(0.24, abs=1e-12)
    for k in ks:
        assert wrap_angle_rad(math.atan2(k.vy_mps, k.vx_mps) - k.yaw_rad) == pytest.approx(0.0, abs=1e-9)
    # Starts at rest and ramps up.
    k = traj.kinematics(0)
    assert (k.x_m, k.y_m, k.vx_mps) == (2.25, 1.0, 0.0)
    assert traj.kinematics(2 * S).vx_mps == pytest.approx(0.15, abs=1e-12)


def test_lawnmower_rejects_bad_rectangles() -> None:
    with pytest.raises(ValueError, match="2 legs"):
        lawnmower((1, 24), (1, 6), 1)
    with pytest.raises(ValueError, match="too small"):
        lawnmower((1, 3), (1, 6), 2)


def test_kidnap_jumps_by_the_offset_and_imu_sees_nothing() -> None:
    sc = get_scenario("kidnap")
    traj = sc.trajectory
    assert isinstance(traj, KidnapTrajectory)
    tj = traj.t_jump_ns
    before, after = traj.kinematics(tj - 1), traj.kinematics(tj)
    jump = math.hypot(after.x_m - before.x_m, after.y_m - before.y_m)
    assert jump == pytest.approx(math.hypot(6, 1), abs=1e-9)
    assert traj.jump_m == pytest.approx(6.083, abs=1e-3) and traj.jumps_ns == (tj,)
    assert (after.vx_mps, after.yaw_rad) == (before.vx_mps, before.yaw_rad)
    cfg = ImuSimConfig()
    a = simulate_imu(traj, tj - 2 * S, tj + 2 * S, cfg, np.random.default_rng(5))
    b = simulate_imu(traj.base, tj - 2 * S, tj + 2 * S, cfg, np.random.default_rng(5))
    for sa, sb in zip(a, b, strict=True):
        if isinstance(sa, ImuSample) and isinstance(sb, ImuSample):
            assert np.array_equal(sa.accel_mps2, sb.accel_mps2)
            assert np.array_equal(sa.gyro_rad_s, sb.gyro_rad_s)
        else:
            assert sa == sb


def _leading_edge_m(ping: Ping, ranges_m: np.ndarray) -> float:
    """Near edge of the first run of samples within 30 counts of the strongest beyond 0.6 m."""
    u = ping.intensities.astype(int)
    start = int(np.searchsorted(ranges_m, 0.6))
    k = start + int(np.argmax(u[start:]))
    while k > start and u[k - 1] >= u[k] - 30:
        k -= 1
    return float(ranges_m[k])


def test_lawnmower_run_events_and_echoes_at_the_truth() -> None:
    run = simulate_run("lawnmower", seed=3, duration_s=15.0)
    sc = run.scenario
    t = [e.t_ns for e in run.events]
    assert t == sorted(t) and t[0] >= 0 and t[-1] < 15 * S
    pings = run.pings
    # 50.8 ms per ping (15 m, 2 grad): 296 pings in 15 s, head stepping 2 grad clockwise.
    assert sc.sonar.interval_s == pytest.approx(0.0508)
    assert sc.turn_period_s == pytest.approx(10.16)
    assert len(pings) == 296
    assert all((b.angle_grad - a.angle_grad) % 400 == 2 for a, b in zip(pings, pings[1:], strict=False))
    assert pings[0].n_samples == 1200
    samples = run.autopilot_samples
    n_imu = sum(isinstance(s, ImuSample) for s in samples)
    n_att = sum(isinstance(s, AttitudeSample) for s in samples)
    assert abs(n_imu - 750) <= 1 and abs(n_att - 375) <= 1
    # Echo leading edges agree with a ray cast from the true pose at each ping's own time (the
    # vehicle moves at up to 0.3 m/s along x): median error within 2 samples (25 mm) for beams within
    # 30° of a wall's normal, on the long walls (y) and on the end walls (x) separately.
    ranges = sample_ranges_m(pings[0].n_samples, pings[0].sample_period_ticks)
    errs: dict[str, list[float]] = {"long": [], "end": []}
    for p in pings:
        pose = run.truth.pose(p.t_ns)
        bearing = pose.yaw_rad + float(sc.mount.bearing_rad(p.angle_grad))
        r, seg, cos_inc = run.pool.raycast([pose.x_m, pose.y_m], bearing)
        if cos_inc[0] > math.cos(math.radians(30)) and r[0] < 14.0:
            # Rectangle segments: 0 y = 0, 1 x = 25, 2 y = 7, 3 x = 0.
            errs["end" if seg[0] in (1, 3) else "long"].append(_leading_edge_m(p, ranges) - r[0])
    for wall, e in errs.items():
        print(f"echo edge - ray cast, {wall} walls: median {np.median(e) * 1e3:.1f} mm over {len(e)} beams")
        assert len(e) > 20
        assert abs(float(np.median(e))) < 0.025


def test_run_is_deterministic_and_seeds_differ() -> None:
    sc = replace(get_scenario("l-pool"), duration_s=3.0)
    a, b, c = simulate_run(sc, 11), simulate_run(sc, 11), simulate_run(sc, 12)
    assert len(a.events) == len(b.events)
    for ea, eb in zip(a.events, b.events, strict=True):
        assert type(ea) is type(eb) and ea.t_ns == eb.t_ns
        if isinstance(ea, Ping) and isinstance(eb, Ping):
            assert np.array_equal(ea.intensities, eb.intensities)
    assert a.imu_config == b.imu_config and a.imu_config.accel_bias_mps2 != c.imu_config.accel_bias_mps2
    assert [e.t_ns for e in a.events] != [e.t_ns for e in c.events]


def test_rotated_map_compass_and_registry() -> None:
    assert {"static", "lawnmower", "l-pool", "rotated-map", "kidnap"} <= set(VEHICLE_SCENARIOS)
    assert get_scenario("l-pool").pool is L_POOL
    with pytest.raises(KeyError, match="known"):
        get_scenario("nope")
    run = simulate_run("rotated-map", seed=0, duration_s=2.0)
    att = [e for e in run.events if isinstance(e, AttitudeSample)]
    err = [wrap_angle_rad(s.yaw_rad - run.truth.kinematics(s.t_ns).yaw_rad - math.radians(33.0)) for s in att]
    assert abs(float(np.mean(err))) < 4 * run.imu_config.attitude_yaw_noise_rad / math.sqrt(len(err))
    for name, sc in VEHICLE_SCENARIOS.items():
        assert 60.0 <= sc.duration_s <= 120.0, name
        assert clearance_m(sc.pool, sc.trajectory, 0, round(sc.duration_s * S)) >= sc.min_clearance_m - 1e-9


def test_sector_scans_reverse_and_walls_too_close_rejected() -> None:
    sc = VehicleScenario("sector", POOL_25X7, StaticTrajectory(12.5, 3.5), 10.0, sector_grad=(390, 10))
    run = simulate_run(sc, 0, duration_s=2.5)
    angles = [p.angle_grad for p in run.pings]
    # 390, 392, ..., 8, 10, 8, ..., 390, 392, ...
    assert angles[:12] == [390, 392, 394, 396, 398, 0, 2, 4, 6, 8, 10, 8]
    assert angles[20:23] == [390, 392, 394]
    bad = VehicleScenario("bad", POOL_25X7, StaticTrajectory(0.5, 3.5), 10.0)
    with pytest.raises(ValueError, match="within 0.500 m"):
        simulate_run(bad, 0, duration_s=1.0)


def test_static_kinematics() -> None:
    k = StaticTrajectory(1.0, 2.0, 0.5, 1.5).kinematics(123)
    assert k == Kinematics(1.0, 2.0, 1.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
