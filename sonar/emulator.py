"""A Ping360 emulator on a pseudo-terminal and on UDP, driven by the sonar simulator (I/O).

For tests and ``navfilter sim``: it speaks the real ping protocol (``sonar.protocol``,
``sonar.messages``) so that :class:`sonar.device.Ping360Link`, brping's ``Ping360`` or Ping Viewer
can talk to it as to a device, and it renders every profile with
:class:`sonar.sim.SonarSimulator` at the pose ``pose_at(clock())`` of the moment it replies.

Ports
-----
- :meth:`Ping360Emulator.serve_pty`: ``os.openpty()``; the slave is put in raw mode and a symlink at
  ``link_path`` points to it (the stable name a real adapter has under ``/dev/serial/by-id``). The
  emulator keeps its own slave descriptor open, so the master stays usable while a client re-opens.
- :meth:`Ping360Emulator.serve_udp`: a datagram socket; it answers whoever sent the last datagram,
  one message per datagram.

Each port is an independent device (its own head angle, settings and stream); both can be served
at once. Serial speed is not emulated (a pty moves bytes as fast as they are read).

Behaviour
---------
- ``general_request``: ``device_information`` (device_type 2, revision 67 as the unit in
  ``shared/data``, the ``firmware`` given), ``protocol_version`` 1.0.0, ``device_data`` (the last
  profile, or an empty one with the current settings: brping's ``initialize()`` asks for it),
  ``auto_device_data`` (the last one); any other id is NACKed.
- ``transducer``: validated (mode 0 or 1, as brping sends 0; gain 0..2; angle 0..399; transmit
  duration 1..1000 µs; sample period 80..40000 ticks; 500..1000 kHz; 1..1200 samples), else NACKed
  with the reason. The reply is a ``device_data`` with exactly the requested settings, sent
  ``interval`` after the request (after the previous reply if one is still pending), where
  ``interval`` is :attr:`sonar.sim.SonarSimConfig.interval_s` for the requested range and the head's
  move in grad (so ``ping_interval_s`` overrides it). With ``transmit=0`` the data is empty.
- ``auto_transmit`` (only if ``firmware > 3.3.0``, else NACKed): ``auto_device_data`` from
  ``start_angle`` by ``num_steps`` every ``interval + delay``; a full circle
  (``(stop − start) mod 400 + num_steps ≥ 400``, e.g. 0..399) keeps turning, a sector is swept
  back and forth (each end once per reversal). Stopped by ``motor_off`` (ACKed), a ``transducer``
  request, a ``reset``, or a line break.
- Line break: over UDP an empty datagram (the bridge convention); over the pty, where a break cannot
  be seen by the master, the autobaud ``'U'`` that follows it, i.e. a chunk that starts with ``'U'``
  while no frame is being received.
- ``motor_off`` → ``ack``; ``reset`` → silence and firmware defaults (gain 0, angle 0, 32 µs,
  80 ticks, 740 kHz, 1024 samples, as Ping Viewer lists them). Garbage is skipped by the parser and
  counted; a valid frame with an unknown id or a message that is not a command is NACKed, as the
  device does.
- The simulator is rebuilt (and cached) whenever the requested sample period, sample count,
  transmit duration or gain change.
- :meth:`~Ping360Emulator.unplug` makes the port vanish (pty: both ends closed and the link removed;
  UDP: datagrams ignored); :meth:`~Ping360Emulator.replug` brings a fresh device back (a new pty
  behind the same link path, firmware defaults). :meth:`~Ping360Emulator.inject_garbage` bytes go
  out just before the next reply (in the same datagram over UDP).

One daemon thread serves every port with ``select`` (deadlines as timeouts, a wake-up pipe for the
public methods); rendering a 1200-sample profile takes about 1 ms.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import math
import os
import select
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sonar.errors import ProtocolError
from sonar.geometry import (
    GRAD_PER_TURN,
    RangeSettings,
    SonarMount,
    max_range_m,
    range_resolution_m,
    sample_ranges_m,
)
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
    Reset,
    Transducer,
    decode,
)
from sonar.poolmap import PoolMap
from sonar.protocol import Packet, PacketParser
from sonar.sim import FINE, SonarSimConfig, SonarSimulator, VehiclePose

log = logging.getLogger(__name__)

DEVICE_TYPE = 2
DEVICE_REVISION = 67
PROTOCOL_VERSION = (1, 0, 0)
AUTO_TRANSMIT_AFTER_FIRMWARE = (3, 3, 0)
MAX_OUTPUT_BYTES = 256 * 1024
"""Pty output held for a client that does not read; beyond it the oldest bytes are dropped."""
MAX_QUEUED_REQUESTS = 8
SIM_CACHE_SIZE = 4
IDLE_WAKE_S = 0.5


@dataclass
class _Settings:
    """The device's current acquisition settings (device units)."""

    gain_setting: int = 0
    transmit_duration: int = 32
    sample_period: int = 80
    transmit_frequency: int = 740
    number_of_samples: int = 1024


