"""The planner off the event loop — in a worker process, so it never holds
the loop's GIL.

``planner`` is synchronous numpy/Python.  On a thread it competes with the event loop for the
GIL: every few milliseconds the loop waits for the planner's slice (22 ms stalls measured
with ``cleanfleet bench fleet``).  A worker *process* shares nothing with the loop but the
pickled arguments and result (a 10,000-cell grid is a few hundred kB), so the loop keeps its
rhythm whatever the plan costs.  The worker is started once, on first use (``spawn``: a fork
of a process with threads and an event loop is unsafe), and reused; if it cannot be started
or dies, the call runs on a thread instead, with a warning -- a plan is never lost to the pool.

The worker dies with the controller, even a ``SIGKILL``-ed one
(:mod:`controller.runtime.childproc`: the kernel's parent-death signal, and a thread watching the
parent's pid).
"""

from __future__ import annotations

import asyncio
import atexit
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

import structlog

from controller.runtime.childproc import die_with_parent, lower_priority, on_parent_thread
from controller.runtime.clock import on_virtual_time

log = structlog.get_logger("cleanfleet.planwork")

T = TypeVar("T")

_pool: ProcessPoolExecutor | None = None
_lock = threading.Lock()


def _executor() -> Executor | None:
    global _pool
    with _lock:
        if _pool is None:
            try:
                pool = ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_worker_init,
                    initargs=(os.getpid(),),
                )
                # The pool starts its process in the first submit, on the submitting thread;
                # the kernel's parent-death signal follows that *thread*, so it is made on
                # one that lives as long as this process (a loop's executor thread may not).
                on_parent_thread(lambda: pool.submit(len, ()))
            except (OSError, ValueError) as exc:  # no /dev/shm, too many processes, ...
                log.warning("plan_worker_unavailable", error=str(exc))
                return None
            _pool = pool
            atexit.register(shutdown)
        return _pool


# Niceness added to the worker: on a 2-core laptop the fleet, the simulator and the planner
# are three busy processes, and whichever the kernel deschedules stalls.  Measured: plans in
# `cleanfleet sim` stalled the loop 29-50 ms at equal priority.  A plan that takes a little
# longer costs nothing; a link that misses its watchdog does.
WORKER_NICENESS = 5


def _worker_init(parent_pid: int) -> None:
    lower_priority(WORKER_NICENESS)
    die_with_parent(parent_pid)


def shutdown() -> None:
    """Stop the worker process (at exit, or to start afresh)."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def warm_up() -> None:
    """Start the worker process now and wait until it answers (blocking: call it on a thread).

    The pool spawns its process on the first submit, on the caller's thread.  Done from the
    event loop inside the first plan, that start stalled the loop 29-49 ms (`cleanfleet sim`,
    the survey plan; every later plan stalled it 3-7 ms).  A mission starts it on a thread
    while the links come up, so no plan pays for it.
    """
    pool = _executor()
    if pool is None:
        return
    try:
        pool.submit(len, ()).result()
    except (BrokenProcessPool, OSError) as exc:
        log.warning("plan_worker_died", error=str(exc))
        shutdown()


async def off_loop(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` in the worker process (``fn`` and its arguments must pickle).

    On virtual time it runs on a thread: the loop's clock stands still until the work
    reports back, so there is no rhythm to keep, and the worker would cost each experiment
    arm a spawned process importing numpy, scipy and the planner again."""
    loop = asyncio.get_running_loop()
    if on_virtual_time():
        return await loop.run_in_executor(None, _call, fn, args, kwargs)
    pool = _executor()
    if pool is not None:
        try:
            return await loop.run_in_executor(pool, _call, fn, args, kwargs)
        except BrokenProcessPool as exc:
            log.warning("plan_worker_died", error=str(exc))
            shutdown()
    return await loop.run_in_executor(None, _call, fn, args, kwargs)


def _call(fn: Callable[..., T], args: tuple[Any, ...], kwargs: dict[str, Any]) -> T:
    return fn(*args, **kwargs)
