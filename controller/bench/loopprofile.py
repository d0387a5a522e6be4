"""Attributes an asyncio loop's time to its callbacks, its iterations and the cyclic GC.

What makes a loop late is the work of the iteration before the wake-up: every callback that
was ready at once runs back to back.  :class:`LoopProfile` wraps the loop's handle runner and
its iteration step while it is installed, and records

* per callback (a task by its name with the digits dropped, so ``r17:laser`` and
  ``r3:laser`` add up; a plain callback by its function's qualified name): how many ran, their
  CPU time on the loop thread (``time.thread_time``: what the loop did itself, whatever else
  the machine was doing) and their wall time, and the worst single run;
* per loop iteration: how many callbacks ran in it (the burst) and its CPU time, the worst
  iterations kept with what ran in them;
* the cyclic GC's collections (``gc.callbacks``): count and pause per generation.

It is for benchmarks: the wrapping costs ~1 µs a callback.  CPU time per callback, not wall
lag, is what finds the cause on a machine other processes are loading.
"""

from __future__ import annotations

import asyncio
import gc
import heapq
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

#: Worst iterations kept (by CPU), each with the callbacks that ran in it.
WORST_ITERATIONS = 8
#: Callback keys listed, most CPU first.
TOP_CALLBACKS = 12

_DIGITS = re.compile(r"\d+")


def callback_key(handle: asyncio.Handle) -> str:
    """A stable name for what ``handle`` runs: a task's name (digits dropped) or the
    callback's qualified name."""
    cb: Any = getattr(handle, "_callback", None)  # the only way to see what a handle runs
    owner = getattr(cb, "__self__", None)
    if isinstance(owner, asyncio.Task):
        return "task " + _DIGITS.sub("N", owner.get_name())
    fn = getattr(cb, "__func__", cb)
    name = getattr(fn, "__qualname__", None) or type(cb).__name__
    return str(name)


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    v = sorted(values)

    def at(q: float) -> float:
        return 1000.0 * v[min(len(v) - 1, int(q * len(v)))]

    return {"p50": at(0.5), "p99": at(0.99), "p999": at(0.999), "max": 1000.0 * v[-1]}


@dataclass
class _Stat:
    n: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0
    max_wall_s: float = 0.0


