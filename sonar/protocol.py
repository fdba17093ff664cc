"""Ping-protocol framing: bytes → packets and packets → bytes (pure).

Frame layout
------------
Every message on the wire, little-endian (PROTOCOLS.md §1.1)::

    offset  size  field
    0       1     start1 = 'B' (0x42)
    1       1     start2 = 'R' (0x52)
    2       2     payload_length  L   (payload bytes only)
    4       2     message_id
    6       1     src_device_id
    7       1     dst_device_id
    8       L     payload
    8+L     2     checksum = (Σ bytes[0 : 8+L]) mod 2¹⁶

so a frame is ``L + 10`` bytes; a 1200-sample Ping360 ``device_data`` is 1224.

Streaming parser
----------------
:class:`PacketParser` takes arbitrary chunks (a frame may be split anywhere) and never raises on bad
input: it counts. Unlike brping's byte-wise state machine, which drops its whole buffer after a bad
checksum and follows any claimed length up to 64 KiB (PROTOCOLS.md §6), it

- finds candidate starts with ``bytes.find(b"BR")`` (no per-byte Python loop on the fast path);
- rejects a claimed ``payload_length`` above ``max_payload_length`` at once (an *oversize* frame);
- on a bad checksum or an oversize claim skips **one** byte and searches again, so a good frame
  that starts inside a damaged one is still found.

Every byte fed ends up in exactly one of: a returned packet, ``garbage_bytes``, or ``buffered``
(bytes held for an incomplete frame). The cost of resynchronising one byte at a time is that the
bytes of a corrupt frame are searched again for ``BR``; a valid frame embedded in the payload of a
*corrupt* frame will be reported (a valid outer frame is consumed whole, so its payload is never
searched). A false start whose claimed length is plausible holds back the frames after it until
``payload_length + 10`` bytes have arrived (at most ~2 kB with the default bound); at the end of a
file, :meth:`PacketParser.flush` resolves it. A false start passes the 16-bit checksum by chance
about once in 65536; such a frame is returned, and a good frame it overlaps is lost. Framing alone
cannot tell them apart (hypothesis built one: ``BR 00 00`` just before a frame whose id equals the
impostor's byte sum), so callers must still validate what they decode.

:func:`decode_frame` is the strict counterpart for one complete frame: it raises
:class:`~sonar.errors.ProtocolError` / :class:`~sonar.errors.ChecksumError`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from sonar.errors import ChecksumError, ProtocolError

START = b"BR"
"""The two start bytes ``'B'``, ``'R'``."""
HEADER_LENGTH = 8
CHECKSUM_LENGTH = 2
FRAME_OVERHEAD = HEADER_LENGTH + CHECKSUM_LENGTH
MAX_PAYLOAD_LENGTH = 0xFFFF
"""Largest payload the u16 length field can describe."""
DEFAULT_MAX_PAYLOAD_LENGTH = 2048
"""Default bound of :class:`PacketParser`: a Ping360 frame is at most ~1.3 kB (1200 samples give
a 1220-byte auto_device_data payload), so a larger claim is a corrupt length field."""

_HEADER = struct.Struct("<2sHHBB")
_LENGTH_ID_SRC_DST = struct.Struct("<HHBB")
_CHECKSUM = struct.Struct("<H")


def checksum(data: bytes | bytearray | memoryview) -> int:
    """Ping-protocol checksum of ``data``: the byte sum modulo 2¹⁶."""
    return sum(data) & 0xFFFF


@dataclass(frozen=True)
class Packet:
    """One verified ping-protocol message: header fields and the raw payload.

    Attributes
    ----------
    message_id
        Message id (u16), e.g. 2300 for Ping360 ``device_data``.
    payload
        Payload bytes (``payload_length`` of them); decode with :func:`sonar.messages.decode`.
    src_device_id, dst_device_id
        Header device ids (u8). The spec says "populate 0", but the Ping360 in the recordings
        sends ``src_device_id`` 2 and ``dst_device_id`` 0; nothing here depends on them.
    """

    message_id: int
    payload: bytes
    src_device_id: int = 0
    dst_device_id: int = 0

    def encode(self) -> bytes:
        """The complete frame of this packet (header, payload, checksum)."""
        return encode_packet(self.message_id, self.payload, self.src_device_id, self.dst_device_id)

    @property
    def frame_length(self) -> int:
        """Length of the frame on the wire (bytes): ``len(payload) + 10``."""
        return len(self.payload) + FRAME_OVERHEAD


def encode_packet(message_id: int, payload: bytes = b"", src: int = 0, dst: int = 0) -> bytes:
    """Frame ``payload`` as message ``message_id`` (header + payload + checksum).

    Raises
    ------
    ProtocolError
        If ``message_id`` is not a u16, ``src``/``dst`` not u8, or the payload exceeds 65535 bytes.
    """
    if not 0 <= message_id <= 0xFFFF:
        raise ProtocolError(f"message_id {message_id} is outside 0..65535")
    if not (0 <= src <= 0xFF and 0 <= dst <= 0xFF):
        raise ProtocolError(f"device ids src={src}, dst={dst} must be in 0..255")
    if len(payload) > MAX_PAYLOAD_LENGTH:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_LENGTH}")
    body = _HEADER.pack(START, len(payload), message_id, src, dst) + bytes(payload)
    return body + _CHECKSUM.pack(checksum(body))


def decode_frame(frame: bytes | bytearray | memoryview) -> Packet:
    """Decode exactly one complete frame, strictly.

    Raises
    ------
    ProtocolError
        If ``frame`` is shorter than 10 bytes, does not start with ``BR``, or its length is not
        ``payload_length + 10``.
    ChecksumError
        If the checksum does not match (message names both values).
    """
    buf = bytes(frame)
    if len(buf) < FRAME_OVERHEAD:
        raise ProtocolError(f"frame of {len(buf)} bytes is shorter than {FRAME_OVERHEAD} bytes")
    start, payload_length, message_id, src, dst = _HEADER.unpack_from(buf, 0)
    if start != START:
        raise ProtocolError(f"frame starts with {start!r}, not {START!r}")
    if len(buf) != payload_length + FRAME_OVERHEAD:
        raise ProtocolError(
            f"frame of message {message_id} is {len(buf)} bytes but payload_length "
            f"{payload_length} implies {payload_length + FRAME_OVERHEAD}"
        )
    end = HEADER_LENGTH + payload_length
    (stated,) = _CHECKSUM.unpack_from(buf, end)
    computed = _sum16(buf, 0, end)
    if stated != computed:
        raise ChecksumError(
            f"message {message_id}: checksum 0x{stated:04x} in the frame, 0x{computed:04x} computed"
        )
    return Packet(message_id, buf[HEADER_LENGTH:end], src, dst)


class PacketParser:
    """Streaming frame parser that resynchronises byte by byte and counts, never raises.

    Parameters
    ----------
    max_payload_length
        Largest ``payload_length`` accepted (bytes, ≤ 65535). A header claiming more is treated as
        garbage: its first byte is skipped and the search goes on (``oversize_frames`` += 1).

    Attributes
    ----------
    packets
        Frames returned so far.
    checksum_errors
        Candidate frames (``BR`` + plausible header, complete) whose checksum did not match.
        One damaged frame usually counts once, but a ``BR`` inside its payload may count again.
    garbage_bytes
        Bytes discarded while searching for a frame start (including the bytes of corrupt frames).
    oversize_frames
        Headers whose ``payload_length`` exceeded ``max_payload_length``.
    """

    def __init__(self, max_payload_length: int = DEFAULT_MAX_PAYLOAD_LENGTH) -> None:
        if not 0 <= max_payload_length <= MAX_PAYLOAD_LENGTH:
            raise ProtocolError(
                f"max_payload_length {max_payload_length} is outside 0..{MAX_PAYLOAD_LENGTH}"
            )
        self.max_payload_length = max_payload_length
        self._pending = b""
        self.packets = 0
        self.checksum_errors = 0
        self.garbage_bytes = 0
        self.oversize_frames = 0

    @property
    def buffered(self) -> int:
        """Bytes held back: an incomplete frame, or a trailing ``'B'`` that may start one."""
        return len(self._pending)

    def reset(self) -> None:
        """Drop the buffered bytes (counted as garbage), e.g. after re-opening a port."""
        self.garbage_bytes += len(self._pending)
        self._pending = b""

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet]:
        """Append ``data`` to the stream and return every frame completed by it, in order."""
        # An immutable snapshot: slicing and numpy views of it can never be invalidated.
        buf = self._pending + bytes(data) if self._pending else bytes(data)
        return self._scan(buf, final=False)

    def flush(self) -> list[Packet]:
        """End of stream: resolve the buffered bytes without waiting for more data.

        A buffered candidate that can no longer complete is garbage (one byte skipped, as for a bad
        checksum), so good frames inside its claimed extent are still returned. Afterwards
        ``buffered`` is 0. Use it at the end of a file; a live link never needs it.
        """
        buf, self._pending = self._pending, b""
        return self._scan(buf, final=True)

    def _scan(self, buf: bytes, final: bool) -> list[Packet]:
        out: list[Packet] = []
        n = len(buf)
        pos = 0
        max_len = self.max_payload_length
        while True:
            start = buf.find(START, pos)
            if start < 0:
                # Keep a trailing 'B': it may be the first half of a start split across chunks.
                keep = 1 if not final and n > pos and buf[n - 1] == 0x42 else 0
                self.garbage_bytes += n - pos - keep
                pos = n - keep
                break
            self.garbage_bytes += start - pos
            pos = start
            if n - pos < HEADER_LENGTH:
                if final:
                    self.garbage_bytes += 1
                    pos += 1
                    continue
                break
            payload_length, message_id, src, dst = _LENGTH_ID_SRC_DST.unpack_from(buf, pos + 2)
            if payload_length > max_len:
                self.oversize_frames += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            end = pos + HEADER_LENGTH + payload_length
            if n < end + CHECKSUM_LENGTH:
                if final:
                    self.garbage_bytes += 1
                    pos += 1
                    continue
                break
            (stated,) = _CHECKSUM.unpack_from(buf, end)
            if stated != _sum16(buf, pos, end):
                self.checksum_errors += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            out.append(Packet(message_id, buf[pos + HEADER_LENGTH : end], src, dst))
            pos = end + CHECKSUM_LENGTH
        self._pending = buf[pos:]
        self.packets += len(out)
        return out


_NUMPY_SUM_MIN_BYTES = 64
"""Below this, Python's ``sum`` beats numpy's call overhead (~1.5 µs); above it numpy wins
(1222 bytes: ~1.7 µs against ~5 µs)."""


def _sum16(buf: bytes, start: int, end: int) -> int:
    """``sum(buf[start:end]) & 0xFFFF`` without a per-byte Python loop for long frames."""
    if end - start < _NUMPY_SUM_MIN_BYTES:
        return sum(buf[start:end]) & 0xFFFF
    return int(np.frombuffer(buf, dtype=np.uint8, count=end - start, offset=start).sum()) & 0xFFFF
