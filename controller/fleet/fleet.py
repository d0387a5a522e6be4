"""The fleet coordinator — N robot units in one asyncio process, one mission.

A :class:`Fleet` owns, per robot, a :class:`RobotUnit`: the robot's
:class:`~controller.robot.agent.RobotAgent` (OI link, safety, state table, motion), its laser
(:class:`~controller.lidar.link.LaserClient`, restarted with back-off when it stalls) and its
pose tracker (scan matching on a thread pool, odometry in between).  All units run in one
``asyncio.TaskGroup`` inside :meth:`Fleet.run`; every unit's tasks contain their own
failures, so a crash is reported as a robot event and never takes the fleet down.

The mission itself — survey, plan, clean, dock — lives in :mod:`controller.mission.mission`; the
fleet gives it the robots, the shared cell reservations, the store, the map and a publish
hook.  :meth:`Fleet.command` is the control-socket API (``status``, ``survey``, ``clean``,
``dock``, ``pause``, ``resume``, ``stop``, ``estop``, ``plan``, ``map_save``,
``robot_enable`` / ``robot_disable``, ``log_level``); :meth:`Fleet.shutdown` is the safe exit
(Drive 0, then Start so the robots can charge, then Stop; the store flushed).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import structlog

from controller.app.control import INVALID_PARAMS, METHOD_NOT_FOUND, ControlError
from controller.lidar.link import LaserClient, LaserError
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer
from controller.localization.se2 import between
from controller.motion.cells import Cell, CellCenters
from controller.motion.pursuit import MotionLimits
from controller.motion.reservations import CellReservations, clearance_offsets
from controller.robot.agent import AgentConfig, RobotAgent
from controller.robot.safety import SafetyConfig
from controller.robot.state import Event, State
from controller.robot.supervisor import Backoff, Opener, SupervisorConfig, _default_opener
from controller.robot.turncost import DEFAULT_TURN_S, MAX_TURN_S
from controller.runtime.clock import Clock, LoopClock
from controller.runtime.config import (
    DEFAULT_CELL_SIZE_M,
    DEFAULT_CLEANING_SPEED_M_S,
    DEFAULT_DOCK_BELOW_PCT,
    DEFAULT_RESUME_ABOVE_PCT,
    RobotConfig,
)
from controller.runtime.lagprobe import LagProbe
from controller.runtime.store import Store
from oi.link import Link, LinkError, open_link
from oi.link import Link as ByteLink
from oi.odometry import Pose2D
from oi.packets import PacketId
from planner.dwell import PAPER_DWELL, DwellTable
from planner.grid import Grid

log = structlog.get_logger("cleanfleet.fleet")

F64 = npt.NDArray[np.float64]
LaserOpener = Callable[[str], Awaitable[ByteLink]]
Publish = Callable[[dict[str, Any]], None]


#: One robot as the fleet knows it: name, OI and laser URLs, its dock in the map frame, baud
#: and whether it takes work.  The config file's robot entry is that same record (it was a
#: field-for-field copy of it).
RobotSpec = RobotConfig


# Two robots' bodies kept this far apart at least by the reservations (on top of touching):
# a tour's line is followed to a few centimetres.
BODY_GAP_M = 0.04


@dataclass(frozen=True)
class FleetOptions:
    """How the fleet runs a mission (the defaults suit the shipped factory world)."""

    cell_size_m: float = DEFAULT_CELL_SIZE_M
    robot_radius_m: float = 0.17
    survey_passes: int = 2  # passes over each robot's share collecting dirt readings
    explore_max_s: float = 900.0  # time box of the first robot's mapping survey
    clean_speed_m_s: float = DEFAULT_CLEANING_SPEED_M_S
    plan_method: str = "default"
    seed: int = 0
    dock_below_frac: float = DEFAULT_DOCK_BELOW_PCT / 100.0
    #: Seconds of dirt build-up to plan for: the clean starts this long after the survey
    #: (robots charge meanwhile).  0 plans for the dirt present now.
    wait_before_clean_s: float = 0.0
    #: Seconds between survey passes: 0 drives them back to back (one cleaning session, so
    #: the readings only start each cell's clock unless the store already knew the cell);
    #: a dirt cycle apart, each pass reads what fell since the last one.
    survey_interval_s: float = 0.0
    #: Passes of one cell this close together are one cleaning session in the dirt model:
    #: the second pass reads what the first left behind, not new dirt.
    dirt_session_gap_s: float = 900.0
    #: Drive cells that border a wall or machine as close to it as the robot fits with this
    #: margin (controller.mapping.sweep), and no closer anywhere; 0 drives every cell through its
    #: centre.  Measured from the point to the obstacle's edge since the sweep was fixed: the
    #: 5 cm it said before came to 1-4 cm (centre-to-centre distances), with points inside
    #: machines.  Runs 0-1 of the experiment: 3 cm (the default) left (c) 19.3 % of the dirt
    #: in 356 s and 323 mAh (before the fix 19.7 %, 354 s, 329 mAh); 5 cm 23.8 %, 313 s, 309 mAh.
    hug_margin_m: float = 0.03
    #: ... and let that point leave the cell by up to this much towards a neighbour the grid
    #: does not hold (partly a machine): that floor belongs to no cell, and it is where a
    #: factory's dirt lies.  Measured on the factory, the experiment's 10 runs with 0.4 m cells
    #: placed by ``align_grid`` (not re-measured on 0.3 m cells): 0.08 m left 24.8 % of the dirt, 0.12 m 24.3 %, 0.16 m 24.2 %
    #: (0.20 m the same: where the robot fits bounds it), in 371, 371 and 374 s and 336, 336
    #: and 338 mAh.  (With the cells at the map's corner, 0.15 m had cost 29 % more time.)
    hug_reach_m: float = 0.16
    #: Lay the cleaning grid's cells where the map holds the most whole free cells instead of
    #: at its lower-left corner (controller.mapping.explore.cleaning_grid).  The grid is a function of
    #: the map either way, so a stored map gives the same cells after a restart.
    align_grid: bool = True
    match_every_m: float = 0.10  # scan-match whenever the robot moved this far ...
    match_every_rad: float = math.radians(5.0)  # ... or turned this much
    fail_after_s: float = 8.0  # a robot silent (stale link) this long mid-task has failed
    stuck_after_s: float = 30.0  # a driving robot that finishes no cell this long is stopped
    task_timeout_s: float = 3600.0
    dock_timeout_s: float = 180.0
    sweep_rounds: int = 3  # re-plan rounds for cells skipped or left by failed robots
    #: A robot done with its tour docks at once (controller.mission.mission.Mission.home_early)
    #: instead of waiting for the last one; False docks them all together after the clean.
    home_when_done: bool = True
    #: No-go rectangles (xmin, ymin, xmax, ymax) in the map frame: drop-offs the laser
    #: cannot see, marked by the operator as a Roomba's virtual walls are.
    keepout: tuple[tuple[float, float, float, float], ...] = ()
    localization_workers: int = 2
    #: Watchdog periods before a link is stale, and the laser's timeouts (clock seconds).
    #: Real robots use the defaults; a simulation run N times faster than real time scales
    #: them so that a few milliseconds of wall-clock jitter are not read as a dead link.
    stale_periods: int = 3
    laser_timeout_s: float = 1.0
    laser_scan_timeout_s: float = 1.6
    #: Revolutions the laser skips after each one it sends (MD's scan interval): 1 streams
    #: 5 Hz instead of 10.  Scans are matched every ``match_every_m`` (2.5 a second at
    #: 0.25 m/s) anyway; fewer cost less on the link and the host (and, in simulation, are
    #: never ray-cast).  Measured on three runs of ``cleanfleet sim``: 0.113-0.144 CPU-s per
    #: simulated s instead of 0.157-0.20, localization 1.3-3.4 cm RMSE on every robot.
    laser_scan_skip: int = 1
    #: Dwell seconds per expected dirt for the paper's 0.4 m cell (``[dwell]`` in the fleet
    #: config); a grid of other cells gets it scaled by area (``DwellTable.for_cell``).
    dwell_table: DwellTable = PAPER_DWELL
    #: A docked robot reports ``charged`` at this charge (``battery.resume_above_pct``); one
    #: sent home by a low battery takes no task until then.
    charged_frac: float = DEFAULT_RESUME_ABOVE_PCT / 100.0
    max_accel_m_s2: float = 0.5  # the follower's linear acceleration and braking limit
    #: Seconds a change of direction adds to a tour over driving straight on (planner.plan's
    #: ``turn_s``) until the fleet has measured it on its own tours (controller.robot.turncost).
    plan_turn_s: float = DEFAULT_TURN_S

    def __post_init__(self) -> None:
        checks: tuple[tuple[str, float, float, float], ...] = (
            ("cell_size_m", self.cell_size_m, 0.1, 2.0),
            ("robot_radius_m", self.robot_radius_m, 0.0, 1.0),
            ("explore_max_s", self.explore_max_s, 0.0, 86_400.0),
            ("clean_speed_m_s", self.clean_speed_m_s, 0.01, 0.5),
            ("dock_below_frac", self.dock_below_frac, 0.0, 1.0),
            ("charged_frac", self.charged_frac, 0.01, 1.0),
            ("max_accel_m_s2", self.max_accel_m_s2, 0.05, 5.0),
            ("plan_turn_s", self.plan_turn_s, 0.0, MAX_TURN_S),
            ("wait_before_clean_s", self.wait_before_clean_s, 0.0, 86_400.0),
            ("survey_interval_s", self.survey_interval_s, 0.0, 86_400.0),
            ("dirt_session_gap_s", self.dirt_session_gap_s, 0.0, 86_400.0),
            ("hug_margin_m", self.hug_margin_m, 0.0, 1.0),
            ("hug_reach_m", self.hug_reach_m, 0.0, 1.0),
            ("match_every_m", self.match_every_m, 0.0, 10.0),
            ("match_every_rad", self.match_every_rad, 0.0, math.pi),
            ("fail_after_s", self.fail_after_s, 0.1, 3600.0),
            ("stuck_after_s", self.stuck_after_s, 1.0, 3600.0),
            ("task_timeout_s", self.task_timeout_s, 1.0, 86_400.0),
            ("dock_timeout_s", self.dock_timeout_s, 1.0, 86_400.0),
        )
        for name, v, lo, hi in checks:
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if not 1 <= self.survey_passes <= 20:
            raise ValueError(f"survey_passes must be in 1..20, got {self.survey_passes!r}")
        if self.plan_method not in ("default", "paper"):
            raise ValueError(f"plan_method must be 'default' or 'paper', got {self.plan_method!r}")
        if not 0 <= self.sweep_rounds <= 20:
            raise ValueError(f"sweep_rounds must be in 0..20, got {self.sweep_rounds!r}")
        if not 0 <= self.laser_scan_skip <= 9:
            raise ValueError(f"laser_scan_skip must be in 0..9, got {self.laser_scan_skip!r}")
        if not 1 <= self.stale_periods <= 1000:
            raise ValueError(f"stale_periods must be in 1..1000, got {self.stale_periods!r}")
        for name, v in (
            ("laser_timeout_s", self.laser_timeout_s),
            ("laser_scan_timeout_s", self.laser_scan_timeout_s),
        ):
            if not (math.isfinite(v) and 0.01 <= v <= 600.0):
                raise ValueError(f"{name} must be in [0.01, 600] s, got {v!r}")
        if not 1 <= self.localization_workers <= 64:
            raise ValueError(
                f"localization_workers must be in 1..64, got {self.localization_workers!r}"
            )


# --- links -------------------------------------------------------------------------------


class KeepOpenLink:
    """A link that a supervisor may 'close' and 'reopen': an in-memory cable stays plugged in.

    The in-process simulator hands out one host link per device for the whole run; the
    supervisor's reopen-after-failure must not end it, so closing only detaches.
    """

    def __init__(self, inner: Link) -> None:
        self.inner = inner

    # The cable's own URL and count (a detach and re-attach resets neither).  Read through,
    # not copied: a laser's byte link need not carry them, and then they read as blank.
    @property
    def url(self) -> str:
        return str(getattr(self.inner, "url", ""))

    @url.setter
    def url(self, value: str) -> None:
        self.inner.url = value

    @property
    def dropped_bytes(self) -> int:
        return int(getattr(self.inner, "dropped_bytes", 0))

    @dropped_bytes.setter
    def dropped_bytes(self, n: int) -> None:
        self.inner.dropped_bytes = n

    async def read(self, max_bytes: int = 4096) -> bytes:
        return await self.inner.read(max_bytes)

    async def write(self, data: bytes) -> None:
        await self.inner.write(data)

    async def drain(self) -> None:
        await self.inner.drain()

    def pending(self) -> int:
        return self.inner.pending()

    def close(self) -> None:
        return None

    async def aclose(self) -> None:
        return None


def memory_openers(oi: Mapping[str, Link], laser: Mapping[str, Link]) -> tuple[Opener, LaserOpener]:
    """Openers that hand out fixed in-memory links by URL (the in-process simulator's)."""

    async def open_oi(url: str, baudrate: int) -> Link:
        try:
            return KeepOpenLink(oi[url])
        except KeyError:
            raise LinkError(f"no in-memory OI link {url!r}") from None

    async def open_laser(url: str) -> ByteLink:
        try:
            return KeepOpenLink(laser[url])
        except KeyError:
            raise LinkError(f"no in-memory laser link {url!r}") from None

    return open_oi, open_laser


async def _default_laser_opener(url: str) -> ByteLink:
    return await open_link(url, 115200)


# --- the shared grid -----------------------------------------------------------------------


class GridRef:
    """The fleet's current cleaning grid, shared by every agent (None until a map exists)."""

    def __init__(self, grid: Grid | None = None) -> None:
        self.grid = grid
        self.nogo: set[Cell] = set()
        self._points: F64 | None = None
        self._points_grid: Grid | None = None

    def require(self) -> Grid:
        if self.grid is None:
            raise ValueError("no map yet: survey first")
        return self.grid

    def set_points(self, points: F64 | None) -> None:
        """Where each cell of the current grid is driven through (controller.mapping.sweep), or None
        for the centres.  A later grid (exploration replaces it) falls back to centres."""
        g = self.require()
        if points is not None and points.shape != (g.rows, g.cols, 2):
            raise ValueError(f"points must have shape {(g.rows, g.cols, 2)}, got {points.shape}")
        self._points, self._points_grid = points, g

    def center_of(self, r: int, c: int) -> tuple[float, float]:
        """The point the robot drives through in cell (r, c)."""
        g = self.require()
        if self._points is not None and self._points_grid is g:
            p = self._points[r, c]
            return float(p[0]), float(p[1])
        return g.center_of(r, c)

    def plain_center_of(self, r: int, c: int) -> tuple[float, float]:
        """The centre of cell (r, c), wherever its driven point was moved."""
        return self.require().center_of(r, c)

    def cell_of(self, x: float, y: float) -> Cell:
        return self.require().cell_of(x, y)

    def reading_cell_of(self, x: float, y: float) -> Cell:
        """The cell a dirt reading taken at (x, y) belongs to: the cell under the point when
        the grid holds it, else the held 4-neighbour whose edge is nearest, when the point is
        less than half a cell past that edge.

        A robot reaching past a machine-side cell (``hug_reach_m``) reads the partial cell's
        floor as part of that cell's pass; filed under the partial cell, the reading is lost
        to the planner, which only plans held cells.  Measured on one experiment survey:
        53 of 840 visits and 840 of 7,788 counts (11 %) went to partial cells, the dirtiest
        floor there is (15.8 counts a visit against 8.8 on held cells).
        """
        g = self.require()
        r, c = g.cell_of(x, y)
        if g.free[r, c]:
            return r, c
        cx, cy = g.center_of(r, c)
        half = 0.5 * g.cell_size
        best, best_d = (r, c), half - 1e-9  # the centre itself is no edge's
        # Row index grows downwards: up (-1) is +y.
        for dr, dc, past in (
            (-1, 0, (cy + half) - y),
            (1, 0, y - (cy - half)),
            (0, -1, x - (cx - half)),
            (0, 1, (cx + half) - x),
        ):
            n = (r + dr, c + dc)
            # ``past``: how far the point is inside (r, c) from the edge shared with n.
            if g.is_free(*n) and past < best_d:
                best, best_d = n, past
        return best

    def neighbors(self, r: int, c: int) -> list[Cell]:
        if self.grid is None:
            return []
        return [n for n in self.grid.neighbors(r, c) if n not in self.nogo]

    def nearest_free(self, x: float, y: float) -> Cell:
        """The free cell whose centre is nearest to (x, y)."""
        g = self.require()
        cells = g.free_cells()
        if len(cells) == 0:
            raise ValueError("the grid has no free cell")
        ox, oy = g.origin
        cx = ox + (cells[:, 1] + 0.5) * g.cell_size
        cy = oy + (g.rows - cells[:, 0] - 0.5) * g.cell_size
        k = int(np.argmin((cx - x) ** 2 + (cy - y) ** 2))
        return int(cells[k, 0]), int(cells[k, 1])


# --- pose tracking -----------------------------------------------------------------------


def _arr(p: Pose2D) -> F64:
    return np.array([p.x, p.y, p.theta], dtype=np.float64)


def _pose(a: npt.ArrayLike) -> Pose2D:
    v = np.asarray(a, dtype=np.float64)
    return Pose2D(float(v[0]), float(v[1]), float(v[2]))


@dataclass
class TrackerStats:
    scans: int = 0
    matched: int = 0
    skipped_busy: int = 0  # a scan arrived while the previous match was still running
    skipped_still: int = 0  # the robot had not moved enough since the last match
    match_seconds: float = 0.0  # wall time spent matching (thread time)
    low_confidence: int = 0
    relocalized: int = 0

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


class PoseTracker:
    """Map pose = the last scan-matched pose, carried forward by odometry since that scan.

    ``matcher`` is any object with ``update(scan, odom) -> (pose, confidence)`` (a
    :class:`Localizer`, or the survey's SLAM adapter); it runs on a thread pool, one match
    per robot in flight, and only when the robot moved ``every_m`` or turned ``every_rad``
    since the last match, so an idle fleet costs nothing and a moving one is matched at least
    that often.
    """

    def __init__(self, start: Pose2D, every_m: float, every_rad: float) -> None:
        self.anchor_map = _arr(start)
        self.anchor_odom = np.zeros(3)
        self.every_m = every_m
        self.every_rad = every_rad
        self.matcher: Any = None
        self.confidence = 1.0
        self.stats = TrackerStats()
        # Matched poses: t, x, y, theta, and the scan's time on the laser's clock (nan if none).
        self.trace: list[tuple[float, float, float, float, float]] = []
        self._busy = False
        self._last_odom: F64 | None = None

    def pose(self, odom: Pose2D) -> Pose2D:
        # Scalar math: this runs on every frame and motion step, numpy would cost 10x.
        ax, ay, ath = self.anchor_odom.tolist()
        dx, dy = odom.x - ax, odom.y - ay
        c, s = math.cos(ath), math.sin(ath)
        ix, iy = c * dx + s * dy, -s * dx + c * dy
        mx, my, mth = self.anchor_map.tolist()
        c, s = math.cos(mth), math.sin(mth)
        th = (mth + odom.theta - ath + math.pi) % (2.0 * math.pi) - math.pi
        return Pose2D(mx + c * ix - s * iy, my + s * ix + c * iy, th)

    def reset(self, map_pose: Pose2D, odom: Pose2D) -> None:
        self.anchor_map = _arr(map_pose)
        self.anchor_odom = _arr(odom)
        self._last_odom = None

    def wants(self, odom: Pose2D) -> bool:
        if self.matcher is None:
            return False
        if self._busy:
            self.stats.skipped_busy += 1
            return False
        if self._last_odom is None:
            return True
        inc = between(self._last_odom, _arr(odom))
        if math.hypot(inc[0], inc[1]) >= self.every_m or abs(inc[2]) >= self.every_rad:
            return True
        self.stats.skipped_still += 1
        return False

    async def match(
        self, scan: Scan, odom: Pose2D, t: float, executor: ThreadPoolExecutor | None
    ) -> None:
        matcher = self.matcher
        od = _arr(odom)
        self._busy = True
        try:

            def work() -> tuple[F64, float, float]:
                t0 = time.perf_counter()
                pose, conf = matcher.update(scan, od)
                return np.asarray(pose, dtype=np.float64), float(conf), time.perf_counter() - t0

            loop = asyncio.get_running_loop()
            pose, conf, spent = await loop.run_in_executor(executor, work)
        finally:
            self._busy = False
        if matcher is not self.matcher:
            return  # the matcher was swapped while this ran (survey → localization)
        self.stats.matched += 1
        self.stats.match_seconds += spent
        self.anchor_map = pose
        self.anchor_odom = od
        self._last_odom = od
        self.confidence = conf
        dev = math.nan if scan.device_t is None else float(scan.device_t)
        self.trace.append((t, float(pose[0]), float(pose[1]), float(pose[2]), dev))
        if len(self.trace) > 200_000:
            del self.trace[:100_000]


# --- one robot -----------------------------------------------------------------------------


class RobotUnit:
    """One robot's agent, laser and pose tracker, run side by side in a TaskGroup."""

    def __init__(self, spec: RobotSpec, fleet: Fleet) -> None:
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
            on_report=fleet._on_agent_report,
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
            self.fleet.publish({"event": "robot_crashed", "robot": self.name, "error": repr(exc)})

    async def _laser_loop(self, url: str) -> None:
        clock = self.fleet.clock
        backoff = Backoff(0.2, 5.0)
        while True:
            link: ByteLink | None = None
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
            self.fleet._spawn(
                self.tracker.match(scan, od, scan.t, self.fleet.executor),
                f"{self.name}:match",
            )


# --- the fleet -----------------------------------------------------------------------------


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
        laser_opener: LaserOpener = _default_laser_opener,
        publish: Publish | None = None,
    ) -> None:
        names = [r.name for r in robots]
        if not names:
            raise ValueError("robots must name at least one robot")
        if len(set(names)) != len(names):
            raise ValueError(f"robot names must be unique, got {names}")
        self.clock: Clock = clock if clock is not None else LoopClock()
        self.options = options if options is not None else FleetOptions()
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
        self.mission: Any = None  # controller.mission.mission.Mission while one runs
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

    def _on_agent_report(self, agent: RobotAgent, what: str, detail: dict[str, Any]) -> None:
        unit = self.units.get(agent.name)
        if unit is not None:
            unit.timeline.append((self.clock.now(), agent.state.value))
        self.publish({"event": "robot", "robot": agent.name, "what": what, **_jsonable(detail)})

    def _spawn(self, coro: Awaitable[Any], name: str) -> None:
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
            async with asyncio.TaskGroup() as tg:
                for unit in self.units.values():
                    tg.create_task(unit.run(), name=f"unit:{unit.name}")
                tg.create_task(self._watch_states(), name="fleet:states")
                self._running.set()
                await self._stop.wait()
                raise _Stopped
        except* _Stopped:
            pass
        finally:
            await self.lag.stop()

    async def started(self) -> None:
        await self._running.wait()

    async def _watch_states(self) -> None:
        """One event per robot state change (the timelines and the console feed on it)."""
        last: dict[str, str] = {}
        while True:
            now = self.clock.now()
            for unit in self.units.values():
                unit.sample_battery(now)
                s = unit.state.value
                if last.get(unit.name) != s:
                    last[unit.name] = s
                    unit.timeline.append((now, s))
                    self.publish({"event": "state", "robot": unit.name, "state": s})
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
            await self.store.flush()
        self.executor.shutdown(wait=False, cancel_futures=True)

    # -- missions -------------------------------------------------------------------------
    def start_mission(self, phases: Iterable[str] = ("survey", "plan", "clean", "dock")) -> Any:
        from controller.mission.mission import Mission

        if self._mission_task is not None and not self._mission_task.done():
            raise ControlError(INVALID_PARAMS, "a mission is already running")
        self.mission = Mission(self, tuple(phases))
        self._mission_task = asyncio.ensure_future(self.mission.run())
        self._mission_task.set_name("fleet:mission")
        # Mission.run logs and publishes its own failure; a caller may never await it.
        self._mission_task.add_done_callback(lambda t: None if t.cancelled() else t.exception())
        return self.mission

    async def wait_mission(self) -> Any:
        if self._mission_task is None:
            raise RuntimeError("no mission started")
        return await self._mission_task

    def active_units(self) -> list[RobotUnit]:
        return [u for u in self.units.values() if u.enabled and u.failed is None]

    # -- control API ------------------------------------------------------------------------
    async def command(self, method: str, params: dict[str, Any] | None = None) -> Any:
        """The control socket's methods; errors are :class:`ControlError` with a clear message."""
        params = dict(params or {})
        handler = _COMMANDS.get(method)
        if handler is None:
            raise ControlError(
                METHOD_NOT_FOUND, f"unknown method {method!r} (known: {', '.join(_COMMANDS)})"
            )
        return await handler(self, params)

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
        }

    def _units_for(self, params: dict[str, Any]) -> list[RobotUnit]:
        name = params.get("robot")
        if name is None:
            return list(self.units.values())
        if name not in self.units:
            raise ControlError(
                INVALID_PARAMS, f"robot must be one of {sorted(self.units)}, got {name!r}"
            )
        return [self.units[name]]

    def _broadcast(self, event: Event, params: dict[str, Any]) -> dict[str, Any]:
        out = {}
        for u in self._units_for(params):
            t = u.agent.command(event)
            out[u.name] = t.target.value
        return out

    def set_localizers(self, units: Iterable[RobotUnit]) -> None:
        """Track ``units`` against the current map, each from its present pose."""
        if self.occupancy is None:
            raise ValueError("no map yet: survey first")
        occ, res, origin = self.occupancy
        for u in units:
            od = u.odom() or Pose2D()
            p = u.pose() or Pose2D(*u.spec.dock)
            u.tracker.reset(p, od)
            loc = Localizer(occ, _arr(p), resolution=res, origin=origin)
            u.tracker.matcher = _LocalizerAdapter(loc, u.tracker)


