"""Runs arms (b) and (c) of the experiment, in which the fleet surveys, then plans, cleans and
docks on the run's deposit.

* ``b`` -- the paper's system (``method="paper"``: Algorithm 1 partition, nearest-neighbour
  tours, the paper's dwell table), N robots.
* ``c`` -- cleanfleet's default planner, N robots.

Each fleet arm surveys first, on its own grid (the paper's 0.4 m cells at 0.25 m/s,
cleanfleet's 0.3 m at 0.4 m/s: a reading is a count per cell of the grid it was made on):
the :class:`~controller.fleet.fleet.Fleet` is given the floor plan (walls, machines, dock
towers -- what its laser would map; ``explore=True`` lets the first robot map instead), drives
its dirt passes on a world with the run's survey seed (the same for both arms), docks, and
leaves its store.  The arm then copies that store into a fresh world with the run's deposit,
robots on their docks, and its clock set one dirt cycle (the deposit's age) after the
survey, so the learned model predicts the dirt that is there.  The timed phase is plan ->
clean -> dock: from the plan phase's start (the planner runs on a thread, which costs no
virtual time) to the moment the last robot is back on its dock -- as arm (a) is timed from
Clean to its dock.  Battery comes from the packets the fleet itself receives.  Both phases
run on :func:`controller.eval.fleet_on_sim.fleet_on_sim`.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.app.commands import start_mission
from controller.eval.arms import ARMS, MAX_SEED, ArmSpec
from controller.eval.fleet_on_sim import fleet_on_sim
from controller.eval.measure import (
    BatteryReading,
    CoverageTracker,
    DirtBound,
    DirtLedger,
    _battery_totals,
    _truth_arrays,
    freeze_deposits,
)
from controller.runtime.clock import Clock, run_virtual
from controller.sim.dirt import PAPER_CELL_M
from controller.sim.dock import TOWER_RADIUS_M
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import keepout_of, load_world
from oi.packets import ChargingSources
from planner.dwell import DEFAULT_SPEED_M_S

# The survey learns the dirt map and the map; then the floor is given the run's deposit and
# the timed phase runs plan -> clean -> dock from the docks, as arm (a) runs Clean -> dock.
SURVEY_PHASES = ("survey", "dock")
CLEAN_PHASES = ("plan", "clean", "dock")
METHODS = {"b": "paper", "c": "default"}
SURVEY_FILE = "survey.json"
# Bounds on a fleet that gets stuck (a tour that never ends, a dock never found), so that an
# experiment always finishes and says so instead of hanging.
TASK_TIMEOUT_S = 1200.0
MISSION_MAX_S = 3 * 3600.0


def survey_seed(seed: int) -> int:
    """The survey's world seed: its own dirt, independent of the deposit the arms clean."""
    return int(np.random.SeedSequence([seed, 1]).generate_state(1)[0] & MAX_SEED)


def fleet_options(
    world: str,
    seed: int,
    method: str,
    *,
    edges: bool = True,
    closed_loop: bool = False,
    strips_m: float = 0.0,
    wall_follow: bool = False,
) -> Any:
    """The fleet's options for an arm: the paper's (b) or cleanfleet's (c), whose levers
    ``edges`` (edge passes) and ``closed_loop`` (closed-loop Dirt Detect) the experiment can
    turn on and off (the paper's arm has neither)."""
    from controller.fleet.options import FleetOptions

    # The paper's arm plans what the paper plans -- partition, tours and dwell over its grid
    # of whole cells -- on cleanfleet's controller, which drives each planned cell (hugging
    # walls inside it).  Reaching past a cell into the partial cells the grid drops decides
    # which floor is cleaned, a planning choice the paper does not make: cleanfleet's only.
    reach = 0.0 if method == "paper" else FleetOptions.hug_reach_m
    # ... on its own 0.4 m cells (its dwell table counts dirt per 0.4 m cell), driven at the
    # 0.25 m/s of a slow cleaning pass.  cleanfleet's default lays 0.3 m cells, driven at
    # 0.4 m/s: lanes closer than the head, so no strip of floor lies between two of them.
    paper = method == "paper"
    cell = PAPER_CELL_M if paper else FleetOptions.cell_size_m
    speed = DEFAULT_SPEED_M_S if paper else FleetOptions.clean_speed_m_s
    # One localization worker: scan matches then finish in a fixed order, so a seed replays
    # to the same numbers (two workers would race, and the fleet would see them in either order).
    return FleetOptions(
        plan_method=method,
        cell_size_m=cell,
        clean_speed_m_s=speed,
        hug_reach_m=reach,
        seed=seed,
        keepout=keepout_of(world),
        localization_workers=1,
        task_timeout_s=TASK_TIMEOUT_S,
        # The paper dwells by a fixed table, with no feedback from the counts, and drives no
        # edge pass; (c) runs the fleet's rule with the levers asked for.
        dirt_detect=replace(FleetOptions.dirt_detect, enabled=closed_loop and not paper),
        edge_passes=edges and not paper,
        strip_again_m=0.0 if paper else strips_m,
        wall_follow=wall_follow and not paper,
    )


