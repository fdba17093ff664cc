"""Sensor samples and sonar features → :class:`~navfilter.core.measurement.Measurement`\\ s.

Compass
-------
The autopilot's ATTITUDE yaw is north-referenced; with the map's heading ``map_heading_rad`` and
the compass offset state ``b_ψ`` it is ``yaw_compass = ψ + map_heading_rad + b_ψ``
(:class:`~navfilter.core.measurement.CompassHeading`). Its noise ``R = σ_c²`` is the *white* part
of the compass error only: the slowly varying offset (declination, hard iron, the vehicle's own
field) is the state ``b_ψ``, so ``σ_c`` is the sample-to-sample scatter, and the samples are
decimated to a modest rate (``compass_period_s``) because the autopilot's yaw is itself a filtered
signal whose consecutive samples are strongly correlated: feeding every 25–50 Hz sample as
independent would claim far more information than there is.

Depth
-----
``DepthSample.depth_m`` → :class:`~navfilter.core.measurement.DepthGauge`, ``R = σ_z²``.

Sonar
-----
Walls and corners of one de-skewed sector are expressed in the body frame at the sector's
reference time; they are stamped with that time (:func:`stamp_extraction`, replacing each
feature's own mean ping time, which no longer describes the frame they are in) and matched to the
map by :func:`navfilter.core.association.associate` against the belief at that time. Each wall's
noise is the extractor's covariance of ``(d, α)`` plus floors (:func:`inflate_extraction`) for
what the line fit does not see: de-skew error, range bias, the beam's footprint on a wall that is
not perfectly straight. The fit's covariance treats the echoes' errors as independent, but the
range bias depends on the incidence, which changes smoothly along the wall: that part is
correlated from echo to echo and does not average down with the number of points. Besides a
constant floor ``diag(σ_d², σ_α²)`` it is modelled as independent normal offsets of σ ``σ_e`` at
the wall's two end points, which gives the angle a floor ``√2 σ_e / L`` that falls with the
wall's length ``L``: a short wall close by says less about the heading than a long one.
The pipeline sizes the floors per sector by :func:`motion_floors`: whole while the velocity is
uncertain, then shrinking to what the walls show, with the along-wall part following the motion
that the de-skew undoes.

De-skew and velocity
--------------------
The de-skew moves every ping's echoes by the estimated motion since the reference time, so a
velocity error ``δv`` bends the fitted wall by ``G δv`` (``G`` from
:func:`navfilter.fusion.deskew.wall_velocity_sensitivity`). :class:`DeskewedWall` keeps that in
the model instead of hiding it in the noise::

    h(x) = h_wall(x) + G (v0 − v),      ∂h/∂v = −G

with ``v0`` the velocity the de-skew used. The update then corrects the velocity along with the
pose, and its innovation covariance ``S`` carries the velocity's share ``G P_vv Gᵀ``, so a wall
seen while the velocity is still uncertain is neither over-trusted nor rejected.

Pose fixes
----------
A single-shot fix ``(x, y, ψ)`` with its covariance is a direct observation of the pose,
:class:`PoseObservation`: ``h(x) = (x, y, ψ)``, ``H`` selects those states. The first fix is
applied to the dead-reckoned vague belief as an update (rather than replacing it) so that what
the vague start learnt jointly about velocity and accelerometer bias, and their correlation,
survives the fix.

Echoes on walls
---------------
A single ping's echo ``p_b`` (body frame, at the ping's own time, so nothing to de-skew) that the
map says lies on the wall ``n(φ)·p = e`` (outward normal, map frame) gives the scalar
:class:`EchoOnWall`::

    h(x) = n·(t + R(ψ) p_b) − e,   z = 0,    ∂h/∂t = nᵀ,   ∂h/∂ψ = nᵀ J R(ψ) p_b

(``J = [[0, −1], [1, 0]]``): the echo's signed distance from the wall, negative inside the pool.
Its noise is the range noise along the normal, ``σ² cos² i`` for incidence ``i``, plus a floor.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from imu.decode import AttitudeSample, DepthSample
from navfilter.core.measurement import (
    CompassHeading,
    DepthGauge,
    Measurement,
    ModelBase,
    WallLine,
)
from navfilter.core.state import State
from sonar.features import Extraction

__all__ = [
    "DeskewedWall",
    "EchoOnWall",
    "PoseObservation",
    "compass_measurement",
    "depth_measurement",
    "inflate_extraction",
    "motion_floors",
    "stamp_extraction",
]


def compass_measurement(
    sample: AttitudeSample, map_heading_rad: float, sigma_rad: float, gate_chi2: float
) -> Measurement:
    """The compass yaw of ``sample`` as a :class:`CompassHeading` measurement at its time."""
    return Measurement(sample.t_ns, np.array([sample.yaw_rad]), np.array([[sigma_rad**2]]),
                       CompassHeading(map_heading_rad), "compass", gate_chi2)


def depth_measurement(sample: DepthSample, sigma_m: float, gate_chi2: float) -> Measurement:
    """The pressure depth of ``sample`` as a :class:`DepthGauge` measurement at its time."""
    return Measurement(sample.t_ns, np.array([sample.depth_m]), np.array([[sigma_m**2]]),
                       DepthGauge(), "depth", gate_chi2)


def stamp_extraction(ext: Extraction, t_ns: int) -> Extraction:
    """The same features, every wall and corner stamped with ``t_ns`` (module docstring)."""
    walls = tuple(dataclasses.replace(w, t_ns=int(t_ns)) for w in ext.walls)
    corners = tuple(dataclasses.replace(c, t_ns=int(t_ns)) for c in ext.corners)
    return dataclasses.replace(ext, walls=walls, corners=corners)


def inflate_extraction(
    ext: Extraction, wall_sigma_m: float, wall_sigma_rad: float, corner_sigma_m: float,
    wall_end_sigma_m: float = 0.0,
) -> Extraction:
    """Add the noise floors to every wall's ``(d, α)`` and every corner's covariance.

    ``wall_end_sigma_m`` is the floor of an error that is correlated along the wall, so that the
    line fit does not average it down with the number of points (module docstring): two
    independent normal offsets ``e₁, e₂`` of σ ``wall_end_sigma_m`` at the wall's end points
    (along-wall coordinates ``s₁, s₂``, ``L = s₁ − s₂``) move the line by::

        δd = (s₁ e₂ − s₂ e₁) / L,    δα = (e₂ − e₁) / L

    so ``σ_α = √2 σ_e / L``: a short wall's angle is worth less than a long one's.
    """
    vals = (wall_sigma_m, wall_sigma_rad, corner_sigma_m, wall_end_sigma_m)
    if not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ValueError(f"noise floors must be finite and ≥ 0, got {vals!r}")
    add_w = np.diag([wall_sigma_m**2, wall_sigma_rad**2])
    add_c = corner_sigma_m**2 * np.eye(2)
    walls = tuple(dataclasses.replace(w, cov=np.asarray(w.cov, dtype=np.float64) + add_w
                                      + _end_floor(w.normal_rad, w.endpoints_m, wall_end_sigma_m))
                  for w in ext.walls)
    corners = tuple(dataclasses.replace(c, cov=np.asarray(c.cov, dtype=np.float64) + add_c)
                    for c in ext.corners)
    return dataclasses.replace(ext, walls=walls, corners=corners)


def motion_floors(
    wall_sigma_m: float, wall_sigma_rad: float, wall_end_sigma_m: float, *,
    velocity_sigma_mps: float, speed_mps: float, rate_rad_s: float,
    settled_velocity_sigma_mps: float, min_angle_scale: float, end_rest_sigma_m: float,
    motion_speed_mps: float, motion_rate_rad_s: float,
) -> tuple[float, float, float]:
    """The floors ``(σ_d, σ_α, σ_e)`` of one sector's walls for :func:`inflate_extraction`, from
    how well the velocity is known and how much the vehicle moved during the sector::

        u   = min(1, σ_v / σ_settled)
        σ_d = u σ_d⁰,    σ_α = max(u, u_min) σ_α⁰
        m²  = (|v| / v_m)² + (ψ̇ / ψ̇_m)²
        σ_e = max(u σ_e⁰, √(σ_rest² + (σ_e⁰² − σ_rest²) m²))

    ``σ_v`` (m/s) the belief's largest velocity standard deviation, ``|v|`` its speed (m/s),
    ``ψ̇`` the sector's mean yaw rate (rad/s). While the velocity is uncertain (a first fix on
    the move, a reset) the floors are whole: the de-skew and the velocity coupling ``G`` are
    linearised about a velocity off by tenths of m/s. Once it is known they shrink to what the
    walls show against the truth, and the along-wall floor, the de-skew's own error, grows with
    the motion it undoes: σ_rest for a still vehicle, σ_e⁰ at ``v_m`` or ``ψ̇_m``.
    ``σ_settled = 0`` turns it off: the constant floors ``(σ_d⁰, σ_α⁰, σ_e⁰)``.
    """
    if settled_velocity_sigma_mps <= 0:
        return wall_sigma_m, wall_sigma_rad, wall_end_sigma_m
    u = min(1.0, velocity_sigma_mps / settled_velocity_sigma_mps)
    m2 = (speed_mps / motion_speed_mps) ** 2 + (rate_rad_s / motion_rate_rad_s) ** 2
    end = math.sqrt(end_rest_sigma_m**2 + max(wall_end_sigma_m**2 - end_rest_sigma_m**2, 0.0) * m2)
    return (u * wall_sigma_m, max(u, min_angle_scale) * wall_sigma_rad,
            max(u * wall_end_sigma_m, end))


def _end_floor(normal_rad: float, endpoints_m: NDArray[np.float64], sigma_m: float
               ) -> NDArray[np.float64]:
    """Covariance of ``(d, α)`` from independent normal offsets σ at the two end points
    (:func:`inflate_extraction`); zero when σ is 0 or the wall has no length."""
    if sigma_m == 0.0:
        return np.zeros((2, 2))
    e = np.asarray(endpoints_m, dtype=np.float64).reshape(2, 2)
    u = np.array([-math.sin(normal_rad), math.cos(normal_rad)])
    s1, s2 = float(e[0] @ u), float(e[1] @ u)
    L = s1 - s2
    if not (math.isfinite(L) and abs(L) > 1e-6):
        return np.zeros((2, 2))
    J = np.array([[-s2, s1], [-1.0, 1.0]]) / L
    return sigma_m**2 * (J @ J.T)


_V = [State.VX, State.VY]


@dataclass(frozen=True, eq=False)
class DeskewedWall(ModelBase):
    """A :class:`~navfilter.core.measurement.WallLine` seen through a de-skew done with the
    map-frame velocity ``v0_mps`` and sensitivity ``G`` (module docstring)."""

    base: WallLine
    G: NDArray[np.float64]
    v0_mps: NDArray[np.float64]
    _angular = (False, True)  # (d, α): α wraps

    def __post_init__(self) -> None:
        G = np.array(self.G, dtype=np.float64)
        v0 = np.array(self.v0_mps, dtype=np.float64).reshape(-1)
        if G.shape != (2, 2) or v0.shape != (2,) or not (np.all(np.isfinite(G))
                                                        and np.all(np.isfinite(v0))):
            raise ValueError(f"DeskewedWall needs a finite G (2, 2) and v0 (2,), got "
                             f"{G.tolist()}, {v0.tolist()}")
        G.setflags(write=False)
        v0.setflags(write=False)
        object.__setattr__(self, "G", G)
        object.__setattr__(self, "v0_mps", v0)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        z = self.base.h(x)
        dv = self.v0_mps - x[..., _V]
        z = z + dv @ self.G.T
        z[..., 1] = np.pi - np.mod(np.pi - z[..., 1], 2.0 * np.pi)
        return np.asarray(z)

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        H = self.base.jacobian(x)
        H[:, _V] = -self.G
        return H


_J = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class EchoOnWall(ModelBase):
    """One echo point ``point_body_m`` on the map wall ``n(normal_rad)·p = distance_m`` (outward
    line, map frame): ``h(x) = n·(t + R(ψ) p_b) − e`` (module docstring)."""

    normal_rad: float
    distance_m: float
    point_body_m: NDArray[np.float64]
    _angular = (False,)

    def __post_init__(self) -> None:
        p = np.array(self.point_body_m, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not (np.all(np.isfinite(p)) and math.isfinite(self.normal_rad)
                                   and math.isfinite(self.distance_m)):
            raise ValueError(f"EchoOnWall needs finite values, got {self.normal_rad!r}, "
                             f"{self.distance_m!r}, {p.tolist()}")
        p.setflags(write=False)
        object.__setattr__(self, "point_body_m", p)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        c, s = np.cos(x[..., State.YAW]), np.sin(x[..., State.YAW])
        px, py = self.point_body_m
        mx = x[..., State.X] + c * px - s * py
        my = x[..., State.Y] + s * px + c * py
        n0, n1 = math.cos(self.normal_rad), math.sin(self.normal_rad)
        return np.asarray(n0 * mx + n1 * my - self.distance_m)[..., None]

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        yaw = float(np.asarray(x)[State.YAW])
        c, s = math.cos(yaw), math.sin(yaw)
        n = np.array([math.cos(self.normal_rad), math.sin(self.normal_rad)])
        rp = np.array([[c, -s], [s, c]]) @ self.point_body_m
        H = np.zeros((1, len(np.asarray(x))))
        H[0, State.X], H[0, State.Y] = n
        H[0, State.YAW] = float(n @ (_J @ rp))
        return H


_POSE_IDX = (State.X, State.Y, State.YAW)


@dataclass(frozen=True, eq=False)
class PoseObservation(ModelBase):
    """The pose ``(x, y, ψ)`` observed directly (a single-shot fix): ``h(x) = x[X, Y, YAW]``."""

    _angular = (False, False, True)

    def h(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array(np.asarray(x, dtype=np.float64)[..., list(_POSE_IDX)])

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        H = np.zeros((3, len(np.asarray(x))))
        for k, i in enumerate(_POSE_IDX):
            H[k, i] = 1.0
        return H
