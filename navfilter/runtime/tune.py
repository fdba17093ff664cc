"""``navfilter tune LOG... --trials N``: search filter parameters on recorded runs, in parallel.

What is searched
----------------
``[filter]`` keys of the run config (:mod:`navfilter.runtime.runconfig`): any plain
:class:`~navfilter.fusion.pipeline.PipelineConfig` field by name, and ``particles``. A search space
is a tuple of :class:`Param`; :data:`BUILTIN_SPACES` has one for the EKF (sector size, the
de-skewed walls' velocity coupling, measurement noise floors, compass noise, gates, fix
covariances, the lost test) and one for the particle filter (particle count, its velocity process
noise, fix thresholds, sector size, compass noise, gate).
``--params FILE`` reads a TOML file with one table per key::

    [wall_sigma_m]            # float: low, high, optional log = true, optional step
    low = 0.003
    high = 0.1
    log = true
    [sector_grad]             # int: the same, integers
    low = 10
    high = 50
    [ekf_sonar]               # str or bool: the choices
    choices = ["walls", "echoes"]

The kind (float, int, choice) follows the key's default, so a file cannot give a float to an
integer key; both ends of every range are checked against the run config's own validation before
anything runs. The motion model's process noise (:class:`navfilter.core.motion.ImuMotionNoise`) is
not a ``PipelineConfig`` field, so it is not reachable from a run config and cannot be tuned here.

Objective (lower is better)
---------------------------
Each trial replays every log (:func:`navfilter.runtime.replay.replay`, no new log written) with
the log's recorded config plus the fixed ``--set`` overrides plus the trial's ``[filter]`` keys.

* Logs with ground truth (simulated runs): per log ``J = min(RMSE, fail_m) + miss_m · max(0,
  f₀ − f)``, where RMSE is the horizontal RMSE of the fixed estimates
  (:class:`~navfilter.runtime.replay.Accuracy`), ``f`` the fraction of the time the pipeline had a
  fix and ``f₀`` that fraction with the recorded config (the *baseline*, replayed first). A
  config cannot win by declaring itself unfixed whenever it is unsure: every 1 % of availability
  lost costs ``miss_m / 100`` metres (``miss_m`` = 2 m). A run with no fixed estimate at all
  scores ``fail_m + miss_m · f₀`` (``fail_m`` = 10 m): worse than any run that navigated. A run
  that diverges while claiming a fix pays through its RMSE.
* Logs without truth: ``J = |ln ANIS| + miss · max(0, f₀ − f)`` with ANIS the mean NIS per degree
  of freedom of the sonar updates (``Σ nis / Σ dof``, 1 for a consistent filter) and ``miss`` = 2;
  no sonar update at all scores ``fail``. (NEES needs the truth, so it is not available there.)

The trial's objective is the mean of ``J`` over the logs. The mode is ``rmse`` when every log has
truth, else ``nis`` (``objective=`` forces one; ``rmse`` on a log without truth is an error).

Parallel evaluation
-------------------
Optuna's ask/tell interface with a TPE sampler (seeded) in this process; every (trial, log) replay
is one task on Dask: a :class:`distributed.LocalCluster` of ``workers`` processes with one thread
each by default (no set-up), or an existing cluster at ``scheduler`` (``tcp://HOST:PORT``). At most
``in_flight`` trials are asked and not yet told. Trials are told **in trial order** and trial ``k``
is asked only once trials ``0 … k − in_flight`` are told, so the sampler sees the same history
whatever the timing: the trials are a function of (logs, space, seed, in_flight) alone, and the
same with 1 or 2 workers (``in_flight`` defaults to ``max(4, 2 × worker threads)``).

An existing cluster's workers must run this navfilter (same version, installed) and see every log
at the same absolute path (a shared filesystem): the tasks carry paths, not log bytes.

Outputs
-------
In ``out_dir`` (written to a temporary sibling and moved in only when complete): ``trials.csv``
(trial, objective, per-log objective, RMSE and fix fraction, parameters), ``tune.png`` (objective
vs trial with the baseline and the running best; parameter importances; parallel coordinates),
``best.toml`` (the first log's recorded config with the best ``[filter]`` keys: a run config that
:func:`~navfilter.runtime.runconfig.load_run_config` reads) and ``summary.json``. The hold-out logs
are replayed with the baseline and with the best keys.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import difflib
import json
import logging
import math
import os
import shutil
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from navfilter.fusion.pipeline import StepOutput
from navfilter.runtime.logfile import LogError, LogFile
from navfilter.runtime.replay import Accuracy, ReplayError, config_of, replay
from navfilter.runtime.runconfig import DEFAULTS, FILTER_KEYS, ConfigError, RunConfig

__all__ = [
    "BUILTIN_SPACES", "LogScore", "Objective", "Param", "TrialRow", "TuneError", "TuneResult",
    "filter_keys", "load_space", "score_log", "tune",
]

Overrides = tuple[tuple[tuple[str, str], Any], ...]
"""``((section, key), value)`` pairs: a hashable, picklable form of replay's overrides."""

