"""navfilter replay: deterministic, changed configs, damaged logs recovered, bad input refused."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from navfilter.runtime.recorder import Recorder
from navfilter.runtime.replay import Accuracy, ReplayError, replay
from navfilter.runtime.simlog import write_sim_log

NAVFILTER = [sys.executable, "-m", "navfilter.runtime.cli"]


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    return write_sim_log(tmp_path_factory.mktemp("replay") / "lawn.mcap", "lawnmower", 2, duration_s=25.0)


@pytest.fixture(scope="module")
def full(sim_log):
    return replay(sim_log)


def test_replay_is_the_recorded_run_and_is_scored_against_the_truth(full):
    assert full.identical() and full.replayed.n > 100
    acc = Accuracy.of(full.replayed, full.truth, skip_s=10.0)
    assert acc.n > 50 and acc.fixed_fraction > 0.5
    # From 10 s after the first fix (the velocity converges only with the walls that follow it).
    assert acc.p95_m < 0.5


def test_changed_config_is_deterministic_and_differs(sim_log, tmp_path):
    ov = {("filter", "extractor"): "paper", ("filter", "wall_sigma_m"): 0.05}
    a = replay(sim_log, overrides=ov, log_out=tmp_path / "a.mcap")
    b = replay(tmp_path / "a.mcap")  # the new log replays to itself with its recorded config
    assert a.config.filter.extractor == "paper"
    assert np.array_equal(a.replayed.x, b.replayed.x) and b.identical()
    assert not a.identical()  # another config, other estimates than the original run
    assert "differs from the original run" in a.summary()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.02, 0.999))
def test_truncated_log_replays_a_prefix_of_the_full_run(sim_log, full, tmp_path, fraction):
    data = sim_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: max(8, int(len(data) * fraction))])
    r = replay(cut)  # never raises on a cut file
    assert not r.report.complete
    n = r.replayed.n
    assert n <= full.replayed.n
    # The recovered chunks are a prefix of the file, the pipeline is deterministic: the same
    # estimates as the full run, as far as they go.
    assert np.array_equal(r.replayed.x, full.replayed.x[:n])
    assert np.array_equal(r.replayed.t_ns, full.replayed.t_ns[:n])
    assert "damaged log" in r.summary()


def test_corrupt_chunk_is_skipped_and_said(sim_log, tmp_path):
    data = bytearray(sim_log.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = replay(bad)
    assert r.report.chunks_corrupt == 1
    assert "1 of" in r.summary() and r.replayed.n > 0


@pytest.mark.parametrize("damage", ["none", "truncated", "corrupt chunk"])
def test_decoding_in_a_second_process_replays_the_same(sim_log, tmp_path, damage):
    data = bytearray(sim_log.read_bytes())
    if damage == "truncated":
        data = data[: len(data) * 2 // 3]
    elif damage == "corrupt chunk":
        data[len(data) // 2] ^= 0xFF
    log = tmp_path / "in.mcap"
    log.write_bytes(bytes(data))
    here = replay(log, log_out=tmp_path / "here.mcap")
    there = replay(log, log_out=tmp_path / "there.mcap", decode_process=True)
    assert there.replayed.n > 100
    for a, b in ((here.replayed, there.replayed), (here.original, there.original)):
        assert np.array_equal(a.t_ns, b.t_ns) and np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    assert np.array_equal(here.truth.xy_m, there.truth.xy_m)
    assert here.counters == there.counters and here.report == there.report
    assert here.chunks == there.chunks
    assert here.summary().splitlines()[1:3] == there.summary().splitlines()[1:3]  # not the wall time
    # The new logs carry the same raw bytes: each replays to the same estimates again.
    again = replay(tmp_path / "there.mcap", decode_process=True)
    assert again.identical() and np.array_equal(again.replayed.x, here.replayed.x)


def test_a_decoding_process_that_dies_is_an_error(sim_log, monkeypatch):
    import os

    import navfilter.runtime.replay as rp

    monkeypatch.setattr(rp, "_decode_worker", lambda *a: os._exit(3))
    with pytest.raises(ReplayError, match="decoding process died"):
        replay(sim_log, decode_process=True)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*NAVFILTER, *args], capture_output=True, text=True, timeout=120)


def _mcap_from_another_program(path: Path) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone-else")
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 1, b'{"a": 1}', 1)
        w.finish()


def _log_without_sonar(path: Path) -> None:
    rec = Recorder(path, config_toml="", metadata={})
    rec.raw("mavlink", 1, b"\xfd\x00")
    rec.close()


@pytest.mark.parametrize(
    ("make", "args", "message"),
    [
        (lambda p: p.write_bytes(b"not an mcap file at all"), (), "not an MCAP file"),
        (_mcap_from_another_program, (), "no sonar channel"),
        (_log_without_sonar, (), "no sonar channel"),
        (None, ("--set", "filter.bogus=1"), "unknown key filter.bogus"),
        (None, ("--set", "sonar.range_m=far"), "sonar.range_m"),
        (None, ("--set", "filter"), "SECTION.KEY=VALUE"),
    ],
)
def test_bad_input_one_line_nonzero_nothing_left(sim_log, tmp_path, make, args, message):
    log = tmp_path / "in.mcap"
    if make is None:
        shutil.copy(sim_log, log)
    else:
        make(log)
    out = tmp_path / "out"
    before = set(tmp_path.rglob("*"))
    p = _cli("replay", str(log), "--quiet", "--report", str(out), *args)
    assert p.returncode == 2, p.stderr
    errors = [ln for ln in p.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and message in errors[0], p.stderr
    left = set(tmp_path.rglob("*")) - before
    assert not [f for f in left if f.is_file()], left  # nothing half-written


def test_replay_error_names_the_file(tmp_path):
    with pytest.raises(ReplayError, match="does not exist"):
        replay(tmp_path / "nope.mcap")
