"""The navigation pipeline: sensor events in time order → estimator → estimates and reports.

Events
------
:class:`imu.decode.AttitudeSample`, :class:`imu.decode.ImuSample`, :class:`imu.decode.DepthSample`,
:class:`sonar.ping.Ping` and ready-made :class:`navfilter.core.measurement.Measurement`\\ s, each
with its integer ``t_ns``. ``step(event)`` takes one (live); ``run(events)`` a whole stream
(replay, simulation, tuning) and flushes at the end.

Time order
----------
Events wait in a small reorder buffer (``reorder_window_s``) and are processed in ``t_ns`` order,
so the jitter between the autopilot's streams and the sonar costs nothing. An event older than the
last processed one is *late*: a measurement (compass, depth, a Measurement) is applied at its own
time by rewinding the history (:mod:`navfilter.fusion.history`); late inputs and pings are dropped;
all are counted. Events more than ``max_time_jump_s`` ahead of the newest are dropped as a bad
clock (counted), unless ``time_jump_accept`` of them come in a row (the clock really moved: the
pipeline then restarts, counted as a reset).

Per event (in order)
--------------------
1. Inputs. An IMU sample with the latest roll/pitch gives the motion input
   (:func:`navfilter.core.motion.motion_input_from`, the heading rate from the gyro through
   :func:`~navfilter.core.motion.euler_yaw_rate`); without an IMU stream the ATTITUDE rates give
   the heading rate with zero acceleration. The input is held until the next one, at most
   ``max_input_hold_s`` (then zero: a stale acceleration must not integrate through a gap).
   With ``input_midpoint`` an IMU input is held at the interval's midpoint extrapolated from the
   last two samples, ``u_k + (u_k − u_{k−1}) / 2``: held at ``u_k`` itself (a zero-order hold)
   the rate loses ``½ ψ̈ Δt²`` per step while a turn starts, so the yaw lags ``ψ̇ Δt / 2`` (10 ms
   at 50 Hz) for as long as the turn lasts. Summed over the steps the extrapolation adds only
   ``(u_k − u_0) Δt / 2``, so the integrated noise is the zero-order hold's.
   Inputs that are not finite or absurd (``max_accel_mps2``, ``max_yaw_rate_rad_s``) are dropped
   and counted.
2. Measurements at the event's time: the compass (ATTITUDE yaw, every ``compass_period_s``), the
   depth (every ``depth_period_s``), an external Measurement.
3. The estimator predicts to the event's time with the mean input since the last history entry and
   applies the measurements; a history entry is recorded (every event for the EKF; every
   ``predict_period_s`` or at a measurement for the particle filter, whose predict is costly).
4. Pings go to a :class:`~navfilter.fusion.deskew.SectorCutter` (non-overlapping sectors of
   ``sector_grad``, cut at fixed head angles). Three ways to use them:

   * EKF, ``ekf_sonar = "walls"`` (the extractor path): each sector is de-skewed with the
     estimator's own pose track relative to its middle ping (``deskew_reference``), the extractor
     runs ("robust": :func:`sonar.lines.extract_features`; "paper":
     :func:`sonar.paper.paper_features` on the de-skewed points); robust walls are refitted on
     their inliers below ``max_incidence_rad`` (grazing echoes are short), stamped with the
     reference time and associated to the map (:func:`navfilter.core.association.associate`,
     chi-square gates and joint compatibility) *inside* the history's rewind, against the belief
     at that time. Each wall is a :class:`~navfilter.fusion.features.DeskewedWall`: its
     sensitivity to the de-skew's velocity is part of the model, so the update corrects the
     velocity too and the gate allows for its uncertainty. That model is linear; when the update
     would move the velocity by more than it can follow (``deskew_relinearise_m``), the sector
     is de-skewed again with the updated velocity, refitted and re-associated before it is
     applied (``deskew_iterations``, Gauss–Newton on the de-skew).
   * EKF, ``ekf_sonar = "echoes"``: every ``echo_stride``-th ping's first strong return
     (:func:`sonar.lines.detect_ping`) is matched to the wall the map predicts along its beam
     (ray cast from the predicted pose; the range must agree within ``echo_gate_m`` plus 3σ of
     the position along the beam) and applied at the ping's own time as an
     :class:`~navfilter.fusion.features.EchoOnWall` (nothing to de-skew). Sectors then serve the
     single-shot fixes only.
   * Particle filter: the de-skewed per-beam echoes of each (small) sector, at the completing
     ping's time (:class:`~navfilter.fusion.estimators.EchoPoints`), instead of or besides the
     walls (``pf_sonar``).

   Before any of them (the fixes apart, which have no pose yet), every detected range the map
   explains, i.e. within ``echo_range_gate_m`` of the ray cast from the estimated pose at its
   ping, is freed of the leading edge's incidence bias
   (:func:`sonar.lines.incidence_corrected_range_m`, ``echo_normal_bias_m``,
   ``echo_shortening_m``, ``echo_shortening_full_range_m``, the incidence from that ray cast).

Initialisation and re-initialisation
------------------------------------
The pipeline starts at the first ATTITUDE sample. The EKF starts from a vague belief (pool centre,
the compass heading) that dead-reckons the relative motion for de-skewing; once ``fix_min_grad``
of pings are in, every sector tries a single-shot fix (:func:`sonar.posefix.pose_fix` on the last
``fix_window_grad`` of de-skewed pings, the compass as the heading prior that resolves the
rectangle's 180° twin) and the first fix initialises the belief
(:func:`navfilter.core.initialisation.belief_from_fix`). The particle filter starts with a global
initialisation over the pool (``pf_init = "global"``) or from the first fix (``"fix"``).

The pipeline is *lost* when, for longer than ``lost_after_s``, sectors that had features produced
no accepted update or a mean NIS per degree of freedom above ``lost_nis_per_dof`` (EKF), or the
echoes' per-point likelihood stayed below ``pf_lost_quality`` (particle filter), or the speed
estimate exceeded ``max_speed_mps``. Lost, it re-initialises from a fix on the pings since it was
last doing well (EKF) or globally (particle filter); each is counted in ``counters.resets``.

Outputs
-------
Per processed event (at most every ``output_period_s``, and only at history entries):
:class:`StepOutput` with the belief at the event's time, the update reports and whether the
pipeline has a fix. :attr:`NavigationPipeline.counters` counts everything dropped, rejected,
re-done or reset. Nothing here raises on bad data.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from imu.buffer import AttitudeHistory
from imu.decode import AttitudeSample, DepthSample, ImuSample
from navfilter.core.association import (
    AssociationConfig,
    associate,
    map_landmarks,
    resolve_symmetric,
)
from navfilter.core.ekf import EkfEstimator
from navfilter.core.gating import chi2_gate
from navfilter.core.initialisation import InitConfig, InitialisationError, belief_from_fix
from navfilter.core.likelihood import LikelihoodField, segment_distance_m
from navfilter.core.measurement import Measurement, UpdateReport, WallLine
from navfilter.core.motion import (
    ImuDrivenPlanar,
    ImuMotionNoise,
    MotionInput,
    euler_yaw_rate,
    levelled_accel,
)
from navfilter.core.pf import ParticleEstimator
from navfilter.core.state import DIM, Belief, State
from navfilter.fusion.deskew import (
    PoseTrack,
    SectorCutter,
    deskew_body_velocity,
    deskew_velocity,
    wall_inliers,
    wall_velocity_sensitivity,
)
from navfilter.fusion.estimators import Adapter, EchoPoints, PfAdapter, adapter_for
from navfilter.fusion.features import (
    DeskewedWall,
    EchoOnWall,
    PoseObservation,
    compass_measurement,
    depth_measurement,
    inflate_extraction,
    motion_floors,
    stamp_extraction,
)
from navfilter.fusion.gyrobias import GyroBiasConfig, GyroBiasTracker
from navfilter.fusion.history import History, HistoryEntry, InputAccumulator
from sonar.errors import SonarError
from sonar.features import Extraction, PoseFix, WallFeature
from sonar.geometry import GRAD_PER_TURN, SonarMount, rotation, sample_ranges_m, wrap_angle
from sonar.lines import (
    LineConfig,
    detect_ping,
    detect_scan,
    extract_features,
    fit_line_tls,
    incidence_corrected_range_m,
)
from sonar.paper import PaperConfig, paper_features, paper_points
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.posefix import PoseFixConfig, pose_fix
from sonar.scan import Scan

__all__ = [
    "NavigationPipeline",
    "PipelineConfig",
    "PipelineCounters",
    "RunResult",
    "StepOutput",
]

NS = 1_000_000_000
Event = AttitudeSample | ImuSample | DepthSample | Ping | Measurement


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of :class:`NavigationPipeline` (module docstring; units in the names).

    The defaults suit an EKF with the scenarios' Ping360 set-up (15 m range, 2 grad steps: hence
    ``LineConfig(max_gap_m=1.5, min_inliers=7)``, whose 0.6 m default gap splits walls seen at
    10 m with one missed ping, and 7 points keep the far end wall, 14 m away, which shows about 9
    echoes inside the 15 m range and is the only along-pool information on long legs);
    :meth:`for_particle_filter` gives the particle filter's.

    Groups (see the module docstring for how each is used): the map and the sonar's mount and
    extractor settings; sectors and de-skew (``sector_grad``, ``deskew_reference``,
    ``max_incidence_rad``, ``min_refit_points``, the noise floors ``wall_sigma_m``,
    ``wall_sigma_rad``, ``corner_sigma_m`` and the along-wall floor ``wall_end_sigma_m`` added to
    the extractor's covariances, the detected ranges' incidence correction
    ``echo_normal_bias_m``, ``echo_shortening_m``, ``echo_shortening_full_range_m`` and
    ``echo_range_gate_m``); single-shot fixes (``fix_window_grad`` of pings, at least
    ``fix_min_grad``, covariance floors ``fix_sigma_m``, ``fix_sigma_rad``,
    ``fix_wall_end_sigma_m`` and, before the first fix, the blur of a vehicle moving up to
    ``fix_speed_mps`` during the window); the autopilot measurements (periods, ``σ``,
    ``heading_offset_sigma_rad`` the prior on the compass offset); time handling (reorder window,
    history and pose-track lengths, input hold and ``input_midpoint``, predict/snapshot/output
    periods, time jumps);
    plausibility and health (input and speed limits, when the pipeline is lost); the EKF's echo
    mode and the particle filter's options.
    """

    pool: PoolMap
    mount: SonarMount = field(default_factory=SonarMount)
    map_heading_rad: float = 0.0
    extractor: Literal["robust", "paper"] = "robust"
    lines: LineConfig = field(default_factory=lambda: LineConfig(max_gap_m=1.5, min_inliers=7))
    paper: PaperConfig = field(default_factory=PaperConfig)
    posefix: PoseFixConfig = field(default_factory=PoseFixConfig)
    # The association's χ² gate at 0.9999, not 0.997: with the walls' noise no longer padded by
    # the floors, a turn's few centimetres of dead-reckoning error left a y wall of the L-pool out
    # of the 0.997 gate and the estimate drifted 0.75 m before the next one came in (seed 14).
    association: AssociationConfig = field(
        default_factory=lambda: AssociationConfig(gate_probability=0.9999))
    init: InitConfig = field(default_factory=lambda: InitConfig(velocity_sigma_mps=0.3))
    speed_of_sound_m_s: float = 1500.0
    # Sonar sectors and de-skew.
    sector_grad: int = 100
    deskew_reference: Literal["mid", "end"] = "mid"
    fix_window_grad: int = 400
    fix_min_grad: int = 200
    fix_sigma_m: float = 0.05
    fix_speed_mps: float = 0.3
    fix_sigma_rad: float = math.radians(2.0)
    max_incidence_rad: float = math.radians(60.0)
    min_refit_points: int = 7
    # The leading edge's range bias, +b₀ at normal incidence and −a·tan(i) beyond (the beam's near
    # edge meets an oblique wall first), undone on the echoes the map explains within
    # echo_range_gate_m (sonar.lines.incidence_corrected_range_m). Fitted on the simulator
    # (15 702 echoes of 11 runs, robust least squares): b₀ 1.56 cm, a 4.46 cm, full from 2 m; a
    # real head's depends on its beam and the detector: measure it. Zeros turn it off. The bias
    # tilted the walls seen obliquely, most in the small L-pool: its yaw error had a mean of
    # +0.165° (EKF) and +0.120° (PF) against σ 0.12°; corrected +0.09° / +0.04° (8 seeds each,
    # with the floors below: steady RMSE EKF 0.066 → 0.052 m, PF 0.034 → 0.027 m).
    echo_normal_bias_m: float = 0.0156
    echo_shortening_m: float = 0.0446
    echo_shortening_full_range_m: float = 2.0
    echo_range_gate_m: float = 0.3
    # What the TLS covariance does not see: what is left of the echo range bias after the
    # correction above and the de-skew's error. Its common part moves the wall: wall_sigma_m,
    # 3 cm. Its part that varies along the wall is correlated from echo to echo, so the fit does
    # not average it down with the number of points: it is modelled as independent normal offsets
    # of σ wall_end_sigma_m at the wall's two ends, so the angle's floor √2 σ / L falls with the
    # wall's length L (inflate_extraction). 1 cm since the incidence correction (2 cm before,
    # when a wall seen from 0 to 60° had 3–5 cm between its ends); steady NEES without the
    # correction → with it at 2 cm → at 1 cm (and wall_end_rest_sigma_m 5 mm): lawnmower 2.10 →
    # 1.94 → 2.68, L-pool 3.17 → 1.80 → 2.46 (8 seeds, then 20 at 1 cm). Over
    # 6 seeds of the 25 × 7 m lawnmower the true angle error of walls under 2 m away was 1.2° but
    # 0.2–0.4° beyond 4 m, which one uniform floor (0.8°) could not describe. wall_sigma_rad is
    # what is left for a long wall: 0.5°, not the 0.2° the long walls show, because right after a
    # moving vehicle's first fix the heading is still off by degrees and at 0.3° one lawnmower
    # seed in 20 lost itself and reset.
    wall_sigma_m: float = 0.03
    wall_sigma_rad: float = math.radians(0.5)
    corner_sigma_m: float = 0.03
    wall_end_sigma_m: float = 0.01
    # The kinematic first fix's walls keep the 2 cm: its echoes are not corrected (no pose yet to
    # take incidences from) and it is taken on the move. With 1.2 cm there the L-pool's seed 11
    # fixed 9° off in a 14°/s turn at 14 s and was lost until a reset at 45 s.
    fix_wall_end_sigma_m: float = 0.02
    # Those are the floors while the velocity is uncertain (σ_v ≥ floor_settled_velocity_sigma_mps):
    # measured against the truth after 30 s the walls are far better (still: d 0.016 m rms,
    # angle 0.22°; lawnmower: 0.011 m, 0.83°) and the EKF's NEES was 0.8–1.3 against its band
    # [2.02, 4.16]. Below it wall_sigma_m shrinks with σ_v, wall_sigma_rad too down to
    # floor_min_angle_scale of itself, and the along-wall floor follows the motion the de-skew
    # undoes: wall_end_rest_sigma_m still, wall_end_sigma_m at floor_speed_mps or
    # floor_rate_rad_s (features.motion_floors). Without the motion term the figure-eight in the
    # L-pool (up to 14.5°/s) had NEES 4.4–4.5; with whole floors until σ_v is known, no run lost.
    # 0 turns it off (constant floors). 20 seeds each (bench/navigation.py), NEES before →
    # after: static 0.90 → 2.17, lawnmower 1.34 → 2.34, L-pool 2.29 → 3.91, kidnap 0.79 → 3.92.
    # wall_end_rest_sigma_m 7 → 5 mm with the incidence correction (20 seeds: static NEES 2.26 →
    # 2.44, kidnap 2.10 → 2.28; the lower bound is 2.02).
    floor_settled_velocity_sigma_mps: float = 0.2
    floor_min_angle_scale: float = 0.2
    wall_end_rest_sigma_m: float = 0.005
    floor_speed_mps: float = 0.3
    floor_rate_rad_s: float = math.radians(10.0)
    # Autopilot measurements.
    compass_period_s: float = 0.2
    compass_sigma_rad: float = math.radians(0.5)
    heading_offset_sigma_rad: float = math.radians(5.0)
    depth_period_s: float = 1.0
    depth_sigma_m: float = 0.02
    gate_probability: float = 0.997
    # Time handling.
    reorder_window_s: float = 0.05
    history_s: float = 6.0
    track_s: float = 15.0
    max_input_hold_s: float = 0.5
    # Measured on 20 seeds (bench EKF): the yaw's mean error in the lawnmower's 10–20 °/s turns
    # −0.151° → −0.065°; the L-pool's yaw (error/σ)² 2.70 → 1.85 and NEES 3.91 → 3.05 (4.09 →
    # 3.14 on seeds 20–39); RMSE unchanged.
    input_midpoint: bool = True
    predict_period_s: float = 0.0
    snapshot_period_s: float = 0.0
    output_period_s: float = 0.0
    max_time_jump_s: float = 60.0
    time_jump_accept: int = 50
    # Plausibility and health.
    max_accel_mps2: float = 20.0
    max_yaw_rate_rad_s: float = 5.0
    max_speed_mps: float = 1.5
    max_speed_sigmas: float = 3.0
    # Lost when the position σ exceeds lost_sigma_m or the estimate lies more than
    # lost_outside_m outside the pool (the particle filter once its cloud has converged).
    lost_sigma_m: float = 10.0
    lost_outside_m: float = 1.0
    # De-skewed walls: keep only the velocity across the matched map wall in G (see _associate).
    wall_normal_velocity_only: bool = True
    # Relinearised de-skew (an iterated EKF on the de-skew, see _relinearised): while a sector's
    # update would move the velocity enough to shift its end pings by more than
    # deskew_relinearise_m, the sector is de-skewed again with that velocity and refitted, up to
    # deskew_iterations times. 20 seeds each: L-pool steady RMSE 0.213 → 0.067 m (RMSE/PCRLB
    # 4.06 → 1.28, resets 7 → 3), static 0.097 → 0.089 m, lawnmower 0.098 → 0.097 m.
    deskew_iterations: int = 2
    deskew_relinearise_m: float = 0.05
    lost_after_s: float = 6.0
    lost_nis_per_dof: float = 6.0
    # The EKF's first fix: a pose update of the dead-reckoned vague belief (keeps velocity, biases
    # and their correlations) instead of a fresh belief that keeps the velocity only.
    first_fix_update: bool = True
    # How the first fix treats the motion during its window: "rotation" de-skews the rotation
    # only and keeps the dead-reckoned velocity; "kinematic" also de-skews the accelerations the
    # IMU measured and applies the window's walls at their own times (velocity-coupled, on the
    # map walls the fix matched) to the dead-reckoned start, so that the velocity comes from the
    # walls; it re-de-skews fix_iterations times with that velocity and fixes again, and needs
    # fix_min_walls map walls (else "rotation"). fix_motion_reinit: also when re-initialising
    # (20 L-pool seeds: worse, look-alike fixes on the whole window). The default since the
    # relinearised de-skew (deskew_iterations); 20 seeds each (bench/navigation.py, "EKFr" is the
    # rotation fix), steady RMSE rotation → kinematic: lawnmower 0.097 → 0.091 m (resets 3 → 0),
    # static 0.089 → 0.092 m (p95 0.179 → 0.194), L-pool 0.067 both, kidnap 0.068 both; the
    # bundled demo logs 0.71 → 0.18 m (lawnmower: their 40 s begin with a moving first fix).
    # Its first fix knows the along-pool velocity to ~0.2 m/s, so the position σ grows past
    # output.max_sigma_m before the next end wall; the run config's converged_sigma_m (0.25)
    # starts sending after that wall, as the rotation fix did (tests/test_live_e2e.py).
    # Before the relinearised de-skew it failed tests/test_navigation.py's static run (0.28 m
    # from 15 s against 0.2): seed 0's walls put vx 0.20 ± 0.14 m/s (1.4σ) on the still vehicle
    # and x 0.4 m off at t_ref, and the along-pool x is seen again only ~10 s later. Tried and
    # dropped then: keeping the walls' velocity only along the directions they constrain, and
    # inflating each wall's R along the others (static 20 seeds 0.102 → 0.109 m).
    fix_motion: Literal["rotation", "kinematic"] = "kinematic"
    fix_iterations: int = 2
    fix_min_walls: int = 3
    fix_motion_reinit: bool = False
    # EKF sonar updates: "walls" (sector walls, velocity-coupled) or "echoes" (each ping's echo
    # on the wall the map predicts, at the ping's own time; every echo_stride-th ping).
    ekf_sonar: Literal["walls", "echoes"] = "walls"
    echo_stride: int = 1
    echo_sigma_m: float = 0.03
    echo_gate_m: float = 0.5
    # Gyro heading-rate bias tracked against the compass heading and removed from the input
    # (navfilter.fusion.gyrobias); None: the raw rate.
    gyro_bias: GyroBiasConfig | None = field(default_factory=GyroBiasConfig)
    # Particle filter.
    pf_sonar: Literal["echoes", "walls", "both"] = "echoes"
    pf_init: Literal["global", "fix"] = "global"
    pf_fixed_sigma_m: float = 0.3
    pf_unfixed_sigma_m: float = 0.6
    pf_lost_quality: float = 0.3
    pf_velocity_sigma_mps: float = 0.05
    # The likelihood that weighs a calm cloud's echoes (navfilter.core.pf, "Tracking
    # likelihood"): σ_hit (m; the simulated echoes' core spread about the walls at the true pose
    # is 0.027 m; a real sonar's may be wider: measure it) and tempering. 0: AMCL's field always.
    # 2 cm since the incidence correction (3 cm before; 8 seeds, steady NEES at 3 → 2 cm: L-pool
    # 1.89 → 2.33, lawnmower 2.33 → 2.90; kidnap back within 2 turns 20/20 at 2 cm).
    pf_tracking_sigma_m: float = 0.02
    pf_tracking_k: float = 3.0
    # A prior pose (the run config's [initial]); None: global localization.
    initial_xy_m: tuple[float, float] | None = None
    initial_sigma_m: float = 1.0
    initial_yaw_rad: float | None = None
    initial_yaw_sigma_rad: float = math.radians(10.0)

    def __post_init__(self) -> None:
        positive = ("compass_period_s", "compass_sigma_rad", "depth_sigma_m", "history_s",
                    "track_s", "max_input_hold_s", "max_time_jump_s", "max_accel_mps2",
                    "max_yaw_rate_rad_s", "max_speed_mps", "lost_after_s", "lost_nis_per_dof",
                    "pf_fixed_sigma_m", "pf_unfixed_sigma_m", "speed_of_sound_m_s",
                    "heading_offset_sigma_rad", "initial_sigma_m", "initial_yaw_sigma_rad",
                    "floor_speed_mps", "floor_rate_rad_s", "echo_shortening_full_range_m",
                    "echo_range_gate_m")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"PipelineConfig.{name} must be positive and finite, got {v!r}")
        non_negative = ("reorder_window_s", "predict_period_s", "snapshot_period_s",
                        "output_period_s", "depth_period_s", "wall_sigma_m", "wall_sigma_rad",
                        "corner_sigma_m", "wall_end_sigma_m", "fix_wall_end_sigma_m",
                        "pf_lost_quality", "pf_velocity_sigma_mps",
                        "pf_tracking_sigma_m",
                        "floor_settled_velocity_sigma_mps", "floor_min_angle_scale",
                        "wall_end_rest_sigma_m",
                        "fix_sigma_m", "fix_sigma_rad", "fix_speed_mps", "deskew_relinearise_m",
                        "echo_shortening_m")
        for name in non_negative:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PipelineConfig.{name} must be ≥ 0 and finite, got {v!r}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"PipelineConfig.gate_probability must be in (0, 1), got "
                             f"{self.gate_probability!r}")
        if not 1 <= self.fix_min_grad <= self.fix_window_grad:
            raise ValueError(f"need 1 ≤ fix_min_grad ≤ fix_window_grad, got {self.fix_min_grad}, "
                             f"{self.fix_window_grad}")
        if self.extractor not in ("robust", "paper"):
            raise ValueError(f"PipelineConfig.extractor must be 'robust' or 'paper', got "
                             f"{self.extractor!r}")
        if self.deskew_reference not in ("mid", "end"):
            raise ValueError(f"PipelineConfig.deskew_reference must be 'mid' or 'end', got "
                             f"{self.deskew_reference!r}")
        if self.history_s < self.reorder_window_s:
            raise ValueError("PipelineConfig.history_s must cover reorder_window_s")
        if self.ekf_sonar not in ("walls", "echoes"):
            raise ValueError(f"PipelineConfig.ekf_sonar must be 'walls' or 'echoes', got "
                             f"{self.ekf_sonar!r}")
        if self.echo_stride < 1 or not (self.echo_sigma_m > 0 and self.echo_gate_m > 0):
            raise ValueError(f"need echo_stride ≥ 1, echo_sigma_m > 0, echo_gate_m > 0; got "
                             f"{self.echo_stride!r}, {self.echo_sigma_m!r}, {self.echo_gate_m!r}")
        if not (isinstance(self.deskew_iterations, int) and self.deskew_iterations >= 0):
            raise ValueError(f"PipelineConfig.deskew_iterations must be an integer ≥ 0, got "
                             f"{self.deskew_iterations!r}")
        if self.fix_motion not in ("rotation", "kinematic") or self.fix_iterations < 0:
            raise ValueError(f"need fix_motion 'rotation' or 'kinematic' and fix_iterations ≥ 0, "
                             f"got {self.fix_motion!r}, {self.fix_iterations!r}")
        if not math.isfinite(self.echo_normal_bias_m):
            raise ValueError(f"PipelineConfig.echo_normal_bias_m must be finite, got "
                             f"{self.echo_normal_bias_m!r}")
        if self.time_jump_accept < 1:
            raise ValueError(f"time_jump_accept must be ≥ 1, got {self.time_jump_accept!r}")
        if not (math.isfinite(self.pf_tracking_k) and self.pf_tracking_k >= 1):
            raise ValueError(f"PipelineConfig.pf_tracking_k must be ≥ 1, got {self.pf_tracking_k!r}")
        if 0 < self.pf_tracking_sigma_m < 0.01:  # its grid is σ / 2
            raise ValueError(f"PipelineConfig.pf_tracking_sigma_m must be 0 (off) or ≥ 0.01 m, got "
                             f"{self.pf_tracking_sigma_m!r}")

    @staticmethod
    def for_particle_filter(pool: PoolMap, **kw: Any) -> PipelineConfig:
        """Particle-filter defaults: small sectors (20 grad, about 0.5 s) so that the echoes
        constrain the velocity often (a cloud that waits seconds between scans loses it),
        batched predictions (0.25 s), compass and depth at 1 Hz (each update costs a weighted
        mean and covariance of the cloud), snapshots every 0.5 s, de-skew to the completing ping
        (the echoes then need no rewind), outputs every 0.25 s."""
        base: dict[str, Any] = dict(predict_period_s=0.25, snapshot_period_s=0.5,
                                    deskew_reference="end", output_period_s=0.25,
                                    sector_grad=20, compass_period_s=1.0, depth_period_s=1.0)
        base.update(kw)
        return PipelineConfig(pool, **base)


