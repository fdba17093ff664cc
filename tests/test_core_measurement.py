"""navfilter.core.measurement: models against sonar's geometry, analytic Jacobians, residuals,
log-likelihood against scipy, and the gating helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.stats import chi2, multivariate_normal

from navfilter.core.gating import chi2_gate, mean_chi2_band, nees, nis
from navfilter.core.measurement import (
    CompassHeading,
    CornerBody,
    DepthGauge,
    Measurement,
    MeasurementModel,
    WallLine,
    gaussian_log_likelihood,
)
from navfilter.core.state import DIM, State
from sonar.geometry import rotation, wrap_angle
from sonar.poolmap import PoolMap

RECT = PoolMap.rectangle(25.0, 7.0)
L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])

MODELS: list[MeasurementModel] = [
    CornerBody((25.0, 7.0)),
    CornerBody((0.0, 0.0)),
    WallLine.from_segment((0.0, 0.0), (25.0, 0.0)),
    WallLine.from_segment((25.0, 0.0), (25.0, 7.0)),
    WallLine(0.7, -3.0),
    CompassHeading(math.radians(30.0)),
    CompassHeading(-2.5),
    DepthGauge(),
]


def random_states(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    X = np.zeros((n, DIM))
    X[:, State.X] = rng.uniform(0.5, 24.5, n)
    X[:, State.Y] = rng.uniform(0.5, 6.5, n)
    X[:, State.YAW] = rng.uniform(-math.pi, math.pi, n)
    X[:, [State.VX, State.VY]] = rng.normal(0, 0.3, (n, 2))
    X[:, State.HDG_OFF] = rng.uniform(-0.2, 0.2, n)
    X[:, [State.BAX, State.BAY]] = rng.normal(0, 0.05, (n, 2))
    X[:, State.Z] = rng.uniform(0, 3, n)
    return X


@pytest.mark.parametrize("model", MODELS, ids=lambda m: repr(m))
def test_analytic_jacobian_matches_central_differences(model: MeasurementModel) -> None:
    rng = np.random.default_rng(10)
    eps = 1e-6
    for x in random_states(rng, 200):
        H = model.jacobian(x)
        assert H.shape == (model.dim, DIM)
        Hn = np.zeros_like(H)
        for j in range(DIM):
            e = np.zeros(DIM)
            e[j] = eps
            # residual() wraps angular components, so the ±π cut does not spoil the difference
            Hn[:, j] = model.residual(model.h(x + e), model.h(x - e)) / (2 * eps)
        np.testing.assert_allclose(H, Hn, atol=1e-6, rtol=0)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: repr(m))
def test_a_jacobian_is_the_callers_own_array(model: MeasurementModel) -> None:
    # Constant Jacobians are made once and handed out as copies: writing into one (as
    # DeskewedWall does) must not change the model.
    x = random_states(np.random.default_rng(12), 1)[0]
    H = model.jacobian(x)
    before = H.copy()
    H[...] = 7.0
    np.testing.assert_array_equal(model.jacobian(x), before)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: repr(m))
def test_h_is_vectorised_over_particles(model: MeasurementModel) -> None:
    X = random_states(np.random.default_rng(11), 40)
    Z = model.h(X)
    assert Z.shape == (40, model.dim)
    for i in range(0, 40, 9):
        np.testing.assert_allclose(Z[i], model.h(X[i]), atol=1e-15)


@pytest.mark.parametrize("pool", [RECT, L_POOL], ids=["rectangle", "L"])
def test_wall_line_predicts_what_sonar_poolmap_says_a_wall_looks_like(pool: PoolMap) -> None:
    # sonar.poolmap.Line.in_body gives the body (d ≥ 0, α) of a map wall; from the interior
    # WallLine.from_segment must agree exactly (the posefix convention, not imported).
    rng = np.random.default_rng(12)
    n = 0
    for x in random_states(rng, 300):
        t = x[[State.X, State.Y]]
        if not pool.contains(t):
            continue
        n += 1
        for w in pool.walls:
            ref = w.line.in_body(t, float(x[State.YAW]))
            d, a = WallLine.from_segment(w.p0, w.p1).h(x)
            if d > 1e-9:  # the infinite line of a concave pool's wall may pass the other side
                assert d == pytest.approx(ref.distance_m, abs=1e-12)
                assert float(wrap_angle(a - ref.normal_rad)) == pytest.approx(0.0, abs=1e-12)
    assert n > 50


def test_corner_body_gives_the_paper_ground_truth() -> None:
    x = np.zeros(DIM)
    x[[State.X, State.Y]] = [21.0, 3.0]
    np.testing.assert_allclose(CornerBody((25.0, 7.0)).h(x), [4.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(CornerBody((25.0, 0.0)).h(x), [4.0, -3.0], atol=1e-12)
    # Rotated vehicle: body → map p = t + R(ψ) c must give the corner back.
    x[State.YAW] = 0.8
    c = CornerBody((25.0, 7.0)).h(x)
    np.testing.assert_allclose(np.array([21.0, 3.0]) + rotation(0.8) @ c, [25.0, 7.0], atol=1e-12)


def test_compass_and_residual_wrap_at_the_cut() -> None:
    x = np.zeros(DIM)
    x[State.YAW], x[State.HDG_OFF] = 3.1, 0.05
    m = CompassHeading(0.1)
    z_hat = m.h(x)
    assert z_hat[0] == pytest.approx(3.25 - 2 * math.pi)
    assert m.residual(np.array([3.1]), z_hat)[0] == pytest.approx(-0.15)
    w = WallLine(0.0, 5.0)
    r = w.residual(np.array([1.0, math.pi - 0.01]), np.array([0.5, -math.pi + 0.01]))
    np.testing.assert_allclose(r, [0.5, -0.02], atol=1e-12)
    assert DepthGauge().residual(np.array([1.0]), np.array([3.5]))[0] == -2.5  # no wrap for depth
    assert m.angular == (True,) and w.angular == (False, True) and DepthGauge().dim == 1


@pytest.mark.parametrize("model", MODELS, ids=lambda m: repr(m))
def test_log_likelihood_matches_scipy_multivariate_normal(model: MeasurementModel) -> None:
    rng = np.random.default_rng(13)
    X = random_states(rng, 30)
    A = rng.normal(size=(model.dim, model.dim))
    R = A @ A.T * 0.01 + np.eye(model.dim) * 1e-3
    z = model.h(X[0]) + rng.normal(0, 0.05, model.dim)
    ll = model.log_likelihood(z, R, X)
    assert ll.shape == (30,)
    r = model.residual(z, model.h(X))
    ref = multivariate_normal(mean=np.zeros(model.dim), cov=R).logpdf(r)
    np.testing.assert_allclose(ll, np.atleast_1d(ref), rtol=1e-10, atol=1e-10)


def test_log_likelihood_rejects_a_bad_covariance() -> None:
    with pytest.raises(ValueError, match="not positive definite"):
        gaussian_log_likelihood(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="finite"):
        gaussian_log_likelihood(np.zeros(2), np.array([[np.nan, 0.0], [0.0, 1.0]]))


def test_models_reject_non_finite_parameters() -> None:
    with pytest.raises(ValueError, match="finite"):
        CornerBody((float("nan"), 0.0))
    with pytest.raises(ValueError, match="finite"):
        WallLine(0.0, float("inf"))
    with pytest.raises(ValueError, match="degenerate"):
        WallLine.from_segment((1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="map_heading_rad"):
        CompassHeading(float("nan"))


def test_flipped_wall_is_the_other_face() -> None:
    w = WallLine.from_segment((18.0, 2.0), (18.0, 3.0))  # outward +x: seen from x < 18
    f = w.flipped()
    assert f == WallLine.from_segment((18.0, 3.0), (18.0, 2.0))
    x = np.zeros(DIM)
    x[State.X] = 21.0
    assert w.h(x)[0] == pytest.approx(-3.0) and f.h(x)[0] == pytest.approx(3.0)


def test_measurement_freezes_its_arrays() -> None:
    z = np.array([1.0, 2.0])
    m = Measurement(3, z, np.eye(2), WallLine(0.0, 1.0), "wall:0", 9.0)
    z[0] = 5.0
    assert m.z[0] == 1.0 and not m.z.flags.writeable and not m.R.flags.writeable


# ------------------------------------------------------------------------------------------
# Gating
# ------------------------------------------------------------------------------------------


def test_chi2_gate_and_bands_match_scipy() -> None:
    assert chi2_gate(2, 0.99) == pytest.approx(9.2103, abs=1e-4)
    assert chi2_gate(1) == pytest.approx(float(chi2.ppf(0.997, 1)))
    lo, hi = mean_chi2_band(9, 50)
    assert lo == pytest.approx(chi2.ppf(0.025, 450) / 50) and hi == pytest.approx(
        chi2.ppf(0.975, 450) / 50)
    with pytest.raises(ValueError):
        chi2_gate(0)
    with pytest.raises(ValueError):
        chi2_gate(2, 1.0)


def test_nis_and_nees_are_the_mahalanobis_square_and_nan_for_bad_covariances() -> None:
    rng = np.random.default_rng(14)
    A = rng.normal(size=(3, 3))
    S = A @ A.T + np.eye(3)
    y = rng.normal(size=3)
    assert nis(y, S) == pytest.approx(float(y @ np.linalg.inv(S) @ y), rel=1e-12)
    assert nees(y, S) == nis(y, S)
    assert math.isnan(nis(y, -S)) and math.isnan(nis(y[:2], S))
    assert math.isnan(nis(np.array([np.nan, 0.0, 0.0]), S))
