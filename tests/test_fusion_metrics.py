"""navfilter.fusion.metrics: accuracy figures on known arrays, NEES/NIS against χ² bands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from navfilter.fusion.metrics import (
    chi2_band,
    error_stats,
    horizontal_errors,
    nees,
    nees_consistency,
    nis_consistency,
    recovery_time,
    time_to_first_fix,
)


def test_error_stats_on_known_arrays() -> None:
    true = np.zeros((4, 2))
    est = np.array([[3.0, 4.0], [0.0, 1.0], [0.0, 0.0], [-1.0, 0.0]])  # errors 5, 1, 0, 1
    s = error_stats(est, true, np.array([0.1, -0.1, math.pi - 0.05, 0.0]),
                    np.array([0.0, 0.0, -math.pi + 0.05, 0.0]))
    assert s.rmse_m == pytest.approx(math.sqrt((25 + 1 + 0 + 1) / 4), abs=1e-12)
    assert s.max_m == pytest.approx(5.0)
    assert s.p95_m == pytest.approx(np.percentile([5, 1, 0, 1], 95), abs=1e-12)
    # The yaw error across ±π wraps to −0.1, not 2π − 0.1.
    assert s.yaw_rmse_rad == pytest.approx(math.sqrt((0.01 + 0.01 + 0.01 + 0) / 4), abs=1e-12)
    assert s.n == 4 and s.n_nonfinite == 0


def test_error_stats_counts_nonfinite_and_rejects_bad_shapes() -> None:
    est = np.array([[1.0, 0.0], [np.nan, 0.0], [0.0, 2.0]])
    s = error_stats(est, np.zeros((3, 2)))
    assert s.n == 2 and s.n_nonfinite == 1
    assert s.rmse_m == pytest.approx(math.sqrt(2.5))
    assert math.isnan(s.yaw_rmse_rad)
    empty = error_stats(np.full((2, 2), np.inf), np.zeros((2, 2)))
    assert empty.n == 0 and math.isnan(empty.rmse_m)
    with pytest.raises(ValueError, match="K, 2"):
        horizontal_errors(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="together"):
        error_stats(est, np.zeros((3, 2)), np.zeros(3), None)


def test_chi2_band_matches_scipy_and_narrows_with_runs() -> None:
    lo, hi = chi2_band(3, 1)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 3)) and hi == pytest.approx(
        stats.chi2.ppf(0.975, 3))
    lo20, hi20 = chi2_band(3, 20)
    assert lo20 == pytest.approx(stats.chi2.ppf(0.025, 60) / 20)
    assert lo < lo20 < 3.0 < hi20 < hi
    with pytest.raises(ValueError):
        chi2_band(0, 1)


def test_nees_of_consistent_gaussian_sample_is_inside_band() -> None:
    rng = np.random.default_rng(1)
    m_runs, k_times, n = 20, 200, 3
    a = rng.normal(size=(n, n))
    P = a @ a.T + 0.5 * np.eye(n)
    L = np.linalg.cholesky(P)
    errs = rng.normal(size=(m_runs, k_times, n)) @ L.T
    v = nees(errs.reshape(-1, n), np.broadcast_to(P, (m_runs * k_times, n, n))).reshape(
        m_runs, k_times)
    c = nees_consistency(v, n)
    assert c.lo < c.mean < c.hi and c.mean_inside
    assert c.mean == pytest.approx(3.0, abs=0.1)  # 4000 χ²(3) values: sd of the mean 0.04
    assert 0.9 < c.fraction_inside <= 1.0  # ≈ 95 % of the times inside the 95 % band
    # An over-confident filter (P 4× too small) is caught.
    bad = nees_consistency(4.0 * v, n)
    assert not bad.mean_inside and bad.fraction_inside < 0.05


def test_nees_wraps_angles_and_flags_non_pd() -> None:
    e = np.array([[2 * math.pi - 0.1, 0.0], [0.1, 0.0], [0.0, np.nan]])
    P = np.broadcast_to(np.diag([0.01, 1.0]), (3, 2, 2)).copy()
    v = nees(e, P, angular=(True, False))
    assert v[0] == pytest.approx(1.0) and v[1] == pytest.approx(1.0)
    assert v[2] == np.inf
    P[1] = np.diag([-1.0, 1.0])
    assert nees(e, P, angular=(True, False))[1] == np.inf
    assert nees_consistency(np.array([[np.inf, 1.0]]), 2).n_nonfinite == 1


def test_nis_consistency() -> None:
    # A 95 % band fails 1 seed in 20 by design; this seed is one of the 19.
    rng = np.random.default_rng(3)
    good = nis_consistency(rng.chisquare(2, 500), 2)
    assert good.lo < good.mean < good.hi
    assert 0.9 < good.fraction_inside < 0.99
    assert not nis_consistency(3.0 * rng.chisquare(2, 500), 2).mean_inside


def test_time_to_first_fix_and_recovery() -> None:
    t = np.arange(10) * 1_000_000_000 + 5_000_000_000
    fixed = np.array([0, 0, 0, 1, 1, 0, 1, 1, 1, 1], bool)
    assert time_to_first_fix(t, fixed, 5_000_000_000) == pytest.approx(3.0)
    assert time_to_first_fix(t, np.zeros(10, bool), 0) is None
    err = np.array([0.0, 0, 5, 4, 0.1, 2.0, 0.1, 0.1, 0.05, 0.1])
    # After the kidnap at t index 2: below 0.3 m for good from index 6.
    assert recovery_time(t, err, 0.3, int(t[2])) == pytest.approx(4.0)
    # With a 0.5 s hold the brief dip at index 4 counts.
    assert recovery_time(t, err, 0.3, int(t[2]), hold_s=0.5) == pytest.approx(2.0)
    assert recovery_time(t, np.full(10, 9.0), 0.3, 0) is None
    err[-1] = np.nan
    assert recovery_time(t, err, 0.3, int(t[2])) is None
