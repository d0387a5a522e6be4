"""Measures fleet controller load as loop lag, CPU per robot, localization throughput and lag
while planning.

One controller process (this one) runs a :class:`~controller.fleet.fleet.Fleet` of 3, 16 and 32
robots served by a ``cleanfleet sim-world`` subprocess on sockets, in real time.  Per size:

* event-loop lag (a probe task sleeping 5 ms) p50 / p99 / max, robots streaming at 15 ms and
  lasers at the fleet's rate (5 Hz by default; ``--laser-skip 0`` offers all 10 Hz), with the
  loop's pacer (:mod:`controller.runtime.pacer`) and, the baseline, without it;
* what the loop spends its time on (:mod:`controller.bench.loopprofile`): CPU per callback,
  callbacks and CPU per iteration, the worst iterations, the GC's pauses, the pacer's queue;
  and a full collection's pause with the fleet's heap frozen and unfrozen;
* the loop thread's CPU per robot — links, parsing, safety, state machines, motion — as a
  percentage of one core (``time.thread_time`` on the loop thread, so localization threads
  are not counted);
* localization at its worst case, every robot's tracker matching every scan: in the worker
  processes (:mod:`controller.fleet.matchpool`, ``--processes``) and, as the baseline in the
  same run on the same fleet, on the fleet's thread pool (which shares the loop's GIL) --
  then in the processes without the pacer (the baseline) --
  the loop's lag, scans matched per second per robot against those offered and against the
  rate needed to match a robot at top speed (0.5 m/s) every 10 cm, and the CPU of the whole
  controller (every thread, plus the workers) and of the simulator beside it;
* on the first size, the web dashboard's cost: the loop lag with two event-stream clients
  connected against none just before and after (:mod:`controller.bench.dashboard`);
* the loop lag while ``planner.plan`` computes a 10,000-cell plan in the worker process
  (:mod:`controller.runtime.planwork`, as the mission does), with two baselines: the same plan on
  the loop (the stall it avoids) and on a thread (which shares the loop's GIL).

Baseline for the lag figures: the same probe on an idle loop, measured first.  The JSON's
``targets_met_at_32_robots`` says whether each of the issue's targets was met.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.lidar.link import SCAN_PERIOD_S
from controller.runtime.lagprobe import LagProbe
from controller.runtime.planwork import off_loop

TARGET_LAG_P99_MS = 5.0
TARGET_CPU_PCT_PER_ROBOT = 2.0
NEEDED_MATCH_HZ = 0.5 / 0.10  # top speed / 10 cm


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="3,16,32", help="fleet sizes, comma-separated")
    parser.add_argument("--seconds", type=float, default=8.0, help="wall seconds per phase")
    parser.add_argument("--plan-cells", type=int, default=10_000)
    parser.add_argument(
        "--laser-skip",
        type=int,
        default=None,
        help="revolutions the lasers skip after each one sent (default: the fleet's, 1 = 5 Hz)",
    )
    parser.add_argument(
        "--dashboard-rounds",
        type=int,
        default=None,
        help="runs with two dashboard clients, each between two without, on the first size "
        "(default 5; 0: no dashboard phase)",
    )
    parser.add_argument(
        "--processes",
        type=int,
        default=None,
        help="matcher worker processes (default: the fleet's localization_processes)",
    )


#: The lag's tail percentiles kept beside p50/p99/max: what the dashboard phase reads its
#: bound from (a cost that takes a share f of the loop can move p99 at most to p(99 + 100 f)).
TAIL_PERCENTILES = (99.0, 99.1, 99.2, 99.3, 99.4, 99.5, 99.6, 99.7, 99.8, 99.9)


async def _probe(seconds: float) -> dict[str, Any]:
    probe = LagProbe(interval=0.005, window=100_000)
    probe.start()
    await asyncio.sleep(seconds)  # wall time: this is the benchmark's own stopwatch
    await probe.stop()
    out: dict[str, Any] = dict(probe.stats())
    if probe.samples:
        a = np.fromiter(probe.samples, float) * 1000.0
        out["tail_ms"] = [float(v) for v in np.percentile(a, TAIL_PERCENTILES)]
    return out


def _dock_pose(dock: Any) -> tuple[float, float, float]:
    """The world's dock pose for a robot, or the origin when the world gives none."""
    x, y, th = dock or (0.0, 0.0, 0.0)
    return (float(x), float(y), float(th))