@dataclass
class PipelineCounters:
    """What the pipeline dropped, rejected, re-did or reset (module docstring)."""

    events: int = 0
    unknown: int = 0
    nonfinite: int = 0
    before_start: int = 0
    late: int = 0
    late_applied: int = 0
    time_jumps: int = 0
    replays: int = 0
    absurd_input: int = 0
    input_gaps: int = 0
    pings_dropped: int = 0
    sectors: int = 0
    sectors_no_features: int = 0
    sonar_errors: int = 0
    walls_dropped: int = 0
    features_rejected: int = 0
    updates_accepted: int = 0
    updates_rejected: int = 0
    fix_attempts: int = 0
    fix_failures: int = 0
    initialisations: int = 0
    resets: int = 0
    lost: int = 0
    relinearised: int = 0
    absurd_velocity: int = 0
    implausible_position: int = 0
    invalid_belief: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


@dataclass(frozen=True, eq=False)
class StepOutput:
    """The estimate at ``t_ns`` and the update reports since the previous output.

    ``fixed``: the pipeline has a position fix and is not lost (EKF: initialised from a fix;
    particle filter: its cloud's position σ has come below ``pf_fixed_sigma_m`` since its last
    global initialisation).
    """

    t_ns: int
    belief: Belief
    reports: tuple[UpdateReport, ...]
    fixed: bool


