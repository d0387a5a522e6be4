"""Summarises the experiment over runs as metrics, mean and spread per arm, targets and the
markdown table."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from controller.eval.arms import ARMS

METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "duration_s": ("duration (s)", lambda r: float(r["duration_s"])),
    "battery_used_pct": ("total battery (%)", lambda r: float(r["battery_used_pct"])),
    "battery_used_mah": ("total battery (mAh)", lambda r: float(r["battery_used_mah"])),
    "dirt_removed": ("dirt removed (units)", lambda r: float(r["dirt"]["removed"])),
    "dirt_remaining_pct": ("dirt remaining (%)", lambda r: 100.0 * r["dirt"]["remaining_frac"]),
    # Of what is left, the share on floor the inlet never passed over: what coverage, not
    # dwell, has to answer for.  Results written before this key summarise as NaN.
    "dirt_unpassed_pct": (
        "of it on floor never passed (%)",
        lambda r: 100.0 * float(r["dirt"].get("remaining_unpassed_frac", math.nan)),
    ),
    "coverage_pct": ("coverage (%)", lambda r: 100.0 * float(r["coverage"])),
}
# Reported where an arm has it (controller.eval.dirtbound): not in the table's every row.
BOUND_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "least_dirt_pct": (
        "least dirt its cleaning time could leave (%)",
        lambda r: 100.0 * float(r["dirt_bound"]["least_remaining_frac"]),
    ),
    "cleaning_robot_s": ("robot-s cleaning", lambda r: float(r["dirt_bound"]["cleaning_robot_s"])),
    "robot_s_for_target": (
        "robot-s of cleaning the dirt target needs at the least",
        lambda r: float(r["dirt_bound"]["robot_s_for_target"]),
    ),
    "paper_table_pass_pct": (
        "dirt the paper's dwell table leaves driven perfectly (%)",
        # Results written before this key existed summarise as NaN, not a KeyError.
        lambda r: 100.0 * float(r["dirt_bound"].get("paper_table_pass_frac", math.nan)),
    ),
}
# Where the dirt is left (controller.sim.dirtwhere), in points of the deposit, by the head's
# passes in the timed phase and by the 10 cm band along obstacles; results written before
# these keys do not summarise them.
WHERE_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "left_never_pct": (
        "left on floor never passed (pts)",
        lambda r: 100.0 * float(r["dirt"]["where_never_frac"]),
    ),
    "left_once_pct": (
        "left on floor passed once (pts)",
        lambda r: 100.0 * float(r["dirt"]["where_once_frac"]),
    ),
    "left_more_pct": (
        "left on floor passed more (pts)",
        lambda r: 100.0 * float(r["dirt"]["where_more_frac"]),
    ),
    "left_band_pct": (
        "left within 10 cm of an obstacle (pts)",
        lambda r: 100.0 * float(r["dirt"]["where_band_frac"]),
    ),
    "left_interior_pct": (
        "left in the interior (pts)",
        lambda r: 100.0 * float(r["dirt"]["where_interior_frac"]),
    ),
    "floor_never_pct": (
        "cleanable floor never passed (%)",
        lambda r: 100.0 * float(r["dirt"]["where_floor_never_frac"]),
    ),
    "floor_once_pct": (
        "cleanable floor passed once (%)",
        lambda r: 100.0 * float(r["dirt"]["where_floor_once_frac"]),
    ),
}
# Fleet arms only: the worst robot's localization RMSE against the world's truth.
LOC_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "worst_loc_rmse_cm": (
        "worst robot's localization RMSE (cm)",
        lambda r: 100.0 * max((v["rmse_m"] or 0.0) for v in r["localization"].values()),
    ),
}


def summarise(by_run: list[dict[str, Any]], arms: Sequence[str]) -> dict[str, Any]:
    """Mean and sample standard deviation of every metric over the runs, per arm."""
    out: dict[str, Any] = {}
    for arm in arms:
        results = [r["arms"][arm] for r in by_run if arm in r["arms"]]
        if not results:
            continue  # every run of this arm failed: nothing to summarise
        stats: dict[str, Any] = {"label": ARMS[arm], "n": len(results)}
        metrics = dict(METRICS)
        if all("dirt_bound" in r for r in results):
            metrics.update(BOUND_METRICS)
        if all("where_total" in r["dirt"] for r in results):
            metrics.update(WHERE_METRICS)
        if all(r.get("localization") for r in results):
            metrics.update(LOC_METRICS)
        for key, (_, get) in metrics.items():
            v = np.array([get(r) for r in results], dtype=np.float64)
            std = float(v.std(ddof=1)) if v.size > 1 else 0.0
            stats[key] = {"mean": float(v.mean()), "std": std, "values": v.tolist()}
        stats["all_docked"] = all(bool(r["all_docked"]) for r in results)
        stats["robots"] = int(results[0].get("n_robots", 1))
        out[arm] = stats
    return out


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets on the means: the paper's shape for (b), (c) better than (b)."""

    def m(arm: str, key: str) -> float:
        return float(summary[arm][key]["mean"])

    out: dict[str, Any] = {}
    if "a" in summary and "b" in summary:
        ratio = m("b", "duration_s") / m("a", "duration_s")
        battery = m("b", "battery_used_pct") / m("a", "battery_used_pct")
        out["b_duration_over_a"] = {"value": ratio, "target": "<= 0.4", "met": ratio <= 0.4}
        out["b_battery_over_a"] = {
            "value": battery,
            "target": "0.75 .. 1.25",
            "met": 0.75 <= battery <= 1.25,
        }
    if "b" in summary:
        left = m("b", "dirt_remaining_pct")
        out["b_dirt_remaining_pct"] = {"value": left, "target": "<= 2", "met": left <= 2.0}
        if "least_dirt_pct" in summary["b"]:
            # What the head's physics allows: the least dirt (b)'s own cleaning time could
            # leave, and how long (b)'s robots would have to clean, doing nothing else, to
            # leave 2 % -- against the duration (b) may take.
            need = m("b", "robot_s_for_target") / float(summary["b"].get("robots", 1))
            out["b_dirt_remaining_pct"]["bound"] = {
                "least_possible_pct": m("b", "least_dirt_pct"),
                "paper_table_pass_pct": m("b", "paper_table_pass_pct"),
                "makespan_for_2pct_s": need,
                "duration_limit_s": 0.4 * m("a", "duration_s") if "a" in summary else None,
            }
    if "b" in summary and "c" in summary:
        for key in ("duration_s", "battery_used_pct"):
            v = m("c", key) / m("b", key)
            out[f"c_{key}_over_b"] = {"value": v, "target": "< 1", "met": v < 1.0}
        dl = m("c", "dirt_remaining_pct") - m("b", "dirt_remaining_pct")
        out["c_minus_b_dirt_remaining_pct"] = {"value": dl, "target": "<= 0", "met": dl <= 0.0}
    return out


