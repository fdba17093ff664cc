"""The paper's Table 2 over many simulated seeds: the paper's pipeline vs the robust extractor.

Set-up of the paper's Section 4: 25 × 7 m pool, vehicle still at (21, 3), yaw 0, range 5 m,
400 pings of 1 grad × 1200 samples. Every seed is one simulated turn; both pipelines get the same
scan. Printed: set values, mean estimates, mean and 95th-percentile absolute errors per axis of the
two corners the paper reported and of the vehicle position, how often each was found, and the ratio
of the paper's p95 error to the robust one.

    .venv/bin/python bench/table2.py [--seeds 50] [--scenario paper] [--workers 2]
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from navfilter.runtime.fixreport import corner_name, corners_in_r, run_both
from navfilter.runtime.scenarios import SCENARIOS

GOAL_P95_M = 0.05
GOAL_RATIO = 5.0


def one_seed(args: tuple[str, int, bool, float]) -> dict[str, dict[str, np.ndarray]]:
    """Estimates of one seed: {pipeline: {column: (2,) array or nan}}."""
    name, seed, hover, compass_sigma_deg = args
    sc = SCENARIOS[name]
    scan = sc.scan(seed, hover)
    # The heading both pipelines get: the autopilot's compass, off by a random error if asked.
    heading = sc.truth.yaw_rad + math.radians(
        compass_sigma_deg * np.random.default_rng([seed, 1]).standard_normal())
    out = {}
    for o in run_both(scan, sc.mount, sc.pool, heading, sc.truth):
        cols = {str(i): v for i, v in o.corners_r_m.items()}
        cols["auv"] = o.vehicle.xy_m if o.vehicle else np.full(2, np.nan)
        out[o.pipeline] = cols
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--scenario", default="paper", choices=sorted(SCENARIOS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--hover", action="store_true",
                    help="vehicle wanders 5 cm / 1° RMS during the turn instead of being still")
    ap.add_argument("--compass-sigma-deg", type=float, default=0.0,
                    help="random error of the heading given to both pipelines (default 0: exact)")
    a = ap.parse_args()
    sc = SCENARIOS[a.scenario]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        results = list(ex.map(one_seed, [(a.scenario, s, a.hover, a.compass_sigma_deg)
                                          for s in range(a.seeds)]))
    elapsed = time.perf_counter() - t0

    expected = corners_in_r(sc.pool, sc.truth)
    # The columns the paper reported: the two corners nearest the vehicle (top and bottom right).
    corner_ids = sorted(sorted(expected, key=lambda i: float(np.hypot(*expected[i])))[:2],
                        key=lambda i: -float(expected[i][1]))
    cols = [str(i) for i in corner_ids] + ["auv"]
    truth = {str(i): expected[i] for i in corner_ids} | {"auv": sc.truth.xy_m}
    names = [corner_name(sc.pool, i) for i in corner_ids] + ["AUV position"]
    w = 18

    def line(label: str, axis: str, values: list[str]) -> str:
        return f"{label:<34}{axis:<6}" + "".join(f"{v:>{w}}" for v in values)

    print(f"Table 2 over {a.seeds} seeds — scenario {a.scenario!r}: pool "
          f"{np.ptp(sc.pool.polygon_m[:, 0]):g} × {np.ptp(sc.pool.polygon_m[:, 1]):g} m, vehicle "
          f"({sc.truth.x_m:g}, {sc.truth.y_m:g}), yaw {math.degrees(sc.truth.yaw_rad):g}°, "
          f"range {sc.sim.range_m:g} m, 400 grad × 1200 samples")
    heading = f"compass error σ = {a.compass_sigma_deg:g}°" if a.compass_sigma_deg else "exact"
    print(f"vehicle {'hovering (5 cm, 1° RMS wander)' if a.hover else 'still'}; heading given to "
          f"both pipelines: {heading}")
    print()
    print(line("", "Coord", names))
    for ax, axis in enumerate("xy"):
        print(line("Set Values" if ax == 0 else "", axis, [f"{truth[c][ax]:.3f}" for c in cols]))
    p95: dict[str, dict[str, np.ndarray]] = {}
    for pipe in ("paper", "robust"):
        est = {c: np.array([r[pipe].get(c, np.full(2, np.nan)) for r in results]) for c in cols}
        err = {c: np.abs(est[c] - truth[c]) for c in cols}
        found = {c: int(np.sum(np.all(np.isfinite(est[c]), axis=1))) for c in cols}
        p95[pipe] = {c: np.array([np.nanpercentile(err[c][:, k], 95) if found[c] else np.nan
                                  for k in (0, 1)]) for c in cols}
        print()
        for ax, axis in enumerate("xy"):
            print(line(f"Estimated Values, mean ({pipe})" if ax == 0 else "", axis,
                       [f"{np.nanmean(est[c][:, ax]):.3f}" if found[c] else "—" for c in cols]))
        for ax, axis in enumerate("xy"):
            print(line(f"Absolute Error, mean ({pipe})" if ax == 0 else "", axis,
                       [f"{np.nanmean(err[c][:, ax]):.3f}" if found[c] else "—" for c in cols]))
        for ax, axis in enumerate("xy"):
            print(line(f"Absolute Error, p95 ({pipe})" if ax == 0 else "", axis,
                       [f"{p95[pipe][c][ax]:.3f}" for c in cols]))
        for ax, axis in enumerate("xy"):
            print(line(f"Error Percent, mean ({pipe})" if ax == 0 else "", axis,
                       [f"{100 * np.nanmean(err[c][:, ax]) / abs(truth[c][ax]):.2f}%"
                        if found[c] else "—" for c in cols]))
        print(line(f"Found ({pipe})", "", [f"{found[c]}/{a.seeds}" for c in cols]))
    print()
    ratio = {c: p95["paper"][c] / p95["robust"][c] for c in cols}
    for ax, axis in enumerate("xy"):
        print(line("Ratio p95 paper / robust" if ax == 0 else "", axis,
                   [f"{ratio[c][ax]:.1f}×" for c in cols]))
    auv = p95["robust"]["auv"]
    print()
    print(f"robust AUV p95 error: x {auv[0]:.4f} m, y {auv[1]:.4f} m (goal ≤ {GOAL_P95_M} m per axis): "
          f"{'met' if np.all(auv <= GOAL_P95_M) else 'NOT met'}")
    r = ratio["auv"]
    print(f"paper/robust AUV p95 ratio: x {r[0]:.1f}×, y {r[1]:.1f}× (goal ≥ {GOAL_RATIO}×): "
          f"{'met' if np.all(r >= GOAL_RATIO) else 'NOT met'}")
    print(f"{a.seeds} seeds in {elapsed:.1f} s with {a.workers} workers")


if __name__ == "__main__":
    main()
