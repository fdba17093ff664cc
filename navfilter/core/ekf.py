"""Extended Kalman filter: filterpy's ``ExtendedKalmanFilter`` behind a small defensive wrapper.

Predict (to time ``t``, ``Δt = t − t⁻``)::

    F = ∂f/∂x (x⁻, u, Δt),  Q = Q(x⁻, u, Δt)          (set on the filter before every predict)
    x = f(x⁻, u, Δt)                                    (``predict_x`` overridden: nonlinear f)
    P = F P⁻ Fᵀ + Q

Update (measurement ``z``, model ``h``, noise ``R``)::

    H = ∂h/∂x (x⁻),  y = z ⊖ h(x⁻),  S = H P⁻ Hᵀ + R,  NIS = yᵀ S⁻¹ y
    reject when z or R is not finite, R or S not SPD, or NIS > gate
    K = P⁻ Hᵀ S⁻¹,  x = x⁻ + K y,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ   (Joseph form)

filterpy's ``ExtendedKalmanFilter`` holds the state and predicts. Its ``update`` (the Joseph form
too) is written out instead, with the gate and the guards, as one compiled call
(:func:`navfilter.core.kernels.ekf_update`): filterpy's recomputes ``PHᵀ`` and ``S`` after the
gate, inverts ``S`` with ``scipy.linalg.inv`` and deep-copies ``z``, and on these sizes every
NumPy call costs more than its arithmetic (``bench/navigation.py``'s predict + wall update:
13 600 → 18 400 steps/s written out in NumPy; then, side by side on a slower phase of the host,
10 600–14 300 → 29 400–36 800 compiled). P is then symmetrised and the angles re-wrapped.
The kernel also forms the residual ``z ⊖ h(x)`` of a model with the standard one
(``ModelBase.wrap_idx``), and the arrays it is given are writable: a read-only argument costs
numba ~0.5 µs to type, more than most of the arithmetic.

Guards: a step that would leave a non-finite state or a covariance that is not symmetric positive
definite is undone and counted (``counters["numerical"]``); the estimator never hands out such a
belief. A predict to a time not after the current one is refused and counted
(``"time_backwards"``, or ``"zero_dt"`` for a repeated time stamp, which is harmless); a
non-finite or absurd input is refused and counted (``"bad_input"``). A long gap is allowed: ``Q`` grows with
``Δt``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray

from navfilter.core.kernels import ekf_accept, ekf_update
from navfilter.core.measurement import Measurement, UpdateReport
from navfilter.core.motion import ImuDrivenPlanar, MotionInput
from navfilter.core.state import ANGULAR_STATES, DIM, Belief

__all__ = ["EkfEstimator"]

_ANG = np.array([int(i) for i in ANGULAR_STATES], dtype=np.int64)
_NO_WRAP = np.zeros(0, dtype=np.int64)
_REJECTED = {  # ekf_update's status: counter, reason (the reason filled in where it has values)
    1: ("rejected_nonfinite", ""), 2: ("rejected_nonfinite", ""),
    3: ("rejected_numerical", "innovation covariance S is not SPD"), 4: ("rejected_gate", ""),
    5: ("rejected_numerical", "update gave a non-finite state or a covariance that is not SPD"),
}


def _min_eig(Q: NDArray[np.float64]) -> float:
    """Smallest eigenvalue of a symmetric ``Q`` (NaN-safe: −inf when not finite)."""
    if not np.all(np.isfinite(Q)):
        return -math.inf
    return float(np.linalg.eigvalsh(0.5 * (Q + Q.T))[0])


_COUNTERS = (
    "predicts", "updates", "accepted", "rejected_gate", "rejected_nonfinite",
    "rejected_numerical", "time_backwards", "zero_dt", "bad_input", "numerical", "resets",
)


class _NonlinearEKF(ExtendedKalmanFilter):
    """filterpy's EKF whose ``predict_x`` installs the nonlinear ``f(x⁻)`` (computed with ``F``)."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]

    def __init__(self) -> None:
        super().__init__(dim_x=DIM, dim_z=1)
        self.x_next: NDArray[np.float64] | None = None

    def predict_x(self, u: Any = 0) -> None:
        # f(x⁻) was computed with F (EkfEstimator.predict): they share their trigonometry.
        assert self.x_next is not None
        self.x, self.x_next = self.x_next, None