async def _fleet_phase(
    n: int,
    seconds: float,
    world: Path,
    laser_skip: int,
    processes: int,
    dashboard_rounds: int = 0,
) -> dict[str, Any]:
    from controller.fleet.fleet import Fleet
    from controller.fleet.matchpool import shared_pool
    from controller.fleet.options import FleetOptions, RobotSpec
    from controller.mapping.mapfiles import load_ros_map
    from controller.runtime.store import Store
    from controller.sim.launch import start_world, stop_world

    with tempfile.TemporaryDirectory(prefix="cleanfleet-bench-") as tmp:
        args = argparse.Namespace(world=world, robots=n, speed=1.0, seed=0)
        log = (Path(tmp) / "world.log").open("w")
        proc, info = start_world(args, Path(tmp) / "truth.jsonl", log)
        try:
            specs = [
                RobotSpec(r["name"], r["oi"], r["laser"], _dock_pose(r["dock"]))
                for r in info["robots"]
            ]
            store = Store(Path(tmp) / "state")
            options = FleetOptions(
                localization_workers=2,
                localization_processes=processes,
                laser_scan_skip=laser_skip,
            )
            fleet = Fleet(specs, store, options=options)
            task = asyncio.create_task(fleet.run())
            await fleet.started()
            missing = await fleet.wait_connected(30.0)
            await asyncio.sleep(2.0)  # lasers up, streams steady
            frames0 = sum(u.agent.supervisor.stats.frames for u in fleet.units.values())
            cpu0, wall0 = time.thread_time(), time.perf_counter()
            lag = await _probe(seconds)
            cpu1, wall1 = time.thread_time(), time.perf_counter()
            frames1 = sum(u.agent.supervisor.stats.frames for u in fleet.units.values())
            stale = sum(u.agent.supervisor.stats.stale_episodes for u in fleet.units.values())
            # The causes, measured apart (the wrapping costs ~1 us a callback): what runs
            # on the loop per callback and per iteration, and the GC's pauses.
            streaming_profile = await _profiled(min(seconds, 5.0))
            with _unpaced():  # the baseline: every burst in one block, as it arrives
                unpaced_lag = await _probe(seconds)
                unpaced_profile = await _profiled(min(seconds, 5.0))
            heap = _gc_full_pass()
            cpu_pct = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
            dash_cost = None
            if dashboard_rounds:
                from controller.bench.dashboard import dashboard_cost

                dash_cost = await dashboard_cost(fleet, seconds, _probe, dashboard_rounds)

            # Localization at its worst: every scan of every robot matched, off the loop:
            # on the fleet's threads (the baseline) and in the worker processes.
            spec = json.loads(Path(world).read_text())
            occ, res, origin = load_ros_map(Path(world).parent / spec["map"])
            ros = occ[::-1].copy()
            base = fleet.options
            sim_pid = proc.pid
            fleet.options = replace(base, localization_processes=0)
            on_threads = await _matching(fleet, seconds, ros, res, origin, sim_pid, None)
            fleet.options = replace(base, localization_processes=processes)
            pool = shared_pool(processes)
            await pool.warm_up()  # started, not measured: a worker's start costs 1-2 s of CPU
            in_workers = await _matching(fleet, seconds, ros, res, origin, sim_pid, pool)
            in_workers["profile"] = await _profiled(min(seconds, 5.0))
            with _unpaced():
                unpaced = await _matching(fleet, seconds, ros, res, origin, sim_pid, pool)
            fleet.options = base
            await fleet.shutdown()
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await store.aclose()
        finally:
            stop_world(proc)
            log.close()
    return {
        "robots": n,
        "laser_hz": 1.0 / (SCAN_PERIOD_S * (laser_skip + 1)),
        "connected": n - len(missing),
        "frames_per_s": (frames1 - frames0) / (wall1 - wall0),
        "stale_episodes": stale,
        "loop_lag_ms": lag,
        "baseline_unpaced_loop_lag_ms": unpaced_lag,
        "loop_cpu_pct_of_core": cpu_pct,
        "loop_cpu_pct_per_robot": cpu_pct / n,
        "localization": {
            "processes": in_workers,
            "baseline_threads": on_threads,
            "baseline_processes_unpaced": unpaced,
            "needed_per_robot_at_top_speed": NEEDED_MATCH_HZ,
        },
        "dashboard": dash_cost,
        "streaming_profile": streaming_profile,
        "baseline_unpaced_streaming_profile": unpaced_profile,
        "gc_full_pass": heap,
        "targets_met": _targets_met(lag, cpu_pct / n, in_workers),
    }


