"""One mission over a fleet: its phases — survey, plan, clean, dock — run in order.

* **survey** (:mod:`~controller.mission.survey`, :mod:`~controller.mission.explore`) — without a stored map the first robot maps the world (SLAM while exploring
  frontiers) and the map is saved to the store; every robot then tracks its pose on it from
  its dock.  The fleet splits the floor (the planner on a flat dirt map) and each robot drives
  its share ``survey_passes`` times, back and forth, with the vacuum on: every visit of a cell
  is a dirt reading (packet 15 summed over the visit) in the store.
* **plan** (:mod:`~controller.mission.plan`) — the dirt model is rebuilt from the store (so a restarted controller keeps what
  the fleet learned), its expected dirt at the cleaning time goes to ``planner.plan`` in a
  worker process (:mod:`controller.runtime.planwork`: the event loop keeps its rhythm; the stall is
  measured and reported).
* **clean** (:mod:`~controller.mission.clean`) — every robot drives its tour with dwell.  When a robot fails (fault, e-stop,
  crash, a link that stays dead), the others stop and what is left is re-planned among the
  survivors with ``planner.plan_remaining``; cells skipped because the way was blocked are
  swept up in further rounds, so the mission covers every reachable cell.
* **dock** (:mod:`~controller.mission.dock`) — each robot drives to the cell in front of its dock, then Seek Dock; on the dock
  it goes Passive and charges.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from controller.fleet.events import FleetEvent
from controller.mission.clean import clean
from controller.mission.context import MissionContext, MissionStatus, Phase, log
from controller.mission.dock import dock
from controller.mission.plan import make_plan
from controller.mission.survey import survey
from controller.runtime.clock import on_virtual_time
from controller.runtime.planwork import warm_up


class Mission(MissionContext):
    """One run of some of the phases; :meth:`progress` is the live view, :meth:`summary` the end.

    Each phase is a function of the mission's state (:class:`MissionContext`), in its own module.
    """

    async def run(self) -> dict[str, Any]:
        f = self.fleet
        self.started_t = f.clock.now()
        self.mission_id = await f.store.start_mission(
            f.clock.wall(), {"phases": list(self.phases), "robots": sorted(f.units)}
        )
        for u in f.units.values():
            u.agent.mission_id = self.mission_id
        # The planner's worker process starts now, on a thread, not inside the first plan
        # (on virtual time plans run on a thread: no worker to start).
        warming = asyncio.create_task(
            asyncio.to_thread(warm_up) if not on_virtual_time() else asyncio.sleep(0),
            name="plan-worker-warm-up",
        )
        self.enter(Phase.CONNECTING)
        for name in await f.wait_connected():
            self.fail(f.units[name], "never connected")
        for u in f.active_units():
            u.battery_start = u.battery_frac()
        try:
            with contextlib.suppress(Exception):  # off_loop falls back to a thread anyway
                await warming
            if "survey" in self.phases:
                await survey(self)
            if "plan" in self.phases:
                await make_plan(self)
            if "clean" in self.phases:
                await clean(self)
            if "dock" in self.phases:
                await dock(self)
            self.status = MissionStatus.DONE
        except asyncio.CancelledError:
            self.status = MissionStatus.CANCELLED
            raise
        except Exception as exc:
            self.status = MissionStatus.FAILED
            log.exception("mission_failed", mission=self.name)
            f.publish(
                {"event": FleetEvent.MISSION_FAILED, "mission": self.name, "error": repr(exc)}
            )
            raise
        finally:
            self.ended_t = f.clock.now()
            self.enter(Phase.FINISHED)
            assert self.mission_id is not None
            with contextlib.suppress(Exception):
                f.store.end_mission(self.mission_id, f.clock.wall(), self.status)
            f.publish(
                {"event": FleetEvent.MISSION_END, "mission": self.name, "status": self.status}
            )
        return self.summary()
