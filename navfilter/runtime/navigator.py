"""The deterministic core of a run: raw link bytes in, estimates and autopilot messages out.

:class:`Navigator` is what ``navfilter run`` drives live and what replay drives from a log. It
owns the decoders (:mod:`navfilter.runtime.ingest`) and the fusion pipeline; it reads no clock, so
the same chunks in the same order give the same estimates, bit for bit.

Time stamps
-----------
Each chunk carries the receipt time its link thread took (``t_ns``). Two links race into one queue,
so a chunk can be a few microseconds older than one already processed; the event time is made
non-decreasing, ``t = max(t_ns, t_last)``, which costs at most that race and lets the pipeline run
without a reorder delay (``reorder_window_s = 0`` is the run config's default): a ping is fused
the moment it arrives.

What is sent (:meth:`Navigator.vision_position_estimate`)
---------------------------------------------------------
The latest estimate, when it is *valid*: the pipeline has a fix and is not lost, the yaw σ is below
``output.max_yaw_sigma_deg``, the estimate is at most ``STALE_S`` old, and the position σ has
*converged*: it came below ``output.converged_sigma_m`` since the (re-)initialisation and has
stayed below ``output.max_sigma_m`` (hysteresis: between sonar fixes the along-pool σ breathes, and
the autopilot weighs each estimate by the covariance it carries). Otherwise nothing: a bogus
estimate would drag the autopilot's EKF.
``reset_counter`` counts the pipeline's deliberate re-initialisations (:attr:`PipelineCounters.resets`,
mod 256) and nothing else.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal, NamedTuple

import numpy as np

from imu.decode import AttitudeSample, Sample
from imu.encode import odometry, vision_position_estimate
from navfilter.core.state import State
from navfilter.fusion.pipeline import NavigationPipeline, StepOutput
from navfilter.runtime.ingest import MavlinkIngest, SonarIngest
from navfilter.runtime.runconfig import RunConfig
from sonar.features import Extraction
from sonar.ping import Ping

Source = Literal["sonar", "mavlink"]
STALE_S = 1.0
"""An estimate older than this (s) is not sent: both links have gone quiet."""
_XYY = [State.X, State.Y, State.YAW]


class SendSchedule:
    """When to send, at about ``rate_hz`` and right after pings (``navfilter.runtime.live``).

    A send right after a ping is due once ``(1 − lead)/rate_hz`` has passed since the last one; any
    other event makes it due after ``(1 + lead)/rate_hz``. So with the sonar pinging the sends
    follow the pings at once (a sonar update reaches the autopilot without waiting for a tick), and
    without it they keep coming at ``rate_hz/(1 + lead)`` (7.7 Hz for 10 Hz: ArduSub wants ≥ 4).
    """

    def __init__(self, rate_hz: float, lead: float = 0.3) -> None:
        self.period_ns = round(1e9 / rate_hz)
        self.lead = lead
        self.last_ns: int | None = None

    def due(self, now_ns: int, after_ping: bool) -> bool:
        """Whether a send is due at ``now_ns``; if so, it counts as done (the cadence is kept
        even when there is nothing valid to send)."""
        if self.last_ns is not None:
            wait = self.period_ns * ((1.0 - self.lead) if after_ping else (1.0 + self.lead))
            if now_ns - self.last_ns < wait:
                return False
        self.last_ns = now_ns
        return True

    def wait_s(self, now_ns: int) -> float:
        """Seconds until a send falls due without a ping."""
        if self.last_ns is None:
            return 0.0
        return max(0.0, (self.last_ns + self.period_ns * (1.0 + self.lead) - now_ns) / 1e9)


def build_pipeline(cfg: RunConfig) -> NavigationPipeline:
    """The fusion pipeline the config asks for (EKF, or PF with ``filter.particles``)."""
    pc, noise = cfg.pipeline_config(), cfg.motion_noise()
    if cfg.filter.type == "pf":
        return NavigationPipeline.with_particle_filter(
            pc, cfg.filter.particles, np.random.default_rng(cfg.filter.seed), noise,
            range_m=cfg.sonar.range_m)
    return NavigationPipeline.with_ekf(pc, noise)


class ChunkDecoder:
    """Chunks → events: the time stamps made non-decreasing (module docstring), then the link's
    decoder. Deterministic, and independent of the pipeline."""

    def __init__(self, cfg: RunConfig) -> None:
        self.sonar = SonarIngest()
        mv = cfg.mavlink
        self.mavlink = MavlinkIngest(tuple(mv.streams_hz), surface_pressure_hpa=mv.surface_pressure_hpa,
                                     water_density_kg_m3=mv.water_density_kg_m3)
        self.t_last_ns: int | None = None
        self.chunks = 0
        self.clamped = 0

    def decode(self, source: Source, t_ns: int, data: bytes) -> tuple[list[Ping], list[Sample]]:
        """``(pings, samples)`` of one chunk."""
        self.chunks += 1
        if self.t_last_ns is not None and t_ns < self.t_last_ns:
            self.clamped += 1
            t_ns = self.t_last_ns
        self.t_last_ns = t_ns
        if source == "sonar":
            return self.sonar.feed(t_ns, data), []
        return [], self.mavlink.feed(t_ns, data)

    @property
    def counters(self) -> dict[str, Any]:
        return {"chunks": self.chunks, "clamped_times": self.clamped,
                "sonar": self.sonar.counters, "mavlink": self.mavlink.counters}


class Fed(NamedTuple):
    """What one chunk produced: the decoded events and the pipeline's outputs (a tuple: one is
    made per chunk, 100 a second of log)."""

    pings: tuple[Ping, ...]
    samples: tuple[Sample, ...]
    outputs: tuple[StepOutput, ...]


class Navigator:
    """Chunks → events → pipeline; the latest valid estimate as autopilot messages.

    ``on_event(event)`` and ``on_output(output)`` are called for every decoded event and pipeline
    output, ``on_features(t_ns, extraction, pose)`` for every sonar sector's features (body frame;
    the map pose of the latest fixed estimate, or None): the recorder hooks in there.
    """

    def __init__(self, cfg: RunConfig, *,
                 on_event: Callable[[Ping | Sample], None] | None = None,
                 on_output: Callable[[StepOutput], None] | None = None,
                 on_features: Callable[[int, Extraction, tuple[float, float, float] | None], None]
                 | None = None) -> None:
        self.cfg = cfg
        self.pipeline = build_pipeline(cfg)
        self.decoder = ChunkDecoder(cfg)
        self.on_event = on_event
        self.on_output = on_output
        self.on_features = on_features
        self.latest: StepOutput | None = None
        self.attitude: AttitudeSample | None = None
        self._converged = False
        self._converged_resets = 0

    def feed(self, source: Source, t_ns: int, data: bytes) -> Fed:
        """Decode one chunk and run its events through the pipeline."""
        pings, samples = self.decoder.decode(source, t_ns, data)
        return Fed(tuple(pings), tuple(samples), self.feed_events(pings or samples))

    def feed_events(self, events: Sequence[Ping | Sample]) -> tuple[StepOutput, ...]:
        """Run decoded events (:meth:`ChunkDecoder.decode`; one chunk's, or several chunks' in
        order) through the pipeline; its outputs. The hooks see the outputs and the features
        after the last event: replay passes whole batches of chunks only when it records
        nothing."""
        outputs: list[StepOutput] = []
        step, on_event = self.pipeline.step, self.on_event
        for ev in events:
            if isinstance(ev, AttitudeSample):
                self.attitude = ev
            if on_event is not None:
                on_event(ev)
            out = step(ev)
            if out:
                outputs += out
        for o in outputs:
            self.latest = o
            if self.on_output is not None:
                self.on_output(o)
        ext = self.pipeline.extractions
        while ext:
            t_ref, features = ext.popleft()
            if self.on_features is not None:
                pose = None
                if self.latest is not None and self.latest.fixed:
                    x = self.latest.belief.x
                    pose = (float(x[State.X]), float(x[State.Y]), float(x[State.YAW]))
                self.on_features(t_ref, features, pose)
        return tuple(outputs)

    @property
    def reset_counter(self) -> int:
        return self.pipeline.counters.resets % 256

    def valid(self, now_ns: int) -> bool:
        """Whether the latest estimate may be sent at ``now_ns`` (module docstring)."""
        out = self.latest
        if out is None or not out.fixed or (now_ns - out.t_ns) > STALE_S * 1e9:
            self._converged = False
            return False
        b = out.belief
        o = self.cfg.output
        sig_xy = math.sqrt(max(b.P[State.X, State.X], b.P[State.Y, State.Y]))
        ok = bool(np.all(np.isfinite(b.x))) and b.std(State.YAW) <= o.max_yaw_sigma_rad
        if self._converged_resets != self.reset_counter:
            self._converged = False  # a re-initialisation must converge again
            self._converged_resets = self.reset_counter
        limit = o.max_sigma_m if self._converged else o.converged_sigma_m
        self._converged = ok and sig_xy <= limit
        return self._converged

    def vision_position_estimate(self, now_ns: int) -> dict[str, Any] | None:
        """VISION_POSITION_ESTIMATE fields of the latest valid estimate, else None."""
        if not self.valid(now_ns):
            return None
        assert self.latest is not None
        b = self.latest.belief
        att = self.attitude
        return vision_position_estimate(
            usec=b.t_ns // 1000, x_m=float(b.x[State.X]), y_m=float(b.x[State.Y]),
            z_m=float(b.x[State.Z]), yaw_rad=float(b.x[State.YAW]),
            cov_xy_yaw=np.asarray(b.P)[np.ix_(_XYY, _XYY)], var_z_m2=float(b.P[State.Z, State.Z]),
            map_heading_rad=self.cfg.map_heading_rad,
            roll_rad=att.roll_rad if att else 0.0, pitch_rad=att.pitch_rad if att else 0.0,
            reset_counter=self.reset_counter,
            var_roll_pitch_rad2=self.cfg.output.roll_pitch_sigma_rad**2)

    def odometry(self, now_ns: int) -> dict[str, Any] | None:
        """ODOMETRY fields (LOCAL_FRD / BODY_FRD) of the latest valid estimate, else None."""
        if not self.valid(now_ns):
            return None
        assert self.latest is not None
        b = self.latest.belief
        att = self.attitude
        sig = math.sqrt(max(b.P[State.X, State.X], b.P[State.Y, State.Y]))
        quality = max(1, min(100, round(100.0 * (1.0 - sig / self.cfg.output.max_sigma_m))))
        idx = [State.X, State.Y, State.YAW, State.VX, State.VY]
        return odometry(
            usec=b.t_ns // 1000, x_m=float(b.x[State.X]), y_m=float(b.x[State.Y]),
            z_m=float(b.x[State.Z]), yaw_rad=float(b.x[State.YAW]),
            vx_mps=float(b.x[State.VX]), vy_mps=float(b.x[State.VY]),
            cov=np.asarray(b.P)[np.ix_(idx, idx)], var_z_m2=float(b.P[State.Z, State.Z]),
            map_heading_rad=self.cfg.map_heading_rad,
            roll_rad=att.roll_rad if att else 0.0, pitch_rad=att.pitch_rad if att else 0.0,
            reset_counter=self.reset_counter, quality=quality,
            var_roll_pitch_rad2=self.cfg.output.roll_pitch_sigma_rad**2)

    @property
    def counters(self) -> dict[str, Any]:
        return {**self.decoder.counters, "pipeline": self.pipeline.counters.as_dict()}
