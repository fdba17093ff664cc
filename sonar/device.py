"""The Ping360 link: serial (pyserial) or UDP transport, scan control, raw bytes to a sink (I/O).

This is the sonar side's one I/O module (``sonar.emulator`` is the other end, for tests and
``navfilter sim``). A :class:`Ping360Link` owns one daemon thread that opens the port, talks to the
device and hands every chunk of bytes it reads to ``sink(t_ns, data)`` exactly as the OS returned
it, with ``t_ns = clock()`` taken right after the read. The bytes are the record: the composition
root parses them with :class:`sonar.protocol.PacketParser` (live and in replay alike), so this
module's own parsing only drives the scan.

Transports
----------
``device`` is a serial path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty link) or
``udp:HOST:PORT`` (the Ethernet Ping360 listens on 12345, BlueOS bridges a serial one to 9092 and
up; PROTOCOLS.md §1.7).

- Serial: pyserial, ``exclusive=True``, low-latency mode where the driver has it, baud rate up to
  3 Mbaud. The Ping360 detects the baud rate itself: on every open, and before every retry, the link
  sends a line break and then ``'U'`` (PROTOCOLS.md §1.6, as brping does). The break also stops an
  ``auto_transmit`` stream.
  POSIX only: the port's descriptor is waited on with ``select``.
- UDP: a connected datagram socket. An empty datagram is the network form of a line break (the
  BlueOS/ping-viewer bridge convention); it is sent before ``motor_off`` when stopping a stream.

Protocol and scan
-----------------
After each open: ``general_request(device_information)``, then ``general_request(protocol_version)``.
Neither is required: after ``max_timeouts`` unanswered ``device_information`` requests the link
scans anyway (firmware unknown, so with transducer requests under ``mode="auto"``), and an
unanswered ``protocol_version`` costs one timeout. Then the scan, by one of two strategies:

- ``transducer``: one request per head angle, the next sent as soon as the reply with that angle
  arrives (as Ping Viewer does), or re-sent after a timeout. A reply whose angle is not the one
  outstanding (a late reply to a request already re-sent) is counted as ``stale_replies`` and does
  not advance the scan. Angles follow :func:`scan_angles`: full turns ``0, s, 2s, ...`` (mod 400),
  or a sector swept ``start → stop`` and back, the end points pinged once per reversal.
- ``auto_transmit`` (firmware newer than 3.3.0, PROTOCOLS.md §1.2): one command, then the device
  pushes ``auto_device_data`` by itself (start ``0`` to stop ``399`` for full turns); the link only
  watches that the stream keeps coming. ``mode="auto"`` picks it when the device's firmware is newer
  than 3.3.0 and ``step_grad`` ≤ 10; a NACK of ``auto_transmit``, or two timeouts before its first
  profile, falls back to ``transducer`` for this connection (``auto_fallbacks``).

Settings come from :func:`sonar.geometry.range_settings` (Ping Viewer's rule: 15 m → 666 ticks ×
1200 samples, 80 µs).

Timeouts and failures
---------------------
A request's deadline is ``request_timeout_s`` plus the head's travel at Ping Viewer's 2.4 s per turn.
On a timeout the link re-sends (after a break and ``'U'`` on serial: Ping Viewer found firmware 3.1.1
hangs otherwise). ``max_timeouts`` consecutive scan timeouts or NACKs, a read or write error (the port
vanished: a USB adapter pulled, a pty closed) or an ICMP "port unreachable" on UDP close the port;
it is re-opened *by the configured path* every ``reopen_period_s`` (a re-created pty or a re-enumerated
adapter may sit behind the same link under a new ``/dev/pts/N``), then the handshake and the scan
command are sent again. Every failure is logged (logger ``sonar.device``) and counted; the first
failure of a streak is a warning, the retries are debug messages, so a long outage does not flood
the log. Waiting is done in ``select`` with the deadline as timeout (at most 0.5 s, and a wake-up
pipe for :meth:`Ping360Link.stop`), so an idle link costs nothing and there is no busy loop.

Counters (``Ping360Link.counters``)
-----------------------------------
``bytes_rx``, ``reads`` (chunks handed to the sink), ``frames`` (valid frames), ``pings`` (profiles
with data), ``empty_replies``, ``requests`` (transducer requests), ``auto_commands``, ``timeouts``,
``nacks``, ``stale_replies``, ``opens`` (successful opens, the first included), ``reopens``
(successful re-opens after a failure), ``open_failures``, ``link_failures``, ``auto_fallbacks``,
``garbage_bytes``, ``checksum_errors``, ``oversize_frames`` (from the parser), ``parser_flushes``
(a false start in garbage held a reply back until the deadline, see ``_on_deadline``), ``decode_errors``
(valid frames with an unknown id or bad payload), ``other_messages``, ``sink_errors``,
``write_errors``, ``internal_errors``.
"""

