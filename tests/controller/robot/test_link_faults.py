"""Tests the link supervisor under link faults (outages, reopen storms, the stop on reconnect, and
the encoders across a gap) with a VirtualCreate2 over in-memory links, in virtual time."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import random
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.robot.linkconfig import SupervisorConfig
from controller.robot.linkfaults import STOP_SEQUENCE, LinkLoss, PoseLossReason
from controller.robot.supervisor import LinkEvent, LinkSupervisor
from controller.runtime.clock import LoopClock, run_virtual
from oi import commands
from oi.body import OpenFloorBody
from oi.commands import DATA_BYTES, Opcode
from oi.link import Link, MemoryLink, memory_link_pair
from oi.packets import OIMode
from oi.virtual_create2 import VirtualCreate2
from tests.controller.robot.test_supervisor import DevicePump, until

Events = list[tuple[LinkEvent, dict[str, Any]]]


async def _connected(
    cfg: SupervisorConfig, **kw: Any
) -> tuple[LinkSupervisor, DevicePump, OpenFloorBody, Events, asyncio.Task[None]]:
    clock = LoopClock()
    body = OpenFloorBody()
    pump = DevicePump(VirtualCreate2(body, seed=1), clock)
    events: Events = []
    sup = LinkSupervisor(
        "r1", cfg, clock, opener=pump.opener, on_event=lambda e, d: events.append((e, d)), **kw
    )
    task = asyncio.create_task(sup.run())
    await until(lambda: sup.connected and pump.device.mode is OIMode.SAFE, clock)
    await until(lambda: sup.outage_since is None and sup._stable, clock)
    return sup, pump, body, events, task


async def _stop(sup: LinkSupervisor, task: asyncio.Task[None]) -> None:
    await sup.close()
    await sup.clock.sleep(0.1)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


class _ResetLink:
    """A host end whose read raises ConnectionResetError once ``reset`` is set."""

    def __init__(self, inner: MemoryLink) -> None:
        self._inner = inner
        self.url = inner.url
        self.dropped_bytes = 0
        self.reset = asyncio.Event()

    async def read(self, max_bytes: int = 4096) -> bytes:
        reading = asyncio.ensure_future(self._inner.read(max_bytes))
        resetting = asyncio.ensure_future(self.reset.wait())
        done, _ = await asyncio.wait({reading, resetting}, return_when=asyncio.FIRST_COMPLETED)
        if resetting in done:
            reading.cancel()
            raise ConnectionResetError("connection reset by peer")
        resetting.cancel()
        return reading.result()

    async def write(self, data: bytes) -> None:
        await self._inner.write(data)

    async def drain(self) -> None:
        await self._inner.drain()

    def pending(self) -> int:
        return self._inner.pending()

    def close(self) -> None:
        self._inner.close()

    async def aclose(self) -> None:
        self._inner.close()


# --- 1. a link that ends is an outage, like silence ---------------------------------------


@pytest.mark.parametrize("fault", ["eof", "reset", "silence"])
def test_a_link_that_ends_raises_one_stale_at_the_loss_like_silence(fault: str) -> None:
    seen: dict[str, Any] = {}

    async def main() -> None:
        sup, pump, _body, events, task = await _connected(SupervisorConfig("memory://r1"))
        resets: list[_ResetLink] = []
        plain = pump.opener

        async def opener(url: str, baud: int) -> Link:
            link = _ResetLink(await plain(url, baud))  # type: ignore[arg-type]
            resets.append(link)
            return link

        if fault == "reset":  # reopen once so that the live link is a resettable one
            sup._opener = opener
            pump.hang_up()
            await until(lambda: bool(resets) and sup.outage_since is None, sup.clock)
        events.clear()
        t0 = sup.clock.now()
        pump.refuse = fault != "silence"  # the robot stays unreachable for the outage
        if fault == "eof":
            pump.hang_up()
        elif fault == "reset":
            resets[-1].reset.set()
        else:
            pump.stalled = True
        await until(lambda: bool(events), sup.clock)
        seen["lost_after"] = sup.clock.now() - t0
        await sup.clock.sleep(4.3)  # the outage
        seen["during"] = [e for e, _ in events]
        pump.stalled = pump.refuse = False
        await until(lambda: sup.outage_since is None, sup.clock, timeout=10.0)
        seen["events"] = list(events)
        await _stop(sup, task)

    run_virtual(main)
    events: Events = seen["events"]
    assert seen["during"] == [LinkEvent.STALE]  # one STALE for the whole outage
    assert [e for e, _ in events] == [LinkEvent.STALE, LinkEvent.UP]
    want = {"eof": LinkLoss.ENDED, "reset": LinkLoss.READ_ERROR, "silence": LinkLoss.SILENT}
    assert events[0][1]["cause"] is want[fault]
    assert seen["lost_after"] <= 0.1  # a watchdog look or two, not seconds
    assert events[1][1]["outage_s"] >= 4.3


def test_a_flapping_link_stays_one_outage_until_a_stream_holds() -> None:
    """Each connection streams 0.1 s and dies: the agent must not resume (and its fleet's
    fail_after_s must not restart) on every short-lived connection."""
    seen: dict[str, Any] = {}

    async def main() -> None:
        sup, pump, _body, events, task = await _connected(SupervisorConfig("memory://r1"))
        events.clear()
        t_end = sup.clock.now() + 6.0
        while sup.clock.now() < t_end:
            pump.hang_up()
            await until(lambda: sup.connected, sup.clock, timeout=5.0)
            await sup.clock.sleep(0.1)
        seen["flapping"] = [e for e, _ in events]
        seen["short"] = sup.stats.short_sessions
        await until(lambda: sup.outage_since is None, sup.clock)
        seen["after"] = [e for e, _ in events]
        await _stop(sup, task)

    run_virtual(main)
    assert seen["flapping"] == [LinkEvent.STALE]
    assert seen["after"] == [LinkEvent.STALE, LinkEvent.UP]
    assert seen["short"] >= 5


# --- 2. back-off on reopen cycles ---------------------------------------------------------


def _reset_storm(seconds: float, seed: int, good_after: float | None = None) -> list[float]:
    """Open times against a peer that accepts and resets at once (until ``good_after``,
    when a real robot answers), over ``seconds`` of virtual time."""
    opens: list[float] = []

    async def main() -> None:
        clock = LoopClock()
        pump = DevicePump(VirtualCreate2(OpenFloorBody(), seed=1), clock)

        async def opener(url: str, baud: int) -> Link:
            opens.append(clock.now())
            if good_after is not None and clock.now() >= good_after:
                return await pump.opener(url, baud)
            host, dev = memory_link_pair(name=url)
            dev.close()  # accepted, then reset: the host reads EOF at once
            return host

        sup = LinkSupervisor(
            "r1", SupervisorConfig("memory://r1"), clock, opener=opener, rng=random.Random(seed)
        )
        sup._ever_up = True  # as after a first connection: the storm is an outage
        task = asyncio.create_task(sup.run())
        await clock.sleep(seconds)
        if good_after is not None:
            await until(lambda: sup.connected, clock)
            await clock.sleep(1.0)
            pump.hang_up()  # a connection that stayed up, then died
            n = len(opens)
            await until(lambda: len(opens) > n, clock)
        await _stop(sup, task)

    run_virtual(main)
    return opens


def test_a_peer_that_resets_at_once_is_reopened_with_exponential_capped_backoff() -> None:
    opens = _reset_storm(10.0, seed=3)
    # Before: a reopen every watchdog look, ~650 in 10 s (58 in the 4 s).
    # Now: 0.05 s doubling to the 2 s cap, each cut by up to 25 %: about a dozen.
    assert 6 <= len(opens) <= 16, len(opens)
    gaps = [b - a for a, b in itertools.pairwise(opens)]
    assert max(gaps) <= 2.0 + 0.1
    assert gaps[-1] >= 0.75 * 2.0 - 0.01  # at the cap by the end
    assert all(b >= 0.75 * a * 2 - 0.05 for a, b in itertools.pairwise(gaps[:5]))


def test_backoff_jitter_comes_from_the_injected_rng() -> None:
    a, b, c = _reset_storm(6.0, seed=1), _reset_storm(6.0, seed=1), _reset_storm(6.0, seed=2)
    assert a == b
    assert a != c


def test_backoff_resets_after_a_connection_that_stays_up() -> None:
    opens = _reset_storm(6.0, seed=5, good_after=5.0)
    # The storm had reached the cap; the connection that held reset it: the next open comes
    # one initial back-off (or less) after the hang-up, not two seconds.
    gaps = [b - a for a, b in itertools.pairwise(opens)]
    assert max(gaps[:-1]) >= 1.4
    assert gaps[-1] >= 1.0  # it stayed up over a second ...
    # ... and was reopened at once after it died (the hang-up came 1 s after connecting).
    assert opens[-1] - opens[-2] <= 1.0 + 0.5 + 0.1


# --- 3. a stop first on every reconnect ---------------------------------------------------


def test_the_first_bytes_after_a_reconnect_are_the_stop() -> None:
    seen: dict[str, Any] = {}

    async def main() -> None:
        sup, pump, _body, _events, task = await _connected(SupervisorConfig("memory://r1"))
        sup.drive_direct(200, 200)
        await sup.clock.sleep(0.3)
        pump.hang_up()
        sup.drive_direct(400, 400)  # queued for the dead link: must never reach the robot
        await until(lambda: pump.links == 2, sup.clock)
        sup.drive_direct(300, 300)  # right after the reconnect: must come after the stop
        await sup.clock.sleep(0.2)
        seen["wheels_after"] = pump.device.actuators.left_mm_s
        sup.drive_direct(0, 0)
        await until(lambda: sup.outage_since is None, sup.clock)
        seen["first"] = bytes(pump.received[0][: len(STOP_SEQUENCE)])
        seen["again"] = bytes(pump.received[1])
        seen["wheels"] = pump.device.actuators.left_mm_s
        await _stop(sup, task)

    run_virtual(main)
    again: bytes = seen["again"]
    assert again.startswith(STOP_SEQUENCE), again[:60].hex()
    assert again.startswith(commands.drive_direct(0, 0))
    assert seen["first"] == STOP_SEQUENCE  # the first connection too (a new process)
    # Start, Safe, the stream request and any drive come after the stop.
    rest = again[len(STOP_SEQUENCE) :]
    assert rest.startswith(commands.start())
    assert commands.drive_direct(400, 400) not in again
    assert again.index(commands.drive_direct(300, 300)) > again.index(commands.stream((0,))[:1])
    assert seen["wheels_after"] == 300 and seen["wheels"] == 0


_FIXED = sorted(op for op, n in DATA_BYTES.items() if n is not None and n > 0)


@settings(max_examples=200, deadline=None)
@given(op=st.sampled_from(_FIXED), data=st.data())
def test_the_stop_lands_whatever_partial_command_is_left_on_the_wire(op: Opcode, data: Any) -> None:
    """A command cut short by the dying link swallows the next bytes as its data (OI note 19):
    at least one whole Drive 0 of the stop still reaches the robot."""
    n = DATA_BYTES[op]
    assert n is not None
    partial = bytes([op]) + data.draw(st.binary(max_size=n - 1))
    dev = VirtualCreate2(OpenFloorBody(), seed=0)
    dev.receive(commands.start() + commands.full() + commands.drive_direct(200, 200))
    assert dev.actuators.left_mm_s == 200
    dev.receive(partial + STOP_SEQUENCE)
    act = dev.actuators
    assert act.left_mm_s == 0 and act.right_mm_s == 0, (op, partial.hex())


# --- 4. the encoders across a gap ---------------------------------------------------------


def _cut(
    seconds: float,
    *,
    during: str = "drive",
    cfg: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Drive, cut the link entirely for ``seconds`` (no bytes either way, opens refused) while
    the robot drives on, reconnect; compare odometry with the body's true travel."""
    seen: dict[str, Any] = {}

    async def main() -> None:
        sup, pump, body, events, task = await _connected(
            SupervisorConfig("memory://r1", **(cfg or {}))
        )
        sup.drive_direct(150, 250)  # an arc
        await sup.clock.sleep(1.0)
        x0, y0 = body.x_mm, body.y_mm
        odo0 = sup.odometry.pose
        pump.refuse = True
        pump.hang_up()
        if during == "reboot":
            await sup.clock.sleep(0.2)
            pump.device.receive(commands.reset())  # its banner goes nowhere
        await sup.clock.sleep(seconds)
        seen["moved_m"] = math.hypot(body.x_mm - x0, body.y_mm - y0) / 1000.0
        pump.refuse = False
        await until(lambda: sup.outage_since is None, sup.clock, timeout=10.0)
        true_dx, true_dy = (body.x_mm - x0) / 1000.0, (body.y_mm - y0) / 1000.0
        odo = sup.odometry.pose
        seen["error_m"] = math.hypot(odo.x - odo0.x - true_dx, odo.y - odo0.y - true_dy)
        seen["odo_moved_m"] = math.hypot(odo.x - odo0.x, odo.y - odo0.y)
        seen["pose_lost"] = sup.pose_lost
        seen["events"] = [e for e, _ in events]
        seen["stats"] = sup.stats.as_dict()
        await _stop(sup, task)

    run_virtual(main)
    return seen


