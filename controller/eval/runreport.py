"""The run directory — map, plan pictures, robot timelines and report.json.

What a finished mission leaves behind for a person to look at: the map (map_server YAML +
PGM), the plan (JSON, and the planner's four-panel picture), the dirt map, the partition,
the tours and the dwell-time map as separate PNGs, per-robot timelines (state and battery
over time), and ``report.json``.  Ground truth from the simulator (poses, dirt) is read here,
after the fact, to score localization and cleaning; the controller never sees it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from scipy import ndimage

from planner.grid import Grid
from planner.plan import Plan

if TYPE_CHECKING:
    from controller.fleet.fleet import Fleet
    from controller.mission.mission import Mission
    from controller.sim.world import World

F64 = npt.NDArray[np.float64]
_WALL = "#3b3b3b"
_COLOURS = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#b07aa1", "#edc948", "#76b7b2",
            "#ff9da7", "#9c755f", "#bab0ac"]  # fmt: skip
_STATE_COLOURS = {
    "connecting": "#bab0ac", "idle": "#d4d4d4", "survey": "#76b7b2", "clean": "#59a14f",
    "docking": "#edc948", "charging": "#4e79a7", "paused": "#b07aa1", "stale": "#ff9da7",
    "fault": "#e15759", "estop": "#000000",
}  # fmt: skip


# --- ground truth --------------------------------------------------------------------------


def read_truth(path: str | Path) -> list[dict[str, Any]]:
    """The simulator's JSON-lines side file (a torn last line is skipped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _truth_tracks(truth: Sequence[Mapping[str, Any]]) -> dict[str, F64]:
    """Per robot an (n, 4) array of t, x, y, theta from the truth lines."""
    rows: dict[str, list[list[float]]] = {}
    for line in truth:
        for r in line.get("robots", []):
            rows.setdefault(r["name"], []).append([float(line["t"]), *map(float, r["pose"])])
    return {k: np.array(v) for k, v in rows.items()}


def localization_errors(trace: F64, track: F64, offset: float) -> F64:
    """Position error (m) of each matched pose against the truth interpolated at t + offset."""
    if len(trace) == 0 or len(track) < 2:
        return np.zeros(0)
    t = trace[:, 0] + offset
    ok = (t >= track[0, 0]) & (t <= track[-1, 0])
    if not ok.any():
        return np.zeros(0)
    tx = np.interp(t[ok], track[:, 0], track[:, 1])
    ty = np.interp(t[ok], track[:, 0], track[:, 2])
    err: F64 = np.hypot(trace[ok, 1] - tx, trace[ok, 2] - ty)
    return err


def align_offset(
    traces: Mapping[str, F64],
    tracks: Mapping[str, F64],
    guess: float,
    span: float = 1.0,
    step: float = 0.01,
) -> float:
    """The clock offset (truth time − controller time) that best explains the matched poses.

    Two processes keep two clocks; the controller learns their offset to within the truth
    file's period at start-up, and this search over ``guess ± span`` pins it down.
    """
    best, best_err = guess, math.inf
    for off in np.arange(guess - span, guess + span + step / 2, step):
        errs = [
            localization_errors(traces[n], tracks[n], float(off)) for n in traces if n in tracks
        ]
        allerr = np.concatenate(errs) if errs else np.zeros(0)
        if allerr.size == 0:
            continue
        rmse = float(np.sqrt(np.mean(allerr**2)))
        if rmse < best_err:
            best, best_err = float(off), rmse
    return best


