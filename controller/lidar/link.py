"""The async SCIP 2.0 client over a byte link, and the pump that serves a virtual URG.

:class:`LaserClient` is the host end: it runs the driver recipe of docs/scip-notes.md §10 (QT to stop
any stream, RS, VV, PP for the geometry, BM, then MD over the whole field of view) and turns
the sensor's MD stream into :class:`~controller.lidar.scan.Scan` values.  :func:`serve_urg` is
the device end: it moves a :class:`~controller.lidar.urg.VirtualURG04LX` through clock time
and carries its bytes, so the simulator's lasers reach the controller exactly as a real one
would (docs/design.md §5).  The link is an :class:`oi.link.Link`: over a serial port, a pty or
``socket://``, or an in-memory pair.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.lidar.scip_host import (
    Event,
    Parameters,
    ReplyError,
    Resync,
    ScanError,
    ScanReply,
    ScipClient,
    StatusReply,
    VersionInfo,
)
from controller.lidar.urg import SCAN_PERIOD_US, VirtualURG04LX
from controller.robot.timesync import MinDelaySync
from controller.runtime.clock import Clock
from controller.runtime.pacer import loop_pacer
from oi.link import Link

READ_SIZE = 4096
SCAN_PERIOD_S = SCAN_PERIOD_US / 1e6  # one revolution of the URG-04LX (600 rpm)


class LaserError(RuntimeError):
    """The sensor did not answer as a SCIP 2.0 URG should."""


class LaserClient:
    """Host side of one Hokuyo over a byte link, in clock time.

    ``start()`` brings the sensor into MD streaming; ``scans()`` yields one Scan per revolution
    (angles from the PP parameters, ranges in metres with nan for error codes, ``t`` the
    client-clock time its front beam was measured, from the device's stamp by
    :class:`~controller.robot.timesync.MinDelaySync`; never later than its receipt).  Damaged replies are counted, never raised.  A consumer
    slower than 10 Hz gets the freshest scans: older queued ones are dropped and counted.
    """

    def __init__(
        self,
        link: Link,
        clock: Clock,
        *,
        timeout: float = 1.0,
        scan_timeout: float = 1.6,
        queue_size: int = 4,
        cluster: int = 1,
        scan_interval: int = 0,
    ) -> None:
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")
        if not (math.isfinite(scan_timeout) and scan_timeout > 0):
            raise ValueError(f"scan_timeout must be > 0 seconds, got {scan_timeout!r}")
        if not 1 <= queue_size <= 1000:
            raise ValueError(f"queue_size must be in 1..1000, got {queue_size!r}")
        if not 1 <= cluster <= 99:
            raise ValueError(f"cluster must be in 1..99, got {cluster!r}")
        if not 0 <= scan_interval <= 9:
            raise ValueError(f"scan_interval must be in 0..9, got {scan_interval!r}")
        if scan_timeout <= SCAN_PERIOD_S * (scan_interval + 1):
            raise ValueError(
                f"scan_timeout must be longer than a scan every {scan_interval + 1} revolutions "
                f"({SCAN_PERIOD_S * (scan_interval + 1):.1f} s), got {scan_timeout!r}"
            )
        self.link = link
        self.clock = clock
        self.timeout = timeout
        self.scan_timeout = scan_timeout
        self.cluster = cluster
        # MD's scan interval: the sensor sends one revolution, then skips this many (each
        # 0.1 s).  A host that matches a scan every 10 cm needs nowhere near 10 Hz at 0.25 m/s,
        # and every skipped revolution is bytes not sent, decoded or queued.
        self.scan_interval = scan_interval
        self.protocol = ScipClient()
        self.version: VersionInfo | None = None
        self.parameters: Parameters | None = None
        self.scans_received = 0
        self.dropped = 0
        self.stream_errors = 0  # MD blocks whose status was not 99 (hardware trouble, 0M…)
        self.stale_replies = 0  # replies nobody was waiting for
        self.device_ms = 0  # last scan's time stamp, unwrapped past the 24-bit timer wrap
        # Scans are stamped with when they were measured, not when they arrived.
        self.sync = MinDelaySync()
        self._last_stamp: int | None = None
        self._wraps = 0
        self._scans: asyncio.Queue[Scan | None] = asyncio.Queue(maxsize=queue_size)
        self._replies: asyncio.Queue[Event | None] = asyncio.Queue()  # None: end of stream
        self._reader: asyncio.Task[None] | None = None
        self._reader_error: BaseException | None = None
        self._eof = False
        self._streaming = False
        self._angles: dict[tuple[int, int, int], npt.NDArray[np.float64]] = {}

    # -- counters from the parser ---------------------------------------------------------------
    @property
    def checksum_errors(self) -> int:
        return self.protocol.checksum_errors

    @property
    def resyncs(self) -> int:
        return self.protocol.resyncs

    @property
    def reply_errors(self) -> int:
        return self.protocol.reply_errors

    # -- life cycle -------------------------------------------------------------------------------
    async def start(self, *, reset: bool = True) -> None:
        """Stop any stream, identify the sensor, read its geometry and start MD over AMIN..AMAX."""
        if self._reader is None:
            self._reader = asyncio.create_task(self._read_loop(), name="laser-reader")
        p = self.protocol
        # The driver recipe of §10: a sensor still streaming answers QT after its pending
        # data; one that refuses QT is in time-adjust mode (TM2 ends it); one that stays
        # silent may still speak SCIP 1.1 (SCIP2.0 switches it).
        for _ in range(3):
            try:
                qt: Event | None = await self._request(p.quit())
            except TimeoutError:
                qt = None
            if isinstance(qt, StatusReply) and qt.status == "00":
                break
            await self._try(p.time_mode(2) if isinstance(qt, StatusReply) else p.scip2())
        else:
            raise LaserError("no answer to QT: is a SCIP 2.0 sensor connected?")
        if reset:
            self._expect_ok(await self._request(p.reset()), "RS")
        version = await self._request(p.request_version())
        if not isinstance(version, VersionInfo):
            raise LaserError(f"VV failed: {version!r}")
        self.version = version
        params = await self._request(p.request_parameters())
        if not isinstance(params, Parameters):
            raise LaserError(f"PP failed: {params!r}")
        self.parameters = params
        bm = await self._request(p.laser_on())
        if not (isinstance(bm, StatusReply) and bm.status in ("00", "02")):
            raise LaserError(f"BM failed: {bm!r}")
        md = p.start_md(params.amin, params.amax, self.cluster, self.scan_interval, 0)
        self._streaming = True
        try:
            self._expect_ok(await self._request(md), "MD")
        except BaseException:
            self._streaming = False
            raise

    async def stop(self) -> None:
        """QT: stop the stream and switch the laser off; ends ``scans()``."""
        self._streaming = False
        try:
            if self._reader is not None and not self._reader.done():
                with contextlib.suppress(TimeoutError):
                    await self._request(self.protocol.quit())
        finally:
            if self._reader is not None:
                self._reader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._reader
            self._finish()

    def close(self) -> None:
        self.link.close()

    async def scans(self) -> AsyncIterator[Scan]:
        """Scans as they arrive; TimeoutError if the stream stalls for ``scan_timeout`` seconds."""
        while True:
            try:
                async with asyncio.timeout(self.clock.to_loop(self.scan_timeout)):
                    scan = await self._scans.get()
            except TimeoutError:
                raise TimeoutError(f"no laser scan for {self.scan_timeout} s") from None
            if scan is None:
                self._scans.put_nowait(None)  # keep the end visible to any other iterator
                if self._reader_error is not None:
                    raise self._reader_error
                return
            yield scan

    # -- internals ------------------------------------------------------------------------------
    @staticmethod
    def _expect_ok(reply: Event, what: str) -> None:
        if not (isinstance(reply, StatusReply) and reply.status == "00"):
            raise LaserError(f"{what} failed: {reply!r}")

    async def _try(self, line: bytes) -> None:
        """Send a recovery command; its answer, if any, does not matter."""
        with contextlib.suppress(TimeoutError):
            await self._request(line)

    async def _request(self, line: bytes) -> Event:
        """Send one command line and wait for the reply whose echo matches it."""
        echo = line.rstrip(b"\n").decode("ascii")
        while not self._replies.empty():  # anything queued now answers an older request
            self._replies.get_nowait()
            self.stale_replies += 1
        await self.link.write(line)
        async with asyncio.timeout(self.clock.to_loop(self.timeout)):
            while True:
                reply = await self._replies.get()
                if reply is None:
                    self._replies.put_nowait(None)
                    raise LaserError(
                        "link closed while waiting for a reply"
                    ) from self._reader_error
                if getattr(reply, "echo", None) == echo:
                    return reply
                self.stale_replies += 1

    async def _read_loop(self) -> None:
        pacer = loop_pacer()
        try:
            while True:
                data = await self.link.read(READ_SIZE)
                if not data:
                    break
                # Stamped on receipt; decoded when the loop's pacer gives it a slice: 32
                # lasers' scans land in one instant, and their decodes in one block would
                # hold every timer back (controller.runtime.pacer).
                await pacer.run(self._feed, data, self.clock.now())
        except asyncio.CancelledError:
            raise
        except Exception as e:  # surfaced to the consumer through scans()
            self._reader_error = e
        self._eof = True
        self._replies.put_nowait(None)
        self._finish()

    def _feed(self, data: bytes, t: float) -> None:
        for ev in self.protocol.feed(data):
            self._dispatch(ev, t)

    def _finish(self) -> None:
        if self._scans.full():
            self._scans.get_nowait()
            self.dropped += 1
        self._scans.put_nowait(None)

    def _dispatch(self, ev: Event, t: float) -> None:
        if isinstance(ev, ScanReply):
            if ev.command in ("MD", "MS"):
                if self.parameters is None or not self._streaming:
                    # A stream left running by an earlier session, or the tail of ours
                    # after QT: not asked for, so not a scan of this client.
                    self.stale_replies += 1
                    return
                self._push(self._to_scan(ev, t))
            else:
                self._replies.put_nowait(ev)
            return
        if isinstance(ev, StatusReply) and ev.command in ("MD", "MS") and ev.status != "00":
            self.stream_errors += 1
            return
        if isinstance(ev, ScanError | ReplyError | Resync):
            return  # counted by the parser
        self._replies.put_nowait(ev)

    def _push(self, scan: Scan) -> None:
        if self._scans.full():
            self._scans.get_nowait()
            self.dropped += 1
        self._scans.put_nowait(scan)

    def _to_scan(self, ev: ScanReply, t: float) -> Scan:
        params = self.parameters
        assert params is not None
        key = (ev.first, ev.last, ev.cluster)
        angles = self._angles.get(key)
        if angles is None:
            angles = params.step_angle(ev.steps())
            angles.setflags(write=False)
            self._angles[key] = angles
        raw = ev.ranges_mm
        ok = (raw >= params.dmin_mm) & (raw <= params.dmax_mm)
        ranges = np.where(ok, raw / 1000.0, np.nan)
        self._stamp(ev.timestamp_ms)
        self.scans_received += 1
        # The stamp is taken at step 0 and the data can leave once its last step is measured:
        # the least-delayed arrivals pin that moment to host time.  The scan's time is its
        # front beam's (AFRT), the middle of the sweep, that many steps earlier.
        step_s = 60.0 / (params.scan_rpm * params.ares)
        done = self.sync.observe(self.device_ms / 1000.0 + (ev.last + 1) * step_s, t)
        return Scan(
            t=done - (ev.last + 1 - params.afrt) * step_s,
            angles=angles,
            ranges=ranges,
            max_range=params.dmax_mm / 1000.0,
            min_range=params.dmin_mm / 1000.0,
            device_t=self.device_ms / 1000.0 + params.afrt * step_s,
        )

    def _stamp(self, stamp: int) -> None:
        # The timer wraps every 2^24 ms (4 h 40 min); a stamp going backwards means a wrap.
        if self._last_stamp is not None and stamp < self._last_stamp:
            self._wraps += 1
        self._last_stamp = stamp
        self.device_ms = (self._wraps << 24) + stamp


async def serve_urg(
    device: VirtualURG04LX,
    link: Link,
    clock: Clock,
    *,
    on_step: Callable[[float], None] | None = None,
) -> None:
    """Serve a virtual URG-04LX over ``link`` in clock time until the link reaches end of stream.

    The device answers commands as soon as they arrive and sends each revolution when its
    data is ready; between events nothing runs, so an idle laser costs nothing.
    ``on_step(now)`` is called before every device step (the world can bring the sensor's
    pose up to ``now`` first).
    """
    t0 = clock.now()
    done_us = 0
    lock = asyncio.Lock()
    wake = asyncio.Event()

    async def advance_and_flush() -> None:
        nonlocal done_us
        now = clock.now()
        if on_step is not None:
            on_step(now)
        target = round((now - t0) * 1e6)
        if target > done_us:
            # Whole microseconds, taken from the clock's origin so no rounding error builds up.
            device.step((target - done_us) / 1e6)
            done_us = target
        out = device.output()
        if out:
            # The host went away mid-reply: what it missed is lost, as on a real wire; the
            # reader sees the end of stream and serving ends.
            with contextlib.suppress(ConnectionError):
                await link.write(out)

    async def ticker() -> None:
        while True:
            delay = device.time_to_next_scan()
            if delay is None:
                wake.clear()
                await wake.wait()
                continue
            await clock.sleep(delay)
            async with lock:
                await advance_and_flush()

    async def reader(tick: asyncio.Task[None]) -> None:
        try:
            while True:
                data = await link.read(READ_SIZE)
                if not data:
                    return
                async with lock:
                    await advance_and_flush()
                    device.receive(data)
                    await advance_and_flush()
                wake.set()
        finally:
            tick.cancel()

    # A failure in either task (a broken range_fn, a dead link) cancels the other and surfaces.
    async with asyncio.TaskGroup() as tg:
        tick = tg.create_task(ticker(), name="urg-ticker")
        tg.create_task(reader(tick), name="urg-reader")
