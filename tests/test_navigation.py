"""The navigation pipeline end to end on simulated vehicles: EKF and particle filter with the same
accuracy bounds, outliers rejected by the gate, the symmetric pool resolved by the heading prior,
a delayed measurement applied by rewinding equals one on time, bad input counted and survived.

Every run is a fixed seed of ``navfilter.runtime.vehiclesim`` (deterministic). The bounds are
about twice what the runs reach, so that they catch a regression without being tuned to one
seed's noise; the Monte Carlo figures are in ``bench/navigation.py``.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
import pytest

from imu.decode import AttitudeSample, DepthSample, ImuSample
from navfilter.core.association import AssociationConfig
from navfilter.core.measurement import Measurement, WallLine
from navfilter.core.motion import ImuMotionNoise
from navfilter.core.state import State, is_symmetric_pd
from navfilter.fusion.metrics import error_stats
from navfilter.fusion.pipeline import NavigationPipeline, PipelineConfig, RunResult
from navfilter.runtime.vehiclesim import (
    POOL_25X7,
    SimulatedRun,
    get_scenario,
    simulate_run,
)
from sonar.ping import Ping
from sonar.poolmap import PoolMap

NS = 1_000_000_000
NOISE = ImuMotionNoise(gyro_sigma_rad_s=math.radians(1.0), accel_bias_walk=2e-4,
                       velocity_walk_mps_sqrt_s=0.005, damping_per_s=0.0)
"""The motion noise of bench/navigation.py (its docstring says why)."""


@lru_cache(maxsize=4)
def static_run(seed: int = 0, duration_s: float = 30.0) -> SimulatedRun:
    return simulate_run("static", seed, duration_s=duration_s)


def make(kind: str, run: SimulatedRun, pool: PoolMap | None = None) -> NavigationPipeline:
    sc = run.scenario
    p = sc.pool if pool is None else pool
    if kind == "pf":
        cfg = PipelineConfig.for_particle_filter(p, mount=sc.mount,
                                                 map_heading_rad=sc.map_heading_rad)
        return NavigationPipeline.with_particle_filter(cfg, 5000, np.random.default_rng(run.seed),
                                                       NOISE, range_m=sc.sonar.range_m)
    mode = "echoes" if kind == "ekf-echoes" else "walls"
    cfg = PipelineConfig(p, mount=sc.mount, map_heading_rad=sc.map_heading_rad, ekf_sonar=mode,
                         echo_stride=3, echo_sigma_m=0.06)
    return NavigationPipeline.with_ekf(cfg, NOISE)


def accuracy(run: SimulatedRun, res: RunResult, from_s: float) -> tuple[float, float, float]:
    """(RMSE, max error, yaw RMSE in degrees) of the fixed outputs from ``from_s`` on."""
    sel = res.fixed & (res.t_ns >= from_s * NS)
    truth = np.array([run.truth_xy_yaw(int(t)) for t in res.t_ns[sel]]).reshape(-1, 3)
    s = error_stats(res.x[sel, :2], truth[:, :2], res.x[sel, State.YAW], truth[:, 2])
    assert s.n > 10, f"only {s.n} fixed outputs after {from_s} s"
    return s.rmse_m, s.max_m, math.degrees(s.yaw_rmse_rad)


def assert_sane(res: RunResult) -> None:
    """Every output finite with a symmetric positive-definite covariance."""
    assert res.n > 0
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.P))
    for k in range(0, res.n, max(1, res.n // 200)):
        assert is_symmetric_pd(res.P[k]), f"output {k} at {res.t_ns[k]} ns: P not SPD"


# ------------------------------------------------------------------------------------------
# Accuracy: the same bounds for every filter
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ekf", "pf"])
def test_static_accuracy_same_bounds(kind: str) -> None:
    """30 s at the paper's pose (21, 3): fixed within 6 s, then from 15 s on RMSE < 0.2 m,
    max < 0.45 m, yaw RMSE < 0.5° over the fixed outputs, fixed at least 40 % of that time
    (measured: EKF 0.128 m / 0.266 m / 0.11°, PF 0.116 m / 0.239 m / 0.12°, fixed 100 % and
    56 %; the particle filter withholds its fix while its cloud is spread along the pool)."""
    run = static_run()
    res = make(kind, run).run(run.events)
    assert_sane(res)
    assert res.first_fix_t_ns is not None and res.first_fix_t_ns < 6 * NS
    rmse, worst, yaw = accuracy(run, res, 15.0)
    assert rmse < 0.2 and worst < 0.45 and yaw < 0.5, (kind, rmse, worst, yaw)
    late = res.t_ns >= 15 * NS
    assert res.fixed[late].mean() > 0.4
    assert res.counters["resets"] == 0 and res.counters["invalid_belief"] == 0


@pytest.mark.parametrize("kind", ["ekf", "pf"])
def test_lawnmower_accuracy_same_bounds(kind: str) -> None:
    """50 s of the lawnmower at 0.3 m/s (starting from rest), seed 1: from 30 s on RMSE < 0.2 m,
    max < 0.4 m, yaw RMSE < 0.5°; no reset (measured: EKF 0.091 m / 0.202 m / 0.10°, PF
    0.052 m / 0.138 m / 0.11°).

    Not every seed is this good, and that is measured, not hidden: bench/navigation.py counts
    the runs over 20 seeds per scenario (the per-ping echo EKF is not in this test: it still
    loses the along-pool position on some seeds)."""
    run = simulate_run("lawnmower", 1, duration_s=50.0)
    res = make(kind, run).run(run.events)
    assert_sane(res)
    rmse, worst, yaw = accuracy(run, res, 30.0)
    assert rmse < 0.2 and worst < 0.4 and yaw < 0.5, (kind, rmse, worst, yaw)
    assert res.counters["resets"] == 0


# ------------------------------------------------------------------------------------------
# Outliers
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ekf", "ekf-echoes"])
def test_unmapped_wall_and_multipath_ghosts_are_rejected(kind: str) -> None:
    """The simulated pool has a 1.5 m panel 2.5 m from the vehicle that the map does not have
    (a false wall), and the simulator's multipath ghosts are on: the gates keep them out
    (counted) and the accuracy bound still holds.

    The particle filter is not in this test: it has no gate on echoes (its likelihood field's
    uniform term is its only defence) and with this panel it loses its heading (measured: yaw
    errors of 15–30° and the cloud leaving the pool on seeds 0–2), a known limitation."""
    panel = np.array([[[22.0, 5.5], [23.5, 5.5]]])
    sim_pool = PoolMap(POOL_25X7.polygon_m, panel)
    sc = dataclasses.replace(get_scenario("static"), pool=sim_pool, name="static-panel")
    run = simulate_run(sc, 1, duration_s=30.0)
    res = make(kind, run, pool=POOL_25X7).run(run.events)
    assert_sane(res)
    rmse, worst, yaw = accuracy(run, res, 15.0)
    # Measured: EKF 0.162 m / 0.364 m / 0.15°, echo EKF 0.113 m / 0.352 m / 0.23°.
    assert rmse < 0.2 and worst < 0.45 and yaw < 0.5, (kind, rmse, worst, yaw)
    c = res.counters
    assert c["features_rejected"] + c["updates_rejected"] > 0
    assert all(r.accepted for r in res.reports if r.landmark_id == "compass")


def test_ghost_wall_measurement_rejected_by_the_gate() -> None:
    """A wall measurement 1 m off the map (an outlier that passed association) is rejected by the
    estimator's NIS gate through the pipeline; a consistent one at the same time is accepted."""
    run = static_run()
    pl = make("ekf", run)
    events = [e for e in run.events if e.t_ns < 12 * NS]
    for e in events:
        pl.step(e)
    pl.flush()
    b = pl.belief()
    assert b is not None and pl.fixed
    wall = WallLine.from_segment(POOL_25X7.walls[0].p0, POOL_25X7.walls[0].p1)
    t = events[-1].t_ns + 1
    R = np.diag([0.02**2, math.radians(1.0) ** 2])
    good = Measurement(t, wall.h(b.x), R, wall, "wall:0", 11.6)
    ghost = Measurement(t + 1, wall.h(b.x) + np.array([1.0, 0.0]), R, wall, "wall:0", 11.6)
    outs = pl.step(ghost) + pl.step(good) + pl.flush()
    reports = [r for o in outs for r in o.reports if r.landmark_id == "wall:0"]
    assert [r.accepted for r in sorted(reports, key=lambda r: r.t_ns)] == [True, False]
    assert pl.counters.updates_rejected >= 1


