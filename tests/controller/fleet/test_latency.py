"""Injected latency: a delayed link hands its bytes over late and in order, and a match's
answer taken late leaves the tracker's present pose exactly where an instant one would."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.fleet.latency import DelayedLink, LatencyInjection
from controller.fleet.pose import PoseTracker, pose_array
from controller.lidar.scan import Scan
from controller.localization.se2 import compose
from controller.runtime.clock import LoopClock, run_virtual
from oi.link import memory_link_pair
from oi.odometry import Pose2D


def test_a_delayed_link_delivers_late_in_order_and_ends() -> None:
    delays = iter([0.30, 0.05, 0.20])

    async def main() -> list[tuple[float, bytes]]:
        clock = LoopClock(wall_offset=0.0)
        host, device = memory_link_pair()
        link = DelayedLink(host, clock, lambda: next(delays, 0.0))
        got: list[tuple[float, bytes]] = []

        async def reader() -> None:
            while data := await link.read(2):
                got.append((round(clock.now(), 6), data))

        task = asyncio.create_task(reader())
        t0 = clock.now()
        await device.write(b"ab")
        await asyncio.sleep(0.1)
        await device.write(b"cd")  # due at 0.15 but behind "ab" (0.30): a pipe keeps order
        await asyncio.sleep(0.1)
        await device.write(b"ef")  # due at 0.4
        await asyncio.sleep(0.5)
        device.close()
        await asyncio.wait_for(task, 1.0)
        return [(t - t0, d) for t, d in got]

    got = run_virtual(main)
    assert [d for _, d in got] == [b"ab", b"cd", b"ef"]
    assert [t for t, _ in got] == pytest.approx([0.30, 0.30, 0.40])


def test_injection_settings_are_checked_and_seeded() -> None:
    with pytest.raises(ValueError, match="scan_delay_s"):
        LatencyInjection(scan_delay_s=-0.1)
    with pytest.raises(ValueError, match="match_jitter_s"):
        LatencyInjection(match_jitter_s=math.inf)
    assert not LatencyInjection().active
    inj = LatencyInjection(scan_delay_s=0.1, scan_jitter_s=0.05, seed=3)
    a, b = inj.draws("scan", "r1"), inj.draws("scan", "r1")
    xs = [a() for _ in range(20)]
    assert xs == [b() for _ in range(20)]
    assert all(0.1 <= x <= 0.15 for x in xs) and len(set(xs)) == 20
    assert inj.draws("scan", "r2")() != xs[0]


class _Truthful:
    """A matcher that returns where the robot was when the scan was taken: map = D ∘ odom."""

    def __init__(self, d: np.ndarray) -> None:
        self.d = d

    def update(self, scan: Scan, odom: Any) -> tuple[np.ndarray, float]:
        return compose(self.d, np.asarray(odom, dtype=np.float64)), 0.9


def _scan(t: float) -> Scan:
    return Scan(t, np.zeros(3), np.ones(3))


@settings(max_examples=30, deadline=None)
@given(
    turns=st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=25),
    delays=st.lists(st.floats(0.0, 0.2), min_size=25, max_size=25),
    d=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
)
def test_a_late_answer_leaves_the_present_pose_where_an_instant_one_would(
    turns: list[float], delays: list[float], d: tuple[float, float, float]
) -> None:
    """The robot drives on while each match is in flight (0-200 ms); every answer is for its
    scan's moment, and the tracker carries it forward by the odometry since.  Whenever it
    is asked, the present pose is the truth (the matcher is exact), as with no delay."""
    dmap = np.array(d)

    async def main() -> list[float]:
        tracker = PoseTracker(Pose2D(*d), 0.0, 0.0)
        tracker.matcher = _Truthful(dmap)
        odom = Pose2D(0.0, 0.0, 0.0)
        errors: list[float] = []
        waits = iter(delays)

        async def late() -> None:
            await asyncio.sleep(next(waits, 0.0))

        tracker.answer_delay = late
        loop = asyncio.get_running_loop()
        pending: list[asyncio.Task[Any]] = []
        for i, w in enumerate(turns):
            for _ in range(4):  # 4 odometry steps of 50 ms between scans, 0.3 m/s
                th = odom.theta + w * 0.05
                odom = Pose2D(odom.x + 0.015 * math.cos(th), odom.y + 0.015 * math.sin(th), th)
                truth = compose(dmap, pose_array(odom))
                got = pose_array(tracker.pose(odom))
                dth = (got[2] - truth[2] + math.pi) % (2 * math.pi) - math.pi
                errors.append(max(float(np.hypot(*(got[:2] - truth[:2]))), abs(dth)))
                await asyncio.sleep(0.05)
            if tracker.wants(odom):
                pending.append(loop.create_task(tracker.match(_scan(i), odom, i, None)))
        await asyncio.gather(*pending)
        return errors

    errors = run_virtual(main)
    assert max(errors) < 1e-9
