"""Soaks the real service in random faults over cleans run back to back, and counts what was lost.

`cleanfleet bench chaos` brings up the deployment path (:class:`controller.eval.service_run.
ServiceRun`: sim-world behind fault proxies, `cleanfleet run --speed`), runs one clean with no
faults as the baseline, then cleans again and again (a night of dirt between them) while it
throws ``--faults`` faults at random moments: link resets, garbage bursts, a silent laser, a
drop to Passive, a reboot, a low battery, the bridge down for a while, a crowd of idle and
fuzzing control clients, a full disk for a few seconds, and SIGKILL of the service followed by
`cleanfleet halt` and a restart (systemd's path).  Every clean must end done with every cell
and every robot docked; the store must hold every row once.  The figures: faults survived,
cleans completed, their duration against the baseline's, rows dropped, rows written twice,
and the pose error after each restart's relocalization.
"""

from __future__ import annotations

import argparse
import contextlib
import random
import signal
import socket
import sys
import tempfile
import time
from collections import Counter
from enum import StrEnum
from pathlib import Path
from typing import Any

from controller.eval.service_run import ServiceRun
from controller.sim.worldfile import DEFAULT_WORLD


class Fault(StrEnum):
    """A fault the soak can throw."""

    OI_RESET = "oi_reset"
    GARBAGE = "garbage"
    LASER_STALL = "laser_stall"
    PASSIVE_DROP = "passive_drop"
    REBOOT = "reboot"
    LOW_BATTERY = "low_battery"
    BRIDGE_DOWN = "bridge_down"
    CROWD = "crowd"
    DISK_FULL = "disk_full"
    SIGKILL = "sigkill"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--faults", type=int, default=50, help="faults to throw in all")
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--speed", type=float, default=4.0, help="simulated s per wall s")
    parser.add_argument("--world", type=Path, default=DEFAULT_WORLD, help="world JSON file")
    parser.add_argument(
        "--map", type=Path, default=None, help="the fleet's map (default: the world's .yaml)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--gap-s", type=float, default=20.0, help="mean simulated seconds between two faults"
    )
    parser.add_argument(
        "--no-kill", action="store_true", help="leave SIGKILL and disk full out of the mix"
    )
    parser.add_argument("--timeout-s", type=float, default=3600.0, help="wall-time cap")


def run(args: argparse.Namespace) -> dict[str, Any]:
    if not 1 <= args.faults <= 10_000:
        raise SystemExit(f"--faults must be in 1..10000, got {args.faults}")
    map_yaml = args.map or args.world.with_suffix(".yaml")
    if not map_yaml.is_file():
        raise SystemExit(f"--map: no such file {map_yaml}")
    kinds = [k for k in Fault if not (args.no_kill and k in (Fault.SIGKILL, Fault.DISK_FULL))]
    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="cf-chaos-"))
    sr = ServiceRun(tmp, args.world, map_yaml, robots=args.robots, speed=args.speed, seed=args.seed)
    out: dict[str, Any] = {"bench": "chaos", "robots": args.robots, "speed": args.speed}
    t_start = time.monotonic()
    with sr:
        base = _clean(sr, args.timeout_s)
        out["baseline"] = base
        _progress(f"baseline clean: {base['wall_s']:.0f} s wall, {base['cells_total']} cells")
        thrown: Counter[str] = Counter()
        low: set[str] = set()  # robots sent home by a low battery, to be charged at once
        cleans: list[dict[str, Any]] = []
        restarts: list[dict[str, Any]] = []
        while sum(thrown.values()) < args.faults:
            if time.monotonic() - t_start > args.timeout_s:
                out["timed_out"] = True
                break
            with contextlib.suppress(RuntimeError):
                sr.world_command({"cmd": "night", "seconds": 3600})
            sr.call("clean")
            faults_this: Counter[str] = Counter()
            t0 = time.monotonic()
            while not _ended(sr) and sum(thrown.values()) < args.faults:
                time.sleep(rng.expovariate(1.0) * args.gap_s / args.speed)
                _top_up(sr, low)
                if _ended(sr):
                    break
                kind = rng.choice(kinds)
                info = _throw(sr, kind, rng, low)
                thrown[kind] += 1
                faults_this[kind] += 1
                if info is not None:
                    restarts.append(info)
                    with contextlib.suppress(RuntimeError):
                        sr.call("clean")  # the operator's (or a timer's) next clean resumes
                _progress(f"fault {sum(thrown.values())}/{args.faults}: {kind}")
            st = _wait_end(sr, args.timeout_s, low)
            sr.fill_disk(False)
            cleans.append(_clean_result(sr, st, time.monotonic() - t0, faults_this))
            _progress(f"clean {len(cleans)}: {cleans[-1]}")
        health = sr.status()["store"]
        out.update(
            faults=sum(thrown.values()),
            by_kind=dict(thrown),
            cleans=cleans,
            restarts=restarts,
            service_alive=sr.service is not None and sr.service.poll() is None,
            rows_dropped=health["rows_dropped"],
            rows_held=health["rows_held"],
            rows_doubled=_doubled(sr),
            all_cleans_done=all(c["status"] == "done" and c["complete"] for c in cleans),
            wall_s=round(time.monotonic() - t_start, 1),
            log_dir=str(tmp),
        )
    return out


