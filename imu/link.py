"""The autopilot link: MAVLink 2 to ArduSub over TCP, UDP or serial (the imu package's one I/O module).

What it does (PROTOCOLS.md §2)
------------------------------
* Identity ``source_system`` 1 / ``source_component`` 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY),
  never system 255 (that would mask a lost ground station in ArduSub's GCS failsafe).
* A HEARTBEAT every ``heartbeat_period_s`` as MAV_TYPE_ONBOARD_CONTROLLER (18) /
  MAV_AUTOPILOT_INVALID (8), from start-up on (over ``udpout`` that is how the vehicle learns us).
* The first HEARTBEAT from a component 1 that is an autopilot (``autopilot`` ≠ INVALID) gives
  ``target_system``; from then on "autopilot messages" are those from (target_system, 1).
* MAV_CMD_SET_MESSAGE_INTERVAL (511) for each configured stream, one command in flight at a time
  (a COMMAND_ACK does not say which message it is for), re-sent every ``retry_period_s`` until
  its COMMAND_ACK; ACCEPTED marks the stream acked, any other result is logged, counted
  (``intervals_refused``) and retried ten periods later.
* With an ``origin``: SET_GPS_GLOBAL_ORIGIN plus MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN) every
  ``retry_period_s`` until a GPS_GLOBAL_ORIGIN comes back (EKF3 refuses the origin before it is
  ready and once one is set, so the request finds an origin set earlier). A reported origin that
  differs from ours (beyond 1e-7° and 10 mm) is logged and counted (``origin_mismatch``) and ends
  the retries: EKF3 will not take ours.
* ``silence_timeout_s`` without an autopilot message: the link is down (logged, ``link_lost``);
  ``tcp:`` and serial links are closed and re-opened (every ``retry_period_s`` until it works,
  ``reconnects``), listening links keep listening; when the autopilot is heard again the streams
  and the origin are requested again.

Threads and sockets
-------------------
One daemon thread owns the transport: ``select()`` on its descriptors with a timeout up to the
next timer (never more than 0.25 s, never a busy loop), reads what the OS has, takes
``t_ns = clock()`` right after the read and hands the bytes, exactly as read (one UDP datagram,
or one ``recv()``/``read()`` of a stream), to ``sink(t_ns, data)``; then parses them with
:class:`MavlinkBytes`. Sockets and the serial descriptor are non-blocking, so the ``send_*``
methods (thread-safe, called from any thread) never block: they pack the message with
pymavlink's ``MAVLink`` and write it at once; a stream that cannot take a whole frame keeps the
rest and sends it when writable (new frames are dropped meanwhile, counted in ``tx_dropped``),
so frames are never cut. A TCP connect runs in the link's thread with a 0.5 s timeout. Timers
use ``time.monotonic``; ``clock`` only stamps received bytes.

The transports are this module's own sockets (pymavlink's connection classes print to stdout,
block in ``connect`` and let two processes bind one UDP port), with pymavlink's connection-string
syntax: ``tcp:HOST:PORT`` (client), ``tcpin:HOST:PORT`` (server; a new client replaces the old
one), ``udpin:HOST:PORT`` / ``udp:HOST:PORT`` / ``HOST:PORT`` (listen; replies go to every peer
heard in the last 30 s, as pymavlink's udpin), ``udpout:HOST:PORT`` (send to HOST:PORT, accept
replies from anyone), and a serial path ``/dev/ttyACM0`` or ``/dev/ttyACM0,BAUD`` (``baud``
otherwise). Port 0 is allowed for listeners (see :attr:`MavlinkLink.local_address`).

Parsing: :class:`MavlinkBytes`
------------------------------
pymavlink's own parser skips the whole claimed length of a bad frame (PROTOCOLS.md §6: with one
junk chunk before each of 300 frames only 68 came through) and reports frames with unknown ids
unchecked. :class:`MavlinkBytes` frames the stream itself and lets pymavlink decode only
candidates that pass cheap header checks: start byte 0xFD (MAVLink 2) or 0xFE (MAVLink 1); for
MAVLink 2 incompat flags ⊆ {signed}; a message id of the dialect (a random 24-bit MAVLink 2 id is
almost never one); a length ≥ 1, and for MAVLink 1 ≤ the message's full payload (MAVLink 2 may carry
extension fields newer than our dialect: the CRC decides). ``MAVLink.decode`` then checks the CRC
(with the id's CRC_EXTRA). Any failure skips ONE byte and searches for the next start byte, so a
real frame after junk is always found again. An incomplete candidate with a plausible header is
waited for (at most 280 bytes), unless a complete valid frame already starts after it: then it is
junk (real frames do not carry whole frames in their payload) and the frames behind it are not
held back. Measured (the tests'
``test_resync_*`` stream: one junk chunk of PROTOCOLS §6's kinds, i.e. 1–64 random bytes with or
without start bytes, a truncated frame, a frame with a bad CRC or an absurd length, before each of
300 real frames, read in 57-byte pieces; 3 seeds × MAVLink 1 and 2): pymavlink 2.4.50's parser
keeps 60–75 of the 300, MavlinkBytes all 300, at ≈ 4.5 ms per 27 kB on this machine. On a clean
stream it costs ≈ 9 µs per message with ``to_dict`` (pymavlink's parser ≈ 8 µs). The output depends
on the bytes and their split into reads; it is the same for any split except when a real frame's
payload holds a whole valid frame (tunnelled MAVLink; not on these links). Live and replay feed the
same reads, so they agree exactly. The link thread itself decodes only HEARTBEAT, COMMAND_ACK and
GPS_GLOBAL_ORIGIN (:meth:`MavlinkBytes.feed_selected`; everything when ``on_message`` is given):
the streams go to the sink as bytes for the caller's own parser. Measured CPU of the link thread
with the emulator in another process streaming ATTITUDE 50, SCALED_IMU2 50, SCALED_PRESSURE2 10 Hz
(+ HEARTBEAT, AHRS2, VFR_HUD 1 Hz; ≈ 113 messages/s): 1.2–1.7 % of one core on this machine over
TCP and UDP, where a bare Python select+recv loop on the same stream takes 0.8 %.

Counters (``counters``): ``rx_bytes, rx_reads, rx_messages, rx_autopilot_messages, bad_data``
(junk runs), ``junk_bytes, crc_errors, unknown_msgid, bad_header, overtaken, mavlink1_frames,
mavlink2_frames, signed_frames, heartbeats_rx, heartbeats_tx, intervals_sent, intervals_acked,
intervals_refused, interval_timeouts, origin_sent, origin_confirmed, origin_mismatch, link_lost,
recoveries, connects, reconnects, connect_failures, disconnects, tx_vpe, tx_odometry,
tx_messages, tx_dropped, tx_no_peer, sink_errors, handler_errors, rx_own``.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from imu.errors import LinkError

# MAVLink 2 must be chosen before pymavlink.mavutil is first imported (PROTOCOLS.md §2.5).
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # someone imported mavutil before us without MAVLINK20
    mavutil.set_dialect(mavutil.current_dialect)
mavlink: Any = mavutil.mavlink

__all__ = ["Endpoint", "LinkConfig", "MavlinkBytes", "MavlinkLink", "parse_connection"]

log = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MSG_ID_GPS_GLOBAL_ORIGIN = 49
AUTOPILOT_COMPONENT = 1
_NOT_AUTOPILOT_TYPES = frozenset({6, 18, 26, 27})  # GCS, ONBOARD_CONTROLLER, GIMBAL, ADSB
_MAX_FRAME = 10 + 255 + 2 + 13
_CONNECT_TIMEOUT_S = 0.5
_MAX_SELECT_S = 0.25
_UDP_PEER_TIMEOUT_S = 30.0
_MAX_TAIL = 64 * 1024


def _default_streams() -> Mapping[str, float]:
    return MappingProxyType({"ATTITUDE": 50.0, "SCALED_IMU2": 50.0, "SCALED_PRESSURE2": 10.0})


# --------------------------------------------------------------------------- connection strings


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string: ``kind`` and ``host``/``port`` (sockets) or ``path``/``baud``."""

    kind: Literal["tcp", "tcpin", "udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    path: str = ""
    baud: int = 0

    @property
    def listens(self) -> bool:
        return self.kind in ("tcpin", "udpin")


def _host_port(connection: str, rest: str, *, allow_zero: bool) -> tuple[str, int]:
    host, sep, port_s = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_s:
        raise LinkError(f"connection {connection!r}: expected HOST:PORT after the prefix")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"connection {connection!r}: port {port_s!r} is not a number") from None
    if not (0 if allow_zero else 1) <= port <= 65535:
        raise LinkError(f"connection {connection!r}: port {port} out of range")
    return host, port


