"""Posterior Cramér–Rao lower bound (PCRLB) of a navigation scenario.

For a state ``x_{k+1} = f(x_k, u_k) + w_k``, ``w_k ~ N(0, Q_k)``, and measurements
``z_k = h(x_k) + v_k``, ``v_k ~ N(0, R_k)``, the Fisher information ``J_k`` of the posterior obeys
(Tichavský, Muravchik & Nehorai 1998, eq. 21, additive Gaussian noise)::

    J_{k+1} = (Q_k + F_k J_k⁻¹ F_kᵀ)⁻¹ + H_{k+1}ᵀ R_{k+1}⁻¹ H_{k+1}

with ``F_k = ∂f/∂x`` and ``H_k = ∂h/∂x`` evaluated at the **true** state; any unbiased estimator
has ``E[(x̂ − x)(x̂ − x)ᵀ] ⪰ J_k⁻¹``. (The exact bound takes the expectation of the Jacobians over
the prior of the true trajectory; for one fixed trajectory with small errors the Jacobians at the
truth are what it reduces to, the usual practice for a scripted scenario.)

The recursion is evaluated here in covariance form, ``B = J⁻¹``, which needs no inverse of a
singular ``Q`` (states without process noise) and no inverse of an uninformative ``J``::

    predict:  B ← F B Fᵀ + Q                         (= (Q + F J⁻¹ Fᵀ))
    update:   B ← B − B Hᵀ (H B Hᵀ + R)⁻¹ H B        (= (B⁻¹ + Hᵀ R⁻¹ H)⁻¹, matrix inversion lemma)

written in Joseph form ``(I − K H) B (I − K H)ᵀ + K R Kᵀ`` and symmetrised, so ``B`` stays
symmetric positive definite. Measurements at the same time may come one by one or stacked: the
information adds either way. In the linear Gaussian case ``B`` is exactly the Kalman filter's
covariance (the Kalman filter is efficient), which the tests check.

The scenario bound (:func:`pcrlb_along`) walks a time-ordered list of steps built at the truth:
prediction steps carry the true state, the input and ``dt``, and use the motion model's ``F`` and
``Q``; measurement steps carry the true state, a measurement model (its analytic ``jacobian``) and
the noise ``R`` the scenario's sensors produce there (walls and corners in view, compass, depth).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BoundTrace",
    "MeasureAtTruth",
    "PredictAtTruth",
    "bound_rms_position_m",
    "information_update",
    "pcrlb_along",
    "pcrlb_linear",
    "predict_bound",
]


class _Motion(Protocol):
    def F(self, x: NDArray[np.float64], u: Any, dt_s: float) -> NDArray[np.float64]: ...

    def Q(self, x: NDArray[np.float64], u: Any, dt_s: float) -> NDArray[np.float64]: ...


class _Model(Protocol):
    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]: ...


def _sym(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 * (a + a.T)


def predict_bound(
    B: NDArray[np.float64], F: NDArray[np.float64], Q: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Prediction of the bound: ``F B Fᵀ + Q`` (the inverse of ``(Q + F J⁻¹ Fᵀ)⁻¹``)."""
    return _sym(F @ B @ F.T + Q)


