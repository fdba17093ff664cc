"""Tests of imu.link and imu.emulator over real loopback UDP and TCP, a real pty and real pymavlink:
handshake (heartbeats, identities, stream intervals and their ACKs, EKF origin after a rejection),
measured stream rates, VPE round trip, garbage, a silent autopilot, a MAVLink 1 peer, bad connection
strings; and the MavlinkBytes parser on corrupted streams (resynchronisation, split invariance)."""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.generator.mavcrc import x25crc

from imu.decode import DecoderConfig, ImuSample, MavlinkDecoder, wrap_angle_rad
from imu.emulator import AutopilotEmulator
from imu.encode import vision_position_estimate
from imu.errors import LinkError
from imu.link import LinkConfig, MavlinkBytes, MavlinkLink, mavlink, parse_connection
from imu.sim import (
    ImuSimConfig,
    Kinematics,
    attitude_sample_at,
    depth_sample_at,
    imu_sample_at,
    simulate_imu,
)

YAW, DEPTH = 0.4, 1.2
REST = Kinematics(5.0, 3.0, DEPTH, YAW, 0.0, 0.0, 0.0, 0.0, 0.0)
IMU = ImuSimConfig(map_heading_rad=math.radians(30.0))
STREAMS = {"ATTITUDE": 25.0, "SCALED_IMU2": 25.0, "SCALED_PRESSURE2": 5.0}
ORIGIN = (47.3769, 8.5417, 408.0)


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


class Sink:
    def __init__(self) -> None:
        self.records: list[tuple[int, bytes]] = []

    def __call__(self, t_ns: int, data: bytes) -> None:
        self.records.append((t_ns, data))

    def messages(self) -> list[tuple[int, dict]]:
        """Re-parse everything the sink got, with a fresh parser (what a replay would do)."""
        p = MavlinkBytes()
        return [(t, m) for t, d in list(self.records) for m in p.feed(d)]


def emulator(connection: str, **kw) -> AutopilotEmulator:
    return AutopilotEmulator(lambda t: REST, imu=IMU, rng=np.random.default_rng(7), connection=connection,
                             **kw)


def link_config(connection: str, **kw: Any) -> LinkConfig:
    args: dict[str, Any] = dict(connection=connection, streams_hz=STREAMS, origin=ORIGIN,
                                silence_timeout_s=0.8, retry_period_s=0.3, heartbeat_period_s=0.5)
    args.update(kw)
    return LinkConfig(**args)


def settled(link: MavlinkLink, origin: bool = True) -> bool:
    s = link.status
    return all(s["streams_acked"].values()) and (s["origin_confirmed"] or not origin)


def check_handshake(link: MavlinkLink, emu: AutopilotEmulator) -> None:
    wait_until(lambda: settled(link), 5.0, "streams acked and origin confirmed")
    wait_until(lambda: len(emu.received_heartbeats) >= 1, 2.0, "a heartbeat at the emulator")
    s, c, e = link.status, link.counters, emu.counters
    assert s["target_system"] == 1 and s["autopilot_seen"] and s["peer_mavlink_version"] == 2
    assert c["heartbeats_rx"] >= 1 and c["heartbeats_tx"] >= 1
    _, hb = emu.received_heartbeats[-1]
    assert (hb["_srcSystem"], hb["_srcComponent"], hb["type"], hb["autopilot"]) == (1, 197, 18, 8)
    assert hb["_mavlink_version"] == 2
    # One SET_MESSAGE_INTERVAL per stream, each ACKed; the emulator streams at the requested rates.
    assert c["intervals_acked"] == 3 and e["intervals_set"] == 3
    assert emu.rates_hz["ATTITUDE"] == pytest.approx(25.0)
    assert emu.rates_hz["SCALED_PRESSURE2"] == pytest.approx(5.0)
    # The first origin was ignored (EKF3 not ready), a retry was accepted and reported back.
    assert e["origin_rejected"] == 1 and e["origin_accepted"] == 1 and c["origin_sent"] >= 2
    assert emu.origin == (473769000, 85417000, 408000) and s["origin_reported"] == emu.origin


