"""Median run times of the robust extractor's stages on simulated paper set-up turns.

Per-ping detection (``detect_ping``, as pings arrive live), per-turn vectorised detection
(``detect_scan``), per-turn feature extraction from detections (``extract_features``, goal ≤ 3 ms
for a 400-ping turn) and the single-shot pose fix (``pose_fix``).

    .venv/bin/python bench/lines_timing.py [--seeds 5] [--repeats 20]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from sonar.geometry import SonarMount
from sonar.lines import LineConfig, detect_ping, detect_scan, extract_features, pose_fix
from sonar.poolmap import PoolMap
from sonar.sim import SonarSimConfig, SonarSimulator, static_trajectory

GOAL_EXTRACT_MS = 3.0


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    pool, mount, cfg = PoolMap.rectangle(25, 7), SonarMount(), LineConfig()
    ping_ms, scan_ms, ext_ms, fix_ms = [], [], [], []
    for seed in range(a.seeds):
        sim = SonarSimulator(pool, SonarSimConfig(range_m=5.0), mount,
                             rng=np.random.default_rng(seed))
        scan = sim.turn(static_trajectory(21.0, 3.0, 0.0))
        ranges = scan.ranges_m()
        rows = scan.intensities

        def per_ping(rows: np.ndarray = rows, ranges: np.ndarray = ranges) -> None:
            for k in range(0, rows.shape[0], 10):
                detect_ping(rows[k], ranges, cfg)

        ping_ms.append(median_ms(per_ping, a.repeats) / len(range(0, rows.shape[0], 10)))
        scan_ms.append(median_ms(lambda scan=scan: detect_scan(scan, cfg), a.repeats))
        det = detect_scan(scan, cfg)
        ext_ms.append(median_ms(
            lambda scan=scan, det=det: extract_features(scan, mount, cfg, detections=det),
            a.repeats))
        ext = extract_features(scan, mount, cfg, detections=det)
        fix_ms.append(median_ms(lambda ext=ext: pose_fix(ext, pool, yaw_prior_rad=0.0), a.repeats))
    print(f"{a.seeds} simulated paper set-up turns (400 pings × 1200 samples), "
          f"median of {a.repeats} runs each:")
    print(f"  detect_ping       {1e3 * np.median(ping_ms):8.1f} µs per ping")
    print(f"  detect_scan       {np.median(scan_ms):8.2f} ms per turn")
    e = float(np.median(ext_ms))
    print(f"  extract_features  {e:8.2f} ms per turn (goal ≤ {GOAL_EXTRACT_MS} ms: "
          f"{'met' if e <= GOAL_EXTRACT_MS else 'NOT met'})")
    print(f"  pose_fix          {np.median(fix_ms):8.2f} ms per turn")


if __name__ == "__main__":
    main()
