"""Particle filter over the navigation state (Monte Carlo localisation with the IMU motion model).

Cloud
-----
``N`` particles ``x_i`` (``(N, DIM)``, the state of :mod:`navfilter.core.state`) with normalised
log-weights ``ℓ_i`` (``log Σ exp ℓ_i = 0``). The :attr:`ParticleEstimator.belief` is the weighted
mean (circular for YAW and HDG_OFF: ``atan2(Σ w sin, Σ w cos)``) and the weighted covariance of
the residuals about it (angles wrapped), plus a tiny diagonal floor so that a collapsed cloud
still gives a symmetric positive-definite ``P``.

Predict
-------
Every particle moves by the motion model (one compiled pass, :mod:`navfilter.core.kernels`),
with process noise from the model's ``Q`` (the model's noise does not depend on the state)::

    x_i ← f(x_i, u, Δt) + L ε_i,     ε_i ~ N(0, I),  L Lᵀ = Q(u, Δt)   (block Cholesky)

The noise is drawn when the cloud next meets a measurement (or hands out its particles), for
the whole span ``T`` since the last draw at once, ``L Lᵀ = Q(T)``: ``Q`` integrates white noise
over any step, so this is the same model to first order in the heading's noise, and a predict
costs no normals. Until then the belief adds ``Q(T)`` to the cloud's covariance. (A model whose
``Q`` depends on the state draws at every predict, ``Q`` at the weighted mean.) Tried and
dropped: marginalising the undrawn noise in a model's update (``R + H Q(T) Hᵀ``, so that the
compass at 1 Hz draws nothing: 118 draws fewer per 120 s lawnmower run) made the yaw
over-confident, seeds 20–39: kidnap yaw (e/σ)² 0.95 → 1.67, NEES 2.79 → 3.58; static NEES
2.66 → 5.03.

Refusals mirror :class:`navfilter.core.ekf.EkfEstimator`: a time not after the current one is
refused and counted (``time_backwards`` / ``zero_dt``), a non-finite or absurd input too
(``bad_input``: beyond 5 g, 10 rad/s, 10 m/s).
Particles that come out non-finite or absurd (any component beyond ±1e6) are replaced by copies
of usable ones (``rejected_particles``); if none is usable the step is refused (``numerical``).

Updates
-------
``update(m)`` (a :class:`~navfilter.core.measurement.Measurement`): the cloud predicts the
measurement, ``ẑ_i = h(x_i)``; its weighted mean ``z̄`` (circular on angular components) and
covariance give the innovation ``y = z ⊖ z̄``, ``S = Σ w_i (ẑ_i ⊖ z̄)(ẑ_i ⊖ z̄)ᵀ + R`` and the
``NIS = yᵀ S⁻¹ y`` for the report and the chi-square gate. If accepted,
``ℓ_i += log p(z | x_i)`` (the model's ``log_likelihood``) and the weights are renormalised with
``logsumexp``.

``update_echoes(points_body_m, t_ns)``: ``ℓ_i += L(points | x_i)`` from the
:class:`~navfilter.core.likelihood.LikelihoodField` (AMCL's likelihood field on the per-beam
echoes). Echo updates also drive the recovery (below). Their report has no innovation (empty
arrays, ``nis`` NaN); the per-point mean log-likelihood and ``w_fast / w_slow`` are in its reason
and in :attr:`ParticleEstimator.echo_quality`.

Both updates apply their log-likelihood by *progressive correction* (Musso, Oudjane & Le Gland
2001; the annealed PF's schedule chosen adaptively): when the whole update would leave
``ESS < progressive_ess · N``, it is split into stages ``ℓ += β_s L``, ``Σ β_s = 1``, each ``β_s``
the largest (bisection) that keeps the ESS at that level, with a resampling and roughening
between stages and ``L`` re-evaluated on the moved particles. A likelihood far sharper than the
cloud (100 echoes at σ = 10 cm against a cloud spread over the pool, a 1 cm depth reading
against a 20 cm spread) then pulls the particles in instead of selecting the single nearest
one; measured on global localisation in the L-shaped pool, a single-stage update left the yaw
stuck 1.6° off with a 1 mrad spread. A converged cloud needs one stage (sometimes two), so the
cost is paid while converging: at most ``max_stages`` evaluations per update.

Resampling
----------
When ``ESS = 1 / Σ w_i² < resample_threshold · N``: systematic resampling (one uniform offset,
``N`` equally spaced positions on the weight CDF). It is filterpy's
``filterpy.monte_carlo.systematic_resample`` re-implemented with ``np.searchsorted`` and the
injected generator because filterpy's draws from numpy's *global* RNG (no seed control), runs a
Python loop (milliseconds at 10 000 particles) and raises ``IndexError`` when round-off leaves the
CDF's last entry below the last position (an offset within ``~N·1e-16`` of 1: rare, but seen
when forced); the tests check both give the same indices for the same offset.

After resampling the copies are *roughened* (the regularised PF of Musso, Oudjane & Le Gland
2001; Gordon et al. 1993's roughening with the cloud's covariance): ``x_i += L ε_i``,
``ε_i ~ N(0, I)``, ``L Lᵀ = h² D Ĉ D + diag(f²)``, with

* ``Ĉ`` the covariance of the resampled cloud over all states. Keeping its correlations matters:
  a yaw error trades against a position shift along the likelihood's ridge, which independent
  per-state jitter cannot follow (measured during development: clouds stuck 1.4° off after a
  kidnap with per-state jitter, none with the full covariance).
* ``h = roughening`` (0.2: +4 % variance per resampling, below the optimal Gaussian kernel's
  ``h ≈ 0.33`` for 3 effective dimensions at N = 2000, which over-smooths) after an update, and
  ``h = stage_roughening`` (0.5) between progressive-correction stages, where the cloud must
  explore (0.2 there left yaw errors of up to 2.5° after a kidnap, 1.0 destroyed the stages'
  information; measured over 10 seeds).
* ``D = diag(min(1, cap_j / (h √Ĉ_jj)))``: per-state caps on the kernel width (0.1 m, 2°,
  0.1 m/s), because the covariance of a cloud still spread over the pool measures the distance
  between its modes, not their width (with a 90° heading prior, uncapped stages merged the modes
  and converged 7 m off in 3 of 6 seeds; capped, 6 of 6 within 1 cm).
* between stages only, no cross-covariance between the block (X, Y, YAW, HDG_OFF) and the block
  (VX, VY, BAX, BAY, Z): a lost cloud dragged across the map by the stages would otherwise drag
  its velocities along (measured: a 6 cm/s bias inherited by the injected particles after a
  kidnap, 13 cm off for 10 updates). After an update the full covariance is kept, as the
  position–velocity correlation carries the tracking when a wall is out of range.
* ``f`` the floors (2 mm, 0.05°, 1 mm/s) that keep duplicates apart in a collapsed cloud.

Roughening widens the cloud by ``h²`` at every resampling, and between two sightings of an end
wall that widening is all the velocity sees: the converged cloud came out 2–4× too wide in σ in
every state. With ``move_kernel > 0``, a converged cloud (position σ below ``shrink_std_m``) is
instead *moved* after resampling (resample-move, Gilks & Berzuini 2001): each particle proposes
``x' = x + L ε`` with the capped kernel above at width ``move_kernel`` and accepts it with
probability ``min(1, π(x') p(z | x') / (π(x) p(z | x)))``, ``π`` the Gaussian of the cloud before
the update and ``p(z | x)`` the update's likelihood (between progressive stages, its part applied
so far). The move leaves that posterior unchanged instead of widening it, so duplicates separate
without the posterior growing; a cloud still spread over modes (global localisation, injection)
keeps the roughening, as a single Gaussian ``π`` would pull its modes together.

Recovery (augmented MCL, Thrun et al., *Probabilistic Robotics* §8.3.5)
-----------------------------------------------------------------------
Each echo update measures how well the cloud explains the scan, as the weighted mean of the
per-point geometric-mean likelihood ``w_avg = Σ w_i exp(L_i k / M)`` (``M`` points, ``k`` the
field's tempering; per point so that the figure does not depend on how many echoes an update
carries, unlike AMCL's fixed beam count). Two averages follow it::

    w_slow += α_slow (w_avg − w_slow),   w_fast += α_fast (w_avg − w_fast)

where, for the averages only, ``w_avg`` is made robust to echoes the map cannot explain
(``recovery_trim``): the mean over particles drawn by weight of ``exp(mean of the best
(1 − recovery_trim) share of the per-point log-densities)``. A kidnap misplaces nearly every
echo, clutter, multipath or a short echo off a near wall a few; with the plain mean, a sector
with 3 of 10 such echoes made a converged cloud look lost once per turn and the injected
particles, fitting the one wall in view, spread it metres along that wall (measured on the kidnap
scenario). The best 30 % are kept (``recovery_trim = 0.7``): sectors of the simulated runs with 4
to 7 of 10 echoes 0.2–0.8 m off the map at the *true* pose (near a wall, three sectors in a row
in the L-pool) made the best 70 % (0.3) and then the best half (0.5) inject into a converged
cloud, which the injected particles then dragged metres off for seconds (L-pool seed 12 at 72 s:
4–5.7 m for 6 s; kidnap seeds 12, 13 after their recovery). A kidnap still misplaces nearly every
echo of the sectors that see the walls it moved along. 20 seeds per scenario, 0.5 → 0.7: kidnap
back within 2 turns 19 → 20 (worst 2.07 → 1.08 turns), held-out seeds 20–39 diverged 1 → 0;
every scenario's steady RMSE as before or lower.
A fraction ``min(max_injection_fraction, max(0, 1 − w_fast / w_slow))`` of the particles
(when above ``min_injection_fraction``) is replaced by poses drawn uniformly over the pool
(``PoolMap.contains``) with the yaw from the heading prior when one is set
(:meth:`ParticleEstimator.set_heading_prior`, dead-reckoned by ``ψ̇ Δt`` in every predict), else
the yaw of a particle drawn by weight; the other states are copied from particles drawn by
weight. The replacement happens at the start of the *next* echo update (the rest of the cloud is
resampled to ``N − k``, all weights equal), so the new particles are weighed by echoes before the
belief is read: injected at the end of an update, ~10 % of particles strewn over the pool would
pull the mean tens of centimetres off for as long as the injection lasts (measured: 0.3 m for
12 updates after a recovered kidnap). ``w_avg`` is taken over the cloud before the injection,
so the injected particles cannot sustain their own injection. Unlike AMCL the averages are not
zeroed after an injection (that would forget the "localised" level right after a kidnap), the
injection is capped per update, and it happens whenever due, not only when the ESS triggers a
resampling (after a kidnap every particle is equally wrong, so the ESS stays high).

Tracking likelihood
-------------------
The field that finds the cloud is not the one that says how much the echoes know. The simulated
echoes sit about the walls, at the *true* pose, with a core σ of 0.027 m (2–3 % beyond 0.3 m:
multipath, beam spread near a wall), neighbours correlated (ρ 0.3–0.4, a common part of
0.018–0.021 m per update of 10 points): a 10-point update locates a wall to about 0.02 m. AMCL's
σ_hit = 0.10 m with ``k = 2`` credits it with 0.045 m, so the converged cloud came out 1.5×
too wide in σ (mean NEES 1.3–1.9 against the band's 2.02 over 20 seeds), and no motion-noise,
resampling or roughening setting moved that (measured). Used from the start, the measured
shape (σ 0.03–0.045 m) lost runs: a global initialisation's survivors carried a random
accelerometer bias (−0.10 m/s², the truth +0.02) that nothing could select out any more, and the
cloud ran off at 1.7 m/s (kidnap 17 of 20 back within 2 turns, one never). So the echoes are
weighed by ``tracking_field`` only once the cloud has gone ``tracking_after`` echo updates at
``n_particles`` without an injection (decided or made) *and* its velocity is known (weighted
σ of VX and VY at most ``tracking_velocity_std_mps``, 0.05 m/s; a still or cruising cloud's
is ~0.02); any injection, a reset or a new cloud returns them to ``field``, and so does a
velocity spread that grows again. Without the velocity condition the mid-pool figure-eight
(end walls 6–18 m off) switched at 10 s with σ_v 0.06–0.15 m/s and drifted up to 1.6 m along the
pool before an injection caught it (10 seeds: steady RMSE 0.174 m, 0.115 m with ``field``
alone; with the condition at 0.05 / 0.04 / 0.03 m/s: 0.114 / 0.112 / 0.111 m; the static run's
NEES 2.33 / 2.20 / 2.13, so 0.03 kept a still cloud on ``field`` too often). The recovery
statistic is always taken on ``field``, so the decision to inject does not change with the field
in use. Since the pipeline undoes the leading edge's incidence bias
(:func:`sonar.lines.incidence_corrected_range_m`) the echoes' robust spread about the walls is
0.011 m (MAD × 1.48 over 15 702 simulated echoes; 0.020 m uncorrected) and its σ_hit is 0.02 m
(0.03 m before: the cloud had become too wide again, L-pool NEES 1.89 over 8 seeds; 2.33 at 0.02).

Plausible states
----------------
After every predict, particles faster than ``max_particle_speed_mps`` (3 m/s) or with an
accelerometer bias beyond ``max_accel_bias_mps2`` (0.2 m/s²) are replaced by copies of plausible
ones (``implausible_particles``; clipped when none is plausible): a cloud that had picked a
wrong bias during global localisation otherwise ran off at that bias's acceleration.

Global localisation
-------------------
:meth:`ParticleEstimator.global_init` spreads ``n`` particles uniformly over the pool interior with
the yaw from the compass prior: ``ψ_i = compass − map_heading − b_i + ε_i``,
``b_i ~ N(offset, σ_b²)`` (stored as HDG_OFF), ``ε_i ~ N(0, σ_compass²)``. A yaw prior is what
resolves a rectangle's 180° twin: the twin's particles are never drawn. A cloud larger than
``n_particles`` is resampled down to ``n_particles`` at the end of the first update after which
its position spread is below ``shrink_std_m``.

Depth
-----
Depth is decoupled from every other state, in the motion model (``z' = z + v_z Δt``, its own
noise ``Q_zz``) and in every measurement but the depth gauge's (``h(x) = Z``), so it is carried
as one scalar Kalman filter (exact Rao–Blackwellisation) instead of as a particle coordinate:
every particle holds the same Z, the mean, and the variance ``σ_z²`` is kept beside the cloud
(``σ_z² += Q_zz`` per predict; a :class:`~navfilter.core.measurement.DepthGauge` reading is the
Kalman update ``K = σ_z² / (σ_z² + R)``, gated on ``y² / (σ_z² + R)``, the weights untouched).
As a particle coordinate, the 1 Hz depth readings triggered most of the converged cloud's
resamplings (lawnmower seed 0, steady state: 85 of 115 in 90 s; 55 are left), each resampling,
and moving or roughening, every state for what only the depth had learnt. The belief's Z row and
column are ``σ_z²`` on the diagonal and zero elsewhere.

Limitation: in weakly coupled, slowly moving states (compass offset, biases) the cloud's spread
comes only from the process noise and the roughening. Progressive correction keeps a sharp
reading from collapsing the cloud (a 3 mm reading against a 20 cm spread still gives the
Kalman posterior, see the tests), but initialise them near their values (the ``others`` belief
of :meth:`global_init`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navfilter.core.kernels import gaussian_log_density, mean_pose, perturb, weighted_mean_cov
from navfilter.core.likelihood import LikelihoodField
from navfilter.core.measurement import DepthGauge, Measurement, MeasurementModel, UpdateReport
from navfilter.core.motion import ImuDrivenPlanar, MotionInput
from navfilter.core.state import ANGULAR_STATES, DIM, Belief, State, wrap_state
from sonar.poolmap import PoolMap

__all__ = ["ParticleEstimator", "ParticleSnapshot", "systematic_indices", "systematic_resample"]

_PLANAR = np.zeros(2, dtype=bool)  # (x, y): no angle
_ANG = np.zeros(DIM, dtype=bool)
_ANG[list(ANGULAR_STATES)] = True
_ANG_IDX = np.flatnonzero(_ANG).astype(np.int64)
_COUNTERS = (
    "predicts", "updates", "accepted", "rejected_gate", "rejected_nonfinite",
    "rejected_numerical", "time_backwards", "zero_dt", "bad_input", "numerical", "resets",
    "echo_updates", "echo_rejected", "rejected_points", "rejected_particles", "resamples",
    "injections", "injected_particles", "stages", "implausible_particles", "moves_accepted",
)
_COV_FLOOR = 1e-12
"""Diagonal added to the belief's covariance (units² of each state): keeps a collapsed cloud SPD."""
_ABSURD = 1e6
"""A particle with any |component| above this (m, m/s, rad, m/s²) is unusable, like a NaN one:
no pool is a thousand kilometres wide, and it keeps the covariance sums far from overflow."""
_DEFAULT_JITTER_FLOOR = {
    State.X: 2e-3, State.Y: 2e-3, State.YAW: math.radians(0.05), State.VX: 1e-3, State.VY: 1e-3,
}
_KERNEL_BLOCKS = np.zeros((DIM, DIM))
for _block in ((State.X, State.Y, State.YAW, State.HDG_OFF),
               (State.VX, State.VY, State.BAX, State.BAY, State.Z)):
    _KERNEL_BLOCKS[np.ix_(_block, _block)] = 1.0
