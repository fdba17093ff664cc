"""``navfilter run``: the onboard process (links → navigator → autopilot, and the MCAP log).

Threads: the Ping360 link and the MAVLink link each read in their own thread and put
``(source, t_ns, bytes)`` on one queue; this module's loop takes them in order, records the raw
bytes, feeds the :class:`~navfilter.runtime.navigator.Navigator` and sends the estimate. Nothing
here blocks on a device: a dead link only means that its chunks stop coming.

Sending (``[output]``): VISION_POSITION_ESTIMATE (and ODOMETRY if asked) at about ``rate_hz``,
right after the pings (:class:`~navfilter.runtime.navigator.SendSchedule`), so that a sonar update
reaches the autopilot at once. When the estimate is not valid nothing is sent
(:meth:`Navigator.valid`).

Shutdown: SIGINT or SIGTERM stop the loop; the links are stopped and the log finished. A SIGKILL
or a power cut leaves a log whose chunks up to the last flush (``record.flush_period_s``, then
fsync) are complete.
"""

from __future__ import annotations

import datetime
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from imu.decode import AttitudeSample
from imu.link import LinkConfig, MavlinkLink
from navfilter.fusion.pipeline import StepOutput
from navfilter.runtime.navigator import Fed, Navigator, SendSchedule, Source
from navfilter.runtime.recorder import Recorder
from navfilter.runtime.runconfig import ConfigError, RunConfig
from sonar.device import DeviceConfig, Ping360Link, ScanSettings
from sonar.features import Extraction
from sonar.ping import Ping

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 10.0


def run_metadata(cfg: RunConfig, mode: str) -> dict[str, str]:
    """What a log records about the run besides the config (the recorder adds version and git)."""
    return {"mode": mode, "filter": cfg.filter.type, "extractor": cfg.filter.extractor}


def log_path(cfg: RunConfig) -> Path:
    """``record.path``, else ``record.dir/navfilter-<UTC time>.mcap``."""
    if cfg.record.path:
        return Path(cfg.record.path)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(cfg.record.dir) / f"navfilter-{stamp}.mcap"


def device_config(cfg: RunConfig) -> DeviceConfig:
    s = cfg.sonar
    if s.device is None:
        raise ConfigError("sonar.device is required for a run (a serial path or udp:HOST:PORT)")
    return DeviceConfig(
        device=s.device, baudrate=s.baudrate, request_timeout_s=s.request_timeout_s,
        scan=ScanSettings(range_m=s.range_m, gain_setting=s.gain, step_grad=s.step_grad,
                          sector_grad=s.sector_grad, transmit_frequency_khz=s.transmit_frequency_khz,
                          speed_of_sound_m_s=s.speed_of_sound_m_s, mode=s.mode))  # type: ignore[arg-type]


def link_config(cfg: RunConfig) -> LinkConfig:
    m = cfg.mavlink
    return LinkConfig(connection=m.connection, baud=m.baud, source_system=m.source_system,
                      source_component=m.source_component, streams_hz=dict(m.streams_hz),
                      origin=m.origin)


class RecordingHooks:
    """Navigator callbacks that write decoded pings, attitude and estimates to the log."""

    def __init__(self, rec: Recorder, cfg: RunConfig) -> None:
        self.rec = rec
        self.cfg = cfg

    def event(self, ev: Any) -> None:
        if isinstance(ev, Ping):
            self.rec.ping(ev, self.cfg.sonar.mount, self.cfg.sonar.speed_of_sound_m_s)
        elif isinstance(ev, AttitudeSample):
            self.rec.attitude(ev)

    def output(self, out: StepOutput) -> None:
        self.rec.estimate(out, self.cfg.map_heading_rad)
        if out.reports:
            self.rec.reports(out.t_ns, out.reports)

    def features(self, t_ns: int, ext: Extraction, pose: tuple[float, float, float] | None) -> None:
        self.rec.features(t_ns, ext, pose)


