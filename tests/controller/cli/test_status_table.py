"""`cleanfleet status` speaks to people (a table; `--json` for scripts) and the console's live
events carry local wall-clock time, not the loop's monotonic seconds."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import math
from pathlib import Path
from typing import Any

from controller.cli.console import format_event
from controller.cli.oneshot import status_table
from controller.fleet.fleet import Fleet
from controller.fleet.options import RobotSpec
from controller.runtime.clock import LoopClock
from controller.runtime.store import Store


def _real_status(tmp: Path) -> dict[str, Any]:
    """A fleet's own status reply, through JSON as the socket sends it."""

    async def main() -> dict[str, Any]:
        specs = [RobotSpec(n, "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0)) for n in ("r1", "r2")]
        fleet = Fleet(specs, Store(tmp / "state"), clock=LoopClock())
        try:
            return dict(json.loads(json.dumps(fleet.status(), default=str)))
        finally:
            await fleet.store.aclose()

    return asyncio.run(main())


def test_status_is_a_table_of_robots_then_the_fleet(tmp_path: Path) -> None:
    st = _real_status(tmp_path)
    out = status_table(st).splitlines()
    assert out[0].split()[:4] == ["robot", "state", "battery", "link"]
    assert out[1].split()[:2] == ["r1", "connecting"] and out[2].split()[:2] == ["r2", "connecting"]
    assert "mission: none yet" in out and "map: none (survey first)" in out
    assert any(line.startswith("store: ok") for line in out)
    assert len(out) < 10  # against 159 lines of JSON for three robots before

    st["robots"][0].update(
        state="clean", battery_frac=0.834, pose=[1.5, 2.25, math.pi / 2], cells_done=40,
        cells_remaining=12, pose_quality="tracking", confidence=0.91,
    )  # fmt: skip
    st["robots"][1].update(failed="stuck at (3, 4)")
    st["mission"] = {"name": "mission-2", "phase": "clean", "status": "running",
                     "cells_done": 40, "cells_total": 90, "eta_s": 125.4, "failures": {}}  # fmt: skip
    out = status_table(st).splitlines()
    r1 = out[1]
    assert "clean" in r1 and "83 %" in r1 and "1.50" in r1 and "90°" in r1
    assert "40 / 12" in r1 and "tracking 91 %" in r1
    assert "given up" in out[2] and "  r2: given up: stuck at (3, 4)" in out
    assert "mission mission-2: clean (running), 40/90 cells, ~125 s to go" in out


def test_console_events_carry_local_time_not_the_loop_clock() -> None:
    at = dt.datetime(2026, 5, 4, 13, 7, 9, 250_000)
    line = format_event({"t": 3863.376, "event": "state", "robot": "r1", "state": "estop"}, at)
    assert line == "13:07:09.250 * state r1 state=estop"
    assert "3863" not in line
