"""The planner in its worker process gives the same plan as in-process, in real and virtual time."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from controller.runtime.clock import LoopClock, run_virtual
from controller.runtime.planwork import off_loop
from planner.grid import Grid
from planner.plan import plan

_ROOT = Path(__file__).resolve().parents[3]


def _inputs() -> tuple[Grid, np.ndarray, list[tuple[int, int]]]:
    free = np.ones((12, 15), dtype=bool)
    free[4:8, 6:9] = False
    dirt = np.random.default_rng(3).gamma(2.0, 10.0, size=free.shape)
    return Grid(free), dirt, [(0, 0), (11, 14)]


def test_off_loop_plan_equals_the_direct_plan() -> None:
    grid, dirt, starts = _inputs()
    direct = plan(grid, dirt, starts, seed=1)
    remote = asyncio.run(off_loop(plan, grid, dirt, starts, seed=1))
    assert remote.to_json() == direct.to_json()


def test_off_loop_freezes_virtual_time_while_it_works() -> None:
    grid, dirt, starts = _inputs()

    async def main() -> float:
        clock = LoopClock()
        t0 = clock.now()
        await off_loop(plan, grid, dirt, starts)
        return clock.now() - t0

    assert run_virtual(main) == 0.0


def test_the_worker_runs_at_a_lower_priority_than_the_fleet() -> None:
    import os

    from controller.runtime.planwork import WORKER_NICENESS

    mine = os.nice(0)
    theirs = asyncio.run(off_loop(os.nice, 0))
    # The kernel caps niceness at 19: a fleet already there cannot go lower.
    assert theirs == min(19, mine + WORKER_NICENESS)


def test_warm_up_starts_the_worker_so_the_first_plan_does_not() -> None:
    from controller.runtime import planwork

    planwork.shutdown()
    assert planwork._pool is None
    planwork.warm_up()
    pool = planwork._pool
    assert pool is not None
    grid, dirt, starts = _inputs()
    asyncio.run(off_loop(plan, grid, dirt, starts))
    assert planwork._pool is pool  # the same worker, not a new one


def test_on_virtual_time_the_plan_runs_in_this_process() -> None:
    import os

    async def main() -> int:
        return await off_loop(os.getpid)

    # No worker to spawn: the clock stands still while the thread works anyway.
    assert run_virtual(main) == os.getpid()
    assert asyncio.run(off_loop(os.getpid)) != os.getpid()  # real time: the worker process


# -- the worker dies with its parent ---------------------------------------------------------
_PARENT = """
import sys, time
from controller.runtime import planwork
planwork.warm_up()
pool = planwork._pool
assert pool is not None
print(next(iter(pool._processes)), flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (an orphan's zombie may wait for a reaper
    that never comes in a container: it runs nothing)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_the_worker_dies_when_its_parent_is_killed() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True, cwd=_ROOT
    )
    worker = 0
    try:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        assert _alive(worker)
    finally:
        proc.send_signal(signal.SIGKILL)  # no atexit, no pool shutdown: a crash
        proc.wait()
    deadline = time.monotonic() + 10.0
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = _alive(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive, "the planner's worker outlived its killed parent"


def test_a_worker_whose_parent_is_already_gone_exits_at_once() -> None:
    # The race prctl cannot cover: the parent died before the worker asked for the signal.
    code = (
        "from controller.runtime.planwork import die_with_parent\ndie_with_parent(1)\nprint('on')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=_ROOT, timeout=60
    )
    assert out.returncode == 1 and "on" not in out.stdout
