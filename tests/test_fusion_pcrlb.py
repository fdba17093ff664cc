"""navfilter.fusion.pcrlb: the bound recursion against the Kalman filter and the information form."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from navfilter.fusion.pcrlb import (
    MeasureAtTruth,
    PredictAtTruth,
    bound_rms_position_m,
    information_update,
    pcrlb_along,
    pcrlb_linear,
)

DT = 0.1
F_CV = np.array([[1.0, DT], [0.0, 1.0]])
Q_CV = 0.05 * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
H_POS = np.array([[1.0, 0.0]])
R_POS = np.array([[0.2**2]])
P0 = np.diag([4.0, 1.0])


def test_linear_cv_bound_equals_kalman_covariance() -> None:
    """Linear Gaussian: the PCRLB is the Kalman filter's covariance (filterpy as the reference)."""
    bound = pcrlb_linear(P0, F_CV, Q_CV, H_POS, R_POS, 200)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.zeros(2)
    kf.P, kf.F, kf.Q, kf.H, kf.R = P0.copy(), F_CV, Q_CV, H_POS, R_POS
    rng = np.random.default_rng(0)
    for k in range(200):
        kf.predict()
        kf.update(rng.normal(size=1))  # the covariance does not depend on the data
        np.testing.assert_allclose(bound[k], kf.P, rtol=1e-9, atol=1e-14)


def test_information_form_recursion() -> None:
    """Covariance form against J_{k+1} = (Q + F J⁻¹ Fᵀ)⁻¹ + Hᵀ R⁻¹ H written out directly."""
    bound = pcrlb_linear(P0, F_CV, Q_CV, H_POS, R_POS, 50)
    J = np.linalg.inv(P0)
    for k in range(50):
        J = np.linalg.inv(Q_CV + F_CV @ np.linalg.inv(J) @ F_CV.T) + H_POS.T @ np.linalg.inv(
            R_POS) @ H_POS
        np.testing.assert_allclose(bound[k], np.linalg.inv(J), rtol=1e-9)


def test_bound_is_below_monte_carlo_mse_of_kalman_filter() -> None:
    """The KF attains the bound: its Monte Carlo MSE matches it within sampling error."""
    rng = np.random.default_rng(4)
    runs, steps = 400, 60
    bound = pcrlb_linear(P0, F_CV, Q_CV, H_POS, R_POS, steps)
    sq = np.zeros((steps, 2))
    Lq, L0 = np.linalg.cholesky(Q_CV), np.linalg.cholesky(P0)
    for _ in range(runs):
        x = L0 @ rng.normal(size=2)
        xh, P = np.zeros(2), P0.copy()
        for k in range(steps):
            x = F_CV @ x + Lq @ rng.normal(size=2)
            z = H_POS @ x + 0.2 * rng.normal(size=1)
            xh, P = F_CV @ xh, F_CV @ P @ F_CV.T + Q_CV
            K = P @ H_POS.T / (H_POS @ P @ H_POS.T + R_POS)
            xh = xh + (K @ (z - H_POS @ xh)).ravel()
            P = (np.eye(2) - K @ H_POS) @ P
            sq[k] += (xh - x) ** 2
    mse = sq / runs
    # 400 runs: the MSE of one component has a relative sd of sqrt(2/400) = 7 %; allow 4 sd.
    np.testing.assert_allclose(mse, np.diagonal(bound, axis1=1, axis2=2), rtol=0.3)


class _CV:
    """The CV model in the motion-model protocol (F and Q, ignoring the input)."""

    def F(self, x: NDArray[np.float64], u: Any, dt_s: float) -> NDArray[np.float64]:
        return np.array([[1.0, dt_s], [0.0, 1.0]])

    def Q(self, x: NDArray[np.float64], u: Any, dt_s: float) -> NDArray[np.float64]:
        return 0.05 * np.array([[dt_s**3 / 3, dt_s**2 / 2], [dt_s**2 / 2, dt_s]])


class _Range:
    """Range to a beacon at position 10 (1-D): h = |10 − x|, H = ∓1."""

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([[-np.sign(10.0 - x[0]), 0.0]])


def test_pcrlb_along_truth_steps_matches_linear_and_merges_same_time() -> None:
    steps: list[PredictAtTruth | MeasureAtTruth] = []
    x = np.array([0.0, 1.0])
    for k in range(1, 31):
        steps.append(PredictAtTruth(k * 100_000_000, x.copy(), None, DT))
        x = F_CV @ x
        steps.append(MeasureAtTruth(k * 100_000_000, x.copy(), _Range(), R_POS))
    trace = pcrlb_along(P0, _CV(), steps)
    assert trace.t_ns.shape == (31,)  # t0 and one entry per time (predict+update merged)
    np.testing.assert_allclose(trace.B[1:], pcrlb_linear(P0, F_CV, Q_CV, H_POS, R_POS, 30),
                               rtol=1e-9)
    np.testing.assert_allclose(trace.at([0, 150_000_000])[1], trace.B[1])
    assert bound_rms_position_m(trace.B[-1:], (0, 1)) == pytest.approx(
        np.sqrt(trace.B[-1].trace()))


def test_stacked_and_sequential_updates_agree() -> None:
    H = np.array([[1.0, 0.0], [0.3, 1.0]])
    R = np.diag([0.1, 0.2])
    seq = information_update(information_update(P0, H[:1], R[:1, :1]), H[1:], R[1:, 1:])
    np.testing.assert_allclose(information_update(P0, H, R), seq, rtol=1e-12)
    with pytest.raises(ValueError, match="H must be"):
        information_update(P0, np.ones((1, 3)), R[:1, :1])
