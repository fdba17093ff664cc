"""``navfilter`` command line.

``navfilter fix`` prints a single-shot fix in the paper's Table 2; ``navfilter run`` is the onboard
process (:mod:`navfilter.runtime.live`); ``navfilter sim`` emulates a vehicle (Ping360 and
autopilot) to run it against (:mod:`navfilter.runtime.emulate`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from imu.errors import ImuError
from navfilter.runtime.config import ConfigError, pool_map_from, read_toml, sonar_mount_from
from navfilter.runtime.fixreport import Pose2, format_table2, run_both
from navfilter.runtime.logfile import LogError
from navfilter.runtime.replay import ReplayError
from navfilter.runtime.scenarios import SCENARIOS
from sonar.errors import SonarError
from sonar.geometry import SonarMount
from sonar.poolmap import PoolMap
from sonar.scan import Scan, ScanAssembler


class UsageError(Exception):
    """Bad command-line input; printed as one line."""


def _scan_from_bin(path: str, index: int | None) -> tuple[Scan, str]:
    from sonar.pingviewer import read_pingviewer  # I/O: imported only when a log is read

    log = read_pingviewer(path)
    scans = list(ScanAssembler().feed_all(log.pings()))
    if not scans:
        raise UsageError(f"{path}: no scan could be assembled from {len(log.records)} records")
    if index is None:  # the first full turn, else the widest sweep
        turns = [i for i, s in enumerate(scans) if s.kind == "turn"]
        index = turns[0] if turns else max(range(len(scans)), key=lambda i: scans[i].angular_span_grad())
    if not 0 <= index < len(scans):
        raise UsageError(f"--scan-index {index} is out of range: {path} has {len(scans)} scans")
    s = scans[index]
    note = (f"{path}: scan {index} of {len(scans)} ({s.kind}, {s.n_pings} pings, "
            f"{s.angular_span_grad()} grad)")
    if log.truncated:
        note += f" — truncated log: {log.message}"
    return s, note


def cmd_fix(args: argparse.Namespace) -> int:
    truth: Pose2 | None = None
    mount = SonarMount()
    pool: PoolMap | None = None
    if args.map:
        cfg = read_toml(args.map)
        if "map" not in cfg:
            raise ConfigError(f"{args.map}: no [map] table")
        pool = pool_map_from(cfg["map"])
        if "sonar" in cfg:
            mount = sonar_mount_from(cfg["sonar"])
    if args.bin:
        scan, note = _scan_from_bin(args.bin, args.scan_index)
        if pool is None:
            raise UsageError("a Ping Viewer log needs --map FILE.toml with a [map] polygon")
    else:
        sc = SCENARIOS[args.scenario]
        pool = pool or sc.pool
        mount, truth = sc.mount, sc.truth
        scan = sc.scan(args.seed)
        note = f"simulated scenario {sc.name!r}, seed {args.seed}"
    heading = math.radians(args.heading_deg) if args.heading_deg is not None else (
        truth.yaw_rad if truth else 0.0)
    outcomes = run_both(scan, mount, pool, heading, truth)
    print(format_table2(pool, outcomes, truth, f"Table 2. Actual and Estimated Values — {note}"))
    return 0 if any(o.vehicle is not None for o in outcomes) else 3


def cmd_run(args: argparse.Namespace) -> int:
    from navfilter.runtime import live  # I/O: links and recorder only when running
    from navfilter.runtime.runconfig import load_run_config

    overrides = _overrides(args)
    flags = {("mavlink", "connection"): args.mavlink, ("sonar", "device"): args.sonar,
             ("sonar", "baudrate"): args.baud}
    overrides.update({k: v for k, v in flags.items() if v is not None})
    if args.record is not None:
        if args.record == "off":
            overrides[("record", "enabled")] = False
        else:
            overrides[("record", "path")] = args.record
    cfg = load_run_config(args.config, overrides)
    return live.run(cfg, duration_s=args.duration)


def _overrides(args: argparse.Namespace) -> dict[tuple[str, str], Any]:
    from navfilter.runtime.runconfig import parse_set

    out: dict[tuple[str, str], Any] = {}
    for a in args.set or ():
        s, k, v = parse_set(a)
        out[(s, k)] = v
    if getattr(args, "filter", None) is not None:
        out[("filter", "type")] = args.filter
    return out


def cmd_replay(args: argparse.Namespace) -> int:
    from navfilter.runtime.replay import decode_process_pays, replay

    out = args.out
    if out is None:
        stem = Path(args.log).name.removesuffix(".mcap")
        out = str(Path(args.report or Path(args.log).parent) / f"{stem}-replay.mcap")
    if args.report:
        Path(args.report).mkdir(parents=True, exist_ok=True)
    r = replay(args.log, config_path=args.config, overrides=_overrides(args),
               log_out=None if out == "off" else out, progress=not args.quiet,
               decode_process=decode_process_pays())
    print(r.summary())
    if args.report:
        from navfilter.runtime.report import write_report

        page = write_report(r, args.report)
        print(f"report: {page}")
    return 0


def cmd_simulate_log(args: argparse.Namespace) -> int:
    from navfilter.runtime.simlog import write_sim_log

    try:
        path = write_sim_log(args.out, args.scenario, args.seed, duration_s=args.duration,
                             overrides=_overrides(args))
    except KeyError as e:
        raise UsageError(str(e.args[0])) from None
    size_mb = Path(path).stat().st_size / 1e6
    print(f"wrote {path} ({size_mb:.1f} MB): scenario {args.scenario}, seed {args.seed}")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from navfilter.runtime import emulate  # I/O: emulators only when simulating
    from navfilter.runtime.vehiclesim import get_scenario

    if args.sonar_pty is None and args.sonar_udp is None:
        raise UsageError("give --sonar-pty PATH and/or --sonar-udp HOST:PORT")
    udp = None
    if args.sonar_udp is not None:
        host, _, port = args.sonar_udp.rpartition(":")
        if not host or not port.isdigit():
            raise UsageError(f"--sonar-udp must be HOST:PORT, got {args.sonar_udp!r}")
        udp = (host, int(port))
    try:
        scenario = get_scenario(args.scenario)
        faults = emulate.Fault.parse(args.faults or "")
    except KeyError as e:
        raise UsageError(str(e.args[0])) from None
    except ValueError as e:
        raise UsageError(f"--faults: {e}") from None
    if args.ping_interval_s is not None:
        scenario = dataclasses.replace(scenario, sonar=dataclasses.replace(
            scenario.sonar, ping_interval_s=args.ping_interval_s))
    score = emulate.simulate(
        scenario, args.seed, mavlink=args.mavlink, duration_s=args.duration,
        pty_link=args.sonar_pty, udp=udp, results=Path(args.results) if args.results else None,
        write_config=Path(args.write_config) if args.write_config else None,
        config_mavlink=args.config_mavlink, mavlink1=args.mavlink1, faults=faults)
    print(f"received {score.n} VISION_POSITION_ESTIMATE: horizontal RMSE {score.rmse_m:.3f} m, "
          f"p95 {score.p95_m:.3f} m, max {score.max_m:.3f} m, yaw RMSE {score.yaw_rmse_deg:.2f}°, "
          f"first at {score.first_s} s, {score.rate_hz:.1f} Hz, largest gap {score.max_gap_s:.2f} s")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from navfilter.runtime.tune import TuneError, tune  # optuna and Dask only when tuning

    try:
        r = tune(args.logs, trials=args.trials, workers=args.workers, scheduler=args.scheduler,
                 space=args.params, out_dir=args.out, seed=args.seed, holdout=args.holdout or (),
                 fixed=_overrides(args), in_flight=args.in_flight, objective=args.objective)
    except TuneError as e:
        raise UsageError(str(e)) from None
    print(r.summary())
    print(f"results in {r.out_dir}: trials.csv, tune.png, best.toml, summary.json "
          f"({r.wall_s:.1f} s, of which trials {r.trials_wall_s:.1f} s)")
    return 0


def cmd_import_pingviewer(args: argparse.Namespace) -> int:
    """A Ping Viewer recording → a navfilter log (sonar only), optionally with its report."""
    from navfilter.runtime.pvimport import import_pingviewer  # I/O: only when importing

    summary = import_pingviewer(args.bin, args.out, config_path=args.config)
    print(summary.line())
    if args.report:
        from navfilter.runtime.report import ReportError, write_report_for_log

        try:
            print(f"report: {write_report_for_log(summary.out, args.report)}")
        except ReportError as e:
            raise UsageError(str(e)) from None
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="navfilter", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fix", help="single-shot fix of one scan, both extractors, as the paper's Table 2")
    src = f.add_mutually_exclusive_group()
    src.add_argument("--bin", metavar="FILE", help="a Ping Viewer .bin recording")
    src.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper",
                     help="a simulated scenario (default: the paper's set-up)")
    f.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    f.add_argument("--map", metavar="FILE", help="TOML with a [map] polygon (and optional [sonar] mount)")
    f.add_argument("--scan-index", type=int, help="which scan of a .bin (default: first full turn)")
    f.add_argument("--heading-deg", type=float,
                   help="vehicle heading relative to the map (deg); default: the scenario's, or 0")
    f.set_defaults(func=cmd_fix)

    r = sub.add_parser("run", help="the onboard process: Ping360 + autopilot links, filter, "
                                   "VISION_POSITION_ESTIMATE, MCAP log")
    r.add_argument("--config", metavar="FILE", required=True,
                   help="run config (TOML; every key: navfilter/data/example-run.toml)")
    r.add_argument("--mavlink", metavar="CONN", help="override mavlink.connection (pymavlink string)")
    r.add_argument("--sonar", metavar="DEVICE", help="override sonar.device (serial path or udp:HOST:PORT)")
    r.add_argument("--baud", type=int, help="override sonar.baudrate")
    r.add_argument("--record", metavar="FILE|off", help="log to FILE (default under record.dir), or off")
    r.add_argument("--filter", choices=("ekf", "pf"), help="override filter.type")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override any key")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: a signal)")
    r.set_defaults(func=cmd_run)

    rp = sub.add_parser("replay", help="re-run the pipeline on a log's raw bytes; compare; report")
    rp.add_argument("log", metavar="LOG.mcap")
    rp.add_argument("--config", metavar="FILE", help="replay with this config instead of the recorded one")
    rp.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override any key")
    rp.add_argument("--filter", choices=("ekf", "pf"), help="override filter.type")
    rp.add_argument("--out", metavar="FILE|off", help="the new log (default LOG-replay.mcap beside the "
                                                      "report or the log), or off")
    rp.add_argument("--report", metavar="DIR", help="write PNG plots and an HTML page there")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    rp.set_defaults(func=cmd_replay)

    pv = sub.add_parser("import-pingviewer", help="convert a Ping Viewer .bin recording into a navfilter "
                                                  "log (sonar only)")
    pv.add_argument("bin", metavar="FILE.bin")
    pv.add_argument("--out", metavar="LOG.mcap", help="the log to write (default FILE.mcap in the current "
                                                      "directory)")
    pv.add_argument("--config", metavar="FILE", help="run config with the pool's [map] and the [sonar] "
                                                     "mount (default: a placeholder map)")
    pv.add_argument("--report", metavar="DIR", help="also write the log's report (sonar turns, both "
                                                    "extractors) there")
    pv.set_defaults(func=cmd_import_pingviewer)

    sl = sub.add_parser("simulate-log", help="a simulated run written as a log with its ground truth")
    sl.add_argument("--scenario", default="lawnmower", help="vehicle scenario (default lawnmower)")
    sl.add_argument("--seed", type=int, default=0)
    sl.add_argument("--duration", type=float, metavar="S", help="seconds (default: the scenario's)")
    sl.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override any run-config key")
    sl.add_argument("--filter", choices=("ekf", "pf"), help="override filter.type")
    sl.add_argument("--out", required=True, metavar="LOG.mcap")
    sl.set_defaults(func=cmd_simulate_log)

    e = sub.add_parser("sim", help="emulate a vehicle (Ping360 and ArduSub) driven by a scenario")
    e.add_argument("--scenario", default="lawnmower", help="vehicle scenario (default lawnmower)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--mavlink", default="udpout:127.0.0.1:14550",
                   help="the autopilot's end (default udpout:127.0.0.1:14550)")
    e.add_argument("--mavlink1", action="store_true", help="speak MAVLink 1 only")
    e.add_argument("--sonar-pty", metavar="PATH", help="serve the Ping360 on a pty linked at PATH")
    e.add_argument("--sonar-udp", metavar="HOST:PORT", help="serve the Ping360 over UDP (port 0: any)")
    e.add_argument("--duration", type=float, default=120.0, metavar="S")
    e.add_argument("--results", metavar="FILE", help="write the received estimates and their errors (JSON)")
    e.add_argument("--write-config", metavar="FILE", help="write a matching run config for navfilter run")
    e.add_argument("--config-mavlink", metavar="CONN",
                   help="mavlink.connection written to the config (default: the peer of --mavlink)")
    e.add_argument("--faults", metavar="SPEC", help="scheduled faults, e.g. unplug@20+5,silence@30+10,"
                                                    "garbage-sonar@15+3,garbage-mavlink@16+3")
    e.add_argument("--ping-interval-s", type=float, metavar="S",
                   help="time per ping (default: the device's, from range and step)")
    e.set_defaults(func=cmd_sim)

    t = sub.add_parser("tune", help="search [filter] parameters on logs (optuna), trials in parallel (Dask)")
    t.add_argument("logs", nargs="+", metavar="LOG.mcap", help="logs to tune on (RMSE vs their ground truth)")
    t.add_argument("--trials", type=int, required=True, metavar="N", help="number of trials")
    t.add_argument("--workers", type=int, metavar="K",
                   help="local Dask cluster of K worker processes (default: one per CPU)")
    t.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="use an existing Dask cluster; its workers must see the logs at the same paths")
    t.add_argument("--params", metavar="FILE|ekf|pf",
                   help="search space: a TOML file or a built-in one (default: the logs' filter type)")
    t.add_argument("--out", metavar="DIR", default="tune-out",
                   help="trials.csv, tune.png, best.toml, summary.json (default tune-out)")
    t.add_argument("--seed", type=int, default=0, help="seed of the TPE sampler (default 0)")
    t.add_argument("--holdout", nargs="+", metavar="LOG.mcap", help="logs to check the best config on")
    t.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="a fixed override for every trial (e.g. filter.type=pf)")
    t.add_argument("--in-flight", type=int, metavar="W",
                   help="trials asked and not yet told (default max(4, 2 x worker threads))")
    t.add_argument("--objective", choices=("auto", "rmse", "nis"), default="auto",
                   help="rmse vs ground truth, nis consistency, or auto (rmse when every log has truth)")
    t.set_defaults(func=cmd_tune)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except (ConfigError, UsageError, SonarError, ImuError, OSError, ReplayError, LogError) as e:
        print(f"navfilter: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
