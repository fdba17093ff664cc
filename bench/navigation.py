"""Navigation benchmark: Monte Carlo runs of the whole-vehicle scenarios, EKF and PF side by side.

For every scenario (``navfilter.runtime.vehiclesim``: static, lawnmower, l-pool, rotated-map,
kidnap) and seed, the run's events are simulated once and fed to both pipelines
(:class:`navfilter.fusion.pipeline.NavigationPipeline` around an EKF and a particle filter). Per
scenario and filter it prints, pooled over the seeds:

- horizontal RMSE, p95 and max, and the yaw RMSE, after the first fix ("all") and in steady state
  (``t ≥ --steady-s``), pooled over the seeds (a few divergent runs dominate it), plus the median
  of the per-run steady RMSE and how many runs reach 0.10 m;
- mean NEES of the pose ``(x, y, ψ)`` (3 dof) and the share of evaluation times whose average over
  the seeds lies in the χ² 95 % band for that many seeds (the band is printed); each output is
  compared with the truth at its own time; for the kidnap, as for its steady RMSE, the 25 s after
  the jump are left out;
- RMSE / PCRLB: the steady-state RMSE over the bound's RMS position error at the same times
  (:mod:`navfilter.fusion.pcrlb` along the true trajectory, the same sensors);
- time to first fix (median and worst over the seeds), runs that never fixed, diverged runs
  (final error > 1 m), resets; for the kidnap the time after the jump until the error stays below
  0.3 m, in sonar turns;
- runtime per run and the multiple of real time;
- what the NEES is made of: per state (x, y, ψ, vx, vy), the mean of ``(error / σ)²`` over the
  steady times (1 when the filter's σ of that state is honest, below 1 when it is too wide).

"EKF" is the EKF on the walls the robust extractor fits on 100-grad sectors (de-skewed,
velocity-coupled; the default kinematic first fix: the fix window's walls at their own times give
the velocity too); "EKFr" the same with the rotation-only first fix (``fix_motion="rotation"``,
the default until the relinearised de-skew: it keeps the dead-reckoned velocity);
"EKFe" the EKF on each ping's echo, matched to the wall the map predicts
(``ekf_sonar="echoes"``, every third ping); "PF" the particle filter (5 000 particles) on the
per-beam echoes of 20-grad sectors, weighed by the tracking likelihood once its cloud is calm
(:mod:`navfilter.core.pf`, "Tracking likelihood").

The speeds: EKF predict+update steps per second, particle-filter update time at 2 000 and
10 000 particles (with either field), and the whole pipeline on the simulated lawnmower with
5 000 particles as a multiple of real time, alone in this process (lawnmower seed 0, median of
3) and as the Monte Carlo's workers ran it (they share the cores and caches). The ones alone are
measured first, before the Monte Carlo: after minutes of both cores saturated this shared host
runs slower for a while (the same EKF pipeline alone measured 106× at the end of one run of
this bench and 59× at the end of the next), which would measure the host, not the code.

    .venv/bin/python bench/navigation.py --seeds 20 --workers 2
    .venv/bin/python bench/navigation.py --seeds 2 --scenarios static lawnmower   # quick look

Both filters' motion-model noise below is :class:`navfilter.core.motion.ImuMotionNoise` derived from
the simulated autopilot (``imu.sim`` defaults): the accelerometer's white noise (0.03 m/s² per
50 Hz sample); a velocity walk for the one unmodelled acceleration the simulator has, the attitude
error leaking gravity into the levelled horizontal (``g σ_tilt`` = 9.81 · 0.1° = 0.017 m/s² white
at the 25 Hz attitude rate: density ``(g σ_tilt)² T_att``, so ``g σ_tilt √T_att`` = 0.0034 m/s/√s);
the gyro's white noise (0.15 °/s per sample: the pipeline removes the gyro's heading-rate bias,
:mod:`navfilter.fusion.gyrobias`, and the yaw errors show no residual of it); no velocity damping
(the accelerometer already measures drag, and a leak makes a cruising vehicle's estimate lag); a
small accelerometer-bias walk (the simulated bias is constant). The EKF is told the simulated
attitude yaw's compass noise (0.3°, white); the PF keeps the pipeline's default 0.5° (it allows for
a real autopilot's filtered yaw). The PCRLB keeps the noise the bench used before these were
derived (``BOUND_*``), so that RMSE / PCRLB stays comparable between versions.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from navfilter.core.ekf import EkfEstimator
from navfilter.core.measurement import Measurement, WallLine
from navfilter.core.motion import ImuDrivenPlanar, ImuMotionNoise, MotionInput
from navfilter.core.pf import ParticleEstimator
from navfilter.core.state import DIM, Belief, State
from navfilter.fusion.deskew import SectorCutter
from navfilter.fusion.metrics import chi2_band, horizontal_errors, nees, recovery_time
from navfilter.fusion.pcrlb import TruthSensors, pcrlb_along, scenario_steps
from navfilter.fusion.pipeline import NavigationPipeline, PipelineConfig, RunResult
from navfilter.runtime.vehiclesim import KIDNAP_AT_S, SimulatedRun, get_scenario, simulate_run
from sonar.geometry import wrap_angle

SCENARIOS = ("static", "lawnmower", "l-pool", "rotated-map", "kidnap")
FILTERS = ("EKF", "EKFr", "EKFe", "PF")
"""EKF on sector walls (the extractor path), EKF on per-ping echoes, particle filter."""
NS = 1_000_000_000
EVAL_STEP_NS = 500_000_000
POSE = [State.X, State.Y, State.YAW]
BOUND_WALL_SIGMA_M = 0.015
"""The PCRLB's wall-distance noise floor: the sensor as issue 3 first modelled it, kept fixed as the
yardstick (the pipeline's own floor, ``PipelineConfig.wall_sigma_m``, is a tuning and may be larger)."""
BOUND_MIN_POINTS = 7
"""A wall counts in the bound when this many beams hit it first (the extractor's ``min_inliers``)."""
BOUND_WALL_SIGMA_RAD = math.radians(0.8)
"""The PCRLB's wall-angle floor, kept as the yardstick (``PipelineConfig.wall_sigma_rad`` until the
along-wall floor ``wall_end_sigma_m`` took over most of it)."""
BOUND_COMPASS_SIGMA_RAD = math.radians(0.5)
"""The PCRLB's compass noise, kept as the yardstick (the pipeline's default)."""
SIM_COMPASS_SIGMA_RAD = math.radians(0.3)
"""The simulated attitude yaw's white noise (``imu.sim.ImuSimConfig.attitude_yaw_noise_rad``)."""
_G_SIGMA_TILT = 9.80665 * math.radians(0.1)
"""Gravity leaked into the levelled horizontal by the simulated roll/pitch noise (m/s², white)."""


def motion_noise() -> ImuMotionNoise:
    """The motion model's noise for the simulated autopilot (module docstring)."""
    return ImuMotionNoise(gyro_sigma_rad_s=math.radians(0.15), accel_bias_walk=2e-4,
                          velocity_walk_mps_sqrt_s=_G_SIGMA_TILT * math.sqrt(1.0 / 25.0),
                          damping_per_s=0.0)


def bound_motion_noise() -> ImuMotionNoise:
    """The PCRLB's process noise: the bench's tuning before it was derived (kept as the yardstick)."""
    return ImuMotionNoise(gyro_sigma_rad_s=math.radians(0.3), accel_bias_walk=2e-4,
                          velocity_walk_mps_sqrt_s=0.005, damping_per_s=0.0)


def ekf_pipeline(run: SimulatedRun, sonar: Literal["walls", "echoes"] = "walls",
                 fix_motion: Literal["rotation", "kinematic"] = "kinematic") -> NavigationPipeline:
    sc = run.scenario
    cfg = PipelineConfig(sc.pool, mount=sc.mount, map_heading_rad=sc.map_heading_rad,
                         ekf_sonar=sonar, echo_stride=3, echo_sigma_m=0.06,
                         compass_sigma_rad=SIM_COMPASS_SIGMA_RAD,
                         fix_motion=fix_motion)
    return NavigationPipeline.with_ekf(cfg, motion_noise())


def ekf_rotation_pipeline(run: SimulatedRun) -> NavigationPipeline:
    """The EKF with the rotation-only first fix (PipelineConfig.fix_motion)."""
    return ekf_pipeline(run, fix_motion="rotation")


def ekf_echo_pipeline(run: SimulatedRun) -> NavigationPipeline:
    return ekf_pipeline(run, "echoes")


def pf_pipeline(run: SimulatedRun, n_particles: int = 5000) -> NavigationPipeline:
    sc = run.scenario
    cfg = PipelineConfig.for_particle_filter(sc.pool, mount=sc.mount,
                                             map_heading_rad=sc.map_heading_rad)
    return NavigationPipeline.with_particle_filter(
        cfg, n_particles, np.random.default_rng(run.seed), motion_noise(),
        range_m=sc.sonar.range_m)


CALIBRATED = (State.X, State.Y, State.YAW, State.VX, State.VY)
"""States whose normalised squared errors the bench reports one by one (1 on average when
the filter's σ of that state is honest)."""


@dataclass
class FilterRun:
    """What one filter did on one seed, on the evaluation grid."""

    t_ns: NDArray[np.int64]
    err_m: NDArray[np.float64]
    yaw_err_rad: NDArray[np.float64]
    nees: NDArray[np.float64]
    bound_m2: NDArray[np.float64]
    first_fix_s: float | None
    runtime_s: float
    duration_s: float
    resets: int
    recovery_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)
    z2: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, len(CALIBRATED))))
    """Per evaluation time, ``(e_j / σ_j)²`` for the states of :data:`CALIBRATED`."""


