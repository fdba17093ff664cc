"""``--report DIR``: PNG plots of a run and one self-contained HTML page that explains them.

:func:`write_report` takes a :class:`~navfilter.runtime.replay.ReplayResult`;
:func:`write_report_for_log` reads a log as it is, without replaying it (a live run, a simulated
one, or a Ping Viewer recording imported by :mod:`navfilter.runtime.pvimport`). Both write into
``out_dir``:

==========================  ===================================================================
file                        what it shows
==========================  ===================================================================
``trajectory.png``          map (pool polygon, obstacles), truth, estimate (fixed / not fixed),
                            95 % position ellipses every few seconds, heading ticks
``errors.png``              horizontal and yaw error against the truth with the filter's own
                            95 % bounds (without truth: the replay's difference from the original)
``nis.png``                 NIS of every update, one panel per landmark kind, with the per-update
                            χ² 95 % interval and the gate
``nees.png``                NEES of position (2 dof) and pose (3 dof) against the truth, χ² 95 %
``innovations.png``         innovation components per landmark kind with ±1.96 √S
``sonar_turn_<k>.png``      raw pings of a full turn as an intensity image in the body frame,
                            the robust extractor's walls and corners on the left, the paper's
                            edges and corners on the right, the map at the reference pose
``report.html``             the summary table and every image (base64, so the page works when
                            copied alone), each with what it shows and how to read it
==========================  ===================================================================

A plot that the log cannot support (no truth: no NEES; no estimates: no trajectory) is not drawn
and the page says why.

Bounds
------
Position ellipse and error radius: for a 2-D Gaussian, ``P(|e|_P ≤ k) = 1 − exp(−k²/2)``, so the
ellipse with semi-axes ``k √λ_i`` of ``P_xy`` (``k = √(−2 ln 0.05) = 2.448``) holds 95 % of the
probability; the error plot's band is the largest semi-axis, ``k √λ_max``, which a consistent
filter's horizontal error exceeds less than 5 % of the time. Yaw: ``±1.96 σ_ψ``.
NIS ``νᵀ S⁻¹ ν ~ χ²(m)`` and NEES ``ẽᵀ P⁻¹ ẽ ~ χ²(n)`` for a consistent filter; each panel shows
the two-sided 95 % interval ``[χ²_{0.025}(m), χ²_{0.975}(m)]`` of one value and names the mean with
the band of the mean (:mod:`navfilter.fusion.metrics`). NEES values of successive estimates are
strongly correlated, so the fraction inside is the readable figure, not the band of the mean.

Sonar turns
-----------
Pings are decoded from ``/raw/sonar`` (:class:`~navfilter.runtime.ingest.SonarIngest`) and cut into
turns by :class:`~sonar.scan.ScanAssembler` (sector sweeps when the head never turns fully). Each
ping is drawn at its body bearing, de-skewed to the pose at the middle ping of the turn
(``p_ref = d_i + R(δψ_i) p_i``, :func:`navfilter.fusion.deskew.relative_poses`) with the truth's
motion when the log has a truth, else the estimate's, else not at all (an imported recording: the
vehicle is taken as still). The intensity image is the maximum of the samples falling in each
pixel (every ping spread over its angular step). The same de-skewed pings go to both extractors
with the pipeline's settings (:class:`~navfilter.fusion.pipeline.PipelineConfig` ``lines`` and
``paper``): :func:`sonar.lines.extract_features` (+ :func:`sonar.lines.pose_fix`) and
:func:`sonar.paper.paper_features`, whose Step 4 gets the yaw of the same pose source (0 without
one).

Frames in the plots: seen from above, x to the right and y **downward** (the map and body frames
are NED/FRD, yaw clockwise), so the drawings are not mirrored.

Cost (measured on the 2-core development machine): a 60 s simulated lawnmower log gives its 8
plots and the page in 2.6 s of CPU (reading the log 0.5 s, three sonar turns 0.5 s each); BLAS and
OpenMP are held to one thread meanwhile (:func:`render`). ``bench/report_demo.py`` prints it.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
import subprocess
import tempfile
import textwrap
import time
import tomllib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import PowerNorm
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from navfilter.core.measurement import UpdateReport
from navfilter.core.state import State
from navfilter.fusion.deskew import relative_poses
from navfilter.fusion.metrics import chi2_band, nees, nis_consistency
from navfilter.fusion.pipeline import PipelineConfig
from navfilter.runtime.ingest import SonarIngest
from navfilter.runtime.logfile import LogError, LogFile, LogReport
from navfilter.runtime.replay import (
    Accuracy,
    ReplayError,
    ReplayResult,
    Track,
    Truth,
    config_of,
    read_track,
    read_truth,
)
from navfilter.runtime.runconfig import ConfigError, RunConfig
from sonar.errors import SonarError
from sonar.geometry import GRAD_PER_TURN, rotation, wrap_angle
from sonar.lines import extract_features, pose_fix
from sonar.paper import paper_features, paper_points
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.scan import Scan, ScanAssembler

__all__ = [
    "HTML_NAME",
    "BrowserError",
    "ImageState",
    "ReportError",
    "ReportOutput",
    "RunData",
    "render",
    "find_chromium",
    "load_run_data",
    "render_in_browser",
    "write_report",
    "write_report_for_log",
]

HTML_NAME = "report.html"
ELLIPSE_K = math.sqrt(-2.0 * math.log(0.05))
"""Scale of the 95 % position ellipse and error radius (module docstring)."""
Z95 = 1.959963984540054
"""Two-sided 95 % quantile of a Gaussian (yaw and innovation bands)."""
DPI = 100
MAX_ELLIPSES = 24
_FIXED = "#1f5fbf"
_LOST = "#e07b00"
_REJECT = "#d62728"
_COMPONENTS: dict[str, tuple[tuple[str, float], ...]] = {
    # kind → (label, scale) per innovation component: angles are shown in degrees.
    "compass": (("yaw (°)", math.degrees(1.0)),),
    "depth": (("depth (m)", 1.0),),
    "wall": (("distance d (m)", 1.0), ("normal angle α (°)", math.degrees(1.0))),
    "corner": (("body x (m)", 1.0), ("body y (m)", 1.0)),
}


class ReportError(Exception):
    """The log cannot be reported on (one line naming the file and the problem)."""


# ------------------------------------------------------------------------------------ data


@dataclass(frozen=True, eq=False)
class RunData:
    """Everything a report draws, gathered from a replay or read from a log.

    ``track`` is the run's estimate (the replay's, or the log's own); ``original`` the recorded
    run's estimate when ``track`` is a replay (else None); ``pings`` decoded from ``/raw/sonar``;
    ``map_placeholder`` true when the log's map is a stand-in (imported recordings).
    """

    log_path: Path
    kind: str
    config: RunConfig
    metadata: Mapping[str, Mapping[str, str]]
    log_report: LogReport
    track: Track
    original: Track | None
    truth: Truth | None
    reports: tuple[UpdateReport, ...]
    counters: Mapping[str, Any]
    pings: tuple[Ping, ...]
    sonar_counters: Mapping[str, int]
    map_placeholder: bool
    replay: ReplayResult | None = None
    recorded_config: Mapping[str, Any] = field(default_factory=dict)

    @property
    def t0_ns(self) -> int:
        """The report's time origin: the earliest ping, estimate or truth sample."""
        firsts = [int(a[0]) for a in (np.array([p.t_ns for p in self.pings[:1]], dtype=np.int64),
                                      self.track.t_ns,
                                      self.truth.t_ns if self.truth is not None else np.zeros(0))
                  if len(a)]
        return min(firsts) if firsts else 0

    @property
    def span_s(self) -> float:
        lasts = [int(a[-1]) for a in (np.array([p.t_ns for p in self.pings[-1:]], dtype=np.int64),
                                      self.track.t_ns,
                                      self.truth.t_ns if self.truth is not None else np.zeros(0))
                 if len(a)]
        return (max(lasts) - self.t0_ns) / 1e9 if lasts else 0.0