def measure_rates(sink: Sink, window_s: float) -> dict[str, float]:
    t0 = time.monotonic_ns()
    time.sleep(window_s)
    t1 = time.monotonic_ns()
    counts: dict[str, int] = {}
    for t, m in sink.messages():
        if t0 <= t < t1 and m["_srcComponent"] == 1:
            counts[m["mavpackettype"]] = counts.get(m["mavpackettype"], 0) + 1
    return {k: v / ((t1 - t0) * 1e-9) for k, v in counts.items()}


def check_rates(rates: dict[str, float], window_s: float) -> None:
    for name, hz in STREAMS.items():
        # ±15 % or ±2 messages in the window, whichever is larger (scheduling on a shared machine).
        tol = max(0.15 * hz, 2.0 / window_s)
        assert rates.get(name, 0.0) == pytest.approx(hz, abs=tol), (name, rates)


def check_content(sink: Sink) -> None:
    """ATTITUDE and SCALED_PRESSURE2 carry the truth through the imu.sim models."""
    dec = MavlinkDecoder(DecoderConfig())
    yaw, depth = [], []
    for t, m in sink.messages():
        if m["mavpackettype"] == "ATTITUDE" and m["_srcComponent"] == 1:
            yaw.append(dec.decode(m, t).yaw_rad)  # type: ignore[union-attr]
        elif m["mavpackettype"] == "SCALED_PRESSURE2":
            depth.append(dec.decode(m, t).depth_m)  # type: ignore[union-attr]
    truth = YAW + IMU.map_heading_rad + IMU.compass_offset_rad
    err = np.array([wrap_angle_rad(y - truth) for y in yaw])
    # 4σ of the mean, plus float32 rounding on the wire.
    assert abs(err.mean()) < 4 * IMU.attitude_yaw_noise_rad / math.sqrt(len(err)) + 1e-6
    assert np.mean(depth) == pytest.approx(DEPTH, abs=4 * IMU.depth_noise_m / math.sqrt(len(depth)) + 1e-4)


def check_vpe_round_trip(link: MavlinkLink, emu: AutopilotEmulator) -> None:
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.001], [0.002, -0.001, 0.003]])
    f = vision_position_estimate(usec=time.monotonic_ns() // 1000, x_m=12.5, y_m=3.25, z_m=1.1, yaw_rad=2.9,
                                 cov_xy_yaw=cov, var_z_m2=0.01, map_heading_rad=math.radians(30.0),
                                 roll_rad=0.01, pitch_rad=-0.02, reset_counter=3)
    n0 = len(emu.received_vpe)
    assert link.send_vision_position_estimate(f)
    wait_until(lambda: len(emu.received_vpe) > n0, 2.0, "the VPE at the emulator")
    t, got = emu.received_vpe[-1]
    assert (got["_srcSystem"], got["_srcComponent"], got["_mavlink_version"]) == (1, 197, 2)
    assert got["usec"] == f["usec"] and got["reset_counter"] == 3
    for k in ("x", "y", "z", "roll", "pitch", "yaw"):
        assert got[k] == float(np.float32(f[k])), k
    assert got["covariance"] == [float(np.float32(v)) for v in f["covariance"]]
    assert link.counters["tx_vpe"] >= 1


def seq_gaps(sink: Sink) -> int:
    """Missing frames from the autopilot, from its sequence numbers."""
    seqs = [m["_seq"] for _, m in sink.messages() if m["_srcComponent"] == 1]
    return sum((b - a - 1) % 256 for a, b in zip(seqs, seqs[1:], strict=False))


