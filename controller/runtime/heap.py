"""Keeps the start-up heap out of the cyclic GC's full passes while a fleet runs.

By the time a fleet runs, the process holds a few hundred thousand objects that live as long
as it does (modules, classes, the map's structures, the robots' state machines); Python's
oldest-generation collection walks them all, tens of milliseconds with the loop stopped
(docs/benchmarks.md §5).  ``gc.freeze()`` moves every object tracked now into a permanent
generation the collector skips; what is allocated later is collected as before.
:func:`frozen_heap` freezes on entry and unfreezes when the last holder leaves, so a process
that runs fleet after fleet (a test run, the benchmark) does not keep garbage frozen.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

_holders = 0


@contextlib.contextmanager
def frozen_heap() -> Iterator[int]:
    """Freeze the heap for the duration (nested holders share one freeze); yields the
    number of objects frozen."""
    global _holders
    _holders += 1
    try:
        # Freezing is a list splice: no collection runs here (start-up garbage is frozen
        # with the rest and freed at the unfreeze).
        gc.freeze()
        yield gc.get_freeze_count()
    finally:
        _holders -= 1
        if _holders == 0:
            gc.unfreeze()
