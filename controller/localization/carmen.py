"""Reader (and writer, for tests and tools) of CARMEN laser logs — FLASER and ROBOTLASER1
lines with their odometry — plain or gzipped.

FLASER is the old front-laser message: a beam count, the ranges (beams assumed evenly over
180° from −90°), then ``x y theta`` and ``odom_x odom_y odom_theta``; the odometry is the robot
pose used here.  ROBOTLASER1 is what newer CARMEN logs write: every scan carries its own start
angle, angular resolution and maximum range, and both the laser's pose and the robot's.  Their
difference is the laser's mounting (a laser ahead of the base turns on a circle when the robot
turns on the spot), returned as ``laser_offset``: the pose of the laser in the robot's frame.
The scan stays in the laser's frame; :class:`~controller.localization.slam.SlamConfig`'s
``sensor_offset`` takes the mounting into account and reports robot-base poses.
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.localization.se2 import between

F64 = npt.NDArray[np.float64]


class Message(Enum):
    FLASER = "FLASER"
    ROBOTLASER1 = "ROBOTLASER1"


@dataclass(frozen=True)
class LaserRecord:
    """One laser line: the scan (laser frame), the odometry pose of the robot base at the scan,
    the laser's pose in the base frame, and the time stamp as written."""

    stamp: str
    scan: Scan
    odom: F64
    laser_offset: F64
    message: Message = Message.FLASER


@dataclass(frozen=True)
class SensorLimits:
    """Emulating a smaller sensor: ranges beyond ``max_range`` (m) become no-return and only
    beams within ``fov`` (rad, centred straight ahead) are kept; ``None`` keeps the log's."""

    max_range: float | None = None
    fov: float | None = None

    def __post_init__(self) -> None:
        if self.max_range is not None and not self.max_range > 0:
            raise ValueError(f"max_range must be > 0 m, got {self.max_range!r}")
        if self.fov is not None and not 0 < self.fov <= 2 * np.pi:
            raise ValueError(f"fov must be in (0, 2π] rad, got {self.fov!r}")


