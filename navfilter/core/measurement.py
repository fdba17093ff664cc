"""Measurement models shared by the EKF and the particle filter.

One interface (:class:`MeasurementModel`): ``h(x)`` (vectorised over particles), the analytic
``jacobian(x)``, the angle-aware ``residual(z, ẑ)`` and the Gaussian ``log_likelihood(z, R, X)``.
A :class:`Measurement` carries its model, noise ``R``, gate and landmark id, so the estimators need
no per-sensor branches; each update leaves an :class:`UpdateReport`.

Models (state ``x`` as in :mod:`navfilter.core.state`; pose ``t = (X, Y)``, ``ψ = YAW``)
----------------------------------------------------------------------------------------
:class:`CornerBody` — a map corner ``m`` seen in the body frame::

    h(x) = R(ψ)ᵀ (m − t)                 ∂h/∂t = −R(ψ)ᵀ,  ∂h/∂ψ = (dR(ψ)ᵀ/dψ)(m − t)

:class:`WallLine` — a map wall as the outward line ``n(φ)·p = e`` (interior on the side opposite
the normal; sonar/posefix.py's convention), seen in the body frame as the wall
``n(α)·p_b = d`` of :class:`sonar.features.WallFeature`::

    h(x) = (d̂, α̂) = (e − n(φ)·t,  wrap(φ − ψ))      ∂d̂/∂t = −n(φ)ᵀ,  ∂α̂/∂ψ = −1

``d̂ > 0`` on the interior side. :meth:`WallLine.from_segment` builds it from a counter-clockwise
polygon edge (interior on the left), as ``sonar.poolmap.PoolMap`` keeps its polygon.

:class:`CompassHeading` — the autopilot's north-referenced yaw::

    h(x) = wrap(ψ + map_heading_rad + b_ψ)          ∂h/∂ψ = ∂h/∂b_ψ = 1

:class:`DepthGauge` — the pressure sensor's depth: ``h(x) = Z``.

Log-likelihood (per particle ``x_i``, residual ``r_i = z ⊖ h(x_i)``)::

    log p(z | x_i) = −½ r_iᵀ R⁻¹ r_i − ½ log det(2π R)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navfilter.core.state import DIM, State

__all__ = [
    "CompassHeading",
    "CornerBody",
    "DepthGauge",
    "Measurement",
    "MeasurementModel",
    "UpdateReport",
    "WallLine",
    "gaussian_log_likelihood",
    "wrap_residual",
]

_X, _Y, _YAW, _HDG, _Z = State.X, State.Y, State.YAW, State.HDG_OFF, State.Z


_TWO_PI = 2.0 * math.pi
_TWO_PI_HALF = math.pi


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wrap to (−π, π] (same convention as ``sonar.geometry.wrap_angle``)."""
    return np.asarray(np.pi - np.mod(np.pi - a, 2.0 * np.pi), dtype=np.float64)


def wrap_residual(
    z: ArrayLike, z_hat: ArrayLike, angular: tuple[bool, ...]
) -> NDArray[np.float64]:
    """``z − ẑ`` with the ``angular`` components wrapped to (−π, π]; broadcasts over ``ẑ``."""
    r = np.subtract(z, z_hat, dtype=np.float64)
    if r.ndim == 1:  # the EKF's hot path: Python floats are faster than array indexing here
        for i, a in enumerate(angular):
            if a:
                r[i] = _TWO_PI_HALF - (_TWO_PI_HALF - float(r[i])) % _TWO_PI
    elif any(angular):
        idx = [i for i, a in enumerate(angular) if a]
        r[..., idx] = _wrap(r[..., idx])
    return r


def gaussian_log_likelihood(r: ArrayLike, R: ArrayLike) -> NDArray[np.float64]:
    """``log N(r; 0, R)`` for residuals ``r`` of shape ``(dim,)`` or ``(N, dim)``.

    Raises
    ------
    ValueError
        When ``R`` is not a finite positive-definite ``(dim, dim)`` matrix.
    """
    res = np.atleast_2d(np.asarray(r, dtype=np.float64))
    cov = np.atleast_2d(np.asarray(R, dtype=np.float64))
    k = res.shape[-1]
    if cov.shape != (k, k) or not np.all(np.isfinite(cov)):
        raise ValueError(f"R must be a finite ({k}, {k}) matrix, got {cov.tolist()}")
    try:
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        raise ValueError(f"R is not positive definite: {cov.tolist()}") from None
    w = np.linalg.solve(L, res.T)  # (dim, N): L w = rᵀ, so |w|² = rᵀ R⁻¹ r
    logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
    out = -0.5 * np.sum(w * w, axis=0) - 0.5 * (logdet + k * math.log(2.0 * math.pi))
    return np.asarray(out, dtype=np.float64)


