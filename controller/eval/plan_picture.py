"""The picture of a plan — dirt map, regions, tours and dwell-time map side by
side (the paper's Figs. 2–5), written as a PNG with matplotlib's Agg canvas (no pyplot, no
display, no global state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from planner.plan import Plan

_WALL = "#3b3b3b"


def _masked(values: npt.NDArray[np.float64], free: npt.NDArray[np.bool_]) -> np.ma.MaskedArray:
    return np.ma.masked_array(values, mask=~free)


def dirt_scale(dirt: npt.ArrayLike, free: npt.ArrayLike) -> tuple[float | None, str]:
    """Colour scale top for a dirt map and the colour bar's ``extend``: a few cells far above
    the rest (a border cell that reads the floor beyond it, one short exposure) would make
    every other cell the palest colour, so the scale stops at the 99th percentile of the
    free cells when the largest is 1.5 times that or more, and the bar says so."""
    d = np.asarray(dirt, dtype=np.float64)[np.asarray(free, dtype=np.bool_)]
    d = d[np.isfinite(d)]
    if not d.size:
        return None, "neither"
    top, p99 = float(d.max()), float(np.percentile(d, 99))
    if p99 > 0 and top >= 1.5 * p99:
        return p99, "max"
    return None, "neither"


def _palette(n: int) -> ListedColormap:
    base = [
        "#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#b07aa1",
        "#edc948", "#76b7b2", "#ff9da7", "#9c755f", "#bab0ac",
    ]  # fmt: skip
    colours = [base[i % len(base)] for i in range(max(n, 1))]
    return ListedColormap(colours)


def render_plan(plan: Plan, dirt: npt.ArrayLike, path: str | Path, *, dpi: int = 110) -> None:
    """Write ``path`` (PNG): four panels for ``plan`` with the expected ``dirt`` it was made from."""
    grid = plan.grid
    free = np.asarray(grid.free)
    dirt_a = np.where(free, np.nan_to_num(np.asarray(dirt, dtype=np.float64), nan=0.0), 0.0)
    if dirt_a.shape != free.shape:
        raise ValueError(f"dirt must have the grid's shape {free.shape}, got {dirt_a.shape}")
    labels = plan.labels()
    dwell = np.zeros(free.shape)
    for rp in plan.robots:
        for (r, c), d in zip(rp.path, rp.dwell_s, strict=True):
            dwell[r, c] = max(dwell[r, c], d)
    aspect = grid.cols / max(grid.rows, 1)
    panel_w = 4.2
    fig = Figure(figsize=(4 * panel_w, panel_w / max(aspect, 0.25) * 0.95 + 0.8), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4)
    for ax in axes:
        ax.set_facecolor(_WALL)
        ax.set_xticks([])
        ax.set_yticks([])
    cmap_regions = _palette(len(plan.robots))
    times = ", ".join(f"{r.time_s:.0f}" for r in plan.robots)

    vmax, extend = dirt_scale(dirt_a, free)
    im = axes[0].imshow(
        _masked(dirt_a, free), cmap="YlOrBr", interpolation="nearest", vmin=0, vmax=vmax
    )
    axes[0].set_title("expected dirt")
    fig.colorbar(im, ax=axes[0], fraction=0.046, pad=0.02, extend=extend)

    lab = np.ma.masked_array(labels, mask=labels < 0)
    axes[1].imshow(
        lab, cmap=cmap_regions, vmin=-0.5, vmax=len(plan.robots) - 0.5, interpolation="nearest"
    )
    axes[1].set_title(f"regions ({plan.method})")

    axes[2].imshow(
        lab,
        cmap=cmap_regions,
        vmin=-0.5,
        vmax=len(plan.robots) - 0.5,
        alpha=0.35,
        interpolation="nearest",
    )
    lw = max(0.4, min(1.6, 120.0 / max(grid.rows, grid.cols)))
    for i, rp in enumerate(plan.robots):
        if len(rp.path) > 1:
            pts = np.asarray(rp.path, dtype=np.float64)
            axes[2].plot(pts[:, 1], pts[:, 0], color=cmap_regions(i), linewidth=lw)
        axes[2].plot(
            rp.start[1], rp.start[0], marker="o", color="white", markeredgecolor="black",
            markersize=5,
        )  # fmt: skip
    axes[2].set_title("tours (o = start)")

    im = axes[3].imshow(_masked(dwell, free), cmap="Blues", interpolation="nearest")
    axes[3].set_title("dwell time (s)")
    fig.colorbar(im, ax=axes[3], fraction=0.046, pad=0.02)

    fig.suptitle(
        f"makespan {plan.makespan_s:.0f} s  (lower bound {plan.lower_bound_s:.0f} s)   "
        f"robot times [{times}] s",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(str(path), format="png")
