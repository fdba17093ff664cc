"""Reader of Ping Viewer sensor logs (``.bin``): header, timestamped records, Ping360 pings.

File layout
-----------
Ping Viewer writes the log with a Qt ``QDataStream`` (big-endian; ``src/link/logsensorstruct.cpp``
and ``filelink.cpp`` in bluerobotics/ping-viewer), checked byte by byte against the two recordings
in ``shared/data/ping-viewer/``::

    header   QString  "PingViewer sensor log file"     (u32 byte length 52, then UTF-16BE)
             u32      log version (1)
             QString  ×5  git hash, build date, tag, OS name, OS version
             i32      sensor family (1 = Ping), i32 sensor type (2 = Ping360)
    records  QString    timestamp "hh:mm:ss.zzz"       (u32 length 24, then UTF-16BE)
             QByteArray link data                       (u32 length, then the bytes)
             ... until the end of the file

A ``QString`` is a big-endian u32 byte count (0xFFFFFFFF for a null string) followed by UTF-16BE
code units; a ``QByteArray`` is the same with raw bytes. The two recordings both have a 202-byte
header (tag empty, "Windows 10 Version 2009", OS version "10").

Records are link reads, not frames
----------------------------------
A record normally holds one complete ping-protocol frame, but 3 of 530 and 4 of 1179 records in the
recordings hold only the first part of a ``device_data`` frame (the rest never appears). One parser
reused across records would therefore swallow the next record's frame while completing the cut one
(brping loses one ping per cut record that way), so every record is parsed on its own.

Damage handling
---------------
- Not a Ping Viewer log at all (wrong magic, unsupported version, damaged header):
  :class:`~sonar.errors.LogFormatError` with a one-line reason naming the file.
- The file ends inside a record: every complete record before the cut is kept, ``truncated`` is
  true and ``message`` says where.
- A record whose length fields or timestamp are not plausible: the reader searches for the next
  ``u32 24`` + ``hh:mm:ss.zzz`` timestamp and goes on (``counts.resyncs``,
  ``counts.skipped_bytes``). A record counts as plausible if its data is one checksum-verified
  frame, or if the next record (or the end of the file) starts right after it; without that
  check a damaged length field would merge records and stamp their pings with one time.
- A record that is not exactly one clean frame, a profile with a bad payload or an angle ≥ 400 grad:
  counted in :class:`LogCounts` and described in ``problems``; never a crash, never a bad ping.

Time
----
``hh:mm:ss.zzz`` is the time of the link's clock: elapsed time since the connection in these
recordings, while the ``filelink.cpp`` version I read writes ``QTime::currentTime()``, the time of
day. It is converted to ns and unwrapped over midnight (a step back of more than 12 h adds 24 h).
:meth:`PingViewerLog.pings` stamps pings relative to the first record. A timestamp digit damaged
into another digit cannot be recognised; it is only counted (``time_reversals``) when it makes the
time run backwards.
"""

from __future__ import annotations

import re
import struct
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import cast

from sonar.errors import LogFormatError, ProtocolError, ScanError
from sonar.geometry import GRAD_PER_TURN
from sonar.messages import PING_MESSAGE_IDS, AutoDeviceData, DeviceData, decode, to_ping
from sonar.ping import Ping
from sonar.protocol import FRAME_OVERHEAD, MAX_PAYLOAD_LENGTH, PacketParser

LOG_MAGIC = "PingViewer sensor log file"
SUPPORTED_VERSIONS = frozenset({1})

_U32 = struct.Struct(">I")
_I32 = struct.Struct(">i")
_NULL_LENGTH = 0xFFFFFFFF
_MAGIC_BYTES = _U32.pack(2 * len(LOG_MAGIC)) + LOG_MAGIC.encode("utf-16-be")
_MAX_HEADER_STRING_BYTES = 4096
_TIMESTAMP_BYTES = 24  # "hh:mm:ss.zzz": 12 UTF-16 code units
_MAX_RECORD_BYTES = MAX_PAYLOAD_LENGTH + FRAME_OVERHEAD
_TIMESTAMP_RE = re.compile(r"(\d{2}):([0-5]\d):([0-5]\d)\.(\d{3})")
_RECORD_START_RE = re.compile(
    rb"\x00\x00\x00\x18(?:\x00[0-9]){2}\x00:(?:\x00[0-5]\x00[0-9])\x00:(?:\x00[0-5]\x00[0-9])"
    rb"\x00\.(?:\x00[0-9]){3}"
)
"""A record's start: the u32 length 24 and an ``hh:mm:ss.zzz`` timestamp in UTF-16BE."""
_NS_PER_S = 1_000_000_000
_DAY_NS = 86_400 * _NS_PER_S
_MAX_PROBLEMS = 50