def parse_connection(connection: str, baud: int = 115200) -> Endpoint:
    """Parse a pymavlink-style connection string (see the module doc) or raise :class:`LinkError`."""
    if not isinstance(connection, str) or not connection.strip():
        raise LinkError(f"connection must be a non-empty string, got {connection!r}")
    s = connection.strip()
    for prefix, kind in (("tcpin:", "tcpin"), ("tcp:", "tcp"), ("udpin:", "udpin"), ("udpout:", "udpout"),
                         ("udp:", "udpin")):
        if s.startswith(prefix):
            host, port = _host_port(connection, s[len(prefix):], allow_zero=kind in ("tcpin", "udpin"))
            return Endpoint(kind, host=host, port=port)  # type: ignore[arg-type]
    for prefix in ("udpbcast:", "mcast:", "ws:", "wss:", "wsserver:", "uds:", "unix:", "csv:"):
        if s.startswith(prefix):
            raise LinkError(f"connection {connection!r}: {prefix[:-1]} links are not supported "
                            "(use tcp:, tcpin:, udpin:, udpout: or a serial path)")
    if s.startswith("/") or s.upper().startswith("COM") or os.path.exists(s.split(",")[0]):
        path, b = s, baud
        if "," in s and not os.path.exists(s):
            path, _, b_s = s.rpartition(",")
            try:
                b = int(b_s)
            except ValueError:
                raise LinkError(f"connection {connection!r}: baud {b_s!r} is not a number") from None
        if isinstance(b, bool) or not isinstance(b, int) or not 50 <= b <= 12_000_000:
            raise LinkError(f"connection {connection!r}: baud {b!r} out of range [50, 12000000]")
        if path.lower().endswith((".tlog", ".bin", ".log", ".mavlink", ".raw")):
            raise LinkError(f"connection {connection!r}: log files are not a live link")
        return Endpoint("serial", path=path, baud=b)
    if ":" in s:  # pymavlink reads a bare HOST:PORT as a UDP listener
        host, port = _host_port(connection, s, allow_zero=True)
        return Endpoint("udpin", host=host, port=port)
    raise LinkError(f"connection {connection!r}: not tcp:/tcpin:/udpin:/udpout:HOST:PORT nor a serial path")


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class LinkConfig:
    """Settings of :class:`MavlinkLink` (validated on construction: :class:`LinkError`).

    Attributes
    ----------
    connection
        A connection string (module doc); default BlueOS's internal TCP link.
    baud
        Serial baud rate when ``connection`` is a path without ``,BAUD``.
    source_system, source_component
        Our identity: the vehicle's system id (never 255) and a companion component (not 0 or 1).
    streams_hz
        Message name → rate (Hz, in (0, 500]) requested with SET_MESSAGE_INTERVAL.
    origin
        ``(lat_deg, lon_deg, alt_m)`` (alt MSL, positive up) for SET_GPS_GLOBAL_ORIGIN, or ``None``.
    heartbeat_period_s, silence_timeout_s, retry_period_s
        Heartbeat period; autopilot silence after which the link is down; period of re-requests,
        origin retries and re-connects (s).
    """

    connection: str = "tcp:127.0.0.1:5777"
    baud: int = 115200
    source_system: int = 1
    source_component: int = 197
    streams_hz: Mapping[str, float] = field(default_factory=_default_streams)
    origin: tuple[float, float, float] | None = None
    heartbeat_period_s: float = 1.0
    silence_timeout_s: float = 3.0
    retry_period_s: float = 1.0

    def __post_init__(self) -> None:
        parse_connection(self.connection, self.baud)
        for name, lo, hi in (("source_system", 1, 254), ("source_component", 2, 255)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                why = " (255 is a ground station's id: it would mask a lost GCS)" if v == 255 else ""
                raise LinkError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}{why}")
        for name in ("heartbeat_period_s", "silence_timeout_s", "retry_period_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                math.isfinite(v) and 0.01 <= v <= 3600
            ):
                raise LinkError(f"{name} must be in [0.01, 3600] s, got {v!r}")
        streams = dict(self.streams_hz)
        for name, hz in streams.items():
            cls = _message_class(name)
            if cls is None:
                raise LinkError(f"streams_hz names unknown MAVLink message {name!r}")
            if isinstance(hz, bool) or not isinstance(hz, int | float) or not (
                math.isfinite(hz) and 0 < hz <= 500
            ):
                raise LinkError(f"streams_hz[{name!r}] must be in (0, 500] Hz, got {hz!r}")
        object.__setattr__(self, "streams_hz", MappingProxyType(streams))
        if self.origin is not None:
            try:
                lat, lon, alt = (float(v) for v in self.origin)
            except (TypeError, ValueError):
                raise LinkError(f"origin must be (lat_deg, lon_deg, alt_m), got {self.origin!r}") from None
            if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -12_000 <= alt <= 10_000):
                raise LinkError(f"origin out of range (lat ±90°, lon ±180°, alt −12..10 km): {self.origin!r}")
            object.__setattr__(self, "origin", (lat, lon, alt))


