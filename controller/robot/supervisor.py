"""The link supervisor — one robot's OI link kept alive, streaming and honest.

Per robot, configured by a URL (device path, pty or ``socket://``): open the link, send
Start, Safe and the stream request (checked against the baud budget, OI note 6), read the
firmware from a boot banner if one goes by (OI note 18), and then watch:

* a watchdog: no valid frame for ``stale_periods`` stream periods (45 ms) makes the link
  STALE — motors stop, the supervisor backs off (exponential, capped, jittered) and resends
  Start and the stream (OI notes 15, 16); if the link itself died, or resending does not
  help, it is reopened;
* an outage: silence and a link that ends (EOF, reset, a read or write error) raise the same
  :attr:`LinkEvent.STALE`, once, at the first loss; the outage ends, with
  :attr:`LinkEvent.UP`, only when a stream has run ``stable_after_s`` unbroken, so a link
  that flaps stays one outage.  A connection that dies before that counts as a failed open
  for the back-off;
* every handshake begins with a stop (Drive 0 and motors off, laid out so that a command
  cut short on the wire cannot swallow it) before Start, the mode and the stream request:
  the Create has no command watchdog and keeps driving on its last command;
* the encoders across a gap: their counts are cumulative while the robot stays powered, so
  the first frame after a gap gives the wheels' travel during it; a reboot (boot banner,
  mode Off, counts back at ~0) or a gap long enough for the 16-bit counters to wrap makes
  the pose unknown instead (:attr:`LinkEvent.POSE_LOST`, :attr:`LinkSupervisor.pose_lost`);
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
import random
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

import structlog

from controller.robot.linkconfig import (
    STREAM_PERIOD_S,
    WATCH_MAX_WAIT_S,
    SensorFrame,
    SupervisorConfig,
    SupervisorStats,
    _mode,
)
from controller.robot.linkfaults import (
    STOP_SEQUENCE,
    Backoff,
    LinkLoss,
    PoseLost,
    judge_gap,
)
from controller.robot.timesync import MinDelaySync, PoseHistory
from controller.runtime.clock import Clock, LoopClock
from controller.runtime.pacer import loop_pacer
from oi import commands
from oi.commands import Opcode
from oi.link import Link, LinkError, open_link
from oi.odometry import FirmwareVersion, Pose2D, encoder_delta, parse_firmware
from oi.packets import OIMode, PacketId
from oi.stream import Frame, StreamParser, Text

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
    UP = "up"  # first frame of a connection; after an outage: the stream is stable again
    STALE = "stale"  # an outage began: silence or a link that ended (detail: LinkLoss)
    MODE_DROPPED = "mode_dropped"
    FIRMWARE = "firmware"
    TEXT = "text"
    POSE_LOST = "pose_lost"  # odometry could not bridge a gap (detail: PoseLost)


Opener = Callable[[str, int], Awaitable[Link]]
FrameCallback = Callable[[SensorFrame], None]
EventCallback = Callable[[LinkEvent, dict[str, Any]], None]


async def _default_opener(url: str, baudrate: int) -> Link:
    return await open_link(url, baudrate)


class _Reopen(Exception):
    """Internal: the link must be closed and opened again."""

    def __init__(self, cause: LinkLoss) -> None:
        super().__init__(cause.value)
        self.cause = cause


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
        rng: random.Random | None = None,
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
        # Seeded by name by default (a str seed is stable across runs): replays repeat.
        self._backoff = Backoff(
            config.backoff_initial_s,
            config.backoff_max_s,
            config.backoff_jitter,
            rng if rng is not None else random.Random(f"backoff:{name}"),
        )
        #: Clock time of the first loss of the outage in progress (None: no outage).  It
        #: stays set through reopens and short-lived connections until a stream is stable.
        self.outage_since: float | None = None
        self._ever_up = False
        self._streaming_since = 0.0
        self._stable = False  # this stream has run stable_after_s unbroken
        self._held = False  # ... at least once since this connection was opened
        self._writable = False  # the handshake (which begins with the stop) has gone out
        # The encoders across a gap: the last counts seen and when, whether the next frame
        # follows a gap, and whether a boot banner went by since the last frame.
        self._last_counts: tuple[int, int] | None = None
        self._last_counts_t = 0.0
        self._gap = False
        self._rebooted = False
        #: Set when a gap could not be bridged (a reboot, a possible wrap); the fleet clears
        #: it with :meth:`clear_pose_lost` once the robot is relocalized.
        self.pose_lost: PoseLost | None = None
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

    @property
    def mode_confirmed(self) -> bool:
        """Packet 35 has reported :attr:`desired_mode` since it was last set or lost."""
        return self._mode_confirmed

    def clear_pose_lost(self) -> None:
        """The robot's pose is known again (relocalized): forget :attr:`pose_lost`."""
        self.pose_lost = None

    # --- running ---------------------------------------------------------------------------

    async def run(self) -> None:
        """Supervise until cancelled or :meth:`close`; never raises for link trouble."""
        try:
            while not self._closing:
                link = await self._open()
                if link is None:
                    return
                self._held = False
                try:
                    await self._session(link)
                except _Reopen as exc:
                    self.stats.reopens += 1
                    self._lost(exc.cause)
                finally:
                    await self._close_link(link)
                if not self._held and not self._closing:
                    # Connected, then lost before the stream held: as good as a failed open
                    # (a peer that accepts and resets at once was reopened 66 times a second).
                    self.stats.short_sessions += 1
                    delay = self._backoff.next()
                    self.log.warning("link_short_lived", retry_in_s=round(delay, 3))
                    await self.clock.sleep(delay)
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
        # What was queued for the old link is stale (the handshake's stop comes first).
        self._prio.clear()
        self._normal.clear()
        self._writable = False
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
        # The first frame of the new stream is checked against the last counts seen before
        # it (see _bridge_gap): the motion while we were away is in them.
        self._gap = True
        self._mode_confirmed = False
        # Stop first: a robot reached again after a gap (or by a new process after a crash)
        # may still be driving on its last command; Start and Safe come after.
        data = STOP_SEQUENCE + commands.start() * _RESYNC_STARTS
        if self.desired_mode is not OIMode.PASSIVE:
            data += _mode_command(self.desired_mode)
        data += commands.stream(self.config.packet_ids, self.config.baudrate)
        self.stats.restarts += 1
        try:
            await link.write(data)
        except LinkError as exc:
            self.log.warning("link_write_failed", error=str(exc))
            raise _Reopen(LinkLoss.WRITE_ERROR) from exc
        self._record(data)
        self._last_frame_t = self.clock.now()
        if not self._writable:
            self._writable = True
            if self._prio or self._normal:
                self._wake.set()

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
                cause = _loss_cause(reader, writer)
                self.log.warning("link_lost", state=self.state.value, cause=cause.value)
                raise _Reopen(cause)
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
                self._set_state(LinkState.STALE, silent_s=round(silent, 3))
                self._stable = False
                self._lost(LinkLoss.SILENT, silent)
            self.stop_motors()
            quiet_restarts += 1
            if quiet_restarts > self.config.restarts_before_reopen:
                raise _Reopen(LinkLoss.SILENT)
            await self.clock.sleep(self._backoff.next())
            if self._closing:
                return
            await self._handshake(link)
            # Give the restarted stream a few periods before judging it again.
            await self.clock.sleep(period * self.config.stale_periods)
            if self.state is LinkState.STARTING:
                self._set_state(LinkState.STALE)

    async def _read_loop(self, link: Link) -> None:
        # Frames go through the loop's pacer (urgent: ahead of laser decodes), so 32 robots'
        # frames arriving in one instant are handled in slices between which the loop's
        # timers run (controller.runtime.pacer), in arrival order.
        pacer = loop_pacer()
        while True:
            data = await link.read(4096)
            if not data:
                return  # EOF: the watchdog reopens
            await pacer.run_urgent(self._feed, data)

    def _feed(self, data: bytes) -> None:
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
            while not self._writable or (not self._prio and not self._normal):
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

    def _lost(self, cause: LinkLoss, silent_s: float | None = None) -> None:
        """The link was lost: the first loss of an outage is its one STALE (never before the
        first frame ever, nor while closing)."""
        if self._closing:
            return
        if not self._ever_up:
            if cause is LinkLoss.SILENT:
                self.stats.stale_episodes += 1  # a silent start: counted, nobody to tell
            return
        if self.outage_since is not None:
            return  # the outage goes on: it was reported when it began
        now = self.clock.now()
        if silent_s is None:
            silent_s = now - self._last_frame_t
        self.outage_since = now
        self.stats.stale_episodes += 1
        self._set_state(LinkState.STALE, cause=cause.value)
        self.log.warning("link_outage", cause=cause.value, silent_s=round(silent_s, 3))
        self._emit(LinkEvent.STALE, {"cause": cause, "silent_s": silent_s})

    def _record(self, data: bytes) -> None:
        if self.writes is not None:
            self.writes.append((self.clock.now(), data))

    # --- events ----------------------------------------------------------------------------

    def _on_text(self, line: str) -> None:
        self.stats.text_lines += 1
        fw = parse_firmware(line)
        if fw is not None:
            # A boot banner: the robot restarted, its encoder counters with it.
            self._rebooted = True
            self._gap = True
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
        left = int(frame[PacketId.LEFT_ENCODER_COUNTS])
        right = int(frame[PacketId.RIGHT_ENCODER_COUNTS])
        if self._gap:
            self._bridge_gap(frame, left, right, now)
        try:
            pose = self.odometry.update(left, right)
        except ValueError:
            pose = self.odometry.pose
        else:
            self._last_counts, self._last_counts_t = (left, right), now
        sf = SensorFrame(self.stats.frames, now, frame, pose)
        self.latest = sf
        # (A count restarted at 0 makes the sync forget its offset; never back in time.)
        sent = self._frame_sync.observe(self._frame_k * STREAM_PERIOD_S, now)
        self._frame_k += 1
        self._frame_t = max(self._frame_t, sent)
        self.odom_history.add(self._frame_t, pose)
        if self.state is not LinkState.STREAMING:
            self._set_state(LinkState.STREAMING)
            self._streaming_since = now
            self._stable = False
            if not self._ever_up:
                self._ever_up = True
                self._emit(LinkEvent.UP, {})
        if not self._stable and now - self._streaming_since >= self.config.stable_after_s:
            self._stable = self._held = True
            self._backoff.reset()
            if self.outage_since is not None:
                # Only a stream that held ends the outage: a link that flaps stays one
                # outage for the agent (and for the fleet's fail_after_s).
                outage_s = now - self.outage_since
                self.outage_since = None
                self.log.info("link_restored", outage_s=round(outage_s, 3))
                self._emit(LinkEvent.UP, {"outage_s": outage_s})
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

    def _bridge_gap(self, frame: Frame, left: int, right: int, now: float) -> None:
        """The first frame after a gap: keep the wheels' travel in it, or say it is lost."""
        self._gap = False
        rebooted, self._rebooted = self._rebooted, False
        last = self._last_counts
        if last is None:
            return  # nothing seen yet: this frame only starts odometry
        gap_s = now - self._last_counts_t
        mode = _mode(frame.get(PacketId.OI_MODE), self.config.mode_report_offset)
        reason = judge_gap(
            last, (left, right), gap_s, self.config.max_wheel_mm_s, rebooted, mode is OIMode.OFF
        )
        if reason is None:
            # Odometry still holds the counts from before the gap: this frame's update
            # integrates the travel in between (one arc: the best a single reading allows).
            if gap_s > 2.0 * STREAM_PERIOD_S:
                self.stats.gaps_bridged += 1
                self.log.info(
                    "gap_bridged",
                    gap_s=round(gap_s, 3),
                    left_counts=encoder_delta(last[0], left),
                    right_counts=encoder_delta(last[1], right),
                )
            return
        self.odometry.reset(self.odometry.pose)
        self.stats.poses_lost += 1
        lost = PoseLost(reason, now, gap_s)
        self.pose_lost = lost
        self.log.warning("pose_lost", reason=reason.value, gap_s=round(gap_s, 3))
        self._emit(LinkEvent.POSE_LOST, {"pose_lost": lost})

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


def _loss_cause(reader: asyncio.Task[None], writer: asyncio.Task[None]) -> LinkLoss:
    if reader.done() and not reader.cancelled():
        return LinkLoss.READ_ERROR if reader.exception() is not None else LinkLoss.ENDED
    return LinkLoss.WRITE_ERROR


def _mode_command(mode: OIMode) -> bytes:
    if mode is OIMode.PASSIVE:
        return commands.start()
    if mode is OIMode.FULL:
        return commands.full()
    return commands.safe()