@runtime_checkable
class MeasurementModel(Protocol):
    """What the estimators need from a sensor model (module docstring)."""

    @property
    def dim(self) -> int: ...

    @property
    def angular(self) -> tuple[bool, ...]: ...

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Predicted measurement: ``x (DIM,) -> (dim,)``; particles ``(N, DIM) -> (N, dim)``."""
        ...

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Analytic ``∂h/∂x`` at ``x (DIM,)``, shape ``(dim, DIM)``."""
        ...

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> NDArray[np.float64]:
        """Angle-aware ``z ⊖ ẑ`` (broadcasts over particles)."""
        ...

    def log_likelihood(
        self, z: ArrayLike, R: ArrayLike, particles: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``log p(z | x_i)`` for particles ``(N, DIM)``, shape ``(N,)``."""
        ...


class ModelBase:
    """Shared ``dim``, ``angular``, residual and log-likelihood of concrete models: a subclass
    sets ``_angular`` (which components wrap) and implements ``h`` and ``jacobian``.

    ``wrap_idx``: the indices of the angular components when the residual is this class's
    ``z − ẑ`` wrapped there (the EKF's compiled update then forms it), ``None`` for a subclass
    that defines its own residual."""

    _angular: tuple[bool, ...] = ()
    wrap_idx: ClassVar[NDArray[np.int64] | None] = np.zeros(0, dtype=np.int64)

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        if cls.residual is ModelBase.residual:
            cls.wrap_idx = np.array([i for i, a in enumerate(cls._angular) if a], dtype=np.int64)
            cls.wrap_idx.setflags(write=False)
        else:
            cls.wrap_idx = None

    @property
    def dim(self) -> int:
        return len(self._angular)

    @property
    def angular(self) -> tuple[bool, ...]:
        return self._angular

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover - abstract
        raise NotImplementedError

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> NDArray[np.float64]:
        return wrap_residual(z, z_hat, self._angular)

    def log_likelihood(
        self, z: ArrayLike, R: ArrayLike, particles: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        X = np.atleast_2d(np.asarray(particles, dtype=np.float64))
        return gaussian_log_likelihood(self.residual(z, self.h(X)), R)


@dataclass(frozen=True)
class CornerBody(ModelBase):
    """A convex map corner at ``map_xy_m`` seen in the body frame: ``R(ψ)ᵀ (m − t)`` (m)."""

    map_xy_m: tuple[float, float] | NDArray[np.float64]
    _angular = (False, False)

    def __post_init__(self) -> None:
        m = tuple(float(v) for v in np.asarray(self.map_xy_m, dtype=np.float64).reshape(-1))
        if len(m) != 2 or not all(math.isfinite(v) for v in m):
            raise ValueError(f"CornerBody needs a finite (x, y), got {self.map_xy_m!r}")
        object.__setattr__(self, "map_xy_m", m)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        mx, my = self.map_xy_m
        if x.ndim == 1:  # the EKF's: Python floats (one tolist) beat NumPy scalars here
            v = x.tolist()
            c1, s1 = math.cos(v[_YAW]), math.sin(v[_YAW])
            dx1, dy1 = mx - v[_X], my - v[_Y]
            return np.array([c1 * dx1 + s1 * dy1, -s1 * dx1 + c1 * dy1])
        c, s = np.cos(x[..., _YAW]), np.sin(x[..., _YAW])
        dx = mx - x[..., _X]
        dy = my - x[..., _Y]
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        mx, my = self.map_xy_m
        c, s = math.cos(float(x[_YAW])), math.sin(float(x[_YAW]))
        dx = float(mx) - float(x[_X])
        dy = float(my) - float(x[_Y])
        H = np.zeros((2, DIM))
        H[0, _X], H[0, _Y], H[0, _YAW] = -c, -s, -s * dx + c * dy
        H[1, _X], H[1, _Y], H[1, _YAW] = s, -c, -c * dx - s * dy
        return H


@dataclass(frozen=True)
class WallLine(ModelBase):
    """A map wall, outward line ``n(normal_rad)·p = distance_m`` (map frame), seen as body
    ``(d, α) = (e − n·t, wrap(φ − ψ))`` (module docstring). ``distance_m`` is signed."""

    normal_rad: float
    distance_m: float
    _angular = (False, True)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.normal_rad) and math.isfinite(self.distance_m)):
            raise ValueError(f"WallLine needs finite values, got normal_rad={self.normal_rad!r}, "
                             f"distance_m={self.distance_m!r}")
        # Canonical angle in (−π, π], so equal lines compare equal.
        object.__setattr__(self, "normal_rad", float(_wrap(np.asarray(float(self.normal_rad)))))
        object.__setattr__(self, "distance_m", float(self.distance_m))
        n = (math.cos(self.normal_rad), math.sin(self.normal_rad))
        H = np.zeros((2, DIM))
        H[0, _X], H[0, _Y] = -n[0], -n[1]
        H[1, _YAW] = -1.0
        H.setflags(write=False)
        object.__setattr__(self, "_n", n)  # made once: h and jacobian reuse them
        object.__setattr__(self, "_H", H)

    @staticmethod
    def from_segment(p0: ArrayLike, p1: ArrayLike) -> WallLine:
        """The wall through ``p0 → p1`` seen from its left (the interior of a counter-clockwise
        polygon): outward normal ``(e_y, −e_x)/|e|`` for ``e = p1 − p0``."""
        a = np.asarray(p0, dtype=np.float64).reshape(2)
        b = np.asarray(p1, dtype=np.float64).reshape(2)
        e = b - a
        ln = math.hypot(float(e[0]), float(e[1]))
        if not ln > 1e-12:
            raise ValueError(f"degenerate wall segment {a.tolist()} → {b.tolist()}")
        n = np.array([e[1], -e[0]]) / ln
        return WallLine(math.atan2(float(n[1]), float(n[0])), float(n @ a))

    def flipped(self) -> WallLine:
        """The same line seen from the other side (an obstacle's second face)."""
        return WallLine(self.normal_rad + math.pi, -self.distance_m)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        nx, ny = self.__dict__["_n"]
        if x.ndim == 1:  # the EKF's: Python floats (one tolist) beat NumPy scalars here
            v = x.tolist()
            a1 = self.normal_rad - v[_YAW]
            return np.array([self.distance_m - nx * v[_X] - ny * v[_Y],
                             _TWO_PI_HALF - (_TWO_PI_HALF - a1) % _TWO_PI])
        d = self.distance_m - nx * x[..., _X] - ny * x[..., _Y]
        a = _wrap(self.normal_rad - x[..., _YAW])
        return np.stack([d, a], axis=-1)

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Constant (the model is linear in the pose): a copy of the one made once."""
        H: NDArray[np.float64] = self.__dict__["_H"].copy()
        return H


def _constant_jacobian(*cols: int) -> NDArray[np.float64]:
    """``(1, DIM)`` read-only: ones at ``cols``."""
    H = np.zeros((1, DIM))
    H[0, list(cols)] = 1.0
    H.setflags(write=False)
    return H


_H_COMPASS = _constant_jacobian(_YAW, _HDG)
_H_DEPTH = _constant_jacobian(_Z)


@dataclass(frozen=True)
class CompassHeading(ModelBase):
    """The compass yaw ``wrap(ψ + map_heading_rad + b_ψ)`` (rad); ``map_heading_rad`` is the
    compass heading of map +x."""

    map_heading_rad: float = 0.0
    _angular = (True,)

    def __post_init__(self) -> None:
        if not math.isfinite(self.map_heading_rad):
            raise ValueError(f"map_heading_rad must be finite, got {self.map_heading_rad!r}")
        object.__setattr__(self, "map_heading_rad", float(self.map_heading_rad))

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        return _wrap(x[..., _YAW] + self.map_heading_rad + x[..., _HDG])[..., None]

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Constant: a copy of the one made once."""
        return _H_COMPASS.copy()


@dataclass(frozen=True)
class DepthGauge(ModelBase):
    """Depth from the pressure sensor: ``h(x) = Z`` (m, positive down)."""

    _angular = (False,)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        return np.array(x[..., _Z], dtype=np.float64)[..., None]

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Constant: a copy of the one made once."""
        return _H_DEPTH.copy()


@dataclass(frozen=True, eq=False)
class Measurement:
    """One observation for an estimator.

    Attributes
    ----------
    t_ns
        Time the observation refers to (ns).
    z
        ``(dim,)`` observed value, in the model's units.
    R
        ``(dim, dim)`` noise covariance.
    model
        The measurement model that predicts ``z``.
    landmark_id
        What was observed (``"wall:2"``, ``"corner:1"``, ``"compass"``, ``"depth"``...).
    gate_chi2
        NIS threshold: the update is rejected when ``yᵀ S⁻¹ y`` exceeds it
        (:func:`navfilter.core.gating.chi2_gate`); ``inf`` disables the gate.
    """

    t_ns: int
    z: NDArray[np.float64]
    R: NDArray[np.float64]
    model: MeasurementModel
    landmark_id: str
    gate_chi2: float

    def __post_init__(self) -> None:
        z = np.array(self.z, dtype=np.float64).reshape(-1)
        R = np.atleast_2d(np.array(self.R, dtype=np.float64))
        z.setflags(write=False)
        R.setflags(write=False)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "gate_chi2", float(self.gate_chi2))


@dataclass(frozen=True, eq=False)
class UpdateReport:
    """What one update did: accepted or rejected and why, with its innovation diagnostics.

    ``innovation`` is ``y = z ⊖ h(x⁻)``, ``S = H P⁻ Hᵀ + R``, ``nis = yᵀ S⁻¹ y`` (NaN when they
    could not be computed, e.g. for a non-finite measurement).
    """

    t_ns: int
    landmark_id: str
    accepted: bool
    reason: str
    innovation: NDArray[np.float64]
    S: NDArray[np.float64]
    nis: float
