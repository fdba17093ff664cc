"""navfilter tune: a tiny real run on a local Dask cluster, its outputs, determinism, bad input."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import pytest

from navfilter.runtime.cli import main
from navfilter.runtime.replay import Accuracy, replay
from navfilter.runtime.runconfig import load_run_config
from navfilter.runtime.simlog import write_sim_log
from navfilter.runtime.tune import (
    BUILTIN_SPACES,
    FAIL_M,
    MISS_M,
    LogScore,
    Objective,
    Param,
    TuneError,
    TuneResult,
    filter_keys,
    load_space,
    tune,
)

TRIALS = 3
# A small space (3 keys) so that 3 trials already differ in ways that matter.
SPACE = (Param("wall_sigma_m", "float", 0.005, 0.1, log=True),
         Param("gate_probability", "float", 0.95, 0.9999),
         Param("lost_nis_per_dof", "float", 2.0, 30.0, log=True))


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("tune-logs")
    return [write_sim_log(d / f"lawnmower-{s}.mcap", "lawnmower", s, duration_s=20.0) for s in (1, 2)]


@pytest.fixture(scope="module")
def run(logs: list[Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[TuneResult, list[str], Path]:
    out = tmp_path_factory.mktemp("tune-run") / "out"
    lines: list[str] = []
    r = tune(logs, trials=TRIALS, workers=1, space=SPACE, out_dir=out, seed=3, holdout=[logs[1]],
             echo=lines.append)
    return r, lines, out


def _score(log: Path, overrides: dict[tuple[str, str], Any]) -> Accuracy:
    res = replay(log, overrides=overrides, log_out=None)
    assert res.truth is not None
    return Accuracy.of(res.replayed, res.truth)


@pytest.mark.slow
def test_tiny_run_outputs(run: tuple[TuneResult, list[str], Path], logs: list[Path]) -> None:
    r, lines, out = run
    assert sorted(p.name for p in out.iterdir()) == ["best.toml", "summary.json", "trials.csv", "tune.png"]
    assert not [p for p in out.parent.iterdir() if ".part-" in p.name]  # the staging dir went away
    assert r.objective.mode == "rmse" and len(r.rows) == TRIALS
    assert [row.number for row in r.rows] == list(range(TRIALS))
    assert all(math.isfinite(row.value) and len(row.per_log) == 2 for row in r.rows)
    assert r.best.value == min(row.value for row in r.rows)
    # The printed table: one line per trial, in trial order, starting with the trial number.
    rows = [ln for ln in lines if ln[:5].strip().isdigit()]
    assert [int(ln[:5]) for ln in rows] == list(range(TRIALS))
    # trials.csv: one row per trial, numbers that read back exactly.
    with (out / "trials.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == TRIALS
    for row, rec in zip(r.rows, table, strict=True):
        assert int(rec["trial"]) == row.number and float(rec["objective"]) == row.value
        for p in SPACE:
            assert float(rec[p.name]) == row.params[p.name]
            assert p.low <= row.params[p.name] <= p.high
    assert (out / "tune.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_objective_is_a_direct_replay(run: tuple[TuneResult, list[str], Path], logs: list[Path]) -> None:
    """Every trial's per-log numbers are exactly those of replaying the log with its overrides."""
    r, _, _ = run
    for row in r.rows:
        over = {("filter", k): v for k, v in row.params.items()}
        for i, log in enumerate(logs):
            a = _score(log, over)
            s = row.scores[i]
            assert (s.rmse_m, s.n_fixed, s.fixed_fraction) == (a.rmse_m, a.n, a.fixed_fraction)
            f0 = r.baseline[i].fixed_fraction
            assert row.per_log[i] == min(a.rmse_m, FAIL_M) + MISS_M * max(0.0, f0 - a.fixed_fraction)
    # The baseline is the recorded config; the hold-out (here a training log) repeats it exactly.
    base = _score(logs[0], {})
    assert r.baseline[0].rmse_m == base.rmse_m and r.baseline[0].fixed_fraction == base.fixed_fraction
    assert r.holdout_default[0] == _strip_wall(r.holdout_default[0], r.baseline[1])
    assert r.holdout_best[0] == _strip_wall(r.holdout_best[0], r.best.scores[1])


def _strip_wall(a: LogScore, b: LogScore) -> LogScore:
    """``b`` with ``a``'s wall and CPU time (the only fields that may differ between two replays)."""
    import dataclasses

    return dataclasses.replace(b, wall_s=a.wall_s, cpu_s=a.cpu_s)


@pytest.mark.slow
def test_best_config_is_a_run_config_that_reproduces_the_best(run: tuple[TuneResult, list[str], Path],
                                                              logs: list[Path]) -> None:
    r, _, out = run
    cfg = load_run_config(out / "best.toml")
    assert dict(cfg.filter.overrides) == dict(r.best.params)
    # best.toml is the first log's recorded config plus the best keys: replaying with it as the
    # config gives the best trial's numbers on that log, exactly.
    res = replay(logs[0], config_path=out / "best.toml", log_out=None)
    assert res.truth is not None
    assert Accuracy.of(res.replayed, res.truth).rmse_m == r.best.scores[0].rmse_m
    text = r.summary()
    assert "train: pooled RMSE default" in text and "hold-out: pooled RMSE default" in text


