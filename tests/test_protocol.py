"""Ping-protocol framing: spec examples, encode → parse round trips, stream splits, damage.

The streaming parser must return exactly the good frames, whatever the chunking, and survive any
garbage: these are property tests over random frames, random split points, random garbage, random
corrupted bytes and absurd length fields.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sonar.errors import ChecksumError, ProtocolError
from sonar.protocol import (
    DEFAULT_MAX_PAYLOAD_LENGTH,
    Packet,
    PacketParser,
    checksum,
    decode_frame,
    encode_packet,
)

u8 = st.integers(0, 0xFF)
packets = st.builds(
    Packet,
    message_id=st.integers(0, 0xFFFF),
    payload=st.binary(max_size=300),
    src_device_id=u8,
    dst_device_id=u8,
)
packet_lists = st.lists(packets, min_size=1, max_size=12)


def _stream(items: list[Packet]) -> bytes:
    return b"".join(p.encode() for p in items)


def _feed_all(parser: PacketParser, chunks: list[bytes]) -> list[Packet]:
    out: list[Packet] = []
    for chunk in chunks:
        out += parser.feed(chunk)
    return out + parser.flush()


def _spans(stream: bytes, out: list[Packet]) -> list[tuple[int, int]]:
    """Where each returned packet lies in ``stream``: packets are disjoint and in order, and the
    parser takes the first valid frame at or after the previous one's end."""
    spans, end = [], 0
    for p in out:
        at = stream.find(p.encode(), end)
        assert at >= 0
        spans.append((at, at + p.frame_length))
        end = at + p.frame_length
    return spans


def test_spec_examples_byte_exact() -> None:
    # PROTOCOLS.md §1.1 / §1.2: general_request(protocol_version) and motor_off.
    assert encode_packet(6, b"\x05\x00") == bytes.fromhex("42 52 02 00 06 00 00 00 05 00 a1 00")
    assert encode_packet(2903) == bytes.fromhex("42 52 00 00 57 0b 00 00 f6 00")
    frame = encode_packet(2300, bytes(14 + 1200))
    assert len(frame) == 1224
    assert struct.unpack_from("<H", frame, 2)[0] == 1214


def test_checksum_is_byte_sum_mod_65536() -> None:
    assert checksum(b"\xff" * 300) == (255 * 300) & 0xFFFF
    frame = encode_packet(2300, b"\xff" * 1214, src=7, dst=9)
    assert struct.unpack_from("<H", frame, len(frame) - 2)[0] == sum(frame[:-2]) % 65536


@given(packets)
def test_encode_decode_frame_round_trip(p: Packet) -> None:
    frame = p.encode()
    assert len(frame) == p.frame_length == len(p.payload) + 10
    assert decode_frame(frame) == p
    assert PacketParser(max_payload_length=0xFFFF).feed(frame) == [p]


def test_decode_frame_errors_name_the_values() -> None:
    frame = encode_packet(2300, b"abc")
    with pytest.raises(ProtocolError, match="shorter than 10"):
        decode_frame(frame[:9])
    with pytest.raises(ProtocolError, match="starts with"):
        decode_frame(b"XR" + frame[2:])
    with pytest.raises(ProtocolError, match="payload_length 3 implies 13"):
        decode_frame(frame + b"\x00")
    bad = bytearray(frame)
    bad[9] ^= 0x01
    with pytest.raises(ChecksumError, match="checksum 0x") as info:
        decode_frame(bytes(bad))
    assert isinstance(info.value, ProtocolError)


def test_encode_rejects_out_of_range() -> None:
    with pytest.raises(ProtocolError, match="70000"):
        encode_packet(70000)
    with pytest.raises(ProtocolError, match="src=256"):
        encode_packet(1, src=256)
    with pytest.raises(ProtocolError, match="65536 bytes"):
        encode_packet(1, bytes(65536))