def _message_class(name: str) -> Any:
    msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
    return None if msg_id is None else mavlink.mavlink_map.get(msg_id)


# --------------------------------------------------------------------------- parser


_PARSER_COUNTERS = ("bytes", "messages", "bad_data", "junk_bytes", "crc_errors", "unknown_msgid",
                    "bad_header", "overtaken", "mavlink1_frames", "mavlink2_frames", "signed_frames")
_BAD_HEADER, _UNKNOWN, _WAIT, _READY = range(4)


class MavlinkBytes:
    """Raw bytes → message dicts, resynchronising byte by byte; never raises (module doc).

    Each dict is ``msg.to_dict()`` plus ``_srcSystem``, ``_srcComponent``, ``_seq`` and
    ``_mavlink_version`` (1 or 2). The same byte stream gives the same dicts however it is split
    across :meth:`feed` calls.

    Counters: ``bytes`` fed, ``messages`` decoded, ``bad_data`` (runs of skipped bytes between
    good frames), ``junk_bytes`` (bytes skipped), ``crc_errors`` (plausible candidates that failed
    the CRC or the decode), ``unknown_msgid``, ``bad_header`` (impossible flags or length),
    ``overtaken`` (incomplete candidates given up because a complete valid frame starts after
    them), ``mavlink1_frames``, ``mavlink2_frames``, ``signed_frames``.
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._map: dict[int, Any] = mavlink.mavlink_map
        self._plain: dict[int, Any] = {}  # msg id → (name, struct, (field, position)…) or False
        self._buf = bytearray()
        self._in_junk = False
        self._c: dict[str, int] = dict.fromkeys(_PARSER_COUNTERS, 0)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._c)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a plausible frame."""
        return len(self._buf)

    def _skip(self, n: int) -> None:
        if not self._in_junk:
            self._in_junk = True
            self._c["bad_data"] += 1
        self._c["junk_bytes"] += n

    def _probe(self, i: int) -> tuple[int, int, int]:
        """``(verdict, frame length, version)`` of the candidate at ``buf[i]`` (a start byte)."""
        buf = self._buf
        avail = len(buf) - i
        if buf[i] == 0xFD:
            if avail < 10:
                return _WAIT, 0, 2
            mlen, iflags = buf[i + 1], buf[i + 2]
            if iflags & ~0x01:
                return _BAD_HEADER, 0, 2
            msg_id = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            flen, version = 12 + mlen + (13 if iflags & 0x01 else 0), 2
        else:
            if avail < 6:
                return _WAIT, 0, 1
            mlen, msg_id = buf[i + 1], buf[i + 5]
            flen, version = 8 + mlen, 1
        cls = self._map.get(msg_id)
        if cls is None:
            return _UNKNOWN, 0, version
        # MAVLink 2 never sends an empty payload; a longer payload than we know can be a newer
        # dialect's extension fields (the CRC decides). MAVLink 1 has no extensions.
        if mlen < 1 or (version == 1 and mlen > cls.unpacker.size):
            return _BAD_HEADER, 0, version
        return (_READY if avail >= flen else _WAIT), flen, version

    def _decode(self, i: int, flen: int, version: int, msg_id: int) -> dict[str, Any] | None:
        """The frame at ``buf[i:i+flen]`` as ``to_dict()`` (without the header fields), or None
        when its CRC or payload is bad."""
        buf = self._buf
        plain: Any = self._plain.get(msg_id)
        if plain is None:
            cls = self._map[msg_id]
            # Numbers only (no arrays, no strings): the payload unpacks straight into the dict.
            ok = sum(cls.lengths) == len(cls.lengths) and "char" not in cls.fieldtypes
            plain = self._plain[msg_id] = (
                (cls.msgname, cls.unpacker, tuple(zip(cls.fieldnames, cls.orders, strict=True)))
                if ok else False)
        if plain:
            # pymavlink's own decode of such a message, without building the message object
            # (3x the cost): same CRC, zero-padding of a truncated payload, struct and order.
            if not self._crc_ok(i, flen, version, msg_id):
                return None
            name, unpacker, fields = plain
            hdr = 10 if version == 2 else 6
            payload = bytes(buf[i + hdr : i + hdr + buf[i + 1]]).ljust(unpacker.size, b"\0")
            t = unpacker.unpack(payload[: unpacker.size])
            d: dict[str, Any] = {"mavpackettype": name}
            for fname, k in fields:
                d[fname] = t[k]
            return d
        try:
            m = self._mav.decode(bytearray(buf[i : i + flen]))
        except Exception:  # noqa: BLE001 - CRC, length or payload errors alike
            return None
        return m.to_dict()

    def _msg_id(self, i: int, version: int) -> int:
        """The message id of the frame (MAVLink ``version``) at ``buf[i]``."""
        buf = self._buf
        return buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16) if version == 2 else buf[i + 5]

    def _crc_ok(self, i: int, flen: int, version: int, msg_id: int) -> bool:
        """The frame's CRC (over header and payload plus the id's CRC_EXTRA), without decoding it."""
        buf = self._buf
        sig = 13 if version == 2 and buf[i + 2] & 0x01 else 0
        end = i + flen - sig - 2
        crc = mavlink.x25crc(bytes(buf[i + 1 : end]) + bytes((self._map[msg_id].crc_extra,)))
        return bool(crc.crc == buf[end] | (buf[end + 1] << 8))

    def _overtaken(self, i: int) -> bool:
        """Whether a complete, valid frame starts after the incomplete candidate at ``i``.

        Then the candidate is junk (a real frame does not carry a whole valid frame in its payload),
        and waiting for its claimed length would only delay the frames behind it.
        """
        buf, n = self._buf, len(self._buf)
        j = i + 1
        while j < n:
            j2, j1 = buf.find(0xFD, j), buf.find(0xFE, j)
            j = j2 if j1 < 0 else j1 if j2 < 0 else min(j2, j1)
            if j < 0:
                return False
            verdict, flen, version = self._probe(j)
            if verdict == _READY and self._crc_ok(j, flen, version, self._msg_id(j, version)):
                return True
            j += 1
        return False

    def feed(self, data: bytes | bytearray | memoryview) -> list[dict[str, Any]]:
        """Append ``data``; return the messages completed by it, in stream order."""
        return self.feed_selected(data, None)

    def feed_selected(
        self, data: bytes | bytearray | memoryview, decode: Collection[str] | None
    ) -> list[dict[str, Any]]:
        """As :meth:`feed`, but only messages named in ``decode`` (all if ``None``) are decoded.

        The others are CRC-checked and framed the same way (same counters, same resync) and come
        out as header dicts: ``mavpackettype``, ``_srcSystem``, ``_srcComponent``, ``_seq``,
        ``_mavlink_version``. The link thread uses this to spend nothing on streams it only counts.
        """
        c = self._c
        c["bytes"] += len(data)
        buf = self._buf
        buf += data
        out: list[dict[str, Any]] = []
        i, n = 0, len(buf)
        while i < n:
            j2, j1 = buf.find(0xFD, i), buf.find(0xFE, i)
            j = j2 if j1 < 0 else j1 if j2 < 0 else min(j2, j1)
            if j < 0:
                self._skip(n - i)
                i = n
                break
            if j > i:
                self._skip(j - i)
                i = j
            verdict, flen, version = self._probe(i)
            if verdict == _WAIT:
                if not self._overtaken(i):
                    break  # plausible and incomplete: wait for the rest (≤ 280 bytes)
                c["overtaken"] += 1
                self._skip(1)
                i += 1
                continue
            if verdict != _READY:
                c["unknown_msgid" if verdict == _UNKNOWN else "bad_header"] += 1
                self._skip(1)
                i += 1
                continue
            d: dict[str, Any] | None
            msg_id = self._msg_id(i, version)
            if decode is None or self._map[msg_id].msgname in decode:
                d = self._decode(i, flen, version, msg_id)
            else:
                d = ({"mavpackettype": self._map[msg_id].msgname}
                     if self._crc_ok(i, flen, version, msg_id) else None)
            if d is None:
                c["crc_errors"] += 1
                self._skip(1)
                i += 1
                continue
            d["_srcSystem"] = buf[i + 5] if version == 2 else buf[i + 3]
            d["_srcComponent"] = buf[i + 6] if version == 2 else buf[i + 4]
            d["_seq"] = buf[i + 4] if version == 2 else buf[i + 2]
            d["_mavlink_version"] = version
            out.append(d)
            c["messages"] += 1
            c["mavlink2_frames" if version == 2 else "mavlink1_frames"] += 1
            if version == 2 and buf[i + 2] & 0x01:
                c["signed_frames"] += 1
            self._in_junk = False
            i += flen
        del buf[:i]
        return out


