"""The Ping360 emulator: the protocol on a raw UDP socket, brping's Ping360 over a pty and over UDP,
the clock-driven pose, unplug/replug of the pty, and the simulator built for arbitrary settings."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from brping import Ping360

from sonar.emulator import Ping360Emulator, _SettingsSimulator
from sonar.geometry import RangeSettings, SonarMount, range_settings, sample_ranges_m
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
from sonar.poolmap import PoolMap
from sonar.protocol import Packet, PacketParser, encode_packet
from sonar.sim import SonarSimConfig, SonarSimulator, VehiclePose, static_trajectory

POOL = PoolMap.rectangle(25.0, 7.0)
FAST = SonarSimConfig(ping_interval_s=0.01)
S5 = range_settings(5.0)  # 222 ticks x 1200 samples, 27 us


def strongest_echo_m(data: bytes, sample_period: int) -> float:
    u = np.frombuffer(data, dtype=np.uint8)
    r = sample_ranges_m(u.size, sample_period)
    return float(r[np.argmax(np.where(r > 0.5, u, 0))])


class Client:
    """A bare ping-protocol client on a UDP socket."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(2.0)
        self.parser = PacketParser()

    def send(self, msg: Message | bytes) -> None:
        self.sock.send(msg if isinstance(msg, bytes) else msg.encode())

    def recv(self) -> Message:
        while True:
            packets = self.parser.feed(self.sock.recv(65535))
            if packets:
                assert len(packets) == 1 and packets[0].src_device_id == 2 and packets[0].dst_device_id == 0
                return decode(packets[0])

    def quiet(self, seconds: float) -> int:
        """Datagrams that arrive within ``seconds``."""
        self.sock.settimeout(seconds)
        n = 0
        try:
            while True:
                self.sock.recv(65535)
                n += 1
        except TimeoutError:
            return n
        finally:
            self.sock.settimeout(2.0)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def emu() -> Iterator[Ping360Emulator]:
    e = Ping360Emulator(POOL, static_trajectory(21.0, 3.0, 0.0), sim=FAST, rng=np.random.default_rng(3))
    yield e
    e.close()


@pytest.fixture
def client(emu: Ping360Emulator) -> Iterator[Client]:
    c = Client(emu.serve_udp())
    yield c
    c.close()


def transducer(angle: int, *, sp: int = S5.sample_period_ticks, n: int = S5.number_of_samples,
               td: int = S5.transmit_duration_us, gain: int = 0, transmit: int = 1) -> Transducer:
    return Transducer(1, gain, angle, td, sp, 750, n, transmit)


def test_handshake_and_transducer_replies_honour_the_requested_settings(
    emu: Ping360Emulator, client: Client
) -> None:
    client.send(GeneralRequest(DeviceInformation.MESSAGE_ID))
    assert client.recv() == DeviceInformation(2, 67, 3, 3, 8)
    client.send(GeneralRequest(ProtocolVersion.MESSAGE_ID))
    assert client.recv() == ProtocolVersion(1, 0, 0)
    # Before any ping, device_data is an empty profile with the firmware's boot settings.
    client.send(GeneralRequest(DeviceData.MESSAGE_ID))
    assert client.recv() == DeviceData(1, 0, 0, 32, 80, 740, 1024, b"")

    client.send(transducer(0))  # forward: the wall at x = 25 is 4 m away
    d = client.recv()
    assert isinstance(d, DeviceData)
    assert (d.angle, d.sample_period, d.number_of_samples, d.transmit_duration, d.transmit_frequency) == (
        0, 222, 1200, 27, 750)
    assert len(d.data) == 1200 and abs(strongest_echo_m(d.data, 222) - 4.0) <= 0.1
    # Other settings, other simulators: 300 samples x 150 ticks cover 0.84 m (the left wall at
    # 3 m is out of view), 1200 x 160 ticks cover 3.6 m (it is in view).
    client.send(transducer(300, sp=150, n=300, td=20, gain=2))
    d = client.recv()
    assert isinstance(d, DeviceData)
    assert (d.angle, d.gain_setting, d.sample_period, d.number_of_samples, d.transmit_duration) == (
        300, 2, 150, 300, 20)
    assert len(d.data) == 300
    client.send(transducer(300, sp=160, n=1200))
    d = client.recv()
    assert isinstance(d, DeviceData) and abs(strongest_echo_m(d.data, 160) - 3.0) <= 0.1
    client.send(transducer(100, transmit=0))
    d = client.recv()
    assert isinstance(d, DeviceData) and d.angle == 100 and d.data == b""
    client.send(GeneralRequest(DeviceData.MESSAGE_ID))
    assert client.recv() == d
    c = emu.counters
    assert (c["pings_sent"], c["empty_replies"], c["nacks_sent"]) == (3, 1, 0)


