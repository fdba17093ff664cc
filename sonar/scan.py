"""Scan assembly: a stream of pings → full turns and sector sweeps.

A ``Scan`` stacks the pings of one sweep with each ping's own time, so that a filter can de-skew
the echoes with its motion estimate. ``ScanAssembler`` cuts the stream:

- a **turn** when the angular travel since the first ping reaches 400 grad (continuous rotation);
- a **sector** when the head reverses direction (back-and-forth sweeps), one scan per sweep;
- a **partial** scan when the settings change (sample period or sample count) or the stream jumps
  by more than ``max_gap_grad`` between pings, so that one scan never mixes settings.

Pings with no samples are counted and dropped. The step between two pings is the signed angle
difference wrapped to (−200, 200] grad.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from sonar.errors import ScanError
from sonar.geometry import DEFAULT_SPEED_OF_SOUND_M_S, GRAD_PER_TURN, SonarMount, sample_ranges_m
from sonar.ping import Ping

ScanKind = Literal["turn", "sector", "partial"]


@dataclass(frozen=True, eq=False)
class Scan:
    """The pings of one sweep, stacked.

    Attributes
    ----------
    t_ns
        Time of every ping (ns), shape ``(n,)``.
    angle_grad
        Head angle of every ping (grad, 0..399), shape ``(n,)``.
    intensities
        uint8 echoes, shape ``(n, n_samples)``.
    sample_period_ticks, transmit_duration_us
        Settings shared by all pings.
    kind
        ``"turn"``, ``"sector"`` or ``"partial"``.
    """

    t_ns: NDArray[np.int64]
    angle_grad: NDArray[np.int64]
    intensities: NDArray[np.uint8] = field(repr=False)
    sample_period_ticks: int
    transmit_duration_us: int = 0
    kind: ScanKind = "partial"

    def __post_init__(self) -> None:
        n = self.t_ns.shape[0]
        if self.angle_grad.shape != (n,) or self.intensities.ndim != 2 or (
            self.intensities.shape[0] != n
        ):
            raise ScanError(
                f"inconsistent scan arrays: t_ns {self.t_ns.shape}, angle_grad "
                f"{self.angle_grad.shape}, intensities {self.intensities.shape}"
            )
        if n and (self.angle_grad.min() < 0 or self.angle_grad.max() >= GRAD_PER_TURN):
            raise ScanError(f"head angles outside 0..399 grad: {self.angle_grad.max()}")

    @classmethod
    def from_pings(cls, pings: Sequence[Ping], kind: ScanKind = "partial") -> Scan:
        """Stack pings that share their settings; raises ``ScanError`` otherwise."""
        if not pings:
            raise ScanError("a scan needs at least one ping")
        first = pings[0]
        for p in pings:
            if p.sample_period_ticks != first.sample_period_ticks or (
                p.n_samples != first.n_samples
            ):
                raise ScanError(
                    f"mixed settings in one scan: {p.sample_period_ticks} ticks × {p.n_samples} "
                    f"samples vs {first.sample_period_ticks} × {first.n_samples}"
                )
        if first.n_samples == 0:
            raise ScanError("pings with no samples cannot form a scan")
        return cls(
            t_ns=np.array([p.t_ns for p in pings], dtype=np.int64),
            angle_grad=np.array([p.angle_grad for p in pings], dtype=np.int64),
            intensities=np.stack([p.intensities for p in pings]),
            sample_period_ticks=first.sample_period_ticks,
            transmit_duration_us=first.transmit_duration_us,
            kind=kind,
        )

    @property
    def n_pings(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.intensities.shape[1])

    def ranges_m(self, speed_of_sound_m_s: float = DEFAULT_SPEED_OF_SOUND_M_S) -> NDArray[np.float64]:
        """Centre range of every sample (m), shape ``(n_samples,)``."""
        return sample_ranges_m(self.n_samples, self.sample_period_ticks, speed_of_sound_m_s)

    def bearings_rad(self, mount: SonarMount) -> NDArray[np.float64]:
        """Body bearing of every ping (rad), shape ``(n,)``."""
        return mount.bearing_rad(self.angle_grad)

    def points_body_m(
        self,
        ping_index: NDArray[np.intp],
        range_m: NDArray[np.float64],
        mount: SonarMount,
        deskew: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Body-frame x/y (m) of echoes at ``range_m`` in pings ``ping_index``; shape ``(N, 2)``.

        ``deskew`` optionally gives, per ping, the vehicle pose at that ping's time relative to the
        scan's reference pose, ``(dx_m, dy_m, dyaw_rad)`` in the reference body frame, shape
        ``(n_pings, 3)``; the points are then expressed in the reference body frame::

            p_ref = d_xy + R(dyaw) p_ping
        """
        bearings = self.bearings_rad(mount)[ping_index]
        p = mount.points_body_m(bearings, range_m)
        if deskew is None:
            return p
        d = np.asarray(deskew, dtype=np.float64)[ping_index]
        c, s = np.cos(d[:, 2]), np.sin(d[:, 2])
        return np.stack(
            [d[:, 0] + c * p[:, 0] - s * p[:, 1], d[:, 1] + s * p[:, 0] + c * p[:, 1]], axis=-1
        )

    def angular_span_grad(self) -> int:
        """Angular travel covered by the scan (grad), counting the last ping's step."""
        if self.n_pings < 2:
            return 0
        steps = np.abs(_wrapped_steps(self.angle_grad))
        return int(min(GRAD_PER_TURN, steps.sum() + steps[-1]))