@dataclass
class _AutoScan:
    """An ``auto_transmit`` stream: the command, where the head is in it and the next due time."""

    cmd: AutoTransmit
    due: float
    angle: int
    full_circle: bool
    m: int  # sector: last index j of start + j·num_steps
    j: int = 0
    d: int = 1

    def advance(self) -> None:
        c = self.cmd
        if self.full_circle:
            self.angle = (self.angle + c.num_steps) % GRAD_PER_TURN
            return
        if self.m == 0:
            return
        if not 0 <= self.j + self.d <= self.m:
            self.d = -self.d
        self.j += self.d
        self.angle = (c.start_angle + self.j * c.num_steps) % GRAD_PER_TURN


@dataclass
class _Device:
    """One emulated device's mutable state (one per port)."""

    settings: _Settings = field(default_factory=_Settings)
    angle: int = 0
    queue: deque[Transducer] = field(default_factory=deque)
    pending: tuple[float, Transducer] | None = None
    busy_until: float = 0.0
    auto: _AutoScan | None = None
    last_data: DeviceData | None = None
    last_auto: AutoDeviceData | None = None


class _SettingsSimulator(SonarSimulator):
    """A :class:`SonarSimulator` for arbitrary device settings, not only ``range_settings(R)``.

    The base class derives the sample period, count and transmit duration from ``config.range_m``;
    a client may ask for any combination (brping keeps the firmware's 80 ticks × 1024 samples). The
    range-dependent attributes are re-derived here exactly as the base constructor does
    (``tests/test_sonar_emulator.py`` checks they agree when the settings are the base's own).
    """

    def __init__(
        self,
        pool: PoolMap,
        config: SonarSimConfig,
        mount: SonarMount,
        *,
        rng: np.random.Generator,
        settings: RangeSettings,
    ) -> None:
        super().__init__(pool, config, mount, rng=rng)
        if self.settings != settings:
            self.apply_settings(settings)

    def apply_settings(self, s: RangeSettings) -> None:
        """Re-derive every range-dependent attribute for the settings ``s``."""
        c = self.config
        self.settings = s
        self.n_samples = s.number_of_samples
        self.sample_m = range_resolution_m(s.sample_period_ticks, c.speed_of_sound_m_s)
        self.fine_m = self.sample_m / FINE
        pulse_m = c.speed_of_sound_m_s * s.transmit_duration_us * 1e-6 / 2.0
        self.pulse_cells = max(1, round(pulse_m / self.fine_m))
        self.ranges_m = sample_ranges_m(s.number_of_samples, s.sample_period_ticks, c.speed_of_sound_m_s)
        self.ring_u8 = 255.0 * np.exp(-(self.ranges_m - c.ring_saturated_m) / c.ring_decay_m)
        self.ring_n = int(np.count_nonzero(self.ring_u8 >= 0.5))


