"""Localization measured in the simulated world, over the robots' own bytes.

Up to three simulated Create 2 + URG-04LX robots leave their docks in the factory world and
drive a one-way figure-of-eight survey route, staggered in time so that they follow one
another instead of meeting head on.  Everything the estimators get comes over the same byte
links a real robot has: OI encoder packets (43/44) through :class:`oi.stream.StreamParser`
and :class:`oi.odometry.Odometry`, SCIP 2.0 scans through
:class:`controller.lidar.link.LaserClient`.  Robot 1 maps with :class:`Slam`; the others
track with :class:`Localizer` in the floor plan the world file describes.  Each robot steers
with its own estimate; ground truth (:meth:`SimWorld` bodies) is only recorded, at the tick
each scan was measured, and compared afterwards.

Frames: SLAM's frame is its first scan's; it is put into the world frame by the robot's known
start pose (its dock) composed with the odometry up to that scan — never by fitting to truth.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.lidar.link import LaserClient
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer
from controller.localization.se2 import compose, wrap
from controller.localization.slam import Slam, SlamConfig
from controller.robot.timesync import PoseHistory
from controller.runtime.clock import LoopClock, run_virtual
from controller.sim.inprocess import SimRobot, SimWorld
from controller.sim.world import World
from controller.sim.worldfile import DEFAULT_WORLD, load_world
from oi import commands as C
from oi.odometry import Odometry
from oi.stream import Frame, StreamParser

F64 = npt.NDArray[np.float64]

WHEEL_BASE_M = 0.235
STREAM_IDS = (43, 44)
# The factory's aisles as a one-way circuit: south corridor east, east aisle north, middle
# aisle west, west aisle north, north corridor east, east aisle south, middle aisle west
# again, west aisle south.  No stretch is driven both ways, so staggered robots never meet
# head on; the middle aisle twice and every corridor once per lap give SLAM its revisits.
FACTORY_SURVEY: tuple[tuple[float, float], ...] = (
    (9.45, 1.25),
    (9.45, 4.62),
    (0.75, 4.62),
    (0.75, 6.85),
    (9.45, 6.85),
    (9.45, 4.62),
    (0.75, 4.62),
    (0.75, 1.25),
)


@dataclass(frozen=True)
class SurveyConfig:
    """One in-sim localization run."""

    duration_s: float = 600.0  # simulated seconds of survey, counted from the first robot's start
    n_robots: int = 3
    seed: int = 0
    world: Path = DEFAULT_WORLD
    route: tuple[tuple[float, float], ...] = FACTORY_SURVEY
    speed_m_s: float = 0.25
    turn_rad_s: float = 0.6
    stagger_s: float = 45.0  # robot k leaves its dock k · stagger_s after robot 1
    undock_m: float = 0.85  # reverse this far off the dock before joining the route
    waypoint_tol_m: float = 0.12
    keep_clear_m: float = 1.0  # wait while another robot's estimate is this close ahead
    # The factory's walls are straight and axis-aligned in SLAM's frame (it starts square to
    # the dock's wall), so every return on a wall has the same sub-cell offset and the
    # bilinear field's kinks at cell centres snap whole walls to them: with the log-benchmark
    # 5 cm cells and 5 cm blobs that bias is ~1-2 cm per node and SLAM drifts 4-9 cm.  3 cm
    # cells with 2 cm blobs (the URG's own noise is ~1-2 cm) keep it under a centimetre.
    slam: SlamConfig = field(default_factory=lambda: SlamConfig(resolution=0.03, sigma=0.02))

    def __post_init__(self) -> None:
        checks: list[tuple[str, float, float, float]] = [
            ("duration_s", self.duration_s, 1.0, 86_400.0),
            ("n_robots", self.n_robots, 1, 3),
            ("speed_m_s", self.speed_m_s, 0.01, 0.5),
            ("turn_rad_s", self.turn_rad_s, 0.01, 4.0),
            ("stagger_s", self.stagger_s, 0.0, 3600.0),
            ("undock_m", self.undock_m, 0.0, 3.0),
            ("waypoint_tol_m", self.waypoint_tol_m, 0.01, 1.0),
            ("keep_clear_m", self.keep_clear_m, 0.0, 10.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if len(self.route) < 2:
            raise ValueError(f"route must have at least 2 waypoints, got {len(self.route)}")


class RouteFollower:
    """Turn-then-drive waypoint follower on a pose estimate; returns Drive Direct speeds."""

    def __init__(
        self,
        route: Sequence[tuple[float, float]],
        speed_m_s: float,
        turn_rad_s: float,
        tol_m: float,
        undock_m: float,
    ) -> None:
        self.route = [(float(x), float(y)) for x, y in route]
        self.speed = speed_m_s
        self.turn = turn_rad_s
        self.tol = tol_m
        self.undock_m = undock_m
        self.index = 0
        self.laps = 0
        self._undock_from: tuple[float, float] | None = None
        self.undocked = undock_m == 0.0

    def command(self, pose: F64, blocked: bool) -> tuple[int, int]:
        """(right, left) wheel speeds in mm/s for the current estimated pose."""
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        if not self.undocked:
            if self._undock_from is None:
                self._undock_from = (x, y)
            if math.hypot(x - self._undock_from[0], y - self._undock_from[1]) < self.undock_m:
                v = -0.6 * self.speed  # the dock is behind the bumper: back straight out
                return _wheels(v, 0.0)
            self.undocked = True
        tx, ty = self.route[self.index]
        if math.hypot(tx - x, ty - y) < self.tol:
            self.index += 1
            if self.index == len(self.route):
                self.index = 0
                self.laps += 1
            tx, ty = self.route[self.index]
        err = float(wrap(math.atan2(ty - y, tx - x) - th))
        w = max(-self.turn, min(self.turn, 2.0 * err))
        if abs(err) > math.radians(25.0):
            return _wheels(0.0, w)  # turn on the spot: corners stay inside the aisle
        if blocked:
            return 0, 0
        v = self.speed * min(1.0, math.hypot(tx - x, ty - y) / 0.3 + 0.3) * math.cos(err)
        return _wheels(v, w)


def _wheels(v: float, w: float) -> tuple[int, int]:
    half = 0.5 * WHEEL_BASE_M * w
    return round(1000.0 * (v + half)), round(1000.0 * (v - half))


@dataclass
class RobotLog:
    """What one robot's estimator did: per scan, the estimate, odometry and truth (world frame)."""

    name: str
    role: str  # "slam" or "localizer"
    start_pose: F64
    t: list[float] = field(default_factory=list)
    estimate: list[F64] = field(default_factory=list)
    odometry: list[F64] = field(default_factory=list)
    truth: list[F64] = field(default_factory=list)
    confidence: list[float] = field(default_factory=list)
    cpu_s: float = 0.0  # thread CPU time inside the estimator
    final: F64 | None = None  # SLAM only: every scan's pose after the last optimisation
    laps: int = 0
    distance_m: float = 0.0
    stats: dict[str, int] = field(default_factory=dict)


