"""Defines one laser scan in the robot frame, the value the laser link, log readers and
localization share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Scan:
    """A planar scan.

    ``angles`` are radians in the robot frame, counter-clockwise, 0 straight ahead;
    ``ranges`` are metres with ``nan`` where the beam had no return (or an error code).
    ``t`` is the scan's time stamp in the clock's time base (or the log's).  ``device_t`` is
    the same moment on the sensor's own clock (s, unwrapped, counted from its last reset),
    when the sensor has one: a simulator that reports where its lasers' clocks start can
    score poses against its truth without aligning two processes' clocks.
    """

    t: float
    angles: npt.NDArray[np.float64]
    ranges: npt.NDArray[np.float64]
    max_range: float = 5.6
    min_range: float = 0.02
    device_t: float | None = None

    def __post_init__(self) -> None:
        if self.angles.shape != self.ranges.shape or self.angles.ndim != 1:
            raise ValueError(
                f"angles {self.angles.shape} and ranges {self.ranges.shape} must be equal 1-D shapes"
            )

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        r = self.ranges
        return np.isfinite(r) & (r >= self.min_range) & (r <= self.max_range)

    def points(self) -> npt.NDArray[np.float64]:
        """Valid returns as an (n, 2) array of x, y in metres in the robot frame."""
        m = self.valid
        r, a = self.ranges[m], self.angles[m]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))
