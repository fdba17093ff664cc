"""Likelihood field and particle filter: distances, likelihood peak, global localisation,
the rectangle's 180° twin, kidnap recovery, resampling, determinism and bad input.

Echo points come from ``PoolMap.raycast`` (no sonar simulator): ``M`` rays at random body
bearings from the true pose, ranges with Gaussian noise, points in the body frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.monte_carlo import systematic_resample as filterpy_systematic

from navfilter.core.likelihood import LikelihoodField, segment_distance_m
from navfilter.core.measurement import CompassHeading, DepthGauge, Measurement, ModelBase
from navfilter.core.motion import ImuDrivenPlanar, ImuMotionNoise, MotionInput
from navfilter.core.pf import ParticleEstimator, systematic_indices
from navfilter.core.state import DIM, Belief, State
from sonar.geometry import rotation, wrap_angle
from sonar.poolmap import PoolMap

L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
RECT = PoolMap.rectangle(25, 7)
HALF_S_NS = 500_000_000


def echoes(pool: PoolMap, pose: np.ndarray, m: int, rng: np.random.Generator,
           sigma_m: float = 0.02, max_range_m: float = 5.0) -> np.ndarray:
    """Body-frame echo points of ``m`` rays at random bearings (sorted) from ``pose``."""
    b = np.sort(rng.uniform(-np.pi, np.pi, m))
    r, _, _ = pool.raycast(pose[:2], b + pose[2], max_range_m)
    ok = np.isfinite(r)
    r = r[ok] + sigma_m * rng.standard_normal(int(ok.sum()))
    return np.c_[r * np.cos(b[ok]), r * np.sin(b[ok])]


def pose_error(pf: ParticleEstimator, truth: np.ndarray) -> tuple[float, float]:
    x = pf.belief.x
    return (float(np.hypot(*(x[:2] - truth[:2]))),
            abs(float(wrap_angle(x[State.YAW] - truth[2]))))


def run_static(pf: ParticleEstimator, pool: PoolMap, truth: np.ndarray, n_updates: int,
               rng: np.random.Generator, m: int = 100) -> list[float]:
    """Predict 0.5 s (no motion) then update with fresh echoes, ``n_updates`` times."""
    errors = []
    for _ in range(n_updates):
        t = pf.t_ns + HALF_S_NS
        pf.predict(MotionInput.zero(), t)
        rep = pf.update_echoes(echoes(pool, truth, m, rng), t)
        assert rep.accepted, rep.reason
        errors.append(pose_error(pf, truth)[0])
    return errors


@pytest.fixture(scope="module")
def l_field() -> LikelihoodField:
    return LikelihoodField(L_POOL)


@pytest.fixture(scope="module")
def rect_field() -> LikelihoodField:
    return LikelihoodField(RECT)


# ------------------------------------------------------------------------- likelihood field


@pytest.mark.parametrize("pool", [RECT, L_POOL, PoolMap.from_points(
    [[0, 0], [8, 1], [7, 6], [1, 5]], obstacles=[[[3, 2], [5, 3]]])], ids=["rect", "L", "obstacle"])
def test_field_distance_matches_exact_segment_distance(pool: PoolMap) -> None:
    f = LikelihoodField(pool, resolution_m=0.05)
    rng = np.random.default_rng(0)
    lo = pool.segments_m.reshape(-1, 2).min(axis=0) - 0.5
    hi = pool.segments_m.reshape(-1, 2).max(axis=0) + 0.5
    p = rng.uniform(lo, hi, size=(5000, 2))
    exact = segment_distance_m(p, pool.segments_m).min(axis=1)
    err = np.abs(f.distance_m(p) - exact)
    assert err.max() <= f.resolution_m  # the bound of the brief
    # Measured: at most ~0.4 h, at vertices (the distance is a cone there, bilinear rounds it).
    assert err.max() < 0.5 * f.resolution_m
    near = exact < 0.3  # where echoes lie: within a few mm (exact on axis-aligned walls)
    assert np.quantile(err[near], 0.99) < 0.005


def test_segment_distance_by_hand() -> None:
    seg = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    d = segment_distance_m([[1, 1], [-3, 4], [2, -0.5], [5, 4]], seg)[:, 0]
    np.testing.assert_allclose(d, [1.0, 5.0, 0.5, 5.0], atol=1e-12)


def test_log_likelihood_matches_per_point_formula(l_field: LikelihoodField) -> None:
    rng = np.random.default_rng(1)
    pts = echoes(L_POOL, np.array([3.0, 2.0, 0.4]), 50, rng)
    poses = np.c_[rng.uniform(-1, 11, 40), rng.uniform(-1, 9, 40), rng.uniform(-3, 3, 40)]
    ll = l_field.log_likelihood(pts, poses)
    for pose, value in zip(poses, ll, strict=True):
        p_map = pose[:2] + pts @ rotation(pose[2]).T
        s = l_field.sigma_hit_m
        d = segment_distance_m(p_map, L_POOL.segments_m).min(axis=1)
        dens = (l_field.z_hit * np.exp(-0.5 * (d / s) ** 2) / (math.sqrt(2 * math.pi) * s)
                + l_field.z_rand / l_field.max_range_m)
        # Grid interpolation of the log-density: ≤ h²/8σ² ≈ 0.03 nat per point at a wall.
        assert abs(value - np.log(dens).sum()) < 0.04 * len(pts)


def test_log_likelihood_peaks_at_the_true_pose(l_field: LikelihoodField) -> None:
    rng = np.random.default_rng(2)
    truth = np.array([7.0, 2.0, 0.3])
    pts = echoes(L_POOL, truth, 200, rng)
    offsets = np.array([[dx, dy, dyaw] for dx in np.linspace(-0.3, 0.3, 13)
                        for dy in np.linspace(-0.3, 0.3, 13)
                        for dyaw in np.radians(np.linspace(-6, 6, 13))])
    ll = l_field.log_likelihood(pts, truth + offsets)
    best = offsets[np.argmax(ll)]
    assert np.hypot(best[0], best[1]) <= 0.051 and abs(best[2]) <= math.radians(1.01)
    # Far poses are much worse: the floor for points that hit nothing.
    far = l_field.log_likelihood(pts, np.array([[2.0, 6.0, 2.0]]))[0]
    assert ll.max() - far > 100


def test_log_likelihood_floor_outside_grid_and_bad_values(l_field: LikelihoodField) -> None:
    pts = np.array([[1.0, 0.0], [np.nan, 1.0], [0.0, np.inf], [2.0, 0.5]])
    before = l_field.rejected_points
    poses = np.array([[1e6, 1e6, 0.0], [np.nan, 0, 0], [1e300, -1e300, 1]])
    ll = l_field.log_likelihood(pts, poses)
    assert l_field.rejected_points - before == 2
    assert ll[0] == pytest.approx(2 * l_field.log_floor, abs=1e-5)
    assert ll[1] == -np.inf  # a non-finite particle explains nothing
    assert ll[2] == pytest.approx(2 * l_field.log_floor, abs=1e-5)
    assert np.all(l_field.log_likelihood(np.zeros((0, 2)), np.zeros((3, 3))) == 0)


def test_log_density_at_is_numpys_bilinear_bit_for_bit(l_field: LikelihoodField) -> None:
    # The compiled lookup (the recovery statistic's) against the NumPy interpolation it replaced,
    # on and off the grid, at its edges, and for NaN.
    rng = np.random.default_rng(7)
    lo = np.asarray(l_field.origin_m)
    hi = lo + l_field.resolution_m * (np.asarray(l_field.shape) - 1)
    p = rng.uniform(lo - 1.0, hi + 1.0, (3000, 2))
    p[:4] = [lo, hi, [np.nan, 1.0], [hi[0], lo[1]]]
    v, ok = l_field._bilinear(l_field.log_density, p)
    ref = np.where(ok, v, l_field.log_floor)
    got = l_field.log_density_at(p.reshape(30, 100, 2))
    assert got.shape == (30, 100) and 0 < np.count_nonzero(~ok) < 3000
    np.testing.assert_array_equal(got.ravel(), ref)


def test_tempering_divides_and_nearest_is_close(l_field: LikelihoodField) -> None:
    rng = np.random.default_rng(3)
    pts = echoes(L_POOL, np.array([2.0, 3.0, -1.0]), 80, rng)
    poses = np.array([[2.0, 3.0, -1.0], [2.1, 3.0, -1.0], [5.0, 2.0, 0.0]])
    base = l_field.log_likelihood(pts, poses)
    tempered = LikelihoodField(L_POOL, tempering_k=4.0).log_likelihood(pts, poses)
    np.testing.assert_allclose(tempered, base / 4.0, rtol=1e-6)
    nearest = LikelihoodField(L_POOL, interpolation="nearest").log_likelihood(pts, poses)
    assert np.argmax(nearest) == 0
    assert np.all(np.abs(nearest - base) < 0.5 * len(pts))


def test_point_cap_subsamples_evenly() -> None:
    f = LikelihoodField(RECT, max_points=10)
    pts = np.c_[np.arange(100.0), np.zeros(100)]
    sel = f.select_points(pts)
    assert len(sel) == 10 and sel[0, 0] == 0 and sel[-1, 0] == 99


def test_wide_term_density_and_grid_reach() -> None:
    """The wide hit term adds ``z_wide N(d; 0, σ_wide)`` to the density, and the grid reaches 3
    σ_wide beyond the walls, so a point 2.5 m outside still reads the wide term, not the floor."""
    fld = LikelihoodField(RECT, max_range_m=15.0, z_wide=0.05, sigma_wide_m=1.0)
    d = np.array([0.0, 0.3, 1.0, 2.5])
    pts = np.c_[25.0 + d, np.full(4, 3.5)]  # beyond the x = 25 wall, mid-way along it
    gauss = lambda z, s: z * np.exp(-0.5 * (d / s) ** 2) / (math.sqrt(2 * math.pi) * s)  # noqa: E731
    dens = gauss(0.9, 0.1) + gauss(0.05, 1.0) + 0.1 / 15.0
    assert fld.exact_log_density(pts) == pytest.approx(np.log(dens), abs=1e-12)
    assert fld.log_density_at(pts) == pytest.approx(np.log(dens), abs=0.04)
    assert fld.log_density_at(pts)[-1] > fld.log_floor + 0.1
    assert LikelihoodField(RECT, max_range_m=15.0).log_density_at(pts)[-1] == fld.log_floor


def test_field_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="z_wide"):
        LikelihoodField(RECT, z_wide=-0.1)
    with pytest.raises(ValueError, match="sigma_wide_m"):
        LikelihoodField(RECT, z_wide=0.05, sigma_wide_m=0.0)
    with pytest.raises(ValueError, match="sigma_hit_m"):
        LikelihoodField(RECT, sigma_hit_m=0.0)
    with pytest.raises(ValueError, match="tempering_k"):
        LikelihoodField(RECT, tempering_k=0.5)
    with pytest.raises(ValueError, match="shape"):
        LikelihoodField(RECT).log_likelihood(np.zeros((3, 3)), np.zeros((1, 3)))


# ------------------------------------------------------------------------- resampling


def test_systematic_indices_equal_filterpys() -> None:
    rng = np.random.default_rng(4)
    # filterpy draws its offset from numpy's legacy global RNG: seed it, read the same offset,
    # and put the global state back afterwards.
    saved = np.random.get_state()  # noqa: NPY002
    try:
        for seed in range(20):
            w = rng.random(300) ** 4
            w /= w.sum()
            np.random.seed(seed)  # noqa: NPY002
            offset = np.random.random()  # noqa: NPY002
            np.random.seed(seed)  # noqa: NPY002
            np.testing.assert_array_equal(systematic_indices(w, len(w), offset),
                                          filterpy_systematic(w))
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def test_resampling_keeps_the_mean_and_ess_is_right(l_field: LikelihoodField) -> None:
    n = 4000
    pf = ParticleEstimator(ImuDrivenPlanar(), n, np.random.default_rng(5), l_field)
    pf.global_init(L_POOL, 0.0, 0.1)
    rng = np.random.default_rng(6)
    lw = -0.5 * ((pf.particles[:, State.X] - 3.0) / 1.0) ** 2 + rng.normal(0, 0.3, n)
    pf.set_particles(pf.particles, lw)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    assert pf.ess == pytest.approx(1.0 / np.sum(w**2), rel=1e-9)
    np.testing.assert_allclose(pf.weights, w, rtol=1e-9)
    before = pf.belief
    pf.roughening = 0.0
    pf.jitter_floor = np.zeros(DIM)
    assert pf._maybe_resample()  # ESS < N/2 here: it resamples
    after = pf.belief
    assert pf.ess == pytest.approx(n)
    sd = np.sqrt(np.diag(before.P))
    # Systematic resampling: the mean moves by far less than the Monte Carlo error sd/√N.
    err = np.abs(after.x - before.x)
    err[State.YAW] = abs(float(wrap_angle(after.x[State.YAW] - before.x[State.YAW])))
    assert np.all(err <= sd / math.sqrt(n) + 1e-12)


# ------------------------------------------------------------------------- global localisation


def test_global_localisation_in_the_l_pool(l_field: LikelihoodField) -> None:
    truth = np.array([7.0, 2.0, 0.3])
    pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(7), l_field)
    pf.global_init(L_POOL, truth[2] + 0.05, math.radians(5.0), n=10_000)
    assert len(pf.particles) == 10_000 and np.all(L_POOL.contains(pf.particles[:, :2]))
    errors = run_static(pf, L_POOL, truth, 4, np.random.default_rng(8))
    assert errors[-1] < 0.05, errors
    assert pose_error(pf, truth)[1] < math.radians(1.0)
    assert len(pf.particles) == 2000  # the global cloud shrank once converged
    b = pf.belief
    assert np.all(np.linalg.eigvalsh(b.P) > 0) and np.allclose(b.P, b.P.T)
    # The spread is honest: the error is within 4 sigma of the reported covariance.
    e = b.x[:2] - truth[:2]
    assert e @ np.linalg.solve(b.P[:2, :2], e) < 16.0


@pytest.mark.parametrize(("prior_yaw", "expect"), [(0.1, (21.0, 3.0, 0.0)),
                                                   (math.pi - 0.1, (4.0, 4.0, math.pi))])
def test_heading_prior_picks_the_rectangle_twin(rect_field: LikelihoodField, prior_yaw: float,
                                                expect: tuple[float, float, float]) -> None:
    truth = np.array([21.0, 3.0, 0.0])  # the paper's pose; its twin is (4, 4, π)
    pf = ParticleEstimator(ImuDrivenPlanar(), 3000, np.random.default_rng(9), rect_field)
    pf.global_init(RECT, prior_yaw, math.radians(10.0), n=20_000)
    run_static(pf, RECT, truth, 5, np.random.default_rng(10))
    x = pf.belief.x
    assert np.hypot(x[0] - expect[0], x[1] - expect[1]) < 0.05
    assert abs(float(wrap_angle(x[State.YAW] - expect[2]))) < math.radians(1.0)


def test_kidnap_is_recovered_by_injection(l_field: LikelihoodField) -> None:
    truth = np.array([7.0, 2.0, 0.3])
    pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(11), l_field)
    pf.global_init(L_POOL, truth[2], math.radians(3.0), n=10_000)
    rng = np.random.default_rng(12)
    assert run_static(pf, L_POOL, truth, 30, rng)[-1] < 0.05
    assert pf.counters["injections"] == 0  # none while the cloud explains the echoes
    kidnapped = np.array([2.5, 5.5, 0.3])  # 5.7 m away, same heading
    errors = run_static(pf, L_POOL, kidnapped, 12, rng)
    assert pf.counters["injections"] > 0
    first_ok = next(i for i, e in enumerate(errors) if e < 0.1)
    assert first_ok <= 5, errors  # measured: the 4th update (index 3) for 10 of 10 seeds
    # Once back, it stays back: injected strays are weighed before the belief is read.
    assert max(errors[first_ok:]) < 0.1 and errors[-1] < 0.05, errors
    assert pose_error(pf, kidnapped)[1] < math.radians(1.0)


@pytest.mark.parametrize("trim, short, injects",
                         [(0.0, 3, True), (0.3, 3, False), (0.3, 5, True), (0.5, 5, False),
                          (0.5, 7, True), (0.7, 6, False)])
def test_a_sector_with_short_echoes_is_no_kidnap(rect_field: LikelihoodField, trim: float,
                                                 short: int, injects: bool) -> None:
    """A converged cloud, then sectors of 10 echoes of which ``short`` are 0.6 m short (clutter,
    multipath, a near-wall return): the plain per-point likelihood drops as after a kidnap and
    injects; the statistic trimmed to the best (1 − trim) of the points does not while the
    short ones are fewer than ``trim``. A real kidnap still injects."""
    truth = np.array([13.0, 2.5, math.radians(20.0)])
    P = np.diag([0.03, 0.03, 0.005, 0.01, 0.01, 0.01, 0.005, 0.005, 0.05]) ** 2
    pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(31), rect_field,
                           belief=Belief(0, np.r_[truth, np.zeros(6)], P), recovery_trim=trim)
    rng = np.random.default_rng(32)

    def sector(pose: np.ndarray, short: int) -> np.ndarray:
        b = np.linspace(-0.8, -0.5, 10) + rng.normal(0, 0.01, 10)  # towards the y = 0 wall
        r, _, _ = RECT.raycast(pose[:2], b + pose[2], 15.0)
        r = r + 0.02 * rng.standard_normal(10)
        r[:short] -= 0.6
        return np.c_[r * np.cos(b), r * np.sin(b)]

    for _ in range(20):
        t = pf.t_ns + HALF_S_NS
        pf.predict(MotionInput.zero(), t)
        assert pf.update_echoes(sector(truth, 0), t).accepted
    assert pf.counters["injections"] == 0
    for _ in range(3):
        t = pf.t_ns + HALF_S_NS
        pf.predict(MotionInput.zero(), t)
        pf.update_echoes(sector(truth, short), t)
    assert (pf.counters["injections"] > 0 or pf._pending_injection > 0) == injects
    if not injects:
        for _ in range(3):  # all echoes from 1 m further along y: everything is off
            t = pf.t_ns + HALF_S_NS
            pf.predict(MotionInput.zero(), t)
            pf.update_echoes(sector(truth + np.array([0.0, 1.0, 0.0]), 0), t)
        assert pf.counters["injections"] > 0 or pf._pending_injection > 0


@pytest.mark.parametrize("z_wide, back_at_least, back_at_most", [(0.0, 0, 2), (0.05, 5, 5)])
def test_a_cloud_metres_off_comes_back_with_the_wide_term(z_wide: float, back_at_least: int,
                                                          back_at_most: int) -> None:
    """A cloud 2 m short along the pool (σ 0.5 m: drifting), echoes of the end wall ahead only,
    5 seeds, 3 updates: with the hit term alone every echo sits on the floor for nearly every
    particle and only clouds with a stray particle near the truth come back (measured: 2 of 5);
    the wide term (σ 1 m) says which way the wall is and all come back within 0.1 m (measured: by
    the second update). Injection is off, so only the likelihood can do it."""
    fld = LikelihoodField(RECT, max_range_m=15.0, tempering_k=2.0, z_wide=z_wide)
    truth = np.array([21.0, 3.5, 0.0])
    P = np.diag([0.5, 0.03, 0.005, 0.01, 0.01, 0.01, 0.005, 0.005, 0.05]) ** 2
    x0 = np.r_[truth + [-2.0, 0.0, 0.0], np.zeros(6)]
    b = np.linspace(-0.4, 0.4, 10)  # towards the x = 25 wall, 4 m ahead
    r0, _, _ = RECT.raycast(truth[:2], b, 15.0)
    back = 0
    for seed in range(5):
        pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(41 + 10 * seed),
                               fld, belief=Belief(0, x0, P), max_injection_fraction=0.0,
                               min_injection_fraction=0.0)
        rng = np.random.default_rng(42 + 10 * seed)
        for _ in range(3):
            r = r0 + 0.02 * rng.standard_normal(len(b))
            t = pf.t_ns + HALF_S_NS
            pf.predict(MotionInput.zero(), t)
            assert pf.update_echoes(np.c_[r * np.cos(b), r * np.sin(b)], t).accepted
        back += pose_error(pf, truth)[0] < 0.1
    assert back_at_least <= back <= back_at_most, back


@pytest.fixture(scope="module")
def tracking_field() -> LikelihoodField:
    """The pipeline's tracking field of the rectangle (σ 0.03 m, k 3) at 1.5 cm."""
    return LikelihoodField(RECT, max_range_m=15.0, sigma_hit_m=0.03, resolution_m=0.015,
                           tempering_k=3.0)