JUNK = [bytes([0xFD, 0xFD, 200, 0, 0, 9, 1, 1, 30, 0, 0]) + bytes(range(40)),   # absurd length, real id
        bytes([0xFE, 30, 1, 2, 3]) + os.urandom(20),                           # a cut MAVLink 1 header
        os.urandom(64).replace(b"\xfd", b"\x00") + b"\xfd\x09",                 # noise ending in a start byte
        b"\x55" * 100]


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_link_with_emulator(transport: str) -> None:
    """Handshake, rates, content, VPE, garbage and a silent autopilot over one connection."""
    sink = Sink()
    if transport == "udp":
        link = MavlinkLink(link_config("udpin:127.0.0.1:0"), sink)
        link.start()
        emu = emulator(f"udpout:127.0.0.1:{link.local_address[1]}")  # type: ignore[index]
        emu.start()
    else:
        emu = emulator("tcpin:127.0.0.1:0")
        emu.start()
        link = MavlinkLink(link_config(f"tcp:127.0.0.1:{emu.local_port}"), sink)
        link.start()
    try:
        check_handshake(link, emu)
        check_rates(measure_rates(sink, 1.5), 1.5)
        check_content(sink)
        check_vpe_round_trip(link, emu)

        # Garbage before frames: each chunk is counted as one run of bad data; no real frame is lost.
        bad0, rx0 = link.counters["bad_data"], link.counters["rx_autopilot_messages"]
        for junk in JUNK:
            emu.inject_garbage(junk)
            time.sleep(0.06)
        wait_until(lambda: emu.counters["garbage_bytes_tx"] == sum(map(len, JUNK)), 2.0, "garbage sent")
        time.sleep(0.2)
        c = link.counters
        assert c["bad_data"] - bad0 == len(JUNK)
        assert c["rx_autopilot_messages"] - rx0 >= 10
        assert seq_gaps(sink) == 0

        # The autopilot goes silent for 2 s (> silence_timeout 0.8 s): loss counted, then recovery.
        acked0, set0 = c["intervals_acked"], emu.counters["intervals_set"]
        emu.silence(2.0)
        wait_until(lambda: link.counters["link_lost"] == 1, 3.0, "the link loss")
        assert not link.status["autopilot_seen"] and not any(link.status["streams_acked"].values())
        wait_until(lambda: link.counters["recoveries"] == 1 and settled(link), 5.0, "recovery")
        c = link.counters
        assert c["intervals_acked"] == acked0 + 3 and emu.counters["intervals_set"] == set0 + 3
        assert c["origin_confirmed"] == 2  # re-confirmed through REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN)
        if transport == "tcp":
            assert c["reconnects"] == 1 and emu.counters["connections"] == 2
        assert c["handler_errors"] == 0 and c["sink_errors"] == 0
    finally:
        emu.stop()
        time.sleep(0.1)
        link.stop()
    # Every byte the emulator wrote reached the sink, as written.
    e = emu.counters
    n_sink = sum(len(d) for _, d in sink.records)
    assert n_sink == e["bytes_tx"] + e["garbage_bytes_tx"] == link.counters["rx_bytes"]


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_link_as_listener_or_sender(transport: str) -> None:
    """The other direction: link udpout → emulator udpin, and emulator tcp → link tcpin; a stream the
    autopilot cannot give is refused (UNSUPPORTED) without holding up the others."""
    sink = Sink()
    streams = dict(STREAMS, GLOBAL_POSITION_INT=2.0)
    if transport == "udp":
        emu = emulator("udpin:127.0.0.1:0")
        emu.start()
        link = MavlinkLink(link_config(f"udpout:127.0.0.1:{emu.local_port}", streams_hz=streams, origin=None),
                           sink)
        link.start()
    else:
        link = MavlinkLink(link_config("tcpin:127.0.0.1:0", streams_hz=streams, origin=None), sink)
        assert not link.send_vision_position_estimate(vpe_fields())  # not started: nothing to send on
        link.start()
        assert not link.send_vision_position_estimate(vpe_fields())  # no client yet
        emu = emulator(f"tcp:127.0.0.1:{link.local_address[1]}")  # type: ignore[index]
        emu.start()
    try:
        wait_until(lambda: link.status["streams_refused"] == {"GLOBAL_POSITION_INT": 3}, 5.0, "the refusal")
        acked = lambda: link.status["streams_acked"]  # noqa: E731
        wait_until(lambda: all(v for k, v in acked().items() if k != "GLOBAL_POSITION_INT"), 3.0,
                   "the other streams acked")
        wait_until(lambda: len(emu.received_heartbeats) >= 1, 2.0, "a heartbeat at the emulator")
        assert link.counters["intervals_refused"] == 1 and emu.counters["intervals_unsupported"] == 1
        assert link.status["origin_confirmed"] is False and link.counters["origin_sent"] == 0
        check_vpe_round_trip(link, emu)
    finally:
        emu.stop()
        link.stop()


