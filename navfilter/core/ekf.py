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
too) is written out here instead, on the ``PHᵀ``, ``S`` and angle-aware residual the gate has
computed already: filterpy's recomputes them, inverts ``S`` with ``scipy.linalg.inv`` and
deep-copies ``z`` (``bench/navigation.py``'s predict + wall update: 13 600 → 18 400 steps/s).
P is then symmetrised and the angles re-wrapped.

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
from scipy.linalg import lapack

from navfilter.core.gating import nis as nis_of
from navfilter.core.measurement import Measurement, UpdateReport
from navfilter.core.motion import ImuDrivenPlanar, MotionInput
from navfilter.core.state import ANGULAR_STATES, DIM, Belief, is_symmetric_pd

__all__ = ["EkfEstimator"]

_ANG = [int(i) for i in ANGULAR_STATES]
_EYE_FLAT = np.eye(DIM).ravel()
_potrf = lapack.dpotrf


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


def _small_spd(A: NDArray[np.float64]) -> bool:
    """Finite, symmetric, positive definite; closed form for 1×1 and 2×2 (the hot path)."""
    k = A.shape[0]
    if k == 1:
        return bool(A[0, 0] > 0)  # NaN fails the comparison
    if k == 2:
        a, b, c, d = float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1])
        return (a > 0 and d > 0 and abs(b - c) <= 1e-9 * (a + d) and a * d - b * c > 0
                and math.isfinite(a + b + c + d))
    return is_symmetric_pd(A)


def _small_nis(y: NDArray[np.float64], S: NDArray[np.float64]) -> float:
    """``yᵀ S⁻¹ y`` for symmetric ``S``; NaN when ``S`` is not SPD."""
    if not _small_spd(S):
        return math.nan
    k = S.shape[0]
    if k == 1:
        return float(y[0] * y[0] / S[0, 0])
    if k == 2:
        a, b, d = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
        y0, y1 = float(y[0]), float(y[1])
        return (d * y0 * y0 - 2.0 * b * y0 * y1 + a * y1 * y1) / (a * d - b * b)
    return nis_of(y, S)


def _spd_inverse(S: NDArray[np.float64]) -> NDArray[np.float64]:
    """``S⁻¹`` of a symmetric positive definite ``S``; closed form for 1×1 and 2×2."""
    k = S.shape[0]
    if k == 1:
        return 1.0 / S
    if k == 2:
        a, b, d = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
        det = a * d - b * b
        return np.array([[d / det, -b / det], [-b / det, a / det]])
    inv: NDArray[np.float64] = np.linalg.inv(S).astype(np.float64, copy=False)
    return inv


