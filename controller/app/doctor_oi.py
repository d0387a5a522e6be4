"""Runs the bring-up checks of one robot's Open Interface: the port, the FTDI latency timer,
the firmware, the stream's 15 ms period, the OI modes, the battery, every sensor's range, the
dock, and (only when asked) a 2 cm motion check.

The robot is talked to with the same codecs the service uses (:mod:`oi.commands`,
:mod:`oi.stream`, the service's stream list from :mod:`controller.robot.linkconfig`).  Without
``move`` the only actuator command it is sent is Drive 0; Reset (which reboots it) only with
``reset``.  Whatever happens -- a failed check, an exception, a cancel (Ctrl-C) -- the robot
gets Drive 0, Start (Passive, so it charges on its dock) and Stop before the port closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller.app.doctor_checks import (
    Check,
    CheckResult,
    DoctorOptions,
    Emit,
    PortFailure,
    Report,
    Status,
    Value,
    open_port,
)
from controller.app.doctor_readings import (
    CLIFFS,
    judge_battery,
    judge_dock,
    judge_sensors,
    report_latency,
)
from controller.robot.linkconfig import DEFAULT_STREAM, STREAM_PERIOD_S
from controller.runtime.config import RobotConfig
from oi import commands
from oi.link import Link, LinkError
from oi.odometry import COUNTS_PER_REV, WHEEL_DIAMETER_MM, encoder_delta, parse_firmware
from oi.packets import (
    BumpsWheelDrops,
    OIMode,
    PacketId,
)
from oi.stream import Frame, StreamParser, Text

#: The service's stop (docs/design.md §7): Drive 0, then Start (Passive), then Stop.
SAFE_END = commands.drive(0, 0) + commands.start() + commands.stop()
#: The longest command is 35 bytes: 35 Starts fill whatever a crashed writer left pending and
#: leave a Start (OI note 19).
RESYNC_STARTS = 35
#: Group 100 carries every sensor (7-58); it fits a period at 115200 baud. At 19200 only the
#: service's own list is tried (it does not fit either: the check then says so).
STREAM_LISTS: tuple[tuple[int, ...], ...] = ((PacketId.GROUP_100,), DEFAULT_STREAM)
#: The period is off when its mean is more than this fraction away from 15 ms.
PERIOD_TOLERANCE = 0.10
#: The service calls a link stale after three periods without a frame (robot/linkconfig).
STALE_GAP_S = 3 * STREAM_PERIOD_S
#: Bytes a text line may take beyond its stripped characters (CR LF, padding blanks).
TEXT_SLACK = 8
MOVE_MM = 20.0
MOVE_MM_S = 50
COUNTS_PER_MM = COUNTS_PER_REV / (math.pi * WHEEL_DIAMETER_MM)


@dataclass
class _Reader:
    """Reads the link in the background: frames with their arrival times, text, parser stats."""

    parser: StreamParser
    frames: list[tuple[float, Frame]] = field(default_factory=list)
    texts: list[str] = field(default_factory=list)
    skip_reads: int = 0  # reads that held bytes outside frames and text: resyncs
    eof: bool = False
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    async def run(self, link: Link) -> None:
        loop = asyncio.get_running_loop()
        try:
            while data := await link.read(4096):
                t = loop.time()
                skipped = self.parser.stats.skipped_bytes
                # Text lines are skipped bytes too: each its characters, the blanks stripped
                # from its ends and its CR LF (TEXT_SLACK covers those two).
                text_bytes = 0
                for ev in self.parser.feed(data):
                    if isinstance(ev, Text):
                        self.texts.append(ev.line)
                        text_bytes += len(ev.line) + TEXT_SLACK
                    else:
                        self.frames.append((t, ev))
                if self.parser.stats.skipped_bytes - skipped > text_bytes:
                    self.skip_reads += 1
                self.changed.set()
        finally:
            self.eof = True
            self.changed.set()

    async def wait_for(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``pred()`` holds (re-checked on every read) or ``timeout_s`` passes."""
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    if self.eof:
                        return pred()
                    self.changed.clear()
                    await self.changed.wait()
        except TimeoutError:
            return pred()
        return True

    def latest(self) -> Frame | None:
        return self.frames[-1][1] if self.frames else None


