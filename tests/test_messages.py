"""Typed messages: round trips for every type, byte agreement with brping, length errors, to_ping.

brping (bluerobotics-ping 0.2.5) is the reference: our frames must decode in brping to the same
fields, and brping's frames (where brping can build them) must equal ours byte for byte.
"""

from __future__ import annotations

import contextlib
import io
import struct
from typing import Any

import numpy as np
import pytest
from brping import PingMessage, PingParser
from brping import definitions as brdefs
from hypothesis import given, settings
from hypothesis import strategies as st

from sonar.errors import ProtocolError, ScanError
from sonar.messages import (
    MESSAGE_TYPES,
    Ack,
    AsciiText,
    AutoDeviceData,
    AutoTransmit,
    DeviceData,
    DeviceInformation,
    GeneralRequest,
    Message,
    MotorOff,
    Nack,
    ProtocolVersion,
    Reset,
    Transducer,
    decode,
    decode_payload,
    to_ping,
)
from sonar.protocol import Packet, PacketParser, decode_frame

EXPECTED_IDS: dict[type[Message], int] = {
    Ack: 1,
    Nack: 2,
    AsciiText: 3,
    DeviceInformation: 4,
    ProtocolVersion: 5,
    GeneralRequest: 6,
    DeviceData: 2300,
    AutoDeviceData: 2301,
    Reset: 2600,
    Transducer: 2601,
    AutoTransmit: 2602,
    MotorOff: 2903,
}


def _strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    """Random messages of ``cls``: every static field over its full wire range."""
    layout = cls._LAYOUT
    limits = zip(layout.fields, layout.limits, strict=True)
    kwargs: dict[str, st.SearchStrategy[Any]] = {name: st.integers(0, hi) for name, hi in limits}
    if layout.tail_kind == "vector":
        kwargs[layout.tail_field] = st.binary(max_size=1300)
    elif layout.tail_kind == "text":
        kwargs[layout.tail_field] = st.text(st.characters(max_codepoint=0xFF), max_size=80)
    return st.builds(cls, **kwargs)


any_message = st.one_of(*(_strategy(cls) for cls in MESSAGE_TYPES))


def _brping_decode(frame: bytes) -> PingMessage:
    with contextlib.redirect_stdout(io.StringIO()):  # brping prints on errors
        return PingMessage(msg_data=frame)


def _assert_same_as_brping(msg: Message, frame: bytes) -> None:
    theirs = _brping_decode(frame)
    assert theirs.message_id == msg.MESSAGE_ID
    assert theirs.verify_checksum()
    assert theirs.payload_length == len(frame) - 10
    for name in brdefs.payload_dict_all[msg.MESSAGE_ID]["field_names"]:
        ours = getattr(msg, name)
        if isinstance(ours, str):
            # brping keeps char[] as bytes, and leaves the attribute unset when it is empty.
            assert bytes(getattr(theirs, name, b"")) == ours.encode("latin-1")
        elif isinstance(ours, bytes):
            assert bytes(getattr(theirs, name)) == ours
        else:
            assert getattr(theirs, name) == ours, name


def test_ids_come_from_brping_and_agree_with_payload_dict_all() -> None:
    for cls, message_id in EXPECTED_IDS.items():
        assert cls.MESSAGE_ID == message_id
        definition = brdefs.payload_dict_all[message_id]
        assert definition["name"] == cls._LAYOUT.name
        assert struct.calcsize("<" + definition["format"]) == definition["payload_length"]
    assert set(EXPECTED_IDS) == set(MESSAGE_TYPES)


@settings(max_examples=150)
@given(any_message)
def test_round_trip_every_type(msg: Message) -> None:
    payload = msg.pack()
    assert type(msg).unpack(payload) == msg
    frame = msg.encode()
    assert decode(decode_frame(frame)) == msg
    assert [decode(p) for p in PacketParser().feed(frame)] == [msg]


@settings(max_examples=150)
@given(any_message)
def test_brping_decodes_our_frames_to_the_same_fields(msg: Message) -> None:
    _assert_same_as_brping(msg, msg.encode())


