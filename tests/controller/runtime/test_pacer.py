"""The loop's pacer: every call runs once, in order (urgent ones first), its result or its
exception reaching its caller, and no iteration runs much more than the budget of it."""

from __future__ import annotations

import asyncio
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.runtime.clock import run_virtual
from controller.runtime.pacer import Pacer, loop_pacer


class FakeTimer:
    """The work's time: each call advances it by its cost, so budgets are exact."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


calls = st.lists(
    st.tuples(st.floats(0.0, 3.0), st.booleans(), st.booleans()),  # cost, urgent, raises
    min_size=1,
    max_size=40,
)


@settings(max_examples=60, deadline=None)
@given(calls=calls, budget=st.floats(0.1, 2.0))
def test_every_call_runs_once_in_order_within_the_budget(
    calls: list[tuple[float, bool, bool]], budget: float
) -> None:
    timer = FakeTimer()
    pacer = Pacer(budget, max_delay_s=math.inf, timer=timer)
    ran: list[tuple[int, int]] = []  # (iteration, call index)
    iteration = 0

    async def main() -> list[object]:
        nonlocal iteration
        loop = asyncio.get_running_loop()
        stop = False

        def count() -> None:  # one per loop iteration: what ran in which
            nonlocal iteration
            iteration += 1
            if not stop:
                loop.call_soon(count)

        loop.call_soon(count)

        def work(i: int, cost: float, fail: bool) -> int:
            ran.append((iteration, i))
            timer.t += cost
            if fail:
                raise ValueError(i)
            return i * 10

        async def one(i: int, cost: float, urgent: bool, fail: bool) -> object:
            run = pacer.run_urgent if urgent else pacer.run
            try:
                return await run(work, i, cost, fail)
            except ValueError as exc:
                return exc

        # All submitted in one iteration, as a burst of arrivals would be.
        out = await asyncio.gather(*(one(i, *c) for i, c in enumerate(calls)))
        stop = True
        return out

    out = asyncio.run(main())
    for i, ((_, _, fail), got) in enumerate(zip(calls, out, strict=True)):
        if fail:
            assert isinstance(got, ValueError) and got.args == (i,)
        else:
            assert got == i * 10
    order = [i for _, i in ran]
    assert sorted(order) == list(range(len(calls)))
    # What ran at once (in the submitting iteration) kept the call order; of the queued
    # rest, the urgent ones went first, each kind in call order.
    first = ran[0][0]
    inline = [i for it, i in ran if it == first]
    queued = [i for it, i in ran if it != first]
    assert inline == sorted(inline)
    urgent = [i for i in queued if calls[i][1]]
    normal = [i for i in queued if not calls[i][1]]
    assert queued == sorted(urgent) + sorted(normal)
    # Per iteration: at most the budget, plus the one call that crossed it.
    per: dict[int, list[float]] = {}
    for it, i in ran:
        per.setdefault(it, []).append(calls[i][0])
    for costs in per.values():
        assert sum(costs[:-1]) < budget + 1e-9


def test_a_burst_is_spread_over_iterations_and_timers_run_between() -> None:
    timer = FakeTimer()
    pacer = Pacer(1.0, max_delay_s=math.inf, timer=timer)
    log: list[str] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()

        def work(i: int) -> None:
            timer.t += 0.4
            log.append(f"w{i}")

        loop.call_later(0, log.append, "timer")  # due at once: the next timer check
        await asyncio.gather(*(pacer.run(work, i) for i in range(10)))

    asyncio.run(main())
    # 3 calls fill a 1.0 budget at 0.4 each; the timer runs after the first slice, not after
    # all ten.
    assert log.index("timer") <= 4
    assert pacer.stats.queued >= 6 and pacer.stats.slices >= 2


def test_a_call_that_waited_max_delay_runs_whatever_the_budget() -> None:
    timer = FakeTimer()

    def work() -> None:
        timer.t += 1.0

    async def burst(pacer: Pacer) -> None:
        await asyncio.gather(*(pacer.run(work) for _ in range(12)))

    patient = Pacer(1.0, max_delay_s=math.inf, timer=timer)
    asyncio.run(burst(patient))
    assert patient.stats.slices == 11  # one call a slice after the first ran at once
    hurried = Pacer(1.0, max_delay_s=2.5, timer=timer)
    asyncio.run(burst(hurried))
    # Queued at once, the calls are overdue after 2.5 s of work: the rest runs in that slice.
    assert hurried.stats.slices == 3


def test_unbounded_budget_and_virtual_time_run_everything_at_once() -> None:
    timer = FakeTimer()

    def work() -> int:
        timer.t += 5.0
        return 1

    async def burst(pacer: Pacer) -> int:
        return sum(await asyncio.gather(*(pacer.run(work) for _ in range(20))))

    unbounded = Pacer(math.inf, timer=timer)
    assert asyncio.run(burst(unbounded)) == 20
    assert unbounded.stats.queued == 0
    paced = Pacer(1.0, timer=timer)
    assert run_virtual(burst(paced)) == 20
    assert paced.stats.queued == 0


def test_a_cancelled_caller_s_call_is_skipped() -> None:
    timer = FakeTimer()
    pacer = Pacer(1.0, max_delay_s=math.inf, timer=timer)
    ran: list[int] = []

    def work(i: int) -> None:
        timer.t += 1.0
        ran.append(i)

    async def main() -> None:
        tasks = [asyncio.create_task(pacer.run(work, i)) for i in range(3)]
        await asyncio.sleep(0)  # the first ran at once, the others are queued
        tasks[1].cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())
    assert ran == [0, 2]


def test_budget_must_be_positive_and_the_loop_has_one_pacer() -> None:
    with pytest.raises(ValueError, match="budget_s"):
        Pacer(0.0)

    async def main() -> bool:
        return loop_pacer() is loop_pacer()

    assert asyncio.run(main())