def _sector(truth: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """The ``k``-th sector of a turning sonar (10 beams over 0.3 rad, 0.35 rad per sector) seen
    from ``truth``, ranges with the simulated echoes' error structure: a common part of 0.019 m
    per sector and 0.019 m per echo (measured at the true pose: core σ 0.027 m, neighbours
    correlated)."""
    b = k * 0.35 + np.linspace(0.0, 0.3, 10)
    r, _, _ = RECT.raycast(truth[:2], b + truth[2], 15.0)
    r = r + 0.019 * rng.standard_normal() + 0.019 * rng.standard_normal(10)
    ok = np.isfinite(r)
    return np.c_[r[ok] * np.cos(b[ok]), r[ok] * np.sin(b[ok])]


@pytest.mark.parametrize("tracking, lo, hi", [(False, 0.0, 0.6), (True, 0.8, 4.0)])
def test_the_tracking_field_gives_an_honest_covariance(tracking_field: LikelihoodField,
                                                       tracking: bool, lo: float, hi: float
                                                       ) -> None:
    """A still vehicle, 40 sectors; the mean position NEES (2 dof: 2 when σ is honest) over the
    last 20 updates of 10 seeds. AMCL's σ_hit 0.1 m (k = 2) credits a sector with 0.045 m
    against the 0.02 m it knows: the cloud is far too wide (measured 0.25). The tracking field
    (σ 0.03 m, k = 3) after 5 calm updates: measured 1.49 (the velocity gate is opened: this is
    about the field's information)."""
    acq = LikelihoodField(RECT, max_range_m=15.0, tempering_k=2.0)
    truth = np.array([13.0, 2.5, math.radians(20.0)])
    P = np.diag([0.1, 0.1, 0.01, 0.01, 0.01, 0.01, 0.005, 0.005, 0.05]) ** 2
    nees = []
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        x0 = np.r_[truth + rng.multivariate_normal(np.zeros(3), P[:3, :3]), np.zeros(6)]
        pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(200 + seed), acq,
                               belief=Belief(0, x0, P),
                               tracking_field=tracking_field if tracking else None,
                               tracking_after=5, tracking_velocity_std_mps=1.0)
        for k in range(40):
            t = pf.t_ns + HALF_S_NS
            pf.predict(MotionInput.zero(), t)
            rep = pf.update_echoes(_sector(truth, k, rng), t)
            assert rep.accepted and ("tracking field" in rep.reason) == (tracking and k >= 5)
            if k >= 20:
                b = pf.belief
                e = b.x[:2] - truth[:2]
                nees.append(float(e @ np.linalg.solve(b.P[:2, :2], e)))
        assert pf.counters["injections"] == 0
    assert lo <= np.mean(nees) <= hi, np.mean(nees)