def markdown_table(summary: dict[str, Any]) -> str:
    """Mean ± std over the runs, one row per arm; then, where the results have it, where
    the dirt is left."""
    names = {k: v[0] for k, v in METRICS.items()}
    if summary and all("least_dirt_pct" in s for s in summary.values()):
        names["least_dirt_pct"] = "least possible dirt (%)"
    if any("worst_loc_rmse_cm" in s for s in summary.values()):
        names["worst_loc_rmse_cm"] = "worst robot's localization RMSE (cm)"  # fleet arms
    out = _table(summary, names)
    if summary and all("left_never_pct" in s for s in summary.values()):
        out += "\n\nWhere the dirt is left:\n\n" + _table(
            summary, {k: v[0] for k, v in WHERE_METRICS.items()}
        )
    return out


def _table(summary: dict[str, Any], names: dict[str, str]) -> str:
    keys = list(names)
    head = "| arm | runs | " + " | ".join(names[k] for k in keys) + " |"
    rule = "|" + "---|" * (len(keys) + 2)
    rows = [head, rule]
    for arm, s in summary.items():
        cells = []
        for k in keys:
            if k not in s:
                cells.append("—")
                continue
            mean, std = s[k]["mean"], s[k]["std"]
            if math.isnan(mean):
                cells.append("—")  # results from before the metric existed
                continue
            digits = 0 if abs(mean) >= 100 else 1
            cells.append(f"{mean:.{digits}f} ± {std:.{digits}f}")
        rows.append(f"| ({arm}) {s['label']} | {s['n']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def targets_text(targets: dict[str, Any]) -> str:
    lines = []
    for key, t in targets.items():
        mark = "met" if t["met"] else "NOT met"
        lines.append(f"- {key}: {t['value']:.3f} (target {t['target']}) — {mark}")
        b = t.get("bound")
        if b:
            limit = b["duration_limit_s"]
            lines.append(
                f"  - the head's physics: (b)'s cleaning time could leave no less than "
                f"{b['least_possible_pct']:.1f} % even spread perfectly over the cells; 2 % "
                f"needs its robots to clean {b['makespan_for_2pct_s']:.0f} s each without a "
                "break"
                + (f" (the duration target allows {limit:.0f} s)" if limit is not None else "")
            )
            table = b.get("paper_table_pass_pct")
            if table is not None and math.isfinite(table):
                lines.append(
                    "  - the paper's dwell table: every cleanable point passed once under the "
                    "head at cleaning speed, with the table's dwell for its cell's true dirt, "
                    f"would leave {table:.1f} % (its cells below 13 counts get no dwell)"
                )
    return "\n".join(lines)
