"""Runs every arm of every run of the paper's experiment as its own process, into results.json.

Le, Pham and La compare one Create 2 running its built-in Clean with three Create 2s that use
the learned dirt map (Fig. 6: duration and total battery).  Here every run ``i`` has its own
seed; all arms of a run get the SAME world and the SAME dirt deposit (the world's initial
deposit for that seed), and each arm is a simulated mission on
:func:`controller.runtime.clock.run_virtual`, so it runs as fast as the CPU allows and replays to the
same numbers.  Arms (:data:`controller.eval.arms.ARMS`):

* ``a`` -- the baseline, one robot's OI Clean (:mod:`controller.eval.builtin_arm`).
* ``b`` -- the paper's system, N robots, and ``c`` -- cleanfleet's default planner, N robots;
  each surveys, then runs the timed plan -> clean -> dock (:mod:`controller.eval.fleet_arms`).

Measurements per arm (:mod:`controller.eval.measure`): duration of the timed phase, battery
used per robot and summed (% of capacity as the paper reports it, and mAh) from the OI
battery packets 25/26 the robot streams, dirt removed / remaining and coverage from the
world's ground truth.  The summary over runs, the targets and the table are
:mod:`controller.eval.tables`.

Dirt during the timed phase: by default no new dirt falls while an arm cleans (the paper's
runs last minutes while dirt gathers over hours; the sim's one-hour cycle would otherwise add
~half a deposit during the baseline and favour the faster arm twice).  ``live_dirt=True``
keeps the world's deposits running; ``dirt_remaining_frac`` is then relative to what was on
the floor at the start plus what fell during the phase.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.eval.arms import ARMS, MAX_SEED, ArmSpec, _check_docks
from controller.eval.builtin_arm import run_builtin
from controller.eval.fleet_arms import SURVEY_FILE, run_fleet
from controller.eval.tables import LOC_METRICS, check_targets, summarise
from controller.sim.worldfile import DEFAULT_WORLD

SCHEMA = "cleanfleet.experiment/1"


def run_seeds(seed: int, runs: int) -> list[int]:
    """The seed of each run: independent streams from one master seed, stable in ``runs``
    (run i has the same seed whether 2 or 10 runs are asked for)."""
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must be in 0..{MAX_SEED}, got {seed!r}")
    if not 1 <= runs <= 1000:
        raise ValueError(f"runs must be in 1..1000, got {runs!r}")
    ss = np.random.SeedSequence(seed)
    return [int(s.generate_state(1)[0] & MAX_SEED) for s in ss.spawn(runs)]


def run_arm(spec: ArmSpec) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """One arm of one run, in this process, in virtual time."""
    t, cpu = time.perf_counter(), time.process_time()
    if spec.arm == "a":
        result, arrays = run_builtin(spec)
    else:
        result, arrays = run_fleet(spec)
    result["world"] = spec.world
    result["live_dirt"] = spec.live_dirt
    result["wall_s"] = time.perf_counter() - t
    # CPU of this process, all threads: what the experiment's time budget is made of.
    result["cpu_s"] = time.process_time() - cpu
    return result, arrays


def save_arm(out_dir: Path, result: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]) -> Path:
    """Write ``arm-<a>.json`` (and ``arm-<a>.npz`` for figures) into a run directory."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = result.pop("plan", None)
    if plan is not None:
        (out_dir / f"plan-{result['arm']}.json").write_text(json.dumps(plan))
    path = out_dir / f"arm-{result['arm']}.json"
    path.write_text(json.dumps(result, indent=1, sort_keys=True))
    if arrays:
        np.savez_compressed(out_dir / f"arm-{result['arm']}.npz", **arrays)  # type: ignore[arg-type]
    return path


# -- the whole experiment ---------------------------------------------------------------------------


MAX_JOBS = 64


