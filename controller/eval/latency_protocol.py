"""Measures a fleet's localization error on virtual time with a real-time run's latencies injected.

The protocol behind docs/benchmarks.md §7: a fleet is given a world's floor plan, relocalizes
on its docks and drives survey passes over every cell (tours along walls and machines, turns
on the spot: the motion a cleaning mission has), while :class:`~controller.fleet.latency.
LatencyInjection` holds back its laser's bytes, its Create's frames and its matches' answers.
The figure is each robot's *present* pose against the world's truth, sampled on a fixed
period -- what the mission steers by, so an answer applied to a pose that has moved on since
shows here, where scoring matched poses at their own scans' stamps would hide it.  Everything
is seeded: a setting replays to the same numbers, whatever the machine's load.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.app.commands import start_mission
from controller.eval.fleet_arms import fleet_options, floor_plan
from controller.eval.fleet_on_sim import fleet_on_sim
from controller.fleet.latency import LatencyInjection
from controller.runtime.clock import Clock, run_virtual
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import load_world

#: Seconds of simulated time between two samples of the present pose against the truth.
SAMPLE_S = 0.5


@dataclass
class PoseErrors:
    """Each robot's present-pose error against the truth, once every ``period_s``, from the
    moment its tracker first vouched for its pose (before that it is only assumed)."""

    sim: SimWorld
    units: list[Any]
    period_s: float = SAMPLE_S
    errors: dict[str, list[float]] = field(default_factory=dict)
    heading: dict[str, list[float]] = field(default_factory=dict)

    def sample(self) -> None:
        truth = {r.name: b for r, b in zip(self.sim.robots, self.sim.bodies, strict=True)}
        for u in self.units:
            body = truth.get(u.name)
            est = u.pose()
            if body is None or est is None:
                continue
            if u.tracker.stats.matched == 0 and u.name not in self.errors:
                continue
            self.errors.setdefault(u.name, []).append(math.hypot(est.x - body.x, est.y - body.y))
            turn = (est.theta - body.theta + math.pi) % (2.0 * math.pi) - math.pi
            self.heading.setdefault(u.name, []).append(abs(turn))

    async def run(self, clock: Clock) -> None:
        while True:
            self.sample()
            await clock.sleep(self.period_s)

    def report(self) -> dict[str, dict[str, float | int | None]]:
        out: dict[str, dict[str, float | int | None]] = {}
        for u in self.units:
            e = np.asarray(self.errors.get(u.name, []), dtype=np.float64)
            h = np.asarray(self.heading.get(u.name, []), dtype=np.float64)
            out[u.name] = {
                "samples": int(e.size),
                "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else None,
                "max_m": float(e.max()) if e.size else None,
                "heading_rmse_deg": float(np.degrees(np.sqrt(np.mean(h**2)))) if h.size else None,
                "matched": int(u.tracker.stats.matched),
                "skipped_busy": int(u.tracker.stats.skipped_busy),
                "waited_odometry": int(getattr(u.tracker.stats, "waited_odometry", 0)),
                # What the unit learnt its scans' stamps lag the odometry by, and from how
                # many pairs of matches (absent in a fleet that does not learn it).
                "scan_lag_s": _lag(u),
                "scan_lag_pairs": _lag_pairs(u),
                "scan_lag_estimate_s": _lag_estimate(u),
            }
        return out


def _lag(u: Any) -> float | None:
    lag = getattr(u, "scan_lag", None)
    return None if lag is None else float(lag.lag_s)


def _lag_estimate(u: Any) -> float | None:
    lag = getattr(u, "scan_lag", None)
    return None if lag is None or lag.estimate_s is None else float(lag.estimate_s)


def _lag_pairs(u: Any) -> int | None:
    lag = getattr(u, "scan_lag", None)
    return None if lag is None else int(lag.stats.pairs)


def run_latency_mission(
    world: str | Path,
    injection: LatencyInjection | None,
    *,
    robots: int = 3,
    seed: int = 1,
    passes: int = 1,
    max_s: float = 1800.0,
    explore: bool = False,
) -> dict[str, Any]:
    """One survey mission on ``world``'s floor plan with ``injection`` (with ``explore`` the
    first robot maps the floor by SLAM first, as ``cleanfleet sim`` does); the pose errors,
    the mission's end and the wall time.  ``max_s`` bounds the simulated time."""
    w, settings = load_world(world)
    sim = SimWorld(w, robots, seed=seed, dirt=settings)
    # The experiment's options for cleanfleet's arm; survey passes back to back (the dirt a
    # pass reads does not matter here, the driving does).
    options = replace(
        fleet_options(str(world), seed, "default"), survey_passes=passes, survey_interval_s=0.0
    )
    t0 = time.perf_counter()

    async def main() -> dict[str, Any]:
        from controller.fleet.fleet_map import save_map, set_map

        with tempfile.TemporaryDirectory(prefix="cleanfleet-latency-") as tmp:
            async with fleet_on_sim(sim, Path(tmp) / "state", options, latency=injection) as h:
                fleet = h.fleet
                if not explore:
                    set_map(fleet, *floor_plan(sim))
                    await save_map(fleet, None)
                audit = PoseErrors(sim, list(fleet.units.values()))
                auditor = asyncio.create_task(audit.run(fleet.clock))
                start_mission(fleet, ("survey", "dock"))
                try:
                    summary: dict[str, Any] = await asyncio.wait_for(fleet.wait_mission(), max_s)
                except TimeoutError:
                    summary = {"status": "timeout", "coverage": None}
                finally:
                    auditor.cancel()
                return {
                    "status": summary["status"],
                    "coverage": summary.get("coverage"),
                    "sim_s": sim.time,
                    "robots": audit.report(),
                }

    try:
        out = run_virtual(main)
    finally:
        sim.close()
    rmses = [r["rmse_m"] for r in out["robots"].values() if r["rmse_m"] is not None]
    out["worst_rmse_m"] = max(rmses) if rmses else None
    out["wall_s"] = time.perf_counter() - t0
    return out
