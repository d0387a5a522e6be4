"""`cleanfleet slam-eval poses.txt LOG.relations` — the Freiburg benchmark metric, its
breakdown by minute of the log and by time gap, and optionally a picture of the worst errors."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from controller.eval.slam_metric import DEFAULT_TOLERANCE_S, analyse, read_poses, read_relations


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("poses", type=Path, help="timestamp x y theta per line")
    parser.add_argument("relations", type=Path, help="Freiburg .relations file")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=DEFAULT_TOLERANCE_S,
        help=f"seconds a relation stamp may be from its pose's stamp (default {DEFAULT_TOLERANCE_S})",
    )
    parser.add_argument("--picture", type=Path, help="write a PNG: trajectory + worst relations")
    parser.add_argument("--map", type=Path, help="ROS map YAML drawn behind the picture")
    parser.add_argument("--worst", type=int, default=25, help="relations drawn and listed")


def run(args: argparse.Namespace) -> int:
    if not args.tolerance >= 0:
        print(f"slam-eval: --tolerance must be >= 0 s, got {args.tolerance}", file=sys.stderr)
        return 2
    if args.worst < 0:
        print(f"slam-eval: --worst must be >= 0, got {args.worst}", file=sys.stderr)
        return 2
    try:
        poses = read_poses(args.poses)
        rel = read_relations(args.relations)
        a = analyse(poses, rel, args.tolerance)
    except (KeyError, ValueError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"slam-eval: {msg}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"slam-eval: {exc}", file=sys.stderr)
        return 1
    if args.picture is not None:
        from controller.eval.slam_picture import render_errors
        from controller.localization.occupancy import load_map

        try:
            occ = load_map(args.map) if args.map is not None else None
        except (OSError, ValueError, KeyError) as exc:
            print(f"slam-eval: map {args.map}: {exc}", file=sys.stderr)
            return 1
        traj = np.array([poses[k] for k in sorted(poses, key=float)]).reshape(-1, 3)
        render_errors(args.picture, traj, a, args.worst, occ, title=args.poses.name)
    m = a.metric
    if args.json:
        print(json.dumps(a.as_dict(rel, worst=min(args.worst, 10))))
        return 0
    print(
        f"translational error {m.trans_mean:.4f} ± {m.trans_std:.4f} m, "
        f"rotational error {m.rot_mean_deg:.3f} ± {m.rot_std_deg:.3f} deg "
        f"over {m.count} relations"
    )
    print("by minute of the log the relation starts in:")
    for b in a.by_minute:
        print(
            f"  minute {int(b.lo // 60):3d}: {b.count:5d} relations  "
            f"{b.trans_mean:.4f} m  {b.rot_mean_deg:.3f} deg"
        )
    print("by time gap between the two scans:")
    for b in a.by_gap:
        hi = f"{b.hi:g}" if np.isfinite(b.hi) else "inf"
        print(
            f"  {b.lo:g}-{hi} s: {b.count:5d} relations  "
            f"{b.trans_mean:.4f} m  {b.rot_mean_deg:.3f} deg"
        )
    return 0