def _mode(value: int | None, offset: int) -> OIMode | None:
    if value is None:
        return None
    v = int(value) - offset
    return OIMode(v) if 0 <= v <= 3 else None


class _Session:
    """One open OI link with its reader; every check below runs on it."""

    def __init__(self, link: Link, reader: _Reader, options: DoctorOptions) -> None:
        self.link = link
        self.reader = reader
        self.options = options
        self.mode_offset = 0  # 1 on 6xx firmware that reports mode + 1 (OI note 4)

    async def send(self, data: bytes) -> None:
        await self.link.write(data)

    def mode(self) -> OIMode | None:
        f = self.reader.latest()
        return _mode(f.get(PacketId.OI_MODE) if f is not None else None, self.mode_offset)

    async def wait_mode(self, mode: OIMode) -> bool:
        # A fresh frame must say so: the frames already in may predate the command.
        n = len(self.reader.frames)

        def seen() -> bool:
            return len(self.reader.frames) > n and self.mode() is mode

        return await self.reader.wait_for(seen, self.options.reply_timeout_s)


async def check_oi(robot: RobotConfig, options: DoctorOptions, report: Report) -> None:
    """The OI checks of ``robot``, each result handed to ``report`` as soon as it is known."""

    done: set[Check] = set()

    def result(check: Check, status: Status, summary: str, fix: str = "", **values: Value) -> None:
        done.add(check)
        report(CheckResult(robot.name, check, status, summary, fix, dict(values)))

    later = (Check.FIRMWARE, Check.STREAM, Check.BATTERY, Check.SENSORS, Check.DOCK, Check.MODES)
    opened = await open_port(robot.oi, robot.baud, options.open_timeout_s)
    if isinstance(opened, PortFailure):
        result(Check.OI_PORT, Status.FAIL, f"OI port {opened.summary}", opened.fix)
        report_latency(robot, options, report)
        for c in (*later, Check.MOVE):
            result(c, Status.SKIP, "not checked: the OI port did not open")
        return
    link = opened
    result(Check.OI_PORT, Status.PASS, f"OI port {robot.oi} opened at {robot.baud} baud")
    report_latency(robot, options, report)
    ids = next(
        (
            ids
            for ids in STREAM_LISTS
            if commands.stream_frame_size(ids) <= commands.stream_budget(robot.baud)
        ),
        None,
    )
    reader = _Reader(StreamParser(ids if ids is not None else DEFAULT_STREAM))
    reading = asyncio.create_task(reader.run(link), name=f"doctor:{robot.name}:read")
    session = _Session(link, reader, options)
    try:
        await _firmware(session, robot, options, result)
        if ids is None:
            result(
                Check.STREAM,
                Status.FAIL,
                f"at {robot.baud} baud no stream the controller uses fits one 15 ms period "
                "(OI note 6)",
                "switch the robot back to 115200 baud (take its battery out for a moment) "
                "and drop baud from the config",
            )
            for c in (*later[2:], Check.MOVE):
                result(c, Status.SKIP, "not checked: no sensor stream")
            return
        # Stop first (a robot left driving by a crashed controller), then resync the command
        # framing and open the OI in Passive, then stream.
        await session.send(
            commands.drive(0, 0)
            + commands.start() * RESYNC_STARTS
            + commands.stream(ids, robot.baud)
        )
        if not await _stream(session, robot, options, result):
            for c in (*later[2:], Check.MOVE):
                result(c, Status.SKIP, "not checked: no sensor stream")
            return
        frames = [f for _, f in reader.frames]
        judge_battery(frames[-1], options, result)
        judge_sensors(frames, result)
        docked = judge_dock(frames, result)
        await _modes(session, docked, result)
        if options.move:
            await _move(session, docked, result)
        else:
            result(Check.MOVE, Status.SKIP, "not run (--move drives 2 cm and back)")
    except (LinkError, OSError) as exc:
        # The check that was running when the link went is the one that failed.
        running = next((c for c in (*later, Check.MOVE) if c not in done), Check.MOVE)
        result(
            running,
            Status.FAIL,
            f"OI link {robot.oi} failed: {exc}",
            "check the cable or bridge; a link that drops under load loses the robot",
        )
        for c in (*later, Check.MOVE):
            if c not in done:
                result(c, Status.SKIP, "not checked: the OI link failed")
    finally:
        with contextlib.suppress(LinkError, OSError):
            await link.write(SAFE_END)  # never awaits the peer: it runs even when cancelled
        reading.cancel()
        with contextlib.suppress(asyncio.CancelledError, LinkError, OSError):
            await asyncio.shield(_close(link))