class _TruthTape:
    """Ground truth at each measured laser revolution, recorded from the world's tick hook."""

    def __init__(self, sim: SimWorld, clock: LoopClock) -> None:
        self.clock = clock
        self.seen = [0] * len(sim.lasers)
        self.tapes: list[list[tuple[float, F64]]] = [[] for _ in sim.lasers]

    def on_tick(self, sim: SimWorld) -> None:
        now = self.clock.now()
        for i, (laser, body) in enumerate(zip(sim.lasers, sim.bodies, strict=True)):
            # A revolution is taken at its front beam and sent once complete: the tape keeps
            # the pose of the moment it was taken.
            if laser.revolutions_taken != self.seen[i]:
                self.seen[i] = laser.revolutions_taken
                self.tapes[i].append((now, np.array(body.pose, dtype=np.float64)))

    def at(self, i: int, t: float) -> F64:
        """Truth of robot ``i``'s revolution taken nearest host time ``t`` (revolutions are
        100 ms apart; the tape's stamp is the end of the world tick it was taken in)."""
        tape = self.tapes[i]
        k = len(tape) - 1
        while k > 0 and tape[k][0] > t:
            k -= 1
        if k + 1 < len(tape) and abs(tape[k + 1][0] - t) < abs(tape[k][0] - t):
            k += 1
        return tape[k][1]


