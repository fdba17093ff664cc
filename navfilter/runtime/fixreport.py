"""Single-shot fixes from one scan by both extractors, laid out like the paper's Table 2.

Both pipelines get the same scan, mount, map and heading (the paper's Step 4 needs the heading; the
robust fix uses it only as the prior that resolves a symmetric pool). Corners are compared in the
paper's {R} frame: centred on the vehicle, rotated by the heading so that its axes are the map's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sonar.features import Extraction
from sonar.geometry import SonarMount, rotation
from sonar.lines import LineConfig, extract_features, pose_fix
from sonar.paper import PaperConfig, run_paper_pipeline
from sonar.poolmap import PoolMap
from sonar.scan import Scan

CORNER_MATCH_M = 1.0
"""A detected corner is labelled with the map corner predicted within this distance (m)."""

YAW_PRIOR_SIGMA_RAD = math.radians(10.0)
"""Heading prior for the robust fix: a compass in a steel-reinforced pool is off by degrees."""


@dataclass(frozen=True)
class Pose2:
    """Vehicle pose in the map frame (m, m, rad)."""

    x_m: float
    y_m: float
    yaw_rad: float

    @property
    def xy_m(self) -> NDArray[np.float64]:
        return np.array([self.x_m, self.y_m])


@dataclass(frozen=True, eq=False)
class FixOutcome:
    """One pipeline's answer: corners in {R} keyed by map corner index, and the vehicle fix."""

    pipeline: str
    corners_r_m: dict[int, NDArray[np.float64]]
    vehicle: Pose2 | None
    reason: str = ""
    ambiguous: bool = False
    extraction: Extraction = field(default_factory=Extraction, repr=False)


def corners_in_r(pool: PoolMap, pose: Pose2) -> dict[int, NDArray[np.float64]]:
    """Every convex map corner in {R} for a vehicle at ``pose``: ``corner − t`` in map axes."""
    return {c.index: c.xy_m - pose.xy_m for c in pool.corners if c.convex}


def label_corners(
    corners_body_m: Sequence[NDArray[np.float64]],
    pool: PoolMap,
    pose: Pose2,
    heading_rad: float,
) -> dict[int, NDArray[np.float64]]:
    """Rotate body-frame corners into {R} and label each with the map corner predicted nearest.

    ``pose`` is where the map corners are predicted from (the truth when known, else the fix).
    Unmatched detections (farther than ``CORNER_MATCH_M``) are dropped.
    """
    expected = corners_in_r(pool, pose)
    r = rotation(heading_rad)
    out: dict[int, NDArray[np.float64]] = {}
    best: dict[int, float] = {}
    for c in corners_body_m:
        c_r = r @ np.asarray(c, dtype=np.float64)
        for idx, e in expected.items():
            d = float(np.hypot(*(c_r - e)))
            if d < CORNER_MATCH_M and d < best.get(idx, math.inf):
                out[idx], best[idx] = c_r, d
    return out


def run_both(
    scan: Scan,
    mount: SonarMount,
    pool: PoolMap,
    heading_rad: float,
    truth: Pose2 | None = None,
    paper_config: PaperConfig | None = None,
    line_config: LineConfig | None = None,
) -> tuple[FixOutcome, FixOutcome]:
    """Run the paper's pipeline and the robust extractor on the same scan."""
    paper = run_paper_pipeline(scan, mount, pool, heading_rad, paper_config or PaperConfig())
    p_fix = paper.extraction.fix
    p_pose = None
    if p_fix is not None and p_fix.best is not None:
        b = p_fix.best
        p_pose = Pose2(b.x_m, b.y_m, b.yaw_rad)
    p_ref = truth or p_pose
    p_corners = [c.xy_m for c in paper.extraction.corners]
    paper_out = FixOutcome(
        "paper",
        label_corners(p_corners, pool, p_ref, heading_rad) if p_ref else {},
        p_pose,
        paper.reason or (p_fix.reason if p_fix else ""),
        extraction=paper.extraction,
    )

    ext = extract_features(scan, mount, line_config or LineConfig())
    fix = pose_fix(ext, pool, yaw_prior_rad=heading_rad, yaw_prior_sigma_rad=YAW_PRIOR_SIGMA_RAD)
    r_pose = Pose2(fix.best.x_m, fix.best.y_m, fix.best.yaw_rad) if fix.best else None
    r_ref = truth or r_pose
    robust_out = FixOutcome(
        "robust",
        label_corners([c.xy_m for c in ext.corners], pool, r_ref, heading_rad) if r_ref else {},
        r_pose,
        fix.reason or ext.reason,
        fix.ambiguous,
        extraction=ext,
    )
    return paper_out, robust_out


