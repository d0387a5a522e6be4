"""`cleanfleet slam-eval poses.txt LOG.relations` — the Freiburg benchmark metric."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from controller.eval.slam_metric import evaluate, read_poses, read_relations


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("poses", type=Path, help="timestamp x y theta per line")
    parser.add_argument("relations", type=Path, help="Freiburg .relations file")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args: argparse.Namespace) -> int:
    try:
        metric = evaluate(read_poses(args.poses), read_relations(args.relations))
    except (KeyError, ValueError) as exc:
        print(f"slam-eval: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(metric.as_dict()))
    else:
        print(
            f"translational error {metric.trans_mean:.4f} ± {metric.trans_std:.4f} m, "
            f"rotational error {metric.rot_mean_deg:.3f} ± {metric.rot_std_deg:.3f} deg "
            f"over {metric.count} relations"
        )
    return 0
