"""Reading MCAP logs, including damaged ones: truncated, unfinished or with corrupt chunks.

The stock seeking reader (``mcap.reader.make_reader`` on a file) starts from the footer, so a log
whose writer died (SIGKILL, power cut) gives nothing at all; the stock stream readers stop at the
first damaged record (PROTOCOLS.md §3.1). :class:`LogFile` reads the file front to back instead,
the way ``mcap.stream_reader.StreamReader`` does, using the record layouts of the MCAP spec
(``mcap.records``), but keeps the byte offset of every record so that it can

* recover **every complete chunk** before the point where the file ends, and say how many bytes
  after the last complete record are lost (``LogReport.bytes_lost``);
* check each chunk's CRC (and its decompression and inner record structure) and **skip a corrupt
  chunk** with a logged warning, counted in ``LogReport.chunks_corrupt``, keeping the others;
* **resynchronise** after a damaged record header (a length that runs past the end, an impossible
  layout) at the next record that has the exact layout of a chunk (its 8-byte record length must
  equal the sum of its fields), so one bad byte costs at most the records up to the next chunk;
* give messages in **file order**: the order the live loop wrote them, which is the order it
  processed them (the stock reader's default is log-time order).

Passes: :meth:`LogFile.open` walks the top-level records without decompressing anything (schemas,
channels and metadata outside chunks, chunk positions, whether the footer is there);
:meth:`LogFile.messages` then decompresses and checks the chunks one at a time, and yields a chunk's
messages only once the whole chunk has been checked, so a chunk is recovered whole or not at all.

A file that is not MCAP at all (wrong magic, empty, unreadable) raises :class:`LogError` with one
line. An MCAP written by another program is read the same way; ``LogFile.is_navfilter_log`` and
``LogReport.navfilter_log`` say whether it has navfilter's ``navfilter`` metadata record
(:data:`navfilter.runtime.recorder.FORMAT`), and the caller decides what to do with it.

Limits: records outside chunks other than Schema, Channel and Metadata carry no CRC (MCAP has none
for them), so a flipped byte inside a Metadata text is not detected; after a damaged header the
resynchronisation looks for chunks only, so an unchunked file loses everything after the damage.
"""

from __future__ import annotations

import json
import logging
import mmap
import os
import struct
import threading
import zlib
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import orjson
from mcap.records import Schema

__all__ = ["LogError", "LogFile", "LogMessage", "LogReport"]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_METADATA, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x07, 0x0C, 0x0E, 0x0F
_KNOWN_OPS = frozenset(range(0x01, 0x10))
_OP_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message",
             0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment",
             0x0A: "AttachmentIndex", 0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex",
             0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_COMPRESSIONS = {b"": 0, b"lz4": 3, b"zstd": 4}
_MAX_UNCOMPRESSED = 1 << 30
"""A chunk claiming more than 1 GiB uncompressed is taken as damaged rather than allocated."""

_REC = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")      # start, end, uncompressed size, crc, compression length
_MESSAGE_HEAD = struct.Struct("<HIQQ")     # channel id, sequence, log time, publish time
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


class LogError(Exception):
    """The file cannot be read as MCAP at all; the message (one line) names the file and why."""


