"""Gives the controller one injectable clock for real, scaled and virtual time
(docs/design.md §3).

Nothing in cleanfleet calls ``time.time()`` or ``asyncio.sleep()`` directly; it asks a
:class:`Clock`.  Real time is the running loop's monotonic clock.  Scaled time (``cleanfleet
sim --speed N``) runs N simulated seconds per wall second.  Virtual time runs on a
:class:`VirtualTimeLoop`, an asyncio event loop whose clock jumps straight to the next timer
whenever nothing is ready, so a 30-minute mission over in-memory transports takes as long as
its computation and is deterministic.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine
from concurrent.futures import Executor, ThreadPoolExecutor
from concurrent.futures import Future as ConcurrentFuture
from concurrent.futures import wait as futures_wait
from typing import Any, Protocol, TypeVar, TypeVarTuple, Unpack

T = TypeVar("T")
Ts = TypeVarTuple("Ts")


class Clock(Protocol):
    """Monotonic seconds and sleeping, in the clock's own time base.

    ``wall()`` is calendar time (Unix seconds) on the same time base: what the store keeps,
    so that a history written before a reboot lines up with one written after it.
    """

    def now(self) -> float: ...

    def wall(self) -> float: ...

    async def sleep(self, seconds: float) -> None: ...

    def to_loop(self, seconds: float) -> float:
        """Convert a duration in this clock's time to event-loop seconds."""
        ...


class WallAnchor:
    """Calendar time as ``t + offset`` for a clock's monotonic ``t``: anchored to
    ``time.time()`` at the first call (or given), then advancing with the monotonic clock, so
    a step of the system clock (NTP) never reorders what is written; :meth:`skip` moves it on
    (the simulated night)."""

    def __init__(self, offset: float | None = None) -> None:
        self.offset = offset

    def at(self, t: float) -> float:
        if self.offset is None:
            self.offset = time.time() - t
        return t + self.offset

    def skip(self, t: float, seconds: float) -> None:
        if not (seconds >= 0 and seconds < float("inf")):
            raise ValueError(f"seconds must be in [0, inf), got {seconds!r}")
        self.at(t)
        assert self.offset is not None
        self.offset += seconds


class LoopClock:
    """The running loop's clock: wall-monotonic on a normal loop, virtual on a VirtualTimeLoop.

    ``wall_offset`` fixes calendar time as ``now() + wall_offset`` (deterministic replays in
    virtual time); by default it is anchored to the system clock at the first call.
    """

    speed = 1.0

    def __init__(self, wall_offset: float | None = None) -> None:
        self._wall = WallAnchor(wall_offset)

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    def wall(self) -> float:
        return self._wall.at(self.now())

    def skip_wall(self, seconds: float) -> None:
        """Advance calendar time by ``seconds``, monotonic time untouched: the simulator lets a
        night pass this way while every timer and watchdog keeps its rhythm."""
        self._wall.skip(self.now(), seconds)

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    def to_loop(self, seconds: float) -> float:
        return seconds


class ScaledClock:
    """Simulated time running ``speed`` times faster than the loop's clock.

    ``now()`` starts at the loop time of the first call so that scaled and loop time agree
    at start; every duration is divided by ``speed`` before it reaches the loop.
    """

    def __init__(self, speed: float) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self._origin: float | None = None
        self._wall = WallAnchor()

    def now(self) -> float:
        t = asyncio.get_running_loop().time()
        if self._origin is None:
            self._origin = t
        return self._origin + (t - self._origin) * self.speed

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speed)

    def wall(self) -> float:
        return self._wall.at(self.now())

    def skip_wall(self, seconds: float) -> None:
        """See :meth:`LoopClock.skip_wall`."""
        self._wall.skip(self.now(), seconds)

    def to_loop(self, seconds: float) -> float:
        return seconds / self.speed


# With nothing but the self-pipe to watch, the real selector is polled on every this many
# turns of the loop (it still drains the pipe).
_SELF_PIPE_POLL_EVERY = 64