@dataclass(frozen=True, eq=False)
class RunResult:
    """A whole run: the outputs stacked, all reports, the counters."""

    t_ns: NDArray[np.int64]
    x: NDArray[np.float64]
    P: NDArray[np.float64]
    fixed: NDArray[np.bool_]
    reports: tuple[UpdateReport, ...]
    counters: dict[str, int]
    first_fix_t_ns: int | None

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


_V = [State.VX, State.VY]


@dataclass(frozen=True, eq=False)
class _Sensitivity:
    """The de-skew velocity ``v0`` (map frame) and each wall's ``G = ∂(d, α)/∂v`` (or None)."""

    v0_mps: NDArray[np.float64]
    G: tuple[NDArray[np.float64] | None, ...]


def _finite(*v: float) -> bool:
    return all(map(math.isfinite, v))


_EVENT_TYPES = (AttitudeSample, ImuSample, DepthSample, Ping, Measurement)
"""What :meth:`NavigationPipeline.step` takes."""


class _TrackRebuilder:
    """Rewrites the pose track from the entries a history replay re-records (time order)."""

    def __init__(self, track: PoseTrack) -> None:
        self.track = track
        self.first = True

    def __call__(self, e: HistoryEntry) -> None:
        if self.first:
            self.track.truncate_after(e.t_ns - 1)
            self.first = False
        self.track.append(e.t_ns, e.pose)