def test_the_tracking_field_hands_back_on_injection(rect_field: LikelihoodField,
                                                    tracking_field: LikelihoodField) -> None:
    """Calm updates count up to ``tracking_after``; a kidnap's injection hands the echoes back to
    the acquisition field and restarts the count; snapshots keep it; a cloud whose velocity is
    still uncertain stays on the acquisition field."""
    truth = np.array([13.0, 2.5, math.radians(20.0)])
    P = np.diag([0.03, 0.03, 0.005, 0.01, 0.01, 0.01, 0.005, 0.005, 0.05]) ** 2
    pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(51), rect_field,
                           belief=Belief(0, np.r_[truth, np.zeros(6)], P),
                           tracking_field=tracking_field, tracking_after=3)
    rng = np.random.default_rng(52)

    def step(pose: np.ndarray, k: int) -> str:
        t = pf.t_ns + HALF_S_NS
        pf.predict(MotionInput.zero(), t)
        rep = pf.update_echoes(_sector(pose, k, rng), t)
        assert rep.accepted
        return rep.reason

    assert ["tracking field" in step(truth, k) for k in range(5)] == [False] * 3 + [True] * 2
    snap = pf.snapshot()
    kidnapped = truth + np.array([-6.0, 1.0, 0.0])
    reasons = [step(kidnapped, k) for k in range(5, 25)]
    first = next(i for i, r in enumerate(reasons) if "to inject" in r)
    assert "tracking field" not in reasons[first + 1]  # the injection's update: acquisition
    assert pf.counters["injections"] > 0
    pf.restore(snap)
    assert "tracking field" in step(truth, 5)
    P_v = P.copy()
    P_v[State.VX, State.VX] = P_v[State.VY, State.VY] = 0.1**2  # above the 0.05 m/s gate
    unsure = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(53), rect_field,
                               belief=Belief(0, np.r_[truth, np.zeros(6)], P_v),
                               tracking_field=tracking_field, tracking_after=0)
    t = unsure.t_ns + HALF_S_NS
    unsure.predict(MotionInput.zero(), t)
    assert "tracking field" not in unsure.update_echoes(_sector(truth, 0, rng), t).reason
    with pytest.raises(ValueError, match="tracking_velocity_std_mps"):
        ParticleEstimator(ImuDrivenPlanar(), 10, np.random.default_rng(0), rect_field,
                          tracking_velocity_std_mps=0.0)
    with pytest.raises(ValueError, match="tracking_after"):
        ParticleEstimator(ImuDrivenPlanar(), 10, np.random.default_rng(0), rect_field,
                          tracking_after=-1)
    with pytest.raises(ValueError, match="tracking_field"):
        ParticleEstimator(ImuDrivenPlanar(), 10, np.random.default_rng(0),
                          tracking_field=tracking_field)


