"""Ping360Link against the Ping360 emulator over a real pty and real UDP on 127.0.0.1.

Every live test reads back what the link handed to its sink (raw bytes, parsed afresh here), so
the assertions are about the bytes a recorder would store: angle sequences exactly as configured,
device settings as ``range_settings`` gives them, strongest echoes at the ray-cast wall distance,
and the counters of failures and recoveries.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from sonar.device import DeviceConfig, Ping360Link, ScanSettings, parse_device, scan_angles
from sonar.emulator import Ping360Emulator
from sonar.errors import DeviceError, SonarError
from sonar.geometry import SonarMount, range_settings, sample_ranges_m
from sonar.messages import AutoDeviceData, DeviceData, DeviceInformation, Transducer, decode
from sonar.poolmap import PoolMap
from sonar.protocol import PacketParser
from sonar.sim import SonarSimConfig, static_trajectory

POOL = PoolMap.rectangle(25.0, 7.0)
HEAD_XY = np.array([21.0, 3.0])  # the paper's pose, yaw 0
RANGE_M = 5.0
FAST = SonarSimConfig(ping_interval_s=0.01)  # 100 pings/s: a few seconds cover several sweeps
WALL_TOL_M = 0.15  # strongest echo vs ray-cast distance (the vertical beam smears it outward)


class Sink:
    """Collects what the link hands over, as a recorder would."""

    def __init__(self) -> None:
        self.chunks: list[tuple[int, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, t_ns: int, data: bytes) -> None:
        with self.lock:
            self.chunks.append((t_ns, data))

    def profiles(self) -> list[DeviceData | AutoDeviceData]:
        parser = PacketParser()
        out: list[DeviceData | AutoDeviceData] = []
        with self.lock:
            chunks = list(self.chunks)
        for _, data in chunks:
            for packet in parser.feed(data):
                msg = decode(packet)
                if isinstance(msg, DeviceData | AutoDeviceData) and msg.data:
                    out.append(msg)
        return out

    @property
    def total_bytes(self) -> int:
        with self.lock:
            return sum(len(d) for _, d in self.chunks)


def wait_for(pred: Callable[[], bool], timeout_s: float = 8.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError("condition not reached in time")
        time.sleep(0.02)


@pytest.fixture
def emulator() -> Iterator[Callable[..., Ping360Emulator]]:
    made: list[Ping360Emulator] = []

    def make(firmware: tuple[int, int, int] = (3, 3, 8), seed: int = 0) -> Ping360Emulator:
        emu = Ping360Emulator(POOL, static_trajectory(21.0, 3.0, 0.0), sim=FAST,
                              rng=np.random.default_rng(seed), firmware=firmware)
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.close()


def serve(emu: Ping360Emulator, kind: str, tmp_path: Path) -> str:
    if kind == "pty":
        link = str(tmp_path / "ping360")
        emu.serve_pty(link)
        return link
    return f"udp:127.0.0.1:{emu.serve_udp()}"


def check_profiles(profiles: list[DeviceData | AutoDeviceData], scan: ScanSettings) -> None:
    """Settings as range_settings gives them, and the strongest echo at the wall's distance."""
    s = range_settings(scan.range_m)
    ranges = sample_ranges_m(s.number_of_samples, s.sample_period_ticks)
    mount = SonarMount()
    errors = []
    for m in profiles:
        assert (m.sample_period, m.number_of_samples, m.transmit_duration) == (
            s.sample_period_ticks, s.number_of_samples, s.transmit_duration_us)
        assert (m.gain_setting, m.transmit_frequency, len(m.data)) == (
            scan.gain_setting, scan.transmit_frequency_khz, s.number_of_samples)
        wall_m = float(POOL.raycast(HEAD_XY, np.atleast_1d(mount.bearing_rad(m.angle)))[0][0])
        if wall_m < scan.range_m - 0.3:
            u = np.frombuffer(m.data, dtype=np.uint8)
            beyond_ring = ranges > 0.5  # the transducer's ring-down saturates the first samples
            errors.append(ranges[np.argmax(np.where(beyond_ring, u, 0))] - wall_m)
    err = np.abs(np.array(errors))
    assert err.size >= 10, f"only {err.size} profiles saw a wall"
    assert np.median(err) <= 0.05
    assert np.mean(err <= WALL_TOL_M) >= 0.95, f"errors {np.sort(err)[-5:]}"