# --------------------------------------------------------------------------- transports


class _Transport:
    """One open link. Only the link thread reads and closes; writes come under the link's lock."""

    kind = ""

    def __init__(self) -> None:
        self.dead = False
        self._tail = b""

    def fds(self) -> list[int]:
        raise NotImplementedError

    def wfds(self) -> list[int]:
        return []

    def read(self, fd: int) -> bytes | None:
        """What the OS has (b"" if nothing); ``None`` when the link is gone."""
        raise NotImplementedError

    def write(self, buf: bytes) -> bool:
        raise NotImplementedError

    def flush(self) -> None:
        pass

    def has_peer(self) -> bool:
        return True

    def close(self) -> None:
        raise NotImplementedError

    def local_address(self) -> tuple[str, int] | None:
        return None


class _StreamTransport(_Transport):
    """Byte streams (TCP, serial): whole frames only; a partial write keeps its tail."""

    def _send(self, b: bytes) -> int:
        raise NotImplementedError

    def _push(self, b: bytes) -> int:
        try:
            return self._send(b)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as e:
            log.warning("write failed on %s: %s", self.kind, e)
            self.dead = True
            return 0

    def flush(self) -> None:
        if self._tail and not self.dead:
            k = self._push(self._tail)
            self._tail = self._tail[k:]

    def write(self, buf: bytes) -> bool:
        if self.dead:
            return False
        self.flush()
        if self._tail or self.dead:
            return False
        k = self._push(buf)
        if self.dead:
            return False
        if k < len(buf):
            self._tail = buf[k:]
        return True

    def wfds(self) -> list[int]:
        return self.fds()[-1:] if self._tail else []