class _Port:
    """A served link: how bytes come in and go out. The protocol lives in the emulator."""

    kind = ""

    def __init__(self) -> None:
        self.parser = PacketParser()
        self.device = _Device()
        self.plugged = True

    def fileno(self) -> int | None:
        raise NotImplementedError

    def wants_write(self) -> bool:
        return False

    def flush(self) -> int:
        return 0

    def send(self, frame: bytes) -> int:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _PtyPort(_Port):
    kind = "pty"

    def __init__(self, link_path: str) -> None:
        super().__init__()
        self.link_path = link_path
        self.master = -1
        self.slave = -1
        self.slave_name = ""
        self.out = bytearray()
        self.dropped = 0
        self.open()

    def open(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no line discipline: bytes pass unchanged
            os.set_blocking(master, False)
            name = os.ttyname(slave)
            tmp = f"{self.link_path}.{os.getpid()}.tmp"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(name, tmp)
            os.replace(tmp, self.link_path)  # atomic: a client never sees a half-made link
        except OSError:
            os.close(master)
            os.close(slave)
            raise
        self.master, self.slave, self.slave_name = master, slave, name
        self.parser = PacketParser()
        self.device = _Device()
        self.out.clear()
        self.plugged = True

    def fileno(self) -> int | None:
        return self.master if self.plugged else None

    def read(self) -> bytes:
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""  # no slave open right now (cannot happen while we hold one)
            raise

    def wants_write(self) -> bool:
        return self.plugged and bool(self.out)

    def send(self, frame: bytes) -> int:
        if not self.plugged:
            return 0
        self.out += frame
        if len(self.out) > MAX_OUTPUT_BYTES:
            cut = len(self.out) - MAX_OUTPUT_BYTES
            del self.out[:cut]
            self.dropped += cut
        return self.flush()

    def flush(self) -> int:
        sent = 0
        while self.out:
            try:
                n = os.write(self.master, self.out)
            except BlockingIOError:
                break
            del self.out[:n]
            sent += n
        return sent

    def close(self) -> None:
        if self.master >= 0:
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self.master = self.slave = -1
        try:
            if os.path.islink(self.link_path) and os.readlink(self.link_path) == self.slave_name:
                os.unlink(self.link_path)
        except OSError:
            pass
        self.out.clear()
        self.plugged = False


class _UdpPort(_Port):
    kind = "udp"

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
            self.sock.setblocking(False)
        except OSError:
            self.sock.close()
            raise
        self.port = int(self.sock.getsockname()[1])
        self.peer: tuple[object, ...] | None = None
        self.prefix = b""

    def fileno(self) -> int | None:
        return self.sock.fileno() if self.sock.fileno() >= 0 else None

    def read(self) -> tuple[bytes, tuple[object, ...]] | None:
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError):
            return None
        return data, addr

    def send(self, frame: bytes) -> int:
        if not self.plugged or self.peer is None:
            return 0
        try:
            return self.sock.sendto(frame, self.peer)
        except OSError:
            return 0

    def close(self) -> None:
        self.sock.close()