def _targets_met(lag: dict[str, Any], cpu_per_robot: float, m: dict[str, Any]) -> dict[str, Any]:
    """Each target of the issue (loop lag p99 <= 5 ms streaming and while every scan is
    matched in the workers, every scan matched, CPU per robot <= 2 %), and all of them."""
    met = {
        "loop_lag_p99_streaming": lag["p99_ms"] <= TARGET_LAG_P99_MS,
        "loop_cpu_per_robot_streaming": cpu_per_robot <= TARGET_CPU_PCT_PER_ROBOT,
        "loop_lag_p99_matching_in_processes": m["loop_lag_ms"]["p99_ms"] <= TARGET_LAG_P99_MS,
        "every_scan_matched_in_processes": bool(m["every_scan_matched"]),
        "controller_cpu_per_robot_matching_in_processes": m["controller_cpu_pct_per_robot"]
        <= TARGET_CPU_PCT_PER_ROBOT,
    }
    return {**met, "all": all(met.values())}


async def _profiled(seconds: float) -> dict[str, Any]:
    """The loop's own work for ``seconds``: per callback, per iteration, GC pauses, and the
    loop's pacer (controller.runtime.pacer) in that time."""
    from controller.bench.loopprofile import LoopProfile
    from controller.runtime.pacer import loop_pacer

    pacer = loop_pacer()
    before = pacer.stats.as_dict()
    pacer.stats.max_wait_s = pacer.stats.max_queue = 0
    prof = LoopProfile()
    prof.install()
    try:
        lag = await _probe(seconds)
    finally:
        prof.uninstall()
    after = pacer.stats.as_dict()
    paced = {k: after[k] - before[k] for k in ("calls", "queued", "slices", "work_s")}
    paced.update(max_queue=after["max_queue"], max_wait_ms=1000.0 * after["max_wait_s"])
    return {"loop_lag_ms_profiled": lag, **prof.report(), "pacer": paced}


@contextlib.contextmanager
def _unpaced() -> Iterator[None]:
    """The loop's pacer off (an unbounded budget: every call runs as it comes), as before it
    was there."""
    from controller.runtime.pacer import loop_pacer

    pacer = loop_pacer()
    budget, pacer.budget_s = pacer.budget_s, math.inf
    try:
        yield
    finally:
        pacer.budget_s = budget


def _gc_full_pass() -> dict[str, Any]:
    """A full collection's pause with the fleet's heap frozen (controller.runtime.heap) and,
    the baseline, with it unfrozen, one after the other."""
    frozen = gc.get_freeze_count()
    t0 = time.perf_counter()
    gc.collect()
    with_freeze = time.perf_counter() - t0
    gc.unfreeze()
    t0 = time.perf_counter()
    gc.collect()
    without = time.perf_counter() - t0
    tracked = len(gc.get_objects())
    gc.freeze()  # as the fleet had it (its heap's garbage is gone by now)
    return {
        "objects_frozen": frozen,
        "objects_tracked": tracked,
        "pause_ms_frozen": 1000.0 * with_freeze,
        "pause_ms_unfrozen_baseline": 1000.0 * without,
    }


def _proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``; None elsewhere
    or when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_of(pids: list[int]) -> float | None:
    vals = [_proc_cpu_s(p) for p in pids]
    return None if any(v is None for v in vals) else sum(v for v in vals if v is not None)


