"""navfilter.runtime.logfile: salvage of truncated, unfinished and corrupt MCAP logs.

The expectations come from the stock mcap library, not from LogFile: chunk boundaries from the
complete file's summary (ChunkIndex records), each chunk's messages from ``mcap.stream_reader``'s
``breakup_chunk`` with CRC checking, and record boundaries from a plain opcode/length walk of the
intact file. Truncation at random offsets (hypothesis), a flipped byte anywhere, a damaged chunk
header, a writer that was never closed and a real SIGKILL, MCAPs from other programs (chunked,
unchunked, truncated), and files that are not MCAP at all."""

from __future__ import annotations

import io
import logging
import os
import signal
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter

from navfilter.core.state import DIM, Belief
from navfilter.fusion.pipeline import StepOutput
from navfilter.runtime.logfile import LogError, LogFile
from navfilter.runtime.recorder import Recorder
from sonar.geometry import SonarMount
from sonar.messages import DeviceData
from sonar.poolmap import PoolMap
from sonar.sim import SonarSimConfig, SonarSimulator, static_trajectory

MS = 1_000_000
REPO = Path(__file__).resolve().parents[1]
Msg = tuple[str, int, int, int, bytes]


@dataclass(frozen=True)
class Layout:
    """A complete log and what the stock library says is in it."""

    path: Path
    data: bytes
    chunks: tuple[tuple[int, int, tuple[Msg, ...]], ...]   # (start, end, messages) in file order
    records: tuple[tuple[int, int, int], ...]              # (opcode, start, end) of every record

    @property
    def messages(self) -> list[Msg]:
        return [m for _s, _e, ms in self.chunks for m in ms]


def layout_of(path: Path) -> Layout:
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    topics = {cid: c.topic for cid, c in summary.channels.items()}
    chunks = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, end = ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[start + 9:end])))
        msgs = tuple((topics[r.channel_id], r.log_time, r.publish_time, r.sequence, r.data)
                     for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message))
        chunks.append((start, end, msgs))
    records = []
    pos = 8
    while True:  # the intact file: every record is (opcode u8, length u64, body)
        op, length = struct.unpack_from("<BQ", data, pos)
        records.append((op, pos, pos + 9 + length))
        pos += 9 + length
        if op == 0x02:
            break
    assert pos + 8 == len(data)
    return Layout(path, data, tuple(chunks), tuple(records))


def frames(n: int) -> list[tuple[int, bytes]]:
    sim = SonarSimulator(PoolMap.rectangle(25, 7), SonarSimConfig(range_m=5.0, step_grad=4),
                         rng=np.random.default_rng(11))
    pings = sim.sweep(static_trajectory(21.0, 3.0, 0.0), 10**9, list(range(0, 4 * n, 4)))
    return [(p.t_ns, DeviceData(mode=1, gain_setting=1, angle=p.angle_grad,
                                transmit_duration=p.transmit_duration_us,
                                sample_period=p.sample_period_ticks, transmit_frequency=750,
                                number_of_samples=p.n_samples, data=p.intensities.tobytes()).encode(2, 0))
            for p in pings]


def write_log(path: Path, compression: Any = "zstd", n_pings: int = 60) -> None:
    """A small navfilter log with many chunks: raw frames, LaserScans, JSON estimates, events."""
    rng = np.random.default_rng(5)
    sim = SonarSimulator(PoolMap.rectangle(25, 7), SonarSimConfig(range_m=5.0, step_grad=4),
                         rng=np.random.default_rng(11))
    pings = sim.sweep(static_trajectory(21.0, 3.0, 0.0), 10**9, list(range(0, 4 * n_pings, 4)))
    P = np.diag(rng.uniform(0.01, 0.1, DIM))
    with Recorder(path, config_toml="[x]\n", metadata={}, chunk_size=4096, compression=compression) as rec:
        rec.map(PoolMap.rectangle(25, 7), 10**9 - 1)
        for (t, frame), p in zip(frames(n_pings), pings, strict=True):
            rec.raw("sonar", t, frame)
            rec.ping(p, SonarMount(), 1500.0)
            for j in range(3):
                rec.raw("mavlink", t + j * 10 * MS, rng.bytes(int(rng.integers(20, 60))))
            rec.estimate(StepOutput(t, Belief(t, rng.normal(size=DIM), P), (), True), 0.0)
            if p.angle_grad % 40 == 0:
                rec.event(t, "tick", {"angle": p.angle_grad})


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Layout:
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    write_log(path)
    return layout_of(path)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("scratch")