# Each roughening adds h² = 4 % to the variance of what the echoes do not see, so a still
# vehicle's cloud spreads along the pool between two sightings of an end wall (kidnap seed 9:
# σx 0.05 → 0.9 m and σvx 0.11 → 0.18 m/s in 5 s). Tried against it and dropped, 20 seeds per
# scenario, because one run or two got worse each time: after an update only, caps of 0.01 m/s
# and 0.001 m/s² (kidnap back within 2 turns 16 → 19 of 20, but a rotated-map run reset: steady
# RMSE 0.099 → 0.43 m); Liu & West's shrinkage (x ← x̄ + a (x − x̄), a² + h²d² = 1: the kernel
# keeps the covariance) after an update (static 0.074 → 0.063 m, but a lawnmower and an L-pool
# run lost, 11 and 6.7 m); the same on velocity and biases only (lawnmower 0.101 → 0.079 m,
# kidnap 18/20, but a false fix 13.7 m off at 7 s); and only for a converged cloud (σ < 0.5 m:
# lawnmower 0.145 m, 2 resets).
_DEFAULT_JITTER_CAP = {
    State.X: 0.1, State.Y: 0.1, State.YAW: math.radians(2.0), State.VX: 0.1, State.VY: 0.1,
}
_DEFAULT_OTHERS_SIGMA = {
    State.VX: 0.05, State.VY: 0.05, State.BAX: 0.01, State.BAY: 0.01, State.Z: 0.05,
}


