"""``navfilter replay LOG.mcap``: re-run the pipeline on a log's raw bytes, and compare.

The raw chunks (``/raw/sonar``, ``/raw/mavlink``) are fed to a fresh
:class:`~navfilter.runtime.navigator.Navigator` in file order (the order the live loop processed
them) with their recorded receipt times, so with the recorded config the estimates are the live
run's, bit for bit. With another config (``--config``, ``--set``, ``--filter``) they are that
config's answer on the same data. The replay writes a new log with its own outputs (and the
original's ground truth, when there is one) to a temporary name, renamed only once complete:
nothing half-written is left behind.

Speed: with ``decode_process`` (the CLI's default on a machine with two cores or more) a forked
process reads the log and decodes the bytes into events while this one runs the pipeline; the
events, and so the estimates, are the same as when one process does both.

Comparison: against the ground truth (``/truth/pose``, simulated runs) — horizontal RMSE, p95 and
max of the fixed estimates, for the original run and the replay; else against the original run's
estimates — how many are identical and by how much the others moved.
"""

from __future__ import annotations

import fcntl
import gc
import math
import multiprocessing
import os
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from imu.decode import Sample
from navfilter.core.measurement import UpdateReport
from navfilter.core.state import DIM, State
from navfilter.fusion.metrics import error_stats
from navfilter.fusion.pipeline import StepOutput
from navfilter.runtime.live import RecordingHooks, run_metadata
from navfilter.runtime.logfile import LogError, LogFile, LogMessage, LogReport
from navfilter.runtime.navigator import ChunkDecoder, Navigator
from navfilter.runtime.recorder import Recorder
from navfilter.runtime.runconfig import ConfigError, RunConfig, load_run_config, parse_run_config
from sonar.ping import Ping

__all__ = ["Accuracy", "ConfigError", "ReplayError", "ReplayResult", "Track", "Truth",
           "decode_process_pays", "replay"]

RAW_TOPICS = {"/raw/sonar": "sonar", "/raw/mavlink": "mavlink"}
TRUTH_TOPIC = "/truth/pose"
ESTIMATE_TOPIC = "/filter/estimate"


class ReplayError(Exception):
    """The log cannot be replayed (one line naming the file and the problem)."""


