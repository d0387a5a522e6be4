"""Runs one mission over a fleet, its phases — survey, plan, clean, dock — in order.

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
from controller.mission.resume import find_resume
from controller.mission.survey import survey
from controller.robot.state import Event, State
from controller.runtime.clock import on_virtual_time
from controller.runtime.planwork import warm_up
from controller.runtime.storehealth import StoreHealth


class Mission(MissionContext):
    """One run of some of the phases; :meth:`progress` is the live view, :meth:`summary` the end.

    Each phase is a function of the mission's state (:class:`MissionContext`), in its own module.
    """

    async def run(self) -> dict[str, Any]:
        f = self.fleet
        self.started_t = f.clock.now()
        # A clean a crash interrupted is resumed: only the cells not recorded cleaned since.
        self.resume = await find_resume(f.store, self.phases, f.clock.wall())
        config: dict[str, Any] = {"phases": list(self.phases), "robots": sorted(f.units)}
        if self.resume is not None:
            config.update(self.resume.to_json())
        self.mission_id = await f.store.start_mission(f.clock.wall(), config)
        for u in f.units.values():
            u.agent.mission_id = self.mission_id
        me = asyncio.current_task()
        watch = _StoreWatch(self, me)
        f.store.add_error_listener(watch.on_error)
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
            if watch.tripped is None or me is None or me.uncancel() > 0:
                self.status = MissionStatus.CANCELLED
                raise
            # Our own cancel, because the store failed: stop the robots, end FAILED.
            self.status = MissionStatus.FAILED
            self.reason = watch.tripped
            stop_moving_robots(self)
            log.error("mission_store_failed", mission=self.name, reason=self.reason)
            f.publish(
                {"event": FleetEvent.MISSION_FAILED, "mission": self.name, "error": self.reason}
            )
        except Exception as exc:
            self.status = MissionStatus.FAILED
            self.reason = repr(exc)
            log.exception("mission_failed", mission=self.name)
            f.publish(
                {"event": FleetEvent.MISSION_FAILED, "mission": self.name, "error": repr(exc)}
            )
            raise
        finally:
            f.store.remove_error_listener(watch.on_error)
            self.ended_t = f.clock.now()
            self.enter(Phase.FINISHED)
            assert self.mission_id is not None
            with contextlib.suppress(Exception):
                f.store.end_mission(self.mission_id, f.clock.wall(), self.status)
            f.publish(
                {"event": FleetEvent.MISSION_END, "mission": self.name, "status": self.status}
            )
        return self.summary()


def stop_moving_robots(m: MissionContext) -> None:
    """Stop every robot that drives a task (Drive 0, brushes off: the state table's STOP);
    one already docking goes on home, one charging stays."""
    for u in m.fleet.units.values():
        if u.state in (State.SURVEY, State.CLEAN, State.PAUSED):
            u.agent.command(Event.STOP)


class _StoreWatch:
    """Trips the mission when the store keeps failing (:class:`StoreLimits`): the store's
    listener runs on its writer thread, the check and the cancel on the mission's loop."""

    def __init__(self, m: MissionContext, task: asyncio.Task[Any] | None) -> None:
        self.m = m
        self.task = task
        self.loop = asyncio.get_running_loop()
        self.at_start: StoreHealth = m.fleet.store.health()
        self.tripped: str | None = None

    def on_error(self, health: StoreHealth) -> None:
        with contextlib.suppress(RuntimeError):  # the loop closed: nothing left to stop
            self.loop.call_soon_threadsafe(self._check, health)

    def _check(self, health: StoreHealth) -> None:
        if self.tripped is not None or not self.m.store_limits.exceeded(health, self.at_start):
            return
        self.tripped = (
            f"store failed: writes refused for {health.failing_for_s:.0f} s "
            f"({health.consecutive_failed_batches} batches), {health.rows_held} rows held in memory, "
            f"{health.rows_dropped - self.at_start.rows_dropped} dropped "
            f"(last error: {health.last_error})"
        )
        # Stop at once (the cancel lands at the mission's next await), then end the mission.
        stop_moving_robots(self.m)
        if self.task is not None and not self.task.done():
            self.task.cancel()