class _LocalizerAdapter:
    """A Localizer that relocalizes globally when it reports itself lost — at most once
    per ``relocalize_every_s`` of scan time.

    A global search costs 100-200 ms against ~5 ms for a tracking match.  Run on every scan
    of a lost robot it starved the loop (measured: a 2-core laptop at --speed 10 spent a third
    of the controller's CPU in it, links went stale, the other robots lost track too and the
    mission ended with metres of error).  Between two searches the robot rides on odometry,
    which drifts centimetres in a few seconds.
    """

    def __init__(
        self, loc: Localizer, tracker: PoseTracker, relocalize_every_s: float = 3.0
    ) -> None:
        self.loc = loc
        self.tracker = tracker
        self.relocalize_every_s = relocalize_every_s
        self._last_global = -math.inf

    def update(self, scan: Scan, odom: F64) -> tuple[F64, float]:
        pose, conf = self.loc.update(scan, odom)
        if self.loc.lost and scan.t - self._last_global >= self.relocalize_every_s:
            self._last_global = scan.t
            self.tracker.stats.relocalized += 1
            pose, conf = self.loc.relocalize(scan)
        if conf < self.loc.config.lost_threshold:
            self.tracker.stats.low_confidence += 1
        return pose, conf


class _Stopped(Exception):
    """Internal: ends the fleet's TaskGroup on shutdown."""


