"""Draws a run's pictures of the dirt map, partition, tours and dwell map, robot timelines,
localization error and the dirt left.

PNGs for a person to look at, written into the run directory by
:func:`controller.eval.runreport.write_run_dir`.  The localization error, its CSV and the dirt
left are drawn from the run's recording as read back (:class:`controller.eval.replay.RunRecord`),
not from the simulator's side file.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from controller.eval.truthscore import _truth_tracks, laser_origins, world_times
from planner.grid import Grid
from planner.plan import Plan

if TYPE_CHECKING:
    from controller.eval.replay import RunRecord
    from controller.fleet.fleet import Fleet

F64 = npt.NDArray[np.float64]
_WALL = "#3b3b3b"
_COLOURS = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#b07aa1", "#edc948", "#76b7b2",
            "#ff9da7", "#9c755f", "#bab0ac"]  # fmt: skip
_STATE_COLOURS = {
    "connecting": "#bab0ac", "idle": "#d4d4d4", "survey": "#76b7b2", "clean": "#59a14f",
    "docking": "#edc948", "charging": "#4e79a7", "paused": "#b07aa1", "stale": "#ff9da7",
    "fault": "#e15759", "estop": "#000000",
}  # fmt: skip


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


def write_localization(out: Path, record: RunRecord) -> list[str]:
    """``localization.csv`` (every matched pose on both clocks, its truth and its error by
    the laser's stamps) and ``localization.png`` (each robot's error over world time): what
    a lost robot looks like, told apart from a clock that slipped.  All from the recording:
    its matched poses, the simulator's truth and the clock offset it keeps."""
    truth, traces, clock_offset = record.truth, record.traces, record.clock_offset
    tracks = _truth_tracks(truth)
    origins = laser_origins(truth)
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


def write_dirt_left(out: Path, truth: Sequence[Mapping[str, Any]]) -> list[str]:
    """``dirt_left.png``: the world's true dirt per 0.4 m cell at the end of the run, titled
    with where it lies (the last truth line with a grid and a ``where`` record); none if the
    truth has no grid."""
    last = next((x for x in reversed(truth) if "dirt_grid" in x), None)
    if last is None:
        return []
    g = last["dirt_grid"]
    cells = np.asarray(g["rows_from_bottom"], dtype=np.float64)
    if cells.size == 0:
        return []
    cm = float(g["cell_m"])
    ox, oy = (float(v) for v in g["origin"])
    rows, cols = cells.shape
    fig = Figure(figsize=(max(4.0, 5.5 * min(cols / max(rows, 1), 2.0)), 5.0), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    im = ax.imshow(cells, origin="lower", cmap="YlOrBr", interpolation="nearest",
                   extent=(ox, ox + cols * cm, oy, oy + rows * cm))  # fmt: skip
    fig.colorbar(im, ax=ax, fraction=0.04, label=f"dirt units per {cm:.1f} m cell")
    w = last.get("where")
    title = "dirt left at the end"
    if w and float(w["left"]) > 0:
        left = float(w["left"])
        title += (
            f": {100 * float(w['never']) / left:.0f} % on floor never passed, "
            f"{100 * float(w['once']) / left:.0f} % passed once, "
            f"{100 * float(w['band']) / left:.0f} % within 10 cm of an obstacle"
        )
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _save(fig, out / "dirt_left.png")
    return ["dirt_left.png"]