def test_implausible_particles_are_replaced_or_clipped() -> None:
    """Particles beyond the speed or accelerometer-bias bounds are replaced by plausible ones
    after a predict (counted); when none is plausible the cloud is clipped to the bounds."""
    x0 = np.zeros(DIM)
    P = np.diag([0.1, 0.1, 0.01, 0.05, 0.05, 0.01, 0.01, 0.01, 0.1]) ** 2
    pf = ParticleEstimator(ImuDrivenPlanar(), 500, np.random.default_rng(41),
                           belief=Belief(0, x0, P), max_particle_speed_mps=1.0,
                           max_accel_bias_mps2=0.1)
    x = pf.particles
    x[:10, State.VX] = 5.0
    x[10:20, State.BAY] = -0.5
    pf.set_particles(x)
    assert pf.propagate(MotionInput.zero(), HALF_S_NS)
    y = pf.particles
    assert pf.counters["implausible_particles"] == 20
    assert np.all(np.hypot(y[:, State.VX], y[:, State.VY]) <= 1.0)
    assert np.all(np.abs(y[:, [State.BAX, State.BAY]]) <= 0.1)
    x = pf.particles
    x[:, State.VX] = 3.0
    pf.set_particles(x)
    assert pf.propagate(MotionInput.zero(), 2 * HALF_S_NS)
    speed = np.hypot(pf.particles[:, State.VX], pf.particles[:, State.VY])
    # Clipped to 1 m/s, then the step's process noise (σ_v ≈ 0.01 m/s), bounded again.
    assert np.all(speed <= 1.0) and np.all(speed > 0.95)