class _VirtualSelector(selectors.BaseSelector):
    """Wraps the real selector: a wait that would block advances virtual time instead."""

    def __init__(self, loop: VirtualTimeLoop, real: selectors.BaseSelector) -> None:
        self._loop = loop
        self._real = real
        self._polls = 0

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._real.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.modify(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        if self._loop._pending and timeout != 0:
            # Work is running in a thread (a plan, a scan match) and nothing else is ready:
            # time stands still until the oldest reports back, and its result is handed over
            # now, so neither the time nor the place in the loop's order at which it arrives
            # depends on how fast this machine is (VirtualTimeLoop.run_in_executor).
            self._loop._deliver_oldest()
            return self._real.select(0)
        self._polls += 1
        if len(self._real.get_map()) <= 1 and self._polls % _SELF_PIPE_POLL_EVERY:
            # Only the loop's self-pipe is registered (in-memory links): a thread's
            # call_soon_threadsafe queues its callback whether or not the pipe is read, so
            # the poll -- a system call on every turn of the loop -- can wait a few turns.
            ready = []
        else:
            ready = self._real.select(0)
        if ready or timeout is None:
            return ready if ready or timeout is not None else self._real.select(None)
        now = self._loop._virtual_now
        new = now + timeout
        # asyncio computed timeout = when - now; now + timeout can miss ``when`` by an ulp
        # (a timer would then seem to fire early or late).  Jump to the timer itself.
        scheduled = getattr(self._loop, "_scheduled", None)
        if scheduled:
            when = scheduled[0].when()
            if abs(when - new) <= 1e-9 * max(1.0, abs(when)):
                new = when
        self._loop._virtual_now = max(now, new)
        return []

    def close(self) -> None:
        self._real.close()

    def get_map(self) -> Any:
        return self._real.get_map()


def on_virtual_time() -> bool:
    """The running loop is a :class:`VirtualTimeLoop` (tests, the experiment's arms)."""
    return bool(getattr(asyncio.get_running_loop(), "virtual_time", False))


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop on virtual time: sleeping costs nothing, ordering is deterministic.

    Only for in-memory transports: real sockets and ptys still work, but any wait on them
    with a pending timer jumps the clock instead of waiting.
    """

    #: Read by :func:`on_virtual_time`: work that only makes sense in real time skips itself.
    virtual_time = True

    def __init__(self, start: float = 0.0) -> None:
        self._virtual_now = float(start)
        # Executor work not yet handed back, oldest first: (the thread's future, the loop's).
        self._pending: deque[tuple[ConcurrentFuture[Any], asyncio.Future[Any]]] = deque()
        real = selectors.DefaultSelector()
        super().__init__(selector=_VirtualSelector(self, real))

    def time(self) -> float:
        return self._virtual_now

    def run_in_executor(
        self, executor: Executor | None, func: Callable[[Unpack[Ts]], T], *args: *Ts
    ) -> asyncio.Future[T]:
        """Run ``func`` on ``executor`` (the loop's default thread pool when None).

        asyncio hands a thread's result back through ``call_soon_threadsafe`` whenever the
        thread finishes, which puts it among the loop's ready callbacks at a place that
        depends on the machine's speed: two scan matches in flight, or a match and a robot's
        stream, could then be handled in either order and a seed would not replay.  Here a
        result is handed back only when the loop has nothing else to do, one at a time in
        the order the work was submitted (see ``_VirtualSelector.select``)."""
        if self.is_closed():
            raise RuntimeError("Event loop is closed")
        if executor is None:
            executor = self._default_pool()
        out: asyncio.Future[T] = self.create_future()
        work = executor.submit(func, *args)

        def _cancelled(f: asyncio.Future[T]) -> None:
            if f.cancelled():
                work.cancel()  # not started yet: it never runs (as asyncio's own does)

        out.add_done_callback(_cancelled)
        self._pending.append((work, out))
        return out

    def _default_pool(self) -> Executor:
        pool: Executor | None = getattr(self, "_default_executor", None)
        if pool is None:
            pool = ThreadPoolExecutor(thread_name_prefix="virtual-time")
            self.set_default_executor(pool)
        return pool

    def _deliver_oldest(self) -> None:
        """Wait for the oldest executor work and hand its outcome to its awaiting future."""
        work, out = self._pending.popleft()
        futures_wait([work])
        if out.cancelled():
            return
        if work.cancelled():
            out.cancel()
            return
        exc = work.exception()
        if exc is not None:
            out.set_exception(exc)
        else:
            out.set_result(work.result())


def run_virtual(main: Coroutine[Any, Any, T] | Callable[[], Awaitable[T]], start: float = 0.0) -> T:
    """Run a coroutine to completion on a fresh :class:`VirtualTimeLoop`."""
    coro = main() if callable(main) else main
    runner = asyncio.Runner(loop_factory=lambda: VirtualTimeLoop(start))
    with runner:
        return runner.run(coro)  # type: ignore[arg-type]