@dataclass(frozen=True)
class Track:
    """Estimates over time: ``t_ns (n,)``, ``x (n, DIM)``, ``P (n, DIM, DIM)``, ``fixed (n,)``."""

    t_ns: NDArray[np.int64]
    x: NDArray[np.float64]
    P: NDArray[np.float64]
    fixed: NDArray[np.bool_]

    @staticmethod
    def of(rows: Sequence[tuple[int, Any, Any, bool]]) -> Track:
        n = len(rows)
        return Track(np.array([r[0] for r in rows], dtype=np.int64),
                     np.array([r[1] for r in rows], dtype=np.float64).reshape(n, DIM),
                     np.array([r[2] for r in rows], dtype=np.float64).reshape(n, DIM, DIM),
                     np.array([r[3] for r in rows], dtype=bool))

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class Truth:
    """Ground truth samples: ``t_ns (n,)``, ``xy_m (n, 2)``, ``yaw_rad (n,)`` (map frame)."""

    t_ns: NDArray[np.int64]
    xy_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]

    def at(self, t_ns: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Linear interpolation of the position, and of the unwrapped yaw, at ``t_ns``."""
        x = np.interp(t_ns, self.t_ns, self.xy_m[:, 0])
        y = np.interp(t_ns, self.t_ns, self.xy_m[:, 1])
        yaw = np.interp(t_ns, self.t_ns, np.unwrap(self.yaw_rad))
        return np.column_stack([x, y]), yaw


@dataclass(frozen=True)
class Accuracy:
    """Errors of the fixed estimates against the truth."""

    n: int
    rmse_m: float
    p95_m: float
    max_m: float
    yaw_rmse_deg: float
    fixed_fraction: float

    @staticmethod
    def of(track: Track, truth: Truth, skip_s: float = 0.0) -> Accuracy:
        inside = (track.t_ns >= truth.t_ns[0]) & (track.t_ns <= truth.t_ns[-1])
        sel = track.fixed & inside
        if skip_s > 0 and np.any(sel):
            sel &= track.t_ns >= track.t_ns[sel][0] + round(skip_s * 1e9)
        frac = float(np.mean(track.fixed[inside])) if np.any(inside) else 0.0
        if not np.any(sel):
            return Accuracy(0, math.nan, math.nan, math.nan, math.nan, frac)
        xy, yaw = truth.at(track.t_ns[sel])
        x = track.x[sel]
        st = error_stats(x[:, [State.X, State.Y]], xy, x[:, State.YAW], yaw)
        return Accuracy(st.n, st.rmse_m, st.p95_m, st.max_m, st.yaw_rmse_deg, frac)


@dataclass(frozen=True)
class ReplayResult:
    """What a replay produced and how it compares (module docstring)."""

    log_in: Path
    log_out: Path | None
    config: RunConfig
    report: LogReport
    replayed: Track
    original: Track
    truth: Truth | None
    chunks: int
    log_span_s: float
    wall_s: float
    counters: Mapping[str, Any] = field(default_factory=dict)
    reports: tuple[UpdateReport, ...] = ()
    """The replay's update reports, in output order (what ``/filter/updates`` of the new log holds)."""

    @property
    def speed(self) -> float:
        """Log time replayed per wall-clock second (× real time)."""
        return self.log_span_s / self.wall_s if self.wall_s > 0 else math.inf

    def identical(self) -> bool:
        """Same estimates as the original run, bit for bit."""
        a, b = self.original, self.replayed
        return (a.n == b.n and bool(np.array_equal(a.t_ns, b.t_ns)) and bool(np.array_equal(a.x, b.x))
                and bool(np.array_equal(a.P, b.P)) and bool(np.array_equal(a.fixed, b.fixed)))

    def summary(self) -> str:
        """A few lines a person can read."""
        r = self.report
        lines = [f"replayed {self.log_in}: {self.chunks} raw chunks, {self.log_span_s:.1f} s of log in "
                 f"{self.wall_s:.2f} s ({self.speed:.0f}× real time), filter {self.config.filter.type}, "
                 f"extractor {self.config.filter.extractor}"]
        if not r.complete or r.chunks_corrupt:
            lines.append(f"damaged log: {'unfinished' if not r.complete else 'finished'}, "
                         f"{r.chunks_corrupt} of {r.chunks} chunks corrupt, {r.bytes_lost} of "
                         f"{r.bytes_total} bytes lost; recovered {r.messages} messages up to "
                         f"{_s(r.last_log_time_ns)}")
        if self.truth is not None:
            for name, tr in (("original", self.original), ("replay", self.replayed)):
                if tr.n == 0:
                    continue
                a = Accuracy.of(tr, self.truth)
                lines.append(f"{name:>8} vs truth: RMSE {a.rmse_m:.3f} m, p95 {a.p95_m:.3f} m, max "
                             f"{a.max_m:.3f} m, yaw RMSE {a.yaw_rmse_deg:.2f}° over {a.n} fixed "
                             f"estimates ({100 * a.fixed_fraction:.0f} % of the time fixed)")
        if self.original.n:
            if self.identical():
                lines.append(f"identical to the original run: {self.replayed.n} estimates, bit for bit")
            else:
                lines.append(self._difference())
        if self.log_out is not None:
            lines.append(f"new log: {self.log_out}")
        return "\n".join(lines)

    def _difference(self) -> str:
        a, b = self.original, self.replayed
        common, ia, ib = np.intersect1d(a.t_ns, b.t_ns, return_indices=True)
        if common.size == 0:
            return f"no estimate time in common with the original run ({a.n} vs {b.n} estimates)"
        d = np.hypot(*(a.x[ia][:, [State.X, State.Y]] - b.x[ib][:, [State.X, State.Y]]).T)
        same = int(np.sum(np.all(a.x[ia] == b.x[ib], axis=1)))
        return (f"differs from the original run: {a.n} → {b.n} estimates, {common.size} at common "
                f"times of which {same} identical; position moved by median {np.median(d):.3f} m, "
                f"max {d.max():.3f} m")


def _s(t_ns: int | None) -> str:
    return "nothing" if t_ns is None else f"log time {t_ns / 1e9:.3f} s"


def config_of(lf: LogFile, config_path: str | Path | None,
              overrides: Mapping[tuple[str, str], Any]) -> RunConfig:
    """The config to replay with: ``config_path``, else the one the log recorded; plus overrides."""
    if config_path is not None:
        return load_run_config(config_path, overrides)
    text = lf.metadata.get("config", {}).get("toml")
    if text is None:
        raise ReplayError(f"{lf.path}: no recorded config (not a navfilter log?); give --config FILE")
    try:
        table: dict[str, dict[str, Any]] = {s: dict(t) for s, t in tomllib.loads(text).items()}
    except tomllib.TOMLDecodeError as e:
        raise ReplayError(f"{lf.path}: the recorded config is not valid TOML: {e}") from None
    for (s, k), v in overrides.items():
        table.setdefault(s, {})[k] = v
    return parse_run_config(table)


def _track_row(lf: LogFile, m: LogMessage) -> tuple[int, Any, Any, bool]:
    d = lf.decode_json(m)
    return int(d["t_ns"]), d["x"], d["P"], bool(d["fixed"])


def _truth_row(lf: LogFile, m: LogMessage) -> tuple[int, float, float, float]:
    p = lf.decode_proto(m)
    q = p.pose.orientation
    return m.log_time_ns, p.pose.position.x, p.pose.position.y, 2.0 * math.atan2(q.z, q.w)


def _truth_of(rows: Sequence[tuple[int, float, float, float]]) -> Truth | None:
    if not rows:
        return None
    return Truth(np.array([r[0] for r in rows], dtype=np.int64),
                 np.array([(r[1], r[2]) for r in rows], dtype=np.float64),
                 np.array([r[3] for r in rows], dtype=np.float64))


def read_track(lf: LogFile, topic: str = ESTIMATE_TOPIC) -> Track:
    """The estimates recorded on ``topic``."""
    return Track.of([_track_row(lf, m) for m in lf.messages([topic])])


def read_truth(lf: LogFile) -> Truth | None:
    """``/truth/pose`` samples, or None when the log has none."""
    return _truth_of([_truth_row(lf, m) for m in lf.messages([TRUTH_TOPIC])])


def decode_process_pays() -> bool:
    """Whether ``navfilter replay`` decodes in a second process here: on two cores or more."""
    return (os.cpu_count() or 1) >= 2


def replay(log_in: str | Path, *, config_path: str | Path | None = None,
           overrides: Mapping[tuple[str, str], Any] | None = None, log_out: str | Path | None = None,
           progress: bool = False, on_output: Callable[[StepOutput], None] | None = None,
           decode_process: bool = False) -> ReplayResult:
    """Re-run ``log_in`` (module docstring). ``log_out`` None: write no new log.
    ``decode_process``: read and decode the log in a second process (module docstring)."""
    try:
        lf = LogFile.open(log_in)
    except LogError as e:
        raise ReplayError(str(e)) from None
    with lf:
        if "/raw/sonar" not in lf.topics:
            raise ReplayError(f"{lf.path}: no sonar channel (/raw/sonar): nothing to replay")
        cfg = config_of(lf, config_path, overrides or {})
        tmp: Path | None = None
        rec: Recorder | None = None
        if log_out is not None:
            out = Path(log_out)
            tmp = out.with_name(out.name + ".part")
            rec = Recorder(tmp, config_toml=cfg.to_toml(), overwrite=True,
                           metadata={**run_metadata(cfg, "replay"), "replay_of": str(lf.path)})
        rows: list[tuple[int, Any, Any, bool]] = []
        reports: list[UpdateReport] = []
        hooks = RecordingHooks(rec, cfg) if rec is not None else None

        def output(o: StepOutput) -> None:
            rows.append((o.t_ns, o.belief.x, o.belief.P, o.fixed))
            reports.extend(o.reports)
            if hooks is not None:
                hooks.output(o)
            if on_output is not None:
                on_output(o)

        nav = Navigator(cfg, on_event=hooks.event if hooks else None, on_output=output,
                        on_features=hooks.features if hooks else None)
        started = time.perf_counter()
        try:
            with _collector_paused():
                if decode_process:
                    chunks_in, finish = _decoded_elsewhere(lf.path, cfg, rec is not None)
                else:
                    chunks_in, finish = _decoded_here(lf, nav.decoder)
                t0, t1, chunks = _feed(chunks_in, nav, rec, progress)
                report, decoded, original, truth = finish()
            counters = {**decoded, "pipeline": nav.pipeline.counters.as_dict()}
            wall_s = time.perf_counter() - started
            if rec is not None:
                if truth is not None:
                    for i in range(truth.t_ns.shape[0]):
                        rec.truth(int(truth.t_ns[i]), float(truth.xy_m[i, 0]), float(truth.xy_m[i, 1]),
                                  float(truth.yaw_rad[i]))
                rec.close()
        except BaseException:
            if rec is not None:
                rec.close()
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise
    if tmp is not None and log_out is not None:
        os.replace(tmp, log_out)
    span = (t1 - t0) / 1e9 if chunks else 0.0
    return ReplayResult(Path(log_in), Path(log_out) if log_out else None, cfg, report, Track.of(rows),
                        original, truth, chunks, span, wall_s, counters, tuple(reports))


@contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off for the block (and in a process forked inside it).

    A replay allocates millions of short-lived objects and almost no cycles (a 600 s log leaves
    ~5 800 unreachable objects in all), but each collection walks the pipeline's whole live
    state: 6 % of a one-process replay, two thirds of unpickling the decoded events. Reference
    counting frees everything else as before."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


Raw = tuple[str, int, bytes]
"""One raw chunk: source, log time, its bytes."""


class Piece(NamedTuple):
    """Consecutive chunks and the events they decoded to, in order: the raw chunks themselves
    when they are recorded again, else only how many there were and their first and latest log
    times (the decoding process then sends one piece per batch, not a tuple per chunk)."""

    raws: list[Raw]
    chunks: int
    t_first_ns: int
    t_max_ns: int
    events: Sequence[Ping | Sample]


Finished = tuple[LogReport, dict[str, Any], Track, "Truth | None"]
"""After the last chunk: the reading pass's report, the decoders' counters, the recorded
estimates and the truth."""


def _decoded_here(lf: LogFile, dec: ChunkDecoder
                  ) -> tuple[Iterator[Piece], Callable[[], Finished]]:
    """The raw chunks decoded in this process, in file order, one piece each. One pass over the
    chunks: the recorded estimates and truth are collected on the way (parsed at once: in a
    decoding process that runs ahead of the pipeline, their parsing costs the replay no time)."""
    track: list[tuple[int, Any, Any, bool]] = []
    truth: list[tuple[int, float, float, float]] = []

    def chunks() -> Iterator[Piece]:
        for m in lf.messages([*RAW_TOPICS, ESTIMATE_TOPIC, TRUTH_TOPIC]):
            source = RAW_TOPICS.get(m.topic)
            if source is not None:
                t = m.log_time_ns
                pings, samples = dec.decode(source, t, m.data)  # type: ignore[arg-type]
                yield Piece([(source, t, m.data)], 1, t, t, pings or samples)
            elif m.topic == ESTIMATE_TOPIC:
                track.append(_track_row(lf, m))
            else:
                truth.append(_truth_row(lf, m))

    def finish() -> Finished:
        return lf.report, dec.counters, Track.of(track), _truth_of(truth)

    return chunks(), finish


_BATCH = 500
"""Chunks per message from the decoding process (the first message: ``_FIRST_BATCH``, so that
the pipeline starts at once)."""
_FIRST_BATCH = 50
_PIPE_BYTES = 1 << 20
"""The pipe's buffer (Linux: ``F_SETPIPE_SZ``, 1 MiB is an unprivileged process's limit): the
decoding process runs up to seven batches ahead instead of half of one, so a moment off the CPU
for either process does not stall the other."""


def _decode_worker(path: Path, cfg: RunConfig, with_bytes: bool, conn: Connection) -> None:
    """The decoding process: :func:`_decoded_here`'s pieces sent in batches of ``_BATCH``
    chunks, then ``("done", *finished)``, or ``("failed", reason)``. Without the bytes (nothing
    recorded) a batch is one piece: its events go to the pipeline in one call."""
    try:
        with LogFile.open(path) as lf:
            pieces, finish = _decoded_here(lf, ChunkDecoder(cfg))
            batch: list[Piece] = []
            events: list[Ping | Sample] = []
            n = t_first = t_max = 0
            size = _FIRST_BATCH
            for p in pieces:
                if with_bytes:
                    batch.append(p)
                else:
                    if n == 0:
                        t_first = p.t_first_ns
                    n += 1
                    t_max = max(t_max, p.t_max_ns)
                    events += p.events
                if len(batch) + n >= size:
                    conn.send(batch or [Piece([], n, t_first, t_max, events)])
                    batch, events, n, size = [], [], 0, _BATCH
            conn.send(batch or [Piece([], n, t_first, t_max, events)])
            conn.send(("done", *finish()))
    except BaseException as e:  # noqa: BLE001 - whatever it is, the replay must hear of it
        conn.send(("failed", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()
    # Everything is sent: end the process now. Returning would first free the parsed recorded
    # estimates one object at a time (700 000 floats for the 600 s bench log), 40-60 ms that
    # the replay waited for in join().
    os._exit(0)


def _decoded_elsewhere(path: Path, cfg: RunConfig, with_bytes: bool
                       ) -> tuple[Iterator[Piece], Callable[[], Finished]]:
    """:func:`_decoded_here` run in a forked process while this one runs the pipeline: reading,
    decoding and parsing the recorded estimates are half of a one-process replay, and the events
    are the same (the decoders do not depend on the pipeline), so the estimates are too."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    try:
        fcntl.fcntl(send.fileno(), fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
    except (AttributeError, OSError):
        pass  # not Linux, or a lower limit: the default buffer works, only with more stalls
    proc = ctx.Process(target=_decode_worker, args=(path, cfg, with_bytes, send),
                       name="navfilter-replay-decode", daemon=True)
    proc.start()
    send.close()
    end: list[Any] = []

    def chunks() -> Iterator[Piece]:
        try:
            while True:
                try:
                    item = recv.recv()
                except EOFError:
                    raise ReplayError(f"{path}: the decoding process died "
                                      f"(exit code {proc.exitcode})") from None
                if isinstance(item, list):
                    yield from item
                elif item[0] == "done":
                    end.extend(item[1:])
                    return
                else:
                    raise ReplayError(f"{path}: decoding failed: {item[1]}")
        finally:
            recv.close()
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()

    def finish() -> Finished:
        report, counters, original, truth = end
        return report, counters, original, truth

    return chunks(), finish


def _feed(pieces: Iterable[Piece], nav: Navigator, rec: Recorder | None, progress: bool
          ) -> tuple[int, int, int]:
    """Run the decoded pieces through ``nav`` (and record their bytes); returns (first, last log
    time, chunks)."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="replay", unit="s of log", leave=False, total=None,
                   bar_format="{desc}: {n:.0f} {unit} [{elapsed}, {rate_fmt}]")
    t0 = t1 = shown = 0
    n = 0
    for p in pieces:
        if p.chunks:
            if n == 0:
                t0 = shown = p.t_first_ns
            n += p.chunks
            t1 = max(t1, p.t_max_ns)
        if rec is not None:
            for source, t, data in p.raws:
                rec.raw(source, t, data)  # type: ignore[arg-type]
        nav.feed_events(p.events)
        if bar is not None and t1 - shown >= 1_000_000_000:
            bar.update((t1 - shown) / 1e9)
            shown = t1
    if bar is not None:
        bar.close()
    return t0, t1, n
