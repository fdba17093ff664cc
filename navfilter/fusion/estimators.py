"""Adapters that give the EKF and the particle filter one interface for the pipeline's history.

The history (:mod:`navfilter.fusion.history`) needs to ``snapshot`` an estimator and ``restore``
it, to ``predict`` and ``update`` it and to read its mean pose cheaply. The two estimators differ
in what a snapshot is: the EKF's is its :class:`~navfilter.core.state.Belief` (a few hundred bytes,
taken after every entry); the particle filter's is its particle set and log-weights (360 kB for
5 000 particles, taken every ``snapshot_period``), restored by copying them back.

Observations the adapters accept:

* :class:`~navfilter.core.measurement.Measurement` — both estimators' ``update``;
* :class:`EchoPoints` — de-skewed per-beam echo points for the particle filter's likelihood
  field (``update_echoes``); the EKF does not use raw echoes and reports them as not applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from navfilter.core.ekf import EkfEstimator
from navfilter.core.measurement import Measurement, UpdateReport
from navfilter.core.motion import MotionInput
from navfilter.core.pf import ParticleEstimator
from navfilter.core.state import Belief, State

__all__ = ["Adapter", "EchoPoints", "EkfAdapter", "Observation", "PfAdapter", "adapter_for"]

_POSE = [State.X, State.Y, State.YAW]


@dataclass(frozen=True, eq=False)
class EchoPoints:
    """Per-beam echo points ``(M, 2)`` (m) in the body frame at ``t_ns`` (de-skewed to it)."""

    t_ns: int
    points_body_m: NDArray[np.float64]
    landmark_id: str = "echoes"


Observation = Measurement | EchoPoints


def _not_applied(obs: EchoPoints, reason: str) -> UpdateReport:
    return UpdateReport(obs.t_ns, obs.landmark_id, False, reason, np.zeros(0), np.zeros((0, 0)),
                        math.nan)


class EkfAdapter:
    """:class:`~navfilter.core.ekf.EkfEstimator` for the history.

    ``restore`` goes through the estimator's ``reset`` (the only way to set its belief), so the
    estimator's own ``resets`` counter also counts history restores; the pipeline keeps the count
    of true re-initialisations itself.
    """

    kind = "ekf"

    def __init__(self, estimator: EkfEstimator) -> None:
        self.estimator = estimator

    @property
    def t_ns(self) -> int:
        return self.estimator.t_ns

    def predict(self, u: MotionInput, t_ns: int) -> None:
        self.estimator.predict(u, t_ns)

    def update(self, obs: Observation) -> UpdateReport:
        if isinstance(obs, EchoPoints):
            return _not_applied(obs, "the EKF does not use raw echoes")
        return self.estimator.update(obs)

    def snapshot(self) -> Belief:
        return self.estimator.belief

    def restore(self, snapshot: Any) -> None:
        self.estimator.reset(snapshot)

    def set_belief(self, belief: Belief) -> None:
        self.estimator.reset(belief)

    def pose(self) -> NDArray[np.float64]:
        return np.array(self.estimator.belief.x[_POSE])

    def belief(self) -> Belief:
        return self.estimator.belief


class PfAdapter:
    """:class:`~navfilter.core.pf.ParticleEstimator` for the history (snapshots are the cloud)."""

    kind = "pf"

    def __init__(self, estimator: ParticleEstimator) -> None:
        self.estimator = estimator

    @property
    def t_ns(self) -> int:
        return self.estimator.t_ns

    def predict(self, u: MotionInput, t_ns: int) -> None:
        # propagate: predict without forming the belief (a weighted covariance of the cloud,
        # a third of the pipeline's particle-filter time when formed at every step).
        self.estimator.propagate(u, t_ns)

    def update(self, obs: Observation) -> UpdateReport:
        if isinstance(obs, EchoPoints):
            return self.estimator.update_echoes(obs.points_body_m, obs.t_ns)
        return self.estimator.update(obs)

    def snapshot(self) -> Any:
        return self.estimator.snapshot()

    def restore(self, snapshot: Any) -> None:
        self.estimator.restore(snapshot)

    def set_belief(self, belief: Belief) -> None:
        self.estimator.reset(belief)

    def pose(self) -> NDArray[np.float64]:
        """Weighted mean ``(x, y, yaw)`` (circular yaw), without the full covariance."""
        return self.estimator.mean_pose()

    def belief(self) -> Belief:
        return self.estimator.belief


Adapter = EkfAdapter | PfAdapter


def adapter_for(estimator: Any) -> Adapter:
    """The adapter of an estimator instance (EKF or particle filter)."""
    if isinstance(estimator, EkfEstimator):
        return EkfAdapter(estimator)
    if isinstance(estimator, ParticleEstimator):
        return PfAdapter(estimator)
    raise TypeError(f"no pipeline adapter for {type(estimator).__name__}")