MISS_M = 2.0
"""Metres per unit of fix availability lost against the baseline (module docstring)."""
FAIL_M = 10.0
"""Score of a log on which the config never had a fix (m); also the cap on one log's RMSE."""
MISS_NIS = 2.0
FAIL_NIS = 10.0
_NOT_SONAR = ("compass", "depth")


class TuneError(Exception):
    """Bad input or an impossible run (one line naming the problem)."""


# ---------------------------------------------------------------------------------- search space


@dataclass(frozen=True)
class Param:
    """One dimension of the search space: a ``[filter]`` key and its range or choices.

    ``kind`` "float" and "int" use ``low``, ``high``, ``log`` and ``step``; "choice" uses
    ``choices``.
    """

    name: str
    kind: Literal["float", "int", "choice"]
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: Any) -> Any:
        """This parameter's value for an optuna trial."""
        if self.kind == "float":
            return float(trial.suggest_float(self.name, self.low, self.high, log=self.log, step=self.step))
        if self.kind == "int":
            return int(trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log,
                                         step=int(self.step or 1)))
        return trial.suggest_categorical(self.name, list(self.choices))

    def unit(self, value: Any) -> float:
        """``value`` mapped to [0, 1] across the range (log scale when ``log``), for plots."""
        if self.kind == "choice":
            return self.choices.index(value) / max(len(self.choices) - 1, 1)
        lo, hi, v = float(self.low), float(self.high), float(value)
        if self.log:
            lo, hi, v = math.log(lo), math.log(hi), math.log(v)
        return (v - lo) / (hi - lo) if hi > lo else 0.5

    def describe(self) -> str:
        if self.kind == "choice":
            return f"{self.name} ∈ {{{', '.join(map(repr, self.choices))}}}"
        return f"{self.name} ∈ [{self.low:g}, {self.high:g}]{' log' if self.log else ''}"


def _f(name: str, low: float, high: float, log: bool = True) -> Param:
    return Param(name, "float", low, high, log)


BUILTIN_SPACES: dict[str, tuple[Param, ...]] = {
    # The PipelineConfig defaults lie inside each range. Besides the noise and the gates, the sector
    # size (how often walls come in) and how de-skewed walls couple to the velocity.
    "ekf": (
        Param("sector_grad", "int", 40, 200),
        Param("wall_normal_velocity_only", "choice", choices=(True, False)),
        _f("wall_sigma_m", 0.003, 0.15),
        _f("wall_sigma_rad", math.radians(0.1), math.radians(5.0)),
        _f("wall_end_sigma_m", 0.003, 0.15),
        _f("corner_sigma_m", 0.005, 0.3),
        _f("compass_sigma_rad", math.radians(0.05), math.radians(5.0)),
        _f("heading_offset_sigma_rad", math.radians(0.5), math.radians(20.0)),
        _f("gate_probability", 0.95, 0.9999, log=False),
        _f("fix_sigma_m", 0.01, 0.5),
        _f("fix_sigma_rad", math.radians(0.5), math.radians(10.0)),
        _f("max_incidence_rad", math.radians(30.0), math.radians(80.0), log=False),
        _f("lost_nis_per_dof", 2.0, 30.0),
        # Process noise (ImuMotionNoise, also [filter] keys).
        _f("accel_sigma_mps2", 0.005, 0.3),
        _f("velocity_walk_mps_sqrt_s", 0.001, 0.1),
        _f("gyro_sigma_rad_s", math.radians(0.01), math.radians(1.0)),
        _f("damping_per_s", 0.01, 1.0),
    ),
    # Particle-filter defaults (PipelineConfig.for_particle_filter, runconfig): 5000 particles,
    # 0.05 m/s, 0.3 m, 0.3, 0.03 m, 20 grad, 0.5°, 0.997.
    "pf": (
        Param("particles", "int", 1000, 10000, log=True),
        _f("pf_velocity_sigma_mps", 0.005, 0.3),
        _f("pf_fixed_sigma_m", 0.1, 1.0),
        _f("pf_lost_quality", 0.1, 0.6, log=False),
        _f("pf_tracking_sigma_m", 0.01, 0.15),
        Param("sector_grad", "int", 10, 50),
        _f("compass_sigma_rad", math.radians(0.05), math.radians(5.0)),
        _f("gate_probability", 0.95, 0.9999, log=False),
        _f("accel_sigma_mps2", 0.005, 0.3),
        _f("velocity_walk_mps_sqrt_s", 0.001, 0.1),
    ),
}
"""Built-in search spaces by filter type (module docstring)."""

_NOT_TUNABLE = {"type": "choose the filter with --set filter.type=pf",
                "seed": "a seed is not a parameter to tune"}


def filter_keys() -> dict[str, Any]:
    """Every ``[filter]`` key and its default (runconfig's rule: the section's own keys, the plain
    PipelineConfig fields and the motion noise)."""
    return dict(FILTER_KEYS)


