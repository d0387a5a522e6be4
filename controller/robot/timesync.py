"""When a sensor reading was taken, in the host clock — device clock sync and
a short odometry history to look poses up at that time.

A laser scan reaches the controller some time after it was measured: serial transfer, the
ser2net bridge, the event loop's own lag.  At 1.5 rad/s a 100 ms delay is 8.6° of turn, and
pairing the scan with the odometry of its *arrival* anchors localization to the wrong pose.
The URG stamps each scan with its own millisecond clock, so the capture time is that stamp
plus an offset; the offset is estimated as the smallest ``arrival - stamp`` seen recently (the
least-delayed readings bound it from above; the classic one-way clock-sync estimate).  Two
alternating windows let the estimate follow a drifting or restarted device clock.

:class:`PoseHistory` keeps the last few seconds of (time, odometry pose) so a scan can be
paired with the odometry of the moment it was measured.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

from oi.odometry import Pose2D, wrap_angle


class MinDelaySync:
    """Maps a device's time stamps (s) onto the host clock (s) by the minimum observed delay."""

    def __init__(self, window_s: float = 10.0) -> None:
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be in (0, inf) s, got {window_s!r}")
        self.window_s = window_s
        self._cur = math.inf
        self._prev = math.inf
        self._window_start: float | None = None
        self._last_device: float | None = None
        self.resets = 0

    @property
    def offset(self) -> float | None:
        best = min(self._cur, self._prev)
        return None if math.isinf(best) else best

    def observe(self, device_s: float, arrival: float) -> float:
        """The host time at which the reading stamped ``device_s`` was taken (<= ``arrival``)."""
        if not (math.isfinite(device_s) and math.isfinite(arrival)):
            raise ValueError(f"device_s and arrival must be finite, got {device_s!r}, {arrival!r}")
        if self._last_device is not None and device_s < self._last_device:
            # The device restarted (or its clock was reset): forget the old offset.
            self._cur = self._prev = math.inf
            self._window_start = None
            self.resets += 1
        self._last_device = device_s
        if self._window_start is None:
            self._window_start = arrival
        elif arrival - self._window_start >= self.window_s:
            self._prev, self._cur = self._cur, math.inf
            self._window_start = arrival
        self._cur = min(self._cur, arrival - device_s)
        offset = self.offset
        assert offset is not None
        return min(arrival, device_s + offset)


class PoseHistory:
    """The last ``span_s`` seconds of (time, pose); :meth:`at` interpolates between them."""

    def __init__(self, span_s: float = 3.0) -> None:
        if not (math.isfinite(span_s) and span_s > 0):
            raise ValueError(f"span_s must be in (0, inf) s, got {span_s!r}")
        self.span_s = span_s
        self._t: deque[float] = deque()
        self._p: deque[Pose2D] = deque()

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t: float, pose: Pose2D) -> None:
        if self._t and t < self._t[-1]:
            self.clear()  # time went backwards: a new clock, a new history
        self._t.append(t)
        self._p.append(pose)
        while self._t and self._t[0] < t - self.span_s:
            self._t.popleft()
            self._p.popleft()

    @property
    def newest(self) -> float | None:
        """The time of the latest pose (None while empty): :meth:`at` holds still past it."""
        return self._t[-1] if self._t else None

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()

    def at(self, t: float) -> Pose2D | None:
        """The pose at ``t``: interpolated inside the history, the nearest end outside it."""
        if not self._t:
            return None
        if t >= self._t[-1]:
            return self._p[-1]
        if t <= self._t[0]:
            return self._p[0]
        i = bisect.bisect_right(self._t, t)  # deques support indexing; a few hundred entries
        t0, t1 = self._t[i - 1], self._t[i]
        a, b = self._p[i - 1], self._p[i]
        u = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return Pose2D(
            a.x + u * (b.x - a.x),
            a.y + u * (b.y - a.y),
            wrap_angle(a.theta + u * wrap_angle(b.theta - a.theta)),
        )
