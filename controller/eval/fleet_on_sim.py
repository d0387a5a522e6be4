"""Runs a Fleet on an in-process SimWorld's memory links in virtual time, as the harness of
the experiment and the tests."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from controller.runtime.clock import LoopClock
from controller.sim.inprocess import SimWorld
from oi.link import Link

if TYPE_CHECKING:
    from controller.fleet.fleet import Fleet
    from controller.fleet.latency import LatencyInjection
    from controller.fleet.options import FleetOptions


@dataclass
class Harness:
    """A running fleet on a simulated world: the world, the fleet, its clock, and the
    host-side OI link of each robot by URL (wrapped, when the caller wrapped them)."""

    sim: SimWorld
    fleet: Fleet
    clock: LoopClock
    links: dict[str, Link] = field(default_factory=dict)


@contextlib.asynccontextmanager
async def fleet_on_sim(
    sim: SimWorld,
    state_dir: Path,
    options: FleetOptions,
    *,
    on_tick: Callable[[SimWorld], None] | None = None,
    nights: np.random.Generator | None = None,
    wrap_oi: Callable[[str, Link], Link] | None = None,
    latency: LatencyInjection | None = None,
) -> AsyncIterator[Harness]:
    """A Fleet on ``sim``'s in-memory links, running, on the loop's (virtual) clock.

    Calendar time is virtual time (plus the nights skipped): a clean started at the survey's
    calendar end plus the deposit's age sees the dirt model's own time line, and a second run
    started later (``run_virtual(start=...)``) continues the first one's history, as a real
    restart does.  With ``nights`` the fleet's waits for dirt are skipped: the world's dirt
    falls for that long (drawn from ``nights``) and calendar time jumps, as ``cleanfleet sim``
    does.  ``on_tick`` runs after every world tick; ``wrap_oi`` wraps each robot's host-side
    OI link (a test's faulty link).  ``latency`` delays what each robot's OI and laser links
    deliver and each tracking match's answer, as a real-time run's scheduling does
    (:mod:`controller.fleet.latency`; off by default, so a seed replays as before).  On the way out the fleet is shut down, the world stopped
    and the store closed; the caller closes ``sim``."""
    from controller.fleet.fleet import Fleet
    from controller.fleet.links import memory_openers
    from controller.fleet.options import RobotSpec
    from controller.runtime.store import Store

    clock = LoopClock(wall_offset=0.0)
    oi = {f"memory://{r.name}/oi": r.oi for r in sim.robots}
    if wrap_oi is not None:
        oi = {k: wrap_oi(k, v) for k, v in oi.items()}
    laser: dict[str, Link] = {f"memory://{r.name}/laser": r.laser for r in sim.robots}
    if latency is not None and latency.active:
        from controller.fleet.latency import DelayedLink

        oi = {k: DelayedLink(v, clock, latency.draws("odom", k)) for k, v in oi.items()}
        laser = {k: DelayedLink(v, clock, latency.draws("scan", k)) for k, v in laser.items()}
    open_oi, open_laser = memory_openers(oi, laser)
    specs = [
        RobotSpec(r.name, f"memory://{r.name}/oi", f"memory://{r.name}/laser",
                  r.dock_pose or (0.0, 0.0, 0.0))
        for r in sim.robots
    ]  # fmt: skip
    store = Store(state_dir)
    fleet = Fleet(
        specs, store, clock=clock, options=options, oi_opener=open_oi, laser_opener=open_laser
    )
    if latency is not None and latency.active:
        for u in fleet.units.values():
            u.tracker.answer_delay = latency.answer_delay(clock, u.name)
    if nights is not None:
        rng = nights  # bound here: mypy keeps the Optional on ``nights`` inside the closure

        async def night(seconds: float) -> None:
            sim.world.dirt.deposit(seconds, rng)
            clock.skip_wall(seconds)

        fleet.skip_time = night
    world_task = asyncio.create_task(sim.run(clock, on_tick=on_tick))
    fleet_task = asyncio.create_task(fleet.run())
    try:
        await fleet.started()
        yield Harness(sim, fleet, clock, oi)
    finally:
        await fleet.shutdown()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(fleet_task, 5.0)
        world_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await world_task
        await store.aclose()