def vpe_fields() -> dict:
    return vision_position_estimate(usec=1, x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0,
                                    cov_xy_yaw=np.eye(3) * 0.01, var_z_m2=0.01, map_heading_rad=0.0)


def test_mavlink1_peer_is_accepted_and_counted() -> None:
    sink = Sink()
    link = MavlinkLink(link_config("udpin:127.0.0.1:0"), sink)
    link.start()
    emu = emulator(f"udpout:127.0.0.1:{link.local_address[1]}", mavlink1=True)  # type: ignore[index]
    emu.start()
    try:
        wait_until(lambda: settled(link), 5.0, "streams and origin over MAVLink 1")
        c = link.counters
        assert link.status["peer_mavlink_version"] == 1
        assert c["mavlink1_frames"] >= 5 and c["mavlink2_frames"] == 0 and c["bad_data"] == 0
        assert {m["_mavlink_version"] for _, m in sink.messages()} == {1}
        check_vpe_round_trip(link, emu)  # we still speak MAVLink 2; pymavlink takes both
    finally:
        emu.stop()
        link.stop()


def test_serial_link_over_a_pty_and_the_port_vanishing() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    sink = Sink()
    link = MavlinkLink(link_config(path, origin=None, streams_hz={"ATTITUDE": 10.0}), sink)
    link.start()
    os.close(slave)  # the link has its own descriptor
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = b""
    for _ in range(3):
        frames += mav.heartbeat_encode(12, 3, 81, 19, 3).pack(mav)
        mav.seq += 1
    os.write(master, frames)
    wait_until(lambda: link.status["target_system"] == 1, 3.0, "the autopilot heartbeat over the pty")
    assert b"".join(d for _, d in sink.records) == frames
    # The link writes its heartbeat and the interval request to the pty.
    parser = MavlinkBytes()
    got: list[dict] = []
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not any(m["mavpackettype"] == "COMMAND_LONG" for m in got):
        got += parser.feed(os.read(master, 4096))
    types = {m["mavpackettype"] for m in got}
    assert {"HEARTBEAT", "COMMAND_LONG"} <= types and all(m["_srcComponent"] == 197 for m in got)
    os.close(master)  # the port vanishes: counted and retried, never a crash
    wait_until(lambda: link.counters["connect_failures"] >= 1, 3.0, "re-open attempts")
    assert link.counters["disconnects"] >= 1 and link.counters["handler_errors"] == 0
    link.stop()