# ------------------------------------------------------------------------------------------
# The rectangle's 180° twin
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("flip", [False, True])
def test_symmetric_pool_resolved_by_the_heading_prior(flip: bool) -> None:
    """At (21, 3, 0°) the rectangle looks exactly as at its twin (4, 4, 180°). With the compass
    the pipeline fixes on the truth; with a compass that is 180° off it fixes on the twin: the
    choice is the heading prior's, never a silent flip."""
    sc = get_scenario("static")
    if flip:
        sc = dataclasses.replace(sc, compass_offset_rad=math.pi + math.radians(3.0))
    run = simulate_run(sc, 2, duration_s=12.0)
    res = make("ekf", run).run(run.events)
    assert res.first_fix_t_ns is not None
    k = int(np.flatnonzero(res.fixed)[-1])
    x = res.x[k]
    want = (4.0, 4.0, math.pi) if flip else (21.0, 3.0, 0.0)
    assert math.hypot(x[0] - want[0], x[1] - want[1]) < 0.5
    assert abs(math.remainder(x[State.YAW] - want[2], 2 * math.pi)) < math.radians(3)


# ------------------------------------------------------------------------------------------
# Delayed measurements
# ------------------------------------------------------------------------------------------


def test_delayed_measurement_by_rewind_equals_on_time_to_1e9() -> None:
    """The autopilot streams of 12 s plus one wall measurement at 6 s: given on time, or 1.5 s
    late (applied by rewinding the history and replaying the stored inputs), the estimates after
    its arrival agree to 1e-9. (No pings: their processing after 6 s would itself use the
    estimate, which legitimately differs until the late measurement arrives.)"""
    run = static_run()
    events = [e for e in run.events if not isinstance(e, Ping) and e.t_ns < 12 * NS]
    wall = WallLine.from_segment(POOL_25X7.walls[0].p0, POOL_25X7.walls[0].p1)
    t_m = 6 * NS + 12345
    m = Measurement(t_m, np.array([3.0, -math.pi / 2]), np.diag([0.05**2, 0.01**2]), wall,
                    "wall:0", math.inf)

    def run_with(insert_at_ns: int) -> RunResult:
        ev = sorted(events, key=lambda e: e.t_ns)
        k = next(i for i, e in enumerate(ev) if e.t_ns > insert_at_ns)
        return make("ekf", run).run(ev[:k] + [m] + ev[k:])

    on_time = run_with(t_m)
    late = run_with(t_m + 1_500_000_000)
    assert late.counters["late_applied"] == 1 and on_time.counters["late_applied"] == 0
    sel_a = on_time.t_ns > t_m + 1_600_000_000
    sel_b = late.t_ns > t_m + 1_600_000_000
    np.testing.assert_array_equal(on_time.t_ns[sel_a], late.t_ns[sel_b])
    np.testing.assert_allclose(late.x[sel_b], on_time.x[sel_a], rtol=0, atol=1e-9)
    np.testing.assert_allclose(late.P[sel_b], on_time.P[sel_a], rtol=0, atol=1e-9)
    # The measurement moved the estimate: without it the result differs.
    none = make("ekf", run).run(events)
    assert np.max(np.abs(none.x[-1] - on_time.x[-1])) > 1e-3


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------