class NavigationPipeline:
    """Time-ordered fusion of autopilot samples and sonar pings (module docstring).

    Parameters
    ----------
    config
        Settings.
    estimator
        An :class:`~navfilter.core.ekf.EkfEstimator` or
        :class:`~navfilter.core.pf.ParticleEstimator` (its initial belief is replaced when the
        pipeline starts).
    """

    def __init__(self, config: PipelineConfig, estimator: Any) -> None:
        self.config = config
        self.adapter: Adapter = adapter_for(estimator)
        self.estimator = estimator
        self.is_pf = isinstance(self.adapter, PfAdapter)
        self._echo_mode = not self.is_pf and config.ekf_sonar == "echoes"
        self._landmarks = map_landmarks(config.pool)
        self._n_walls = len(config.pool.walls)
        self.counters = PipelineCounters()
        c = config
        self._gate1 = chi2_gate(1, c.gate_probability)
        self._history = History(round(c.history_s * NS), round(c.snapshot_period_s * NS))
        self._track = PoseTrack()
        self._cutter = SectorCutter(c.sector_grad, min_pings=3)
        self._attitudes = AttitudeHistory(max(round(c.track_s * NS), 1))
        self._queue: list[tuple[int, int, Any]] = []
        self._window_ns = round(c.reorder_window_s * NS)
        self._jump_ns = c.max_time_jump_s * NS
        self._predict_ns = c.predict_period_s * NS  # 0: every event is due
        self._track_ns = round(c.track_s * NS)
        self._seq = itertools.count()
        self._front_ns: int | None = None
        self._newest_ns: int | None = None
        self._jump_run = 0
        self._gyro_bias = GyroBiasTracker(c.gyro_bias) if c.gyro_bias is not None else None
        self._reset_state()
        self.first_fix_t_ns: int | None = None
        self.extractions: collections.deque[tuple[int, Extraction]] = collections.deque(maxlen=16)
        """The latest sectors' features ``(t_ref_ns, Extraction)``, body frame, for a caller to
        record (it may pop them); only the newest 16 are kept."""

    @classmethod
    def with_ekf(cls, config: PipelineConfig, noise: ImuMotionNoise | None = None
                 ) -> NavigationPipeline:
        """A pipeline around a fresh :class:`~navfilter.core.ekf.EkfEstimator` (its placeholder
        belief is replaced when the pipeline starts)."""
        placeholder = Belief(0, np.zeros(DIM), np.eye(DIM))
        return cls(config, EkfEstimator(ImuDrivenPlanar(noise), placeholder))

    @classmethod
    def with_particle_filter(
        cls, config: PipelineConfig, n_particles: int, rng: np.random.Generator,
        noise: ImuMotionNoise | None = None, *, range_m: float = 15.0,
        tempering_k: float = 2.0, z_wide: float = 0.05, sigma_wide_m: float = 1.0,
        **pf_kw: Any,
    ) -> NavigationPipeline:
        """A pipeline around a fresh :class:`~navfilter.core.pf.ParticleEstimator` with a
        likelihood field of the config's pool over ``range_m`` (``tempering_k``: neighbouring
        echoes share their errors, so their log-likelihoods are tempered; ``z_wide``,
        ``sigma_wide_m``: the field's wide hit term, which brings back a cloud that has drifted
        metres along the pool between two sightings of an end wall: without it, with the motion
        noise derived from the sensors, a still vehicle's cloud ran off at up to 2 m/s, kidnap
        seed 10 never recovered and a static run was lost, of 20 seeds each). The config's
        ``pf_tracking_sigma_m`` and ``pf_tracking_k`` make the tracking field (grid ``σ / 2``)
        that weighs a calm cloud's echoes with the information they carry
        (:mod:`navfilter.core.pf`, "Tracking likelihood")."""
        field = LikelihoodField(config.pool, max_range_m=range_m, tempering_k=tempering_k,
                                z_wide=z_wide, sigma_wide_m=sigma_wide_m)
        sigma = config.pf_tracking_sigma_m
        if sigma > 0:
            pf_kw.setdefault("tracking_field", LikelihoodField(
                config.pool, resolution_m=min(field.resolution_m, sigma / 2.0), sigma_hit_m=sigma,
                max_range_m=range_m, tempering_k=config.pf_tracking_k, z_wide=z_wide,
                sigma_wide_m=sigma_wide_m))
        est = ParticleEstimator(ImuDrivenPlanar(noise), n_particles, rng, field, **pf_kw)
        return cls(config, est)

    def _reset_state(self) -> None:
        c = self.config
        self._started = False
        self._fixed = False
        self._acc_hold_ns = round(c.max_input_hold_s * NS)
        self._acc = InputAccumulator(0, self._acc_hold_ns)
        self._att: AttitudeSample | None = None
        self._last_imu_ns: int | None = None
        self._prev_in: tuple[int, float, float, float] | None = None
        self._last_compass_ns: int | None = None
        self._last_depth_ns: int | None = None
        self._last_depth_m: float | None = None
        self._last_output_ns: int | None = None
        self._pending: list[UpdateReport] = []
        self._last_assoc_rejected = 0
        self._echo_count = 0
        self._echo_window: collections.deque[tuple[int, bool]] = collections.deque()
        self._ranges_cache: dict[tuple[int, int], NDArray[np.float64]] = {}
        self._pings: collections.deque[Ping] = collections.deque()
        self._steps: collections.deque[int] = collections.deque()  # head travel between them
        self._travel = 0
        self._last_plausible_ns: int | None = None
        self._good_ns: int | None = None
        self._bad_since_ns: int | None = None
        self._lost = False
        self._converged = False
        self._pf_fix_now = False
        self._history.clear()
        self._track.clear()
        self._cutter.reset()
        if self._gyro_bias is not None:
            self._gyro_bias.restart()

    # Public API ----------------------------------------------------------------------------

    @property
    def fixed(self) -> bool:
        return self._fixed

    @property
    def started(self) -> bool:
        return self._started

    def belief(self) -> Belief | None:
        """The current belief (None before the pipeline has started)."""
        return self.adapter.belief() if self._started else None

    def step(self, event: Any) -> list[StepOutput]:
        """Take one event; returns the outputs of the events it released (time order)."""
        self.counters.events += 1
        t = getattr(event, "t_ns", None)
        # The common case (an int time, an event of exactly one of the types) in two type tests.
        if type(t) is not int or type(event) not in _EVENT_TYPES:
            if isinstance(t, bool) or not isinstance(t, int | np.integer):
                self.counters.unknown += 1
                return []
            t = int(t)
            if not isinstance(event, _EVENT_TYPES):
                self.counters.unknown += 1
                return []
        c = self.config
        if self._newest_ns is not None and t - self._newest_ns > self._jump_ns:
            self._jump_run += 1
            if self._jump_run < c.time_jump_accept:
                self.counters.time_jumps += 1
                return []
            # The clock really moved on: start again from this time.
            flushed = self.flush()
            self.counters.resets += int(self._started)
            self._reset_state()
            self._front_ns = None
            self._newest_ns = None
            self._jump_run = 0
            return flushed + self.step(event)
        self._jump_run = 0
        if self._front_ns is not None and t < self._front_ns:
            return self._late(event)
        if self._newest_ns is None or t > self._newest_ns:
            self._newest_ns = t
        release = self._newest_ns - self._window_ns
        if not self._queue and t <= release:
            self._front_ns = t  # what the buffer would do, without it (the in-order case)
            return self._process(event)
        heapq.heappush(self._queue, (t, next(self._seq), event))
        out: list[StepOutput] = []
        while self._queue and self._queue[0][0] <= release:
            _, _, ev = heapq.heappop(self._queue)
            self._front_ns = int(ev.t_ns)
            out += self._process(ev)
        return out

    def flush(self) -> list[StepOutput]:
        """Process everything still waiting in the reorder buffer."""
        out: list[StepOutput] = []
        while self._queue:
            _, _, ev = heapq.heappop(self._queue)
            self._front_ns = int(ev.t_ns)
            out += self._process(ev)
        return out

    def run(self, events: Iterable[Any]) -> RunResult:
        """Process a whole stream and flush; the outputs stacked into arrays."""
        outs: list[StepOutput] = []
        for ev in events:
            outs += self.step(ev)
        outs += self.flush()
        reports = tuple(r for o in outs for r in o.reports)
        n = len(outs)
        return RunResult(
            t_ns=np.array([o.t_ns for o in outs], dtype=np.int64),
            x=np.array([o.belief.x for o in outs]).reshape(n, DIM),
            P=np.array([o.belief.P for o in outs]).reshape(n, DIM, DIM),
            fixed=np.array([o.fixed for o in outs], dtype=bool),
            reports=reports,
            counters=self.counters.as_dict(),
            first_fix_t_ns=self.first_fix_t_ns,
        )

    # Late events -----------------------------------------------------------------------------

    def _late(self, ev: Any) -> list[StepOutput]:
        m = self._measurement_of(ev, late=True)
        if m is None or not self._started:
            self.counters.late += 1
            return []
        res = self._history.insert(self.adapter, m.t_ns, lambda _ad: [m],
                                   _TrackRebuilder(self._track))
        if res.late:
            self.counters.late += 1
            return []
        self.counters.late_applied += 1
        self.counters.replays += res.replayed
        self._count_reports(res.reports)
        self._pending += res.reports
        return []

    def _measurement_of(self, ev: Any, late: bool = False) -> Measurement | None:
        """The measurement an event carries (or None), respecting the decimation when on time."""
        c = self.config
        if isinstance(ev, Measurement):
            return ev
        if isinstance(ev, AttitudeSample):
            if not _finite(ev.yaw_rad):
                return None
            if not late:
                if self._last_compass_ns is not None and (
                    ev.t_ns - self._last_compass_ns < c.compass_period_s * NS
                ):
                    return None
                self._last_compass_ns = ev.t_ns
            return compass_measurement(ev, c.map_heading_rad, c.compass_sigma_rad, self._gate1)
        if isinstance(ev, DepthSample):
            if not _finite(ev.depth_m):
                return None
            if not late:
                self._last_depth_m = ev.depth_m
                if self._last_depth_ns is not None and (
                    ev.t_ns - self._last_depth_ns < c.depth_period_s * NS
                ):
                    return None
                self._last_depth_ns = ev.t_ns
            return depth_measurement(ev, c.depth_sigma_m, self._gate1)
        return None

    # In-order processing ---------------------------------------------------------------------

    def _valid(self, ev: Any) -> bool:
        if isinstance(ev, AttitudeSample):
            return _finite(ev.roll_rad, ev.pitch_rad, ev.yaw_rad)
        if isinstance(ev, DepthSample):
            return _finite(ev.depth_m)
        if isinstance(ev, Measurement):
            return bool(np.all(np.isfinite(ev.z)) and np.all(np.isfinite(ev.R)))
        return True

    def _process(self, ev: Any) -> list[StepOutput]:
        t = int(ev.t_ns)
        if isinstance(ev, ImuSample):
            return self._imu(ev, t)
        if isinstance(ev, Ping):
            return self._ping(ev, t)
        if not self._valid(ev):
            self.counters.nonfinite += 1
            return []
        if isinstance(ev, AttitudeSample):
            self._attitudes.add(ev)
        if not self._started:
            if isinstance(ev, AttitudeSample):
                self._start(ev)
            else:
                self.counters.before_start += 1
                return []
        obs: list[Any] = []
        new_u: MotionInput | None = None
        if isinstance(ev, AttitudeSample):
            self._att = ev
            if self._last_imu_ns is None or t - self._last_imu_ns > self._acc_hold_ns:
                # No IMU stream: the ATTITUDE rates give the heading rate, no acceleration.
                rate = (euler_yaw_rate(ev.roll_rad, ev.pitch_rad, ev.pitchspeed_rad_s,
                                       ev.yawspeed_rad_s) if ev.has_rates else 0.0)
                rate = self._unbiased_rate(t, rate)
                if self._plausible(0.0, 0.0, rate):
                    new_u = MotionInput(np.zeros(2), rate)
            if self._gyro_bias is not None:
                self._gyro_bias.heading(t, ev.yaw_rad)
            m = self._measurement_of(ev)
            if m is not None:
                obs.append(m)
                self._pf_heading_prior(ev)
        elif isinstance(ev, DepthSample):
            m = self._measurement_of(ev)
            if m is not None:
                obs.append(m)
        elif isinstance(ev, Measurement):
            obs.append(ev)
        reports = self._advance(t, obs, force=self._echo_mode)
        if new_u is not None:
            self._acc.hold(new_u, t)
        self._pending += reports
        return self._output(t)

    def _ping(self, p: Ping, t: int) -> list[StepOutput]:
        """:meth:`_process` of a ping (20 Hz): the sector it completes, or the echo update."""
        if not self._started:
            self.counters.before_start += 1
            return []
        sectors = self._feed_ping(p)
        if not sectors and self._idle(t):
            self._acc.advance(t)
            return []
        reports = self._advance(t, [], force=bool(sectors) or self._echo_mode)
        if self._echo_mode and self._fixed and not self._lost:
            reports += self._echo_update(p, t)
        for scan in sectors:
            reports += self._sector(scan, t)
        self._pending += reports
        return self._output(t)

    def _imu(self, ev: ImuSample, t: int) -> list[StepOutput]:
        """:meth:`_process` of an IMU sample, on floats (50 Hz: the hot path)."""
        fx, fy, fz = ev.accel_frd_mps2
        _, gy, gz = g = ev.gyro_frd_rad_s
        if not _finite(fx, fy, fz, *g):
            self.counters.nonfinite += 1
            return []
        if not self._started:
            self.counters.before_start += 1
            return []
        if self._last_imu_ns is not None and t - self._last_imu_ns > self._acc_hold_ns:
            self.counters.input_gaps += 1
        self._last_imu_ns = t
        att = self._att
        assert att is not None  # started implies an attitude
        rate = self._unbiased_rate(t, euler_yaw_rate(att.roll_rad, att.pitch_rad, gy, gz))
        ax, ay = levelled_accel(fx, fy, fz, att.roll_rad, att.pitch_rad)
        plausible = self._plausible(ax, ay, rate)
        if plausible and self.config.input_midpoint:
            prev = self._prev_in
            self._prev_in = (t, ax, ay, rate)
            if prev is not None and t - prev[0] <= self._acc_hold_ns:
                # Held over the coming interval: its midpoint, extrapolated (module docstring).
                ax, ay = 1.5 * ax - 0.5 * prev[1], 1.5 * ay - 0.5 * prev[2]
                rate = 1.5 * rate - 0.5 * prev[3]
        if self._idle(t):
            if plausible:
                self._acc.hold_values(ax, ay, rate, 0.0, t)
            else:
                self._acc.advance(t)
            return []
        reports = self._advance(t, [], force=self._echo_mode)
        if plausible:
            self._acc.hold_values(ax, ay, rate, 0.0, t)
        if reports:
            self._pending += reports
        return self._output(t)

    def _idle(self, t: int) -> bool:
        """Whether an event at ``t`` without measurements only advances the input: no history
        step is due (:meth:`_advance`) and no output (:meth:`_output`). Most IMU samples and
        pings: the fast path skips those two calls."""
        end = self._history.end_ns
        assert end is not None
        return t > end and t - end < self._predict_ns and not self._echo_mode

    def _unbiased_rate(self, t: int, rate: float) -> float:
        """``rate`` fed to the gyro-bias tracker, and returned minus the bias it has found."""
        gb = self._gyro_bias
        if gb is None or not math.isfinite(rate) or abs(rate) > self.config.max_yaw_rate_rad_s:
            return rate
        gb.rate(t, rate)
        return rate - gb.bias_rad_s

    @property
    def gyro_bias_rad_s(self) -> float:
        """The heading-rate bias removed from the gyro (rad/s; 0 while unknown or disabled)."""
        return self._gyro_bias.bias_rad_s if self._gyro_bias is not None else 0.0

    def _implausible_position(self, b: Belief) -> bool:
        """Position σ above ``lost_sigma_m`` or the estimate > ``lost_outside_m`` outside the
        pool (checked every 0.5 s: a lost filter takes seconds to get there)."""
        self._last_plausible_ns = b.t_ns
        c = self.config
        if max(b.std(State.X), b.std(State.Y)) > c.lost_sigma_m:
            return True
        xy = b.x[[State.X, State.Y]]
        if bool(c.pool.contains(xy[None, :])[0]):
            return False
        return float(segment_distance_m(xy, c.pool.segments_m).min()) > c.lost_outside_m

    def _plausible(self, ax_mps2: float, ay_mps2: float, yaw_rate_rad_s: float) -> bool:
        """A finite input within ``max_accel_mps2`` and ``max_yaw_rate_rad_s``; else counted."""
        c = self.config
        if _finite(ax_mps2, ay_mps2, yaw_rate_rad_s) and (
                math.hypot(ax_mps2, ay_mps2) <= c.max_accel_mps2
                and abs(yaw_rate_rad_s) <= c.max_yaw_rate_rad_s):
            return True
        self.counters.absurd_input += 1
        return False

    def _advance(self, t: int, obs: list[Any], force: bool = False) -> list[UpdateReport]:
        """Predict to ``t`` and apply ``obs`` there, recording a history entry when due."""
        end = self._history.end_ns
        assert end is not None
        if t < end:  # cannot happen in order; be safe
            return []
        due = bool(obs) or force or t - end >= self._predict_ns
        if not due:
            self._acc.advance(t)
            return []
        if t == end:
            if not obs:
                return []
            res = self._history.insert(self.adapter, t, lambda _ad: obs,
                                       _TrackRebuilder(self._track))
            reports = list(res.reports)
        else:
            reports = self._history.step(self.adapter, self._acc.take(t), t, obs)
            self._track.append(t, self._history.entries[-1].pose)  # the pose just recorded
            self._track.drop_before(t - self._track_ns)
        self._count_reports(reports)
        return reports

    def _count_reports(self, reports: Sequence[UpdateReport]) -> None:
        for r in reports:
            if r.accepted:
                self.counters.updates_accepted += 1
            else:
                self.counters.updates_rejected += 1

    # Start, fix, reset -------------------------------------------------------------------------

    def _vague_belief(self, att: AttitudeSample) -> Belief:
        """Pool centre, the compass heading, everything else from the init priors."""
        return self._vague_belief_at(att.t_ns, att.yaw_rad)

    def _vague_belief_at(self, t_ns: int, compass_yaw_rad: float) -> Belief:
        """:meth:`_vague_belief` at ``t_ns`` with the compass reading ``compass_yaw_rad``."""
        c = self.config
        lo, hi = c.pool.polygon_m.min(axis=0), c.pool.polygon_m.max(axis=0)
        x = np.zeros(DIM)
        P = np.zeros((DIM, DIM))
        x[[State.X, State.Y]] = 0.5 * (lo + hi)
        P[State.X, State.X], P[State.Y, State.Y] = ((hi - lo) / 2.0) ** 2
        if c.initial_xy_m is not None:
            x[[State.X, State.Y]] = c.initial_xy_m
            P[State.X, State.X] = P[State.Y, State.Y] = c.initial_sigma_m**2
        sb, sc = c.heading_offset_sigma_rad, c.compass_sigma_rad
        x[State.YAW] = float(wrap_angle(compass_yaw_rad - c.map_heading_rad))
        P[State.YAW, State.YAW] = sb**2 + sc**2
        if c.initial_yaw_rad is not None:
            # The prior's yaw and the compass (through the unknown offset) combined:
            # x̂ = (a/σa² + b/σb²)/(1/σa² + 1/σb²) about the prior, σ² = 1/(1/σa² + 1/σb²).
            va, vb = c.initial_yaw_sigma_rad**2, sb**2 + sc**2
            d = float(wrap_angle(x[State.YAW] - c.initial_yaw_rad))
            x[State.YAW] = float(wrap_angle(c.initial_yaw_rad + d * va / (va + vb)))
            P[State.YAW, State.YAW] = va * vb / (va + vb)
            sb = min(sb, math.sqrt(va + sc**2))
        P[State.HDG_OFF, State.HDG_OFF] = sb**2
        P[State.YAW, State.HDG_OFF] = P[State.HDG_OFF, State.YAW] = -(sb**2)
        for i in (State.VX, State.VY):
            P[i, i] = c.init.velocity_sigma_mps**2
        for i in (State.BAX, State.BAY):
            P[i, i] = c.init.accel_bias_sigma_mps2**2
        if self._last_depth_m is not None:
            x[State.Z] = self._last_depth_m
            P[State.Z, State.Z] = c.depth_sigma_m**2
        else:
            P[State.Z, State.Z] = c.init.depth_sigma_m**2
        return Belief(t_ns, x, P)

    def _start(self, att: AttitudeSample) -> None:
        c = self.config
        vague = self._vague_belief(att)
        if self.is_pf and c.pf_init == "global" and c.initial_xy_m is None:
            self.estimator.global_init(
                c.pool, att.yaw_rad, c.compass_sigma_rad, map_heading_rad=c.map_heading_rad,
                heading_offset_sigma_rad=c.heading_offset_sigma_rad,
                others=self._pf_others(vague), t_ns=att.t_ns)
        else:
            self.adapter.set_belief(vague)
        self._started = True
        self._acc = InputAccumulator(att.t_ns, self._acc_hold_ns)
        self._history.begin(self.adapter)
        self._track.append(att.t_ns, self.adapter.pose())
        self._good_ns = att.t_ns

    def _pf_others(self, b: Belief) -> Belief:
        """``b`` with the velocity spread of a global initialisation (``pf_velocity_sigma_mps``):
        a sparse cloud cannot carry a wide velocity prior, the survivors of the first scan would
        pick one at random."""
        P = np.array(b.P)
        x = np.array(b.x)
        s = self.config.pf_velocity_sigma_mps
        for i in _V:
            P[i, :] = P[:, i] = 0.0
            P[i, i] = s**2
        return Belief(b.t_ns, x, P)

    def _pf_heading_prior(self, att: AttitudeSample) -> None:
        """Keep the particle filter's injection heading prior on the compass."""
        if not self.is_pf:
            return
        est = self.estimator
        # The belief's circular mean: reading the particles would draw their process noise.
        b = float(est.belief.x[State.HDG_OFF])
        c = self.config
        est.set_heading_prior(float(wrap_angle(att.yaw_rad - c.map_heading_rad - b)),
                              math.hypot(c.compass_sigma_rad, c.heading_offset_sigma_rad))

    def _feed_ping(self, p: Ping) -> list[Scan]:
        try:
            sectors = self._cutter.feed(p)
        except SonarError:
            self.counters.pings_dropped += 1
            return []
        pings = self._pings
        if pings and (p.sample_period_ticks != pings[-1].sample_period_ticks
                      or p.n_samples != pings[-1].n_samples):
            pings.clear()  # a fix window never mixes settings
            self._steps.clear()
            self._travel = 0
        if p.n_samples:
            if pings:
                d = (p.angle_grad - pings[-1].angle_grad) % GRAD_PER_TURN
                d = min(d, GRAD_PER_TURN - d)
                self._steps.append(d)
                self._travel += d
            pings.append(p)
        # Keep the last fix_window_grad of head travel (a running sum: this runs every ping).
        while self._travel > self.config.fix_window_grad:
            self._travel -= self._steps.popleft()
            pings.popleft()
        return sectors

    def _last_grad(self, pings: list[Ping], grad: int) -> list[Ping]:
        """The most recent pings covering ``grad`` of head travel."""
        travel = 0
        i = len(pings) - 1
        while i > 0:
            d = (pings[i].angle_grad - pings[i - 1].angle_grad) % GRAD_PER_TURN
            travel += min(d, GRAD_PER_TURN - d)
            if travel > grad:
                break
            i -= 1
        return pings[i:]

    def _window_grad(self, pings: Sequence[Ping]) -> int:
        travel = 0
        for a, b in itertools.pairwise(pings):
            d = (b.angle_grad - a.angle_grad) % GRAD_PER_TURN
            travel += min(d, GRAD_PER_TURN - d)
        return travel

    def _try_fix(self, since_ns: int | None) -> bool:
        """Single-shot fix on the recent pings (those after ``since_ns``); initialise or reset
        from it. Returns whether it succeeded."""
        c = self.config
        pings = [p for p in self._pings if since_ns is None or p.t_ns > since_ns]
        if len(pings) < 3 or self._window_grad(pings) < c.fix_min_grad:
            return False
        kinematic = (c.fix_motion == "kinematic" and not self.is_pf and c.extractor == "robust"
                     and (not self._fixed or c.fix_motion_reinit))
        if self._lost and not kinematic:
            # De-skewed without the lost filter's velocity (not to be trusted): keep the window
            # short (fix_min_grad) so that the motion blurs it little. (A kinematic fix models
            # the motion and wants the walls of the whole window.)
            pings = self._last_grad(pings, c.fix_min_grad)
        self.counters.fix_attempts += 1
        accel: NDArray[np.float64] | None = None
        walls_m: list[Measurement] = []
        try:
            scan = Scan.from_pings(pings, "partial")
            # The middle ping: a blur by an unknown motion is then symmetric about the fix.
            t_ref = int(scan.t_ns[scan.n_pings // 2])
            start = self._history.start_ns
            if start is None or t_ref < start:
                t_ref = int(scan.t_ns[-1])
            deskew = self._track.deskew(scan.t_ns, t_ref)
            dt_s = (scan.t_ns - t_ref).astype(np.float64) * 1e-9
            blind = not self._fixed or self._lost
            if blind:
                # Before the first fix (or once lost) the velocity is not known (the
                # accelerometer biases are not): de-skew the rotation (the gyro is good) and,
                # "kinematic", the translation the accelerometer measured about the reference
                # (the track's motion less its least-squares constant velocity); the velocity
                # itself is then estimated from the walls (_kinematic_fix).
                if kinematic:
                    accel = deskew.copy()
                    # The track's constant-velocity part v_b Δt_i (least squares).
                    accel[:, :2] -= np.outer(dt_s, deskew_body_velocity(deskew, dt_s))
                deskew[:, :2] = 0.0
            compass = self._attitudes.yaw_at(t_ref)
            b_hat, b_sigma = 0.0, c.heading_offset_sigma_rad
            if self._fixed and not self._lost:
                bel = self.adapter.belief()
                b_hat, b_sigma = float(bel.x[State.HDG_OFF]), bel.std(State.HDG_OFF)
            yaw_prior = float(wrap_angle(compass - c.map_heading_rad - b_hat))
            yaw_sigma = math.hypot(c.compass_sigma_rad, b_sigma)
            det = detect_scan(scan, c.lines, c.speed_of_sound_m_s) if kinematic else None
            fix, ext = self._fix_of(scan, deskew, yaw_prior, yaw_sigma, det)
            if (fix is None or fix.best is None) and accel is not None:
                deskew = accel  # the rotation-only window did not fix: with the accelerations
                fix, ext = self._fix_of(scan, deskew, yaw_prior, yaw_sigma, det)
        except (SonarError, ValueError):
            self.counters.sonar_errors += 1
            self.counters.fix_failures += 1
            return False
        if fix is None or fix.best is None:
            self.counters.fix_failures += 1
            return False
        # The compass decides among the fix's poses (the rectangle's twin, a 90° look-alike) and
        # must agree with the one chosen: a fix the heading prior rules out is no fix.
        hyp = resolve_symmetric(fix, yaw_prior, yaw_sigma, c.gate_probability)
        if not hyp.consistent or not self._agrees_with_prior(hyp.xy_m):
            self.counters.fix_failures += 1
            return False
        if accel is not None and det is not None and ext is not None:
            try:
                walls_m, hyp = self._kinematic_fix(scan, det, deskew, accel, dt_s, t_ref, ext,
                                                   hyp, compass, yaw_prior, yaw_sigma)
            except (SonarError, ValueError):
                self.counters.sonar_errors += 1
                walls_m = []
        # The fix's covariance only reflects the line fits. Before the first fix the window was
        # de-skewed by rotation only: a speed up to fix_speed_mps (uniform, σ = v/√3) moves the
        # pings by up to v·T/2 from the middle one over a window of T seconds.
        var_xy = c.fix_sigma_m**2
        if not self._fixed or self._lost:
            span_s = (int(scan.t_ns[-1]) - int(scan.t_ns[0])) * 1e-9
            var_xy += (c.fix_speed_mps / math.sqrt(3.0) * span_s / 2.0) ** 2
        cov = np.array(hyp.cov, dtype=np.float64) + np.diag(
            [var_xy, var_xy, c.fix_sigma_rad**2])
        hyp = dataclasses.replace(hyp, cov=cov)
        try:
            belief = belief_from_fix(hyp, t_ref, compass_yaw_rad=compass,
                                     map_heading_rad=c.map_heading_rad,
                                     depth_m=self._last_depth_m, config=c.init)
        except InitialisationError:
            self.counters.fix_failures += 1
            return False
        if self._fixed:
            self.counters.resets += 1
        else:
            self.counters.initialisations += 1
            if not self.is_pf:  # the particle filter's first fix is when its cloud converges
                self.first_fix_t_ns = t_ref
        ad = self.adapter
        keep_velocity = not self._fixed and not self.is_pf
        reset_velocity = self._lost  # the lost filter's velocity is what went wrong

        pose_fix_m = Measurement(t_ref, np.array([hyp.x_m, hyp.y_m, hyp.yaw_rad]),
                                 np.asarray(hyp.cov, dtype=np.float64), PoseObservation(),
                                 "fix", math.inf)

        def set_state(a: Adapter) -> None:
            b = belief
            if walls_m:
                # The window's walls at their own times: applied to the dead-reckoned start
                # (first fix) or to a vague belief at t_ref (re-initialisation), they give the
                # pose and the velocity together (the fix only chose their map walls).
                if not (keep_velocity and not reset_velocity):
                    a.set_belief(self._vague_belief_at(t_ref, compass))
                snap = a.snapshot()
                if all(a.update(m).accepted for m in walls_m):
                    return
                a.restore(snap)
            if keep_velocity and not reset_velocity:
                # Before the first fix the vague start dead-reckoned the IMU from its own
                # velocity and bias priors: the fix is applied to it as an update, so that the
                # velocity, the biases and their correlation survive (the fix says nothing
                # about them); replacing the pose would drop that correlation.
                if c.first_fix_update and a.update(pose_fix_m).accepted:
                    return
                prior = a.belief()
                x, P = np.array(b.x), np.array(b.P)
                x[_V] = prior.x[_V]
                P[np.ix_(_V, _V)] = prior.P[np.ix_(_V, _V)]
                b = Belief(b.t_ns, x, P)
            a.set_belief(b)

        n = self._history.replace_at(ad, t_ref, set_state, _TrackRebuilder(self._track))
        if n < 0:  # outside the history: set it now
            ad.set_belief(belief)
            self._history.begin(ad)
            self._track.clear()
            self._track.append(ad.t_ns, ad.pose())
        self._fixed = True
        self._lost = False
        self._converged = False
        self._echo_window.clear()
        self._good_ns = t_ref
        self._bad_since_ns = None
        return True

    def _kinematic_fix(
        self, scan: Scan, det: Any, deskew: NDArray[np.float64], accel: NDArray[np.float64],
        dt_s: NDArray[np.float64], t_ref: int, ext: Extraction, hyp: Any, compass: float,
        yaw_prior: float, yaw_sigma: float,
    ) -> tuple[list[Measurement], Any]:
        """The fix window's walls as :class:`DeskewedWall` measurements at ``t_ref`` on the map
        walls the fix matched them to, and the fix they come from.

        The window (``deskew``: rotation and measured accelerations, no velocity) is re-de-skewed
        ``fix_iterations`` times with the velocity that its walls give on a vague prior, and
        fixed again, so that the walls' velocity sensitivity is taken about a velocity close to
        the answer (a window of 10 s at 0.3 m/s smears the walls by metres)."""
        c = self.config
        # Two fixes of the window agree within the blur the rotation-only fix allows for.
        span_s = float(dt_s[-1] - dt_s[0])
        blur = np.diag([(c.fix_speed_mps / math.sqrt(3.0) * span_s / 2.0) ** 2] * 2
                       + [c.fix_sigma_rad**2])
        meas = self._window_walls(scan, det, deskew, dt_s, t_ref, ext, hyp)
        # Walls de-skewed by rotation only still carry the accelerations: only usable once
        # re-de-skewed with them.
        modelled = deskew is accel
        base = accel
        hyp0 = hyp
        for _ in range(c.fix_iterations):
            if len(meas) < 2:
                break
            est = EkfEstimator(ImuDrivenPlanar(), self._vague_belief_at(t_ref, compass))
            if not all(est.update(m).accepted for m in meas):
                break
            v = est.belief.x[_V]
            d2 = base.copy()
            d2[:, :2] += np.outer(dt_s, rotation(hyp.yaw_rad).T @ v)
            fix2, ext2 = self._fix_of(scan, d2, yaw_prior, yaw_sigma, det)
            if fix2 is None or fix2.best is None or ext2 is None:
                break
            hyp2 = resolve_symmetric(fix2, yaw_prior, yaw_sigma, c.gate_probability)
            if not hyp2.consistent or not _same_pose(hyp, hyp2, blur):
                break
            meas2 = self._window_walls(scan, det, d2, dt_s, t_ref, ext2, hyp2)
            if len(meas2) < len(meas):
                break
            meas, hyp = meas2, hyp2
            modelled = True
        if not modelled or len({m.landmark_id for m in meas}) < c.fix_min_walls:
            return [], hyp0  # too few walls to tell the velocity: the first fix as it was
        return meas, hyp

    def _window_walls(
        self, scan: Scan, det: Any, deskew: NDArray[np.float64], dt_s: NDArray[np.float64],
        t_ref: int, ext: Extraction, hyp: Any,
    ) -> list[Measurement]:
        """:meth:`_kinematic_fix`'s measurements for one de-skew of the window."""
        c = self.config
        lm = self._landmarks
        r = det.range_m
        with np.errstate(invalid="ignore"):
            idx = np.flatnonzero(np.isfinite(r) & (r > 0))
        echoes = scan.points_body_m(idx, r[idx], c.mount, deskew)
        kept: list[int] = []
        # Walls dropped here are not counted: walls_dropped counts the sectors'.
        walls, gs = self._refit_walls(ext, echoes, dt_s[idx], hyp.yaw_rad, kept, count=False)
        # What the de-skew leaves: the accelerometer's unknown bias b moves each ping by
        # ½ b Δt² (the same sensitivity with ½ Δt² for Δt), σ_b the bias prior per axis.
        _, gbs = self._refit_walls(ext, echoes, 0.5 * dt_s[idx] ** 2, hyp.yaw_rad, count=False)
        ex = inflate_extraction(stamp_extraction(dataclasses.replace(ext, walls=walls, corners=()),
                                                 t_ref), c.wall_sigma_m, c.wall_sigma_rad,
                                c.corner_sigma_m, c.fix_wall_end_sigma_m)
        v0 = deskew_velocity(deskew, dt_s, hyp.yaw_rad)
        sb2 = c.init.accel_bias_sigma_mps2**2
        out: list[Measurement] = []
        for w, g, gb, iw in zip(ex.walls, gs, gbs, kept, strict=True):
            seg = hyp.matched_walls[iw] if iw < len(hyp.matched_walls) else -1
            if seg < 0 or g is None:
                continue
            a = hyp.yaw_rad + w.normal_rad  # the wall's normal in the map
            i = self._face_of(seg, np.array([math.cos(a), math.sin(a)]))
            line = lm.walls[i]
            if c.wall_normal_velocity_only:
                nrm = np.array([math.cos(line.normal_rad), math.sin(line.normal_rad)])
                g = g @ np.outer(nrm, nrm)
            R = np.asarray(w.cov, dtype=np.float64)
            if gb is not None:
                R = R + sb2 * (gb @ gb.T)
            out.append(Measurement(t_ref, np.array([w.distance_m, w.normal_rad]), R,
                                   DeskewedWall(line, g, v0), lm.wall_ids[i], math.inf))
        return out

    def _agrees_with_prior(self, xy_m: NDArray[np.float64]) -> bool:
        """Before the first fix, a prior position (``initial_xy_m``) must be within its 3σ."""
        c = self.config
        if self._fixed or c.initial_xy_m is None:
            return True
        d = math.hypot(xy_m[0] - c.initial_xy_m[0], xy_m[1] - c.initial_xy_m[1])
        return d <= 3.0 * c.initial_sigma_m

    def _face_of(self, seg: int, toward: NDArray[np.float64]) -> int:
        """Index in the map's landmarks of segment ``seg``: its pool wall, or the face of an
        obstacle whose outward normal is nearest the map-frame direction ``toward``."""
        lm = self._landmarks
        if seg < self._n_walls:
            return lm.wall_ids.index(f"wall:{seg}")
        faces = [i for i, lid in enumerate(lm.wall_ids)
                 if lid.startswith(f"obstacle:{seg - self._n_walls}:")]
        return max(faces, key=lambda i: float(lm.wall_normal[i] @ toward))

    def _fix_of(self, scan: Scan, deskew: NDArray[np.float64], yaw_prior: float,
                yaw_sigma: float, det: Any = None) -> tuple[PoseFix | None, Extraction | None]:
        """The fix and, for the robust extractor, the extraction it was made from."""
        c = self.config
        if c.extractor == "paper":
            body, idx = paper_points(scan, c.mount, c.paper)
            body = _deskew_points(body, idx, deskew)
            res = paper_features(scan, body, idx, c.pool, yaw_prior, c.paper)
            return res.extraction.fix, None
        ext = extract_features(scan, c.mount, c.lines, detections=det, deskew=deskew,
                               speed_of_sound_m_s=c.speed_of_sound_m_s)
        return pose_fix(ext, c.pool, yaw_prior_rad=yaw_prior, yaw_prior_sigma_rad=yaw_sigma,
                        config=c.posefix), ext

    # Per-ping echoes (EKF) -----------------------------------------------------------------

    def _echo_update(self, p: Ping, t: int) -> list[UpdateReport]:
        """The ping's first strong return as an :class:`EchoOnWall` on the wall the map predicts
        along its beam (module docstring of :mod:`navfilter.fusion.features`)."""
        c = self.config
        self._echo_count += 1
        if p.n_samples == 0 or self._echo_count % c.echo_stride:
            return []
        ranges = self._ranges_for(p)
        try:
            r, _strength = detect_ping(p.intensities, ranges, c.lines)
        except SonarError:
            self.counters.sonar_errors += 1
            return []
        if not math.isfinite(r):
            return []
        bearing = float(c.mount.bearing_rad(p.angle_grad))
        lm = self._landmarks
        cos_max = math.cos(c.max_incidence_rad)
        made: list[Measurement] = []

        def make(ad: Adapter) -> list[Measurement]:
            x = ad.belief().x
            yaw = float(x[State.YAW])
            rot = rotation(yaw)
            head = x[[State.X, State.Y]] + rot @ c.mount.xy_m
            rr, seg, cos_inc = c.pool.raycast(head, yaw + bearing, 1.5 * float(ranges[-1]))
            j = int(seg[0])
            if j < 0 or not math.isfinite(float(rr[0])) or float(cos_inc[0]) < cos_max:
                return []
            # Not the predicted wall (clutter, a ghost, an unmapped object) when the range is
            # off by more than the gate widened by the position's uncertainty along the beam.
            bel = ad.belief()
            u = np.array([math.cos(yaw + bearing), math.sin(yaw + bearing)])
            s_along = math.sqrt(max(float(u @ bel.P[:2, :2] @ u), 0.0))
            if abs(float(rr[0]) - r) > c.echo_gate_m + 3.0 * s_along:
                return []
            i = self._face_of(j, u)  # an obstacle's face looking at the head
            w = lm.walls[i]
            r_m = float(self._explained_unbiased(np.array([r]), rr[:1], seg[:1], cos_inc[:1])[0])
            pb = c.mount.points_body_m(bearing, r_m)
            var = (c.echo_sigma_m * float(cos_inc[0])) ** 2 + c.lines.min_sigma_m**2
            m = Measurement(t, np.zeros(1), np.array([[var]]),
                            EchoOnWall(w.normal_rad, w.distance_m, pb), lm.wall_ids[i],
                            self._gate1)
            made.append(m)
            return [m]

        res = self._history.insert(self.adapter, t, make, _TrackRebuilder(self._track))
        self._count_reports(res.reports)
        for rep in res.reports:
            self._echo_health(t, rep.accepted)
        return list(res.reports)

    def _ranges_for(self, p: Ping) -> NDArray[np.float64]:
        key = (p.n_samples, p.sample_period_ticks)
        got = self._ranges_cache.get(key)
        if got is None:
            got = sample_ranges_m(p.n_samples, p.sample_period_ticks,
                                  self.config.speed_of_sound_m_s)
            self._ranges_cache[key] = got
        return got

    def _echo_health(self, t: int, accepted: bool) -> None:
        """Lost when, over ``lost_after_s``, fewer than a fifth of the echoes the map explains
        pass the gate."""
        self._echo_window.append((t, accepted))
        horizon = t - round(self.config.lost_after_s * NS)
        while self._echo_window and self._echo_window[0][0] < horizon:
            self._echo_window.popleft()
        if self._good_ns is not None and t - self._good_ns < self.config.lost_after_s * NS:
            return
        n = len(self._echo_window)
        if n >= 20 and sum(a for _, a in self._echo_window) < 0.2 * n:
            self._declare_lost()
        else:
            self._good_ns = t

    # Sectors ---------------------------------------------------------------------------------

    def _sector(self, scan: Scan, now_ns: int) -> list[UpdateReport]:
        """Extract, associate and apply one sector; ``now_ns`` is the time of the ping that
        completed it (the sector's "end" reference: the estimator is already there)."""
        c = self.config
        self.counters.sectors += 1
        start = self._history.start_ns
        assert start is not None
        t_ref = int(scan.t_ns[scan.n_pings // 2]) if c.deskew_reference == "mid" else now_ns
        if t_ref < start:
            t_ref = now_ns
        need_fix = (not self.is_pf or c.pf_init == "fix") and (not self._fixed or self._lost)
        if need_fix:
            self._try_fix(None if not self._fixed else self._good_ns)
            return []
        if self._echo_mode:
            return []  # the echoes went in ping by ping
        try:
            deskew = self._track.deskew(scan.t_ns, t_ref)
            ext, echoes, sens = self._extract(scan, deskew, t_ref)
        except (SonarError, ValueError):
            self.counters.sonar_errors += 1
            return []
        use_features = not self.is_pf or c.pf_sonar in ("walls", "both")
        use_echoes = self.is_pf and c.pf_sonar in ("echoes", "both")
        n_features = len(ext.walls) + len(ext.corners) if use_features else 0
        if (use_features and n_features == 0) or (use_echoes and len(echoes) == 0):
            self.counters.sectors_no_features += 1
        assoc_rejected = 0

        def make(ad: Adapter) -> list[Any]:
            nonlocal assoc_rejected
            out: list[Any] = []
            if use_features and n_features:
                out += self._relinearised(ad, scan, deskew, t_ref, ext, sens)
                assoc_rejected = self._last_assoc_rejected
            if use_echoes and len(echoes):
                out.append(EchoPoints(t_ref, echoes))
            return out

        res = self._history.insert(self.adapter, t_ref, make, _TrackRebuilder(self._track))
        if res.late:
            self.counters.late += 1
            return []
        self.counters.replays += res.replayed
        self.counters.features_rejected += assoc_rejected
        self._count_reports(res.reports)
        self._health(t_ref, n_features, assoc_rejected, res.reports)
        return list(res.reports)

    def _relinearised(self, ad: Adapter, scan: Scan, deskew: NDArray[np.float64], t_ref: int,
                      ext: Extraction, sens: _Sensitivity) -> list[Measurement]:
        """The sector's measurements against the belief at ``t_ref``, de-skewed again with the
        velocity their own update implies while it differs from the de-skew's (module docstring).

        Why: a :class:`DeskewedWall` follows the de-skew velocity only to first order (``G``).
        After a first fix taken on the move the velocity is known to tenths of m/s; a wall
        de-skewed 0.3 m/s wrong comes out bent by 25°, on other inliers, far from what ``G``
        predicts, and the update is then wrong and sure of it (L-pool seed 9: lost twice).
        Gauss–Newton on the de-skew: update aside, de-skew with the posterior velocity, refit,
        associate again; the history applies the last fit once.
        """
        meas = self._associate(ad.belief(), ext, sens, t_ref)
        c = self.config
        if self.is_pf or not sens.G:
            return meas
        dt_s = (scan.t_ns - t_ref).astype(np.float64) * 1e-9
        span_s = float(np.max(np.abs(dt_s)))
        to_ref = rotation(float(self._track.at(t_ref)[0, 2])).T  # map → reference body frame
        motion = self.estimator.motion
        for _ in range(c.deskew_iterations):
            if not any(isinstance(m.model, DeskewedWall) for m in meas):
                break
            aside = EkfEstimator(motion, ad.belief())
            for m in meas:
                aside.update(m)
            dv = aside.belief.x[_V] - sens.v0_mps
            if math.hypot(dv[0], dv[1]) * span_s <= c.deskew_relinearise_m:
                break
            # d_i += R(ψ_r)ᵀ Δv Δt_i: the same track with the posterior velocity (as the
            # kinematic fix re-de-skews its window).
            deskew = deskew.copy()
            deskew[:, :2] += np.outer(dt_s, to_ref @ dv)
            try:
                ext2, _, sens2 = self._extract(scan, deskew, t_ref, again=True)
            except (SonarError, ValueError):
                break
            if not sens2.G:
                break
            self.counters.relinearised += 1
            ext, sens = ext2, sens2
            meas = self._associate(ad.belief(), ext, sens, t_ref)
        return meas

    def _extract(self, scan: Scan, deskew: NDArray[np.float64], t_ref: int,
                 again: bool = False) -> tuple[Extraction, NDArray[np.float64], _Sensitivity]:
        """Features (stamped, noise floors added), the de-skewed per-beam echo points and the
        walls' sensitivity to the de-skew velocity. ``again``: a relinearised refit of the last
        sector (it replaces the recorded extraction; dropped walls are not counted twice)."""
        c = self.config
        det = detect_scan(scan, c.lines, c.speed_of_sound_m_s)
        with np.errstate(invalid="ignore"):
            idx = np.flatnonzero(np.isfinite(det.range_m) & (det.range_m > 0))
        pose_ref = self._track.at(t_ref)[0]
        r = self._unbiased_ranges(scan, idx, det.range_m[idx], deskew, pose_ref)
        all_r = det.range_m.copy()
        all_r[idx] = r
        det = dataclasses.replace(det, range_m=all_r)
        echoes = scan.points_body_m(idx, r, c.mount, deskew)
        yaw_ref = float(pose_ref[2])
        dt_pings = (scan.t_ns - t_ref).astype(np.float64) * 1e-9
        none = _Sensitivity(np.zeros(2), ())
        if self.is_pf and c.pf_sonar == "echoes":
            return Extraction(points_m=echoes), echoes, none
        if c.extractor == "paper":
            body, pidx = paper_points(scan, c.mount, c.paper)
            body = _deskew_points(body, pidx, deskew)
            ext = paper_features(scan, body, pidx, c.pool, yaw_ref, c.paper).extraction
            sens = none
        else:
            ext = extract_features(scan, c.mount, c.lines, detections=det, deskew=deskew)
            walls, gs = self._refit_walls(ext, echoes, dt_pings[idx], yaw_ref, count=not again)
            # Corners derived from walls add nothing to them (sonar/posefix.py) and would index
            # walls that the refit may have dropped.
            ext = dataclasses.replace(ext, walls=walls, corners=())
            sens = _Sensitivity(deskew_velocity(deskew, dt_pings, yaw_ref), gs)
        ext = inflate_extraction(stamp_extraction(ext, t_ref), *self._floors(scan, deskew))
        if again and self.extractions:
            self.extractions.pop()
        self.extractions.append((t_ref, ext))
        return ext, echoes, sens

    def _unbiased_ranges(self, scan: Scan, idx: NDArray[np.intp], range_m: NDArray[np.float64],
                         deskew: NDArray[np.float64], pose_ref: NDArray[np.float64]
                         ) -> NDArray[np.float64]:
        """The echo ranges of pings ``idx`` freed of their incidence bias where the map explains
        them (module docstring); each ray is cast from the head at its ping's de-skewed pose,
        ``t_ref + R(ψ_ref) d_xy``, heading ``ψ_ref + dψ`` (map frame)."""
        c = self.config
        if not (c.echo_normal_bias_m or c.echo_shortening_m) or not len(idx):
            return range_m
        d = deskew[idx]
        xy = pose_ref[:2] + d[:, :2] @ rotation(float(pose_ref[2])).T
        yaw = pose_ref[2] + d[:, 2]
        cy, sy = np.cos(yaw), np.sin(yaw)
        mx, my = c.mount.xy_m
        head = xy + np.stack([cy * mx - sy * my, sy * mx + cy * my], axis=-1)
        rr, seg, cos_inc = c.pool.raycast(head, yaw + scan.bearings_rad(c.mount)[idx],
                                          float(np.max(range_m)) + c.echo_range_gate_m)
        return self._explained_unbiased(range_m, rr, seg, cos_inc)

    def _explained_unbiased(self, range_m: NDArray[np.float64], rr: NDArray[np.float64],
                            seg: NDArray[np.int64], cos_inc: NDArray[np.float64]
                            ) -> NDArray[np.float64]:
        """``range_m`` corrected for incidence where the ray cast ``(rr, seg, cos_inc)`` along
        its beam explains it (a hit within ``echo_range_gate_m``), as it is elsewhere."""
        c = self.config
        ok = (seg >= 0) & (np.abs(rr - range_m) <= c.echo_range_gate_m)
        out = range_m.copy()
        out[ok] = incidence_corrected_range_m(range_m[ok], cos_inc[ok], c.echo_normal_bias_m,
                                              c.echo_shortening_m, c.echo_shortening_full_range_m)
        return out

    def _floors(self, scan: Scan, deskew: NDArray[np.float64]
                ) -> tuple[float, float, float, float]:
        """The sector's noise floors ``(σ_d, σ_α, σ_corner, σ_e)`` (features.motion_floors; the
        configured ones when ``floor_settled_velocity_sigma_mps`` is 0)."""
        c = self.config
        b = self.estimator.belief
        span_s = float(scan.t_ns[-1] - scan.t_ns[0]) * 1e-9
        rate = float(np.ptp(deskew[:, 2])) / span_s if span_s > 0 else 0.0
        d, a, e = motion_floors(
            c.wall_sigma_m, c.wall_sigma_rad, c.wall_end_sigma_m,
            velocity_sigma_mps=max(b.std(State.VX), b.std(State.VY)),
            speed_mps=math.hypot(b.x[State.VX], b.x[State.VY]), rate_rad_s=rate,
            settled_velocity_sigma_mps=c.floor_settled_velocity_sigma_mps,
            min_angle_scale=c.floor_min_angle_scale, end_rest_sigma_m=c.wall_end_rest_sigma_m,
            motion_speed_mps=c.floor_speed_mps, motion_rate_rad_s=c.floor_rate_rad_s)
        return d, a, c.corner_sigma_m, e

    def _refit_walls(
        self, ext: Extraction, echoes: NDArray[np.float64], dt_s: NDArray[np.float64],
        yaw_ref: float, kept: list[int] | None = None, count: bool = True,
    ) -> tuple[tuple[WallFeature, ...], tuple[NDArray[np.float64] | None, ...]]:
        """Refit every wall on its inliers seen at incidence below ``max_incidence_rad`` and
        compute its velocity sensitivity; walls left with fewer than ``min_refit_points`` are
        dropped.

        Why: at grazing incidence the 2° beam's near edge reaches the wall ``r tan(i) · Δφ/2``
        before its axis (tens of cm at 70°, 3 m), so those echoes are short and tilt the line.
        ``kept``, when given, receives the indices in ``ext.walls`` of the walls returned;
        ``count``: count the dropped walls in ``walls_dropped``.
        """
        c = self.config
        cos_max = math.cos(c.max_incidence_rad)
        head = c.mount.xy_m
        walls: list[WallFeature] = []
        gs: list[NDArray[np.float64] | None] = []
        for iw, w in enumerate(ext.walls):
            band = max(3.0 * math.sqrt(max(float(w.cov[0, 0]), 0.0) * w.n_points),
                       c.lines.refine_min_inlier_m)
            k = wall_inliers(echoes, w.distance_m, w.normal_rad, w.endpoints_m, band)
            ray = echoes[k] - head
            n = np.array([math.cos(w.normal_rad), math.sin(w.normal_rad)])
            cos_inc = np.abs(ray @ n) / np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-9)
            k = k[cos_inc >= cos_max]
            if len(k) < c.min_refit_points:
                self.counters.walls_dropped += int(count)
                continue
            pts = echoes[k]
            if len(k) < len(ext.points_m) and len(k) != w.n_points:
                d, a, cov, _ = fit_line_tls(pts, c.lines.min_sigma_m)
                u = np.array([-math.sin(a), math.cos(a)])
                s_along = pts @ u
                ends = np.stack([pts[int(np.argmin(s_along))], pts[int(np.argmax(s_along))]])
                w = dataclasses.replace(w, distance_m=d, normal_rad=a, cov=cov, endpoints_m=ends,
                                        n_points=len(k))
            walls.append(w)
            gs.append(wall_velocity_sensitivity(pts, dt_s[k], yaw_ref))
            if kept is not None:
                kept.append(iw)
        return tuple(walls), tuple(gs)

    def _associate(self, belief: Belief, ext: Extraction, sens: _Sensitivity,
                   t_ref: int) -> list[Measurement]:
        """Associate against ``belief`` with each wall's noise widened by the velocity's share
        ``G P_vv Gᵀ``; matched walls become :class:`DeskewedWall` measurements (module
        docstring of :mod:`navfilter.fusion.features`) with their own noise."""
        c = self.config
        walls = ext.walls
        gated = ext
        if sens.G:
            Pvv = belief.P[np.ix_(_V, _V)]
            gated = dataclasses.replace(ext, walls=tuple(
                dataclasses.replace(w, cov=np.asarray(w.cov) + g @ Pvv @ g.T) if g is not None
                else w for w, g in zip(walls, sens.G, strict=True)))
        a = associate(belief, c.pool, gated, t_ns=t_ref, config=c.association)
        self._last_assoc_rejected = a.rejected
        out: list[Measurement] = []
        k = 0
        for i, lid in enumerate(a.wall_matches):
            if lid is None:
                continue
            m = a.measurements[k]
            k += 1
            g = sens.G[i] if i < len(sens.G) else None
            if g is None or not isinstance(m.model, WallLine):
                out.append(m)
                continue
            if c.wall_normal_velocity_only:
                # A straight wall does not move when its points slide along it: only the
                # velocity across the map wall bends the fit. The finite-difference G of noisy
                # (or already smeared) points has a spurious along-wall part, which would tie
                # the along-wall velocity to the wall's angle; keep the normal part.
                nrm = np.array([math.cos(m.model.normal_rad), math.sin(m.model.normal_rad)])
                g = g @ np.outer(nrm, nrm)
            out.append(Measurement(m.t_ns, m.z, np.asarray(walls[i].cov), DeskewedWall(
                m.model, g, sens.v0_mps), m.landmark_id, m.gate_chi2))
        out += list(a.measurements[k:])
        return out

    # Health ----------------------------------------------------------------------------------

    def _health(self, t_ref: int, n_features: int, assoc_rejected: int,
                reports: Sequence[UpdateReport]) -> None:
        """Track whether the sonar still agrees with the estimate (module docstring)."""
        c = self.config
        good: bool | None = None
        if self.is_pf and c.pf_sonar in ("echoes", "both"):
            if not self._converged:
                return  # a cloud still converging explains the scan badly by construction
            q = float(getattr(self.estimator, "echo_quality", math.nan))
            if math.isfinite(q):
                good = q >= c.pf_lost_quality
        else:
            sonar = [r for r in reports if r.landmark_id.startswith(("wall", "corner", "obst"))]
            if n_features:
                acc = [r for r in sonar if r.accepted]
                nis = [r.nis / max(len(r.innovation), 1) for r in sonar if math.isfinite(r.nis)]
                good = bool(acc) and (not nis or float(np.mean(nis)) <= c.lost_nis_per_dof)
        if good is None:
            return
        if good:
            self._good_ns = t_ref
            self._bad_since_ns = None
            return
        if self._bad_since_ns is None:
            self._bad_since_ns = t_ref
        if self._good_ns is not None and t_ref - self._good_ns > c.lost_after_s * NS:
            self._declare_lost()

    def _declare_lost(self) -> None:
        if self._lost:
            return
        self.counters.lost += 1
        self._lost = True
        if self.is_pf and self.config.pf_init == "global":
            att = self._att
            if att is not None:
                c = self.config
                b = self.adapter.belief()
                # Velocity and accelerometer bias from the priors again, as at the start: a lost
                # cloud's are what lost it as often as not (kidnap seed 1 ran off at 2 m/s on a
                # −0.09 m/s² bias before the kidnap and kept both through four resets). The
                # compass offset and the depth are kept.
                prior = self._vague_belief_at(self.adapter.t_ns, att.yaw_rad)
                x, P = np.array(prior.x), np.array(prior.P)
                x[State.Z], P[State.Z, State.Z] = b.x[State.Z], b.P[State.Z, State.Z]
                self.estimator.global_init(
                    c.pool, att.yaw_rad, c.compass_sigma_rad, map_heading_rad=c.map_heading_rad,
                    heading_offset_rad=float(b.x[State.HDG_OFF]),
                    heading_offset_sigma_rad=c.heading_offset_sigma_rad,
                    others=self._pf_others(Belief(b.t_ns, x, P)), t_ns=self.adapter.t_ns)
                self.counters.resets += 1
                self._converged = False
                self._fixed = False
                self._history.begin(self.adapter)
                self._lost = False
                self._good_ns = self.adapter.t_ns
                self._bad_since_ns = None

    # Outputs ---------------------------------------------------------------------------------

    def _output(self, t: int) -> list[StepOutput]:
        c = self.config
        if self._history.end_ns != t:
            return []
        if self._last_output_ns is not None and t - self._last_output_ns < c.output_period_s * NS:
            return []
        try:
            b = self.adapter.belief()
        except ValueError:
            self.counters.invalid_belief += 1
            return []
        vx, vy = float(b.x[State.VX]), float(b.x[State.VY])
        speed = math.hypot(vx, vy)
        # Only a speed the belief itself rules out is absurd: an uncertain velocity (a long leg
        # without a wall across it) may stray beyond the limit by a few σ and recover at the
        # next such wall; re-initialising would throw away the biases learnt so far.
        if speed > 0.0:
            ux, uy = vx / speed, vy / speed
            s_speed = math.sqrt(max(ux * ux * float(b.P[State.VX, State.VX])
                                    + 2.0 * ux * uy * float(b.P[State.VX, State.VY])
                                    + uy * uy * float(b.P[State.VY, State.VY]), 0.0))
            speed -= c.max_speed_sigmas * s_speed
        if speed > c.max_speed_mps and self._fixed and not self._lost:
            self.counters.absurd_velocity += 1
            if not self.is_pf:
                # An EKF this fast has lost its velocity: re-initialise from a fix. A particle
                # cloud's mean velocity swings with its spread; its echoes decide instead.
                self._declare_lost()
        if ((not self.is_pf or self._converged) and self._fixed and not self._lost
                and (self._last_plausible_ns is None or t - self._last_plausible_ns >= NS // 2)
                and self._implausible_position(b)):
            # A position σ of metres, or an estimate well outside the pool, is no fix however
            # well the (then very wide) gates still pass the echoes: re-initialise. A converged
            # particle cloud too: one that lost x keeps y on the side walls, explains most
            # echoes and can run off along the pool (measured: 27 m out, never declared lost).
            self.counters.implausible_position += 1
            self._declare_lost()
        fixed = self._fixed and not self._lost
        if self.is_pf:
            converged = max(b.std(State.X), b.std(State.Y)) < c.pf_fixed_sigma_m
            if converged and not self._converged:
                self._converged = True
                self._fixed = True
                if self.first_fix_t_ns is None:
                    self.first_fix_t_ns = t
                    self.counters.initialisations += int(c.pf_init == "global")
            # The cloud reports a fix while its spread is small: it gets one below
            # pf_fixed_sigma_m and keeps it until the spread exceeds pf_unfixed_sigma_m
            # (hysteresis), never while lost. A cloud spread along an unseen axis is no fix.
            spread = max(b.std(State.X), b.std(State.Y))
            if self._pf_fix_now:
                self._pf_fix_now = spread < c.pf_unfixed_sigma_m
            else:
                self._pf_fix_now = converged
            fixed = self._fixed and not self._lost and self._pf_fix_now
        self._last_output_ns = t
        out = StepOutput(t, b, tuple(self._pending), fixed)
        self._pending = []
        return [out]


def _deskew_points(body: NDArray[np.float64], ping_index: NDArray[np.intp],
                   deskew: NDArray[np.float64]) -> NDArray[np.float64]:
    """``p_ref = d + R(δψ) p`` for points ``(N, 2)`` of pings ``ping_index`` (de-skew rows)."""
    if len(body) == 0:
        return body
    d = deskew[ping_index]
    cs, sn = np.cos(d[:, 2]), np.sin(d[:, 2])
    return np.stack([d[:, 0] + cs * body[:, 0] - sn * body[:, 1],
                     d[:, 1] + sn * body[:, 0] + cs * body[:, 1]], axis=-1)


def _same_pose(a: Any, b: Any, extra: NDArray[np.float64]) -> bool:
    """Two fix hypotheses within 4σ of each other (their covariances plus ``extra``)."""
    d = np.array([b.x_m - a.x_m, b.y_m - a.y_m, float(wrap_angle(b.yaw_rad - a.yaw_rad))])
    C = np.asarray(a.cov, dtype=np.float64) + np.asarray(b.cov, dtype=np.float64) + extra
    try:
        return float(d @ np.linalg.solve(C, d)) <= 16.0
    except np.linalg.LinAlgError:
        return False