class _TcpClient(_StreamTransport):
    kind = "tcp"

    def __init__(self, addr: tuple[Any, ...], family: int) -> None:
        super().__init__()
        s = socket.socket(family, socket.SOCK_STREAM)
        try:
            s.settimeout(_CONNECT_TIMEOUT_S)
            s.connect(addr)
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            s.close()
            raise
        self.sock = s

    def fds(self) -> list[int]:
        return [self.sock.fileno()]

    def read(self, fd: int) -> bytes | None:
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return None
        return data if data else None

    def _send(self, b: bytes) -> int:
        return self.sock.send(b)

    def close(self) -> None:
        self.sock.close()


class _TcpServer(_StreamTransport):
    kind = "tcpin"

    def __init__(self, addr: tuple[Any, ...], family: int) -> None:
        super().__init__()
        ls = socket.socket(family, socket.SOCK_STREAM)
        try:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TCP: only skips TIME_WAIT
            ls.bind(addr)
            ls.listen(2)
            ls.setblocking(False)
        except OSError:
            ls.close()
            raise
        self.listener = ls
        self.client: socket.socket | None = None
        self.accepted = 0

    def fds(self) -> list[int]:
        return [self.listener.fileno()] + ([self.client.fileno()] if self.client else [])

    def wfds(self) -> list[int]:
        return [self.client.fileno()] if self.client is not None and self._tail else []

    def read(self, fd: int) -> bytes | None:
        if fd == self.listener.fileno():
            try:
                c, peer = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return b""
            except OSError as e:
                log.warning("accept failed: %s", e)
                return b""
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.client is not None:
                log.info("tcpin: new client %s replaces the previous one", peer)
                self.client.close()
            self.client, self._tail = c, b""
            self.accepted += 1
            return b""
        if self.client is None:
            return b""
        try:
            data = self.client.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            # The client left: keep listening (the server transport itself stays up).
            self.client.close()
            self.client, self._tail = None, b""
            return None
        return data

    def _send(self, b: bytes) -> int:
        if self.client is None:
            raise BlockingIOError
        return self.client.send(b)

    def _push(self, b: bytes) -> int:
        try:
            return self._send(b)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as e:
            log.warning("tcpin: write failed, dropping the client: %s", e)
            if self.client is not None:
                self.client.close()
            self.client, self._tail = None, b""
            return 0

    def has_peer(self) -> bool:
        return self.client is not None

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.listener.close()

    def local_address(self) -> tuple[str, int] | None:
        a = self.listener.getsockname()
        return str(a[0]), int(a[1])


