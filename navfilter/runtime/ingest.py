"""Raw link bytes → pipeline events, the same way live and in replay.

The live loop records every chunk of bytes as read from the sonar and the autopilot, with its
receipt time, and hands the same chunk to these decoders; replay feeds the recorded chunks to fresh
decoders in the recorded order. Both therefore see the same events with the same ``t_ns``, which
is what makes replay bit-exact.

Times: a ping gets the receipt time of the chunk that completed its frame; an autopilot sample the
receipt time of its message (the autopilot's ``time_boot_ms`` is another clock: PROTOCOLS.md §2.2).
Only the autopilot's own messages (component 1 of the system that sends them) become samples;
anything else (a ground station's, our own echoes on a shared link) is counted and dropped.
"""

from __future__ import annotations

from collections.abc import Collection

from imu.decode import DecoderConfig, MavlinkDecoder, Sample
from imu.link import MavlinkBytes
from sonar.errors import SonarError
from sonar.messages import PING_MESSAGE_IDS, decode, to_ping
from sonar.ping import Ping
from sonar.protocol import PacketParser

AUTOPILOT_COMPONENT = 1
"""MAV_COMP_ID_AUTOPILOT1: the component whose ATTITUDE, IMU and pressure we use."""


class SonarIngest:
    """Ping360 bytes → :class:`~sonar.ping.Ping` s (empty profiles and other replies counted)."""

    def __init__(self) -> None:
        self.parser = PacketParser()
        self.pings = 0
        self.other_messages = 0
        self.bad_messages = 0
        self.empty_pings = 0

    def feed(self, t_ns: int, data: bytes) -> list[Ping]:
        out: list[Ping] = []
        for pkt in self.parser.feed(data):
            if pkt.message_id not in PING_MESSAGE_IDS:
                self.other_messages += 1
                continue
            try:
                msg = decode(pkt)
                ping = to_ping(msg, t_ns)  # type: ignore[arg-type]  # a profile message by its id
            except SonarError:
                self.bad_messages += 1
                continue
            if ping.n_samples == 0:
                self.empty_pings += 1
                continue
            self.pings += 1
            out.append(ping)
        return out

    @property
    def counters(self) -> dict[str, int]:
        p = self.parser
        return {"pings": self.pings, "other_messages": self.other_messages,
                "bad_messages": self.bad_messages, "empty_pings": self.empty_pings,
                "checksum_errors": p.checksum_errors, "garbage_bytes": p.garbage_bytes,
                "oversize_frames": p.oversize_frames}


class MavlinkIngest:
    """MAVLink bytes → attitude, IMU and depth samples of the autopilot.

    ``accept``: the message types used (one stream of each kind: see ``imu.decode``).
    """

    def __init__(self, accept: Collection[str], *, surface_pressure_hpa: float = 1013.25,
                 water_density_kg_m3: float = 997.0) -> None:
        self.frames = MavlinkBytes()
        self.decoder = MavlinkDecoder(DecoderConfig(
            surface_pressure_hpa=surface_pressure_hpa, water_density_kg_m3=water_density_kg_m3,
            accept=frozenset(accept)))
        self.from_others = 0
        self.ignored = 0
        self.samples = 0

    def feed(self, t_ns: int, data: bytes) -> list[Sample]:
        out: list[Sample] = []
        # Only the used streams are decoded (pymavlink's decode is most of the parsing cost).
        for msg in self.frames.feed_selected(data, self.decoder.config.accept):
            if msg.get("_srcComponent") != AUTOPILOT_COMPONENT:
                self.from_others += 1
                continue
            s = self.decoder.decode(msg, t_ns)
            if s is None:
                self.ignored += 1
                continue
            self.samples += 1
            out.append(s)
        return out

    @property
    def counters(self) -> dict[str, int]:
        d = self.decoder
        return {"samples": self.samples, "from_others": self.from_others, "ignored": self.ignored,
                "nonfinite": d.rejected_nonfinite, "malformed": d.malformed,
                **{f"frames_{k}": v for k, v in self.frames.counters.items()}}