async def _close(link: Link) -> None:
    await link.drain()
    await link.aclose()


async def _firmware(
    session: _Session, robot: RobotConfig, options: DoctorOptions, result: Emit
) -> None:
    reader = session.reader
    if options.reset:
        await session.send(commands.reset())

        def firmware_seen() -> bool:
            return any(parse_firmware(t) for t in reader.texts)

        await reader.wait_for(firmware_seen, options.reset_wait_s)
        # The banner goes on for a few lines after the version; let it end.
        await reader.wait_for(lambda: False, min(1.0, options.reset_wait_s))
    else:
        # A robot just powered on, or one charging, may be printing; the rest print nothing.
        await reader.wait_for(lambda: False, 0.2)
    fw = next((v for t in reader.texts if (v := parse_firmware(t)) is not None), None)
    if fw is not None:
        version = f"{fw.major}.{fw.minor}.{fw.patch}"
        result(
            Check.FIRMWARE,
            Status.PASS,
            f"firmware {version}{' (stm32)' if fw.stm32 else ''} from the boot banner",
            firmware=version,
        )
    elif options.reset:
        result(
            Check.FIRMWARE,
            Status.FAIL,
            f"no boot banner with a firmware version within {options.reset_wait_s:g} s of Reset",
            "is the robot's TX wired (pin 4) and the baud rate right? "
            "A robot that does not reboot on Reset may be asleep: press Clean once",
            text_lines=len(reader.texts),
        )
    else:
        result(
            Check.FIRMWARE,
            Status.SKIP,
            "no banner seen: the robot prints its firmware only at boot "
            "(--reset reboots it to read it)",
            text_lines=len(reader.texts),
        )


async def _stream(
    session: _Session, robot: RobotConfig, options: DoctorOptions, result: Emit
) -> bool:
    """Time the stream from its first frame for ``measure_s``; whether frames came at all."""
    reader = session.reader
    stats = reader.parser.stats
    if not await reader.wait_for(lambda: bool(reader.frames), options.reply_timeout_s):
        if stats.bytes_in > 0:
            result(
                Check.STREAM,
                Status.FAIL,
                f"{stats.bytes_in} bytes but no valid frame in {options.reply_timeout_s:g} s "
                f"({stats.checksum_errors} bad checksums, {stats.false_headers} false headers)",
                f"is the robot at {robot.baud} baud (OI note 14)? Does another program "
                "write to the port?",
                bytes=stats.bytes_in,
                checksum_errors=stats.checksum_errors,
            )
        elif reader.eof:
            result(
                Check.STREAM,
                Status.FAIL,
                "the port closed before the robot sent anything",
                "a bridge that hangs up at once serves another client: is the service (or "
                "another doctor) connected to it?",
            )
        else:
            result(
                Check.STREAM,
                Status.FAIL,
                f"no bytes from the robot in {options.reply_timeout_s:g} s after Start and the "
                "stream request",
                "is the robot switched on? Asleep (OI note 1): press Clean once to wake it; "
                "else check the cable's TX/RX and the baud rate",
            )
        return False
    t0 = reader.frames[0][0]
    base = (stats.checksum_errors, stats.false_headers, reader.skip_reads)
    await reader.wait_for(lambda: reader.eof, options.measure_s)
    times = np.array([t for t, _ in reader.frames])
    times = times[times >= t0]
    bad = stats.checksum_errors - base[0]
    false_headers = stats.false_headers - base[1]
    resyncs = reader.skip_reads - base[2]
    values: dict[str, Value] = {
        "frames": int(times.size),
        "checksum_errors": bad,
        "false_headers": false_headers,
        "resyncs": resyncs,
    }
    if times.size < 3:
        result(
            Check.STREAM,
            Status.FAIL,
            f"only {times.size} frames in {options.measure_s:g} s "
            f"({bad} bad checksums, {resyncs} resyncs)",
            "the link drops the stream: check the cable, the bridge, and the baud rate",
            **values,
        )
        return bool(times.size)
    gaps = np.diff(times)
    mean = float((times[-1] - times[0]) / (times.size - 1))
    p95 = float(np.percentile(gaps, 95))
    worst = float(gaps.max())
    values |= {"period_ms": mean * 1e3, "p95_ms": p95 * 1e3, "max_gap_ms": worst * 1e3}
    text = (
        f"{times.size} frames, period {mean * 1e3:.1f} ms (p95 {p95 * 1e3:.1f}, max "
        f"{worst * 1e3:.1f}), {bad} bad checksums, {resyncs} resyncs"
    )
    if abs(mean - STREAM_PERIOD_S) > PERIOD_TOLERANCE * STREAM_PERIOD_S:
        result(
            Check.STREAM,
            Status.FAIL,
            f"{text}: the period should be {STREAM_PERIOD_S * 1e3:.0f} ms",
            "the robot's stream is not what the controller times odometry by: is it a "
            "Create 2 (Roomba 600 OI)? A bridge that buffers (ser2net without raw mode)?",
            **values,
        )
    elif bad or false_headers or resyncs:
        result(
            Check.STREAM,
            Status.WARN,
            f"{text}: bytes were lost or corrupted",
            "noise on the line: check the cable and its connector, keep it away from the "
            "motors; the controller resynchronises, but every lost frame is lost odometry",
            **values,
        )
    elif worst > STALE_GAP_S or p95 > 2 * STREAM_PERIOD_S:
        result(
            Check.STREAM,
            Status.WARN,
            f"{text}: frames arrive in bunches",
            "a gap over 45 ms makes the service call the link stale: set the FTDI latency "
            "timer to 1 ms, and check the host's load and the bridge (Wi-Fi power saving)",
            **values,
        )
    else:
        result(Check.STREAM, Status.PASS, text, **values)
    return True


