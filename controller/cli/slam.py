"""`cleanfleet slam LOG.clf[.gz] --out poses.txt [--map out.yaml]` — offline SLAM on a CARMEN
log (FLASER or ROBOTLASER1 lines); the poses written are the robot base's."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from controller.localization.carmen import laser_offset, read_log
from controller.localization.occupancy import save_map
from controller.localization.slam import Slam, SlamConfig


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log", type=Path, help="CARMEN log (.clf or .clf.gz) with FLASER or ROBOTLASER1 lines"
    )
    parser.add_argument("--out", type=Path, required=True, help="poses file: timestamp x y theta")
    parser.add_argument("--map", type=Path, help="also write the map as ROS map_server YAML + PGM")
    parser.add_argument(
        "--max-range",
        type=float,
        default=None,
        help="treat longer readings as no-return (5.6 emulates a URG-04LX; default: full range)",
    )
    parser.add_argument(
        "--fov",
        type=float,
        default=None,
        help="keep only the beams within this field of view, degrees (240 emulates a URG-04LX)",
    )
    parser.add_argument(
        "--laser-offset",
        type=float,
        nargs=3,
        metavar=("X", "Y", "THETA"),
        help="laser pose on the robot base (m, m, rad); default: from ROBOTLASER1 lines, else 0",
    )
    parser.add_argument("--limit", type=int, default=None, help="only the first N scans")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    if args.max_range is not None and not args.max_range > 0:
        print(f"--max-range must be > 0 m, got {args.max_range}", file=sys.stderr)
        return 2
    if args.fov is not None and not 0 < args.fov <= 360:
        print(f"--fov must be in (0, 360] degrees, got {args.fov}", file=sys.stderr)
        return 2
    fov = np.radians(args.fov) if args.fov is not None else None
    try:
        records = list(read_log(args.log, max_range=args.max_range, limit=args.limit, fov=fov))
        offset = (
            np.asarray(args.laser_offset, dtype=np.float64)
            if args.laser_offset is not None
            else laser_offset(records)
        )
    except (OSError, ValueError) as exc:
        print(f"slam: {exc}", file=sys.stderr)
        return 1
    if not records:
        print(f"{args.log}: no FLASER or ROBOTLASER1 lines", file=sys.stderr)
        return 1
    slam = Slam(SlamConfig(sensor_offset=(float(offset[0]), float(offset[1]), float(offset[2]))))
    t0 = time.perf_counter()
    n = len(records)
    next_pct = 5
    for i, rec in enumerate(records, 1):
        slam.add(rec.scan, rec.odom)
        if not args.quiet and 100 * i >= next_pct * n:
            s = slam.stats
            print(
                f"slam: {100 * i // n:3d}%  {i}/{n} scans  {s.nodes} nodes  "
                f"{s.closures} closures  {time.perf_counter() - t0:.1f} s",
                file=sys.stderr,
                flush=True,
            )
            next_pct += 5
    slam.finish()
    poses = slam.trajectory()
    with open(args.out, "w") as f:
        for rec, p in zip(records, poses, strict=True):
            x, y, th = (round(float(v), 6) + 0.0 for v in p)  # + 0.0: no "-0.000000"
            f.write(f"{rec.stamp} {x:.6f} {y:.6f} {th:.6f}\n")
    if args.map is not None:
        save_map(args.map, slam.occupancy())
    if not args.quiet:
        dt = time.perf_counter() - t0
        span = records[-1].scan.t - records[0].scan.t
        print(
            f"slam: {n} scans in {dt:.1f} s ({span / dt if dt > 0 else 0:.1f}x real time), "
            f"{slam.stats.closures} loop closures -> {args.out}",
            file=sys.stderr,
        )
    return 0