def corrupt(run: SimulatedRun) -> list[object]:
    """The run's events with NaN fields, time going backwards, a 3 s IMU gap, a turn with no
    walls (all pings blank for 11 s), absurd accelerations and junk objects."""
    out: list[object] = []
    for e in run.events:
        t = e.t_ns
        if isinstance(e, ImuSample) and 14 * NS <= t < 17 * NS:
            continue  # the IMU gap
        if isinstance(e, Ping) and 30 * NS <= t < 41 * NS:
            e = dataclasses.replace(e, intensities=np.zeros_like(e.intensities))
        out.append(e)
        if isinstance(e, ImuSample) and t % 97 == 0:
            out.append(ImuSample(t + 1, np.array([np.nan, 0.0, -9.8]), np.zeros(3)))
        if isinstance(e, AttitudeSample) and t % 89 == 0:
            out.append(dataclasses.replace(e, t_ns=t + 1, yaw_rad=float("nan")))
            out.append(dataclasses.replace(e, t_ns=t - 2 * NS))  # 2 s in the past
        if isinstance(e, ImuSample) and t % 113 == 0:
            out.append(ImuSample(t + 2, np.array([500.0, 0.0, -9.8]), np.zeros(3)))
            out.append(dataclasses.replace(e, t_ns=t - 2 * NS))  # an input 2 s late: dropped
        if isinstance(e, DepthSample) and t % 7 == 0:
            out.append(DepthSample(t + 1, float("inf")))
    out += [object(), "junk", None]
    return out


