"""The experiment's figures — Fig. 6's bars and one run's maps (Figs. 2–5).

``fig6.png``: duration and total battery per arm, mean ± std over the runs, one colour per
arm, as in the paper's Fig. 6.  ``run-maps.png``: for one run, the true dirt deposit, where
each arm's inlet went and the dirt it left, and (where the run recorded it) the dirt left per
fine cell with the floor its head never passed marked (:func:`dirt_left_panel`).  ``run-00-plan-<arm>.png``: a fleet arm's plan of
that run — expected-dirt map, partition, tours, dwell-time map — by :mod:`controller.eval.plan_picture`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes

ARM_COLOURS = {"a": "#7f7f7f", "b": "#1f77b4", "c": "#2ca02c"}


def fig6(summary: dict[str, Any], path: Path) -> Path:
    """Duration (min) and total battery (%) bars with std error bars."""
    arms = list(summary)
    labels = [f"({a}) {summary[a]['label']}" for a in arms]
    colours = [ARM_COLOURS.get(a, "#333333") for a in arms]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    panels = [
        ("duration_s", "cleaning duration (min)", 1.0 / 60.0),
        ("battery_used_pct", "total battery used (%)", 1.0),
    ]
    for ax, (key, title, scale) in zip(axes, panels, strict=True):
        means = np.array([summary[a][key]["mean"] for a in arms]) * scale
        stds = np.array([summary[a][key]["std"] for a in arms]) * scale
        x = np.arange(len(arms))
        ax.bar(x, means, yerr=stds, color=colours, capsize=6, edgecolor="black", linewidth=0.6)
        for xi, m, s in zip(x, means, stds, strict=True):
            ax.text(xi, m + s, f"{m:.1f}", ha="center", va="bottom", fontsize=9)
        ax.set_xticks(x, labels, rotation=12, fontsize=8)
        ax.set_title(title)
        ax.set_ylim(0, max(float((means + stds).max()) * 1.18, 1e-6))
        ax.grid(axis="y", alpha=0.3)
    n = max(int(summary[a]["n"]) for a in arms)
    fig.suptitle(f"cleanfleet experiment: mean ± std over {n} runs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _imshow(
    ax: Axes, grid: npt.NDArray[Any], extent: npt.NDArray[Any], title: str, **kw: Any
) -> Any:
    im = ax.imshow(grid, origin="lower", extent=tuple(extent), interpolation="nearest", **kw)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_aspect("equal")
    return im


def run_maps(run_dir: Path, path: Path) -> Path | None:
    """One run's maps: per arm a row of truth panels, plus the plan panels for fleet arms."""
    arms = sorted(p.stem.removeprefix("arm-") for p in run_dir.glob("arm-*.npz"))
    if not arms:
        return None
    data = {}
    for a in arms:
        with np.load(run_dir / f"arm-{a}.npz") as z:
            data[a] = {k: z[k] for k in z.files}
    ncols = 4 if all("dirt_left_fine" in d for d in data.values()) else 3
    fig, axes = plt.subplots(
        len(arms), ncols, figsize=(3.3 * ncols, 2.9 * len(arms)), squeeze=False
    )
    vmax = max(float(d["dirt_start"].max()) for d in data.values())
    for row, a in zip(axes, arms, strict=True):
        d = data[a]
        im = _imshow(row[0], d["dirt_start"], d["dirt_extent"], f"({a}) true dirt at start",
                     cmap="YlOrBr", vmin=0, vmax=vmax)  # fmt: skip
        plt.colorbar(im, ax=row[0], fraction=0.04)
        cov = np.where(d["cleanable"], d["covered"].astype(float), np.nan)
        frac = float(d["covered"].sum()) / max(int(d["cleanable"].sum()), 1)
        _imshow(row[1], cov, d["fine_extent"], f"({a}) inlet passed: {100 * frac:.0f} %",
                cmap="Greens", vmin=-0.3, vmax=1.0)  # fmt: skip
        left = float(d["dirt_end"].sum()) / max(float(d["dirt_start"].sum()), 1e-9)
        im = _imshow(row[2], d["dirt_end"], d["dirt_extent"], f"({a}) dirt left: {100 * left:.1f} %",
                     cmap="YlOrBr", vmin=0, vmax=vmax)  # fmt: skip
        plt.colorbar(im, ax=row[2], fraction=0.04)
        if ncols == 4:
            dirt_left_panel(row[3], d, f"({a}) ")
    fig.suptitle(f"{run_dir.name}: the deposit, where each arm's inlet went, what it left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def dirt_left_panel(ax: Axes, d: dict[str, npt.NDArray[Any]], prefix: str = "") -> None:
    """The dirt left per fine cell (units, square-root scale) on the cleanable floor, the
    floor the head never passed in blue, the share of what is left lying there in the title."""
    from matplotlib.colors import PowerNorm

    left = np.where(d["cleanable"], d["dirt_left_fine"], np.nan)
    total = float(np.nansum(left))
    never = d["cleanable"] & (d["passes"] == 0)
    on_never = float(d["dirt_left_fine"][never].sum())
    share = 100.0 * on_never / total if total > 0 else 0.0
    vmax = max(float(np.nanpercentile(left, 99.5)) if total > 0 else 1.0, 1e-6)
    _imshow(ax, left, d["fine_extent"], f"{prefix}dirt left; {share:.0f} % of it never passed",
            cmap="YlOrBr", norm=PowerNorm(0.5, vmin=0.0, vmax=vmax))  # fmt: skip
    overlay = np.where(never, 1.0, np.nan)
    ax.imshow(overlay, origin="lower", extent=tuple(d["fine_extent"]), cmap="Blues",
              vmin=0.0, vmax=1.5, alpha=0.55, interpolation="nearest")  # fmt: skip


def plan_figures(run_dir: Path, out_dir: Path) -> list[Path]:
    """Each fleet arm's plan of one run — expected dirt, regions, tours, dwell map — drawn by
    :func:`controller.eval.plan_picture.render_plan`."""
    from controller.eval.plan_picture import render_plan
    from planner.plan import Plan

    out = []
    for pj in sorted(run_dir.glob("plan-*.json")):
        arm = pj.stem.removeprefix("plan-")
        npz = run_dir / f"arm-{arm}.npz"
        if not npz.is_file():
            continue
        with np.load(npz) as d:
            if "expected_dirt" not in d:
                continue
            expected = d["expected_dirt"]
        path = out_dir / f"{run_dir.name}-plan-{arm}.png"
        render_plan(Plan.from_json(json.loads(pj.read_text())), expected, path)
        out.append(path)
    return out


def write_figures(results: dict[str, Any], out_dir: Path) -> list[Path]:
    """fig6.png, run-maps.png and the plans of run 0 into ``out_dir`` (none if no arm ran)."""
    if not results["summary"]:
        return []
    paths = [fig6(results["summary"], out_dir / "fig6.png")]
    maps = run_maps(out_dir / "run-00", out_dir / "run-maps.png")
    if maps is not None:
        paths.append(maps)
    paths += plan_figures(out_dir / "run-00", out_dir)
    return paths