def test_motion_while_the_link_is_cut_is_recovered_from_the_encoders() -> None:
    seen = _cut(3.0)
    # The robot drove on its last command through the cut: ~0.6 m it was dropped before.
    assert seen["moved_m"] >= 0.5
    assert seen["error_m"] <= 0.02, seen
    assert seen["pose_lost"] is None and LinkEvent.POSE_LOST not in seen["events"]
    assert seen["stats"]["gaps_bridged"] == 1


def test_a_reboot_in_the_gap_flags_the_pose_lost_instead_of_integrating() -> None:
    seen = _cut(2.0, during="reboot")
    lost = seen["pose_lost"]
    assert lost is not None and lost.reason is PoseLossReason.COUNTS_RESET
    assert LinkEvent.POSE_LOST in seen["events"]
    assert seen["odo_moved_m"] <= 0.05  # nothing made up from counts that restarted


def test_a_gap_long_enough_to_wrap_is_not_trusted() -> None:
    # At 5 m/s a wheel could turn half the 16-bit counter in ~2.9 s.
    seen = _cut(3.5, cfg={"max_wheel_mm_s": 5000.0})
    lost = seen["pose_lost"]
    assert lost is not None and lost.reason is PoseLossReason.GAP_TOO_LONG
    assert lost.gap_s >= 3.5


def test_a_boot_banner_flags_the_pose_lost() -> None:
    seen: dict[str, Any] = {}

    async def main() -> None:
        sup, _pump, _body, _events, task = await _connected(SupervisorConfig("memory://r1"))
        sup.drive_direct(200, 200)
        await sup.clock.sleep(0.5)
        sup.send(commands.reset())  # the banner comes over the link; OI Off, stream stops
        await until(lambda: sup.pose_lost is not None, sup.clock, timeout=10.0)
        seen["lost"] = sup.pose_lost
        sup.clear_pose_lost()
        seen["cleared"] = sup.pose_lost
        await _stop(sup, task)

    run_virtual(main)
    assert seen["lost"].reason is PoseLossReason.REBOOTED
    assert seen["cleared"] is None
