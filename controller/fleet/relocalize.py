"""Relocalizes a robot at start-up by a global search on the map, seeded by where it should be.

A robot the fleet has just met is where its last stored pose says, or on its dock -- or
anywhere else: carried while the controller was down, pushed off its dock, or rebooted
mid-floor.  :func:`relocalize_near` matches the first scan around that seed (the localizer's
tracking window), within :data:`REGION_M` of it, and over the whole map (its global search),
and keeps the nearest answer unless a farther one explains the scan clearly better: a hall is
often alike in two places, and the seed is the best tie-breaker there is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from controller.fleet.pose import PoseTracker
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer, same_place
from oi.odometry import Pose2D

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]

#: A global answer must beat the seed's by this much confidence to be taken instead of it.
SEED_SLACK = 0.05
#: How far a robot can be from the pose it was last stored at: poses are kept every 5 s,
#: and after a crash a Create drives on until `cleanfleet halt` reaches it (under a second);
#: 0.5 m/s (its top speed) for 6 s.  Searched before the whole map: a factory has many
#: places alike, and the one near where the robot was is the likely one.
REGION_M = 3.0
#: An answer farther than REGION_M from the seed -- the robot carried off, not driven -- must
#: beat the nearer one by this much: a far place that fits a scan a little better is more
#: often a look-alike than a carried robot (measured on the factory: a robot in front of its
#: dock, truth 0.86, a place 7 m away 0.92; a wrong answer near the seed scores far lower,
#: 0.07-0.25 here, and is beaten).  A lost robot is searched for again while it tracks.
FAR_SLACK = 0.15
#: A robot's centre is at least this far from anything the map calls occupied (its body is
#: 0.17 m round; the margin allows for a map a few centimetres off).  The global search only
#: knows coarse free cells, and a pose half inside a wall can explain a scan of a dock's
#: tower better than the truth does (measured: 0.96 against 0.76, 30 cm into the wall).
CLEARANCE_M = 0.10


class Found(StrEnum):
    """Which search gave the pose a relocalization adopted."""

    SEED = "seed"  # the match around the seed was as good as any on the map
    REGION = "region"  # the search within REGION_M of the seed found a clearly better place
    GLOBAL = "global"  # the whole map's search found a clearly better place
    DOCK = "dock"  # on a home base: the best of the docks' matches (the likeliest first)


@dataclass(frozen=True)
class Relocalized:
    """A relocalization's result: the localizer, left at ``pose``, ready to track from it."""

    localizer: Localizer
    pose: Pose2D
    confidence: float
    found: Found
    seed: Pose2D


def relocalize_near(
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    seed: Pose2D,
    scan: Scan,
    odom: F64,
) -> Relocalized:
    """Where ``scan`` (taken at odometry ``odom``) puts the robot on the map.  Synchronous and
    ~100-200 ms on a factory map: run it on a worker thread."""
    loc = Localizer(occupancy, np.array([seed.x, seed.y, seed.theta]), resolution=resolution,
                    origin=origin)  # fmt: skip
    near, c_near = loc.update(scan, odom)  # the first update: the seed, matched in its window
    # The region the robot can have reached since its seed was kept; then the whole map.
    # Every distinct place each search refined is a candidate, not only its best: a hall
    # alike in two places fits the wrong one a little better as often as not (measured: the
    # truth 0.81, a place 2.9 m off 0.83), and only nearness to the seed tells them apart.
    candidates = [(near, c_near, Found.SEED)]
    for region, found_as in (((seed.x, seed.y, REGION_M), Found.REGION), (None, Found.GLOBAL)):
        for m in loc.relocalize_candidates(scan, near=region):
            if has_clearance(occupancy, resolution, origin, float(m.pose[0]), float(m.pose[1])):
                candidates.append((m.pose, m.score, found_as))
    pose, conf, found = max(candidates, key=lambda c: c[1] - _distance_cost(seed, c[0]))
    if found is not Found.SEED and same_place(pose, near):
        pose, conf, found = near, c_near, Found.SEED  # the search agrees with the tracking
    loc.pose, loc.confidence = pose.copy(), conf
    # Each answer is on a 2-degree grid, or (the seed's) pulled towards the seed by the
    # tracking's odometry prior -- and the robot has driven on since that seed was kept.
    # It stands still now: where its scan fits best, near the answer, is where it is.
    pose, conf = loc.settle(scan)
    return Relocalized(
        loc, Pose2D(float(pose[0]), float(pose[1]), float(pose[2])), float(conf), found, seed
    )


