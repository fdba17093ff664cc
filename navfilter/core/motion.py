"""IMU-driven planar motion model: gravity-compensated specific force and yaw rate as control.

Input
-----
``u = (a_b, r, v_z)``: ``a_b`` the horizontal specific force, gravity-compensated, in the
*levelled* body frame (x forward, y right, both horizontal; :func:`motion_input_from` builds it from
the raw FRD accelerometer and the autopilot's roll/pitch), ``r`` the heading rate ψ̇ (rad/s) and
``v_z`` the vertical speed (m/s, positive down; 0 when unknown).

Model
-----
With ``a_m = R(ψ_m)(a_b − b_a)`` the map-frame acceleration at the mid-step heading
``ψ_m = ψ + ½ r Δt`` and the velocity damping ``c`` (1/s), the state moves by the exact solution
of ``ṗ = v, v̇ = a_m − c v`` for ``a_m`` held over the step::

    p' = p + φ₁ v + φ₂ a_m            φ₁ = (1 − e^{−cΔt}) / c      (→ Δt      as c → 0)
    v' = e^{−cΔt} v + φ₁ a_m           φ₂ = (Δt − φ₁) / c           (→ ½ Δt²   as c → 0)
    ψ' = ψ + r Δt
    b_ψ' = b_ψ,  b_a' = b_a  (random walks),   z' = z + v_z Δt  (random walk)

To first order in ``cΔt`` this is ``p' = p + vΔt + ½ a_m Δt²``, ``v' = v + a_m Δt − c v Δt``;
the exact form stays stable for any step (a multi-second IMU gap with ``cΔt > 1`` must not flip
the velocity). Why damping at all: the accelerometer already measures drag, so ``c`` is not
physics but a leak that bounds the velocity drift of an imperfectly known bias between sonar
fixes; its model error ``c·v`` is covered by ``velocity_walk_mps_sqrt_s`` in ``Q``. Keep ``c``
small (default 0.1 /s).

Jacobian (``J = [[0, −1], [1, 0]]``, so ``dR/dψ = J R``)::

    ∂p'/∂p = I   ∂p'/∂v = φ₁ I    ∂p'/∂ψ = φ₂ J a_m    ∂p'/∂b_a = −φ₂ R(ψ_m)
    ∂v'/∂v = e^{−cΔt} I           ∂v'/∂ψ = φ₁ J a_m    ∂v'/∂b_a = −φ₁ R(ψ_m)
    every other block is the identity (or zero off the diagonal)

Process noise (continuous white noise integrated over Δt, damping neglected in Q, conservative)::

    q_a = σ_a² T_s + σ_vw²              (m²/s³ per horizontal axis; σ_a per sample, period T_s)
    Q_pp = q_a Δt³/3   Q_pv = q_a Δt²/2   Q_vv = q_a Δt        (per axis, isotropic in the map)
    Q_ψψ = σ_g² T_s Δt,  Q_bψ = σ_hw² Δt,  Q_ba = σ_bw² Δt I,  Q_zz = σ_zw² Δt

so ``Q`` grows with the step: a long gap is allowed and simply widens the belief.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navfilter.core.kernels import motion_step, propagate_cloud
from navfilter.core.state import DIM, State

__all__ = [
    "STANDARD_GRAVITY_MPS2",
    "ImuDrivenPlanar",
    "ImuMotionNoise",
    "MotionInput",
    "euler_yaw_rate",
    "levelled_accel",
    "motion_input_from",
]

STANDARD_GRAVITY_MPS2 = 9.80665

_X, _Y, _YAW, _VX, _VY = State.X, State.Y, State.YAW, State.VX, State.VY
_HDG, _BAX, _BAY, _Z = State.HDG_OFF, State.BAX, State.BAY, State.Z


@dataclass(frozen=True, eq=False)
class MotionInput:
    """Control of one prediction step.

    Attributes
    ----------
    accel_body_mps2
        ``(2,)`` horizontal specific force, gravity-compensated, levelled body frame (FRD x/y).
    yaw_rate_rad_s
        Heading rate ψ̇ (rad/s, clockwise seen from above positive).
    vz_mps
        Vertical speed (m/s, down positive); 0 when unknown (depth then is a random walk).
    unmeasured_s
        Seconds of the step during which no input was measured (an IMU gap: the input is then
        zero and ``Q`` grows by the vehicle's unmeasured acceleration and turn rate).
    """

    accel_body_mps2: NDArray[np.float64]
    yaw_rate_rad_s: float
    vz_mps: float = 0.0
    unmeasured_s: float = 0.0

    def __post_init__(self) -> None:
        a = np.array(self.accel_body_mps2, dtype=np.float64).reshape(-1)
        a.setflags(write=False)
        object.__setattr__(self, "accel_body_mps2", a)
        object.__setattr__(self, "yaw_rate_rad_s", float(self.yaw_rate_rad_s))
        object.__setattr__(self, "vz_mps", float(self.vz_mps))
        object.__setattr__(self, "unmeasured_s", max(0.0, float(self.unmeasured_s)))

    @property
    def finite(self) -> bool:
        """Whether the input is usable: shape (2,) and every value finite."""
        a = self.accel_body_mps2
        return (a.shape == (2,) and math.isfinite(float(a[0])) and math.isfinite(float(a[1]))
                and math.isfinite(self.yaw_rate_rad_s) and math.isfinite(self.vz_mps))

    @staticmethod
    def zero() -> MotionInput:
        """No acceleration, no turn (a constant-velocity, damped prediction)."""
        return MotionInput(np.zeros(2), 0.0, 0.0)


@dataclass(frozen=True)
class ImuMotionNoise:
    """Sensor noise and model parameters of :class:`ImuDrivenPlanar` (see module docstring).

    Attributes
    ----------
    accel_sigma_mps2
        White noise of each horizontal specific-force axis, per sample (m/s²).
    gyro_sigma_rad_s
        White noise of the heading rate, per sample (rad/s).
    accel_bias_walk
        Random walk of each accelerometer bias (m/s² per √s).
    heading_offset_walk
        Random walk of the compass offset b_ψ (rad per √s).
    depth_walk
        Random walk of the depth (m per √s): covers an unknown or noisy ``vz_mps``.
    damping_per_s
        Velocity damping ``c`` (1/s), a leak against velocity drift, not physics.
    sample_period_s
        Sample period ``T_s`` of the IMU input (s): turns per-sample sigmas into densities.
    velocity_walk_mps_sqrt_s
        Extra velocity random walk (m/s per √s) for unmodelled accelerations: the damping's own
        model error ``c·v``, attitude errors leaking gravity, the input held over a step.
    unmeasured_accel_sigma_mps2, unmeasured_yaw_rate_sigma_rad_s
        What the vehicle may do while the IMU is silent (``MotionInput.unmeasured_s``): σ of its
        acceleration (m/s², a BlueROV2 reaches about 0.3) and of its turn rate (rad/s), each as a
        white noise of density σ²·(1 s) over the unmeasured time. Without them a filter cut off
        from its IMU keeps the confidence the IMU gave it while the vehicle moves on.
    """

    accel_sigma_mps2: float = 0.03
    gyro_sigma_rad_s: float = math.radians(0.1)
    accel_bias_walk: float = 1e-3
    heading_offset_walk: float = math.radians(0.02)
    depth_walk: float = 0.05
    damping_per_s: float = 0.1
    sample_period_s: float = 0.02
    velocity_walk_mps_sqrt_s: float = 0.01
    unmeasured_accel_sigma_mps2: float = 0.2
    unmeasured_yaw_rate_sigma_rad_s: float = math.radians(10.0)

    def __post_init__(self) -> None:
        for name in (
            "accel_sigma_mps2", "gyro_sigma_rad_s", "accel_bias_walk", "heading_offset_walk",
            "depth_walk", "damping_per_s", "velocity_walk_mps_sqrt_s",
            "unmeasured_accel_sigma_mps2", "unmeasured_yaw_rate_sigma_rad_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ImuMotionNoise.{name} must be finite and ≥ 0, got {v!r}")
        if not (math.isfinite(self.sample_period_s) and self.sample_period_s > 0):
            raise ValueError(f"ImuMotionNoise.sample_period_s must be > 0, "
                             f"got {self.sample_period_s!r}")


def _phis(c: float, dt: float) -> tuple[float, float, float]:
    """``(e^{−cΔt}, φ₁, φ₂)`` without cancellation for small ``cΔt``."""
    cd = c * dt
    decay = math.exp(-cd)
    if cd < 1e-4:  # series: φ₂ = (Δt − φ₁)/c loses digits here
        phi1 = dt * (1.0 - cd / 2.0 + cd * cd / 6.0)
        phi2 = dt * dt * (0.5 - cd / 6.0 + cd * cd / 24.0)
    else:
        phi1 = -math.expm1(-cd) / c
        phi2 = (dt - phi1) / c
    return decay, phi1, phi2


class ImuDrivenPlanar:
    """The motion model of the module docstring: ``f``, analytic ``F`` and ``Q``.

    Parameters
    ----------
    noise
        Sensor noise and model parameters.
    """

    Q_DEPENDS_ON_STATE: ClassVar[bool] = False
    """``Q`` depends on ``Δt`` only (not on ``x`` or ``u``): estimators may reuse it."""

    Q_MONOTONE_IN_DT: ClassVar[bool] = True
    """``Q(Δt₂) − Q(Δt₁)`` is positive semi-definite for ``Δt₂ ≥ Δt₁`` (white noise integrated
    over the step), so a bound on ``λ_min(Q)`` at one step holds for every longer one."""

    def __init__(self, noise: ImuMotionNoise | None = None) -> None:
        self.noise = noise if noise is not None else ImuMotionNoise()
        self._phis_key, self._phis_val = (math.nan, math.nan), (math.nan, math.nan, math.nan)

    def _step_phis(self, dt_s: float) -> tuple[float, float, float]:
        """:func:`_phis` of the damping, kept while ``Δt`` repeats (the IMU rate is steady)."""
        key = (dt_s, self.noise.damping_per_s)
        if key != self._phis_key:
            self._phis_key, self._phis_val = key, _phis(key[1], dt_s)
        return self._phis_val

    def f(self, x: NDArray[np.float64], u: MotionInput, dt_s: float) -> NDArray[np.float64]:
        """Propagate ``x`` (``(DIM,)`` or particles ``(N, DIM)``) by ``dt_s`` under ``u``.

        Returns a new array of the same shape, angles wrapped to (−π, π].
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            return self.f_and_F(x, u, dt_s)[0]
        return self.f_cloud(x.reshape(-1, DIM), u, dt_s)[0].reshape(x.shape)

    def f_cloud(self, x: NDArray[np.float64], u: MotionInput, dt_s: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``f`` of particles ``(N, DIM)`` in one compiled pass, with the cloud's maxima
        (:func:`navfilter.core.kernels.propagate_cloud`)."""
        decay, phi1, phi2 = self._step_phis(dt_s)
        ax, ay = u.accel_body_mps2.tolist()
        return propagate_cloud(np.ascontiguousarray(x, dtype=np.float64), ax, ay, u.yaw_rate_rad_s,
                               u.vz_mps, float(dt_s), decay, phi1, phi2)

    def f_and_F(self, x: NDArray[np.float64], u: MotionInput, dt_s: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(f(x), ∂f/∂x)`` of one state ``(DIM,)`` in one compiled pass (the EKF's predict;
        :func:`navfilter.core.kernels.motion_step`)."""
        decay, phi1, phi2 = self._step_phis(dt_s)
        ax, ay = u.accel_body_mps2.tolist()
        return motion_step(np.ascontiguousarray(x, dtype=np.float64), ax, ay, u.yaw_rate_rad_s,
                           u.vz_mps, float(dt_s), decay, phi1, phi2)

    def F(self, x: NDArray[np.float64], u: MotionInput, dt_s: float) -> NDArray[np.float64]:
        """Analytic Jacobian ``∂f/∂x`` at ``x`` (``(DIM,)``), shape ``(DIM, DIM)``."""
        return self.f_and_F(x, u, dt_s)[1]

    def Q(self, x: NDArray[np.float64], u: MotionInput, dt_s: float) -> NDArray[np.float64]:
        """Process noise covariance over a step of ``dt_s`` (module docstring), ``(DIM, DIM)``.

        ``x`` and ``u`` are accepted for the interface (the noise does not depend on them).
        """
        n = self.noise
        dt = max(float(dt_s), 0.0)
        qa = n.accel_sigma_mps2**2 * n.sample_period_s + n.velocity_walk_mps_sqrt_s**2
        qr = n.gyro_sigma_rad_s**2 * n.sample_period_s
        gap = min(u.unmeasured_s, dt)
        if gap > 0.0:  # spread over the step: density × (unmeasured fraction of the step)
            qa += n.unmeasured_accel_sigma_mps2**2 * gap / dt
            qr += n.unmeasured_yaw_rate_sigma_rad_s**2 * gap / dt
        Q = np.zeros((DIM, DIM))
        for p, v in ((_X, _VX), (_Y, _VY)):
            Q[p, p] = qa * dt**3 / 3.0
            Q[p, v] = Q[v, p] = qa * dt**2 / 2.0
            Q[v, v] = qa * dt
        Q[_YAW, _YAW] = qr * dt
        Q[_HDG, _HDG] = n.heading_offset_walk**2 * dt
        Q[_BAX, _BAX] = Q[_BAY, _BAY] = n.accel_bias_walk**2 * dt
        Q[_Z, _Z] = n.depth_walk**2 * dt
        return Q


def euler_yaw_rate(
    roll_rad: float, pitch_rad: float, pitch_rate_body_rad_s: float, yaw_rate_body_rad_s: float
) -> float:
    """Heading rate ψ̇ from body rates (q, r) for ZYX Euler angles: ``(q sin φ + r cos φ)/cos θ``.

    MAVLink ATTITUDE's ``yawspeed`` is the body z rate ``r``; at small roll and pitch it is ψ̇.
    """
    return (pitch_rate_body_rad_s * math.sin(roll_rad)
            + yaw_rate_body_rad_s * math.cos(roll_rad)) / math.cos(pitch_rad)


def motion_input_from(
    accel_frd_mps2: ArrayLike,
    roll_rad: float,
    pitch_rad: float,
    yaw_rate_rad_s: float,
    *,
    vz_mps: float = 0.0,
) -> MotionInput:
    """Build a :class:`MotionInput` from a raw accelerometer sample and the attitude.

    The specific force ``f_b`` (FRD, includes −g: at rest ``≈ (0, 0, −g)``) is levelled with
    roll φ and pitch θ (ZYX Euler, ``R_nb = R_z(ψ) R_y(θ) R_x(φ)``) and gravity is added::

        a_l = R_y(θ) R_x(φ) f_b + (0, 0, g)

        a_l,x =  cos θ f_x + sin θ sin φ f_y + sin θ cos φ f_z
        a_l,y =              cos φ f_y       − sin φ f_z

    The horizontal part ``(a_l,x, a_l,y)`` is the control: the levelled body frame differs from
    the map frame only by the yaw, which the model applies. Gravity has no horizontal component
    here, so the compensation is exact in the horizontal up to the attitude error: a roll or
    pitch error ε leaks ``g·ε`` into it (absorbed by the accelerometer bias states).

    Parameters
    ----------
    accel_frd_mps2
        ``(3,)`` specific force in the body FRD frame (m/s²).
    roll_rad, pitch_rad
        Autopilot roll and pitch (rad).
    yaw_rate_rad_s
        Heading rate ψ̇ (rad/s); see :func:`euler_yaw_rate` for body rates.
    vz_mps
        Vertical speed (m/s, down positive).

    Returns
    -------
    MotionInput
        Non-finite inputs give a non-finite MotionInput (``finite`` false), which the estimators
        refuse and count; they never raise here.
    """
    f = np.asarray(accel_frd_mps2, dtype=np.float64).reshape(-1)
    if f.shape != (3,):
        return MotionInput(np.full(2, np.nan), float("nan"), float("nan"))
    fx, fy, fz = f.tolist()
    ax, ay = levelled_accel(fx, fy, fz, roll_rad, pitch_rad)
    return MotionInput(np.array([ax, ay]), float(yaw_rate_rad_s), float(vz_mps))


def levelled_accel(fx: float, fy: float, fz: float, roll_rad: float, pitch_rad: float
                   ) -> tuple[float, float]:
    """``(a_l,x, a_l,y)`` of :func:`motion_input_from` for a specific force given as floats."""
    cphi, sphi = math.cos(roll_rad), math.sin(roll_rad)
    cth, sth = math.cos(pitch_rad), math.sin(pitch_rad)
    # a_l,z = −sin θ f_x + cos θ sin φ f_y + cos θ cos φ f_z + g (not used: depth comes from
    # the pressure sensor, far better than doubly integrated accelerations), so g itself is
    # never needed here.
    return cth * fx + sth * sphi * fy + sth * cphi * fz, cphi * fy - sphi * fz
