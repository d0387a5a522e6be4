"""Measures what the web dashboard costs the fleet's event loop: the loop lag with two browsers'
event streams connected, against the same fleet with none, alternated in the same run.

The two "browsers" are separate processes reading ``/api/events`` as fast as it comes (a
browser's parsing and drawing happen in the browser, not in the fleet's process), so what is
measured is the fleet side alone: the state snapshot every stream period, its encoding, the
fleet events queued per client and the writes.  Part of ``cleanfleet bench fleet``.
"""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import numpy as np

from controller.fleet.fleet import Fleet
from controller.runtime.config import DashboardConfig
from controller.web.server import Dashboard

#: The issue's budget: the dashboard may add this much to the loop lag's p99 (3 robots, two
#: browsers).
TARGET_EXTRA_P99_MS = 0.5
CLIENTS = 2
#: Runs with clients, each between two without: enough for a median and a spread.
ROUNDS = 5

# A reader that counts what it gets for a while, then says so on stdout.
_READER = """
import sys, time, urllib.request
url, secs = sys.argv[1], float(sys.argv[2])
r = urllib.request.urlopen(url, timeout=10)
end = time.monotonic() + secs
n = msgs = 0
while time.monotonic() < end:
    b = r.read1(65536)
    if not b:
        break
    n += len(b)
    msgs += b.count(b"\\n\\n")
print(n, msgs)
"""

#: Runs the loop-lag probe for so many seconds: p50_ms, p99_ms, max_ms, n and, when it
#: keeps them, ``tail_ms`` at :data:`TAIL_LEVELS`.
Probe = Callable[[float], Awaitable[dict[str, Any]]]
#: The percentiles of a probe's ``tail_ms`` (controller.bench.fleet's probe).
TAIL_LEVELS = (99.0, 99.1, 99.2, 99.3, 99.4, 99.5, 99.6, 99.7, 99.8, 99.9)


def _spent(samples: Sequence[float], since: int) -> list[float]:
    """The entries of a dashboard's timing deque from index ``since`` on (ms)."""
    return [1000.0 * v for v in list(samples)[since:]]


