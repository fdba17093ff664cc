"""Replay speed as a multiple of real time, EKF and particle filter, on a 10-minute log.

The log is a simulated lawnmower (``navfilter simulate-log``, cached under ``out/bench/``): 600 s of
Ping360 frames and MAVLink bytes. Each filter replays it from the raw bytes (decoding included, no
new log written), in one process and with the decoding in a second process (``decode_process``,
what ``navfilter replay`` does on two cores or more), the two alternated ``--repeats`` times; the
medians give the speeds, with the CPU time of this process and of the decoding process (the larger
sets the pace on two free cores). Goals (issue 5): EKF ≥ 300×, PF (5 000 particles) ≥ 30×, for
``navfilter replay`` as it runs here. A profile of the EKF replay's top functions follows, to show
where the time goes.

    .venv/bin/python bench/replay_speed.py [--minutes 10] [--repeats 5]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import statistics
import time
from pathlib import Path

from navfilter.runtime.replay import Accuracy, decode_process_pays, replay
from navfilter.runtime.simlog import write_sim_log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--particles", type=int, default=5000)
    args = ap.parse_args()
    path = Path("out/bench") / f"lawnmower-{args.minutes:g}min.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        write_sim_log(path, "lawnmower", 0, duration_s=args.minutes * 60.0)
        print(f"wrote {path} in {time.perf_counter() - t:.0f} s")
    cases = {"EKF": {}, f"PF {args.particles}": {("filter", "type"): "pf",
                                                  ("filter", "particles"): args.particles}}
    print(f"{'filter':<10}{'decoding':>16}{'log s':>8}{'wall s (median)':>18}{'× real time':>14}"
          f"{'RMSE m':>9}{'p95 m':>8}{'CPU s':>10}{'CPU s 2nd':>10}")
    speeds: dict[tuple[str, bool], float] = {}
    for name, ov in cases.items():
        walls: dict[bool, list[float]] = {False: [], True: []}
        cpus: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
        r = None
        for _ in range(args.repeats if name == "EKF" else 1):
            for elsewhere in (False, True):
                c0, t = os.times(), time.perf_counter()
                r = replay(path, overrides=ov, decode_process=elsewhere)
                walls[elsewhere].append(time.perf_counter() - t)
                c1 = os.times()
                cpus[elsewhere].append((c1.user + c1.system - c0.user - c0.system,
                                        c1.children_user + c1.children_system
                                        - c0.children_user - c0.children_system))
        assert r is not None
        acc = Accuracy.of(r.replayed, r.truth, skip_s=10.0) if r.truth is not None else None
        for elsewhere, w in walls.items():
            wall = statistics.median(w)
            speeds[name, elsewhere] = r.log_span_s / wall
            cpu_main = statistics.median(c[0] for c in cpus[elsewhere])
            cpu_child = statistics.median(c[1] for c in cpus[elsewhere])
            print(f"{name:<10}{'second process' if elsewhere else 'one process':>16}"
                  f"{r.log_span_s:>8.0f}{wall:>18.2f}{speeds[name, elsewhere]:>14.1f}"
                  f"{acc.rmse_m if acc else float('nan'):>9.3f}{acc.p95_m if acc else float('nan'):>8.3f}"
                  f"{cpu_main:>10.2f}{cpu_child:>10.2f}")
    # The goals are for `navfilter replay` as it runs here: a second process on 2+ cores.
    cli = decode_process_pays()
    ekf = speeds["EKF", cli]
    pf = speeds[f"PF {args.particles}", cli]
    print(f"second process / one process: EKF {speeds['EKF', True] / speeds['EKF', False]:.2f}×; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"goals: EKF ≥ 300× ({'met' if ekf >= 300 else 'NOT met'}: {ekf:.0f}×), "
          f"PF ≥ 30× ({'met' if pf >= 30 else 'NOT met'}: {pf:.0f}×)")
    prof = cProfile.Profile()
    prof.enable()
    replay(path)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(12)
    print("\nEKF replay profile (top 12 by own time):")
    print("\n".join(out.getvalue().splitlines()[6:]))


if __name__ == "__main__":
    main()
