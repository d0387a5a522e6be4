"""Implements `cleanfleet sim-world`, which serves a simulated world's robots and lasers.

Starts :class:`controller.sim.inprocess.SimWorld` on a (scaled) real-time clock and serves
each robot's Create 2 OI and URG-04LX laser as its own ``socket://`` endpoint (like ser2net
on a real robot) or pty, prints one JSON line describing them, and serves until SIGTERM or
SIGINT.  Ground truth goes to a JSON-lines side file, for evaluation only: the live transport
to ``cleanfleet sim``, which records it into the run's MCAP file (what the run's scores and
pictures are then made from) and deletes the side file.

With ``--control-stdin`` it also reads JSON-line commands on stdin and answers each with one
JSON line on stdout (after the first line); end of stdin stops the world, so a world whose
controller died does not linger:

* ``{"cmd": "night", "seconds": S}`` -- ``S`` seconds of dirt fall at once (Poisson, from
  its own seeded stream), the night between two cleanings; answers
  ``{"ok": true, "cmd": "night", "seconds": S, "deposited": units}``.
* ``{"cmd": "battery", "robot": NAME, "pct": P}`` -- set the robot's charge to ``P`` % of its
  capacity (a fault run's low battery); answers ``{"ok": true, "cmd": "battery", ...}``.

The first line also gives the world's drop-offs as ``keepout`` rectangles (x0, y0, x1, y1):
the no-go zones a fleet config needs, since a laser does not see a pit.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from controller.runtime.clock import ScaledClock
from controller.sim.cleanable import cleanable_floor
from controller.sim.dirtwhere import obstacle_band, where_left
from controller.sim.endpoints import Endpoint, close_endpoint, serve_pty, serve_tcp
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import DEFAULT_WORLD, keepout_of, load_world


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", type=Path, default=DEFAULT_WORLD, help="world JSON file")
    parser.add_argument("--robots", type=int, default=3, help="number of robots (1..256)")
    parser.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--listen", default="127.0.0.1", help="address the TCP ports bind to")
    parser.add_argument("--pty", action="store_true", help="serve ptys instead of TCP ports")
    parser.add_argument("--truth", type=Path, default=None, help="ground-truth JSON-lines file")
    parser.add_argument(
        "--truth-period", type=float, default=1.0, help="simulated seconds between truth lines"
    )
    parser.add_argument(
        "--control-stdin",
        action="store_true",
        help="read JSON-line commands on stdin (a night of dirt); EOF stops the world",
    )


def _check(args: argparse.Namespace) -> None:
    if not 1 <= args.robots <= 256:
        raise SystemExit(f"--robots must be in 1..256, got {args.robots}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1000):
        raise SystemExit(f"--speed must be in (0, 1000], got {args.speed}")
    if not (math.isfinite(args.truth_period) and args.truth_period > 0):
        raise SystemExit(f"--truth-period must be > 0 s, got {args.truth_period}")


async def _serve(args: argparse.Namespace) -> int:
    world, dirt = load_world(args.world)
    sim = SimWorld(world, args.robots, seed=args.seed, dirt=dirt)
    truth_path: Path = args.truth or Path(
        tempfile.gettempdir(), f"cleanfleet-sim-{os.getpid()}-truth.jsonl"
    )
    endpoints: list[Endpoint] = []
    robots: list[dict[str, Any]] = []
    for r in sim.robots:
        if args.pty:
            oi_ep, la_ep = await serve_pty(r.oi), await serve_pty(r.laser)
        else:
            oi_ep = await serve_tcp(r.oi, args.listen)
            la_ep = await serve_tcp(r.laser, args.listen)
        endpoints += [oi_ep, la_ep]
        robots.append(
            {
                "name": r.name,
                "oi": oi_ep.url,
                "laser": la_ep.url,
                "dock": list(r.dock_pose) if r.dock_pose is not None else None,
            }
        )
    xmin, ymin, xmax, ymax = world.bounds
    line = {
        "robots": robots,
        "world": {
            "name": world.name,
            "file": str(Path(args.world).resolve()),
            "bounds": [round(v, 6) for v in (xmin, ymin, xmax, ymax)],
            "resolution": world.resolution,
        },
        "keepout": [list(k) for k in keepout_of(args.world)],
        "truth": str(truth_path),
        "speed": args.speed,
        "seed": args.seed,
    }
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    period_ticks = max(1, round(args.truth_period / 0.015))
    cleanable = cleanable_floor(world, [r["dock"][:2] for r in robots if r["dock"] is not None])
    rate = world.dirt.rate
    band = obstacle_band(world)
    with truth_path.open("w") as truth_file:

        def truth_line(s: SimWorld, grid: bool) -> str:
            line = s.truth(with_grid=grid)
            # The floor some part of a Create 2's head can pass over: the share of the dirt a
            # cleaning can be held to (the rest is under machines and against walls).
            line["cleanable"] = {
                "remaining": float(s.world.dirt.amount[cleanable].sum()),
                "rate_share": float(rate[cleanable].sum() / max(float(rate.sum()), 1e-12)),
            }
            if grid:  # where the dirt lies, by the head's passes since the last night (units)
                line["where"] = where_left(s.world, cleanable, band, 0.0).as_dict()
            return json.dumps(line) + "\n"

        def write_truth(s: SimWorld, f: IO[str] = truth_file) -> None:
            if s.ticks % period_ticks == 0:
                f.write(truth_line(s, s.ticks % (60 * period_ticks) == 0))
                f.flush()

        runner = asyncio.create_task(sim.run(ScaledClock(args.speed), on_tick=write_truth))
        stopper = asyncio.create_task(stop.wait())
        waits = {runner, stopper}
        if args.control_stdin:
            waits.add(asyncio.create_task(_commands(sim, args.seed, truth_file, truth_line)))
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        for t in waits - {runner}:
            t.cancel()
        runner.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await runner
        truth_file.write(truth_line(sim, True))
    for ep in endpoints:
        await close_endpoint(ep)
    sim.close()
    return 0


async def _commands(
    sim: SimWorld, seed: int, truth: IO[str], truth_line: Callable[[SimWorld, bool], str]
) -> None:
    """Serve stdin commands until EOF (then the world stops)."""
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader(limit=1 << 16)
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    # Nights draw from their own stream: the world's own randomness is the same with or
    # without them.
    night_rng = np.random.default_rng([seed, 0x4E49474854])
    reply: dict[str, Any]
    while line := await reader.readline():
        try:
            cmd = json.loads(line)
            if cmd.get("cmd") == "battery":
                reply = _set_battery(sim, cmd)
                sys.stdout.write(json.dumps(reply) + "\n")
                sys.stdout.flush()
                continue
            if cmd.get("cmd") != "night":
                raise ValueError(f"unknown cmd {cmd.get('cmd')!r} (known: night, battery)")
            seconds = float(cmd["seconds"])
            if not (math.isfinite(seconds) and 0 <= seconds <= 30 * 86_400):
                raise ValueError(f"seconds must be in [0, 2592000], got {seconds!r}")
            units = sim.world.dirt.deposit(seconds, night_rng)
            sim.world.dirt.restart_passes()  # a cleaning after a night counts its own passes
            truth.write(truth_line(sim, True))
            truth.flush()
            reply = {
                "ok": True,
                "cmd": "night",
                "seconds": seconds,
                "deposited": units,
            }
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            reply = {"ok": False, "error": str(exc)}
        sys.stdout.write(json.dumps(reply) + "\n")
        sys.stdout.flush()


def _set_battery(sim: SimWorld, cmd: dict[str, Any]) -> dict[str, Any]:
    """The ``battery`` command: one robot's charge set to a share of its capacity."""
    pct = float(cmd["pct"])
    if not (math.isfinite(pct) and 0 <= pct <= 100):
        raise ValueError(f"pct must be in [0, 100], got {pct!r}")
    device = sim.device(str(cmd["robot"]))
    device.battery.charge_mah = device.battery.capacity_mah * pct / 100.0
    return {"ok": True, "cmd": "battery", "robot": cmd["robot"], "pct": pct}


def run(args: argparse.Namespace) -> int:
    _check(args)
    return asyncio.run(_serve(args))
