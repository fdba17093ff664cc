"""Ping Viewer log reader: the two real recordings (against brping), synthetic logs, damage.

The real recordings live outside the repository (../shared/data from the repo root, see
shared/data/README.md); those tests skip when the folder is absent. Synthetic logs are written
here with the same QDataStream layout, so the format logic is tested everywhere.
"""

from __future__ import annotations

import contextlib
import io
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from brping import PingMessage, PingParser
from brping import definitions as brdefs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sonar.errors import LogFormatError, ProtocolError
from sonar.messages import DeviceData, DeviceInformation, decode
from sonar.pingviewer import PingViewerLog, parse_pingviewer, read_pingviewer
from sonar.protocol import PacketParser, decode_frame, encode_packet

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ping-viewer"
SECTOR = DATA / "pool-sector-5m.bin"
FULL_TURN = DATA / "full-turn-10m-in-air.bin"
needs_data = pytest.mark.skipif(not SECTOR.exists(), reason=f"real recordings absent ({DATA})")


# --- a small QDataStream writer for synthetic logs -------------------------------------------


def _qstring(text: str | None) -> bytes:
    if text is None:
        return b"\xff\xff\xff\xff"
    raw = text.encode("utf-16-be")
    return struct.pack(">I", len(raw)) + raw


def _header(version: int = 1, tag: str | None = "") -> bytes:
    return (
        _qstring("PingViewer sensor log file")
        + struct.pack(">I", version)
        + b"".join(_qstring(s) for s in ("abc1234", "2026-12-01T10:00:00+00:00", tag, "Linux", "6"))
        + struct.pack(">ii", 1, 2)
    )


def _record(timestamp: str, frame: bytes) -> bytes:
    return _qstring(timestamp) + struct.pack(">I", len(frame)) + frame


def _ts(ms: int) -> str:
    s, ms = divmod(ms, 1000)
    m, s = divmod(s, 60)
    h, m = divmod(m, 60)
    return f"{h:02d}:{m:02d}:{s:02d}.{ms:03d}"


def _ping_frame(angle: int, n: int = 50, fill: int = 7) -> bytes:
    return DeviceData(1, 0, angle, 27, 222, 750, n, bytes([fill]) * n).encode()


# --- the real recordings ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def sector() -> PingViewerLog:
    return read_pingviewer(SECTOR)


@pytest.fixture(scope="module")
def full_turn() -> PingViewerLog:
    return read_pingviewer(FULL_TURN)


@needs_data
def test_header_of_the_real_recordings(sector: PingViewerLog, full_turn: PingViewerLog) -> None:
    for log in (sector, full_turn):
        h = log.header
        assert (h.version, h.git_hash, h.build_date) == (1, "36168c2", "2022-03-07T11:50:10-03:00")
        assert (h.tag, h.os_name, h.os_version) == ("", "Windows 10 Version 2009", "10")
        assert (h.sensor_family, h.sensor_type, h.length_bytes) == (1, 2, 202)
        assert not log.truncated and log.message == ""


@needs_data
def test_sector_recording_counts_and_settings(sector: PingViewerLog) -> None:
    c = sector.counts
    assert (c.records, c.pings, c.non_ping_messages, c.bad_records) == (530, 505, 22, 3)
    assert (c.bad_payloads, c.bad_angles, c.time_reversals, c.resyncs) == (0, 0, 0, 0)
    assert dict(sector.message_counts) == {2300: 505, 4: 22}
    assert all("incomplete frame" in p for p in sector.problems) and len(sector.problems) == 3
    pings = sector.pings()
    assert len(pings) == 505
    # data README: first 2 pings at sample_period 88, then 222 ticks x 1200 samples, 27 us,
    # 750 kHz, gain 0, mode 1; sector 150..250 grad.
    assert [p.sample_period_ticks for p in pings[:2]] == [88, 88]
    assert {
        (p.sample_period_ticks, p.n_samples, p.transmit_duration_us, p.transmit_frequency_khz,
         p.gain_setting, p.mode)
        for p in pings[2:]
    } == {(222, 1200, 27, 750, 0, 1)}
    angles = np.array([p.angle_grad for p in pings])
    assert angles.min() == 150 and angles.max() == 250
    assert set(np.abs(np.diff(angles[2:]))) <= {0, 1}  # 1 grad steps, reversing at the ends
    t_s = np.array([p.t_ns for p in pings]) / 1e9
    assert np.all(np.diff(t_s) >= 0)
    assert t_s[-1] - t_s[0] == pytest.approx(25.655, abs=1e-9)  # README: 505 pings over 25.7 s
    assert sector.records[0].timestamp == "00:00:00.299"