def read(path: Path, topics: Any = None) -> tuple[LogFile, list[Msg]]:
    lf = LogFile.open(path)
    return lf, [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data) for m in lf.messages(topics)]


# ------------------------------------------------------------------------------------------
# Intact files
# ------------------------------------------------------------------------------------------


def test_an_intact_log_reads_whole_and_in_file_order(log: Layout) -> None:
    assert len(log.chunks) > 30
    lf, msgs = read(log.path)
    assert msgs == log.messages
    with open(log.path, "rb") as f:
        stock = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                 for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert msgs == stock
    r = lf.report
    assert (r.complete, r.chunks, r.chunks_corrupt, r.bytes_lost, r.problems) == (
        True, len(log.chunks), 0, 0, ())
    assert r.bytes_total == len(log.data) and r.messages == len(msgs) and r.navfilter_log
    # File order is not log-time order here (raw MAVLink reads run ahead of the ping estimates).
    times = [m[1] for m in msgs]
    assert times != sorted(times)
    # A topic filter gives the same messages of that topic; the report still counts them all.
    _lf2, only = read(log.path, ["/raw/sonar"])
    assert only == [m for m in msgs if m[0] == "/raw/sonar"] and _lf2.report.messages == len(msgs)


def test_the_stock_seeking_reader_recovers_nothing_from_a_truncated_log(log: Layout, scratch: Path) -> None:
    cut = scratch / "half.mcap"
    cut.write_bytes(log.data[: len(log.data) // 2])
    got = []
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever it raises
        for item in make_reader(f).iter_messages():
            got.append(item)
    assert got == []
    _lf, msgs = read(cut)
    assert len(msgs) > len(log.messages) // 3


# ------------------------------------------------------------------------------------------
# Truncation
# ------------------------------------------------------------------------------------------


def expected_after_cut(log: Layout, cut: int) -> tuple[list[Msg], int, int]:
    """Messages of the chunks complete before ``cut``, the number of those chunks, bytes lost."""
    done = [c for c in log.chunks if c[1] <= cut]
    last_end = max([8] + [end for _op, _s, end in log.records if end <= cut])
    lost = 0 if cut == len(log.data) else cut - last_end
    return [m for _s, _e, ms in done for m in ms], len(done), lost


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0))
def test_any_cut_recovers_exactly_the_complete_chunks_before_it(log: Layout, scratch: Path,
                                                                frac: float) -> None:
    cut = 8 + round(frac * (len(log.data) - 8))
    path = scratch / "cut.mcap"
    path.write_bytes(log.data[:cut])
    lf, msgs = read(path)
    expected, n_chunks, lost = expected_after_cut(log, cut)
    r = lf.report
    assert msgs == expected
    assert (r.chunks, r.chunks_corrupt, r.bytes_lost, r.bytes_total) == (n_chunks, 0, lost, cut)
    assert r.complete == (cut == len(log.data))
    assert r.last_log_time_ns == (max(m[1] for m in expected) if expected else None)
    assert (len(r.problems) == 1) == (lost > 0) and r.messages == len(expected)
    # The topics and metadata come from outside the chunks: known at open, before any chunk is read.
    assert lf.is_navfilter_log == (cut >= lf_metadata_end(log))
    assert {m[0] for m in expected} <= set(LogFile.open(path).topics)


def lf_metadata_end(log: Layout) -> int:
    """End of the ``navfilter`` metadata record (the second record, after the Header)."""
    assert log.records[1][0] == 0x0C
    return log.records[1][2]