@settings(max_examples=60)
@given(packet_lists, st.data())
def test_random_splits_give_the_same_packets(items: list[Packet], data: st.DataObject) -> None:
    stream = _stream(items)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=30)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    parser = PacketParser(max_payload_length=0xFFFF)
    out: list[Packet] = []
    for chunk in chunks:
        out += parser.feed(chunk)
    assert out == items
    assert (parser.packets, parser.checksum_errors, parser.garbage_bytes) == (len(items), 0, 0)
    assert (parser.oversize_frames, parser.buffered) == (0, 0)


def test_byte_by_byte_feeding() -> None:
    items = [Packet(2300, bytes(range(256)) * 4), Packet(6, b"\x05\x00"), Packet(2903, b"")]
    parser = PacketParser()
    out = [p for b in _stream(items) for p in parser.feed(bytes([b]))]
    assert out == items


garbage_without_start = st.binary(max_size=80).filter(lambda g: b"BR" not in g)


@settings(max_examples=80)
@given(packet_lists, st.data())
def test_garbage_between_frames_is_counted_exactly(
    items: list[Packet], data: st.DataObject
) -> None:
    gaps = [data.draw(garbage_without_start) for _ in range(len(items) + 1)]
    stream = gaps[0] + b"".join(p.encode() + g for p, g in zip(items, gaps[1:], strict=True))
    parser = PacketParser(max_payload_length=0xFFFF)
    out = parser.feed(stream)
    assert out == items
    assert parser.checksum_errors == 0 and parser.oversize_frames == 0
    assert parser.garbage_bytes + parser.buffered == sum(map(len, gaps))
    assert parser.flush() == [] and parser.buffered == 0
    assert parser.garbage_bytes == sum(map(len, gaps))


fake_headers = st.builds(
    lambda length, tail: b"BR" + struct.pack("<H", length) + tail,
    st.integers(0, 0xFFFF),
    st.binary(max_size=40),
)
gaps_with_false_starts = st.lists(
    st.one_of(st.binary(max_size=30), fake_headers), max_size=4
).map(b"".join)


@settings(max_examples=100)
@given(packet_lists, st.data())
def test_false_starts_and_absurd_lengths_are_survived(
    items: list[Packet], data: st.DataObject
) -> None:
    gaps = [data.draw(gaps_with_false_starts) for _ in range(len(items) + 1)]
    stream = gaps[0] + b"".join(p.encode() + g for p, g in zip(items, gaps[1:], strict=True))
    cut = data.draw(st.integers(0, len(stream)))
    parser = PacketParser()
    out = _feed_all(parser, [stream[:cut], stream[cut:]])
    assert all(len(p.payload) <= DEFAULT_MAX_PAYLOAD_LENGTH for p in items)
    assert sum(p.frame_length for p in out) + parser.garbage_bytes == len(stream)
    assert parser.buffered == 0
    out_spans = _spans(stream, out)
    gap_spans, good_spans, offset = [], [], 0
    for gap, p in zip(gaps, [*items, None], strict=True):
        gap_spans.append((offset, offset + len(gap)))
        offset += len(gap)
        if p is not None:
            good_spans.append((offset, offset + p.frame_length))
            offset += p.frame_length
    # Every good frame comes back at its place, unless a checksum-valid frame that really is in
    # the stream overlaps it (garbage can hold one: hypothesis builds "BR\0\0" + a frame whose id
    # equals the fake frame's byte sum). A resynchronising parser cannot tell the two apart.
    for span in good_spans:
        assert span in out_spans or any(a < span[1] and span[0] < b for a, b in out_spans)
    # Each rejected candidate is a distinct "BR" in the stream, skipped by one byte.
    assert parser.oversize_frames + parser.checksum_errors <= stream.count(b"BR")
    # Every oversize header planted in a gap is seen (if its 8 header bytes are in the stream).
    planted_oversize = sum(
        1
        for lo, hi in gap_spans
        for i in range(lo, min(hi - 3, len(stream) - 7))
        if stream[i : i + 2] == b"BR"
        and struct.unpack_from("<H", stream, i + 2)[0] > DEFAULT_MAX_PAYLOAD_LENGTH
        and not any(a <= i < b for a, b in out_spans)
    )
    assert parser.oversize_frames >= planted_oversize


