"""``navfilter tune`` on 1 and on 2 local Dask workers: wall time and the speed-up ratio.

The same logs, trials, seed and ``in_flight`` for both, so both evaluate exactly the same trials
(checked: the parameters and objective values must be identical; tune tells trials in order, so
its trials do not depend on the number of workers). Each run is timed twice: the whole call (local
cluster start-up, log checks, baseline, trials) and the trial phase alone. Repeats alternate the
order (1, 2 / 2, 1 / ...) so that a change in the machine's load does not favour one side; the
medians are printed, with the load average, since the machine is shared. Per run it also prints
the replays' summed wall time (divided by the trial phase: how many ran at once) and summed CPU
time: replays that take more wall than CPU time were waiting for a core that others held.

    .venv/bin/python bench/tune_speed.py [--trials 12] [--repeats 3] [--logs A.mcap B.mcap]

Without ``--logs`` it simulates two 40 s lawnmower runs (seeds 30, 31) once into
``$TMPDIR/navfilter-bench-tune``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from navfilter.runtime.simlog import write_sim_log
from navfilter.runtime.tune import TuneResult, tune


def bench_logs(duration_s: float) -> list[Path]:
    d = Path(tempfile.gettempdir()) / "navfilter-bench-tune"
    d.mkdir(exist_ok=True)
    out = []
    for seed in (30, 31):
        p = d / f"lawnmower-{seed}-{duration_s:g}s.mcap"
        if not p.exists():
            write_sim_log(p, "lawnmower", seed, duration_s=duration_s)
        out.append(p)
    return out


def signature(r: TuneResult) -> list[tuple[int, tuple[tuple[str, object], ...], float]]:
    return [(row.number, tuple(sorted(row.params.items())), row.value) for row in r.rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="+", type=Path, help="logs to tune on (default: two simulated)")
    ap.add_argument("--duration", type=float, default=40.0, help="simulated log length (s)")
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--in-flight", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logs = args.logs or bench_logs(args.duration)
    print(f"navfilter tune speed: {len(logs)} logs ({', '.join(p.name for p in logs)}), {args.trials} "
          f"trials, {args.in_flight} in flight, seed {args.seed}; {os.cpu_count()} CPUs, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    total: dict[int, list[float]] = {1: [], 2: []}
    phase: dict[int, list[float]] = {1: [], 2: []}
    sigs: dict[int, object] = {}
    for rep in range(args.repeats):
        for w in ((1, 2) if rep % 2 == 0 else (2, 1)):
            t0 = time.perf_counter()
            r = tune(logs, trials=args.trials, workers=w, in_flight=args.in_flight, seed=args.seed, echo=None)
            wall = time.perf_counter() - t0
            total[w].append(wall)
            phase[w].append(r.trials_wall_s)
            sig = signature(r)
            if sigs.setdefault(w, sig) != sig or sigs.get(3 - w, sig) != sig:
                raise SystemExit("the trials differ between runs: tune is not deterministic here")
            busy = sum(s.wall_s for row in r.rows for s in row.scores)
            cpu = sum(s.cpu_s for row in r.rows for s in row.scores)
            print(f"repeat {rep + 1}, {w} worker{'s' if w > 1 else ' '}: whole run {wall:6.1f} s, trials "
                  f"{r.trials_wall_s:6.1f} s; replays {busy:6.1f} s wall ({busy / r.trials_wall_s:.2f} at "
                  f"once), {cpu:6.1f} s CPU; load average {os.getloadavg()[0]:.2f}", flush=True)
    m1, m2 = statistics.median(total[1]), statistics.median(total[2])
    p1, p2 = statistics.median(phase[1]), statistics.median(phase[2])
    print(f"identical trials with 1 and 2 workers: yes ({args.trials} trials, same parameters and values)")
    print(f"median whole run:   1 worker {m1:6.1f} s, 2 workers {m2:6.1f} s, speed-up {m1 / m2:.2f}×")
    print(f"median trial phase: 1 worker {p1:6.1f} s, 2 workers {p2:6.1f} s, speed-up {p1 / p2:.2f}×")


if __name__ == "__main__":
    main()
