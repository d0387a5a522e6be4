"""The SLAM robustness protocol (`cleanfleet bench slam --robust`): each log plain and perturbed,
one table of mean translational error and real-time factor.

Variants, each applied to the log as recorded:

- ``plain``: as recorded, full range.
- ``odom-x3``: every odometry increment between consecutive scans perturbed with zero-mean
  Gaussian noise of √8 × the SLAM's own odometry model's proportional terms (10 % of the
  distance, 5°/m and 10 % of the turn): if the log's odometry were as noisy as the model
  says, its error would now be three times that (variances add: 1 + 8 = 3²).  Seeded.
- ``every-other``: every other scan dropped (half the scan rate, twice the motion between
  scans); scored on the relations whose both scans are kept.
- ``urg``: the robots' own sensor, a URG-04LX: no return beyond 5.6 m and 240° of field
  (the shared logs have 180°, so only the range cap bites).
- ``from-third``: the log started a third of the way in (no early map to close against).

Every variant is scored on the relations whose both scans it keeps, against its own raw
odometry, with the real-time factor of its CPU time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from enum import Enum
from typing import Any

import numpy as np

from controller.eval.slam_metric import Relations, read_relations
from controller.localization.carmen import LaserRecord, read_log
from controller.localization.se2 import between, compose
from controller.localization.slam import OdometryNoise, SlamConfig

URG_RANGE_M = 5.6
URG_FOV_RAD = np.radians(240.0)


class Variant(Enum):
    PLAIN = "plain"
    ODOM_X3 = "odom-x3"
    EVERY_OTHER = "every-other"
    URG = "urg"
    FROM_THIRD = "from-third"


def configure_robust(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robust", action="store_true", help="the robustness protocol table")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[v.value for v in Variant],
        choices=[v.value for v in Variant],
        help="which variants of --robust (default: all)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the odometry noise")


def noisy_odometry(records: list[LaserRecord], factor: float, seed: int) -> list[LaserRecord]:
    """``records`` with each odometry increment perturbed so the model's std grows ×factor."""
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor!r}")
    if not records:
        return []
    m = OdometryNoise()
    k = float(np.sqrt(factor**2 - 1.0))
    rng = np.random.default_rng(seed)
    odom = np.array([r.odom for r in records])
    inc = between(odom[:-1], odom[1:])
    d = np.hypot(inc[:, 0], inc[:, 1])
    sig_t = k * m.trans_per_m * d
    sig_r = k * (m.rot_per_rad * np.abs(inc[:, 2]) + m.rot_per_m * d)
    noisy = inc + np.column_stack(
        (
            rng.normal(0, 1, d.size) * sig_t,
            rng.normal(0, 1, d.size) * sig_t,
            rng.normal(0, 1, d.size) * sig_r,
        )
    )
    out = [records[0]]
    pose = odom[0]
    for rec, step in zip(records[1:], noisy, strict=True):
        pose = compose(pose, step)
        out.append(dataclasses.replace(rec, odom=pose))
    return out


def variant_records(path: Any, variant: Variant, seed: int, limit: int | None) -> list[LaserRecord]:
    if variant is Variant.URG:
        return list(read_log(path, max_range=URG_RANGE_M, fov=URG_FOV_RAD, limit=limit))
    records = list(read_log(path, limit=limit))
    if variant is Variant.ODOM_X3:
        return noisy_odometry(records, 3.0, seed)
    if variant is Variant.EVERY_OTHER:
        return records[::2]
    if variant is Variant.FROM_THIRD:
        return records[len(records) // 3 :]
    return records


def table(results: dict[str, dict[str, Any]], variants: list[Variant]) -> str:
    """Markdown: one row per log, per variant the mean translational error (m), the rotational
    (°) and the CPU real-time factor."""
    head = "| log | " + " | ".join(v.value for v in variants) + " |"
    rows = [head, "|---" * (len(variants) + 1) + "|"]
    for log, by_variant in results.items():
        cells = []
        for v in variants:
            r = by_variant.get(v.value)
            if r is None or "ours" not in r:
                cells.append("—")
                continue
            o = r["ours"]
            cells.append(
                f"{o['trans_mean_m']:.3f} m, {o['rot_mean_deg']:.2f}°, "
                f"{r['speed_x_real_time_cpu']:.0f}×"
            )
        rows.append(f"| {log} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


RunSlam = Callable[[list[LaserRecord], Relations, str, SlamConfig], dict[str, Any]]


def run_robust(args: argparse.Namespace, run_slam: RunSlam) -> dict[str, Any]:
    """Every log of ``args.logs`` in every variant, each run by ``run_slam``
    (:func:`controller.bench.slam.run_slam`)."""
    variants = [Variant(v) for v in args.variants]
    results: dict[str, dict[str, Any]] = {}
    for name in args.logs:
        log = args.data / f"{name}.clf.gz"
        rel_path = args.data / f"{name}.relations"
        if not log.exists() or not rel_path.exists():
            results[name] = {"skipped": {"reason": f"{log} or {rel_path} not found"}}
            continue
        rel = read_relations(rel_path)
        results[name] = {}
        for v in variants:
            records = variant_records(log, v, args.seed, args.limit)
            r = run_slam(records, rel, f"{name}:{v.value}", SlamConfig())
            results[name][v.value] = r
            # One line per finished run on stderr: a long protocol's partial results survive.
            print(
                f"bench slam --robust {name} {v.value}: {json.dumps(r)}",
                file=sys.stderr,
                flush=True,
            )
    return {
        "variants": [v.value for v in variants],
        "seed": args.seed,
        "results": results,
        "table_markdown": table(results, variants),
    }
