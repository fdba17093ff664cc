"""The report of a demo log, rendered in headless Chromium to a PNG a person can look at.

    .venv/bin/python bench/report_demo.py [LOG.mcap] [--out DIR] [--set SECTION.KEY=VALUE]...

LOG defaults to the bundled demo ``logs/demo-lawnmower.mcap``. The log is replayed (no new
log), the report written to DIR (default ``out/report-demo``), and the page loaded in headless
Chromium: every ``<img>`` must decode (``naturalWidth > 0``) and the whole page is captured to
``DIR/report.png``. Prints the replay, report and render times; exits 1 on a broken image, 2 without Chromium.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from navfilter.runtime.replay import replay
from navfilter.runtime.report import BrowserError, load_run_data, render, render_in_browser
from navfilter.runtime.runconfig import parse_set

REPO = Path(__file__).resolve().parents[1]


DEMO = REPO / "logs" / "demo-lawnmower.mcap"
"""The bundled demo (the README's main job replays it)."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", nargs="?", help="the log (default: the bundled demo)")
    ap.add_argument("--out", default=str(REPO / "out" / "report-demo"), help="report directory")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = Path(args.log) if args.log else DEMO
    overrides = {}
    for a in args.set:
        s, k, v = parse_set(a)
        overrides[(s, k)] = v
    t = time.perf_counter()
    result = replay(log, overrides=overrides, log_out=None)
    t_replay = time.perf_counter() - t
    print(result.summary())
    t, c = time.perf_counter(), time.process_time()
    rep = render(load_run_data(result), out)
    t_report, c_report = time.perf_counter() - t, time.process_time() - c
    print(f"report: {rep.page} ({len(rep.plots)} plots, not drawn: {[s[0] for s in rep.skipped]}) in "
          f"{t_report:.2f} s wall, {c_report:.2f} s CPU, for {result.log_span_s:.0f} s of log "
          f"(replay {t_replay:.2f} s)")
    shot = out / "report.png"
    t = time.perf_counter()
    try:
        states = render_in_browser(rep.page, shot)
    except BrowserError as e:
        print(f"cannot render: {e}", file=sys.stderr)
        return 2
    broken = [s for s in states if not s.ok]
    for s in states:
        print(f"  {s.file:22s} {s.natural_width:5d} × {s.natural_height:<5d} {'ok' if s.ok else 'BROKEN'}")
    print(f"rendered in headless Chromium in {time.perf_counter() - t:.1f} s: {shot}")
    if broken or len(states) != len(rep.plots):
        print(f"{len(broken)} broken image(s), {len(states)} images for {len(rep.plots)} plots",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