@dataclass
class LoopProfile:
    """Install with :meth:`install` on the running loop, read with :meth:`report`."""

    stats: dict[str, _Stat] = field(default_factory=dict)
    iterations: int = 0
    burst_sizes: Counter[int] = field(default_factory=Counter)
    iteration_cpu_s: list[float] = field(default_factory=list)  # of iterations that ran any
    worst: list[tuple[float, int, float, list[str]]] = field(default_factory=list)
    gc_pauses: dict[int, list[float]] = field(default_factory=lambda: {0: [], 1: [], 2: []})
    _current: list[str] = field(default_factory=list)
    gc_cpu: dict[int, list[float]] = field(default_factory=lambda: {0: [], 1: [], 2: []})
    _gc_t0: float = 0.0
    _gc_c0: float = 0.0
    _restore: list[Any] = field(default_factory=list)
    _t0: float = 0.0
    _cpu0: float = 0.0

    def install(self) -> None:
        loop = asyncio.get_running_loop()
        handle_run = asyncio.Handle._run
        run_once = loop._run_once  # type: ignore[attr-defined]
        prof = self

        def timed_run(h: asyncio.Handle) -> None:
            c0, w0 = time.thread_time(), time.perf_counter()
            try:
                handle_run(h)
            finally:
                c1, w1 = time.thread_time(), time.perf_counter()
                key = callback_key(h)
                s = prof.stats.get(key)
                if s is None:
                    s = prof.stats[key] = _Stat()
                s.n += 1
                s.cpu_s += c1 - c0
                s.wall_s += w1 - w0
                s.max_wall_s = max(s.max_wall_s, w1 - w0)
                prof._current.append(key)

        def timed_once() -> None:
            prof._current = []
            c0, w0 = time.thread_time(), time.perf_counter()
            run_once()
            # The select() wait is inside _run_once: CPU, not wall, is the iteration's work.
            cpu = time.thread_time() - c0
            prof.iterations += 1
            n = len(prof._current)
            prof.burst_sizes[n] += 1
            if n:
                prof.iteration_cpu_s.append(cpu)
                item = (cpu, prof.iterations, time.perf_counter() - w0, prof._current)
                if len(prof.worst) < WORST_ITERATIONS:
                    heapq.heappush(prof.worst, item)
                elif cpu > prof.worst[0][0]:
                    heapq.heapreplace(prof.worst, item)

        def on_gc(phase: str, info: dict[str, int]) -> None:
            if phase == "start":
                prof._gc_t0, prof._gc_c0 = time.perf_counter(), time.thread_time()
            else:
                g = info["generation"]
                prof.gc_pauses[g].append(time.perf_counter() - prof._gc_t0)
                prof.gc_cpu[g].append(time.thread_time() - prof._gc_c0)

        asyncio.Handle._run = timed_run  # type: ignore[method-assign,assignment]
        loop._run_once = timed_once  # type: ignore[attr-defined]
        gc.callbacks.append(on_gc)
        self._restore = [handle_run, loop, on_gc]
        self._t0, self._cpu0 = time.perf_counter(), time.thread_time()

    def uninstall(self) -> None:
        if not self._restore:
            return
        handle_run, loop, on_gc = self._restore
        asyncio.Handle._run = handle_run  # type: ignore[method-assign]
        del loop._run_once  # the instance attribute shadowed the class's method
        gc.callbacks.remove(on_gc)
        self._restore = []

    def report(self) -> dict[str, Any]:
        """The figures so far: per-callback CPU (most first), bursts, worst iterations, GC."""
        wall = max(time.perf_counter() - self._t0, 1e-9)
        top = sorted(self.stats.items(), key=lambda kv: -kv[1].cpu_s)[:TOP_CALLBACKS]
        sizes = sorted(self.burst_sizes.elements())
        busy = [s for s in sizes if s]

        def pct(q: float) -> int:
            return busy[min(len(busy) - 1, int(q * len(busy)))] if busy else 0

        return {
            "wall_s": wall,
            "loop_cpu_pct_of_core": 100.0 * (time.thread_time() - self._cpu0) / wall,
            "callbacks": [
                {
                    "what": k,
                    "n_per_s": s.n / wall,
                    "cpu_pct_of_core": 100.0 * s.cpu_s / wall,
                    "cpu_us_mean": 1e6 * s.cpu_s / s.n if s.n else 0.0,
                    "wall_ms_max": 1000.0 * s.max_wall_s,
                }
                for k, s in top
            ],
            "iterations_per_s": self.iterations / wall,
            "callbacks_per_iteration": {"p50": pct(0.5), "p99": pct(0.99), "max": pct(1.0)},
            # What a timer due during an iteration waits for, whatever the machine's load.
            "iteration_cpu_ms": _percentiles(self.iteration_cpu_s),
            "worst_iterations": [
                {
                    "cpu_ms": 1000.0 * cpu,
                    "wall_ms": 1000.0 * w,
                    "callbacks": len(keys),
                    "most": Counter(keys).most_common(4),
                }
                for cpu, _, w, keys in sorted(self.worst, reverse=True)
            ],
            "gc": {
                f"gen{g}": {
                    "n": len(p),
                    "pause_ms_max": 1000.0 * max(p) if p else 0.0,
                    "pause_ms_total": 1000.0 * sum(p),
                    # The wall pause less any time the process was off its core meanwhile.
                    "pause_cpu_ms_max": 1000.0 * max(self.gc_cpu[g]) if p else 0.0,
                }
                for g, p in self.gc_pauses.items()
            },
        }
