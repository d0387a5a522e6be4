"""Models link faults as types and pure rules for why an outage began, the back-off between
tries, the stop every handshake begins with, and whether the encoders can bridge a gap.

The :class:`~controller.robot.supervisor.LinkSupervisor` applies them; they live apart so
that each can be read (and tested) without the supervisor's tasks around it.
"""

from __future__ import annotations

import enum
import math
import random
from dataclasses import dataclass

from oi import commands
from oi.odometry import COUNTS_PER_REV, WHEEL_DIAMETER_MM

# The stop every handshake begins with.  Drive Direct 0 0 eight times (40 bytes): a command
# cut short on the wire takes at most 34 of them as its data, and the zeros it leaves are no
# opcode, so at least one whole Drive 0 always lands; then the brushes and vacuum off.
STOP_SEQUENCE = commands.drive_direct(0, 0) * 8 + commands.pwm_motors(0, 0, 0)
# Encoder counts the robot makes per mm of wheel travel, and the 16-bit counter's half range:
# a gap in which a wheel could have turned that far may hide a wrap (OI note 9).
_COUNTS_PER_MM = COUNTS_PER_REV / (math.pi * WHEEL_DIAMETER_MM)
_HALF_RANGE = 32768
# Counts this close to zero after a gap, where they were well away from it, are a counter
# that restarted (a reboot resets both to 0), not motion.
_ZERO_COUNTS = 16


class LinkLoss(enum.Enum):
    """Why an outage began."""

    SILENT = "silent"  # no valid frame for stale_periods periods
    ENDED = "ended"  # the read saw the end of the stream (EOF, TCP reset, a vanished port)
    READ_ERROR = "read_error"
    WRITE_ERROR = "write_error"


class PoseLossReason(enum.Enum):
    """Why the encoders could not say how far the robot moved while it was not heard."""

    REBOOTED = "rebooted"  # a boot banner went by: the counters restarted at 0
    MODE_OFF = "mode_off"  # packet 35 reads Off: the OI was reset
    COUNTS_RESET = "counts_reset"  # both counts back at ~0 from far away
    GAP_TOO_LONG = "gap_too_long"  # long enough for a 16-bit counter to wrap unseen


@dataclass(frozen=True)
class PoseLost:
    """Odometry restarted from its last pose without the gap's motion: relocalize the robot."""

    reason: PoseLossReason
    t: float  # clock time of the first frame after the gap
    gap_s: float  # time since the last frame before the gap


def judge_gap(
    last: tuple[int, int],
    now: tuple[int, int],
    gap_s: float,
    max_wheel_mm_s: float,
    rebooted: bool,
    mode_off: bool,
) -> PoseLossReason | None:
    """Whether the counts ``now``, read ``gap_s`` after ``last``, give the travel in between
    (None) or why they cannot: the counters restarted, or may have wrapped unseen."""
    if rebooted:
        return PoseLossReason.REBOOTED
    if mode_off:
        return PoseLossReason.MODE_OFF
    if (
        abs(now[0]) <= _ZERO_COUNTS
        and abs(now[1]) <= _ZERO_COUNTS
        and max(abs(last[0]), abs(last[1])) > 2 * _ZERO_COUNTS
    ):
        return PoseLossReason.COUNTS_RESET
    if gap_s * max_wheel_mm_s * _COUNTS_PER_MM >= _HALF_RANGE:
        return PoseLossReason.GAP_TOO_LONG
    return None


class Backoff:
    """Exponential back-off, doubling from ``initial`` to at most ``maximum``.

    With ``jitter`` each delay is cut by a random fraction of up to ``jitter`` (from ``rng``,
    so a seed replays it), so that robots whose links failed together do not retry in step.
    """

    def __init__(
        self,
        initial: float,
        maximum: float,
        jitter: float = 0.0,
        rng: random.Random | None = None,
    ) -> None:
        self.initial, self.maximum, self.jitter = initial, maximum, jitter
        self._rng = rng if rng is not None else random.Random(0)
        self._next = initial

    def next(self) -> float:
        d = self._next
        self._next = min(self.maximum, self._next * 2.0)
        if self.jitter:
            d *= 1.0 - self.jitter * self._rng.random()
        return d

    def reset(self) -> None:
        self._next = self.initial