def test_bad_connections_raise_one_line_link_errors() -> None:
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    tport = taken.getsockname()[1]
    try:
        cases = [
            ("tcp:localhost", "HOST:PORT"),
            ("udpin:127.0.0.1:99999", "99999"),
            ("udpout:127.0.0.1:0", "port 0"),
            ("bogus", "bogus"),
            ("ws:127.0.0.1:80", "not supported"),
            ("tcp:no-such-host.invalid:5777", "no-such-host.invalid"),
            (f"udpin:127.0.0.1:{tport}", str(tport)),
            ("/dev/does-not-exist-xyz", "/dev/does-not-exist-xyz"),
        ]
        for conn, needle in cases:
            with pytest.raises(LinkError) as ei:
                MavlinkLink(LinkConfig(connection=conn), lambda t, d: None).start()
            msg = str(ei.value)
            assert "\n" not in msg and needle in msg, (conn, msg)
        for kw, needle in (({"source_system": 255}, "255"), ({"source_component": 1}, "source_component"),
                           ({"streams_hz": {"ATTITUDEX": 5.0}}, "ATTITUDEX"),
                           ({"streams_hz": {"ATTITUDE": 0.0}}, "ATTITUDE"),
                           ({"origin": (95.0, 0.0, 0.0)}, "origin"),
                           ({"retry_period_s": 0.0}, "retry_period_s")):
            with pytest.raises(LinkError, match=needle):
                LinkConfig(**kw)
        link = MavlinkLink(LinkConfig(connection="udpin:127.0.0.1:0"), lambda t, d: None)
        with pytest.raises(LinkError, match="do not match"):
            link.send_vision_position_estimate({"usec": 1, "x": 0.0})
    finally:
        taken.close()


def test_parse_connection_forms() -> None:
    assert parse_connection("tcp:127.0.0.1:5777").kind == "tcp"
    assert parse_connection("udp:0.0.0.0:14550").kind == "udpin"
    assert parse_connection("0.0.0.0:14550").kind == "udpin"
    ep = parse_connection("/dev/ttyACM0,921600")
    assert (ep.kind, ep.path, ep.baud) == ("serial", "/dev/ttyACM0", 921600)
    assert parse_connection("/dev/ttyACM0", 57600).baud == 57600


# --------------------------------------------------------------------------- the parser


def real_frames(n: int, version: int = 2) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for i in range(n):
        k = i % 4
        if k == 0:
            m = mav.attitude_encode(i, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
        elif k == 1:
            m = mav.scaled_imu2_encode(i, 1, 2, -1000, 3, 4, 5, 0, 0, 0, 0)
        elif k == 2:
            m = mav.heartbeat_encode(12, 3, 81, 19, 3)
        else:
            m = mav.vision_position_estimate_encode(i, 1.0, 2.0, 3.0, 0, 0, 0.5, [0.01] * 21, 0)
        out.append(m.pack(mav, force_mavlink1=version == 1))
        mav.seq = (mav.seq + 1) % 256
    return out


def junk_chunk(rng: np.random.Generator, real: list[bytes]) -> bytes:
    """PROTOCOLS §6's kinds of junk: noise, noise with start bytes, cut frames, bad CRCs, absurd lengths."""
    kind = int(rng.integers(5))
    if kind <= 1:
        b = bytearray(rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8).tobytes())
        if kind == 1:
            for j in rng.integers(0, len(b), 3):
                b[j] = 0xFD if rng.random() < 0.5 else 0xFE
        return bytes(b)
    f = real[int(rng.integers(len(real)))]
    if kind == 2:
        return f[: int(rng.integers(1, len(f)))]
    if kind == 3:
        return f[:-1] + bytes([f[-1] ^ 0x5A])
    return bytes([0xFD, 255, 0, 0, 7, 1, 1, 30, 0, 0]) + rng.integers(0, 256, 20, dtype=np.uint8).tobytes()


def decoded(frames: list[bytes]) -> list[dict]:
    p = MavlinkBytes()
    return [m for f in frames for m in p.feed(f)]