async def _modes(session: _Session, docked: bool, result: Emit) -> None:
    """Start -> Passive, Safe (Full on a charger, where Safe drops at once), back to Passive."""
    first = session.reader.frames[0][1].get(PacketId.OI_MODE)
    if _mode(first, 0) is OIMode.SAFE and session.mode() is OIMode.SAFE:
        # Passive read as 2 after Start: the 6xx firmware's off-by-one (OI note 4).
        session.mode_offset = 1
    after_start = session.mode()
    seen = [f"Start → {after_start.name if after_start is not None else first}"]
    if after_start is not OIMode.PASSIVE:
        result(
            Check.MODES,
            Status.FAIL,
            f"packet 35 reads {first} after Start, not Passive (1)",
            "the OI did not open: is the robot asleep (press Clean) or at another baud rate?",
            mode=int(first) if first is not None else None,
        )
        return
    # On a powered charger Safe drops to Passive at once (OI note 3): try Full there instead,
    # which holds, with nothing commanded to move.
    target, command = (OIMode.FULL, commands.full()) if docked else (OIMode.SAFE, commands.safe())
    await session.send(command)
    ok = await session.wait_mode(target)
    now = session.mode()
    seen.append(f"{target.name.title()} → {now.name if now else '?'}")
    await session.send(commands.start())
    back = await session.wait_mode(OIMode.PASSIVE)
    now = session.mode()
    seen.append(f"Start → {now.name if now else '?'}")
    text = ", ".join(seen) + " (packet 35)"
    off_by_one = " (mode reported + 1: 6xx firmware, OI note 4)" if session.mode_offset else ""
    if not ok:
        why = (
            "a cliff or wheel drop drops Safe at once (OI note 3): put the robot on flat floor"
            if target is OIMode.SAFE
            else "the OI ignored Full: is the robot a Create 2 (not a Roomba with OI off)?"
        )
        result(Check.MODES, Status.FAIL, f"{text}: {target.name.title()} not confirmed", why)
    elif not back:
        result(
            Check.MODES,
            Status.FAIL,
            f"{text}: Passive not confirmed",
            "the robot stayed out of Passive: it will not charge; power-cycle it",
        )
    elif off_by_one:
        result(
            Check.MODES,
            Status.WARN,
            text + off_by_one,
            "set mode_report_offset = 1 for this robot's link (controller/robot/linkconfig.py)",
        )
    else:
        result(Check.MODES, Status.PASS, text)


