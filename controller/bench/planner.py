"""Measures plan time, makespan against its lower bound, balance, and tour length against the
paper's NN and LKH-3.

Instances: the MovingAI maps of ``--maps``/movingai_format with the robot starts of their
LS-MCPP instance files (roots are [x = column, y = row from the top]; AR0205SR uses
``AR0205SR_0.000-0.mcpp``, whose roots all fall on free cells), plus a 3-robot variant of
each map of 8 000 cells or more (its first three roots), and the IPA PNG floor plans
(0.05 m/px rasterised to 0.4 m cells) with 3 robots spread by ``cleanfleet plan``'s default
rule. Maps above ``--max-cells`` are skipped and listed. Dirt is Gamma(0.6, 25) per cell,
seeded per instance, so dwell times span the paper's whole table.

Generated instances, which need no maps folder (``--generated-only`` runs only these):

* ``factory-clustered``: the shipped factory world at 0.075 m cells (about 9,500 cells) with
  three starts in adjacent cells of its south-west corner, docks side by side; measured in the
  same run beside ``factory-spread``, the same floor with the default spread starts — the
  baseline a clustered start is held to;
* ``warehouse-150``: 150 x 150 cells of two-cell shelf rows between two-cell aisles, cross
  aisles every 30 columns, 12 docks spread along the south wall; ``warehouse-60x80``: 60 x 80
  cells of the same layout with three docks side by side in the south-west corner.

Per instance, measured side by side in this run:

* ``default`` and ``paper``: wall time of the whole ``planner.plan`` pipeline, makespan over
  the plan's lower bound, max/mean of the robots' times;
* ``metis``: pymetis with contiguity on the same cell costs (vertex weights), its parts given
  to the robots by a commute-minimising assignment, scored with the same estimated-time model
  as our partition (max/mean and makespan / lower bound, both on the estimate);
* ``tour``: on the first robot's region when it has <= ``--tour-cells`` cells: moves of our
  coverage path, of the paper's NN, and the N-1 lower bound;
* ``dirty``: the top 10 % dirtiest cells of that region visited from the robot's start, as an
  open geodesic TSP: ours (fast-tsp), the paper's NN, and LKH-3 (elkai, if installed — an
  optional benchmark extra, never a run-time dependency).

And ``cli`` (not with ``--quick``): ``cleanfleet plan`` as a user runs it, in a fresh
interpreter (start-up and imports included: wall and CPU of the child process) on the factory
with clustered starts beside the same with spread starts, at the command's own speed and
dwell, turns free; each run ``--cli-runs`` times after one untimed run, the median kept. The
children may write bytecode whatever PYTHONDONTWRITEBYTECODE says (an installed package has
its .pyc files; without them every run compiles the modules edited since the last, about a
tenth of a second), and the untimed run writes it.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.mapping.mapfiles import load_grid
from controller.mapping.starts import default_starts
from planner.dwell import DEFAULT_SPEED_M_S, PAPER_DWELL
from planner.grid import Grid
from planner.partition import lower_bound
from planner.plan import Plan, plan, plan_lower_bound
from planner.tsp import order_length, tsp_order

DEFAULT_MAPS = Path(__file__).resolve().parents[3] / "shared" / "data" / "maps"
FACTORY = Path(__file__).resolve().parents[1] / "sim" / "worlds" / "factory.yaml"
QUICK = ("floor_small", "floor_medium", "terrain_small", "real", "ost002d-3", "lab_ipa")
BIG_FOR_3 = 8000


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--maps", type=Path, default=DEFAULT_MAPS, help="the maps folder")
    parser.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    parser.add_argument(
        "--only", nargs="+", metavar="NAME", help="only these instances (names as in the table)"
    )
    parser.add_argument(
        "--generated-only", action="store_true", help="only the generated instances (no maps)"
    )
    parser.add_argument("--max-cells", type=int, default=25_000, help="skip bigger maps")
    parser.add_argument("--tour-cells", type=int, default=2000, help="largest region toured")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-lkh", action="store_true", help="skip LKH-3 even if installed")
    parser.add_argument(
        "--cli-runs", type=int, default=3, help="runs of `cleanfleet plan` per case (0: none)"
    )


def _roots(path: Path) -> list[tuple[int, int]]:
    text = path.read_text()
    m = re.search(r"root:\s*(\[.*?\]\])", text, re.S)
    if m is None:
        raise ValueError(f"{path}: no root list")
    return [(int(y), int(x)) for x, y in ast.literal_eval(m.group(1))]


def _instances(maps: Path, quick: bool) -> list[tuple[str, Path, list[tuple[int, int]] | int]]:
    out: list[tuple[str, Path, list[tuple[int, int]] | int]] = []
    for f in sorted((maps / "movingai_format").glob("*.map")):
        inst_name = "AR0205SR_0.000-0" if f.stem == "AR0205SR" else f.stem
        inst = maps / "ls_mcpp_instances" / f"{inst_name}.mcpp"
        if not inst.is_file():
            continue
        roots = _roots(inst)
        out.append((f.stem, f, roots))
        out.append((f"{f.stem}-3", f, roots[:3]))
    for f in sorted((maps / "ipa_png").glob("*.png")):
        out.append((f.stem, f, 3))
    if quick:
        out = [o for o in out if o[0] in QUICK]
    return out


Instance = tuple[str, Grid, list[tuple[int, int]]]


def _warehouse(rows: int, cols: int) -> npt.NDArray[np.bool_]:
    """Two-cell shelf rows between two-cell aisles, a three-cell cross aisle every 30 columns,
    inside a one-cell wall (the module docstring)."""
    free = np.zeros((rows, cols), dtype=bool)
    free[1:-1, 1:-1] = True
    for r in range(3, rows - 4, 4):
        free[r : r + 2, 3 : cols - 3] = False
    for c in range(3 + 27, cols - 6, 30):
        free[1:-1, c : c + 3] = True
    return free


def _south_corner(grid: Grid, k: int) -> list[tuple[int, int]]:
    """``k`` adjacent free cells along the lowest row, from its west end."""
    cells = grid.free_cells()
    r = int(cells[:, 0].max())
    row = np.sort(cells[cells[:, 0] == r, 1])
    return [(r, int(c)) for c in row[:k]]


def _generated() -> list[Instance]:
    factory = load_grid(FACTORY, cell_size=0.075)
    out: list[Instance] = [
        ("factory-clustered", factory, _south_corner(factory, 3)),
        ("factory-spread", factory, default_starts(factory, 3)),
    ]
    big = Grid(_warehouse(150, 150), cell_size=0.3)
    south = int(big.free_cells()[:, 0].max())
    cols = np.flatnonzero(big.free[south])
    docks = [(south, int(cols[i])) for i in np.linspace(0, len(cols) - 1, 12).astype(int)]
    out.append(("warehouse-150", big, docks))
    small = Grid(_warehouse(60, 80), cell_size=0.3)
    out.append(("warehouse-60x80", small, _south_corner(small, 3)))
    return out


def _dirt(grid: Grid, seed: int, name: str) -> npt.NDArray[np.float64]:
    salt = sum(name.encode()) * 7919
    rng = np.random.default_rng(seed + salt)
    return np.where(grid.free, rng.gamma(0.6, 25.0, size=grid.free.shape), 0.0)


def _timed_plan(
    grid: Grid, dirt: npt.NDArray[np.float64], starts: list[tuple[int, int]], method: str
) -> tuple[Plan, float, float]:
    t, c = time.perf_counter(), time.process_time()
    p = plan(grid, dirt, starts, method=method)
    return p, time.perf_counter() - t, time.process_time() - c


def _summary(p: Plan, seconds: float, cpu: float) -> dict[str, Any]:
    moves = sum(r.moves for r in p.robots)
    turns = sum(r.turns for r in p.robots)
    cleaned = sum(len(r.region) for r in p.robots)
    floor = cleaned - len({r.start for r in p.robots if r.start in set(r.region)})
    return {
        "plan_s": round(seconds, 3),
        # CPU seconds of this process: on a machine shared with other work the wall time
        # can be several times larger.
        "plan_cpu_s": round(cpu, 3),
        "makespan_s": round(p.makespan_s, 1),
        "lower_bound_s": round(p.lower_bound_s, 1),
        "makespan_over_lb": round(p.makespan_s / p.lower_bound_s, 4) if p.lower_bound_s else None,
        "max_over_mean": round(p.balance()["max_over_mean"], 4),
        # All robots' paths against the N-1 floor (every cell to clean but the starts costs a
        # move), and how often they turn: what the tours add beyond the partition.
        "moves_over_n_minus_1": round(moves / floor, 4) if floor else None,
        "turns_per_10k_moves": round(1e4 * turns / moves, 1) if moves else 0.0,
    }


def _metis(
    grid: Grid, starts: list[tuple[int, int]], cost: npt.NDArray[np.float64]
) -> dict[str, Any]:
    """pymetis contiguous on the reachable component(s), scored on our estimate model."""
    import pymetis
    from scipy.optimize import linear_sum_assignment

    comp = grid.components()
    keep = np.isin(comp, [int(comp[s]) for s in starts]) & grid.free
    node = np.full(grid.free.shape, -1, dtype=np.int64)
    cells = np.argwhere(keep)
    node[keep] = np.arange(len(cells))
    adj = grid.adjacency[grid.node_of[keep]][:, grid.node_of[keep]].tocsr()
    weights = np.maximum(1, np.rint(cost[keep] * 10)).astype(np.int64)
    t = time.perf_counter()
    _, parts = pymetis.part_graph(
        len(starts),
        xadj=adj.indptr.tolist(),
        adjncy=adj.indices.tolist(),
        vweights=weights.tolist(),
        contiguous=True,
    )
    seconds = time.perf_counter() - t
    parts_a = np.asarray(parts)
    step_s = grid.cell_size / DEFAULT_SPEED_M_S
    dist = grid.bfs_many(starts)[:, keep].astype(np.float64)  # (robots, cells)
    k = len(starts)
    commute = np.zeros((k, k))
    work = np.zeros(k)
    for j in range(k):
        members = parts_a == j
        work[j] = float(cost[keep][members].sum())
        commute[:, j] = dist[:, members].min(axis=1) * step_s if members.any() else 0.0
    rows, cols = linear_sum_assignment(commute)
    times = np.array([commute[i, j] + work[j] for i, j in zip(rows, cols, strict=True)])
    lb = lower_bound(grid, starts, cost)
    return {
        "partition_s": round(seconds, 3),
        "max_over_mean": round(float(times.max() / times.mean()), 4),
        "makespan_over_lb": round(float(times.max() / lb), 4),
    }


def _tours(
    grid: Grid, dirt: npt.NDArray[np.float64], ours: Plan, paper: Plan, tour_cells: int, lkh: bool
) -> dict[str, Any]:
    r = ours.robots[0]
    out: dict[str, Any] = {"region_cells": len(r.region)}
    if not r.region or len(r.region) > tour_cells:
        out["skipped"] = f"region has {len(r.region)} cells (> {tour_cells})"
        return out
    from planner.tour import tour

    t = time.perf_counter()
    nn = tour(grid, np.asarray(r.region), r.start, method="paper")
    out["coverage_moves"] = {
        "ours": r.moves,
        "paper_nn": len(nn) - 1,
        "n_minus_1": len(r.region) - (1 if r.start in set(r.region) else 0),
        "paper_nn_s": round(time.perf_counter() - t, 3),
    }
    region = np.asarray(r.region)
    top = region[np.argsort(-dirt[region[:, 0], region[:, 1]], kind="stable")]
    top = top[: max(2, len(region) // 10)]
    nodes = np.vstack([np.asarray([r.start]), top])
    d = grid.distance_matrix(nodes)
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(nodes.tolist())}

    def length(order: npt.NDArray[np.int64]) -> int:
        seq = [0, *[index[(int(a), int(b))] for a, b in order if (int(a), int(b)) != r.start]]
        return order_length(d, seq)

    dirty: dict[str, Any] = {"cells": len(top)}
    for name, method in (("ours", "default"), ("paper_nn", "paper")) + (
        (("lkh", "lkh"),) if lkh else ()
    ):
        t = time.perf_counter()
        order = tsp_order(grid, top, r.start, method=method)  # type: ignore[arg-type]
        dirty[name] = length(order)
        dirty[f"{name}_s"] = round(time.perf_counter() - t, 3)
    if lkh:
        dirty["ours_over_lkh"] = round(dirty["ours"] / dirty["lkh"], 4) if dirty["lkh"] else 1.0
    dirty["ours_vs_nn_saving"] = (
        round(1 - dirty["ours"] / dirty["paper_nn"], 4) if dirty["paper_nn"] else 0.0
    )
    out["dirty_subset"] = dirty
    return out


def _have_elkai() -> bool:
    try:
        import elkai  # noqa: F401
    except ImportError:
        return False
    return True


def run(args: argparse.Namespace) -> dict[str, Any]:
    maps: Path = args.maps
    have_maps = (maps / "movingai_format").is_dir() or (maps / "ipa_png").is_dir()
    lkh = _have_elkai() and not args.no_lkh
    records: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    instances: list[Instance] = [] if args.quick else _generated()
    if have_maps and not args.generated_only:
        for name, path, robots in _instances(maps, args.quick):
            if args.only and name not in args.only:
                continue
            grid = load_grid(path)
            if isinstance(robots, list) and name.endswith("-3") and grid.n_free < BIG_FOR_3:
                continue
            starts = default_starts(grid, robots) if isinstance(robots, int) else robots
            instances.append((name, grid, starts))
    elif not args.generated_only:
        skipped.append({"instance": str(maps), "reason": "no movingai_format/ or ipa_png/ there"})
    for name, grid, starts in instances:
        if args.only and name not in args.only:
            continue
        if grid.n_free > args.max_cells:
            skipped.append(
                {
                    "instance": name,
                    "cells": grid.n_free,
                    "reason": f"> --max-cells {args.max_cells}",
                }
            )
            continue
        dirt = _dirt(grid, args.seed, name)
        ours, t_ours, c_ours = _timed_plan(grid, dirt, starts, "default")
        paper, t_paper, c_paper = _timed_plan(grid, dirt, starts, "paper")
        cost = np.where(
            grid.free, grid.cell_size / DEFAULT_SPEED_M_S + PAPER_DWELL.dwell_seconds(dirt), 0.0
        )
        # The per-component bound alone, without the commute bound (planner.bounds): how
        # much the latter tightens it here.
        dwell = np.where(grid.free, PAPER_DWELL.dwell_seconds(dirt), 0.0)
        step_s = grid.cell_size / DEFAULT_SPEED_M_S
        components_lb = plan_lower_bound(grid, starts, grid.free, dwell, step_s)
        records.append(
            {
                "instance": name,
                "cells": grid.n_free,
                "robots": len(starts),
                "lb_over_component_lb": round(ours.lower_bound_s / components_lb, 4)
                if components_lb
                else None,
                "default": _summary(ours, t_ours, c_ours),
                "paper": _summary(paper, t_paper, c_paper),
                "metis": _metis(grid, starts, cost),
                "tour": _tours(grid, dirt, ours, paper, args.tour_cells, lkh),
            }
        )
    cli = [] if args.quick or args.cli_runs < 1 else _cli_runs(args.cli_runs, args.seed)
    return {
        "benchmark": "planner",
        "lkh": "elkai (LKH-3)" if lkh else "not installed or disabled",
        "cli": cli,
        "records": records,
        "skipped": skipped,
        "table_markdown": _table(records),
    }


def _cli_runs(runs: int, seed: int) -> list[dict[str, Any]]:
    """``cleanfleet plan`` in a child interpreter on the factory, clustered and spread starts
    (module docstring): median wall and CPU seconds of ``runs`` runs each."""
    factory = load_grid(FACTORY, cell_size=0.075)
    cases = [
        ("factory-clustered", _south_corner(factory, 3)),
        ("factory-spread", default_starts(factory, 3)),
    ]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, starts in cases:
            dirt_path = Path(tmp) / f"{name}.npy"
            np.save(dirt_path, _dirt(factory, seed, name))
            argv = [
                sys.executable,
                "-c",
                "import sys; from controller.cli import main; sys.exit(main(sys.argv[1:]))",
                "plan",
                "--map",
                str(FACTORY),
                "--cell-size",
                "0.075",
                "--dirt",
                str(dirt_path),
                "--turn-s",
                "0",
                "--out",
                str(Path(tmp) / f"{name}.json"),
                "--starts",
                *[f"{r},{c}" for r, c in starts],
            ]
            env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
            subprocess.run(argv, check=True, capture_output=True, env=env)  # writes the .pyc
            walls, cpus = [], []
            for _ in range(runs):
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                t = time.perf_counter()
                subprocess.run(argv, check=True, capture_output=True, env=env)
                walls.append(time.perf_counter() - t)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
            result = json.loads((Path(tmp) / f"{name}.json").read_text())
            out.append(
                {
                    "instance": name,
                    "cells": factory.n_free,
                    "wall_s": round(statistics.median(walls), 3),
                    "cpu_s": round(statistics.median(cpus), 3),
                    "makespan_over_lb": round(result["makespan_s"] / result["lower_bound_s"], 4),
                }
            )
    return out


def _table(records: list[dict[str, Any]]) -> str:
    head = (
        "| instance | cells | robots | plan s (cpu) | makespan/LB | LB/old LB | max/mean "
        "| moves/(N-1) "
        "| turns/10k moves | paper plan s | paper makespan/LB "
        "| METIS max/mean | cover moves ours / NN / N-1 | dirty TSP ours / NN / LKH |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in records:
        t = r["tour"]
        cm = t.get("coverage_moves")
        cover = f"{cm['ours']} / {cm['paper_nn']} / {cm['n_minus_1']}" if cm else "—"
        ds = t.get("dirty_subset")
        dirty = f"{ds['ours']} / {ds['paper_nn']} / {ds.get('lkh', '—')}" if ds else "—"
        rows.append(
            f"| {r['instance']} | {r['cells']} | {r['robots']} "
            f"| {r['default']['plan_s']} ({r['default']['plan_cpu_s']}) "
            f"| {r['default']['makespan_over_lb']} | {r.get('lb_over_component_lb', '—')} "
            f"| {r['default']['max_over_mean']} "
            f"| {r['default']['moves_over_n_minus_1']} | {r['default']['turns_per_10k_moves']} "
            f"| {r['paper']['plan_s']} | {r['paper']['makespan_over_lb']} "
            f"| {r['metis']['max_over_mean']} | {cover} | {dirty} |"
        )
    return head + "\n".join(rows)