@needs_data
def test_full_turn_recording_counts_and_settings(full_turn: PingViewerLog) -> None:
    c = full_turn.counts
    assert (c.records, c.pings, c.non_ping_messages, c.bad_records) == (1179, 1153, 22, 4)
    pings = full_turn.pings()
    # README says 444 ticks; measured: the first 14 pings are at 88 (1) and 222 (13).
    periods = Counter(p.sample_period_ticks for p in pings)
    assert periods == {88: 1, 222: 13, 444: 1139}
    assert {(p.n_samples, p.transmit_duration_us) for p in pings if p.sample_period_ticks == 444} \
        == {(1200, 53)}
    angles = {p.angle_grad for p in pings}
    assert angles == set(range(400))
    assert (pings[-1].t_ns - pings[0].t_ns) / 1e9 == pytest.approx(59.642, abs=1e-9)


def _brping_fields(frame: bytes) -> PingMessage | None:
    """brping's decode of one record, or None where brping fails (it raises or prints)."""
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            msg = PingMessage(msg_data=bytearray(frame))
        except struct.error:
            return None
    return msg if msg.verify_checksum() else None


@needs_data
@pytest.mark.parametrize("path, n_pings", [(SECTOR, 505), (FULL_TURN, 1153)])
def test_every_record_agrees_with_brping(path: Path, n_pings: int) -> None:
    log = read_pingviewer(path)
    agreed = Counter[int]()
    for record in log.records:
        theirs = _brping_fields(record.frame)
        try:
            packet = decode_frame(record.frame)
            ours = decode(packet)
        except ProtocolError:
            assert theirs is None, f"record {record.index}: brping decodes what we reject"
            continue
        assert theirs is not None, f"record {record.index}: we decode what brping rejects"
        assert theirs.message_id == ours.MESSAGE_ID
        assert (theirs.src_device_id, theirs.dst_device_id) == (2, 0)  # the Ping360 sends src 2
        assert (packet.src_device_id, packet.dst_device_id) == (2, 0)
        for name in brdefs.payload_dict_all[ours.MESSAGE_ID]["field_names"]:
            value = getattr(ours, name)
            if isinstance(value, bytes):
                assert bytes(getattr(theirs, name)) == value
            else:
                assert getattr(theirs, name) == value, (record.index, name)
        agreed[ours.MESSAGE_ID] += 1
    assert agreed[2300] == n_pings and agreed[4] == 22
    assert sum(agreed.values()) == log.counts.packets
    assert len(log.records) - sum(agreed.values()) == log.counts.bad_records
    info = [decode(decode_frame(r.frame)) for r in log.records[:1]]
    assert info == [DeviceInformation(2, 67, 3, 1, 1, 0)]  # Ping360, revision 67, firmware 3.1.1


@needs_data
def test_one_parser_across_records_keeps_sync_where_brping_loses_pings(
    sector: PingViewerLog,
) -> None:
    stream = b"".join(r.frame for r in sector.records)
    ours = PacketParser()
    ids = Counter(p.message_id for p in ours.feed(stream) + ours.flush())
    assert ids == {2300: 505, 4: 22}  # each cut frame costs nothing but itself
    assert ours.checksum_errors >= 3
    theirs = PingParser()
    n_theirs = 0
    for byte in stream:
        if theirs.parse_byte(byte) == PingParser.NEW_MESSAGE and theirs.rx_msg.message_id == 2300:
            n_theirs += 1
    assert n_theirs == 502  # brping drops the frame after each of the 3 cut ones (brping-notes)


