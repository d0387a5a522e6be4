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
from controller.robot.dirtdetect import after_pass
from controller.runtime.lagprobe import LagProbe
from controller.web.progress import PhaseMeter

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
    dirt: int


def versions(fleet: Fleet) -> Versions:
    m = fleet.mission
    grid = fleet.grid.grid
    occ = fleet.occupancy
    # Identities, not contents: a new map or plan is always a new object (set_map, plan_cells).
    zones = (fleet.config_keepout, fleet.operator_keepout)
    map_v = hash((id(occ), id(grid), len(fleet.grid.nogo), zones)) & 0x7FFFFFFF
    plan = None if m is None else getattr(m, "plan", None)
    expected = None if m is None else m.expected
    # The dirt left changes with every cell done: the page pulls it at its own pace.
    dirt_v = 0 if expected is None else hash((id(expected), len(m.done))) & 0x7FFFFFFF
    return Versions(map_v, 0 if plan is None else id(plan) & 0x7FFFFFFF, dirt_v)


def state(
    fleet: Fleet, loop_lag: dict[str, float] | None = None, meter: PhaseMeter | None = None
) -> dict[str, Any]:
    """The live view: every robot, the mission's progress, the loop's health, the versions.

    ``loop_lag``: the lag probe's figures when the caller has them (they cost a percentile over
    the probe's window, most of a snapshot's time: the dashboard refreshes them now and then);
    None reads them now.  ``meter``: the phase's own progress (the dashboard keeps one, since
    it remembers where a phase began); None measures with a fresh one."""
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
        "phase_progress": (meter or PhaseMeter(fleet)).measure().as_dict(),
        "map_version": v.map,
        "plan_version": v.plan,
        "dirt_version": v.dirt,
    }


def lag_figures(probe: LagProbe) -> dict[str, float]:
    """The probe's :meth:`~controller.runtime.lagprobe.LagProbe.stats`, the same figures (its
    percentiles by linear interpolation), from one partial sort: a third of the time of two
    full percentiles over its 2000 samples, which the state message carries."""
    if not probe.samples:
        return probe.stats()
    a = np.array(probe.samples, dtype=np.float64)
    n = len(a)
    ranks = [(n - 1) * q for q in (0.50, 0.99)]
    idx = sorted({k for r in ranks for k in (int(r), min(int(r) + 1, n - 1))})
    part = np.partition(a, idx)
    p50, p99 = (
        float(part[int(r)] + (part[min(int(r) + 1, n - 1)] - part[int(r)]) * (r - int(r)))
        for r in ranks
    )
    return {
        "p50_ms": 1000.0 * p50,
        "p99_ms": 1000.0 * p99,
        "max_ms": 1000.0 * probe.max_lag,
        "n": n,
    }


def _b64(a: np.ndarray[Any, Any]) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.uint8).tobytes()).decode("ascii")


def map_view(fleet: Fleet) -> dict[str, Any]:
    """The occupancy map (row 0 at the bottom, as ROS keeps it) and the cleaning grid (row 0 at
    the top, as planner.grid keeps it), as base64 bytes for a canvas."""
    out: dict[str, Any] = {
        "version": versions(fleet).map,
        "occupancy": None,
        "grid": None,
        # The no-go zones as drawn (x0, y0, x1, y1 in map metres): the config's are the
        # site's, the operator's are the ones the page may replace (the `keepout` command).
        "keepout": {
            "config": [list(z) for z in fleet.config_keepout],
            "operator": [list(z) for z in fleet.operator_keepout],
        },
    }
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


#: The dirt layers' darkest shade: this percentile of the dirty floor's cells, and above.
TOP_PERCENTILE = 98.0


def _cells_b64(values: np.ndarray[Any, Any], free: np.ndarray[Any, Any], top: float) -> str:
    """Dirt per cell as one byte (0..254 of ``top``; 255: not floor), for a canvas."""
    scaled = np.clip(np.nan_to_num(values, nan=0.0) / top * 254.0, 0.0, 254.0) if top > 0 else 0.0
    out = np.where(free, np.rint(scaled), 255.0)
    return _b64(out.astype(np.uint8))


CountsBase = dict[str, dict[tuple[int, int], float]]


def counts_now(fleet: Fleet) -> CountsBase:
    """Each robot's dirt counts per cell so far (their lifetime sums): taken when a clean
    begins, so the dirt left counts only that clean's passes."""
    return {n: dict(u.agent.clean_counts) for n, u in fleet.units.items()}


def dirt_view(fleet: Fleet, base: CountsBase | None = None) -> dict[str, Any]:
    """The running mission's dirt map: ``expected`` (what the plan was made for, in the
    Create's dirt units per cell) and ``left`` (the same after the passes so far: each cell
    the mission has done is the dirt detect rule's belief after its passes,
    controller/robot/dirtdetect.py, from the counts the robots read there since ``base``,
    :func:`counts_now` when the clean began; the others as expected).  One byte a cell on a scale shared by both (254 at ``max`` and above), row 0
    at the top as the grid."""
    m = fleet.mission
    g = fleet.grid.grid
    out: dict[str, Any] = {"version": versions(fleet).dirt, "expected": None, "left": None}
    if m is None or m.expected is None or g is None or m.expected.shape != (g.rows, g.cols):
        return out
    expected = np.asarray(m.expected, dtype=np.float64)
    left = expected.copy()
    opts = fleet.options.dirt_detect
    counts: dict[tuple[int, int], float] = {}
    for name, u in fleet.units.items():
        had = (base or {}).get(name, {})
        for cell, n in u.agent.clean_counts.items():
            counts[cell] = counts.get(cell, 0.0) + max(0.0, n - had.get(cell, 0.0))
    for r, c in m.done:
        if 0 <= r < g.rows and 0 <= c < g.cols:
            before = float(expected[r, c])
            if np.isfinite(before) and before >= 0:
                left[r, c] = after_pass(before, counts.get((r, c), 0.0), opts)
    free = g.free
    # One scale for both layers (a pass that read more than the model expected leaves a
    # belief above the expectation), topped at the 98th percentile of the dirty floor: one
    # cell of 30 would leave the rest of the floor white.
    both = np.fmax(expected, left)[free]
    both = both[np.isfinite(both) & (both > 0)]
    top = float(np.percentile(both, TOP_PERCENTILE)) if both.size else 0.0
    out.update(
        rows=g.rows,
        cols=g.cols,
        max=round(top, 3),
        total_expected=round(float(np.nansum(np.where(free, expected, 0.0))), 1),
        total_left=round(float(np.nansum(np.where(free, left, 0.0))), 1),
        expected=_cells_b64(expected, free, top),
        left=_cells_b64(left, free, top),
    )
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