async def _with_clients(dash: Dashboard, seconds: float, probe: Probe) -> dict[str, Any]:
    """Probe the loop while ``CLIENTS`` reader processes take the event stream."""
    readers = [
        subprocess.Popen(
            [sys.executable, "-c", _READER, dash.url + "api/events", str(seconds + 2.0)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for _ in range(CLIENTS)
    ]
    try:
        for _ in range(200):  # wall time: waiting for two other processes to connect
            if len(dash.clients) == CLIENTS:
                break
            await asyncio.sleep(0.05)
        connected = len(dash.clients)
        ticks0, writes0 = len(dash.tick_s), len(dash.write_s)
        cpu_ticks0, cpu_writes0 = len(dash.tick_cpu_s), len(dash.write_cpu_s)
        cpu0, wall0 = time.thread_time(), time.perf_counter()
        lag = await probe(seconds)
        wall = time.perf_counter() - wall0
        cpu = 100.0 * (time.thread_time() - cpu0) / wall
        ticks, writes = _spent(dash.tick_s, ticks0), _spent(dash.write_s, writes0)
        cpu_blocks = _spent(dash.tick_cpu_s, cpu_ticks0) + _spent(dash.write_cpu_s, cpu_writes0)
        got = []
        for r in readers:
            out, _ = await asyncio.to_thread(r.communicate, timeout=30)
            n, msgs = (int(x) for x in (out.split() or ["0", "0"]))
            got.append({"bytes": n, "messages": msgs})
    finally:
        for r in readers:
            if r.poll() is None:
                r.kill()
    for _ in range(100):  # the readers are gone: their streams end
        if not dash.clients:
            break
        await asyncio.sleep(0.05)
    return {
        "lag": lag,
        "cpu": cpu,
        "connected": connected,
        "per_client": got,
        "ticks_ms": ticks,
        "writes_ms": writes,
        "dashboard_ms_per_s": (sum(ticks) + sum(writes)) / wall,
        "cpu_blocks_ms": cpu_blocks,
        "dashboard_cpu_ms_per_s": sum(cpu_blocks) / wall,
    }


async def _without(seconds: float, probe: Probe) -> tuple[dict[str, Any], float]:
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    lag = await probe(seconds)
    return lag, 100.0 * (time.thread_time() - cpu0) / (time.perf_counter() - wall0)


def _spread(values: Sequence[float]) -> dict[str, float | None]:
    """Median, extremes and quartiles of a few repetitions' figures."""
    a = np.asarray(values, dtype=np.float64)
    if not a.size:
        return {"median": None, "min": None, "max": None, "q1": None, "q3": None}
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {
        "median": float(med),
        "min": float(a.min()),
        "max": float(a.max()),
        "q1": float(q1),
        "q3": float(q3),
    }


def _duty_bound(
    duty: float, a: dict[str, Any], b: dict[str, Any], block_ms: float = math.inf
) -> float | None:
    """How far a cost that holds the loop a share ``duty`` of the time, in blocks of at most
    ``block_ms``, can move p99, read off the lag's tail in the runs without it on either
    side.  It can delay only the probe's wake-ups that fall inside it (one in ``1/duty``), so
    at most that share of the samples moves past the old p99, which becomes at worst the
    p(99 + 100 duty) of before; and no sample is delayed by more than one block.  None
    without the tail, or for a duty past its last level."""
    q = 99.0 + 100.0 * duty
    if "tail_ms" not in a or "tail_ms" not in b or q > TAIL_LEVELS[-1]:
        return None
    at = [float(np.interp(q, TAIL_LEVELS, x["tail_ms"])) for x in (a, b)]
    by_tail = (at[0] + at[1]) / 2 - (float(a["p99_ms"]) + float(b["p99_ms"])) / 2
    return min(by_tail, block_ms)


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


async def dashboard_cost(
    fleet: Fleet, seconds: float, probe: Probe, rounds: int = ROUNDS
) -> dict[str, Any]:
    """Loop lag with no dashboard client and with ``CLIENTS`` of them, alternated ``rounds``
    times in the same run (none, two, none, two, ..., none).  Each round's extra p99 is its
    run with clients against the mean of the runs without on either side (and, as a second
    view, against the worse of them), and its ratio to that mean, so a machine whose load
    drifts during the bench is not charged to the dashboard; reported as the rounds' median
    with their spread.  Beside it, what the dashboard itself spent on the loop while the
    clients were connected (state messages built, encoded and queued; writes to the
    browsers), the firmer figure on a loaded machine.  The server listens throughout (a
    deployment serves it whether or not anyone looks): what is compared is browsers
    connected or not."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    load0 = os.getloadavg()
    dash = Dashboard(fleet, DashboardConfig(port=0))
    await dash.start()
    withouts: list[dict[str, Any]] = []
    withs: list[dict[str, Any]] = []
    cpu_without: list[float] = []
    try:
        for _ in range(rounds):
            lag, cpu = await _without(seconds, probe)
            withouts.append(lag)
            cpu_without.append(cpu)
            withs.append(await _with_clients(dash, seconds, probe))
        lag, cpu = await _without(seconds, probe)
        withouts.append(lag)
        cpu_without.append(cpu)
    finally:
        await dash.close()
    load1 = os.getloadavg()
    around = [(withouts[i]["p99_ms"], withouts[i + 1]["p99_ms"]) for i in range(rounds)]
    extras = [w["lag"]["p99_ms"] - (a + b) / 2 for w, (a, b) in zip(withs, around, strict=True)]
    extras_worse = [w["lag"]["p99_ms"] - max(a, b) for w, (a, b) in zip(withs, around, strict=True)]
    ratios = [
        w["lag"]["p99_ms"] / ((a + b) / 2) if a + b > 0 else None
        for w, (a, b) in zip(withs, around, strict=True)
    ]
    # The loop thread's CPU, not the wall clock, measures the dashboard's share: another
    # process that takes the core during a write delays the probe just as much without one.
    bounds = [
        _duty_bound(
            w["dashboard_cpu_ms_per_s"] / 1000.0,
            withouts[i],
            withouts[i + 1],
            max(w["cpu_blocks_ms"], default=0.0),
        )
        for i, w in enumerate(withs)
    ]
    cpu_blocks = [v for w in withs for v in w["cpu_blocks_ms"]]
    ticks = [v for w in withs for v in w["ticks_ms"]]
    writes = [v for w in withs for v in w["writes_ms"]]
    extra = float(np.median(extras))
    return {
        "rounds": rounds,
        "seconds_per_run": seconds,
        "load_average_1min": [round(load0[0], 2), round(load1[0], 2)],
        "clients_connected": min(w["connected"] for w in withs),
        "stream_period_s": dash.period_s,
        "per_client": [c for w in withs for c in w["per_client"]],
        "events_dropped": dash.stats["events_dropped"],
        # What one state message costs the loop (build, encode, queue for both clients) and
        # one write to one browser: bounds on what each can add to any one lag sample.
        "state_tick_ms": {
            "p50": _pct(ticks, 50),
            "p99": _pct(ticks, 99),
            "max": max(ticks, default=None),
            "n": len(ticks),
        },
        "write_ms": {
            "p50": _pct(writes, 50),
            "p99": _pct(writes, 99),
            "max": max(writes, default=None),
            "n": len(writes),
        },
        "dashboard_loop_ms_per_s": _spread([w["dashboard_ms_per_s"] for w in withs]),
        "dashboard_cpu_ms_per_s": _spread([w["dashboard_cpu_ms_per_s"] for w in withs]),
        "cpu_block_ms": {
            "p50": _pct(cpu_blocks, 50),
            "p99": _pct(cpu_blocks, 99),
            "max": max(cpu_blocks, default=None),
            "n": len(cpu_blocks),
        },
        "loop_cpu_pct_of_core_without": float(np.mean(cpu_without)),
        "loop_cpu_pct_of_core_with_clients": float(np.mean([w["cpu"] for w in withs])),
        "loop_lag_ms_without": withouts,
        "loop_lag_ms_with_clients": [w["lag"] for w in withs],
        "p99_ms_without": _spread([x["p99_ms"] for x in withouts]),
        "p99_ms_with_clients": _spread([w["lag"]["p99_ms"] for w in withs]),
        "extra_p99_ms_per_round": extras,
        "extra_p99_ms_vs_worse_neighbour_per_round": extras_worse,
        "p99_ratio_per_round": ratios,
        "extra_p99_ms_spread": _spread(extras),
        "p99_ratio_spread": _spread([r for r in ratios if r is not None]),
        # The firmer figure on a loaded machine: the bound the dashboard's own loop time puts
        # on its extra p99 (see _duty_bound), per round and its median.
        "extra_p99_ms_bound_from_duty_per_round": bounds,
        "extra_p99_ms_bound_from_duty": _spread([b for b in bounds if b is not None]),
        "extra_p99_ms": extra,
        "target_extra_p99_ms": TARGET_EXTRA_P99_MS,
        "target_met": extra <= TARGET_EXTRA_P99_MS,
    }