def default_jobs() -> int:
    """One arm process per CPU this process may run on (the numbers do not depend on it:
    every arm is its own process on its own virtual clock); each takes ~150 MB."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_JOBS, cpus))


@dataclass(frozen=True)
class ExperimentConfig:
    runs: int = 10
    robots: int = 3
    world: str = str(DEFAULT_WORLD)
    seed: int = 0
    arms: tuple[str, ...] = ("a", "b", "c")
    jobs: int = field(default_factory=default_jobs)
    live_dirt: bool = False
    explore: bool = False
    edges: bool = True  # arm (c)'s edge passes (the fleet's default)
    closed_loop: bool = False  # arm (c)'s closed-loop Dirt Detect
    strips_m: float = 0.0  # arm (c)'s strip cells driven again (FleetOptions.strip_again_m)
    wall_follow: bool = False  # arm (c)'s wall stretches on the wall sensors (FleetOptions)

    def __post_init__(self) -> None:
        if not 1 <= self.runs <= 1000:
            raise ValueError(f"runs must be in 1..1000, got {self.runs!r}")
        if not 1 <= self.robots <= 32:
            raise ValueError(f"robots must be in 1..32, got {self.robots!r}")
        if any(a != "a" for a in self.arms):
            _check_docks(self.world, self.robots)
        if not 1 <= self.jobs <= MAX_JOBS:
            raise ValueError(f"jobs must be in 1..{MAX_JOBS}, got {self.jobs!r}")
        if not self.arms or any(a not in ARMS for a in self.arms):
            raise ValueError(
                f"arms must be a non-empty subset of {sorted(ARMS)}, got {self.arms!r}"
            )
        run_seeds(self.seed, self.runs)  # validates the seed


def survey_dir_of(out_dir: Path, arm: str) -> Path:
    """Where a fleet arm's survey of a run lives: each arm surveys on its own grid."""
    return out_dir / f"survey-{arm}"


def replay_argv(spec: ArmSpec, out_dir: Path, survey_only: bool = False) -> list[str]:
    """The command that runs (or replays) one arm of one run on its own; fleet arms reuse
    their survey in ``survey_dir_of(out_dir, arm)`` when it is there and make it when not."""
    argv = [
        sys.executable, "-m", "controller", "experiment",
        "--replay", str(spec.seed), "--robots", str(spec.robots),
        "--world", spec.world, "--out", str(out_dir),
    ]  # fmt: skip
    argv += ["--arm", spec.arm] + (["--survey-only"] if survey_only else [])
    if spec.live_dirt and not survey_only:
        argv.append("--live-dirt")
    if spec.explore:
        argv.append("--explore")
    if spec.arm == "c" and not survey_only:
        argv += (["--edges"] if spec.edges else ["--no-edges"]) + (
            ["--closed-loop"] if spec.closed_loop else []
        )
        if spec.strips_m > 0:
            argv += ["--strips", str(spec.strips_m)]
        if spec.wall_follow:
            argv.append("--wall-follow")
    return argv


def _subprocess(argv: list[str], what: str) -> None:
    env = dict(os.environ)
    # One core per process: numpy's threads would fight over the two cores.
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{what} failed (exit {proc.returncode}):\n{' '.join(argv)}\n{proc.stderr[-4000:]}"
        )


def _run_job(spec: ArmSpec, out_dir: Path, log: Callable[[str], None]) -> dict[str, Any]:
    _subprocess(replay_argv(spec, out_dir), f"arm {spec.arm} seed {spec.seed}")
    result: dict[str, Any] = json.loads((out_dir / f"arm-{spec.arm}.json").read_text())
    loc = ""
    if result.get("localization"):
        worst = LOC_METRICS["worst_loc_rmse_cm"][1](result)
        loc = f", worst localization RMSE {worst:.1f} cm"
    log(
        f"  {out_dir.name} arm {spec.arm}: {result['duration_s']:.0f} s, "
        f"battery {result['battery_used_pct']:.1f} %, "
        f"dirt left {100 * result['dirt']['remaining_frac']:.1f} %, "
        f"coverage {100 * result['coverage']:.0f} %{loc} "
        f"(wall {result['wall_s']:.0f} s, cpu {result.get('cpu_s', 0.0):.0f} s)"
    )
    return result


