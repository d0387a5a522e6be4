"""One robot of the fleet: its agent, its laser (restarted when it stalls) and its pose tracker."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import structlog

from controller.fleet.events import FleetEvent
from controller.fleet.gridref import GridRef
from controller.fleet.links import LaserOpener
from controller.fleet.options import FleetOptions, RobotSpec
from controller.fleet.pose import PoseTracker
from controller.lidar.link import LaserClient, LaserError
from controller.lidar.scan import Scan
from controller.motion.cells import CellCenters
from controller.motion.pursuit import MotionLimits
from controller.motion.reservations import CellReservations
from controller.robot.agent import AgentConfig, RobotAgent
from controller.robot.safety import SafetyConfig
from controller.robot.state import State
from controller.robot.supervisor import Backoff, Opener, SupervisorConfig
from controller.runtime.clock import Clock
from controller.runtime.store import Store
from oi.link import Link, LinkError
from oi.odometry import Pose2D
from oi.packets import PacketId

log = structlog.get_logger("cleanfleet.fleet")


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

    def publish(self, event: dict[str, Any]) -> None: ...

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
        self.tracker = PoseTracker(Pose2D(*spec.dock), opts.match_every_m, opts.match_every_rad)
        limits = MotionLimits(max_speed=opts.clean_speed_m_s, max_accel=opts.max_accel_m_s2)
        self.agent = RobotAgent(
            spec.name,
            SupervisorConfig(spec.oi, baudrate=spec.baud, stale_periods=opts.stale_periods),
            fleet.grid,
            clock=fleet.clock,
            config=AgentConfig(
                safety=SafetyConfig(low_battery_frac=opts.dock_below_frac),
                limits=limits,
                charged_frac=opts.charged_frac,
            ),
            reservations=fleet.reservations,
            neighbors=fleet.grid.neighbors,
            centres=CellCenters(fleet.grid.plain_center_of),
            cell_size=lambda: fleet.grid.require().cell_size,
            cell_of=fleet.grid.reading_cell_of,
            start_pose=Pose2D(*spec.dock),
            pose_source=self.pose,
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
            laser_restarts=self.laser_restarts,
        )
        return snap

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
        # at 1.5 rad/s every 10 ms of delay would be almost a degree of error.
        od = self.agent.supervisor.odom_history.at(scan.t)
        if od is None:
            return
        self.tracker.stats.scans += 1
        for listener in list(self.scan_listeners):
            try:
                listener(self, scan, od)
            except Exception:
                self.log.exception("scan_listener_failed")
        if self.tracker.wants(od):
            self.fleet.spawn(
                self.tracker.match(scan, od, scan.t, self.fleet.executor),
                f"{self.name}:match",
            )