async def _mission(fleet: Any, phases: Sequence[str], max_s: float) -> tuple[Any, dict[str, Any]]:
    """Run one mission to its end, or cancel it after ``max_s`` simulated seconds."""
    mission = start_mission(fleet, phases)
    try:
        summary: dict[str, Any] = await asyncio.wait_for(fleet.wait_mission(), max_s)
    except TimeoutError:
        summary = mission.summary()
        summary["status"] = "timeout"
    return mission, summary


@dataclass
class _DockWatch:
    """Each robot's battery and dock arrivals, from the OI frames the fleet itself receives."""

    units: list[Any]
    start_mah: dict[str, int] = field(default_factory=dict)
    capacity_mah: dict[str, int] = field(default_factory=dict)
    left: dict[str, bool] = field(default_factory=dict)
    home: dict[str, bool] = field(default_factory=dict)
    arrival: dict[str, tuple[float, int]] = field(default_factory=dict)
    last: dict[str, tuple[float, int]] = field(default_factory=dict)

    def mark_start(self) -> None:
        """Battery at the start of the timed phase (robots still on their docks)."""
        for u in self.units:
            f = u.agent.supervisor.latest
            if f is None or 25 not in f.values:
                raise RuntimeError(f"{u.name}: no battery packets before the timed phase")
            self.start_mah[u.name] = int(f.values[25])
            self.capacity_mah[u.name] = int(f.values[26])
            self.home[u.name] = bool(f.values.get(34, 0) & ChargingSources.HOME_BASE)
            self.left[u.name] = False

    def poll(self) -> None:
        for u in self.units:
            f = u.agent.supervisor.latest
            if f is None:
                continue
            home = bool(f.values.get(34, 0) & ChargingSources.HOME_BASE)
            self.last[u.name] = (f.t, int(f.values[25]))
            if not home:
                self.left[u.name] = True
            elif not self.home.get(u.name, False) and self.left.get(u.name, False):
                # The last arrival counts: brushing past a dock mid-clean is not the end.
                self.arrival[u.name] = (f.t, int(f.values[25]))
            self.home[u.name] = home

    def report(self, t0: float) -> tuple[float, list[dict[str, Any]]]:
        robots = []
        end = t0
        for u in self.units:
            docked = u.name in self.arrival and self.home.get(u.name, False)
            t, mah = self.arrival[u.name] if docked else self.last[u.name]
            end = max(end, t)
            b = BatteryReading(self.start_mah[u.name], mah, self.capacity_mah[u.name])
            # When it was home: the mission docks every robot once the last tour is done, so
            # one that finished its share early waits on the floor first.
            robots.append({**b.report(u.name, docked), "home_after_s": t - t0})
        return end - t0, robots


@dataclass
class _PoseAudit:
    """Each robot's localization error against the world's truth, sampled once a second while
    the fleet has an estimate (the experiment's numbers mean little if a robot was lost)."""

    units: list[Any]
    sim: SimWorld
    period_s: float = 1.0
    errors: dict[str, list[float]] = field(default_factory=dict)

    def sample(self) -> None:
        truth = {r.name: b for r, b in zip(self.sim.robots, self.sim.bodies, strict=True)}
        for u in self.units:
            est = u.agent.pose()
            body = truth.get(u.name)
            if est is None or body is None:
                continue
            err = float(np.hypot(est.x - body.x, est.y - body.y))
            self.errors.setdefault(u.name, []).append(err)

    async def run(self, clock: Clock) -> None:
        while True:
            self.sample()
            await clock.sleep(self.period_s)

    def report(self) -> dict[str, dict[str, float | int | None]]:
        out: dict[str, dict[str, float | int | None]] = {}
        for u in self.units:
            e = np.asarray(self.errors.get(u.name, []), dtype=np.float64)
            out[u.name] = {
                "samples": int(e.size),
                "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else None,
                "max_m": float(e.max()) if e.size else None,
            }
        return out