class LogMessage(NamedTuple):
    """One message as recorded; ``channel_id`` tells apart two channels on one topic (a tuple:
    a replay reads 130 000 of them from a 10-minute log, 0.4 µs each against a dataclass's 1.2)."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    channel_id: int = 0


@dataclass(frozen=True)
class LogReport:
    """What a full pass over the file found.

    Attributes
    ----------
    complete
        The file ends with a Footer record and the closing magic (the writer finished it).
    messages
        Messages recovered (every topic, whatever filter :meth:`LogFile.messages` was given).
    chunks, chunks_corrupt
        Chunk records found whole in the file; of them, those skipped as corrupt (CRC,
        decompression, inner layout, or a damaged record header that forced a resynchronisation).
    bytes_total, bytes_lost
        File size; bytes whose content could not be used: the incomplete record at the end of a
        truncated file, corrupt chunks, unknown records and bytes skipped to resynchronise.
    last_log_time_ns
        Latest log time among the recovered messages (None when there are none).
    problems
        One line per thing that went wrong, in file order.
    navfilter_log
        The file carries navfilter's ``navfilter`` metadata (else another program wrote it).
    messages_unknown_channel
        Messages skipped because no Channel record named their channel (it was in a lost part).
    """

    complete: bool
    messages: int
    chunks: int
    chunks_corrupt: int
    bytes_total: int
    bytes_lost: int
    last_log_time_ns: int | None
    problems: tuple[str, ...]
    navfilter_log: bool = False
    messages_unknown_channel: int = 0


@dataclass(frozen=True)
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


class _Damaged(Exception):
    """A record whose layout does not add up (raised by the parsers below)."""


def _string(buf: Any, off: int, end: int) -> tuple[str, int]:
    if off + 4 > end:
        raise _Damaged("string length past the record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n > end:
        raise _Damaged(f"string of {n} bytes past the record end")
    try:
        return bytes(buf[off:off + n]).decode("utf-8"), off + n
    except UnicodeDecodeError:
        raise _Damaged("string is not UTF-8") from None


def _string_map(buf: Any, off: int, end: int) -> tuple[dict[str, str], int]:
    if off + 4 > end:
        raise _Damaged("map length past the record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    stop = off + n
    if stop > end:
        raise _Damaged(f"map of {n} bytes past the record end")
    out: dict[str, str] = {}
    while off < stop:
        k, off = _string(buf, off, stop)
        v, off = _string(buf, off, stop)
        out[k] = v
    return out, off


def _parse_schema(buf: Any, off: int, end: int) -> Schema:
    if off + 2 > end:
        raise _Damaged("schema too short")
    (sid,) = _U16.unpack_from(buf, off)
    name, off = _string(buf, off + 2, end)
    encoding, off = _string(buf, off, end)
    if off + 4 > end:
        raise _Damaged("schema data length past the record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n != end:
        raise _Damaged(f"schema data of {n} bytes does not fill the record")
    return Schema(id=sid, name=name, encoding=encoding, data=bytes(buf[off:end]))


def _parse_channel(buf: Any, off: int, end: int) -> _Channel:
    if off + 4 > end:
        raise _Damaged("channel too short")
    cid, sid = struct.unpack_from("<HH", buf, off)
    topic, off = _string(buf, off + 4, end)
    encoding, off = _string(buf, off, end)
    _meta, off = _string_map(buf, off, end)
    if off != end:
        raise _Damaged("channel fields do not fill the record")
    return _Channel(cid, sid, topic, encoding)


def _parse_metadata(buf: Any, off: int, end: int) -> tuple[str, dict[str, str]]:
    name, off = _string(buf, off, end)
    values, off = _string_map(buf, off, end)
    if off != end:
        raise _Damaged("metadata fields do not fill the record")
    return name, values


def _chunk_layout(buf: Any, pos: int, size: int, any_opcode: bool = False
                  ) -> tuple[int, int, int, int, bytes, int, int] | None:
    """``(start, end, uncompressed size, crc, compression, data offset, data length)`` of the
    Chunk record at ``pos`` when its layout is exact (record length = sum of its fields, all
    inside the file), else None. ``any_opcode``: whatever the opcode byte says."""
    head = pos + 9
    if head + _CHUNK_HEAD.size > size or (buf[pos] != _OP_CHUNK and not any_opcode):
        return None
    (length,) = _U64.unpack_from(buf, pos + 1)
    t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(buf, head)
    off = head + _CHUNK_HEAD.size
    if clen not in (0, 3, 4) or off + clen + 8 > size:
        return None
    compression = bytes(buf[off:off + clen])
    if compression not in _COMPRESSIONS:
        return None
    off += clen
    (dlen,) = _U64.unpack_from(buf, off)
    off += 8
    if length != _CHUNK_HEAD.size + clen + 8 + dlen or off + dlen > size or t0 > t1:
        return None
    return t0, t1, usize, crc, compression, off, dlen


_CHUNK_BAD_OPCODE = "a chunk with a damaged opcode"

_local = threading.local()
"""One zstd decompressor per thread, made on first use: a new one per chunk costs as much as
decompressing a small chunk, and one decompressor must not be shared between threads."""


def _decompress(compression: bytes, data: bytes, usize: int) -> bytes:
    if usize > _MAX_UNCOMPRESSED:
        raise _Damaged(f"claims {usize} bytes uncompressed")
    if compression == b"":
        return data
    try:
        if compression == b"zstd":
            dctx = getattr(_local, "zstd", None)
            if dctx is None:
                import zstandard

                dctx = _local.zstd = zstandard.ZstdDecompressor()
            return bytes(dctx.decompress(data, max_output_size=usize))
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    except ImportError:
        raise _Damaged(f"{compression.decode()} decompression is not installed") from None
    except Exception as e:  # zstd and lz4 raise their own error types on damaged input
        raise _Damaged(f"{compression.decode()} decompression failed ({type(e).__name__}: {e})") from None


class LogFile:
    """A salvaging reader over one MCAP file (module docstring). Open with :meth:`open`.

    Attributes
    ----------
    path
        The file.
    metadata
        Metadata records found outside chunks, by name (``navfilter``, ``config`` in our logs).
    topics
        ``topic → (schema_name, message_encoding)`` of the channels known so far: every channel of
        a navfilter log or of a finished file at open; others as :meth:`messages` meets them.
    library, profile
        The Header record's fields ("" when the header is missing).
    """

    def __init__(self, path: Path, fileobj: Any, buf: Any, size: int) -> None:
        self.path = path
        self._fileobj = fileobj
        self._buf = buf
        self.size = size
        self.library = ""
        self.profile = ""
        self.metadata: dict[str, dict[str, str]] = {}
        self.topics: dict[str, tuple[str, str]] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, _Channel] = {}
        self._by_topic: dict[str, int] = {}
        self._items: list[tuple[int, int, int]] = []    # (opcode, start, end) of chunks and messages
        self._lost = 0
        self._damaged_chunks = 0   # chunk records whose header was damaged (skipped in pass 1)
        self._seen_chunk = False
        self._private_records = 0
        self._problems: list[str] = []
        self._complete = False
        self._report: LogReport | None = None
        self._decoders: dict[int, Any] = {}
        self._warned = False
        self._scan()

    # ------------------------------------------------------------------ opening

    @staticmethod
    def open(path: str | os.PathLike[str]) -> LogFile:
        """Open ``path`` and index its top-level records.

        Raises
        ------
        LogError
            The file is missing, unreadable, empty or does not start with the MCAP magic.
        """
        p = Path(path)
        try:
            f = open(p, "rb")  # noqa: SIM115 - kept open for the memory map
        except FileNotFoundError:
            raise LogError(f"log {p} does not exist") from None
        except IsADirectoryError:
            raise LogError(f"log {p} is a directory, not an MCAP file") from None
        except OSError as e:
            raise LogError(f"log {p} cannot be read: {e.strerror or e}") from None
        try:
            size = os.fstat(f.fileno()).st_size
            head = f.read(len(MAGIC))
            if size == 0:
                raise LogError(f"log {p} is empty (0 bytes), not an MCAP file")
            if head != MAGIC:
                if MAGIC.startswith(head):
                    raise LogError(f"log {p} holds only {size} bytes, not even the MCAP magic")
                raise LogError(f"log {p} is not an MCAP file (it starts with {head!r})")
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except LogError:
            f.close()
            raise
        except (OSError, ValueError) as e:
            f.close()
            raise LogError(f"log {p} cannot be read: {e}") from None
        return LogFile(p, f, buf, size)

    def close(self) -> None:
        """Release the file (the LogFile is unusable afterwards)."""
        try:
            self._buf.close()
        finally:
            self._fileobj.close()

    def __enter__(self) -> LogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_navfilter_log(self) -> bool:
        """Whether the file carries navfilter's ``navfilter`` metadata record with its format."""
        return self.metadata.get("navfilter", {}).get("format", "").startswith("navfilter-log/")

    @property
    def complete(self) -> bool:
        """The writer finished the file (Footer and closing magic at the end)."""
        return self._complete

    # ------------------------------------------------------------------ pass 1: top-level records

    def _problem(self, line: str) -> None:
        self._problems.append(line)

    def _scan(self) -> None:
        buf, size = self._buf, self.size
        pos = len(MAGIC)
        while pos < size:
            if size - pos < 9:
                self._lose(pos, size, f"the file ends {size - pos} bytes into a record header at "
                           f"offset {pos} (truncated)")
                return
            op, length = _REC.unpack_from(buf, pos)
            end = pos + 9 + length
            if end > size:
                nxt = self._resync(pos + 1)
                if nxt is None:
                    name = _OP_NAMES.get(op, f"opcode 0x{op:02x}")
                    self._lose(pos, size, f"the file ends inside a {name} record at offset {pos} "
                               f"({size - pos} of {9 + length} bytes present: truncated)")
                    return
                self._lose(pos, nxt, f"damaged record header at offset {pos} (length {length} runs "
                           f"past the end); {nxt - pos} bytes skipped to the next readable record")
                self._damaged_chunks += op == _OP_CHUNK
                pos = nxt
                continue
            try:
                done = self._record(op, pos, end)
            except (_Damaged, struct.error) as e:
                nxt = self._resync(pos + 1)
                stop = size if nxt is None else nxt
                self._lose(pos, stop, f"damaged {_OP_NAMES.get(op, 'record')} at offset {pos} ({e}); "
                           f"{stop - pos} bytes skipped"
                           + ("" if nxt is None else " to the next readable record"))
                self._damaged_chunks += op == _OP_CHUNK or str(e) == _CHUNK_BAD_OPCODE
                if nxt is None:
                    return
                pos = nxt
                continue
            pos = end
            if done:
                self._after_footer(pos)
                return

    def _lose(self, start: int, stop: int, why: str) -> None:
        self._lost += stop - start
        self._problem(why)

    def _after_footer(self, pos: int) -> None:
        tail = bytes(self._buf[pos:pos + len(MAGIC)])
        if tail == MAGIC and pos + len(MAGIC) == self.size:
            self._complete = True
        elif MAGIC.startswith(tail) and pos + len(tail) == self.size:
            self._lose(pos, self.size, f"the file ends inside the closing magic at offset {pos} (truncated)")
        else:
            self._lose(pos, self.size, f"{self.size - pos} unexpected bytes after the footer at offset {pos}")

    def _resync(self, start: int) -> int | None:
        """Offset of the first record at or after ``start`` with the exact layout of a Chunk or a
        Metadata record: the two kinds that never occur inside a chunk, so the scan cannot lock
        onto the inner records of a damaged uncompressed chunk and take them unchecked."""
        buf, size = self._buf, self.size
        best: int | None = None
        for marker, ok in ((b"\x06", lambda q: _chunk_layout(buf, q, size) is not None),
                           (b"\x0c", self._metadata_at)):
            q = buf.find(marker, start)
            while q != -1 and (best is None or q < best):
                if ok(q):
                    best = q
                    break
                q = buf.find(marker, q + 1)
        return best

    def _metadata_at(self, q: int) -> bool:
        if q + 9 > self.size:
            return False
        (length,) = _U64.unpack_from(self._buf, q + 1)
        if q + 9 + length > self.size:
            return False
        try:
            _parse_metadata(self._buf, q + 9, q + 9 + length)
        except (_Damaged, struct.error):
            return False
        return True

    def _record(self, op: int, pos: int, end: int) -> bool:
        """Check and take in one top-level record; True for the Footer."""
        buf = self._buf
        body = pos + 9
        length = end - body
        if op != _OP_CHUNK and _chunk_layout(buf, pos, self.size, any_opcode=True) is not None:
            # The exact layout of a chunk under another opcode: a chunk whose opcode byte was
            # hit (taken as, say, an attachment index, it would vanish without a word).
            raise _Damaged(_CHUNK_BAD_OPCODE)
        if op == _OP_CHUNK:
            if _chunk_layout(buf, pos, self.size) is None:
                raise _Damaged("chunk fields do not add up to the record length")
            self._items.append((op, pos, end))
            self._seen_chunk = True
        elif op == _OP_MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise _Damaged(f"message record of {length} bytes")
            # The spec puts a channel's record before its messages: a "message" on an unknown
            # channel is a damaged record (a chunk whose opcode byte was hit), not data.
            (cid,) = _U16.unpack_from(buf, body)
            if cid not in self._channels:
                raise _Damaged(f"message on channel {cid}, which no earlier record defines")
            # One flipped bit turns a MessageIndex (0x07, after every chunk) into a Message (0x05)
            # on a real channel; navfilter logs keep every message inside chunks.
            if self.is_navfilter_log:
                raise _Damaged("a message outside the chunks of a navfilter log")
            if self._seen_chunk and (
                    _U32.unpack_from(buf, body + 2)[0] == length - 6 and (length - 6) % 16 == 0):
                raise _Damaged("a message index with a damaged opcode")
            self._items.append((op, pos, end))
        elif op == _OP_MESSAGE_INDEX:
            if length < 6 or _U32.unpack_from(buf, body + 2)[0] != length - 6 or (length - 6) % 16:
                raise _Damaged("message index fields do not add up to the record length")
        elif op == _OP_SCHEMA:
            self._add_schema(_parse_schema(buf, body, end), validated=False)
        elif op == _OP_CHANNEL:
            self._add_channel(_parse_channel(buf, body, end), validated=False)
        elif op == _OP_METADATA:
            name, values = _parse_metadata(buf, body, end)
            self.metadata.setdefault(name, {}).update(values)
        elif op == _OP_HEADER:
            self.profile, off = _string(buf, body, end)
            self.library, off = _string(buf, off, end)
            if off != end:
                raise _Damaged("header fields do not fill the record")
        elif op == _OP_FOOTER:
            if length != 20:
                raise _Damaged(f"footer of {length} bytes")
            return True
        elif (op == _OP_SUMMARY_OFFSET and length != 17) or (op == _OP_DATA_END and length != 4):
            raise _Damaged(f"{_OP_NAMES[op]} of {length} bytes")
        elif op >= 0x80 and not self.is_navfilter_log:
            # The spec leaves 0x80-0xFF to private records of other programs: skipped, not damage.
            # (navfilter writes none, so in our logs such a byte is a damaged opcode, below.)
            if not self._private_records:
                self._problem(f"private record opcode 0x{op:02x} at offset {pos} skipped "
                              "(a record of the writing program that this reader does not know)")
            self._private_records += 1
        elif op not in _KNOWN_OPS:
            # Not an MCAP record: skipped by its length, but its bytes count as unread.
            self._lose(pos, end, f"unknown record opcode 0x{op:02x} at offset {pos} "
                       f"({end - pos} bytes) skipped")
        return False

    def _add_schema(self, s: Schema, validated: bool) -> None:
        old = self._schemas.get(s.id)
        if old is not None and (old.name, old.encoding, old.data) != (s.name, s.encoding, s.data):
            if not validated:
                return
            self._problem(f"schema {s.id} is defined twice differently; the CRC-checked copy is used")
        if s.id != 0:
            self._schemas[s.id] = s
        self._refresh_topics()

    def _add_channel(self, c: _Channel, validated: bool) -> None:
        old = self._channels.get(c.id)
        if old is not None and old != c:
            if not validated:
                return
            self._problem(f"channel {c.id} is defined twice differently ({old.topic!r}, {c.topic!r}); "
                          "the CRC-checked copy is used")
        self._channels[c.id] = c
        self._refresh_topics()

    def _refresh_topics(self) -> None:
        topics: dict[str, tuple[str, str]] = {}
        by_topic: dict[str, int] = {}
        for c in self._channels.values():
            schema = self._schemas.get(c.schema_id)
            topics.setdefault(c.topic, (schema.name if schema is not None else "", c.message_encoding))
            by_topic.setdefault(c.topic, c.id)
        self.topics, self._by_topic = topics, by_topic

    # ------------------------------------------------------------------ pass 2: messages

    def _chunk_records(self, pos: int) -> tuple[bytes, list[tuple[int, int, int, int, int, int]]]:
        """Decompress and check the chunk at ``pos``; its bytes and messages ``(channel, seq,
        log, publish, start, end)`` with the data at ``[start:end]`` of them (sliced only for
        the topics asked for); Schema/Channel records inside are taken in. Raises ``_Damaged``."""
        layout = _chunk_layout(self._buf, pos, self.size)
        if layout is None:  # pass 1 checked it; the file cannot have changed under the map
            raise _Damaged("chunk layout")
        _t0, _t1, usize, crc, compression, off, dlen = layout
        raw = _decompress(compression, self._buf[off:off + dlen], usize)
        if len(raw) != usize:
            raise _Damaged(f"{len(raw)} bytes uncompressed, the chunk says {usize}")
        if crc != 0:
            actual = zlib.crc32(raw)
            if actual != crc:
                raise _Damaged(f"CRC mismatch (recorded 0x{crc:08x}, computed 0x{actual:08x})")
        out: list[tuple[int, int, int, int, int, int]] = []
        schemas: list[Schema] = []
        channels: list[_Channel] = []
        n = len(raw)
        i = 0
        while i < n:
            if i + 9 > n:
                raise _Damaged("a record header runs past the chunk end")
            op, length = _REC.unpack_from(raw, i)
            body, end = i + 9, i + 9 + length
            if end > n:
                raise _Damaged(f"a record of {length} bytes runs past the chunk end")
            if op == _OP_MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise _Damaged(f"message record of {length} bytes")
                cid, seq, t_log, t_pub = _MESSAGE_HEAD.unpack_from(raw, body)
                out.append((cid, seq, t_log, t_pub, body + _MESSAGE_HEAD.size, end))
            elif op == _OP_SCHEMA:
                schemas.append(_parse_schema(raw, body, end))
            elif op == _OP_CHANNEL:
                channels.append(_parse_channel(raw, body, end))
            i = end
        for s in schemas:
            self._add_schema(s, validated=crc != 0)
        for c in channels:
            self._add_channel(c, validated=crc != 0)
        return raw, out

    def messages(self, topics: Collection[str] | None = None) -> Iterator[LogMessage]:
        """Every recovered message in file order (only ``topics`` when given).

        Never raises on damage: corrupt chunks are skipped with a warning and counted. Once the
        iteration has run to its end, :attr:`report` describes this pass.
        """
        wanted = None if topics is None else frozenset(topics)
        problems: list[str] = []
        n_messages = corrupt = unknown = crc_less = 0
        lost = 0
        last: int | None = None
        buf = self._buf
        warn = not self._warned
        for op, pos, end in self._items:
            if op == _OP_CHUNK:
                try:
                    data, records = self._chunk_records(pos)
                except (_Damaged, struct.error) as e:
                    corrupt += 1
                    lost += end - pos
                    line = f"chunk at offset {pos} ({end - pos} bytes) skipped: {e}"
                    problems.append(line)
                    if warn:
                        log.warning("%s: %s", self.path, line)
                    continue
                if buf[pos + 9 + 24:pos + 9 + 28] == b"\0\0\0\0":
                    crc_less += 1
            else:
                cid, seq, t_log, t_pub = _MESSAGE_HEAD.unpack_from(buf, pos + 9)
                data = bytes(buf[pos + 9:end])
                records = [(cid, seq, t_log, t_pub, _MESSAGE_HEAD.size, end - pos - 9)]
            channels = self._channels
            for cid, seq, t_log, t_pub, start, stop in records:
                ch = channels.get(cid)
                if ch is None:
                    unknown += 1
                    continue
                n_messages += 1
                if last is None or t_log > last:
                    last = t_log
                if wanted is None or ch.topic in wanted:
                    yield LogMessage(ch.topic, t_log, t_pub, seq, data[start:stop], cid)
        if unknown:
            problems.append(f"{unknown} messages skipped: their channel is not defined in the readable part")
        if crc_less:
            problems.append(f"{crc_less} chunks carry no CRC and could not be checked")
        self._warned = True
        self._report = LogReport(
            complete=self._complete, messages=n_messages,
            chunks=sum(1 for op, _, _ in self._items if op == _OP_CHUNK) + self._damaged_chunks,
            chunks_corrupt=corrupt + self._damaged_chunks,
            bytes_total=self.size, bytes_lost=self._lost + lost, last_log_time_ns=last,
            problems=tuple(self._problems + problems), navfilter_log=self.is_navfilter_log,
            messages_unknown_channel=unknown)

    @property
    def report(self) -> LogReport:
        """The report of the last complete :meth:`messages` pass (one is run now if none was)."""
        if self._report is None:
            for _ in self.messages(()):
                pass
        assert self._report is not None
        return self._report

    # ------------------------------------------------------------------ decoding

    def _channel_of(self, m: LogMessage) -> _Channel:
        ch = self._channels.get(m.channel_id) if m.channel_id else None
        if ch is None:
            cid = self._by_topic.get(m.topic)
            ch = None if cid is None else self._channels.get(cid)
        if ch is None:
            raise LogError(f"{self.path}: no channel for topic {m.topic!r}")
        return ch

    def decode_json(self, m: LogMessage) -> dict[str, Any]:
        """The JSON object of a message on a ``json`` channel (LogError otherwise)."""
        ch = self._channel_of(m)
        if ch.message_encoding != "json":
            raise LogError(f"{self.path}: topic {m.topic} is {ch.message_encoding!r}, not json")
        try:
            try:
                # orjson parses the recorded estimates' 90 floats 2.5x as fast (the same
                # doubles: both round correctly); it refuses NaN and Infinity, which Python's
                # json writes for non-finite values, and integers beyond 64 bits.
                value = orjson.loads(m.data)
            except orjson.JSONDecodeError:
                value = json.loads(m.data)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise LogError(f"{self.path}: message {m.sequence} on {m.topic} is not valid JSON: {e}") from None
        if not isinstance(value, dict):
            raise LogError(f"{self.path}: message {m.sequence} on {m.topic} is JSON but not an object")
        return value

    def decode_proto(self, m: LogMessage) -> Any:
        """The protobuf message of a ``protobuf`` channel, decoded with the schema recorded in the
        file (``mcap_protobuf.decoder.DecoderFactory``); LogError otherwise."""
        ch = self._channel_of(m)
        decoder = self._decoders.get(ch.id)
        if decoder is None:
            from mcap_protobuf.decoder import DecoderFactory

            schema = self._schemas.get(ch.schema_id)
            try:
                decoder = DecoderFactory().decoder_for(ch.message_encoding, schema)
            except Exception as e:  # a damaged FileDescriptorSet raises protobuf's own errors
                raise LogError(f"{self.path}: the schema of {m.topic} cannot be loaded: {e}") from None
            if decoder is None:
                raise LogError(f"{self.path}: topic {m.topic} is {ch.message_encoding!r} with schema "
                               f"{getattr(schema, 'name', None)!r}, not protobuf")
            self._decoders[ch.id] = decoder
        try:
            return decoder(m.data)
        except Exception as e:  # protobuf's DecodeError
            raise LogError(f"{self.path}: message {m.sequence} on {m.topic} does not decode: {e}") from None
