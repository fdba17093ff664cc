"""navfilter.fusion.deskew and the fusion measurement models: sectors, pose track, de-skew,
velocity sensitivity, analytic Jacobians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.core.measurement import WallLine
from navfilter.core.state import DIM, State
from navfilter.fusion.deskew import (
    PoseTrack,
    SectorCutter,
    deskew_velocity,
    relative_poses,
    wall_velocity_sensitivity,
)
from navfilter.fusion.features import DeskewedWall, EchoOnWall
from sonar.geometry import SonarMount, range_settings
from sonar.lines import LineConfig, extract_features, fit_line_tls
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.scan import Scan
from sonar.sim import SonarSimConfig, SonarSimulator, VehiclePose

MS = 1_000_000


def ping(t_ns: int, angle: int, n: int = 8, ticks: int = 222) -> Ping:
    return Ping(t_ns, angle, ticks, np.full(n, 10, dtype=np.uint8))


def test_sector_cutter_cuts_at_phase_angles_without_reusing_pings() -> None:
    cut = SectorCutter(sector_grad=100, phase_grad=50, min_pings=3)
    angles = [(2 * k) % 400 for k in range(450)]  # 2.25 turns clockwise from 0
    sectors = [s for k, a in enumerate(angles) for s in cut.feed(ping(k * 50 * MS, a))]
    sectors += cut.flush()
    got = np.concatenate([s.angle_grad for s in sectors])
    np.testing.assert_array_equal(got, angles)  # every ping exactly once, in order
    # Complete sectors start at a cut angle and span 100 grad (50 pings of 2 grad).
    for s in sectors[1:-1]:
        assert s.angle_grad[0] in (50, 150, 250, 350) and s.n_pings == 50
    assert sectors[0].angle_grad[0] == 0 and sectors[0].n_pings == 25  # 0..48 before the cut


def test_sector_cutter_reversal_settings_gaps_and_bad_pings() -> None:
    cut = SectorCutter(sector_grad=100, phase_grad=50, min_pings=3)
    out = []
    for k, a in enumerate(list(range(60, 80, 2)) + list(range(76, 60, -2))):  # sweep and back
        out += cut.feed(ping(k * MS, a))
    assert len(out) == 1 and out[0].n_pings == 10  # the reversal ends the first sweep
    assert cut.feed(Ping(100 * MS, 62, 222, np.zeros(0, dtype=np.uint8))) == []
    assert cut.dropped_empty == 1
    assert cut.feed(ping(1 * MS, 64)) == [] and cut.dropped_backwards == 1
    out = cut.feed(ping(200 * MS, 60, n=16))  # new settings: the sweep back ends here
    assert len(out) == 1 and out[0].n_pings == 8
    assert cut.flush() == []  # a single ping is too few for a sector
    with pytest.raises(ValueError):
        SectorCutter(sector_grad=0)


def test_pose_track_interpolates_across_pi_and_deskews() -> None:
    tr = PoseTrack()
    tr.append(0, (0.0, 0.0, math.pi - 0.1))
    tr.append(1000 * MS, (1.0, 2.0, -math.pi + 0.1))
    p = tr.at([500 * MS, -5, 2000 * MS])
    np.testing.assert_allclose(p[0], [0.5, 1.0, math.pi], atol=1e-12)  # the short way round
    np.testing.assert_allclose(p[1], [0.0, 0.0, math.pi - 0.1])  # clamped at the ends
    np.testing.assert_allclose(p[2], [1.0, 2.0, -math.pi + 0.1])
    d = relative_poses([[1.0, 1.0, 0.5]], [1.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(d[0], [1.0, 0.0, 0.5 - math.pi / 2], atol=1e-12)
    tr.truncate_after(500 * MS)
    assert len(tr) == 1
    with pytest.raises(ValueError):
        tr.append(-1, (0, 0, 0))


def test_deskew_with_the_true_motion_recovers_a_wall_seen_while_moving() -> None:
    """A vehicle at 0.5 m/s sweeps 100 grad towards the end wall of a rectangle; de-skewed with
    its true poses, the fitted wall is the true one at the reference pose; not de-skewed, it is
    off by centimetres and a degree."""
    pool = PoolMap.rectangle(25.0, 7.0)
    cfg = SonarSimConfig(range_m=15.0, step_grad=2)
    sim = SonarSimulator(pool, cfg, SonarMount(), rng=np.random.default_rng(3))
    v = 0.5

    def pose(t_ns: int) -> VehiclePose:
        return VehiclePose(15.0 + v * t_ns * 1e-9, 3.5, 0.0, 1.0)

    angles = list(range(350, 400, 2)) + list(range(0, 50, 2))  # ±45° about straight ahead
    scan = Scan.from_pings(sim.sweep(pose, 0, angles), "sector")
    t_ref = int(scan.t_ns[scan.n_pings // 2])
    poses = np.array([[pose(int(t)).x_m, 3.5, 0.0] for t in scan.t_ns])
    dk = relative_poses(poses, [pose(t_ref).x_m, 3.5, 0.0])
    lines = LineConfig(max_gap_m=1.5, min_inliers=10)
    ext = extract_features(scan, SonarMount(), lines, deskew=dk)
    ext0 = extract_features(scan, SonarMount(), lines)
    true_d = 25.0 - pose(t_ref).x_m
    wall = min(ext.walls, key=lambda w: abs(w.normal_rad))
    wall0 = min(ext0.walls, key=lambda w: abs(w.normal_rad))
    assert abs(wall.distance_m - true_d) < 0.03 and abs(wall.normal_rad) < math.radians(0.5)
    assert abs(wall0.normal_rad) > math.radians(1.0) or abs(wall0.distance_m - true_d) > 0.05
    dt = (scan.t_ns - t_ref) * 1e-9
    np.testing.assert_allclose(deskew_velocity(dk, dt, 0.0), [v, 0.0], atol=1e-9)


def test_wall_velocity_sensitivity_predicts_the_skew() -> None:
    """z(v0) ≈ z_true + G (v0 − v): a wall de-skewed with the wrong velocity moves as G says."""
    yaw, n = 0.3, 40
    t = np.linspace(-1.0, 1.0, n)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    vel = rot @ np.array([0.3, 0.0])
    pos = t[:, None] * vel[None, :]
    b = np.radians(np.linspace(-40, 40, n))
    nrm = rot @ np.array([1.0, 0.0])
    ranges = (10.0 - pos @ nrm) / np.cos(b)
    q = np.stack([ranges * np.cos(b), ranges * np.sin(b)], -1)  # each ping's own body frame
    dk = relative_poses(np.column_stack([pos, np.full(n, yaw)]), [0.0, 0.0, yaw])
    z_true = np.array(fit_line_tls(dk[:, :2] + q)[:2])
    z_none = np.array(fit_line_tls(q)[:2])  # de-skewed with v0 = 0
    G = wall_velocity_sensitivity(q, t, yaw)
    assert G is not None
    pred = z_true + G @ (np.zeros(2) - vel)
    assert abs(pred[0] - z_none[0]) < 0.01 and abs(pred[1] - z_none[1]) < 1e-3
    assert abs(z_none[1] - z_true[1]) > 0.02  # the skew is real (over a degree)
    assert wall_velocity_sensitivity(q[:2], t[:2], yaw) is None


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_fusion_models_analytic_jacobians_and_particles() -> None:
    rng = np.random.default_rng(0)
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW, State.VX, State.VY]] = [10.0, 2.0, 0.4, 0.2, -0.1]
    base = WallLine.from_segment([0.0, 0.0], [25.0, 0.0])
    models = [DeskewedWall(base, rng.normal(size=(2, 2)), np.array([0.25, 0.05])),
              EchoOnWall(base.normal_rad, base.distance_m, np.array([1.5, -2.5]))]
    for m in models:
        np.testing.assert_allclose(m.jacobian(x), numeric_jacobian(m.h, x), atol=1e-6)
        X = x + 0.1 * rng.normal(size=(5, DIM))
        np.testing.assert_allclose(m.h(X), np.stack([m.h(xi) for xi in X]), atol=1e-12)
        assert m.log_likelihood(m.h(x), np.eye(m.dim) * 0.01, X).shape == (5,)
    # An echo exactly on the wall gives 0; 10 cm inside gives −0.1.
    e = EchoOnWall(base.normal_rad, base.distance_m, np.array([0.0, -2.0]))
    x2 = np.zeros(DIM)
    x2[[State.X, State.Y]] = [5.0, 2.0]
    assert e.h(x2)[0] == pytest.approx(0.0, abs=1e-12)
    x2[State.Y] = 2.1
    assert e.h(x2)[0] == pytest.approx(-0.1, abs=1e-12)
    with pytest.raises(ValueError):
        DeskewedWall(base, np.ones((3, 3)), np.zeros(2))
    assert range_settings(15.0).number_of_samples == 1200  # the scenario's sonar