class _Host:
    """Controller side of one robot: odometry from OI bytes, scans, estimator, steering."""

    def __init__(
        self,
        index: int,
        robot: SimRobot,
        clock: LoopClock,
        cfg: SurveyConfig,
        floor: World,
        fleet: list[_Host],
        tape: _TruthTape,
    ) -> None:
        if robot.dock_pose is None:
            raise ValueError(f"robot {robot.name} has no dock: its start pose is unknown")
        self.index = index
        self.robot = robot
        self.clock = clock
        self.cfg = cfg
        self.fleet = fleet
        self.tape = tape
        self.start = np.array(robot.dock_pose, dtype=np.float64)
        self.parser = StreamParser(list(STREAM_IDS))
        self.odom = Odometry()
        self.odom_pose = np.zeros(3)
        self.odom_history = PoseHistory()
        self.frames = 0
        self.pose = self.start.copy()  # latest estimate, world frame
        self.follower = RouteFollower(
            cfg.route, cfg.speed_m_s, cfg.turn_rad_s, cfg.waypoint_tol_m, cfg.undock_m
        )
        self.depart = index * cfg.stagger_s
        role = "slam" if index == 0 else "localizer"
        self.log = RobotLog(robot.name, role, self.start.copy())
        self.slam: Slam | None = None
        self.localizer: Localizer | None = None
        self._slam_origin: F64 | None = None
        if role == "slam":
            self.slam = Slam(cfg.slam)
        else:
            plan, origin = _floor_plan(floor)
            self.localizer = Localizer(plan, self.start, resolution=floor.resolution, origin=origin)

    async def read_oi(self) -> None:
        while data := await self.robot.oi.read(4096):
            for ev in self.parser.feed(data):
                if isinstance(ev, Frame):
                    p = self.odom.update(ev[43], ev[44])
                    self.odom_pose = np.array([p.x, p.y, p.theta])
                    self.odom_history.add(self.clock.now(), p)
                    self.frames += 1

    def _blocked(self) -> bool:
        me = self.pose
        for other in self.fleet:
            if other is self:
                continue
            d = other.pose[:2] - me[:2]
            dist = float(np.hypot(d[0], d[1]))
            bearing = float(wrap(math.atan2(d[1], d[0]) - me[2]))
            if dist < self.cfg.keep_clear_m and abs(bearing) < math.radians(60.0):
                return True
        return False

    def _estimate(self, scan: Scan, odom: F64) -> tuple[F64, float]:
        if self.slam is not None:
            if self._slam_origin is None:
                # SLAM's frame is this first scan's pose: the dock, plus any odometry so far.
                self._slam_origin = compose(self.start, odom)
            p = self.slam.add(scan, odom)
            return compose(self._slam_origin, p), 1.0
        assert self.localizer is not None
        return self.localizer.update(scan, compose(self.start, odom))

    async def run(self, t0: float) -> None:
        # The OI is live (Full mode, encoders streaming every 15 ms) before the laser starts,
        # so the first scan already has odometry to pair with.
        await self.robot.oi.write(C.start() + C.full() + C.stream(list(STREAM_IDS)))
        laser = LaserClient(self.robot.laser, self.clock)
        await laser.start()
        async for scan in laser.scans():
            if self.frames == 0:
                continue
            # The odometry of the moment the scan was taken, not of its arrival.
            at = self.odom_history.at(scan.t)
            odom = self.odom_pose.copy() if at is None else np.array([at.x, at.y, at.theta])
            c0 = time.thread_time()
            est, conf = self._estimate(scan, odom)
            self.log.cpu_s += time.thread_time() - c0
            self.pose = est
            log = self.log
            log.t.append(scan.t)
            log.estimate.append(est)
            log.odometry.append(compose(self.start, odom))
            log.truth.append(self.tape.at(self.index, scan.t))
            log.confidence.append(conf)
            if scan.t - t0 >= self.depart:
                right, left = self.follower.command(est, self._blocked())
            else:
                right, left = 0, 0
            await self.robot.oi.write(C.drive_direct(right, left))

    def finish(self) -> None:
        self.log.laps = self.follower.laps
        self.log.distance_m = self.odom.distance_m
        if self.slam is not None and self._slam_origin is not None:
            self.slam.finish()
            self.log.final = compose(self._slam_origin, self.slam.trajectory())
            s = self.slam.stats
            self.log.stats = {
                "nodes": s.nodes,
                "loop_closures": s.closures,
                "rejected_local_matches": s.rejected,
                "recovered_local_matches": s.recovered,
            }


