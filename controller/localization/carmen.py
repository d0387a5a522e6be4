"""Reader for CARMEN laser logs (FLASER + odometry), plain or gzipped."""

from __future__ import annotations

import gzip
import io
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan


@dataclass(frozen=True)
class LaserRecord:
    """One FLASER line: the scan, the odometry pose at the scan, and the time stamp as written."""

    stamp: str
    scan: Scan
    odom: npt.NDArray[np.float64]


def _open_text(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


def _parse_flaser(fields: list[str], max_range: float | None, no_return_eps: float) -> LaserRecord:
    n = int(fields[1])
    if n <= 0 or len(fields) < 2 + n + 9:
        raise ValueError(f"FLASER line with {n} readings has only {len(fields)} fields")
    ranges = np.array(fields[2 : 2 + n], dtype=np.float64)
    rest = fields[2 + n :]
    odom = np.array(rest[3:6], dtype=np.float64)
    stamp = rest[6]
    # The no-return value is each log's maximum (81.83, 50.0, 81.91): anything at or near the
    # largest reading the sensor can report is "nothing hit", not a wall at 80 m.
    # 180 and 360 beams are 1° and 0.5° apart from -90°; an odd count spans both ends (181, 361).
    step = np.pi / (n - 1) if n % 2 else np.pi / n
    angles = np.asarray(-np.pi / 2 + step * np.arange(n), dtype=np.float64)
    limit = float(max_range) if max_range is not None else np.inf
    r = ranges.copy()
    r[r >= no_return_eps] = np.nan
    r[r > limit] = np.nan
    scan = Scan(
        t=float(stamp),
        angles=angles,
        ranges=r,
        max_range=min(limit, no_return_eps),
        min_range=0.02,
    )
    return LaserRecord(stamp=stamp, scan=scan, odom=odom)


def read_log(
    path: str | Path,
    max_range: float | None = None,
    no_return: float = 49.9,
    limit: int | None = None,
) -> Iterator[LaserRecord]:
    """Yield every FLASER record of a CARMEN log in file order.

    ``max_range`` (metres, > 0) turns longer readings into no-return (5.6 emulates a URG-04LX);
    ``None`` keeps the log's full range.  Readings at or above ``no_return`` are the sensor's
    "no echo" code (the shared logs use 50.0 and ~81.9).  ``limit`` stops after that many scans.
    """
    if max_range is not None and not max_range > 0:
        raise ValueError(f"max_range must be > 0 m, got {max_range!r}")
    if not no_return > 0:
        raise ValueError(f"no_return must be > 0 m, got {no_return!r}")
    if limit is not None and limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit!r}")
    count = 0
    with _open_text(Path(path)) as f:
        for line in f:
            if limit is not None and count >= limit:
                return
            if not line.startswith("FLASER"):
                continue
            yield _parse_flaser(line.split(), max_range, no_return)
            count += 1
