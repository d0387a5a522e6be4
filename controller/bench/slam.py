"""Measures SLAM relation error and speed on the Freiburg logs, against raw odometry in the
same run.

Full sensor range is used (no 5.6 m URG-04LX emulation unless ``--max-range`` is given).
``--robust`` runs each log plain and perturbed (:mod:`controller.bench.slam_robust`): odometry
noise ×3, every other scan dropped, the robots' own sensor (5.6 m, 240°), started a third of
the way in — one table of mean translational error and real-time factor.
Speed is wall time of ``Slam.add`` over every scan plus the final optimisation, on one core,
against the log's duration.

``--sim`` (and, whenever the log directory is absent, in place of the logs) measures
localization in the simulated factory instead: robots with URG-04LX lasers drive a survey over
their OI and SCIP byte links for ``--sim-minutes`` of virtual time, robot 1 mapping with SLAM
and the others tracking in the floor plan (``controller.eval.simeval``); every scan's
estimate is compared with ground truth, against odometry alone in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

from controller.eval.simeval import SurveyConfig, simulate, summarize
from controller.eval.slam_metric import Bin, Relations, analyse, read_relations, relations_within
from controller.localization.carmen import LaserRecord, laser_offset, read_log
from controller.localization.slam import Slam, SlamConfig

DEFAULT_DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "slam"
LOGS = ["intel", "aces", "fr079", "fr-clinic"]
# Kümmerle et al. 2009 (mean translational error, m): scan matching, RBPF (GMapping), graph.
PUBLISHED = {
    "intel": {"scan_matching": 0.220, "gmapping": 0.070, "graph_mapping": 0.031},
    "aces": {"scan_matching": 0.173, "gmapping": 0.060, "graph_mapping": 0.044},
    "fr079": {"scan_matching": 0.258, "gmapping": 0.061, "graph_mapping": 0.056},
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="directory of the logs")
    parser.add_argument("--logs", nargs="+", default=LOGS, choices=LOGS, help="which logs")
    parser.add_argument("--max-range", type=float, default=None, help="no-return beyond (m)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N scans")
    parser.add_argument("--sim", action="store_true", help="the simulated world, not the logs")
    parser.add_argument("--sim-minutes", type=float, default=10.0, help="survey length")
    parser.add_argument("--sim-robots", type=int, default=3, choices=[1, 2, 3])
    parser.add_argument("--sim-seed", type=int, default=0)
    from controller.bench.slam_robust import configure_robust

    configure_robust(parser)


# Issue 5's in-sim targets.
SIM_TARGETS = {"trans_rms_m": 0.03, "heading_rms_deg": 1.0, "scans_per_cpu_s": 30.0}


def bench_sim(minutes: float, robots: int, seed: int) -> dict[str, Any]:
    cfg = SurveyConfig(duration_s=60.0 * minutes, n_robots=robots, seed=seed)
    t0 = time.perf_counter()
    c0 = time.process_time()
    logs = simulate(cfg)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    out = summarize(logs)
    out["wall_s"] = round(wall, 1)
    # The whole process: world, byte links, parsers and estimators of every robot together.
    out["sim_s_per_wall_s"] = round(cfg.duration_s / wall, 1)
    out["fleet_scans_per_wall_s"] = round(out["scans"] / wall, 1)
    out["process_cpu_s"] = round(cpu, 1)
    out["targets"] = SIM_TARGETS
    return {"minutes": minutes, "robots": robots, "seed": seed, **out}


def bench_log(
    path: Path, relations: Path, max_range: float | None, limit: int | None
) -> dict[str, Any]:
    records = list(read_log(path, max_range=max_range, limit=limit))
    rel = read_relations(relations)
    return run_slam(records, rel, path.name, SlamConfig())


def run_slam(
    records: list[LaserRecord], rel_all: Relations, name: str, config: SlamConfig
) -> dict[str, Any]:
    """SLAM over ``records`` (the laser's mounting from them), scored on the relations whose
    both scans are among them, against their raw odometry."""
    rel = relations_within(rel_all, [r.stamp for r in records], 1e-3)
    if not rel.t1 or len(records) < 2:
        return {"scans": len(records), "skipped": f"{name}: no relation has both its scans here"}
    off = laser_offset(records)
    cfg = dataclasses.replace(config, sensor_offset=(float(off[0]), float(off[1]), float(off[2])))
    slam = Slam(cfg)
    path = Path(name)
    n = len(records)
    t0 = time.perf_counter()
    c0 = time.process_time()
    step = max(1, n // 10)
    for i, rec in enumerate(records):
        slam.add(rec.scan, rec.odom)
        if (i + 1) % step == 0:
            print(
                f"bench slam {path.name}: {100 * (i + 1) // n}% {time.perf_counter() - t0:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    slam.finish()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    traj = slam.trajectory()
    ours_a = analyse({r.stamp: p for r, p in zip(records, traj, strict=True)}, rel)
    odom_a = analyse({r.stamp: r.odom for r in records}, rel)
    ours, odom = ours_a.metric, odom_a.metric
    span = records[-1].scan.t - records[0].scan.t
    s = slam.stats
    return {
        "scans": n,
        "log_duration_s": round(span, 1),
        "wall_s": round(wall, 2),
        "speed_x_real_time": round(span / wall, 1),
        # CPU time of this process: the one-core figure when other work shares the machine.
        "cpu_s": round(cpu, 2),
        "speed_x_real_time_cpu": round(span / cpu, 1),
        "ours": ours.as_dict(),
        "raw_odometry": odom.as_dict(),
        # Local tracking against odometry: the relations whose scans are 1-10 s apart.
        "short_relations": {
            "ours_trans_mean_m": _gap_mean(ours_a.by_gap, SHORT_GAP_S),
            "raw_odometry_trans_mean_m": _gap_mean(odom_a.by_gap, SHORT_GAP_S),
        },
        "published_trans_mean_m": PUBLISHED.get(path.name.split(".")[0], {}),
        "laser_offset": [round(float(v), 4) for v in off],
        "nodes": s.nodes,
        "loop_closures": s.closures,
        "closure_attempts": s.closure_attempts,
        "closure_candidates": s.closure_candidates,
        "closures_unverified": s.closures_unverified,
        "place_attempts": s.place_attempts,
        "place_candidates": s.place_candidates,
        "place_verified": s.place_verified,
        "large_corrections": s.large_corrections,
        "rejected_local_matches": s.rejected,
        "recovered_local_matches": s.recovered,
    }


SHORT_GAP_S = (1.0, 10.0)


def _gap_mean(bins: list[Bin], gap: tuple[float, float]) -> float | None:
    for b in bins:
        if (b.lo, b.hi) == gap and b.count:
            return round(b.trans_mean, 4)
    return None


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.sim or not args.data.is_dir():
        return {"sim": bench_sim(args.sim_minutes, args.sim_robots, args.sim_seed)}
    if args.robust:
        from controller.bench.slam_robust import run_robust

        return run_robust(args, run_slam)
    out: dict[str, Any] = {"max_range_m": args.max_range or "full"}
    for name in args.logs:
        log = args.data / f"{name}.clf.gz"
        rel = args.data / f"{name}.relations"
        if not log.exists() or not rel.exists():
            out[name] = {"skipped": f"{log} or {rel} not found"}
            continue
        out[name] = bench_log(log, rel, args.max_range, args.limit)
    return out