class _Udp(_Transport):
    def __init__(self, addr: tuple[Any, ...], family: int, listen: bool) -> None:
        super().__init__()
        self.kind = "udpin" if listen else "udpout"
        s = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if listen:
                s.bind(addr)  # no SO_REUSEADDR: a second listener on the port is an error, not a silent split
            else:
                s.bind(("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
            s.setblocking(False)
        except OSError:
            s.close()
            raise
        self.sock = s
        self.listen = listen
        self.dest = None if listen else addr
        self.peers: dict[Any, float] = {}

    def fds(self) -> list[int]:
        return [self.sock.fileno()]

    def read(self, fd: int) -> bytes | None:
        try:
            data, peer = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""
        except OSError as e:
            log.debug("udp recv error: %s", e)
            return b""
        if self.listen:
            self.peers[peer] = time.monotonic()
        return data

    def write(self, buf: bytes) -> bool:
        targets: list[Any]
        if self.listen:
            now = time.monotonic()
            stale = [p for p, t in self.peers.items() if now - t > _UDP_PEER_TIMEOUT_S]
            if len(stale) == len(self.peers) and stale:
                stale.remove(max(self.peers, key=lambda p: self.peers[p]))  # keep the latest
            for p in stale:
                del self.peers[p]
            targets = list(self.peers)
        else:
            targets = [self.dest]
        ok = False
        for p in targets:
            try:
                self.sock.sendto(buf, p)
                ok = True
            except OSError as e:
                log.debug("udp send to %s failed: %s", p, e)
        return ok

    def has_peer(self) -> bool:
        return bool(self.peers) if self.listen else True

    def close(self) -> None:
        self.sock.close()

    def local_address(self) -> tuple[str, int] | None:
        a = self.sock.getsockname()
        return str(a[0]), int(a[1])


class _Serial(_StreamTransport):
    kind = "serial"

    def __init__(self, path: str, baud: int) -> None:
        super().__init__()
        import serial  # pyserial; only serial links need it

        try:
            self.port = serial.Serial(path, baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as e:
            raise OSError(str(e)) from None
        self.fd = self.port.fileno()
        os.set_blocking(self.fd, False)

    def fds(self) -> list[int]:
        return [self.fd]

    def read(self, fd: int) -> bytes | None:
        try:
            data = os.read(self.fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return None
        return data if data else None

    def _send(self, b: bytes) -> int:
        return os.write(self.fd, b)

    def close(self) -> None:
        try:
            self.port.close()
        except Exception:  # noqa: BLE001 - the device may already be gone
            pass


def _resolve(ep: Endpoint, connection: str) -> tuple[tuple[Any, ...], int]:
    try:
        infos = socket.getaddrinfo(ep.host, ep.port, 0, socket.SOCK_DGRAM if ep.kind.startswith("udp")
                                   else socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise LinkError(f"connection {connection!r}: cannot resolve host {ep.host!r} ({e})") from None
    infos.sort(key=lambda i: i[0] != socket.AF_INET)  # prefer IPv4, as pymavlink does
    return infos[0][4], int(infos[0][0])


# --------------------------------------------------------------------------- the link


@dataclass
class _Stream:
    name: str
    msg_id: int
    interval_us: int
    acked: bool = False
    result: int | None = None
    next_try: float = 0.0
    tries: int = 0


class MavlinkLink:
    """MAVLink link to the autopilot in its own daemon thread (module doc).

    Parameters
    ----------
    config
        :class:`LinkConfig`.
    sink
        ``sink(t_ns, data)`` receives every read's bytes exactly as read, in the link thread.
    clock
        Integer-ns clock for ``t_ns`` (default ``time.monotonic_ns``).
    on_message
        Optional callback ``on_message(t_ns, msg_dict)`` for every decoded message (link thread).
    """

    def __init__(
        self,
        config: LinkConfig,
        sink: Callable[[int, bytes], None],
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        on_message: Callable[[int, dict[str, Any]], None] | None = None,
    ) -> None:
        self.config = config
        self._ep = parse_connection(config.connection, config.baud)
        self._sink = sink
        self._clock = clock
        self._on_message = on_message
        self._parser = MavlinkBytes()
        # The thread itself reads only these; the rest is framed, CRC-checked and counted.
        self._decode_types: frozenset[str] | None = (
            None if on_message is not None else frozenset({"HEARTBEAT", "COMMAND_ACK", "GPS_GLOBAL_ORIGIN"})
        )
        self._mav = mavlink.MAVLink(
            None, srcSystem=config.source_system, srcComponent=config.source_component
        )
        self._tx_lock = threading.Lock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._transport: _Transport | None = None
        self._addr: tuple[Any, ...] | None = None
        self._family: int = socket.AF_INET
        self._c: dict[str, int] = dict.fromkeys(
            ("rx_bytes", "rx_reads", "rx_messages", "rx_autopilot_messages", "heartbeats_rx", "heartbeats_tx",
             "intervals_sent", "intervals_acked", "intervals_refused", "interval_timeouts", "origin_sent",
             "origin_confirmed", "origin_mismatch", "link_lost", "recoveries", "connects", "reconnects",
             "connect_failures", "disconnects", "tx_vpe", "tx_odometry", "tx_messages",
             "tx_dropped", "tx_no_peer", "sink_errors", "handler_errors", "rx_own"), 0)
        self._streams = [
            _Stream(name, int(getattr(mavlink, f"MAVLINK_MSG_ID_{name}")), int(round(1e6 / hz)))
            for name, hz in config.streams_hz.items()
        ]
        self._outstanding: _Stream | None = None
        self._outstanding_since = 0.0
        self.target_system: int | None = None
        self._autopilot_seen = False
        self._ever_seen = False
        self._last_ap_rx: float | None = None
        self._peer_version: int | None = None
        self._origin_confirmed = False
        self._origin_mismatch = False
        self._origin_reported: tuple[int, int, int] | None = None
        self._next_origin = 0.0
        self._next_hb = 0.0
        self._next_open = 0.0
        self._rx_types: dict[str, int] = {}
        self._warned: dict[str, float] = {}

    # ----------------------------------------------------------------- public API

    def start(self) -> None:
        """Check the connection and start the link thread; returns at once. :class:`LinkError` if unusable."""
        if self._thread is not None:
            return
        ep, conn = self._ep, self.config.connection
        if ep.kind == "serial":
            if not os.path.exists(ep.path):
                raise LinkError(f"connection {conn!r}: serial device {ep.path!r} does not exist")
            self._transport = self._open_or_raise(conn)
        else:
            self._addr, self._family = _resolve(ep, conn)
            if ep.kind != "tcp":  # a listener or udpout: bind now, so a taken port fails here
                self._transport = self._open_or_raise(conn)
        if self._transport is not None:
            self._c["connects"] += 1
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close the link (returns within about a second)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        with self._tx_lock:
            if self._transport is not None:
                self._transport.close()
                self._transport = None

    def send_vision_position_estimate(self, fields: Mapping[str, Any]) -> bool:
        """Send VISION_POSITION_ESTIMATE (fields as :func:`imu.encode.vision_position_estimate`).

        Returns False if it could not be sent now (no connection or peer, a full stream buffer).
        Raises :class:`LinkError` if ``fields`` do not form the message (a programming error).
        """
        msg = self._encode("vision_position_estimate", fields)
        ok = self._send(msg)
        if ok:
            self._count("tx_vpe")
        return ok

    def send_odometry(self, fields: Mapping[str, Any]) -> bool:
        """Send ODOMETRY (fields as :func:`imu.encode.odometry`); as :meth:`send_vision_position_estimate`."""
        msg = self._encode("odometry", fields)
        ok = self._send(msg)
        if ok:
            self._count("tx_odometry")
        return ok

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            out = dict(self._c)
        p = self._parser.counters
        for k in ("bad_data", "junk_bytes", "crc_errors", "unknown_msgid", "bad_header", "overtaken",
                  "mavlink1_frames", "mavlink2_frames", "signed_frames"):
            out[k] = p[k]
        return out

    @property
    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            t = self._transport
            return {
                "connected": t is not None and not t.dead and t.has_peer(),
                "autopilot_seen": self._autopilot_seen,
                "target_system": self.target_system,
                "streams_acked": {s.name: s.acked for s in self._streams},
                "streams_refused": {s.name: s.result for s in self._streams if s.result not in (None, 0)},
                "origin_confirmed": self._origin_confirmed,
                "origin_mismatch": self._origin_mismatch,
                "origin_reported": self._origin_reported,
                "last_rx_age_s": None if self._last_ap_rx is None else now - self._last_ap_rx,
                "peer_mavlink_version": self._peer_version,
                "rx_types": dict(self._rx_types),
            }

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound address of a listening or udpout link (useful with port 0), else ``None``."""
        t = self._transport
        return t.local_address() if t is not None else None

    # ----------------------------------------------------------------- sending

    def _encode(self, name: str, fields: Mapping[str, Any]) -> Any:
        try:
            return getattr(self._mav, f"{name}_encode")(**dict(fields))
        except TypeError as e:
            raise LinkError(f"{name} fields {sorted(fields)} do not match the message: {e}") from None

    def _send(self, msg: Any) -> bool:
        with self._tx_lock:
            t = self._transport
            if t is None or t.dead or not t.has_peer():
                self._count("tx_no_peer")
                return False
            try:
                buf = msg.pack(self._mav)
            except Exception as e:  # noqa: BLE001 - struct errors: a value does not fit its field
                raise LinkError(f"{msg.get_type()} cannot be packed: {e}") from None
            ok = t.write(buf)
            if ok:
                self._mav.seq = (self._mav.seq + 1) % 256
        self._count("tx_messages" if ok else "tx_dropped")
        return ok

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def _warn(self, key: str, msg: str, *args: Any, period_s: float = 10.0) -> None:
        now = time.monotonic()
        if now - self._warned.get(key, -math.inf) >= period_s:
            self._warned[key] = now
            log.warning(msg, *args)

    # ----------------------------------------------------------------- transport management

    def _open(self) -> _Transport:
        ep = self._ep
        if ep.kind == "serial":
            return _Serial(ep.path, ep.baud)
        assert self._addr is not None
        if ep.kind == "tcp":
            return _TcpClient(self._addr, self._family)
        if ep.kind == "tcpin":
            return _TcpServer(self._addr, self._family)
        return _Udp(self._addr, self._family, listen=ep.kind == "udpin")

    def _open_or_raise(self, conn: str) -> _Transport:
        try:
            return self._open()
        except OSError as e:
            reason = e.strerror or str(e)
            raise LinkError(f"connection {conn!r}: cannot open: {reason}") from None

    def _try_open(self, now: float) -> None:
        try:
            t = self._open()
        except OSError as e:
            self._count("connect_failures")
            self._warn("open", "mavlink: cannot open %s: %s (retrying every %.1f s)",
                       self.config.connection, e.strerror or e, self.config.retry_period_s)
            self._next_open = now + self.config.retry_period_s
            return
        with self._tx_lock:
            self._transport = t
        self._count("connects")
        if self._c["connects"] > 1:
            self._count("reconnects")
            log.info("mavlink: %s re-opened", self.config.connection)

    def _drop_transport(self, why: str, now: float) -> None:
        with self._tx_lock:
            t, self._transport = self._transport, None
            if t is not None:
                t.close()
        self._count("disconnects")
        self._warn("drop", "mavlink: %s closed (%s); re-opening", self.config.connection, why, period_s=1.0)
        self._next_open = now

    # ----------------------------------------------------------------- the thread

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:  # noqa: BLE001 - never let the link thread die; pace the retries
                self._count("handler_errors")
                self._warn("step", "mavlink: unexpected error in the link thread", period_s=5.0)
                log.debug("link thread error", exc_info=True)
                self._stop.wait(0.1)
        log.debug("mavlink link thread stopped")

    def _step(self) -> None:
        now = time.monotonic()
        t = self._transport
        if t is not None and t.dead:
            self._drop_transport("write error", now)
            t = None
        if t is None:
            if now >= self._next_open:
                self._try_open(now)
                t = self._transport
            if t is None:
                self._stop.wait(min(_MAX_SELECT_S, max(0.0, self._next_open - now)))
                return
        timeout = min(_MAX_SELECT_S, max(0.0, self._next_deadline() - now))
        with self._tx_lock:
            rfds, wfds = t.fds(), t.wfds()
        r, w, _ = select.select(rfds, wfds, [], timeout)
        if w:
            with self._tx_lock:
                t.flush()
        for fd in r:
            with self._tx_lock:
                data = t.read(fd)
            t_ns = self._clock()
            if data is None:
                if isinstance(t, _TcpServer):
                    self._count("disconnects")
                    self._warn("client", "mavlink: tcpin client left; listening", period_s=1.0)
                else:
                    self._drop_transport("end of stream", time.monotonic())
                    return
            elif data:
                self._on_bytes(t_ns, data)
        self._timers(time.monotonic())

    def _next_deadline(self) -> float:
        d = self._next_hb
        if self._autopilot_seen and self._last_ap_rx is not None:
            d = min(d, self._last_ap_rx + self.config.silence_timeout_s)
            if self._outstanding is not None:
                d = min(d, self._outstanding_since + self.config.retry_period_s)
            else:
                pending = [s.next_try for s in self._streams if not s.acked]
                if pending:
                    d = min(d, min(pending))
            if self.config.origin is not None and not self._origin_confirmed and not self._origin_mismatch:
                d = min(d, self._next_origin)
        return d

    def _on_bytes(self, t_ns: int, data: bytes) -> None:
        with self._lock:
            self._c["rx_bytes"] += len(data)
            self._c["rx_reads"] += 1
        try:
            self._sink(t_ns, data)
        except Exception:  # noqa: BLE001 - a failing recorder must not stop the link
            self._count("sink_errors")
            self._warn("sink", "mavlink: sink raised", period_s=5.0)
            log.debug("sink error", exc_info=True)
        now = time.monotonic()
        for m in self._parser.feed_selected(data, self._decode_types):
            try:
                self._handle(t_ns, m, now)
            except Exception:  # noqa: BLE001 - one odd message must not stop the link
                self._count("handler_errors")
                self._warn("handle", "mavlink: error handling %s", m.get("mavpackettype"), period_s=5.0)
                log.debug("handler error", exc_info=True)

    def _handle(self, t_ns: int, m: dict[str, Any], now: float) -> None:
        sysid, compid, mtype = m["_srcSystem"], m["_srcComponent"], m["mavpackettype"]
        c = self._c
        with self._lock:
            c["rx_messages"] += 1
            if mtype == "HEARTBEAT":
                c["heartbeats_rx"] += 1
        if (sysid, compid) == (self.config.source_system, self.config.source_component):
            self._count("rx_own")
            return
        if mtype == "HEARTBEAT" and self.target_system is None and compid == AUTOPILOT_COMPONENT \
                and m.get("autopilot") != MAV_AUTOPILOT_INVALID and m.get("type") not in _NOT_AUTOPILOT_TYPES:
            self.target_system = int(sysid)
            log.info("mavlink: autopilot is system %d (type %s, MAVLink %d)", sysid, m.get("type"),
                     m["_mavlink_version"])
        if self.target_system is None or (sysid, compid) != (self.target_system, AUTOPILOT_COMPONENT):
            self._deliver(t_ns, m)
            return
        with self._lock:
            c["rx_autopilot_messages"] += 1
            self._rx_types[mtype] = self._rx_types.get(mtype, 0) + 1
            self._last_ap_rx = now
            if m["_mavlink_version"] != self._peer_version:
                if m["_mavlink_version"] == 1:
                    log.warning("mavlink: the autopilot speaks MAVLink 1 (accepted; we send MAVLink 2)")
                self._peer_version = m["_mavlink_version"]
            if not self._autopilot_seen:
                self._autopilot_seen = True
                if self._ever_seen:
                    c["recoveries"] += 1
                    log.info("mavlink: autopilot heard again; requesting streams and origin")
                self._ever_seen = True
                for s in self._streams:
                    s.next_try, s.tries = now, 0
                self._next_origin = now
        if mtype == "COMMAND_ACK" and m.get("command") == MAV_CMD_SET_MESSAGE_INTERVAL:
            self._on_interval_ack(m, now)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self._on_origin(m)
        self._deliver(t_ns, m)

    def _deliver(self, t_ns: int, m: dict[str, Any]) -> None:
        if self._on_message is not None:
            self._on_message(t_ns, m)

    def _on_interval_ack(self, m: dict[str, Any], now: float) -> None:
        ts, tc = m.get("target_system", 0), m.get("target_component", 0)
        if (ts, tc) != (0, 0) and (ts, tc) != (self.config.source_system, self.config.source_component):
            return  # someone else's command (a GCS asking for its own rates)
        s = self._outstanding
        if s is None:
            return
        self._outstanding = None
        result = int(m.get("result", -1))
        with self._lock:
            s.result = result
            if result == MAV_RESULT_ACCEPTED:
                s.acked = True
                self._c["intervals_acked"] += 1
            else:
                s.acked = False
                s.next_try = now + 10 * self.config.retry_period_s
                self._c["intervals_refused"] += 1
        if result != MAV_RESULT_ACCEPTED:
            self._warn(f"refused-{s.name}", "mavlink: SET_MESSAGE_INTERVAL %s refused (MAV_RESULT %d)",
                       s.name, result)
        self._request_streams(now)

    def _on_origin(self, m: dict[str, Any]) -> None:
        got = (int(m.get("latitude", 0)), int(m.get("longitude", 0)), int(m.get("altitude", 0)))
        with self._lock:
            self._origin_reported = got
        if self.config.origin is None:
            return
        want = _origin_e7(self.config.origin)
        ok = abs(got[0] - want[0]) <= 1 and abs(got[1] - want[1]) <= 1 and abs(got[2] - want[2]) <= 10
        with self._lock:
            if ok:
                if not self._origin_confirmed:
                    self._c["origin_confirmed"] += 1
                    log.info("mavlink: EKF origin confirmed %s", got)
                self._origin_confirmed, self._origin_mismatch = True, False
            elif not self._origin_mismatch:
                self._origin_mismatch = True
                self._c["origin_mismatch"] += 1
                log.warning("mavlink: the autopilot reports EKF origin %s (degE7, degE7, mm), not ours %s; "
                            "it keeps its own", got, want)

    def _timers(self, now: float) -> None:
        cfg = self.config
        if now >= self._next_hb:
            ok = self._send(self._mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                                       0, 0, MAV_STATE_ACTIVE))
            if ok:
                self._count("heartbeats_tx")
            self._next_hb = max(self._next_hb + cfg.heartbeat_period_s, now + 0.5 * cfg.heartbeat_period_s)
        if not self._autopilot_seen:
            return
        assert self._last_ap_rx is not None
        age = now - self._last_ap_rx
        if age > cfg.silence_timeout_s:
            with self._lock:
                self._autopilot_seen = False
                self._c["link_lost"] += 1
                for s in self._streams:
                    s.acked = False
                self._outstanding = None
                self._origin_confirmed = self._origin_mismatch = False
            log.warning("mavlink: no autopilot message for %.1f s: link down", age)
            if self._ep.kind in ("tcp", "serial"):
                self._drop_transport("autopilot silent", now)
            return
        self._request_streams(now)
        if cfg.origin is not None and not self._origin_confirmed and not self._origin_mismatch \
                and now >= self._next_origin:
            self._send_origin()
            self._next_origin = now + cfg.retry_period_s

    def _request_streams(self, now: float) -> None:
        s = self._outstanding
        if s is not None:
            if now - self._outstanding_since < self.config.retry_period_s:
                return
            self._count("interval_timeouts")
            s.tries += 1
            if s.tries >= 3:
                # Give the others a turn; a late ACK after three periods is not expected.
                s.next_try, s.tries = now + self.config.retry_period_s, 0
                self._outstanding = s = None
        if s is None:
            due = [x for x in self._streams if not x.acked and x.next_try <= now]
            if not due:
                return
            s = due[0]
        assert self.target_system is not None
        msg = self._mav.command_long_encode(
            self.target_system, AUTOPILOT_COMPONENT, MAV_CMD_SET_MESSAGE_INTERVAL,
            0, float(s.msg_id), float(s.interval_us), 0, 0, 0, 0, 0,
        )
        self._outstanding, self._outstanding_since = s, now
        if self._send(msg):
            self._count("intervals_sent")

    def _send_origin(self) -> None:
        assert self.config.origin is not None and self.target_system is not None
        lat, lon, alt = _origin_e7(self.config.origin)
        usec = time.monotonic_ns() // 1000
        if self._send(self._mav.set_gps_global_origin_encode(self.target_system, lat, lon, alt, usec)):
            self._count("origin_sent")
        self._send(self._mav.command_long_encode(
            self.target_system, AUTOPILOT_COMPONENT, MAV_CMD_REQUEST_MESSAGE,
            0, float(MSG_ID_GPS_GLOBAL_ORIGIN), 0, 0, 0, 0, 0, 0,
        ))


def _origin_e7(origin: tuple[float, float, float]) -> tuple[int, int, int]:
    """(lat degE7, lon degE7, alt mm) as SET_GPS_GLOBAL_ORIGIN carries them."""
    return int(round(origin[0] * 1e7)), int(round(origin[1] * 1e7)), int(round(origin[2] * 1000))

