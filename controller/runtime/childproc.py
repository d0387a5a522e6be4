"""Worker processes that die with the controller: the parent-death check and the thread they
are started from, shared by the planner's pool and the scan matchers'.

A ``SIGKILL``-ed parent runs no atexit, and a worker blocked reading its parent's pipe (or a
pool's call queue, of which it holds both ends) would wait for ever.  On Linux the kernel kills
it (``prctl(PR_SET_PDEATHSIG)``); everywhere a thread in the worker watches its parent's pid and
exits when it changes.  The kernel's signal follows the *thread* that started the child, not the
process, so children are started on one daemon thread that lives as long as the process
(:func:`on_parent_thread`): a loop's executor thread may end and take the signal with it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")

#: How often a worker checks that its parent still lives (where the kernel cannot tell it).
PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1  # linux/prctl.h

_calls: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = queue.SimpleQueue()
_parent: threading.Thread | None = None
_parent_lock = threading.Lock()


def on_parent_thread(fn: Callable[[], T]) -> T:
    """``fn()`` on the one thread that starts worker processes, never ending (daemon)."""
    global _parent
    with _parent_lock:
        if _parent is None:
            _parent = threading.Thread(target=_serve_parent, name="worker-parent", daemon=True)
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


def lower_priority(niceness: int) -> None:
    """Add ``niceness`` to this process's (where the platform has ``nice``)."""
    with contextlib.suppress(OSError, AttributeError):
        os.nice(niceness)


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
