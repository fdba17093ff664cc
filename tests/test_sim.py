"""Tests of the Ping360 simulator against the ray-cast ground truth of the pool map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sonar.geometry import SonarMount, range_resolution_m, range_settings
from sonar.poolmap import PoolMap
from sonar.sim import (
    SonarSimConfig,
    SonarSimulator,
    VehiclePose,
    _raycast_many,
    constant_velocity_trajectory,
    hovering_trajectory,
    static_trajectory,
)

PAPER_POOL = PoolMap.rectangle(25.0, 7.0)
SAMPLE_M = range_resolution_m(range_settings(5.0).sample_period_ticks)  # 4.16 mm at 5 m
EDGE_TOL_SAMPLES = 3  # leading edge within 3 samples (12.5 mm) of the ray-cast range


def sim_for(pool: PoolMap = PAPER_POOL, seed: int = 0, **kw: object) -> SonarSimulator:
    return SonarSimulator(pool, SonarSimConfig(**kw), rng=np.random.default_rng(seed))  # type: ignore[arg-type]


def leading_edge_m(row: np.ndarray, ranges_m: np.ndarray, min_range_m: float = 0.6) -> float:
    """Range of the strongest echo's leading edge: going back from the peak (beyond the ring-down),
    the first sample of the run that stays within 30 counts (≈ 6 dB) of the peak."""
    start = int(np.searchsorted(ranges_m, min_range_m))
    k = start + int(np.argmax(row[start:]))
    floor = int(row[k]) - 30
    while k > start and row[k - 1] >= floor:
        k -= 1
    return float(ranges_m[k] - SAMPLE_M / 2)  # the sample's near edge: where the echo begins


def head_angle_for(mount: SonarMount, yaw_rad: float, map_bearing_rad: float) -> int:
    return int(round(float(mount.head_angle_grad(map_bearing_rad - yaw_rad)))) % 400


def test_same_seed_same_bytes_other_seed_differs() -> None:
    tr = static_trajectory(21.0, 3.0, 0.0)
    a = sim_for(seed=7).turn(tr)
    b = sim_for(seed=7).turn(tr)
    c = sim_for(seed=8).turn(tr)
    assert a.intensities.dtype == np.uint8 and a.intensities.shape == (400, 1200)
    np.testing.assert_array_equal(a.intensities, b.intensities)
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    frac_diff = np.mean(a.intensities != c.intensities)
    assert frac_diff > 0.3, frac_diff


@pytest.mark.parametrize(
    ("pose", "map_bearing_deg"),
    [
        (VehiclePose(21.0, 3.0, 0.0), 0.0),  # right wall, 4 m
        (VehiclePose(21.0, 3.0, 0.0), -90.0),  # bottom wall, 3 m
        (VehiclePose(21.0, 3.0, 0.0), 90.0),  # top wall, 4 m
        (VehiclePose(3.0, 5.2, 0.7, 0.6), 180.0),  # left wall, 3 m, yawed, shallower
        (VehiclePose(12.0, 2.2, -2.0, 1.5), -90.0),  # bottom wall, 2.2 m
        (VehiclePose(22.0, 2.5, 1.0), 0.0),  # right wall, 3 m
    ],
)
def test_normal_incidence_leading_edge_at_raycast_range(
    pose: VehiclePose, map_bearing_deg: float
) -> None:
    sim = sim_for(seed=3)
    mount = sim.mount
    a = head_angle_for(mount, pose.yaw_rad, math.radians(map_bearing_deg))
    bearing = pose.yaw_rad + float(mount.bearing_rad(a))
    truth, _, cos_inc = PAPER_POOL.raycast((pose.x_m, pose.y_m), bearing)
    assert cos_inc[0] > 0.999
    pings = sim.sweep(static_trajectory(pose.x_m, pose.y_m, pose.yaw_rad, pose.depth_m), 0, [a] * 10)
    for p in pings:
        edge = leading_edge_m(p.intensities, sim.ranges_m)
        assert abs(edge - truth[0]) <= EDGE_TOL_SAMPLES * SAMPLE_M, (edge, truth[0])
        assert p.intensities.max() >= 230  # near-normal wall within 5 m saturates or nearly


def test_moving_vehicle_each_ping_at_its_own_pose() -> None:
    sim = sim_for(seed=4)
    v = 0.3
    tr = constant_velocity_trajectory(VehiclePose(20.5, 3.0, 0.0), (v, 0.0))
    pings = sim.sweep(tr, 1_000_000, [0] * 100)
    interval_ns = round(sim.config.interval_s * 1e9)
    assert [p.t_ns for p in pings[:3]] == [1_000_000 + k * interval_ns for k in range(3)]
    dt_s = (pings[-1].t_ns - pings[0].t_ns) * 1e-9
    assert dt_s == pytest.approx(99 * 0.0308, rel=1e-6)  # 23.8 ms + 1.4 ms/m × 5 m
    e0 = leading_edge_m(pings[0].intensities, sim.ranges_m)
    e1 = leading_edge_m(pings[-1].intensities, sim.ranges_m)
    expected_first = 25.0 - (20.5 + v * 1e-3)
    assert abs(e0 - expected_first) <= EDGE_TOL_SAMPLES * SAMPLE_M
    assert (e0 - e1) == pytest.approx(v * dt_s, abs=2 * EDGE_TOL_SAMPLES * SAMPLE_M)  # 0.93 m


def test_obstacle_segment_echoes() -> None:
    obstacle = [[[22.0, 4.5], [22.0, 5.5]]]  # a 1 m plate 2 m straight ahead of the vehicle
    pool = PoolMap.from_points([[0, 0], [25, 0], [25, 7], [0, 7]], obstacle)
    pose = VehiclePose(20.0, 5.0, 0.0)
    with_obs = sim_for(pool, seed=5).sweep(static_trajectory(20.0, 5.0, 0.0), 0, [0] * 8)
    without = sim_for(PAPER_POOL, seed=5).sweep(static_trajectory(20.0, 5.0, 0.0), 0, [0] * 8)
    truth, seg, _ = pool.raycast((pose.x_m, pose.y_m), 0.0)
    assert seg[0] == 4 and truth[0] == pytest.approx(2.0)
    r = sim_for(pool).ranges_m
    near = (r > 1.95) & (r < 2.1)
    for p, q in zip(with_obs, without, strict=True):
        assert abs(leading_edge_m(p.intensities, r) - 2.0) <= EDGE_TOL_SAMPLES * SAMPLE_M
        assert p.intensities[near].max() >= 230
        assert q.intensities[near].max() < 150  # only floor/surface/noise there without it
    # The plate shadows the right wall behind it (5 m away): no strong wall echo there.
    far = (r > 4.9) & (r < 5.0)
    assert max(int(p.intensities[far].max()) for p in with_obs) < 220


def test_ring_down_in_first_samples() -> None:
    scan = sim_for(seed=6).turn(static_trajectory(12.0, 3.5, 0.0))
    r = scan.ranges_m()
    assert np.all(scan.intensities[:, r < 0.03] == 255)  # real recording: 255 ± 0.3 there
    mid = scan.intensities[:, (r > 0.2) & (r < 0.22)].astype(float)
    assert 60 < np.median(mid) < 140  # decaying: the real recording has ~100 at 0.21 m
    quiet = scan.intensities[:, (r > 0.6) & (r < 1.5)].astype(float)
    assert np.median(quiet) < 40  # noise floor after the ring-down


def test_values_and_ghosts_beyond_the_wall() -> None:
    tr = static_trajectory(21.0, 3.0, 0.0)
    with_mp = sim_for(seed=9).turn(tr)
    without = sim_for(seed=9, multipath=False).turn(tr)
    assert with_mp.intensities.dtype == np.uint8
    r = with_mp.ranges_m()
    mount = SonarMount()
    bearings = mount.bearing_rad(with_mp.angle_grad)
    d, _, _ = PAPER_POOL.raycast((21.0, 3.0), bearings)

    def ghost_beams(scan_i: np.ndarray) -> int:
        n = 0
        for k in range(400):
            # Beyond the direct echo: past its vertical tail d/cos(atan(1 m / d)) and one pulse.
            tail = math.hypot(d[k], 1.0) + 0.03
            beyond = scan_i[k, r > tail]
            if beyond.size > 20 and np.count_nonzero((beyond >= 150) & (beyond <= 220)) >= 3:
                n += 1
        return n

    n_mp, n_none = ghost_beams(with_mp.intensities), ghost_beams(without.intensities)
    assert n_mp >= 20, n_mp
    assert n_none <= n_mp // 4, (n_mp, n_none)


def test_l_shaped_pool() -> None:
    l_pool = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]])
    pose = VehiclePose(2.5, 2.0, 0.3)
    sim = sim_for(l_pool, seed=10)
    scan = sim.turn(static_trajectory(pose.x_m, pose.y_m, pose.yaw_rad))
    assert scan.intensities.shape == (400, 1200) and scan.kind == "turn"
    for map_bearing_deg in (180.0, -90.0):  # left wall at 2.5 m, bottom wall at 2 m
        a = head_angle_for(sim.mount, pose.yaw_rad, math.radians(map_bearing_deg))
        truth, _, _ = l_pool.raycast((pose.x_m, pose.y_m), pose.yaw_rad + sim.mount.bearing_rad(a))
        edge = leading_edge_m(scan.intensities[a], scan.ranges_m())
        assert abs(edge - truth[0]) <= EDGE_TOL_SAMPLES * SAMPLE_M
    # Looking into the long arm (up, +y) the nearest wall is beyond the 5 m range: no wall echo.
    a = head_angle_for(sim.mount, pose.yaw_rad, math.radians(90.0))
    truth, _, _ = l_pool.raycast((pose.x_m, pose.y_m), pose.yaw_rad + sim.mount.bearing_rad(a))
    assert truth[0] > 7.0
    assert scan.intensities[a, scan.ranges_m() > 1.0].max() < 230


def test_turn_and_sector_shapes() -> None:
    sim = sim_for(seed=11, step_grad=4)
    tr = static_trajectory(21.0, 3.0, 0.0)
    turn = sim.turn(tr, t0_ns=5, start_angle_grad=10, clockwise=False)
    assert turn.kind == "turn" and turn.n_pings == 100
    assert turn.angle_grad[:3].tolist() == [10, 6, 2] and turn.angle_grad[3] == 398
    assert turn.t_ns[0] == 5 and np.all(np.diff(turn.t_ns) > 0)
    sec = sim.sector(tr, 0, 390, 10)  # wraps through 0
    assert sec.kind == "sector" and sec.n_pings == 6
    assert sec.angle_grad.tolist() == [390, 394, 398, 2, 6, 10]
    back = sim.sector(tr, 0, 250, 150, clockwise=False)
    assert back.n_pings == 26 and back.angle_grad[-1] == 150
    full = sim_for(seed=11).turn(tr)
    assert full.n_pings == 400 and full.angle_grad.tolist() == list(range(400))
    assert full.sample_period_ticks == 222 and full.transmit_duration_us == 27


def test_bad_input_is_a_clear_value_error() -> None:
    sim = sim_for()
    with pytest.raises(ValueError, match="outside the pool"):
        sim.ping(VehiclePose(26.0, 3.0, 0.0), 0, 0)
    with pytest.raises(ValueError, match="water column"):
        sim.ping(VehiclePose(21.0, 3.0, 0.0, depth_m=2.5), 0, 0)
    with pytest.raises(ValueError, match="head angle"):
        sim.ping(VehiclePose(21.0, 3.0, 0.0), 400, 0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="range_m"):
            SonarSimConfig(range_m=bad)
    with pytest.raises(ValueError, match="step_grad"):
        SonarSimConfig(step_grad=0)
    # A trajectory that leaves the pool mid-sweep is refused, naming the pose.
    tr = constant_velocity_trajectory(VehiclePose(24.5, 3.0, 0.0), (1.0, 0.0))
    with pytest.raises(ValueError, match="outside the pool"):
        sim.sweep(tr, 0, list(range(50)))


def test_batched_ray_cast_matches_poolmap() -> None:
    pool = PoolMap.from_points(
        [[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]], [[[1, 1], [2, 2]]]
    )
    rng = np.random.default_rng(12)
    origins = np.column_stack([rng.uniform(0.2, 3.8, 50), rng.uniform(0.2, 9.8, 50)])
    bearings = rng.uniform(-math.pi, math.pi, 50)
    dirs = np.column_stack([np.cos(bearings), np.sin(bearings)])
    t, seg, cos = _raycast_many(pool.segments_m, origins, dirs)
    for i in range(50):
        t0, s0, c0 = pool.raycast(origins[i], bearings[i])
        assert t[i] == pytest.approx(t0[0], rel=1e-12) and seg[i] == s0[0]
        assert cos[i] == pytest.approx(c0[0], rel=1e-9)


def test_speed_of_sound_mismatch_scales_the_displayed_range() -> None:
    # The device assumes 1500 m/s, the pool is 20 °C fresh water (1482 m/s): echoes appear farther.
    sim = sim_for(seed=13, water_speed_of_sound_m_s=1482.0)
    pings = sim.sweep(static_trajectory(21.0, 3.0, 0.0), 0, [0] * 5)
    expected = 4.0 * 1500.0 / 1482.0  # 4.049 m
    for p in pings:
        assert abs(leading_edge_m(p.intensities, sim.ranges_m) - expected) <= 2 * SAMPLE_M


def test_tilted_beam_moves_the_floor_return_nearer() -> None:
    # Tilting the beam 15° down puts the floor (1 m below the head) in the beam's centre at
    # 1 m / sin 15° ≈ 3.9 m instead of in its lower edge: more floor echo at 2–4 m.
    tr = static_trajectory(12.0, 3.5, 0.0)
    level = sim_for(seed=14).sweep(tr, 0, [200] * 20)
    tilted = sim_for(seed=14, tilt_deg=15.0).sweep(tr, 0, [200] * 20)
    r = sim_for().ranges_m
    band = (r > 2.0) & (r < 4.0)
    m_level = np.median([p.intensities[band] for p in level])
    m_tilted = np.median([p.intensities[band] for p in tilted])
    assert m_tilted > m_level + 20, (m_level, m_tilted)


def test_hovering_trajectory_is_deterministic_and_small() -> None:
    a = hovering_trajectory(21.0, 3.0, 0.0, rng=np.random.default_rng(1), drift_m=0.05)
    b = hovering_trajectory(21.0, 3.0, 0.0, rng=np.random.default_rng(1), drift_m=0.05)
    t = [k * 31_000_000 for k in range(400)]
    xa = np.array([[a(k).x_m, a(k).y_m, a(k).yaw_rad] for k in t])
    xb = np.array([[b(k).x_m, b(k).y_m, b(k).yaw_rad] for k in t])
    np.testing.assert_array_equal(xa, xb)
    off = xa[:, :2] - np.array([21.0, 3.0])
    assert 0.005 < np.sqrt(np.mean(off**2)) < 0.15  # 5 cm RMS over a whole 12 s turn, roughly
    assert np.max(np.abs(np.diff(off, axis=0))) < 0.01  # smooth: < 1 cm between pings