def information_update(
    B: NDArray[np.float64], H: NDArray[np.float64], R: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Add the information ``Hᵀ R⁻¹ H`` of one measurement to the bound ``B = J⁻¹``.

    Joseph form of ``(B⁻¹ + Hᵀ R⁻¹ H)⁻¹`` (module docstring). Raises ``ValueError`` when the
    shapes disagree or ``H B Hᵀ + R`` is singular.
    """
    H = np.atleast_2d(np.asarray(H, dtype=np.float64))
    R = np.atleast_2d(np.asarray(R, dtype=np.float64))
    n = B.shape[0]
    m = H.shape[0]
    if H.shape != (m, n) or R.shape != (m, m):
        raise ValueError(f"H must be ({m}, {n}) and R ({m}, {m}); got {H.shape}, {R.shape}")
    S = _sym(H @ B @ H.T + R)
    K = np.linalg.solve(S, H @ B).T  # B Hᵀ S⁻¹ (S and B symmetric)
    A = np.eye(n) - K @ H
    return _sym(A @ B @ A.T + K @ R @ K.T)


def pcrlb_linear(
    B0: ArrayLike,
    F: ArrayLike,
    Q: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    n_steps: int,
) -> NDArray[np.float64]:
    """Bound of a linear time-invariant model: ``(n_steps, n, n)`` after each predict+update.

    ``B0`` is the prior covariance (the inverse of the prior information ``J_0``); step ``k``
    predicts with ``(F, Q)`` and then adds the measurement ``(H, R)``.
    """
    B = np.asarray(B0, dtype=np.float64)
    f, q = np.asarray(F, dtype=np.float64), np.asarray(Q, dtype=np.float64)
    h, r = np.atleast_2d(np.asarray(H, dtype=np.float64)), np.atleast_2d(np.asarray(R, float))
    out = np.empty((n_steps, *B.shape))
    for k in range(n_steps):
        B = information_update(predict_bound(B, f, q), h, r)
        out[k] = B
    return out


@dataclass(frozen=True, eq=False)
class PredictAtTruth:
    """Propagate the bound from the previous step to ``t_ns`` along the true state ``x_true``
    (the state at the start of the interval) with input ``u`` over ``dt_s``."""

    t_ns: int
    x_true: NDArray[np.float64]
    u: Any
    dt_s: float


@dataclass(frozen=True, eq=False)
class MeasureAtTruth:
    """A measurement of model ``model`` with noise ``R`` taken at the true state ``x_true``."""

    t_ns: int
    x_true: NDArray[np.float64]
    model: _Model
    R: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class BoundTrace:
    """The bound after every step: ``t_ns (K,)`` and ``B (K, n, n)`` (covariance units)."""

    t_ns: NDArray[np.int64]
    B: NDArray[np.float64]

    def at(self, t_ns: ArrayLike) -> NDArray[np.float64]:
        """Bound in force at each of ``t_ns``: the last step at or before it ``(M, n, n)``.

        Times before the first step get the first bound.
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        i = np.searchsorted(self.t_ns, t, side="right") - 1
        return self.B[np.clip(i, 0, len(self.t_ns) - 1)]


def pcrlb_along(
    B0: ArrayLike,
    motion: _Motion,
    steps: Iterable[PredictAtTruth | MeasureAtTruth],
    t0_ns: int = 0,
) -> BoundTrace:
    """Evaluate the PCRLB recursion along a scenario's true trajectory (module docstring).

    Parameters
    ----------
    B0
        Prior covariance (``J_0⁻¹``), e.g. the filter's initial covariance.
    motion
        The motion model: ``F(x, u, dt_s)`` and ``Q(x, u, dt_s)``.
    steps
        Time-ordered predictions and measurements at the truth.
    t0_ns
        Time of ``B0``.

    Returns
    -------
    BoundTrace
        The bound at ``t0_ns`` and after every step.
    """
    B = _sym(np.asarray(B0, dtype=np.float64))
    ts: list[int] = [t0_ns]
    Bs: list[NDArray[np.float64]] = [B]
    for s in steps:
        if isinstance(s, PredictAtTruth):
            if s.dt_s > 0:
                x = np.asarray(s.x_true, dtype=np.float64)
                B = predict_bound(B, motion.F(x, s.u, s.dt_s), motion.Q(x, s.u, s.dt_s))
        else:
            x = np.asarray(s.x_true, dtype=np.float64)
            B = information_update(B, s.model.jacobian(x), np.asarray(s.R, dtype=np.float64))
        if ts[-1] == s.t_ns:
            Bs[-1] = B
        else:
            ts.append(int(s.t_ns))
            Bs.append(B)
    return BoundTrace(np.asarray(ts, dtype=np.int64), np.stack(Bs))


def bound_rms_position_m(B: NDArray[np.float64], xy_index: Sequence[int] = (0, 1)) -> float:
    """The RMS horizontal error that the bound allows, ``sqrt(mean_k tr B_k[xy, xy])`` (m).

    ``B`` is ``(K, n, n)`` (or one ``(n, n)``); compare with the horizontal RMSE at the same times.
    """
    b = np.asarray(B, dtype=np.float64)
    if b.ndim == 2:
        b = b[None]
    i = list(xy_index)
    tr = b[:, i[0], i[0]] + b[:, i[1], i[1]]
    return math.sqrt(float(np.mean(tr)))