from __future__ import annotations

import logging
import math
import os
import re
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal, Protocol

import serial

from sonar.errors import DeviceError, ProtocolError
from sonar.geometry import GRAD_PER_TURN, RangeSettings, range_settings
from sonar.messages import (
    Ack,
    AutoDeviceData,
    AutoTransmit,
    DeviceData,
    DeviceInformation,
    GeneralRequest,
    Message,
    MotorOff,
    Nack,
    ProtocolVersion,
    Transducer,
    decode,
)
from sonar.protocol import Packet, PacketParser

log = logging.getLogger(__name__)

ScanMode = Literal["auto", "transducer", "auto_transmit"]
SCAN_MODES: tuple[str, ...] = ("auto", "transducer", "auto_transmit")

MIN_BAUDRATE = 1200
MAX_BAUDRATE = 3_000_000
AUTO_TRANSMIT_AFTER_FIRMWARE = (3, 3, 0)
"""``auto_transmit`` is used only on firmware strictly newer than this (Ping Viewer's rule)."""
MAX_AUTO_STEPS = 10
"""``auto_transmit.num_steps`` is 1..10 motor steps of 1 grad."""
MOTOR_S_PER_GRAD = 2.4 / GRAD_PER_TURN
"""Head travel time per grad (Ping Viewer's ``_angularSpeedGradPerMs``: 2.4 s per turn), added to a
request's deadline so that a long move is not taken for a timeout."""
PING360_DEVICE_TYPE = 2
NACK_BACKOFF_S = 0.25
"""Wait after a NACK before asking again, so that a device refusing the settings is not hammered."""
IDLE_WAKE_S = 0.5
"""Longest ``select`` wait: bounds how stale the loop's view of the clock can get."""
MOTOR_OFF_WAIT_S = 0.15
"""How long :meth:`Ping360Link.stop` waits for the ``motor_off`` ACK (twice at most)."""
STOP_JOIN_S = 1.5
AUTOBAUD_SETTLE_S = 0.01
"""Pause after the autobaud ``'U'`` before the next frame, so the device has locked on."""

COUNTER_NAMES: tuple[str, ...] = (
    "bytes_rx", "reads", "frames", "pings", "empty_replies", "requests", "auto_commands",
    "timeouts", "nacks", "stale_replies", "opens", "reopens", "open_failures", "link_failures",
    "auto_fallbacks", "garbage_bytes", "checksum_errors", "oversize_frames", "parser_flushes",
    "decode_errors",
    "other_messages", "sink_errors", "write_errors", "internal_errors",
)


