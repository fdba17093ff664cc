"""``navfilter sim``: an emulated vehicle to run ``navfilter run`` against, without hardware.

A Ping360 emulator (over a pseudo-terminal and/or UDP) and an ArduSub-like autopilot (over any
pymavlink connection) are driven by one simulated scenario (:mod:`navfilter.runtime.vehiclesim`):
the truth at wall-clock time ``t`` is the scenario's trajectory at ``t − t₀`` (``t₀``: when the
emulators start). The autopilot keeps every VISION_POSITION_ESTIMATE it receives; at the end the
command scores them against the truth at their arrival time (north-aligned NED, the map rotated by
its heading, as the estimates are sent) and writes the figures as JSON.

``--write-config FILE`` writes a run config for ``navfilter run`` that matches the scenario (map,
mount, range, step, links): the emulators follow the protocols, so the same config with a real
device path works on a vehicle.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from imu.emulator import AutopilotEmulator
from imu.encode import matrix_from_urt, ned_from_map
from navfilter.fusion.metrics import error_stats
from navfilter.runtime.vehiclesim import VehicleScenario
from sonar.emulator import Ping360Emulator

log = logging.getLogger(__name__)
NS = 1_000_000_000


@dataclass(frozen=True)
class VpeScore:
    """VISION_POSITION_ESTIMATEs received against the truth at their arrival."""

    n: int
    rmse_m: float
    p95_m: float
    max_m: float
    yaw_rmse_deg: float
    first_s: float | None
    rate_hz: float
    max_gap_s: float
    valid_covariance: bool
    resets: int

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def score_vpe(received: list[tuple[int, dict[str, Any]]], scenario: VehicleScenario, t0_ns: int,
              t_end_ns: int) -> tuple[VpeScore, list[dict[str, float]]]:
    """Horizontal error of each estimate against the truth at its arrival time."""
    rows: list[dict[str, float]] = []
    h = scenario.map_heading_rad
    for t_rx, f in received:
        k = scenario.trajectory.kinematics(t_rx - t0_ns)
        north, east, yaw = ned_from_map(k.x_m, k.y_m, k.yaw_rad, h)
        dyaw = math.degrees(math.remainder(f["yaw"] - yaw, 2 * math.pi))
        rows.append({"t_s": (t_rx - t0_ns) / NS, "x": f["x"], "y": f["y"], "yaw": f["yaw"],
                     "truth_x": north, "truth_y": east, "truth_yaw": yaw,
                     "error_m": math.hypot(f["x"] - north, f["y"] - east), "yaw_error_deg": dyaw,
                     "sigma_m": math.sqrt(max(f["covariance"][0], f["covariance"][6])),
                     "reset_counter": f.get("reset_counter", 0)})
    if not rows:
        return VpeScore(0, math.nan, math.nan, math.nan, math.nan, None, 0.0, math.inf, False, 0), rows
    st = error_stats([(r["x"], r["y"]) for r in rows], [(r["truth_x"], r["truth_y"]) for r in rows],
                     [r["yaw"] for r in rows], [r["truth_yaw"] for r in rows])
    t = np.array([r["t_s"] for r in rows])
    tail = (t_end_ns - t0_ns) / NS - t[-1]
    gaps = np.diff(np.concatenate([t, [t[-1] + tail]]))
    span = t[-1] - t[0]
    ok_cov = all(_valid_covariance(f.get("covariance")) for _, f in received)
    return VpeScore(
        n=len(rows), rmse_m=st.rmse_m, p95_m=st.p95_m, max_m=st.max_m, yaw_rmse_deg=st.yaw_rmse_deg,
        first_s=float(t[0]), rate_hz=float((len(rows) - 1) / span) if span > 0 else 0.0,
        max_gap_s=float(gaps.max()), valid_covariance=ok_cov,
        resets=len({r["reset_counter"] for r in rows}) - 1,
    ), rows


def _valid_covariance(cov: Any) -> bool:
    """21 finite floats whose 6×6 matrix (URT) is symmetric positive definite."""
    if cov is None or len(cov) != 21 or not all(math.isfinite(c) for c in cov):
        return False
    return bool(np.all(np.linalg.eigvalsh(matrix_from_urt(cov)) > 0))


FAULTS = ("unplug", "silence", "garbage-sonar", "garbage-mavlink")


@dataclass(frozen=True)
class Fault:
    """A scheduled fault: ``kind`` at ``at_s`` (s after the start) for ``for_s`` seconds.

    ``unplug``: the Ping360's port vanishes (pty removed, UDP unanswered), then comes back;
    ``silence``: the autopilot sends nothing at all; ``garbage-sonar`` / ``garbage-mavlink``: junk
    bytes (random, plus a fake frame start with an absurd length) before the next frame, ``for_s``
    times in a row.
    """

    kind: str
    at_s: float
    for_s: float

    @staticmethod
    def parse(spec: str) -> tuple[Fault, ...]:
        """``"unplug@20+5,silence@30+10,garbage-sonar@15+3"`` → faults (ValueError naming the bad one)."""
        out = []
        for item in filter(None, (x.strip() for x in spec.split(","))):
            kind, _, when = item.partition("@")
            at, _, dur = when.partition("+")
            try:
                f = Fault(kind, float(at), float(dur or 1.0))
            except ValueError:
                raise ValueError(f"bad fault {item!r}: expected KIND@START_S+DURATION_S") from None
            if kind not in FAULTS or not (f.at_s >= 0 and f.for_s > 0):
                raise ValueError(f"bad fault {item!r}: kinds are {', '.join(FAULTS)}")
            out.append(f)
        return tuple(sorted(out, key=lambda f: f.at_s))


def _junk(rng: np.random.Generator, prefix: bytes) -> bytes:
    """Random bytes with a fake frame start claiming a huge payload (parsers must resync)."""
    return prefix + bytes(rng.integers(0, 256, 200, dtype=np.uint8))


def run_config_table(scenario: VehicleScenario, *, sonar_device: str, mavlink: str) -> dict[str, Any]:
    """A ``navfilter run`` config table matching ``scenario``."""
    m = scenario.mount
    return {
        "map": {"polygon": scenario.pool.polygon_m.tolist(),
                "obstacles": [s.tolist() for s in scenario.pool.obstacles_m],
                "heading_deg": math.degrees(scenario.map_heading_rad)},
        "sonar": {"device": sonar_device, "range_m": scenario.sonar.range_m,
                  "step_grad": scenario.sonar.step_grad, "mount_yaw_deg": m.mount_yaw_deg,
                  "clockwise": m.clockwise, "mount_xyz_m": list(m.mount_xyz_m),
                  "speed_of_sound_m_s": scenario.sonar.speed_of_sound_m_s,
                  **({"sector_grad": list(scenario.sector_grad)} if scenario.sector_grad else {})},
        "mavlink": {"connection": mavlink},
    }


class EmulatedVehicle:
    """Both emulators on one clock and one scenario."""

    def __init__(self, scenario: VehicleScenario, seed: int, *, mavlink: str, mavlink1: bool = False
                 ) -> None:
        self.scenario = scenario
        self.t0_ns = time.monotonic_ns()
        ss_imu, ss_sonar, ss_bias = np.random.SeedSequence(seed).spawn(3)
        imu = scenario.imu_config
        if scenario.random_biases:
            imu = imu.with_random_biases(np.random.default_rng(ss_bias))
        traj = scenario.trajectory
        t0 = self.t0_ns
        self.autopilot = AutopilotEmulator(lambda t: traj.kinematics(t - t0), imu=imu,
                                           rng=np.random.default_rng(ss_imu), connection=mavlink,
                                           mavlink1=mavlink1)
        self.sonar = Ping360Emulator(scenario.pool, lambda t: traj.pose(t - t0), sim=scenario.sonar,
                                     mount=scenario.mount, rng=np.random.default_rng(ss_sonar))

    def start(self, *, pty_link: str | None = None, udp: tuple[str, int] | None = None) -> int | None:
        """Start the emulators; returns the sonar's UDP port when asked for one."""
        port = None
        if pty_link is not None:
            self.sonar.serve_pty(pty_link)
        if udp is not None:
            port = self.sonar.serve_udp(*udp)
        self.autopilot.start()
        return port

    def close(self) -> None:
        self.autopilot.stop()
        self.sonar.close()


