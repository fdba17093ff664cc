"""Initial belief from a single-shot pose fix (plus compass and depth when available).

The fix gives ``(x, y, ψ)`` with its 3×3 covariance ``C``. The other components start as:

- velocity ``(0, 0)`` with σ ``velocity_sigma_mps`` (the vehicle is assumed slow, not known
  to be still);
- compass offset from a compass reading ``c`` (north-referenced yaw) and the map heading ``h``::

      b_ψ = wrap(c − ψ − h),   Var b_ψ = σ_c² + C_ψψ,   Cov(b_ψ, (x, y, ψ)) = −C_{ψ,·}

  (``b_ψ`` is computed from ``ψ``, so it is correlated with it); without a reading,
  ``b_ψ = 0`` with σ ``heading_offset_sigma_rad``;
- accelerometer biases 0 with σ ``accel_bias_sigma_mps2``;
- depth from a depth reading with its σ, else 0 with σ ``depth_sigma_m``.

An ambiguous fix (a symmetric pool's twin) is resolved first by the compass heading prior
(:func:`navfilter.core.association.resolve_symmetric`); with no compass an ambiguous fix is
refused, never resolved by a silent guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navfilter.core.association import resolve_symmetric
from navfilter.core.state import DIM, Belief, State
from sonar.features import PoseFix, PoseHypothesis
from sonar.geometry import wrap_angle

__all__ = ["InitConfig", "InitialisationError", "belief_from_fix"]


class InitialisationError(ValueError):
    """A fix that cannot start the filter (no pose, ambiguous without a heading prior, bad
    values)."""


@dataclass(frozen=True)
class InitConfig:
    """Prior σ of the components a pose fix does not give (module docstring).

    Attributes
    ----------
    velocity_sigma_mps
        σ of each velocity component (m/s).
    heading_offset_sigma_rad
        σ of the compass offset when no compass reading is given (rad).
    compass_sigma_rad
        σ of a compass reading (rad).
    accel_bias_sigma_mps2
        σ of each accelerometer bias (m/s²).
    depth_sigma_m
        σ of the depth when no reading is given (m); a reading uses ``depth_reading_sigma_m``.
    depth_reading_sigma_m
        σ of a depth reading (m).
    """

    velocity_sigma_mps: float = 0.2
    heading_offset_sigma_rad: float = math.radians(20.0)
    compass_sigma_rad: float = math.radians(3.0)
    accel_bias_sigma_mps2: float = 0.05
    depth_sigma_m: float = 2.0
    depth_reading_sigma_m: float = 0.05


def belief_from_fix(
    fix: PoseFix | PoseHypothesis,
    t_ns: int,
    *,
    compass_yaw_rad: float | None = None,
    map_heading_rad: float = 0.0,
    depth_m: float | None = None,
    config: InitConfig = InitConfig(),  # noqa: B008 - frozen, immutable default
) -> Belief:
    """Belief at ``t_ns`` from a pose fix (module docstring).

    Parameters
    ----------
    fix
        A :class:`PoseFix` (its ambiguity is resolved with the compass) or a chosen
        :class:`PoseHypothesis`.
    t_ns
        Time of the belief (ns).
    compass_yaw_rad
        The autopilot's north-referenced yaw at ``t_ns``, if any.
    map_heading_rad
        Compass heading of map +x.
    depth_m
        A depth reading (m, positive down), if any.
    config
        Prior σ of the rest.

    Raises
    ------
    InitialisationError
        No pose, an ambiguous fix without a compass, or non-finite / non-SPD values.
    """
    if compass_yaw_rad is not None and not math.isfinite(compass_yaw_rad):
        compass_yaw_rad = None  # a NaN reading is no reading
    if depth_m is not None and not math.isfinite(depth_m):
        depth_m = None
    if isinstance(fix, PoseFix):
        if fix.best is None:
            raise InitialisationError(f"no pose fix: {fix.reason}")
        if fix.ambiguous and fix.alternatives:
            if compass_yaw_rad is None:
                raise InitialisationError(
                    f"ambiguous fix ({len(fix.alternatives)} alternative(s): "
                    f"{fix.reason}) and no compass to resolve it"
                )
            prior = float(wrap_angle(compass_yaw_rad - map_heading_rad))
            hyp: PoseHypothesis = resolve_symmetric(
                fix, prior, math.hypot(config.compass_sigma_rad, config.heading_offset_sigma_rad)
            )
        else:
            hyp = fix.best
    else:
        hyp = fix
    C = np.asarray(hyp.cov, dtype=np.float64)
    pose = np.array([hyp.x_m, hyp.y_m, hyp.yaw_rad], dtype=np.float64)
    if C.shape != (3, 3) or not (np.all(np.isfinite(C)) and np.all(np.isfinite(pose))):
        raise InitialisationError(f"pose fix has bad values: pose={pose.tolist()}, "
                                  f"cov={C.tolist()}")

    x = np.zeros(DIM)
    P = np.zeros((DIM, DIM))
    ip = [State.X, State.Y, State.YAW]
    x[ip] = pose
    P[np.ix_(ip, ip)] = 0.5 * (C + C.T)
    for i in (State.VX, State.VY):
        P[i, i] = config.velocity_sigma_mps**2
    for i in (State.BAX, State.BAY):
        P[i, i] = config.accel_bias_sigma_mps2**2
    if compass_yaw_rad is not None:
        x[State.HDG_OFF] = float(wrap_angle(compass_yaw_rad - pose[2] - map_heading_rad))
        P[State.HDG_OFF, State.HDG_OFF] = config.compass_sigma_rad**2 + C[2, 2]
        P[State.HDG_OFF, ip] = P[ip, State.HDG_OFF] = -C[2, :]
    else:
        P[State.HDG_OFF, State.HDG_OFF] = config.heading_offset_sigma_rad**2
    if depth_m is not None:
        x[State.Z] = depth_m
        P[State.Z, State.Z] = config.depth_reading_sigma_m**2
    else:
        P[State.Z, State.Z] = config.depth_sigma_m**2
    try:
        return Belief(int(t_ns), x, P)
    except ValueError as e:
        raise InitialisationError(f"initial belief from the fix is not valid: {e}") from e
