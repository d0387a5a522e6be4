"""`cleanfleet bench fleet`'s dashboard phase: two reader processes really get the stream while
the loop lag is probed, and the figures it reports are the ones it measured."""

from __future__ import annotations

import asyncio
from pathlib import Path

from controller.bench.dashboard import CLIENTS, TAIL_LEVELS, _duty_bound, dashboard_cost
from controller.bench.fleet import _probe
from controller.fleet.fleet import Fleet
from controller.fleet.options import RobotSpec
from controller.runtime.clock import LoopClock
from controller.runtime.store import Store


def test_the_dashboard_phase_streams_to_two_readers_and_reports_both_sides(tmp_path: Path) -> None:
    async def main() -> dict[str, object]:
        specs = [
            RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0)) for i in (1, 2, 3)
        ]
        fleet = Fleet(specs, Store(tmp_path / "state"), clock=LoopClock())
        try:
            return await dashboard_cost(fleet, 1.5, _probe, rounds=2)
        finally:
            await fleet.store.aclose()

    out = asyncio.run(main())
    assert out["clients_connected"] == CLIENTS
    per_client = out["per_client"]
    assert isinstance(per_client, list) and len(per_client) == 2 * CLIENTS
    # 1.5 s at one state message per 0.25 s, plus the hello: several messages each.
    assert all(c["messages"] >= 4 and c["bytes"] > 0 for c in per_client), per_client
    ticks = out["state_tick_ms"]
    assert isinstance(ticks, dict) and ticks["n"] >= 4
    withs, withouts = out["loop_lag_ms_with_clients"], out["loop_lag_ms_without"]
    assert isinstance(withs, list) and isinstance(withouts, list)
    assert len(withs) == 2 and len(withouts) == 3  # none, two, none, two, none
    around = [(withouts[i]["p99_ms"], withouts[i + 1]["p99_ms"]) for i in range(2)]
    extras = [w["p99_ms"] - (a + b) / 2 for w, (a, b) in zip(withs, around, strict=True)]
    assert out["extra_p99_ms_per_round"] == extras
    assert out["extra_p99_ms_vs_worse_neighbour_per_round"] == [
        w["p99_ms"] - max(a, b) for w, (a, b) in zip(withs, around, strict=True)
    ]
    assert out["extra_p99_ms"] == sum(extras) / 2  # the median of two
    spread = out["extra_p99_ms_spread"]
    assert isinstance(spread, dict)
    assert spread["min"] == min(extras) and spread["max"] == max(extras)
    # The dashboard's own time on the loop: its state messages and its writes to both readers.
    writes = out["write_ms"]
    assert isinstance(writes, dict) and writes["n"] >= 2 * ticks["n"] - 4
    per_s = out["dashboard_loop_ms_per_s"]
    assert isinstance(per_s, dict) and per_s["median"] is not None and 0 < per_s["median"] < 1000
    # The bound from the dashboard's share of the loop: read off the tails of the runs
    # without it, never below their p99.
    bounds = out["extra_p99_ms_bound_from_duty_per_round"]
    assert isinstance(bounds, list) and len(bounds) == 2
    assert all(b is None or b >= 0.0 for b in bounds), bounds


def test_the_duty_bound_reads_the_tail_at_99_plus_the_share() -> None:
    # Tails rising 1 ms per 0.1 percentile from a 5 ms (a) and a 7 ms (b) p99.
    a = {"p99_ms": 5.0, "tail_ms": [5.0 + 10.0 * (q - 99.0) for q in TAIL_LEVELS]}
    b = {"p99_ms": 7.0, "tail_ms": [7.0 + 10.0 * (q - 99.0) for q in TAIL_LEVELS]}
    assert _duty_bound(0.0, a, b) == 0.0
    assert abs((_duty_bound(0.0025, a, b) or 0.0) - 2.5) < 1e-9  # p99.25: 2.5 ms above p99
    assert _duty_bound(0.02, a, b) is None  # past the last level kept
    assert _duty_bound(0.001, {"p99_ms": 5.0}, b) is None  # a probe that kept no tail
    # No sample waits longer than one block: 0.5 ms blocks move p99 by 0.5 ms at most.
    assert _duty_bound(0.0025, a, b, block_ms=0.5) == 0.5