def _one_line(exc: BaseException) -> str:
    """An exception as one line (pyserial's messages can hold newlines)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass(frozen=True)
class ScanSettings:
    """What to scan and how. Device values follow from ``range_m`` (:attr:`device_settings`).

    Attributes
    ----------
    range_m
        One-way range (m) → sample period, samples and transmit duration by
        :func:`sonar.geometry.range_settings` (Ping Viewer's rule).
    gain_setting
        0 low, 1 normal, 2 high.
    step_grad
        Head step between pings (grad), 1..200; at most 10 for ``auto_transmit``.
    sector_grad
        ``None`` for full turns, or ``(start, stop)`` head angles (grad, 0..399): the clockwise
        sector from ``start`` to ``stop`` (it may wrap through 0), swept back and forth. Its span
        must be at least ``step_grad``.
    transmit_frequency_khz
        500..1000 kHz (650..850 is practical).
    speed_of_sound_m_s
        Used only to turn ``range_m`` into device settings.
    mode
        ``"auto"`` (``auto_transmit`` if the firmware is newer than 3.3.0 and ``step_grad`` ≤ 10,
        else ``transducer``), ``"transducer"`` or ``"auto_transmit"``.

    Raises
    ------
    DeviceError
        For any value out of range (one line naming it).
    """

    range_m: float = 15.0
    gain_setting: int = 1
    step_grad: int = 2
    sector_grad: tuple[int, int] | None = None
    transmit_frequency_khz: int = 750
    speed_of_sound_m_s: float = 1500.0
    mode: ScanMode = "auto"

    def __post_init__(self) -> None:
        if not (isinstance(self.range_m, int | float) and math.isfinite(self.range_m) and self.range_m > 0):
            raise DeviceError(f"sonar range_m must be a positive number of metres, got {self.range_m!r}")
        c = self.speed_of_sound_m_s
        if not (isinstance(c, int | float) and math.isfinite(c) and 1000.0 <= c <= 2000.0):
            raise DeviceError(f"sonar speed_of_sound_m_s must be in 1000..2000 m/s, got {c!r}")
        try:
            range_settings(float(self.range_m), float(c))
        except ValueError as exc:
            raise DeviceError(f"sonar range_m {self.range_m!r} is unusable: {_one_line(exc)}") from exc
        if not (_is_int(self.gain_setting) and self.gain_setting in (0, 1, 2)):
            raise DeviceError(f"sonar gain_setting must be 0, 1 or 2, got {self.gain_setting!r}")
        if not (_is_int(self.step_grad) and 1 <= self.step_grad <= GRAD_PER_TURN // 2):
            raise DeviceError(f"sonar step_grad must be an integer in 1..200, got {self.step_grad!r}")
        if self.mode not in SCAN_MODES:
            raise DeviceError(f"sonar scan mode must be one of {', '.join(SCAN_MODES)}, got {self.mode!r}")
        if self.mode == "auto_transmit" and self.step_grad > MAX_AUTO_STEPS:
            raise DeviceError(
                f"sonar step_grad {self.step_grad} is above {MAX_AUTO_STEPS}, the most auto_transmit "
                "can step"
            )
        f = self.transmit_frequency_khz
        if not (_is_int(f) and 500 <= f <= 1000):
            raise DeviceError(f"sonar transmit_frequency_khz must be an integer in 500..1000, got {f!r}")
        if self.sector_grad is not None:
            sec = self.sector_grad
            if not (
                isinstance(sec, tuple | list)
                and len(sec) == 2
                and all(_is_int(a) and 0 <= a < GRAD_PER_TURN for a in sec)
            ):
                raise DeviceError(
                    f"sonar sector_grad must be (start, stop) head angles in 0..399, got {sec!r}"
                )
            span = (sec[1] - sec[0]) % GRAD_PER_TURN
            if span < self.step_grad:
                raise DeviceError(
                    f"sonar sector_grad {tuple(sec)!r} spans {span} grad clockwise, less than one "
                    f"step of {self.step_grad} grad"
                )
            object.__setattr__(self, "sector_grad", (int(sec[0]), int(sec[1])))

    @property
    def device_settings(self) -> RangeSettings:
        """Sample period (ticks), samples and transmit duration (µs) for :attr:`range_m`."""
        return range_settings(float(self.range_m), float(self.speed_of_sound_m_s))

    @property
    def auto_span_grad(self) -> tuple[int, int]:
        """``(start_angle, stop_angle)`` of the ``auto_transmit`` command: the sector, or 0..399."""
        return self.sector_grad if self.sector_grad is not None else (0, GRAD_PER_TURN - 1)


def scan_angles(scan: ScanSettings) -> Iterator[int]:
    """Head angles (grad) of the ``transducer`` strategy, in order; an endless iterator.

    Full turns: ``a_k = k · step mod 400``. A sector ``(start, stop)`` with clockwise span
    ``S = (stop − start) mod 400`` visits ``start + j · step`` for ``j = 0..m``, ``m = ⌊S / step⌋``,
    then back, ``j = 0, 1, …, m, m−1, …, 1, 0, 1, …`` (each end once per reversal, as Ping Viewer).
    """
    step = scan.step_grad
    if scan.sector_grad is None:
        a = 0
        while True:
            yield a
            a = (a + step) % GRAD_PER_TURN
    start, stop = scan.sector_grad
    m = ((stop - start) % GRAD_PER_TURN) // step
    j, d = 0, 1
    while True:
        yield (start + j * step) % GRAD_PER_TURN
        if not 0 <= j + d <= m:
            d = -d
        j += d


def parse_device(device: str) -> tuple[Literal["serial"], str] | tuple[Literal["udp"], str, int]:
    """Split a device string: ``("serial", path)`` or ``("udp", host, port)``.

    ``udp:HOST:PORT`` (an IPv6 host in brackets, ``udp:[::1]:12345``); anything else without a
    ``scheme:`` prefix is a serial path. Other schemes (``tcp:``, ``serial:``, ``udpin:``) are
    refused rather than guessed at.

    Raises
    ------
    DeviceError
        For an empty string, control characters, an unknown scheme, or a bad host or port.
    """
    if not isinstance(device, str) or not device.strip():
        raise DeviceError(f"sonar device must be a serial path or udp:HOST:PORT, got {device!r}")
    if device != device.strip() or any(ch in device for ch in "\r\n\t\0"):
        raise DeviceError(f"sonar device {device!r} has surrounding blanks or control characters")
    if device[:4].lower() == "udp:":
        host, sep, port_text = device[4:].rpartition(":")
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]
        if not sep or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise DeviceError(f"sonar device {device!r} is not udp:HOST:PORT with a port in 1..65535")
        return ("udp", host, int(port_text))
    scheme = re.match(r"([A-Za-z][A-Za-z0-9+.-]*):", device)
    if scheme is not None and not re.match(r"[A-Za-z]:[\\/]", device):  # a Windows drive is a path
        raise DeviceError(
            f"sonar device {device!r}: scheme {scheme.group(1)!r} is not supported "
            "(use a serial path or udp:HOST:PORT)"
        )
    return ("serial", device)


@dataclass(frozen=True)
class DeviceConfig:
    """Where the Ping360 is and how to talk to it.

    Attributes
    ----------
    device
        A serial path or ``udp:HOST:PORT`` (:func:`parse_device`).
    baudrate
        Serial only: 1200..3 000 000 baud (the device detects it after the break).
    scan
        What to scan.
    request_timeout_s
        How long a request may go unanswered (plus the head's travel time) before it is re-sent;
        also the longest gap between two ``auto_device_data`` profiles. A 1200-sample reply takes
        about 0.1 s at 115200 baud, a 50 m ping about 0.1 s more.
    reopen_period_s
        Time between attempts to re-open a failed port.
    max_timeouts
        Consecutive timeouts (or NACKs) after which the port is closed and re-opened.

    Raises
    ------
    DeviceError
        For a bad device string or any value out of range (one line naming it).
    """

    device: str
    baudrate: int = 115200
    scan: ScanSettings = ScanSettings()  # frozen, so sharing one default instance is safe
    request_timeout_s: float = 1.0
    reopen_period_s: float = 1.0
    max_timeouts: int = 3

    def __post_init__(self) -> None:
        parse_device(self.device)
        if not (_is_int(self.baudrate) and MIN_BAUDRATE <= self.baudrate <= MAX_BAUDRATE):
            raise DeviceError(
                f"sonar baudrate must be an integer in {MIN_BAUDRATE}..{MAX_BAUDRATE}, got {self.baudrate!r}"
            )
        if not isinstance(self.scan, ScanSettings):
            raise DeviceError(f"sonar scan settings must be a ScanSettings, got {self.scan!r}")
        for name, hi in (("request_timeout_s", 60.0), ("reopen_period_s", 3600.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= hi):
                raise DeviceError(f"sonar {name} must be in (0, {hi:g}] s, got {v!r}")
        if not (_is_int(self.max_timeouts) and 1 <= self.max_timeouts <= 1000):
            raise DeviceError(f"sonar max_timeouts must be an integer in 1..1000, got {self.max_timeouts!r}")


class _Transport(Protocol):
    kind: str

    def fileno(self) -> int: ...
    def read(self) -> bytes: ...
    def write(self, data: bytes) -> None: ...
    def line_break(self) -> None: ...
    def close(self) -> None: ...


class _SerialTransport:
    """A pyserial port read with ``os.read`` on its descriptor (one chunk per readiness)."""

    kind = "serial"

    def __init__(self, path: str, baudrate: int) -> None:
        self._port = serial.Serial(path, baudrate, timeout=0, write_timeout=1.0, exclusive=True)
        try:
            self._port.set_low_latency_mode(True)
        except (OSError, ValueError, AttributeError, NotImplementedError) as exc:
            # ptys and many adapters lack ASYNC_LOW_LATENCY; it only shortens latency.
            log.debug("low-latency mode unavailable on %s: %s", path, _one_line(exc))
        self._fd = self._port.fileno()

    def fileno(self) -> int:
        return self._fd

    def read(self) -> bytes:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return b""
        if not data:
            # Readable but empty: the other end is gone (a tty never reports end of file).
            raise OSError("serial port reported data but returned none (device gone?)")
        return data

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def line_break(self) -> None:
        self._port.send_break(duration=0.25)
        time.sleep(0.001)
        self._port.write(b"U")
        time.sleep(AUTOBAUD_SETTLE_S)

    def close(self) -> None:
        self._port.close()


class _UdpTransport:
    """A connected, non-blocking datagram socket; each ``recv`` is one datagram."""

    kind = "udp"

    def __init__(self, host: str, port: int) -> None:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        self._sock = socket.socket(family, kind, proto)
        try:
            self._sock.setblocking(False)
            self._sock.connect(addr)
        except OSError:
            self._sock.close()
            raise

    def fileno(self) -> int:
        return self._sock.fileno()

    def read(self) -> bytes:
        try:
            return self._sock.recv(65535)
        except BlockingIOError:
            return b""

    def write(self, data: bytes) -> None:
        self._sock.send(data)

    def line_break(self) -> None:
        # The serial-bridge convention (ping-viewer's resetBaudrate on network links).
        self._sock.send(b"")

    def close(self) -> None:
        self._sock.close()


_State = Literal["closed", "info", "proto", "transducer", "backoff", "auto", "stopping"]


class Ping360Link:
    """A Ping360 on a serial port or UDP, scanned from a daemon thread (module docstring).

    Parameters
    ----------
    config
        Device and scan settings.
    sink
        Called from the link thread as ``sink(t_ns, data)`` with every chunk read, unchanged. It
        must be quick (put it on a queue); an exception from it is logged and counted.
    clock
        Time stamps of the reads (ns); ``time.monotonic_ns`` by default. Deadlines always use the
        real monotonic clock.
    """

    def __init__(
        self,
        config: DeviceConfig,
        sink: Callable[[int, bytes], None],
        *,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.config = config
        self._sink = sink
        self._clock = clock
        self._target = parse_device(config.device)
        self._settings = config.scan.device_settings
        self._lock = threading.Lock()
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._parser = PacketParser()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r = self._wake_w = -1
        self._transport: _Transport | None = None
        self._connected = False
        self._firmware: tuple[int, int, int] | None = None
        self._strategy: Literal["transducer", "auto_transmit"] | None = None
        self._state: _State = "closed"
        self._deadline = math.inf
        self._reopen_at = 0.0
        self._consecutive = 0
        self._failing = False  # inside a streak of failures: retries log at debug level
        self._auto_refused = False
        self._auto_seen = False
        self._angles = scan_angles(config.scan)
        self._pending_angle = next(self._angles)
        self._head_angle: int | None = None
        self._motor_off_acked = False
        self._sink_error_logged = False

    # ------------------------------------------------------------------ public API

    def start(self) -> None:
        """Open the port and start the link thread; returns at once.

        Raises
        ------
        DeviceError
            If already running, or the port cannot be opened (no such path, not a serial device,
            busy, host does not resolve): one line naming the device.
        """
        if self._thread is not None and self._thread.is_alive():
            raise DeviceError(f"sonar link to {self.config.device!r} is already running")
        try:
            transport = self._open()
        except (OSError, ValueError, serial.SerialException) as exc:
            raise DeviceError(self._open_error_text(exc)) from exc
        self._count("opens")
        self._stop_event.clear()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._transport = transport
        self._reopen_at = 0.0
        self._thread = threading.Thread(
            target=self._run, name=f"ping360-link {self.config.device}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the scan (line break if streaming, ``motor_off``), close the port, end the thread.

        Returns within about a second; idempotent.
        """
        thread = self._thread
        if thread is None:
            return
        self._stop_event.set()
        self._wake()
        thread.join(STOP_JOIN_S)
        if thread.is_alive():
            log.warning("sonar link %s: thread did not stop within %.1f s", self.config.device, STOP_JOIN_S)
            return
        self._thread = None
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        self._wake_r = self._wake_w = -1

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of the counters (module docstring)."""
        with self._lock:
            return dict(self._counters)

    @property
    def connected(self) -> bool:
        """True while the port is open and the device answered since the last open or timeout."""
        return self._connected

    @property
    def firmware(self) -> tuple[int, int, int] | None:
        """Firmware version from the last ``device_information``, if any."""
        return self._firmware

    @property
    def strategy(self) -> Literal["transducer", "auto_transmit"] | None:
        """How the current connection scans (``None`` before the handshake finished)."""
        return self._strategy

    # ------------------------------------------------------------------ thread

    def _run(self) -> None:
        try:
            self._guarded(lambda: self._on_open(time.monotonic()))
            while not self._stop_event.is_set():
                self._guarded(self._step)
        finally:
            self._shutdown()

    def _guarded(self, fn: Callable[[], None]) -> None:
        """Run one step; a bug must not kill the thread, and must not spin either."""
        try:
            fn()
        except Exception:
            self._count("internal_errors")
            log.exception("sonar link %s: internal error; re-opening the port", self.config.device)
            self._fail("internal error")

    def _step(self) -> None:
        now = time.monotonic()
        transport = self._transport
        if transport is None:
            if now < self._reopen_at:
                self._wait(self._reopen_at - now, None)
                return
            try:
                transport = self._open()
            except (OSError, ValueError, serial.SerialException) as exc:
                self._count("open_failures")
                level = logging.DEBUG if self._failing else logging.WARNING
                self._failing = True
                log.log(level, "sonar link: %s; retrying every %.1f s", self._open_error_text(exc),
                        self.config.reopen_period_s)
                self._reopen_at = time.monotonic() + self.config.reopen_period_s
                return
            self._transport = transport
            self._count("opens")
            self._count("reopens")
            log.info("sonar link %s: re-opened (%d re-opens so far)", self.config.device,
                     self._counters["reopens"])
            self._on_open(time.monotonic())
            return
        timeout = min(max(self._deadline - now, 0.0), IDLE_WAKE_S)
        if self._wait(timeout, transport.fileno()):
            self._read(transport)
        if self._transport is not None and time.monotonic() >= self._deadline:
            self._on_deadline(time.monotonic())

    def _wait(self, timeout_s: float, fd: int | None) -> bool:
        """Block until ``fd`` is readable, :meth:`stop` wakes us, or the timeout; True if readable."""
        fds = [self._wake_r] if fd is None else [self._wake_r, fd]
        try:
            ready, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            # The descriptor was closed under us (a failing port): let the read report it.
            return fd is not None
        if self._wake_r in ready:
            try:
                os.read(self._wake_r, 512)
            except BlockingIOError:
                pass
        return fd is not None and fd in ready

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass  # the pipe is full (a wake-up is pending anyway) or already closed

    def _open(self) -> _Transport:
        target = self._target
        if target[0] == "serial":
            return _SerialTransport(target[1], self.config.baudrate)
        return _UdpTransport(target[1], target[2])

    def _open_error_text(self, exc: BaseException) -> str:
        target = self._target
        if target[0] == "serial":
            return (
                f"sonar serial port {target[1]!r} at {self.config.baudrate} baud cannot be opened: "
                f"{_one_line(exc)}"
            )
        return f"sonar UDP device {target[1]}:{target[2]} cannot be opened: {_one_line(exc)}"

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def _read(self, transport: _Transport) -> None:
        try:
            data = transport.read()
        except (OSError, serial.SerialException) as exc:
            self._fail(f"read failed: {_one_line(exc)}")
            return
        if not data:
            return
        t_ns = self._clock()
        self._count("bytes_rx", len(data))
        self._count("reads")
        try:
            self._sink(t_ns, data)
        except Exception:
            self._count("sink_errors")
            if not self._sink_error_logged:
                self._sink_error_logged = True
                log.exception("sonar link %s: the sink raised (counted in sink_errors)", self.config.device)
        self._dispatch(self._parser.feed(data))

    def _dispatch(self, packets: list[Packet]) -> None:
        p = self._parser
        with self._lock:
            self._counters["garbage_bytes"] = p.garbage_bytes
            self._counters["checksum_errors"] = p.checksum_errors
            self._counters["oversize_frames"] = p.oversize_frames
        for packet in packets:
            self._handle(packet)
            if self._transport is None:
                break

    def _send(self, msg: Message) -> bool:
        transport = self._transport
        if transport is None:
            return False
        try:
            transport.write(msg.encode())
        except (OSError, serial.SerialException) as exc:
            self._count("write_errors")
            self._fail(f"write of {type(msg).__name__} failed: {_one_line(exc)}")
            return False
        return True

    def _line_break(self) -> bool:
        transport = self._transport
        if transport is None:
            return False
        try:
            transport.line_break()
        except (OSError, serial.SerialException) as exc:
            self._count("write_errors")
            self._fail(f"line break failed: {_one_line(exc)}")
            return False
        return True

    def _fail(self, reason: str) -> None:
        """Close the port and schedule a re-open by the configured path."""
        self._count("link_failures")
        level = logging.DEBUG if self._failing else logging.WARNING
        self._failing = True
        log.log(level, "sonar link %s: %s; re-opening every %.1f s", self.config.device, reason,
                self.config.reopen_period_s)
        transport, self._transport = self._transport, None
        if transport is not None:
            try:
                transport.close()
            except (OSError, serial.SerialException):
                pass
        self._connected = False
        self._state = "closed"
        self._strategy = None
        self._deadline = math.inf
        self._reopen_at = time.monotonic() + self.config.reopen_period_s

    # ------------------------------------------------------------------ protocol

    def _on_open(self, now: float) -> None:
        """Fresh connection: autobaud (serial), then ask who is there."""
        self._parser.reset()
        self._consecutive = 0
        self._auto_refused = False
        self._strategy = None
        self._head_angle = None
        if self._transport is not None and self._transport.kind == "serial" and not self._line_break():
            return
        self._state = "info"
        if self._send(GeneralRequest(DeviceInformation.MESSAGE_ID)):
            self._deadline = now + self.config.request_timeout_s

    def _travel_s(self, angle: int) -> float:
        if self._head_angle is None:
            grad = GRAD_PER_TURN // 2
        else:
            d = abs(angle - self._head_angle) % GRAD_PER_TURN
            grad = min(d, GRAD_PER_TURN - d)
        return grad * MOTOR_S_PER_GRAD

    def _use_auto(self) -> bool:
        scan = self.config.scan
        if self._auto_refused or scan.mode == "transducer":
            return False
        if scan.mode == "auto_transmit":
            return True
        return (
            self._firmware is not None
            and self._firmware > AUTO_TRANSMIT_AFTER_FIRMWARE
            and scan.step_grad <= MAX_AUTO_STEPS
        )

    def _start_scan(self, now: float) -> None:
        if self._use_auto():
            self._strategy = "auto_transmit"
            self._send_auto(now)
        else:
            self._strategy = "transducer"
            self._request_transducer(now)

    def _send_auto(self, now: float) -> None:
        scan = self.config.scan
        s = self._settings
        start, stop = scan.auto_span_grad
        cmd = AutoTransmit(
            mode=1,
            gain_setting=scan.gain_setting,
            transmit_duration=s.transmit_duration_us,
            sample_period=s.sample_period_ticks,
            transmit_frequency=scan.transmit_frequency_khz,
            number_of_samples=s.number_of_samples,
            start_angle=start,
            stop_angle=stop,
            num_steps=scan.step_grad,
            delay=0,
        )
        self._state = "auto"
        self._auto_seen = False
        if self._send(cmd):
            self._count("auto_commands")
            # The first profile may need the head to travel to the start angle.
            self._deadline = now + self.config.request_timeout_s + self._travel_s(start)

    def _request_transducer(self, now: float) -> None:
        scan = self.config.scan
        s = self._settings
        angle = self._pending_angle
        req = Transducer(
            mode=1,
            gain_setting=scan.gain_setting,
            angle=angle,
            transmit_duration=s.transmit_duration_us,
            sample_period=s.sample_period_ticks,
            transmit_frequency=scan.transmit_frequency_khz,
            number_of_samples=s.number_of_samples,
            transmit=1,
        )
        self._state = "transducer"
        if self._send(req):
            self._count("requests")
            self._deadline = now + self.config.request_timeout_s + self._travel_s(angle)

    def _handle(self, packet: Packet) -> None:
        try:
            msg = decode(packet)
        except ProtocolError as exc:
            self._count("decode_errors")
            log.debug("sonar link %s: undecodable frame: %s", self.config.device, exc)
            return
        self._count("frames")
        self._connected = True
        if self._failing:
            self._failing = False
            log.info("sonar link %s: device answering again", self.config.device)
        now = time.monotonic()
        state = self._state
        if isinstance(msg, DeviceData | AutoDeviceData):
            self._count("pings" if msg.data else "empty_replies")
            if isinstance(msg, AutoDeviceData):
                self._head_angle = msg.angle
                if state == "auto":
                    self._consecutive = 0
                    self._auto_seen = True
                    self._deadline = now + self.config.request_timeout_s
            elif state == "transducer":
                if msg.angle == self._pending_angle:
                    self._consecutive = 0
                    self._head_angle = msg.angle
                    self._pending_angle = next(self._angles)
                    self._request_transducer(now)
                else:
                    self._count("stale_replies")
        elif isinstance(msg, DeviceInformation):
            self._on_device_information(msg, now)
        elif isinstance(msg, ProtocolVersion):
            if state == "proto":
                log.info("sonar link %s: protocol %d.%d.%d", self.config.device, msg.version_major,
                         msg.version_minor, msg.version_patch)
                self._start_scan(now)
        elif isinstance(msg, Nack):
            self._on_nack(msg, now)
        elif isinstance(msg, Ack):
            if msg.acked_id == MotorOff.MESSAGE_ID:
                self._motor_off_acked = True
        else:
            self._count("other_messages")

    def _on_device_information(self, msg: DeviceInformation, now: float) -> None:
        fw = (msg.firmware_version_major, msg.firmware_version_minor, msg.firmware_version_patch)
        if fw != self._firmware:
            log.info("sonar link %s: device type %d revision %d firmware %d.%d.%d", self.config.device,
                     msg.device_type, msg.device_revision, *fw)
        if msg.device_type != PING360_DEVICE_TYPE:
            log.warning("sonar link %s: device_type %d is not a Ping360 (2); trying anyway",
                        self.config.device, msg.device_type)
        self._firmware = fw
        if self._state == "info":
            self._consecutive = 0
            self._state = "proto"
            if self._send(GeneralRequest(ProtocolVersion.MESSAGE_ID)):
                self._deadline = now + self.config.request_timeout_s

    def _on_nack(self, msg: Nack, now: float) -> None:
        self._count("nacks")
        log.log(logging.DEBUG if self._consecutive else logging.WARNING,
                "sonar link %s: device refused message %d: %r", self.config.device, msg.nacked_id,
                msg.nack_message)
        if msg.nacked_id == AutoTransmit.MESSAGE_ID and self._state == "auto":
            self._fall_back(now, "auto_transmit refused")
        elif msg.nacked_id == Transducer.MESSAGE_ID and self._state == "transducer":
            self._consecutive += 1
            if self._consecutive >= self.config.max_timeouts:
                self._fail(f"{self._consecutive} transducer requests refused in a row")
                return
            self._state = "backoff"
            self._deadline = now + NACK_BACKOFF_S

    def _fall_back(self, now: float, reason: str) -> None:
        self._count("auto_fallbacks")
        log.warning("sonar link %s: %s; scanning with transducer requests", self.config.device, reason)
        self._auto_refused = True
        if self._transport is not None and self._transport.kind == "serial" and not self._line_break():
            return
        self._strategy = "transducer"
        self._request_transducer(now)

    def _on_deadline(self, now: float) -> None:
        if self._parser.buffered:
            # A false start in garbage ('BR' and a plausible length) holds back the frames behind
            # it until its claimed length has arrived, and nothing more comes while we wait for a
            # reply: resolve it now (flush skips it and finds the frames it held back).
            self._count("parser_flushes")
            deadline = self._deadline
            self._dispatch(self._parser.flush())
            if self._transport is None or self._deadline != deadline:
                return  # a held-back reply moved the scan on: no timeout after all
        state = self._state
        if state == "backoff":
            self._request_transducer(now)
            return
        if state not in ("info", "proto", "transducer", "auto"):
            self._deadline = math.inf
            return
        self._count("timeouts")
        if state == "proto":
            # protocol_version is informative only: scan without it.
            self._start_scan(now)
            return
        self._connected = False
        self._consecutive += 1
        if state == "info" and self._consecutive >= self.config.max_timeouts:
            # Every Ping360 answers device_information, but a device (or a bridge, or another
            # emulator) that does not may still serve profiles: try, with transducer requests.
            log.log(logging.DEBUG if self._failing else logging.WARNING,
                    "sonar link %s: no device_information after %d requests; scanning anyway",
                    self.config.device, self._consecutive)
            self._consecutive = 0
            self._start_scan(now)
            return
        if state == "auto" and not self._auto_seen and self._consecutive >= 2:
            self._fall_back(now, f"no auto_device_data after {self._consecutive} auto_transmit commands")
            return
        if self._consecutive >= self.config.max_timeouts:
            self._fail(f"{self._consecutive} requests without a reply ({state})")
            return
        log.debug("sonar link %s: timeout %d in state %s; asking again", self.config.device,
                  self._consecutive, state)
        if self._transport is not None and self._transport.kind == "serial" and not self._line_break():
            return
        if state == "info":
            if self._send(GeneralRequest(DeviceInformation.MESSAGE_ID)):
                self._deadline = now + self.config.request_timeout_s
        elif state == "transducer":
            self._request_transducer(now)
        else:
            self._send_auto(now)

    def _shutdown(self) -> None:
        """End of the thread: stop the head and close the port (best effort, bounded)."""
        transport = self._transport
        streaming = self._state == "auto"
        self._state = "stopping"
        if transport is not None:
            try:
                if streaming:
                    transport.line_break()
                self._motor_off_acked = False
                for _ in range(2):
                    transport.write(MotorOff().encode())
                    end = time.monotonic() + MOTOR_OFF_WAIT_S
                    while not self._motor_off_acked and self._transport is not None:
                        left = end - time.monotonic()
                        if left <= 0:
                            break
                        if self._wait(left, transport.fileno()):
                            self._read(transport)
                    if self._motor_off_acked:
                        break
            except (OSError, serial.SerialException) as exc:
                log.debug("sonar link %s: motor_off at stop failed: %s", self.config.device, _one_line(exc))
            transport = self._transport
            if transport is not None:
                try:
                    transport.close()
                except (OSError, serial.SerialException):
                    pass
        self._transport = None
        self._connected = False
        self._strategy = None
        self._state = "closed"


__all__ = [
    "COUNTER_NAMES",
    "DeviceConfig",
    "Ping360Link",
    "ScanMode",
    "ScanSettings",
    "parse_device",
    "scan_angles",
]