def simulate(scenario: VehicleScenario, seed: int, *, mavlink: str, duration_s: float,
             pty_link: str | None, udp: tuple[str, int] | None, results: Path | None,
             write_config: Path | None, config_mavlink: str | None, mavlink1: bool = False,
             faults: tuple[Fault, ...] = (), stop: threading.Event | None = None) -> VpeScore:
    """``navfilter sim``: run the emulated vehicle for ``duration_s`` and score what it received."""
    veh = EmulatedVehicle(scenario, seed, mavlink=mavlink, mavlink1=mavlink1)
    port = veh.start(pty_link=pty_link, udp=udp)
    try:
        if write_config is not None:
            device = pty_link if pty_link is not None else f"udp:{udp[0] if udp else '127.0.0.1'}:{port}"
            table = run_config_table(scenario, sonar_device=device,
                                     mavlink=config_mavlink or _peer_of(mavlink))
            tmp = write_config.with_suffix(".tmp")
            tmp.write_text(tomli_w.dumps(table))
            tmp.replace(write_config)  # appears whole: a waiting test never reads half a file
        log.info("emulated vehicle up: scenario %s seed %d, sonar %s, autopilot %s", scenario.name,
                 seed, pty_link or f"udp port {port}", mavlink)
        end = veh.t0_ns + round(duration_s * NS)
        stop = stop or threading.Event()
        pending = list(faults)
        replug_at: float | None = None
        junk_rng = np.random.default_rng(seed + 1)
        while not stop.is_set() and time.monotonic_ns() < end:
            now_s = (time.monotonic_ns() - veh.t0_ns) / NS
            if replug_at is not None and now_s >= replug_at:
                veh.sonar.replug()
                replug_at = None
                log.info("fault over: sonar plugged back at %.1f s", now_s)
            while pending and pending[0].at_s <= now_s:
                f = pending.pop(0)
                log.info("fault: %s at %.1f s for %.1f s", f.kind, now_s, f.for_s)
                if f.kind == "unplug":
                    veh.sonar.unplug()
                    replug_at = now_s + f.for_s
                elif f.kind == "silence":
                    veh.autopilot.silence(f.for_s)
                else:
                    prefix = b"BR\xff\xff" if f.kind == "garbage-sonar" else b"\xfd\xff\x00\x00"
                    target = veh.sonar if f.kind == "garbage-sonar" else veh.autopilot
                    for _ in range(max(1, round(f.for_s))):
                        target.inject_garbage(_junk(junk_rng, prefix))
            stop.wait(0.1)
        t_end = time.monotonic_ns()
    finally:
        veh.close()
    score, rows = score_vpe(veh.autopilot.received_vpe, scenario, veh.t0_ns, t_end)
    if results is not None:
        results.write_text(json.dumps({"scenario": scenario.name, "seed": seed, "score": score.as_dict(),
                                       "faults": [vars(f) for f in faults],
                                       "autopilot": veh.autopilot.counters, "sonar": veh.sonar.counters,
                                       "vpe": rows}, indent=1))
    return score


def _peer_of(connection: str) -> str:
    """The connection string the other end uses: udpout:H:P ↔ udpin:H:P, tcpin:H:P → tcp:H:P."""
    kind, _, addr = connection.partition(":")
    return {"udpout": "udpin", "udpin": "udpout", "tcpin": "tcp", "tcp": "tcpin"}.get(kind, kind) + ":" + addr