def _fmt(v: float | None, width: int = 12, digits: int = 3) -> str:
    return f"{'—':>{width}}" if v is None or not math.isfinite(v) else f"{v:>{width}.{digits}f}"


def corner_name(pool: PoolMap, index: int) -> str:
    x, y = pool.polygon_m[index]
    return f"Corner ({x:g}, {y:g})"


def format_table2(
    pool: PoolMap,
    outcomes: Sequence[FixOutcome],
    truth: Pose2 | None,
    title: str = "",
) -> str:
    """The paper's Table 2 for one scan: set values, then per pipeline the estimates, absolute
    errors and error percentages of each labelled corner ({R} frame) and of the vehicle position."""
    shown = sorted({i for o in outcomes for i in o.corners_r_m})
    if truth is not None and not shown:
        nearest = sorted(corners_in_r(pool, truth).items(), key=lambda kv: float(np.hypot(*kv[1])))
        shown = sorted(i for i, _ in nearest[:2])
    set_corners = corners_in_r(pool, truth) if truth else {}
    cols = [corner_name(pool, i) for i in shown] + ["AUV position"]
    w = max(16, *(len(c) + 2 for c in cols))
    lines = [title or "Table 2. Actual and Estimated Values", ""]
    lines.append(f"{'':<36}{'Coord':<6}" + "".join(f"{c:>{w}}" for c in cols))

    def row(label: str, axis: int, values: Sequence[float | None], digits: int = 3) -> str:
        return f"{label:<36}{'xy'[axis]:<6}" + "".join(_fmt(v, w, digits) for v in values)

    def set_values(axis: int) -> list[float | None]:
        vals: list[float | None] = [
            float(set_corners[i][axis]) if i in set_corners else None for i in shown
        ]
        return [*vals, float(truth.xy_m[axis]) if truth else None]

    for axis in (0, 1):
        lines.append(row("Set Values" if axis == 0 else "", axis, set_values(axis)))
    for o in outcomes:
        est = [
            [float(o.corners_r_m[i][a]) if i in o.corners_r_m else None for i in shown]
            + [float(o.vehicle.xy_m[a]) if o.vehicle else None]
            for a in (0, 1)
        ]
        lines.append("")
        for axis in (0, 1):
            lines.append(row(f"Estimated Values ({o.pipeline})" if axis == 0 else "", axis, est[axis]))
        if truth is not None:
            sv = [set_values(0), set_values(1)]
            for axis in (0, 1):
                err = [
                    abs(e - s) if e is not None and s is not None else None
                    for e, s in zip(est[axis], sv[axis], strict=True)
                ]
                lines.append(row(f"Absolute Estimation Error ({o.pipeline})" if axis == 0 else "",
                                 axis, err))
            for axis in (0, 1):
                pct = [
                    100 * abs(e - s) / abs(s) if e is not None and s else None
                    for e, s in zip(est[axis], sv[axis], strict=True)
                ]
                lines.append(row(f"Error Percent ({o.pipeline})" if axis == 0 else "", axis, pct, 2))
        if o.vehicle is None:
            lines.append(f"  {o.pipeline}: no fix — {o.reason or 'no reason given'}")
        elif o.ambiguous:
            lines.append(f"  {o.pipeline}: symmetric solutions fit equally; chose by the heading prior")
        if o.vehicle is not None:
            lines.append(f"  {o.pipeline}: yaw {math.degrees(o.vehicle.yaw_rad):.2f}°")
    return "\n".join(lines)