def test_bad_requests_and_unknown_ids_are_nacked(emu: Ping360Emulator, client: Client) -> None:
    client.send(transducer(10, sp=10))
    reply = client.recv()
    assert isinstance(reply, Nack) and reply.nacked_id == Transducer.MESSAGE_ID
    assert "sample_period 10" in reply.nack_message
    client.send(transducer(450))
    reply = client.recv()
    assert isinstance(reply, Nack) and "angle 450" in reply.nack_message
    client.send(encode_packet(12345, b"\x01\x02"))
    reply = client.recv()
    assert isinstance(reply, Nack) and reply.nacked_id == 12345
    client.send(GeneralRequest(12345))
    reply = client.recv()
    assert isinstance(reply, Nack) and reply.nacked_id == 12345
    client.send(Ack(5))  # a valid message, but not a command
    reply = client.recv()
    assert isinstance(reply, Nack) and reply.nacked_id == Ack.MESSAGE_ID
    # Garbage is skipped and counted; the device still answers.
    client.send(b"\x00junk" * 10 + GeneralRequest(ProtocolVersion.MESSAGE_ID).encode())
    assert client.recv() == ProtocolVersion(1, 0, 0)
    c = emu.counters
    assert (c["nacks_sent"], c["rx_garbage_bytes"], c["pings_sent"]) == (5, 50, 0)


def test_auto_transmit_sweeps_back_and_forth_and_stops_on_break_or_motor_off(
    emu: Ping360Emulator, client: Client
) -> None:
    s = S5
    cmd = AutoTransmit(1, 1, s.transmit_duration_us, s.sample_period_ticks, 750, s.number_of_samples,
                       390, 10, 5, 0)  # a sector through 0: 390, 395, 0, 5, 10, then back
    client.send(cmd)
    got = [client.recv() for _ in range(12)]
    assert all(isinstance(m, AutoDeviceData) for m in got)
    autos = [m for m in got if isinstance(m, AutoDeviceData)]
    assert [m.angle for m in autos] == [390, 395, 0, 5, 10, 5, 0, 395, 390, 395, 0, 5]
    assert all((m.start_angle, m.stop_angle, m.num_steps, m.gain_setting, len(m.data))
               == (390, 10, 5, 1, 1200) for m in autos)
    forward = [m for m in autos if m.angle in (0, 5, 395)]
    assert all(abs(strongest_echo_m(m.data, 222) - 4.0) <= 0.15 for m in forward)
    client.send(b"")  # the network form of a line break
    client.quiet(0.1)  # drain what was already on its way
    assert client.quiet(0.15) == 0
    # A full circle keeps turning past 399.
    client.send(AutoTransmit(1, 1, 27, 222, 750, 1200, 0, 399, 10, 0))
    first = [client.recv() for _ in range(42)]
    assert [m.angle for m in first if isinstance(m, AutoDeviceData)] == [
        (10 * k) % 400 for k in range(42)]
    client.send(MotorOff())
    while not isinstance(m := client.recv(), Ack):
        assert isinstance(m, AutoDeviceData)
    assert m == Ack(MotorOff.MESSAGE_ID)
    assert client.quiet(0.15) == 0
    client.send(AutoTransmit(1, 1, 27, 222, 750, 1200, 0, 399, 11, 0))  # num_steps above 10
    reply = client.recv()
    assert isinstance(reply, Nack) and reply.nacked_id == AutoTransmit.MESSAGE_ID
    assert emu.counters["breaks"] == 1


