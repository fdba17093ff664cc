"""A short history of what was done to the estimator, to rewind and replay it.

Why
---
A sonar wall is fitted on a sector of pings that took seconds to collect; it describes the
vehicle's pose at the sector's reference time, which is already in the past when the wall is
known. robot_localization's answer (and ours): keep the recent past, rewind the estimator to the
measurement's own time, apply it there, and re-propagate the stored inputs and measurements up to
now. The estimate then always refers to the present and every measurement is used at its time.

Entries
-------
The history is a time-ordered list of entries ``k`` with

* ``t_ns``: the entry's time;
* ``u_in``: the motion input over ``(t_{k−1}, t_k]`` (the mean of the inputs in force then, see
  :class:`InputAccumulator`);
* ``measurements``: applied at ``t_k`` after predicting to it, in order;
* ``snapshot``: the estimator's state after them (or None: a particle filter snapshots only every
  ``snapshot_period``), and ``pose``, its mean ``(x, y, yaw)`` for de-skewing.

Replaying entry ``k`` is ``predict(u_in_k, t_k)`` followed by its measurements, so a run that
rewinds and replays performs exactly the same arithmetic as one that received the measurement on
time: a delayed measurement gives the same result (tests check 1e-9).

Inserting a measurement at ``t_m`` with ``t_j < t_m < t_{j+1}`` splits entry ``j+1``'s interval
in two, both halves with its mean input; at ``t_m = t_j`` the measurement joins entry ``j``'s list,
after the ones already there. The replay starts from the newest snapshot strictly before the
first entry it changes. Entries older than ``max_age_ns`` are dropped (the oldest kept always has a
snapshot), so a measurement older than the history's start is *late* and not applied.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from navfilter.core.measurement import Measurement, UpdateReport
from navfilter.core.motion import MotionInput

__all__ = ["EstimatorAdapter", "History", "HistoryEntry", "InputAccumulator", "ReplayResult"]


class EstimatorAdapter(Protocol):
    """What the history needs from an estimator (see :mod:`navfilter.fusion.estimators`)."""

    @property
    def t_ns(self) -> int: ...

    def predict(self, u: MotionInput, t_ns: int) -> None: ...

    def update(self, m: Measurement) -> UpdateReport: ...

    def snapshot(self) -> Any: ...

    def restore(self, snapshot: Any) -> None: ...

    def pose(self) -> NDArray[np.float64]: ...


@dataclass(eq=False)
class HistoryEntry:
    """One step of the history (module docstring)."""

    t_ns: int
    u_in: MotionInput
    measurements: list[Measurement] = field(default_factory=list)
    snapshot: Any = None
    pose: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """What a rewind did: the reports of the inserted measurements, how many entries were
    replayed, and whether the measurement was too old (``late``, nothing applied)."""

    reports: tuple[UpdateReport, ...]
    replayed: int
    late: bool = False


class InputAccumulator:
    """Time-weighted mean of a piecewise-constant input between history entries.

    ``hold(u, t_ns)`` sets the input in force from ``t_ns`` on; ``advance(t_ns)`` integrates it up
    to ``t_ns``; ``take(t_ns)`` returns the mean input since the previous ``take`` and restarts.
    An input older than ``max_hold_ns`` stops counting (it is treated as zero acceleration and zero
    turn from then on): a stale acceleration held through a multi-second IMU gap would otherwise
    integrate into a large false velocity.
    """

    def __init__(self, t0_ns: int, max_hold_ns: int) -> None:
        # The held input as floats (ax, ay, ψ̇, vz) and, once asked for, as a MotionInput: the
        # IMU path holds a new input at 50 Hz and takes one at 10 Hz, numpy per sample cost more.
        self._held: tuple[float, float, float, float] | None = None
        self._u: MotionInput | None = None
        self._u_t = t0_ns
        self._t = t0_ns
        self._start = t0_ns
        self._ax = self._ay = 0.0
        self._rate = 0.0
        self._vz = 0.0
        self._unmeasured = 0.0
        self.max_hold_ns = max_hold_ns

    @property
    def current(self) -> MotionInput | None:
        if self._u is None and self._held is not None:
            ax, ay, r, vz = self._held
            self._u = MotionInput(np.array([ax, ay]), r, vz)
        return self._u

    @property
    def t_ns(self) -> int:
        return self._t

    def restart(self, t_ns: int) -> None:
        """Forget the integral (not the held input) and start again at ``t_ns``."""
        self._t = self._start = t_ns
        self._ax = self._ay = self._rate = self._vz = self._unmeasured = 0.0

    def advance(self, t_ns: int) -> None:
        if t_ns <= self._t:
            return
        end = self._t
        held = self._held
        if held is not None:
            end = min(t_ns, max(self._t, self._u_t + self.max_hold_ns))
            if end > self._t:
                w = (end - self._t) * 1e-9
                self._ax += w * held[0]
                self._ay += w * held[1]
                self._rate += w * held[2]
                self._vz += w * held[3]
        self._unmeasured += (t_ns - end) * 1e-9  # no input, or a stale one
        self._t = t_ns

    def hold(self, u: MotionInput, t_ns: int) -> None:
        a = u.accel_body_mps2
        self.hold_values(float(a[0]), float(a[1]), u.yaw_rate_rad_s, u.vz_mps, t_ns)
        self._u = u

    def hold_values(self, ax_mps2: float, ay_mps2: float, yaw_rate_rad_s: float, vz_mps: float,
                    t_ns: int) -> None:
        """:meth:`hold` of ``MotionInput((ax, ay), ψ̇, vz)`` given as floats."""
        self.advance(t_ns)
        self._held = (ax_mps2, ay_mps2, yaw_rate_rad_s, vz_mps)
        self._u = None
        self._u_t = t_ns

    def take(self, t_ns: int) -> MotionInput:
        """The mean input over ``(start, t_ns]`` and a restart at ``t_ns``."""
        self.advance(t_ns)
        span = (self._t - self._start) * 1e-9
        if span <= 0:
            u = self.current or MotionInput.zero()
        elif self._held is not None and self._u_t <= self._start and (
            self._t <= self._u_t + self.max_hold_ns
        ):
            u = self.current or MotionInput.zero()  # constant over the interval: the held input
        else:
            u = MotionInput(np.array([self._ax / span, self._ay / span]), self._rate / span,
                            self._vz / span, self._unmeasured)
        self.restart(t_ns)
        return u


class History:
    """The rewindable history of one estimator (module docstring).

    Parameters
    ----------
    max_age_ns
        How far back a measurement may still be applied.
    snapshot_period_ns
        Least time between snapshots (0: every entry).
    """

    def __init__(self, max_age_ns: int, snapshot_period_ns: int = 0) -> None:
        if max_age_ns <= 0 or snapshot_period_ns < 0:
            raise ValueError(f"max_age_ns > 0 and snapshot_period_ns ≥ 0 needed, got "
                             f"{max_age_ns}, {snapshot_period_ns}")
        self.max_age_ns = max_age_ns
        self.snapshot_period_ns = snapshot_period_ns
        self.entries: list[HistoryEntry] = []
        self._last_snapshot_t: int | None = None

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def start_ns(self) -> int | None:
        return self.entries[0].t_ns if self.entries else None

    @property
    def end_ns(self) -> int | None:
        return self.entries[-1].t_ns if self.entries else None

    def clear(self) -> None:
        self.entries.clear()
        self._last_snapshot_t = None

    def begin(self, est: EstimatorAdapter) -> None:
        """Start afresh from the estimator's current state (after an initialisation or reset)."""
        self.clear()
        e = HistoryEntry(est.t_ns, MotionInput.zero(), [], est.snapshot(), est.pose())
        self.entries.append(e)
        self._last_snapshot_t = e.t_ns

    def _record(self, est: EstimatorAdapter, e: HistoryEntry, force: bool = False) -> None:
        due = (force or self.snapshot_period_ns == 0 or self._last_snapshot_t is None
               or e.t_ns - self._last_snapshot_t >= self.snapshot_period_ns)
        e.snapshot = est.snapshot() if due else None
        if due:
            self._last_snapshot_t = e.t_ns
        e.pose = est.pose()

    def step(
        self, est: EstimatorAdapter, u_in: MotionInput, t_ns: int,
        measurements: list[Measurement] | None = None,
    ) -> list[UpdateReport]:
        """Advance to ``t_ns`` (after the last entry) with ``u_in``, apply ``measurements`` and
        record the new entry. Returns the measurements' reports."""
        if self.entries and t_ns < self.entries[-1].t_ns:
            raise ValueError(f"history step to {t_ns} ns, before its end {self.entries[-1].t_ns}")
        ms = list(measurements or [])
        if self.entries and t_ns == self.entries[-1].t_ns:
            e = self.entries[-1]
            reports = [est.update(m) for m in ms]
            e.measurements.extend(ms)
            self._record(est, e, force=e.snapshot is not None)
            return reports
        est.predict(u_in, t_ns)
        reports = [est.update(m) for m in ms]
        e = HistoryEntry(t_ns, u_in, ms)
        self._record(est, e)
        self.entries.append(e)
        self._trim()
        return reports

    def _trim(self) -> None:
        """Drop entries older than ``max_age_ns``; the oldest kept must have a snapshot."""
        if not self.entries:
            return
        horizon = self.entries[-1].t_ns - self.max_age_ns
        keep = 0
        for i, e in enumerate(self.entries):
            if e.t_ns > horizon:
                break
            if e.snapshot is not None:
                keep = i
        if keep > 0:
            del self.entries[:keep]

    def insert(
        self,
        est: EstimatorAdapter,
        t_ns: int,
        make: Callable[[Any], Sequence[Any]],
        on_replay: Callable[[HistoryEntry], None] | None = None,
    ) -> ReplayResult:
        """Apply observations at their own time ``t_ns`` within the history (module docstring).

        ``make(est)`` is called once, with the estimator at ``t_ns`` (predicted to it, after the
        observations already applied at that time), and returns the observations to apply there:
        an association can then use the exact prior at the measurement's time. ``on_replay`` is
        called for every entry re-recorded, in time order (the pipeline rebuilds its pose track
        from it). Observations before the first entry are late: nothing changes.
        """
        if not self.entries or t_ns < self.entries[0].t_ns:
            return ReplayResult((), 0, late=True)
        last = self.entries[-1]
        if t_ns > last.t_ns:
            raise ValueError(f"observation at {t_ns} ns is after the history's end "
                             f"{last.t_ns} ns: step to it instead")
        if t_ns == last.t_ns:  # now: the estimator is already there
            obs = list(make(est))
            now_reports = [est.update(o) for o in obs]
            last.measurements.extend(obs)
            self._record(est, last, force=last.snapshot is not None)
            if on_replay is not None:
                on_replay(last)
            return ReplayResult(tuple(now_reports), 0)
        t = np.fromiter((e.t_ns for e in self.entries), dtype=np.int64, count=len(self.entries))
        j = int(np.searchsorted(t, t_ns, side="right")) - 1
        if t[j] == t_ns:
            target = self.entries[j]
        else:
            target = HistoryEntry(t_ns, self.entries[j + 1].u_in, [])
            self.entries.insert(j + 1, target)
            j += 1
        if target.snapshot is not None:
            # Its snapshot is after its measurements, and the new ones come after them.
            est.restore(target.snapshot)
            start = j
            resume = True
        else:
            s = j - 1  # newest snapshot strictly before the target; entries[0] always has one
            while self.entries[s].snapshot is None:
                s -= 1
            est.restore(self.entries[s].snapshot)
            start = s + 1
            resume = False
        reports: list[UpdateReport] = []
        replayed = 0
        for k in range(start, len(self.entries)):
            e = self.entries[k]
            if not (resume and k == start):
                est.predict(e.u_in, e.t_ns)
                for mm in e.measurements:
                    est.update(mm)
            if e is target:
                obs = list(make(est))
                reports = [est.update(o) for o in obs]
                e.measurements.extend(obs)
            self._record(est, e, force=e.snapshot is not None)
            replayed += 1
            if on_replay is not None:
                on_replay(e)
        return ReplayResult(tuple(reports), replayed)

    def replace_at(
        self, est: EstimatorAdapter, t_ns: int, set_state: Callable[[Any], None],
        on_replay: Callable[[HistoryEntry], None] | None = None,
    ) -> int:
        """Replace the estimator's state at ``t_ns`` (an initialisation from a fix that refers to
        ``t_ns``) and replay the later entries; earlier entries are dropped.

        ``set_state(est)`` is called with the estimator brought to ``t_ns`` (restored and
        replayed up to it), so it can keep what the fix does not give (the velocity a vague
        start dead-reckoned). Returns the entries replayed, or −1 when ``t_ns`` is outside the
        history (nothing done).
        """
        if not self.entries or not self.entries[0].t_ns <= t_ns <= self.entries[-1].t_ns:
            return -1
        t = np.fromiter((e.t_ns for e in self.entries), dtype=np.int64, count=len(self.entries))
        j = int(np.searchsorted(t, t_ns, side="right")) - 1
        s = j
        while self.entries[s].snapshot is None:
            s -= 1
        est.restore(self.entries[s].snapshot)
        for e in self.entries[s + 1 : j + 1]:
            est.predict(e.u_in, e.t_ns)
            for mm in e.measurements:
                est.update(mm)
        if t[j] < t_ns:
            est.predict(self.entries[j + 1].u_in, t_ns)
        later = [e for e in self.entries if e.t_ns > t_ns]
        set_state(est)
        self.entries = []
        self._last_snapshot_t = None
        self.begin(est)
        if on_replay is not None:
            on_replay(self.entries[0])
        for e in later:
            est.predict(e.u_in, e.t_ns)
            for mm in e.measurements:
                est.update(mm)
            self._record(est, e)
            self.entries.append(e)
            if on_replay is not None:
                on_replay(e)
        return len(later)