def _jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, str | int | float | bool) or v is None:
            out[k] = v
        elif isinstance(v, list | tuple):
            out[k] = [list(x) if isinstance(x, tuple) else x for x in v]
        else:
            out[k] = str(v)
    return out


# --- command handlers ----------------------------------------------------------------------


async def _cmd_status(fleet: Fleet, params: dict[str, Any]) -> Any:
    return fleet.status()


async def _cmd_survey(fleet: Fleet, params: dict[str, Any]) -> Any:
    m = fleet.start_mission(("survey",))
    return {"mission": m.name}


async def _cmd_clean(fleet: Fleet, params: dict[str, Any]) -> Any:
    phases = (
        ("plan", "clean", "dock")
        if fleet.grid.grid is not None
        else ("survey", "plan", "clean", "dock")
    )
    m = fleet.start_mission(phases)
    return {"mission": m.name, "phases": list(phases)}


async def _cmd_dock(fleet: Fleet, params: dict[str, Any]) -> Any:
    if "robot" in params:
        return fleet._broadcast(Event.DOCK, params)
    m = fleet.start_mission(("dock",))
    return {"mission": m.name}


async def _cmd_pause(fleet: Fleet, params: dict[str, Any]) -> Any:
    return fleet._broadcast(Event.PAUSE, params)