def test_tracks_a_turning_vehicle_with_an_honest_covariance(rect_field: LikelihoodField) -> None:
    """A circle of 1.5 m radius at 0.3 m/s (11.5°/s) near the x = 25 wall, IMU at 25 Hz with
    noise, echoes every 0.5 s. While the wall is beyond the 5 m range x is unobservable: the
    error grows (to ~0.2 m) but stays inside the reported 3σ; once the wall is back it is
    corrected."""
    rng = np.random.default_rng(24)
    centre, radius, speed = np.array([20.0, 3.5]), 1.5, 0.3
    rate = speed / radius

    def truth(t: float) -> tuple[np.ndarray, np.ndarray]:
        th = rate * t
        p = centre + radius * np.array([math.cos(th), math.sin(th)])
        return np.array([p[0], p[1], th + math.pi / 2]), speed * np.array([-math.sin(th),
                                                                          math.cos(th)])

    p0, v0 = truth(0.0)
    P = np.diag([0.05, 0.05, 0.02, 0.05, 0.05, 0.01, 0.01, 0.01, 0.1]) ** 2
    pf = ParticleEstimator(ImuDrivenPlanar(), 2000, np.random.default_rng(25), rect_field,
                           belief=Belief(0, np.r_[p0, v0, 0, 0, 0, 1.0], P))
    accel_body = np.array([0.0, speed**2 / radius])  # centripetal, to the right (FRD +y)
    errors, sigmas = [], []
    for k in range(1, 751):  # 30 s at 25 Hz
        u = MotionInput(accel_body + 0.03 * rng.standard_normal(2),
                        rate + math.radians(0.1) * rng.standard_normal())
        assert pf.propagate(u, k * 40_000_000)
        if k % 12 == 0:
            pose, _ = truth(k * 0.04)
            assert pf.update_echoes(echoes(RECT, pose, 50, rng), pf.t_ns).accepted
            b = pf.belief
            errors.append(np.abs(b.x[:2] - pose[:2]))
            sigmas.append(np.sqrt(np.diag(b.P)[:2]))
    e, sd = np.array(errors), np.array(sigmas)
    assert np.all(e <= 3 * sd + 0.01), np.c_[e, sd]
    assert e[:, 0].max() > 0.05  # the unobservable stretch is really there (test would notice)
    assert np.hypot(*e[-1]) < 0.03
    assert pf.counters["injections"] == 0