def _reports_of(lf: LogFile) -> tuple[UpdateReport, ...]:
    """``/filter/updates`` as UpdateReports (JSON ``null``, a non-finite value, → NaN)."""
    out: list[UpdateReport] = []
    for m in lf.messages(["/filter/updates"]):
        for r in lf.decode_json(m).get("reports", ()):
            y = np.array(r.get("innovation") or [], dtype=np.float64).reshape(-1)
            S = np.array(r.get("S") or [], dtype=np.float64).reshape(y.shape[0], y.shape[0])
            nis_v = r.get("nis")
            out.append(UpdateReport(int(r["t_ns"]), str(r["landmark_id"]), bool(r["accepted"]),
                                    str(r.get("reason", "")), y, S,
                                    math.nan if nis_v is None else float(nis_v)))
    return tuple(out)


def _counters_of(lf: LogFile) -> dict[str, Any]:
    """The navigator counters of the last ``counters`` event (empty when there is none)."""
    found: dict[str, Any] = {}
    for m in lf.messages(["/events"]):
        d = lf.decode_json(m)
        if d.get("kind") == "counters" and isinstance(d.get("detail"), dict):
            found = dict(d["detail"].get("navigator", d["detail"]))
    return found


def _pings_of(lf: LogFile) -> tuple[tuple[Ping, ...], dict[str, int]]:
    ingest = SonarIngest()
    pings: list[Ping] = []
    for m in lf.messages(["/raw/sonar"]):
        pings.extend(ingest.feed(m.log_time_ns, m.data))
    return tuple(pings), ingest.counters


def _recorded_table(lf: LogFile) -> dict[str, Any]:
    text = lf.metadata.get("config", {}).get("toml")
    if not text:
        return {}
    try:
        return dict(tomllib.loads(text))
    except tomllib.TOMLDecodeError:
        return {}


def _open(path: Path) -> LogFile:
    try:
        return LogFile.open(path)
    except LogError as e:
        raise ReportError(str(e)) from None


def load_run_data(source: ReplayResult | str | Path) -> RunData:
    """Gather what the report needs from a replay result or from a log file (read, not replayed)."""
    if isinstance(source, ReplayResult):
        r = source
        with _open(r.log_in) as lf:
            pings, sc = _pings_of(lf)
            meta = {k: dict(v) for k, v in lf.metadata.items()}
            recorded = _recorded_table(lf)
        reports = r.reports
        if not reports and r.log_out is not None and r.log_out.exists():
            with _open(r.log_out) as lo:
                reports = _reports_of(lo)
        return RunData(r.log_in, "replay", r.config, meta, r.report, r.replayed, r.original, r.truth,
                       reports, dict(r.counters), pings, sc, _placeholder(meta), r, recorded)
    path = Path(source)
    with _open(path) as lf:
        if "/raw/sonar" not in lf.topics and "/filter/estimate" not in lf.topics:
            raise ReportError(f"{path}: neither sonar data (/raw/sonar) nor estimates "
                              f"(/filter/estimate): nothing to report")
        try:
            cfg = config_of(lf, None, {})
        except (ReplayError, ConfigError) as e:
            raise ReportError(f"{path}: {e}") from None
        meta = {k: dict(v) for k, v in lf.metadata.items()}
        pings, sc = _pings_of(lf)
        data = RunData(path, meta.get("navfilter", {}).get("mode", "log"), cfg, meta, lf.report,
                       read_track(lf), None, read_truth(lf), _reports_of(lf), _counters_of(lf),
                       pings, sc, _placeholder(meta), None, _recorded_table(lf))
    return data


def _placeholder(meta: Mapping[str, Mapping[str, str]]) -> bool:
    return meta.get("navfilter", {}).get("map") == "placeholder"


# --------------------------------------------------------------------------------- helpers


def _t_s(data: RunData, t_ns: NDArray[np.int64] | int) -> Any:
    return (np.asarray(t_ns, dtype=np.int64) - data.t0_ns) / 1e9


def _ellipse_axes(P2: NDArray[np.float64]) -> tuple[float, float, float] | None:
    """Semi-axes (k √λ, largest first) and the angle (deg, data frame) of the 95 % ellipse."""
    if not np.all(np.isfinite(P2)):
        return None
    w, v = np.linalg.eigh(0.5 * (P2 + P2.T))
    if w[0] < 0:
        return None
    return (ELLIPSE_K * math.sqrt(w[1]), ELLIPSE_K * math.sqrt(w[0]),
            math.degrees(math.atan2(v[1, 1], v[0, 1])))


def _r95(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """``k √λ_max(P_xy)`` of every estimate (NaN for a non-finite covariance)."""
    Pxy = P[:, [State.X, State.Y]][:, :, [State.X, State.Y]]
    ok = np.all(np.isfinite(Pxy), axis=(1, 2))
    out = np.full(P.shape[0], np.nan)
    if np.any(ok):
        lam = np.linalg.eigvalsh(0.5 * (Pxy[ok] + np.transpose(Pxy[ok], (0, 2, 1))))[:, -1]
        out[ok] = ELLIPSE_K * np.sqrt(np.maximum(lam, 0.0))
    return out


def _nan_where(a: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    b = np.array(a, dtype=np.float64)
    b[mask] = np.nan
    return b


def _shade_unfixed(ax: Any, t_s: NDArray[np.float64], fixed: NDArray[np.bool_], label: bool) -> None:
    """Grey spans where the pipeline had no fix."""
    if t_s.size == 0:
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[1], fixed.astype(np.int8), [1]])))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=False)):
        ax.axvspan(t_s[a], t_s[min(b, len(t_s) - 1)], color="0.85", zorder=0,
                   label="no fix" if label and k == 0 else None)


def _log_y(ax: Any) -> None:
    """Log y axis with plain tick labels (0.01, 1, 100): the default ones go through mathtext,
    whose parser costs about a second per figure."""
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI)


def _kind(landmark_id: str) -> str:
    return landmark_id.split(":", 1)[0]


def _fmt(v: float, unit: str = "", digits: int = 3) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}{unit}"


@dataclass(frozen=True)
class Plot:
    """One drawn figure: its file, title and what it shows / how to read it."""

    file: str
    title: str
    caption: str


# ------------------------------------------------------------------------------ trajectory