@dataclass(frozen=True)
class PingViewerHeader:
    """The log header (``LogSensorStruct``).

    Attributes
    ----------
    version
        Log structure version (1 is the only one Ping Viewer has written).
    git_hash, build_date, tag, os_name, os_version
        Ping Viewer build and host information (strings; empty when the log has a null string).
    sensor_family, sensor_type
        1 = Ping family; type 2 = Ping360, 1 = Ping1D (``PingDeviceType``).
    length_bytes
        Size of the header; the first record starts there.
    """

    version: int
    git_hash: str
    build_date: str
    tag: str
    os_name: str
    os_version: str
    sensor_family: int
    sensor_type: int
    length_bytes: int


@dataclass(frozen=True)
class LogRecord:
    """One record: the timestamp as written, its time in ns, and the link bytes.

    Attributes
    ----------
    index
        0-based position among the records read.
    offset
        Byte offset of the record in the file.
    timestamp
        The timestamp string, e.g. ``"00:00:01.234"``.
    t_ns
        The timestamp in ns on the log's clock, unwrapped over midnight.
    frame
        The bytes Ping Viewer received (normally one complete ping-protocol frame).
    """

    index: int
    offset: int
    timestamp: str
    t_ns: int
    frame: bytes = field(repr=False)


@dataclass(frozen=True)
class LogCounts:
    """What the reader found and what it skipped.

    Attributes
    ----------
    records
        Records read (complete ones; a truncated last record is not counted).
    packets
        Verified frames found in the records.
    pings
        Profiles turned into pings.
    non_ping_messages
        Verified frames that are not ``device_data``/``auto_device_data`` (e.g. device_information).
    bad_records
        Records that were not exactly one clean frame (cut, bad checksum, extra bytes).
    bad_payloads
        Profile frames whose payload does not decode (wrong length, inconsistent ``data_length``)
        or whose settings are invalid (sample_period 0).
    bad_angles
        Profiles with a head angle ≥ 400 grad.
    time_reversals
        Records whose time is earlier than the record before.
    resyncs, skipped_bytes
        Times the reader had to search for the next record, and the bytes it skipped doing so.
    """

    records: int = 0
    packets: int = 0
    pings: int = 0
    non_ping_messages: int = 0
    bad_records: int = 0
    bad_payloads: int = 0
    bad_angles: int = 0
    time_reversals: int = 0
    resyncs: int = 0
    skipped_bytes: int = 0


@dataclass(frozen=True, eq=False)
class PingViewerLog:
    """A decoded Ping Viewer log.

    Attributes
    ----------
    name
        The file name (or the name given to :func:`parse_pingviewer`).
    header
        The log header.
    records
        Every complete record, in file order.
    truncated
        True if the file ends inside a record or its tail could not be read; see ``message``.
    message
        Why the log is truncated ("" when it is not).
    counts
        What was decoded and what was skipped.
    message_counts
        Verified frames per message id.
    problems
        Descriptions of the first damaged records (at most 50), each naming the record and offset.
    """

    name: str
    header: PingViewerHeader
    records: tuple[LogRecord, ...]
    truncated: bool
    message: str
    counts: LogCounts
    message_counts: Mapping[int, int]
    problems: tuple[str, ...]
    _pings: tuple[Ping, ...] = field(repr=False)

    def pings(self) -> list[Ping]:
        """The profiles (device_data and auto_device_data) as pings, in file order.

        ``t_ns`` is the record's time minus the first record's time (ns).
        """
        return list(self._pings)


def read_pingviewer(path: str | Path) -> PingViewerLog:
    """Read and decode the Ping Viewer log at ``path``.

    Raises
    ------
    LogFormatError
        If the file is not a Ping Viewer sensor log (wrong magic, unsupported version, damaged or
        truncated header); the message names the file.
    OSError
        If the file cannot be read.
    """
    p = Path(path)
    return parse_pingviewer(p.read_bytes(), name=str(p))


class _Short(Exception):
    """Internal: the buffer ends inside the item being read (``needed`` more bytes)."""

    def __init__(self, needed: int) -> None:
        super().__init__(needed)
        self.needed = needed


class _Bad(Exception):
    """Internal: an implausible length or content; the message says what."""


def _u32(buf: bytes, pos: int) -> int:
    if len(buf) - pos < 4:
        raise _Short(4 - (len(buf) - pos))
    return int(_U32.unpack_from(buf, pos)[0])