def _on_grid(res: RunResult, grid: NDArray[np.int64]
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """The latest fixed output at or before each grid time: ``(x, P, t_ns)`` with the output's own
    time (NaN state where there is none; ``t_ns`` is then the grid time)."""
    ok = res.fixed
    t = res.t_ns[ok]
    x, P = res.x[ok], res.P[ok]
    idx = np.searchsorted(t, grid, side="right") - 1
    have = idx >= 0
    xs = np.full((len(grid), DIM), np.nan)
    Ps = np.full((len(grid), DIM, DIM), np.nan)
    ts = grid.copy()
    xs[have], Ps[have], ts[have] = x[idx[have]], P[idx[have]], t[idx[have]]
    # An output older than 2 s is stale: the filter stopped reporting a fix.
    stale = np.zeros(len(grid), dtype=bool)
    stale[have] = grid[have] - t[idx[have]] > 2 * NS
    xs[stale] = np.nan
    return xs, Ps, ts


def evaluate(run: SimulatedRun, res: RunResult, runtime_s: float,
             bound: tuple[NDArray[np.int64], NDArray[np.float64]]) -> FilterRun:
    grid = np.arange(run.t0_ns + EVAL_STEP_NS, run.t1_ns, EVAL_STEP_NS, dtype=np.int64)
    xs, Ps, t_out = _on_grid(res, grid)
    # Each output is compared with the truth at its own time: the particle filter outputs every
    # 0.25 s, and against the grid time a 0.25 s old output of a vehicle turning at 14°/s is
    # 3.6° and, at 0.3 m/s, 7.5 cm off by age alone (its covariance does not claim the present).
    kin = [run.truth.kinematics(int(t)) for t in t_out]
    truth = np.array([[k.x_m, k.y_m, k.yaw_rad] for k in kin]).reshape(-1, 3)
    err = horizontal_errors(xs[:, :2], truth[:, :2])
    yaw_err = np.asarray(wrap_angle(xs[:, State.YAW] - truth[:, 2]))
    e3 = np.column_stack([xs[:, :2] - truth[:, :2], yaw_err])
    v = nees(e3, Ps[:, POSE][:, :, POSE], angular=(False, False, True))
    v[~np.isfinite(err)] = np.nan
    e5 = np.column_stack([e3, xs[:, State.VX] - [k.vx_mps for k in kin],
                          xs[:, State.VY] - [k.vy_mps for k in kin]])
    var = Ps[:, list(CALIBRATED), list(CALIBRATED)]
    z2 = e5**2 / var
    z2[~np.isfinite(err)] = np.nan
    bt, bB = bound
    bi = np.clip(np.searchsorted(bt, grid, side="right") - 1, 0, len(bt) - 1)
    bound_m2 = bB[bi, 0, 0] + bB[bi, 1, 1]
    ff = None if res.first_fix_t_ns is None else (res.first_fix_t_ns - run.t0_ns) / NS
    rec = None
    if run.truth.jumps_ns:
        rec = recovery_time(grid, np.where(np.isfinite(err), err, np.inf), 0.3,
                            int(run.truth.jumps_ns[0]))
    return FilterRun(grid, err, yaw_err, v, bound_m2, ff, runtime_s,
                     (run.t1_ns - run.t0_ns) / NS, int(res.counters.get("resets", 0)), rec,
                     res.counters, z2)


def scenario_bound(run: SimulatedRun) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    sc = run.scenario
    cfg = PipelineConfig(sc.pool, mount=sc.mount, map_heading_rad=sc.map_heading_rad)
    cut = SectorCutter(cfg.sector_grad, min_pings=3)
    sectors = [(s.t_ns, s.angle_grad) for p in run.pings for s in cut.feed(p)]
    sens = TruthSensors(sc.pool, sc.mount, sc.sonar.range_m, sc.map_heading_rad,
                        sc.compass_offset_rad, compass_period_s=cfg.compass_period_s,
                        compass_sigma_rad=BOUND_COMPASS_SIGMA_RAD, wall_sigma_m=BOUND_WALL_SIGMA_M,
                        wall_sigma_rad=BOUND_WALL_SIGMA_RAD, min_points=BOUND_MIN_POINTS)
    b0 = np.diag([4.0, 4.0, 0.01, 0.09, 0.09, 0.01, 0.0025, 0.0025, 4.0])
    tr = pcrlb_along(b0, ImuDrivenPlanar(bound_motion_noise()),
                     scenario_steps(run.truth, sens, run.t0_ns, run.t1_ns, sectors), run.t0_ns)
    return tr.t_ns, tr.B


def one_seed(job: tuple[str, int, float | None]) -> dict[str, FilterRun]:
    """Simulate one scenario for one seed and run both filters on the same events."""
    name, seed, duration = job
    run = simulate_run(name, seed, duration_s=duration)
    bound = scenario_bound(run)
    out: dict[str, FilterRun] = {}
    for label, make in (("EKF", ekf_pipeline), ("EKFr", ekf_rotation_pipeline),
                        ("EKFe", ekf_echo_pipeline), ("PF", pf_pipeline)):
        pl = make(run)
        t0 = time.perf_counter()
        res = pl.run(run.events)
        out[label] = evaluate(run, res, time.perf_counter() - t0, bound)
    return out


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "—" if v is None or not math.isfinite(v) else format(v, spec)


def summarise(name: str, label: str, runs: list[FilterRun], steady_s: float) -> None:
    err = np.concatenate([r.err_m for r in runs])
    yaw = np.concatenate([r.yaw_err_rad for r in runs])
    t = np.concatenate([r.t_ns for r in runs])
    ok = np.isfinite(err)
    st = ok & (t >= steady_s * NS)
    if name == "kidnap":  # steady state after the recovery window
        st &= (t < KIDNAP_AT_S * NS) | (t >= (KIDNAP_AT_S + 25) * NS)

    def rms(a: NDArray[np.float64]) -> float:
        return math.sqrt(float(np.mean(a**2))) if len(a) else math.nan

    def p95(a: NDArray[np.float64]) -> float:
        return float(np.percentile(a, 95)) if len(a) else math.nan

    avail = float(np.mean(np.isfinite(err[t >= steady_s * NS]))) if (t >= steady_s * NS).any() \
        else math.nan
    bound = np.concatenate([r.bound_m2 for r in runs])
    ratio = rms(err[st]) / math.sqrt(float(np.mean(bound[st]))) if st.any() else math.nan
    # NEES: per evaluation time, the mean over the seeds with a value there.
    V = np.array([r.nees for r in runs])
    finite = np.isfinite(V)
    n_runs = len(runs)
    lo, hi = chi2_band(3, n_runs)
    cnt = finite.sum(axis=0)
    mean_t = np.where(cnt > 0, np.where(finite, V, 0).sum(axis=0) / np.maximum(cnt, 1), np.nan)
    steady_cols = (runs[0].t_ns >= steady_s * NS) & (cnt == n_runs)
    if name == "kidnap":  # as the RMSE: the unsignalled jump is no test of the covariance
        tk = runs[0].t_ns
        steady_cols &= (tk < KIDNAP_AT_S * NS) | (tk >= (KIDNAP_AT_S + 25) * NS)
    inside = float(np.mean((mean_t[steady_cols] >= lo) & (mean_t[steady_cols] <= hi))) if (
        steady_cols.any()) else math.nan
    nees_mean = float(np.mean(V[:, steady_cols])) if steady_cols.any() else math.nan
    ffs = [r.first_fix_s for r in runs if r.first_fix_s is not None]
    never = sum(r.first_fix_s is None for r in runs)
    # Diverged: a fix at the end that is more than 1 m off (no fix at the end is counted apart).
    diverged = sum(1 for r in runs if np.isfinite(r.err_m[-1]) and r.err_m[-1] >= 1.0)
    unfixed_end = sum(1 for r in runs if not np.isfinite(r.err_m[-1]))
    resets = sum(r.resets for r in runs)
    rt = statistics.mean(r.runtime_s for r in runs)
    dur = runs[0].duration_s
    def steady_sel(r: FilterRun) -> NDArray[np.bool_]:
        m = np.isfinite(r.err_m) & (r.t_ns >= steady_s * NS)
        if name == "kidnap":
            m &= (r.t_ns < KIDNAP_AT_S * NS) | (r.t_ns >= (KIDNAP_AT_S + 25) * NS)
        return m

    per_run = [rms(r.err_m[steady_sel(r)]) for r in runs]
    per_run = [v for v in per_run if math.isfinite(v)]
    med = statistics.median(per_run) if per_run else math.nan
    n_good = sum(1 for v in per_run if v <= 0.10)
    line = (f"{name:12s} {label:3s} all: RMSE {_fmt(rms(err[ok]))} p95 {_fmt(p95(err[ok]))} "
            f"max {_fmt(float(err[ok].max()) if ok.any() else None)} yaw "
            f"{_fmt(math.degrees(rms(yaw[ok])), '.2f')}° | steady: RMSE {_fmt(rms(err[st]))} "
            f"p95 {_fmt(p95(err[st]))} yaw {_fmt(math.degrees(rms(yaw[st])), '.2f')}°, per-run "
            f"median {_fmt(med)}, ≤ 0.10 m in {n_good}/{len(runs)} | NEES "
            f"{_fmt(nees_mean, '.2f')} band [{lo:.2f}, {hi:.2f}] in {_fmt(inside * 100, '.0f')}% "
            f"| RMSE/PCRLB {_fmt(ratio, '.2f')} | fix {_fmt(statistics.median(ffs) if ffs else None, '.1f')}"
            f"/{_fmt(max(ffs) if ffs else None, '.1f')} s never {never} | fixed "
            f"{_fmt(avail * 100, '.0f')}% of steady time, no fix at end {unfixed_end} | diverged {diverged} "
            f"resets {resets} | {rt:.1f} s/run ({dur / rt:.0f}× real time)")
    print(line)
    z2 = np.concatenate([r.z2 for r in runs])[st]
    if len(z2):
        # What the NEES is made of: per state, the mean (error / σ)² over the steady times.
        parts = " ".join(f"{State(j).name.lower()} {float(np.mean(z2[:, i])):.2f}"
                         for i, j in enumerate(CALIBRATED))
        print(f"{'':12s} {label:3s} steady (error/σ)² per state, 1 when σ is honest: {parts}")
    if name == "kidnap":
        turn_s = get_scenario("kidnap").turn_period_s
        recs = [r.recovery_s for r in runs]
        got = [x for x in recs if x is not None]
        print(f"{'':12s} {label:3s} kidnap recovery (error < 0.3 m for good): median "
              f"{_fmt(statistics.median(got) / turn_s if got else None, '.2f')} turns, worst "
              f"{_fmt(max(got) / turn_s if got else None, '.2f')} turns, within 2 turns "
              f"{sum(1 for x in got if x <= 2 * turn_s)}/{len(recs)}, never {len(recs) - len(got)}")


def ekf_steps_per_s(n: int = 20000) -> float:
    """EKF predict (50 Hz step) + one wall update, repeated."""
    x = np.zeros(DIM)
    x[[State.X, State.Y]] = [21.0, 3.0]
    P = np.diag([0.05, 0.05, 0.01, 0.02, 0.02, 0.01, 0.01, 0.01, 0.05]) ** 2
    est = EkfEstimator(ImuDrivenPlanar(motion_noise()), Belief(0, x, P))
    wall = WallLine(-math.pi / 2, 0.0)  # y = 0 seen from inside: d = y
    u = MotionInput(np.array([0.01, 0.0]), 0.001)
    R = np.diag([0.015**2, math.radians(0.8) ** 2])
    m = Measurement(0, np.array([3.0, -math.pi / 2]), R, wall, "w", math.inf)
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        est.predict(u, k * 20_000_000)
        est.update(m)
    return n / (time.perf_counter() - t0)


def pf_update_ms(n_particles: int, n_points: int = 60, repeats: int = 20,
                 tracking: bool = True) -> tuple[float, float]:
    """Median PF ``update_echoes`` and ``predict`` time (ms) on a converged cloud, its echoes
    weighed by the tracking field (``tracking``, as a calm cloud's are) or the acquisition one."""
    pool = get_scenario("lawnmower").pool
    x = np.zeros(DIM)
    x[[State.X, State.Y]] = [12.0, 3.5]
    P = np.diag([0.05, 0.05, 0.01, 0.02, 0.02, 0.01, 0.01, 0.01, 0.05]) ** 2
    # The particle filter (and its likelihood field) as the pipeline builds it.
    # Tracking from the first update (a converged cloud), or no tracking field at all.
    cfg = PipelineConfig.for_particle_filter(pool, **({} if tracking else {"pf_tracking_sigma_m": 0.0}))
    pf = NavigationPipeline.with_particle_filter(
        cfg, n_particles, np.random.default_rng(1), motion_noise(), range_m=15.0,
        tracking_after=0).estimator
    assert isinstance(pf, ParticleEstimator)
    pf.init_from(Belief(0, x, P))
    b = np.linspace(-math.pi, math.pi, n_points, endpoint=False)
    r, _, _ = pool.raycast(x[:2], b, 15.0)
    ok = np.isfinite(r)
    pts = np.c_[r[ok] * np.cos(b[ok]), r[ok] * np.sin(b[ok])]
    up, pr = [], []
    u = MotionInput(np.zeros(2), 0.0)
    for k in range(1, repeats + 1):
        t0 = time.perf_counter()
        pf.predict(u, k * 250_000_000)
        t1 = time.perf_counter()
        pf.update_echoes(pts, k * 250_000_000)
        up.append(time.perf_counter() - t1)
        pr.append(t1 - t0)
    return 1e3 * statistics.median(up), 1e3 * statistics.median(pr)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds first-seed … first-seed + seeds − 1 (held-out sets)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--duration-s", type=float, default=None,
                    help="override every scenario's duration (s)")
    ap.add_argument("--steady-s", type=float, default=30.0,
                    help="steady-state figures from this time on (s)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    speeds_alone(args.duration_s)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(name, seed, args.duration_s) for name in args.scenarios for seed in seeds]
    results: dict[str, dict[str, list[FilterRun]]] = {n: {f: [] for f in FILTERS}
                                                      for n in args.scenarios}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for (name, _seed, _d), out in zip(jobs, pool.map(one_seed, jobs), strict=True):
            for f in FILTERS:
                results[name][f].append(out[f])
    print(f"{args.seeds} seeds per scenario ({seeds[0]}–{seeds[-1]}); steady state from "
          f"{args.steady_s:g} s; evaluation every {EVAL_STEP_NS / NS:g} s after the first fix")
    for name in args.scenarios:
        for f in FILTERS:
            summarise(name, f, results[name][f], args.steady_s)
    print()
    if "lawnmower" in results:
        pf_runs = results["lawnmower"]["PF"]
        rt = statistics.mean(r.runtime_s for r in pf_runs)
        rt_ekf = statistics.mean(r.runtime_s for r in results["lawnmower"]["EKF"])
        dur = pf_runs[0].duration_s
        print(f"whole pipeline, lawnmower, in the Monte Carlo's {args.workers} worker(s): PF 5000 "
              f"particles {dur / rt:.0f}× real time ({rt:.2f} s per {dur:.0f} s run); EKF "
              f"{dur / rt_ekf:.0f}×")
    print(f"total {time.perf_counter() - t_start:.0f} s")


def speeds_alone(duration_s: float | None) -> None:
    """Print the speeds measured in this process alone (module docstring), before the Monte
    Carlo."""
    rates = sorted(ekf_steps_per_s() for _ in range(5))
    print(f"EKF predict+update steps/s: {statistics.median(rates):,.0f} (median of 5 runs of "
          f"20 000; {rates[0]:,.0f}–{rates[-1]:,.0f})")
    for n in (2000, 10000):
        up, pr = pf_update_ms(n)
        up_acq, _ = pf_update_ms(n, tracking=False)
        print(f"PF {n:6d} particles: update_echoes (60 points) {up:.2f} ms (tracking field; "
              f"acquisition field {up_acq:.2f} ms), predict {pr:.2f} ms")
    run = simulate_run("lawnmower", 0, duration_s=duration_s)
    for label, make in (("PF 5000 particles", pf_pipeline), ("EKF", ekf_pipeline)):
        walls = []
        for _ in range(3):
            pl = make(run)
            t0 = time.perf_counter()
            pl.run(run.events)
            walls.append(time.perf_counter() - t0)
        wall = statistics.median(walls)
        print(f"whole pipeline, lawnmower seed 0, alone (median of 3): {label} "
              f"{(run.t1_ns - run.t0_ns) / NS / wall:.1f}× real time ({wall:.2f} s)", flush=True)


if __name__ == "__main__":
    main()