# ------------------------------------------------------------------------- measurement updates


def _gaussian_pf(n: int, seed: int, x0: np.ndarray | None = None) -> ParticleEstimator:
    P = np.diag([0.2, 0.2, 0.05, 0.05, 0.05, 0.02, 0.01, 0.01, 0.2]) ** 2
    x = np.zeros(DIM) if x0 is None else x0
    return ParticleEstimator(ImuDrivenPlanar(), n, np.random.default_rng(seed),
                             belief=Belief(0, x + np.r_[5, 2, 0, 0, 0, 0, 0, 0, 1.0], P))


class _PositionX(ModelBase):
    """A linear-Gaussian reading of X (m): the Kalman update is the exact answer."""

    _angular = (False,)

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)[..., State.X][..., None]


@pytest.mark.parametrize("r", [0.1, 0.003])
def test_linear_update_matches_the_kalman_update(r: float) -> None:
    """Linear-Gaussian case: the PF's posterior is the Kalman one. With r = 3 mm against a 20 cm
    prior spread only ~1.5 % of the particles lie inside the likelihood: progressive correction
    (several stages) is what keeps the posterior mean and variance right."""
    n = 20_000
    pf = _gaussian_pf(n, 13)
    prior = pf.belief
    z = prior.x[State.X] + 0.3
    m = Measurement(0, np.array([z]), np.array([[r * r]]), _PositionX(), "x", 1e6)
    rep = pf.update(m)
    assert rep.accepted
    p0 = prior.P[State.X, State.X]
    s = p0 + r * r
    assert rep.nis == pytest.approx((z - prior.x[State.X]) ** 2 / s, rel=0.05)
    post_mean = prior.x[State.X] + p0 / s * (z - prior.x[State.X])
    post_var = p0 * r * r / s
    b = pf.belief
    assert abs(b.x[State.X] - post_mean) < 0.1 * math.sqrt(post_var)
    assert 0.9 < b.P[State.X, State.X] / post_var < 1.2
    assert pf.last_stages == (1 if r > 0.05 else pytest.approx(3, abs=1))


def test_depth_is_a_kalman_substate() -> None:
    """Depth is carried analytically ("Depth" in the module docstring): a reading is the exact
    scalar Kalman update, leaves the weights and every other state untouched, and its variance
    grows by Q_zz over a predict; the belief's Z row holds only that variance."""
    pf = _gaussian_pf(5_000, 3)
    prior, w0, x0 = pf.belief, pf.weights, pf.particles
    p0, z0 = prior.P[State.Z, State.Z], prior.x[State.Z]
    assert p0 == pytest.approx(0.2**2, rel=1e-9)
    assert np.all(x0[:, State.Z] == z0)
    r, z = 0.05, 1.3
    rep = pf.update(Measurement(0, np.array([z]), np.array([[r * r]]), DepthGauge(), "depth", 9.0))
    assert rep.accepted and rep.nis == pytest.approx((z - z0) ** 2 / (p0 + r * r), rel=1e-9)
    b = pf.belief
    assert b.x[State.Z] == pytest.approx(z0 + p0 / (p0 + r * r) * (z - z0), rel=1e-9)
    assert b.P[State.Z, State.Z] == pytest.approx(p0 * r * r / (p0 + r * r), rel=1e-9)
    assert np.all(b.P[State.Z, :State.Z] == 0.0)
    assert np.array_equal(pf.weights, w0) and pf.counters["resamples"] == 0
    assert np.array_equal(pf.particles[:, :State.Z], x0[:, :State.Z])
    far = Measurement(0, np.array([9.0]), np.array([[r * r]]), DepthGauge(), "depth", 9.0)
    assert not pf.update(far).accepted and pf.counters["rejected_gate"] == 1
    motion = ImuDrivenPlanar()
    u = MotionInput(np.zeros(2), 0.0, vz_mps=0.1)
    var = pf.belief.P[State.Z, State.Z]
    pf.predict(u, HALF_S_NS)
    q = motion.Q(np.zeros(DIM), u, 0.5)[State.Z, State.Z]
    assert pf.belief.P[State.Z, State.Z] == pytest.approx(var + q, rel=1e-9)
    assert pf.belief.x[State.Z] == pytest.approx(b.x[State.Z] + 0.05, abs=1e-12)
    assert len(np.unique(pf.particles[:, State.Z])) == 1


