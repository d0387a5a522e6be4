"""Localization error against injected latency: late scans, late odometry, late match answers.

Each setting runs the same seeded survey mission on virtual time
(:func:`controller.eval.latency_protocol.run_latency_mission`) with one
:class:`~controller.fleet.latency.LatencyInjection`; the baseline is the same mission with
none, in the same run.  The figures are each robot's present-pose RMSE and heading RMSE
against the world's truth and the scan lag each robot learnt.  Virtual time: the machine's
load changes the wall time only, never the figures (docs/benchmarks.md §7).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from controller.eval.latency_protocol import run_latency_mission
from controller.fleet.latency import LatencyInjection
from controller.sim.worldfile import DEFAULT_WORLD

#: The protocol's settings, by name: what a real-time run's scheduling does to each path.
SETTINGS: dict[str, LatencyInjection] = {
    "match 0.1": LatencyInjection(match_delay_s=0.1),
    "match 0.2": LatencyInjection(match_delay_s=0.2),
    "match 0.05+U(0.15)": LatencyInjection(match_delay_s=0.05, match_jitter_s=0.15),
    "scan 0.02": LatencyInjection(scan_delay_s=0.02),
    "scan 0.05": LatencyInjection(scan_delay_s=0.05),
    "scan 0.1": LatencyInjection(scan_delay_s=0.1),
    "scan 0.2": LatencyInjection(scan_delay_s=0.2),
    "scan 0.05+U(0.15)": LatencyInjection(scan_delay_s=0.05, scan_jitter_s=0.15),
    "odom 0.05": LatencyInjection(odom_delay_s=0.05),
    "odom 0.1": LatencyInjection(odom_delay_s=0.1),
    "odom 0.02+U(0.05)": LatencyInjection(odom_delay_s=0.02, odom_jitter_s=0.05),
    "all": LatencyInjection(
        scan_delay_s=0.1,
        scan_jitter_s=0.05,
        odom_delay_s=0.01,
        odom_jitter_s=0.02,
        match_delay_s=0.05,
        match_jitter_s=0.1,
    ),
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", type=Path, default=DEFAULT_WORLD)
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--passes", type=int, default=1, help="survey passes per mission")
    parser.add_argument(
        "--explore", action="store_true", help="the first robot maps the floor (no floor plan)"
    )
    parser.add_argument(
        "--only",
        default="",
        help=f"comma-separated setting names (default all: {', '.join(SETTINGS)})",
    )


def _row(out: dict[str, Any]) -> dict[str, Any]:
    robots = out["robots"].values()
    heading = [r["heading_rmse_deg"] for r in robots if r["heading_rmse_deg"] is not None]
    return {
        "status": out["status"],
        "sim_s": round(out["sim_s"], 1),
        "worst_rmse_m": out["worst_rmse_m"],
        "worst_heading_rmse_deg": max(heading) if heading else None,
        "scan_lag_s": [r["scan_lag_s"] for r in robots],
        "wall_s": round(out["wall_s"], 1),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(SETTINGS)
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise SystemExit(f"--only: unknown settings {unknown} (known: {', '.join(SETTINGS)})")

    def mission(injection: LatencyInjection | None) -> dict[str, Any]:
        out = run_latency_mission(
            args.world,
            injection,
            robots=args.robots,
            seed=args.seed,
            passes=args.passes,
            explore=args.explore,
        )
        return _row(out)

    return {
        "world": str(args.world),
        "robots": args.robots,
        "seed": args.seed,
        "explore": args.explore,
        "baseline": mission(None),
        "settings": {n: mission(SETTINGS[n]) for n in names},
    }