@pytest.mark.parametrize("where", ["inside the first chunk", "middle", "inside the summary", "in the magic"])
def test_cuts_at_named_places(log: Layout, scratch: Path, where: str) -> None:
    first, mid = log.chunks[0], log.chunks[len(log.chunks) // 2]
    data_end = max(end for op, _s, end in log.records if op == 0x0F)
    cut = {"inside the first chunk": (first[0] + first[1]) // 2, "middle": mid[1],
           "inside the summary": data_end + 50, "in the magic": len(log.data) - 3}[where]
    path = scratch / "named.mcap"
    path.write_bytes(log.data[:cut])
    lf, msgs = read(path)
    expected, _n, lost = expected_after_cut(log, cut)
    assert msgs == expected and lf.report.bytes_lost == lost
    if where == "middle":
        assert lost == 0 and lf.report.problems == () and not lf.report.complete
    if where in ("inside the summary", "in the magic"):
        assert msgs == log.messages and lost > 0


@pytest.mark.parametrize("cut", [0, 3, 7])
def test_a_cut_inside_the_magic_is_not_mcap(log: Layout, scratch: Path, cut: int) -> None:
    path = scratch / f"tiny{cut}.mcap"
    path.write_bytes(log.data[:cut])
    with pytest.raises(LogError, match="empty|only") as e:
        LogFile.open(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


# ------------------------------------------------------------------------------------------
# Corruption
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def logs_by_compression(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Layout]:
    out = {}
    for comp in ("none", "zstd", "lz4"):
        path = tmp_path_factory.mktemp(comp) / "run.mcap"
        write_log(path, compression=comp, n_pings=30)
        out[comp] = layout_of(path)
    return out


@pytest.mark.parametrize("comp", ["none", "zstd", "lz4"])
@pytest.mark.parametrize("which", [0, 1, 7, -1])
def test_a_corrupt_byte_in_a_chunk_skips_that_chunk_only(
        logs_by_compression: dict[str, Layout], scratch: Path, comp: str, which: int,
        caplog: pytest.LogCaptureFixture) -> None:
    log = logs_by_compression[comp]
    start, end, lost_msgs = log.chunks[which]
    # Flip one byte in the middle of the chunk's (compressed) records.
    clen = struct.unpack_from("<I", log.data, start + 9 + 28)[0]
    data_start = start + 9 + 32 + clen + 8
    at = (data_start + end) // 2
    bad = bytearray(log.data)
    bad[at] ^= 0x5A
    path = scratch / f"flip-{comp}.mcap"
    path.write_bytes(bytes(bad))
    with caplog.at_level(logging.WARNING, logger="navfilter.runtime.logfile"):
        lf, msgs = read(path)
    r = lf.report
    assert msgs == [m for s, _e, ms in log.chunks if s != start for m in ms]
    assert lost_msgs and (r.chunks, r.chunks_corrupt) == (len(log.chunks), 1)
    assert r.bytes_lost == end - start and r.complete
    assert any(f"offset {start}" in p for p in r.problems)
    assert [rec.levelname for rec in caplog.records] == ["WARNING"] and f"offset {start}" in caplog.text
    # Unfinished as well (no summary to fall back on): the first chunk holds the Schema and
    # Channel records, and their copies outside the chunks keep every later message named.
    path.write_bytes(bytes(bad[:log.chunks[-1][1]]))
    lf, msgs = read(path)
    assert msgs == [m for s, _e, ms in log.chunks if s != start for m in ms]
    assert lf.report.chunks_corrupt == 1 and lf.report.messages_unknown_channel == 0
    later = list(lf.messages(["/filter/estimate"]))
    assert later and all(lf.decode_json(m)["t_ns"] == m.log_time_ns for m in later)


@pytest.mark.parametrize("which", [0, 5])
def test_a_damaged_chunk_header_resynchronises_at_the_next_chunk(log: Layout, scratch: Path,
                                                                 which: int) -> None:
    start, end, _ = log.chunks[which]
    bad = bytearray(log.data)
    bad[start + 1:start + 9] = struct.pack("<Q", struct.unpack_from("<Q", log.data, start + 1)[0] + 3)
    path = scratch / "header.mcap"
    path.write_bytes(bytes(bad))
    lf, msgs = read(path)
    nxt = min(s for op, s, _e in log.records if op in (0x06, 0x0C) and s > start)
    assert msgs == [m for s, _e, ms in log.chunks if s != start for m in ms]
    r = lf.report
    assert r.chunks_corrupt == 1 and r.bytes_lost == nxt - start and r.complete


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0, exclude_max=True), xor=st.integers(1, 255))
def test_a_flipped_byte_anywhere_never_raises_and_costs_at_most_its_chunk(
        logs_by_compression: dict[str, Layout], scratch: Path, frac: float, xor: int) -> None:
    log = logs_by_compression["none"]
    at = 8 + int(frac * (len(log.data) - 8))
    bad = bytearray(log.data)
    bad[at] ^= xor
    path = scratch / "anywhere.mcap"
    path.write_bytes(bytes(bad))
    lf, msgs = read(path)
    hit = [c for c in log.chunks if c[0] <= at < c[1]]
    without = [m for s, e, ms in log.chunks if not s <= at < e for m in ms]
    assert msgs in (without, log.messages)
    # At most one chunk counted corrupt: the one hit, or a record whose opcode byte the flip
    # turned into a chunk's (it is then reported as a damaged chunk header).
    assert lf.report.chunks_corrupt <= 1
    if hit and msgs == without:
        assert lf.report.chunks_corrupt == 1 and lf.report.bytes_lost >= hit[0][1] - hit[0][0]