async def _matching(
    fleet: Any,
    seconds: float,
    ros: Any,
    res: float,
    origin: Any,
    sim_pid: int,
    pool: Any,
) -> dict[str, Any]:
    """Every robot matches every scan for ``seconds``: the loop's lag, the matches made, and
    the CPU of the controller (its every thread, plus the worker processes when ``pool``) and
    of the simulator, in % of one core."""
    from controller.localization.localizer import Localizer

    n = len(fleet.units)
    for u in fleet.units.values():
        p = u.pose()
        start = (0.0, 0.0, 0.0) if p is None else (p.x, p.y, p.theta)
        u.tracker.every_m = 0.0
        u.tracker.every_rad = 0.0
        u.tracker.matcher = Localizer(ros, start, resolution=res, origin=origin)
    await asyncio.sleep(1.0)  # the maps and states reach the workers, the threads warm up
    stats = [u.tracker.stats for u in fleet.units.values()]
    matched0, scans0 = sum(s.matched for s in stats), sum(s.scans for s in stats)
    spent0, workers0 = sum(s.match_seconds for s in stats), sum(s.in_workers for s in stats)
    pids = [] if pool is None else pool.pids()
    cpu0, wcpu0, scpu0 = time.process_time(), _cpu_of(pids), _proc_cpu_s(sim_pid)
    t0 = time.perf_counter()
    lag = await _probe(seconds)
    dt = time.perf_counter() - t0
    cpu1, wcpu1, scpu1 = time.process_time(), _cpu_of(pids), _proc_cpu_s(sim_pid)
    matched = sum(s.matched for s in stats) - matched0
    scans = sum(s.scans for s in stats) - scans0
    spent = sum(s.match_seconds for s in stats) - spent0
    workers = sum(s.in_workers for s in stats) - workers0
    ctl = cpu1 - cpu0
    if wcpu0 is not None and wcpu1 is not None:
        ctl += wcpu1 - wcpu0
    sim = None if scpu0 is None or scpu1 is None else 100.0 * (scpu1 - scpu0) / dt
    per_robot_hz = matched / dt / n
    return {
        "where": "threads" if pool is None else f"{pool.size} processes",
        # The machine's load as the phase ended: on a shared machine it explains the figures.
        "load_average_1m": os.getloadavg()[0],
        "loop_lag_ms": lag,
        "scans_per_s": scans / dt,
        "matched_per_s": matched / dt,
        "matched_per_s_per_robot": per_robot_hz,
        "matched_in_workers": workers,
        # A match in flight when a scan arrives skips it (one per robot at a time).
        "every_scan_matched": matched >= 0.97 * scans,
        "keeps_up": per_robot_hz >= 0.97 * NEEDED_MATCH_HZ,  # a 5 Hz laser offers 5.0
        "match_ms_mean": 1000.0 * spent / matched if matched else None,
        "controller_cpu_pct_of_core": 100.0 * ctl / dt,
        "controller_cpu_pct_per_robot": 100.0 * ctl / dt / n,
        "simulator_cpu_pct_of_core": sim,
    }