def laser_origins(
    truth: Sequence[Mapping[str, Any]],
) -> dict[str, list[tuple[float, float, float]]]:
    """Per robot, each laser time-stamp origin the truth lines report (world s), with the
    first and last world time it was reported at: ``(origin, t_first, t_last)``."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    for line in truth:
        t = float(line["t"])
        for r in line.get("robots", []):
            o = r.get("laser_timer_origin_s")
            if o is None:
                continue
            spans = out.setdefault(r["name"], [])
            if spans and spans[-1][0] == float(o):
                spans[-1] = (spans[-1][0], spans[-1][1], t)
            else:
                spans.append((float(o), t, t))
    return out


def world_times(
    trace: F64, origins: Sequence[tuple[float, float, float]], clock_offset: float | None = None
) -> F64:
    """The world time of each matched pose of a trace (t, x, y, theta, laser t), through
    its scan's laser stamp: stamp + the origin in force then (a laser counts from its last
    reset).  NaN where the scan had no stamp, or no origin explains it.

    After a reset the stamps start again from zero, so one stamp may fit two origins; the
    controller's own clock (``t + clock_offset``, right to within the world's lag) picks the
    nearer.  Without it the first origin that fits wins."""
    lt = trace[:, 4]
    world = np.full(lt.shape, np.nan)
    best = np.full(lt.shape, np.inf)
    approx = None if clock_offset is None else trace[:, 0] + clock_offset
    for k, (o, t0, _) in enumerate(origins):
        t_next = origins[k + 1][1] if k + 1 < len(origins) else math.inf
        w = lt + o
        fits = (w >= t0 - _ORIGIN_SLACK_S) & (w < t_next)
        if approx is None:
            take = fits & np.isnan(world)
        else:
            miss = np.abs(w - approx)
            take = fits & (miss < best)
            best[take] = miss[take]
        world[take] = w[take]
    return world


def _laser_trace(
    trace: F64, origins: Sequence[tuple[float, float, float]], clock_offset: float | None
) -> F64:
    """The trace's rows on the world's clock (see :func:`world_times`), unexplained dropped."""
    world = world_times(trace, origins, clock_offset)
    keep = np.isfinite(world)
    out: F64 = np.column_stack((world[keep], trace[keep][:, 1:4]))
    return out


# A laser's reset is seen in the next truth line: this much before its first sighting counts.
_ORIGIN_SLACK_S = 2.0


def localization_scores(
    traces: Mapping[str, F64],
    tracks: Mapping[str, F64],
    clock_offset: float | None,
    origins: Mapping[str, Sequence[tuple[float, float, float]]] | None = None,
) -> tuple[dict[str, F64], dict[str, F64], float | None]:
    """Per robot the position error of every matched pose against the truth: on the laser's
    clock (when the truth says where its stamps count from), and on the controller's clock
    aligned by :func:`align_offset`.

    A simulated laser counts the world's time from its last reset, which the world reports,
    so the first needs no alignment between the two processes and stays right when the world
    falls behind its schedule for a while; one offset for the whole run cannot follow that,
    and a moving robot could then look off while it is not.  (In this session's runs the two
    agreed within 0.2 cm, bad runs included.)  Returns (laser errors, host errors, offset).
    """
    origins = origins or {}
    laser = {
        n: localization_errors(_laser_trace(traces[n], origins[n], clock_offset), tracks[n], 0.0)
        for n in traces
        if n in tracks and origins.get(n)
    }
    host: dict[str, F64] = {}
    offset = None
    if clock_offset is not None:
        offset = align_offset(traces, tracks, clock_offset)
        host = {n: localization_errors(traces[n], tracks[n], offset) for n in traces if n in tracks}
    return laser, host, offset


def _rmse(err: F64 | None) -> float | None:
    return float(np.sqrt(np.mean(err**2))) if err is not None and err.size else None


def map_error(
    occ: npt.NDArray[np.int8],
    resolution: float,
    origin: Sequence[float],
    world: World,
    pivot: Sequence[float] = (0.0, 0.0),
) -> dict[str, Any]:
    """How far the fleet's map is from the world: for every occupied map pixel (``occ`` row 0
    at the bottom, 100 = occupied), the distance from its centre to the nearest solid cell of
    the world, and the rigid turn and shift that fit it best.  A map off the world shows here
    (the ones seen so far were turned as a whole by 1-2 degrees), and every robot localized
    against it inherits the error, however well it matches its scans."""
    truth_free = ~world.occupied
    dist = ndimage.distance_transform_edt(truth_free) * world.resolution
    rr, cc = np.nonzero(occ == 100)
    x = origin[0] + (cc + 0.5) * resolution
    y = origin[1] + (rr + 0.5) * resolution
    gx, gy = world.origin
    ti = np.floor((y - gy) / world.resolution).astype(np.intp)
    tj = np.floor((x - gx) / world.resolution).astype(np.intp)
    inside = (ti >= 0) & (ti < dist.shape[0]) & (tj >= 0) & (tj < dist.shape[1])
    e = dist[ti[inside], tj[inside]]
    if not e.size:
        return {"occupied_px": 0}
    rot, shift, residual = _rigid_fit(np.column_stack((x, y)), dist, world, pivot)
    return {
        "occupied_px": int(e.size),
        "outside_world_px": int((~inside).sum()),
        "mean_m": float(e.mean()),
        "p90_m": float(np.percentile(e, 90)),
        "over_10cm_frac": float((e > 0.10).mean()),
        # The rotation (about ``pivot``) and shift that lay the map best onto the world, and
        # the mean distance left: a map that is only turned as a whole leaves what a good
        # one does (~2.3 cm here), a bent one more.
        "rigid_fit": {
            "rotation_deg": float(np.degrees(rot)),
            "shift_m": [float(shift[0]), float(shift[1])],
            "mean_after_m": residual,
        },
    }


def _rigid_fit(
    pts: F64, dist: F64, world: World, pivot: Sequence[float]
) -> tuple[float, F64, float]:
    """Least mean (capped) distance of ``pts`` to the world's walls over a rotation about
    ``pivot`` and a shift: Nelder-Mead from a few starting turns.  Returns the turn (rad),
    the shift (m) and the mean distance left (uncapped, to read like ``mean_m``)."""
    from scipy import optimize

    gx, gy = world.origin
    c = np.asarray(pivot[:2], dtype=np.float64)

    def near(p: F64) -> F64:
        th, tx, ty = (float(v) for v in p)
        co, si = math.cos(th), math.sin(th)
        d = pts - c
        qx = c[0] + co * d[:, 0] - si * d[:, 1] + tx
        qy = c[1] + si * d[:, 0] + co * d[:, 1] + ty
        ij = np.vstack(((qy - gy) / world.resolution - 0.5, (qx - gx) / world.resolution - 0.5))
        out: F64 = ndimage.map_coordinates(dist, ij, order=1, mode="nearest")
        return out

    def cost(p: F64) -> float:
        return float(np.mean(np.minimum(near(p), _FIT_CAP_M)))

    best: Any = None
    for start in np.radians([-3.0, -1.5, 0.0, 1.5, 3.0]):
        r = optimize.minimize(
            cost, np.array([start, 0.0, 0.0]), method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-6},
        )  # fmt: skip
        if best is None or r.fun < best.fun:
            best = r
    th, tx, ty = (float(v) for v in best.x)
    return th, np.array([tx, ty]), float(np.mean(near(best.x)))


# Walls farther than this from the map's count as this far in the fit (outliers: furniture
# the world has and the map does not, or the reverse).
_FIT_CAP_M = 0.3


def _truth_at(truth: Sequence[Mapping[str, Any]], t: float) -> Mapping[str, Any] | None:
    if not truth:
        return None
    ts = np.array([float(x["t"]) for x in truth])
    return truth[int(np.argmin(np.abs(ts - t)))]


# --- pictures ----------------------------------------------------------------------------


def _axes(grid: Grid, title: str) -> tuple[Figure, Any]:
    aspect = grid.cols / max(grid.rows, 1)
    fig = Figure(figsize=(max(4.0, 5.5 * min(aspect, 2.0)), 5.0), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_facecolor(_WALL)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title)
    return fig, ax


def _masked(values: F64, free: npt.NDArray[np.bool_]) -> np.ma.MaskedArray:
    return np.ma.masked_array(values, mask=~free)


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(str(path), format="png")


def write_plan_pictures(out: Path, plan: Plan, dirt: F64) -> list[str]:
    """dirt_map.png, partition.png, tours.png, dwell.png (and the planner's plan.png)."""
    from controller.eval.plan_picture import dirt_scale, render_plan

    grid = plan.grid
    free = np.asarray(grid.free)
    names = []
    fig, ax = _axes(grid, "expected dirt per cell (dirt counts)")
    vmax, extend = dirt_scale(dirt, free)
    im = ax.imshow(
        _masked(np.where(free, dirt, 0.0), free),
        cmap="YlOrBr",
        interpolation="nearest",
        vmin=0,
        vmax=vmax,
    )
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=extend)
    _save(fig, out / "dirt_map.png")
    names.append("dirt_map.png")

    n = max(len(plan.robots), 1)
    cmap = ListedColormap([_COLOURS[i % len(_COLOURS)] for i in range(n)])
    labels = plan.labels()
    lab = np.ma.masked_array(labels, mask=labels < 0)
    fig, ax = _axes(grid, "partition: one region per robot")
    ax.imshow(lab, cmap=cmap, vmin=-0.5, vmax=n - 0.5, interpolation="nearest")
    for rp in plan.robots:
        if rp.region:
            cells = np.asarray(rp.region, dtype=np.float64)
            ax.text(
                cells[:, 1].mean(),
                cells[:, 0].mean(),
                rp.name,
                ha="center",
                va="center",
                color="white",
                fontsize=11,
                weight="bold",
            )
    _save(fig, out / "partition.png")
    names.append("partition.png")

    fig, ax = _axes(grid, "tours (o = start, x = end)")
    ax.imshow(lab, cmap=cmap, vmin=-0.5, vmax=n - 0.5, alpha=0.3, interpolation="nearest")
    for i, rp in enumerate(plan.robots):
        if len(rp.path) > 0:
            pts = np.asarray(rp.path, dtype=np.float64)
            ax.plot(
                pts[:, 1],
                pts[:, 0],
                color=_COLOURS[i % len(_COLOURS)],
                linewidth=1.6,
                label=f"{rp.name}: {rp.time_s:.0f} s",
            )
            ax.plot(pts[0, 1], pts[0, 0], "o", color="white", markeredgecolor="black")
            ax.plot(pts[-1, 1], pts[-1, 0], "x", color="black")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, out / "tours.png")
    names.append("tours.png")

    dwell = np.zeros(free.shape)
    for rp in plan.robots:
        for (r, c), d in zip(rp.path, rp.dwell_s, strict=True):
            dwell[r, c] = max(dwell[r, c], d)
    fig, ax = _axes(grid, "dwell time per cell (s)")
    im = ax.imshow(_masked(dwell, free), cmap="Blues", interpolation="nearest", vmin=0)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    _save(fig, out / "dwell.png")
    names.append("dwell.png")

    render_plan(plan, dirt, out / "plan.png")
    names.append("plan.png")
    return names