def floor_plan(sim: SimWorld) -> tuple[npt.NDArray[np.int8], float, tuple[float, float, float]]:
    """The world's walls, machines and dock towers as a ROS occupancy grid (100 solid, 0 free,
    row 0 at the bottom): the floor plan an operator would hand the fleet instead of a mapping
    run — what the laser would have mapped, towers included."""
    w = sim.world
    solid = w.occupied.copy()
    rows, cols = solid.shape
    xs = w.origin[0] + (np.arange(cols) + 0.5) * w.resolution
    ys = w.origin[1] + (np.arange(rows) + 0.5) * w.resolution
    for d in sim.docks:
        near = np.hypot(xs[None, :] - d.ex, ys[:, None] - d.ey) <= TOWER_RADIUS_M + w.resolution
        solid |= near
    occ = np.where(solid, 100, 0).astype(np.int8)
    return occ, w.resolution, (w.origin[0], w.origin[1], 0.0)


def run_survey(
    world: str,
    robots: int,
    seed: int,
    out_dir: Path,
    explore: bool = False,
    method: str = "default",
) -> dict[str, Any]:
    """The fleet's survey on its own world — given the floor plan (or, with ``explore``, the
    first robot maps it), dirt passes, then dock; leaves the fleet's store in
    ``out_dir/state`` and a summary in ``out_dir/survey.json``.

    ``method`` is the arm's planner: each fleet arm surveys with its own options, because the
    readings are counts per cell of its own grid (the paper's 0.4 m, cleanfleet's 0.3 m)."""
    t, cpu = time.perf_counter(), time.process_time()
    w, settings = load_world(world)
    sim = SimWorld(w, robots, seed=survey_seed(seed), dirt=settings)
    state = out_dir / "state"
    if state.exists():
        shutil.rmtree(state)
    # Survey passes a dirt cycle apart: each reads a cycle's dirt, not what the last pass
    # left behind seconds earlier (that inflated the rates ~36-fold).
    options = replace(fleet_options(world, seed, method), survey_interval_s=settings.cycle_s)
    nights = np.random.default_rng([survey_seed(seed), 7])

    async def main() -> dict[str, Any]:
        async with fleet_on_sim(sim, state, options, nights=nights) as on_sim:
            fleet = on_sim.fleet
            if not explore:
                from controller.fleet.fleet_map import save_map, set_map

                set_map(fleet, *floor_plan(sim))
                await save_map(fleet, None)
            _, summary = await _mission(fleet, SURVEY_PHASES, MISSION_MAX_S)
            return {"summary": summary, "end_t": fleet.clock.now(), "end_wall": fleet.clock.wall()}

    try:
        out = run_virtual(main)
    finally:
        sim.close()
    map_err = None
    if explore:
        from controller.eval.truthscore import map_error
        from controller.mapping.mapfiles import load_ros_map

        # The fleet's own map against the world (see truthscore.map_error), turned about the
        # mapping robot's dock.
        occ, res, origin = load_ros_map(state / "maps" / "map.yaml")
        map_err = map_error(occ[::-1], res, origin, sim.world, sim.robots[0].dock_pose or (0, 0))
    info = {
        "seed": seed,
        "survey_seed": survey_seed(seed),
        "map_error": map_err,
        "world": world,
        "robots": robots,
        "explore": explore,
        "method": method,
        "end_t": out["end_t"],
        "end_wall": out["end_wall"],
        "survey_interval_s": options.survey_interval_s,
        "status": out["summary"]["status"],
        "mission": out["summary"],
        "wall_s": time.perf_counter() - t,
        "cpu_s": time.process_time() - cpu,
    }
    (out_dir / SURVEY_FILE).write_text(json.dumps(info, indent=1, default=float))
    return info


def _cached_survey(survey_dir: Path, spec: ArmSpec) -> dict[str, Any] | None:
    path = survey_dir / SURVEY_FILE
    if not path.is_file():
        return None
    info: dict[str, Any] = json.loads(path.read_text())
    key: tuple[Any, ...] = (info["seed"], info["world"], info["robots"], info.get("explore", False))
    key += (info.get("method"),)  # a survey made before each arm had its own has none
    want = (spec.seed, spec.world, spec.robots, spec.explore, METHODS[spec.arm])
    same = key == want and "end_wall" in info
    return info if same and (survey_dir / "state").is_dir() else None


def run_fleet(spec: ArmSpec) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """Arms (b) and (c): survey (kept in ``spec.survey_dir`` when given, and reused from there
    when it is this arm's), then the timed plan -> clean -> dock on a fresh world with the
    run's deposit."""
    method = METHODS[spec.arm]
    with tempfile.TemporaryDirectory(prefix="cleanfleet-exp-") as tmp:
        survey_dir = Path(spec.survey_dir) if spec.survey_dir else Path(tmp) / "survey"
        info = _cached_survey(survey_dir, spec)
        if info is None:
            survey_dir.mkdir(parents=True, exist_ok=True)
            info = run_survey(spec.world, spec.robots, spec.seed, survey_dir, spec.explore, method)
        if info["status"] not in ("done", "timeout"):
            raise RuntimeError(f"the survey ended {info['status']!r}")
        state = Path(tmp) / "state"
        shutil.copytree(survey_dir / "state", state)
        return _timed_clean(spec, method, state, info)