def _distance_cost(seed: Pose2D, pose: F64) -> float:
    """What an answer ``pose`` gives up against the seed for its distance: up to
    :data:`SEED_SLACK` across the region the robot can have driven (it drives at most
    ~0.4 m/s for the 5 s between two stored poses), :data:`FAR_SLACK` beyond it."""
    away = math.hypot(float(pose[0]) - seed.x, float(pose[1]) - seed.y)
    return SEED_SLACK * away / REGION_M if away <= REGION_M else FAR_SLACK


def relocalize_on_docks(
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    docks: list[Pose2D],
    scan: Scan,
    odom: F64,
) -> Relocalized:
    """Where ``scan`` puts a robot that is on one of ``docks`` (the likeliest first: the one
    nearest its last known pose): each dock's match in the localizer's tracking window, the
    first one's kept unless another's is better by :data:`SEED_SLACK`."""
    if not docks:
        raise ValueError("relocalize_on_docks needs at least one dock")
    best: tuple[Localizer, F64, float] | None = None
    for i, dock in enumerate(docks):
        loc = Localizer(occupancy, np.array([dock.x, dock.y, dock.theta]),
                        resolution=resolution, origin=origin)  # fmt: skip
        pose, conf = loc.update(scan, odom)
        slack = 0.0 if i == 0 else SEED_SLACK
        if best is None or conf > best[2] + slack:
            best = (loc, pose, float(conf))
    assert best is not None  # docks is not empty
    loc, pose, conf = best
    # A robot sits on its dock a few centimetres from the dock's pose, which the tracking's
    # prior pulls it towards: where its scan fits best is where it is.
    pose, conf = loc.settle(scan)
    if conf < loc.config.lost_threshold:
        # Its contacts touch a powered dock, yet no dock's place explains the scan (measured:
        # 0.09 for a robot Seek Dock left askew on a dock's edge, 0.7 m off its axis): search
        # as for a robot off its dock, from its own.
        other = relocalize_near(occupancy, resolution, origin, docks[0], scan, odom)
        if other.confidence > conf:
            return other
    return Relocalized(
        loc, Pose2D(float(pose[0]), float(pose[1]), float(pose[2])), conf, Found.DOCK, docks[0]
    )


def has_clearance(
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    x: float,
    y: float,
    clearance: float = CLEARANCE_M,
) -> bool:
    """A robot centred at (x, y) is on the map, on known free floor, ``clearance`` from
    anything occupied (ROS grid: row 0 at the bottom)."""
    rows, cols = occupancy.shape
    c, r = int((x - origin[0]) // resolution), int((y - origin[1]) // resolution)
    if not (0 <= r < rows and 0 <= c < cols) or not 0 <= int(occupancy[r, c]) <= 25:
        return False
    k = math.ceil(clearance / resolution)
    r0, r1, c0, c1 = max(r - k, 0), min(r + k + 1, rows), max(c - k, 0), min(c + k + 1, cols)
    ys = origin[1] + (np.arange(r0, r1) + 0.5) * resolution
    xs = origin[0] + (np.arange(c0, c1) + 0.5) * resolution
    near = np.hypot(xs[None, :] - x, ys[:, None] - y) <= clearance
    return not bool((occupancy[r0:r1, c0:c1][near] >= 65).any())


class LocalizerAdapter:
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
