"""Runs one robot of the fleet with its agent, its laser (restarted when it stalls) and its
pose tracker."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import structlog

from controller.fleet.events import FleetEvent
from controller.fleet.gridref import GridRef
from controller.fleet.links import LaserOpener
from controller.fleet.matchpool import MatchPool, shared_pool
from controller.fleet.options import FleetOptions, RobotSpec
from controller.fleet.pose import (
    VOUCH_CONFIDENCE,
    Offload,
    PoseQuality,
    PoseTracker,
    pose_array,
)
from controller.fleet.relocalize import (
    LocalizerAdapter,
    Relocalized,
    relocalize_near,
    relocalize_on_docks,
)
from controller.fleet.scanlag import ScanLag
from controller.lidar.link import LaserClient, LaserError
from controller.lidar.scan import Scan
from controller.motion.cells import CellCenters
from controller.motion.pursuit import MotionLimits
from controller.motion.reservations import CellReservations
from controller.motion.wallfollow import WALL_PACKETS
from controller.robot.agent import AgentConfig, RobotAgent
from controller.robot.linkconfig import DEFAULT_STREAM, STREAM_PERIOD_S, SupervisorConfig
from controller.robot.linkfaults import Backoff
from controller.robot.safety import SafetyConfig
from controller.robot.state import State
from controller.robot.supervisor import Opener
from controller.robot.timesync import PoseHistory
from controller.runtime.clock import Clock, on_virtual_time
from controller.runtime.store import Store
from oi.link import Link, LinkError
from oi.odometry import Pose2D
from oi.packets import PacketId

log = structlog.get_logger("cleanfleet.fleet")

#: The store's key/value key of a robot's last pose (``{"x", "y", "theta", "confidence",
#: "quality", "t"}``): the seed of its relocalization when the controller starts again.
POSE_KEY = "pose:{name}"
#: Scan seconds between two tries of a relocalization that found nothing good enough.
RELOCALIZE_RETRY_S = 3.0
#: Tries before a robot's best answer is taken anyway (quality LOW, tracked from there; a
#: lost localizer searches again by itself): a cluttered floor must not leave it unlocalized.
RELOCALIZE_TRIES = 3
#: Longest a scan waits for the odometry of its moment (then it takes the newest there is).
ODOM_WAIT_S = 0.5
#: Half the span over which the turn rate at a scan's moment is read off the odometry.
RATE_HALF_SPAN_S = 0.045
#: A change of the learnt scan lag this large is logged (a link that got slower shows).
LAG_LOG_STEP_S = 0.005

Occupancy = tuple[npt.NDArray[np.int8], float, tuple[float, float, float]]


class UnitHost(Protocol):
    """What a robot unit uses of the fleet it belongs to (:class:`~controller.fleet.fleet.Fleet`)."""

    @property
    def options(self) -> FleetOptions: ...
    @property
    def clock(self) -> Clock: ...
    @property
    def grid(self) -> GridRef: ...
    @property
    def reservations(self) -> CellReservations: ...
    @property
    def store(self) -> Store: ...
    @property
    def executor(self) -> ThreadPoolExecutor: ...
    @property
    def oi_opener(self) -> Opener: ...
    @property
    def laser_opener(self) -> LaserOpener: ...
    @property
    def occupancy(self) -> Occupancy | None: ...

    def publish(self, event: dict[str, Any]) -> None: ...

    def dock_poses(self) -> list[tuple[float, float, float]]: ...

    def on_agent_report(self, agent: RobotAgent, what: str, detail: dict[str, Any]) -> None: ...

    def spawn(self, coro: Awaitable[Any], name: str) -> None: ...


class RobotUnit:
    """One robot's agent, laser and pose tracker, run side by side in a TaskGroup."""

    def __init__(self, spec: RobotSpec, fleet: UnitHost) -> None:
        self.spec = spec
        self.name = spec.name
        self.fleet = fleet
        opts = fleet.options
        self.enabled = spec.enabled
        self.tracker = PoseTracker(
            Pose2D(*spec.dock), opts.match_every_m, opts.match_every_rad, spec.name
        )
        limits = MotionLimits(max_speed=opts.clean_speed_m_s, max_accel=opts.max_accel_m_s2)
        self.agent = RobotAgent(
            spec.name,
            SupervisorConfig(
                spec.oi,
                baudrate=spec.baud,
                stale_periods=opts.stale_periods,
                packet_ids=DEFAULT_STREAM + (WALL_PACKETS if opts.wall_follow else ()),
            ),
            fleet.grid,
            clock=fleet.clock,
            config=AgentConfig(
                safety=SafetyConfig(low_battery_frac=opts.dock_below_frac),
                limits=limits,
                charged_frac=opts.charged_frac,
                wall_follow=opts.wall_follow,
            ),
            reservations=fleet.reservations,
            neighbors=fleet.grid.neighbors,
            centres=CellCenters(fleet.grid.plain_center_of),
            cell_size=lambda: fleet.grid.require().cell_size,
            cell_of=fleet.grid.reading_cell_of,
            start_pose=Pose2D(*spec.dock),
            pose_source=self.pose,
            # A match set the pose since it was last assumed (a robot with no laser has only
            # odometry, and that is all anyone can vouch for).
            pose_vouched=lambda: (
                self.tracker.matcher is None or self.tracker.quality is not PoseQuality.ASSUMED
            ),
            store=fleet.store,
            opener=fleet.oi_opener,
            on_report=fleet.on_agent_report,
        )
        self.laser: LaserClient | None = None
        self.laser_restarts = 0
        self.scan_listeners: list[Callable[[RobotUnit, Scan, Pose2D], None]] = []
        self.failed: str | None = None  # why the coordinator gave up on this robot
        self.battery_start: float | None = None
        self.timeline: list[tuple[float, str]] = []  # (t, state) for the run report
        self.battery_trace: list[tuple[float, float]] = []  # (t, charge / capacity)
        self.battery_used_mah = 0.0  # every drop of packet 25 summed: charging does not undo it
        self.battery_capacity_mah = 0
        self._last_charge: int | None = None
        self.log = log.bind(robot=spec.name)
        #: A global relocalization is due on the next scan (a map was set, or one was
        #: requested): until it is done no tracking match runs, the pose is only assumed.
        self.relocalize_pending = False
        self.relocalization: dict[str, Any] | None = None  # the last one's result, for status
        self._reloc_seed: Pose2D | None = None  # a requested seed (else stored, else present)
        self._reloc_gen = 0  # bumped whenever the tracker is re-set: a stale result is dropped
        self._reloc_busy = False
        self._reloc_tries = 0
        self._reloc_last_t = -math.inf
        self._stored_pose_read = False  # the store's pose seeds the first relocalization only
        #: How far this robot's scan stamps run behind its odometry's (learnt from matches).
        self.scan_lag = ScanLag()
        self._lag_matcher: object = None  # the matcher the last lag observation came from
        self._scan_waiting = False  # a scan waits for its odometry (one at a time)

    # -- pose -----------------------------------------------------------------------------
    def odom(self) -> Pose2D | None:
        latest = self.agent.supervisor.latest
        return None if latest is None else latest.pose

    def battery_frac(self) -> float | None:
        """The charge over the capacity in the latest frame (None before the first)."""
        latest = self.agent.supervisor.latest
        return None if latest is None else latest.battery_frac

    def pose(self) -> Pose2D | None:
        od = self.odom()
        return None if od is None else self.tracker.pose(od)

    @property
    def state(self) -> State:
        return self.agent.state

    def sample_battery(self, now: float) -> None:
        latest = self.agent.supervisor.latest
        if latest is None or PacketId.BATTERY_CHARGE not in latest.values:
            return
        charge = int(latest.values[PacketId.BATTERY_CHARGE])
        self.battery_capacity_mah = int(latest.values.get(PacketId.BATTERY_CAPACITY, 0))
        if self._last_charge is not None and charge < self._last_charge:
            self.battery_used_mah += self._last_charge - charge
        self._last_charge = charge
        frac = latest.battery_frac
        if frac is not None and (not self.battery_trace or now - self.battery_trace[-1][0] >= 1.0):
            self.battery_trace.append((now, frac))

    @property
    def available(self) -> bool:
        """Enabled, not given up on, and in a state from which it can take a task."""
        return (
            self.enabled
            and self.failed is None
            and self.agent.crashed is None
            and self.state in (State.IDLE, State.CHARGING)
            and not self.agent.recharging  # home on a low battery: charging to resume first
        )

    def snapshot(self) -> dict[str, Any]:
        snap = self.agent.snapshot()
        p = self.pose()
        snap.update(
            enabled=self.enabled,
            failed=self.failed,
            pose=None if p is None else [round(p.x, 3), round(p.y, 3), round(p.theta, 4)],
            localization=self.tracker.stats.as_dict(),
            confidence=round(self.tracker.confidence, 3),
            pose_quality=self.tracker.quality.value,
            relocalize_pending=self.relocalize_pending,
            relocalization=self.relocalization,
            laser_restarts=self.laser_restarts,
            # How late this robot's scan stamps run against its odometry (learnt; see
            # controller.fleet.scanlag): a link that got slower shows here first.
            scan_lag={
                "lag_ms": round(1000.0 * self.scan_lag.lag_s, 1),
                "estimate_ms": (
                    None
                    if self.scan_lag.estimate_s is None
                    else round(1000.0 * self.scan_lag.estimate_s, 1)
                ),
                "pairs": self.scan_lag.stats.pairs,
            },
        )
        return snap

    # -- relocalization -------------------------------------------------------------------
    def request_relocalization(self, seed: Pose2D | None = None) -> None:
        """Search the map for this robot on its next scan (seeded by ``seed``, else its
        present pose): after a reboot reset its encoders, or whenever its pose is in doubt.
        Tracking matches wait until the search is done."""
        self._reloc_seed = seed
        self._reloc_gen += 1
        self._reloc_tries = 0
        self._reloc_last_t = -math.inf
        self.relocalize_pending = True

    def cancel_relocalization(self) -> None:
        """The caller vouches for the present pose (``Fleet.set_localizers``)."""
        self._reloc_gen += 1
        self._reloc_seed = None
        self.relocalize_pending = False

    def stored_pose_record(self) -> dict[str, Any] | None:
        """What to keep in the store for this robot: only a pose a match has set (an assumed
        one would overwrite the pose a crashed run left behind before it is read)."""
        q = self.tracker.quality
        p = self.pose()
        if p is None or q is PoseQuality.ASSUMED:
            return None
        return {
            "x": round(p.x, 4),
            "y": round(p.y, 4),
            "theta": round(p.theta, 5),
            "confidence": round(self.tracker.confidence, 4),
            "quality": q.value,
            "t": round(self.fleet.clock.wall(), 3),
        }

    async def _seed(self) -> Pose2D:
        if self._reloc_seed is not None:
            return self._reloc_seed
        if not self._stored_pose_read:
            self._stored_pose_read = True
            try:
                rec = await self.fleet.store.meta(POSE_KEY.format(name=self.name))
                if isinstance(rec, dict):
                    return Pose2D(float(rec["x"]), float(rec["y"]), float(rec["theta"]))
            except (KeyError, TypeError, ValueError) as exc:
                self.log.warning("stored_pose_unreadable", error=str(exc))
        return self.pose() or Pose2D(*self.spec.dock)

    def _dock_candidates(self, seed: Pose2D) -> list[Pose2D]:
        """The fleet's docks, the one nearest ``seed`` (its last stored pose) first, its own
        next: docks side by side look alike, and a robot Seek Dock took home may sit on a
        neighbour's (measured in the soak: put 1.5 m off, on its own dock's place)."""
        own = Pose2D(*self.spec.dock)
        docks = [own, *(Pose2D(*d) for d in self.fleet.dock_poses() if Pose2D(*d) != own)]
        return sorted(
            docks, key=lambda d: (round(math.hypot(d.x - seed.x, d.y - seed.y), 2), d != own)
        )

    async def _relocalize(self, scan: Scan, od: Pose2D) -> None:
        gen = self._reloc_gen
        self._reloc_busy = True
        try:
            seed = await self._seed()
            occ = self.fleet.occupancy
            if occ is None or gen != self._reloc_gen:
                return
            grid, res, origin = occ
            odom = pose_array(od)
            # On a powered home base the robot is on a dock: its contacts say so, and they
            # are surer than any scan (see controller.fleet.relocalize).
            docks = self._dock_candidates(seed) if self.agent.on_dock else None

            def work() -> Relocalized:
                if docks:
                    return relocalize_on_docks(grid, res, origin, docks, scan, odom)
                return relocalize_near(grid, res, origin, seed, scan, odom)

            loop = asyncio.get_running_loop()
            found = await loop.run_in_executor(self.fleet.executor, work)
        finally:
            self._reloc_busy = False
        if gen != self._reloc_gen or not self.relocalize_pending:
            return  # the tracker was re-set while this ran: its answer is for another pose
        self._reloc_tries += 1
        good = found.confidence >= found.localizer.config.lost_threshold
        vouched = found.confidence >= VOUCH_CONFIDENCE
        record = {
            "pose": [round(found.pose.x, 3), round(found.pose.y, 3), round(found.pose.theta, 4)],
            "confidence": round(found.confidence, 3),
            "found": found.found.value,
            "seed": [round(found.seed.x, 3), round(found.seed.y, 3), round(found.seed.theta, 4)],
            "tries": self._reloc_tries,
        }
        if not vouched and self._reloc_tries < RELOCALIZE_TRIES:
            self.log.warning("relocalize_weak", **record)
            return  # the next scan RELOCALIZE_RETRY_S on tries again
        self.tracker.adopt(found.pose, od, found.confidence if good else 0.0)
        self.tracker.matcher = LocalizerAdapter(found.localizer, self.tracker)
        self.tracker.stats.start_relocalized += 1
        self.relocalize_pending = False
        self._reloc_seed = None
        self.relocalization = record
        if self.agent.needs_relocalization is not None:
            self.agent.relocalized()  # the pose lost at a reboot is found again
        self.log.info("relocalized", **record)
        self.fleet.publish({"event": FleetEvent.RELOCALIZED, "robot": self.name, **record})

    # -- tasks ----------------------------------------------------------------------------
    async def run(self) -> None:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self.agent.run(), name=f"{self.name}:agent")
                if self.spec.laser is not None:
                    tg.create_task(self._laser_loop(self.spec.laser), name=f"{self.name}:laser")
        except asyncio.CancelledError:
            raise
        except BaseException as exc:  # contained: this robot is out, the fleet goes on
            self.failed = f"crashed: {exc!r}"
            self.log.exception("robot_unit_crashed")
            self.fleet.publish(
                {"event": FleetEvent.ROBOT_CRASHED, "robot": self.name, "error": repr(exc)}
            )

    async def _laser_loop(self, url: str) -> None:
        clock = self.fleet.clock
        backoff = Backoff(0.2, 5.0)
        while True:
            link: Link | None = None
            client: LaserClient | None = None
            try:
                link = await self.fleet.laser_opener(url)
                opts = self.fleet.options
                client = LaserClient(
                    link,
                    clock,
                    timeout=opts.laser_timeout_s,
                    scan_timeout=opts.laser_scan_timeout_s,
                    scan_interval=opts.laser_scan_skip,
                )
                self.laser = client
                await client.start()
                backoff.reset()
                async for scan in client.scans():
                    self._on_scan(scan)
            except asyncio.CancelledError:
                raise
            except (LaserError, LinkError, OSError, TimeoutError, ValueError) as exc:
                self.log.warning("laser_restart", error=str(exc))
            finally:
                if client is not None:
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(client.stop(), clock.to_loop(1.0))
                if link is not None:
                    with contextlib.suppress(Exception):
                        link.close()
            self.laser_restarts += 1
            await clock.sleep(backoff.next())

    def _on_scan(self, scan: Scan) -> None:
        # The odometry of the moment the scan was taken (its front beam), not of its arrival:
        # at 1.5 rad/s every 10 ms of delay would be almost a degree of error.  The moment is
        # the scan's stamp less the lag its link runs behind the odometry's (ScanLag).
        history = self.agent.supervisor.odom_history
        at = scan.t - self.scan_lag.lag_s
        newest = history.newest
        if newest is None:
            return
        if at > newest:
            # The frames of that moment are still on their way (the OI link is the slower
            # one now): the scan waits for them rather than take an older pose for its own.
            if self._scan_waiting:
                self.tracker.stats.skipped_busy += 1
                return
            self._scan_waiting = True
            self.fleet.spawn(self._await_odometry(scan, at), f"{self.name}:await-odom")
            return
        od = history.at(at)
        if od is not None:
            self._take_scan(scan, od, at)

    async def _await_odometry(self, scan: Scan, at: float) -> None:
        history = self.agent.supervisor.odom_history
        try:
            waited = 0.0
            while (history.newest or -math.inf) < at and waited < ODOM_WAIT_S:
                await self.fleet.clock.sleep(STREAM_PERIOD_S)
                waited += STREAM_PERIOD_S
        finally:
            self._scan_waiting = False
        self.tracker.stats.waited_odometry += 1
        od = history.at(at)
        if od is not None:
            self._take_scan(scan, od, at)

    def _take_scan(self, scan: Scan, od: Pose2D, at: float) -> None:
        self.tracker.stats.scans += 1
        for listener in list(self.scan_listeners):
            try:
                listener(self, scan, od)
            except Exception:
                self.log.exception("scan_listener_failed")
        if self.relocalize_pending:
            # The link and the laser are up (a scan with its odometry): search for the robot
            # before anything is matched against a pose that may be metres off.
            if (
                not self._reloc_busy
                and self.fleet.occupancy is not None
                and scan.t - self._reloc_last_t >= RELOCALIZE_RETRY_S
            ):
                self._reloc_last_t = scan.t
                self.fleet.spawn(self._relocalize(scan, od), f"{self.name}:relocalize")
            return
        if self.tracker.wants(od):
            self.fleet.spawn(self._match(scan, od, at), f"{self.name}:match")

    async def _match(self, scan: Scan, od: Pose2D, at: float) -> None:
        matcher = self.tracker.matcher
        pose = await self.tracker.match(scan, od, scan.t, self.fleet.executor, self._offload())
        if pose is None:
            return
        if matcher is not self._lag_matcher:
            self.scan_lag.forget()  # another map frame: no pair across it
            self._lag_matcher = matcher
        rate = _turn_rate(self.agent.supervisor.odom_history, at)
        if rate is not None:
            before = self.scan_lag.lag_s
            self.scan_lag.observe(scan.t, float(pose[2]), od.theta, rate, self.tracker.vouched)
            if abs(self.scan_lag.lag_s - before) >= LAG_LOG_STEP_S:
                self.log.info(
                    "scan_lag",
                    lag_ms=round(1000.0 * self.scan_lag.lag_s, 1),
                    pairs=self.scan_lag.stats.pairs,
                )

    def _offload(self) -> Offload | None:
        pool = self._match_pool()
        return None if pool is None else pool.offload_for(self.tracker)

    def _match_pool(self) -> MatchPool | None:
        """The worker processes tracking matches run in, or None for the fleet's threads: on
        virtual time (the clock stands still while a thread works, so an experiment's numbers
        for a seed are those of the synchronous path) or when the options ask for threads."""
        n = self.fleet.options.localization_processes
        if n == 0 or on_virtual_time():
            return None
        return shared_pool(n)


def _turn_rate(history: PoseHistory, t: float) -> float | None:
    """The odometry's turn rate (rad/s) around ``t``: over the span centred on it, or the
    span ending at the newest frame when the frames after ``t`` are not all in yet (None
    when the history does not reach back that far or ``t`` is past it)."""
    newest = history.newest
    if newest is None or t > newest:
        return None
    hi = min(t + RATE_HALF_SPAN_S, newest)
    a = history.at(hi - 2.0 * RATE_HALF_SPAN_S)
    b = history.at(hi)
    if a is None or b is None:
        return None
    turn = (b.theta - a.theta + math.pi) % (2.0 * math.pi) - math.pi
    return turn / (2.0 * RATE_HALF_SPAN_S)
