"""State layout of the navigation filter and the Gaussian belief over it.

State vector (map frame, NED-aligned, units in the names)::

    x = [X, Y, YAW, VX, VY, HDG_OFF, BAX, BAY, Z]

=========  ======  =============================================================================
index      unit    meaning
=========  ======  =============================================================================
X, Y       m       vehicle reference point in the map frame
YAW        rad     ψ, clockwise from map +x seen from above; body → map ``p = t + R(ψ) p_b``
VX, VY     m/s     velocity in the map frame
HDG_OFF    rad     b_ψ, compass offset: ``yaw_compass = ψ + map_heading_rad + b_ψ``
BAX, BAY   m/s²    horizontal accelerometer bias in the body (FRD, levelled) frame
Z          m       depth, positive down
=========  ======  =============================================================================

YAW and HDG_OFF are angles: they are kept wrapped to (−π, π] (``sonar.geometry.wrap_angle``).

A :class:`Belief` is ``(t_ns, x, P)``, validated on construction (finite, shapes, ``P``
symmetric positive definite) and immutable: its arrays are private read-only copies, so a belief
handed out by an estimator can never change under the caller's feet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sonar.geometry import wrap_angle

__all__ = [
    "ANGULAR_STATES",
    "DIM",
    "Belief",
    "BeliefError",
    "State",
    "is_symmetric_pd",
    "wrap_state",
]


class State(IntEnum):
    """Index of each state component (``x[State.YAW]``, never ``x[2]``)."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4
    HDG_OFF = 5
    BAX = 6
    BAY = 7
    Z = 8


DIM = len(State)
"""Length of the state vector."""

ANGULAR_STATES: tuple[State, ...] = (State.YAW, State.HDG_OFF)
"""Components that are angles and wrap to (−π, π]."""

# Relative asymmetry tolerated (and then removed) in a covariance handed to Belief.
_SYM_RTOL = 1e-8


class BeliefError(ValueError):
    """A state or covariance that cannot form a belief (shape, non-finite, not SPD)."""


def wrap_state(x: ArrayLike) -> NDArray[np.float64]:
    """Copy of ``x`` (``(DIM,)`` or ``(N, DIM)``) with YAW and HDG_OFF wrapped to (−π, π]."""
    out = np.array(x, dtype=np.float64)
    idx = list(ANGULAR_STATES)
    out[..., idx] = wrap_angle(out[..., idx])
    return out