def _map_extent(pool: PoolMap, *xy: NDArray[np.float64]) -> tuple[float, float, float, float]:
    pts = [pool.polygon_m] + [a for a in xy if a.size]
    allp = np.concatenate(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * float(max(hi - lo)) + 0.5
    return float(lo[0] - pad), float(hi[0] + pad), float(lo[1] - pad), float(hi[1] + pad)


def _draw_map(ax: Any, pool: PoolMap, placeholder: bool) -> None:
    poly = np.vstack([pool.polygon_m, pool.polygon_m[:1]])
    ax.fill(poly[:, 0], poly[:, 1], color="#d8ecf7", zorder=0)
    ax.plot(poly[:, 0], poly[:, 1], color="k", lw=2,
            label="map (placeholder)" if placeholder else "pool walls")
    for k, seg in enumerate(pool.obstacles_m):
        ax.plot(seg[:, 0], seg[:, 1], color="#8c564b", lw=3, label="obstacle" if k == 0 else None)


def plot_trajectory(data: RunData, path: Path) -> Plot | str:
    tr = data.track
    if tr.n == 0:
        return "no estimates in this log (no filter ran on it), so there is no trajectory to draw"
    pool = data.config.pool
    xy = tr.x[:, [State.X, State.Y]]
    truth_xy = data.truth.xy_m if data.truth is not None else np.zeros((0, 2))
    x0, x1, y0, y1 = _map_extent(pool, xy[tr.fixed], truth_xy)
    aspect = (y1 - y0) / (x1 - x0)
    w_in = 11.0
    fig = Figure(figsize=(w_in, min(11.0, max(4.0, w_in * aspect * 0.92 + 1.6))))
    ax = fig.add_subplot()
    _draw_map(ax, pool, data.map_placeholder)
    if data.truth is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], color="k", lw=1.0, ls="--", label="truth")
    if data.original is not None and data.original.n and not _identical(data):
        oxy = data.original.x[:, [State.X, State.Y]]
        ax.plot(*_nan_where(oxy, ~data.original.fixed[:, None].repeat(2, 1)).T, color="0.5", lw=1.0,
                label="original run (fixed)")
    ax.plot(*_nan_where(xy, ~tr.fixed[:, None].repeat(2, 1)).T, color=_FIXED, lw=1.6,
            label="estimate, fixed")
    if np.any(~tr.fixed):
        unf = _nan_where(xy, tr.fixed[:, None].repeat(2, 1))
        ax.plot(*unf.T, color=_LOST, lw=1.0, ls=":", label="estimate, no fix")
    t_s = _t_s(data, tr.t_ns)
    span = float(t_s[-1] - t_s[0]) if tr.n > 1 else 0.0
    period = max(2.0, math.ceil(span / MAX_ELLIPSES))
    picks = np.unique(np.searchsorted(t_s, np.arange(t_s[0], t_s[-1] + 1e-9, period)))
    picks = picks[picks < tr.n]
    drawn = {True: False, False: False}
    yaw = tr.x[:, State.YAW]
    for i in picks:
        e = _ellipse_axes(tr.P[i][np.ix_([State.X, State.Y], [State.X, State.Y])])
        fx = bool(tr.fixed[i])
        if e is not None and e[0] < 3.0 * max(x1 - x0, y1 - y0):
            lab = None if drawn[fx] else f"95 % ellipse every {period:g} s" + ("" if fx else " (no fix)")
            drawn[fx] = True
            ax.add_patch(Ellipse((xy[i, 0], xy[i, 1]), 2 * e[0], 2 * e[1], angle=e[2], fill=False,
                                 color=_FIXED if fx else _LOST, lw=1.0, label=lab))
        L = 0.04 * max(x1 - x0, y1 - y0)
        ax.plot([xy[i, 0], xy[i, 0] + L * math.cos(yaw[i])], [xy[i, 1], xy[i, 1] + L * math.sin(yaw[i])],
                color=_FIXED if fx else _LOST, lw=1.2)
    first_fix = np.flatnonzero(tr.fixed)
    if first_fix.size:
        i = int(first_fix[0])
        ax.plot(xy[i, 0], xy[i, 1], "o", color=_FIXED, ms=7, label=f"first fix ({t_s[i]:.1f} s)")
    if data.truth is not None:
        ax.plot(truth_xy[0, 0], truth_xy[0, 1], "k^", ms=7, label="start (truth)")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)  # y downward: seen from above in the NED-aligned map frame
    ax.set_aspect("equal")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m), downward")
    ax.grid(True, lw=0.3)
    ax.set_title("Trajectory over the map (seen from above)")
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    _save(fig, path)
    cap = ("The pool as the config's map (black outline, obstacles brown), seen from above with x to the "
           "right and y downward, so the drawing is not mirrored. ")
    if data.truth is not None:
        cap += "The dashed black line is the true path. "
    cap += (f"The blue line is the estimate while the pipeline had a fix (orange dotted: no fix), with "
            f"the 95 % position ellipse and a heading tick every {period:g} s: the true path should "
            "stay inside the ellipses about 19 times out of 20. A large ellipse is an uncertain "
            "estimate; a path outside small ellipses is an overconfident one.")
    if data.original is not None and data.original.n and not _identical(data):
        cap += " The grey line is the original run's estimate, for comparison with this replay."
    if data.map_placeholder:
        cap += " The map is a placeholder (the log carries no map), so the positions mean nothing."
    return Plot(path.name, "Trajectory", cap)


def _identical(data: RunData) -> bool:
    return data.replay is not None and data.replay.identical()


# ------------------------------------------------------------------------------------ errors


def plot_errors(data: RunData, path: Path) -> Plot | str:
    tr = data.track
    if tr.n == 0:
        return "no estimates, so no error to plot"
    truth = data.truth
    r95 = _r95(tr.P)
    t_s = _t_s(data, tr.t_ns)
    if truth is not None:
        inside = (tr.t_ns >= truth.t_ns[0]) & (tr.t_ns <= truth.t_ns[-1])
        if not np.any(inside):
            return "the estimates and the truth do not overlap in time"
        txy, tyaw = truth.at(tr.t_ns[inside])
        e = np.hypot(*(tr.x[inside][:, [State.X, State.Y]] - txy).T)
        dyaw = np.degrees(wrap_angle(tr.x[inside][:, State.YAW] - tyaw))
        s_yaw = np.degrees(np.sqrt(np.maximum(tr.P[inside][:, State.YAW, State.YAW], 0.0)))
        ts, fx = t_s[inside], tr.fixed[inside]
        fig = Figure(figsize=(11, 6.4))
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        _shade_unfixed(ax1, ts, fx, True)
        _shade_unfixed(ax2, ts, fx, False)
        ax1.fill_between(ts, 0, r95[inside], color=_FIXED, alpha=0.18, lw=0,
                         label="filter's 95 % radius  k·√λmax(Pxy)")
        ax1.plot(ts, e, color=_FIXED, lw=1.0, label="horizontal error |p̂ − p|")
        orig = data.original
        if orig is not None and orig.n and not _identical(data):
            oin = (orig.t_ns >= truth.t_ns[0]) & (orig.t_ns <= truth.t_ns[-1])
            oxy, _ = truth.at(orig.t_ns[oin])
            ax1.plot(_t_s(data, orig.t_ns[oin]), np.hypot(*(orig.x[oin][:, [State.X, State.Y]] - oxy).T),
                     color="0.45", lw=0.8, label="original run's error")
        a = Accuracy.of(tr, truth)
        cap_max = float(np.nanpercentile(np.where(fx, e, np.nan), 99)) if np.any(fx) else float(np.max(e))
        ax1.set_ylim(0, max(0.05, 1.6 * cap_max))
        ax1.set_ylabel("horizontal error (m)")
        ax1.set_title(f"Error against the truth — fixed estimates: RMSE {_fmt(a.rmse_m, ' m')}, "
                      f"p95 {_fmt(a.p95_m, ' m')}, max {_fmt(a.max_m, ' m')}", fontsize=10)
        ax1.legend(loc="upper right", fontsize=8)
        ax2.fill_between(ts, -Z95 * s_yaw, Z95 * s_yaw, color=_FIXED, alpha=0.18, lw=0, label="±1.96 σψ")
        ax2.plot(ts, dyaw, color=_FIXED, lw=1.0, label="yaw error ψ̂ − ψ")
        ylim = float(np.nanpercentile(np.abs(np.where(fx, dyaw, np.nan)), 99)) if np.any(fx) else 10.0
        ax2.set_ylim(-max(1.0, 1.6 * ylim), max(1.0, 1.6 * ylim))
        ax2.set_ylabel("yaw error (°)")
        ax2.set_xlabel("time since the start of the log (s)")
        ax2.set_title(f"yaw RMSE {_fmt(a.yaw_rmse_deg, '°', 2)}", fontsize=10)
        ax2.legend(loc="upper right", fontsize=8)
        for ax in (ax1, ax2):
            ax.grid(True, lw=0.3)
        fig.tight_layout()
        _save(fig, path)
        return Plot(path.name, "Error against the truth", (
            "Top: the horizontal distance between the estimate and the true position over time; the "
            "blue band is the 95 % radius the filter itself claims (the long axis of its ellipse). "
            "A consistent filter's error stays inside the band about 95 % of the time: an error "
            "that keeps leaving it means the covariance is too small (overconfident), an error far "
            "below a wide band means it is too cautious. Bottom: the yaw error with ±1.96 σ. Grey "
            "spans are times without a fix, where the estimate is not meant to be used. The title "
            "gives RMSE, 95th percentile and maximum over the fixed estimates."))
    orig = data.original
    if orig is None or orig.n == 0:
        return "no ground truth and no original run to compare with"
    common, ia, ib = np.intersect1d(orig.t_ns, tr.t_ns, return_indices=True)
    if common.size == 0:
        return "no ground truth, and the replay has no estimate time in common with the original run"
    d = np.hypot(*(orig.x[ia][:, [State.X, State.Y]] - tr.x[ib][:, [State.X, State.Y]]).T)
    dyaw = np.degrees(wrap_angle(orig.x[ia][:, State.YAW] - tr.x[ib][:, State.YAW]))
    ts = _t_s(data, common)
    fig = Figure(figsize=(11, 6.0))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    _shade_unfixed(ax1, ts, tr.fixed[ib], True)
    ax1.fill_between(ts, 0, r95[ib], color=_FIXED, alpha=0.18, lw=0, label="replay's 95 % radius")
    ax1.plot(ts, d, color=_FIXED, lw=1.0, label="|replay − original| position")
    ax1.set_ylabel("difference (m)")
    same = ("identical bit for bit" if _identical(data)
            else f"median {np.median(d):.3f} m, max {d.max():.3f} m")
    ax1.set_title(f"Replay against the original run (no ground truth): {same}", fontsize=10)
    ax1.legend(loc="upper right", fontsize=8)
    ax2.plot(ts, dyaw, color=_FIXED, lw=1.0)
    ax2.set_ylabel("yaw difference (°)")
    ax2.set_xlabel("time since the start of the log (s)")
    for ax in (ax1, ax2):
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    _save(fig, path)
    return Plot(path.name, "Replay against the original run", (
        "The log has no ground truth, so this compares the replay with the run that was recorded, at "
        "the estimate times they share: how far the position (top) and the yaw (bottom) moved with "
        "the new configuration. Zero everywhere means the replay reproduced the run; the blue band, "
        "the replay's own 95 % radius, gives the scale of a difference that matters."))