class LiveRun:
    """One onboard run: links, navigator, sender and recorder (module docstring)."""

    def __init__(self, cfg: RunConfig, *, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.cfg = cfg
        self.clock = clock
        self.queue: queue.Queue[tuple[Source, int, bytes]] = queue.Queue()
        self.stop_event = threading.Event()
        self.recorder: Recorder | None = None
        self.path: Path | None = None
        hooks: RecordingHooks | None = None
        if cfg.record.enabled:
            self.path = log_path(cfg)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # fsync after each flush (in the recorder's own thread): a power cut, unlike a
            # SIGKILL, also loses what the OS had not yet written, up to ~30 s without it.
            self.recorder = Recorder(self.path, config_toml=cfg.to_toml(),
                                     metadata=run_metadata(cfg, "live"),
                                     flush_period_s=cfg.record.flush_period_s, fsync=True)
            hooks = RecordingHooks(self.recorder, cfg)
        self.nav = Navigator(cfg, on_event=hooks.event if hooks else None,
                             on_output=hooks.output if hooks else None,
                             on_features=hooks.features if hooks else None)
        self.sonar = Ping360Link(device_config(cfg), lambda t, d: self.queue.put(("sonar", t, d)),
                                 clock=clock)
        self.mavlink = MavlinkLink(link_config(cfg), lambda t, d: self.queue.put(("mavlink", t, d)),
                                   clock=clock)
        self.schedule = SendSchedule(cfg.output.rate_hz)
        self.sent = 0
        self.send_failures = 0

    def start(self) -> None:
        """Open both links (a bad port fails here, with one line) and record the map."""
        if self.recorder is not None:
            self.recorder.map(self.cfg.pool, self.clock())
        self.mavlink.start()
        try:
            self.sonar.start()
        except Exception:
            self.mavlink.stop()
            raise

    def run(self, duration_s: float | None = None) -> None:
        """Loop until stopped (signal, :meth:`stop`) or ``duration_s`` has passed."""
        t_end = None if duration_s is None else self.clock() + round(duration_s * 1e9)
        next_status = self.clock() + round(STATUS_PERIOD_S * 1e9)
        while not self.stop_event.is_set():
            now = self.clock()
            if t_end is not None and now >= t_end:
                break
            try:
                source, t_ns, data = self.queue.get(timeout=min(self.schedule.wait_s(now), 0.2))
            except queue.Empty:
                self._maybe_send(self.clock(), after_ping=False)
                continue
            fed = self._take(source, t_ns, data)
            now = self.clock()
            self._maybe_send(now, after_ping=bool(fed.pings))
            if self.recorder is not None:
                self.recorder.maybe_flush(t_ns)
            if now >= next_status:
                next_status = now + round(STATUS_PERIOD_S * 1e9)
                log.info("status: sent %d VPE, %s", self.sent, self.status_line())

    def _take(self, source: Source, t_ns: int, data: bytes) -> Fed:
        """Record a chunk as received, then feed it (the order replay repeats)."""
        if self.recorder is not None:
            self.recorder.raw(source, t_ns, data)
        return self.nav.feed(source, t_ns, data)

    def _maybe_send(self, now: int, after_ping: bool) -> None:
        if not self.schedule.due(now, after_ping):
            return
        fields = self.nav.vision_position_estimate(now)
        if fields is None:
            return
        if self.mavlink.send_vision_position_estimate(fields):
            self.sent += 1
            if self.recorder is not None:
                self.recorder.vpe(now, fields)
        else:
            self.send_failures += 1
        if self.cfg.output.odometry:
            odo = self.nav.odometry(now)
            if odo is not None and self.mavlink.send_odometry(odo) and self.recorder is not None:
                self.recorder.odometry(now, odo)

    def status_line(self) -> str:
        """The counters that matter, and the links' non-zero ones."""
        c = self.nav.counters
        p = c["pipeline"]

        def nonzero(d: dict[str, int]) -> str:
            return ", ".join(f"{k} {v}" for k, v in d.items() if v)

        return (f"pings {c['sonar']['pings']}, samples {c['mavlink']['samples']}, updates "
                f"{p['updates_accepted']}/{p['updates_accepted'] + p['updates_rejected']}, resets "
                f"{p['resets']}; sonar link: {nonzero(self.sonar.counters)}; mavlink link: "
                f"{nonzero(self.mavlink.counters)}")

    def stop(self) -> None:
        self.stop_event.set()

    def close(self) -> None:
        """Stop the links, drain what they delivered into the log, finish the log."""
        self.sonar.stop()
        self.mavlink.stop()
        while True:
            try:
                source, t_ns, data = self.queue.get_nowait()
            except queue.Empty:
                break
            self._take(source, t_ns, data)
        if self.recorder is not None:
            self.recorder.event(self.clock(), "counters", {"navigator": self.nav.counters,
                                                           "sonar_link": self.sonar.counters,
                                                           "mavlink_link": self.mavlink.counters,
                                                           "vpe_sent": self.sent})
            self.recorder.close()


def run(cfg: RunConfig, duration_s: float | None = None) -> int:
    """``navfilter run``: start, loop until a signal (or ``duration_s``), finish the log."""
    live = LiveRun(cfg)
    live.start()
    previous = {s: signal.signal(s, lambda *_: live.stop()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        log.info("running: sonar %s, autopilot %s, log %s", cfg.sonar.device, cfg.mavlink.connection,
                 live.path or "off")
        live.run(duration_s)
    finally:
        live.close()
        for s, h in previous.items():
            signal.signal(s, h)
    log.info("stopped: sent %d VPE; %s", live.sent, live.status_line())
    return 0
