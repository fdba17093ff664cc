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

:func:`scenario_steps` builds those steps for a simulated run (:class:`TruthSensors`):

* predictions on a regular grid (the IMU rate) with the *true* input: the body-frame acceleration
  ``a_b = R(ψ)ᵀ a_map`` and the yaw rate, so ``F`` is evaluated on the true trajectory;
* the compass every ``compass_period_s`` and the depth every ``depth_period_s`` with their noise;
* per sonar sector (the pipeline's cut: the same pings), at its middle ping's time, every map wall
  that at least ``min_points`` of the sector's beams hit first (a ray cast from each ping's true
  pose: occlusion and range are those of the real geometry) at an incidence below
  ``max_incidence_rad``. Its noise is the total-least-squares covariance of ``(d, α)`` of those
  true points (``sonar.lines``' formula) with the range noise ``range_sigma_m``, plus the same
  floors the pipeline puts on extracted walls. The de-skew is exact here (the true motion): the
  bound is that of an estimator that knows how the echoes were taken, the ideal the pipeline's
  de-skew approximates.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from imu.sim import Kinematics
from navfilter.core.association import map_landmarks
from navfilter.core.measurement import CompassHeading, DepthGauge
from navfilter.core.motion import MotionInput
from navfilter.core.state import DIM, State
from sonar.geometry import SonarMount, rotation
from sonar.poolmap import PoolMap

__all__ = [
    "BoundTrace",
    "MeasureAtTruth",
    "PredictAtTruth",
    "TruthSensors",
    "scenario_steps",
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


@dataclass(frozen=True)
class TruthSensors:
    """The sensors of a scenario as the bound sees them (see the module docstring)."""

    pool: PoolMap
    mount: SonarMount
    range_m: float
    map_heading_rad: float = 0.0
    compass_offset_rad: float = 0.0
    imu_period_s: float = 0.02
    compass_period_s: float = 0.2
    compass_sigma_rad: float = math.radians(0.5)
    depth_period_s: float = 0.2
    depth_sigma_m: float = 0.02
    range_sigma_m: float = 0.015
    min_points: int = 10
    max_incidence_rad: float = math.radians(60.0)
    wall_sigma_m: float = 0.015
    wall_sigma_rad: float = math.radians(0.8)


def _true_state(k: Kinematics, compass_offset_rad: float) -> NDArray[np.float64]:
    x = np.zeros(DIM)
    x[State.X], x[State.Y], x[State.YAW] = k.x_m, k.y_m, k.yaw_rad
    x[State.VX], x[State.VY] = k.vx_mps, k.vy_mps
    x[State.HDG_OFF] = compass_offset_rad
    x[State.Z] = k.z_m
    return x


def _true_input(k: Kinematics) -> MotionInput:
    c, s = math.cos(k.yaw_rad), math.sin(k.yaw_rad)
    a = np.array([c * k.ax_mps2 + s * k.ay_mps2, -s * k.ax_mps2 + c * k.ay_mps2])
    return MotionInput(a, k.yaw_rate_rad_s)


def _tls_cov(p: NDArray[np.float64], sigma_m: float) -> tuple[float, float, NDArray[np.float64]]:
    """``(d, α, cov)`` of the total-least-squares line through ``p`` with range noise σ."""
    c = p.mean(axis=0)
    q = p - c
    w, v = np.linalg.eigh(q.T @ q)
    n = v[:, 0]
    d = float(n @ c)
    if d < 0:
        n, d = -n, -d
    a = math.atan2(float(n[1]), float(n[0]))
    spread = float(w[1])
    var_off = sigma_m**2 / len(p)
    var_a = sigma_m**2 / max(spread, 1e-12)
    tc = -math.sin(a) * c[0] + math.cos(a) * c[1]
    cov = np.array([[var_off + tc * tc * var_a, tc * var_a], [tc * var_a, var_a]])
    return d, a, cov


def scenario_steps(
    truth: Callable[[int], Kinematics],
    sensors: TruthSensors,
    t0_ns: int,
    t1_ns: int,
    sectors: Sequence[tuple[NDArray[np.int64], NDArray[np.int64]]],
) -> list[PredictAtTruth | MeasureAtTruth]:
    """The bound's steps for a run (module docstring).

    Parameters
    ----------
    truth
        ``t_ns → Kinematics`` of the run.
    sensors
        The scenario's sensors.
    t0_ns, t1_ns
        The interval to cover.
    sectors
        Per sonar sector the ping times and head angles, as the pipeline cuts them.
    """
    meas: list[tuple[int, int, Any, NDArray[np.float64]]] = []  # (t, order, model, R)
    compass = CompassHeading(sensors.map_heading_rad)
    step = round(sensors.compass_period_s * 1e9)
    meas += [(t, 0, compass, np.array([[sensors.compass_sigma_rad**2]]))
             for t in range(t0_ns + step, t1_ns, step)]
    step = round(sensors.depth_period_s * 1e9)
    meas += [(t, 1, DepthGauge(), np.array([[sensors.depth_sigma_m**2]]))
             for t in range(t0_ns + step, t1_ns, step)]
    lm = map_landmarks(sensors.pool)
    n_walls = len(sensors.pool.walls)
    floor = np.diag([sensors.wall_sigma_m**2, sensors.wall_sigma_rad**2])
    cos_max = math.cos(sensors.max_incidence_rad)
    for t_pings, angles in sectors:
        if len(t_pings) == 0:
            continue
        t_ref = int(t_pings[len(t_pings) // 2])
        if not t0_ns <= t_ref < t1_ns:
            continue
        kr = truth(t_ref)
        ref_t = np.array([kr.x_m, kr.y_m])
        rot_ref_t = rotation(kr.yaw_rad).T
        bearings = sensors.mount.bearing_rad(np.asarray(angles))
        pts: dict[int, list[NDArray[np.float64]]] = {}
        for t, b in zip(t_pings, bearings, strict=True):
            k = truth(int(t))
            pos = np.array([k.x_m, k.y_m])
            head = pos + rotation(k.yaw_rad) @ sensors.mount.xy_m
            r, seg, cos_inc = sensors.pool.raycast(head, k.yaw_rad + float(b), sensors.range_m)
            j = int(seg[0])
            if j < 0 or j >= n_walls or not (np.isfinite(r[0]) and cos_inc[0] >= cos_max):
                continue
            hit = head + r[0] * np.array([math.cos(k.yaw_rad + b), math.sin(k.yaw_rad + b)])
            pts.setdefault(j, []).append(rot_ref_t @ (hit - ref_t))
        for j, plist in pts.items():
            if len(plist) < sensors.min_points:
                continue
            _, _, cov = _tls_cov(np.array(plist), sensors.range_sigma_m)
            meas.append((t_ref, 2, lm.walls[lm.wall_ids.index(f"wall:{j}")], cov + floor))
    meas.sort(key=lambda m: (m[0], m[1]))
    grid = range(t0_ns, t1_ns + 1, round(sensors.imu_period_s * 1e9))
    times = sorted(set(grid) | {m[0] for m in meas})
    steps: list[PredictAtTruth | MeasureAtTruth] = []
    mi = 0
    off = sensors.compass_offset_rad
    for ta, tb in zip(times[:-1], times[1:], strict=True):
        k = truth(ta)
        steps.append(PredictAtTruth(tb, _true_state(k, off), _true_input(k), (tb - ta) * 1e-9))
        while mi < len(meas) and meas[mi][0] <= tb:
            if meas[mi][0] == tb:
                steps.append(MeasureAtTruth(tb, _true_state(truth(tb), off), meas[mi][2],
                                            meas[mi][3]))
            mi += 1
    return steps