# ---------------------------------------------------------------------------- NIS and NEES


def _without_innovation(data: RunData) -> str:
    """A sentence on the updates that carry no innovation (the particle filter's echo likelihood
    weights), which the NIS and innovation plots cannot show."""
    empty = Counter(_kind(r.landmark_id) for r in data.reports if not r.innovation.size)
    if not empty:
        return ""
    return (" Not shown: " + ", ".join(f"{n} {k} updates" for k, n in empty.most_common())
            + " without an innovation (likelihood weightings of the particles, not Kalman updates).")


def _kinds(reports: Sequence[UpdateReport]) -> list[str]:
    order = ["compass", "depth", "wall", "corner", "echoes"]
    present = Counter(_kind(r.landmark_id) for r in reports)
    return [k for k in order if k in present] + sorted(k for k in present if k not in order)


def plot_nis(data: RunData, path: Path) -> Plot | str:
    reps = [r for r in data.reports if r.innovation.size]
    if not reps:
        return "no update reports with an innovation in this run." + _without_innovation(data)
    kinds = _kinds(reps)
    gate_p = float(data.config.pipeline_config().gate_probability)
    fig = Figure(figsize=(11, 2.3 * len(kinds) + 0.9))
    axes = np.atleast_1d(fig.subplots(len(kinds), 1, sharex=True, squeeze=False)[:, 0])
    from scipy import stats

    lines = []
    for ax, kind in zip(axes, kinds, strict=True):
        rs = [r for r in reps if _kind(r.landmark_id) == kind]
        t = _t_s(data, np.array([r.t_ns for r in rs], dtype=np.int64))
        v = np.array([r.nis for r in rs])
        m = np.array([r.innovation.size for r in rs])
        acc = np.array([r.accepted for r in rs])
        order = np.argsort(t, kind="stable")
        t, v, m, acc = t[order], v[order], m[order], acc[order]
        lo = stats.chi2.ppf(0.025, m)
        hi = stats.chi2.ppf(0.975, m)
        gate = stats.chi2.ppf(gate_p, m)
        ax.plot(t, np.clip(v, 1e-4, None), ".", color=_FIXED, ms=3, label="NIS, accepted")
        if np.any(~acc):
            ax.plot(t[~acc], np.clip(v[~acc], 1e-4, None), "x", color=_REJECT, ms=5,
                    label=f"rejected ({int((~acc).sum())})")
        ax.plot(t, lo, color="k", lw=0.8, ls="--", label="95 % interval of one value")
        ax.plot(t, hi, color="k", lw=0.8, ls="--")
        ax.plot(t, gate, color=_REJECT, lw=0.8, ls=":", label=f"gate χ²({gate_p:g})")
        _log_y(ax)
        top = np.nanmax(np.concatenate([gate, v[np.isfinite(v)]]))
        ax.set_ylim(max(1e-4, 0.5 * float(np.nanmin(np.concatenate([lo, np.clip(v, 1e-4, None)])))),
                    30.0 * float(top))  # headroom for the legend above the gate
        ax.grid(True, lw=0.3, which="both")
        ax.set_ylabel("NIS")
        dims = np.unique(m)
        ok = np.isfinite(v) & acc
        if dims.size == 1 and np.any(ok):
            cs = nis_consistency(v[ok], int(dims[0]))
            inside = float(np.mean((v[ok] >= lo[ok]) & (v[ok] <= hi[ok])))
            title = (f"{kind} ({int(dims[0])}-D, {len(rs)} updates): mean NIS {cs.mean:.2f} "
                     f"(95 % band of the mean [{cs.lo:.2f}, {cs.hi:.2f}]), {100 * inside:.0f} % of "
                     f"accepted values inside the interval (95 % expected)")
            lines.append(f"{kind}: mean NIS {cs.mean:.2f} for {int(dims[0])} dof, band [{cs.lo:.2f}, "
                         f"{cs.hi:.2f}]")
        else:
            title = f"{kind} ({len(rs)} updates, dimensions {', '.join(map(str, dims[:6]))})"
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("time since the start of the log (s)")
    fig.tight_layout()
    _save(fig, path)
    return Plot(path.name, "NIS per update", (
        "Each dot is one measurement update: its normalised innovation squared νᵀS⁻¹ν, how surprising "
        "the measurement was given the filter's own uncertainty, on a log scale, one panel per kind of "
        "landmark. For a consistent filter the values follow χ²(m) (m = measurement dimension): 95 % "
        "of them between the dashed lines, with a mean of about m. Values crowding above the upper "
        "line mean the filter is overconfident or the measurement noise too small; values crowding "
        "below the lower line mean it is too cautious. Red crosses are updates the gate (dotted) or "
        "another check rejected." + _without_innovation(data)))