class EkfEstimator:
    """EKF over :mod:`navfilter.core.state` with defensive predict/update (module docstring).

    Parameters
    ----------
    motion
        The motion model (``f``, ``F``, ``Q``).
    belief
        Initial belief.
    max_accel_mps2, max_rate_rad_s, max_vz_mps
        Inputs beyond these (absurd for a small ROV: 5 g, 570°/s, 10 m/s) are refused as bad
        input rather than integrated.

    Attributes
    ----------
    counters
        Counts of predicts, updates (accepted and each kind of rejection), refused predicts
        and resets (a copy via :attr:`counters`).
    """

    def __init__(
        self,
        motion: ImuDrivenPlanar,
        belief: Belief,
        *,
        max_accel_mps2: float = 50.0,
        max_rate_rad_s: float = 10.0,
        max_vz_mps: float = 10.0,
    ) -> None:
        for name, v in (("max_accel_mps2", max_accel_mps2), ("max_rate_rad_s", max_rate_rad_s),
                        ("max_vz_mps", max_vz_mps)):
            if not (math.isfinite(v) and v > 0):  # finite: the input check relies on it
                raise ValueError(f"EkfEstimator {name} must be finite and > 0, got {v!r}")
        self.motion = motion
        self.max_accel_mps2 = max_accel_mps2
        self.max_rate_rad_s = max_rate_rad_s
        self.max_vz_mps = max_vz_mps
        self._kf = _NonlinearEKF()
        self._counters = dict.fromkeys(_COUNTERS, 0)
        self._q_dt = math.nan
        self._q_gap = math.nan
        self._q = np.zeros((DIM, DIM))
        self._q_varies = bool(motion.Q_DEPENDS_ON_STATE)
        self._q_min_eig = 0.0
        self._eig_dt, self._eig_val = math.inf, 0.0
        self._set(belief)

    # State -------------------------------------------------------------------------------

    def _set(self, belief: Belief) -> None:
        self._kf.x = np.array(belief.x, dtype=np.float64)
        self._kf.P = np.array(belief.P, dtype=np.float64)
        self._t_ns = belief.t_ns
        self._belief: Belief | None = belief

    @property
    def belief(self) -> Belief:
        """The current belief (validated, immutable)."""
        if self._belief is None:
            # ekf_accept checked the arrays (finite, wrapped, P exactly symmetric and SPD);
            # nothing writes into them afterwards, so the belief may share them, read-only.
            x, P = self._kf.x.view(), self._kf.P.view()
            x.setflags(write=False)
            P.setflags(write=False)
            self._belief = Belief._trusted(self._t_ns, x, P, copy=False)
        return self._belief

    @property
    def t_ns(self) -> int:
        return self._t_ns

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    @property
    def resets(self) -> int:
        return self._counters["resets"]

    def reset(self, belief: Belief) -> None:
        """Replace the belief (re-initialisation), counted in :attr:`resets`."""
        self._set(belief)
        self._counters["resets"] += 1

    # Predict -----------------------------------------------------------------------------

    def predict(self, u: MotionInput, t_ns: int) -> Belief:
        """Propagate to ``t_ns`` under ``u``; refused (belief unchanged, counted) when ``t_ns``
        is not after the current time, ``u`` is not finite or the result is not usable."""
        if t_ns <= self._t_ns:
            self._counters["zero_dt" if t_ns == self._t_ns else "time_backwards"] += 1
            return self.belief
        if not self._usable(u):
            self._counters["bad_input"] += 1
            return self.belief
        dt = (t_ns - self._t_ns) * 1e-9
        kf = self._kf
        x0, P0 = kf.x, kf.P
        kf.x_next, kf.F = self.motion.f_and_F(x0, u, dt)
        # A Q that depends on Δt only is reused while Δt repeats (the IMU rate is steady).
        if dt != self._q_dt or u.unmeasured_s != self._q_gap or self._q_varies:
            self._refresh_q(x0, u, dt)
        kf.Q = self._q
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is caught by the guard
            kf.predict(u=u)
        # f wraps the angles (_NO_WRAP); a non-finite or non-SPD result is undone.
        ok, x, P = ekf_accept(kf.x, kf.P, _NO_WRAP, self._q_min_eig)
        if not ok:
            kf.x, kf.P = x0, P0
            self._counters["numerical"] += 1
            return self.belief
        self._install(x, P)
        self._t_ns = t_ns
        self._counters["predicts"] += 1
        return self.belief

    def _usable(self, u: MotionInput) -> bool:
        """``u`` finite and within the absurd-input bounds (a NaN fails every comparison)."""
        a = u.accel_body_mps2
        if a.shape != (2,):
            return False
        ax, ay = a.tolist()
        lim = self.max_accel_mps2
        return (abs(ax) <= lim and abs(ay) <= lim and abs(u.yaw_rate_rad_s) <= self.max_rate_rad_s
                and abs(u.vz_mps) <= self.max_vz_mps)

    def _refresh_q(self, x0: NDArray[np.float64], u: MotionInput, dt: float) -> None:
        """``Q`` for this step and its ``λ_min``, which decides whether the predict needs a
        Cholesky test (ekf_accept). For a Q monotone in Δt the value at the shortest step seen
        bounds every longer step: the IMU's jittered Δt then costs one eigen-decomposition per
        new shortest step."""
        self._q, self._q_dt, self._q_gap = self.motion.Q(x0, u, dt), dt, u.unmeasured_s
        if getattr(self.motion, "Q_MONOTONE_IN_DT", False) and not self._q_varies:
            if not dt >= self._eig_dt:
                self._eig_dt, self._eig_val = dt, _min_eig(self._q)
            self._q_min_eig = self._eig_val
        else:
            self._q_min_eig = _min_eig(self._q)

    # Update ------------------------------------------------------------------------------

    def update(self, m: Measurement) -> UpdateReport:
        """Apply ``m`` if it is finite and inside its gate; the report says what happened.

        The update is applied to the current belief: the caller predicts to ``m.t_ns`` first
        (the fusion layer's scheduler does, and rewinds for delayed measurements).
        """
        self._counters["updates"] += 1
        model = m.model
        k = model.dim
        z, R = m.z, m.R
        if z.shape != (k,) or R.shape != (k, k):
            return self._reject(m, "rejected_nonfinite",
                                f"shape: z {z.shape}, R {R.shape}, model needs ({k},)",
                                np.full(k, np.nan), np.full((k, k), np.nan), math.nan)
        kf = self._kf
        x0 = kf.x
        z_hat = model.h(x0)
        z_wrap = getattr(model, "wrap_idx", None)
        if z_wrap is None:  # a model with its own residual: y formed here, passed as z
            z = np.asarray(model.residual(z, z_hat), dtype=np.float64)
            z_hat, z_wrap = np.zeros(k), _NO_WRAP
        # The residual, the gate, filterpy's update and the guards in one compiled call
        # (module docstring). Measurement's z and R are read-only: writable copies are
        # cheaper to pass to the kernel (_install).
        status, nis, y, S, x, P = ekf_update(
            x0, kf.P, np.ascontiguousarray(model.jacobian(x0), dtype=np.float64), z.copy(),
            np.ascontiguousarray(z_hat, dtype=np.float64), z_wrap, R.copy(), m.gate_chi2, _ANG)
        if status:
            counter, reason = _REJECTED[status]
            if status == 1:
                reason = f"non-finite measurement z={m.z.tolist()} R={R.tolist()}"
                y = np.full(k, np.nan)
            elif status == 2:
                reason = f"R is not symmetric positive definite: {R.tolist()}"
            elif status == 4:
                reason = f"NIS {nis:.2f} > gate {m.gate_chi2:.2f}"
            return self._reject(m, counter, reason, y, S, nis)
        self._install(x, P)
        self._counters["accepted"] += 1
        return UpdateReport(m.t_ns, m.landmark_id, True, "", y, S, nis)

    # Guards ------------------------------------------------------------------------------

    def _install(self, x: NDArray[np.float64], P: NDArray[np.float64]) -> None:
        """Make the checked ``x``, ``P`` the filter's state. The belief gets read-only views of
        them: filterpy never writes into kf.x or kf.P (it replaces them), nor does this class.
        They stay writable themselves because a compiled kernel is called 0.5 µs faster with a
        writable array (numba types a read-only one on its slow path)."""
        self._kf.x, self._kf.P = x, P
        self._belief = None

    def _reject(self, m: Measurement, counter: str, reason: str, y: NDArray[np.float64],
                S: NDArray[np.float64], nis: float) -> UpdateReport:
        self._counters[counter] += 1
        return UpdateReport(m.t_ns, m.landmark_id, False, reason, np.asarray(y, dtype=np.float64),
                            np.asarray(S, dtype=np.float64), float(nis))
