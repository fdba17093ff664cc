"""Sonar processing speed, the paper's pipeline and the robust extractor side by side in one run.

Two figures per pipeline, medians over repeated runs on simulated scans of the paper's set-up
(400 pings × 1200 samples):

- per ping (1200 samples): the work that can run as each ping arrives — the paper's Steps 3 and 5
  (threshold, coordinates) on one ping; the robust extractor's noise-adaptive echo detection;
- per turn: feature extraction once the turn is complete — the paper's Steps 6–8 and position
  (K-means, merging, edges, corners, map matching) on the points of Steps 3–5; the robust line
  fit, corners and pose fix on the per-ping detections;
- and the whole turn from raw intensities (both parts together), for completeness.

The machine is shared and noisy: read the ratios, which are measured in the same run.

    .venv/bin/python bench/sonar_speed.py [--seeds 5] [--repeats 20]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

from navfilter.runtime.scenarios import SCENARIOS
from sonar import lines, paper
from sonar.scan import Scan

GOAL_TURN_MS = 3.0


def median_s(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(scan: Scan, repeats: int) -> dict[str, float]:
    """Median seconds of each stage on one scan."""
    sc = SCENARIOS["paper"]
    yaw = sc.truth.yaw_rad
    pcfg, lcfg = paper.PaperConfig(), lines.LineConfig()
    ranges = scan.ranges_m()
    k = 0  # a beam facing the right wall
    one_ping = Scan(scan.t_ns[k:k + 1], scan.angle_grad[k:k + 1], scan.intensities[k:k + 1],
                    scan.sample_period_ticks, scan.transmit_duration_us)
    body, ping_index = paper.paper_points(scan, sc.mount, pcfg)
    det = lines.detect_scan(scan, lcfg)

    def robust_extract() -> None:
        lines.extract_features(scan, sc.mount, lcfg, detections=det)

    def robust_turn() -> None:
        ext = lines.extract_features(scan, sc.mount, lcfg, detections=det)
        lines.pose_fix(ext, sc.pool, yaw_prior_rad=yaw)

    def robust_all() -> None:
        ext = lines.extract_features(scan, sc.mount, lcfg)
        lines.pose_fix(ext, sc.pool, yaw_prior_rad=yaw)

    return {
        "paper_ping": median_s(lambda: paper.paper_points(one_ping, sc.mount, pcfg), repeats * 20),
        "robust_ping": median_s(lambda: lines.detect_ping(scan.intensities[k], ranges, lcfg),
                                repeats * 20),
        "paper_turn": median_s(
            lambda: paper.paper_features(scan, body, ping_index, sc.pool, yaw, pcfg), repeats),
        "robust_turn": median_s(robust_turn, repeats),
        "robust_extract": median_s(robust_extract, repeats),
        "paper_all": median_s(
            lambda: paper.run_paper_pipeline(scan, sc.mount, sc.pool, yaw, pcfg), repeats),
        "robust_all": median_s(robust_all, repeats),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    per_seed = [measure(SCENARIOS["paper"].scan(seed), a.repeats) for seed in range(a.seeds)]
    med = {k: statistics.median(m[k] for m in per_seed) for k in per_seed[0]}
    print(f"Sonar processing speed — paper set-up, {a.seeds} simulated turns × {a.repeats} repeats, "
          f"medians")
    print(f"{'':<42}{'paper':>12}{'robust':>12}{'paper/robust':>14}")
    for label, key, unit, scale in (
        ("per ping, 1200 samples", "ping", "µs", 1e6),
        ("per turn, feature extraction + fix", "turn", "ms", 1e3),
        ("whole turn from raw intensities", "all", "ms", 1e3),
    ):
        p, r = med[f"paper_{key}"] * scale, med[f"robust_{key}"] * scale
        print(f"{label + ' (' + unit + ')':<42}{p:>12.3f}{r:>12.3f}{p / r:>13.1f}×")
    print(f"{'  robust: walls + corners alone (ms)':<42}{'':>12}{med['robust_extract'] * 1e3:>12.3f}")
    t = med["robust_turn"] * 1e3
    print(f"robust per-turn extraction + fix {t:.2f} ms (goal ≤ {GOAL_TURN_MS} ms): "
          f"{'met' if t <= GOAL_TURN_MS else 'NOT met'}; faster than the paper's pipeline: "
          f"{'yes' if med['robust_turn'] < med['paper_turn'] else 'no'}")


if __name__ == "__main__":
    main()
