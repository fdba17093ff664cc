"""Particle-filter speed: likelihood field build and lookup, and the PF update cycle.

Figures (medians over repeats, the shared machine is noisy: compare within one run):

- the likelihood field's grid for the 25 × 7 m pool and the L-shaped pool at 5 cm: exact
  vectorised node distances (what ``LikelihoodField`` uses) against a rasterised map with
  ``scipy.ndimage.distance_transform_edt``: build time and distance error at random points;
- ``LikelihoodField.log_likelihood`` alone, N particles × 200 points, bilinear and nearest;
- the PF cycle ``predict`` + ``update_echoes`` (~200 echo points ray-cast from the paper's pose
  (21, 3, 0) in the 25 × 7 m pool, 2 cm range noise) at 2 000 and 10 000 particles, on a
  converged cloud: with progressive correction (default) and single-stage (``max_stages=1``);
  also ``predict`` alone and a wall-line ``update``.

``--blas-threads 1`` limits BLAS to one thread (threadpoolctl) for comparison: the PF keeps its
matrix products below OpenBLAS's multithreading threshold, because on a shared 2-core machine
the spinning worker threads slowed the update several-fold; both settings should now agree.

    .venv/bin/python bench/pf_speed.py [--repeats 20] [--blas-threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import time
from collections.abc import Callable
from functools import partial

import numpy as np
from scipy import ndimage

from navfilter.core.likelihood import LikelihoodField, segment_distance_m
from navfilter.core.measurement import Measurement, WallLine
from navfilter.core.motion import ImuDrivenPlanar, MotionInput
from navfilter.core.pf import ParticleEstimator
from sonar.poolmap import PoolMap

L_POOL = PoolMap.from_points([[0, 0], [10, 0], [10, 4], [4, 4], [4, 8], [0, 8]])
RECT = PoolMap.rectangle(25, 7)
TRUTH = np.array([21.0, 3.0, 0.0])
N_POINTS = 200


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def echo_points(rng: np.random.Generator, sigma_m: float = 0.02) -> np.ndarray:
    """About 200 body-frame echo points: one per grad of a turn, those within 5 m, subsampled."""
    b = np.arange(400) * (2 * math.pi / 400) - math.pi
    r, _, _ = RECT.raycast(TRUTH[:2], b + TRUTH[2], 5.0)
    ok = np.isfinite(r)
    r = r[ok] + sigma_m * rng.standard_normal(int(ok.sum()))
    pts = np.c_[r * np.cos(b[ok]), r * np.sin(b[ok])]
    return pts[np.linspace(0, len(pts) - 1, N_POINTS).round().astype(int)]


def edt_distance_m(pool: PoolMap, f: LikelihoodField) -> np.ndarray:
    """The alternative: walls rasterised on ``f``'s nodes (¼-cell steps), then the Euclidean
    distance transform of the free nodes (m)."""
    h = f.resolution_m
    free = np.ones(f.shape, dtype=bool)
    for a, b in pool.segments_m:
        k = int(np.ceil(np.hypot(*(b - a)) / (h / 4))) + 1
        q = a + np.linspace(0, 1, k)[:, None] * (b - a)
        ij = np.round((q - f.origin_m) / h).astype(int)
        free[ij[:, 0], ij[:, 1]] = False
    return np.asarray(ndimage.distance_transform_edt(free)) * h


def field_build(repeats: int) -> None:
    print("Likelihood-field grid, 5 cm: exact node distances vs rasterised EDT")
    print(f"{'pool':<6} {'nodes':>8} {'exact ms':>9} {'EDT ms':>7} | {'max err mm (exact/EDT)':>22}"
          f" {'p99 near walls mm':>18}")
    for name, pool in (("25x7", RECT), ("L", L_POOL)):
        t0 = time.perf_counter()
        f = LikelihoodField(pool, resolution_m=0.05)
        exact_ms = 1e3 * (time.perf_counter() - t0)
        edt_ms = median_ms(partial(edt_distance_m, pool, f), max(3, repeats // 4))
        d_edt = edt_distance_m(pool, f)
        rng = np.random.default_rng(0)
        lo = pool.segments_m.reshape(-1, 2).min(axis=0) - 0.5
        hi = pool.segments_m.reshape(-1, 2).max(axis=0) + 0.5
        p = rng.uniform(lo, hi, size=(20000, 2))
        exact = segment_distance_m(p, pool.segments_m).min(axis=1)
        e1 = np.abs(f.distance_m(p) - exact)
        ij = np.round((p - f.origin_m) / f.resolution_m).astype(int)
        e2 = np.abs(d_edt[ij[:, 0], ij[:, 1]] - exact)
        near = exact < 0.3
        q1, q2 = (1e3 * float(np.quantile(e[near], 0.99)) for e in (e1, e2))
        print(f"{name:<6} {f.shape[0] * f.shape[1]:>8} {exact_ms:>9.1f} {edt_ms:>7.1f} |"
              f" {1e3 * e1.max():>10.1f} / {1e3 * e2.max():>8.1f} {q1:>8.1f} / {q2:>6.1f}")


def lookup(repeats: int) -> None:
    print(f"\nlog_likelihood alone, {N_POINTS} points (ms)")
    rng = np.random.default_rng(1)
    pts = echo_points(rng)
    for interp in ("bilinear", "nearest"):
        f = LikelihoodField(RECT, interpolation=interp)
        row = []
        for n in (2000, 5000, 10000):
            parts = np.c_[rng.normal(21, 0.05, n), rng.normal(3, 0.05, n), rng.normal(0, 0.01, n)]
            row.append(f"N={n}: {median_ms(partial(f.log_likelihood, pts, parts), repeats):6.2f}")
        print(f"  {interp:<9}", "   ".join(row))


def cycle_figures(n: int, stages: int, field: LikelihoodField, repeats: int) -> str:
    """Median ms of predict + update_echoes, predict alone and a wall update on a converged
    cloud of ``n`` particles."""
    rng = np.random.default_rng(2)
    pf = ParticleEstimator(ImuDrivenPlanar(), n, np.random.default_rng(3), field,
                           max_stages=stages)
    pf.global_init(RECT, 0.0, math.radians(5.0), n=max(n, 20000))
    clock = {"t": 0}
    used: list[int] = []
    t0 = time.perf_counter()
    clock["t"] += 100_000_000
    pf.predict(MotionInput.zero(), clock["t"])
    pf.update_echoes(echo_points(rng), clock["t"])
    first_ms, first_stages = 1e3 * (time.perf_counter() - t0), pf.last_stages

    def step() -> None:
        clock["t"] += 100_000_000
        pf.predict(MotionInput.zero(), clock["t"])
        pf.update_echoes(echo_points(rng), clock["t"])
        used.append(pf.last_stages)

    def predict_only() -> None:
        clock["t"] += 20_000_000
        pf.predict(MotionInput(np.array([0.01, 0.0]), 0.0), clock["t"])

    for _ in range(10):  # converge first
        step()
    used.clear()
    cyc = median_ms(step, repeats)
    pred = median_ms(predict_only, repeats)
    wall = WallLine.from_segment(RECT.polygon_m[1], RECT.polygon_m[2])  # the x = 25 wall
    z = wall.h(np.r_[TRUTH, np.zeros(6)])
    m = Measurement(clock["t"], z, np.diag([0.02**2, math.radians(1.0) ** 2]), wall, "wall:1",
                    math.inf)
    upd = median_ms(partial(pf.update, m), repeats)
    err = float(np.hypot(*(pf.belief.x[:2] - TRUTH[:2])))
    return (f"  N={n:>5} max_stages={stages}: predict+update_echoes {cyc:6.2f}"
            f" (stages median {statistics.median(used):.0f}, max {max(used)})"
            f"   predict {pred:5.2f}   wall update {upd:5.2f}   error {100 * err:.1f} cm"
            f"   | first update after global init ({max(n, 20000)} particles):"
            f" {first_ms:.0f} ms, {first_stages} stages")


def cycle(repeats: int) -> None:
    print(f"\nPF cycle on a converged cloud (25x7 pool, {N_POINTS} echo points), ms")
    field = LikelihoodField(RECT)
    for n in (2000, 10000):
        for stages in (6, 1):
            print(cycle_figures(n, stages, field, repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--blas-threads", type=int, default=0,
                    help="BLAS thread limit for the PF figures (0: library default)")
    args = ap.parse_args()
    field_build(args.repeats)
    limit: contextlib.AbstractContextManager[object] = contextlib.nullcontext()
    if args.blas_threads > 0:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # optional: comes with scikit-learn
            print("\n(threadpoolctl not installed: BLAS threads left at the library default)")
        else:
            limit = threadpool_limits(limits=args.blas_threads, user_api="blas")
    print(f"\nBLAS threads: {args.blas_threads or 'library default'}")
    with limit:
        lookup(args.repeats)
        cycle(args.repeats)


if __name__ == "__main__":
    main()
