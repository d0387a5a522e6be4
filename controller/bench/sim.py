"""Simulated seconds per wall second of the world on sockets vs in-process.

The figure: ``cleanfleet sim-world`` runs flat out as its own process (``--speed`` far above
what it can reach) with every robot running the built-in Clean, its OI streaming a typical
packet list every 15 ms and its laser streaming 10 scans a second (MD), all over TCP to a
client here that drains every byte.  Simulated time comes from the server's ground-truth
lines.  The baseline: the same world and load stepped in this process with no I/O at all.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.lidar.scip_host import ScipClient
from controller.runtime.clock import LoopClock
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import DEFAULT_WORLD, load_world
from oi import commands as C

# What a controller streams: bumps, wall, cliffs, dirt, IR, buttons, distance/angle, charging,
# voltage, current, temperature, charge, capacity, mode, encoders, light bumpers.
STREAM_IDS = [7, 8, 9, 10, 11, 12, 13, 14, 15, 17, 18, 21, 22, 23, 24, 25, 26, 34, 35, 43, 44, 45]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", default="3,32", help="comma-separated fleet sizes")
    parser.add_argument("--wall-seconds", type=float, default=8.0, help="measured wall time")
    parser.add_argument("--world", type=Path, default=DEFAULT_WORLD)
    parser.add_argument("--seed", type=int, default=0)


def _commands() -> tuple[bytes, bytes]:
    return C.start() + C.stream(STREAM_IDS) + C.clean(), ScipClient().start_md(44, 725)


def _in_process(world_path: Path, n: int, seed: int, wall_s: float) -> dict[str, float]:
    world, dirt = load_world(world_path)
    sim = SimWorld(world, n, seed=seed, dirt=dirt)
    oi_cmd, laser_cmd = _commands()
    for dev, laser in zip(sim.devices, sim.lasers, strict=True):
        dev.receive(oi_cmd)
        laser.receive(laser_cmd)
    out_bytes = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < wall_s:
        sim.step()
        for dev, laser in zip(sim.devices, sim.lasers, strict=True):
            out_bytes += len(dev.output()) + len(laser.output())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "sim_s_per_wall_s": sim.time / wall,
        "sim_s_per_cpu_s": sim.time / cpu,
        "sim_s": sim.time,
        "bytes_per_sim_s": out_bytes / sim.time,
    }


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), None where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _drain(url: str, first: bytes, counter: list[int]) -> None:
    host, port = url.removeprefix("socket://").rsplit(":", 1)
    reader, writer = await asyncio.open_connection(host, int(port))
    writer.write(first)
    await writer.drain()
    try:
        while data := await reader.read(1 << 16):
            counter[0] += len(data)
    finally:
        writer.close()


def _last_truth_time(path: Path) -> float | None:
    try:
        with path.open("rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 65536))
            tail = f.read().splitlines()
    except FileNotFoundError:
        return None
    for line in reversed(tail):
        with contextlib.suppress(ValueError, KeyError):
            return float(json.loads(line)["t"])
    return None


async def _served(world_path: Path, n: int, seed: int, wall_s: float) -> dict[str, float | None]:
    clock = LoopClock()
    with tempfile.TemporaryDirectory() as tmp:
        truth = Path(tmp) / "truth.jsonl"
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "controller", "sim-world", "--world", str(world_path),
            "--robots", str(n), "--speed", "1000", "--seed", str(seed), "--truth", str(truth),
            "--truth-period", "0.3",
            stdout=subprocess.PIPE,
        )  # fmt: skip
        try:
            assert proc.stdout is not None
            info = json.loads(await proc.stdout.readline())
            oi_cmd, laser_cmd = _commands()
            oi_bytes, laser_bytes = [0], [0]
            tasks = [asyncio.create_task(_drain(r["oi"], oi_cmd, oi_bytes)) for r in info["robots"]]
            tasks += [
                asyncio.create_task(_drain(r["laser"], laser_cmd, laser_bytes))
                for r in info["robots"]
            ]
            await clock.sleep(1.0)  # connections up, streams running
            t0, w0, b0 = _last_truth_time(truth), time.perf_counter(), oi_bytes[0] + laser_bytes[0]
            c0 = _cpu_s(proc.pid)
            await clock.sleep(wall_s)
            t1, w1, b1 = _last_truth_time(truth), time.perf_counter(), oi_bytes[0] + laser_bytes[0]
            c1 = _cpu_s(proc.pid)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            if proc.returncode is None:
                proc.terminate()
                await proc.wait()
    if t0 is None or t1 is None or t1 <= t0:
        raise RuntimeError("the served world reported no progress")
    sim_s = t1 - t0
    return {
        "sim_s_per_wall_s": sim_s / (w1 - w0),
        "sim_s_per_cpu_s": sim_s / (c1 - c0) if c0 is not None and c1 is not None else None,
        "sim_s": sim_s,
        "bytes_per_sim_s": (b1 - b0) / sim_s,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    sizes = [int(v) for v in str(args.robots).split(",") if v.strip()]
    if not sizes or any(not 1 <= n <= 256 for n in sizes):
        raise ValueError(f"--robots must list fleet sizes in 1..256, got {args.robots!r}")
    if not args.wall_seconds > 0:
        raise ValueError(f"--wall-seconds must be > 0, got {args.wall_seconds!r}")
    results: dict[str, Any] = {
        "what": "simulated seconds per wall second; robots in built-in Clean, OI stream of "
        f"{len(STREAM_IDS)} packets every 15 ms, lasers MD at 10 Hz",
        "targets": {"3": 20.0, "32": 1.0},
        # Other work on the machine slows the wall-clock figures; CPU figures less so.
        "load_average_1min": os.getloadavg()[0],
        "fleets": {},
    }
    for n in sizes:
        served = asyncio.run(_served(args.world, n, args.seed, args.wall_seconds))
        baseline = _in_process(args.world, n, args.seed, args.wall_seconds)
        results["fleets"][str(n)] = {
            "sockets": served,
            "baseline_in_process_no_io": baseline,
        }
    return results