def write_timelines(out: Path, fleet: Fleet, t0: float, t1: float) -> str:
    """Per robot: its state over time (bars) and its battery (line)."""
    units = list(fleet.units.values())
    fig = Figure(figsize=(10, 1.3 + 1.1 * len(units)), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax2 = ax.twinx()
    seen: set[str] = set()
    for i, u in enumerate(units):
        tl = [(t, s) for t, s in u.timeline if t <= t1]
        # One collection per state and robot: a flaky link makes thousands of segments.
        spans: dict[str, list[tuple[float, float]]] = {}
        for k, (t, s) in enumerate(tl):
            end = tl[k + 1][0] if k + 1 < len(tl) else t1
            if end <= t0:
                continue
            start = max(t, t0)
            spans.setdefault(s, []).append((start - t0, end - start))
        for s, xr in spans.items():
            ax.broken_barh(
                xr,
                (i - 0.35, 0.7),
                color=_STATE_COLOURS.get(s, "#999999"),
                label=None if s in seen else s,
            )
            seen.add(s)
        bt = np.array([(t - t0, i - 0.35 + 0.7 * b) for t, b in u.battery_trace if t0 <= t <= t1])
        if len(bt):
            ax.plot(bt[:, 0], bt[:, 1], color="black", linewidth=0.8)
    ax.set_yticks(range(len(units)), [u.name for u in units])
    ax.set_xlabel("mission time (s); black line: battery (bottom 0 %, top 100 % of the bar)")
    ax.set_xlim(0, max(t1 - t0, 1.0))
    ax2.set_yticks([])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.35), ncol=5, fontsize=8)
    ax.set_title("robot timelines")
    _save(fig, out / "timelines.png")
    return "timelines.png"


