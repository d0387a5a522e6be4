"""In the virtual-time loop sleeping is free, ordering is deterministic, and threads freeze time."""

from __future__ import annotations

import asyncio
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.runtime.clock import LoopClock, ScaledClock, run_virtual


def test_virtual_sleep_is_instant_and_exact() -> None:
    async def main() -> float:
        clock = LoopClock()
        t0 = clock.now()
        await clock.sleep(3600.0)
        return clock.now() - t0

    wall = time.perf_counter()
    assert run_virtual(main) == 3600.0
    assert time.perf_counter() - wall < 1.0


@given(st.lists(st.floats(min_value=0.0, max_value=100.0), min_size=1, max_size=20))
def test_virtual_wakeups_in_time_order(delays: list[float]) -> None:
    async def main() -> list[float]:
        woke: list[float] = []
        loop = asyncio.get_running_loop()

        async def sleeper(d: float) -> None:
            await asyncio.sleep(d)
            woke.append(loop.time())

        async with asyncio.TaskGroup() as tg:
            for d in delays:
                tg.create_task(sleeper(d))
        return woke

    woke = run_virtual(main)
    assert woke == sorted(woke)
    # asyncio runs every timer due within its clock resolution (1 ns) at once: two delays
    # closer than that wake together, at the earlier one (seen once: the last wake-up at
    # 2.225... s was not exactly the largest delay).
    assert max(woke) == pytest.approx(max(delays), rel=0.0, abs=2e-9)


def test_time_stands_still_while_a_thread_works() -> None:
    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.015)
                ticks += 1

        task = asyncio.create_task(ticker())
        t0 = loop.time()
        await asyncio.to_thread(time.sleep, 0.2)
        elapsed = loop.time() - t0
        task.cancel()
        return elapsed, ticks

    elapsed, ticks = run_virtual(main)
    assert elapsed == 0.0 and ticks == 0


def _trace_with_threads(delays: list[float]) -> list[tuple[str, int, float]]:
    """A loop with work in threads that take ``delays`` real seconds, stream-like tasks that
    wake on timers and chains of ready callbacks: the order in which everything happens."""

    async def main() -> list[tuple[str, int, float]]:
        loop = asyncio.get_running_loop()
        seen: list[tuple[str, int, float]] = []

        def work(i: int, d: float) -> int:
            time.sleep(d)
            return i

        async def job(i: int, d: float) -> None:
            await asyncio.sleep(0.01 * (i % 3))
            seen.append(("done", await loop.run_in_executor(None, work, i, d), loop.time()))

        async def stream(k: int) -> None:
            for n in range(6):
                await asyncio.sleep(0.015)
                for _ in range(k):  # a burst of ready callbacks at the same instant
                    await asyncio.sleep(0)
                seen.append((f"tick{k}", n, loop.time()))

        await asyncio.gather(*(job(i, d) for i, d in enumerate(delays)), stream(1), stream(3))
        return seen

    return run_virtual(main)


@given(st.lists(st.sampled_from([0.0, 0.002, 0.01, 0.03]), min_size=2, max_size=5))
def test_thread_results_arrive_at_the_same_place_whatever_the_threads_speed(
    delays: list[float],
) -> None:
    # asyncio's own hand-back (call_soon_threadsafe) put a result wherever the loop was when
    # the thread finished: a slower thread, a busier machine, a different order.
    assert _trace_with_threads(delays) == _trace_with_threads([0.0] * len(delays))


def test_thread_errors_and_cancellation_on_virtual_time() -> None:
    async def main() -> tuple[str, bool]:
        loop = asyncio.get_running_loop()

        def boom() -> None:
            raise KeyError("k")

        try:
            await loop.run_in_executor(None, boom)
            err = "none"
        except KeyError as exc:
            err = str(exc)
        fut = loop.run_in_executor(None, time.sleep, 0.01)
        fut.cancel()
        await asyncio.sleep(0.1)  # the loop goes idle with the cancelled work outstanding
        return err, fut.cancelled()

    assert run_virtual(main) == ("'k'", True)


def test_scaled_clock_divides_sleeps() -> None:
    async def main() -> tuple[float, float]:
        clock = ScaledClock(20.0)
        loop = asyncio.get_running_loop()
        t0, l0 = clock.now(), loop.time()
        await clock.sleep(10.0)
        return clock.now() - t0, loop.time() - l0

    sim, loop_s = run_virtual(main)
    assert abs(sim - 10.0) < 1e-9 and abs(loop_s - 0.5) < 1e-9


def test_wall_is_calendar_time_on_the_monotonic_base_and_skips_forward() -> None:
    async def main() -> tuple[float, float, float, float]:
        clock = LoopClock()
        w0, n0 = clock.wall(), clock.now()
        await clock.sleep(100.0)
        w1 = clock.wall()
        clock.skip_wall(3600.0)
        return w0, w1 - w0, clock.wall() - w1, clock.now() - n0

    before = time.time()
    w0, dw, skipped, dn = run_virtual(main)
    assert before - 1.0 <= w0 <= time.time() + 1.0  # anchored to the calendar
    assert dw == 100.0 and dn == 100.0  # then it runs with the monotonic clock
    assert skipped == 3600.0  # a skip moves calendar time only


def test_fixed_wall_offset_and_bad_skip() -> None:
    async def main() -> float:
        clock = ScaledClock(5.0)
        try:
            clock.skip_wall(-1.0)
        except ValueError as exc:
            assert "seconds" in str(exc)
        else:
            raise AssertionError("a negative skip was accepted")
        return LoopClock(wall_offset=0.0).wall() - asyncio.get_running_loop().time()

    assert run_virtual(main) == 0.0


def test_lag_probe_does_not_run_on_virtual_time() -> None:
    from controller.runtime.lagprobe import LagProbe

    async def main() -> tuple[dict[str, float], bool]:
        probe = LagProbe(interval=0.005)
        probe.start()
        await LoopClock().sleep(1.0)
        return probe.stats(), probe.healthy()

    stats, healthy = run_virtual(main)
    assert stats["n"] == 0 and healthy
