"""Measures what the web dashboard costs the fleet's event loop: the loop lag with two browsers'
event streams connected, against the same fleet with none, alternated in the same run.

The two "browsers" are separate processes reading ``/api/events`` as fast as it comes (a
browser's parsing and drawing happen in the browser, not in the fleet's process), so what is
measured is the fleet side alone: the state snapshot every stream period, its encoding, the
fleet events queued per client and the writes.  Part of ``cleanfleet bench fleet``.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from controller.fleet.fleet import Fleet
from controller.runtime.config import DashboardConfig
from controller.web.server import Dashboard

#: The issue's budget: the dashboard may add this much to the loop lag's p99 (3 robots, two
#: browsers).
TARGET_EXTRA_P99_MS = 0.5
CLIENTS = 2
#: Runs with clients, each between two without.
ROUNDS = 3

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

Probe = Callable[[float], Awaitable[dict[str, float]]]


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
        cpu0, wall0 = time.thread_time(), time.perf_counter()
        lag = await probe(seconds)
        cpu = 100.0 * (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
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
    return {"lag": lag, "cpu": cpu, "connected": connected, "per_client": got}


async def _without(seconds: float, probe: Probe) -> tuple[dict[str, float], float]:
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    lag = await probe(seconds)
    return lag, 100.0 * (time.thread_time() - cpu0) / (time.perf_counter() - wall0)


async def dashboard_cost(
    fleet: Fleet, seconds: float, probe: Probe, rounds: int = ROUNDS
) -> dict[str, Any]:
    """Loop lag with no dashboard client and with ``CLIENTS`` of them, alternated ``rounds``
    times in the same run (none, two, none, two, ..., none): each round's extra p99 is its
    run with clients against the worse of the runs without on either side, so a machine whose
    load drifts during the bench is not charged to the dashboard; the figure is their median.
    The server listens throughout (a deployment serves it whether or not anyone looks): what
    is compared is browsers connected or not."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    dash = Dashboard(fleet, DashboardConfig(port=0))
    await dash.start()
    withouts: list[dict[str, float]] = []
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
    extras = [
        w["lag"]["p99_ms"] - max(withouts[i]["p99_ms"], withouts[i + 1]["p99_ms"])
        for i, w in enumerate(withs)
    ]
    ticks = np.array(dash.tick_s, dtype=np.float64) * 1000.0
    extra = float(np.median(extras))
    return {
        "rounds": rounds,
        "clients_connected": min(w["connected"] for w in withs),
        "stream_period_s": dash.period_s,
        "per_client": [c for w in withs for c in w["per_client"]],
        "events_dropped": dash.stats["events_dropped"],
        # What one state message costs the loop (build, encode, queue for both clients): a
        # bound on what it can add to any one lag sample, whatever else the machine does.
        "state_tick_ms": {
            "p50": float(np.percentile(ticks, 50)) if len(ticks) else None,
            "p99": float(np.percentile(ticks, 99)) if len(ticks) else None,
            "max": float(ticks.max()) if len(ticks) else None,
            "n": len(ticks),
        },
        "loop_cpu_pct_of_core_without": float(np.mean(cpu_without)),
        "loop_cpu_pct_of_core_with_clients": float(np.mean([w["cpu"] for w in withs])),
        "loop_lag_ms_without": withouts,
        "loop_lag_ms_with_clients": [w["lag"] for w in withs],
        "extra_p99_ms_per_round": extras,
        "extra_p99_ms": extra,
        "target_extra_p99_ms": TARGET_EXTRA_P99_MS,
        "target_met": extra <= TARGET_EXTRA_P99_MS,
    }
