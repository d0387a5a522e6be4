"""The link supervisor's settings, its counters and the frames it publishes.

Apart from :mod:`controller.robot.supervisor` (which re-exports every name here) so that the
supervisor's module holds its tasks and little else.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from oi import commands
from oi.odometry import Odometry, Pose2D
from oi.packets import OIMode, PacketId, members

#: The default stream: everything the safety layer, odometry, docking and the dirt map need
#: (a 47-byte frame: under a third of the 172-byte budget of one period at 115200 baud).
DEFAULT_STREAM: tuple[int, ...] = (
    PacketId.BUMPS_WHEEL_DROPS,
    PacketId.CLIFF_LEFT,
    PacketId.CLIFF_FRONT_LEFT,
    PacketId.CLIFF_FRONT_RIGHT,
    PacketId.CLIFF_RIGHT,
    PacketId.WHEEL_OVERCURRENTS,
    PacketId.DIRT_DETECT,
    PacketId.IR_OMNI,
    PacketId.CHARGING_STATE,
    PacketId.VOLTAGE,
    PacketId.CURRENT,
    PacketId.TEMPERATURE,
    PacketId.BATTERY_CHARGE,
    PacketId.BATTERY_CAPACITY,
    PacketId.CHARGING_SOURCES,
    PacketId.OI_MODE,
    PacketId.LEFT_ENCODER_COUNTS,
    PacketId.RIGHT_ENCODER_COUNTS,
    PacketId.LIGHT_BUMPER,
)

STREAM_PERIOD_S = 0.015


@dataclass(frozen=True)
class SensorFrame:
    """One accepted stream frame, stamped with clock time, sequence number and odometry pose."""

    seq: int
    t: float
    values: Mapping[int, int]
    pose: Pose2D

    def get(self, pid: int, default: int = 0) -> int:
        return self.values.get(pid, default)

    @property
    def mode(self) -> OIMode | None:
        return _mode(self.values.get(PacketId.OI_MODE))

    @property
    def battery_frac(self) -> float | None:
        cap = self.get(PacketId.BATTERY_CAPACITY)
        if cap <= 0 or PacketId.BATTERY_CHARGE not in self.values:
            return None
        return self.get(PacketId.BATTERY_CHARGE) / cap


def _mode(raw: int | None, offset: int = 0) -> OIMode | None:
    """Packet 35 with the 6xx off-by-one workaround; invalid values read as unknown (OI note 4)."""
    if raw is None:
        return None
    v = int(raw) - offset
    return _MODES[v] if 0 <= v <= 3 else None


_MODES = tuple(OIMode(v) for v in range(4))  # by value: an enum lookup per frame is slow


@dataclass(frozen=True)
class SupervisorConfig:
    url: str
    baudrate: int = 115200
    packet_ids: tuple[int, ...] = DEFAULT_STREAM
    stale_periods: int = 3
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0
    restarts_before_reopen: int = 4  # stale restarts without a frame before reopening
    mode_report_offset: int = 0  # 1 for 6xx firmware that reports mode + 1 (OI note 4)
    odometry: Callable[[], Odometry] = Odometry
    # A stream unbroken this long ends an outage, resets the back-off, and makes a connection
    # count as one that stayed up; a connection lost sooner counts as a failed open.
    stable_after_s: float = 0.5
    backoff_jitter: float = 0.25  # each delay is cut by up to this fraction, at random
    max_wheel_mm_s: float = 500.0  # the fastest a wheel turns (spec: 500 mm/s)

    def __post_init__(self) -> None:
        if not 1 <= self.stale_periods <= 1000:
            raise ValueError(f"stale_periods must be in 1..1000, got {self.stale_periods!r}")
        if not 0.0 < self.backoff_initial_s <= self.backoff_max_s <= 600.0:
            raise ValueError(
                "backoff_initial_s and backoff_max_s must satisfy 0 < initial <= max <= 600, "
                f"got {self.backoff_initial_s!r}, {self.backoff_max_s!r}"
            )
        if not 1 <= self.restarts_before_reopen <= 1000:
            raise ValueError(
                f"restarts_before_reopen must be in 1..1000, got {self.restarts_before_reopen!r}"
            )
        if self.mode_report_offset not in (0, 1):
            raise ValueError(f"mode_report_offset must be 0 or 1, got {self.mode_report_offset!r}")
        if not 0.0 <= self.stable_after_s <= 60.0:
            raise ValueError(f"stable_after_s must be in [0, 60] s, got {self.stable_after_s!r}")
        if not 0.0 <= self.backoff_jitter < 1.0:
            raise ValueError(f"backoff_jitter must be in [0, 1), got {self.backoff_jitter!r}")
        if not 0.0 < self.max_wheel_mm_s <= 5000.0:
            raise ValueError(f"max_wheel_mm_s must be in (0, 5000], got {self.max_wheel_mm_s!r}")
        # Raises ValueError naming the budget if the list does not fit the baud rate.
        commands.stream(self.packet_ids, self.baudrate)
        for need in (PacketId.LEFT_ENCODER_COUNTS, PacketId.RIGHT_ENCODER_COUNTS):
            if need not in _flat(self.packet_ids):
                raise ValueError(f"packet_ids must include {need.name} ({int(need)}) for odometry")

    @property
    def stale_after_s(self) -> float:
        return self.stale_periods * STREAM_PERIOD_S


#: The longest the watchdog sleeps between looks at a healthy link.
WATCH_MAX_WAIT_S = 4 * STREAM_PERIOD_S


def _flat(ids: Sequence[int]) -> set[int]:
    out: set[int] = set()
    for pid in ids:
        out.update(members(pid))
    return out


@dataclass
class SupervisorStats:
    frames: int = 0
    checksum_errors: int = 0
    false_headers: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0  # frames preceded by skipped bytes: the parser had to find its way back
    stale_episodes: int = 0  # outages: silence, or a link that ended
    restarts: int = 0  # Start + stream resent
    reopens: int = 0
    open_failures: int = 0
    short_sessions: int = 0  # connections lost before their stream was stable
    gaps_bridged: int = 0  # gaps whose wheel travel the encoders gave
    poses_lost: int = 0  # gaps they could not bridge (PoseLost)
    mode_drops: int = 0
    commands: int = 0
    stops: int = 0  # priority stop commands
    text_lines: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)
