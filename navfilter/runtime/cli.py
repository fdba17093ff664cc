"""``navfilter`` command line: ``navfilter fix`` prints a single-shot fix in the paper's Table 2."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

from navfilter.runtime.config import ConfigError, pool_map_from, read_toml, sonar_mount_from
from navfilter.runtime.fixreport import Pose2, format_table2, run_both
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
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ConfigError, UsageError, SonarError, OSError) as e:
        print(f"navfilter: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
