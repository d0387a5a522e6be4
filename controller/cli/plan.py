"""`cleanfleet plan` — the offline planner (map + expected dirt → plan JSON and
an optional picture).

Default starts, when ``--starts`` is not given: :func:`controller.mapping.starts.default_starts`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.mapping.starts import TooFewCells, default_starts
from controller.robot.turncost import DEFAULT_TURN_S, MAX_TURN_S
from controller.runtime.config import DEFAULT_CELL_SIZE_M, DEFAULT_CLEANING_SPEED_M_S
from planner.grid import Grid

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """A user error: reported as one line on stderr with exit code 2."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", required=True, help="map file: .yaml (ROS), .map (MovingAI), .png")
    parser.add_argument("--dirt", help=".npy or .csv expected dirt in the grid's shape")
    parser.add_argument("--robots", type=int, help="number of robots (default: len(--starts))")
    parser.add_argument(
        "--starts", nargs="+", metavar="R,C", help="start (dock) cells as row,col; row 0 = top"
    )
    parser.add_argument("--method", choices=("default", "paper"), default="default")
    parser.add_argument(
        "--cell-size",
        type=float,
        default=DEFAULT_CELL_SIZE_M,
        help=f"cleaning cell, metres (default {DEFAULT_CELL_SIZE_M}, the fleet's)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=DEFAULT_CLEANING_SPEED_M_S,
        help=f"cleaning speed, m/s (default {DEFAULT_CLEANING_SPEED_M_S}, the fleet's)",
    )
    parser.add_argument(
        "--turn-s",
        type=float,
        default=DEFAULT_TURN_S,
        help=f"seconds a turn adds to a tour (default {DEFAULT_TURN_S}, the fleet's before it "
        "has measured its own)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="plan JSON to write")
    parser.add_argument("--png", help="picture to write (dirt, regions, tours, dwell)")
    parser.add_argument(
        "--grid-info", action="store_true", help="print the cleaning grid's shape as JSON and exit"
    )


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except BadInput as exc:
        print(f"cleanfleet plan: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _load_grid(path: str, cell_size: float) -> Grid:
    from controller.mapping.mapfiles import load_grid

    if not Path(path).is_file():
        raise BadInput(f"map file not found: {path}")
    if not cell_size > 0:
        raise BadInput(f"--cell-size must be in (0, inf) metres, got {cell_size}")
    try:
        return load_grid(path, cell_size=cell_size)
    except (OSError, ValueError) as exc:
        raise BadInput(f"cannot read map {path}: {exc}") from None


def _load_dirt(path: str, shape: tuple[int, int]) -> npt.NDArray[np.float64]:
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"dirt file not found: {path}")
    try:
        if p.suffix.lower() == ".npy":
            dirt = np.load(p, allow_pickle=False)
        elif p.suffix.lower() == ".csv":
            dirt = np.loadtxt(p, delimiter=",", ndmin=2)
        else:
            raise BadInput(f"dirt file must be .npy or .csv, got {path}")
        dirt = np.asarray(dirt, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise BadInput(f"cannot read dirt {path}: {exc}") from None
    if dirt.shape != shape:
        raise BadInput(
            f"dirt {path} has shape {dirt.shape}, the grid is {shape} "
            "(see cleanfleet plan --map MAP --grid-info)"
        )
    if np.any(dirt < 0) or np.any(np.isinf(dirt)):
        raise BadInput(f"dirt {path} must be finite and >= 0 (NaN = never observed)")
    return dirt


def _parse_starts(texts: list[str], grid: Grid) -> list[tuple[int, int]]:
    starts = []
    for t in texts:
        parts = t.split(",")
        try:
            r, c = (int(v) for v in parts)
        except ValueError:
            raise BadInput(f"--starts entries must be R,C integers, got {t!r}") from None
        if not (0 <= r < grid.rows and 0 <= c < grid.cols):
            raise BadInput(
                f"start {r},{c} is outside the grid (rows 0..{grid.rows - 1}, "
                f"cols 0..{grid.cols - 1})"
            )
        if not grid.free[r, c]:
            raise BadInput(f"start {r},{c} is on a wall (not a free cell)")
        starts.append((r, c))
    return starts


def _run(args: argparse.Namespace) -> int:
    grid = _load_grid(args.map, args.cell_size)
    if args.grid_info:
        info = {
            "rows": grid.rows,
            "cols": grid.cols,
            "cell_size_m": grid.cell_size,
            "origin": list(grid.origin),
            "n_free": grid.n_free,
            "components": int(grid.components().max()) + 1 if grid.n_free else 0,
        }
        print(json.dumps(info))
        return 0
    if args.dirt is None:
        raise BadInput("--dirt is required (a .npy or .csv in the grid's shape)")
    if args.out is None:
        raise BadInput("--out is required (the plan JSON to write)")
    if grid.n_free == 0:
        raise BadInput(f"map {args.map} has no free cell at cell size {grid.cell_size} m")
    dirt = _load_dirt(args.dirt, (grid.rows, grid.cols))
    starts = _parse_starts(args.starts, grid) if args.starts else None
    n = args.robots if args.robots is not None else (len(starts) if starts else None)
    if n is None:
        raise BadInput("give --robots N or --starts R,C ...")
    if n < 1:
        raise BadInput(f"--robots must be >= 1, got {n}")
    if starts is not None and len(starts) != n:
        raise BadInput(f"--robots {n} but {len(starts)} --starts given")
    if n > grid.n_free:
        raise BadInput(f"{n} robots but the map has only {grid.n_free} free cells")
    if starts is None:
        try:
            starts = default_starts(grid, n)
        except TooFewCells as exc:
            raise BadInput(str(exc)) from None
    from planner.dwell import PAPER_DWELL
    from planner.plan import plan

    speed = args.speed
    if not speed > 0:
        raise BadInput(f"--speed must be in (0, inf) m/s, got {speed}")
    turn_s = args.turn_s
    if not 0.0 <= turn_s <= MAX_TURN_S:
        raise BadInput(f"--turn-s must be in [0, {MAX_TURN_S}] s, got {turn_s}")
    # The dirt is counts per cell of this grid; the paper's table counts per 0.4 m cell.
    table = PAPER_DWELL.for_cell(grid.cell_size)
    result = plan(
        grid,
        dirt,
        starts,
        method=args.method,
        speed_m_s=speed,
        seed=args.seed,
        dwell_table=table,
        turn_s=turn_s,
    )
    out = Path(args.out)
    try:
        out.write_text(json.dumps(result.to_json()) + "\n")
    except OSError as exc:
        raise BadInput(f"cannot write {out}: {exc}") from None
    if args.png:
        from controller.eval.plan_picture import render_plan

        try:
            render_plan(result, dirt, args.png)
        except OSError as exc:
            raise BadInput(f"cannot write {args.png}: {exc}") from None
    b = result.balance()
    print(
        f"{len(starts)} robots, {grid.n_free} cells: makespan {result.makespan_s:.0f} s, "
        f"lower bound {result.lower_bound_s:.0f} s, max/mean {b['max_over_mean']:.3f}; "
        f"wrote {out}" + (f" and {args.png}" if args.png else "")
    )
    for u in result.unreachable:
        print(f"warning: {len(u)} free cells no robot can reach (e.g. {u[0]})", file=sys.stderr)
    return 0