@settings(max_examples=100)
@given(packet_lists, st.data())
def test_a_corrupted_byte_loses_only_its_frame(items: list[Packet], data: st.DataObject) -> None:
    k = data.draw(st.integers(0, len(items) - 1))
    frame = bytearray(items[k].encode())
    j = data.draw(st.integers(0, len(frame) - 1))
    frame[j] ^= data.draw(st.integers(1, 255))
    head = _stream(items[:k])
    stream = head + bytes(frame) + _stream(items[k + 1 :])
    parser = PacketParser(max_payload_length=0xFFFF)
    out = _feed_all(parser, [stream])
    out_spans = _spans(stream, out)
    bad_lo, bad_hi = len(head), len(head) + len(frame)
    impostors = [sp for sp, p in zip(out_spans, out, strict=True) if bad_lo <= sp[0] < bad_hi]
    if not impostors:  # the usual case
        assert out == items[:k] + items[k + 1 :]
        assert parser.garbage_bytes == len(frame)
    else:
        # The damaged bytes happen to hold a checksum-valid frame (hypothesis can build one);
        # it may hide the good frames it overlaps, nothing else.
        offset, kept = 0, []
        for i, p in enumerate(items):
            span = (offset, offset + p.frame_length)
            offset += p.frame_length
            if i != k and not any(a < span[1] and span[0] < b for a, b in impostors):
                kept.append(p)
        assert [p for sp, p in zip(out_spans, out, strict=True) if sp not in impostors] == kept
    if j >= 4:  # start and length intact: the damaged frame must be a checksum error
        assert parser.checksum_errors >= 1


def test_bad_checksum_then_good_frame_in_the_same_chunk() -> None:
    good = encode_packet(2300, bytes(range(200)))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    parser = PacketParser()
    assert parser.feed(bytes(bad) + good) == [decode_frame(good)]
    assert parser.checksum_errors == 1 and parser.garbage_bytes == len(bad)


def test_oversize_length_does_not_swallow_the_stream() -> None:
    good = [Packet(2300, bytes(1214)), Packet(1, b"\x01\x0a")]
    junk = b"BR\xff\xff\x00\x00\x00\x00"  # claims 65535 bytes: brping would wait for all of them
    parser = PacketParser()
    assert parser.feed(junk + _stream(good) * 3) == good * 3
    assert parser.oversize_frames == 1 and parser.garbage_bytes == len(junk)
    assert parser.checksum_errors == 0


def test_plausible_false_start_holds_frames_back_until_its_extent_or_flush() -> None:
    good = Packet(6, b"\x05\x00")
    junk = b"BR" + struct.pack("<HHBB", 100, 2300, 0, 0)  # claims 100 payload bytes
    parser = PacketParser()
    assert parser.feed(junk + good.encode()) == []  # waiting: could still be a real frame
    assert parser.buffered == len(junk) + good.frame_length
    assert parser.flush() == [good]
    assert parser.buffered == 0 and parser.garbage_bytes == len(junk)


def test_start_split_across_chunks_and_double_b() -> None:
    good = Packet(4, bytes([2, 0, 3, 3, 1, 0]))
    frame = good.encode()
    parser = PacketParser()
    assert parser.feed(b"xxB") == []
    assert parser.buffered == 1  # a trailing 'B' is kept
    assert parser.feed(b"B" + frame[:1]) == []  # "BB" then 'B': brping would lose the frame here
    assert parser.feed(frame[1:]) == [good]
    assert parser.garbage_bytes == 4


def test_reset_counts_buffered_bytes_as_garbage() -> None:
    parser = PacketParser()
    parser.feed(encode_packet(2300, bytes(50))[:30])
    assert parser.buffered == 30
    parser.reset()
    assert parser.buffered == 0 and parser.garbage_bytes == 30


def test_max_payload_length_is_validated() -> None:
    with pytest.raises(ProtocolError, match="70000"):
        PacketParser(max_payload_length=70000)
    parser = PacketParser(max_payload_length=10)
    assert parser.feed(encode_packet(1, bytes(11)) + encode_packet(1, bytes(10))) == [
        Packet(1, bytes(10))
    ]
    assert parser.oversize_frames == 1