# ------------------------------------------------------------------------------------------
# A writer that died
# ------------------------------------------------------------------------------------------


def test_an_unclosed_writer_loses_at_most_the_last_flush_period(tmp_path: Path) -> None:
    path, copy = tmp_path / "live.mcap", tmp_path / "copy.mcap"
    rec = Recorder(path, config_toml="", metadata={}, flush_period_s=0.5)
    written = []
    for i in range(300):  # 3 s of log time at 100 Hz
        t = 10**9 + i * 10 * MS
        data = i.to_bytes(4, "little") * 10
        rec.raw("mavlink", t, data)
        written.append((t, data))
    copy.write_bytes(path.read_bytes())  # what a SIGKILL would leave: no close(), no summary
    lf, msgs = read(copy)
    r = lf.report
    assert not r.complete and r.chunks_corrupt == 0
    assert [(m[1], m[4]) for m in msgs] == written[: len(msgs)]
    assert r.last_log_time_ns is not None and r.last_log_time_ns >= written[-1][0] - 500 * MS
    assert len(msgs) < len(written)  # the open chunk is really not on disk
    # An idle loop's maybe_flush() writes it out once the period since the last flush (which
    # came with the last message recovered) has passed.
    last_flush = msgs[-1][1]
    rec.maybe_flush(last_flush + 499 * MS)
    copy.write_bytes(path.read_bytes())
    assert len(read(copy)[1]) == len(msgs)
    rec.maybe_flush(last_flush + 500 * MS)
    copy.write_bytes(path.read_bytes())
    assert [(m[1], m[4]) for m in read(copy)[1]] == written
    rec.close()
    assert [(m[1], m[4]) for m in read(path)[1]] == written and LogFile.open(path).report.complete


SIGKILLED = r"""
import sys, time
from navfilter.runtime.recorder import Recorder
rec = Recorder(sys.argv[1], config_toml="", metadata={}, flush_period_s=0.2)
i = 0
while True:
    t = time.monotonic_ns()
    rec.raw("mavlink", t, i.to_bytes(8, "little") * 8)
    print(t, flush=True)
    i += 1
    time.sleep(0.002)
"""


def test_a_sigkilled_writer_leaves_everything_but_the_last_flush_period(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", SIGKILLED, str(path)], stdout=subprocess.PIPE,
                            text=True, cwd=REPO)
    assert proc.stdout is not None
    printed = []
    try:
        for line in proc.stdout:
            printed.append(int(line))
            if printed[-1] - printed[0] > 1_200 * MS:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        rest, _ = proc.communicate(timeout=10)
    printed += [int(x) for x in rest.split()]
    assert proc.returncode == -signal.SIGKILL
    lf, msgs = read(path)
    r = lf.report
    assert not r.complete and r.chunks_corrupt == 0 and msgs
    assert [m[4] for m in msgs] == [i.to_bytes(8, "little") * 8 for i in range(len(msgs))]
    # The last message may have been written (and flushed) just before its line was printed.
    assert len(msgs) <= len(printed) + 1
    n = min(len(msgs), len(printed))
    assert [m[1] for m in msgs[:n]] == printed[:n]
    # A flush follows every 0.2 s of log time, so the last flushed message is less than 0.2 s
    # older than the last one written (and so than the last one printed).
    assert r.last_log_time_ns is not None and r.last_log_time_ns > printed[-1] - 200 * MS