@pytest.mark.parametrize("midpoint, lag_ms", [(True, 0.0), (False, 10.0)])
def test_a_starting_turn_does_not_lag_the_yaw(midpoint: bool, lag_ms: float) -> None:
    """A turn that starts at 0.2 rad/s² for 2 s, IMU at 50 Hz, no compass after the first
    sample: the dead-reckoned yaw is 0.4 rad. Held at each sample (a zero-order hold) the rate
    leaves it ψ̇ Δt / 2 = 4 mrad behind (10 ms at 0.4 rad/s); held at the extrapolated midpoint,
    within 0.2 mrad (the first step only)."""
    alpha, dt_ns = 0.2, NS // 50
    cfg = PipelineConfig(POOL_25X7, compass_period_s=1000.0, gyro_bias=None,
                         input_midpoint=midpoint)
    pl = NavigationPipeline.with_ekf(cfg, NOISE)
    events: list[object] = [AttitudeSample(0, 0.0, 0.0, 0.0)]
    for k in range(1, 101):
        t = k * dt_ns
        events.append(ImuSample(t, np.array([0.0, 0.0, -9.80665]),
                                np.array([0.0, 0.0, alpha * t / NS])))
    pl.run(events)
    b = pl.belief()
    assert b is not None and b.t_ns == 100 * dt_ns
    yaw_true = 0.5 * alpha * 2.0**2
    rate = alpha * 2.0
    assert abs(b.x[State.YAW] - (yaw_true - rate * lag_ms * 1e-3)) < 2e-4, b.x[State.YAW]


@pytest.mark.parametrize("kind", ["ekf", "pf"])
def test_bad_input_counted_and_survived(kind: str) -> None:
    run = static_run(3, duration_s=55.0)
    pl = make(kind, run)
    res = pl.run(corrupt(run))
    assert_sane(res)
    c = res.counters
    assert c["nonfinite"] > 10 and c["unknown"] == 3 and c["late"] > 0
    assert c["absurd_input"] > 0 and c["input_gaps"] >= 1
    assert c["invalid_belief"] == 0
    # Still on the truth at the end (after the blank turn and the gap).
    rmse, worst, _ = accuracy(run, res, 45.0)
    assert rmse < 0.3 and worst < 0.8, (kind, rmse, worst)


def test_time_jump_dropped_then_accepted() -> None:
    """One event an hour ahead is dropped (a bad clock); a stream that really moves on is
    accepted after time_jump_accept events and the pipeline restarts (counted)."""
    run = static_run()
    events = [e for e in run.events if e.t_ns < 8 * NS]
    pl = make("ekf", run)
    for e in events:
        pl.step(e)
    hour = 3600 * NS
    bad = dataclasses.replace(next(e for e in events if isinstance(e, DepthSample)),
                              t_ns=events[-1].t_ns + hour)
    assert pl.step(bad) == [] and pl.counters.time_jumps == 1
    later = [dataclasses.replace(e, t_ns=e.t_ns + hour) for e in events
             if not isinstance(e, Ping)][:200]
    for e in later:
        pl.step(e)
    assert pl.counters.time_jumps == pl.config.time_jump_accept - 1  # the last one is taken
    assert pl.started and pl.belief() is not None
    b = pl.belief()
    assert b is not None and b.t_ns > hour


# ------------------------------------------------------------------------------------------
# First fix of a moving vehicle: the velocity from the fix window's walls
# ------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def lpool_run_9() -> SimulatedRun:
    return simulate_run("l-pool", 9, duration_s=45.0)


