"""Spreads bursts of heavy callback work over several event-loop iterations.

asyncio runs every callback that is ready in one iteration back to back, and checks its timers
only between iterations: when 32 robots' lasers deliver their scans in the same instant, the
32 decodes (~0.1-0.2 ms each) run as one block and every timer due meanwhile -- a robot's
15 ms motion step, a link watchdog, the lag probe -- waits for all of them
(docs/benchmarks.md §5).  A :class:`Pacer` runs such work in order, at most about
``budget_s`` of it per iteration: a call made while the iteration's budget is spent waits
in a FIFO queue, and the queue is drained a budget at a time at the head of the following
iterations, so the loop gets back to its timers and its sockets after every slice.  The total
work is the same; no timer waits for more than a slice of it.  A call that has waited
``max_delay_s`` runs in the next slice whatever the budget: on an overloaded loop pacing
must not hold a robot's frames back longer than that.

Work that fits the budget runs at once (no await, no extra iteration); on virtual time
everything runs at once, so an experiment's callbacks keep their order for a seed.
"""

from __future__ import annotations

import asyncio
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from controller.runtime.clock import on_virtual_time

T = TypeVar("T")
_Item = tuple[Callable[..., Any], tuple[Any, ...], "asyncio.Future[Any]", float]

#: Seconds of paced work per loop iteration: well under the fleet's 5 ms lag target and its
#: 15 ms sensor period, and a few scans' decode (so a burst of 32 takes a handful of slices).
#: An iteration can hold up to two budgets (calls made at once with the last one's rest, then
#: its own slice): 2 x 0.5 ms.
DEFAULT_BUDGET_S = 0.0005
#: Seconds a call may wait before it runs regardless of the budget: under the 15 ms of a
#: robot's sensor period, and far under its link's silence watchdog (several periods).
MAX_DELAY_S = 0.010


@dataclass
class PacerStats:
    calls: int = 0
    queued: int = 0  # calls that waited for a later iteration
    slices: int = 0  # iterations in which the queue was drained
    max_queue: int = 0
    max_wait_s: float = 0.0  # longest a queued call waited before it ran
    work_s: float = 0.0  # wall time of the work itself

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


class Pacer:
    """Runs callables on the running loop, at most ~``budget_s`` of them per iteration."""

    def __init__(
        self,
        budget_s: float = DEFAULT_BUDGET_S,
        max_delay_s: float = MAX_DELAY_S,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not budget_s > 0:
            raise ValueError(f"budget_s must be > 0 s, got {budget_s!r}")
        if not max_delay_s >= 0:
            raise ValueError(f"max_delay_s must be >= 0 s, got {max_delay_s!r}")
        self.max_delay_s = max_delay_s
        #: math.inf runs every call as it comes (no pacing: the benchmark's baseline).
        self.budget_s = budget_s
        self._now = timer  # the work's own time (injectable: tests give it a fake one)
        self.stats = PacerStats()
        self._spent = 0.0  # work run since the loop last passed between iterations
        # Two FIFO queues: the urgent one (a robot's sensor frames: its safety reads them)
        # is drained first.
        self._urgent: deque[_Item] = deque()
        self._normal: deque[_Item] = deque()
        self._tick_due = False

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the loop: now if this iteration's budget allows it and nothing is
        queued before it, else in a later iteration, in call order (after any urgent call).
        Its exception is raised here."""
        return await self._run(self._normal, fn, args)

    async def run_urgent(self, fn: Callable[..., T], *args: Any) -> T:
        """As :meth:`run`, ahead of every call queued by :meth:`run`."""
        return await self._run(self._urgent, fn, args)

    async def _run(self, queue: deque[_Item], fn: Callable[..., T], args: tuple[Any, ...]) -> T:
        self.stats.calls += 1
        if on_virtual_time():
            return fn(*args)
        loop = asyncio.get_running_loop()
        ahead = self._urgent or (queue is self._normal and self._normal)
        if not ahead and self._spent < self.budget_s:
            return self._timed(loop, fn, args)
        fut: asyncio.Future[T] = loop.create_future()
        queue.append((fn, args, fut, self._now()))
        self.stats.queued += 1
        self.stats.max_queue = max(self.stats.max_queue, self.pending())
        self._schedule(loop)
        return await fut

    def pending(self) -> int:
        """Calls waiting for a later iteration."""
        return len(self._urgent) + len(self._normal)

    def _timed(self, loop: asyncio.AbstractEventLoop, fn: Callable[..., T], args: Any) -> T:
        t0 = self._now()
        try:
            return fn(*args)
        finally:
            dt = self._now() - t0
            self._spent += dt
            self.stats.work_s += dt
            self._schedule(loop)

    def _overdue(self, now: float) -> bool:
        """The next call has waited ``max_delay_s``: an overloaded loop must not hold a
        robot's frames back (the work would lag as much unpaced; here it is not delayed
        more)."""
        head = self._urgent or self._normal
        return bool(head) and now - head[0][3] >= self.max_delay_s

    def _schedule(self, loop: asyncio.AbstractEventLoop) -> None:
        if not self._tick_due:
            self._tick_due = True
            # A handle made with call_soon runs in the next iteration, after its timers were
            # checked: from there the budget starts afresh.
            loop.call_soon(self._tick, loop)

    def _tick(self, loop: asyncio.AbstractEventLoop) -> None:
        self._tick_due = False
        self._spent = 0.0
        if not self.pending():
            return
        self.stats.slices += 1
        t_end = self._now() + self.budget_s
        while self._urgent or self._normal:
            fn, args, fut, queued_at = (self._urgent or self._normal).popleft()
            t0 = self._now()
            self.stats.max_wait_s = max(self.stats.max_wait_s, t0 - queued_at)
            if fut.cancelled():
                continue
            try:
                result = fn(*args)
            except Exception as exc:  # the caller gets it, as if it had run fn itself
                fut.set_exception(exc)
            except BaseException as exc:  # KeyboardInterrupt, SystemExit: the loop's too
                fut.set_exception(exc)
                raise
            else:
                fut.set_result(result)
            t1 = self._now()
            self.stats.work_s += t1 - t0
            if t1 >= t_end and not self._overdue(t1):
                break
        # What ran here counts against this iteration: a call made after it may get the rest.
        spent = self._now() - (t_end - self.budget_s)
        self._spent = max(spent, self.budget_s) if self.pending() else spent
        self._schedule(loop)


_pacers: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, Pacer] = weakref.WeakKeyDictionary()


def loop_pacer() -> Pacer:
    """The running loop's pacer (one per loop: every caller shares its budget)."""
    loop = asyncio.get_running_loop()
    p = _pacers.get(loop)
    if p is None:
        p = _pacers[loop] = Pacer()
    return p