def _wrap_angles(x: NDArray[np.float64]) -> None:
    for i in _ANG:  # to (−π, π], as sonar.geometry.wrap_angle; floats beat fancy indexing here
        x[i] = math.pi - (math.pi - float(x[i])) % (2.0 * math.pi)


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
        self.motion = motion
        self.max_accel_mps2 = max_accel_mps2
        self.max_rate_rad_s = max_rate_rad_s
        self.max_vz_mps = max_vz_mps
        self._kf = _NonlinearEKF()
        self._counters = dict.fromkeys(_COUNTERS, 0)
        self._q_dt = math.nan
        self._q_gap = math.nan
        self._q = np.zeros((DIM, DIM))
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
            # _accept_step checked the arrays (finite, wrapped, P exactly symmetric and SPD) and
            # froze them; nothing writes into them afterwards, so the belief may share them.
            self._belief = Belief._trusted(self._t_ns, self._kf.x, self._kf.P, copy=False)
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
        a = u.accel_body_mps2
        if not (u.finite and abs(a[0]) <= self.max_accel_mps2 and abs(a[1]) <= self.max_accel_mps2
                and abs(u.yaw_rate_rad_s) <= self.max_rate_rad_s
                and abs(u.vz_mps) <= self.max_vz_mps):
            self._counters["bad_input"] += 1
            return self.belief
        dt = (t_ns - self._t_ns) * 1e-9
        kf = self._kf
        x0, P0 = kf.x, kf.P
        kf.x_next, kf.F = self.motion.f_and_F(x0, u, dt)
        # A Q that depends on Δt only is reused while Δt repeats (the IMU rate is steady).
        if dt != self._q_dt or u.unmeasured_s != self._q_gap or self.motion.Q_DEPENDS_ON_STATE:
            self._q, self._q_dt, self._q_gap = self.motion.Q(x0, u, dt), dt, u.unmeasured_s
            # λ_min(Q) decides whether the predict needs a Cholesky test (_accept_step). For a Q
            # monotone in Δt the value at the shortest step seen bounds every longer step: the
            # IMU's jittered Δt then costs one eigen-decomposition per new shortest step.
            if (getattr(self.motion, "Q_MONOTONE_IN_DT", False)
                    and not self.motion.Q_DEPENDS_ON_STATE):
                if not dt >= self._eig_dt:
                    self._eig_dt, self._eig_val = dt, _min_eig(self._q)
                self._q_min_eig = self._eig_val
            else:
                self._q_min_eig = _min_eig(self._q)
        kf.Q = self._q
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is caught by the guard
            kf.predict(u=u)
            ok = self._accept_step(x0, P0, q_min_eig=self._q_min_eig, wrapped=True)
        if not ok:
            self._counters["numerical"] += 1
            return self.belief
        self._t_ns = t_ns
        self._counters["predicts"] += 1
        return self.belief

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
        bad = ""
        if z.shape != (k,) or R.shape != (k, k):
            bad = f"shape: z {z.shape}, R {R.shape}, model needs ({k},)"
        elif not math.isfinite(sum(z.tolist()) + sum(R.ravel().tolist())):  # NaN and inf alike
            bad = f"non-finite measurement z={z.tolist()} R={R.tolist()}"
        elif not _small_spd(R):
            bad = f"R is not symmetric positive definite: {R.tolist()}"
        if bad:
            return self._reject(m, "rejected_nonfinite", bad, np.full(k, np.nan),
                                np.full((k, k), np.nan), math.nan)
        kf = self._kf
        x0, P0 = kf.x, kf.P
        H = model.jacobian(x0)
        z_hat = model.h(x0)
        y = model.residual(z, z_hat)
        PHt = P0 @ H.T
        S = H @ PHt + R
        if k > 1:
            S = 0.5 * (S + S.T)
        nis = _small_nis(y, S)
        if not math.isfinite(nis):
            return self._reject(m, "rejected_numerical", "innovation covariance S is not SPD",
                                y, S, nis)
        if nis > m.gate_chi2:
            return self._reject(m, "rejected_gate",
                                f"NIS {nis:.2f} > gate {m.gate_chi2:.2f}", y, S, nis)
        # filterpy's update, written out on what the gate has already computed (PHᵀ, S, y):
        # filterpy's own recomputes them, inverts S with scipy.linalg.inv and deep-copies z,
        # twice the time of the whole update here (module docstring).
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is caught by the guard
            K = PHt @ _spd_inverse(S)
            kf.x = x0 + K @ y
            # Joseph, (I − KH) P (I − KH)ᵀ + K R Kᵀ, multiplied out on the thin factors:
            # A = (I − KH) P = P − K (PHᵀ)ᵀ, A (I − KH)ᵀ = A − (A Hᵀ) Kᵀ (P symmetric).
            A = P0 - K @ PHt.T
            kf.P = A - (A @ H.T) @ K.T + K @ R @ K.T
            ok = self._accept_step(x0, P0, check_pd=True)
        if not ok:
            return self._reject(m, "rejected_numerical",
                                "update gave a non-finite state or a covariance that is not SPD",
                                y, S, nis)
        self._counters["accepted"] += 1
        return UpdateReport(m.t_ns, m.landmark_id, True, "", y, S, nis)

    # Guards ------------------------------------------------------------------------------

    def _accept_step(self, x0: NDArray[np.float64], P0: NDArray[np.float64],
                     q_min_eig: float = 0.0, check_pd: bool = False, wrapped: bool = False) -> bool:
        """Symmetrise P and wrap the angles of the filter's new state (unless ``wrapped``: the
        motion model's ``f`` wraps them); undo it when unusable.

        ``q_min_eig``: smallest eigenvalue of the ``Q`` just added (predict). ``F P Fᵀ`` of a
        positive definite ``P`` is positive semi-definite up to rounding of order
        ``n·ε·tr(P)``; a ``Q`` whose smallest eigenvalue exceeds that by far makes the sum
        positive definite, and the Cholesky test is skipped (a predict at the IMU rate). Then a
        finite trace is enough for a finite ``P`` (``|P_ij| ≤ √(P_ii P_jj)``); otherwise
        LAPACK's Cholesky decides, and it fails on NaN and inf too.
        """
        kf = self._kf
        x = kf.x
        if x.shape != (DIM,) or x.dtype != np.float64 or not x.flags.writeable:
            x = np.array(x, dtype=np.float64).reshape(DIM)
        P = kf.P
        P = 0.5 * (P + P.T)
        if not wrapped:
            _wrap_angles(x)
        # Two dot products catch NaN and inf anywhere (an overflow is rejected too, which is
        # right: such a P is unusable); P is exactly symmetric here, so PD is the Cholesky
        # (LAPACK's dpotrf directly: numpy's wrapper costs 4x more on a 9x9).
        tr = float(P.ravel().dot(_EYE_FLAT))  # the trace, and NaN if any P_ij is NaN or inf
        ok = math.isfinite(float(x.dot(x)) + tr)
        if ok and (check_pd or not q_min_eig > 1e-9 * tr):
            ok = _potrf(P, lower=1, clean=0)[1] == 0
        if not ok:
            kf.x, kf.P = x0, P0
            return False
        # The belief shares these arrays (read-only): filterpy never writes into kf.x or kf.P,
        # it replaces them, so no copy is needed when the belief is read.
        x.setflags(write=False)
        P.setflags(write=False)
        kf.x, kf.P = x, P
        self._belief = None
        return True

    def _reject(self, m: Measurement, counter: str, reason: str, y: NDArray[np.float64],
                S: NDArray[np.float64], nis: float) -> UpdateReport:
        self._counters[counter] += 1
        return UpdateReport(m.t_ns, m.landmark_id, False, reason, np.asarray(y, dtype=np.float64),
                            np.asarray(S, dtype=np.float64), float(nis))