def _plan_inputs(cells: int, seed: int = 0) -> tuple[Any, Any, list[tuple[int, int]]]:
    from planner.grid import Grid

    side = int(np.ceil(np.sqrt(cells / 0.9)))
    rng = np.random.default_rng(seed)
    free = np.ones((side, side), dtype=bool)
    # Machines: rectangles that leave the floor connected.
    for _ in range(side // 6):
        r, c = rng.integers(2, side - 6, size=2)
        free[r : r + 3, c : c + 4] = False
    grid = Grid(free)
    dirt = rng.gamma(2.0, 10.0, size=free.shape)
    fc = grid.free_cells()
    starts = [tuple(int(v) for v in fc[i]) for i in (0, len(fc) // 2, len(fc) - 1)]
    return grid, dirt, starts  # type: ignore[return-value]


async def _plan_phase(cells: int) -> dict[str, Any]:
    from planner.plan import plan

    grid, dirt, starts = _plan_inputs(cells)
    await off_loop(len, ())  # start the worker process outside the measurement
    probe = LagProbe(interval=0.002, window=100_000)
    probe.start()
    t0 = time.perf_counter()
    await off_loop(plan, grid, dirt, starts)
    threaded = time.perf_counter() - t0
    await probe.stop()
    lag = probe.stats()
    # A second baseline: the same plan on a thread, which shares the loop's GIL.
    probe = LagProbe(interval=0.002, window=100_000)
    probe.start()
    t0 = time.perf_counter()
    await asyncio.to_thread(plan, grid, dirt, starts)
    on_thread = time.perf_counter() - t0
    await probe.stop()
    thread_lag = probe.stats()
    probe = LagProbe(interval=0.002, window=100_000)
    probe.start()
    await asyncio.sleep(0.01)
    t0 = time.perf_counter()
    plan(grid, dirt, starts)  # the baseline: the same plan on the loop
    blocking = time.perf_counter() - t0
    await asyncio.sleep(0.01)
    await probe.stop()
    return {
        "cells": int(grid.n_free),
        "robots": len(starts),
        "plan_s": threaded,
        "loop_lag_ms_while_planning": lag,
        "stall_under_20ms": lag["max_ms"] <= 20.0,
        "baseline_on_loop": {"plan_s": blocking, "loop_stall_ms": probe.stats()["max_ms"]},
        "baseline_on_thread": {"plan_s": on_thread, "loop_lag_ms": thread_lag},
    }


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    from controller.sim.worldfile import DEFAULT_WORLD

    sizes = [int(s) for s in str(args.sizes).split(",") if s.strip()]
    if not sizes or min(sizes) < 1 or max(sizes) > 64:
        raise SystemExit(f"--sizes must be 1..64 robots each, got {args.sizes!r}")
    from controller.fleet.options import FleetOptions

    skip = FleetOptions.laser_scan_skip if args.laser_skip is None else int(args.laser_skip)
    if not 0 <= skip <= 9:
        raise SystemExit(f"--laser-skip must be in 0..9, got {args.laser_skip!r}")
    procs = FleetOptions.localization_processes if args.processes is None else args.processes
    if not 1 <= procs <= 16:
        raise SystemExit(f"--processes must be in 1..16, got {args.processes!r}")
    from controller.bench.dashboard import ROUNDS

    rounds = ROUNDS if args.dashboard_rounds is None else int(args.dashboard_rounds)
    if not 0 <= rounds <= 50:
        raise SystemExit(f"--dashboard-rounds must be in 0..50, got {args.dashboard_rounds!r}")
    idle = await _probe(min(args.seconds, 3.0))
    fleets = []
    for n in sizes:
        # The dashboard's cost on the first (smallest) fleet: three robots by default.
        first = rounds if n == sizes[0] else 0
        fleets.append(await _fleet_phase(n, args.seconds, Path(DEFAULT_WORLD), skip, procs, first))
        # Each phase on a clean heap: the cyclic GC's pass over a 32-robot fleet's leftovers
        # stalled the next phase's loop by 28-54 ms, which was charged to planning.
        gc.collect()
    planning = await _plan_phase(args.plan_cells)
    return {
        "bench": "fleet",
        "baseline_idle_loop_lag_ms": idle,
        "fleets": fleets,
        "planning": planning,
        # Per fleet size: every target of the issue met in this run (details per fleet).
        "all_targets_met": {str(f["robots"]): f["targets_met"]["all"] for f in fleets},
        # The issue's targets are for 32 robots (at 3, two workers' fixed cost over three
        # robots is more than 2 % each): this is the line that says whether they are met.
        "targets_met_at_32_robots": next(
            (f["targets_met"] for f in fleets if f["robots"] == 32), None
        ),
        # The machine's load as the run ended: wall-clock lag on a loaded machine is not the
        # controller's own (its streaming_profile's CPU figures are).
        "load_average_1m_end": os.getloadavg()[0],
        "targets": {
            "loop_lag_p99_ms": TARGET_LAG_P99_MS,
            "loop_cpu_pct_per_robot": TARGET_CPU_PCT_PER_ROBOT,
            "match_hz_per_robot": NEEDED_MATCH_HZ,
            "plan_stall_ms": 20.0,
        },
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    import sys

    from controller.runtime.logsetup import configure_logging

    configure_logging("warning", stream=sys.stderr)  # stdout carries the JSON alone
    return asyncio.run(_main(args))