@pytest.mark.parametrize("version", [2, 1])
def test_resync_every_frame_survives_junk_before_it(version: int) -> None:
    # pymavlink 2.4.50's own parser keeps 60-75 of these 300 frames (PROTOCOLS §6 measured 68).
    rng = np.random.default_rng(11 + version)
    real = real_frames(300, version)
    pieces = [junk_chunk(rng, real) + f for f in real]
    stream = b"".join(pieces)
    frame_end = np.cumsum([len(x) for x in pieces])
    p = MavlinkBytes()
    out, read_of = [], []
    for k, i in enumerate(range(0, len(stream), 57)):
        got = p.feed(stream[i : i + 57])
        out += got
        read_of += [k] * len(got)
    assert out == decoded(real)  # all 300, in order, field for field
    # None is held back by the junk before it: each comes out of the read that completes it.
    assert read_of == [int((e - 1) // 57) for e in frame_end]
    c = p.counters
    assert c["messages"] == 300 and c["bad_data"] == 300 and c[f"mavlink{version}_frames"] == 300
    assert c["junk_bytes"] == len(stream) - sum(map(len, real)) and p.pending == 0


def test_feed_selected_frames_like_feed_and_decodes_only_what_is_asked() -> None:
    rng = np.random.default_rng(4)
    real = real_frames(200)
    stream = b"".join(junk_chunk(rng, real) + f for f in real)
    full, sel = MavlinkBytes(), MavlinkBytes()
    a = [m for i in range(0, len(stream), 41) for m in full.feed(stream[i : i + 41])]
    b = [m for i in range(0, len(stream), 41) for m in sel.feed_selected(stream[i : i + 41], {"HEARTBEAT"})]
    assert full.counters == sel.counters and len(a) == len(b) == 200
    for x, y in zip(a, b, strict=True):
        if x["mavpackettype"] == "HEARTBEAT":
            assert y == x
        else:
            keys = ("mavpackettype", "_srcSystem", "_srcComponent", "_seq", "_mavlink_version")
            assert y == {k: x[k] for k in keys}


@pytest.mark.parametrize("version", [2, 1])
def test_decoded_fields_are_pymavlinks_own(version: int) -> None:
    # Number-only messages are unpacked without pymavlink's message objects: the dicts must be
    # exactly its to_dict(), zero-truncated MAVLink 2 payloads (trailing zeros) included;
    # messages with arrays or strings go through pymavlink itself.
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mav.attitude_encode(7, -0.1, 0.2, -3.1, 0.0, 0.0, 0.0),
            mav.scaled_imu2_encode(9, -12, 3, -1000, 0, 0, 0, 0, 0, 0, 0),
            mav.raw_imu_encode(2**40, 1, -2, 3, 4, -5, 6, 7, 8, 9, 0, 0),
            mav.scaled_pressure2_encode(123, 1113.5, 0.0, 2150, 0),
            mav.vfr_hud_encode(0.5, 0.4, 270, 50, -1.25, 0.1),
            mav.ahrs2_encode(0.1, -0.2, 1.5, 0.0, 0, 0),
            mav.vision_position_estimate_encode(5, 1.0, 2.0, 3.0, 0, 0, 0.5, [0.01] * 21, 3),
            mav.statustext_encode(4, b"depth hold", 0, 0)]
    frames = [m.pack(mav, force_mavlink1=version == 1) for m in msgs]
    ours = MavlinkBytes().feed(b"".join(frames))
    ref = mavlink.MAVLink(None)
    theirs = [ref.parse_char(bytearray(f)).to_dict() for f in frames]
    assert len(ours) == len(theirs) == len(msgs)
    for a, b in zip(ours, theirs, strict=True):
        assert {k: v for k, v in a.items() if not k.startswith("_")} == b
        assert all(type(a[k]) is type(b[k]) for k in b)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 400), min_size=1, max_size=30), st.integers(0, 2**32 - 1))
