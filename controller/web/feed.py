"""Builds what the dashboard streams (the fleet's state, map, plan and cells done, as JSON) and
holds each browser's bounded, drop-oldest queue of it.

The state is a snapshot taken every stream period and coalesced per client (a client that
fell behind gets only the newest one); fleet events go into a bounded deque per client that
drops its oldest entry when full and counts the loss.  Nothing here awaits: the event loop
only ever appends, and each client's writer task does the waiting.  The map, the plan and the
cells done are pulled by the page when the state says they changed (their versions and
counts), so a dropped message never loses them.
"""

from __future__ import annotations

import asyncio
import base64
import json
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.fleet.fleet import Fleet

#: Events a client may have waiting before the oldest is dropped.
QUEUE_LIMIT = 256


def dumps(obj: Any) -> str:
    """Compact JSON; anything JSON cannot carry (enums, paths) as its string."""
    return json.dumps(obj, default=str, separators=(",", ":"))


def sse(kind: str, data: str) -> bytes:
    """One Server-Sent Events message (``data`` is one line of JSON: no newline inside)."""
    return f"event: {kind}\ndata: {data}\n\n".encode()


class ClientFeed:
    """One browser's queue: the latest state (coalesced) and a bounded deque of events."""

    def __init__(self, limit: int = QUEUE_LIMIT) -> None:
        self.events: deque[bytes] = deque(maxlen=limit)
        self.state: bytes | None = None
        self.dropped = 0
        self.wake = asyncio.Event()

    def push_event(self, msg: bytes) -> None:
        if len(self.events) == self.events.maxlen:
            self.dropped += 1  # deque(maxlen) drops the oldest on append
        self.events.append(msg)
        self.wake.set()

    def push_state(self, msg: bytes) -> None:
        self.state = msg
        self.wake.set()

    def take(self) -> bytes:
        """Everything waiting, events first (they happened before the newest state)."""
        out = list(self.events)
        self.events.clear()
        if self.state is not None:
            out.append(self.state)
            self.state = None
        self.wake.clear()
        return b"".join(out)


@dataclass(frozen=True)
class Versions:
    """What identifies the fleet's map and the mission's plan: a change tells the page to
    fetch it again."""

    map: int
    plan: int


def versions(fleet: Fleet) -> Versions:
    m = fleet.mission
    grid = fleet.grid.grid
    occ = fleet.occupancy
    # Identities, not contents: a new map or plan is always a new object (set_map, plan_cells).
    map_v = hash((id(occ), id(grid), len(fleet.grid.nogo))) & 0x7FFFFFFF
    plan = None if m is None else getattr(m, "plan", None)
    return Versions(map_v, 0 if plan is None else id(plan) & 0x7FFFFFFF)


def state(fleet: Fleet, loop_lag: dict[str, float] | None = None) -> dict[str, Any]:
    """The live view: every robot, the mission's progress, the loop's health, the versions.

    ``loop_lag``: the lag probe's figures when the caller has them (they cost a percentile over
    the probe's window, most of a snapshot's time: the dashboard refreshes them now and then);
    None reads them now."""
    robots = []
    for u in fleet.units.values():
        latest = u.agent.supervisor.latest
        p = u.pose()
        robots.append(
            {
                "name": u.name,
                "state": u.state.value,
                "link": u.agent.supervisor.state.value,
                "battery_pct": None
                if latest is None or latest.battery_frac is None
                else round(100.0 * latest.battery_frac, 1),
                "recharging": u.agent.recharging,
                "pose": None if p is None else [round(p.x, 3), round(p.y, 3), round(p.theta, 3)],
                "pose_quality": u.tracker.quality.value,
                "confidence": round(u.tracker.confidence, 3),
                "enabled": u.enabled,
                "failed": u.failed,
                "cells_done": len(u.agent.cells_done),
                "cells_remaining": len(u.agent.remaining),
                "dock": list(u.spec.dock),
            }
        )
    m = fleet.mission
    mission = None
    if m is not None:
        prog = m.progress()
        mission = {
            k: prog.get(k)
            for k in (
                "name",
                "phase",
                "status",
                "cells_total",
                "cells_done",
                "fraction",
                "eta_s",
                "failures",
                "replans",
                "reason",
            )
        }
    v = versions(fleet)
    return {
        "t": round(fleet.clock.now(), 2),
        "wall": round(fleet.clock.wall(), 1),
        "robots": robots,
        "mission": mission,
        "running": fleet.mission_running(),
        "loop_lag": fleet.lag.stats() if loop_lag is None else loop_lag,
        "map_version": v.map,
        "plan_version": v.plan,
    }


def _b64(a: np.ndarray[Any, Any]) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.uint8).tobytes()).decode("ascii")


def map_view(fleet: Fleet) -> dict[str, Any]:
    """The occupancy map (row 0 at the bottom, as ROS keeps it) and the cleaning grid (row 0 at
    the top, as planner.grid keeps it), as base64 bytes for a canvas."""
    out: dict[str, Any] = {"version": versions(fleet).map, "occupancy": None, "grid": None}
    if fleet.occupancy is not None:
        occ, res, origin = fleet.occupancy
        # -1 (unknown) -> 255, 0 free, 100 occupied: one byte a pixel.
        out["occupancy"] = {
            "rows": int(occ.shape[0]),
            "cols": int(occ.shape[1]),
            "resolution": float(res),
            "origin": [float(origin[0]), float(origin[1]), float(origin[2])],
            "data": _b64(occ.astype(np.int16) & 0xFF),
        }
    g = fleet.grid.grid
    if g is not None:
        out["grid"] = {
            "rows": g.rows,
            "cols": g.cols,
            "cell_size": g.cell_size,
            "origin": list(g.origin),
            "free": _b64(g.free),
            "nogo": sorted([int(r), int(c)] for r, c in fleet.grid.nogo),
        }
    return out


def plan_view(fleet: Fleet) -> dict[str, Any]:
    """The running mission's plan: each robot's region and tour, as [row, col] cells."""
    m = fleet.mission
    plan = None if m is None else getattr(m, "plan", None)
    out: dict[str, Any] = {"version": versions(fleet).plan, "robots": []}
    if plan is None:
        return out
    for r in plan.robots:
        out["robots"].append(
            {
                "name": r.name,
                "region": [[int(a), int(b)] for a, b in r.region],
                "path": [[int(a), int(b)] for a, b in r.path],
                "time_s": round(float(r.time_s), 1),
            }
        )
    out["makespan_s"] = round(float(plan.makespan_s), 1)
    return out


def cells_view(fleet: Fleet, robot: str, start: int) -> dict[str, Any]:
    """The cells ``robot`` has done from index ``start`` on (its list only grows)."""
    if robot not in fleet.units:
        raise KeyError(f"robot must be one of {sorted(fleet.units)}, got {robot!r}")
    done = fleet.units[robot].agent.cells_done
    start = max(0, min(start, len(done)))
    return {
        "robot": robot,
        "from": start,
        "total": len(done),
        "cells": [[int(a), int(b)] for a, b in done[start:]],
    }


def event_message(event: dict[str, Any]) -> bytes:
    """A fleet event as the control socket sends it (``default=str`` for enums and the like)."""
    return sse("fleet", dumps(event))