# ------------------------------------------------------------------------------------------
# Other programs' MCAPs, and files that are not MCAP
# ------------------------------------------------------------------------------------------


def _pose(i: int) -> PoseInFrame:
    p = PoseInFrame(frame_id="map")
    p.pose.position.x = i * 0.5
    p.pose.orientation.w = 1.0
    return p


def test_an_mcap_from_another_program_is_read_and_said_to_be_foreign(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f, ProtobufWriter(f, chunk_size=512) as w:
        for i in range(60):
            w.write_message("/pose", _pose(i), log_time=i * MS, publish_time=i * MS, sequence=i)
    lf, msgs = read(path)
    assert len(msgs) == 60 and not lf.is_navfilter_log and not lf.report.navfilter_log
    assert lf.topics == {"/pose": ("foxglove.PoseInFrame", "protobuf")} and lf.report.complete
    assert "mcap-protobuf-support" in lf.library and lf.metadata == {}
    got = [lf.decode_proto(m) for m in lf.messages()]
    assert [g.pose.position.x for g in got] == [i * 0.5 for i in range(60)]
    with pytest.raises(LogError, match="not json"):
        lf.decode_json(next(iter(lf.messages())))
    # Truncated: its channels live only inside chunks and in the lost summary; they are learnt
    # from the chunks as the messages come.
    lay = layout_of(path)
    cut = lay.chunks[len(lay.chunks) // 2][1] + 5
    (tmp_path / "other-cut.mcap").write_bytes(lay.data[:cut])
    lf2, msgs2 = read(tmp_path / "other-cut.mcap")
    assert msgs2 == expected_after_cut(lay, cut)[0] and lf2.topics == lf.topics
    assert lf2.decode_proto(next(iter(lf2.messages()))).pose.position.x == 0.0


def test_an_unchunked_mcap_gives_every_whole_message_before_a_cut(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f, use_chunking=False, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("Thing", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/thing", "json", sid)
        for i in range(40):
            w.add_message(cid, i * MS, b'{"i":%d}' % i, i * MS, i)
            if i == 30:  # a private record (opcode 0x80-0xFF) of the writing program
                f.write(b"\x90" + struct.pack("<Q", 5) + b"hello")
        w.finish()
    data = path.read_bytes()
    full = LogFile.open(path)
    assert [full.decode_json(m)["i"] for m in full.messages()] == list(range(40))
    assert full.report.complete and full.report.bytes_lost == 0 and len(full.report.problems) == 1
    assert "private record opcode 0x90" in full.report.problems[0]
    ends = []
    pos = 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        if op == 0x05:
            ends.append(pos)
        if op == 0x02:
            break
    cut = (ends[20] + ends[21]) // 2
    (tmp_path / "flat-cut.mcap").write_bytes(data[:cut])
    lf = LogFile.open(tmp_path / "flat-cut.mcap")
    msgs = list(lf.messages())
    assert [lf.decode_json(m) for m in msgs] == [{"i": i} for i in range(21)]
    assert [m.sequence for m in msgs] == list(range(21))
    assert lf.report.bytes_lost == cut - ends[20] and lf.report.chunks == 0 and not lf.report.complete


@pytest.mark.parametrize("content", [b"hello, this is text\n", b"\x89PNG\r\n\x1a\n" + bytes(100), b""])
def test_files_that_are_not_mcap_give_one_line(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notmcap.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as e:
        LogFile.open(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and ("not an MCAP" in msg or "empty" in msg)


def test_missing_paths_and_directories_give_one_line(tmp_path: Path) -> None:
    for p, what in ((tmp_path / "nope.mcap", "does not exist"), (tmp_path, "directory")):
        with pytest.raises(LogError, match=what) as e:
            LogFile.open(p)
        assert "\n" not in str(e.value)
