"""An ArduSub-like autopilot over pymavlink, driven by a kinematic truth (an I/O module, for tests and
``navfilter sim``).

It speaks to a companion the way ArduSub (behind BlueOS's router) does, as far as the companion can
tell (PROTOCOLS.md §2.2–2.3):

* HEARTBEAT at 1 Hz from system 1, component 1 (MAV_TYPE_SUBMARINE 12, MAV_AUTOPILOT_ARDUPILOTMEGA 3,
  disarmed in MANUAL).
* Streams ATTITUDE, SCALED_IMU2, SCALED_PRESSURE2, AHRS2 and VFR_HUD, each at its own interval,
  sampled from ``kinematics(clock())`` with the sensor models of :mod:`imu.sim` (noise, biases,
  compass offset and map heading of ``imu``; one draw per sample from ``rng``); ``time_boot_ms``
  counts from the emulator's creation on its clock. Stream times keep to a fixed schedule
  (``next += period``), so the mean rate is the requested one even when single sends are late.
* MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval µs (−1 stops the stream,
  0 restores the default) → COMMAND_ACK ACCEPTED, or UNSUPPORTED for an id it cannot stream.
  MAV_CMD_REQUEST_MESSAGE (512) sends one instance (GPS_GLOBAL_ORIGIN once an origin is set, else
  FAILED). Other commands: UNSUPPORTED.
* SET_GPS_GLOBAL_ORIGIN: the first ``origin_rejections`` are ignored (EKF3 not ready), then the
  origin is kept and GPS_GLOBAL_ORIGIN sent back; later ones are ignored (EKF3 keeps its origin).
* Records every VISION_POSITION_ESTIMATE, ODOMETRY and HEARTBEAT it receives with the arrival time
  on its clock (``received_vpe``, ``received_odometry``, ``received_heartbeats``; each dict is
  ``msg.to_dict()`` plus ``_srcSystem``, ``_srcComponent``, ``_mavlink_version``).

Faults for tests: :meth:`silence` (nothing sent, not even heartbeats; commands are still read but
not answered), :meth:`inject_garbage` (bytes written just before the next frame, in the same
write), and ``mavlink1=True`` (every frame as MAVLink 1, 0xFE).

Connections are pymavlink's own (``mavutil.mavlink_connection``): ``udpout:``, ``udpin:``,
``tcpin:`` (one client at a time; a new one replaces the old) and ``tcp:`` (connected from the
thread, retried every 0.2 s). Received bytes are parsed with pymavlink's parser (not
:class:`imu.link.MavlinkBytes`), so what the link sends is checked by an independent decoder.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from imu.errors import LinkError
from imu.sim import (
    ImuSimConfig,
    Kinematics,
    attitude_sample_at,
    depth_sample_at,
    imu_sample_at,
    to_mavlink_dict,
)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)
mavlink: Any = mavutil.mavlink

__all__ = ["STREAMABLE", "AutopilotEmulator"]

log = logging.getLogger(__name__)

STREAMABLE: Mapping[str, int] = {
    "ATTITUDE": 30, "SCALED_IMU2": 116, "SCALED_PRESSURE2": 137, "AHRS2": 178, "VFR_HUD": 74,
}
"""Messages the emulator can stream (name → id)."""
_EXTRA_DEFAULTS = {"AHRS2": 1.0, "VFR_HUD": 1.0}
_MAX_RATE_HZ = 200.0
_MAX_WAIT_S = 0.1


class AutopilotEmulator:
    """ArduSub-like MAVLink peer (module doc).

    Parameters
    ----------
    kinematics
        Truth ``t_ns → Kinematics`` evaluated at ``clock()`` for every sample.
    imu
        Sensor models (:class:`imu.sim.ImuSimConfig`); its rates are not used (streams are).
    rng
        Source of every noise draw.
    connection
        pymavlink connection string (``udpout:``, ``udpin:``, ``tcpin:``, ``tcp:``).
    clock
        Integer-ns clock for samples, ``time_boot_ms`` and arrival times.
    default_rates_hz
        Stream rates before any SET_MESSAGE_INTERVAL (and after interval 0). AHRS2 and VFR_HUD
        stream at 1 Hz unless named here.
    origin_rejections
        How many SET_GPS_GLOBAL_ORIGIN to ignore before accepting one.
    mavlink1
        Send every frame as MAVLink 1.
    max_records
        How many received messages of each kind to keep (oldest dropped).
    """

    def __init__(
        self,
        kinematics: Callable[[int], Kinematics],
        *,
        imu: ImuSimConfig,
        rng: np.random.Generator,
        connection: str,
        clock: Callable[[], int] = time.monotonic_ns,
        default_rates_hz: Mapping[str, float] | None = None,
        origin_rejections: int = 1,
        mavlink1: bool = False,
        max_records: int = 100_000,
    ) -> None:
        rates = dict(_EXTRA_DEFAULTS)
        rates.update(default_rates_hz if default_rates_hz is not None
                     else {"ATTITUDE": 4.0, "SCALED_IMU2": 4.0, "SCALED_PRESSURE2": 2.0})
        for name, hz in rates.items():
            if name not in STREAMABLE:
                raise LinkError(f"default_rates_hz names {name!r}; the emulator streams {sorted(STREAMABLE)}")
            if not (math.isfinite(hz) and 0 <= hz <= _MAX_RATE_HZ):
                raise LinkError(f"default_rates_hz[{name!r}] must be in [0, {_MAX_RATE_HZ}] Hz, got {hz!r}")
        if not connection.startswith(("udpout:", "udpin:", "tcpin:", "tcp:")):
            raise LinkError(f"emulator connection {connection!r}: use udpout:, udpin:, tcpin: or tcp:")
        self._kin = kinematics
        self._imu = imu
        self._rng = rng
        self._connection = connection
        self._clock = clock
        self._defaults = rates
        self._period_s: dict[str, float | None] = {
            n: (1.0 / hz if hz > 0 else None) for n, hz in rates.items()
        }
        self._due: dict[str, float] = {}
        self._origin_rejections = int(origin_rejections)
        self.mavlink1 = bool(mavlink1)
        self._t_boot_ns = clock()
        self._conn: Any = None
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parse = mavlink.MAVLink(None)
        self._parse.robust_parsing = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._silent_until = 0.0
        self._garbage = bytearray()
        self._origin: tuple[int, int, int] | None = None
        self._vpe: deque[tuple[int, dict[str, Any]]] = deque(maxlen=max_records)
        self._odo: deque[tuple[int, dict[str, Any]]] = deque(maxlen=max_records)
        self._hb: deque[tuple[int, dict[str, Any]]] = deque(maxlen=max_records)
        self._next_connect = 0.0
        self._c: dict[str, int] = dict.fromkeys((
            "heartbeats_tx", "messages_tx", "bytes_tx", "garbage_bytes_tx", "suppressed", "unsent",
            "rx_bytes", "rx_messages", "rx_bad_data", "rx_unknown", "heartbeats_rx", "commands_rx",
            "intervals_set", "intervals_unsupported", "requests", "origin_rejected", "origin_accepted",
            "origin_ignored", "vpe_rx", "odometry_rx", "connections", "disconnects", "connect_failures",
        ), 0)
        self._by_type_tx: dict[str, int] = {}

    # ----------------------------------------------------------------- public API

    def start(self) -> None:
        """Open the connection (a listener binds now) and start streaming."""
        if self._thread is not None:
            return
        if not self._connection.startswith("tcp:"):
            try:
                self._conn = mavutil.mavlink_connection(self._connection, source_system=1, source_component=1)
            except (OSError, ValueError) as e:
                raise LinkError(f"emulator connection {self._connection!r}: {e}") from None
            self._conn.mav = self._mav
        now = time.monotonic()
        self._hb_due = now
        self._due = {n: now for n in self._period_s}
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="autopilot-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001
                pass
            self._conn = None

    close = stop

    def silence(self, seconds: float) -> None:
        """Send nothing at all (no heartbeats either) for ``seconds``."""
        with self._lock:
            self._silent_until = time.monotonic() + float(seconds)

    def inject_garbage(self, data: bytes) -> None:
        """Write ``data`` to the link just before the next frame."""
        with self._lock:
            self._garbage += data

    @property
    def received_vpe(self) -> list[tuple[int, dict[str, Any]]]:
        with self._lock:
            return list(self._vpe)

    @property
    def received_odometry(self) -> list[tuple[int, dict[str, Any]]]:
        with self._lock:
            return list(self._odo)

    @property
    def received_heartbeats(self) -> list[tuple[int, dict[str, Any]]]:
        with self._lock:
            return list(self._hb)

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)

    @property
    def rates_hz(self) -> dict[str, float]:
        """Current stream rates (0 = stopped)."""
        with self._lock:
            return {n: (1.0 / p if p else 0.0) for n, p in self._period_s.items()}

    @property
    def origin(self) -> tuple[int, int, int] | None:
        """The accepted origin (lat degE7, lon degE7, alt mm) or ``None``."""
        return self._origin

    @property
    def local_port(self) -> int | None:
        """Bound port of a ``udpin:`` / ``tcpin:`` emulator (for port 0)."""
        c = self._conn
        if c is None:
            return None
        sock = getattr(c, "listen", None) or getattr(c, "port", None)
        return int(sock.getsockname()[1]) if isinstance(sock, socket.socket) else None

    # ----------------------------------------------------------------- I/O

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def _fds(self) -> list[int]:
        c = self._conn
        if c is None:
            return []
        if isinstance(c, mavutil.mavtcpin):
            return [c.listen.fileno()] + ([c.port.fileno()] if c.port is not None else [])
        port = getattr(c, "port", None)
        return [port.fileno()] if port is not None else []

    def _read(self, fd: int) -> bytes:
        c = self._conn
        if isinstance(c, mavutil.mavtcpin):
            if fd == c.listen.fileno():
                try:
                    sock, _ = c.listen.accept()
                except OSError:
                    return b""
                sock.setblocking(False)
                if c.port is not None:
                    c.port.close()
                c.port, c.fd = sock, sock.fileno()
                self._count("connections")
                return b""
            return self._read_stream(c)
        if isinstance(c, mavutil.mavtcp):
            return self._read_stream(c)
        data = c.recv()  # mavudp: records the peer for replies; "" when nothing is queued
        return bytes(data) if data else b""

    def _read_stream(self, c: Any) -> bytes:
        try:
            data = c.port.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:  # the peer left: forget the socket (tcpin listens on; tcp reconnects)
            self._count("disconnects")
            c.port.close()
            if isinstance(c, mavutil.mavtcpin):
                c.port, c.fd = None, c.listen.fileno()
            else:
                self._conn = None
                self._next_connect = time.monotonic() + 0.2
        return data

    def _write(self, buf: bytes) -> bool:
        """Write to the peer; False when there is none yet (no TCP client, no UDP peer heard)."""
        c = self._conn
        if c is None:
            return False
        if isinstance(c, mavutil.mavtcp | mavutil.mavtcpin):
            if c.port is None:
                return False
            try:
                c.port.sendall(buf)  # loopback test peer: tiny frames, never a full buffer
            except OSError:
                return False
            return True
        if c.udp_server and not c.clients:
            return False
        c.write(buf)
        return True

    def _emit(self, msg: Any) -> bool:
        with self._lock:
            if time.monotonic() < self._silent_until:
                self._c["suppressed"] += 1
                return False
            junk = bytes(self._garbage)
            self._garbage.clear()
        buf = msg.pack(self._mav, force_mavlink1=self.mavlink1)
        self._mav.seq = (self._mav.seq + 1) % 256
        if not self._write(junk + buf):
            with self._lock:
                self._c["unsent"] += 1
                self._garbage[:0] = junk  # keep it for the next frame that reaches a peer
            return False
        with self._lock:
            self._c["messages_tx"] += 1
            self._c["bytes_tx"] += len(buf)
            self._c["garbage_bytes_tx"] += len(junk)
            t = msg.get_type()
            self._by_type_tx[t] = self._by_type_tx.get(t, 0) + 1
        return True

    # ----------------------------------------------------------------- the thread

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:  # noqa: BLE001 - an emulator that dies would hide the link's behaviour
                log.exception("autopilot emulator step failed")
                self._stop.wait(0.1)

    def _step(self) -> None:
        now = time.monotonic()
        if self._conn is None:
            if now < self._next_connect:
                self._stop.wait(min(_MAX_WAIT_S, self._next_connect - now))
                return
            try:
                self._conn = mavutil.mavlink_connection(self._connection, source_system=1, source_component=1,
                                                        retries=0)
                self._conn.mav = self._mav
                self._count("connections")
            except OSError:
                self._count("connect_failures")
                self._next_connect = now + 0.2
                return
        due = [self._hb_due] + [self._due[n] for n, p in self._period_s.items() if p]
        timeout = min(_MAX_WAIT_S, max(0.0, min(due) - now))
        fds = self._fds()
        r = select.select(fds, [], [], timeout)[0] if fds else []
        if not fds:
            self._stop.wait(timeout)
        for fd in r:
            data = self._read(fd)
            if data:
                self._on_bytes(data)
            if self._conn is None:
                return
        self._emit_due(time.monotonic())

    def _emit_due(self, now: float) -> None:
        if now >= self._hb_due:
            if self._emit(self._mav.heartbeat_encode(12, 3, 81, 19, 3)):
                self._count("heartbeats_tx")
            self._hb_due = max(self._hb_due + 1.0, now + 0.5)
        for name, period in list(self._period_s.items()):
            if period is None or now < self._due[name]:
                continue
            self._emit(self._sample_message(name))
            nxt = self._due[name] + period
            # Keep the schedule (mean rate) but never burst more than two periods of backlog.
            self._due[name] = nxt if nxt > now - 2 * period else now + period

    def _sample_message(self, name: str) -> Any:
        t = self._clock()
        k = self._kin(t)
        boot_ms = max(0, (t - self._t_boot_ns) // 1_000_000) % 2**32
        cfg = self._imu
        mav = self._mav
        if name in ("ATTITUDE", "AHRS2"):
            a = attitude_sample_at(k, t, cfg, self._rng.normal(0.0, 1.0, 6))
            if name == "AHRS2":
                return mav.ahrs2_encode(a.roll_rad, a.pitch_rad, a.yaw_rad, -k.z_m, 0, 0)
            return mav.attitude_encode(boot_ms, a.roll_rad, a.pitch_rad, a.yaw_rad,
                                       a.rollspeed_rad_s, a.pitchspeed_rad_s, a.yawspeed_rad_s)
        if name == "SCALED_IMU2":
            d = to_mavlink_dict(imu_sample_at(k, t, cfg, self._rng.normal(0.0, 1.0, 6)))
            return mav.scaled_imu2_encode(boot_ms, d["xacc"], d["yacc"], d["zacc"], d["xgyro"], d["ygyro"],
                                          d["zgyro"], 0, 0, 0, d["temperature"])
        dep = depth_sample_at(k, t, cfg, float(self._rng.normal(0.0, 1.0)))
        if name == "SCALED_PRESSURE2":
            d = to_mavlink_dict(dep)
            return mav.scaled_pressure2_encode(boot_ms, d["press_abs"], d["press_diff"], d["temperature"],
                                               d["temperature_press_diff"])
        # VFR_HUD: heading in degrees 0..359 from the compass yaw, altitude negative under water.
        yaw = k.yaw_rad + cfg.map_heading_rad + cfg.compass_offset_rad
        heading = int(round(math.degrees(yaw))) % 360
        return mav.vfr_hud_encode(0.0, math.hypot(k.vx_mps, k.vy_mps), heading, 0, -dep.depth_m, -k.vz_mps)

    def _on_bytes(self, data: bytes) -> None:
        t = self._clock()
        self._count("rx_bytes", len(data))
        try:
            msgs = self._parse.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises on some junk even when robust
            msgs = []
        for m in msgs:
            self._handle(t, m)

    def _handle(self, t_ns: int, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self._count("rx_bad_data")
            return
        if mtype.startswith("UNKNOWN"):
            self._count("rx_unknown")
            return
        self._count("rx_messages")
        d = m.to_dict()
        d["_srcSystem"], d["_srcComponent"] = m.get_srcSystem(), m.get_srcComponent()
        d["_mavlink_version"] = 1 if m.get_msgbuf()[0] == 0xFE else 2
        if mtype == "HEARTBEAT":
            with self._lock:
                self._c["heartbeats_rx"] += 1
                self._hb.append((t_ns, d))
        elif mtype == "VISION_POSITION_ESTIMATE":
            with self._lock:
                self._c["vpe_rx"] += 1
                self._vpe.append((t_ns, d))
        elif mtype == "ODOMETRY":
            with self._lock:
                self._c["odometry_rx"] += 1
                self._odo.append((t_ns, d))
        elif mtype == "COMMAND_LONG":
            self._on_command(m)
        elif mtype == "SET_GPS_GLOBAL_ORIGIN":
            self._on_set_origin(m)

    def _ack(self, m: Any, result: int) -> None:
        self._emit(self._mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(),
                                                m.get_srcComponent()))

    def _on_command(self, m: Any) -> None:
        if m.target_system not in (0, 1) or m.target_component not in (0, 1):
            return
        self._count("commands_rx")
        if m.command == 511:
            msg_id, interval_us = int(m.param1), float(m.param2)
            name = next((n for n, i in STREAMABLE.items() if i == msg_id), None)
            if name is None:
                self._count("intervals_unsupported")
                self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)
                return
            with self._lock:
                if interval_us < 0:
                    period: float | None = None
                elif interval_us == 0:
                    hz = self._defaults.get(name, 0.0)
                    period = 1.0 / hz if hz > 0 else None
                else:
                    period = max(interval_us * 1e-6, 1.0 / _MAX_RATE_HZ)
                old = self._period_s.get(name)
                self._period_s[name] = period
                if period is not None and (old is None or period != old):
                    self._due[name] = time.monotonic() + period
                self._c["intervals_set"] += 1
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
        elif m.command == 512:
            self._count("requests")
            msg_id = int(m.param1)
            if msg_id == 49:
                if self._origin is None:
                    self._ack(m, mavlink.MAV_RESULT_FAILED)
                    return
                self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
                self._send_origin()
                return
            name = next((n for n, i in STREAMABLE.items() if i == msg_id), None)
            if name is None:
                self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)
                return
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self._emit(self._sample_message(name))
        else:
            self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)

    def _send_origin(self) -> None:
        assert self._origin is not None
        lat, lon, alt = self._origin
        self._emit(self._mav.gps_global_origin_encode(lat, lon, alt, self._clock() // 1000))

    def _on_set_origin(self, m: Any) -> None:
        if m.target_system not in (0, 1):
            return
        with self._lock:
            if self._origin is not None:
                self._c["origin_ignored"] += 1
                return
            if self._c["origin_rejected"] < self._origin_rejections:
                self._c["origin_rejected"] += 1
                return
            self._origin = (int(m.latitude), int(m.longitude), int(m.altitude))
            self._c["origin_accepted"] += 1
        self._send_origin()
