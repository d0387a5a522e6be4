"""Writes a finished mission's run directory with its map, plan, pictures and report.json.

What a finished mission leaves behind for a person to look at: the map (map_server YAML +
PGM), the plan (JSON, and the planner's four-panel picture), the dirt map, the partition,
the tours and the dwell-time map as separate PNGs, per-robot timelines (state and battery
over time; the pictures are :mod:`controller.eval.run_pictures`), and ``report.json``.
Ground truth from the simulator (poses, dirt) is read here, after the fact, to score
localization (:mod:`controller.eval.truthscore`) and cleaning; the controller never sees it.
Truth, matched poses and the clock offset come from the run's recording as read back
(:class:`controller.eval.replay.RunRecord`): the MCAP file is what the scores are made from.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from controller.eval.run_pictures import (
    write_dirt_left,
    write_localization,
    write_plan_pictures,
    write_timelines,
)
from controller.eval.truthscore import (
    _rmse,
    _truth_at,
    _truth_tracks,
    laser_origins,
    localization_scores,
)

if TYPE_CHECKING:
    from controller.eval.replay import RunRecord
    from controller.fleet.fleet import Fleet
    from controller.mission.mission import Mission

F64 = npt.NDArray[np.float64]


def build_report(
    fleet: Fleet,
    mission: Mission,
    *,
    record: RunRecord | None = None,
    wall_s: float | None = None,
) -> dict[str, Any]:
    """``report.json``: the mission's figures, scored against the recording's ground truth
    (its matched poses against its truth) when it has one."""
    summary = mission.summary()
    t_start = mission.started_t
    t_end = mission.ended_t if mission.ended_t is not None else fleet.clock.now()
    truth: Sequence[Mapping[str, Any]] = () if record is None else record.truth
    clock_offset = None if record is None else record.clock_offset
    tracks = _truth_tracks(truth)
    traces = {} if record is None else record.traces
    laser_err: dict[str, F64] = {}
    host_err: dict[str, F64] = {}
    offset = None
    if tracks:
        laser_err, host_err, offset = localization_scores(
            traces, tracks, clock_offset, laser_origins(truth)
        )
    robots = []
    total_mah = 0.0
    total_pct = 0.0
    for u in fleet.units.values():
        laser_rmse = _rmse(laser_err.get(u.name))
        host_rmse = _rmse(host_err.get(u.name))
        rmse = laser_rmse if laser_rmse is not None else host_rmse
        cap = u.battery_capacity_mah
        used_pct = 100.0 * u.battery_used_mah / cap if cap else None
        total_mah += u.battery_used_mah
        total_pct += used_pct or 0.0
        robots.append(
            {
                "name": u.name,
                "final_state": u.state.value,
                "failed": u.failed,
                "battery_used_pct": used_pct,
                "battery_used_mah": u.battery_used_mah,
                "battery_capacity_mah": cap,
                "cells_done": len(u.agent.cells_done),
                "cells_skipped": len(u.agent.cells_skipped),
                # Scored on the laser's clock where its scans carry one (see
                # localization_scores); the controller's aligned clock as well, for comparison.
                "localization_rmse_m": rmse,
                "localization_rmse_host_clock_m": host_rmse,
                "localization_max_m": (
                    float(laser_err[u.name].max())
                    if laser_err.get(u.name) is not None and laser_err[u.name].size
                    else None
                ),
                "scans_matched": u.tracker.stats.matched,
                "match_ms_mean": (
                    1000.0 * u.tracker.stats.match_seconds / u.tracker.stats.matched
                    if u.tracker.stats.matched
                    else None
                ),
                # A lost robot searches the whole map (100-200 ms): how often is telling.
                "relocalized": u.tracker.stats.relocalized,
                "low_confidence_matches": u.tracker.stats.low_confidence,
                "link": u.agent.supervisor.stats.as_dict(),
            }
        )
    report: dict[str, Any] = {
        "duration_s": summary["duration_s"],
        "wall_s": wall_s,
        "status": summary["status"],
        "coverage": summary["coverage"],
        "cells_total": summary["cells_total"],
        "cells_done": summary["cells_done"],
        "dirt_remaining_frac": None,
        "dirt_removed": None,
        "dirt_remaining": None,
        "battery_used_mah_total": total_mah,
        "battery_used_pct_total": total_pct,
        "robots": robots,
        "phases": summary["phases"],
        "plans": summary["plans"],
        "replans": summary["replans"],
        "failures": summary["failures"],
        "loop_lag": fleet.lag.stats(),
        "clock_offset_s": offset,
    }
    if mission.plan is not None:
        report["plan"] = {
            "makespan_s": mission.plan.makespan_s,
            "lower_bound_s": mission.plan.lower_bound_s,
            "balance": mission.plan.balance(),
        }
    if truth:
        _score_dirt(report, mission, truth, t_start, t_end, offset or 0.0)
    return report


def _score_dirt(
    report: dict[str, Any],
    mission: Mission,
    truth: Sequence[Mapping[str, Any]],
    t_start: float,
    t_end: float,
    offset: float,
) -> None:
    """Dirt removed and left, from the truth at the start of cleaning and at the end."""
    phases = mission.stats.phases
    clean_t = phases["clean"].start if "clean" in phases else t_start
    at_clean = _truth_at(truth, clean_t + offset)
    last = truth[-1]
    if at_clean is None:
        return
    d0, d1 = at_clean["dirt"], last["dirt"]
    fell = float(d1["deposited"]) - float(d0["deposited"])
    on_floor = float(d0["remaining"]) + fell
    report["dirt_remaining"] = float(d1["remaining"])
    report["dirt_removed"] = float(d1["picked"]) - float(d0["picked"])
    report["dirt_removed_total"] = float(d1["picked"])
    all_floor = float(d1["remaining"]) / on_floor if on_floor > 0 else 0.0
    report["dirt_remaining_frac_all_floor"] = all_floor
    report["dirt_remaining_frac"] = all_floor
    c0, c1 = at_clean.get("cleanable"), last.get("cleanable")
    if c0 is not None and c1 is not None:
        # The headline: what is left of the dirt on the floor a Create 2's head can pass over
        # (the dirt on it when the clean began plus its share of what fell since).  Under the
        # machines and hard against the walls no robot of this kind reaches at all.
        there = float(c0["remaining"]) + fell * float(c1["rate_share"])
        report["dirt_on_cleanable_at_clean"] = there
        report["dirt_remaining_cleanable"] = float(c1["remaining"])
        report["dirt_remaining_frac"] = float(c1["remaining"]) / there if there > 0 else 0.0
        where = next((x["where"] for x in reversed(truth) if "where" in x), None)
        if where is not None:
            report["dirt_where"] = _where(where, there)
    # Most floor the robots cannot reach (against walls, under machines) keeps its dirt:
    # the share left on the cells the plan covered says how well the cleaning went.
    grid_line = next((x for x in reversed(truth) if "dirt_grid" in x), None)
    grid = mission.fleet.grid.grid
    if grid_line is not None and grid is not None and mission.target:
        g = grid_line["dirt_grid"]
        cells = np.asarray(g["rows_from_bottom"], dtype=np.float64)
        cm = float(g["cell_m"])
        ox, oy = (float(v) for v in g["origin"])
        total = covered = 0.0
        for k, row in enumerate(cells):
            for i, v in enumerate(row):
                x, y = ox + (i + 0.5) * cm, oy + (k + 0.5) * cm
                total += v
                try:
                    if grid.cell_of(x, y) in mission.target:
                        covered += v
                except ValueError:
                    pass
        report["dirt_left_on_covered_cells"] = covered
        report["dirt_left_elsewhere"] = total - covered


def _where(where: Mapping[str, Any], there: float) -> dict[str, float]:
    """The world's record of where the dirt on the cleanable floor lies (units, by the head's
    passes since the last night, controller.sim.dirtwhere) with each amount as a fraction of
    ``there``, the dirt on that floor when the clean began."""
    out = {k: float(where[k]) for k in ("left", "never", "once", "more", "band", "interior")}
    out["band_never"] = float(where.get("band_never", 0.0))
    for k in list(out):
        out[f"{k}_frac"] = out[k] / there if there > 0 else 0.0
    for k in ("floor_never_frac", "floor_once_frac", "floor_band_frac"):
        out[k] = float(where[k])
    return out


def write_run_dir(
    out: Path,
    fleet: Fleet,
    mission: Mission,
    *,
    record: RunRecord | None = None,
    wall_s: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write everything into ``out`` and return the report: the truth-scored parts from
    ``record`` (the run's recording read back), the rest from the fleet and the mission."""
    from controller.mapping.mapfiles import save_ros_map

    out.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    if fleet.occupancy is not None:
        occ, res, origin = fleet.occupancy
        save_ros_map(out / "map.yaml", occ[::-1], res, origin)
        files += ["map.yaml", "map.pgm"]
    if mission.plan is not None and mission.expected is not None:
        (out / "plan.json").write_text(json.dumps(mission.plan.to_json()))
        files.append("plan.json")
        files += write_plan_pictures(out, mission.plan, mission.expected)
    t1 = mission.ended_t if mission.ended_t is not None else fleet.clock.now()
    files.append(write_timelines(out, fleet, mission.started_t, t1))
    if record is not None:
        files += write_localization(out, record)
        files += write_dirt_left(out, record.truth)
    report = build_report(fleet, mission, record=record, wall_s=wall_s)
    if extra:
        report.update(extra)
    report["files"] = [*files, "report.json"]
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    return report


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
