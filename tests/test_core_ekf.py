"""navfilter.core.ekf and navfilter.core.initialisation: the EKF against a hand-written numpy
EKF, the defensive update, bad input, a static Monte Carlo consistency check."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from navfilter.core.ekf import EkfEstimator
from navfilter.core.gating import chi2_gate, mean_chi2_band, nees
from navfilter.core.initialisation import InitialisationError, belief_from_fix
from navfilter.core.measurement import (
    CompassHeading,
    CornerBody,
    DepthGauge,
    Measurement,
    MeasurementModel,
    ModelBase,
    WallLine,
)
from navfilter.core.motion import ImuDrivenPlanar, ImuMotionNoise, MotionInput
from navfilter.core.state import DIM, Belief, State, is_symmetric_pd, wrap_state
from sonar.features import PoseFix, PoseHypothesis
from sonar.geometry import wrap_angle
from sonar.poolmap import PoolMap

RECT = PoolMap.rectangle(25.0, 7.0)
WALLS = [WallLine.from_segment(w.p0, w.p1) for w in RECT.walls]
COMPASS = CompassHeading(math.radians(30.0))
MS = 1_000_000


def start_belief(t_ns: int = 0) -> Belief:
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW, State.HDG_OFF, State.Z]] = [21.0, 3.0, 0.1, 0.05, 1.5]
    P = np.diag([0.2, 0.2, math.radians(3), 0.05, 0.05, math.radians(3), 0.02, 0.02, 0.1]) ** 2
    P[0, 2] = P[2, 0] = 0.3 * 0.2 * math.radians(3)  # a correlation, so no block is trivial
    return Belief(t_ns, x, P)


# ------------------------------------------------------------------------------------------
# Against a hand-written EKF
# ------------------------------------------------------------------------------------------


def ref_predict(m: ImuDrivenPlanar, x: NDArray[np.float64], P: NDArray[np.float64],
                u: MotionInput, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    F, Q = m.F(x, u, dt), m.Q(x, u, dt)
    return m.f(x, u, dt), F @ P @ F.T + Q


def ref_update(model: MeasurementModel, x: NDArray[np.float64], P: NDArray[np.float64],
               z: NDArray[np.float64], R: NDArray[np.float64],
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    H = model.jacobian(x)
    y = model.residual(z, model.h(x))
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = wrap_state(x + K @ y)
    A = np.eye(DIM) - K @ H
    P = A @ P @ A.T + K @ R @ K.T
    return x, 0.5 * (P + P.T)


def test_filterpy_update_is_the_joseph_form() -> None:
    # ekf.py relies on this instead of re-applying Joseph itself; pin it.
    src = inspect.getsource(ExtendedKalmanFilter.update)
    assert "I_KH = self._I - dot(self.K, H)" in src
    assert "self.P = dot(I_KH, self.P).dot(I_KH.T) + dot(self.K, R).dot(self.K.T)" in src


def test_ekf_matches_a_numpy_ekf_on_a_scripted_sequence_of_every_model() -> None:
    rng = np.random.default_rng(20)
    motion = ImuDrivenPlanar()
    b0 = start_belief()
    ekf = EkfEstimator(motion, b0)
    x, P = b0.x.copy(), b0.P.copy()
    t = 0
    corner = CornerBody((25.0, 7.0))
    n_upd = 0
    for k in range(400):
        dt_ns = 3_000 * MS if k == 200 else 20 * MS  # one 3 s gap
        u = MotionInput(rng.normal(0, 0.2, 2), 0.2 * math.sin(k / 30), rng.normal(0, 0.05))
        t += dt_ns
        ekf.predict(u, t)
        x, P = ref_predict(motion, x, P, u, dt_ns * 1e-9)
        if k % 5 == 0:
            models: list[tuple[MeasurementModel, float]] = [
                (WALLS[k // 5 % 3], 0.01), (corner, 0.03), (COMPASS, math.radians(1.0)),
                (DepthGauge(), 0.02)]
            model, sig = models[k // 5 % 4]
            truth = x + rng.normal(0, 0.01, DIM)
            z = model.h(truth) + rng.normal(0, sig, model.dim)
            A = rng.normal(0, sig, (model.dim, model.dim))
            R = A @ A.T + np.eye(model.dim) * sig**2
            rep = ekf.update(Measurement(t, z, R, model, "m", math.inf))
            assert rep.accepted, rep.reason
            x, P = ref_update(model, x, P, z, R)
            n_upd += 1
        b = ekf.belief
        assert b.t_ns == t
        np.testing.assert_allclose(b.x, x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(b.P, P, atol=1e-12, rtol=1e-9)
    assert n_upd == 80 and ekf.counters["accepted"] == 80


# ------------------------------------------------------------------------------------------
# Defensive update
# ------------------------------------------------------------------------------------------


def _tight() -> tuple[EkfEstimator, NDArray[np.float64]]:
    b = start_belief()
    P = np.diag([0.05**2, 0.05**2, math.radians(1) ** 2] + [1e-2] * 6)
    ekf = EkfEstimator(ImuDrivenPlanar(), b.replace(P=P))
    return ekf, b.x.copy()


def test_the_gate_rejects_a_false_wall_one_metre_off_and_accepts_the_true_one() -> None:
    ekf, truth = _tight()
    R = np.diag([0.01**2, math.radians(0.5) ** 2])
    right = WALLS[1]  # x = 25: 4 m ahead
    before = ekf.belief
    false = Measurement(0, right.h(truth) - [1.0, 0.0], R, right, "wall:1", chi2_gate(2))
    rep = ekf.update(false)
    assert not rep.accepted and rep.reason.startswith("NIS")
    assert rep.nis == pytest.approx(1.0 / (0.05**2 + 0.01**2), rel=1e-6)
    assert rep.innovation[0] == pytest.approx(-1.0) and rep.S.shape == (2, 2)
    assert ekf.belief is before  # untouched
    ok = ekf.update(Measurement(0, right.h(truth) + [0.01, 0.0], R, right, "wall:1",
                                chi2_gate(2)))
    assert ok.accepted and ok.nis < chi2_gate(2)
    assert ekf.belief.std(State.X) < 0.05 * 0.5
    assert ekf.counters["rejected_gate"] == 1 and ekf.counters["accepted"] == 1


def test_the_gate_rejects_a_multipath_ghost_corner() -> None:
    ekf, truth = _tight()
    c = CornerBody((25.0, 7.0))
    R = np.eye(2) * 0.03**2
    ghost = ekf.update(Measurement(0, c.h(truth) + [1.2, 0.9], R, c, "corner:2", chi2_gate(2)))
    assert not ghost.accepted and "gate" in ghost.reason
    assert ekf.update(Measurement(0, c.h(truth), R, c, "corner:2", chi2_gate(2))).accepted


@pytest.mark.parametrize("z, R, what", [
    ([np.nan, 0.0], np.eye(2) * 1e-4, "non-finite"),
    ([4.0, np.inf], np.eye(2) * 1e-4, "non-finite"),
    ([4.0, 0.0], np.array([[np.nan, 0.0], [0.0, 1e-4]]), "non-finite"),
    ([4.0, 0.0], np.array([[1e-4, 1.0], [1.0, 1e-4]]), "not symmetric positive definite"),
    ([4.0, 0.0], -np.eye(2), "not symmetric positive definite"),
    ([4.0], np.eye(1), "shape"),
])
def test_bad_measurements_are_rejected_with_a_report_and_leave_the_state(
    z: list[float], R: NDArray[np.float64], what: str,
) -> None:
    ekf, _ = _tight()
    x0, P0 = ekf.belief.x.copy(), ekf.belief.P.copy()
    rep = ekf.update(Measurement(0, np.array(z), R, WALLS[1], "wall:1", chi2_gate(2)))
    assert not rep.accepted and what in rep.reason and math.isnan(rep.nis)
    np.testing.assert_array_equal(ekf.belief.x, x0)
    np.testing.assert_array_equal(ekf.belief.P, P0)
    assert ekf.counters["rejected_nonfinite"] == 1


def test_time_going_backwards_and_bad_inputs_are_refused_and_counted() -> None:
    ekf = EkfEstimator(ImuDrivenPlanar(), start_belief(t_ns=1_000 * MS))
    u = MotionInput(np.array([0.1, 0.0]), 0.0)
    b = ekf.belief
    assert ekf.predict(u, 900 * MS) is b
    assert ekf.predict(u, 1_000 * MS) is b
    assert ekf.predict(MotionInput(np.array([np.nan, 0.0]), 0.0), 1_020 * MS) is b
    assert ekf.predict(MotionInput(np.array([0.0, 0.0]), math.inf), 1_020 * MS) is b
    c = ekf.counters
    assert (c["time_backwards"], c["zero_dt"], c["bad_input"], c["predicts"]) == (1, 1, 2, 0)
    assert ekf.t_ns == 1_000 * MS
    after = ekf.predict(u, 1_020 * MS)
    assert after.t_ns == 1_020 * MS and ekf.counters["predicts"] == 1


@pytest.mark.parametrize("bound", ["max_accel_mps2", "max_rate_rad_s", "max_vz_mps"])
@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0])
def test_input_bounds_must_be_finite_and_positive(bound: str, value: float) -> None:
    with pytest.raises(ValueError, match=bound):
        EkfEstimator(ImuDrivenPlanar(), start_belief(), **{bound: value})


def test_a_handed_out_belief_never_changes_and_is_read_only() -> None:
    # The filter keeps its arrays writable (cheaper for its kernels) and hands out views.
    ekf = EkfEstimator(ImuDrivenPlanar(), start_belief())
    b = ekf.belief
    x, P = b.x.copy(), b.P.copy()
    u = MotionInput(np.array([0.1, 0.05]), 0.2)
    for k in range(1, 6):
        ekf.predict(u, k * 20 * MS)
        ekf.update(Measurement(k * 20 * MS, WALLS[0].h(x) + 0.01, np.eye(2) * 1e-4, WALLS[0],
                               "wall:0", math.inf))
        assert not (b.x.flags.writeable or ekf.belief.P.flags.writeable)
    assert not np.array_equal(ekf.belief.x, x)
    np.testing.assert_array_equal(b.x, x)
    np.testing.assert_array_equal(b.P, P)


class _AxisAngle(ModelBase):
    """The yaw seen as an axis (a line's direction, ψ and ψ + π alike): its own residual,
    wrapped to (−π/2, π/2]."""

    _angular = (True,)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(x, dtype=np.float64)[..., [State.YAW]]

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        H = np.zeros((1, DIM))
        H[0, State.YAW] = 1.0
        return H

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> NDArray[np.float64]:
        r = np.subtract(z, z_hat, dtype=np.float64)
        return np.asarray(math.pi / 2 - np.mod(math.pi / 2 - r, math.pi))


def test_a_model_with_its_own_residual_is_updated_with_it() -> None:
    assert _AxisAngle.wrap_idx is None
    assert list(WallLine.wrap_idx) == [1] and list(CornerBody.wrap_idx) == []  # type: ignore[arg-type]
    b = start_belief()
    ekf = EkfEstimator(ImuDrivenPlanar(), b)
    model = _AxisAngle()
    z = np.array([b.yaw_rad + math.pi + 0.02])  # the axis 0.02 rad off: not π + 0.02
    R = np.array([[math.radians(1.0) ** 2]])
    rep = ekf.update(Measurement(0, z, R, model, "axis", math.inf))
    assert rep.accepted and rep.innovation[0] == pytest.approx(0.02, abs=1e-12)
    x, P = ref_update(model, b.x, b.P, z, R)
    np.testing.assert_allclose(ekf.belief.x, x, atol=1e-12, rtol=0)
    np.testing.assert_allclose(ekf.belief.P, P, atol=1e-15, rtol=1e-9)


def test_a_five_second_imu_gap_widens_the_belief_and_keeps_it_symmetric_pd() -> None:
    ekf = EkfEstimator(ImuDrivenPlanar(), start_belief())
    u = MotionInput(np.array([0.05, -0.02]), math.radians(10.0))
    before = ekf.belief
    after = ekf.predict(u, 5_000 * MS)
    assert is_symmetric_pd(after.P) and np.array_equal(after.P, after.P.T)
    assert np.all(np.diag(after.P) >= np.diag(before.P))
    # velocity σ 5 cm/s over 5 s alone adds ~0.24 m in quadrature to 0.2 m
    assert after.std(State.X) > 1.5 * before.std(State.X)
    assert after.yaw_rad == pytest.approx(0.1 + math.radians(50.0), abs=1e-12)


def test_absurd_inputs_are_refused_and_overflow_is_undone_never_nan_or_non_pd() -> None:
    ekf = EkfEstimator(ImuDrivenPlanar(), start_belief())
    t = 0
    for a, r in ((20.0, 5.0), (1e3, 0.0), (1e300, 0.0), (0.0, 1e300), (0.0, -50.0)):
        t += 20 * MS
        ekf.predict(MotionInput(np.array([a, -a]), r), t)
        b = ekf.belief
        assert np.all(np.isfinite(b.x)) and is_symmetric_pd(b.P)
    assert ekf.counters["bad_input"] == 4 and ekf.counters["predicts"] == 1
    # A covariance near the float limit overflows in F P Fᵀ: the step is undone, not emitted.
    huge = start_belief().replace(P=np.eye(DIM) * 1e307)
    ekf.reset(huge)
    assert ekf.predict(MotionInput.zero(), huge.t_ns + 5_000 * MS) is huge
    assert ekf.counters["numerical"] == 1
    # An absurd velocity state is carried without NaN.
    fast = start_belief().replace(x=np.r_[21.0, 3.0, 0.0, 1e6, -1e6, 0.0, 0.0, 0.0, 0.0])
    ekf.reset(fast)
    b = ekf.predict(MotionInput.zero(), 20 * MS)
    assert np.all(np.isfinite(b.x)) and is_symmetric_pd(b.P)
    rep = ekf.update(Measurement(20 * MS, WALLS[1].h(start_belief().x), np.eye(2) * 1e-4,
                                 WALLS[1], "wall:1", chi2_gate(2)))
    assert not rep.accepted and "gate" in rep.reason


def test_reset_replaces_the_belief_and_is_counted() -> None:
    ekf = EkfEstimator(ImuDrivenPlanar(), start_belief())
    nb = start_belief(t_ns=7 * MS).replace(x=np.zeros(DIM))
    ekf.reset(nb)
    assert ekf.resets == 1 and ekf.belief is nb and ekf.t_ns == 7 * MS


# ------------------------------------------------------------------------------------------
# Static scenario: convergence and Monte Carlo NEES
# ------------------------------------------------------------------------------------------


def run_static(seed: int, duration_s: float = 8.0) -> tuple[NDArray[np.float64], Belief]:
    """Truth that follows the model (nominally still, process noise drawn from Q), the filter
    started from a draw of its own prior, walls/compass/depth from h at the truth plus noise."""
    rng = np.random.default_rng(seed)
    motion = ImuDrivenPlanar(ImuMotionNoise())
    b0 = start_belief()
    truth = b0.x.copy()
    truth[[State.BAX, State.BAY]] = [0.01, -0.015]
    x_est = wrap_state(truth + np.linalg.cholesky(b0.P) @ rng.normal(size=DIM))
    ekf = EkfEstimator(motion, b0.replace(x=x_est))
    u = MotionInput(truth[[State.BAX, State.BAY]], 0.0)  # at rest the IMU reads its bias
    dt_ns = 40 * MS
    Q = motion.Q(truth, u, dt_ns * 1e-9)
    LQ = np.linalg.cholesky(Q)
    Rw = np.diag([0.01**2, math.radians(0.3) ** 2])
    Rc, Rd = np.array([[math.radians(1.0) ** 2]]), np.array([[0.02**2]])
    t = 0
    for k in range(int(duration_s / (dt_ns * 1e-9))):
        t += dt_ns
        truth = wrap_state(motion.f(truth, u, dt_ns * 1e-9) + LQ @ rng.normal(size=DIM))
        ekf.predict(u, t)
        if k % 5 == 4:
            for model, R, lid in ((WALLS[0], Rw, "wall:0"), (WALLS[1], Rw, "wall:1"),
                                  (WALLS[2], Rw, "wall:2"), (COMPASS, Rc, "compass"),
                                  (DepthGauge(), Rd, "depth")):
                z = model.h(truth) + np.linalg.cholesky(R) @ rng.normal(size=model.dim)
                rep = ekf.update(Measurement(t, z, R, model, lid, math.inf))  # no gate here
                assert rep.accepted, rep.reason
    return truth, ekf.belief


def _err(truth: NDArray[np.float64], b: Belief) -> NDArray[np.float64]:
    e = b.x - truth
    for i in (State.YAW, State.HDG_OFF):
        e[i] = float(wrap_angle(e[i]))
    return e


def test_static_scenario_converges_to_within_two_centimetres() -> None:
    truth, b = run_static(seed=100)
    e = _err(truth, b)
    assert math.hypot(e[State.X], e[State.Y]) < 0.02
    assert abs(e[State.YAW]) < math.radians(0.5)
    assert b.std(State.X) < 0.01 and b.std(State.Y) < 0.01
    # started 20 cm / 3° uncertain, so this is convergence and not the initial guess
    assert start_belief().std(State.X) == pytest.approx(0.2)


def test_static_scenario_is_nees_consistent_over_fifty_runs() -> None:
    n = 50
    full, pose = [], []
    for s in range(n):
        truth, b = run_static(seed=1000 + s, duration_s=6.0)
        e = _err(truth, b)
        full.append(nees(e, b.P))
        ip = [State.X, State.Y, State.YAW]
        pose.append(nees(e[ip], b.P[np.ix_(ip, ip)]))
    lo, hi = mean_chi2_band(DIM, n)
    assert lo <= float(np.mean(full)) <= hi, (np.mean(full), lo, hi)
    lo3, hi3 = mean_chi2_band(3, n)
    assert lo3 <= float(np.mean(pose)) <= hi3, (np.mean(pose), lo3, hi3)


# ------------------------------------------------------------------------------------------
# Initialisation
# ------------------------------------------------------------------------------------------


FIX_COV = np.array([[4e-4, 1e-5, 2e-5], [1e-5, 3e-4, -1e-5], [2e-5, -1e-5, 1e-5]])


def test_belief_from_a_fix_with_compass_and_depth() -> None:
    hyp = PoseHypothesis(21.0, 3.0, 0.1, FIX_COV)
    h = math.radians(30.0)
    b = belief_from_fix(hyp, 5 * MS, compass_yaw_rad=0.1 + h + 0.04, map_heading_rad=h,
                        depth_m=1.2)
    assert b.t_ns == 5 * MS
    np.testing.assert_allclose(b.x[[State.X, State.Y, State.YAW]], [21.0, 3.0, 0.1])
    assert b.x[State.HDG_OFF] == pytest.approx(0.04, abs=1e-12)
    assert b.x[State.Z] == 1.2 and b.x[State.VX] == 0.0
    ip = [State.X, State.Y, State.YAW]
    np.testing.assert_allclose(b.P[np.ix_(ip, ip)], FIX_COV)
    # b_ψ = c − ψ − h: Var = σ_c² + Var ψ and Cov(b_ψ, ·) = −Cov(ψ, ·)
    assert b.P[State.HDG_OFF, State.HDG_OFF] == pytest.approx(math.radians(3.0) ** 2 + 1e-5)
    np.testing.assert_allclose(b.P[State.HDG_OFF, ip], -FIX_COV[2])
    # so the compass model predicts the reading with exactly σ_c
    H = COMPASS.jacobian(b.x)
    assert (H @ b.P @ H.T).item() == pytest.approx(math.radians(3.0) ** 2, rel=1e-12)
    assert COMPASS.h(b.x)[0] == pytest.approx(0.1 + h + 0.04)


def test_belief_from_a_fix_without_readings_uses_the_defaults() -> None:
    b = belief_from_fix(PoseHypothesis(1.0, 2.0, -3.0, FIX_COV), 0, compass_yaw_rad=math.nan)
    assert b.x[State.HDG_OFF] == 0.0 and b.std(State.HDG_OFF) == pytest.approx(math.radians(20))
    assert b.std(State.Z) == pytest.approx(2.0) and b.std(State.VX) == pytest.approx(0.2)


def test_an_ambiguous_fix_is_resolved_by_the_compass_or_refused() -> None:
    right = PoseHypothesis(21.0, 3.0, 0.0, FIX_COV)
    twin = PoseHypothesis(4.0, 4.0, math.pi, FIX_COV)
    fix = PoseFix(twin, "ambiguous", (right,), True)  # the scan-only best is the wrong twin
    b = belief_from_fix(fix, 0, compass_yaw_rad=math.radians(32.0),
                        map_heading_rad=math.radians(30.0))
    assert b.xy_m.tolist() == [21.0, 3.0] and b.yaw_rad == 0.0
    with pytest.raises(InitialisationError, match="no compass"):
        belief_from_fix(fix, 0)
    with pytest.raises(InitialisationError, match="no pose fix"):
        belief_from_fix(PoseFix(None, "1 wall only"), 0)
    with pytest.raises(InitialisationError, match="bad values"):
        belief_from_fix(PoseHypothesis(1.0, math.nan, 0.0, FIX_COV), 0)