def test_old_firmware_nacks_auto_transmit() -> None:
    with Ping360Emulator(POOL, static_trajectory(21.0, 3.0, 0.0), sim=FAST,
                         rng=np.random.default_rng(0), firmware=(3, 3, 0)) as old:
        c = Client(old.serve_udp())
        try:
            c.send(AutoTransmit(1, 1, 27, 222, 750, 1200, 0, 399, 1, 0))
            reply = c.recv()
            assert isinstance(reply, Nack) and reply.nacked_id == AutoTransmit.MESSAGE_ID
            assert "3.3.0" in reply.nack_message
        finally:
            c.close()


def test_every_reply_is_rendered_at_the_pose_of_the_clock() -> None:
    now = [5_000_000_000]
    asked: list[int] = []

    def pose_at(t_ns: int) -> VehiclePose:
        asked.append(t_ns)
        # 1 m further forward per second of the clock: the forward wall comes 1 m closer.
        return VehiclePose(21.0 + (t_ns - 5_000_000_000) * 1e-9, 3.0, 0.0)

    with Ping360Emulator(POOL, pose_at, sim=FAST, rng=np.random.default_rng(1),
                         clock=lambda: now[0]) as emu:
        c = Client(emu.serve_udp())
        try:
            ranges = []
            for t_s in (0.0, 1.0, 2.5):
                now[0] = 5_000_000_000 + int(t_s * 1e9)
                c.send(transducer(0))
                d = c.recv()
                assert isinstance(d, DeviceData)
                ranges.append(strongest_echo_m(d.data, 222))
        finally:
            c.close()
    assert asked == [5_000_000_000, 6_000_000_000, 7_500_000_000]
    assert np.max(np.abs(np.array(ranges) - np.array([4.0, 3.0, 1.5]))) <= 0.1


@pytest.mark.parametrize("kind", ["pty", "udp"])
def test_brping_ping360_drives_the_emulator(kind: str, emu: Ping360Emulator, tmp_path: Path) -> None:
    """A different implementation of the protocol: brping 0.2.5's own Ping360 class."""
    p = Ping360()
    if kind == "pty":
        link = str(tmp_path / "ping360")
        emu.serve_pty(link)
        p.connect_serial(link, 115200)  # break + 'U', as on a real port
    else:
        p.connect_udp("127.0.0.1", emu.serve_udp())
    try:
        assert p.initialize()  # protocol_version, then general_request(device_data)
        info = p.get_device_information()
        assert info is not None
        assert (info["device_type"], info["firmware_version_major"], info["firmware_version_minor"],
                info["firmware_version_patch"]) == (2, 3, 3, 8)
        m = p.transmitAngle(50)  # brping sends mode 0 and the boot settings it read: 80 ticks x 1024
        assert m is not None and m.name == "device_data"
        assert (m.angle, m.sample_period, m.number_of_samples, len(m.data)) == (50, 80, 1024, 1024)
        # Its setters re-send transducer (transmit 0) with one field changed; then ping at 5 m.
        assert p.set_sample_period(222).sample_period == 222
        assert p.set_number_of_samples(1200).number_of_samples == 1200
        assert p.set_transmit_duration(27).transmit_duration == 27
        for angle, wall_m in ((0, 4.0), (100, 4.0), (300, 3.0)):
            m = p.transmitAngle(angle)
            assert m is not None and (m.angle, len(m.data)) == (angle, 1200)
            assert abs(strongest_echo_m(bytes(m.data), 222) - wall_m) <= 0.1
    finally:
        p.iodev.close()
    c = emu.counters
    assert (c["pings_sent"], c["empty_replies"], c["nacks_sent"], c["rx_garbage_bytes"]) == (4, 3, 0, 0)
    assert c["breaks"] == (1 if kind == "pty" else 0)