def run_experiment(
    cfg: ExperimentConfig, out_dir: Path, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Every arm of every run as its own process, ``cfg.jobs`` at a time; writes results.json.

    Each fleet arm of a run surveys on its own grid, then cleans: one job, two processes.
    The order is the fleet arms, then the built-in arms (the shortest jobs last)."""
    t = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = run_seeds(cfg.seed, cfg.runs)
    fleet_arms = [a for a in cfg.arms if a != "a"]
    by_run: list[dict[str, Any]] = [
        {"run": i, "seed": s, "arms": {}, "replay": {}} for i, s in enumerate(seeds)
    ]
    with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:

        def survey_then_arm(spec: ArmSpec, d: Path) -> dict[str, Any]:
            _subprocess(replay_argv(spec, d, survey_only=True), f"survey seed {spec.seed}")
            info = json.loads((survey_dir_of(d, spec.arm) / SURVEY_FILE).read_text())
            log(
                f"  {d.name} survey for {spec.arm}: {info['end_t']:.0f} s "
                f"(wall {info['wall_s']:.0f} s, cpu {info.get('cpu_s', 0.0):.0f} s)"
            )
            return _run_job(spec, d, log)

        done: list[tuple[int, ArmSpec, Future[dict[str, Any]]]] = []
        for i, s in enumerate(seeds):
            d = out_dir / f"run-{i:02d}"
            for a in fleet_arms:
                spec = ArmSpec(a, s, cfg.robots, cfg.world, cfg.live_dirt, explore=cfg.explore,
                               edges=cfg.edges, closed_loop=cfg.closed_loop,
                               strips_m=cfg.strips_m, wall_follow=cfg.wall_follow)  # fmt: skip
                done.append((i, spec, pool.submit(survey_then_arm, spec, d)))
        singles = [
            (i, ArmSpec("a", s, 1, cfg.world, cfg.live_dirt), out_dir / f"run-{i:02d}")
            for i, s in enumerate(seeds)
            if "a" in cfg.arms
        ]
        # The short built-in arms queue last, behind every fleet arm: they fill the gaps at
        # the end instead of leaving one long fleet arm running alone.
        done += [(i, spec, pool.submit(_run_job, spec, d, log)) for i, spec, d in singles]
        for i, spec, f in done:
            d = out_dir / f"run-{i:02d}"
            by_run[i]["replay"][spec.arm] = " ".join(replay_argv(spec, d))
            try:
                by_run[i]["arms"][spec.arm] = f.result()
            except RuntimeError as exc:
                # A failed arm is recorded, not fatal: the other runs still make the table.
                by_run[i].setdefault("errors", {})[spec.arm] = str(exc)[-2000:]
                log(f"  run-{i:02d} arm {spec.arm} FAILED (see results.json)")
    for run in by_run:
        run["arms"] = {a: run["arms"][a] for a in cfg.arms if a in run["arms"]}
    summary = summarise(by_run, cfg.arms)
    results = {
        "schema": SCHEMA,
        "config": {
            "runs": cfg.runs,
            "robots": cfg.robots,
            "world": cfg.world,
            "seed": cfg.seed,
            "arms": list(cfg.arms),
            "jobs": cfg.jobs,
            "live_dirt": cfg.live_dirt,
            "explore": cfg.explore,
            "edges": cfg.edges,
            "closed_loop": cfg.closed_loop,
            "strips_m": cfg.strips_m,
            "wall_follow": cfg.wall_follow,
        },
        "runs": by_run,
        "summary": summary,
        "targets": check_targets(summary),
        "wall_s": time.perf_counter() - t,
    }
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, sort_keys=False))
    return results