def _wrapped_steps(angle_grad: NDArray[np.int64]) -> NDArray[np.int64]:
    d = np.diff(angle_grad) % GRAD_PER_TURN
    return np.where(d > GRAD_PER_TURN // 2, d - GRAD_PER_TURN, d)


def _step(a: int, b: int) -> int:
    d = (b - a) % GRAD_PER_TURN
    return d - GRAD_PER_TURN if d > GRAD_PER_TURN // 2 else d


@dataclass
class ScanAssembler:
    """Cut a ping stream into turns and sector sweeps (see the module docstring).

    ``feed(ping)`` returns the scans that ping completes (zero or one, two when a settings change
    ends a sweep that the same ping also completes); ``flush()`` returns what is left as a partial
    scan. Counters: ``dropped_empty``, ``scans_out``.
    """

    max_gap_grad: int = 20
    min_pings: int = 3
    dropped_empty: int = 0
    scans_out: int = 0
    _pings: list[Ping] = field(default_factory=list)
    _travel_grad: int = 0
    _direction: int = 0

    def feed(self, ping: Ping) -> list[Scan]:
        if ping.n_samples == 0:
            self.dropped_empty += 1
            return []
        out: list[Scan] = []
        if self._pings:
            last = self._pings[-1]
            step = _step(last.angle_grad, ping.angle_grad)
            settings_changed = (
                ping.sample_period_ticks != last.sample_period_ticks
                or ping.n_samples != last.n_samples
            )
            if settings_changed or abs(step) > self.max_gap_grad:
                out += self._emit("partial")
            elif step != 0 and self._direction != 0 and np.sign(step) != self._direction:
                out += self._emit("sector")
            elif step != 0:
                self._direction = int(np.sign(step))
                self._travel_grad += abs(step)
        self._pings.append(ping)
        if len(self._pings) >= 2:
            last_step = abs(_step(self._pings[-2].angle_grad, ping.angle_grad))
            if last_step and self._travel_grad + last_step >= GRAD_PER_TURN:
                out += self._emit("turn")
        return out

    def feed_all(self, pings: Iterable[Ping]) -> Iterator[Scan]:
        """Assemble a whole stream, flushing the remainder at its end."""
        for p in pings:
            yield from self.feed(p)
        yield from self.flush()

    def flush(self) -> list[Scan]:
        return self._emit("partial")

    def _emit(self, kind: ScanKind) -> list[Scan]:
        pings, self._pings = self._pings, []
        self._travel_grad = 0
        self._direction = 0
        if len(pings) < self.min_pings:
            return []
        self.scans_out += 1
        return [Scan.from_pings(pings, kind)]