def plot_nees(data: RunData, path: Path) -> Plot | str:
    tr, truth = data.track, data.truth
    if truth is None:
        return "no ground truth in this log, so the estimation error (NEES) cannot be computed"
    sel = tr.fixed & (tr.t_ns >= truth.t_ns[0]) & (tr.t_ns <= truth.t_ns[-1])
    if not np.any(sel):
        return "no fixed estimate within the truth's time span"
    txy, tyaw = truth.at(tr.t_ns[sel])
    x = tr.x[sel]
    P = tr.P[sel]
    pos = [State.X, State.Y]
    pose = [State.X, State.Y, State.YAW]
    e_pos = x[:, pos] - txy
    e_pose = np.column_stack([e_pos, x[:, State.YAW] - tyaw])
    n_pos = nees(e_pos, P[:, pos][:, :, pos])
    n_pose = nees(e_pose, P[:, pose][:, :, pose], angular=(False, False, True))
    ts = _t_s(data, tr.t_ns[sel])
    fig = Figure(figsize=(11, 5.6))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, vals, dof, name in ((axes[0], n_pos, 2, "position (x, y)"),
                                (axes[1], n_pose, 3, "pose (x, y, ψ)")):
        lo, hi = chi2_band(dof, 1)
        ok = np.isfinite(vals)
        ax.plot(ts, np.clip(vals, 1e-4, None), ".", color=_FIXED, ms=2, label="NEES")
        ax.axhline(lo, color="k", lw=0.8, ls="--", label="95 % interval of one value")
        ax.axhline(hi, color="k", lw=0.8, ls="--")
        ax.axhline(dof, color="0.4", lw=0.8, label=f"expected mean {dof}")
        _log_y(ax)
        ax.grid(True, lw=0.3, which="both")
        ax.set_ylabel("NEES")
        inside = float(np.mean((vals[ok] >= lo) & (vals[ok] <= hi))) if np.any(ok) else math.nan
        mean = float(np.mean(vals[ok])) if np.any(ok) else math.nan
        ax.set_title(f"{name}, {dof} dof: mean {mean:.2f}, {100 * inside:.0f} % inside "
                     f"[{lo:.3f}, {hi:.2f}] (95 % expected), {int((~ok).sum())} not finite", fontsize=9)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time since the start of the log (s)")
    fig.tight_layout()
    _save(fig, path)
    rate_hz = (len(ts) - 1) / float(ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0
    return Plot(path.name, "NEES against the truth", (
        "The normalised estimation error squared ẽᵀP⁻¹ẽ of every fixed estimate: the true error "
        "measured in units of the filter's own covariance, for the position (top, χ²(2)) and the "
        "position with yaw (bottom, χ²(3)). A consistent filter keeps 95 % of the values between "
        "the dashed lines with a mean near the grey line. Values mostly above: the filter is more "
        "certain than it should be; mostly below: it is too cautious. Successive values are strongly "
        f"correlated ({rate_hz:.0f} estimates a second), so read the fraction inside, not single spikes."))


def plot_innovations(data: RunData, path: Path) -> Plot | str:
    reps = [r for r in data.reports if r.innovation.size]
    if not reps:
        return "no update reports with an innovation in this run." + _without_innovation(data)
    panels: list[tuple[str, int, str, float]] = []
    for kind in _kinds(reps):
        comps = _COMPONENTS.get(kind)
        dims = {r.innovation.size for r in reps if _kind(r.landmark_id) == kind}
        if comps is not None and dims == {len(comps)}:
            panels += [(kind, c, lab, sc) for c, (lab, sc) in enumerate(comps)]
        else:
            panels.append((kind, -1, "innovation (all components)", 1.0))
    fig = Figure(figsize=(11, 2.0 * len(panels) + 0.9))
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0])
    colours = ["#1f77b4", "#2ca02c", "#9467bd", "#17becf", "#8c564b", "#bcbd22", "#e377c2", "#7f7f7f"]
    for ax, (kind, c, label, scale) in zip(axes, panels, strict=True):
        rs = [r for r in reps if _kind(r.landmark_id) == kind]
        ids = sorted({r.landmark_id for r in rs}, key=lambda s: (len(s), s))
        for j, lid in enumerate(ids):
            sub = [r for r in rs if r.landmark_id == lid]
            t = _t_s(data, np.array([r.t_ns for r in sub], dtype=np.int64))
            if c >= 0:
                y = np.array([r.innovation[c] for r in sub]) * scale
                s = np.sqrt(np.maximum([r.S[c, c] for r in sub], 0.0)) * scale
            else:
                t = np.repeat(t, [r.innovation.size for r in sub])
                y = np.concatenate([r.innovation for r in sub])
                s = np.sqrt(np.maximum(np.concatenate([np.diag(r.S) for r in sub]), 0.0))
            acc = np.repeat([r.accepted for r in sub], 1 if c >= 0 else [r.innovation.size for r in sub])
            col = colours[j % len(colours)]
            if len(t) > 60:  # dense: the ±1.96 √S range as two thin lines
                ax.plot(t[acc], y[acc], ".", ms=3, color=col, label=lid if len(ids) > 1 else "accepted")
                o = np.argsort(t)
                ax.plot(t[o], Z95 * s[o], color=col, lw=0.5, alpha=0.6)
                ax.plot(t[o], -Z95 * s[o], color=col, lw=0.5, alpha=0.6)
            else:  # sparse: one error bar per update
                ax.errorbar(t[acc], y[acc], yerr=Z95 * s[acc], fmt=".", ms=4, color=col, elinewidth=0.7,
                            label=lid if len(ids) > 1 else "accepted")
            if np.any(~acc):
                ax.plot(t[~acc], y[~acc], "x", ms=5, color=_REJECT,
                        label="rejected" if j == 0 else None)
        ax.axhline(0, color="k", lw=0.5)
        yy = np.concatenate([np.ravel(ln.get_ydata()) for ln in ax.get_lines()
                             if ln.get_linestyle() == "None"] or [np.zeros(0)])
        yy = yy[np.isfinite(yy)]
        if yy.size:
            lim = float(np.percentile(np.abs(yy), 99.5)) * 1.4 + 1e-9
            ax.set_ylim(-lim, lim)
        ax.set_ylabel(label, fontsize=8)
        ax.set_title(f"{kind}: {label}", fontsize=9)
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=min(6, len(ids) + 1))
    axes[-1].set_xlabel("time since the start of the log (s)")
    fig.tight_layout()
    _save(fig, path)
    return Plot(path.name, "Innovations per landmark", (
        "Each dot is an innovation ν = z − h(x̂), the measurement minus what the filter predicted, "
        "per component and landmark kind (walls: distance and normal angle; colours tell the map "
        "walls apart), with thin lines at ±1.96 √S, the 95 % range the filter expects. Innovations "
        "should scatter around zero inside the lines. An offset that persists points at a bias (a "
        "map that is off, a miscalibrated compass); a trend, at drift; a wall whose dots sit outside "
        "the lines, at a wrong association or a wall that the map places wrongly."
        + _without_innovation(data)))


# ----------------------------------------------------------------------------- sonar turns


_HOLD_NS = 1_000_000_000


@dataclass(frozen=True, eq=False)
class _Poses:
    """Poses ``(x, y, yaw)`` at given times from the truth or the estimate; ``source`` names it."""

    source: str
    t_ns: NDArray[np.int64]
    xy: NDArray[np.float64]
    yaw_unwrapped: NDArray[np.float64]

    def at(self, t_ns: NDArray[np.int64]) -> NDArray[np.float64] | None:
        """Interpolated poses, held constant up to ``_HOLD_NS`` beyond the ends (the first pings
        come before the first estimate); None when the times reach further out."""
        if (self.t_ns.size < 2 or t_ns[0] < self.t_ns[0] - _HOLD_NS
                or t_ns[-1] > self.t_ns[-1] + _HOLD_NS):
            return None
        return np.column_stack([np.interp(t_ns, self.t_ns, self.xy[:, 0]),
                                np.interp(t_ns, self.t_ns, self.xy[:, 1]),
                                wrap_angle(np.interp(t_ns, self.t_ns, self.yaw_unwrapped))])


def _pose_sources(data: RunData) -> list[_Poses]:
    out = []
    if data.truth is not None:
        tr = data.truth
        out.append(_Poses("truth", tr.t_ns, tr.xy_m, np.unwrap(tr.yaw_rad)))
    if data.track.n > 1:
        tk = data.track
        out.append(_Poses("estimate", tk.t_ns, tk.x[:, [State.X, State.Y]], np.unwrap(tk.x[:, State.YAW])))
    return out


def pick_scans(pings: Sequence[Ping], n_turns: int) -> list[Scan]:
    """Up to ``n_turns`` full turns spread over the log; without any, the widest sector sweeps."""
    scans = list(ScanAssembler().feed_all(pings))
    cands = [s for s in scans if s.kind == "turn"]
    if not cands:
        wide = sorted((s for s in scans if s.n_pings >= 10), key=lambda s: -s.angular_span_grad())
        span = wide[0].angular_span_grad() if wide else 0
        cands = sorted((s for s in wide if s.angular_span_grad() >= 0.8 * span),
                       key=lambda s: int(s.t_ns[0]))
    if len(cands) <= n_turns:
        return cands
    idx = np.unique(np.round(np.linspace(0, len(cands) - 1, n_turns)).astype(int))
    return [cands[i] for i in idx]


