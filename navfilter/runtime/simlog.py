"""Simulated runs written as navfilter logs, with their ground truth (no sockets, no clock).

A :class:`~navfilter.runtime.vehiclesim.SimulatedRun` is turned into the bytes the devices would
have sent — each ping as a Ping360 ``device_data`` frame (src device 2, as the device sends it),
each autopilot sample as its MAVLink 2 message from system 1 component 1 — stamped with the sample's
time, and fed to the :class:`~navfilter.runtime.navigator.Navigator` exactly as the live loop does,
with the same recorder hooks and send schedule (on the data's clock). The log therefore replays like
a live one, and carries ``/truth/pose`` (every ``truth_period_s``) for scoring. These are the
bundled demo logs and what ``navfilter tune`` learns on.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # the MAVLink 2 dialect, explicitly

from imu.sim import to_mavlink_dict
from navfilter.runtime.emulate import run_config_table
from navfilter.runtime.live import RecordingHooks, run_metadata
from navfilter.runtime.navigator import Navigator, SendSchedule, Source
from navfilter.runtime.recorder import Recorder
from navfilter.runtime.runconfig import RunConfig, parse_run_config
from navfilter.runtime.vehiclesim import SimulatedRun, VehicleScenario, get_scenario, simulate_run
from sonar.messages import DeviceData
from sonar.ping import Ping

__all__ = ["raw_chunks", "sim_config", "write_sim_log"]

PING360_SRC_DEVICE = 2
"""The Ping360 sends src_device_id 2 (docs/brping-notes.md)."""


def raw_chunks(run: SimulatedRun) -> Iterator[tuple[Source, int, bytes]]:
    """``(source, t_ns, bytes)`` of every event of ``run``, in time order."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    for ev in run.events:
        if isinstance(ev, Ping):
            msg = DeviceData(ev.mode, ev.gain_setting, ev.angle_grad, ev.transmit_duration_us,
                             ev.sample_period_ticks, ev.transmit_frequency_khz, ev.n_samples,
                             ev.intensities.tobytes())
            yield "sonar", ev.t_ns, msg.encode(src=PING360_SRC_DEVICE)
        else:
            d = to_mavlink_dict(ev)
            name = d.pop("mavpackettype")
            m = getattr(mav, f"{name.lower()}_encode")(**d)
            yield "mavlink", ev.t_ns, m.pack(mav)


def sim_config(scenario: VehicleScenario, overrides: Mapping[tuple[str, str], Any] | None = None
               ) -> RunConfig:
    """The run config matching ``scenario`` (as ``navfilter sim --write-config``), plus overrides."""
    table: dict[str, dict[str, Any]] = run_config_table(scenario, sonar_device="sim", mavlink="sim")
    for (s, k), v in (overrides or {}).items():
        table.setdefault(s, {})[k] = v
    return parse_run_config(table)


def write_sim_log(path: str | Path, scenario: str | VehicleScenario, seed: int, *,
                  duration_s: float | None = None, overrides: Mapping[tuple[str, str], Any] | None = None,
                  truth_period_s: float = 0.1) -> Path:
    """Simulate ``scenario`` for ``seed`` and write it as a log at ``path`` (module docstring)."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    run = simulate_run(sc, seed, duration_s=duration_s)
    cfg = sim_config(sc, overrides)
    out = Path(path)
    tmp = out.with_name(out.name + ".part")
    rec = Recorder(tmp, config_toml=cfg.to_toml(), overwrite=True,
                   metadata={**run_metadata(cfg, "simulation"), "scenario": sc.name, "seed": str(seed)})
    hooks = RecordingHooks(rec, cfg)
    nav = Navigator(cfg, on_event=hooks.event, on_output=hooks.output, on_features=hooks.features)
    schedule = SendSchedule(cfg.output.rate_hz)
    truth_ns = round(truth_period_s * 1e9)
    next_truth = run.t0_ns
    try:
        rec.map(cfg.pool, run.t0_ns)
        for source, t_ns, data in raw_chunks(run):
            while next_truth <= t_ns:
                k = run.truth.kinematics(next_truth)
                rec.truth(next_truth, k.x_m, k.y_m, _wrap(k.yaw_rad), k.z_m)
                next_truth += truth_ns
            rec.raw(source, t_ns, data)
            fed = nav.feed(source, t_ns, data)
            if schedule.due(t_ns, after_ping=bool(fed.pings)):
                fields = nav.vision_position_estimate(t_ns)
                if fields is not None:
                    rec.vpe(t_ns, fields)
            rec.maybe_flush(t_ns)
        rec.event(run.t1_ns, "counters", {"navigator": nav.counters})
        rec.close()
    except BaseException:
        rec.close()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, out)
    return out


def _wrap(a_rad: float) -> float:
    return math.remainder(a_rad, 2.0 * math.pi)
