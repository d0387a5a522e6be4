"""Measures what the web dashboard costs the fleet's event loop: the loop lag with two browsers'
event streams connected, against the same fleet with none just before and just after.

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


async def dashboard_cost(fleet: Fleet, seconds: float, probe: Probe) -> dict[str, Any]:
    """Loop lag without a dashboard client, with ``CLIENTS`` of them, and without again."""
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    before = await probe(seconds)
    cpu_without = 100.0 * (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
    dash = Dashboard(fleet, DashboardConfig(port=0))
    await dash.start()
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
        with_clients = await probe(seconds)
        cpu_with = 100.0 * (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
        got = []
        for r in readers:
            out, _ = await asyncio.to_thread(r.communicate, timeout=30)
            n, msgs = (int(x) for x in (out.split() or ["0", "0"]))
            got.append({"bytes": n, "messages": msgs})
    finally:
        for r in readers:
            if r.poll() is None:
                r.kill()
        await dash.close()
    after = await probe(seconds)
    base_p99 = max(before["p99_ms"], after["p99_ms"])
    ticks = np.array(dash.tick_s, dtype=np.float64) * 1000.0
    return {
        "clients_connected": connected,
        "stream_period_s": dash.period_s,
        "per_client": got,
        "events_dropped": dash.stats["events_dropped"],
        # What one state message costs the loop (build, encode, queue for both clients): a
        # bound on what it can add to any one lag sample, whatever else the machine does.
        "state_tick_ms": {
            "p50": float(np.percentile(ticks, 50)) if len(ticks) else None,
            "p99": float(np.percentile(ticks, 99)) if len(ticks) else None,
            "max": float(ticks.max()) if len(ticks) else None,
            "n": len(ticks),
        },
        "loop_cpu_pct_of_core_without": cpu_without,
        "loop_cpu_pct_of_core_with_clients": cpu_with,
        "loop_lag_ms_without_before": before,
        "loop_lag_ms_with_clients": with_clients,
        "loop_lag_ms_without_after": after,
        # Against the worse of the two runs without: drift on a shared machine is not
        # charged to the dashboard.
        "extra_p99_ms": with_clients["p99_ms"] - base_p99,
        "target_extra_p99_ms": TARGET_EXTRA_P99_MS,
        "target_met": with_clients["p99_ms"] - base_p99 <= TARGET_EXTRA_P99_MS,
    }
