"""The planner off the event loop — in a worker process, so it never holds
the loop's GIL.

``planner`` is synchronous numpy/Python.  On a thread it competes with the event loop for the
GIL: every few milliseconds the loop waits for the planner's slice (22 ms stalls measured
with ``cleanfleet bench fleet``).  A worker *process* shares nothing with the loop but the
pickled arguments and result (a 10,000-cell grid is a few hundred kB), so the loop keeps its
rhythm whatever the plan costs.  The worker is started once, on first use (``spawn``: a fork
of a process with threads and an event loop is unsafe), and reused; if it cannot be started
or dies, the call runs on a thread instead, with a warning -- a plan is never lost to the pool.

The worker dies with the controller: a ``SIGKILL``-ed parent runs no atexit, and a worker
blocked on its call queue (it holds both ends of the pipe) would wait for ever.  On Linux the
kernel kills it (``prctl(PR_SET_PDEATHSIG)``); everywhere a thread in the worker watches its
parent's pid and exits when it changes.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import ctypes
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

import structlog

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
                _on_parent_thread(lambda: pool.submit(len, ()))
            except (OSError, ValueError) as exc:  # no /dev/shm, too many processes, ...
                log.warning("plan_worker_unavailable", error=str(exc))
                return None
            _pool = pool
            atexit.register(shutdown)
        return _pool


_calls: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = queue.SimpleQueue()
_parent: threading.Thread | None = None


def _on_parent_thread(fn: Callable[[], T]) -> T:
    """``fn()`` on the one thread that starts worker processes, never ending (daemon)."""
    global _parent
    if _parent is None:
        _parent = threading.Thread(target=_serve_parent, name="plan-worker-parent", daemon=True)
        _parent.start()
    fut: Future[T] = Future()
    _calls.put((fn, fut))
    return fut.result()


def _serve_parent() -> None:
    while True:
        fn, fut = _calls.get()
        try:
            fut.set_result(fn())
        except BaseException as exc:
            fut.set_exception(exc)


# Niceness added to the worker: on a 2-core laptop the fleet, the simulator and the planner
# are three busy processes, and whichever the kernel deschedules stalls.  Measured: plans in
# `cleanfleet sim` stalled the loop 29-50 ms at equal priority.  A plan that takes a little
# longer costs nothing; a link that misses its watchdog does.
WORKER_NICENESS = 5

#: How often the worker checks that its parent still lives (where the kernel cannot tell it).
PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _worker_init(parent_pid: int) -> None:
    _lower_priority()
    die_with_parent(parent_pid)


def _lower_priority() -> None:
    with contextlib.suppress(OSError, AttributeError):  # not on every platform
        os.nice(WORKER_NICENESS)


def die_with_parent(parent_pid: int) -> None:
    """Make this process exit when ``parent_pid`` (its parent) dies, however it dies."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the signal was asked for: no one will send it
    threading.Thread(
        target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True
    ).start()


def _watch_parent(parent_pid: int) -> None:
    # An orphan is re-parented (to init or a subreaper): its parent's pid changes.
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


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
