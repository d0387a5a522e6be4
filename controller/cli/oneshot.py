"""`cleanfleet status | survey | clean | dock | stop | estop`: one request on the control socket."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from controller.app.control import ControlClient
from controller.cli.client_args import add_socket_args, socket_path
from controller.cli.console import call_robots
from controller.runtime.config import ConfigError

MULTI_COMMAND = True


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    add_socket_args(parser)
    if name != "status":
        parser.add_argument("robots", nargs="*", help="robot names (default: the whole fleet)")
    parser.add_argument("--timeout", type=float, default=10.0)


async def _call(args: argparse.Namespace) -> int:
    try:
        client = await ControlClient.connect(socket_path(args))
    except (OSError, ConfigError) as e:
        print(f"cleanfleet: cannot reach the control socket: {e}", file=sys.stderr)
        return 2
    params = {"robots": getattr(args, "robots", [])} if getattr(args, "robots", None) else {}
    try:
        reply = await asyncio.wait_for(call_robots(client, args.command, params), args.timeout)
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
