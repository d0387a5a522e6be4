"""Checks event-loop health with a probe task that measures how late the loop wakes it.

The fleet's safety depends on the loop keeping its 15 ms rhythm, so the service only tells
systemd's watchdog "alive" while the probe's recent lag is under a bound: a stalled loop
stops the WATCHDOG=1 pings and gets restarted.  Lag is measured in real (loop) seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque

import numpy as np

from controller.runtime.clock import on_virtual_time


class LagProbe:
    """Sleeps ``interval`` seconds over and over and records how late each wake-up was."""

    def __init__(self, interval: float = 0.01, window: int = 2000) -> None:
        if interval <= 0:
            raise ValueError(f"interval must be > 0 s, got {interval}")
        self.interval = interval
        self.samples: deque[float] = deque(maxlen=window)
        self.max_lag = 0.0
        self.last_tick = 0.0
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        if on_virtual_time():
            # Virtual time jumps to each timer: every lag would read 0, and the fleet's probe
            # alone was 200 wake-ups per simulated second in the experiment's arms.
            return
        self._task = asyncio.get_running_loop().create_task(self._run(), name="lag-probe")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(self.interval)
            t1 = loop.time()
            lag = max(0.0, t1 - t0 - self.interval)
            self.samples.append(lag)
            self.max_lag = max(self.max_lag, lag)
            self.last_tick = t1

    def healthy(self, bound_s: float = 1.0) -> bool:
        """True while the probe has ticked recently and its recent lag is under ``bound_s``."""
        loop = asyncio.get_running_loop()
        if self.last_tick and loop.time() - self.last_tick > bound_s + self.interval:
            return False
        recent = list(self.samples)[-50:]
        return not recent or max(recent) < bound_s

    def stats(self) -> dict[str, float]:
        if not self.samples:
            return {"p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0, "n": 0}
        a = np.fromiter(self.samples, float) * 1000.0
        return {
            "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(self.max_lag * 1000.0),
            "n": len(a),
        }

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