def test_kinematic_first_fix_moving_vehicle_lpool() -> None:
    """L-pool seed 9: the vehicle is at 0.3 m/s when it first fixes and its dead-reckoned velocity
    is 0.3–0.4 m/s off. The kinematic fix (the window's walls at their own times, velocity-coupled)
    gives a velocity within 3σ of the truth 1 s after the fix and the run never resets; the
    rotation-only fix that keeps the dead-reckoned velocity, without the relinearised de-skew,
    re-initialised twice here (RMSE from 25 s: 1.46 m against 0.12 m)."""
    run = lpool_run_9()
    out = {}
    for motion in ("kinematic", "rotation"):
        pl = make("ekf", run)
        pl.config = dataclasses.replace(pl.config, fix_motion=motion, deskew_iterations=0)
        out[motion] = pl.run(run.events)
    res = out["kinematic"]
    assert_sane(res)
    assert res.counters["resets"] == 0
    rmse, _, yaw = accuracy(run, res, 25.0)
    assert rmse < 0.25 and yaw < 0.5
    assert rmse < 0.5 * accuracy(run, out["rotation"], 25.0)[0]
    i = int(np.argmax(res.fixed))
    j = int(np.searchsorted(res.t_ns, res.t_ns[i] + NS))
    k = run.truth.kinematics(int(res.t_ns[j]))
    dv = res.x[j, [State.VX, State.VY]] - np.array([k.vx_mps, k.vy_mps])
    sv = np.sqrt(np.diag(res.P[j])[[State.VX, State.VY]])
    assert np.all(np.abs(dv) < 3.0 * sv), (dv, sv)
    assert np.all(np.abs(dv) < 0.3)


def test_relinearised_deskew_keeps_a_moving_first_fix_lpool() -> None:
    """The same run with the rotation-only fix: after it the velocity is 0.3–0.6 m/s off
    and the first sectors, de-skewed with it, give walls bent by up to 25° that the first-order
    velocity coupling cannot explain. De-skewed again with the velocity their update implies
    (``deskew_iterations``), the run is lost once instead of twice and back on track sooner:
    RMSE from 30 s 0.14 m, without 1.55 m. Run with the constant noise floors and the 0.997
    association gate it was written with: with the default motion floors
    (``floor_settled_velocity_sigma_mps``) and the 0.9999 gate, the run without the
    relinearisation is lost once too (RMSE 0.31 m; with it 0.17 m)."""
    run = lpool_run_9()
    out = {}
    for iterations in (2, 0):
        pl = make("ekf", run)
        pl.config = dataclasses.replace(pl.config, fix_motion="rotation",
                                        deskew_iterations=iterations,
                                        floor_settled_velocity_sigma_mps=0.0,
                                        association=AssociationConfig())
        out[iterations] = pl.run(run.events)
    res = out[2]
    assert_sane(res)
    assert res.counters["relinearised"] > 0 and out[0].counters["relinearised"] == 0
    assert res.counters["resets"] < out[0].counters["resets"]
    rmse, _, yaw = accuracy(run, res, 30.0)
    assert rmse < 0.3 and yaw < 0.5
    assert rmse < 0.2 * accuracy(run, out[0], 30.0)[0]


def test_fix_motion_config_checked() -> None:
    with pytest.raises(ValueError, match="fix_motion"):
        PipelineConfig(POOL_25X7, fix_motion="translation")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fix_iterations"):
        PipelineConfig(POOL_25X7, fix_iterations=-1)
    with pytest.raises(ValueError, match="deskew_iterations"):
        PipelineConfig(POOL_25X7, deskew_iterations=-1)