def test_output_does_not_depend_on_how_the_stream_is_split(cuts: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    real = real_frames(40)
    stream = b"".join(junk_chunk(rng, real) + f for f in real)
    whole = MavlinkBytes().feed(stream)
    p, out, i = MavlinkBytes(), [], 0
    for k in cuts:
        out += p.feed(stream[i : i + k])
        i += k
    out += p.feed(stream[i:])
    assert out == whole == decoded(real)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise_and_are_accounted(data: bytes) -> None:
    p = MavlinkBytes()
    msgs = p.feed(data)
    c = p.counters
    assert c["bytes"] == len(data) and c["messages"] == len(msgs)
    assert c["junk_bytes"] + p.pending <= len(data)


def test_parser_counts_crc_unknown_and_signed_frames() -> None:
    (good,) = real_frames(1)
    bad = good[:-1] + bytes([good[-1] ^ 1])
    # Message id 0x053039 is not in the dialect.
    unknown = bytes([0xFD, 3, 0, 0, 0, 1, 1, 0x39, 0x30, 0x05, 1, 2, 3, 0, 0])
    p = MavlinkBytes()
    assert p.feed(bad + unknown + good) == decoded([good])
    c = p.counters
    assert c["crc_errors"] >= 1 and c["unknown_msgid"] >= 1 and c["bad_data"] == 1
    # A MAVLink 2 payload longer than our dialect knows (a newer extension field) is still taken.
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    m0 = mav.attitude_encode(1, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
    b = m0.pack(mav)
    payload = b[10:-2] + b"\x01\x02\x03\x04"
    head = bytes([0xFD, len(payload)]) + b[2:10]
    crc = x25crc(head[1:] + payload)
    crc.accumulate(bytes([m0.crc_extra]))
    (ext,) = p.feed(head + payload + struct.pack("<H", crc.crc))
    assert (ext["yaw"], ext["yawspeed"]) == (float(np.float32(0.3)), float(np.float32(0.03)))
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = signer.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(signer)
    (m,) = p.feed(signed)
    assert m["mavpackettype"] == "ATTITUDE" and p.counters["signed_frames"] == 1


# --------------------------------------------------------------------------- emulator models


@pytest.mark.parametrize("stream", ["attitude", "imu", "depth"])
def test_per_sample_models_reproduce_simulate_imu(stream: str) -> None:
    """imu.sim's per-sample functions (used by the emulator) are simulate_imu's models, bit for bit."""
    def kin(t_ns: int) -> Kinematics:
        s = t_ns * 1e-9
        return Kinematics(s, 2.0, 1.0 + 0.1 * s, 0.3 * s, 1.0, 0.0, 0.1, 0.0, 0.3, 0.02, -0.01)

    rates = {"attitude": (25.0, 0.0, 0.0), "imu": (0.0, 50.0, 0.0), "depth": (0.0, 0.0, 10.0)}[stream]
    cfg = ImuSimConfig(attitude_rate_hz=rates[0], imu_rate_hz=rates[1], depth_rate_hz=rates[2], jitter_s=0.0,
                       map_heading_rad=0.5)
    samples = simulate_imu(kin, 0, 2_000_000_000, cfg, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    rng.uniform(0.0, 1.0)  # the stream's random phase
    mine: list[Any]
    if stream == "depth":
        noise = rng.normal(0.0, 1.0, len(samples))
        mine = [depth_sample_at(kin(s.t_ns), s.t_ns, cfg, float(noise[i])) for i, s in enumerate(samples)]
    else:
        noise = rng.normal(0.0, 1.0, (len(samples), 6))
        f: Callable[..., Any] = attitude_sample_at if stream == "attitude" else imu_sample_at
        mine = [f(kin(s.t_ns), s.t_ns, cfg, noise[i]) for i, s in enumerate(samples)]
    assert len(samples) > 15
    for a, b in zip(samples, mine, strict=True):
        if isinstance(a, ImuSample):
            assert a.t_ns == b.t_ns and np.array_equal(a.accel_mps2, b.accel_mps2)
            assert np.array_equal(a.gyro_rad_s, b.gyro_rad_s)
        else:
            assert a == b
