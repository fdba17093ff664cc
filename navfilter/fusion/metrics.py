"""Accuracy and consistency metrics of a navigation run against its ground truth.

Accuracy
--------
With the estimated and true horizontal positions ``p̂_k``, ``p_k`` (map frame, m) the horizontal
error is ``e_k = |p̂_k − p_k|`` and::

    RMSE = sqrt(mean_k e_k²),      p95 = 95th percentile of e_k,      max = max_k e_k

The yaw error is wrapped to (−π, π] before squaring: ``yaw RMSE = sqrt(mean_k wrap(ψ̂_k − ψ_k)²)``.

Consistency
-----------
The normalised estimation error squared of an ``n``-dimensional error ``ẽ_k`` with the filter's
own covariance ``P_k`` (Bar-Shalom, Li & Kirubarajan 2001, §5.4)::

    NEES_k = ẽ_kᵀ P_k⁻¹ ẽ_k   ~ χ²(n)   for a consistent filter

and likewise the normalised innovation squared ``NIS = νᵀ S⁻¹ ν ~ χ²(m)`` of an ``m``-dimensional
innovation. The mean of ``N`` independent such values is ``χ²(N n)/N``; its two-sided 95 % band is::

    [χ²_{0.025}(N n) / N,  χ²_{0.975}(N n) / N]

For ``M`` Monte Carlo runs the average NEES over the runs at each time (ANEES_k) is such a mean with
``N = M``; the values of one run at successive times are correlated, so the time average of one run
is *not* compared with a band for ``N = K`` samples (that band would be far too narrow).
:func:`nees_consistency` therefore reports the band for ``N = M`` runs and the fraction of times
whose ANEES falls inside it (≈ 95 % for a consistent filter), besides the overall mean.

Time to first fix
-----------------
The time from the start of the run to the first estimate that the pipeline reports as initialised
(s); ``None`` when it never is. :func:`recovery_time` gives the time after an event (a kidnap)
until the error falls below a threshold and stays there for a hold time.

All functions are pure; non-finite inputs are excluded and counted, never propagated as a number
that looks good.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from sonar.geometry import wrap_angle

__all__ = [
    "ConsistencyStats",
    "ErrorStats",
    "chi2_band",
    "error_stats",
    "horizontal_errors",
    "nees",
    "nees_consistency",
    "nis_consistency",
    "recovery_time",
    "time_to_first_fix",
    "wrap_angle",
]


@dataclass(frozen=True)
class ErrorStats:
    """Horizontal and yaw accuracy of one run (or several pooled).

    ``n`` counts the finite samples used, ``n_nonfinite`` those left out (a non-finite estimate is
    a failure the caller must see, so it is counted, not hidden).
    """

    rmse_m: float
    p95_m: float
    max_m: float
    yaw_rmse_rad: float
    n: int
    n_nonfinite: int = 0

    @property
    def yaw_rmse_deg(self) -> float:
        return math.degrees(self.yaw_rmse_rad)


def horizontal_errors(est_xy_m: ArrayLike, true_xy_m: ArrayLike) -> NDArray[np.float64]:
    """Euclidean horizontal error ``|p̂_k − p_k|`` (m) of ``(K, 2)`` arrays; shape ``(K,)``."""
    e = np.asarray(est_xy_m, dtype=np.float64)
    t = np.asarray(true_xy_m, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"positions must both be (K, 2), got {e.shape} and {t.shape}")
    return np.asarray(np.hypot(e[:, 0] - t[:, 0], e[:, 1] - t[:, 1]))


def error_stats(
    est_xy_m: ArrayLike,
    true_xy_m: ArrayLike,
    est_yaw_rad: ArrayLike | None = None,
    true_yaw_rad: ArrayLike | None = None,
) -> ErrorStats:
    """RMSE, 95th percentile and maximum of the horizontal error (m) and the yaw RMSE (rad).

    Samples whose position (or yaw) error is not finite are left out and counted in
    ``n_nonfinite``; with no finite sample every figure is ``nan``.
    """
    err = horizontal_errors(est_xy_m, true_xy_m)
    ok = np.isfinite(err)
    yaw_err = None
    if est_yaw_rad is not None or true_yaw_rad is not None:
        if est_yaw_rad is None or true_yaw_rad is None:
            raise ValueError("est_yaw_rad and true_yaw_rad go together")
        ey = np.asarray(est_yaw_rad, dtype=np.float64)
        ty = np.asarray(true_yaw_rad, dtype=np.float64)
        if ey.shape != err.shape or ty.shape != err.shape:
            raise ValueError(f"yaw arrays must have shape {err.shape}, got {ey.shape}, {ty.shape}")
        yaw_err = wrap_angle(ey - ty)
        ok &= np.isfinite(yaw_err)
    n = int(np.count_nonzero(ok))
    if n == 0:
        return ErrorStats(math.nan, math.nan, math.nan, math.nan, 0, int(err.shape[0]))
    e = err[ok]
    yaw_rmse = math.nan if yaw_err is None else float(np.sqrt(np.mean(yaw_err[ok] ** 2)))
    return ErrorStats(
        rmse_m=float(np.sqrt(np.mean(e**2))),
        p95_m=float(np.percentile(e, 95.0)),
        max_m=float(e.max()),
        yaw_rmse_rad=yaw_rmse,
        n=n,
        n_nonfinite=int(err.shape[0]) - n,
    )


def nees(errors: ArrayLike, covariances: ArrayLike, angular: Sequence[bool] = ()) -> NDArray[
    np.float64
]:
    """``ẽ_kᵀ P_k⁻¹ ẽ_k`` of errors ``(K, n)`` with covariances ``(K, n, n)``; shape ``(K,)``.

    ``angular[i]`` true wraps component ``i`` of the error to (−π, π]. A covariance that is not
    symmetric positive definite (Cholesky fails) or a non-finite error gives ``inf`` for that
    sample: an inconsistent filter must not look consistent.
    """
    e = np.array(errors, dtype=np.float64, ndmin=2)
    p = np.asarray(covariances, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    if e.ndim != 2 or p.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise ValueError(f"errors (K, n) and covariances (K, n, n) needed, got {e.shape}, {p.shape}")
    for i, wrap in enumerate(angular):
        if wrap:
            e[:, i] = wrap_angle(e[:, i])
    out = np.full(e.shape[0], np.inf)
    finite = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(p), axis=(1, 2))
    for k in np.flatnonzero(finite):
        pk = 0.5 * (p[k] + p[k].T)
        try:
            c = np.linalg.cholesky(pk)
        except np.linalg.LinAlgError:
            continue
        y = np.linalg.solve(c, e[k])
        out[k] = float(y @ y)
    return out


def chi2_band(dof: int, n_samples: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided ``confidence`` band of the mean of ``n_samples`` independent ``χ²(dof)`` values.

    ``[χ²_{α/2}(N·dof)/N, χ²_{1−α/2}(N·dof)/N]`` with ``α = 1 − confidence``.
    """
    if dof < 1 or n_samples < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"need dof ≥ 1, n_samples ≥ 1, 0 < confidence < 1; got {dof}, "
                         f"{n_samples}, {confidence}")
    a = 0.5 * (1.0 - confidence)
    k = dof * n_samples
    return float(stats.chi2.ppf(a, k)) / n_samples, float(stats.chi2.ppf(1.0 - a, k)) / n_samples


