"""Single-shot fixes by both pipelines on the paper's set-up, and the `navfilter fix` command.

The accuracy bounds are looser than bench/table2.py's goals (robust ≤ 0.05 m at p95 over 50 seeds)
because they hold on every one of a few seeds, not a percentile.
"""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from navfilter.runtime.cli import main
from navfilter.runtime.fixreport import run_both
from navfilter.runtime.scenarios import SCENARIOS

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ping-viewer"
EXAMPLE = Path(__file__).resolve().parents[1] / "navfilter" / "data" / "paper-pool.toml"
TOP_RIGHT, BOTTOM_RIGHT = 2, 1  # map corner indices of (25, 7) and (25, 0)


@pytest.fixture(scope="module", params=[0, 1, 2])
def outcomes(request):
    sc = SCENARIOS["paper"]
    return run_both(sc.scan(request.param), sc.mount, sc.pool, sc.truth.yaw_rad, sc.truth)


def test_paper_pipeline_reproduces_table2_setup(outcomes):
    paper, _ = outcomes
    assert paper.vehicle is not None, paper.reason
    np.testing.assert_allclose(paper.vehicle.xy_m, [21, 3], atol=0.10)
    np.testing.assert_allclose(paper.corners_r_m[TOP_RIGHT], [4, 4], atol=0.15)
    np.testing.assert_allclose(paper.corners_r_m[BOTTOM_RIGHT], [4, -3], atol=0.15)


def test_robust_extractor_is_centimetre_accurate(outcomes):
    _, robust = outcomes
    assert robust.vehicle is not None, robust.reason
    np.testing.assert_allclose(robust.vehicle.xy_m, [21, 3], atol=0.02)
    assert abs(robust.vehicle.yaw_rad) < math.radians(0.5)
    np.testing.assert_allclose(robust.corners_r_m[TOP_RIGHT], [4, 4], atol=0.05)
    # The rectangle's 180° twin fits the walls as well: it must be reported, not hidden.
    assert robust.ambiguous


@pytest.mark.parametrize("name", ["paper-yaw30", "l-pool"])
def test_robust_fix_in_other_scenarios(name):
    sc = SCENARIOS[name]
    _, robust = run_both(sc.scan(7), sc.mount, sc.pool, sc.truth.yaw_rad, sc.truth)
    assert robust.vehicle is not None, robust.reason
    np.testing.assert_allclose(robust.vehicle.xy_m, sc.truth.xy_m, atol=0.03)
    assert abs(robust.vehicle.yaw_rad - sc.truth.yaw_rad) < math.radians(1.0)
    assert robust.ambiguous == (len(sc.pool.symmetries) > 1)


def test_cli_prints_table2(capsys):
    assert main(["fix", "--scenario", "paper", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "Set Values" in out and "Absolute Estimation Error (robust)" in out
    auv = [line for line in out.splitlines() if line.startswith("Estimated Values (robust)")][0]
    assert float(auv.split()[-1]) == pytest.approx(21.0, abs=0.02)


def test_cli_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "navfilter.runtime.cli", "fix", "--seed", "1"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert "Table 2" in r.stdout


def test_cli_bad_map_fails_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[map]\npolygon = [[0, 0], [1, 0]]\n")
    assert main(["fix", "--map", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "map.polygon" in err


def test_cli_bin_without_map_is_refused(capsys):
    if not DATA.is_dir():
        pytest.skip("../shared/data is absent")
    assert main(["fix", "--bin", str(DATA / "pool-sector-5m.bin")]) == 2
    assert "--map" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["pool-sector-5m.bin", "full-turn-10m-in-air.bin"])
def test_cli_on_real_recordings_reports_no_fix_with_reason(name, capsys):
    """Neither recording sees a pool we have the map of: the answer is 'no fix' and why."""
    if not DATA.is_dir():
        pytest.skip("../shared/data is absent")
    code = main(["fix", "--bin", str(DATA / name), "--map", str(EXAMPLE)])
    out = capsys.readouterr().out
    assert code == 3
    assert out.count("no fix — ") == 2


def test_in_air_ring_down_gives_no_echoes():
    """The in-air recording has ring-down only: no beam may report a wall echo (a ring-down tail
    past the blanking range once made a false pool around the head)."""
    if not DATA.is_dir():
        pytest.skip("../shared/data is absent")
    from sonar.lines import LineConfig, detect_scan
    from sonar.pingviewer import read_pingviewer
    from sonar.scan import ScanAssembler

    scans = list(ScanAssembler().feed_all(read_pingviewer(DATA / "full-turn-10m-in-air.bin").pings()))
    turns = [s for s in scans if s.kind == "turn"]
    assert len(turns) == 2
    for s in turns:
        assert np.isfinite(detect_scan(s, LineConfig()).range_m).sum() <= 0.02 * s.n_pings
