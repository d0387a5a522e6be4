"""Implements `cleanfleet console`, the interactive client of the control socket (prompt_toolkit).

History, completion of commands and robot names, live fleet events printed above the prompt.
Type `help` for the commands; anything else is sent as `METHOD [robot ...]`, or as raw JSON
params with `METHOD {"key": ...}`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import sys
from pathlib import Path
from typing import Any

from prompt_toolkit import PromptSession
from prompt_toolkit.completion import NestedCompleter
from prompt_toolkit.history import FileHistory, InMemoryHistory
from prompt_toolkit.patch_stdout import patch_stdout

from controller.app.control import ControlClient
from controller.cli.client_args import add_socket_args, socket_path
from controller.runtime.config import ConfigError

METHODS = [
    "status", "survey", "clean", "dock", "pause", "resume", "stop", "estop", "reset", "plan",
    "map_save", "robot_enable", "robot_disable", "log_level", "keepout",
]  # fmt: skip


def configure(parser: argparse.ArgumentParser) -> None:
    add_socket_args(parser)
    parser.add_argument("--history", default=str(Path.home() / ".cleanfleet_history"))


def parse_line(line: str) -> tuple[str, dict[str, Any]] | None:
    """`clean r1 r2` → ("clean", {"robots": ["r1", "r2"]}); `plan {"seed": 3}` → JSON params."""
    line = line.strip()
    if not line:
        return None
    method, _, rest = line.partition(" ")
    rest = rest.strip()
    method = method.replace("-", "_")
    if method in ("map", "robot", "log") and rest:
        sub, _, rest = rest.partition(" ")
        method = f"{method}_{sub}"
        rest = rest.strip()
    if rest.startswith("{"):
        params = json.loads(rest)
        if not isinstance(params, dict):
            raise ValueError("params must be a JSON object")
        return method, params
    words = rest.split()
    if method == "log_level":
        return method, {"level": words[0] if words else "info"}
    return method, ({"robots": words} if words else {})


def robot_names(status: dict[str, Any]) -> list[str]:
    """Robot names from a status reply (a list of robot snapshots, or a name → state map)."""
    raw = status.get("robots") or []
    if isinstance(raw, dict):
        return sorted(raw)
    return sorted(str(r["name"]) for r in raw if isinstance(r, dict) and "name" in r)


async def call_robots(client: ControlClient, method: str, params: dict[str, Any]) -> dict[str, Any]:
    """The fleet addresses one robot per request (``{"robot": name}``): fan a list out."""
    names = params.pop("robots", None)
    if not names:
        return await client.call(method, params)
    results: dict[str, Any] = {}
    for name in names:
        reply = await client.call(method, {**params, "robot": name})
        if "error" in reply:
            return reply
        results[name] = reply["result"]
    return {"result": results}


def format_event(ev: dict[str, Any], received: dt.datetime | None = None) -> str:
    """A live event for people: local wall-clock time, then the robot, the kind and the rest.

    Stamped when it arrives (events come live, milliseconds after they happen): the fleet's
    own ``t`` is its monotonic clock, meaningless to a person (and, in a sim, scaled)."""
    when = (received or dt.datetime.now()).strftime("%H:%M:%S.%f")[:-3]
    kind = ev.get("event", "?")
    robot = ev.get("robot")
    rest = " ".join(f"{k}={v}" for k, v in ev.items() if k not in ("event", "robot", "t"))
    return f"{when} * {kind}" + (f" {robot}" if robot else "") + (f" {rest}" if rest else "")


async def _console(args: argparse.Namespace) -> int:
    try:
        client = await ControlClient.connect(socket_path(args))
    except (OSError, ConfigError) as e:
        print(f"cleanfleet: cannot reach the control socket: {e}", file=sys.stderr)
        return 2
    robots: list[str] = []
    status = await client.call("status")
    if "result" in status and isinstance(status["result"], dict):
        robots = robot_names(status["result"])
    await client.call("subscribe")
    completer = NestedCompleter.from_nested_dict(
        {**{m: dict.fromkeys(robots) for m in METHODS}, "help": None, "quit": None}
    )
    try:
        history: Any = FileHistory(args.history)
    except OSError:
        history = InMemoryHistory()
    session: PromptSession[str] = PromptSession(history=history, completer=completer)

    async def show_events() -> None:
        while True:
            ev = await client.events.get()
            print(format_event(ev))

    print(
        f"cleanfleet console — robots: {', '.join(robots) or 'none'}; `help` lists commands, Ctrl-D quits"
    )
    with patch_stdout():
        events = asyncio.create_task(show_events())
        try:
            while True:
                try:
                    line = await session.prompt_async("cleanfleet> ")
                except (EOFError, KeyboardInterrupt):
                    break
                if line.strip() in ("quit", "exit"):
                    break
                if line.strip() == "help":
                    print(
                        "commands: "
                        + ", ".join(METHODS)
                        + '  (e.g. `clean r1`, `log level debug`, `plan {"seed": 1}`)'
                    )
                    continue
                try:
                    parsed = parse_line(line)
                except ValueError as e:
                    print(f"! {e}")
                    continue
                if parsed is None:
                    continue
                try:
                    reply = await call_robots(client, *parsed)
                except (TimeoutError, ConnectionError) as e:
                    print(f"! no reply: {e or 'timeout'}")
                    if isinstance(e, ConnectionError):
                        break
                    continue
                if "error" in reply:
                    print(f"! {reply['error'].get('message')}")
                else:
                    print(json.dumps(reply["result"], indent=2))
        finally:
            events.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await events
            await client.close()
    return 0


def run(args: argparse.Namespace) -> int:
    return asyncio.run(_console(args))
