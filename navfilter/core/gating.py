"""Chi-square gates and consistency statistics.

For a Gaussian innovation ``y ~ N(0, S)`` of dimension ``k`` the normalised innovation squared
``NIS = yᵀ S⁻¹ y`` is χ²(k); a gate of probability ``p`` accepts ``NIS ≤ χ²_k⁻¹(p)``. For a state
error ``e = x̂ − x`` with covariance ``P``, ``NEES = eᵀ P⁻¹ e`` is χ²(DIM) when the filter is
consistent. The mean of ``n`` independent χ²(k) draws times ``n`` is χ²(n k), which gives the
two-sided band on a mean NEES or NIS (Bar-Shalom, Li & Kirubarajan, §5.4).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import chi2

__all__ = ["DEFAULT_GATE_PROBABILITY", "chi2_gate", "mean_chi2_band", "nees", "nis"]

DEFAULT_GATE_PROBABILITY = 0.997
"""Gate probability (≈ the 3σ of one dimension)."""


@lru_cache(maxsize=256)
def chi2_gate(dof: int, probability: float = DEFAULT_GATE_PROBABILITY) -> float:
    """Threshold ``χ²_dof⁻¹(probability)`` on the NIS of a ``dof``-dimensional innovation.

    Raises
    ------
    ValueError
        For ``dof < 1`` or a probability outside (0, 1).
    """
    if int(dof) != dof or dof < 1:
        raise ValueError(f"chi-square gate needs an integer dof ≥ 1, got {dof!r}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must lie in (0, 1), got {probability!r}")
    return float(chi2.ppf(probability, int(dof)))


def mean_chi2_band(dof: int, n: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` band on the mean of ``n`` independent χ²(dof) values."""
    if n < 1 or dof < 1:
        raise ValueError(f"need n ≥ 1 and dof ≥ 1, got n={n!r}, dof={dof!r}")
    a = (1.0 - probability) / 2.0
    return (float(chi2.ppf(a, n * dof)) / n, float(chi2.ppf(1.0 - a, n * dof)) / n)


def _quadratic(v: ArrayLike, C: ArrayLike) -> float:
    e = np.asarray(v, dtype=np.float64).reshape(-1)
    M = np.atleast_2d(np.asarray(C, dtype=np.float64))
    if M.shape != (e.size, e.size) or not (np.all(np.isfinite(e)) and np.all(np.isfinite(M))):
        return math.nan
    try:
        L = np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError:
        return math.nan
    w = np.linalg.solve(L, e)
    return float(w @ w)


def nis(y: ArrayLike, S: ArrayLike) -> float:
    """``yᵀ S⁻¹ y``; NaN when ``S`` is not finite symmetric positive definite of the right size."""
    return _quadratic(y, S)


def nees(error: ArrayLike, P: ArrayLike) -> float:
    """``eᵀ P⁻¹ e`` (angles in ``error`` must already be wrapped); NaN for a bad ``P``."""
    return _quadratic(error, P)
