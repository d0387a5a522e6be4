"""Implements `cleanfleet status | survey | clean | dock | pause | resume | stop | estop |
reset | ...`, each one request on the control socket.

Every console command has its one-shot twin here (``robot enable r1`` in the console is
``cleanfleet robot-enable r1``), but the console's ``plan`` (a dry run of the fleet's plan): the
name ``cleanfleet plan`` is the offline planner's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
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
    elif name != "status":
        parser.add_argument("robots", nargs="*", help="robot names (default: the whole fleet)")
    parser.add_argument("--timeout", type=float, default=10.0)


def params_of(args: argparse.Namespace) -> dict[str, Any]:
    """The request's params from the command line (``robots`` is fanned out per robot)."""
    if args.command == "log-level":
        return {"level": args.level}
    if args.command == "map-save":
        return {} if args.path is None else {"path": args.path}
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
    print(json.dumps(reply["result"], indent=2))
    return 0


def run(args: argparse.Namespace) -> int:
    return asyncio.run(_call(args))