def _timed_clean(
    spec: ArmSpec, method: str, state: Path, survey: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    from controller.fleet.fleet_map import load_stored_map

    world, settings = load_world(spec.world)
    sim = SimWorld(world, spec.robots, seed=spec.seed, dirt=settings)
    if not spec.live_dirt:
        freeze_deposits(sim)
    tracker = CoverageTracker(sim)
    ledger = DirtLedger.start(sim, tracker.cleanable)
    bound = DirtBound.start(sim, tracker.cleanable, settings.pickup_tau_s)
    dirt0 = sim.dirt_grid()
    options = fleet_options(
        spec.world,
        spec.seed,
        method,
        edges=spec.edges,
        closed_loop=spec.closed_loop,
        strips_m=spec.strips_m,
        wall_follow=spec.wall_follow,
    )
    # The deposit is what gathers over the world's initial cycles: the fleet cleans that long
    # after its survey, so its dirt model predicts the dirt that is really there.
    start = float(survey["end_wall"]) + settings.initial_cycles * settings.cycle_s

    # The battery watch looks at the fleet's latest frames once per world tick (one stream
    # period), from the world's own tick hook rather than from a timer task of its own.
    watches: list[_DockWatch] = []

    def on_tick(s: SimWorld) -> None:
        tracker.on_tick(s)
        for w in watches:
            w.poll()

    async def main() -> dict[str, Any]:
        async with fleet_on_sim(sim, state, options, on_tick=on_tick) as on_sim:
            fleet = on_sim.fleet
            missing = await fleet.wait_connected()
            if missing:
                raise RuntimeError(f"robots never connected: {missing}")
            if not await load_stored_map(fleet):
                raise RuntimeError("the survey stored no map")
            fleet.set_localizers(fleet.active_units())
            watch = _DockWatch(list(fleet.units.values()))
            watch.mark_start()
            watches.append(watch)
            audit = _PoseAudit(list(fleet.units.values()), sim)
            auditor = asyncio.create_task(audit.run(fleet.clock))
            try:
                mission, summary = await _mission(fleet, CLEAN_PHASES, MISSION_MAX_S)
            finally:
                watches.clear()
                auditor.cancel()
            watch.poll()
            t0 = float(summary["phases"]["plan"]["start"])
            duration, robots = watch.report(t0)
            plan = mission.plan
            return {
                "duration_s": duration,
                "robots": robots,
                "mission": summary,
                "localization": audit.report(),
                "plan": None if plan is None else plan.to_json(),
                "expected": None if mission.expected is None else np.asarray(mission.expected),
            }

    try:
        out = run_virtual(main, start=start)
    finally:
        sim.close()
    mission = out["mission"]
    result: dict[str, Any] = {
        "arm": spec.arm,
        "label": ARMS[spec.arm],
        "seed": spec.seed,
        "n_robots": spec.robots,
        "method": method,
        "levers": {
            "edges": options.edge_passes,
            "closed_loop": options.dirt_detect.enabled,
            "strips_m": options.strip_again_m,
        },
        "duration_s": out["duration_s"],
        **_battery_totals(out["robots"]),
        "dirt": ledger.report(sim, tracker.unpassed),
        "dirt_bound": bound.report(tracker.cleaning_s),
        "coverage": tracker.coverage,
        "all_docked": all(r["docked"] for r in out["robots"]),
        "robots": out["robots"],
        "localization": out["localization"],
        "mission": {
            "status": mission["status"],
            "cell_coverage": mission["coverage"],
            "cells_total": mission["cells_total"],
            "replans": mission["replans"],
            "sweep_rounds": mission["sweep_rounds"],
            "failures": mission["failures"],
            "phases": mission["phases"],
        },
        "plan_makespan_s": None if out["plan"] is None else out["plan"]["makespan_s"],
        "survey": {k: survey[k] for k in ("survey_seed", "end_t", "status")},
        "clean_start_t": start,
        "sim_s": sim.time,
    }
    arrays = _truth_arrays(sim, dirt0, tracker)
    if out["expected"] is not None:
        arrays["expected_dirt"] = out["expected"]
    if out["plan"] is not None:
        result["plan"] = out["plan"]
    return result, arrays
