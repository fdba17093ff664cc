"""The compiled kernels against the NumPy formulas they replace."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.core.kernels import (
    _cos_sin,
    ekf_accept,
    ekf_update,
    gaussian_log_density,
    mean_pose,
    perturb,
    propagate_cloud,
    weighted_mean_cov,
)
from sonar.geometry import wrap_angle

ANG = np.array([2, 5], dtype=np.int64)


def _reference_mean_cov(x: np.ndarray, w: np.ndarray, angular: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    mean = w @ x
    mean[angular] = np.arctan2(w @ np.sin(x[:, angular]), w @ np.cos(x[:, angular]))
    e = x - mean
    e[:, angular] = wrap_angle(e[:, angular])
    return mean, (e * w[:, None]).T @ e


@pytest.mark.parametrize("yaw_sigma", [0.05, 0.2, 2.0])
def test_weighted_mean_cov_matches_numpy_across_the_angle_cut(yaw_sigma: float) -> None:
    """A yaw cloud across ±π: narrow (every angle within 45° of the first: the series path),
    wider (libm), spread over the circle."""
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 0.3, (3000, 9)) + np.arange(9)
    x[:, 2] = wrap_angle(math.pi + rng.normal(0.0, yaw_sigma, 3000))
    x[0, 2] = wrap_angle(math.pi + 0.5 * yaw_sigma)  # the series' reference, inside the cloud
    w = rng.random(3000)
    w /= w.sum()
    angular = np.zeros(9, dtype=bool)
    angular[ANG] = True
    mean, cov = weighted_mean_cov(x, w, angular)
    ref_mean, ref_cov = _reference_mean_cov(x, w, angular)
    np.testing.assert_allclose(wrap_angle(mean - ref_mean), 0.0, atol=1e-12)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-10, atol=1e-15)
    assert np.array_equal(cov, cov.T)
    if yaw_sigma < 1.0:
        assert cov[2, 2] == pytest.approx(yaw_sigma**2, rel=0.1)  # the wrapped spread, not 2π's
    np.testing.assert_allclose(mean_pose(x, w), mean[:3], atol=1e-12)


@pytest.mark.parametrize("yaw_sigma", [0.05, 0.2, 2.0])
def test_cos_sin_match_libm_across_the_angle_cut(yaw_sigma: float) -> None:
    """The propagation's headings: narrow and wider (the series path, by rotation about the
    first), spread over the circle (libm)."""
    rng = np.random.default_rng(2)
    a = wrap_angle(math.pi + rng.normal(0.0, yaw_sigma, 5000))
    c, s = _cos_sin(a)
    # Across the cut d = a − r ∓ 2π carries 2π's rounding, 2.4e-16, once or twice.
    np.testing.assert_allclose(c, np.cos(a), rtol=0, atol=1e-15)
    np.testing.assert_allclose(s, np.sin(a), rtol=0, atol=1e-15)
    assert _cos_sin(np.zeros(0))[0].shape == (0,)


def test_gaussian_log_density_matches_numpy_across_the_angle_cut() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(0.0, 0.3, (2000, 9))
    x[:, 2] = wrap_angle(math.pi + rng.normal(0.0, 0.2, 2000))
    mean = np.r_[0.1, -0.2, -math.pi + 0.05, 0, 0, 3.1, 0, 0, 0]
    A = rng.normal(0.0, 1.0, (9, 9))
    icov = A @ A.T + np.eye(9)
    angular = np.zeros(9, dtype=bool)
    angular[ANG] = True
    e = x - mean
    e[:, angular] = wrap_angle(e[:, angular])
    ref = -0.5 * np.einsum("ij,jk,ik->i", e, icov, e)
    np.testing.assert_allclose(gaussian_log_density(x, mean, icov, angular), ref, rtol=1e-12)


def test_perturb_draws_the_asked_covariance_and_wraps() -> None:
    rng = np.random.default_rng(2)
    L = np.tril(rng.normal(0.0, 0.1, (9, 9)))
    x = np.tile(np.r_[1.0, 2.0, 3.1, 0, 0, -3.1, 0, 0, 0], (40000, 1))
    out = perturb(x, rng.standard_normal(x.shape), L, ANG)
    assert np.all(np.abs(out[:, ANG]) <= math.pi)
    e = out - x
    e[:, ANG] = wrap_angle(e[:, ANG])
    C = L @ L.T
    d = np.diag(C)
    sampling_sd = np.sqrt((np.outer(d, d) + C**2) / len(x))  # of a sample covariance entry
    assert np.all(np.abs(np.cov(e.T) - C) < 5 * sampling_sd)


def test_propagate_cloud_reports_maxima_and_nan() -> None:
    x = np.zeros((4, 9))
    x[1, 3], x[2, 7], x[3, 0] = -2.0, 0.5, 40.0
    out, m = propagate_cloud(x, 0.0, 0.0, 0.0, 0.0, 0.1, 1.0, 0.1, 0.005)
    assert out[1, 0] == pytest.approx(-0.2) and out[3, 0] == 40.0
    np.testing.assert_allclose(m, [40.0, 2.0, 0.05, 0.0, 0.5], rtol=1e-15)  # vy = φ₁·(−b_ay)
    x[2, 4] = np.nan
    assert math.isnan(propagate_cloud(x, 0.0, 0.0, 0.0, 0.0, 0.1, 1.0, 0.1, 0.005)[1][0])


def test_perturb_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="perturb"):
        perturb(np.zeros((4, 9)), np.zeros((3, 8)), np.zeros((9, 8)), ANG)


def _state() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    x = np.r_[21.0, 3.0, 0.2, np.zeros(6)]
    P = np.diag([0.05, 0.05, 0.01, 0.02, 0.02, 0.01, 0.01, 0.01, 0.05]) ** 2
    H = np.zeros((2, 9))
    H[0, 1], H[1, 2], H[1, 5] = 1.0, -1.0, 0.5
    R = np.diag([0.015**2, math.radians(0.8) ** 2])
    return x, P, H, R


def test_ekf_update_is_the_joseph_form_update() -> None:
    x, P, H, R = _state()
    # z − ẑ with its angle wrapped: ẑ₁ just below +π, z₁ just above −π.
    z, z_hat = np.array([3.02, -math.pi + 0.01]), np.array([3.0, math.pi - 0.01])
    y = np.array([0.02, 0.02])
    status, nis, y1, S, x1, P1 = ekf_update(x, P, H, z, z_hat, np.array([1]), R, math.inf, ANG)
    np.testing.assert_allclose(y1, y, rtol=0, atol=1e-12)
    S_ref = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_ref)
    IKH = np.eye(9) - K @ H
    assert status == 0
    assert nis == pytest.approx(y @ np.linalg.solve(S_ref, y), rel=1e-12)
    np.testing.assert_allclose(S, S_ref, rtol=1e-12)
    np.testing.assert_allclose(x1, x + K @ y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P1, IKH @ P @ IKH.T + K @ R @ K.T, rtol=0, atol=1e-15)
    assert np.array_equal(P1, P1.T)


@pytest.mark.parametrize("case, status", [("nan_y", 1), ("inf_R", 1), ("asymmetric_R", 2),
                                          ("indefinite_R", 2), ("gate", 4)])
def test_ekf_update_refuses_with_a_status(case: str, status: int) -> None:
    x, P, H, R = _state()
    y = np.array([0.02, -0.01])
    gate = math.inf
    if case == "nan_y":
        y[1] = np.nan
    elif case == "inf_R":
        R[0, 0] = np.inf
    elif case == "asymmetric_R":
        R[0, 1] = 1e-6
    elif case == "indefinite_R":
        R[1, 1] = -1e-4
    else:
        gate = 0.1
    got, _, _, _, x1, P1 = ekf_update(x, P, H, y, np.zeros(2), ANG[:0], R, gate, ANG)
    assert got == status
    assert x1 is x and P1 is P  # untouched


def test_ekf_accept_wraps_symmetrises_and_tests_definiteness() -> None:
    x = np.r_[0.0, 0.0, 3.5, np.zeros(6)]
    P = np.eye(9)
    P[0, 1] = 1e-3
    ok, x1, P1 = ekf_accept(x, P, ANG, -math.inf)
    assert ok and x1[2] == pytest.approx(3.5 - 2 * math.pi) and P1[1, 0] == P1[0, 1] == 5e-4
    P[4, 4] = -1.0
    assert not ekf_accept(x, P, ANG, -math.inf)[0]
    assert ekf_accept(x, P, ANG, 1.0)[0]  # λ_min(Q) vouches: no Cholesky (as a predict)
    x[3] = np.nan
    assert not ekf_accept(x, np.eye(9), ANG, 1.0)[0]
