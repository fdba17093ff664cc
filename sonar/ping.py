"""The ``Ping`` record: one Ping360 echo profile at its own time, in device units."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sonar.errors import ScanError
from sonar.geometry import GRAD_PER_TURN


@dataclass(frozen=True, eq=False)
class Ping:
    """One echo profile.

    Attributes
    ----------
    t_ns
        Time of the ping (ns, one monotonic clock); for a live device the receipt time.
    angle_grad
        Head angle in gradians, 0..399.
    sample_period_ticks
        Sample period in 25 ns ticks.
    transmit_duration_us, transmit_frequency_khz, gain_setting, mode
        Device settings echoed in the device_data message.
    intensities
        uint8 echo strength per sample, first nearest the head; may be empty (transmit=0 reply).
    """

    t_ns: int
    angle_grad: int
    sample_period_ticks: int
    intensities: NDArray[np.uint8] = field(repr=False)
    transmit_duration_us: int = 0
    transmit_frequency_khz: int = 750
    gain_setting: int = 0
    mode: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.angle_grad < GRAD_PER_TURN:
            raise ScanError(f"head angle {self.angle_grad} grad is outside 0..399")
        if self.sample_period_ticks <= 0:
            raise ScanError(f"sample_period {self.sample_period_ticks} ticks is not positive")
        if self.intensities.dtype != np.uint8 or self.intensities.ndim != 1:
            raise ScanError(
                f"intensities must be a 1-D uint8 array, got {self.intensities.dtype} "
                f"with shape {self.intensities.shape}"
            )

    @property
    def n_samples(self) -> int:
        """Number of samples in the profile."""
        return int(self.intensities.shape[0])

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        # A replay's decoding process pickles 20 pings a second to the pipeline's: the samples
        # as bytes are 2× faster to pickle and unpickle than the array (7.4 → 3.7 µs and 5.0 →
        # 2.8 µs a ping of 1 200 samples); the copy read back is read-only, as a ping's data is.
        return (_unpickled_ping, (self.t_ns, self.angle_grad, self.sample_period_ticks,
                                  self.intensities.tobytes(), self.transmit_duration_us,
                                  self.transmit_frequency_khz, self.gain_setting, self.mode))


def _unpickled_ping(t_ns: int, angle_grad: int, sample_period_ticks: int, data: bytes,
                    transmit_duration_us: int, transmit_frequency_khz: int, gain_setting: int,
                    mode: int) -> Ping:
    """:class:`Ping` from its pickled fields (already checked when it was made)."""
    p = object.__new__(Ping)
    p.__dict__.update(t_ns=t_ns, angle_grad=angle_grad, sample_period_ticks=sample_period_ticks,
                      intensities=np.frombuffer(data, np.uint8),
                      transmit_duration_us=transmit_duration_us,
                      transmit_frequency_khz=transmit_frequency_khz, gain_setting=gain_setting,
                      mode=mode)
    return p
