"""The link supervisor — one robot's OI link kept alive, streaming and honest.

Per robot, configured by a URL (device path, pty or ``socket://``): open the link, send
Start, Safe and the stream request (checked against the baud budget, OI note 6), read the
firmware from a boot banner if one goes by (OI note 18), and then watch:

* a watchdog: no valid frame for ``stale_periods`` stream periods (45 ms) makes the link
  STALE — motors stop, the supervisor backs off (exponential, capped) and resends Start and
  the stream (OI notes 15, 16); if the link itself died, or resending does not help, it is
  reopened;
* packet 35: Safe dropping silently to Passive (OI note 3) is reported, never hidden;
* the stream parser's counters: frames, checksum errors, resynchronisations.

Each sensor frame is published to the agent as a :class:`SensorFrame` with the odometry pose,
through a synchronous callback (so the safety layer runs in the same loop iteration as the
frame arrives) and :meth:`LinkSupervisor.next_frame`.  Commands go out through one writer
task with two queues; a stop goes first and discards motion commands still queued behind it.
Every link state change is one log line, and nothing raised inside escapes to the fleet.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
from collections import deque
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import structlog

from controller.robot.timesync import MinDelaySync, PoseHistory
from controller.runtime.clock import Clock, LoopClock
from oi import commands
from oi.commands import Opcode
from oi.link import Link, LinkError, open_link
from oi.odometry import FirmwareVersion, Odometry, Pose2D, parse_firmware
from oi.packets import OIMode, PacketId, members
from oi.stream import Frame, StreamParser, Text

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
_MOTION_OPCODES = frozenset({Opcode.DRIVE, Opcode.DRIVE_DIRECT, Opcode.DRIVE_PWM})
# A partial command left on the wire swallows the next bytes as data (OI note 19); the
# longest command is Song with 16 notes, 35 bytes, so 35 Starts refill any pending slots.
_RESYNC_STARTS = 35


class LinkState(enum.Enum):
    CLOSED = "closed"
    OPENING = "opening"
    STARTING = "starting"  # Start/Safe/stream sent, no frame yet
    STREAMING = "streaming"
    STALE = "stale"


class LinkEvent(enum.Enum):
    UP = "up"  # first frame after (re)starting
    STALE = "stale"
    MODE_DROPPED = "mode_dropped"
    FIRMWARE = "firmware"
    TEXT = "text"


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
    stale_episodes: int = 0
    restarts: int = 0  # Start + stream resent
    reopens: int = 0
    open_failures: int = 0
    mode_drops: int = 0
    commands: int = 0
    stops: int = 0  # priority stop commands
    text_lines: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Backoff:
    """Exponential back-off, doubling from ``initial`` to at most ``maximum``."""

    def __init__(self, initial: float, maximum: float) -> None:
        self.initial, self.maximum = initial, maximum
        self._next = initial

    def next(self) -> float:
        d = self._next
        self._next = min(self.maximum, self._next * 2.0)
        return d

    def reset(self) -> None:
        self._next = self.initial


Opener = Callable[[str, int], Awaitable[Link]]
FrameCallback = Callable[[SensorFrame], None]
EventCallback = Callable[[LinkEvent, dict[str, Any]], None]


async def _default_opener(url: str, baudrate: int) -> Link:
    return await open_link(url, baudrate)


class _Reopen(Exception):
    """Internal: the link must be closed and opened again."""


class LinkSupervisor:
    """Keeps one robot's OI link up; publishes frames; the only writer of its commands."""

    def __init__(
        self,
        name: str,
        config: SupervisorConfig,
        clock: Clock | None = None,
        *,
        opener: Opener = _default_opener,
        on_frame: FrameCallback | None = None,
        on_event: EventCallback | None = None,
    ) -> None:
        self.name = name
        self.config = config
        self.clock: Clock = clock if clock is not None else LoopClock()
        self._opener = opener
        self.on_frame = on_frame
        self.on_event = on_event
        self.log = structlog.get_logger("cleanfleet.link").bind(robot=name, url=config.url)
        self.state = LinkState.CLOSED
        self.stats = SupervisorStats()
        self.firmware: FirmwareVersion | None = None
        self.latest: SensorFrame | None = None
        # A few seconds of odometry, so that a laser scan pairs with its own moment's pose.
        self.odom_history = PoseHistory(span_s=3.0)
        # The stream is the robot's clock: frame k of a run of unbroken frames was sent k
        # periods after the first.  Mapped onto the host clock by the least delay seen, as
        # the laser's stamps are, the history's times do not take in the read's lag (a busy
        # host, bytes bunched by a USB latency timer, a simulator catching up), which the
        # scan's own time does not take in either; stamped on arrival they did, and a scan
        # paired with odometry that much older.
        self._frame_sync = MinDelaySync()
        self._frame_k = 0
        self._frame_t = -math.inf
        self.odometry = config.odometry()
        #: The mode the robot should be in; Safe while driving, Passive on the dock.
        self.desired_mode: OIMode = OIMode.SAFE
        self._mode_confirmed = False
        #: Bumped whenever the robot may have dropped actuator state it was told: a mode is
        #: (re)confirmed after a Start, a mode change or a drop, or the motors were stopped
        #: here.  The agent re-sends its cleaning motors when it changes (a restarted link
        #: otherwise left a robot cleaning with the vacuum off, believing it on).
        self.actuator_epoch = 0
        self._parser = StreamParser(config.packet_ids)
        self._link: Link | None = None
        self._prio: deque[bytes] = deque()
        self._normal: deque[bytes] = deque()
        self._wake = asyncio.Event()
        self._waiters: list[asyncio.Future[SensorFrame]] = []
        self._last_frame_t = -1.0
        self._skipped_at_last_frame = 0
        self._closing = False
        self._backoff = Backoff(config.backoff_initial_s, config.backoff_max_s)
        self.pose_offset: Pose2D | None = None
        self.writes: list[tuple[float, bytes]] | None = None  # set to a list to record writes

    # --- commands --------------------------------------------------------------------------

    def send(self, data: bytes) -> None:
        """Queue a command.  A motion command replaces one still queued: only the newest counts."""
        if not data:
            return
        if data[0] in _MOTION_OPCODES:
            for i, q in enumerate(self._normal):
                if q[0] in _MOTION_OPCODES:
                    del self._normal[i]
                    break
        self._normal.append(data)
        self._wake.set()

    def send_priority(self, data: bytes) -> None:
        """Queue ahead of everything; discards queued motion commands (they would undo a stop)."""
        if not data:
            return
        for q in [q for q in self._normal if q[0] in _MOTION_OPCODES]:
            self._normal.remove(q)
        self._prio.append(data)
        self._wake.set()

    def stop_motors(self, brushes_too: bool = True) -> None:
        """Drive 0 (and brushes off) ahead of every other queued command."""
        self.stats.stops += 1
        data = commands.drive_direct(0, 0)
        if brushes_too:
            data += commands.pwm_motors(0, 0, 0)
            self.actuator_epoch += 1
        self.send_priority(data)

    def drive_direct(self, left_mm_s: int, right_mm_s: int) -> None:
        self.send(commands.drive_direct(right_mm_s, left_mm_s))

    def set_cleaning(self, on: bool) -> None:
        self.send(commands.pwm_motors(127, 127, 127) if on else commands.pwm_motors(0, 0, 0))

    def set_desired_mode(self, mode: OIMode) -> None:
        """Switch the robot to ``mode`` (Passive = Start, Safe, Full) and expect it in packet 35."""
        if mode not in (OIMode.PASSIVE, OIMode.SAFE, OIMode.FULL):
            raise ValueError(f"mode must be PASSIVE, SAFE or FULL, got {mode!r}")
        self.desired_mode = mode
        self._mode_confirmed = False
        self.send(_mode_command(mode))

    def expect_mode(self, mode: OIMode) -> None:
        """Expect ``mode`` without commanding it (Seek Dock and Reset change the mode themselves)."""
        self.desired_mode = mode
        self._mode_confirmed = False

    # --- frames ----------------------------------------------------------------------------

    async def next_frame(self) -> SensorFrame:
        """The next frame to arrive."""
        fut: asyncio.Future[SensorFrame] = asyncio.get_running_loop().create_future()
        self._waiters.append(fut)
        return await fut

    @property
    def connected(self) -> bool:
        return self.state is LinkState.STREAMING

    # --- running ---------------------------------------------------------------------------

    async def run(self) -> None:
        """Supervise until cancelled or :meth:`close`; never raises for link trouble."""
        try:
            while not self._closing:
                link = await self._open()
                if link is None:
                    return
                try:
                    await self._session(link)
                except _Reopen:
                    self.stats.reopens += 1
                finally:
                    await self._close_link(link)
        finally:
            self._set_state(LinkState.CLOSED)

    async def close(self, *, leave_passive: bool = True) -> None:
        """Safe shutdown: Drive 0, motors off, then Start (Passive, so it charges) and Stop."""
        self._closing = True
        link = self._link
        if link is not None:
            data = commands.drive_direct(0, 0) + commands.pwm_motors(0, 0, 0)
            if leave_passive:
                data += commands.start() + commands.stop()
            with contextlib.suppress(LinkError, OSError):
                await link.write(data)
                self._record(data)
        self._wake.set()

    async def _open(self) -> Link | None:
        while not self._closing:
            self._set_state(LinkState.OPENING)
            try:
                return await self._opener(self.config.url, self.config.baudrate)
            except (OSError, LinkError, ValueError) as exc:
                # ValueError here is a bad URL: still not a reason to take the fleet down.
                self.stats.open_failures += 1
                delay = self._backoff.next()
                self.log.warning("link_open_failed", error=str(exc), retry_in_s=delay)
                await self.clock.sleep(delay)
        return None

    async def _close_link(self, link: Link) -> None:
        self._link = None
        with contextlib.suppress(Exception):
            await link.aclose()

    async def _session(self, link: Link) -> None:
        self._link = link
        self._prio.clear()
        self._normal.clear()
        reader = asyncio.create_task(self._read_loop(link), name=f"{self.name}:read")
        writer = asyncio.create_task(self._write_loop(link), name=f"{self.name}:write")
        try:
            await self._watch(link, reader, writer)
        finally:
            for t in (reader, writer):
                t.cancel()
            for t in (reader, writer):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t

    async def _handshake(self, link: Link) -> None:
        self._set_state(LinkState.STARTING)
        self._parser.reset()
        self._frame_k = 0  # a new stream: its frames count from here
        # Odometry restarts from the pose it had: counts may have moved while we were away.
        self.odometry.reset(self.odometry.pose)
        self._mode_confirmed = False
        data = commands.start() * _RESYNC_STARTS
        if self.desired_mode is not OIMode.PASSIVE:
            data += _mode_command(self.desired_mode)
        data += commands.stream(self.config.packet_ids, self.config.baudrate)
        self.stats.restarts += 1
        try:
            await link.write(data)
        except LinkError as exc:
            self.log.warning("link_write_failed", error=str(exc))
            raise _Reopen from exc
        self._record(data)
        self._last_frame_t = self.clock.now()

    async def _watch(
        self, link: Link, reader: asyncio.Task[None], writer: asyncio.Task[None]
    ) -> None:
        period = STREAM_PERIOD_S
        await self._handshake(link)
        quiet_restarts = 0
        wait = period
        while not self._closing:
            await self.clock.sleep(wait)
            wait = period
            if reader.done() or writer.done():
                self.log.warning("link_lost", state=self.state.value)
                raise _Reopen
            silent = self.clock.now() - self._last_frame_t
            if silent <= self.config.stale_after_s:
                if self.state is LinkState.STREAMING:
                    quiet_restarts = 0
                # Next look when the stream would go stale (a period after it at worst, as
                # before), not every period: on a healthy link that is a third of the
                # wake-ups.  Capped, so that a closed reader is still noticed quickly.
                wait = min(max(period, self.config.stale_after_s - silent), WATCH_MAX_WAIT_S)
                continue
            if self.state is not LinkState.STALE:
                self.stats.stale_episodes += 1
                self._set_state(LinkState.STALE, silent_s=round(silent, 3))
                self._emit(LinkEvent.STALE, {"silent_s": silent})
            self.stop_motors()
            quiet_restarts += 1
            if quiet_restarts > self.config.restarts_before_reopen:
                raise _Reopen
            await self.clock.sleep(self._backoff.next())
            if self._closing:
                return
            await self._handshake(link)
            # Give the restarted stream a few periods before judging it again.
            await self.clock.sleep(period * self.config.stale_periods)
            if self.state is LinkState.STARTING:
                self._set_state(LinkState.STALE)

    async def _read_loop(self, link: Link) -> None:
        while True:
            data = await link.read(4096)
            if not data:
                return  # EOF: the watchdog reopens
            for ev in self._parser.feed(data):
                if isinstance(ev, Text):
                    self._on_text(ev.line)
                else:
                    self._on_frame(ev)
            s = self._parser.stats
            self.stats.checksum_errors = s.checksum_errors
            self.stats.false_headers = s.false_headers
            self.stats.skipped_bytes = s.skipped_bytes

    async def _write_loop(self, link: Link) -> None:
        while True:
            while not self._prio and not self._normal:
                self._wake.clear()
                await self._wake.wait()
            data = self._prio.popleft() if self._prio else self._normal.popleft()
            try:
                await link.write(data)
            except LinkError as exc:
                self.log.warning("link_write_failed", error=str(exc))
                return
            self.stats.commands += 1
            self._record(data)

    def _record(self, data: bytes) -> None:
        if self.writes is not None:
            self.writes.append((self.clock.now(), data))

    # --- events ----------------------------------------------------------------------------

    def _on_text(self, line: str) -> None:
        self.stats.text_lines += 1
        fw = parse_firmware(line)
        if fw is not None and fw != self.firmware:
            self.firmware = fw
            self.log.info("firmware", version=f"{fw.major}.{fw.minor}.{fw.patch}", build=fw.build)
            self._emit(LinkEvent.FIRMWARE, {"firmware": fw})
        self._emit(LinkEvent.TEXT, {"line": line})

    def _on_frame(self, frame: Frame) -> None:
        now = self.clock.now()
        self.stats.frames += 1
        skipped = self._parser.stats.skipped_bytes
        if skipped != self._skipped_at_last_frame:
            if self.stats.frames > 1:
                self.stats.resyncs += 1
            self._frame_k = 0  # frames may have been lost: count afresh
        self._skipped_at_last_frame = skipped
        self._last_frame_t = now
        try:
            pose = self.odometry.update(
                int(frame[PacketId.LEFT_ENCODER_COUNTS]), int(frame[PacketId.RIGHT_ENCODER_COUNTS])
            )
        except ValueError:
            pose = self.odometry.pose
        sf = SensorFrame(self.stats.frames, now, frame, pose)
        self.latest = sf
        # (A count restarted at 0 makes the sync forget its offset; never back in time.)
        sent = self._frame_sync.observe(self._frame_k * STREAM_PERIOD_S, now)
        self._frame_k += 1
        self._frame_t = max(self._frame_t, sent)
        self.odom_history.add(self._frame_t, pose)
        if self.state is not LinkState.STREAMING:
            self._backoff.reset()
            self._set_state(LinkState.STREAMING)
            self._emit(LinkEvent.UP, {})
        self._check_mode(sf)
        if self.on_frame is not None:
            try:
                self.on_frame(sf)
            except Exception:
                # The agent's bug must not kill the link that keeps the robot safe.
                self.log.exception("frame_callback_failed")
        waiters, self._waiters = self._waiters, []
        for w in waiters:
            if not w.done():
                w.set_result(sf)

    def _check_mode(self, sf: SensorFrame) -> None:
        mode = _mode(sf.values.get(PacketId.OI_MODE), self.config.mode_report_offset)
        if mode is None:
            return
        want = self.desired_mode
        if mode == want:
            if not self._mode_confirmed:
                self.actuator_epoch += 1
            self._mode_confirmed = True
            return
        # Mode changes take a frame or two (OI note 29): only a confirmed mode can "drop".
        if self._mode_confirmed and want in (OIMode.SAFE, OIMode.FULL) and mode is OIMode.PASSIVE:
            self._mode_confirmed = False
            self.stats.mode_drops += 1
            self.log.warning("mode_dropped", expected=want.name, reported=mode.name)
            self._emit(LinkEvent.MODE_DROPPED, {"expected": want, "reported": mode})

    def _emit(self, event: LinkEvent, detail: dict[str, Any]) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(event, detail)
        except Exception:
            self.log.exception("event_callback_failed", link_event=event.value)

    def _set_state(self, state: LinkState, **kw: Any) -> None:
        if state is self.state:
            return
        old, self.state = self.state, state
        self.log.info("link_state", old=old.value, new=state.value, **kw)


def _mode_command(mode: OIMode) -> bytes:
    if mode is OIMode.PASSIVE:
        return commands.start()
    if mode is OIMode.FULL:
        return commands.full()
    return commands.safe()