def _blob(buf: bytes, pos: int, max_bytes: int, what: str) -> tuple[bytes | None, int]:
    """A length-prefixed QString/QByteArray body at ``pos``: (bytes or None if null, next pos)."""
    length = _u32(buf, pos)
    pos += 4
    if length == _NULL_LENGTH:
        return None, pos
    if length > max_bytes:
        raise _Bad(f"{what} length {length} exceeds {max_bytes}")
    if len(buf) - pos < length:
        raise _Short(length - (len(buf) - pos))
    return buf[pos : pos + length], pos + length


def _qstring(buf: bytes, pos: int, max_bytes: int, what: str) -> tuple[str, int]:
    raw, pos = _blob(buf, pos, max_bytes, what)
    if raw is None:
        return "", pos
    if len(raw) % 2:
        raise _Bad(f"{what} has an odd UTF-16 byte length {len(raw)}")
    return raw.decode("utf-16-be", errors="replace"), pos


def _parse_header(buf: bytes, name: str) -> PingViewerHeader:
    if not buf:
        raise LogFormatError(f"{name}: empty file, not a Ping Viewer sensor log")
    if not buf.startswith(_MAGIC_BYTES):
        if _MAGIC_BYTES.startswith(buf):
            raise LogFormatError(
                f"{name}: header truncated: file is only {len(buf)} bytes long"
            )
        raise LogFormatError(
            f"{name}: not a Ping Viewer sensor log (starts with {buf[:8].hex(' ')}, expected the "
            f"QString {LOG_MAGIC!r})"
        )
    pos = len(_MAGIC_BYTES)
    try:
        version = _u32(buf, pos)
        pos += 4
        if version not in SUPPORTED_VERSIONS:
            supported = sorted(SUPPORTED_VERSIONS)
            raise _Bad(f"unsupported log version {version} (supported: {supported})")
        strings: list[str] = []
        for what in ("git hash", "build date", "tag", "OS name", "OS version"):
            text, pos = _qstring(buf, pos, _MAX_HEADER_STRING_BYTES, f"header {what}")
            strings.append(text)
        if len(buf) - pos < 8:
            raise _Short(8 - (len(buf) - pos))
        family, sensor_type = _I32.unpack_from(buf, pos)[0], _I32.unpack_from(buf, pos + 4)[0]
        pos += 8
    except _Short as exc:
        raise LogFormatError(
            f"{name}: header truncated: file is {len(buf)} bytes, {exc.needed} more needed"
        ) from None
    except _Bad as exc:
        raise LogFormatError(f"{name}: damaged header: {exc}") from None
    git_hash, build_date, tag, os_name, os_version = strings
    return PingViewerHeader(
        version, git_hash, build_date, tag, os_name, os_version, family, sensor_type, pos
    )


def _timestamp_ns(text: str) -> int:
    match = _TIMESTAMP_RE.fullmatch(text)
    if match is None:
        raise _Bad(f"timestamp {text!r} is not hh:mm:ss.zzz")
    hours, minutes, seconds, millis = (int(g) for g in match.groups())
    return ((hours * 60 + minutes) * 60 + seconds) * _NS_PER_S + millis * 1_000_000


def _plausible_next(buf: bytes, pos: int) -> bool:
    """Whether a record can start at ``pos``: the end of the file, a record start, or (with fewer
    bytes left than a record header) the beginning of one."""
    if pos >= len(buf):
        return pos == len(buf)
    if len(buf) - pos >= 4 + _TIMESTAMP_BYTES:
        return _RECORD_START_RE.match(buf, pos) is not None
    return b"\x00\x00\x00\x18".startswith(buf[pos : pos + 4])


def _describe_bad_record(frame: bytes, parser: PacketParser, pending: int) -> str:
    """Why a record is not exactly one clean frame (``pending``: bytes left before the flush)."""
    if pending and parser.packets == 0 and frame.startswith(b"BR") and len(frame) >= 4:
        claimed = int.from_bytes(frame[2:4], "little") + FRAME_OVERHEAD
        if claimed > len(frame):
            return f"incomplete frame: {len(frame)} of {claimed} bytes"
    parts = [f"{len(frame)} bytes"]
    if parser.packets != 1:
        parts.append(f"{parser.packets} frames")
    if parser.checksum_errors:
        parts.append(f"{parser.checksum_errors} checksum errors")
    if parser.garbage_bytes:
        parts.append(f"{parser.garbage_bytes} bytes outside frames")
    return ", ".join(parts)


