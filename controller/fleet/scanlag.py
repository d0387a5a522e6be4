"""Estimates how far a laser's scan stamps run behind the odometry's, from the matches themselves.

Scans and odometry frames are each put on the host clock by their own minimum-delay sync
(:class:`controller.robot.timesync.MinDelaySync`): the least-delayed arrival of each stream
pins its offset.  That estimate is exact only when the least delay is zero; a stream whose
bytes always take a while (a pipe from another process, a pacer's slice, a serial line's
transfer time) is stamped that much late, and a scan paired with the odometry of its stamp is
paired with the odometry of a moment after it was taken.  At the 1.5 rad/s of a turn on the
spot 50 ms is 4.3 degrees: the prediction a match starts from is off by that, the present
pose carried forward from the match is off by it until the next, and past the search window
the robot is lost (docs/benchmarks.md §7 measures it).  Nothing in one stream can tell its
own least delay; the two streams together can.

If the odometry is looked up ``e`` seconds too late, a match's heading correction
``c = heading(match) - heading(odometry)`` is ``c0 - rate * e``: it follows the turn rate.
Between consecutive matches the slowly drifting ``c0`` cancels, so each pair whose turn rate
changed gives ``e = -delta(c) / delta(rate)``.  The lag is the median of the recent pairs'
``applied + e`` (robust to a false match), taken only when enough pairs agree and it exceeds
one odometry period: below that the odometry's own 15 ms steps hide it.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

#: Below one OI stream period the odometry cannot resolve a lag (and a lag that small is
#: within what the scan-to-frame pairing already interpolates): left at zero.
DEADBAND_S = 0.015
#: The largest lag taken: beyond it the odometry history (3 s) and the links' watchdogs act.
MAX_LAG_S = 0.5


@dataclass
class ScanLagStats:
    pairs: int = 0  # consecutive matches whose turn rates differed enough to measure by
    rejected: int = 0  # pairs whose estimate fell outside +-MAX_LAG_S (a false match)


class ScanLag:
    """The lag (s) to take off a scan's stamp before its odometry is looked up (see the
    module's text).  ``window`` recent pairs vote; ``min_pairs`` of them before any is taken;
    a pair counts when the turn rate changed by ``min_rate_change`` rad/s between its matches
    and they are at most ``max_gap_s`` apart (odometry drifts over longer gaps)."""

    def __init__(
        self,
        *,
        window: int = 31,
        min_pairs: int = 5,
        min_rate_change: float = 0.5,
        max_gap_s: float = 2.0,
        deadband_s: float = DEADBAND_S,
    ) -> None:
        if not 3 <= window <= 10_000:
            raise ValueError(f"window must be in 3..10000, got {window!r}")
        if not 1 <= min_pairs <= window:
            raise ValueError(f"min_pairs must be in 1..window ({window}), got {min_pairs!r}")
        if not (math.isfinite(min_rate_change) and min_rate_change > 0):
            raise ValueError(f"min_rate_change must be > 0 rad/s, got {min_rate_change!r}")
        self.min_pairs = min_pairs
        self.min_rate_change = float(min_rate_change)
        self.max_gap_s = float(max_gap_s)
        self.deadband_s = float(deadband_s)
        self.lag_s = 0.0  # what the caller takes off the stamps now
        self.estimate_s: float | None = None  # the votes' median, before the deadband
        self.stats = ScanLagStats()
        self._votes: deque[float] = deque(maxlen=window)
        self._prev: tuple[float, float, float] | None = None  # t, correction, rate

    def forget(self) -> None:
        """The map frame changed (a new matcher, a relocalization): the next match starts a
        new pair; the votes, a property of the links, stay."""
        self._prev = None

    def observe(
        self, t: float, matched_theta: float, odom_theta: float, rate: float, confident: bool
    ) -> None:
        """A match at stamp ``t`` put the robot at heading ``matched_theta`` where the
        odometry looked up at ``t - lag_s`` said ``odom_theta``, turning at ``rate`` rad/s.
        A match that is not ``confident`` (no fit, or a poor one: its pose may be the
        prediction itself) starts no pair and ends none."""
        if not confident or not all(math.isfinite(v) for v in (t, matched_theta, odom_theta, rate)):
            self._prev = None
            return
        c = matched_theta - odom_theta
        prev, self._prev = self._prev, (t, c, rate)
        if prev is None or not 0.0 < t - prev[0] <= self.max_gap_s:
            return
        d_rate = rate - prev[2]
        if abs(d_rate) < self.min_rate_change:
            return
        d_c = (c - prev[1] + math.pi) % (2.0 * math.pi) - math.pi
        total = self.lag_s - d_c / d_rate
        if abs(total) > MAX_LAG_S:
            self.stats.rejected += 1
            return
        self.stats.pairs += 1
        self._votes.append(total)
        if len(self._votes) >= self.min_pairs:
            lag = statistics.median(self._votes)
            self.estimate_s = lag
            self.lag_s = lag if abs(lag) >= self.deadband_s else 0.0