@needs_data
def test_truncated_real_file_keeps_every_complete_record(tmp_path: Path) -> None:
    data = SECTOR.read_bytes()
    full = parse_pingviewer(data)
    ends = [r.offset for r in full.records[1:]] + [len(data)]
    cuts = [203, 220, 251, full.records[100].offset, full.records[100].offset + 30,
            full.records[257].offset + 500, len(data) - 1]
    for cut in cuts:
        path = tmp_path / f"cut{cut}.bin"
        path.write_bytes(data[:cut])
        log = read_pingviewer(path)
        complete = [r for r, end in zip(full.records, ends, strict=True) if end <= cut]
        assert log.records == tuple(complete)
        assert log.truncated == (cut not in ends and cut != 202)
        if log.truncated:
            assert str(path) in log.message and f"kept {len(complete)} complete" in log.message
        assert [p.angle_grad for p in log.pings()] == [
            p.angle_grad for p in full.pings()[: len(log.pings())]
        ]
    # exactly at a record boundary: nothing is missing, nothing is flagged
    at_boundary = parse_pingviewer(data[: full.records[300].offset])
    assert not at_boundary.truncated and len(at_boundary.records) == 300


@needs_data
@pytest.mark.parametrize("cut", [0, 1, 4, 30, 56, 60, 100, 201])
def test_truncated_header_is_a_clear_error(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "short.bin"
    path.write_bytes(SECTOR.read_bytes()[:cut])
    with pytest.raises(LogFormatError, match=r"short\.bin: (empty file|header truncated)"):
        read_pingviewer(path)


def _signature(p: object) -> tuple[int, bytes]:
    return p.angle_grad, p.intensities.tobytes()  # type: ignore[attr-defined]


@needs_data
@pytest.mark.parametrize("seed", range(6))
def test_flipped_bytes_never_give_a_wrong_ping(tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    data = bytearray(SECTOR.read_bytes())
    clean = parse_pingviewer(bytes(data)).pings()
    n_flips = 8
    for pos in rng.integers(202, len(data), n_flips):
        data[pos] ^= int(rng.integers(1, 256))
    path = tmp_path / "flipped.bin"
    path.write_bytes(bytes(data))
    log = read_pingviewer(path)
    got = [_signature(p) for p in log.pings()]
    want = [_signature(p) for p in clean]
    # every ping returned is an original ping, in order; each flip costs at most two records
    it = iter(want)
    assert all(any(g == w for w in it) for g in got)
    assert len(got) >= len(want) - 2 * n_flips
    c = log.counts
    lost = len(want) - len(got)
    assert lost <= c.bad_records + c.resyncs + c.bad_payloads + c.bad_angles + (
        1 if log.truncated else 0
    ) + n_flips


@needs_data
@pytest.mark.parametrize("where", [0, 2, 3, 4, 5, 9, 26, 27, 28, 30, 31, 32, 33, 35, 100])
@pytest.mark.parametrize("mask", [0x01, 0x80])
def test_flipped_record_structure_loses_at_most_two_records(where: int, mask: int) -> None:
    # ``where`` is relative to a record's start: 0-3 timestamp length, 4-27 timestamp (UTF-16),
    # 28-31 frame length, 32- the frame ('B', 'R', payload_length, id, ...).
    data = bytearray(SECTOR.read_bytes())
    clean = parse_pingviewer(bytes(data))
    target = clean.records[100]
    data[target.offset + where] ^= mask
    log = parse_pingviewer(bytes(data))
    got = [_signature(p) for p in log.pings()]
    want = [_signature(p) for p in clean.pings()]
    it = iter(want)
    assert all(any(g == w for w in it) for g in got)
    assert len(want) - 2 <= len(got) <= len(want)
    assert len(log.records) >= len(clean.records) - 2
    if len(got) < len(want):  # a lost ping is always accounted for
        c = log.counts
        assert c.bad_records + c.resyncs + c.bad_payloads + c.bad_angles >= 1
    if 4 <= where < 28 and len(got) == len(want):  # the timestamp was read: where does it go?
        t = {r.index: r.t_ns for r in log.records}[100]
        if t != target.t_ns and t > log.records[101].t_ns:
            assert log.counts.time_reversals == 1  # a later time is caught by the next record


@needs_data
def test_flipped_magic_is_rejected(tmp_path: Path) -> None:
    data = bytearray(SECTOR.read_bytes())
    data[10] ^= 0x20
    path = tmp_path / "nomagic.bin"
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match=r"nomagic\.bin: not a Ping Viewer sensor log"):
        read_pingviewer(path)


def test_random_and_text_files_are_rejected(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    cases = {
        "random.bin": rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        "notes.txt": b"PingViewer sensor log file\n" * 10,
        "empty.bin": b"",
        "frames.bin": _ping_frame(10) * 3,
    }
    for name, content in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(LogFormatError) as info:
            read_pingviewer(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_unsupported_version_and_damaged_header() -> None:
    with pytest.raises(LogFormatError, match="unsupported log version 7"):
        parse_pingviewer(_header(version=7), name="v7.bin")
    damaged = bytearray(_header())
    damaged[60:64] = struct.pack(">I", 100_000)  # the git-hash string length
    with pytest.raises(LogFormatError, match="v.bin: damaged header: header git hash length"):
        parse_pingviewer(bytes(damaged), name="v.bin")


# --- synthetic logs --------------------------------------------------------------------------


def test_synthetic_log_counts_every_kind_of_damage() -> None:
    good = [_ping_frame(a, fill=a) for a in (0, 1, 2)]
    bad_angle = _ping_frame(400)
    wrong_length = bytearray(encode_packet(2300, DeviceData(1, 0, 3, 27, 222, 750, 4, b"abcd")
                                           .pack()[:-1]))
    info = DeviceInformation(2, 0, 3, 3, 1).encode()
    cut = good[0][:30]
    bad_checksum = bytearray(good[1])
    bad_checksum[-1] ^= 0xFF
    frames = [info, good[0], bad_angle, bytes(wrong_length), cut, bytes(bad_checksum),
              good[1] + good[2]]
    data = _header(tag=None) + b"".join(_record(_ts(100 * i), f) for i, f in enumerate(frames))
    log = parse_pingviewer(data, name="synthetic.bin")
    c = log.counts
    assert log.header.tag == "" and log.header.os_name == "Linux"
    assert (c.records, c.packets, c.pings, c.non_ping_messages) == (7, 6, 3, 1)
    assert (c.bad_angles, c.bad_payloads, c.bad_records) == (1, 1, 3)
    assert not log.truncated and c.resyncs == 0
    pings = log.pings()
    assert [p.angle_grad for p in pings] == [0, 1, 2]
    assert [p.t_ns for p in pings] == [100_000_000, 600_000_000, 600_000_000]
    assert pings[1].intensities.tolist() == [1] * 50
    joined = "\n".join(log.problems)
    assert "head angle 400" in joined and "data_length" in joined
    assert "incomplete frame: 30 of 74 bytes" in joined and "2 frames" in joined


def test_midnight_wrap_and_time_reversal() -> None:
    stamps = ["23:59:59.900", "00:00:00.100", "00:00:00.050", "00:00:01.000"]
    data = _header() + b"".join(_record(t, _ping_frame(i)) for i, t in enumerate(stamps))
    log = parse_pingviewer(data)
    assert [p.t_ns for p in log.pings()] == [0, 200_000_000, 150_000_000, 1_100_000_000]
    assert log.counts.time_reversals == 1


def test_corrupt_record_length_resyncs_to_the_next_record() -> None:
    records = [_record(_ts(50 * i), _ping_frame(i)) for i in range(5)]
    damaged = bytearray(records[2])
    damaged[27:31] = struct.pack(">I", 0x7FFF_0000)  # the frame length of record 2
    data = _header() + b"".join(records[:2]) + bytes(damaged) + b"".join(records[3:])
    log = parse_pingviewer(data)
    assert [p.angle_grad for p in log.pings()] == [0, 1, 3, 4]
    assert log.counts.resyncs == 1 and log.counts.skipped_bytes == len(damaged)
    assert not log.truncated


def test_garbage_tail_is_reported() -> None:
    data = _header() + _record(_ts(0), _ping_frame(5)) + b"\x00\x00\x00\x99garbage"
    log = parse_pingviewer(data, name="tail.bin")
    assert [p.angle_grad for p in log.pings()] == [5]
    assert log.truncated and log.message.startswith("tail.bin: unreadable data from byte")


@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_random_damage_never_raises_anything_but_log_format_error(data: st.DataObject) -> None:
    frames = [_ping_frame(i % 400, n=20, fill=i) for i in range(6)]
    log_bytes = bytearray(
        _header() + b"".join(_record(_ts(10 * i), f) for i, f in enumerate(frames))
    )
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(log_bytes) - 1))
        log_bytes[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(log_bytes)))
    try:
        log = parse_pingviewer(bytes(log_bytes[:cut]))
    except LogFormatError:
        return
    originals = {(p.angle_grad, p.intensities.tobytes()) for p in
                 parse_pingviewer(_header() + b"".join(_record(_ts(0), f) for f in frames)).pings()}
    for p in log.pings():
        assert (p.angle_grad, p.intensities.tobytes()) in originals