def _floor_plan(world: World) -> tuple[npt.NDArray[np.int8], tuple[float, float]]:
    """The world file's floor plan as a ROS int8 grid (what a fleet is given as its map).

    A rasterised plan has its wall surfaces on cell *boundaries*, while the localizer reads a
    map the way SLAM writes one: a return falls inside an occupied cell, so its centre is the
    best guess of the surface.  Scoring returns against solid-cell centres would pull every
    pose half a cell (2.5 cm) into the walls it faces.  So the map given to the localizer is
    the plan's surfaces: on a grid shifted by half a cell, whose centres are the plan's cell
    corners, a cell is occupied where solid and free plan cells meet.
    """
    occ = world.occupied
    a, b, c, d = occ[:-1, :-1], occ[:-1, 1:], occ[1:, :-1], occ[1:, 1:]
    solid = a | b | c | d
    free = ~(a & b & c & d)
    surface = solid & free
    half = 0.5 * world.resolution
    origin = (world.origin[0] + half, world.origin[1] + half)
    return np.where(surface, 100, 0).astype(np.int8), origin


def simulate(cfg: SurveyConfig) -> list[RobotLog]:
    """Run the survey in virtual time; one log per robot."""
    world, dirt = load_world(cfg.world)

    async def main() -> list[RobotLog]:
        clock = LoopClock()
        sim = SimWorld(world, cfg.n_robots, seed=cfg.seed, dirt=dirt)
        tape = _TruthTape(sim, clock)
        fleet: list[_Host] = []
        for i, robot in enumerate(sim.robots):
            fleet.append(_Host(i, robot, clock, cfg, world, fleet, tape))
        t0 = clock.now()
        # A second of set-up (laser start-up, first scans) before the survey clock starts.
        world_run = asyncio.create_task(sim.run(clock, cfg.duration_s + 1.0, tape.on_tick))
        tasks = [asyncio.create_task(h.read_oi()) for h in fleet]
        tasks += [asyncio.create_task(h.run(t0 + 1.0)) for h in fleet]
        try:
            await world_run
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            sim.close()
        for h in fleet:
            h.finish()
        return [h.log for h in fleet]

    return run_virtual(main())


def pose_errors(estimate: F64, truth: F64) -> dict[str, float]:
    """RMS / max translational (m) and heading (deg) error of poses against truth."""
    est = np.asarray(estimate, dtype=np.float64).reshape(-1, 3)
    tru = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    if est.shape != tru.shape or est.shape[0] == 0:
        raise ValueError(f"estimate {est.shape} and truth {tru.shape} must be equal, non-empty")
    dt = np.hypot(est[:, 0] - tru[:, 0], est[:, 1] - tru[:, 1])
    dth = np.degrees(np.abs(wrap(est[:, 2] - tru[:, 2])))
    return {
        "trans_rms_m": float(np.sqrt(np.mean(dt**2))),
        "trans_p95_m": float(np.percentile(dt, 95)),
        "trans_max_m": float(dt.max()),
        "heading_rms_deg": float(np.sqrt(np.mean(dth**2))),
        "heading_max_deg": float(dth.max()),
    }


def summarize(logs: Sequence[RobotLog], wall_s: float | None = None) -> dict[str, Any]:
    """The figures of a run: per robot and over the fleet, with the odometry-only baseline."""
    robots: dict[str, Any] = {}
    scans = 0
    cpu = 0.0
    for log in logs:
        if not log.t:
            robots[log.name] = {"role": log.role, "scans": 0}
            continue
        est, tru, odo = (np.array(v) for v in (log.estimate, log.truth, log.odometry))
        entry: dict[str, Any] = {
            "role": log.role,
            "scans": len(log.t),
            "survey_s": round(log.t[-1] - log.t[0], 1),
            "distance_m": round(log.distance_m, 1),
            "laps": log.laps,
            "online": _rounded(pose_errors(est, tru)),
            "odometry_only": _rounded(pose_errors(odo, tru)),
            "scans_per_cpu_s": round(len(log.t) / log.cpu_s, 1) if log.cpu_s > 0 else None,
        }
        if log.final is not None:
            entry["after_final_optimisation"] = _rounded(pose_errors(log.final, tru))
        if log.role == "localizer":
            entry["confidence_min"] = round(float(np.min(log.confidence)), 3)
        entry.update(log.stats)
        robots[log.name] = entry
        scans += len(log.t)
        cpu += log.cpu_s
    out: dict[str, Any] = {
        "robots": robots,
        "scans": scans,
        "estimator_cpu_s": round(cpu, 2),
        "scans_per_cpu_s": round(scans / cpu, 1) if cpu > 0 else None,
    }
    if wall_s is not None:
        out["wall_s"] = round(wall_s, 1)
    return out


def _rounded(d: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 4) for k, v in d.items()}
