"""Implements `cleanfleet status | survey | clean | dock | pause | resume | stop | estop |
reset | keepout | ...`, each one request on the control socket.

Every console command has its one-shot twin here (``robot enable r1`` in the console is
``cleanfleet robot-enable r1``), but the console's ``plan`` (a dry run of the fleet's plan): the
name ``cleanfleet plan`` is the offline planner's.  ``status`` prints a compact table for people
(:func:`status_table`); ``--json`` prints the fleet's whole reply for scripts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from typing import Any

from controller.app.control import ControlClient
from controller.cli.client_args import add_socket_args, socket_path
from controller.cli.console import call_robots
from controller.runtime.config import ConfigError

MULTI_COMMAND = True


def method_of(command: str) -> str:
    """The control method a one-shot command sends (``robot-enable`` -> ``robot_enable``)."""
    return command.replace("-", "_")


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    add_socket_args(parser)
    if name == "log-level":
        parser.add_argument("level", choices=["debug", "info", "warning", "error"])
    elif name == "map-save":
        parser.add_argument("path", nargs="?", help="where to write (default: the state dir)")
    elif name in ("robot-enable", "robot-disable"):
        parser.add_argument("robots", nargs="+", help="robot names")
    elif name == "keepout":
        parser.add_argument(
            "--set",
            action="append",
            metavar="X0,Y0,X1,Y1",
            help="make these the operator's no-go zones (map metres; repeat for more)",
        )
        parser.add_argument("--clear", action="store_true", help="remove the operator's zones")
    elif name == "status":
        parser.add_argument(
            "--json", action="store_true", help="the whole reply as JSON (for scripts)"
        )
    else:
        parser.add_argument("robots", nargs="*", help="robot names (default: the whole fleet)")
    parser.add_argument("--timeout", type=float, default=10.0)


def params_of(args: argparse.Namespace) -> dict[str, Any]:
    """The request's params from the command line (``robots`` is fanned out per robot)."""
    if args.command == "log-level":
        return {"level": args.level}
    if args.command == "map-save":
        return {} if args.path is None else {"path": args.path}
    if args.command == "keepout":
        if args.clear:
            return {"set": []}
        if not args.set:
            return {}
        zones = []
        for text in args.set:
            try:
                zone = [float(v) for v in text.split(",")]
            except ValueError:
                raise SystemExit(
                    f"cleanfleet keepout: --set {text!r}: four numbers X0,Y0,X1,Y1"
                ) from None
            zones.append(zone)
        return {"set": zones}
    robots = getattr(args, "robots", None)
    return {"robots": list(robots)} if robots else {}


async def _call(args: argparse.Namespace) -> int:
    try:
        client = await ControlClient.connect(socket_path(args))
    except (OSError, ConfigError) as e:
        print(f"cleanfleet: cannot reach the control socket: {e}", file=sys.stderr)
        return 2
    try:
        reply = await asyncio.wait_for(
            call_robots(client, method_of(args.command), params_of(args)), args.timeout
        )
    except (TimeoutError, ConnectionError) as e:
        print(f"cleanfleet: no reply from the fleet: {e or 'timeout'}", file=sys.stderr)
        return 1
    finally:
        await client.close()
    if "error" in reply:
        print(f"cleanfleet: {reply['error'].get('message')}", file=sys.stderr)
        return 1
    result = reply["result"]
    if args.command == "status" and not args.json and _is_status(result):
        print(status_table(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def _is_status(result: Any) -> bool:
    return isinstance(result, dict) and isinstance(result.get("robots"), list)


def _pct(frac: Any) -> str:
    return "?" if not isinstance(frac, int | float) else f"{100 * frac:.0f} %"


def _pose(p: Any) -> str:
    if not isinstance(p, list) or len(p) != 3:
        return "-"
    return f"{p[0]:6.2f} {p[1]:6.2f} {math.degrees(p[2]):4.0f}°"


def _robot_row(r: dict[str, Any]) -> list[str]:
    state = str(r.get("state", "?"))
    if r.get("failed"):
        state += " (given up)"
    elif r.get("enabled") is False:
        state += " (disabled)"
    conf = r.get("confidence")
    loc = str(r.get("pose_quality", "?"))
    if isinstance(conf, int | float):
        loc += f" {100 * conf:.0f} %"
    return [
        str(r.get("name", "?")),
        state,
        _pct(r.get("battery_frac")) + (" chg" if r.get("recharging") else ""),
        str(r.get("link", "?")),
        _pose(r.get("pose")),
        f"{r.get('cells_done', 0)} / {r.get('cells_remaining', 0)}",
        loc,
    ]


def status_table(st: dict[str, Any]) -> str:
    """``status``'s reply for people: one row per robot, then the mission, map, loop and store."""
    head = [
        "robot",
        "state",
        "battery",
        "link",
        "pose (x y θ)",
        "cells done / left",
        "localization",
    ]
    rows = [head] + [_robot_row(r) for r in st["robots"]]
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows
    ]
    for r in st["robots"]:
        if r.get("failed"):
            lines.append(f"  {r.get('name')}: given up: {r['failed']}")
    m = st.get("mission")
    if isinstance(m, dict):
        eta = m.get("eta_s")
        lines.append(
            f"mission {m.get('name')}: {m.get('phase')} ({m.get('status')}), "
            f"{m.get('cells_done')}/{m.get('cells_total')} cells"
            + ("" if not isinstance(eta, int | float) else f", ~{eta:.0f} s to go")
            + ("" if not m.get("reason") else f"; {m['reason']}")
        )
        for name, why in (m.get("failures") or {}).items():
            lines.append(f"  failure {name}: {why}")
    else:
        lines.append("mission: none yet")
    mp = st.get("map")
    lines.append(
        "map: none (survey first)"
        if not isinstance(mp, dict)
        else f"map: {mp.get('rows')} x {mp.get('cols')} cells of {mp.get('cell_size_m')} m, "
        f"{mp.get('free')} free"
    )
    lag = st.get("loop_lag")
    if isinstance(lag, dict):
        lines.append(
            f"loop lag: p99 {lag.get('p99_ms', 0):.1f} ms, max {lag.get('max_ms', 0):.1f} ms"
        )
    store = st.get("store")
    if isinstance(store, dict):
        if store.get("ok") and not store.get("failed_batches"):
            lines.append(f"store: ok, {store.get('committed_rows', 0)} rows written")
        else:
            lines.append(
                f"store: {'ok now' if store.get('ok') else 'FAILING'}, "
                f"{store.get('failed_batches', 0)} failed batches "
                f"({store.get('consecutive_failed_batches', 0)} in a row), "
                f"{store.get('rows_dropped', 0)} rows dropped; last error: {store.get('last_error')}"
            )
    if st.get("interrupted_missions"):
        lines.append(f"interrupted missions: {st['interrupted_missions']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    return asyncio.run(_call(args))