def parse_pingviewer(data: bytes, name: str = "<bytes>") -> PingViewerLog:
    """Decode the bytes of a Ping Viewer log; ``name`` is used in messages (pure).

    See :func:`read_pingviewer` for what raises and what is counted.
    """
    buf = bytes(data)
    header = _parse_header(buf, name)
    records: list[LogRecord] = []
    pings: list[Ping] = []
    problems: list[str] = []
    message_counts: Counter[int] = Counter()
    n = dict.fromkeys(
        ("packets", "non_ping", "bad_records", "bad_payloads", "bad_angles", "reversals",
         "resyncs", "skipped"),
        0,
    )
    truncated = False
    message = ""
    day_offset_ns = 0
    last_t_ns: int | None = None
    t0_ns: int | None = None

    def problem(text: str) -> None:
        if len(problems) < _MAX_PROBLEMS:
            problems.append(text)

    pos = header.length_bytes
    while pos < len(buf):
        start = pos
        index = len(records)
        try:
            raw_ts, pos_frame = _blob(buf, pos, _TIMESTAMP_BYTES, "timestamp")
            if raw_ts is None or len(raw_ts) != _TIMESTAMP_BYTES:
                raise _Bad(f"timestamp length {0 if raw_ts is None else len(raw_ts)} is not 24")
            timestamp = raw_ts.decode("utf-16-be", errors="replace")
            t_clock_ns = _timestamp_ns(timestamp)
            raw_frame, pos_next = _blob(buf, pos_frame, _MAX_RECORD_BYTES, "record data")
            frame = raw_frame or b""
            parser = PacketParser(max_payload_length=MAX_PAYLOAD_LENGTH)
            packets = parser.feed(frame)
            pending = parser.buffered
            packets += parser.flush()  # a cut frame must not hide a whole one after it
            clean = len(packets) == 1 and parser.garbage_bytes == 0 and pending == 0
            # A damaged length field would merge or split records (and give their pings the
            # wrong time): unless the record is one checksum-verified frame, the next record
            # must start right after it.
            if not clean and not _plausible_next(buf, pos_next):
                raise _Bad(
                    f"record data length {len(frame)} is implausible: no record starts at byte "
                    f"{pos_next}"
                )
        except _Short as exc:
            truncated = True
            message = (
                f"{name}: file ends inside record {index} at byte {start} ({exc.needed} more bytes "
                f"needed); kept {index} complete records"
            )
            break
        except _Bad as exc:
            found = _RECORD_START_RE.search(buf, start + 1)
            skip_to = len(buf) if found is None else found.start()
            n["resyncs"] += 1
            n["skipped"] += skip_to - start
            problem(f"byte {start}: {exc}; skipped {skip_to - start} bytes")
            if found is None:
                truncated = True
                message = (
                    f"{name}: unreadable data from byte {start} to the end ({exc}); kept {index} "
                    "complete records"
                )
                break
            pos = skip_to
            continue
        pos = pos_next

        t_ns = t_clock_ns + day_offset_ns
        if last_t_ns is not None and t_ns < last_t_ns - _DAY_NS // 2:
            day_offset_ns += _DAY_NS
            t_ns += _DAY_NS
        if last_t_ns is not None and t_ns < last_t_ns:
            n["reversals"] += 1
            problem(f"record {index} at byte {start}: time {timestamp} is before the record before")
        last_t_ns = t_ns
        if t0_ns is None:
            t0_ns = t_ns
        records.append(LogRecord(index, start, timestamp, t_ns, frame))

        if not clean:
            n["bad_records"] += 1
            why = _describe_bad_record(frame, parser, pending)
            problem(f"record {index} at byte {start}: {why}")
        for packet in packets:
            n["packets"] += 1
            message_counts[packet.message_id] += 1
            if packet.message_id not in PING_MESSAGE_IDS:
                n["non_ping"] += 1
                continue
            try:
                # Only ids 2300/2301 reach here, and decode maps them to these two classes.
                msg = cast(DeviceData | AutoDeviceData, decode(packet))
                if msg.angle >= GRAD_PER_TURN:
                    n["bad_angles"] += 1
                    problem(
                        f"record {index} at byte {start}: head angle {msg.angle} grad is outside "
                        "0..399"
                    )
                    continue
                pings.append(to_ping(msg, t_ns - t0_ns))
            except (ProtocolError, ScanError) as exc:
                n["bad_payloads"] += 1
                problem(f"record {index} at byte {start}: {exc}")

    counts = LogCounts(
        records=len(records),
        packets=n["packets"],
        pings=len(pings),
        non_ping_messages=n["non_ping"],
        bad_records=n["bad_records"],
        bad_payloads=n["bad_payloads"],
        bad_angles=n["bad_angles"],
        time_reversals=n["reversals"],
        resyncs=n["resyncs"],
        skipped_bytes=n["skipped"],
    )
    return PingViewerLog(
        name=name,
        header=header,
        records=tuple(records),
        truncated=truncated,
        message=message,
        counts=counts,
        message_counts=MappingProxyType(dict(message_counts)),
        problems=tuple(problems),
        _pings=tuple(pings),
    )
