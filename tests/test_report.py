"""Reports (navfilter.runtime.report) and Ping Viewer import (navfilter.runtime.pvimport).

- A 30 s simulated log, replayed: every plot is a PNG of sensible size and not blank, the page
  embeds exactly those bytes, the summary's accuracy is the replay's against the truth, and the
  robust extractor's fix on the report's sonar turns lies near the truth.
- A real Ping Viewer recording (``../shared/data``, skipped when absent): the imported log decodes
  to exactly ``read_pingviewer``'s pings; its report has the turn images and says it has no filter
  outputs; the command line writes it or fails with one line and nothing left behind.
- Headless Chromium (skipped without it, except under ``CI``): every ``<img>`` of the report decodes
  (``naturalWidth > 0``), and a page with a broken image is caught.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from navfilter.runtime.cli import main
from navfilter.runtime.ingest import SonarIngest
from navfilter.runtime.logfile import LogFile
from navfilter.runtime.replay import Accuracy, ReplayResult, replay
from navfilter.runtime.report import (
    HTML_NAME,
    ReportOutput,
    find_chromium,
    load_run_data,
    pick_scans,
    render,
    render_in_browser,
)
from navfilter.runtime.simlog import write_sim_log

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "ping-viewer"
SECTOR_BIN = DATA / "pool-sector-5m.bin"
TURN_BIN = DATA / "full-turn-10m-in-air.bin"
needs_data = pytest.mark.skipif(not SECTOR_BIN.exists(), reason=f"no recordings at {DATA}")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIXED_PLOTS = ("trajectory.png", "errors.png", "nis.png", "nees.png", "innovations.png")


def _imgs(page: Path) -> dict[str, bytes]:
    """``data-file`` → decoded bytes of every embedded image of the page."""
    text = page.read_text(encoding="utf-8")
    found = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"[^>]*data-file="([^"]+)"', text)
    assert len(found) == text.count("<img "), "every image is an embedded PNG"
    return {name: base64.b64decode(b64) for b64, name in found}


def _check_png(data: bytes, min_w: int, min_h: int) -> np.ndarray:
    assert data.startswith(PNG_MAGIC)
    im = Image.open(io.BytesIO(data))
    im.verify()
    im = Image.open(io.BytesIO(data)).convert("L")
    assert im.width >= min_w and im.height >= min_h, im.size
    a = np.asarray(im, dtype=np.float64)
    assert a.std() > 5.0, "a plot is not a blank image"
    return a


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> tuple[ReplayResult, ReportOutput]:
    d = tmp_path_factory.mktemp("sim")
    log = write_sim_log(d / "lawnmower.mcap", "lawnmower", 0, duration_s=30)
    result = replay(log, log_out=None)
    return result, render(load_run_data(result), d / "report")


def test_sim_report_has_every_plot_embedded(sim: tuple[ReplayResult, ReportOutput]) -> None:
    result, rep = sim
    out = rep.page.parent
    assert rep.page.name == HTML_NAME and not rep.skipped, rep.skipped
    turns = sorted(p.name for p in out.glob("sonar_turn_*.png"))
    assert len(turns) >= 2  # 30 s of 10 s turns
    files = sorted([*FIXED_PLOTS, *turns])
    assert sorted(p.file for p in rep.plots) == files
    assert sorted(p.name for p in out.glob("*.png")) == files
    embedded = _imgs(rep.page)
    assert sorted(embedded) == files
    for name in files:
        raw = (out / name).read_bytes()
        assert embedded[name] == raw, f"{name}: the page embeds the file's bytes"
        _check_png(raw, 800, 300)
    text = rep.page.read_text(encoding="utf-8")
    assert text.count("<figcaption>") == len(files)
    # The summary's figures are the replay's against the truth.
    assert result.truth is not None and result.identical()
    a = Accuracy.of(result.replayed, result.truth)
    assert f"RMSE {a.rmse_m:.3f} m, p95 {a.p95_m:.3f} m, max {a.max_m:.3f} m" in text
    p = result.counters["pipeline"]
    assert f"{p['updates_accepted']} accepted, {p['updates_rejected']} rejected" in text
    assert "none: the file is complete" in text
    # The NIS plot comes from the replay's own reports, as many as the pipeline counted.
    assert sum(r.accepted for r in result.reports) == p["updates_accepted"]


def test_sim_report_turns_match_the_truth(sim: tuple[ReplayResult, ReportOutput]) -> None:
    result, rep = sim
    assert rep.turns and all(t.pose_source == "truth" for t in rep.turns)
    assert result.truth is not None
    fixes = 0
    for t in rep.turns:
        mid = t.scan.n_pings // 2
        xy, yaw = result.truth.at(t.scan.t_ns[mid : mid + 1])
        assert t.reference_pose is not None
        np.testing.assert_allclose(t.reference_pose[:2], xy[0], atol=1e-9)
        assert t.robust_walls >= 2, "the lawnmower sees both long walls in every turn"
        if t.robust_fix_xy is not None:
            fixes += 1
            # De-skewed with the true motion and given the true yaw as the prior that picks among
            # the rectangle's symmetric solutions, one turn fixes the position to about 1 cm
            # (tolerance 10 cm).
            assert np.linalg.norm(t.robust_fix_xy - xy[0]) < 0.1, (t.robust_fix, xy[0])
    assert fixes >= 1


def test_report_without_truth_compares_with_the_original(sim: tuple[ReplayResult, ReportOutput],
                                                         tmp_path: Path) -> None:
    """A log with no truth: no NEES (said so), the error plot becomes replay − original."""
    result, _ = sim
    data = load_run_data(result)
    rep = render(dataclasses.replace(data, truth=None), tmp_path, n_turns=1)
    names = [p.file for p in rep.plots]
    assert "nees.png" not in names and not (tmp_path / "nees.png").exists()
    assert [s[0] for s in rep.skipped] == ["NEES"] and "no ground truth" in rep.skipped[0][1]
    errors = next(p for p in rep.plots if p.file == "errors.png")
    assert errors.title == "Replay against the original run"
    assert "identical to the original run, bit for bit" in rep.page.read_text(encoding="utf-8")
    assert rep.turns[0].pose_source == "estimate"


# ------------------------------------------------------------------------------ Ping Viewer


@needs_data
@pytest.mark.parametrize("name", ["pool-sector-5m.bin", "full-turn-10m-in-air.bin"])
def test_import_keeps_every_ping(name: str, tmp_path: Path) -> None:
    from sonar.pingviewer import read_pingviewer

    src = DATA / name
    out = tmp_path / "imported.mcap"
    assert main(["import-pingviewer", str(src), "--out", str(out)]) == 0
    expected = read_pingviewer(src).pings()
    ingest = SonarIngest()
    got = []
    with LogFile.open(out) as lf:
        assert lf.report.complete and lf.is_navfilter_log
        meta = lf.metadata["navfilter"]
        assert meta["mode"] == "import" and meta["map"] == "placeholder"
        for m in lf.messages(["/raw/sonar"]):
            got += ingest.feed(m.log_time_ns, m.data)
        n_scans = sum(1 for _ in lf.messages(["/sonar/ping"]))
    assert len(got) == len(expected) == n_scans > 0
    assert ingest.counters["checksum_errors"] == ingest.counters["garbage_bytes"] == 0
    for a, b in zip(got, expected, strict=True):
        assert (a.t_ns, a.angle_grad, a.sample_period_ticks, a.transmit_duration_us,
                a.transmit_frequency_khz, a.gain_setting, a.mode) == (
            b.t_ns, b.angle_grad, b.sample_period_ticks, b.transmit_duration_us,
            b.transmit_frequency_khz, b.gain_setting, b.mode)
        assert np.array_equal(a.intensities, b.intensities)


@needs_data
def test_imported_report_shows_turns_and_both_extractors(tmp_path: Path) -> None:
    log = tmp_path / "sector.mcap"
    rep_dir = tmp_path / "report"
    assert main(["import-pingviewer", str(SECTOR_BIN), "--out", str(log), "--report", str(rep_dir)]) == 0
    page = rep_dir / HTML_NAME
    text = page.read_text(encoding="utf-8")
    assert "no filter outputs" in text and "imported sonar recording" in text
    assert not any((rep_dir / f).exists() for f in FIXED_PLOTS)
    turns = sorted(p.name for p in rep_dir.glob("sonar_turn_*.png"))
    assert len(turns) == 3  # ~4.9 sweeps: the widest three
    embedded = _imgs(page)
    assert sorted(embedded) == turns
    for name in turns:
        _check_png(embedded[name], 1000, 500)
    # The recording sweeps 150-250 grad at 1 grad steps and 5 m; the report drew its widest sweeps.
    data = load_run_data(log)
    assert data.config.sonar.sector_grad == (150, 250) and data.config.sonar.step_grad == 1
    assert abs(data.config.sonar.range_m - 5.0) < 0.02
    scans = pick_scans(data.pings, 3)
    assert len(scans) == 3 and all(s.kind == "sector" and s.angular_span_grad() >= 90 for s in scans)
    # Both extractors ran on every sweep; the summary counts what each found.
    row = re.search(r"<th>sonar turns shown</th><td>([^<]*)</td>", text)
    assert row is not None and row.group(1).count("robust") == row.group(1).count("paper") == 3
    assert "robust extractor" in text and "the paper&#x27;s pipeline on the same pings" in text


@needs_data
def test_import_with_a_map_and_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "pool.toml"
    cfg.write_text('[map]\npolygon = [[0, 0], [25, 0], [25, 7], [0, 7]]\n[sonar]\nmount_yaw_deg = 180.0\n')
    out = tmp_path / "with-map.mcap"
    assert main(["import-pingviewer", str(TURN_BIN), "--out", str(out), "--config", str(cfg)]) == 0
    with LogFile.open(out) as lf:
        assert lf.metadata["navfilter"]["map"] == "config" and "/map" in lf.topics
    data = load_run_data(out)
    assert data.config.pool.polygon_m.shape == (4, 2) and data.config.sonar.mount.mount_yaw_deg == 180.0
    assert data.config.sonar.sector_grad is None and abs(data.config.sonar.range_m - 9.99) < 0.02
    capsys.readouterr()
    bad = tmp_path / "not-a-log.bin"
    bad.write_bytes(b"hello, not a recording\n" * 10)
    dst = tmp_path / "bad.mcap"
    assert main(["import-pingviewer", str(bad), "--out", str(dst)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a Ping Viewer sensor log" in err
    assert not dst.exists() and not dst.with_name(dst.name + ".part").exists()


# ----------------------------------------------------------------------------- Chromium


def _chromium() -> str:
    exe = find_chromium()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("CI: headless Chromium is required for the report render test (.ci/setup "
                        "installs the Debian package chromium)")
        pytest.skip("no Chromium (apt-get install chromium); the report render test needs it")
    return exe


DEMO = REPO / "logs" / "demo-lawnmower.mcap"
"""The bundled demo (the README's main job replays it)."""


def test_chromium_renders_every_plot(tmp_path: Path) -> None:
    """The bundled demo's report in headless Chromium."""
    exe = _chromium()
    rep = render(load_run_data(DEMO), tmp_path / "demo")
    assert {"trajectory.png", "errors.png", "nees.png"} <= {p.file for p in rep.plots}
    shot = tmp_path / "report.png"
    states = render_in_browser(rep.page, shot, browser=exe)
    assert sorted(s.file for s in states) == sorted(p.file for p in rep.plots)
    for s in states:
        assert s.ok, s
        w, h = Image.open(rep.page.parent / s.file).size
        assert (s.natural_width, s.natural_height) == (w, h)
    a = _check_png(shot.read_bytes(), 1200, 3000)  # the whole page, not only the first screen
    assert a.shape[0] >= sum(s.natural_height for s in states) * 0.5


def test_chromium_check_catches_a_broken_image(tmp_path: Path) -> None:
    exe = _chromium()
    good = base64.b64encode(_tiny_png()).decode()
    page = tmp_path / "page.html"
    page.write_text('<!DOCTYPE html><html><body>'
                    f'<img src="data:image/png;base64,{good}" data-file="good.png">'
                    '<img src="data:image/png;base64,iVBORw0KGgoAAAA=" data-file="broken.png">'
                    '<img src="missing.png" data-file="missing.png"></body></html>')
    states = {s.file: s for s in render_in_browser(page, browser=exe)}
    good_state = states["good.png"]
    assert good_state.ok and (good_state.natural_width, good_state.natural_height) == (3, 2)
    assert not states["broken.png"].ok and states["broken.png"].natural_width == 0
    assert not states["missing.png"].ok
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page.html"], "the probe copy is removed"


def _tiny_png() -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (3, 2), (200, 10, 10)).save(buf, format="PNG")
    return buf.getvalue()


def test_report_of_a_log_without_replay(sim: tuple[ReplayResult, ReportOutput], tmp_path: Path) -> None:
    """A log read as recorded: the same accuracy as the replay (which reproduced it bit for bit)."""
    result, _ = sim
    rep = render(load_run_data(result.log_in), tmp_path, n_turns=0)
    assert result.truth is not None
    a = Accuracy.of(result.original, result.truth)
    text = rep.page.read_text(encoding="utf-8")
    assert math.isfinite(a.rmse_m) and f"RMSE {a.rmse_m:.3f} m" in text
    assert "replay speed" not in text and "(simulation, scenario lawnmower seed 0)" in text