def test_pty_unplug_removes_the_port_and_replug_brings_a_new_one(
    emu: Ping360Emulator, tmp_path: Path
) -> None:
    link = str(tmp_path / "ttyPING")
    slave = emu.serve_pty(link)
    assert os.path.islink(link) and os.readlink(link) == slave and emu.pty_slaves == (slave,)
    fd = os.open(link, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, GeneralRequest(DeviceInformation.MESSAGE_ID).encode())
        parser = PacketParser()
        packets: list[Packet] = []
        end = time.monotonic() + 2.0
        while not packets and time.monotonic() < end:
            packets = parser.feed(os.read(fd, 4096))
        assert [decode(p) for p in packets] == [DeviceInformation(2, 67, 3, 3, 8)]
        spare = os.openpty()  # occupy the freed number: the replugged port must get another
        emu.unplug()
        assert not os.path.lexists(link) and emu.pty_slaves == ()
        with pytest.raises(OSError):  # the client's end is hung up: EIO (or end of file)
            if os.read(fd, 4096) == b"":
                raise OSError("end of file")
        emu.replug()
        (new,) = emu.pty_slaves
        assert new != slave and os.readlink(link) == new
        os.close(spare[0])
        os.close(spare[1])
    finally:
        os.close(fd)
    c = emu.counters
    assert (c["unplugs"], c["replugs"], c["general_requests"]) == (1, 1, 1)
    emu.close()
    assert not os.path.lexists(link)


@pytest.mark.parametrize("range_m", [1.0, 5.0, 15.0])
def test_settings_simulator_rederives_exactly_what_the_base_constructor_does(range_m: float) -> None:
    """Guards the emulator's re-derivation against drift in SonarSimulator's constructor."""
    cfg = SonarSimConfig(range_m=range_m)
    base = SonarSimulator(POOL, cfg, SonarMount(), rng=np.random.default_rng(7))
    other = SonarSimulator(POOL, SonarSimConfig(range_m=range_m * 1.7), SonarMount(),
                           rng=np.random.default_rng(7))
    forced = _SettingsSimulator(POOL, cfg, SonarMount(), rng=np.random.default_rng(7),
                                settings=other.settings)
    assert forced.settings == other.settings != base.settings
    forced.apply_settings(base.settings)  # back to the base's own settings, by re-derivation
    for name in ("settings", "n_samples", "sample_m", "fine_m", "pulse_cells", "ring_n"):
        assert getattr(forced, name) == getattr(base, name), name
    assert np.array_equal(forced.ranges_m, base.ranges_m)
    assert np.array_equal(forced.ring_u8, base.ring_u8)
    pose = VehiclePose(21.0, 3.0, 0.0)
    assert np.array_equal(forced.ping(pose, 0, 0).intensities, base.ping(pose, 0, 0).intensities)


def test_brping_boot_settings_render_the_requested_geometry() -> None:
    """80 ticks x 1024 samples is no range_settings() output; the profile must still match it."""
    sim = _SettingsSimulator(POOL, SonarSimConfig(range_m=1.536), SonarMount(),
                             rng=np.random.default_rng(0), settings=RangeSettings(80, 1024, 32))
    # 1.5 mm samples in 4 fine cells of 0.375 mm; the 32 us pulse is c·td/2 = 24 mm = 64 cells
    assert (sim.n_samples, sim.settings.sample_period_ticks, sim.pulse_cells) == (1024, 80, 64)
    u = sim.ping(VehiclePose(23.8, 3.0, 0.0), 0, 0).intensities  # the wall 1.2 m ahead
    assert u.size == 1024 and abs(strongest_echo_m(u.tobytes(), 80) - 1.2) <= 0.05
