"""The picture of a SLAM result against its relations — the estimated trajectory (over the map
when one is given) with the worst relations drawn where they bend it — written as a PNG with
matplotlib's Agg canvas (no pyplot, no display, no global state), like
:mod:`controller.eval.plan_picture`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from controller.eval.slam_metric import Analysis

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]


def render_errors(
    path: Path,
    trajectory: F64,
    analysis: Analysis,
    worst: int = 25,
    occupancy: tuple[I8, float, tuple[float, float, float]] | None = None,
    title: str = "",
) -> Path:
    """Trajectory (grey) and, for the ``worst`` relations, a red segment from each one's
    estimated second pose to where the relation puts it (x1 ⊕ δ*), coloured by its error;
    ``occupancy`` is a ROS map (cells row 0 at the bottom, resolution, origin) drawn behind."""
    fig = Figure(figsize=(9, 8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if occupancy is not None:
        occ, res, origin = occupancy
        h, w = occ.shape
        shade = np.where(occ < 0, 0.85, 1.0 - occ.astype(np.float64) / 100.0)
        ax.imshow(
            shade,
            origin="lower",
            cmap="gray",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
            extent=(origin[0], origin[0] + w * res, origin[1], origin[1] + h * res),
        )
    if trajectory.shape[0]:
        ax.plot(trajectory[:, 0], trajectory[:, 1], color="#7f7f7f", lw=0.6, label="trajectory")
    idx = analysis.worst(worst)
    if idx.size:
        err = analysis.trans[idx]
        ends = np.stack((analysis.x2[idx, :2], analysis.expected2[idx, :2]), axis=1)
        lines = LineCollection(list(ends), cmap="autumn_r", linewidths=1.8)
        lines.set_array(err)
        ax.add_collection(lines)
        ax.scatter(
            analysis.x1[idx, 0],
            analysis.x1[idx, 1],
            s=8,
            color="#1f77b4",
            label="relation's first scan",
        )
        ax.scatter(
            analysis.x2[idx, 0],
            analysis.x2[idx, 1],
            s=10,
            color="#d62728",
            label="its second, estimated",
        )
        fig.colorbar(lines, ax=ax, fraction=0.04, label="translational error (m)")
    m = analysis.metric
    head = title or "SLAM against its relations"
    ax.set_title(
        f"{head}: {m.trans_mean:.3f} ± {m.trans_std:.3f} m, {m.rot_mean_deg:.2f}° over "
        f"{m.count} relations; {idx.size} worst drawn",
        fontsize=9,
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