def _deskew_points(p: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
    """``p_ref = d_xy + R(δψ) p`` row by row (``d`` per point)."""
    c, s = np.cos(d[:, 2]), np.sin(d[:, 2])
    return np.column_stack([d[:, 0] + c * p[:, 0] - s * p[:, 1], d[:, 1] + s * p[:, 0] + c * p[:, 1]])


def _raster(scan: Scan, mount: Any, deskew: NDArray[np.float64] | None, c_m_s: float, half_m: float,
            n_px: int) -> NDArray[np.float64]:
    """Max intensity per pixel of the scan's samples, each ping spread over its angular step."""
    cell = 2.0 * half_m / n_px
    r = scan.ranges_m(c_m_s)
    f = max(1, int(cell / max(float(r[1] - r[0]) if r.size > 1 else cell, 1e-6) / 1.5))
    ns = (scan.n_samples // f) * f
    vals = scan.intensities[:, :ns].reshape(scan.n_pings, ns // f, f).max(axis=2).astype(np.float64)
    rr = r[:ns].reshape(-1, f).mean(axis=1)
    b = scan.bearings_rad(mount)
    steps = np.abs(np.diff(scan.angle_grad) % GRAD_PER_TURN)
    steps = np.where(steps > GRAD_PER_TURN // 2, GRAD_PER_TURN - steps, steps)
    step_grad = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 1.0
    step_rad = step_grad * 2 * math.pi / GRAD_PER_TURN
    grid = np.zeros((n_px, n_px))
    k_sub = max(1, min(6, int(math.ceil(step_rad * rr[-1] / cell))))
    for j in range(k_sub):
        off = ((j + 0.5) / k_sub - 0.5) * step_rad
        p = mount.points_body_m((b + off)[:, None], rr[None, :]).reshape(-1, 2)
        if deskew is not None:
            p = _deskew_points(p, np.repeat(deskew, rr.size, axis=0))
        ix = np.floor((p[:, 0] + half_m) / cell).astype(np.int64)
        iy = np.floor((p[:, 1] + half_m) / cell).astype(np.int64)
        ok = (ix >= 0) & (ix < n_px) & (iy >= 0) & (iy < n_px)
        np.maximum.at(grid, (iy[ok], ix[ok]), vals.reshape(-1)[ok])
    return grid


@dataclass(frozen=True, eq=False)
class TurnResult:
    """What both extractors found on one turn (for the page and the tests)."""

    scan: Scan
    pose_source: str
    robust_walls: int
    robust_corners: int
    robust_fix: str
    paper_corners: int
    paper_fix: str
    reference_pose: NDArray[np.float64] | None = None
    """``(x, y, yaw)`` of the pose source at the middle ping (map frame), or None."""
    robust_fix_xy: NDArray[np.float64] | None = None
    paper_fix_xy: NDArray[np.float64] | None = None


def plot_sonar_turn(data: RunData, scan: Scan, k: int, path: Path) -> tuple[Plot, TurnResult]:
    cfg = data.config
    pc: PipelineConfig = cfg.pipeline_config()
    mount = cfg.sonar.mount
    c_m_s = cfg.sonar.speed_of_sound_m_s
    mid = scan.n_pings // 2
    t_ref = int(scan.t_ns[mid])
    poses = None
    source = "none"
    for src in _pose_sources(data):
        poses = src.at(scan.t_ns)
        if poses is not None:
            source = src.source
            break
    deskew = relative_poses(poses, poses[mid]) if poses is not None else None
    ref = poses[mid] if poses is not None else None
    yaw_ref = float(ref[2]) if ref is not None else 0.0

    ext = extract_features(scan, mount, pc.lines, deskew=deskew, speed_of_sound_m_s=c_m_s)
    fix_txt = "no map (placeholder): no fix attempted" + (f"; {ext.reason}" if ext.reason else "")
    fix_xy: NDArray[np.float64] | None = None
    if not data.map_placeholder:
        fix = pose_fix(ext, cfg.pool, yaw_prior_rad=yaw_ref if ref is not None else None,
                       config=pc.posefix)
        if fix.best is not None:
            h = fix.best
            fix_xy = h.xy_m
            fix_txt = f"fix ({h.x_m:.2f}, {h.y_m:.2f}) m, ψ {math.degrees(h.yaw_rad):.1f}°"
            if ref is not None:
                fix_txt += f"; {math.hypot(h.x_m - ref[0], h.y_m - ref[1]):.2f} m from the {source}"
            if fix.ambiguous:
                fix_txt += " (ambiguous)"
        else:
            fix_txt = f"no fix: {fix.reason}"
    body, pidx = paper_points(scan, mount, pc.paper)
    if deskew is not None and len(body):
        body = _deskew_points(body, deskew[pidx])
    res = paper_features(scan, body, pidx, cfg.pool, yaw_ref, pc.paper)
    if data.map_placeholder:
        paper_fix = ("no map (placeholder): position not meaningful"
                     + (f"; {res.reason}" if not res.corners and res.reason else ""))
    elif res.vehicle_xy_m is not None:
        v = res.vehicle_xy_m
        paper_fix = f"fix ({v[0]:.2f}, {v[1]:.2f}) m"
        if ref is not None:
            paper_fix += f"; {math.hypot(v[0] - ref[0], v[1] - ref[1]):.2f} m from the {source}"
    else:
        paper_fix = f"no fix: {res.reason}"

    r_max = float(scan.ranges_m(c_m_s)[-1]) + float(np.abs(mount.xy_m).max())
    half = r_max * 1.02
    grid = _raster(scan, mount, deskew, c_m_s, half, 480)
    fig = Figure(figsize=(13.5, 7.0))
    axes = fig.subplots(1, 2)
    rot_back = rotation(yaw_ref).T
    segs_body = None
    if ref is not None and not data.map_placeholder:
        segs = cfg.pool.segments_m
        segs_body = (segs - ref[:2]) @ rotation(float(ref[2]))  # R(ψ)ᵀ (p − t), row vectors
    t_rel = (t_ref - data.t0_ns) / 1e9
    for ax, which in zip(axes, ("robust", "paper"), strict=True):
        ax.imshow(grid, extent=(-half, half, half, -half), origin="upper", cmap="inferno",
                  norm=PowerNorm(0.6, vmin=0, vmax=255), interpolation="nearest")
        if segs_body is not None:
            for j, sg in enumerate(segs_body):
                ax.plot(sg[:, 0], sg[:, 1], color="w", lw=0.9, ls="--", alpha=0.8,
                        label=f"map at the {source} pose" if j == 0 else None)
        ax.plot([0], [0], marker=(3, 0, -90), color="w", ms=10, ls="None", label="vehicle (x forward)")
        if which == "robust":
            pts = ext.points_m
            if len(pts):
                ax.plot(pts[:, 0], pts[:, 1], ".", color="#7fdbff", ms=2, label="first-return echoes")
            for j, w in enumerate(ext.walls):
                e = w.endpoints_m
                ax.plot(e[:, 0], e[:, 1], color="#39ff14", lw=3, label="walls" if j == 0 else None)
                mid_pt = e.mean(axis=0)
                ax.annotate(f"w{j} ({w.n_points})", mid_pt, color="#39ff14", fontsize=8,
                            xytext=(4, 4), textcoords="offset points")
            for j, cn in enumerate(ext.corners):
                ax.plot(cn.xy_m[0], cn.xy_m[1], "s", ms=10, mfc="none", mec="#39ff14", mew=2,
                        label="corners" if j == 0 else None)
            title = (f"robust extractor (sonar.lines): {len(ext.walls)} walls, {len(ext.corners)} corners"
                     + (f" — {ext.reason}" if ext.reason and not ext.walls else ""))
            note = fix_txt
        else:
            for j, cl in enumerate(res.classes):
                if len(cl.edge_m):
                    e = cl.edge_m @ rot_back.T
                    ax.plot(e[:, 0], e[:, 1], ".", ms=2.5, color="#ff4fd8",
                            label="edge points (Step 8)" if j == 0 else None)
            for j, pcn in enumerate(res.corners):
                cb = rot_back @ pcn.xy_m
                ax.plot(cb[0], cb[1], "X", ms=12, color="#ff4fd8", mec="w", mew=1,
                        label="corners" if j == 0 else None)
                ax.annotate(f"case {pcn.case}", cb, color="#ff4fd8", fontsize=8, xytext=(6, -8),
                            textcoords="offset points")
            title = (f"paper's pipeline (sonar.paper): {len(res.classes)} edge classes, "
                     f"{len(res.corners)} corners")
            note = paper_fix
        ax.set_xlim(-half, half)
        ax.set_ylim(half, -half)
        ax.set_aspect("equal")
        ax.set_xlabel("body x, forward (m)")
        ax.set_ylabel("body y, starboard (m), downward")
        ax.set_title(title, fontsize=9)
        ax.text(0.01, 0.01, textwrap.fill(note, 78), transform=ax.transAxes, fontsize=8, color="w",
                va="bottom", bbox={"facecolor": "black", "alpha": 0.6, "lw": 0})
        ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    deskew_txt = {"truth": "de-skewed with the true motion",
                  "estimate": "de-skewed with the estimated motion",
                  "none": "not de-skewed (no motion known)"}[source]
    fig.suptitle(f"Sonar {scan.kind} {k} at {t_rel:.1f} s: {scan.n_pings} pings over "
                 f"{scan.angular_span_grad()} grad, {deskew_txt}", fontsize=11)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.9, wspace=0.18)
    _save(fig, path)
    cap = (f"One full {scan.kind} of raw pings ({scan.n_pings} pings, {scan.n_samples} samples each, "
           f"{(scan.t_ns[-1] - scan.t_ns[0]) / 1e9:.1f} s) drawn from above in the body frame at the middle "
           f"ping (vehicle at the centre, forward to the right, starboard down; bright = strong echo), "
           f"{deskew_txt}. Left: the robust extractor's first-return echoes (cyan), the wall lines it "
           "fitted (green, with their point counts) and the corners it derived (squares). Right: the "
           "paper's pipeline on the same pings — samples above its threshold grouped into edge "
           "lists (magenta dots) and the corners of Step 8 (crosses, with the case that made them). "
           "The text at the bottom left of each panel is the single-shot fix each extractor gives.")
    if segs_body is not None:
        cap += (f" The dashed white lines are the map's walls seen from the {source} pose: features "
                "that lie on them are right.")
    elif data.map_placeholder:
        cap += " The log has no map, so no map is drawn and no fix is meaningful."
    return Plot(path.name, f"Sonar {scan.kind} {k} ({t_rel:.1f} s)", cap), TurnResult(
        scan, source, len(ext.walls), len(ext.corners), fix_txt, len(res.corners), paper_fix, ref, fix_xy,
        None if data.map_placeholder else res.vehicle_xy_m)


# ------------------------------------------------------------------------------------ page


def _summary_rows(data: RunData, turns: Sequence[TurnResult], gen_s: float) -> list[tuple[str, str]]:
    meta = data.metadata.get("navfilter", {})
    cfg = data.config
    rows: list[tuple[str, str]] = []
    scen = f", scenario {meta['scenario']} seed {meta.get('seed', '?')}" if "scenario" in meta else ""
    rows.append(("log", f"{data.log_path} ({meta.get('mode', '?')}{scen}"
                        + (f", from {meta['source']}" if "source" in meta else "") + ")"))
    if meta.get("started_utc"):
        rows.append(("recorded", f"{meta.get('started_utc')} by navfilter {meta.get('version', '?')} "
                                 f"({meta.get('git_revision', '?')[:10]})"))
    rows.append(("duration", f"{data.span_s:.1f} s of log; {len(data.pings)} pings, "
                             f"{_n_turns(data)} full sonar turns"))
    if data.track.n == 0:
        rows.append(("filter", "none: this log has no filter outputs (sonar only)"))
    else:
        f = cfg.filter
        what = f"{f.type.upper()}" + (f" with {f.particles} particles" if f.type == "pf" else "")
        rows.append(("filter", f"{what}, extractor {f.extractor}" + _config_change(data)))
        tr = data.track
        t_s = _t_s(data, tr.t_ns)
        first = np.flatnonzero(tr.fixed)
        losses = int(np.sum(tr.fixed[:-1] & ~tr.fixed[1:]))
        rows.append(("fix availability",
                     f"{100 * float(np.mean(tr.fixed)):.0f} % of {tr.n} estimates fixed; first fix at "
                     + (f"{t_s[first[0]]:.1f} s" if first.size else "never") + f"; fix lost {losses}×"))
        if data.truth is not None:
            for name, track in (("accuracy vs truth", tr),
                                ("original vs truth", data.original if data.original is not None
                                 and data.original.n and not _identical(data) else None)):
                if track is None:
                    continue
                a = Accuracy.of(track, data.truth)
                rows.append((name, f"RMSE {_fmt(a.rmse_m, ' m')}, p95 {_fmt(a.p95_m, ' m')}, max "
                                   f"{_fmt(a.max_m, ' m')}, yaw RMSE {_fmt(a.yaw_rmse_deg, '°', 2)} over "
                                   f"{a.n} fixed estimates"))
        if data.replay is not None:
            rr = data.replay
            diff = ("identical to the original run, bit for bit" if rr.identical()
                    else rr._difference() if rr.original.n else "the log had no estimates of its own")
            rows.append(("vs original run", diff))
            rows.append(("replay speed", f"{rr.speed:.0f}× real time ({rr.wall_s:.2f} s for "
                                         f"{rr.log_span_s:.1f} s of log)"))
        pcount = data.counters.get("pipeline", {}) if isinstance(data.counters, Mapping) else {}
        acc = sum(r.accepted for r in data.reports)
        rej = len(data.reports) - acc
        reasons = Counter(r.reason.split(":")[0] for r in data.reports if not r.accepted)
        rtxt = "; ".join(f"{k or '?'} ×{v}" for k, v in reasons.most_common(3))
        rows.append(("updates", f"{pcount.get('updates_accepted', acc)} accepted, "
                                f"{pcount.get('updates_rejected', rej)} rejected"
                                + (f" (reports: {rtxt})" if rtxt else "")))
        if pcount:
            rows.append(("resets", f"{pcount.get('resets', 0)} resets, {pcount.get('lost', 0)} times lost, "
                                   f"{pcount.get('initialisations', 0)} initialisations, "
                                   f"{pcount.get('fix_attempts', 0)} fix attempts "
                                   f"({pcount.get('fix_failures', 0)} failed)"))
    r = data.log_report
    damage = "none: the file is complete and every chunk is sound"
    if not r.complete or r.chunks_corrupt or r.bytes_lost:
        damage = (f"{'unfinished file (writer did not close it)' if not r.complete else 'finished file'}, "
                  f"{r.chunks_corrupt} of {r.chunks} chunks corrupt, {r.bytes_lost} of {r.bytes_total} bytes "
                  f"lost" + (f"; {r.problems[0]}" if r.problems else ""))
    rows.append(("log damage", damage))
    sc = {k: v for k, v in data.sonar_counters.items() if v and k != "pings"}
    if sc:
        rows.append(("sonar stream", ", ".join(f"{k} {v}" for k, v in sc.items())))
    if turns:
        rows.append(("sonar turns shown", "; ".join(
            f"{t.scan.kind} at {(int(t.scan.t_ns[t.scan.n_pings // 2]) - data.t0_ns) / 1e9:.1f} s: robust "
            f"{t.robust_walls} walls, {t.robust_corners} corners; paper {t.paper_corners} corners"
            for t in turns)))
    if data.map_placeholder:
        rows.append(("map", "placeholder (the recording has no map): sonar turns only; give a real map "
                            "with --config to fix and replay"))
    rows.append(("report", f"generated in {gen_s:.1f} s"))
    return rows


def _n_turns(data: RunData) -> int:
    return sum(1 for s in ScanAssembler().feed_all(data.pings) if s.kind == "turn")


def _flat(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _config_change(data: RunData) -> str:
    if data.replay is None or not data.recorded_config:
        return ""
    now = _flat(tomllib.loads(data.config.to_toml()))
    before = _flat(data.recorded_config)
    changed = sorted(k for k in set(now) | set(before) if now.get(k) != before.get(k))
    if not changed:
        return "; the recorded config"
    return "; changed from the recorded config: " + ", ".join(
        f"{k} {before.get(k, '—')!r} → {now.get(k, '—')!r}" for k in changed[:8])


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 24px auto; max-width: 1180px;
       color: #222; line-height: 1.45; padding: 0 16px; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.15em; margin-top: 1.8em; }
table.summary { border-collapse: collapse; width: 100%; font-size: 0.92em; }
table.summary th { text-align: left; width: 170px; vertical-align: top; padding: 4px 10px 4px 0;
                   color: #444; }
table.summary td { padding: 4px 0; border-bottom: 1px solid #eee; }
figure { margin: 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, p.caption { font-size: 0.92em; color: #333; max-width: 1100px; }
.notice { background: #fff6e0; border-left: 4px solid #e0a000; padding: 8px 12px; }
pre { background: #f6f6f6; padding: 8px; font-size: 0.8em; overflow-x: auto; }
"""


def _page(data: RunData, rows: Sequence[tuple[str, str]], plots: Sequence[Plot],
          skipped: Sequence[tuple[str, str]], out_dir: Path) -> str:
    e = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>navfilter report — {e(data.log_path.name)}</title>",
             f"<style>{_CSS}</style></head><body>",
             f"<h1>navfilter run report: {e(data.log_path.name)}</h1>",
             "<p>What happened in this run, from its log alone: the summary first, then one figure per "
             "question (where did the vehicle go, how wrong was the estimate, did the filter trust "
             "itself the right amount, what did the sonar see). Times are seconds since the start of "
             "the log.</p>"]
    if data.track.n == 0:
        parts.append('<p class="notice">This log has <b>no filter outputs</b> (no /filter/estimate): '
                     + ("it is an imported sonar recording. " if data.kind == "import" else "")
                     + "There is no trajectory, error, NIS, NEES or innovation plot; the sonar turns "
                       "below show the raw pings and what both extractors find in them.</p>")
    parts.append('<table class="summary">')
    parts += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rows]
    parts.append("</table>")
    for p in plots:
        b64 = base64.b64encode((out_dir / p.file).read_bytes()).decode("ascii")
        parts.append(f'<h2>{e(p.title)}</h2><figure><img src="data:image/png;base64,{b64}" '
                     f'alt="{e(p.title)}" data-file="{e(p.file)}"><figcaption>{e(p.caption)}'
                     "</figcaption></figure>")
    if skipped:
        parts.append("<h2>Not drawn</h2><ul>")
        parts += [f"<li><b>{e(name)}</b>: {e(why)}</li>" for name, why in skipped]
        parts.append("</ul>")
    parts.append("<h2>Details</h2>")
    if data.counters:
        parts.append("<details><summary>Navigator counters</summary><pre>"
                     + e(json.dumps(data.counters, indent=1, default=str)) + "</pre></details>")
    parts.append("<details><summary>Effective configuration (TOML)</summary><pre>"
                 + e(data.config.to_toml()) + "</pre></details>")
    meta = data.metadata.get("navfilter", {})
    if meta:
        parts.append("<details><summary>Log metadata</summary><pre>"
                     + e("\n".join(f"{k} = {v}" for k, v in meta.items())) + "</pre></details>")
    if data.log_report.problems:
        parts.append("<details><summary>Log problems</summary><pre>"
                     + e("\n".join(data.log_report.problems)) + "</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


@dataclass(frozen=True, eq=False)
class ReportOutput:
    """What :func:`render` wrote: the page, the plots drawn (in page order), those not drawn with
    the reason, what the extractors found on each sonar turn, and the time it took (s)."""

    page: Path
    plots: tuple[Plot, ...]
    skipped: tuple[tuple[str, str], ...]
    turns: tuple[TurnResult, ...]
    seconds: float


def render(data: RunData, out_dir: str | Path, *, n_turns: int = 3) -> ReportOutput:
    """Draw every plot the data supports into ``out_dir`` and write the page."""
    # One thread for BLAS and OpenMP: k-means (the paper's Step 6) on ~10³ points is 50× slower
    # with a thread pool fighting other processes for 2 cores (measured: 1.5 s against 0.02 s).
    with threadpool_limits(1):
        return _render(data, Path(out_dir), n_turns)


def _render(data: RunData, out: Path, n_turns: int) -> ReportOutput:
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    plots: list[Plot] = []
    skipped: list[tuple[str, str]] = []
    for name, fn, file in (("Trajectory", plot_trajectory, "trajectory.png"),
                           ("Error", plot_errors, "errors.png"),
                           ("NIS", plot_nis, "nis.png"),
                           ("NEES", plot_nees, "nees.png"),
                           ("Innovations", plot_innovations, "innovations.png")):
        got = fn(data, out / file)
        if isinstance(got, Plot):
            plots.append(got)
        else:
            (out / file).unlink(missing_ok=True)  # a stale plot of an earlier report must not linger
            skipped.append((name, got))
    turns: list[TurnResult] = []
    for old in out.glob("sonar_turn_*.png"):
        old.unlink()
    scans = pick_scans(data.pings, n_turns) if data.pings and n_turns > 0 else []
    for k, scan in enumerate(scans, start=1):
        try:
            p, tres = plot_sonar_turn(data, scan, k, out / f"sonar_turn_{k}.png")
        except (SonarError, ValueError) as exc:  # a turn the extractors reject: say so, draw the rest
            skipped.append((f"Sonar turn {k}", f"{type(exc).__name__}: {exc}"))
            continue
        plots.append(p)
        turns.append(tres)
    if not scans and n_turns > 0:
        skipped.append(("Sonar turns", "no sonar pings in this log" if not data.pings else
                        f"{len(data.pings)} pings but no turn or sweep of at least 10 pings"))
    rows = _summary_rows(data, turns, time.perf_counter() - started)
    page = out / HTML_NAME
    tmp = page.with_name(page.name + ".part")
    tmp.write_text(_page(data, rows, plots, skipped, out), encoding="utf-8")
    tmp.replace(page)
    return ReportOutput(page, tuple(plots), tuple(skipped), tuple(turns), time.perf_counter() - started)


def write_report(result: ReplayResult, out_dir: str | Path) -> Path:
    """The report of a replay (module docstring); returns the HTML page's path."""
    return render(load_run_data(result), out_dir).page


def write_report_for_log(log_path: str | Path, out_dir: str | Path) -> Path:
    """The report of a log as recorded, without replaying it; returns the HTML page's path."""
    return render(load_run_data(log_path), out_dir).page


# ------------------------------------------------------------------------- browser check


class BrowserError(Exception):
    """Headless Chromium could not render the page (one line: the command's problem)."""


@dataclass(frozen=True)
class ImageState:
    """One ``<img>`` of a rendered page: its ``data-file`` name and decoded size (0 × 0: broken)."""

    file: str
    natural_width: int
    natural_height: int
    complete: bool

    @property
    def ok(self) -> bool:
        return self.complete and self.natural_width > 0 and self.natural_height > 0


CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--mute-audio")
"""Flags that run Chromium here and on CI (root, no display, no network)."""

_PROBE_ID = "navfilter-image-check"
_PROBE = ("<script>window.addEventListener('load', function () {"
          "var imgs = Array.prototype.map.call(document.images, function (i) {"
          "return {file: i.getAttribute('data-file') || i.getAttribute('src').slice(0, 40),"
          " w: i.naturalWidth, h: i.naturalHeight, complete: i.complete}; });"
          "var pre = document.createElement('pre'); pre.id = '" + _PROBE_ID + "';"
          "pre.textContent = JSON.stringify({images: imgs,"
          " height: document.documentElement.scrollHeight});"
          "document.body.appendChild(pre); });</script>")


def find_chromium() -> str | None:
    """The Chromium executable (``chromium``, ``chromium-browser`` on PATH, or /usr/bin/chromium)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


def _chromium(browser: str, args: Sequence[str], timeout_s: float) -> str:
    with tempfile.TemporaryDirectory(prefix="navfilter-chromium-") as profile:
        cmd = [browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            raise BrowserError(f"{browser}: no answer within {timeout_s:g} s") from None
        except OSError as e:
            raise BrowserError(f"{browser}: {e}") from None
    if done.returncode != 0:
        tail = [ln for ln in done.stderr.splitlines() if "dbus" not in ln.lower()][-3:]
        raise BrowserError(f"{browser} exited with {done.returncode}: {' | '.join(tail)}")
    return done.stdout


def render_in_browser(page: str | Path, png: str | Path | None = None, *, browser: str | None = None,
                      width_px: int = 1280, timeout_s: float = 120.0) -> list[ImageState]:
    """Load ``page`` in headless Chromium; every ``<img>``'s decoded size, and a screenshot.

    The page is loaded from a copy beside it (so relative references resolve alike) with a script
    that, after the load event, writes each image's ``naturalWidth``/``naturalHeight`` into the DOM,
    read back with ``--dump-dom``. With ``png`` the page itself is then captured whole
    (``--screenshot`` with the window as tall as the page). Raises :class:`BrowserError` when there
    is no Chromium or it fails.
    """
    exe = browser or find_chromium()
    if exe is None:
        raise BrowserError("no Chromium found (install the Debian package chromium)")
    src = Path(page).resolve()
    probe = src.with_name(f".{src.stem}-probe-{os.getpid()}.html")
    text = src.read_text(encoding="utf-8")
    cut = text.rfind("</body>")
    probe.write_text(text[:cut] + _PROBE + text[cut:] if cut >= 0 else text + _PROBE, encoding="utf-8")
    try:
        dom = _chromium(exe, ["--virtual-time-budget=10000", "--dump-dom", probe.as_uri()], timeout_s)
    finally:
        probe.unlink(missing_ok=True)
    start = dom.find(f'<pre id="{_PROBE_ID}">')
    if start < 0:
        raise BrowserError(f"{exe}: the page's load event never ran (no image report in the DOM)")
    body = dom[dom.index(">", start) + 1: dom.index("</pre>", start)]
    found = json.loads(html.unescape(body))
    states = [ImageState(str(i["file"]), int(i["w"]), int(i["h"]), bool(i["complete"]))
              for i in found["images"]]
    if png is not None:
        height = max(600, min(int(found.get("height", 4000)) + 40, 30000))
        _chromium(exe, ["--virtual-time-budget=10000", f"--window-size={width_px},{height}",
                        f"--screenshot={Path(png).resolve()}", src.as_uri()], timeout_s)
        if not Path(png).exists():
            raise BrowserError(f"{exe}: no screenshot written to {png}")
    return states
