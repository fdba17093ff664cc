"""Filter estimate → VISION_POSITION_ESTIMATE / ODOMETRY fields for ArduSub (pure: numpy only).

The returned dicts hold exactly the keyword arguments of pymavlink's ``vision_position_estimate_send``
and ``odometry_send`` (PROTOCOLS.md §2.1, §2.5), so ``mav.vision_position_estimate_send(**fields)``
sends them. This module does no I/O, reads no clock and never imports pymavlink: ``usec`` comes in.

Frames
------
The map frame is NED-aligned but turned: its +x axis points at the compass heading ``h`` (rad,
clockwise from north, ``map_heading_rad``), +y to its right, z down; map yaw ψ is clockwise from
+x. ArduSub with ``VISO_TYPE=1`` and a compass yaw source fuses position and yaw as they come, so
they must be **north-aligned NED relative to the map origin** (which is the EKF origin set with
SET_GPS_GLOBAL_ORIGIN)::

    [n]   [cos h  −sin h] [x]
    [e] = [sin h   cos h] [y],        d = z,        ψ_ned = wrap(ψ + h)  ∈ (−π, π]

(the map's +x unit vector lands at heading h: ``(cos h, sin h)`` in (north, east)).

Covariance
----------
MAVLink carries a 6×6 covariance over (x, y, z, roll, pitch, yaw) as its 21-element upper-right
triangle, row-major (row 0 is six entries, row 1 five, ...), diagonal at indices 0, 6, 11, 15, 18,
20. The filter's 3×3 block Σ over (x, y, ψ) in the map frame is rotated with the Jacobian of the
map → NED map above::

    J = [[cos h, −sin h, 0], [sin h, cos h, 0], [0, 0, 1]],      Σ_ned = J Σ Jᵀ

(adding h to ψ does not change its variance). z is uncorrelated with the rest, with the variance
the caller gives: ArduPilot folds the pose covariance into ONE number,
``posErr = sqrt(cov[0] + cov[6] + cov[11])`` for VPE (``cbrt(cov0² + cov6² + cov11²)`` for
ODOMETRY), applied to all three axes (PROTOCOLS.md §2.2), so a large z variance would de-weight x
and y: the caller picks one that does not swamp them (ArduSub's depth comes from its own
barometer anyway). Roll and pitch are the autopilot's own (EKF3 discards them from external
navigation); their variance :data:`ROLL_PITCH_VAR_RAD2` is small because ArduPilot also folds
``angErr = sqrt(cov[15] + cov[18] + cov[20])`` into the one yaw error, and a large roll/pitch
variance would de-weight the yaw we actually estimate. Off-diagonal terms are sent (they are
honest) even though ArduPilot ignores them.

Validation
----------
Every input is checked; a non-finite value, a covariance that is not symmetric positive
semi-definite, a negative variance or an out-of-range integer raises :class:`imu.errors.ImuDataError`
naming the value: a bogus estimate is never encoded.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from imu.decode import wrap_angle_rad
from imu.errors import ImuDataError
from imu.sim import body_rotation

__all__ = [
    "DIAGONAL_INDICES",
    "MAV_ESTIMATOR_TYPE_VIO",
    "MAV_FRAME_BODY_FRD",
    "MAV_FRAME_LOCAL_FRD",
    "ROLL_PITCH_VAR_RAD2",
    "map_from_ned",
    "matrix_from_urt",
    "ned_from_map",
    "odometry",
    "urt_from_matrix",
    "vision_position_estimate",
]

ROLL_PITCH_VAR_RAD2 = math.radians(1.0) ** 2
"""Variance sent for roll and pitch (rad²): (1°)², the accuracy of the autopilot's own AHRS tilt,
which is where the caller's roll/pitch come from. Kept small on purpose (see the module doc)."""
DEFAULT_VZ_VAR_M2_S2 = 0.1**2
"""Default ODOMETRY variance of the vertical velocity ((m/s)²): the filter does not estimate it."""
DEFAULT_RATE_VAR_RAD2_S2 = math.radians(0.5) ** 2
"""Default ODOMETRY variance of given body rates ((rad/s)²): gyro noise and bias of the autopilot."""
DIAGONAL_INDICES = (0, 6, 11, 15, 18, 20)
"""Positions of the 6 variances in a 21-element MAVLink URT covariance."""
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_VIO = 3
_URT_I, _URT_J = np.triu_indices(6)
_U64_MAX = 2**64 - 1