@settings(max_examples=100)
@given(
    st.one_of(
        *(
            _strategy(cls)
            for cls in MESSAGE_TYPES
            if cls not in (Nack, AsciiText)  # brping cannot construct these (docs/brping-notes)
        )
    )
)
def test_brping_packs_the_same_bytes(msg: Message) -> None:
    theirs = PingMessage(msg.MESSAGE_ID)
    for name in brdefs.payload_dict_all[msg.MESSAGE_ID]["field_names"]:
        value = getattr(msg, name)
        setattr(theirs, name, bytearray(value) if isinstance(value, bytes) else value)
    if isinstance(msg, DeviceData | AutoDeviceData) and not msg.data:
        with pytest.raises(struct.error):  # brping 0.2.5 cannot pack empty data (§1.8)
            theirs.pack_msg_data()
        return
    assert bytes(theirs.pack_msg_data()) == msg.encode()


def test_empty_device_data_encodes_and_decodes() -> None:
    reply = DeviceData(1, 0, 123, 27, 222, 750, 1200)  # what a transmit=0 transducer gets back
    frame = reply.encode()
    assert len(frame) == 24 and frame[2:4] == b"\x0e\x00"
    assert frame[8 + 12 : 8 + 14] == b"\x00\x00"  # data_length 0
    assert decode(decode_frame(frame)) == reply and reply.data_length == 0
    _assert_same_as_brping(reply, frame)


def test_known_frame_sizes() -> None:
    full = DeviceData(1, 0, 0, 27, 222, 750, 1200, bytes(1200))
    assert len(full.encode()) == 1224  # PROTOCOLS.md §1.2
    assert len(Transducer(1, 0, 200, 27, 222, 750, 1200).encode()) == 24
    assert len(AutoTransmit(1, 0, 27, 222, 750, 1200, 0, 399, 1, 0).encode()) == 26
    assert MotorOff().encode() == bytes.fromhex("42 52 00 00 57 0b 00 00 f6 00")
    assert GeneralRequest(5).encode() == bytes.fromhex("42 52 02 00 06 00 00 00 05 00 a1 00")


@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES if not c._LAYOUT.tail_kind])
def test_fixed_payload_of_wrong_length_raises(cls: type[Message]) -> None:
    size = cls._LAYOUT.static_length
    with pytest.raises(ProtocolError, match=f"expected {size}"):
        cls.unpack(bytes(size + 1))
    if size:
        with pytest.raises(ProtocolError, match=f"{size - 1} bytes"):
            decode(Packet(cls.MESSAGE_ID, bytes(size - 1)))


def test_vector_payload_errors() -> None:
    payload = DeviceData(1, 0, 5, 27, 222, 750, 1200, b"abcd").pack()
    with pytest.raises(ProtocolError, match="data_length 4 disagrees with the 3 data bytes"):
        decode(Packet(2300, payload[:-1]))
    with pytest.raises(ProtocolError, match="data_length 4 disagrees with the 5 data bytes"):
        decode(Packet(2300, payload + b"e"))
    with pytest.raises(ProtocolError, match="shorter than its 20-byte fixed part"):
        decode(Packet(2301, bytes(19)))
    with pytest.raises(ProtocolError, match="shorter than its 2-byte fixed part"):
        decode(Packet(2, b"\x01"))
    with pytest.raises(ProtocolError, match="unknown message id 1300"):
        decode_payload(1300, b"")


def test_field_values_are_validated() -> None:
    with pytest.raises(ProtocolError, match="device_data.angle = 65536"):
        DeviceData(1, 0, 65536, 27, 222, 750, 1200)
    with pytest.raises(ProtocolError, match="transducer.mode = -1"):
        Transducer(-1, 0, 0, 27, 222, 750, 1200)
    with pytest.raises(ProtocolError, match="ack.acked_id = 1.5"):
        Ack(1.5)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="outside Latin-1"):
        Nack(1, "€")
    with pytest.raises(ProtocolError, match="must be bytes"):
        DeviceData(1, 0, 0, 27, 222, 750, 1200, "abc")  # type: ignore[arg-type]
    frozen = DeviceData(1, 0, 0, 27, 222, 750, 3, bytearray(b"xyz"))  # type: ignore[arg-type]
    assert type(frozen.data) is bytes and frozen.data == b"xyz"