# --- the report ----------------------------------------------------------------------------


def build_report(
    fleet: Fleet,
    mission: Mission,
    *,
    truth: Sequence[Mapping[str, Any]] = (),
    clock_offset: float | None = None,
    wall_s: float | None = None,
) -> dict[str, Any]:
    """``report.json``: the mission's figures, scored against ground truth when given."""
    summary = mission.summary()
    t_start = mission.started_t
    t_end = mission.ended_t if mission.ended_t is not None else fleet.clock.now()
    tracks = _truth_tracks(truth)
    traces = _traces(fleet)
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


def write_run_dir(
    out: Path,
    fleet: Fleet,
    mission: Mission,
    *,
    truth: Sequence[Mapping[str, Any]] = (),
    clock_offset: float | None = None,
    wall_s: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write everything into ``out`` and return the report."""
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
    files += write_localization(out, fleet, truth, clock_offset)
    report = build_report(fleet, mission, truth=truth, clock_offset=clock_offset, wall_s=wall_s)
    if extra:
        report.update(extra)
    report["files"] = [*files, "report.json"]
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    return report


def _traces(fleet: Fleet) -> dict[str, F64]:
    return {
        u.name: np.array(u.tracker.trace, dtype=np.float64).reshape(-1, 5)
        for u in fleet.units.values()
    }


def write_localization(
    out: Path,
    fleet: Fleet,
    truth: Sequence[Mapping[str, Any]],
    clock_offset: float | None = None,
) -> list[str]:
    """``localization.csv`` (every matched pose on both clocks, its truth and its error by
    the laser's stamps) and ``localization.png`` (each robot's error over world time): what
    a lost robot looks like, told apart from a clock that slipped."""
    tracks = _truth_tracks(truth)
    origins = laser_origins(truth)
    traces = _traces(fleet)
    if not tracks or not origins or not any(len(t) for t in traces.values()):
        return []
    lines = ["robot,t_controller_s,t_world_s,x_m,y_m,theta_rad,truth_x_m,truth_y_m,error_m"]
    fig = Figure(figsize=(10, 3.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, (name, tr) in enumerate(traces.items()):
        track = tracks.get(name)
        if track is None or len(track) < 2 or not len(tr) or not origins.get(name):
            continue
        wt = world_times(tr, origins[name], clock_offset)
        ok = np.isfinite(wt) & (wt >= track[0, 0]) & (wt <= track[-1, 0])
        tx = np.interp(wt[ok], track[:, 0], track[:, 1])
        ty = np.interp(wt[ok], track[:, 0], track[:, 2])
        err = np.hypot(tr[ok, 1] - tx, tr[ok, 2] - ty)
        for row, w, x, y, e in zip(tr[ok], wt[ok], tx, ty, err, strict=True):
            lines.append(
                f"{name},{row[0]:.3f},{w:.3f},{row[1]:.4f},{row[2]:.4f},{row[3]:.4f},"
                f"{x:.4f},{y:.4f},{e:.4f}"
            )
        if err.size:
            ax.plot(wt[ok], 100.0 * err, color=_COLOURS[i % len(_COLOURS)],
                    linewidth=0.7, label=name)  # fmt: skip
    (out / "localization.csv").write_text("\n".join(lines) + "\n")
    ax.set_xlabel("world time (s), from the scans' laser stamps")
    ax.set_ylabel("position error (cm)")
    ax.set_title("localization error against the world's truth, on the laser's clock")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, out / "localization.png")
    return ["localization.csv", "localization.png"]


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
