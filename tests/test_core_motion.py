"""navfilter.core.state and navfilter.core.motion: belief validation, f, analytic F, Q, gravity
compensation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from numpy.typing import NDArray

from navfilter.core.motion import (
    STANDARD_GRAVITY_MPS2,
    ImuDrivenPlanar,
    ImuMotionNoise,
    MotionInput,
    euler_yaw_rate,
    motion_input_from,
)
from navfilter.core.state import (
    DIM,
    Belief,
    BeliefError,
    State,
    is_symmetric_pd,
    wrap_state,
)
from sonar.geometry import wrap_angle


def random_state(rng: np.random.Generator) -> NDArray[np.float64]:
    x = np.zeros(DIM)
    x[State.X], x[State.Y] = rng.uniform(0, 25), rng.uniform(0, 7)
    x[State.YAW] = rng.uniform(-3.0, 3.0)  # away from the ±π cut for finite differences
    x[[State.VX, State.VY]] = rng.normal(0, 0.5, 2)
    x[State.HDG_OFF] = rng.uniform(-0.3, 0.3)
    x[[State.BAX, State.BAY]] = rng.normal(0, 0.05, 2)
    x[State.Z] = rng.uniform(0, 3)
    return x


def numerical_F(m: ImuDrivenPlanar, x: NDArray[np.float64], u: MotionInput,
                dt: float, eps: float = 1e-6) -> NDArray[np.float64]:
    J = np.zeros((DIM, DIM))
    for j in range(DIM):
        e = np.zeros(DIM)
        e[j] = eps
        d = m.f(x + e, u, dt) - m.f(x - e, u, dt)
        d[[State.YAW, State.HDG_OFF]] = np.asarray(
            np.pi - np.mod(np.pi - d[[State.YAW, State.HDG_OFF]], 2 * np.pi))
        J[:, j] = d / (2 * eps)
    return J


# ------------------------------------------------------------------------------------------
# Belief
# ------------------------------------------------------------------------------------------


def test_belief_validates_and_freezes_its_arrays() -> None:
    x = np.zeros(DIM)
    x[State.YAW] = 3 * math.pi  # wrapped to π
    b = Belief(5, x, np.eye(DIM))
    assert b.x[State.YAW] == pytest.approx(math.pi)
    assert not b.x.flags.writeable and not b.P.flags.writeable
    x[0] = 99.0  # the caller's array is not the belief's
    assert b.x[0] == 0.0
    c = b.replace(t_ns=7)
    assert c.t_ns == 7 and np.array_equal(c.P, b.P) and c.P is not b.P
    assert b.copy().x is not b.x
    assert b.std(State.X) == 1.0 and b.pose_cov.shape == (3, 3)


@pytest.mark.parametrize("bad, match", [
    ((np.full(DIM, np.nan), np.eye(DIM)), "non-finite components"),
    ((np.zeros(DIM), np.diag([1.0] * (DIM - 1) + [-1.0])), "not symmetric positive definite"),
    ((np.zeros(DIM), np.eye(DIM) + np.triu(np.ones((DIM, DIM)), 1) * 1e-3), "not symmetric"),
    ((np.zeros(DIM - 1), np.eye(DIM)), "shape"),
    ((np.zeros(DIM), np.full((DIM, DIM), np.inf)), "non-finite entries"),
])
def test_belief_rejects_bad_values_with_the_values_in_the_message(
    bad: tuple[NDArray[np.float64], NDArray[np.float64]], match: str,
) -> None:
    with pytest.raises(BeliefError, match=match):
        Belief(0, *bad)
    with pytest.raises(BeliefError, match="integer"):
        Belief(0.5, np.zeros(DIM), np.eye(DIM))  # type: ignore[arg-type]


def test_wrap_state_and_is_symmetric_pd() -> None:
    x = np.zeros((3, DIM))
    x[:, State.YAW] = [-math.pi, 3.5, -7.0]
    x[:, State.HDG_OFF] = 2 * math.pi + 0.1
    w = wrap_state(x)
    np.testing.assert_allclose(w[:, State.YAW], [math.pi, 3.5 - 2 * math.pi, -7.0 + 2 * math.pi])
    np.testing.assert_allclose(w[:, State.HDG_OFF], 0.1)
    assert is_symmetric_pd(np.eye(3)) and not is_symmetric_pd(np.diag([1.0, 0.0]))
    assert not is_symmetric_pd(np.array([[1.0, np.nan], [np.nan, 1.0]]))


def test_wrap_angle_is_the_plain_formula_bit_for_bit() -> None:
    # On a large array wrap_angle skips the mod where it is the identity; the bits must not
    # change anywhere.
    rng = np.random.default_rng(3)
    cuts = np.array([k * math.pi / 2 for k in range(-12, 13)])
    a = np.concatenate([
        rng.uniform(-math.pi, math.pi, 10_000), rng.normal(0.0, 1e3, 10_000),
        cuts, np.nextafter(cuts, np.inf), np.nextafter(cuts, -np.inf),
        [0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e308, -1e308, np.inf, -np.inf, np.nan, 7.0],
        rng.integers(0, 2**63, 10_000).view(np.float64),  # any bit pattern, NaN payloads too
    ])
    with np.errstate(invalid="ignore"):
        plain = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
        assert wrap_angle(a).tobytes() == plain.tobytes()
        assert wrap_angle(a.reshape(-1, 2)).tobytes() == plain.tobytes()


# ------------------------------------------------------------------------------------------
# Motion model
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("damping", [0.0, 0.1, 0.5])
def test_analytic_F_matches_central_differences_on_many_states(damping: float) -> None:
    rng = np.random.default_rng(1)
    m = ImuDrivenPlanar(ImuMotionNoise(damping_per_s=damping))
    for _ in range(150):
        x = random_state(rng)
        u = MotionInput(rng.normal(0, 0.5, 2), rng.normal(0, 0.3), rng.normal(0, 0.1))
        dt = float(rng.choice([0.001, 0.02, 0.2, 1.0, 5.0]))
        np.testing.assert_allclose(m.F(x, u, dt), numerical_F(m, x, u, dt), atol=1e-6, rtol=0)


def test_f_is_vectorised_over_particles() -> None:
    rng = np.random.default_rng(2)
    m = ImuDrivenPlanar()
    X = np.stack([random_state(rng) for _ in range(50)])
    u = MotionInput(np.array([0.2, -0.1]), 0.15, 0.05)
    out = m.f(X, u, 0.04)
    assert out.shape == X.shape
    for i in range(0, 50, 7):
        np.testing.assert_allclose(out[i], m.f(X[i], u, 0.04), rtol=0, atol=1e-12)


def test_f_without_damping_is_the_constant_acceleration_step() -> None:
    m = ImuDrivenPlanar(ImuMotionNoise(damping_per_s=0.0))
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW, State.VX, State.VY]] = [1.0, 2.0, 0.5, 0.3, -0.2]
    x[[State.BAX, State.BAY]] = [0.01, -0.02]
    u = MotionInput(np.array([0.2, 0.1]), 0.0, 0.1)
    dt = 0.7
    c, s = math.cos(0.5), math.sin(0.5)
    a = np.array([[c, -s], [s, c]]) @ (np.array([0.2, 0.1]) - [0.01, -0.02])
    y = m.f(x, u, dt)
    np.testing.assert_allclose(y[[State.X, State.Y]], [1.0, 2.0] + np.array([0.3, -0.2]) * dt
                               + 0.5 * a * dt**2, atol=1e-14)
    np.testing.assert_allclose(y[[State.VX, State.VY]], np.array([0.3, -0.2]) + a * dt, atol=1e-14)
    assert y[State.Z] == pytest.approx(0.07, abs=1e-15)


def test_damped_step_solves_the_damped_ode_and_stays_stable_over_long_gaps() -> None:
    c = 0.5
    m = ImuDrivenPlanar(ImuMotionNoise(damping_per_s=c))
    x = np.zeros(DIM)
    x[State.VX] = 1.0
    u = MotionInput(np.array([0.3, 0.0]), 0.0)
    # Fine Euler integration of ṗ = v, v̇ = a − c v over 5 s.
    p, v, h = 0.0, 1.0, 1e-5
    for _ in range(int(5.0 / h)):
        p, v = p + v * h, v + (0.3 - c * v) * h
    y = m.f(x, u, 5.0)
    assert y[State.VX] == pytest.approx(v, abs=1e-4) and y[State.X] == pytest.approx(p, abs=1e-4)
    # cΔt = 2.5 > 1: the first-order form would flip the velocity; the exact one decays it.
    z = m.f(x, MotionInput.zero(), 5.0)
    assert 0 < z[State.VX] == pytest.approx(math.exp(-2.5))
    # First order in cΔt it is the Euler form.
    d = m.f(x, u, 1e-3)
    # (the difference is second order: ~ (cΔt)² v / 2 + c a Δt² / 2 ≈ 2e-7)
    assert d[State.VX] == pytest.approx(1.0 + (0.3 - c * 1.0) * 1e-3, abs=5e-7)


def test_f_continuous_across_the_series_branch_of_the_damping() -> None:
    m = ImuDrivenPlanar(ImuMotionNoise(damping_per_s=0.1))
    x = np.zeros(DIM)
    x[State.VX] = 0.5
    u = MotionInput(np.array([0.4, 0.1]), 0.0)
    lo, hi = m.f(x, u, 1e-3 * (1 - 1e-9)), m.f(x, u, 1e-3 * (1 + 1e-9))
    np.testing.assert_allclose(lo, hi, rtol=1e-8, atol=1e-15)


def test_Q_is_the_continuous_white_noise_model_and_grows_with_dt() -> None:
    n = ImuMotionNoise(accel_sigma_mps2=0.05, sample_period_s=0.02, velocity_walk_mps_sqrt_s=0.01)
    m = ImuDrivenPlanar(n)
    x, u = np.zeros(DIM), MotionInput.zero()
    qa = 0.05**2 * 0.02 + 0.01**2
    for dt in (0.02, 0.5, 5.0):
        Q = m.Q(x, u, dt)
        assert is_symmetric_pd(Q)
        ref = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=qa)
        for p, v in ((State.X, State.VX), (State.Y, State.VY)):
            np.testing.assert_allclose(Q[np.ix_([p, v], [p, v])], ref, rtol=1e-12)
        assert Q[State.YAW, State.YAW] == pytest.approx(n.gyro_sigma_rad_s**2 * 0.02 * dt)
        assert Q[State.BAX, State.BAX] == pytest.approx(n.accel_bias_walk**2 * dt)
    assert np.all(np.diag(m.Q(x, u, 5.0)) > np.diag(m.Q(x, u, 0.02)))


@pytest.mark.parametrize("field", ["accel_sigma_mps2", "damping_per_s", "depth_walk"])
def test_noise_rejects_negative_or_nan(field: str) -> None:
    for v in (-1.0, float("nan")):
        with pytest.raises(ValueError, match=field):
            ImuMotionNoise(**{field: v})
    with pytest.raises(ValueError, match="sample_period_s"):
        ImuMotionNoise(sample_period_s=0.0)


# ------------------------------------------------------------------------------------------
# Gravity compensation
# ------------------------------------------------------------------------------------------


def _rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_motion_input_recovers_the_level_acceleration_at_any_roll_and_pitch() -> None:
    rng = np.random.default_rng(3)
    g = np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
    for _ in range(100):
        roll, pitch = rng.uniform(-0.6, 0.6, 2)
        a_level = np.array([*rng.normal(0, 0.5, 2), rng.normal(0, 0.1)])
        # The accelerometer measures specific force f = a − g, in the body frame.
        f_body = (_ry(pitch) @ _rx(roll)).T @ (a_level - g)
        u = motion_input_from(f_body, roll, pitch, 0.2, vz_mps=0.1)
        np.testing.assert_allclose(u.accel_body_mps2, a_level[:2], atol=1e-12)
        assert u.yaw_rate_rad_s == 0.2 and u.vz_mps == 0.1 and u.finite
    # At rest, level: (0, 0, −g) gives no horizontal acceleration.
    u0 = motion_input_from([0.0, 0.0, -STANDARD_GRAVITY_MPS2], 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(u0.accel_body_mps2, [0.0, 0.0])


def test_motion_input_bad_values_give_a_non_finite_input_not_an_exception() -> None:
    assert not motion_input_from([np.nan, 0.0, -9.8], 0.0, 0.0, 0.0).finite
    assert not motion_input_from([0.0, 0.0], 0.0, 0.0, 0.0).finite
    assert not motion_input_from([0.0, 0.0, -9.8], 0.0, 0.0, float("inf")).finite
    assert not MotionInput(np.array([0.0, 0.0, 0.0]), 0.0).finite


def test_euler_yaw_rate_from_body_rates() -> None:
    assert euler_yaw_rate(0.0, 0.0, 0.3, 0.1) == pytest.approx(0.1)
    # Rolled 90°: the body y rate is the heading rate.
    assert euler_yaw_rate(math.pi / 2, 0.0, 0.3, 0.1) == pytest.approx(0.3)
    assert euler_yaw_rate(0.0, math.radians(60), 0.0, 0.1) == pytest.approx(0.2)