def test_resample_move_keeps_the_kalman_posterior() -> None:
    """Ten readings of X (r = 5 cm against a 20 cm prior), each followed by a resampling
    (threshold 1). Roughening adds its h² = 4 % of variance every time, which the next readings
    only partly undo; the Metropolis–Hastings move (``move_kernel``) aims at the posterior itself,
    so the cloud keeps the Kalman variance, and it still separates the resampled duplicates."""
    r, n = 0.05, 20_000
    ratio, unique = {}, {}
    for mk in (0.0, 0.5):
        prior = _gaussian_pf(n, 21).belief
        pf = ParticleEstimator(ImuDrivenPlanar(), n, np.random.default_rng(21), belief=prior,
                               resample_threshold=1.0, move_kernel=mk)
        z = prior.x[State.X] + 0.1
        for _ in range(10):
            m = Measurement(0, np.array([z]), np.array([[r * r]]), _PositionX(), "x", 1e6)
            assert pf.update(m).accepted
        kalman_var = 1.0 / (1.0 / prior.P[State.X, State.X] + 10 / r**2)
        ratio[mk] = pf.belief.P[State.X, State.X] / kalman_var
        unique[mk] = len(np.unique(pf.particles[:, State.X]))
        assert pf.counters["resamples"] >= 10
    assert 0.9 < ratio[0.5] < 1.1
    assert ratio[0.0] > 1.15  # roughening widened it (measured 1.31; the move 0.98)
    assert unique[0.5] > 0.5 * n
    assert pf.counters["moves_accepted"] > 3 * n  # 10 moves of n particles, about half accepted


def test_compass_update_and_gate() -> None:
    pf = _gaussian_pf(20_000, 14)
    model = CompassHeading(map_heading_rad=math.radians(30.0))
    # The compass sees ψ + 30° + b: prior sd of the sum = hypot(0.05, 0.02).
    z = math.radians(30.0) + 0.04
    rep = pf.update(Measurement(0, np.array([z]), np.array([[0.01**2]]), model, "compass", 9.0))
    assert rep.accepted and rep.innovation[0] == pytest.approx(0.04, abs=0.003)
    b = pf.belief
    assert b.x[State.YAW] + b.x[State.HDG_OFF] == pytest.approx(0.04, abs=0.005)
    before = pf.particles
    far = Measurement(0, np.array([z + 1.0]), np.array([[0.01**2]]), model, "compass", 9.0)
    rep = pf.update(far)
    assert not rep.accepted and "gate" in rep.reason and rep.nis > 9.0
    np.testing.assert_array_equal(pf.particles, before)
    assert pf.counters["rejected_gate"] == 1


def test_bad_measurements_are_rejected_and_counted() -> None:
    pf = _gaussian_pf(1000, 15)
    before = pf.particles
    bad = [Measurement(0, np.array([np.nan]), np.array([[0.01]]), DepthGauge(), "d", 9.0),
           Measurement(0, np.array([1.0]), np.array([[-0.01]]), DepthGauge(), "d", 9.0),
           Measurement(0, np.array([1.0, 2.0]), np.eye(2), DepthGauge(), "d", 9.0)]
    for m in bad:
        rep = pf.update(m)
        assert not rep.accepted and rep.reason
    assert pf.counters["rejected_nonfinite"] == 3
    np.testing.assert_array_equal(pf.particles, before)


# ------------------------------------------------------------------------- robustness


def test_same_seed_same_result(l_field: LikelihoodField) -> None:
    out = []
    for _ in range(2):
        pf = ParticleEstimator(ImuDrivenPlanar(), 500, np.random.default_rng(16), l_field)
        pf.global_init(L_POOL, 0.3, 0.1, n=3000)
        run_static(pf, L_POOL, np.array([7.0, 2.0, 0.3]), 3, np.random.default_rng(17), m=60)
        out.append((pf.particles, pf.log_weights, pf.belief.x))
    for a, b in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(a, b)


def test_nan_points_and_particles_are_rejected_and_counted(l_field: LikelihoodField) -> None:
    pf = ParticleEstimator(ImuDrivenPlanar(), 1000, np.random.default_rng(18), l_field)
    pf.global_init(L_POOL, 0.3, 0.05)
    pts = echoes(L_POOL, np.array([7.0, 2.0, 0.3]), 50, np.random.default_rng(19))
    pts[::5] = np.nan
    pts[1, 1] = np.inf
    rep = pf.update_echoes(pts, pf.t_ns)
    assert rep.accepted and pf.counters["rejected_points"] == len(pts[::5]) + 1
    rep = pf.update_echoes(np.full((4, 2), np.nan), pf.t_ns)
    assert not rep.accepted and "no finite" in rep.reason
    assert pf.counters["echo_rejected"] == 1
    # Particles: NaN rows handed in are dropped; rows that overflow in predict are replaced.
    x = pf.particles
    x[:10] = np.nan
    x[10, State.VX] = 1e308  # finite but absurd
    x[11:21, State.VX] = 5e5  # absurd only after a 10 s predict (x > 1e6 m)
    pf.set_particles(x)
    assert len(pf.particles) == 989 and pf.counters["rejected_particles"] == 11
    pf.predict(MotionInput(np.array([0.1, 0.0]), 0.01), pf.t_ns + 10 * 10**9)
    assert pf.counters["rejected_particles"] == 21
    assert np.all(np.abs(pf.particles) < 1e6)
    b = pf.belief
    assert np.all(np.isfinite(b.x)) and np.all(np.linalg.eigvalsh(b.P) > 0)
    # Every particle absurd after the step: it is refused, the cloud kept.
    x = pf.particles
    x[:, State.VX] = 5e5
    pf.set_particles(x)
    t = pf.t_ns
    pf.predict(MotionInput.zero(), t + 10 * 10**9)
    assert pf.counters["numerical"] == 1 and pf.t_ns == t
    with pytest.raises(ValueError, match="none of the"):
        pf.set_particles(np.full((5, DIM), np.nan))


