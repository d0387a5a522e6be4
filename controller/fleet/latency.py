"""Injects the latencies of a real-time run into a fleet on virtual time: late bytes, late matches.

A fleet on a wall clock sees its sensors late and its matches come back late: the laser's
bytes wait in a pipe and for the loop's pacer before they are decoded, the Create's frames
arrive in bursts when a process was descheduled, a scan match spends its time in a worker
process (or a thread) while the robot drives on.  On virtual time all of that is
instantaneous, so a seed's numbers replay exactly and say nothing about how the localizer
copes with being late.  :class:`LatencyInjection` names the delays; :class:`DelayedLink`
hands a link's bytes over that much later (in order, as a pipe does), and
:meth:`LatencyInjection.answer_delay` holds a match's answer back before the tracker takes
it.  Everything is drawn from one seeded generator, so an injected run replays too.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np

from controller.fleet.links import ThroughLink
from controller.runtime.clock import Clock
from oi.link import Link

#: Delays longer than this are not latency but an outage (the links' watchdogs act on those).
MAX_DELAY_S = 2.0


@dataclass(frozen=True)
class LatencyInjection:
    """Delays in seconds: each is ``delay + U(0, jitter)``, drawn per chunk or per match.

    ``scan_*``: a laser's bytes between the sensor and their decode (pipe, pacer, loop lag).
    ``odom_*``: the Create's bytes, so its frames arrive late and unevenly.
    ``match_*``: a tracking match's answer between the scan's decode and its adoption (the
    worker's queue, the match itself, the way back).
    """

    scan_delay_s: float = 0.0
    scan_jitter_s: float = 0.0
    odom_delay_s: float = 0.0
    odom_jitter_s: float = 0.0
    match_delay_s: float = 0.0
    match_jitter_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "scan_delay_s",
            "scan_jitter_s",
            "odom_delay_s",
            "odom_jitter_s",
            "match_delay_s",
            "match_jitter_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= MAX_DELAY_S):
                raise ValueError(f"{name} must be in [0, {MAX_DELAY_S}] s, got {v!r}")

    @property
    def active(self) -> bool:
        """Any delay at all (an inactive injection leaves the fleet as it was)."""
        return any(
            v > 0.0
            for v in (
                self.scan_delay_s,
                self.scan_jitter_s,
                self.odom_delay_s,
                self.odom_jitter_s,
                self.match_delay_s,
                self.match_jitter_s,
            )
        )

    def draws(self, stream: str, key: str) -> Callable[[], float]:
        """A seeded source of one stream's delays (``scan``, ``odom``, ``match``) for one link
        or robot ``key``: each stream has its own generator, so adding one changes no other."""
        delay, jitter = {
            "scan": (self.scan_delay_s, self.scan_jitter_s),
            "odom": (self.odom_delay_s, self.odom_jitter_s),
            "match": (self.match_delay_s, self.match_jitter_s),
        }[stream]
        rng = np.random.default_rng([self.seed, *stream.encode(), *key.encode()])

        def draw() -> float:
            return delay + (float(rng.uniform(0.0, jitter)) if jitter > 0.0 else 0.0)

        return draw

    def answer_delay(self, clock: Clock, key: str) -> Callable[[], Awaitable[None]] | None:
        """What a tracker awaits before it takes a match's answer (None: no match delay)."""
        if self.match_delay_s <= 0.0 and self.match_jitter_s <= 0.0:
            return None
        draw = self.draws("match", key)

        async def wait() -> None:
            await clock.sleep(draw())

        return wait


class DelayedLink(ThroughLink):
    """``inner`` with what it reads handed over ``draw()`` seconds later, in order (a later
    chunk never overtakes an earlier one, as in a pipe); writes pass straight through."""

    def __init__(self, inner: Link, clock: Clock, draw: Callable[[], float]) -> None:
        self.inner = inner
        self.clock = clock
        self.draw = draw
        self._queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        self._pump: asyncio.Task[None] | None = None
        self._last_due = -math.inf
        self._rest = b""
        self._eof = False

    async def _run(self) -> None:
        while True:
            data = await self.inner.read(4096)
            due = max(self._last_due, self.clock.now() + self.draw())
            self._last_due = due
            self._queue.put_nowait((due, data))
            if not data:
                return

    async def read(self, max_bytes: int = 4096) -> bytes:
        if not self._rest:
            if self._eof:
                return b""
            if self._pump is None:
                self._pump = asyncio.get_running_loop().create_task(
                    self._run(), name="delayed-link"
                )
            due, data = await self._queue.get()
            wait = due - self.clock.now()
            if wait > 0.0:
                await self.clock.sleep(wait)
            if not data:
                self._eof = True
                return b""
            self._rest = data
        out, self._rest = self._rest[:max_bytes], self._rest[max_bytes:]
        return out

    def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
        self.inner.close()

    async def aclose(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._pump
        await self.inner.aclose()
