"""``navfilter import-pingviewer FILE.bin``: a Ping Viewer recording as a navfilter log (sonar only).

What the log holds
------------------
- ``/raw/sonar``: for every record of the recording, at ``t_ns`` = the record's timestamp minus the
  first record's (:func:`sonar.pingviewer.read_pingviewer` stamps its pings the same way), the
  record's bytes as Ping Viewer received them when they are exactly one verified frame. A record
  that is not (a frame cut short, extra bytes: 3 of 530 and 4 of 1179 records in the two recordings
  of ``shared/data``) gets the verified frames found in it alone, re-encoded
  (:meth:`sonar.protocol.Packet.encode`), or nothing: a cut frame fed to one parser that runs over
  the whole stream, as replay's :class:`~navfilter.runtime.ingest.SonarIngest` does, would swallow
  the next record's frame. Decoding ``/raw/sonar`` therefore gives exactly ``read_pingviewer``'s
  pings. Frames other than profiles (``device_information`` ...) are kept.
- ``/sonar/ping``: every ping as a Foxglove LaserScan (:meth:`Recorder.ping`), for viewing.
- metadata ``config``: the run config. With ``--config FILE`` that file (its ``[map]`` and
  ``[sonar]`` mount are used as given, and the map is written to ``/map``); otherwise a
  **placeholder** map, a square of twice the sonar range centred on the origin (the run config
  requires a polygon; a recording carries none), marked ``map = "placeholder"`` in the
  ``navfilter`` metadata. ``[sonar]`` is filled from the pings: ``range_m`` from the most common
  sample period and count, ``gain``, ``transmit_frequency_khz``, ``step_grad`` (the most common head
  step) and ``sector_grad`` when the head sweeps a sector.
- metadata ``navfilter``: ``mode = "import"``, ``source`` (the file), ``source_format``, the
  reader's counts, and an ``/events`` record ``import`` with the same counts.

A log with a placeholder map cannot be navigated in (there is no autopilot stream either);
:func:`navfilter.runtime.report.write_report_for_log` shows its sonar turns and what both
extractors find in them. The output is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from navfilter.runtime.config import read_toml
from navfilter.runtime.ingest import SonarIngest
from navfilter.runtime.live import run_metadata
from navfilter.runtime.recorder import Recorder
from navfilter.runtime.runconfig import RunConfig, load_run_config, parse_run_config
from sonar.errors import LogFormatError
from sonar.geometry import GRAD_PER_TURN, max_range_m
from sonar.messages import PING_MESSAGE_IDS
from sonar.ping import Ping
from sonar.pingviewer import PingViewerLog, read_pingviewer
from sonar.protocol import MAX_PAYLOAD_LENGTH, PacketParser

__all__ = ["ImportSummary", "import_pingviewer", "placeholder_config_table"]


@dataclass(frozen=True)
class ImportSummary:
    """What an import wrote."""

    out: Path
    records: int
    records_verbatim: int
    records_repaired: int
    records_dropped: int
    pings: int
    span_s: float
    map_placeholder: bool
    truncated: bool
    message: str

    def line(self) -> str:
        s = (f"imported {self.pings} pings ({self.span_s:.1f} s) from {self.records} records "
             f"({self.records_verbatim} as recorded, {self.records_repaired} reduced to their verified "
             f"frames, {self.records_dropped} without one) → {self.out}")
        if self.truncated:
            s += f"; the recording is truncated: {self.message}"
        if self.map_placeholder:
            s += "; map: placeholder (give --config FILE with a [map] to navigate in this log)"
        return s


def _mode(values: list[int], default: int) -> int:
    return Counter(values).most_common(1)[0][0] if values else default


def _sector(angles: np.ndarray) -> list[int] | None:
    """``[start, stop]`` (clockwise) of the head angles swept, or None for full turns: a sector
    leaves more than 20 grad in a row unvisited (a turn at 2 grad steps leaves single angles)."""
    seen = np.zeros(GRAD_PER_TURN, dtype=bool)
    seen[angles] = True
    if not seen.any() or seen.all():
        return None
    first = int(np.argmax(seen))
    unseen = ~np.roll(seen, -first)  # starts on a visited angle: no run wraps around the end
    best_len = best_start = run = start = 0
    for i, u in enumerate(unseen):
        if not u:
            run = 0
            continue
        start = i if run == 0 else start
        run += 1
        if run > best_len:
            best_len, best_start = run, start
    if best_len <= 20:
        return None
    gap = (best_start + first) % GRAD_PER_TURN
    return [(gap + best_len) % GRAD_PER_TURN, (gap - 1) % GRAD_PER_TURN]


def placeholder_config_table(pings: list[Ping], speed_of_sound_m_s: float = 1500.0
                             ) -> dict[str, dict[str, Any]]:
    """A run-config table for a recording: a placeholder map and ``[sonar]`` from the pings."""
    periods = [p.sample_period_ticks for p in pings]
    counts = [p.n_samples for p in pings]
    period, n = _mode(periods, 222), _mode(counts, 1200)
    range_m = float(np.clip(round(max_range_m(n, period, speed_of_sound_m_s), 2), 0.75, 50.0))
    angles = np.array([p.angle_grad for p in pings], dtype=np.int64)
    steps = np.abs(((np.diff(angles) + GRAD_PER_TURN // 2) % GRAD_PER_TURN) - GRAD_PER_TURN // 2)
    step = int(np.clip(_mode([int(s) for s in steps if s], 1), 1, 10))
    sector = _sector(angles)
    h = round(range_m + 1.0, 1)
    sonar: dict[str, Any] = {
        "range_m": range_m, "gain": int(np.clip(_mode([p.gain_setting for p in pings], 0), 0, 2)),
        "step_grad": step,
        "transmit_frequency_khz": int(np.clip(_mode([p.transmit_frequency_khz for p in pings], 750),
                                              500, 1000)),
        "speed_of_sound_m_s": speed_of_sound_m_s,
    }
    if sector is not None:
        sonar["sector_grad"] = sector
    return {"map": {"polygon": [[-h, -h], [h, -h], [h, h], [-h, h]]}, "sonar": sonar,
            "record": {"enabled": False}}


def _config(pings: list[Ping], config_path: str | Path | None) -> tuple[RunConfig, bool]:
    auto = placeholder_config_table(pings)
    if config_path is None:
        return parse_run_config(auto), True
    given = read_toml(config_path).get("sonar", {})
    # What the recording says about the sonar, unless the file says otherwise.
    overrides = {("sonar", k): v for k, v in auto["sonar"].items()
                 if not (isinstance(given, dict) and k in given)}
    return load_run_config(config_path, overrides), False


def import_pingviewer(path: str | Path, out: str | Path | None = None, *,
                      config_path: str | Path | None = None) -> ImportSummary:
    """Convert the Ping Viewer recording at ``path`` into a navfilter log (module docstring).

    ``out`` defaults to ``<stem>.mcap`` in the current directory. Raises ``LogFormatError`` (not a
    Ping Viewer log, or no ping in it), ``ConfigError`` (a bad ``config_path``) or ``OSError``.
    """
    src = Path(path)
    pv: PingViewerLog = read_pingviewer(src)
    pings = pv.pings()
    if not pings:
        raise LogFormatError(f"{src}: no Ping360 profile in {pv.counts.records} records: nothing to import")
    cfg, placeholder = _config(pings, config_path)
    dst = Path(out) if out is not None else Path.cwd() / (src.stem + ".mcap")
    tmp = dst.with_name(dst.name + ".part")
    t0 = pv.records[0].t_ns
    counts = {f"pingviewer_{k}": str(v) for k, v in asdict(pv.counts).items()}
    meta = {**run_metadata(cfg, "import"), "source": str(src), "source_format": "pingviewer",
            "map": "placeholder" if placeholder else "config", "pingviewer_version": str(pv.header.version),
            **counts}
    rec = Recorder(tmp, config_toml=cfg.to_toml(), overwrite=True, metadata=meta)
    ingest = SonarIngest()
    verbatim = repaired = dropped = 0
    t_ns = 0
    try:
        if not placeholder:
            rec.map(cfg.pool, 0)
        for r in pv.records:
            t_ns = r.t_ns - t0
            parser = PacketParser(max_payload_length=MAX_PAYLOAD_LENGTH)
            packets = parser.feed(r.frame)
            pending = parser.buffered
            packets += parser.flush()
            if len(packets) == 1 and parser.garbage_bytes == 0 and pending == 0:
                chunk = r.frame
                verbatim += 1
            elif packets:
                chunk = b"".join(p.encode() for p in packets)
                repaired += 1
            else:
                dropped += 1
                continue
            rec.raw("sonar", t_ns, chunk)
            for ping in ingest.feed(t_ns, chunk):
                rec.ping(ping, cfg.sonar.mount, cfg.sonar.speed_of_sound_m_s)
            rec.maybe_flush(t_ns)
        rec.event(t_ns, "import", {"source": str(src), "records": len(pv.records), "verbatim": verbatim,
                                   "repaired": repaired, "dropped": dropped, "sonar": ingest.counters,
                                   "reader": asdict(pv.counts), "problems": list(pv.problems[:20])})
        rec.close()
    except BaseException:
        rec.close()
        tmp.unlink(missing_ok=True)
        raise
    if ingest.pings != len(pings):  # the invariant the module docstring promises
        tmp.unlink(missing_ok=True)
        raise LogFormatError(f"{src}: the log would decode to {ingest.pings} pings, the recording has "
                             f"{len(pings)} (message ids {sorted(PING_MESSAGE_IDS)})")
    os.replace(tmp, dst)
    span = (pings[-1].t_ns - pings[0].t_ns) / 1e9
    return ImportSummary(dst, len(pv.records), verbatim, repaired, dropped, len(pings), span, placeholder,
                         pv.truncated, pv.message)
