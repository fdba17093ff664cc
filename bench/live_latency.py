"""Latency, CPU and memory of ``navfilter run`` against the emulated vehicle (``navfilter sim``).

Each case runs the two processes for ``--duration`` seconds (default 120) of the lawnmower, the
autopilot over loopback UDP and the Ping360 over UDP, and measures from outside:

* latency, from the run's own log: for every VISION_POSITION_ESTIMATE sent (``/mavlink/vpe_sent``,
  log time = send time), the time since the last sonar chunk that completed a ping
  (``/raw/sonar``, log time = receipt); and, for every ping, the time to the next estimate sent;
* CPU: user + system time of the run process (``/proc/PID/stat``) over the steady part (from 10 s
  after its start to the end), as a fraction of one core;
* peak RSS: ``VmHWM`` of ``/proc/PID/status`` just before it is stopped.

Cases: the scenario's ping rate (15 m range, 2 grad steps: 51 ms per ping) and the Ping360's
highest rate (27 ms per ping, measured by Blue Robotics at 2 m: PROTOCOLS.md §1.4) forced on the
same 15 m scan, so that the filter sees walls. Goals (issue 4): CPU ≤ 10 % of one core, RSS ≤
200 MB, p99 latency ≤ 20 ms.

    .venv/bin/python bench/live_latency.py [--duration 120]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from navfilter.runtime.ingest import SonarIngest
from navfilter.runtime.logfile import LogFile

NAVFILTER = [sys.executable, "-m", "navfilter.runtime.cli"]
TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_case(duration_s: float, ping_interval_s: float | None, work: Path) -> dict[str, float]:
    port = free_udp_port()
    cfg, log = work / "run.toml", work / "run.mcap"
    sim_cmd = [*NAVFILTER, "sim", "--scenario", "lawnmower", "--seed", "0",
               "--mavlink", f"udpout:127.0.0.1:{port}", "--sonar-udp", "127.0.0.1:0",
               "--duration", str(duration_s + 5), "--write-config", str(cfg),
               "--config-mavlink", f"udpin:127.0.0.1:{port}"]
    if ping_interval_s is not None:
        sim_cmd += ["--ping-interval-s", str(ping_interval_s)]
    sim = subprocess.Popen(sim_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not cfg.exists():
        time.sleep(0.1)
    run = subprocess.Popen([*NAVFILTER, "run", "--config", str(cfg), "--record", str(log)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_start = time.monotonic()
    time.sleep(10.0)
    c0, t0 = cpu_s(run.pid), time.monotonic()
    while time.monotonic() - t_start < duration_s:
        time.sleep(0.5)
    c1, t1 = cpu_s(run.pid), time.monotonic()
    rss = peak_rss_mb(run.pid)
    run.send_signal(signal.SIGTERM)
    run.wait(30)
    sim.wait(60)

    ping_t, vpe_t = [], []
    ingest = SonarIngest()
    with LogFile.open(log) as lf:
        for m in lf.messages(["/raw/sonar", "/mavlink/vpe_sent"]):
            if m.topic == "/mavlink/vpe_sent":
                vpe_t.append(m.log_time_ns)
            elif ingest.feed(m.log_time_ns, m.data):
                ping_t.append(m.log_time_ns)
    pings, vpes = np.array(ping_t), np.array(vpe_t)
    i = np.searchsorted(pings, vpes, side="right") - 1
    since_ping_ms = (vpes[i >= 0] - pings[i[i >= 0]]) / 1e6
    fixed = pings[(pings > vpes[0]) & (pings < vpes[-1])]  # while estimates are being sent
    to_next_ms = (vpes[np.searchsorted(vpes, fixed, side="left")] - fixed) / 1e6
    return {"pings_per_s": pings.size / ((pings[-1] - pings[0]) / 1e9),
            "vpe_per_s": vpes.size / ((vpes[-1] - vpes[0]) / 1e9),
            "lat_median_ms": float(np.median(since_ping_ms)),
            "lat_p99_ms": float(np.percentile(since_ping_ms, 99)),
            "next_median_ms": float(np.median(to_next_ms)),
            "next_p99_ms": float(np.percentile(to_next_ms, 99)),
            "cpu_core": (c1 - c0) / (t1 - t0), "rss_mb": rss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds per case (default 120)")
    args = ap.parse_args()
    cases = {"scenario rate (51 ms/ping)": None, "highest rate (27 ms/ping)": 0.027}
    rows = {}
    for name, interval in cases.items():
        with tempfile.TemporaryDirectory() as d:
            rows[name] = run_case(args.duration, interval, Path(d))
            print(f"{name}: {rows[name]}", flush=True)
    print(f"\n{'':28}" + "".join(f"{n:>28}" for n in rows))
    labels = [("pings_per_s", "pings received /s", "{:.1f}"), ("vpe_per_s", "VPE sent /s", "{:.1f}"),
              ("lat_median_ms", "last ping → VPE median ms", "{:.2f}"),
              ("lat_p99_ms", "last ping → VPE p99 ms (≤ 20)", "{:.2f}"),
              ("next_median_ms", "ping → next VPE median ms", "{:.1f}"),
              ("next_p99_ms", "ping → next VPE p99 ms", "{:.1f}"),
              ("cpu_core", "CPU, fraction of a core (≤ 0.10)", "{:.3f}"),
              ("rss_mb", "peak RSS MB (≤ 200)", "{:.0f}")]
    for key, label, fmt in labels:
        print(f"{label:<34}" + "".join(f"{fmt.format(r[key]):>22}" for r in rows.values()))
    a, b = rows.values()
    print(f"\nratio highest/scenario rate: CPU {b['cpu_core'] / a['cpu_core']:.2f}×, "
          f"p99 latency {b['lat_p99_ms'] / a['lat_p99_ms']:.2f}×")


if __name__ == "__main__":
    main()