def test_bad_predicts_are_refused_and_counted() -> None:
    pf = _gaussian_pf(500, 20)
    pf.predict(MotionInput.zero(), 10**9)
    before = pf.particles
    pf.predict(MotionInput.zero(), 5 * 10**8)  # backwards
    pf.predict(MotionInput.zero(), 10**9)  # same time
    pf.predict(MotionInput(np.array([np.nan, 0.0]), 0.0), 2 * 10**9)
    pf.predict(MotionInput(np.array([100.0, 0.0]), 0.0), 2 * 10**9)  # 10 g
    pf.predict(MotionInput(np.array([0.0, 0.0]), 50.0), 2 * 10**9)  # 2900°/s
    c = pf.counters
    assert (c["time_backwards"], c["zero_dt"], c["bad_input"]) == (1, 1, 3)
    np.testing.assert_array_equal(pf.particles, before)
    # A multi-second gap is allowed and only widens the cloud.
    p0 = pf.belief.P
    pf.predict(MotionInput.zero(), 6 * 10**9)
    assert pf.belief.P[State.X, State.X] > p0[State.X, State.X]


def test_predict_moves_the_cloud_like_the_motion_model() -> None:
    pf = _gaussian_pf(20_000, 21)
    m = ImuDrivenPlanar()
    u = MotionInput(np.array([0.2, 0.1]), 0.1)
    mean_before = pf.belief.x
    pf.predict(u, 10**9)
    expected = m.f(mean_before, u, 1.0)
    b = pf.belief
    # The model is nearly linear over the cloud: the mean follows f(mean) to MC precision.
    assert np.allclose(b.x[:2], expected[:2], atol=0.01)
    assert b.x[State.YAW] == pytest.approx(expected[State.YAW], abs=0.002)


def test_reset_init_from_and_snapshot(l_field: LikelihoodField) -> None:
    pf = ParticleEstimator(ImuDrivenPlanar(), 1000, np.random.default_rng(22), l_field)
    with pytest.raises(RuntimeError, match="not initialised"):
        _ = pf.belief
    P = np.diag([0.1, 0.1, 0.02, 0.05, 0.05, 0.01, 0.01, 0.01, 0.1]) ** 2
    b0 = Belief(123, np.r_[3.0, 2.0, 0.5, 0, 0, 0, 0, 0, 1.0], P)
    pf.reset(b0)
    assert pf.resets == 1 and pf.t_ns == 123
    assert np.allclose(pf.belief.x, b0.x, atol=4 * np.sqrt(np.diag(P) / 1000) + 1e-9)
    snap = pf.snapshot()
    pf.predict(MotionInput(np.array([0.3, 0.0]), 0.2), 10**9)
    pf.restore(snap)
    np.testing.assert_array_equal(pf.particles, snap.particles)
    assert pf.t_ns == 123


def test_propagate_and_mean_pose_agree_with_predict_and_belief() -> None:
    a, b = _gaussian_pf(2000, 23), _gaussian_pf(2000, 23)
    u = MotionInput(np.array([0.1, -0.05]), 0.2)
    assert a.propagate(u, 10**9)
    belief = b.predict(u, 10**9)
    np.testing.assert_allclose(a.mean_pose(), belief.x[:3], atol=1e-12)
    np.testing.assert_array_equal(a.particles, b.particles)
    assert not a.propagate(u, 10**9)  # same time: refused


def test_undrawn_process_noise_is_in_the_belief_and_drawn_before_a_measurement() -> None:
    """Predicts propagate the cloud and defer its process noise: the belief carries it as
    ``Q(Δt)`` of the whole span, and the cloud draws it (one ``N(0, Q(Δt))``) before it meets a
    measurement. Its covariance then matches the belief's (sampling error of 20 000 particles),
    and both are the cloud's own plus what the EKF's model predicts for the span."""
    noise = ImuMotionNoise(accel_sigma_mps2=0.3, gyro_sigma_rad_s=0.01)  # large, to be seen
    motion = ImuDrivenPlanar(noise)
    # A start tighter than the 1 s of noise to come, so that the noise dominates the figures.
    P0 = np.diag([0.02, 0.02, 0.001, 0.01, 0.01, 0.02, 0.01, 0.01, 0.2]) ** 2
    pf = ParticleEstimator(motion, 20000, np.random.default_rng(5),
                           belief=Belief(0, np.r_[5.0, 2.0, 0, 0, 0, 0, 0, 0, 1.0], P0))
    start = pf.belief.P
    u = MotionInput(np.zeros(2), 0.0)
    for k in range(1, 21):
        assert pf.propagate(u, k * 50_000_000)  # 20 × 50 ms
    P = pf.belief.P
    F = motion.F(pf.belief.x, u, 1.0)
    q = motion.Q(pf.belief.x, u, 1.0)
    expected = F @ start @ F.T + q
    for i, j in [(0, 0), (0, 3), (3, 3), (2, 2), (1, 4)]:
        assert q[i, j] > 0.5 * expected[i, j]  # the noise is most of it
        assert P[i, j] == pytest.approx(expected[i, j], rel=0.05), (i, j)
    assert pf.snapshot().undrawn_noise_s[0] == pytest.approx(1.0)
    assert pf.update(Measurement(10**9, np.array([0.0]), np.array([[1e6]]), _PositionX(), "x",
                                 math.inf)).accepted  # uninformative: the cloud as it was
    assert pf.snapshot().undrawn_noise_s == (0.0, 0.0)  # drawn
    drawn = pf.belief.P
    for i, j in [(0, 0), (0, 3), (3, 3), (2, 2), (1, 4)]:
        assert drawn[i, j] == pytest.approx(P[i, j], rel=0.05), (i, j)
    assert pf.ess > 0.99 * 20000