def is_symmetric_pd(P: ArrayLike, rtol: float = _SYM_RTOL) -> bool:
    """Whether ``P`` is square, finite, symmetric within ``rtol`` and positive definite."""
    a = np.asarray(P, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        return False
    scale = float(np.max(np.abs(np.diag(a)))) if a.size else 0.0
    if float(np.max(np.abs(a - a.T), initial=0.0)) > rtol * max(scale, 1e-300):
        return False
    try:
        np.linalg.cholesky(0.5 * (a + a.T))
    except np.linalg.LinAlgError:
        return False
    return True


@dataclass(frozen=True, eq=False)
class Belief:
    """Gaussian belief ``N(x, P)`` over the state at time ``t_ns``.

    Parameters
    ----------
    t_ns
        Time of the belief (integer ns, the one monotonic clock).
    x
        State ``(DIM,)``; angles are wrapped on construction.
    P
        Covariance ``(DIM, DIM)``: finite, symmetric within a relative 1e-8 (then symmetrised
        exactly) and positive definite.

    Raises
    ------
    BeliefError
        On a wrong shape, a non-finite value, an asymmetric or non-positive-definite ``P``.
    """

    t_ns: int
    x: NDArray[np.float64]
    P: NDArray[np.float64]

    def __post_init__(self) -> None:
        if not isinstance(self.t_ns, int | np.integer) or isinstance(self.t_ns, bool):
            raise BeliefError(f"t_ns must be an integer (ns), got {self.t_ns!r}")
        x = np.array(self.x, dtype=np.float64).reshape(-1)
        P = np.array(self.P, dtype=np.float64)
        if x.shape != (DIM,):
            raise BeliefError(f"x must have shape ({DIM},), got {np.shape(self.x)}")
        if P.shape != (DIM, DIM):
            raise BeliefError(f"P must have shape ({DIM}, {DIM}), got {P.shape}")
        if not np.all(np.isfinite(x)):
            bad = [State(int(i)).name for i in np.flatnonzero(~np.isfinite(x))]
            raise BeliefError(f"x has non-finite components {bad}: {x.tolist()}")
        if not np.all(np.isfinite(P)):
            raise BeliefError(f"P has {int(np.count_nonzero(~np.isfinite(P)))} non-finite entries")
        if not is_symmetric_pd(P):
            asym = float(np.max(np.abs(P - P.T)))
            eig = float(np.min(np.linalg.eigvalsh(0.5 * (P + P.T))))
            raise BeliefError(
                f"P is not symmetric positive definite (max |P - Pᵀ| = {asym:.3g}, "
                f"min eigenvalue {eig:.3g})"
            )
        x = wrap_state(x)
        P = 0.5 * (P + P.T)
        x.setflags(write=False)
        P.setflags(write=False)
        object.__setattr__(self, "t_ns", int(self.t_ns))
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "P", P)

    @classmethod
    def _trusted(cls, t_ns: int, x: NDArray[np.float64], P: NDArray[np.float64],
                 copy: bool = True) -> Belief:
        """A belief from arrays the caller has already checked (finite, wrapped, ``P`` exactly
        symmetric and positive definite): estimators use it on their hot path. The arrays are
        copied and frozen like in the validating constructor; with ``copy=False`` they must be
        read-only float64 arrays that nobody writes into (they are then shared)."""
        b = object.__new__(cls)
        if copy:
            xc, Pc = np.array(x, dtype=np.float64), np.array(P, dtype=np.float64)
            xc.setflags(write=False)
            Pc.setflags(write=False)
        else:
            if x.flags.writeable or P.flags.writeable or x.dtype != np.float64 or (
                    P.dtype != np.float64):
                raise BeliefError("Belief._trusted(copy=False) needs read-only float64 arrays")
            xc, Pc = x, P
        # Straight into the instance dict: what object.__setattr__ does on a frozen dataclass,
        # at a third of the cost (an estimator makes one of these per step).
        b.__dict__.update(t_ns=int(t_ns), x=xc, P=Pc)
        return b

    # Helpers -------------------------------------------------------------------------------

    def copy(self) -> Belief:
        """An independent belief with the same values."""
        return Belief(self.t_ns, self.x.copy(), self.P.copy())

    def replace(
        self,
        *,
        t_ns: int | None = None,
        x: ArrayLike | None = None,
        P: ArrayLike | None = None,
    ) -> Belief:
        """A new (validated) belief with some fields replaced."""
        return Belief(
            self.t_ns if t_ns is None else t_ns,
            self.x.copy() if x is None else np.asarray(x, dtype=np.float64),
            self.P.copy() if P is None else np.asarray(P, dtype=np.float64),
        )

    def std(self, i: State) -> float:
        """Standard deviation of component ``i``."""
        return math.sqrt(float(self.P[i, i]))

    @property
    def xy_m(self) -> NDArray[np.float64]:
        """Position ``(x, y)`` in the map frame (m), a fresh array."""
        return np.array(self.x[[State.X, State.Y]])

    @property
    def yaw_rad(self) -> float:
        return float(self.x[State.YAW])

    @property
    def pose_cov(self) -> NDArray[np.float64]:
        """Covariance of ``(x, y, yaw)`` (3×3), a fresh array."""
        i = [State.X, State.Y, State.YAW]
        return np.array(self.P[np.ix_(i, i)])