def test_to_ping_maps_fields_and_copies_data() -> None:
    data = bytes(range(200)) * 6
    msg = DeviceData(1, 2, 399, 27, 222, 750, 1200, data)
    ping = to_ping(msg, t_ns=123_456)
    assert (ping.t_ns, ping.angle_grad, ping.sample_period_ticks) == (123_456, 399, 222)
    assert (ping.transmit_duration_us, ping.transmit_frequency_khz) == (27, 750)
    assert (ping.gain_setting, ping.mode, ping.n_samples) == (2, 1, 1200)
    assert ping.intensities.dtype == np.uint8 and ping.intensities.tobytes() == data
    assert ping.intensities.flags.writeable  # a copy, not a view of the immutable bytes
    auto = AutoDeviceData(1, 0, 17, 53, 444, 750, 0, 399, 1, 0, 1200, data)
    assert to_ping(auto, 0).angle_grad == 17
    assert to_ping(DeviceData(1, 0, 5, 27, 222, 750, 1200), 0).n_samples == 0


def test_to_ping_rejects_bad_angle_and_period() -> None:
    with pytest.raises(ScanError, match="400"):
        to_ping(DeviceData(1, 0, 400, 27, 222, 750, 3, b"abc"), 0)
    with pytest.raises(ScanError, match="sample_period 0"):
        to_ping(DeviceData(1, 0, 10, 27, 0, 750, 3, b"abc"), 0)


def _brping_parse(stream: bytes) -> tuple[list[int], int]:
    parser = PingParser()
    ids = []
    with contextlib.redirect_stdout(io.StringIO()):
        for byte in stream:
            if parser.parse_byte(byte) == PingParser.NEW_MESSAGE:
                ids.append(parser.rx_msg.message_id)
    return ids, parser.errors


def test_brping_quirks_listed_in_the_notes_still_hold() -> None:
    """docs/brping-notes.md items 2, 3, 4, 10, 11, 12 and 14: if one fails, brping changed and
    the notes (and maybe our work-arounds) need a look."""
    frame = DeviceData(1, 0, 5, 27, 222, 750, 1200, bytes(1200)).encode()
    m = PingMessage(2300)
    m.data = bytearray(b"abc")
    assert struct.unpack_from("<H", m.pack_msg_data(), 20) == (0,)  # 2: data_length not derived
    with pytest.raises(TypeError):
        PingMessage(brdefs.COMMON_NACK)  # 3: nack cannot be constructed
    lying = bytearray(DeviceData(1, 0, 5, 27, 222, 750, 3, b"abc").encode())
    lying[20:22] = b"\x07\x00"
    lying[-2:] = struct.pack("<H", sum(lying[:-2]) & 0xFFFF)
    theirs = _brping_decode(bytes(lying))
    assert (theirs.data_length, len(theirs.data), theirs.verify_checksum()) == (7, 3, True)  # 4
    assert _brping_parse(b"B" + frame) == ([], 0)  # 10: a stray 'B' loses the frame
    assert _brping_parse(frame[:-100] + frame) == ([], 1)  # 11: a cut frame costs the next one
    assert _brping_parse(b"BR\xff\xff\x00\x00\x00\x00" + frame * 10)[0] == []  # 12
    unknown = bytearray(b"BR\x00\x00\x39\x30\x00\x00")
    unknown += struct.pack("<H", sum(unknown))
    assert _brping_parse(bytes(unknown)) == ([], 1)  # 14: a valid unknown-id frame is an error
    # ours, on the same inputs
    parser = PacketParser()
    got = parser.feed(b"B" + frame + frame[:-100] + frame + bytes(unknown)) + parser.flush()
    assert [p.message_id for p in got] == [2300, 2300, 12345]