def systematic_indices(weights: ArrayLike, n: int, offset: float) -> NDArray[np.intp]:
    """Systematic resampling with a given offset ``u ∈ [0, 1)``: draw ``k`` is the first ``j``
    with ``(u + k)/n < Σ_{i≤j} w_i``, exactly as ``filterpy.monte_carlo.systematic_resample``
    (for ``n = len(weights)``). The weights are normalised here and the CDF's last entry set to 1
    so that round-off can never select past the end."""
    cdf = np.cumsum(np.asarray(weights, dtype=np.float64))
    cdf /= cdf[-1]
    cdf[-1] = 1.0
    positions = (offset + np.arange(n)) / n
    return np.asarray(np.searchsorted(cdf, positions, side="right"), dtype=np.intp)


def systematic_resample(weights: ArrayLike, n: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling of ``n`` indices with the offset ``u ~ U[0, 1)`` drawn from ``rng``."""
    return systematic_indices(weights, n, float(rng.random()))


_GEMM_ELEMENTS = 200_000
"""Largest m·n·k of one matrix product here: below OpenBLAS's multithreading threshold
(262 144). The PF's products are small and memory-bound; on a shared 2-core machine OpenBLAS's
spinning worker threads slowed a 10 000-particle predict from 3.5 to 8.5 ms (measured)."""


def _wsum(w: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Σ_i w_i x_i`` over axis 0 (einsum: no BLAS call, see ``_GEMM_ELEMENTS``)."""
    return np.asarray(np.einsum("n,n...->...", w, x))


def _matmul_rows(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a @ b`` for a tall ``a`` (N, k), in row blocks that keep each product single-threaded."""
    rows = max(1, _GEMM_ELEMENTS // max(1, a.shape[1] * b.shape[1]))
    if len(a) <= rows:
        return np.asarray(a @ b)
    return np.concatenate([a[i:i + rows] @ b for i in range(0, len(a), rows)])


def logsumexp(a: NDArray[np.float64]) -> float:
    """``log Σ exp a_i`` without overflow (``−inf`` when every term is ``−inf`` or ``a`` is
    empty; NaN propagates)."""
    if a.size == 0:
        return -math.inf
    m = float(np.max(a))
    if not math.isfinite(m):
        return m
    return m + math.log(float(np.sum(np.exp(a - m))))


def _ess_of(log_weights: NDArray[np.float64]) -> float:
    """``(Σ w)² / Σ w²`` of unnormalised log-weights (the ESS; 0 when none is finite)."""
    m = float(np.max(log_weights))
    if not math.isfinite(m):
        return 0.0
    w = np.exp(log_weights - m)
    s = float(np.sum(w))
    return s * s / float(np.einsum("i,i->", w, w))  # einsum: ddot threads above 10⁴


def _sqrt_psd(Q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``L`` with ``L Lᵀ = Q`` for a symmetric positive semi-definite ``Q`` (eigen, negative
    eigenvalues clipped to 0)."""
    vals, vecs = np.linalg.eigh(0.5 * (Q + Q.T))
    return np.asarray(vecs * np.sqrt(np.clip(vals, 0.0, None)))


@dataclass(frozen=True, eq=False)
class ParticleSnapshot:
    """Everything needed to restore a :class:`ParticleEstimator` (for rewinding delayed data)."""

    t_ns: int
    particles: NDArray[np.float64]
    log_weights: NDArray[np.float64]
    w_slow: float
    w_fast: float
    heading_prior: tuple[float, float] | None
    pending_injection: int = 0
    depth_var_m2: float = 0.0
    calm_updates: int = 0
    undrawn_noise_s: tuple[float, float] = (0.0, 0.0)


class ParticleEstimator:
    """Particle filter with the :class:`~navfilter.core.ekf.EkfEstimator` API (module docstring).

    Parameters
    ----------
    motion
        The motion model (``f`` vectorised over particles, ``Q``).
    n_particles
        Particle count (a global initialisation may start larger and shrink to it).
    rng
        The only source of randomness.
    field
        Likelihood field for :meth:`update_echoes` (and the pool for injection); optional.
    belief
        Initial belief (Gaussian cloud); otherwise call :meth:`global_init` or :meth:`init_from`.
    resample_threshold
        Resample when ``ESS < resample_threshold · N``.
    roughening
        Kernel width ``h`` of the jitter after resampling, as a fraction of the cloud's
        covariance square root (correlations kept).
    jitter_floor
        Minimum jitter per state ``(DIM,)`` (state units); default 2 mm, 0.05°, 1 mm/s. Z's is
        ignored (depth is not a particle coordinate, see "Depth").
    jitter_cap
        Maximum kernel width per state ``(DIM,)``; default 0.1 m, 2°, 0.1 m/s, others unbounded.
    alpha_slow, alpha_fast
        Averaging rates of the recovery's ``w_slow`` and ``w_fast`` (per echo update).
    max_injection_fraction, min_injection_fraction
        Cap on the fraction of particles injected per echo update, and the fraction below which
        nothing is injected: a cloud that is broad but right (a wall coming back into range)
        explains a scan less well on average without being lost.
    shrink_std_m
        A cloud larger than ``n_particles`` shrinks to it once its position spread (largest
        standard deviation) is below this (m).
    progressive_ess, max_stages
        Progressive correction: each stage keeps the ESS at or above ``progressive_ess · N``;
        at most ``max_stages`` stages (the last applies whatever remains). ``max_stages=1``
        turns it off.
    stage_roughening
        Kernel width ``h`` of the roughening between progressive stages.
    recovery_trim, recovery_particles
        Share of each particle's worst echo points left out of the recovery statistic, and how
        many particles (drawn by weight) it is evaluated on.
    max_particle_speed_mps, max_accel_bias_mps2
        Bounds of the plausible state space (see "Plausible states").
    move_kernel
        Kernel width ``h`` of the Metropolis–Hastings move that replaces the roughening of a
        converged cloud (see "Resampling"); 0 keeps the roughening everywhere.
    tracking_field, tracking_after, tracking_velocity_std_mps
        The likelihood field that weighs the echoes once the cloud has gone ``tracking_after``
        echo updates without an injection and its velocity spread is at most
        ``tracking_velocity_std_mps`` (see "Tracking likelihood"); None: ``field`` always.
    max_accel_mps2, max_rate_rad_s, max_vz_mps
        Inputs beyond these (absurd for a small ROV: 5 g, 570°/s, 10 m/s) are refused as bad
        input, as :class:`~navfilter.core.ekf.EkfEstimator` does.
    """

    def __init__(
        self,
        motion: ImuDrivenPlanar,
        n_particles: int,
        rng: np.random.Generator,
        field: LikelihoodField | None = None,
        *,
        belief: Belief | None = None,
        resample_threshold: float = 0.5,
        roughening: float = 0.2,
        jitter_floor: ArrayLike | None = None,
        jitter_cap: ArrayLike | None = None,
        alpha_slow: float = 0.02,
        alpha_fast: float = 0.3,
        max_injection_fraction: float = 0.2,
        min_injection_fraction: float = 0.1,
        shrink_std_m: float = 0.5,
        progressive_ess: float = 0.25,
        max_stages: int = 6,
        stage_roughening: float = 0.5,
        recovery_trim: float = 0.7,
        recovery_particles: int = 256,
        max_particle_speed_mps: float = 3.0,
        max_accel_bias_mps2: float = 0.2,
        max_accel_mps2: float = 50.0,
        max_rate_rad_s: float = 10.0,
        max_vz_mps: float = 10.0,
        move_kernel: float = 0.5,
        tracking_field: LikelihoodField | None = None,
        tracking_after: int = 20,
        tracking_velocity_std_mps: float = 0.05,
    ) -> None:
        if int(n_particles) != n_particles or n_particles < 2:
            raise ValueError(f"n_particles must be an integer ≥ 2, got {n_particles!r}")
        if not 0.0 < resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold must lie in (0, 1], got {resample_threshold!r}")
        if not (0.0 < alpha_slow < alpha_fast <= 1.0):
            raise ValueError(
                f"need 0 < alpha_slow < alpha_fast ≤ 1, got {alpha_slow!r}, {alpha_fast!r}"
            )
        if not (0.0 <= min_injection_fraction <= max_injection_fraction <= 1.0):
            raise ValueError(
                f"need 0 ≤ min_injection_fraction ≤ max_injection_fraction ≤ 1, got "
                f"{min_injection_fraction!r}, {max_injection_fraction!r}"
            )
        if not (math.isfinite(roughening) and roughening >= 0):
            raise ValueError(f"roughening must be ≥ 0, got {roughening!r}")
        self.motion = motion
        self.n_particles = int(n_particles)
        self.rng = rng
        self.field = field
        self.resample_threshold = float(resample_threshold)
        self.roughening = float(roughening)
        if jitter_floor is None:
            floor = np.zeros(DIM)
            for k, v in _DEFAULT_JITTER_FLOOR.items():
                floor[k] = v
        else:
            floor = np.asarray(jitter_floor, dtype=np.float64).reshape(-1)
            if floor.shape != (DIM,) or not np.all(np.isfinite(floor)) or np.any(floor < 0):
                raise ValueError(
                    f"jitter_floor must be {DIM} finite values ≥ 0, got {floor.tolist()}"
                )
        floor[State.Z] = 0.0  # every particle holds the same depth ("Depth")
        self.jitter_floor = floor
        cap = np.full(DIM, np.inf)
        for k, v in _DEFAULT_JITTER_CAP.items():
            cap[k] = v
        if jitter_cap is not None:
            cap = np.asarray(jitter_cap, dtype=np.float64).reshape(-1)
            if cap.shape != (DIM,) or np.any(np.isnan(cap)) or np.any(cap <= 0):
                raise ValueError(
                    f"jitter_cap must be {DIM} values > 0 (inf allowed), got {cap.tolist()}"
                )
        self.jitter_cap = cap
        self.alpha_slow = float(alpha_slow)
        self.alpha_fast = float(alpha_fast)
        self.max_injection_fraction = float(max_injection_fraction)
        self.min_injection_fraction = float(min_injection_fraction)
        self.shrink_std_m = float(shrink_std_m)
        if not (math.isfinite(stage_roughening) and stage_roughening >= 0):
            raise ValueError(f"stage_roughening must be ≥ 0, got {stage_roughening!r}")
        if not 0.0 < progressive_ess <= 1.0 or int(max_stages) != max_stages or max_stages < 1:
            raise ValueError(f"need progressive_ess in (0, 1] and integer max_stages ≥ 1, got "
                             f"{progressive_ess!r}, {max_stages!r}")
        self.progressive_ess = float(progressive_ess)
        self.max_stages = int(max_stages)
        self.stage_roughening = float(stage_roughening)
        self.max_accel_mps2 = float(max_accel_mps2)
        if not (max_particle_speed_mps > 0 and max_accel_bias_mps2 > 0):
            raise ValueError(f"need max_particle_speed_mps > 0 and max_accel_bias_mps2 > 0, got "
                             f"{max_particle_speed_mps!r}, {max_accel_bias_mps2!r}")
        self.max_particle_speed_mps = float(max_particle_speed_mps)
        self.max_accel_bias_mps2 = float(max_accel_bias_mps2)
        self.max_rate_rad_s = float(max_rate_rad_s)
        self.max_vz_mps = float(max_vz_mps)
        if not (math.isfinite(move_kernel) and move_kernel >= 0):
            raise ValueError(f"move_kernel must be ≥ 0, got {move_kernel!r}")
        self.move_kernel = float(move_kernel)
        if int(tracking_after) != tracking_after or tracking_after < 0:
            raise ValueError(f"tracking_after must be an integer ≥ 0, got {tracking_after!r}")
        if tracking_field is not None and field is None:
            raise ValueError("a tracking_field needs the field it takes over from")
        if not (math.isfinite(tracking_velocity_std_mps) and tracking_velocity_std_mps > 0):
            raise ValueError(f"tracking_velocity_std_mps must be > 0, got "
                             f"{tracking_velocity_std_mps!r}")
        self.tracking_field = tracking_field
        self.tracking_after = int(tracking_after)
        self.tracking_velocity_std_mps = float(tracking_velocity_std_mps)
        self._calm = 0
        """Echo updates in a row without an injection (decided or made) at ``n_particles``."""
        self.last_stages = 0
        """Progressive-correction stages of the last update."""
        self._last_ll: NDArray[np.float64] | None = None
        """Log-likelihood of the particles after the last update (None: none to move with)."""
        self._counters = dict.fromkeys(_COUNTERS, 0)
        self._x = np.zeros((0, DIM))
        self._depth_var = 0.0
        """Variance of Z (m²); its mean is every particle's Z ("Depth")."""
        self._logw = np.zeros(0)
        self._t_ns = 0
        self._q_key: tuple[object, float, float] | None = None
        self._q_cached = np.zeros((DIM, DIM))
        self._undrawn = (0.0, 0.0)
        """``(Δt, unmeasured Δt)`` (s) propagated since the process noise was last drawn."""
        self._belief: Belief | None = None
        self._pool: PoolMap | None = field.pool if field is not None else None
        self.w_slow = 0.0
        self.w_fast = 0.0
        self._heading_prior: tuple[float, float] | None = None  # (map yaw, variance)
        self._pending_injection = 0
        if not (0.0 <= recovery_trim < 1.0) or int(recovery_particles) < 1:
            raise ValueError(f"need 0 ≤ recovery_trim < 1 and recovery_particles ≥ 1, got "
                             f"{recovery_trim!r}, {recovery_particles!r}")
        self.recovery_trim = float(recovery_trim)
        self.recovery_particles = int(recovery_particles)
        self.echo_quality = math.nan
        """Per-point geometric-mean likelihood of the last echo update under the prior cloud."""
        if belief is not None:
            self.init_from(belief)

    # State ---------------------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        return len(self._x) > 0

    def _require(self) -> None:
        if not self.initialised:
            raise RuntimeError(
                "ParticleEstimator is not initialised: call init_from() or global_init()"
            )

    @property
    def particles(self) -> NDArray[np.float64]:
        """A copy of the particles ``(N, DIM)`` (with the process noise drawn)."""
        self._diffuse()
        return self._x.copy()

    @property
    def weights(self) -> NDArray[np.float64]:
        """Normalised weights ``(N,)`` (a fresh array)."""
        return np.exp(self._logw)

    @property
    def log_weights(self) -> NDArray[np.float64]:
        return self._logw.copy()

    @property
    def ess(self) -> float:
        """Effective sample size ``1 / Σ w_i²``."""
        w = np.exp(self._logw)
        return float(1.0 / np.einsum("i,i->", w, w)) if len(w) else 0.0

    @property
    def t_ns(self) -> int:
        return self._t_ns

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    @property
    def resets(self) -> int:
        return self._counters["resets"]

    @property
    def heading_prior(self) -> tuple[float, float] | None:
        """The map-frame yaw prior ``(mean_rad, sigma_rad)`` used for injection, if any."""
        if self._heading_prior is None:
            return None
        return self._heading_prior[0], math.sqrt(self._heading_prior[1])

    def set_heading_prior(self, yaw_rad: float | None, sigma_rad: float = 0.0) -> None:
        """Set (or clear, with ``None``) the map-frame yaw prior for injected particles, e.g.
        ``compass − map_heading − b̂_ψ`` from the latest ATTITUDE."""
        if yaw_rad is None:
            self._heading_prior = None
            return
        if not (math.isfinite(yaw_rad) and math.isfinite(sigma_rad) and sigma_rad >= 0):
            raise ValueError(
                f"heading prior must be finite with sigma ≥ 0, got {yaw_rad!r}, {sigma_rad!r}"
            )
        yaw = float(np.pi - np.mod(np.pi - yaw_rad, 2 * np.pi))
        self._heading_prior = (yaw, float(sigma_rad) ** 2)

    def mean_pose(self) -> NDArray[np.float64]:
        """Weighted mean ``(x, y, yaw)`` (circular yaw) without the covariance (for de-skewing)."""
        self._require()
        return mean_pose(self._x, np.exp(self._logw))

    @property
    def belief(self) -> Belief:
        """Weighted mean and covariance of the cloud (circular mean for the angles)."""
        self._require()
        if self._belief is None:
            w = np.exp(self._logw)
            mean, cov = weighted_mean_cov(self._x, w, _ANG)
            if self._undrawn[0] > 0.0:  # the noise not yet drawn, by its covariance
                cov += self._undrawn_q()
            mean[State.Z] = self._x[0, State.Z]
            cov[State.Z, :] = cov[:, State.Z] = 0.0
            cov[State.Z, State.Z] = self._depth_var
            cov[np.diag_indices(DIM)] += _COV_FLOOR
            try:
                np.linalg.cholesky(cov)
            except np.linalg.LinAlgError:  # round-off on a degenerate cloud: clip the spectrum
                vals, vecs = np.linalg.eigh(cov)
                cov = (vecs * np.clip(vals, _COV_FLOOR, None)) @ vecs.T
                cov = 0.5 * (cov + cov.T)
            self._belief = Belief(self._t_ns, mean, cov)
        return self._belief

    def _changed(self) -> None:
        self._belief = None

    def snapshot(self) -> ParticleSnapshot:
        """The full filter state (copies), for :meth:`restore`."""
        return ParticleSnapshot(self._t_ns, self._x.copy(), self._logw.copy(), self.w_slow,
                                self.w_fast, self._heading_prior, self._pending_injection,
                                self._depth_var, self._calm, self._undrawn)

    def restore(self, s: ParticleSnapshot) -> None:
        """Return to a :meth:`snapshot` (not counted as a reset)."""
        self._t_ns = s.t_ns
        self._x = s.particles.copy()
        self._logw = s.log_weights.copy()
        self.w_slow, self.w_fast = s.w_slow, s.w_fast
        self._heading_prior = s.heading_prior
        self._pending_injection = s.pending_injection
        self._depth_var = s.depth_var_m2
        self._calm = s.calm_updates
        self._undrawn = s.undrawn_noise_s
        self._changed()

    # Initialisation ------------------------------------------------------------------------

    def init_from(self, belief: Belief, n: int | None = None) -> None:
        """A Gaussian cloud ``x_i ~ N(belief.x, belief.P)`` of ``n`` (default ``n_particles``)
        particles with equal weights at ``belief.t_ns``; the recovery averages restart."""
        n = self.n_particles if n is None else int(n)
        L = _sqrt_psd(np.asarray(belief.P))
        x = belief.x + _matmul_rows(self.rng.standard_normal((n, DIM)), L.T)
        z = int(State.Z)
        self._set_cloud(wrap_state(x), belief.t_ns, depth=(belief.x[z], belief.P[z, z]))
        self._heading_prior = None

    def reset(self, belief: Belief) -> None:
        """Re-initialise from ``belief`` (:meth:`init_from`), counted in :attr:`resets`."""
        self.init_from(belief)
        self._counters["resets"] += 1

    def set_particles(self, particles: ArrayLike, log_weights: ArrayLike | None = None,
                      t_ns: int | None = None) -> None:
        """Replace the cloud. Non-finite rows (or weights) are dropped and counted
        (``rejected_particles``); raises ``ValueError`` when none is usable."""
        x = np.array(particles, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != DIM:
            raise ValueError(f"particles must have shape (N, {DIM}), got {x.shape}")
        lw = np.zeros(len(x)) if log_weights is None else np.array(log_weights, dtype=np.float64)
        if lw.shape != (len(x),):
            raise ValueError(f"log_weights must have shape ({len(x)},), got {lw.shape}")
        good = _usable(x) & np.isfinite(lw)
        if not np.any(good):
            raise ValueError(f"none of the {len(x)} particles is finite (and below {_ABSURD:g})")
        self._counters["rejected_particles"] += int(np.count_nonzero(~good))
        self._set_cloud(wrap_state(x[good]), self._t_ns if t_ns is None else int(t_ns), lw[good])

    def _set_cloud(self, x: NDArray[np.float64], t_ns: int,
                   log_weights: NDArray[np.float64] | None = None,
                   depth: tuple[float, float] | None = None) -> None:
        """Install the cloud; Z becomes the Kalman substate ``depth = (mean, variance)``, by
        default the weighted mean and variance of ``x``'s Z column."""
        lw = np.zeros(len(x)) if log_weights is None else log_weights
        self._logw = lw - logsumexp(lw)
        if depth is None:
            w = np.exp(self._logw)
            mean = float(w @ x[:, State.Z])
            depth = (mean, float(w @ (x[:, State.Z] - mean) ** 2))
        x[:, State.Z] = depth[0]
        self._depth_var = float(depth[1])
        self._x = x
        self._t_ns = int(t_ns)
        self.w_slow = self.w_fast = 0.0
        self._pending_injection = 0
        self._calm = 0
        self._undrawn = (0.0, 0.0)
        self._changed()

    def global_init(
        self,
        pool: PoolMap,
        heading_prior_rad: float,
        heading_sigma_rad: float,
        n: int | None = None,
        *,
        map_heading_rad: float = 0.0,
        heading_offset_rad: float = 0.0,
        heading_offset_sigma_rad: float = 0.0,
        others: Belief | None = None,
        t_ns: int | None = None,
    ) -> None:
        """Particles uniform over the pool interior with the yaw from the compass prior.

        Parameters
        ----------
        pool
            The map (also used for injection when the estimator has no field).
        heading_prior_rad, heading_sigma_rad
            The compass heading (autopilot ATTITUDE.yaw, rad) and its standard deviation. With
            the defaults below it is simply a map-frame yaw prior.
        n
            Particle count (default ``n_particles``; a larger cloud shrinks after convergence).
        map_heading_rad
            Compass heading of map +x.
        heading_offset_rad, heading_offset_sigma_rad
            Prior of the compass offset b_ψ (HDG_OFF): ``ψ = compass − map_heading − b_ψ``.
        others
            Mean and covariance for VX, VY, BAX, BAY, Z (marginals); default zero mean with
            0.05 m/s, 0.01 m/s², 0.05 m spreads.
        t_ns
            Time of the cloud (default: keep the current time).
        """
        values = (heading_prior_rad, heading_sigma_rad, map_heading_rad, heading_offset_rad,
                  heading_offset_sigma_rad)
        sigmas_ok = heading_sigma_rad >= 0 and heading_offset_sigma_rad >= 0
        if not (all(math.isfinite(v) for v in values) and sigmas_ok):
            raise ValueError(f"global_init needs finite headings and sigmas ≥ 0, got {values}")
        n = self.n_particles if n is None else int(n)
        if n < 2:
            raise ValueError(f"global_init needs n ≥ 2 particles, got {n!r}")
        self._pool = pool if self.field is None else self._pool
        x = np.zeros((n, DIM))
        x[:, [State.X, State.Y]] = self._uniform_in_pool(pool, n)
        b = heading_offset_rad + heading_offset_sigma_rad * self.rng.standard_normal(n)
        x[:, State.HDG_OFF] = b
        x[:, State.YAW] = (heading_prior_rad - map_heading_rad - b
                           + heading_sigma_rad * self.rng.standard_normal(n))
        rest = [State.VX, State.VY, State.BAX, State.BAY, State.Z]
        if others is not None:
            mu = np.asarray(others.x)[rest]
            sd = np.sqrt(np.diag(np.asarray(others.P))[rest])
        else:
            mu = np.zeros(len(rest))
            sd = np.array([_DEFAULT_OTHERS_SIGMA[s] for s in rest])
        x[:, rest] = mu + sd * self.rng.standard_normal((n, len(rest)))
        self._set_cloud(wrap_state(x), self._t_ns if t_ns is None else int(t_ns),
                        depth=(float(mu[-1]), float(sd[-1]) ** 2))
        mean_yaw = heading_prior_rad - map_heading_rad - heading_offset_rad
        self.set_heading_prior(mean_yaw, math.hypot(heading_sigma_rad, heading_offset_sigma_rad))

    def _uniform_in_pool(self, pool: PoolMap, n: int) -> NDArray[np.float64]:
        """``n`` points uniform over the pool polygon (rejection sampling in its bounding box)."""
        lo = pool.polygon_m.min(axis=0)
        hi = pool.polygon_m.max(axis=0)
        fill = abs(_polygon_area(pool.polygon_m)) / float(np.prod(hi - lo))
        out: list[NDArray[np.float64]] = []
        have = 0
        while have < n:
            m = int(1.2 * (n - have) / max(fill, 1e-3)) + 16
            q = lo + (hi - lo) * self.rng.random((m, 2))
            q = q[pool.contains(q)]
            out.append(q)
            have += len(q)
        return np.concatenate(out)[:n]

    # Predict -------------------------------------------------------------------------------

    def predict(self, u: MotionInput, t_ns: int) -> Belief:
        """Propagate every particle to ``t_ns`` under ``u``, its process noise drawn before the
        next measurement (module docstring, "Predict"); refused (cloud unchanged, counted) when
        ``t_ns`` is not after the current time or ``u`` is not finite. Returns the belief
        (:meth:`propagate` skips forming it)."""
        self.propagate(u, t_ns)
        return self.belief

    def propagate(self, u: MotionInput, t_ns: int) -> bool:
        """:meth:`predict` without forming the belief (its weighted covariance costs more than the
        propagation); true when the step was applied."""
        self._require()
        if t_ns <= self._t_ns:
            self._counters["zero_dt" if t_ns == self._t_ns else "time_backwards"] += 1
            return False
        a = u.accel_body_mps2
        if not (u.finite and abs(a[0]) <= self.max_accel_mps2 and abs(a[1]) <= self.max_accel_mps2
                and abs(u.yaw_rate_rad_s) <= self.max_rate_rad_s
                and abs(u.vz_mps) <= self.max_vz_mps):
            self._counters["bad_input"] += 1
            return False
        dt = (t_ns - self._t_ns) * 1e-9
        motion = self.motion
        # Q of Δt and the input's gap only: made once per distinct step, as the EKF reuses its
        # Q (for the depth and the heading prior here); the cloud's draw waits (_diffuse).
        key = (motion, dt, u.unmeasured_s)
        if key != self._q_key or motion.Q_DEPENDS_ON_STATE:
            self._q_key, self._q_cached = key, motion.Q(self._x[0], u, dt)
        Q = self._q_cached
        x, m = motion.f_cloud(self._x, u, dt)
        if not self._keep_finite(x, float(m[0])):
            self._counters["numerical"] += 1
            return False
        self._bound_particles(m[1:] if m[0] <= _ABSURD else None)
        t_s, gap_s = self._undrawn
        self._undrawn = (t_s + dt, gap_s + min(u.unmeasured_s, dt))
        if motion.Q_DEPENDS_ON_STATE:  # at this state: drawn now, Q at the weighted mean
            self._diffuse()
        self._depth_var += float(Q[State.Z, State.Z])
        self._t_ns = int(t_ns)
        if self._heading_prior is not None:
            # Dead-reckon the yaw prior with the model's ψ' = ψ + ψ̇ Δt and its noise.
            yaw, var = self._heading_prior
            yaw = float(np.pi - np.mod(np.pi - (yaw + u.yaw_rate_rad_s * dt), 2 * np.pi))
            self._heading_prior = (yaw, var + float(Q[State.YAW, State.YAW]))
        self._counters["predicts"] += 1
        self._changed()
        return True

    def _bound_particles(self, max_abs: NDArray[np.float64] | None = None) -> None:
        """Enforce the plausible state space: a particle faster than ``max_particle_speed_mps``
        or with an accelerometer bias beyond ``max_accel_bias_mps2`` is replaced by a copy of a
        plausible one drawn by weight (counted in ``implausible_particles``), or, when none is
        plausible, clipped to the bounds. Without them a cloud that had picked a wrong bias ran
        off at the bias's acceleration (measured: a still vehicle's cloud at 250 m/s and 670 m
        outside the pool after 60 s), and injected particles inherited its velocities."""
        x = self._x
        # Cheap whole-cloud test first (``max_abs``: the cloud's max |vx|, |vy|, |b_ax|, |b_ay|
        # if known): hypot(vx, vy) ≤ |vx| + |vy| (hypot is within an ulp of exact, hence the
        # margin), so the usual cloud, far inside both bounds, skips the per-row test.
        if max_abs is None:
            max_abs = np.abs(x[:, [State.VX, State.VY, State.BAX, State.BAY]]).max(axis=0)
        vx, vy, bx, by = max_abs
        if (float(vx + vy) <= 0.999 * self.max_particle_speed_mps
                and max(bx, by) <= self.max_accel_bias_mps2):
            return
        speed = np.hypot(x[:, State.VX], x[:, State.VY])
        bias = np.maximum(np.abs(x[:, State.BAX]), np.abs(x[:, State.BAY]))
        bad = (speed > self.max_particle_speed_mps) | (bias > self.max_accel_bias_mps2)
        if not np.any(bad):
            return
        n_bad = int(np.count_nonzero(bad))
        self._counters["implausible_particles"] += n_bad
        if n_bad < len(x):
            self._replace_rows(x, bad, n_bad)
            return
        scale = np.minimum(1.0, self.max_particle_speed_mps / np.maximum(speed, 1e-12))
        x[:, [State.VX, State.VY]] *= scale[:, None]
        b = self.max_accel_bias_mps2
        x[:, [State.BAX, State.BAY]] = np.clip(x[:, [State.BAX, State.BAY]], -b, b)

    def _keep_finite(self, x: NDArray[np.float64], max_abs: float) -> bool:
        """Install ``x`` as the cloud, replacing unusable rows (non-finite or absurd) by copies of
        usable ones drawn by weight (counted); false (cloud untouched) when no row is usable.
        ``max_abs``: ``max |x_ij|`` (NaN when any is NaN), which the usual cloud passes."""
        if max_abs <= _ABSURD:
            self._x = x
            return True
        good = _usable(x)
        if not np.all(good):
            n_bad = int(np.count_nonzero(~good))
            if n_bad == len(x):
                return False
            self._counters["rejected_particles"] += n_bad
            self._replace_rows(x, ~good, n_bad)
        self._x = x
        return True

    def _undrawn_q(self) -> NDArray[np.float64]:
        """``Q`` over the propagation not yet diffused (``_undrawn``), depth excluded."""
        t_s, gap_s = self._undrawn
        x = _wsum(np.exp(self._logw), self._x) if self.motion.Q_DEPENDS_ON_STATE else self._x[0]
        Q = self.motion.Q(x, MotionInput(np.zeros(2), 0.0, 0.0, gap_s), t_s)
        Q[State.Z, :] = Q[:, State.Z] = 0.0  # already in the depth substate's variance
        return Q

    def _diffuse(self) -> None:
        """Draw the process noise of the propagation since the last draw, ``N(0, Q(Δt))`` for the
        whole ``Δt`` at once (``Q`` integrates white noise over any step, so one draw for the
        sum is the same model as one per predict to first order in the heading's noise); the
        propagation itself ran at every predict. Done before the cloud meets a measurement: a
        predict then costs no normals (8 per particle, half of a predict's time)."""
        if self._undrawn[0] <= 0.0:
            return
        L = _noise_sqrt(self._undrawn_q())
        self._undrawn = (0.0, 0.0)
        if not L.size:
            return
        x = perturb(self._x, self.rng.standard_normal((len(self._x), L.shape[1])), L, _ANG_IDX)
        if self._keep_finite(x, float(np.max(np.abs(x)))):
            self._bound_particles()
        else:
            self._counters["numerical"] += 1
        self._changed()

    def _replace_rows(self, x: NDArray[np.float64], bad: NDArray[np.bool_], n_bad: int) -> None:
        """Replace the ``n_bad`` rows ``bad`` of the cloud ``x`` by copies of the other rows,
        drawn by weight (systematic), with their log-weights; renormalise."""
        w = np.where(bad, 0.0, np.exp(self._logw))
        src = systematic_resample(w, n_bad, self.rng)
        x[bad] = x[src]
        self._logw[bad] = self._logw[src]
        self._logw -= logsumexp(self._logw)

    # Updates -------------------------------------------------------------------------------

    def update(self, m: Measurement) -> UpdateReport:
        """Weight the particles by ``m`` if it is finite and the cloud's NIS is inside its gate (a
        depth reading updates the depth substate instead, module docstring "Depth")."""
        self._require()
        self._counters["updates"] += 1
        model = m.model
        k = model.dim
        z, R = np.asarray(m.z), np.asarray(m.R)
        nan_y, nan_s = np.full(k, np.nan), np.full((k, k), np.nan)
        if z.shape != (k,) or R.shape != (k, k):
            return self._reject(m, "rejected_nonfinite",
                                f"shape: z {z.shape}, R {R.shape}, model needs ({k},)",
                                nan_y, nan_s)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            return self._reject(m, "rejected_nonfinite",
                                f"non-finite measurement z={z.tolist()} R={R.tolist()}",
                                nan_y, nan_s)
        try:
            np.linalg.cholesky(R)
            if not np.allclose(R, R.T, rtol=1e-9, atol=0.0):
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            return self._reject(m, "rejected_nonfinite",
                                f"R is not symmetric positive definite: {R.tolist()}", nan_y, nan_s)
        depth = isinstance(model, DepthGauge)
        if depth:  # the depth substate's own innovation ("Depth")
            y = z - self._x[0, State.Z]
            S = R + self._depth_var
        else:
            self._diffuse()
            w = np.exp(self._logw)
            zp = np.asarray(model.h(self._x), dtype=np.float64).reshape(len(self._x), k)
            ang = np.asarray(model.angular, dtype=bool)
            z_bar, C = weighted_mean_cov(np.ascontiguousarray(zp), w, ang)
            y = np.asarray(model.residual(z, z_bar), dtype=np.float64)
            S = C + R
        S = 0.5 * (S + S.T)
        try:
            Ls = np.linalg.cholesky(S)
            v = np.linalg.solve(Ls, y)
            nis = float(v @ v)
        except np.linalg.LinAlgError:
            nis = math.nan
        if not math.isfinite(nis):
            return self._reject(m, "rejected_numerical", "innovation covariance S is not SPD",
                                y, S, nis)
        if nis > m.gate_chi2:
            return self._reject(m, "rejected_gate", f"NIS {nis:.2f} > gate {m.gate_chi2:.2f}",
                                y, S, nis)
        if depth:
            self._update_depth(float(y[0]), float(S[0, 0]))
        elif not self._update_particles(model, z, R):
            return self._reject(m, "rejected_numerical", "no particle has a finite likelihood",
                                y, S, nis)
        self._counters["accepted"] += 1
        return UpdateReport(m.t_ns, m.landmark_id, True, "", y, S, nis)

    def _update_particles(self, model: MeasurementModel, z: NDArray[np.float64],
                          R: NDArray[np.float64]) -> bool:
        """``ℓ_i += log p(z | x_i)`` by progressive correction, then resample when due; false
        (cloud untouched) when no particle has a finite likelihood."""
        ll = np.asarray(model.log_likelihood(z, R, self._x), dtype=np.float64)
        prior = self._move_prior(ll)
        evaluate = lambda x: np.asarray(model.log_likelihood(z, R, x))  # noqa: E731
        if not self._progressive(ll, evaluate, prior):
            return False
        self._maybe_resample(None if prior is None else (evaluate, prior))
        return True

    def _update_depth(self, y: float, s: float) -> None:
        """The depth substate's scalar Kalman update ("Depth") for the innovation ``y = z − Z`` of
        variance ``s = σ_z² + r``: ``Z += K y``, ``σ_z² ← (1 − K) σ_z²``, ``K = σ_z² / s``; the
        weights untouched."""
        gain = self._depth_var / s
        self._x[:, State.Z] += gain * y
        self._depth_var *= 1.0 - gain
        self._changed()

    def update_echoes(self, points_body_m: ArrayLike, t_ns: int) -> UpdateReport:
        """Weight the particles by the likelihood field of the echo points ``(M, 2)`` (body frame,
        m, de-skewed to the filter's time); then resample and inject as the module docstring says.
        """
        self._require()
        if self.field is None:
            raise RuntimeError(
                "update_echoes needs a LikelihoodField (ParticleEstimator(field=...))"
            )
        empty_y, empty_s = np.zeros(0), np.zeros((0, 0))
        before = self.field.rejected_points
        try:
            pts = self.field.select_points(points_body_m)
        except ValueError as e:
            self._counters["echo_rejected"] += 1
            return UpdateReport(t_ns, "echoes", False, str(e), empty_y, empty_s, math.nan)
        self._counters["rejected_points"] += self.field.rejected_points - before
        if len(pts) == 0:
            self._counters["echo_rejected"] += 1
            return UpdateReport(t_ns, "echoes", False, "no finite echo points", empty_y, empty_s,
                                math.nan)
        self._counters["echo_updates"] += 1
        self._diffuse()
        field = self.field
        if (self.tracking_field is not None and self._calm >= self.tracking_after
                and len(self._x) == self.n_particles
                and self._velocity_std() <= self.tracking_velocity_std_mps):
            field = self.tracking_field
        ll = field.log_likelihood(pts, self._x)
        # Recovery statistic of the cloud as it stands (before any injection, so that injected
        # particles cannot sustain their own injection): weighted mean of the per-point
        # geometric-mean likelihood.
        per_point = ll * (field.tempering_k / len(pts))
        finite = np.isfinite(per_point)
        w_avg = 0.0
        if np.any(finite):
            w_avg = float(np.exp(logsumexp(self._logw[finite] + per_point[finite])))
        w_rec = self._trimmed_quality(pts) if self.recovery_trim > 0 else w_avg
        injected = 0
        if self._pending_injection > 0 and self._pool is not None:
            # The injection decided by the previous echo update enters the prior here, so that
            # the new particles are weighed by these echoes before anyone reads the belief.
            injected = min(self._pending_injection, len(self._x) - 1)
            w = np.exp(self._logw)
            idx = systematic_resample(w, len(self._x) - injected, self.rng)
            fresh = self._injected(injected, w)
            ll = np.concatenate([ll[idx], field.log_likelihood(pts, fresh)])
            self._x = np.concatenate([self._x[idx], fresh])
            self._logw = np.full(len(self._x), -math.log(len(self._x)))
            self._counters["injections"] += 1
            self._counters["injected_particles"] += injected
            self._changed()
        prior = None if injected else self._move_prior(ll)
        self._pending_injection = 0
        evaluate = lambda x: field.log_likelihood(pts, x)  # noqa: E731
        if not self._progressive(ll, evaluate, prior):
            self._counters["echo_rejected"] += 1
            return UpdateReport(t_ns, "echoes", False, "no particle has a finite likelihood",
                                empty_y, empty_s, math.nan)
        self.echo_quality = w_avg
        if self.w_slow == 0.0:
            self.w_slow = self.w_fast = w_rec
        else:
            self.w_slow += self.alpha_slow * (w_rec - self.w_slow)
            self.w_fast += self.alpha_fast * (w_rec - self.w_fast)
        frac = 0.0
        if self.w_slow > 0 and self._pool is not None:
            frac = min(self.max_injection_fraction, max(0.0, 1.0 - self.w_fast / self.w_slow))
            if frac < self.min_injection_fraction:
                frac = 0.0
        self._pending_injection = int(self.rng.binomial(len(self._x), frac)) if frac > 0 else 0
        calm = not (injected or self._pending_injection or len(self._x) > self.n_particles)
        self._calm = self._calm + 1 if calm else 0
        ess = self.ess
        resampled = self._maybe_resample(
            None if prior is None else (evaluate, prior))
        reason = (f"{len(pts)} points, per-point likelihood {w_avg:.3g}, w_fast/w_slow "
                  f"{self.w_fast / self.w_slow if self.w_slow > 0 else math.nan:.3f}, ESS {ess:.0f}"
                  f"{f', {self.last_stages} stages' if self.last_stages > 1 else ''}"
                  f"{', resampled' if resampled else ''}"
                  f"{', tracking field' if field is self.tracking_field else ''}"
                  f"{f', injected {injected}' if injected else ''}"
                  f"{f', {self._pending_injection} to inject' if self._pending_injection else ''}")
        return UpdateReport(t_ns, "echoes", True, reason, empty_y, empty_s, math.nan)

    def _velocity_std(self) -> float:
        """The cloud's larger weighted standard deviation of VX and VY (m/s)."""
        w = np.exp(self._logw)
        v = self._x[:, [State.VX, State.VY]]
        e = v - _wsum(w, v)
        return math.sqrt(float(np.max(_wsum(w, e * e))))

    def _trimmed_quality(self, pts: NDArray[np.float64]) -> float:
        """Recovery statistic robust to echoes the map cannot explain: over ``recovery_particles``
        particles drawn by weight, the mean of ``exp(mean of the best (1 − recovery_trim) share
        of the per-point log-densities)``. A kidnap misplaces nearly every echo; clutter or a
        short echo off a near wall misplaces a few, and with the plain mean it made a converged
        cloud look lost once per sonar turn (measured on the kidnap: injections every turn
        after recovery, each spreading the cloud metres along the wall then in view)."""
        assert self.field is not None
        n = min(self.recovery_particles, len(self._x))
        idx = systematic_resample(np.exp(self._logw), n, self.rng)
        pose = self._x[idx, :3]
        c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
        mx = pose[:, 0:1] + c * pts[None, :, 0] - s * pts[None, :, 1]
        my = pose[:, 1:2] + s * pts[None, :, 0] + c * pts[None, :, 1]
        dens = self.field.log_density_at(np.stack([mx, my], axis=-1))  # (n, M)
        keep = max(1, math.ceil((1.0 - self.recovery_trim) * dens.shape[1]))
        best = -np.sort(-dens, axis=1)[:, :keep]
        return float(np.mean(np.exp(np.mean(best, axis=1))))

    def _progressive(self, ll: NDArray[np.float64],
                     evaluate: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                     prior: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
                     ) -> bool:
        """Apply the log-likelihood ``ll`` (of the current particles) by progressive correction:
        in stages ``ℓ += β_s ll``, ``Σ β_s = 1``, each ``β_s`` the largest that keeps the ESS at
        or above ``progressive_ess · N``, with a resampling and roughening between stages and
        ``ll`` re-evaluated (``evaluate``) on the moved particles. False when no particle has a
        finite likelihood (cloud untouched)."""
        ll = np.where(np.isnan(ll), -np.inf, ll)
        self._last_ll = None
        if not math.isfinite(logsumexp(self._logw + ll)):
            return False
        remaining = 1.0
        self.last_stages = 0
        for stage in range(self.max_stages):
            self.last_stages = stage + 1
            beta = remaining
            if stage < self.max_stages - 1:
                beta = self._largest_beta(ll, remaining)
            if not self._reweight(beta * ll):
                return stage > 0  # a later stage found nothing finite: keep what was applied
            remaining -= beta
            if remaining <= 1e-9:
                break
            if prior is not None:
                self._resample_move(len(self._x), evaluate, prior, ll, 1.0 - remaining)
            else:
                self._resample_roughen(len(self._x), self.stage_roughening, stage=True)
            ll = np.asarray(evaluate(self._x), dtype=np.float64)
            ll = np.where(np.isnan(ll), -np.inf, ll)
        self._counters["stages"] += self.last_stages
        self._last_ll = ll
        return True

    def _largest_beta(self, ll: NDArray[np.float64], remaining: float) -> float:
        """Largest ``β ≤ remaining`` with ``ESS(ℓ + β ll) ≥ progressive_ess · N`` (bisection on
        ``β``; the ESS decreases with ``β`` in practice). At least ``remaining / 64`` so the stages
        always progress."""
        n = len(ll)
        target = self.progressive_ess * n

        def ess(b: float) -> float:
            return _ess_of(self._logw + b * ll)

        if ess(remaining) >= target:
            return remaining
        lo, hi = remaining / 64.0, remaining
        if ess(lo) < target:
            return lo
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            if ess(mid) >= target:
                lo = mid
            else:
                hi = mid
        return lo

    def _reweight(self, ll: NDArray[np.float64]) -> bool:
        """``ℓ_i += ll_i`` and renormalise; NaN counts as −inf; false (weights untouched) when no
        particle keeps a finite weight."""
        ll = np.where(np.isnan(ll), -np.inf, ll)
        lw = self._logw + ll
        total = logsumexp(lw)
        if not math.isfinite(total):
            return False
        lw -= total
        self._logw = lw
        self._changed()
        return True

    def _reject(self, m: Measurement, counter: str, reason: str, y: NDArray[np.float64],
                S: NDArray[np.float64], nis: float = math.nan) -> UpdateReport:
        self._counters[counter] += 1
        return UpdateReport(m.t_ns, m.landmark_id, False, reason, np.asarray(y, dtype=np.float64),
                            np.asarray(S, dtype=np.float64), float(nis))

    # Resampling ----------------------------------------------------------------------------

    def _move_prior(self, ll: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """``(mean, inverse covariance)`` of the cloud before an update of log-likelihood ``ll``,
        for the move step; None when moves are off, the cloud is not one converged mode, or no
        move will follow (the whole update leaves the ESS above both the resampling and the
        progressive-stage levels: then the belief is not formed here, on the hot path)."""
        if self.move_kernel <= 0 or len(self._x) > self.n_particles:
            return None
        level = max(self.resample_threshold, self.progressive_ess) * len(ll)
        if _ess_of(self._logw + np.where(np.isnan(ll), -np.inf, ll)) >= level:
            return None
        b = self.belief
        if max(b.std(State.X), b.std(State.Y)) > self.shrink_std_m:
            return None
        cov = np.array(b.P) + np.diag(self.jitter_floor**2 + 1e-12)
        return np.array(b.x), np.asarray(np.linalg.inv(cov), dtype=np.float64)

    def _maybe_resample(self, move: tuple[Callable[[NDArray[np.float64]], NDArray[np.float64]],
                                          tuple[NDArray[np.float64], NDArray[np.float64]]]
                        | None = None) -> bool:
        """Resample (and roughen, or move) when the ESS is low; a cloud larger than
        ``n_particles`` is resampled down to it as soon as it has converged."""
        n = len(self._x)
        target = n
        if n > self.n_particles:
            w = np.exp(self._logw)
            _, cov = weighted_mean_cov(np.ascontiguousarray(self._x[:, :2]), w, _PLANAR)
            if math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0)) < self.shrink_std_m:
                target = self.n_particles
        if target == n and self.ess >= self.resample_threshold * n:
            return False
        if move is not None and self._last_ll is not None:
            self._resample_move(n, *move, self._last_ll)
        else:
            self._resample_roughen(target)
        return True

    def _resample_move(self, n: int, evaluate: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                       prior: tuple[NDArray[np.float64], NDArray[np.float64]],
                       ll: NDArray[np.float64], beta: float = 1.0) -> None:
        """Systematic resampling, then one Metropolis–Hastings move per particle (resample-move,
        Gilks & Berzuini 2001) aimed at ``π(x) p(z | x)``, ``π`` the Gaussian of the cloud before
        the update and ``β ll`` the update's log-likelihood of the particles as they stand
        (``β < 1`` between progressive stages, ``evaluate`` its full value): the proposal is the
        roughening kernel (width ``move_kernel``), so duplicates separate without widening the
        posterior as roughening does."""
        idx = systematic_resample(np.exp(self._logw), n, self.rng)
        x = self._x[idx]
        _, cov = weighted_mean_cov(x, np.full(n, 1.0 / n), _ANG)
        L = _sqrt_psd(self._kernel(cov, self.move_kernel) + np.diag(self.jitter_floor**2))
        prop = perturb(x, self.rng.standard_normal(x.shape), L, _ANG_IDX)
        mean, icov = prior

        log_a = (beta * (np.asarray(evaluate(prop)) - ll[idx])
                 + gaussian_log_density(prop, mean, icov, _ANG)
                 - gaussian_log_density(x, mean, icov, _ANG))
        accept = np.log(self.rng.random(n)) < np.where(np.isnan(log_a), -np.inf, log_a)
        x[accept] = prop[accept]
        self._x = x
        self._logw = np.full(n, -math.log(n))
        self._counters["resamples"] += 1
        self._counters["moves_accepted"] += int(np.count_nonzero(accept))
        self._changed()

    def _kernel(self, cov: NDArray[np.float64], h: float) -> NDArray[np.float64]:
        """``h² D Ĉ D``: the cloud's covariance ``Ĉ`` scaled by ``h`` with each state's width capped
        at ``jitter_cap`` (``D`` keeps the correlations): the covariance of a cloud still spread
        over the pool measures the distance between its modes, not their width, and an uncapped
        kernel would smear the modes into each other."""
        width = h * np.sqrt(np.diag(cov))
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(width > self.jitter_cap, self.jitter_cap / width, 1.0)
        d[State.Z] = 0.0  # every particle holds the same depth ("Depth")
        return np.asarray(h**2 * cov * np.outer(d, d))

    def _resample_roughen(self, n: int, h: float | None = None, stage: bool = False) -> None:
        """Systematic resampling to ``n`` equally weighted particles, then roughening with the
        kernel width ``h`` (default :attr:`roughening`)."""
        h = self.roughening if h is None else h
        idx = systematic_resample(np.exp(self._logw), n, self.rng)
        x = self._x[idx]
        _, cov = weighted_mean_cov(x, np.full(n, 1.0 / n), _ANG)
        kernel = self._kernel(cov, h)
        if stage:
            # Between progressive stages: pose and heading offset in one block, velocity, biases
            # and depth in the other, so that a cloud dragged across the map by a poor fit does
            # not drag its velocities along.
            kernel *= _KERNEL_BLOCKS
        # One draw from N(0, kernel + diag(f²)): the kernel and the floor together.
        L = _sqrt_psd(kernel + np.diag(self.jitter_floor**2))
        self._x = perturb(x, self.rng.standard_normal(x.shape), L, _ANG_IDX)
        self._logw = np.full(n, -math.log(n))
        self._counters["resamples"] += 1
        self._changed()

    def _injected(self, k: int, w: NDArray[np.float64]) -> NDArray[np.float64]:
        """``k`` particles uniform over the pool, yaw from the heading prior (else from particles
        drawn by weight), the other states copied from particles drawn by weight."""
        assert self._pool is not None
        src = self._x[self.rng.choice(len(self._x), size=k, p=w / w.sum())].copy()
        src[:, [State.X, State.Y]] = self._uniform_in_pool(self._pool, k)
        if self._heading_prior is not None:
            yaw, var = self._heading_prior
            src[:, State.YAW] = yaw + math.sqrt(var) * self.rng.standard_normal(k)
        return src


def _noise_sqrt(Q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``L`` (DIM, k) with ``L Lᵀ = Q``, one column per state with noise (``Q_ii > 0``; Z has
    none here, ``_undrawn_q``). A Cholesky factor (block-diagonal like ``Q``: 10 non-zeros for
    ``kernels.perturb``), or the eigen square root when that fails."""
    keep = np.flatnonzero(np.diag(Q) > 0.0)
    sub = Q[np.ix_(keep, keep)]
    try:
        L_sub = np.linalg.cholesky(0.5 * (sub + sub.T))
    except np.linalg.LinAlgError:
        L_sub = _sqrt_psd(sub)
    L = np.zeros((DIM, len(keep)))
    L[keep] = L_sub
    return L


def _usable(x: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Rows that are finite and within ``±_ABSURD`` (NaN fails the comparison)."""
    return np.asarray(np.all(np.abs(x) <= _ABSURD, axis=1))


def _polygon_area(p: NDArray[np.float64]) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
