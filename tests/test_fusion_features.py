"""The noise floors that :func:`navfilter.fusion.features.inflate_extraction` adds to walls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navfilter.fusion.features import inflate_extraction, motion_floors
from sonar.features import Extraction, WallFeature


def _wall(d: float, a: float, s1: float, s2: float) -> WallFeature:
    n = np.array([math.cos(a), math.sin(a)])
    u = np.array([-math.sin(a), math.cos(a)])
    ends = np.stack([d * n + s1 * u, d * n + s2 * u])
    return WallFeature(d, a, np.diag([1e-6, 1e-8]), ends, 20)


def _line_through(p1: np.ndarray, p2: np.ndarray) -> tuple[float, float]:
    """``(d, α)`` of the line through two points, normal pointing away from the origin."""
    u = (p2 - p1) / np.linalg.norm(p2 - p1)
    n = np.array([u[1], -u[0]])
    if n @ p1 < 0:
        n = -n
    return float(n @ p1), math.atan2(n[1], n[0])


def test_end_floor_of_a_centred_wall_is_sigma_over_root2_and_root2_sigma_over_length() -> None:
    sig, L = 0.025, 4.0
    ext = Extraction(walls=(_wall(3.0, 0.3, L / 2, -L / 2),))
    got = inflate_extraction(ext, 0.0, 0.0, 0.0, sig).walls[0].cov - np.diag([1e-6, 1e-8])
    np.testing.assert_allclose(got, [[sig**2 / 2, 0.0], [0.0, 2 * sig**2 / L**2]], atol=1e-15)
    # σ_α = √2 · 2.5 cm / 4 m = 0.506°; a 1.5 m wall: 1.35°
    assert math.degrees(math.sqrt(got[1, 1])) == pytest.approx(0.5064, abs=1e-4)


def test_end_floor_equals_the_covariance_of_the_line_through_perturbed_ends() -> None:
    """Off-centre wall (the d–α correlation): the analytic floor against a Monte Carlo of the
    line through the two end points, each moved along the normal by N(0, σ²)."""
    sig = 0.02
    w = _wall(2.0, -1.1, 5.0, 1.5)  # seen from one side: both ends on the same side of the foot
    got = inflate_extraction(Extraction(walls=(w,)), 0.0, 0.0, 0.0, sig).walls[0].cov - w.cov
    rng = np.random.default_rng(3)
    n = np.array([math.cos(w.normal_rad), math.sin(w.normal_rad)])
    e = rng.normal(0.0, sig, (20000, 2))
    z = np.array([_line_through(w.endpoints_m[0] + a * n, w.endpoints_m[1] + b * n) for a, b in e])
    z[:, 1] = (z[:, 1] - w.normal_rad + math.pi) % (2 * math.pi) - math.pi
    mc = np.cov(z.T)
    np.testing.assert_allclose(got, mc, rtol=0.05, atol=1e-7)
    # ρ(d, α) = (s₁ + s₂) / √(2 (s₁² + s₂²)) = 6.5 / √54.5
    assert got[0, 1] / math.sqrt(got[0, 0] * got[1, 1]) == pytest.approx(0.88047, abs=1e-5)


def test_floors_add_up_and_are_validated() -> None:
    w = _wall(3.0, 0.0, 2.0, -2.0)
    got = inflate_extraction(Extraction(walls=(w,)), 0.03, math.radians(0.3), 0.0, 0.0)
    np.testing.assert_allclose(got.walls[0].cov - w.cov,
                               np.diag([0.03**2, math.radians(0.3) ** 2]), atol=1e-15)
    # a wall without length gets no along-wall floor (no division by zero)
    dot = _wall(3.0, 0.0, 1.0, 1.0)
    np.testing.assert_array_equal(
        inflate_extraction(Extraction(walls=(dot,)), 0.0, 0.0, 0.0, 0.02).walls[0].cov, dot.cov)
    with pytest.raises(ValueError, match="noise floors"):
        inflate_extraction(Extraction(walls=(w,)), 0.0, 0.0, 0.0, -0.01)


_FLOORS = dict(settled_velocity_sigma_mps=0.2, min_angle_scale=0.2, end_rest_sigma_m=0.007,
               motion_speed_mps=0.3, motion_rate_rad_s=math.radians(10.0))


def test_motion_floors_are_whole_while_the_velocity_is_uncertain() -> None:
    d, a, e = motion_floors(0.03, math.radians(0.5), 0.02, velocity_sigma_mps=0.3,
                            speed_mps=0.0, rate_rad_s=0.0, **_FLOORS)
    assert (d, a, e) == pytest.approx((0.03, math.radians(0.5), 0.02))


def test_motion_floors_shrink_with_the_velocity_sigma_and_grow_with_the_motion() -> None:
    # σ_v = 0.02 m/s: u = 0.1, so σ_d = 3 mm, σ_α at its 0.2 share, σ_e the still vehicle's
    d, a, e = motion_floors(0.03, math.radians(0.5), 0.02, velocity_sigma_mps=0.02,
                            speed_mps=0.0, rate_rad_s=0.0, **_FLOORS)
    assert (d, a, e) == pytest.approx((0.003, math.radians(0.1), 0.007))
    # at the reference speed the along-wall floor is whole again; at the reference speed and
    # rate together m² = 2: σ_e² = σ_rest² + 2 (σ_e⁰² − σ_rest²)
    _, _, e1 = motion_floors(0.03, math.radians(0.5), 0.02, velocity_sigma_mps=0.02,
                             speed_mps=0.3, rate_rad_s=0.0, **_FLOORS)
    _, _, e2 = motion_floors(0.03, math.radians(0.5), 0.02, velocity_sigma_mps=0.02,
                             speed_mps=0.3, rate_rad_s=math.radians(10.0), **_FLOORS)
    assert e1 == pytest.approx(0.02)
    assert e2 == pytest.approx(math.sqrt(0.007**2 + 2 * (0.02**2 - 0.007**2)))


def test_motion_floors_off_when_no_settled_sigma() -> None:
    d, a, e = motion_floors(0.03, math.radians(0.5), 0.02, velocity_sigma_mps=0.0,
                            speed_mps=0.0, rate_rad_s=0.0,
                            **{**_FLOORS, "settled_velocity_sigma_mps": 0.0})
    assert (d, a, e) == pytest.approx((0.03, math.radians(0.5), 0.02))