def _open_text(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


def _scan(stamp: str, angles: F64, ranges: F64, no_return: float, limits: SensorLimits) -> Scan:
    # The no-return value is each log's maximum (81.83, 50.0, 81.91): anything at or near the
    # largest reading the sensor can report is "nothing hit", not a wall at 80 m.
    limit = float(limits.max_range) if limits.max_range is not None else np.inf
    r = ranges.copy()
    r[r >= no_return] = np.nan
    r[r > limit] = np.nan
    if limits.fov is not None:
        keep = np.abs(angles) <= limits.fov / 2 + 1e-9
        angles, r = angles[keep], r[keep]
    return Scan(
        t=float(stamp),
        angles=np.ascontiguousarray(angles),
        ranges=np.ascontiguousarray(r),
        max_range=min(limit, no_return),
        min_range=0.02,
    )


def _parse_flaser(fields: list[str], limits: SensorLimits, no_return: float) -> LaserRecord:
    n = int(fields[1])
    if n <= 0 or len(fields) < 2 + n + 9:
        raise ValueError(f"FLASER line with {n} readings has only {len(fields)} fields")
    ranges = np.array(fields[2 : 2 + n], dtype=np.float64)
    rest = fields[2 + n :]
    odom = np.array(rest[3:6], dtype=np.float64)
    stamp = rest[6]
    # 180 and 360 beams are 1° and 0.5° apart from -90°; an odd count spans both ends (181, 361).
    step = np.pi / (n - 1) if n % 2 else np.pi / n
    angles = np.asarray(-np.pi / 2 + step * np.arange(n), dtype=np.float64)
    # FLASER's own ``x y theta`` is a corrected pose in some logs, not a mounting: no offset.
    return LaserRecord(stamp, _scan(stamp, angles, ranges, no_return, limits), odom, np.zeros(3))


def _parse_robotlaser1(fields: list[str], limits: SensorLimits, no_return: float) -> LaserRecord:
    # ROBOTLASER1 type start fov res max_range accuracy remission_mode n r… m rem… laser(3)
    # robot(3) tv rv forward_safety side_safety turn_axis ipc_timestamp host logger_timestamp
    if len(fields) < 9:
        raise ValueError(f"ROBOTLASER1 line has only {len(fields)} fields")
    start, res, max_range = float(fields[2]), float(fields[4]), float(fields[5])
    n = int(fields[8])
    if n <= 0 or len(fields) < 9 + n + 1:
        raise ValueError(f"ROBOTLASER1 line with {n} readings has only {len(fields)} fields")
    ranges = np.array(fields[9 : 9 + n], dtype=np.float64)
    m = int(fields[9 + n])
    rest = fields[10 + n + m :]
    if m < 0 or len(rest) < 14:
        raise ValueError(
            f"ROBOTLASER1 line with {n} readings and {m} remissions has only {len(fields)} fields"
        )
    laser = np.array(rest[0:3], dtype=np.float64)
    robot = np.array(rest[3:6], dtype=np.float64)
    stamp = rest[11]
    if not res > 0:
        raise ValueError(f"ROBOTLASER1 angular resolution must be > 0, got {fields[4]}")
    angles = np.asarray(start + res * np.arange(n), dtype=np.float64)
    # The sensor's own maximum is a no-return too, when it is below the log-wide code.
    cut = min(no_return, max_range) if max_range > 0 else no_return
    scan = _scan(stamp, angles, ranges, cut, limits)
    return LaserRecord(stamp, scan, robot, between(robot, laser), Message.ROBOTLASER1)


def read_log(
    path: str | Path,
    max_range: float | None = None,
    no_return: float = 49.9,
    limit: int | None = None,
    fov: float | None = None,
) -> Iterator[LaserRecord]:
    """Yield every FLASER and ROBOTLASER1 record of a CARMEN log in file order.

    ``max_range`` (metres, > 0) turns longer readings into no-return (5.6 emulates a URG-04LX);
    ``fov`` (rad) keeps only the beams within it (4.19 = the URG-04LX's 240°); ``None`` keeps
    the log's.  Readings at or above ``no_return`` are the sensor's "no echo" code (the shared
    logs use 50.0 and ~81.9).  ``limit`` stops after that many scans.  A malformed line raises
    ``ValueError`` naming the file and line.
    """
    limits = SensorLimits(max_range, fov)
    if not no_return > 0:
        raise ValueError(f"no_return must be > 0 m, got {no_return!r}")
    if limit is not None and limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit!r}")
    count = 0
    with _open_text(Path(path)) as f:
        for lineno, line in enumerate(f, 1):
            if limit is not None and count >= limit:
                return
            if line.startswith("FLASER "):
                parse = _parse_flaser
            elif line.startswith("ROBOTLASER1 "):
                parse = _parse_robotlaser1
            else:
                continue
            try:
                rec = parse(line.split(), limits, no_return)
            except (ValueError, IndexError) as exc:
                raise ValueError(f"{path}:{lineno}: {exc}") from None
            yield rec
            count += 1


def laser_offset(records: list[LaserRecord], tolerance: float = 0.01) -> F64:
    """The laser's fixed pose on the robot base across ``records`` (zeros if none); raises
    ``ValueError`` if it moves by more than ``tolerance`` m (or rad) — a pan-tilt unit, or a
    log whose two poses come from different estimators, is not a fixed mounting."""
    if not records:
        return np.zeros(3)
    offs = np.array([r.laser_offset for r in records])
    med = np.median(offs, axis=0)
    dev = np.abs(offs - med).max(axis=0)
    if (dev > tolerance).any():
        k = int(np.argmax(np.abs(offs - med).max(axis=1)))
        raise ValueError(
            f"laser pose on the robot is not fixed: scan {records[k].stamp} has "
            f"{offs[k].round(4).tolist()} against {med.round(4).tolist()}"
        )
    return np.asarray(med, dtype=np.float64)


def format_robotlaser1(
    stamp: str,
    start_angle: float,
    resolution: float,
    ranges: npt.ArrayLike,
    laser_pose: npt.ArrayLike,
    robot_pose: npt.ArrayLike,
    max_range: float = 81.9,
) -> str:
    """One ROBOTLASER1 line (no remissions), as CARMEN writes it."""
    r = np.asarray(ranges, dtype=np.float64)
    lp = " ".join(f"{v:.6f}" for v in np.asarray(laser_pose, dtype=np.float64))
    rp = " ".join(f"{v:.6f}" for v in np.asarray(robot_pose, dtype=np.float64))
    rs = " ".join(f"{v:.3f}" for v in r)
    fov = resolution * max(r.size - 1, 0)
    return (
        f"ROBOTLASER1 0 {start_angle:.6f} {fov:.6f} {resolution:.6f} {max_range:.2f} 0.01 0 "
        f"{r.size} {rs} 0 {lp} {rp} 0.000000 0.000000 0.000000 0.000000 0.000000 "
        f"{stamp} nohost {stamp}"
    )
