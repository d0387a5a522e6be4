"""The fleet coordinator — N robot units in one asyncio process, one mission at a time.

A :class:`Fleet` owns, per robot, a :class:`~controller.fleet.unit.RobotUnit`: the robot's
:class:`~controller.robot.agent.RobotAgent` (OI link, safety, state table, motion), its laser
(:class:`~controller.lidar.link.LaserClient`, restarted with back-off when it stalls) and its
pose tracker (:mod:`controller.fleet.pose`).  All units run in one ``asyncio.TaskGroup``
inside :meth:`Fleet.run`; every unit's tasks contain their own failures, so a crash is
reported as a robot event and never takes the fleet down.

The mission itself — survey, plan, clean, dock — lives in :mod:`controller.mission`; the
fleet gives it the robots, the shared cell reservations, the store, the map and a publish
hook, and runs it as one task (:meth:`Fleet.run_mission`) without knowing what it is.  The
control socket's commands are :mod:`controller.app.commands`; :meth:`Fleet.shutdown` is the
safe exit (Drive 0, then Start so the robots can charge, then Stop; the store flushed).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable, Coroutine, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import structlog

from controller.fleet.events import FleetEvent, jsonable
from controller.fleet.gridref import GridRef
from controller.fleet.links import LaserOpener, default_laser_opener
from controller.fleet.options import BODY_GAP_M, FleetOptions, RobotSpec
from controller.fleet.pose import pose_array
from controller.fleet.relocalize import LocalizerAdapter as _LocalizerAdapter
from controller.fleet.unit import POSE_KEY, RobotUnit
from controller.localization.localizer import Localizer
from controller.motion.reservations import CellReservations, clearance_offsets
from controller.robot.agent import RobotAgent
from controller.robot.state import State
from controller.robot.supervisor import Opener, _default_opener
from controller.runtime.clock import Clock, LoopClock
from controller.runtime.heap import frozen_heap
from controller.runtime.lagprobe import LagProbe
from controller.runtime.store import Store
from oi.odometry import Pose2D

log = structlog.get_logger("cleanfleet.fleet")

F64 = npt.NDArray[np.float64]
Publish = Callable[[dict[str, Any]], None]

#: Clock seconds between two saves of the robots' poses in the store: a crash loses at most
#: this much of where they were (their relocalization on restart searches from there).
POSE_PERSIST_EVERY_S = 5.0


class MissionRun(Protocol):
    """What the fleet needs of a mission it runs (:class:`controller.mission.mission.Mission`)."""

    @property
    def name(self) -> str: ...

    def run(self) -> Coroutine[Any, Any, dict[str, Any]]: ...

    def progress(self) -> dict[str, Any]: ...


class Fleet:
    """N robots, one map, one store, one mission at a time."""

    def __init__(
        self,
        robots: Sequence[RobotSpec],
        store: Store,
        *,
        clock: Clock | None = None,
        options: FleetOptions | None = None,
        oi_opener: Opener = _default_opener,
        laser_opener: LaserOpener = default_laser_opener,
        publish: Publish | None = None,
    ) -> None:
        names = [r.name for r in robots]
        if not names:
            raise ValueError("robots must name at least one robot")
        if len(set(names)) != len(names):
            raise ValueError(f"robot names must be unique, got {names}")
        self.clock: Clock = clock if clock is not None else LoopClock()
        self.options = options if options is not None else FleetOptions()
        # No-go zones: the config's (in the options it came with) and the operator's, added
        # at run time and kept in the store (controller.fleet.keepout).
        self.config_keepout = self.options.keepout
        self.operator_keepout: tuple[tuple[float, float, float, float], ...] = ()
        self.store = store
        self.oi_opener = oi_opener
        self.laser_opener = laser_opener
        self._publish = publish
        # Cells closer than two bodies and a gap count as one for reservations: with cells
        # smaller than a robot, side-by-side cells would let two robots touch.
        spread = clearance_offsets(
            self.options.cell_size_m, 2.0 * self.options.robot_radius_m + BODY_GAP_M
        )
        self.reservations = CellReservations(spread)
        self.grid = GridRef()
        self.occupancy: tuple[npt.NDArray[np.int8], float, tuple[float, float, float]] | None = None
        self.executor = ThreadPoolExecutor(
            max_workers=self.options.localization_workers, thread_name_prefix="localize"
        )
        self.units: dict[str, RobotUnit] = {}
        for spec in robots:
            self.units[spec.name] = RobotUnit(spec, self)
        self.lag = LagProbe(interval=0.005)
        self.mission: Any = None  # the mission run last (controller.mission.mission.Mission)
        self._mission_task: asyncio.Task[Any] | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._running = asyncio.Event()
        self._stop = asyncio.Event()
        self.events: list[dict[str, Any]] = []
        #: In a simulation, lets ``seconds`` of dirt fall at once and moves the clock's
        #: calendar time on (the night between survey and clean); None on real robots,
        #: where the fleet waits those seconds on its docks.
        self.skip_time: Callable[[float], Awaitable[None]] | None = None

    # -- events ---------------------------------------------------------------------------
    def publish(self, event: dict[str, Any]) -> None:
        event = {"t": round(self.clock.now(), 3), **event}
        self.events.append(event)
        if len(self.events) > 10_000:
            del self.events[:5000]
        if self._publish is not None:
            try:
                self._publish(event)
            except Exception:
                log.exception("publish_failed")

    def on_agent_report(self, agent: RobotAgent, what: str, detail: dict[str, Any]) -> None:
        unit = self.units.get(agent.name)
        if unit is not None:
            unit.timeline.append((self.clock.now(), agent.state.value))
            if what == "pose_lost" and self.occupancy is not None:
                # The encoders could not bridge a link gap (a reboot): search the map, seeded
                # by the last pose the fleet had, before the robot's cells count again.
                unit.request_relocalization(seed=unit.pose())
        self.publish(
            {"event": FleetEvent.ROBOT, "robot": agent.name, "what": what, **jsonable(detail)}
        )

    def spawn(self, coro: Awaitable[Any], name: str) -> None:
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("task_failed", task=task.get_name(), error=repr(task.exception()))

    # -- running --------------------------------------------------------------------------
    async def run(self) -> None:
        """Run every robot until :meth:`shutdown`; robots' crashes are contained."""
        self.lag.start()
        try:
            # The start-up heap out of the GC's full passes while the fleet runs
            # (controller.runtime.heap): a pass over it stopped the loop for 30-50 ms.
            with frozen_heap():
                await self._run_units()
        finally:
            await self.lag.stop()

    async def _run_units(self) -> None:
        try:
            async with asyncio.TaskGroup() as tg:
                for unit in self.units.values():
                    tg.create_task(unit.run(), name=f"unit:{unit.name}")
                tg.create_task(self._watch_states(), name="fleet:states")
                self._running.set()
                await self._stop.wait()
                raise _Stopped
        except* _Stopped:
            pass

    async def started(self) -> None:
        await self._running.wait()

    async def _watch_states(self) -> None:
        """One event per robot state change (the timelines and the console feed on it)."""
        last: dict[str, str] = {}
        persisted = self.clock.now()
        while True:
            now = self.clock.now()
            if now - persisted >= POSE_PERSIST_EVERY_S:
                persisted = now
                self.persist_poses()
            for unit in self.units.values():
                unit.sample_battery(now)
                s = unit.state.value
                if last.get(unit.name) != s:
                    last[unit.name] = s
                    unit.timeline.append((now, s))
                    self.publish({"event": FleetEvent.STATE, "robot": unit.name, "state": s})
            await self.clock.sleep(0.1)

    async def wait_connected(self, timeout_s: float = 30.0) -> list[str]:
        """Wait until every enabled robot's link is up; returns the names that never came up."""
        end = self.clock.now() + timeout_s
        while self.clock.now() < end:
            waiting = [
                u.name for u in self.units.values() if u.enabled and u.state is State.CONNECTING
            ]
            if not waiting:
                return []
            await self.clock.sleep(0.1)
        return [u.name for u in self.units.values() if u.enabled and u.state is State.CONNECTING]

    async def shutdown(self) -> None:
        """Safe exit: the mission stops; every robot gets Drive 0, Start (Passive), Stop."""
        if self._mission_task is not None and not self._mission_task.done():
            self._mission_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._mission_task
        for unit in self.units.values():
            with contextlib.suppress(Exception):
                await unit.agent.shutdown()
        # Give the writer a moment to put the bytes on the wire before tasks are cancelled.
        await self.clock.sleep(0.05)
        self._stop.set()
        for task in list(self._tasks):
            task.cancel()
        with contextlib.suppress(Exception):
            self.persist_poses()  # where each robot stopped: the next start's seed
            await self.store.flush()
        self.executor.shutdown(wait=False, cancel_futures=True)

    # -- missions -------------------------------------------------------------------------
    def mission_running(self) -> bool:
        """A mission is started and has not ended."""
        return self._mission_task is not None and not self._mission_task.done()

    def run_mission(self, mission: MissionRun) -> None:
        """Run ``mission`` as the fleet's mission (controller.app.commands.start_mission makes
        it); the one before it must have ended (:meth:`mission_running`)."""
        self.mission = mission
        self._mission_task = asyncio.ensure_future(self.mission.run())
        self._mission_task.set_name("fleet:mission")
        # Mission.run logs and publishes its own failure; a caller may never await it.
        self._mission_task.add_done_callback(lambda t: None if t.cancelled() else t.exception())

    @property
    def mission_task(self) -> asyncio.Task[Any] | None:
        """The task running the last mission started (None before the first)."""
        return self._mission_task

    def cancel_mission(self) -> None:
        """Cancel the mission's task (a no-op before the first mission or after its end)."""
        if self._mission_task is not None:
            self._mission_task.cancel()

    async def wait_mission(self) -> Any:
        if self._mission_task is None:
            raise RuntimeError("no mission started")
        return await self._mission_task

    def dock_poses(self) -> list[tuple[float, float, float]]:
        """Every robot's dock in the map frame, in the config's order."""
        return [u.spec.dock for u in self.units.values()]

    def active_units(self) -> list[RobotUnit]:
        return [u for u in self.units.values() if u.enabled and u.failed is None]

    # -- status ---------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        m = self.mission
        return {
            "robots": [u.snapshot() for u in self.units.values()],
            "mission": None if m is None else m.progress(),
            "map": None
            if self.grid.grid is None
            else {
                "rows": self.grid.grid.rows,
                "cols": self.grid.grid.cols,
                "free": self.grid.grid.n_free,
                "cell_size_m": self.grid.grid.cell_size,
            },
            "loop_lag": self.lag.stats(),
            # Failed writes show here even between missions (the mission acts on them too).
            "store": self.store.health().as_dict(),
            "interrupted_missions": [m.id for m in self.store.interrupted],
        }

    def set_localizers(self, units: Iterable[RobotUnit]) -> None:
        """Track ``units`` against the current map, each from its present pose: the caller
        vouches for it (the survey's robots on their docks), so no relocalization is run."""
        if self.occupancy is None:
            raise ValueError("no map yet: survey first")
        occ, res, origin = self.occupancy
        for u in units:
            u.cancel_relocalization()
            od = u.odom() or Pose2D()
            p = u.pose() or Pose2D(*u.spec.dock)
            u.tracker.reset(p, od)
            loc = Localizer(occ, pose_array(p), resolution=res, origin=origin)
            u.tracker.matcher = _LocalizerAdapter(loc, u.tracker)

    def map_adopted(self) -> None:
        """A map was just set (a config, the store, a survey): every robot gets a localizer
        on it.  A robot the old matcher vouches for (the mapping robot's SLAM) keeps its
        pose; every other one is relocalized on its next scan, seeded by its stored pose or
        its present one, before any tracking match -- the pose is only assumed till then."""
        vouched = [u for u in self.units.values() if u.tracker.vouched]
        if vouched:
            self.set_localizers(vouched)
        for u in self.units.values():
            if not u.tracker.vouched:
                u.request_relocalization()

    def request_relocalization(self, name: str, seed: Pose2D | None = None) -> None:
        """Search the map for robot ``name`` on its next scan (after a reboot reset its
        encoders, say); ``seed`` defaults to its present pose."""
        unit = self.units.get(name)
        if unit is None:
            raise ValueError(f"robot must be one of {sorted(self.units)}, got {name!r}")
        unit.request_relocalization(seed)

    async def wait_localized(self, timeout_s: float = 30.0) -> list[str]:
        """Wait until no active robot with a laser has a relocalization pending (a robot is
        tasked from a pose the localizer found, not from one assumed); returns the names
        still pending at the timeout."""

        def pending() -> list[str]:
            return [
                u.name
                for u in self.active_units()
                if u.relocalize_pending and u.spec.laser is not None and self.occupancy is not None
            ]

        end = self.clock.now() + timeout_s
        while (waiting := pending()) and self.clock.now() < end:
            await self.clock.sleep(0.1)
        return waiting

    def persist_poses(self) -> None:
        """Keep each robot's last matched pose and confidence in the store (the seed of its
        relocalization when the controller starts again)."""
        for u in self.units.values():
            rec = u.stored_pose_record()
            if rec is not None:
                self.store.set_meta(POSE_KEY.format(name=u.name), rec)


class _Stopped(Exception):
    """Internal: ends the fleet's TaskGroup on shutdown."""