def _wall_errors(run: SimulatedRun, **kw: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle (rad) and distance (m) errors of the EKF's extracted walls after 30 s against the
    map's walls seen from the true pose at each sector's reference time."""
    sc = run.scenario
    cfg = PipelineConfig(sc.pool, mount=sc.mount, map_heading_rad=sc.map_heading_rad, **kw)
    pl = NavigationPipeline.with_ekf(cfg, NOISE)
    seen: list[tuple[int, object]] = []
    for ev in run.events:
        pl.step(ev)
        if pl.extractions and (not seen or pl.extractions[-1][0] != seen[-1][0]):
            seen.append(pl.extractions[-1])
    pl.flush()
    err = []
    for t, ext in seen:
        if t < 30 * NS:
            continue
        x, y, yaw = run.truth_xy_yaw(int(t))
        for w in ext.walls:  # type: ignore[attr-defined]
            for mw in sc.pool.walls:
                line = mw.line.in_body((x, y), yaw)
                ea = math.remainder(w.normal_rad - line.normal_rad, 2 * math.pi)
                ed = w.distance_m - line.distance_m
                if abs(ea) < math.radians(5.0) and abs(ed) < 0.3:
                    err.append((ea, ed))
    e = np.array(err)
    return e[:, 0], e[:, 1]


def test_incidence_correction_straightens_the_lpool_walls() -> None:
    """The small L-pool's walls are seen obliquely from one side: uncorrected, the short
    oblique echoes tilt them and the normal-incidence ones push them out. Seeds 0–2, walls after
    30 s: with the correction the walls' rms angle error is at least a tenth smaller and their
    mean distance error under 0.6 cm, against over 0.75 cm without (measured: rms 0.77° /
    0.97°, mean +0.45 / +0.91 cm; each filter run follows its own estimate, hence the margins)."""
    runs = [simulate_run("l-pool", s) for s in range(3)]
    on = [_wall_errors(r) for r in runs]
    off = [_wall_errors(r, echo_normal_bias_m=0.0, echo_shortening_m=0.0) for r in runs]
    a_on, d_on = (np.concatenate(v) for v in zip(*on, strict=True))
    a_off, d_off = (np.concatenate(v) for v in zip(*off, strict=True))
    rms_on, rms_off = (math.degrees(float(np.sqrt(np.mean(a**2)))) for a in (a_on, a_off))
    assert len(a_on) > 100 and len(a_off) > 100
    assert rms_on < 0.9 * rms_off, (rms_on, rms_off)
    assert abs(float(d_on.mean())) < 0.006 and float(d_off.mean()) > 0.0075, (d_on.mean(),
                                                                              d_off.mean())


def test_echo_range_correction_config_checked() -> None:
    with pytest.raises(ValueError, match="echo_normal_bias_m"):
        PipelineConfig(POOL_25X7, echo_normal_bias_m=math.nan)
    with pytest.raises(ValueError, match="echo_shortening_m"):
        PipelineConfig(POOL_25X7, echo_shortening_m=-0.01)
    with pytest.raises(ValueError, match="echo_shortening_full_range_m"):
        PipelineConfig(POOL_25X7, echo_shortening_full_range_m=0.0)
    with pytest.raises(ValueError, match="echo_range_gate_m"):
        PipelineConfig(POOL_25X7, echo_range_gate_m=0.0)


def test_a_lost_particle_filter_restarts_its_velocity_and_bias_from_the_priors() -> None:
    """A cloud that runs off (here made to: every particle at +2 m/s with a −0.09 m/s² bias on
    the still vehicle, at 20 s) is, once lost (it leaves the pool), re-initialised globally
    with the velocity and the accelerometer bias from the priors, as at the start, not with the
    values that lost it (kept, they ran kidnap seed 1 off again through four resets). Measured:
    lost at 38.4 s, |vx| ≤ 0.15 m/s and |b_ax| ≤ 0.011 m/s² over the 2 s after the reset, where
    the lost cloud had 3 m/s. (This cloud did not relocate within the 20 s left: it ran off again
    from 48 s; kidnap seed 1 relocated at 31.8 s.)"""
    run = static_run(0, 60.0)
    pl = make("pf", run)
    events = list(run.events)
    split = next(i for i, ev in enumerate(events) if ev.t_ns >= 20 * NS)
    for ev in events[:split]:
        pl.step(ev)
    est = pl.estimator
    x = est.particles
    x[:, State.VX], x[:, State.BAX] = 2.0, -0.09
    est.set_particles(x, est.log_weights)
    out: list = []
    reset_ns = None
    for ev in events[split:]:
        out += pl.step(ev)
        if reset_ns is None and pl.counters.resets:
            reset_ns = ev.t_ns
    assert reset_ns is not None
    before = [o for o in out if reset_ns - 2 * NS <= o.t_ns < reset_ns]
    after = [o for o in out if reset_ns < o.t_ns <= reset_ns + 2 * NS]
    assert before and min(o.belief.x[State.VX] for o in before) > 1.5
    assert after and all(abs(o.belief.x[State.VX]) < 0.2 and abs(o.belief.x[State.BAX]) < 0.03
                         for o in after)