async def _move(session: _Session, docked: bool, result: Emit) -> None:
    """Drive 2 cm and back at 5 cm/s, checking both encoders count each way; always Drive 0."""
    # Off the dock: Safe, forward first (the cliff sensors look ahead).  On it: Safe would drop
    # at once on the charger (OI note 3), so Full, and backward first, off the contacts.
    mode, command = (OIMode.FULL, commands.full()) if docked else (OIMode.SAFE, commands.safe())
    legs = (-MOVE_MM_S, MOVE_MM_S) if docked else (MOVE_MM_S, -MOVE_MM_S)
    try:
        await session.send(command)
        if not await session.wait_mode(mode):
            result(
                Check.MOVE,
                Status.FAIL,
                f"{mode.name.title()} not confirmed: nothing moved",
                "see the modes check",
            )
            return
        expect = MOVE_MM * COUNTS_PER_MM
        seen: list[str] = []
        for v in legs:
            moved = await _leg(session, v, MOVE_MM / abs(v))
            if isinstance(moved, str):
                result(Check.MOVE, Status.FAIL, moved, "clear the robot's way and try again")
                return
            dl, dr = moved
            seen.append(f"{'forward' if v > 0 else 'back'} L {dl:+d} R {dr:+d}")
            for name, d in (("left", dl), ("right", dr)):
                if d * v <= 0 or not 0.4 * expect <= abs(d) <= 2.0 * expect:
                    result(
                        Check.MOVE,
                        Status.FAIL,
                        f"{', '.join(seen)} counts, expected ±{expect:.0f}: the {name} "
                        "encoder did not count the move",
                        f"is the {name} wheel free to turn (hair, a stall)? Else its encoder "
                        "or motor is faulty",
                        left_counts=dl,
                        right_counts=dr,
                    )
                    return
        result(
            Check.MOVE,
            Status.PASS,
            f"{MOVE_MM:.0f} mm {'back and forward' if docked else 'forward and back'} in "
            f"{mode.name.title()}: {', '.join(seen)} counts (expected ±{expect:.0f})",
            expected_counts=round(expect),
        )
    finally:
        await session.send(commands.drive(0, 0) + commands.start())


async def _leg(session: _Session, velocity: int, seconds: float) -> tuple[int, int] | str:
    """Drive straight at ``velocity`` mm/s for ``seconds``; encoder deltas, or why it stopped."""
    reader = session.reader
    f0 = reader.latest()
    assert f0 is not None
    n0 = len(reader.frames)
    l0, r0 = f0[PacketId.LEFT_ENCODER_COUNTS], f0[PacketId.RIGHT_ENCODER_COUNTS]
    await session.send(commands.drive_direct(velocity, velocity))

    def tripped() -> bool:
        f = reader.latest()
        if f is None or len(reader.frames) == n0:
            return False
        drops = BumpsWheelDrops.WHEEL_DROP_LEFT | BumpsWheelDrops.WHEEL_DROP_RIGHT
        bumps = BumpsWheelDrops(f.get(PacketId.BUMPS_WHEEL_DROPS, 0))
        cliff = any(f.get(pid, 0) for pid, _ in CLIFFS)
        return bool(bumps & drops) or cliff or (velocity > 0 and bool(bumps))

    stopped = await reader.wait_for(tripped, seconds)
    await session.send(commands.drive(0, 0))
    if stopped:
        return "stopped early: a bump, cliff or wheel drop was reported while moving"
    # Let the wheels stop and a frame or two report the final counts.
    n1 = len(reader.frames)
    await reader.wait_for(lambda: len(reader.frames) >= n1 + 8, 1.0)
    f1 = reader.latest()
    assert f1 is not None
    dl = encoder_delta(l0, f1[PacketId.LEFT_ENCODER_COUNTS])
    dr = encoder_delta(r0, f1[PacketId.RIGHT_ENCODER_COUNTS])
    return dl, dr