def _ended(sr: ServiceRun) -> bool:
    try:
        m = sr.status().get("mission") or {}
    except (OSError, TimeoutError, RuntimeError):
        return False
    return bool(m.get("phase") == "finished")


def _clean(sr: ServiceRun, timeout: float) -> dict[str, Any]:
    t0 = time.monotonic()
    sr.call("clean")
    st = sr.wait_mission_end(timeout)
    return _clean_result(sr, st, time.monotonic() - t0, Counter())


def _clean_result(
    sr: ServiceRun, st: dict[str, Any], wall: float, faults: Counter[str]
) -> dict[str, Any]:
    m = st["mission"]
    states = sorted({r["state"] for r in st["robots"]})
    return {
        "status": m["status"],
        "reason": m["reason"],
        "cells_total": m["cells_total"],
        "cells_done": m["cells_done"],
        "resumes": m["resumes"],
        "complete": m["cells_done"] == m["cells_total"],
        "robot_states": states,
        "wall_s": round(wall, 1),
        "faults": dict(faults),
    }


def _top_up(sr: ServiceRun, low: set[str]) -> None:
    """Charge at once the robots a low battery sent home, once they are on their docks: a
    Create takes most of an hour to charge, which a soak cannot wait for (the service never
    re-tasks them before ``resume_above_pct``, which is what the fault tests)."""
    if not low:
        return
    on_dock = {r["name"] for r in sr.truth()[0]["robots"] if r["on_home_base"]}
    for name in sorted(low & on_dock):
        sr.world_command({"cmd": "battery", "robot": name, "pct": 95.0})
        low.discard(name)


def _wait_end(sr: ServiceRun, timeout: float, low: set[str]) -> dict[str, Any]:
    end = time.monotonic() + timeout
    while not _ended(sr):
        if time.monotonic() > end:
            raise TimeoutError(f"the clean did not end within {timeout:g} s")
        _top_up(sr, low)
        time.sleep(1.0)
    return sr.status()


def _throw(sr: ServiceRun, kind: Fault, rng: random.Random, low: set[str]) -> dict[str, Any] | None:
    """Throw one fault at a random robot; for SIGKILL, the restart's figures."""
    robot = rng.choice(sr.robots).name
    p = sr.proxies.proxies
    call = sr.proxies.call
    if kind is Fault.OI_RESET:
        call(p[f"{robot}/oi"].reset)
    elif kind is Fault.GARBAGE:
        call(p[f"{robot}/oi"].garbage, rng.randbytes(rng.randint(16, 800)))
    elif kind is Fault.LASER_STALL:
        call(p[f"{robot}/laser"].stall, rng.uniform(2.0, 8.0) / sr.speed)
    elif kind is Fault.PASSIVE_DROP:
        call(p[f"{robot}/oi"].to_robot, b"\x80")
    elif kind is Fault.REBOOT:
        call(p[f"{robot}/oi"].to_robot, b"\x07")
    elif kind is Fault.LOW_BATTERY:
        sr.world_command({"cmd": "battery", "robot": robot, "pct": rng.uniform(10.0, 14.0)})
        low.add(robot)
    elif kind is Fault.BRIDGE_DOWN:
        call(p[f"{robot}/oi"].refuse, rng.uniform(1.0, 5.0) / sr.speed)
    elif kind is Fault.CROWD:
        _crowd(sr, rng)
    elif kind is Fault.DISK_FULL:
        sr.fill_disk(True)
        time.sleep(rng.uniform(1.0, 4.0) / sr.speed)
        sr.fill_disk(False)
    elif kind is Fault.SIGKILL:
        return _kill_and_restart(sr)
    return None


def _crowd(sr: ServiceRun, rng: random.Random) -> None:
    socks = []
    try:
        for i in range(16):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(sr.socket))
            if i % 4 == 0:
                s.sendall(rng.randbytes(rng.randint(1, 2000)) + b"\n")
            socks.append(s)
        t0 = time.monotonic()
        sr.status()
        if time.monotonic() - t0 > 1.0:
            raise RuntimeError("status took over 1 s with 16 idle clients")
    finally:
        for s in socks:
            s.close()


def _kill_and_restart(sr: ServiceRun) -> dict[str, Any]:
    sr.kill(signal.SIGKILL)
    halted = sr.halt()
    sr.start_service()
    st = sr.wait(
        lambda st: all(r["relocalization"] is not None for r in st["robots"]),
        120,
        "every robot relocalized after the restart",
    )
    err = sr.pose_errors(st)
    return {
        "halt_rc": halted.returncode,
        "interrupted": st["interrupted_missions"][-1:] or None,
        "pose_error_m": {k: round(v, 3) for k, v in err.items()},
    }


def _doubled(sr: ServiceRun) -> int:
    n = 0
    for table in ("cleaning_events", "dirt_observations"):
        n += int(
            sr.store_rows(
                f"SELECT COUNT(*) FROM (SELECT robot, r, c, t FROM {table} "
                "GROUP BY robot, r, c, t HAVING COUNT(*) > 1)"
            )[0][0]
        )
    return n


def _progress(msg: str) -> None:
    print(f"chaos: {msg}", file=sys.stderr, flush=True)