def ned_from_map(
    x_m: float, y_m: float, yaw_rad: float, map_heading_rad: float
) -> tuple[float, float, float]:
    """Map pose → north-aligned NED: ``(n, e) = R(h) (x, y)``, ``ψ_ned = wrap(ψ + h)``.

    Returns ``(north_m, east_m, yaw_ned_rad)``; yaw in (−π, π].
    """
    c, s = math.cos(map_heading_rad), math.sin(map_heading_rad)
    return c * x_m - s * y_m, s * x_m + c * y_m, wrap_angle_rad(yaw_rad + map_heading_rad)


def map_from_ned(
    north_m: float, east_m: float, yaw_ned_rad: float, map_heading_rad: float
) -> tuple[float, float, float]:
    """Inverse of :func:`ned_from_map`: ``(x, y) = R(h)ᵀ (n, e)``, ``ψ = wrap(ψ_ned − h)``."""
    c, s = math.cos(map_heading_rad), math.sin(map_heading_rad)
    return c * north_m + s * east_m, -s * north_m + c * east_m, wrap_angle_rad(yaw_ned_rad - map_heading_rad)


def urt_from_matrix(cov: ArrayLike) -> list[float]:
    """A 6×6 covariance → its 21-element upper-right triangle, row-major (MAVLink's layout)."""
    a = np.asarray(cov, dtype=np.float64)
    if a.shape != (6, 6):
        raise ImuDataError(f"covariance must be 6x6, got shape {a.shape}")
    return [float(v) for v in a[_URT_I, _URT_J]]