def load_space(spec: str | Path) -> tuple[Param, ...]:
    """A built-in space by name (``"ekf"``, ``"pf"``), else a TOML file (module docstring)."""
    if isinstance(spec, str) and spec in BUILTIN_SPACES:
        return BUILTIN_SPACES[spec]
    path = Path(spec)
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise TuneError(f"--params {spec}: neither a built-in space ({', '.join(BUILTIN_SPACES)}) "
                        f"nor an existing file") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise TuneError(f"--params {path}: cannot read it as TOML: {e}") from None
    if set(raw) == {"filter"} and isinstance(raw["filter"], dict):
        raw = raw["filter"]
    if not raw:
        raise TuneError(f"--params {path}: no parameter to search")
    return tuple(_param_from(str(path), name, t) for name, t in raw.items())


def _param_from(where: str, name: str, t: Any) -> Param:
    keys = filter_keys()
    if name not in keys:
        near = difflib.get_close_matches(name, keys, n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        raise TuneError(f"{where}: unknown parameter filter.{name}{hint}: a [filter] key is a plain "
                        f"PipelineConfig field or particles")
    if name in _NOT_TUNABLE:
        raise TuneError(f"{where}: filter.{name} cannot be tuned: {_NOT_TUNABLE[name]}")
    if not isinstance(t, dict):
        raise TuneError(f"{where}: [{name}] must be a table (low/high/log/step or choices), got {t!r}")
    default = keys[name]
    allowed = {"choices"} if isinstance(default, bool | str) else {"low", "high", "log", "step", "choices"}
    extra = sorted(set(t) - allowed)
    if extra:
        raise TuneError(f"{where}: [{name}] has unknown key {extra[0]!r} "
                        f"(allowed: {', '.join(sorted(allowed))})")
    if "choices" in t or isinstance(default, bool | str):
        choices = t.get("choices", [False, True] if isinstance(default, bool) else None)
        if not isinstance(choices, list) or not choices:
            raise TuneError(f"{where}: [{name}] needs choices = [...] (its default is {default!r})")
        for c in choices:
            if type(c) is not type(default) and not (type(default) is float and type(c) is int):
                raise TuneError(f"{where}: [{name}] choice {c!r} is not a {type(default).__name__} like "
                                f"its default {default!r}")
        return Param(name, "choice", choices=tuple(choices))
    low: Any = t.get("low")
    high: Any = t.get("high")
    log: Any = t.get("log", False)
    step: Any = t.get("step")
    is_int = isinstance(default, int)
    for k, v in (("low", low), ("high", high)):
        if not _is_number(v, is_int):
            raise TuneError(f"{where}: [{name}] {k} must be a{'n integer' if is_int else ' number'} "
                            f"like its default {default!r}, got {v!r}")
    if not low < high:
        raise TuneError(f"{where}: [{name}] needs low < high, got {low!r}, {high!r}")
    if not isinstance(log, bool) or (log and low <= 0):
        raise TuneError(f"{where}: [{name}] log must be true or false, and log needs low > 0; got "
                        f"log = {log!r}, low = {low!r}")
    if step is not None and (not _is_number(step, is_int) or not step > 0 or log):
        raise TuneError(f"{where}: [{name}] step must be a positive {'integer' if is_int else 'number'} "
                        f"and cannot go with log, got {step!r}")
    return Param(name, "int" if is_int else "float", low, high, log, step)


def _is_number(v: Any, integer: bool) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    return isinstance(v, int) if integer else math.isfinite(v)


# ---------------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class LogScore:
    """What one replay of one log gave (computed on a Dask worker; all plain values).

    ``rmse_m``, ``p95_m``, ``yaw_rmse_deg``: of the fixed estimates against the truth (NaN without
    truth or without a fixed estimate); ``fixed_fraction``: of the estimates within the truth's
    span (all of them without truth); ``anis``: ``Σ nis / Σ dof`` of the sonar updates (NaN
    without one); ``wall_s``, ``cpu_s``: the replay's wall-clock and CPU time on its worker.
    """

    log: str
    has_truth: bool
    n_estimates: int
    n_fixed: int
    fixed_fraction: float
    rmse_m: float
    p95_m: float
    yaw_rmse_deg: float
    anis: float
    n_updates: int
    resets: int
    wall_s: float
    cpu_s: float = math.nan


def score_log(log: str, overrides: Overrides) -> LogScore:
    """Replay ``log`` with ``overrides`` (no new log written) and score it (module docstring).

    Deterministic: the same log and overrides give the same numbers, on any worker.
    """
    nis_sum = 0.0
    dof_sum = 0
    n_updates = 0

    def collect(o: StepOutput) -> None:
        nonlocal nis_sum, dof_sum, n_updates
        for r in o.reports:
            if r.landmark_id in _NOT_SONAR or not math.isfinite(r.nis):
                continue
            nis_sum += r.nis
            dof_sum += int(r.innovation.shape[0])
            n_updates += 1

    started, cpu0 = time.perf_counter(), time.process_time()
    res = replay(log, overrides=dict(overrides), log_out=None, on_output=collect)
    wall_s, cpu_s = time.perf_counter() - started, time.process_time() - cpu0
    tr = res.replayed
    resets = int(res.counters.get("pipeline", {}).get("resets", 0))
    anis = nis_sum / dof_sum if dof_sum else math.nan
    if res.truth is not None:
        a = Accuracy.of(tr, res.truth)
        return LogScore(log, True, tr.n, a.n, a.fixed_fraction, a.rmse_m, a.p95_m, a.yaw_rmse_deg,
                        anis, n_updates, resets, wall_s, cpu_s)
    frac = float(np.mean(tr.fixed)) if tr.n else 0.0
    return LogScore(log, False, tr.n, int(tr.fixed.sum()), frac, math.nan, math.nan, math.nan,
                    anis, n_updates, resets, wall_s, cpu_s)


@dataclass(frozen=True)
class Objective:
    """The score of a trial from its per-log scores (module docstring); ``baseline_fixed`` is
    ``f₀`` of each training log."""

    mode: Literal["rmse", "nis"]
    baseline_fixed: tuple[float, ...]

    def per_log(self, i: int, s: LogScore) -> float:
        lost = max(0.0, self.baseline_fixed[i] - s.fixed_fraction)
        if self.mode == "rmse":
            if s.n_fixed == 0 or not math.isfinite(s.rmse_m):
                return FAIL_M + MISS_M * self.baseline_fixed[i]
            return min(s.rmse_m, FAIL_M) + MISS_M * lost
        if not (math.isfinite(s.anis) and s.anis > 0):
            return FAIL_NIS + MISS_NIS * self.baseline_fixed[i]
        return abs(math.log(s.anis)) + MISS_NIS * lost

    def of(self, scores: Sequence[LogScore]) -> float:
        return float(np.mean([self.per_log(i, s) for i, s in enumerate(scores)]))

    def describe(self) -> str:
        if self.mode == "rmse":
            return (f"mean over logs of min(RMSE, {FAIL_M:g} m) + {MISS_M:g} m × fix availability lost "
                    f"against the baseline")
        return (f"mean over logs of |ln ANIS| (sonar NIS per dof) + {MISS_NIS:g} × fix availability lost "
                f"against the baseline")


def pooled_rmse(scores: Sequence[LogScore]) -> float:
    """RMSE over the fixed estimates of all logs together: ``√(Σ nᵢ RMSEᵢ² / Σ nᵢ)``."""
    n = sum(s.n_fixed for s in scores if math.isfinite(s.rmse_m))
    if n == 0:
        return math.nan
    return math.sqrt(sum(s.n_fixed * s.rmse_m**2 for s in scores if math.isfinite(s.rmse_m)) / n)


@dataclass(frozen=True)
class TrialRow:
    """One trial: its parameters, objective (NaN if it failed), per-log objective and scores."""

    number: int
    params: Mapping[str, Any]
    value: float
    per_log: tuple[float, ...]
    scores: tuple[LogScore, ...]
    error: str = ""


@dataclass(frozen=True)
class TuneResult:
    """A whole tuning run (module docstring). ``holdout_*`` are empty without hold-out logs."""

    logs: tuple[str, ...]
    space: tuple[Param, ...]
    objective: Objective
    fixed: Mapping[tuple[str, str], Any]
    baseline: tuple[LogScore, ...]
    baseline_value: float
    baseline_params: Mapping[str, Any]
    rows: tuple[TrialRow, ...]
    best: TrialRow
    holdout: tuple[str, ...]
    holdout_default: tuple[LogScore, ...]
    holdout_best: tuple[LogScore, ...]
    out_dir: Path | None
    workers: int
    in_flight: int
    wall_s: float
    trials_wall_s: float

    @property
    def best_overrides(self) -> dict[tuple[str, str], Any]:
        """The fixed overrides and the best trial's ``[filter]`` keys."""
        return {**self.fixed, **{("filter", k): v for k, v in self.best.params.items()}}

    def summary(self) -> str:
        """Default vs best on the training logs and on the hold-out logs, with the margins."""
        lines = [f"best trial {self.best.number} of {len(self.rows)}: objective {self.best.value:.4f} "
                 f"(baseline {self.baseline_value:.4f}); " + _fmt_params(self.best.params)]
        if self.baseline_value <= self.best.value:
            lines.append("no trial beat the recorded config: it is already as good as this search found")
        sets = " ".join(f"--set filter.{k}={_toml_value(v)}" for k, v in self.best.params.items())
        lines.append(f"as overrides: {sets}")
        for name, logs, d, b in (("train", self.logs, self.baseline, self.best.scores),
                                 ("hold-out", self.holdout, self.holdout_default, self.holdout_best)):
            if not logs:
                continue
            lines.append(f"{name}: {_compare(self.objective, d, b)}")
            for log, sd, sb in zip(logs, d, b, strict=True):
                lines.append(f"  {Path(log).name}: {_score_pair(self.objective, sd, sb)}")
        return "\n".join(lines)


def _compare(obj: Objective, d: Sequence[LogScore], b: Sequence[LogScore]) -> str:
    fd = float(np.mean([s.fixed_fraction for s in d]))
    fb = float(np.mean([s.fixed_fraction for s in b]))
    if obj.mode == "rmse":
        rd, rb = pooled_rmse(d), pooled_rmse(b)
        return (f"pooled RMSE default {rd:.3f} m → best {rb:.3f} m: margin {rd - rb:+.3f} m "
                f"({100 * (rd - rb) / rd:+.1f} %); fixed {100 * fd:.0f} % → {100 * fb:.0f} % of the time")
    ad = float(np.mean([abs(math.log(s.anis)) if s.anis > 0 else math.inf for s in d]))
    ab = float(np.mean([abs(math.log(s.anis)) if s.anis > 0 else math.inf for s in b]))
    return (f"mean |ln ANIS| default {ad:.3f} → best {ab:.3f}: margin {ad - ab:+.3f}; fixed "
            f"{100 * fd:.0f} % → {100 * fb:.0f} % of the time")


def _score_pair(obj: Objective, d: LogScore, b: LogScore) -> str:
    if obj.mode == "rmse":
        return (f"RMSE {d.rmse_m:.3f} → {b.rmse_m:.3f} m ({d.rmse_m - b.rmse_m:+.3f}), p95 {d.p95_m:.3f} → "
                f"{b.p95_m:.3f} m, fixed {100 * d.fixed_fraction:.0f} → {100 * b.fixed_fraction:.0f} %, "
                f"resets {d.resets} → {b.resets}")
    return (f"ANIS {d.anis:.2f} → {b.anis:.2f}, fixed {100 * d.fixed_fraction:.0f} → "
            f"{100 * b.fixed_fraction:.0f} %, resets {d.resets} → {b.resets}")


def _fmt_params(params: Mapping[str, Any]) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


# ------------------------------------------------------------------------------------- the run


def check_log(path: str | Path, fixed: Mapping[tuple[str, str], Any]) -> RunConfig:
    """Open ``path`` as a navfilter log with a sonar channel and a recorded config; the config
    with ``fixed`` applied (TuneError with one line otherwise)."""
    try:
        with LogFile.open(path) as lf:
            if "/raw/sonar" not in lf.topics:
                raise TuneError(f"{lf.path}: no sonar channel (/raw/sonar): nothing to replay")
            return config_of(lf, None, fixed)
    except (LogError, ReplayError, ConfigError) as e:
        raise TuneError(str(e)) from None


@contextlib.contextmanager
def _client(workers: int, scheduler: str | None) -> Iterator[Any]:
    """A Dask client: on ``scheduler``, else on a LocalCluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    for name in ("distributed", "tornado", "bokeh"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as e:
            raise TuneError(f"--scheduler {scheduler}: cannot connect: {e}") from None
        with client:
            yield client
        return
    # No dashboard; the scheduler's HTTP server (always started) on any free local port, so that a
    # second cluster on the machine neither collides nor warns.
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


class _Staging:
    """Outputs written under a temporary sibling of ``out``, moved in by :meth:`commit`."""

    def __init__(self, out: Path) -> None:
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.part-", dir=out.parent))

    def path(self, name: str) -> Path:
        return self.dir / name

    def commit(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        for p in sorted(self.dir.iterdir()):
            os.replace(p, self.out / p.name)
        self.dir.rmdir()

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def tune(logs: Sequence[str | Path], *, trials: int, workers: int | None = None,
         scheduler: str | None = None, space: Sequence[Param] | str | Path | None = None,
         out_dir: str | Path | None = None, seed: int = 0, holdout: Sequence[str | Path] = (),
         fixed: Mapping[tuple[str, str], Any] | None = None, in_flight: int | None = None,
         objective: Literal["auto", "rmse", "nis"] = "auto",
         echo: Callable[[str], None] | None = print) -> TuneResult:
    """Tune ``[filter]`` keys on ``logs`` (module docstring); ``echo`` gets each printed line.

    Raises
    ------
    TuneError
        Bad input (a missing or non-MCAP log, a log without sonar or recorded config, an unknown
        or badly typed parameter, a bad ``--set``), an unreachable scheduler, or a baseline that
        cannot be replayed; nothing is left in ``out_dir`` then.
    """
    import optuna

    started = time.perf_counter()
    say = echo or (lambda _s: None)
    if trials < 1:
        raise TuneError(f"--trials must be ≥ 1, got {trials}")
    if not logs:
        raise TuneError("give at least one log to tune on")
    if scheduler is not None and workers is not None:
        raise TuneError("--workers is for the local cluster; an existing --scheduler has its own workers")
    workers = workers if workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise TuneError(f"--workers must be ≥ 1, got {workers}")
    if in_flight is not None and in_flight < 1:
        raise TuneError(f"--in-flight must be ≥ 1, got {in_flight}")
    fixed = dict(fixed or {})
    train = tuple(str(Path(p).resolve()) for p in logs)
    hold = tuple(str(Path(p).resolve()) for p in holdout)
    cfgs = [check_log(p, fixed) for p in train]
    for h in hold:
        check_log(h, fixed)
    if space is None:
        space = cfgs[0].filter.type
    params = load_space(space) if isinstance(space, str | Path) else tuple(space)
    if not params:
        raise TuneError("the search space is empty")
    names = [p.name for p in params]
    current = {p.name: current_value(cfgs[0], p.name) for p in params}
    if len(set(names)) != len(names):
        raise TuneError(f"the search space names a parameter twice: {names}")
    for path in train:  # both ends (or every choice) must make a valid config for every log
        with LogFile.open(path) as lf:
            for p in params:
                for v in p.choices if p.kind == "choice" else (p.low, p.high):
                    v = int(v) if p.kind == "int" else v
                    try:
                        config_of(lf, None, {**fixed, ("filter", p.name): v})
                    except (ConfigError, ReplayError) as e:
                        raise TuneError(f"parameter {p.name} = {v!r}: {e}") from None

    staging = _Staging(Path(out_dir)) if out_dir is not None else None
    try:
        with _client(workers, scheduler) as client:
            threads = int(sum(client.nthreads().values())) or 1
            window = in_flight if in_flight is not None else max(4, 2 * threads)
            where = scheduler or f"local cluster of {workers} process{'es' if workers > 1 else ''}"
            say(f"tuning {len(params)} parameters on {len(train)} log(s), {trials} trials, on {where} "
                f"({threads} worker thread{'s' if threads > 1 else ''}), {window} trials in flight")
            say("space: " + "; ".join(p.describe() for p in params))
            baseline = _baseline(client, train, fixed, "training")
            has_truth = all(s.has_truth for s in baseline)
            if objective == "rmse" and not has_truth:
                missing = [Path(s.log).name for s in baseline if not s.has_truth]
                raise TuneError(f"objective rmse needs ground truth; no /truth/pose in {', '.join(missing)}")
            mode: Literal["rmse", "nis"] = objective if objective != "auto" else (
                "rmse" if has_truth else "nis")
            obj = Objective(mode, tuple(s.fixed_fraction for s in baseline))
            base_value = obj.of(baseline)
            say(f"objective ({mode}): {obj.describe()}")
            say(f"baseline (recorded config: {_fmt_params(current)}): objective {base_value:.4f}; "
                + "; ".join(f"{Path(s.log).name} {_short(obj, s)}" for s in baseline))
            say(_header(train))
            t_trials = time.perf_counter()
            rows = _run_trials(client, optuna, params, train, fixed, obj, trials, window, seed,
                               lambda r: say(_row_line(r)))
            trials_wall_s = time.perf_counter() - t_trials
            done = [r for r in rows if math.isfinite(r.value)]
            if not done:
                raise TuneError(f"every trial failed; the first: {rows[0].error}")
            best = min(done, key=lambda r: (r.value, r.number))
            best_over = {**fixed, **{("filter", k): v for k, v in best.params.items()}}
            hd: tuple[LogScore, ...] = ()
            hb: tuple[LogScore, ...] = ()
            if hold:
                scores = _gather(client, [(p, fixed) for p in hold] + [(p, best_over) for p in hold],
                                 "hold-out")
                hd, hb = tuple(scores[:len(hold)]), tuple(scores[len(hold):])
        result = TuneResult(train, params, obj, fixed, baseline, base_value, current, tuple(rows), best,
                            hold, hd, hb,
                            staging.out if staging else None, threads, window,
                            time.perf_counter() - started, trials_wall_s)
        if staging is not None:
            _write_outputs(result, staging, best_over)
            staging.commit()
        return result
    except BaseException:
        if staging is not None:
            staging.discard()
        raise


def current_value(cfg: RunConfig, name: str) -> Any:
    """The value of ``[filter]`` key ``name`` in ``cfg`` (defaults filled in)."""
    if name in DEFAULTS["filter"]:
        return getattr(cfg.filter, name)
    pc = cfg.pipeline_config()
    return getattr(pc, name) if hasattr(pc, name) else getattr(cfg.motion_noise(), name)


def _baseline(client: Any, logs: Sequence[str], fixed: Mapping[tuple[str, str], Any],
              what: str) -> tuple[LogScore, ...]:
    return tuple(_gather(client, [(p, fixed) for p in logs], what))


def _gather(client: Any, jobs: Sequence[tuple[str, Mapping[tuple[str, str], Any]]], what: str
            ) -> list[LogScore]:
    futures = [client.submit(score_log, p, tuple(o.items()), pure=False) for p, o in jobs]
    out: list[LogScore] = []
    for (p, _), f in zip(jobs, futures, strict=True):
        try:
            out.append(f.result())
        except Exception as e:  # a worker's error, shown as one line with the log it concerns
            raise TuneError(f"{what} replay of {p} failed on a worker: {type(e).__name__}: {e} (with "
                            f"--scheduler, every worker must see the logs at the same path)") from None
    return out


def _run_trials(client: Any, optuna: Any, params: Sequence[Param], logs: Sequence[str],
                fixed: Mapping[tuple[str, str], Any], obj: Objective, n_trials: int, window: int, seed: int,
                on_row: Callable[[TrialRow], None]) -> list[TrialRow]:
    """Ask/tell with at most ``window`` trials in flight, told in trial order (module docstring)."""
    from distributed import as_completed

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(10, max(3, n_trials // 3)))
    study = optuna.create_study(direction="minimize", sampler=sampler)
    owner: dict[Any, tuple[int, int]] = {}
    asked: dict[int, tuple[Any, dict[str, Any]]] = {}
    results: dict[int, dict[int, LogScore | str]] = {}
    ac = as_completed()
    rows: list[TrialRow] = []

    def ask() -> None:
        trial = study.ask()
        values = {p.name: p.suggest(trial) for p in params}
        asked[trial.number] = (trial, values)
        results[trial.number] = {}
        over = tuple({**fixed, **{("filter", k): v for k, v in values.items()}}.items())
        for i, log in enumerate(logs):
            f = client.submit(score_log, log, over, pure=False)
            owner[f] = (trial.number, i)
            ac.add(f)

    for _ in range(min(window, n_trials)):
        ask()
    for f in ac:
        n, i = owner.pop(f)
        try:
            results[n][i] = f.result()
        except Exception as e:  # the trial fails, the study goes on
            results[n][i] = f"{Path(logs[i]).name}: {type(e).__name__}: {e}"
        while len(rows) in results and len(results[len(rows)]) == len(logs):
            k = len(rows)
            trial, values = asked.pop(k)
            got = results.pop(k)
            errors = [v for v in got.values() if isinstance(v, str)]
            if errors:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                row = TrialRow(k, values, math.nan, (), (), errors[0])
            else:
                scores = tuple(got[j] for j in range(len(logs)))
                assert all(isinstance(s, LogScore) for s in scores)
                sc: tuple[LogScore, ...] = scores  # type: ignore[assignment]
                per = tuple(obj.per_log(j, s) for j, s in enumerate(sc))
                value = float(np.mean(per))
                study.tell(trial, value)
                row = TrialRow(k, values, value, per, sc)
            rows.append(row)
            on_row(row)
            if len(rows) + len(asked) < n_trials:
                ask()
    return rows


def _short(obj: Objective, s: LogScore) -> str:
    if obj.mode == "rmse":
        return f"RMSE {s.rmse_m:.3f} m, fixed {100 * s.fixed_fraction:.0f} %"
    return f"ANIS {s.anis:.2f}, fixed {100 * s.fixed_fraction:.0f} %"


def _header(logs: Sequence[str]) -> str:
    names = "  ".join(f"L{i + 1}={Path(p).name}" for i, p in enumerate(logs))
    return f"trial  objective  {'  '.join(f'L{i + 1:<7d}' for i in range(len(logs)))}  parameters   ({names})"


def _row_line(r: TrialRow) -> str:
    if r.error:
        return f"{r.number:5d}  failed: {r.error}  {_fmt_params(r.params)}"
    per = "  ".join(f"{v:8.4f}" for v in r.per_log)
    return f"{r.number:5d}  {r.value:9.4f}  {per}  {_fmt_params(r.params)}"


# -------------------------------------------------------------------------------------- outputs


def _write_outputs(r: TuneResult, st: _Staging, best_over: Mapping[tuple[str, str], Any]) -> None:
    from navfilter.runtime.runconfig import load_run_config

    names = [p.name for p in r.space]
    logs = [Path(p).name for p in r.logs]
    with st.path("trials.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "objective", *[f"objective[{n}]" for n in logs], *[f"rmse_m[{n}]" for n in logs],
                    *[f"fixed_fraction[{n}]" for n in logs], *names, "error"])
        for row in r.rows:
            sc = row.scores or (None,) * len(logs)
            per = row.per_log or (math.nan,) * len(logs)
            w.writerow([row.number, repr(row.value), *[repr(v) for v in per],
                        *[repr(s.rmse_m) if s else "nan" for s in sc],
                        *[repr(s.fixed_fraction) if s else "nan" for s in sc],
                        *[repr(row.params[n]) for n in names], row.error])
    # The best config: the first log's recorded config (effective, defaults filled in) with the best
    # [filter] keys; checked by reading it back as a run config.
    with LogFile.open(r.logs[0]) as lf:
        best_cfg = config_of(lf, None, best_over)
    head = (f"# navfilter tune: best of {len(r.rows)} trials (trial {r.best.number}, objective "
            f"{r.best.value:.6g} vs {r.baseline_value:.6g} for the recorded config)\n"
            f"# tuned on {', '.join(logs)}; the recorded config of {logs[0]} with these [filter] keys:\n"
            + "".join(f"#   {k} = {_toml_value(v)}\n" for k, v in r.best.params.items()))
    st.path("best.toml").write_text(head + best_cfg.to_toml())
    load_run_config(st.path("best.toml"))
    summary = {
        "logs": list(r.logs), "holdout": list(r.holdout), "objective": r.objective.mode,
        "objective_definition": r.objective.describe(), "baseline_value": r.baseline_value,
        "baseline_params": dict(r.baseline_params),
        "best_trial": r.best.number, "best_value": r.best.value, "best_params": dict(r.best.params),
        "baseline": [dataclasses.asdict(s) for s in r.baseline],
        "best": [dataclasses.asdict(s) for s in r.best.scores],
        "holdout_default": [dataclasses.asdict(s) for s in r.holdout_default],
        "holdout_best": [dataclasses.asdict(s) for s in r.holdout_best],
        "trials": len(r.rows), "failed": sum(1 for x in r.rows if x.error), "worker_threads": r.workers,
        "in_flight": r.in_flight, "wall_s": r.wall_s, "trials_wall_s": r.trials_wall_s,
    }
    st.path("summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True))
    _plot(r, st.path("tune.png"))


def _plot(r: TuneResult, path: Path) -> None:
    """Objective vs trial, parameter importances, parallel coordinates (matplotlib, no pyplot)."""
    from matplotlib import cm, colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 4.8), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3, width_ratios=[1.1, 0.8, 1.4])
    ok = [x for x in r.rows if math.isfinite(x.value)]
    n = np.array([x.number for x in ok])
    v = np.array([x.value for x in ok])
    ax1.plot(n, v, "o", ms=4, color="tab:blue", label="trial")
    order = np.argsort(n)
    ax1.step(n[order], np.minimum.accumulate(v[order]), where="post", color="tab:green", label="best so far")
    ax1.axhline(r.baseline_value, ls="--", color="tab:red", label="recorded config")
    failed = [x.number for x in r.rows if not math.isfinite(x.value)]
    if failed:
        ax1.plot(failed, [np.nanmax(v)] * len(failed), "x", color="k", label="failed")
    ax1.set(xlabel="trial", ylabel=f"objective ({'m' if r.objective.mode == 'rmse' else '|ln ANIS|'})",
            title="objective per trial (lower is better)")
    if np.all(v > 0) and v.max() / v.min() > 20:
        ax1.set_yscale("log")
    ax1.legend(fontsize=8)

    imp = _importances(r)
    if imp:
        keys = list(imp)[::-1]
        ax2.barh(keys, [imp[k] for k in keys], color="tab:purple")
        ax2.set(xlabel="importance (share)", title="parameter importance")
    else:
        ax2.text(0.5, 0.5, "importance needs more\ncompleted trials", ha="center", va="center")
        ax2.set_axis_off()
    ax2.tick_params(axis="y", labelsize=8)

    xs = np.arange(len(r.space))
    top = float(np.percentile(v, 90)) if v.size > 1 else float(v.max())
    norm = colors.Normalize(vmin=float(v.min()), vmax=max(top, float(v.min()) + 1e-9))
    for x in sorted(ok, key=lambda t: -t.value):
        ys = [p.unit(x.params[p.name]) for p in r.space]
        best = x.number == r.best.number
        ax3.plot(xs, ys, color="tab:red" if best else cm.viridis(norm(x.value)), lw=2.5 if best else 0.9,
                 alpha=1.0 if best else 0.6, zorder=3 if best else 2)
    inside = [(i, p.unit(r.baseline_params[p.name])) for i, p in enumerate(r.space)
              if p.kind == "choice" or p.low <= r.baseline_params[p.name] <= p.high]
    if inside:
        ax3.plot(*zip(*inside, strict=True), "k--", lw=1.5, zorder=4, label="recorded config")
        ax3.legend(fontsize=8, loc="upper right")
    ax3.set_xticks(xs, [p.name for p in r.space], rotation=35, ha="right", fontsize=8)
    ax3.set(ylim=(-0.05, 1.05), ylabel="position in range (log where log)",
            title="parallel coordinates (red: best; colour: objective)")
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap="viridis"), ax=ax3, label="objective")
    fig.savefig(path, dpi=110)


def _importances(r: TuneResult) -> dict[str, float]:
    """optuna's default importance evaluator on the completed trials ({} when it cannot run)."""
    import optuna

    ok = [x for x in r.rows if math.isfinite(x.value)]
    if len(ok) < 4:
        return {}
    dists = {p.name: _distribution(optuna, p) for p in r.space}
    study = optuna.create_study(direction="minimize")
    for x in ok:
        study.add_trial(optuna.trial.create_trial(params=dict(x.params), distributions=dists, value=x.value))
    try:
        return {k: float(w) for k, w in optuna.importance.get_param_importances(study).items()}
    except Exception:  # importance is a diagnostic: never let it sink a finished run
        return {}


def _distribution(optuna: Any, p: Param) -> Any:
    d = optuna.distributions
    if p.kind == "float":
        return d.FloatDistribution(p.low, p.high, log=p.log, step=p.step)
    if p.kind == "int":
        return d.IntDistribution(int(p.low), int(p.high), log=p.log, step=int(p.step or 1))
    return d.CategoricalDistribution(list(p.choices))