@dataclass(frozen=True)
class ConsistencyStats:
    """Mean NEES or NIS against its χ² band.

    Attributes
    ----------
    mean
        Mean over every finite value (runs and times).
    dof
        Degrees of freedom of one value (state or innovation dimension).
    lo, hi
        95 % band of the mean of ``n_runs`` values (see module docstring).
    n_runs
        Values averaged per time for the band (Monte Carlo runs; 1 for a single run).
    fraction_inside
        Fraction of times whose run-average falls inside ``[lo, hi]``.
    n, n_nonfinite
        Values used and values left out (non-finite: a non-PD covariance or a NaN error).
    """

    mean: float
    dof: int
    lo: float
    hi: float
    n_runs: int
    fraction_inside: float
    n: int
    n_nonfinite: int = 0

    @property
    def mean_inside(self) -> bool:
        """Whether the overall mean lies inside the band of the run average."""
        return self.lo <= self.mean <= self.hi


def nees_consistency(values: ArrayLike, dof: int, confidence: float = 0.95) -> ConsistencyStats:
    """Consistency of NEES values ``(M runs, K times)`` (a 1-D array is one run).

    The band is that of the mean of ``M`` χ²(dof) values; ``fraction_inside`` is the share of the
    ``K`` times whose mean over the runs with a finite value lies inside it (the band of each time
    uses its own number of finite runs).
    """
    v = np.array(values, dtype=np.float64, ndmin=2)
    if v.ndim != 2:
        raise ValueError(f"NEES values must be (runs, times), got shape {v.shape}")
    ok = np.isfinite(v)
    n = int(np.count_nonzero(ok))
    m_runs = int(v.shape[0])
    lo, hi = chi2_band(dof, m_runs, confidence)
    if n == 0:
        return ConsistencyStats(math.nan, dof, lo, hi, m_runs, math.nan, 0, int(v.size))
    counts = ok.sum(axis=0)
    sums = np.where(ok, v, 0.0).sum(axis=0)
    inside = 0
    times = 0
    bands: dict[int, tuple[float, float]] = {}
    for c, s in zip(counts, sums, strict=True):
        if c == 0:
            continue
        b = bands.setdefault(int(c), chi2_band(dof, int(c), confidence))
        times += 1
        inside += int(b[0] <= s / c <= b[1])
    return ConsistencyStats(
        mean=float(v[ok].mean()), dof=dof, lo=lo, hi=hi, n_runs=m_runs,
        fraction_inside=inside / times, n=n, n_nonfinite=int(v.size) - n,
    )


