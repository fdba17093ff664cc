"""A tuning run on simulated logs, checked on logs it was not tuned on.

Simulates training logs (lawnmower seeds 10 to 13, figure-eight seed 6, rotated-map seed 7) and
hold-out logs (lawnmower seeds 20 to 22, figure-eight seed 5, rotated-map seed 8), ``--duration``
(120 s) each, once into ``$TMPDIR/navfilter-tune-demo``, then runs

    navfilter tune TRAIN... --trials N --workers K --seed S --out DIR --holdout HOLD...

and prints its output: the trial table, then default vs best RMSE with the margin on the training
and on the hold-out logs.

    .venv/bin/python bench/tune_demo.py [--trials 30] [--workers 2] [--seed 0] [--out tune-demo]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from navfilter.runtime.cli import main as navfilter
from navfilter.runtime.simlog import write_sim_log

TRAIN = [*(("lawnmower", s) for s in range(10, 14)), ("figure-eight", 6), ("rotated-map", 7)]
HOLDOUT = [*(("lawnmower", s) for s in range(20, 23)), ("figure-eight", 5), ("rotated-map", 8)]


def make(runs: list[tuple[str, int]], duration_s: float) -> list[str]:
    d = Path(tempfile.gettempdir()) / "navfilter-tune-demo"
    d.mkdir(exist_ok=True)
    out = []
    for scenario, seed in runs:
        p = d / f"{scenario}-{seed}-{duration_s:g}s.mcap"
        if not p.exists():
            write_sim_log(p, scenario, seed, duration_s=duration_s)
        out.append(str(p))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--out", default="tune-demo")
    ap.add_argument("--params", help="search space (default: the built-in one of the logs' filter)")
    args = ap.parse_args()
    train, hold = make(TRAIN, args.duration), make(HOLDOUT, args.duration)
    argv = ["tune", *train, "--trials", str(args.trials), "--workers", str(args.workers), "--seed",
            str(args.seed), "--out", args.out, "--holdout", *hold]
    if args.params:
        argv += ["--params", args.params]
    print("navfilter " + " ".join(argv), flush=True)
    return navfilter(argv)


if __name__ == "__main__":
    sys.exit(main())