def test_objective_numbers() -> None:
    def s(rmse: float, n: int, f: float, anis: float = 1.0) -> LogScore:
        return LogScore("x", True, 100, n, f, rmse, rmse, 1.0, anis, 10, 0, 0.1)

    o = Objective("rmse", (0.8, 0.5))
    assert o.per_log(0, s(0.5, 70, 0.7)) == pytest.approx(0.5 + MISS_M * 0.1, abs=1e-12)
    assert o.per_log(1, s(0.5, 70, 0.7)) == 0.5  # more availability than the baseline: no bonus
    assert o.per_log(0, s(math.nan, 0, 0.0)) == FAIL_M + MISS_M * 0.8  # never fixed
    assert o.per_log(0, s(25.0, 50, 0.8)) == FAIL_M  # diverged: capped, still worse than any fix
    assert o.of([s(0.5, 70, 0.7), s(0.3, 70, 0.7)]) == pytest.approx((0.7 + 0.3) / 2, abs=1e-12)
    n = Objective("nis", (0.8,))
    assert n.per_log(0, s(math.nan, 80, 0.8, anis=math.e**2)) == pytest.approx(2.0, abs=1e-12)
    assert n.per_log(0, s(math.nan, 80, 0.8, anis=math.e**-1)) == pytest.approx(1.0, abs=1e-12)


def test_search_spaces(tmp_path: Path) -> None:
    keys = filter_keys()
    for name, space in BUILTIN_SPACES.items():  # every built-in key exists and its default is inside
        for p in space:
            assert p.name in keys
            if p.kind == "choice":
                assert keys[p.name] in p.choices
            elif (name, p.name) != ("pf", "sector_grad"):  # 100 here; the PF's own default is 20
                assert p.low <= keys[p.name] <= p.high
    f = tmp_path / "space.toml"
    f.write_text('[wall_sigma_m]\nlow = 0.01\nhigh = 0.1\nlog = true\n[sector_grad]\nlow = 20\nhigh = 60\n'
                 '[ekf_sonar]\nchoices = ["walls", "echoes"]\n[particles]\nlow = 1000\nhigh = 4000\n')
    got = {p.name: p for p in load_space(f)}
    assert got["wall_sigma_m"] == Param("wall_sigma_m", "float", 0.01, 0.1, log=True)
    assert got["sector_grad"].kind == "int" and got["particles"].kind == "int"
    assert got["ekf_sonar"].choices == ("walls", "echoes")
    bad = {
        '[wall_sigma_mm]\nlow = 0.01\nhigh = 0.1\n': "unknown parameter filter.wall_sigma_mm (did you mean "
                                                     "wall_sigma_m?)",
        '[sector_grad]\nlow = 1.5\nhigh = 60\n': "low must be an integer",
        '[wall_sigma_m]\nlow = 0.1\nhigh = 0.01\n': "needs low < high",
        '[wall_sigma_m]\nlow = 0.0\nhigh = 0.1\nlog = true\n': "log needs low > 0",
        '[ekf_sonar]\nlow = 1\n': "unknown key 'low'",
        '[ekf_sonar]\nchoices = [1, 2]\n': "is not a str",
        '[seed]\nlow = 0\nhigh = 9\n': "cannot be tuned",
        '[wall_sigma_m]\nlow = 0.01\nhigh = 0.1\nspread = 2\n': "unknown key 'spread'",
    }
    for text, msg in bad.items():
        f.write_text(text)
        with pytest.raises(TuneError, match=msg.replace("(", r"\(").replace(")", r"\)").replace("?", r"\?")):
            load_space(f)
    with pytest.raises(TuneError, match="neither a built-in space"):
        load_space(tmp_path / "nothing.toml")


def _foreign_mcap(path: Path) -> Path:
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/other", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    return path


@pytest.mark.slow
def test_bad_input_one_line_nonzero_nothing_written(logs: list[Path], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a log\n")
    space = tmp_path / "space.toml"
    space.write_text("[wall_sigmaa_m]\nlow = 0.01\nhigh = 0.1\n")
    out = tmp_path / "out"
    cases = {
        "does not exist": [str(tmp_path / "missing.mcap")],
        "is not an MCAP file": [str(not_mcap)],
        "no sonar channel (/raw/sonar)": [str(_foreign_mcap(tmp_path / "foreign.mcap"))],
        "unknown parameter filter.wall_sigmaa_m": [str(logs[0]), "--params", str(space)],
        "unknown key filter.nope": [str(logs[0]), "--set", "filter.nope=1"],
        "gate_probability = 1.5": [str(logs[0]), "--params", str(_gate(tmp_path))],
    }
    for msg, argv in cases.items():
        rc = main(["tune", *argv, "--trials", "2", "--workers", "1", "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2, msg
        assert err.count("\n") == 1 and err.startswith("navfilter: error: ") and msg in err, err
        assert not out.exists() and not [p for p in tmp_path.iterdir() if ".part-" in p.name]


def _gate(tmp_path: Path) -> Path:
    p = tmp_path / "gate.toml"
    p.write_text("[gate_probability]\nlow = 0.9\nhigh = 1.5\n")
    return p


@pytest.mark.slow
def test_failure_during_the_run_leaves_nothing(logs: list[Path], tmp_path: Path) -> None:
    """An error after the cluster started and trials ran (here raised from the printing callback)
    removes the staging directory; the output directory never appears."""
    out = tmp_path / "out"

    def echo(line: str) -> None:
        if line[:5].strip() == "0":
            raise RuntimeError("stop after the first trial")

    with pytest.raises(RuntimeError, match="stop after the first trial"):
        tune(logs[:1], trials=2, workers=1, space=SPACE[:1], out_dir=out, echo=echo)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