def nis_consistency(
    nis_values: Iterable[float], dof: int, confidence: float = 0.95
) -> ConsistencyStats:
    """Mean NIS of innovations of one dimension against the band of that many independent values.

    Innovations of a Kalman filter are white when it is consistent, so unlike the NEES their mean
    over time is compared with the band for all ``N`` values.
    """
    v = np.asarray(list(nis_values), dtype=np.float64)
    ok = np.isfinite(v)
    n = int(np.count_nonzero(ok))
    if n == 0:
        return ConsistencyStats(math.nan, dof, math.nan, math.nan, 0, math.nan, 0, int(v.size))
    lo, hi = chi2_band(dof, n, confidence)
    lo1, hi1 = chi2_band(dof, 1, confidence)
    w = v[ok]
    return ConsistencyStats(
        mean=float(w.mean()), dof=dof, lo=lo, hi=hi, n_runs=n,
        fraction_inside=float(np.mean((w >= lo1) & (w <= hi1))), n=n,
        n_nonfinite=int(v.size) - n,
    )


def time_to_first_fix(t_ns: ArrayLike, fixed: ArrayLike, t0_ns: int) -> float | None:
    """Seconds from ``t0_ns`` to the first sample with ``fixed`` true; None if there is none."""
    t = np.asarray(t_ns, dtype=np.int64)
    f = np.asarray(fixed, dtype=bool)
    if t.shape != f.shape:
        raise ValueError(f"t_ns and fixed must have the same shape, got {t.shape}, {f.shape}")
    idx = np.flatnonzero(f & (t >= t0_ns))
    if idx.shape[0] == 0:
        return None
    return float(t[idx[0]] - t0_ns) * 1e-9


def recovery_time(
    t_ns: ArrayLike,
    error_m: ArrayLike,
    threshold_m: float,
    after_t_ns: int,
    hold_s: float = 0.0,
) -> float | None:
    """Seconds after ``after_t_ns`` until the error is below ``threshold_m`` and stays below it.

    The error must stay below the threshold from that time to the end of the run, or, with
    ``hold_s > 0``, for at least ``hold_s`` (later excursions are then not held against it). A
    non-finite error counts as above the threshold. None when the run never recovers.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    e = np.asarray(error_m, dtype=np.float64)
    if t.shape != e.shape:
        raise ValueError(f"t_ns and error_m must have the same shape, got {t.shape}, {e.shape}")
    sel = t >= after_t_ns
    t, e = t[sel], e[sel]
    good = np.isfinite(e) & (e < threshold_m)
    if t.shape[0] == 0 or not good.any():
        return None
    hold_ns = int(round(hold_s * 1e9))
    # bad_after[i]: index of the first bad sample at or after i (len(e) if none).
    bad_idx = np.flatnonzero(~good)
    next_bad = np.searchsorted(bad_idx, np.arange(len(e)))
    for i in np.flatnonzero(good):
        j = int(next_bad[i])
        if j >= len(bad_idx):
            return float(t[i] - after_t_ns) * 1e-9
        if hold_ns > 0 and t[bad_idx[j]] - t[i] >= hold_ns:
            return float(t[i] - after_t_ns) * 1e-9
    return None
