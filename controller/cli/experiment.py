"""`cleanfleet experiment` — the paper's experiment, or one arm replayed.

``cleanfleet experiment [--runs 10] [--robots 3] [--world W] [--seed S] [--out DIR]`` runs
every arm of every run as its own process (``--jobs`` at a time) and writes ``results.json``,
``table.md`` and the figures into DIR.  ``cleanfleet experiment --replay RUN_SEED --arm A``
runs one arm of one run alone, in this process, and prints its JSON; the full experiment runs
exactly that command for each job, so a replay reproduces a run's numbers.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from dataclasses import replace
from pathlib import Path

from controller.eval.arms import ARMS, MAX_SEED, ArmSpec
from controller.eval.experiment import (
    ExperimentConfig,
    default_jobs,
    run_arm,
    run_experiment,
    save_arm,
    survey_dir_of,
)
from controller.eval.fleet_arms import METHODS, run_survey
from controller.eval.tables import markdown_table, targets_text
from controller.sim.worldfile import DEFAULT_WORLD


def _arms(text: str) -> tuple[str, ...]:
    arms = tuple(dict.fromkeys(text.replace(",", "")))
    if not arms or any(a not in ARMS for a in arms):
        raise argparse.ArgumentTypeError(f"arms must be letters from {''.join(ARMS)}, got {text!r}")
    return arms


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=10, help="independent runs (default 10)")
    parser.add_argument("--robots", type=int, default=3, help="robots in arms b and c (default 3)")
    parser.add_argument("--world", default=str(DEFAULT_WORLD), help="world JSON (default factory)")
    parser.add_argument("--seed", type=int, default=0, help="master seed of the run seeds")
    parser.add_argument(
        "--out", type=Path, default=None, help="output directory (default runs/experiment-<time>)"
    )
    parser.add_argument("--arms", type=_arms, default=tuple(ARMS), help="arms to run (default abc)")
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="processes at a time (default: one per CPU this process may use)",
    )
    parser.add_argument(
        "--edges",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="arm (c) with edge passes along the walls, the fleet's default (planner.edges)",
    )
    parser.add_argument(
        "--closed-loop",
        action="store_true",
        help="arm (c) with closed-loop Dirt Detect ([dirt_detect] in the fleet config)",
    )
    parser.add_argument(
        "--strips",
        type=float,
        default=0.0,
        metavar="M",
        help="arm (c) drives again, through its centre, every wall cell whose edge pass leaves "
        "a strip at least M metres wide (strip_again_m; default 0: never)",
    )
    parser.add_argument(
        "--wall-follow",
        action="store_true",
        help="arm (c) drives its wall stretches on the wall signal and light bumpers "
        "(wall_follow; default: on the map's points)",
    )
    parser.add_argument(
        "--live-dirt",
        action="store_true",
        help="keep dirt falling while an arm cleans (default: the deposit only)",
    )
    parser.add_argument(
        "--replay", type=int, default=None, metavar="RUN_SEED", help="run one arm of one run alone"
    )
    parser.add_argument("--arm", choices=sorted(ARMS), default=None, help="the arm to replay")
    parser.add_argument(
        "--survey-only",
        action="store_true",
        help="with --replay and --arm b|c: only that fleet arm's survey, into OUT/survey-ARM",
    )
    parser.add_argument(
        "--explore",
        action="store_true",
        help="the fleet maps the world itself (default: it is given the floor plan)",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    parser.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default="warning",
        help="fleet log level of a replay (default warning)",
    )


def _fail(msg: str) -> int:
    print(f"cleanfleet experiment: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    if not Path(args.world).is_file():
        return _fail(f"world file not found: {args.world}")
    if args.replay is not None:
        if args.arm is None:
            return _fail("--replay needs --arm")
        if args.survey_only and args.arm == "a":
            return _fail("--survey-only is for the fleet arms (--arm b or c): arm a has none")
        if not 0 <= args.replay <= MAX_SEED:
            return _fail(f"--replay must be in 0..{MAX_SEED}, got {args.replay}")
        from controller.runtime.logsetup import configure_logging

        # The fleet logs every bump and state change; a replay reports numbers, not a story.
        configure_logging(args.log_level, stream=sys.stderr)
        out = args.out if args.out is not None else Path("runs") / f"replay-{args.replay}"
        world = str(Path(args.world).resolve())
        try:
            spec = ArmSpec(args.arm, args.replay, args.robots, world, args.live_dirt,
                           survey_dir=str(survey_dir_of(out, args.arm)),
                           explore=args.explore, edges=args.edges,
                           closed_loop=args.closed_loop, strips_m=args.strips,
                           wall_follow=args.wall_follow)  # fmt: skip
        except ValueError as exc:
            return _fail(str(exc))
        if args.survey_only:
            sdir = survey_dir_of(out, spec.arm)
            info = run_survey(world, spec.robots, spec.seed, sdir, spec.explore, METHODS[spec.arm])
            print(f"survey {info['status']} at t={info['end_t']:.0f} s -> {sdir}")
            return 0
        if spec.arm == "a":
            spec = replace(spec, robots=1)
        result, arrays = run_arm(spec)
        save_arm(out, result, arrays)
        json.dump(result, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    if args.arm is not None:
        return _fail("--arm is for --replay; use --arms to choose the arms of an experiment")
    try:
        cfg = ExperimentConfig(
            runs=args.runs,
            robots=args.robots,
            world=str(Path(args.world).resolve()),
            seed=args.seed,
            arms=args.arms,
            jobs=args.jobs if args.jobs is not None else default_jobs(),
            live_dirt=args.live_dirt,
            explore=args.explore,
            edges=args.edges,
            closed_loop=args.closed_loop,
            strips_m=args.strips,
            wall_follow=args.wall_follow,
        )
    except ValueError as exc:
        return _fail(str(exc))
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = args.out if args.out is not None else Path("runs") / f"experiment-{stamp}"
    print(f"experiment: {cfg.runs} runs x arms {''.join(cfg.arms)} -> {out}", flush=True)
    results = run_experiment(cfg, out, log=lambda line: print(line, flush=True))
    table = markdown_table(results["summary"])
    targets = targets_text(results["targets"])
    command = (
        f"cleanfleet experiment --runs {cfg.runs} --robots {cfg.robots} --seed {cfg.seed} "
        f"--arms {''.join(cfg.arms)}"
        + ("" if args.world == str(DEFAULT_WORLD) else f" --world {args.world}")
        + (" --live-dirt" if cfg.live_dirt else "")
        + (" --explore" if cfg.explore else "")
    )
    (out / "table.md").write_text(
        f"{table}\n\nTargets (means over {cfg.runs} runs):\n{targets}\n\nMade by: `{command}`\n"
    )
    if not args.no_figures:
        from controller.eval.plots import write_figures

        for path in write_figures(results, out):
            print(f"figure: {path}")
    print(table)
    if targets:
        print(targets)
    print(f"results: {out / 'results.json'} (wall {results['wall_s']:.0f} s)")
    return 0
