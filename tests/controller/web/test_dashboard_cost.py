"""`cleanfleet bench fleet`'s dashboard phase: two reader processes really get the stream while
the loop lag is probed, and the figures it reports are the ones it measured."""

from __future__ import annotations

import asyncio
from pathlib import Path

from controller.bench.dashboard import CLIENTS, dashboard_cost
from controller.fleet.fleet import Fleet
from controller.fleet.options import RobotSpec
from controller.runtime.clock import LoopClock
from controller.runtime.lagprobe import LagProbe
from controller.runtime.store import Store


async def _probe(seconds: float) -> dict[str, float]:
    probe = LagProbe(interval=0.005)
    probe.start()
    await asyncio.sleep(seconds)
    await probe.stop()
    return probe.stats()


def test_the_dashboard_phase_streams_to_two_readers_and_reports_both_sides(tmp_path: Path) -> None:
    async def main() -> dict[str, object]:
        specs = [
            RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0)) for i in (1, 2, 3)
        ]
        fleet = Fleet(specs, Store(tmp_path / "state"), clock=LoopClock())
        try:
            return await dashboard_cost(fleet, 1.5, _probe)
        finally:
            await fleet.store.aclose()

    out = asyncio.run(main())
    assert out["clients_connected"] == CLIENTS
    per_client = out["per_client"]
    assert isinstance(per_client, list) and len(per_client) == CLIENTS
    # 1.5 s at one state message per 0.25 s, plus the hello: several messages each.
    assert all(c["messages"] >= 4 and c["bytes"] > 0 for c in per_client), per_client
    ticks = out["state_tick_ms"]
    assert isinstance(ticks, dict) and ticks["n"] >= 4
    lag = out["loop_lag_ms_with_clients"]
    assert isinstance(lag, dict)
    base = out["loop_lag_ms_without_before"], out["loop_lag_ms_without_after"]
    assert out["extra_p99_ms"] == lag["p99_ms"] - max(b["p99_ms"] for b in base)  # type: ignore[index]