async def _cmd_resume(fleet: Fleet, params: dict[str, Any]) -> Any:
    return fleet._broadcast(Event.RESUME, params)


async def _cmd_stop(fleet: Fleet, params: dict[str, Any]) -> Any:
    if "robot" not in params and fleet._mission_task is not None:
        fleet._mission_task.cancel()
    return fleet._broadcast(Event.STOP, params)


async def _cmd_estop(fleet: Fleet, params: dict[str, Any]) -> Any:
    # E-stop first, mission bookkeeping after: nothing may delay Drive 0.
    out = fleet._broadcast(Event.ESTOP, params)
    if "robot" not in params and fleet._mission_task is not None:
        fleet._mission_task.cancel()
    return out


async def _cmd_reset(fleet: Fleet, params: dict[str, Any]) -> Any:
    return fleet._broadcast(Event.RESET, params)


async def _cmd_plan(fleet: Fleet, params: dict[str, Any]) -> Any:
    from controller.mission.mission import dry_run_plan

    return await dry_run_plan(fleet)


async def _cmd_map_save(fleet: Fleet, params: dict[str, Any]) -> Any:
    from controller.mission.mission import save_map

    path = params.get("path")
    return await save_map(fleet, None if path is None else str(path))


def _set_enabled(fleet: Fleet, params: dict[str, Any], enabled: bool) -> Any:
    name = params.get("robot")
    if name not in fleet.units:
        raise ControlError(
            INVALID_PARAMS, f"robot must be one of {sorted(fleet.units)}, got {name!r}"
        )
    unit = fleet.units[name]
    unit.enabled = enabled
    if not enabled:
        unit.agent.command(Event.STOP)
    else:
        unit.failed = None
    fleet.publish({"event": "robot_enabled" if enabled else "robot_disabled", "robot": name})
    return {"robot": name, "enabled": enabled}


async def _cmd_robot_enable(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _set_enabled(fleet, params, True)


async def _cmd_robot_disable(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _set_enabled(fleet, params, False)


async def _cmd_log_level(fleet: Fleet, params: dict[str, Any]) -> Any:
    from controller.runtime.logsetup import set_level

    level = params.get("level")
    try:
        set_level(str(level))
    except ValueError as exc:
        raise ControlError(INVALID_PARAMS, str(exc)) from None
    return {"level": str(level).lower()}


_COMMANDS: dict[str, Callable[[Fleet, dict[str, Any]], Awaitable[Any]]] = {
    "status": _cmd_status,
    "survey": _cmd_survey,
    "clean": _cmd_clean,
    "dock": _cmd_dock,
    "pause": _cmd_pause,
    "resume": _cmd_resume,
    "stop": _cmd_stop,
    "estop": _cmd_estop,
    "reset": _cmd_reset,
    "plan": _cmd_plan,
    "map_save": _cmd_map_save,
    "robot_enable": _cmd_robot_enable,
    "robot_disable": _cmd_robot_disable,
    "log_level": _cmd_log_level,
}
