"""Named single-scan scenarios for the simulator: the paper's set-up and a few harder ones."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from navfilter.runtime.fixreport import Pose2
from sonar.geometry import SonarMount
from sonar.poolmap import PoolMap
from sonar.scan import Scan
from sonar.sim import SonarSimConfig, SonarSimulator, hovering_trajectory, static_trajectory


@dataclass(frozen=True)
class Scenario:
    """A pool, a still vehicle and the sonar settings of one simulated turn."""

    name: str
    pool: PoolMap
    truth: Pose2
    sim: SonarSimConfig = field(default_factory=SonarSimConfig)
    mount: SonarMount = field(default_factory=SonarMount)
    depth_m: float = 1.0

    def scan(self, seed: int, hover: bool = False) -> Scan:
        """One simulated full turn (400 pings of 1 grad), deterministic for ``seed``.

        ``hover``: the vehicle holds station imperfectly during the turn (5 cm and 1° RMS wander
        about the set pose, ``sonar.sim.hovering_trajectory``) instead of being still.
        """
        rng = np.random.default_rng(seed)
        sim = SonarSimulator(self.pool, self.sim, self.mount, rng=rng)
        t = self.truth
        traj = (hovering_trajectory(t.x_m, t.y_m, t.yaw_rad, self.depth_m, rng=rng) if hover
                else static_trajectory(t.x_m, t.y_m, t.yaw_rad, self.depth_m))
        return sim.turn(traj)


L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])

SCENARIOS: dict[str, Scenario] = {
    # The paper's Section 4: 25 x 7 m pool, vehicle at (21, 3), yaw 0, range 5 m.
    "paper": Scenario("paper", PoolMap.rectangle(25, 7), Pose2(21.0, 3.0, 0.0)),
    # The same pool and place, the vehicle turned 30° and the head mounted 90° right.
    "paper-yaw30": Scenario(
        "paper-yaw30",
        PoolMap.rectangle(25, 7),
        Pose2(21.0, 3.0, math.radians(30.0)),
        mount=SonarMount(mount_yaw_deg=90.0),
    ),
    # An L-shaped pool: no symmetry, a reflex corner in view.
    "l-pool": Scenario("l-pool", L_POOL, Pose2(7.0, 2.2, math.radians(-20.0))),
}