class Ping360Emulator:
    """An emulated Ping360 over a pty and/or UDP (module docstring).

    Parameters
    ----------
    pool
        The pool the simulator renders.
    pose_at
        Vehicle pose at a time of ``clock`` (ns); called at every reply.
    sim
        Simulator constants and pacing (``interval_s``); the range, step and gain in it are
        replaced by what the client requests. Default ``SonarSimConfig()``.
    mount
        Where the head sits on the vehicle.
    rng
        The only randomness (speckle, clutter).
    clock
        Time base of ``pose_at`` (ns).
    firmware
        Reported firmware version; ``auto_transmit`` is served only if it is newer than 3.3.0.
    src_device_id
        Header ``src_device_id`` of every frame (2, as the real Ping360 sends).
    """

    def __init__(
        self,
        pool: PoolMap,
        pose_at: Callable[[int], VehiclePose],
        *,
        sim: SonarSimConfig | None = None,
        mount: SonarMount = SonarMount(),  # noqa: B008 (frozen, so sharing is safe)
        rng: np.random.Generator,
        clock: Callable[[], int] = time.monotonic_ns,
        firmware: tuple[int, int, int] = (3, 3, 8),
        src_device_id: int = 2,
    ) -> None:
        if len(firmware) != 3 or not all(isinstance(v, int) and 0 <= v <= 255 for v in firmware):
            raise ValueError(f"firmware must be three integers in 0..255, got {firmware!r}")
        if not 0 <= src_device_id <= 255:
            raise ValueError(f"src_device_id must be in 0..255, got {src_device_id!r}")
        self.pool = pool
        self.pose_at = pose_at
        self.sim_config = sim if sim is not None else SonarSimConfig()
        self.mount = mount
        self.rng = rng
        self.clock = clock
        self.firmware = (int(firmware[0]), int(firmware[1]), int(firmware[2]))
        self.src_device_id = int(src_device_id)
        self._sims: dict[tuple[int, int, int, int], SonarSimulator] = {}
        self._ports: list[_Port] = []
        self._lock = threading.RLock()
        self._counters: dict[str, int] = dict.fromkeys(
            (
                "rx_bytes", "tx_bytes", "requests", "general_requests", "transducer_requests",
                "auto_transmits", "pings_sent", "empty_replies", "acks_sent", "nacks_sent",
                "motor_offs", "resets", "breaks", "rx_garbage_bytes", "rx_checksum_errors",
                "garbage_injected_bytes", "render_errors", "unplugs", "replugs", "udp_ignored",
                "tx_dropped_bytes", "queue_overflows", "internal_errors",
            ),
            0,
        )
        self._retired_garbage = 0
        self._retired_checksum = 0
        self._garbage = b""
        self._render_error_logged = False
        self._closed = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ public API

    def serve_pty(self, link_path: str) -> str:
        """Create a pty, point the symlink ``link_path`` at its slave; returns the slave's path."""
        with self._lock:
            self._check_open()
            port = _PtyPort(str(link_path))
            self._ports.append(port)
            self._ensure_thread()
        self._wake()
        return port.slave_name

    def serve_udp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Answer ping-protocol datagrams on ``host:port`` (0: any free port); returns the port."""
        with self._lock:
            self._check_open()
            p = _UdpPort(host, port)
            self._ports.append(p)
            self._ensure_thread()
        self._wake()
        return p.port

    def unplug(self) -> None:
        """The port vanishes: pty closed and its link removed; UDP datagrams ignored."""
        with self._lock:
            for p in self._ports:
                if not p.plugged:
                    continue
                self._retire_parser(p)
                if isinstance(p, _PtyPort):
                    self._counters["tx_dropped_bytes"] += len(p.out)
                    p.close()
                else:
                    p.plugged = False
                    p.device = _Device()
            self._counters["unplugs"] += 1
        self._wake()

    def replug(self) -> None:
        """A fresh device comes back: a new pty behind the same link path / UDP answered again."""
        with self._lock:
            self._check_open()
            for p in self._ports:
                if p.plugged:
                    continue
                if isinstance(p, _PtyPort):
                    p.open()
                else:
                    p.device = _Device()
                    p.plugged = True
            self._counters["replugs"] += 1
        self._wake()

    def inject_garbage(self, data: bytes) -> None:
        """Write ``data`` to the link just before the next reply (any port)."""
        with self._lock:
            self._garbage += bytes(data)

    def close(self) -> None:
        """Stop the thread, close every port, remove the pty links; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._wake()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            for p in self._ports:
                p.close()
            self._ports.clear()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot: bytes and messages in and out, pings rendered, NACKs, breaks, garbage."""
        with self._lock:
            out = dict(self._counters)
            out["rx_garbage_bytes"] = self._retired_garbage + sum(p.parser.garbage_bytes for p in self._ports)
            out["rx_checksum_errors"] = self._retired_checksum + sum(
                p.parser.checksum_errors for p in self._ports
            )
            out["tx_dropped_bytes"] += sum(p.dropped for p in self._ports if isinstance(p, _PtyPort))
            return out

    @property
    def pty_slaves(self) -> tuple[str, ...]:
        """Current slave paths of the served ptys (they change on :meth:`replug`)."""
        with self._lock:
            return tuple(p.slave_name for p in self._ports if isinstance(p, _PtyPort) and p.plugged)

    def __enter__(self) -> Ping360Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ thread

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the Ping360 emulator is closed")

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="ping360-emulator", daemon=True)
            self._thread.start()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except OSError:
            pass

    def _retire_parser(self, p: _Port) -> None:
        """Keep a parser's counts when the port's byte stream ends (unplug)."""
        self._retired_garbage += p.parser.garbage_bytes
        self._retired_checksum += p.parser.checksum_errors
        p.parser = PacketParser()

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                now = time.monotonic()
                due = min((self._next_due(p) for p in self._ports), default=math.inf)
                rfds = [self._wake_r] + [fd for p in self._ports if (fd := p.fileno()) is not None]
                wfds = [fd for p in self._ports if p.wants_write() and (fd := p.fileno()) is not None]
            timeout = min(max(due - now, 0.0), IDLE_WAKE_S)
            try:
                readable, writable, _ = select.select(rfds, wfds, [], timeout)
            except (OSError, ValueError):
                continue  # a port was closed between building the lists and the wait
            if self._wake_r in readable:
                try:
                    os.read(self._wake_r, 512)
                except OSError:
                    pass
            with self._lock:
                if self._closed:
                    return
                try:
                    for p in list(self._ports):
                        fd = p.fileno()
                        if fd is None:
                            continue
                        if fd in readable:
                            self._on_readable(p)
                        if fd in writable and p.plugged:
                            self._counters["tx_bytes"] += p.flush()
                    now = time.monotonic()
                    for p in self._ports:
                        if p.plugged:
                            self._run_due(p, now)
                except Exception:
                    self._counters["internal_errors"] += 1
                    if self._counters["internal_errors"] <= 3:
                        log.exception("Ping360 emulator: internal error (continuing)")

    def _next_due(self, p: _Port) -> float:
        if not p.plugged:
            return math.inf
        dev = p.device
        due = math.inf
        if dev.pending is not None:
            due = dev.pending[0]
        if dev.auto is not None:
            due = min(due, dev.auto.due)
        return due

    def _on_readable(self, p: _Port) -> None:
        if isinstance(p, _UdpPort):
            got = p.read()
            if got is None:
                return
            data, addr = got
            if not p.plugged:
                self._counters["udp_ignored"] += 1
                return
            p.peer = addr
            self._counters["rx_bytes"] += len(data)
            if not data:
                self._on_break(p)
                return
            self._on_bytes(p, data)
        elif isinstance(p, _PtyPort):
            data = p.read()
            if not data:
                return
            self._counters["rx_bytes"] += len(data)
            if data[:1] == b"U" and p.parser.buffered == 0:
                # The autobaud 'U' after a break (the break itself is invisible on a pty master).
                self._on_break(p)
                data = data[1:]
            if data:
                self._on_bytes(p, data)

    def _on_break(self, p: _Port) -> None:
        self._counters["breaks"] += 1
        p.device.auto = None

    def _on_bytes(self, p: _Port, data: bytes) -> None:
        for packet in p.parser.feed(data):
            self._on_packet(p, packet)

    # ------------------------------------------------------------------ protocol

    def _send(self, p: _Port, msg: Message) -> None:
        frame = msg.encode(self.src_device_id, 0)
        if self._garbage:
            self._counters["garbage_injected_bytes"] += len(self._garbage)
            frame = self._garbage + frame
            self._garbage = b""
        self._counters["tx_bytes"] += p.send(frame)

    def _nack(self, p: _Port, message_id: int, text: str) -> None:
        self._counters["nacks_sent"] += 1
        self._send(p, Nack(message_id, text[:100]))

    def _on_packet(self, p: _Port, packet: Packet) -> None:
        self._counters["requests"] += 1
        try:
            msg = decode(packet)
        except ProtocolError as exc:
            self._nack(p, packet.message_id, f"unknown or malformed message: {exc}")
            return
        dev = p.device
        now = time.monotonic()
        if isinstance(msg, GeneralRequest):
            self._counters["general_requests"] += 1
            self._on_general_request(p, msg.requested_id)
        elif isinstance(msg, Transducer):
            self._counters["transducer_requests"] += 1
            problem = _check_transducer(msg)
            if problem:
                self._nack(p, msg.MESSAGE_ID, problem)
                return
            dev.auto = None
            if dev.pending is None:
                dev.pending = (self._reply_time(dev, msg, now), msg)
            elif len(dev.queue) < MAX_QUEUED_REQUESTS:
                dev.queue.append(msg)
            else:
                self._counters["queue_overflows"] += 1
                self._nack(p, msg.MESSAGE_ID, "busy: too many queued requests")
        elif isinstance(msg, AutoTransmit):
            self._counters["auto_transmits"] += 1
            self._on_auto_transmit(p, msg, now)
        elif isinstance(msg, MotorOff):
            self._counters["motor_offs"] += 1
            dev.auto = None
            dev.queue.clear()
            dev.pending = None
            self._counters["acks_sent"] += 1
            self._send(p, Ack(MotorOff.MESSAGE_ID))
        elif isinstance(msg, Reset):
            self._counters["resets"] += 1
            p.device = _Device()
        else:
            self._nack(p, msg.MESSAGE_ID, f"{type(msg).__name__} is not a command")

    def _on_general_request(self, p: _Port, requested_id: int) -> None:
        dev = p.device
        s = dev.settings
        reply: Message | None = None
        if requested_id == DeviceInformation.MESSAGE_ID:
            reply = DeviceInformation(DEVICE_TYPE, DEVICE_REVISION, *self.firmware)
        elif requested_id == ProtocolVersion.MESSAGE_ID:
            reply = ProtocolVersion(*PROTOCOL_VERSION)
        elif requested_id == DeviceData.MESSAGE_ID:
            reply = dev.last_data or DeviceData(
                1, s.gain_setting, dev.angle, s.transmit_duration, s.sample_period,
                s.transmit_frequency, s.number_of_samples, b"",
            )
        elif requested_id == AutoDeviceData.MESSAGE_ID and dev.last_auto is not None:
            reply = dev.last_auto
        if reply is None:
            self._nack(p, requested_id, f"general_request for {requested_id} is not supported")
        else:
            self._send(p, reply)

    def _interval_s(self, settings: _Settings, steps_grad: int, delay_ms: int = 0) -> float:
        """Time per ping as the simulator's pacing gives it for these settings and this move."""
        c = self.sim_config.speed_of_sound_m_s
        r = max_range_m(settings.number_of_samples, settings.sample_period, c)
        cfg = dataclasses.replace(self.sim_config, range_m=r, step_grad=max(1, min(steps_grad, 200)))
        return cfg.interval_s + delay_ms * 1e-3

    def _reply_time(self, dev: _Device, req: Transducer, now: float) -> float:
        s = _Settings(req.gain_setting, req.transmit_duration, req.sample_period,
                      req.transmit_frequency, req.number_of_samples)
        return max(now, dev.busy_until) + self._interval_s(s, _circular_grad(dev.angle, req.angle))

    def _on_auto_transmit(self, p: _Port, cmd: AutoTransmit, now: float) -> None:
        if self.firmware <= AUTO_TRANSMIT_AFTER_FIRMWARE:
            self._nack(p, cmd.MESSAGE_ID, "auto_transmit needs firmware newer than 3.3.0")
            return
        problem = _check_auto_transmit(cmd)
        if problem:
            self._nack(p, cmd.MESSAGE_ID, problem)
            return
        dev = p.device
        dev.queue.clear()
        dev.pending = None
        dev.settings = _Settings(cmd.gain_setting, cmd.transmit_duration, cmd.sample_period,
                                 cmd.transmit_frequency, cmd.number_of_samples)
        span = (cmd.stop_angle - cmd.start_angle) % GRAD_PER_TURN
        travel = _circular_grad(dev.angle, cmd.start_angle)
        dev.auto = _AutoScan(
            cmd=cmd,
            due=now + self._interval_s(dev.settings, travel, cmd.delay),
            angle=cmd.start_angle,
            full_circle=span + cmd.num_steps >= GRAD_PER_TURN,
            m=span // cmd.num_steps,
        )

    def _run_due(self, p: _Port, now: float) -> None:
        dev = p.device
        if dev.pending is not None and dev.pending[0] <= now:
            due, req = dev.pending
            dev.pending = None
            dev.busy_until = due
            self._reply_transducer(p, req)
            if dev.queue:
                nxt = dev.queue.popleft()
                dev.pending = (self._reply_time(dev, nxt, now), nxt)
        auto = dev.auto
        if auto is not None and auto.due <= now:
            self._reply_auto(p, auto)
            auto.advance()
            interval = self._interval_s(dev.settings, auto.cmd.num_steps, auto.cmd.delay)
            # Keep the device's cadence, but do not burst to catch up after a stall.
            auto.due = max(auto.due + interval, now + 0.5 * interval)

    def _reply_transducer(self, p: _Port, req: Transducer) -> None:
        dev = p.device
        dev.settings = _Settings(req.gain_setting, req.transmit_duration, req.sample_period,
                                 req.transmit_frequency, req.number_of_samples)
        dev.angle = req.angle
        data = self._render(dev.settings, req.angle) if req.transmit else b""
        s = dev.settings
        msg = DeviceData(1, s.gain_setting, req.angle, s.transmit_duration, s.sample_period,
                         s.transmit_frequency, s.number_of_samples, data)
        dev.last_data = msg
        self._counters["pings_sent" if data else "empty_replies"] += 1
        self._send(p, msg)

    def _reply_auto(self, p: _Port, auto: _AutoScan) -> None:
        dev = p.device
        dev.angle = auto.angle
        s = dev.settings
        c = auto.cmd
        msg = AutoDeviceData(1, s.gain_setting, auto.angle, s.transmit_duration, s.sample_period,
                             s.transmit_frequency, c.start_angle, c.stop_angle, c.num_steps, c.delay,
                             s.number_of_samples, self._render(s, auto.angle))
        dev.last_auto = msg
        self._counters["pings_sent"] += 1
        self._send(p, msg)

    def _simulator(self, s: _Settings) -> SonarSimulator:
        key = (s.sample_period, s.number_of_samples, s.transmit_duration, s.gain_setting)
        sim = self._sims.get(key)
        if sim is None:
            c = self.sim_config.speed_of_sound_m_s
            cfg = dataclasses.replace(
                self.sim_config,
                range_m=max_range_m(s.number_of_samples, s.sample_period, c),
                gain_setting=s.gain_setting,
            )
            settings = RangeSettings(s.sample_period, s.number_of_samples, s.transmit_duration)
            sim = _SettingsSimulator(self.pool, cfg, self.mount, rng=self.rng, settings=settings)
            if len(self._sims) >= SIM_CACHE_SIZE:
                self._sims.pop(next(iter(self._sims)))
            self._sims[key] = sim
        return sim

    def _render(self, s: _Settings, angle: int) -> bytes:
        t_ns = int(self.clock())
        try:
            ping = self._simulator(s).ping(self.pose_at(t_ns), angle, t_ns)
            return ping.intensities.tobytes()
        except Exception as exc:
            # A pose outside the pool or a trajectory that raises (a scenario bug) must not
            # silence the device: zeros, counted, logged once.
            self._counters["render_errors"] += 1
            if not self._render_error_logged:
                self._render_error_logged = True
                log.warning("Ping360 emulator: cannot render angle %d: %s (sending zeros)", angle, exc)
            return bytes(s.number_of_samples)