def matrix_from_urt(urt: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`urt_from_matrix`: the symmetric 6×6 matrix of a 21-element URT."""
    u = np.asarray(urt, dtype=np.float64).reshape(-1)
    if u.shape != (21,):
        raise ImuDataError(f"a URT covariance has 21 elements, got {u.size}")
    m = np.zeros((6, 6))
    m[_URT_I, _URT_J] = u
    m[_URT_J, _URT_I] = u
    return m


def _finite(name: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise ImuDataError(f"{name} must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ImuDataError(f"{name} must be finite, got {f!r}")
    return f


def _variance(name: str, v: float) -> float:
    f = _finite(name, v)
    if f < 0.0:
        raise ImuDataError(f"{name} must be a variance ≥ 0, got {f!r}")
    return f


def _uint(name: str, v: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= int(v) <= hi:
        raise ImuDataError(f"{name} must be an integer in [0, {hi}], got {v!r}")
    return int(v)


def _psd(name: str, cov: ArrayLike, n: int) -> NDArray[np.float64]:
    """``cov`` as a symmetric positive semi-definite n×n float64 array, or ImuDataError."""
    a = np.array(cov, dtype=np.float64)
    if a.shape != (n, n):
        raise ImuDataError(f"{name} must be {n}x{n}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ImuDataError(f"{name} has non-finite entries: {a.tolist()}")
    scale = max(float(np.max(np.abs(np.diag(a)))), 1e-300)
    asym = float(np.max(np.abs(a - a.T)))
    if asym > 1e-8 * scale:
        raise ImuDataError(f"{name} is not symmetric (max |C - Cᵀ| = {asym:.3g}): {a.tolist()}")
    a = 0.5 * (a + a.T)
    eig = float(np.min(np.linalg.eigvalsh(a)))
    if eig < -1e-9 * scale:
        raise ImuDataError(f"{name} is not positive semi-definite (min eigenvalue {eig:.3g}): {a.tolist()}")
    return a


def _heading_jacobian(map_heading_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(map_heading_rad), math.sin(map_heading_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose_covariance_6x6(
    cov_xy_yaw: ArrayLike, var_z_m2: float, var_roll_pitch_rad2: float, map_heading_rad: float
) -> NDArray[np.float64]:
    """6×6 NED covariance over (x, y, z, roll, pitch, yaw): J Σ Jᵀ in (x, y, yaw), z and tilt apart."""
    sigma = _psd("cov_xy_yaw", cov_xy_yaw, 3)
    j = _heading_jacobian(map_heading_rad)
    s_ned = j @ sigma @ j.T
    c6 = np.zeros((6, 6))
    idx = np.array([0, 1, 5])
    c6[np.ix_(idx, idx)] = s_ned
    c6[2, 2] = _variance("var_z_m2", var_z_m2)
    c6[3, 3] = c6[4, 4] = _variance("var_roll_pitch_rad2", var_roll_pitch_rad2)
    return 0.5 * (c6 + c6.T)


def vision_position_estimate(
    *,
    usec: int,
    x_m: float,
    y_m: float,
    z_m: float,
    yaw_rad: float,
    cov_xy_yaw: ArrayLike,
    var_z_m2: float,
    map_heading_rad: float,
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
    reset_counter: int = 0,
    var_roll_pitch_rad2: float = ROLL_PITCH_VAR_RAD2,
) -> dict[str, Any]:
    """VISION_POSITION_ESTIMATE (#102) fields for a map-frame pose.

    Parameters
    ----------
    usec
        Timestamp (µs) of a steady monotonic clock (ArduPilot's jitter correction maps it to its
        own time; it need not be synchronised), in [0, 2⁶⁴).
    x_m, y_m, z_m, yaw_rad
        Pose in the map frame (m, z down; ψ rad clockwise from map +x).
    cov_xy_yaw
        3×3 covariance of (x, y, ψ) in the map frame (m², m·rad, rad²), symmetric PSD.
    var_z_m2
        Variance sent for z (m²); see the module doc for why it must not swamp x and y.
    map_heading_rad
        Compass heading h of the map's +x axis (rad).
    roll_rad, pitch_rad
        Tilt to send (the autopilot's own; ArduPilot discards it).
    reset_counter
        Incremented by the caller only on a deliberate re-initialisation; sent modulo 256 (uint8).
    var_roll_pitch_rad2
        Variance sent for roll and pitch (rad²).

    Returns
    -------
    dict
        ``usec, x, y, z, roll, pitch, yaw, covariance (21 floats), reset_counter``: north, east,
        down (m) and ψ_ned = wrap(ψ + h) (rad), covariance ``URT(J Σ Jᵀ ⊕ …)`` (module doc).
    """
    u = _uint("usec", usec, _U64_MAX)
    x, y, z = _finite("x_m", x_m), _finite("y_m", y_m), _finite("z_m", z_m)
    yaw = _finite("yaw_rad", yaw_rad)
    h = _finite("map_heading_rad", map_heading_rad)
    roll, pitch = _finite("roll_rad", roll_rad), _finite("pitch_rad", pitch_rad)
    rc = _uint("reset_counter", reset_counter, _U64_MAX) % 256
    n, e, yaw_ned = ned_from_map(x, y, yaw, h)
    c6 = _pose_covariance_6x6(cov_xy_yaw, var_z_m2, var_roll_pitch_rad2, h)
    return {
        "usec": u,
        "x": n,
        "y": e,
        "z": z,
        "roll": roll,
        "pitch": pitch,
        "yaw": yaw_ned,
        "covariance": urt_from_matrix(c6),
        "reset_counter": rc,
    }


def _quaternion_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """(w, x, y, z) of ``R = R_z(ψ) R_y(θ) R_x(φ)`` (body FRD → NED)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def odometry(
    *,
    usec: int | None = None,
    x_m: float,
    y_m: float,
    z_m: float,
    yaw_rad: float,
    vx_mps: float,
    vy_mps: float,
    cov: ArrayLike,
    var_z_m2: float,
    map_heading_rad: float,
    quality: int,
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
    vz_mps: float = 0.0,
    var_vz_m2_s2: float = DEFAULT_VZ_VAR_M2_S2,
    body_rates_rad_s: tuple[float, float, float] | None = None,
    var_rates_rad2_s2: float = DEFAULT_RATE_VAR_RAD2_S2,
    reset_counter: int = 0,
    var_roll_pitch_rad2: float = ROLL_PITCH_VAR_RAD2,
    time_usec: int | None = None,
) -> dict[str, Any]:
    """ODOMETRY (#331) fields: frame 20 (LOCAL_FRD, used as north-aligned NED), child 12 (BODY_FRD).

    Parameters
    ----------
    usec, x_m, y_m, z_m, yaw_rad, var_z_m2, map_heading_rad
        As :func:`vision_position_estimate`; ``time_usec`` (the ODOMETRY field's name) may be
        given instead of ``usec``.
    roll_rad, pitch_rad, reset_counter, var_roll_pitch_rad2
        As :func:`vision_position_estimate`.
    vx_mps, vy_mps
        Horizontal velocity in the map frame (m/s).
    cov
        5×5 covariance over (x, y, ψ, vx, vy) in the map frame, symmetric PSD. The (x, y, ψ) block
        becomes ``pose_covariance`` as for VPE; the pose–velocity cross terms cannot be carried
        (two separate URTs) and are dropped.
    quality
        −1 (failed), 0 (unknown) or 1..100 (%); ArduPilot drops samples below ``VISO_QUAL_MIN``.
    vz_mps, var_vz_m2_s2
        Vertical velocity (m/s, down) and its variance.
    body_rates_rad_s, var_rates_rad2_s2
        Body rates (p, q, r) in FRD (rad/s) and their variance; ``None`` sends NaN ("unknown")
        with NaN variances (ArduPilot does not use them).

    Returns
    -------
    dict
        The arguments of ``odometry_send``. Velocity in the body frame (child frame BODY_FRD)::

            v_ned = R(h) (vx, vy) ⊕ vz,     v_b = R_bᵀ v_ned,     R_b = R_z(ψ_ned) R_y(θ) R_x(φ)

        ``q = (w, x, y, z)`` of R_b. ArduPilot rotates v_b back with this same q, so the velocity
        covariance is ``Σ_vb = R_bᵀ J_h Σ_v J_hᵀ R_b`` (J_h = R(h) ⊕ 1); the yaw uncertainty does not
        enter it because the consumer undoes the rotation with our own q.
    """
    if (usec is None) == (time_usec is None):
        raise ImuDataError(f"give exactly one of usec and time_usec, got {usec!r} and {time_usec!r}")
    c = _psd("cov", cov, 5)
    # The pose part (checks, NED pose, pose covariance) is exactly the VPE's.
    pose = vision_position_estimate(
        usec=usec if usec is not None else time_usec, x_m=x_m, y_m=y_m, z_m=z_m,  # type: ignore[arg-type]
        yaw_rad=yaw_rad, cov_xy_yaw=c[:3, :3], var_z_m2=var_z_m2, map_heading_rad=map_heading_rad,
        roll_rad=roll_rad, pitch_rad=pitch_rad, reset_counter=reset_counter,
        var_roll_pitch_rad2=var_roll_pitch_rad2)
    vx, vy, vz = _finite("vx_mps", vx_mps), _finite("vy_mps", vy_mps), _finite("vz_mps", vz_mps)
    h = float(map_heading_rad)
    roll, pitch, yaw_ned = pose["roll"], pose["pitch"], pose["yaw"]
    if isinstance(quality, bool) or not isinstance(quality, int | np.integer) or not -1 <= quality <= 100:
        raise ImuDataError(f"quality must be an integer in [-1, 100], got {quality!r}")

    j_h = _heading_jacobian(h)
    v_ned = j_h @ np.array([vx, vy, vz])
    r_b = body_rotation(yaw_ned, pitch, roll)
    v_b = r_b.T @ v_ned
    sv = np.zeros((3, 3))
    sv[:2, :2] = c[3:, 3:]
    sv[2, 2] = _variance("var_vz_m2_s2", var_vz_m2_s2)
    jv = r_b.T @ j_h
    v6 = np.zeros((6, 6))
    v6[:3, :3] = jv @ sv @ jv.T
    if body_rates_rad_s is None:
        rates = [math.nan, math.nan, math.nan]
        v6[3, 3] = v6[4, 4] = v6[5, 5] = math.nan
    else:
        if len(body_rates_rad_s) != 3:
            raise ImuDataError(f"body_rates_rad_s must be 3 numbers, got {body_rates_rad_s!r}")
        rates = [_finite(f"body_rates_rad_s[{i}]", w) for i, w in enumerate(body_rates_rad_s)]
        v6[3, 3] = v6[4, 4] = v6[5, 5] = _variance("var_rates_rad2_s2", var_rates_rad2_s2)
    v6[:3, :3] = 0.5 * (v6[:3, :3] + v6[:3, :3].T)
    return {
        "time_usec": pose["usec"],
        "frame_id": MAV_FRAME_LOCAL_FRD,
        "child_frame_id": MAV_FRAME_BODY_FRD,
        "x": pose["x"],
        "y": pose["y"],
        "z": pose["z"],
        "q": _quaternion_zyx(roll, pitch, yaw_ned),
        "vx": float(v_b[0]),
        "vy": float(v_b[1]),
        "vz": float(v_b[2]),
        "rollspeed": rates[0],
        "pitchspeed": rates[1],
        "yawspeed": rates[2],
        "pose_covariance": pose["covariance"],
        "velocity_covariance": urt_from_matrix(v6),
        "reset_counter": pose["reset_counter"],
        "estimator_type": MAV_ESTIMATOR_TYPE_VIO,
        "quality": int(quality),
    }
