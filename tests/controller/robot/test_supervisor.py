"""The link supervisor against a VirtualCreate2 over an in-memory link, in virtual time."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import random
from collections.abc import Awaitable, Callable

import pytest

from controller.robot.linkconfig import SupervisorConfig
from controller.robot.supervisor import LinkEvent, LinkState, LinkSupervisor
from controller.runtime.clock import Clock, LoopClock, run_virtual
from oi import commands
from oi.body import OpenFloorBody
from oi.link import Link, MemoryLink, memory_link_pair
from oi.packets import OIMode, PacketId
from oi.virtual_create2 import VirtualCreate2

TICK = 0.015


class DevicePump:
    """Serves a VirtualCreate2 on the device end of a link, on the clock's 15 ms rhythm.

    The device runs on from the first open whether a link is up or not (a robot keeps
    driving on its last command while nobody talks to it).  Test knobs: ``stalled`` drops
    the device's output (a dead UART), ``garbage`` is injected into the byte stream once,
    ``refuse`` makes opens fail, closing ``link`` hangs up (a pulled cable).  ``received``
    holds, per link opened, the bytes the device got on it.
    """

    def __init__(self, device: VirtualCreate2, clock: Clock, seed: int = 0) -> None:
        self.device = device
        self.clock = clock
        self.stalled = False
        self.refuse = False
        self.garbage = b""
        self.rng = random.Random(seed)
        self.links = 0
        self.link: MemoryLink | None = None
        self.received: list[bytearray] = []
        self.bunch = 1  # deliver the output of this many ticks at once (a USB latency timer)
        self._held = b""
        self._ticks = 0
        self._tasks: list[asyncio.Task[None]] = []

    async def opener(self, url: str, baudrate: int) -> Link:
        if self.refuse:
            raise ConnectionRefusedError("refused")
        host, dev = memory_link_pair(name=url)
        if self.link is not None:
            self.link.close()
        self.link = dev
        self.links += 1
        self.received.append(bytearray())
        loop = asyncio.get_running_loop()
        self._tasks = [t for t in self._tasks if not t.done()]
        self._tasks.append(loop.create_task(self._rx(dev, self.received[-1])))
        if self.links == 1:
            self._tasks.append(loop.create_task(self._serve()))
        return host

    def hang_up(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None

    async def _serve(self) -> None:
        while True:
            await self.clock.sleep(TICK)
            self.device.step(TICK)
            out = self.device.output()
            link = self.link
            if self.stalled or link is None:
                continue
            if self.garbage:
                # Splice the garbage into the middle of the output, as line noise would.
                k = len(out) // 2
                out, self.garbage = out[:k] + self.garbage + out[k:], b""
            self._held += out
            self._ticks += 1
            if self._ticks % self.bunch:
                continue
            out, self._held = self._held, b""
            with contextlib.suppress(Exception):
                await link.write(out)

    async def _rx(self, link: MemoryLink, log: bytearray) -> None:
        while True:
            data = await link.read()
            if not data:
                return
            log += data
            self.device.receive(data)


Scenario = Callable[[LinkSupervisor, DevicePump, VirtualCreate2, OpenFloorBody], Awaitable[None]]


def run_scenario(scenario: Scenario, **cfg: object) -> tuple[LinkSupervisor, list[LinkEvent]]:
    events: list[LinkEvent] = []

    async def main() -> LinkSupervisor:
        clock = LoopClock()
        body = OpenFloorBody()
        dev = VirtualCreate2(body, seed=1)
        pump = DevicePump(dev, clock)
        sup = LinkSupervisor(
            "r1",
            SupervisorConfig("memory://r1", **cfg),  # type: ignore[arg-type]
            clock,
            opener=pump.opener,
            on_event=lambda e, d: events.append(e),
        )
        task = asyncio.create_task(sup.run())
        try:
            await scenario(sup, pump, dev, body)
        finally:
            await sup.close()
            await clock.sleep(0.1)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        return sup

    return run_virtual(main), events


async def until(pred: Callable[[], bool], clock: Clock, timeout: float = 5.0) -> None:
    t_end = clock.now() + timeout
    while not pred():
        if clock.now() > t_end:
            raise AssertionError("condition not reached in virtual time")
        await clock.sleep(TICK)


def test_connects_reaches_safe_and_streams() -> None:
    seen: dict[str, object] = {}

    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        await until(lambda: dev.mode is OIMode.SAFE, sup.clock)
        first = sup.stats.frames
        await sup.clock.sleep(1.5)
        seen["frames"] = sup.stats.frames - first
        sup.drive_direct(200, 200)
        await sup.clock.sleep(1.0)
        f = await sup.next_frame()
        seen["x"] = f.pose.x
        seen["mode"] = f.mode

    sup, events = run_scenario(scenario)
    assert events[0] is LinkEvent.UP
    # 1.5 s of a 15 ms stream: 100 frames, give or take one at each end.
    assert 98 <= int(seen["frames"]) <= 101  # type: ignore[call-overload]
    assert seen["mode"] is OIMode.SAFE
    assert 0.18 <= float(seen["x"]) <= 0.22  # type: ignore[arg-type]
    assert sup.stats.checksum_errors == 0 and sup.stats.stale_episodes == 0


def test_stalled_link_goes_stale_stops_and_recovers() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        sup.drive_direct(100, 100)
        await sup.clock.sleep(0.2)
        sup.writes = []
        pump.stalled = True
        t0 = sup.clock.now()
        await until(lambda: sup.state is LinkState.STALE, sup.clock)
        # Stale within 3 periods (plus one watchdog tick) of the last frame.
        assert sup.clock.now() - t0 <= 5 * TICK
        await sup.clock.sleep(0.5)
        stop = commands.drive_direct(0, 0)
        assert any(stop in data for _, data in sup.writes)
        assert dev.actuators.left_mm_s == 0 and dev.actuators.right_mm_s == 0
        pump.stalled = False
        await until(lambda: sup.connected, sup.clock)
        assert sup.outage_since is not None  # streaming, but not yet for stable_after_s
        await until(lambda: sup.outage_since is None, sup.clock)

    sup, events = run_scenario(scenario)
    assert sup.stats.stale_episodes == 1
    assert events.count(LinkEvent.STALE) == 1 and events.count(LinkEvent.UP) == 2
    assert sup.stats.restarts >= 2


def test_long_stall_reopens_the_link() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        pump.stalled = True
        await until(lambda: pump.links >= 2, sup.clock, timeout=30.0)
        pump.stalled = False
        await until(lambda: sup.connected, sup.clock)

    sup, _ = run_scenario(scenario, backoff_max_s=0.2, restarts_before_reopen=2)
    assert sup.stats.reopens >= 1


def test_hang_up_reopens() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        assert pump.link is not None
        pump.link.close()
        await until(lambda: pump.links == 2 and sup.connected, sup.clock)
        await until(lambda: sup.outage_since is None, sup.clock)

    sup, events = run_scenario(scenario)
    assert sup.stats.reopens == 1 and events.count(LinkEvent.UP) == 2
    # The hang-up is an outage like silence: one STALE, at the loss, then UP once stable.
    assert events == [LinkEvent.UP, LinkEvent.STALE, LinkEvent.UP]
    assert sup.stats.stale_episodes == 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_garbage_is_resynchronised_and_counted(seed: int) -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        rng = random.Random(seed)
        for _ in range(20):
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
            # Plenty of false headers: the parser must not stall on any of them.
            pump.garbage = junk.replace(b"\x00", b"\x13")
            await sup.clock.sleep(0.1)
        before = sup.stats.frames
        await sup.clock.sleep(0.3)
        assert sup.stats.frames - before >= 18  # streaming again at full rate

    sup, _ = run_scenario(scenario)
    assert sup.stats.resyncs >= 10
    assert sup.stats.skipped_bytes > 0
    assert sup.stats.stale_episodes <= 2  # garbage may cost a frame or two, not the link


def test_mode_drop_to_passive_is_reported() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected and dev.mode is OIMode.SAFE, sup.clock)
        await sup.clock.sleep(0.1)
        body.wheel_drop = True  # Safe drops to Passive on a wheel drop (OI note 3)
        await until(lambda: sup.stats.mode_drops == 1, sup.clock)
        body.wheel_drop = False
        sup.set_desired_mode(OIMode.SAFE)
        await until(lambda: dev.mode is OIMode.SAFE, sup.clock)
        await sup.clock.sleep(0.2)

    sup, events = run_scenario(scenario)
    assert events.count(LinkEvent.MODE_DROPPED) == 1
    assert sup.latest is not None and sup.latest.mode is OIMode.SAFE


def test_firmware_from_boot_banner() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        sup.send(commands.reset())  # prints the boot banner, OI goes Off: the stream stops
        await until(lambda: sup.firmware is not None, sup.clock)
        await until(lambda: sup.connected and sup.stats.stale_episodes >= 1, sup.clock)

    sup, events = run_scenario(scenario)
    assert sup.firmware is not None and sup.firmware.major == 3
    assert LinkEvent.FIRMWARE in events


def test_stop_has_priority_over_queued_motion() -> None:
    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        await until(lambda: sup.connected, sup.clock)
        sup.writes = []
        sup.drive_direct(300, 300)
        sup.drive_direct(200, 200)  # replaces the first: only the newest motion counts
        sup.set_cleaning(True)
        sup.stop_motors()
        await sup.clock.sleep(0.1)
        sent = [d for _, d in sup.writes]
        assert sent[0] == commands.drive_direct(0, 0) + commands.pwm_motors(0, 0, 0)
        assert commands.drive_direct(200, 200) not in sent
        assert commands.drive_direct(300, 300) not in sent
        assert dev.actuators.left_mm_s == 0

    run_scenario(scenario)


def test_config_rejects_streams_over_budget_and_without_encoders() -> None:
    with pytest.raises(ValueError, match="15 ms period"):
        SupervisorConfig("x", packet_ids=(100, 100, 100))
    with pytest.raises(ValueError, match="15 ms period"):
        SupervisorConfig("x", baudrate=19200, packet_ids=(100,))
    with pytest.raises(ValueError, match="LEFT_ENCODER_COUNTS"):
        SupervisorConfig("x", packet_ids=(PacketId.BUMPS_WHEEL_DROPS,))
    with pytest.raises(ValueError, match="stale_periods"):
        SupervisorConfig("x", stale_periods=0)
    SupervisorConfig("x", packet_ids=(100,))  # group 100: 81-byte frame + 3, fits


def test_open_failures_back_off_and_never_raise() -> None:
    calls: list[float] = []

    async def main() -> None:
        clock = LoopClock()

        async def failing(url: str, baud: int) -> Link:
            calls.append(clock.now())
            raise OSError("no such device")

        sup = LinkSupervisor(
            "r1",
            SupervisorConfig("/dev/nope", backoff_max_s=1.0, backoff_jitter=0.0),
            clock,
            opener=failing,
        )
        task = asyncio.create_task(sup.run())
        await clock.sleep(5.0)
        await sup.close()
        await clock.sleep(1.1)
        assert task.done() and task.exception() is None

    run_virtual(main)
    gaps = [b - a for a, b in itertools.pairwise(calls)]
    assert gaps[:5] == pytest.approx([0.05, 0.1, 0.2, 0.4, 0.8])
    assert max(gaps) == pytest.approx(1.0)


def test_odometry_history_keeps_the_streams_own_rhythm_when_bytes_arrive_bunched() -> None:
    """Frames reach the host four at a time (60 ms), as through a USB latency timer or from a
    simulator catching up: stamped on arrival, four poses would share one time and a scan
    would pair with odometry up to 45 ms old.  The history keeps them 15 ms apart."""
    seen: dict[str, list[float]] = {}

    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        pump.bunch = 4
        await until(lambda: sup.connected, sup.clock)
        sup.drive_direct(200, 200)
        await sup.clock.sleep(2.0)
        seen["t"] = list(sup.odom_history._t)
        seen["now"] = [sup.clock.now()]

    # Frames 60 ms apart would trip the default 45 ms watchdog: a link like this needs a
    # longer one, as a real adapter with a long latency timer does.
    run_scenario(scenario, stale_periods=8)
    t = seen["t"][-100:]
    gaps = [b - a for a, b in itertools.pairwise(t)]
    assert min(gaps) == pytest.approx(TICK, abs=1e-6) and max(gaps) == pytest.approx(TICK, abs=1e-6)
    assert t[-1] <= seen["now"][0]  # never later than the frame arrived


def test_a_resync_restarts_the_stream_clock_and_time_never_goes_back() -> None:
    seen: dict[str, list[float]] = {}

    async def scenario(
        sup: LinkSupervisor, pump: DevicePump, dev: VirtualCreate2, body: OpenFloorBody
    ) -> None:
        pump.bunch = 2
        await until(lambda: sup.connected, sup.clock)
        await sup.clock.sleep(0.5)
        pump.garbage = bytes([19, 7, 1, 2, 3, 250])  # a false header and noise
        await sup.clock.sleep(0.6)
        seen["t"] = list(sup.odom_history._t)

    sup, _ = run_scenario(scenario)
    assert sup.stats.resyncs >= 1
    t = seen["t"]
    assert all(b >= a for a, b in itertools.pairwise(t))
    assert len(t) >= 60  # the history kept filling across the resync