def _circular_grad(a: int, b: int) -> int:
    d = abs(a - b) % GRAD_PER_TURN
    return min(d, GRAD_PER_TURN - d)


def _check_settings(gain: int, td: int, sp: int, freq: int, n: int) -> str:
    if gain > 2:
        return f"gain_setting {gain} is not 0, 1 or 2"
    if not 1 <= td <= 1000:
        return f"transmit_duration {td} us is outside 1..1000"
    if not 80 <= sp <= 40000:
        return f"sample_period {sp} ticks is outside 80..40000"
    if not 500 <= freq <= 1000:
        return f"transmit_frequency {freq} kHz is outside 500..1000"
    if not 1 <= n <= 1200:
        return f"number_of_samples {n} is outside 1..1200"
    return ""


def _check_transducer(m: Transducer) -> str:
    if m.mode not in (0, 1):
        return f"mode {m.mode} is not 1"
    if m.angle >= GRAD_PER_TURN:
        return f"angle {m.angle} grad is outside 0..399"
    if m.transmit > 1:
        return f"transmit {m.transmit} is not 0 or 1"
    return _check_settings(m.gain_setting, m.transmit_duration, m.sample_period, m.transmit_frequency,
                           m.number_of_samples)


def _check_auto_transmit(m: AutoTransmit) -> str:
    if m.mode not in (0, 1):
        return f"mode {m.mode} is not 1"
    if m.start_angle >= GRAD_PER_TURN or m.stop_angle >= GRAD_PER_TURN:
        return f"start/stop angles {m.start_angle}/{m.stop_angle} grad are outside 0..399"
    if not 1 <= m.num_steps <= 10:
        return f"num_steps {m.num_steps} is outside 1..10"
    if m.delay > 100:
        return f"delay {m.delay} ms is above 100"
    return _check_settings(m.gain_setting, m.transmit_duration, m.sample_period, m.transmit_frequency,
                           m.number_of_samples)


__all__ = ["Ping360Emulator"]
