"""Tracks a robot's map pose as the last scan-matched pose carried forward by odometry."""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from oi.odometry import Pose2D

F64 = npt.NDArray[np.float64]

#: Runs a match elsewhere (:meth:`controller.fleet.matchpool.MatchPool.offload_for`):
#: ``(matcher, scan, odom) -> (pose, confidence, seconds)``, or None when it does not take
#: this one, and the tracker matches on its thread.
Offload = Callable[[Any, Scan, F64], Awaitable[tuple[F64, float, float] | None]]

#: A match at least this good vouches for the pose (the localizer's confidence is the mean
#: likelihood-field value of the returns: above ~0.5 about half of them sit on a mapped wall).
VOUCH_CONFIDENCE = 0.5


class PoseQuality(StrEnum):
    """How far the tracker's map pose can be trusted (``status`` shows it per robot)."""

    #: No scan has been matched since the pose was set: it is the dock, a stored pose or the
    #: caller's word, carried forward by odometry.
    ASSUMED = "assumed"
    #: The last match scored at least :data:`VOUCH_CONFIDENCE`: the localizer vouches for it.
    TRACKING = "tracking"
    #: Matches are being made but the last one scored below :data:`VOUCH_CONFIDENCE`.
    LOW = "low"


def pose_array(p: Pose2D) -> F64:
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
    match_seconds: float = 0.0  # wall time spent matching (in the thread or the worker)
    in_workers: int = 0  # matches made in a worker process (controller.fleet.matchpool)
    worker_failures: int = 0  # matches the worker pool gave up on, made on a thread instead
    low_confidence: int = 0
    relocalized: int = 0  # global searches of a localizer that reported itself lost
    start_relocalized: int = 0  # global searches on start (a map set, or one requested)
    waited_odometry: int = 0  # scans that waited for the odometry of their moment to arrive

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


#: Scans matched after a relocalization whether the robot moves or not.
SETTLE_MATCHES = 3

_serial = itertools.count()


class PoseTracker:
    """Map pose = the last scan-matched pose, carried forward by odometry since that scan.

    ``matcher`` is any object with ``update(scan, odom) -> (pose, confidence)`` (a
    :class:`Localizer`, or the survey's SLAM adapter); it runs in a worker process when an
    :data:`Offload` is given and takes it, else on a thread pool, one match per robot in flight, and only when the robot moved ``every_m`` or turned
    ``every_rad`` since the last match, so an idle fleet costs nothing and a moving one is
    matched at least that often.
    """

    def __init__(self, start: Pose2D, every_m: float, every_rad: float, name: str = "") -> None:
        #: This tracker's key in a match pool: unique in the process (fleets may share names).
        self.key = f"{name or 'robot'}#{next(_serial)}"
        self.anchor_map = pose_array(start)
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
        self._matched = False  # a match was adopted since the last reset
        self._settle = 0  # scans still to match though the robot stands still
        #: Awaited before a match's answer is taken: the latency a real-time run has,
        #: injected on virtual time (controller.fleet.latency); None in a real fleet.
        self.answer_delay: Callable[[], Awaitable[None]] | None = None

    @property
    def quality(self) -> PoseQuality:
        """Whether the localizer vouches for the pose now (see :class:`PoseQuality`)."""
        if self.matcher is None or not self._matched:
            return PoseQuality.ASSUMED
        return PoseQuality.TRACKING if self.confidence >= VOUCH_CONFIDENCE else PoseQuality.LOW

    @property
    def vouched(self) -> bool:
        """The pose comes from a match the localizer is confident in (a cell may count)."""
        return self.quality is PoseQuality.TRACKING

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
        self.anchor_map = pose_array(map_pose)
        self.anchor_odom = pose_array(odom)
        self._last_odom = None
        self._matched = False

    def adopt(self, map_pose: Pose2D, odom: Pose2D, confidence: float) -> None:
        """Take a pose found by a search at ``odom`` (a relocalization) as a match."""
        self.reset(map_pose, odom)
        self._last_odom = pose_array(odom)
        self.confidence = float(confidence)
        self._matched = True
        # A search's answer is a few centimetres off (measured after restarts: up to 7 cm);
        # the next scans, matched from it even if the robot stands still, settle it.
        self._settle = SETTLE_MATCHES

    def wants(self, odom: Pose2D) -> bool:
        if self.matcher is None:
            return False
        if self._busy:
            self.stats.skipped_busy += 1
            return False
        if self._last_odom is None:
            return True
        if self._settle > 0:
            self._settle -= 1
            return True
        if self.moved_enough(self._last_odom, odom):
            return True
        self.stats.skipped_still += 1
        return False

    def moved_enough(self, last: F64, odom: Pose2D) -> bool:
        """``odom`` is ``every_m`` or ``every_rad`` from ``last``: the distance and the turn of
        ``between(last, odom)`` in scalars (the distance is the same in either frame), as this
        runs on every scan of every robot and numpy costs ~10x on three numbers."""
        lx, ly, lth = last.tolist()
        turn = (odom.theta - lth + math.pi) % (2.0 * math.pi) - math.pi
        return math.hypot(odom.x - lx, odom.y - ly) >= self.every_m or abs(turn) >= self.every_rad

    async def match(
        self,
        scan: Scan,
        odom: Pose2D,
        t: float,
        executor: ThreadPoolExecutor | None,
        offload: Offload | None = None,
    ) -> F64 | None:
        """Match ``scan`` (taken at ``odom``) and take its pose: by ``offload`` (a worker
        process) if it takes this matcher, else on ``executor`` (a thread).  Returns the pose
        taken, or None when the matcher was swapped meanwhile and the answer dropped."""
        matcher = self.matcher
        od = pose_array(odom)
        self._busy = True
        try:
            found = None if offload is None else await offload(matcher, scan, od)
            if found is None:

                def work() -> tuple[F64, float, float]:
                    t0 = time.perf_counter()
                    pose, conf = matcher.update(scan, od)
                    spent = time.perf_counter() - t0
                    return np.asarray(pose, dtype=np.float64), float(conf), spent

                loop = asyncio.get_running_loop()
                found = await loop.run_in_executor(executor, work)
            if self.answer_delay is not None:
                await self.answer_delay()
            pose, conf, spent = found
        finally:
            self._busy = False
        if matcher is not self.matcher:
            return None  # the matcher was swapped while this ran (survey → localization)
        self.stats.matched += 1
        self.stats.match_seconds += spent
        self.anchor_map = pose
        self.anchor_odom = od
        self._last_odom = od
        self.confidence = conf
        self._matched = True
        dev = math.nan if scan.device_t is None else float(scan.device_t)
        self.trace.append((t, float(pose[0]), float(pose[1]), float(pose[2]), dev))
        if len(self.trace) > 200_000:
            del self.trace[:100_000]
        return pose