def expected_angles(scan: ScanSettings, n: int) -> list[int]:
    it = scan_angles(scan)
    return [next(it) for _ in range(n)]


# ---------------------------------------------------------------------- configuration


def test_parse_device_splits_serial_paths_and_udp() -> None:
    assert parse_device("/dev/ttyUSB0") == ("serial", "/dev/ttyUSB0")
    by_path = "/dev/serial/by-path/platform-3f980000.usb-usb-0:1.3:1.0-port0"
    assert parse_device(by_path) == ("serial", by_path)
    assert parse_device("udp:192.168.2.2:9092") == ("udp", "192.168.2.2", 9092)
    assert parse_device("UDP:localhost:12345") == ("udp", "localhost", 12345)
    assert parse_device("udp:[::1]:12345") == ("udp", "::1", 12345)
    for bad in ("", "  ", "udp:host", "udp::12345", "udp:host:0", "udp:host:70000", "udp:host:12a",
                "tcp:1.2.3.4:12345", "serial:/dev/ttyUSB0", " /dev/ttyUSB0", "/dev/tty\nUSB0"):
        with pytest.raises(DeviceError) as info:
            parse_device(bad)
        assert "\n" not in str(info.value) and repr(bad) in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"baudrate": 0}, "0"),
        ({"baudrate": 4_000_000}, "4000000"),
        ({"baudrate": True}, "True"),
        ({"request_timeout_s": 0.0}, "0.0"),
        ({"reopen_period_s": math.nan}, "nan"),
        ({"max_timeouts": 0}, "0"),
        ({"device": "tcp:1.2.3.4:5"}, "tcp"),
    ],
)
def test_device_config_refuses_bad_values_in_one_line(kwargs: dict[str, object], needle: str) -> None:
    args: dict[str, object] = {"device": "/dev/ttyUSB0", **kwargs}
    with pytest.raises(DeviceError) as info:
        DeviceConfig(**args)  # type: ignore[arg-type]
    assert "\n" not in str(info.value) and needle in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"range_m": -1.0}, "-1.0"),
        ({"range_m": 1e6}, "1000000.0"),
        ({"gain_setting": 3}, "3"),
        ({"step_grad": 0}, "0"),
        ({"step_grad": 201}, "201"),
        ({"step_grad": 20, "mode": "auto_transmit"}, "20"),
        ({"sector_grad": (10, 10)}, "(10, 10)"),
        ({"sector_grad": (10, 12), "step_grad": 4}, "spans 2 grad"),
        ({"sector_grad": (0, 400)}, "400"),
        ({"transmit_frequency_khz": 100}, "100"),
        ({"speed_of_sound_m_s": 0.0}, "0.0"),
        ({"mode": "fast"}, "'fast'"),
    ],
)
def test_scan_settings_refuse_bad_values_in_one_line(kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(DeviceError) as info:
        ScanSettings(**kwargs)  # type: ignore[arg-type]
    assert "\n" not in str(info.value) and needle in str(info.value)
    assert isinstance(info.value, SonarError)


def test_scan_settings_follow_range_settings_and_accept_a_list_sector() -> None:
    scan = ScanSettings(range_m=15.0, sector_grad=[300, 100])  # type: ignore[arg-type]
    assert scan.sector_grad == (300, 100)
    assert scan.device_settings == range_settings(15.0)
    assert ScanSettings().auto_span_grad == (0, 399)


def test_scan_angles_full_turns_and_sector_back_and_forth() -> None:
    assert expected_angles(ScanSettings(step_grad=3), 136)[130:] == [390, 393, 396, 399, 2, 5]
    sector = expected_angles(ScanSettings(step_grad=10, sector_grad=(370, 30)), 15)
    assert sector == [370, 380, 390, 0, 10, 20, 30, 20, 10, 0, 390, 380, 370, 380, 390]
    # A span that is not a multiple of the step turns back at the last step inside it.
    assert expected_angles(ScanSettings(step_grad=4, sector_grad=(0, 10)), 8) == [0, 4, 8, 4, 0, 4, 8, 4]


def test_start_refuses_a_missing_or_unusable_serial_port(tmp_path: Path) -> None:
    missing = str(tmp_path / "no-such-ttyUSB")
    link = Ping360Link(DeviceConfig(missing), Sink())
    with pytest.raises(DeviceError) as info:
        link.start()
    text = str(info.value)
    assert "\n" not in text and repr(missing) in text and "115200" in text
    plain = tmp_path / "not-a-tty"
    plain.write_bytes(b"")
    with pytest.raises(DeviceError) as info:
        Ping360Link(DeviceConfig(str(plain), baudrate=921600), Sink()).start()
    assert "\n" not in str(info.value) and "not-a-tty" in str(info.value)
    assert link.counters["opens"] == 0 and not link.connected
    link.stop()  # never started: a no-op


# ---------------------------------------------------------------------- scanning


@pytest.mark.parametrize(
    ("kind", "scan"),
    [
        ("pty", ScanSettings(range_m=RANGE_M, step_grad=4, mode="transducer", gain_setting=2)),
        ("udp", ScanSettings(range_m=RANGE_M, step_grad=10, sector_grad=(350, 50), mode="transducer")),
        ("pty", ScanSettings(range_m=RANGE_M, step_grad=3, mode="auto")),
        ("udp", ScanSettings(range_m=RANGE_M, step_grad=5, sector_grad=(300, 120), mode="auto")),
    ],
    ids=["pty-transducer-turn", "udp-transducer-sector", "pty-auto-turn", "udp-auto-sector"],
)
def test_link_scans_as_configured(
    kind: str, scan: ScanSettings, emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator()
    sink = Sink()
    device = serve(emu, kind, tmp_path)
    link = Ping360Link(DeviceConfig(device, baudrate=3_000_000, scan=scan), sink)
    link.start()
    try:
        wait_for(lambda: link.counters["pings"] >= 80)
        auto = scan.mode == "auto"
        assert link.strategy == ("auto_transmit" if auto else "transducer")
        assert link.firmware == (3, 3, 8) and link.connected
    finally:
        link.stop()
    c = link.counters
    profiles = sink.profiles()
    assert len(profiles) == c["pings"] >= 80
    assert all(isinstance(m, AutoDeviceData if auto else DeviceData) for m in profiles)
    assert [m.angle for m in profiles] == expected_angles(scan, len(profiles))
    if auto:
        start, stop = scan.auto_span_grad
        assert all(isinstance(m, AutoDeviceData)
                   and (m.start_angle, m.stop_angle, m.num_steps) == (start, stop, scan.step_grad)
                   for m in profiles)
        assert (c["auto_commands"], c["requests"]) == (1, 0)
    else:
        assert c["requests"] - len(profiles) in (0, 1)  # one request may be outstanding at stop
    check_profiles(profiles, scan)
    # Nothing lost, nothing invented: every byte the emulator wrote reached the sink unchanged.
    e = emu.counters
    assert sink.total_bytes == c["bytes_rx"] == e["tx_bytes"]
    assert (c["timeouts"], c["garbage_bytes"], c["checksum_errors"], c["link_failures"]) == (0, 0, 0, 0)
    assert (c["opens"], c["reopens"]) == (1, 0)
    assert e["motor_offs"] == 1 and e["acks_sent"] == 1  # stop() released the motor
    assert not link.connected and link.strategy is None


def test_old_firmware_is_scanned_with_transducer_requests(
    emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator(firmware=(3, 1, 1))
    sink = Sink()
    link = Ping360Link(DeviceConfig(serve(emu, "udp", tmp_path),
                                    scan=ScanSettings(range_m=RANGE_M, step_grad=2)), sink)
    link.start()
    try:
        wait_for(lambda: link.counters["pings"] >= 20)
        assert link.strategy == "transducer" and link.firmware == (3, 1, 1)
    finally:
        link.stop()
    assert emu.counters["auto_transmits"] == 0
    profiles = sink.profiles()
    assert all(isinstance(m, DeviceData) for m in profiles)
    assert [m.angle for m in profiles] == expected_angles(link.config.scan, len(profiles))


def test_refused_auto_transmit_falls_back_to_transducer(
    emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator(firmware=(3, 3, 0))  # not newer than 3.3.0: the emulator NACKs auto_transmit
    sink = Sink()
    scan = ScanSettings(range_m=RANGE_M, step_grad=5, mode="auto_transmit")
    link = Ping360Link(DeviceConfig(serve(emu, "pty", tmp_path), scan=scan), sink)
    link.start()
    try:
        wait_for(lambda: link.counters["pings"] >= 20)
        assert link.strategy == "transducer"
    finally:
        link.stop()
    c = link.counters
    assert (c["auto_commands"], c["nacks"], c["auto_fallbacks"], c["timeouts"]) == (1, 1, 1, 0)
    assert emu.counters["nacks_sent"] == 1
    profiles = sink.profiles()
    assert [m.angle for m in profiles] == expected_angles(scan, len(profiles))


# ---------------------------------------------------------------------- failures


def test_pty_unplugged_mid_run_is_reopened_by_its_link_path(
    emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator()
    sink = Sink()
    device = serve(emu, "pty", tmp_path)
    (old_slave,) = emu.pty_slaves
    scan = ScanSettings(range_m=RANGE_M, step_grad=4, mode="auto")
    link = Ping360Link(DeviceConfig(device, scan=scan, reopen_period_s=0.2), sink)
    link.start()
    spare = None
    try:
        wait_for(lambda: link.counters["pings"] >= 20)
        emu.unplug()
        assert not os.path.lexists(device)
        wait_for(lambda: link.counters["open_failures"] >= 2)
        assert not link.connected
        before = link.counters["pings"]  # nothing can arrive while the port is gone
        spare = os.openpty()  # hold the old /dev/pts number so the device comes back under a new one
        emu.replug()
        (new_slave,) = emu.pty_slaves
        assert new_slave != old_slave and os.path.realpath(device) == new_slave
        wait_for(lambda: link.counters["pings"] >= before + 20)
        assert link.connected
    finally:
        link.stop()
        if spare is not None:
            os.close(spare[0])
            os.close(spare[1])
    c = link.counters
    assert (c["link_failures"], c["reopens"], c["opens"]) == (1, 1, 2)
    assert c["auto_commands"] == 2 == emu.counters["auto_transmits"]  # the scan command re-sent
    # The replugged device starts its stream afresh at the start angle.
    profiles = sink.profiles()
    assert len(profiles) == c["pings"]
    assert [m.angle for m in profiles[:before]] == expected_angles(scan, before)
    assert [m.angle for m in profiles[before:]] == expected_angles(scan, len(profiles) - before)


def test_udp_device_that_stops_answering_is_reconnected(
    emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator()
    sink = Sink()
    scan = ScanSettings(range_m=RANGE_M, step_grad=2, mode="transducer")
    link = Ping360Link(DeviceConfig(serve(emu, "udp", tmp_path), scan=scan, request_timeout_s=0.15,
                                    reopen_period_s=0.2, max_timeouts=3), sink)
    link.start()
    try:
        wait_for(lambda: link.counters["pings"] >= 20)
        emu.unplug()
        t0 = time.monotonic()
        wait_for(lambda: link.counters["reopens"] >= 1)  # failed, then re-opened (UDP always opens)
        assert not link.connected
        before = link.counters
        emu.replug()
        wait_for(lambda: link.counters["pings"] >= before["pings"] + 20)
        elapsed = time.monotonic() - t0
    finally:
        link.stop()
    c = link.counters
    assert before["timeouts"] >= 3 * before["link_failures"] >= 3
    assert c["reopens"] >= 1 and c["link_failures"] >= 1
    # Bounded retries: at most one re-open per reopen period (plus the handshake's timeouts).
    assert c["reopens"] <= elapsed / 0.2 + 1
    # Every request after the unplug was dropped (the first timeout's request may predate it).
    assert emu.counters["udp_ignored"] >= before["timeouts"] - 1
    profiles = sink.profiles()
    assert len(profiles) == c["pings"]
    check_profiles(profiles, scan)


@pytest.mark.parametrize("kind", ["pty", "udp"])
def test_garbage_is_counted_and_pings_keep_flowing(
    kind: str, emulator: Callable[..., Ping360Emulator], tmp_path: Path
) -> None:
    emu = emulator()
    sink = Sink()
    scan = ScanSettings(range_m=RANGE_M, step_grad=4, mode="transducer")
    link = Ping360Link(DeviceConfig(serve(emu, kind, tmp_path), scan=scan, request_timeout_s=0.3), sink)
    link.start()
    junk = bytes(range(0x43, 0xFF)) + b"\x00\x01U"  # no 'B': every byte is garbage to the parser
    bad = bytearray(DeviceInformation(2, 67, 3, 3, 8).encode(2))
    bad[-1] ^= 0x5A  # a frame with a wrong checksum
    false_start = b"BR" + (1500).to_bytes(2, "little") + b"\x00\x00\x00\x00"
    try:
        wait_for(lambda: link.counters["pings"] >= 10)
        emu.inject_garbage(junk)
        wait_for(lambda: emu.counters["garbage_injected_bytes"] == len(junk))
        n = link.counters["pings"]
        wait_for(lambda: link.counters["pings"] >= n + 10)
        assert link.counters["garbage_bytes"] == len(junk)
        emu.inject_garbage(bytes(bad))
        wait_for(lambda: link.counters["checksum_errors"] == 1)
        n = link.counters["pings"]
        wait_for(lambda: link.counters["pings"] >= n + 10)
        # A false start: 'BR' and a plausible length (1500 bytes) that the next reply cannot
        # complete. The parser holds the reply back; at the deadline the link resolves it.
        emu.inject_garbage(false_start)
        wait_for(lambda: link.counters["parser_flushes"] == 1)
        n = link.counters["pings"]
        wait_for(lambda: link.counters["pings"] >= n + 10)
    finally:
        link.stop()
    c = link.counters
    assert c["garbage_bytes"] == len(junk) + len(bad) + len(false_start)
    assert (c["checksum_errors"], c["timeouts"], c["link_failures"], c["stale_replies"]) == (1, 0, 0, 0)
    profiles = sink.profiles()
    assert [m.angle for m in profiles] == expected_angles(scan, len(profiles))
    assert sink.total_bytes == c["bytes_rx"] == emu.counters["tx_bytes"]


def test_a_device_that_only_answers_transducer_requests_is_still_scanned() -> None:
    """Another implementation of the protocol: no device_information, no protocol_version."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    done = threading.Event()

    def serve() -> None:
        parser = PacketParser()
        while not done.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            for packet in parser.feed(data):
                req = decode(packet)
                if isinstance(req, Transducer):
                    sock.sendto(DeviceData(1, req.gain_setting, req.angle, req.transmit_duration,
                                           req.sample_period, req.transmit_frequency,
                                           req.number_of_samples, bytes(req.number_of_samples)).encode(),
                                addr)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    sink = Sink()
    scan = ScanSettings(range_m=2.0, step_grad=7)
    link = Ping360Link(DeviceConfig(f"udp:127.0.0.1:{sock.getsockname()[1]}", scan=scan,
                                    request_timeout_s=0.1), sink)
    try:
        link.start()
        wait_for(lambda: link.counters["pings"] >= 30)
        assert link.strategy == "transducer" and link.firmware is None
        link.stop()
    finally:
        done.set()
        server.join()
        sock.close()
    c = link.counters
    assert (c["timeouts"], c["link_failures"], c["auto_commands"]) == (3, 0, 0)
    profiles = sink.profiles()
    assert [m.angle for m in profiles] == expected_angles(scan, len(profiles))
    assert all(m.number_of_samples == range_settings(2.0).number_of_samples for m in profiles)


def test_silent_udp_peer_costs_bounded_retries_and_a_failing_sink_is_counted() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # bound but never read: requests vanish without an ICMP error
    calls: list[int] = []

    def bad_sink(t_ns: int, data: bytes) -> None:
        calls.append(t_ns)
        raise RuntimeError("sink bug")

    try:
        port = silent.getsockname()[1]
        link = Ping360Link(DeviceConfig(f"udp:127.0.0.1:{port}", request_timeout_s=0.1,
                                        reopen_period_s=0.25, max_timeouts=1), bad_sink)
        link.start()
        t0 = time.monotonic()
        wait_for(lambda: link.counters["link_failures"] >= 1)
        # Answer once from the "device" side (to the link's latest socket): the link must
        # survive its sink raising.
        silent.setblocking(False)
        for _ in range(20):
            addr = None
            try:
                while True:
                    _, addr = silent.recvfrom(100)
            except BlockingIOError:
                pass
            if addr is not None:
                silent.sendto(DeviceInformation(2, 67, 3, 1, 1).encode(2), addr)
                time.sleep(0.1)
                if link.counters["sink_errors"]:
                    break
            time.sleep(0.05)
        elapsed = time.monotonic() - t0
        link.stop()
    finally:
        silent.close()
    c = link.counters
    assert c["pings"] == 0 and c["frames"] == 1 and c["sink_errors"] == 1 and len(calls) == 1
    assert c["reopens"] <= elapsed / 0.25 + 1
    # Each failure: one unanswered device_information, then one unanswered transducer request.
    assert c["timeouts"] >= 2 * c["link_failures"] >= 2
    assert c["internal_errors"] == 0 and not link.connected
