"""Dispatches the `cleanfleet` command line through a table of subcommands, each in its own module.

Each subcommand lives in ``controller.cli.<module>`` and exposes
``configure(parser: argparse.ArgumentParser) -> None`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``cleanfleet --help`` is instant and a
broken optional dependency of one command cannot break another.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

# (command, module under controller.cli, one-line help). Order is the order in --help.
COMMANDS: list[tuple[str, str, str]] = [
    (
        "sim",
        "sim",
        "run the full simulated mission: world + controller, survey -> plan -> clean -> dock",
    ),
    (
        "experiment",
        "experiment",
        "the paper's experiment: built-in clean vs paper planner vs cleanfleet",
    ),
    ("run", "run", "the service entry: run a fleet from a TOML config"),
    ("config", "config", "check a fleet config file"),
    ("console", "console", "interactive console on the control socket"),
    ("status", "oneshot", "print fleet status from the control socket"),
    ("survey", "oneshot", "start a survey"),
    ("clean", "oneshot", "start cleaning"),
    ("dock", "oneshot", "send robots to their docks (during a mission too)"),
    ("pause", "oneshot", "pause robots where they are"),
    ("resume", "oneshot", "resume paused robots"),
    ("stop", "oneshot", "stop every robot"),
    ("estop", "oneshot", "emergency stop: Drive 0 and stay"),
    ("reset", "oneshot", "clear a FAULT or ESTOP: the robot goes back to IDLE"),
    (
        "halt",
        "halt",
        "stop every configured robot: Drive 0, then Start (Passive); for ExecStopPost=",
    ),
    ("doctor", "doctor", "bring-up check of every robot: OI link, stream, sensors, laser"),
    ("robot-enable", "oneshot", "take robots back into the fleet's work"),
    ("robot-disable", "oneshot", "stop robots and leave them out of the fleet's work"),
    ("log-level", "oneshot", "set the service's log level (debug, info, warning, error)"),
    ("map-save", "oneshot", "write the fleet's map (ROS map_server YAML + PGM)"),
    ("keepout", "oneshot", "list the no-go zones, or set the operator's own (kept in the store)"),
    ("plan", "plan", "offline planner: map + dirt -> regions, tours, dwell (JSON + PNG)"),
    ("replay", "replay", "a recording.mcap's truth-scored exports: localization CSV, pictures"),
    ("sim-world", "sim_world", "serve a simulated world's robots and lasers on sockets or ptys"),
    ("fake-robot", "fake_robot", "serve one virtual Create 2 on TCP (like a ser2net raw bridge)"),
    ("slam", "slam", "offline SLAM on a CARMEN log"),
    ("slam-eval", "slam_eval", "Freiburg benchmark metric of poses against relations"),
    ("bench", "bench", "benchmarks printing JSON (oi, planner, sim, slam, fleet, chaos, latency)"),
]


def available_commands() -> list[tuple[str, str, str]]:
    """The commands whose module is installed (later issues add theirs)."""
    out = []
    for name, module, help_ in COMMANDS:
        if importlib.util.find_spec(f"controller.cli.{module}") is not None:
            out.append((name, module, help_))
    return out


def _usage() -> str:
    lines = ["usage: cleanfleet COMMAND [options]   (cleanfleet COMMAND --help for details)", ""]
    lines.append("commands:")
    for name, _, help_ in available_commands():
        lines.append(f"  {name:<12} {help_}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    table = {name: (module, help_) for name, module, help_ in available_commands()}
    name = args[0]
    if name not in table:
        print(f"cleanfleet: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, help_ = table[name]
    module = importlib.import_module(f"controller.cli.{module_name}")
    parser = argparse.ArgumentParser(prog=f"cleanfleet {name}", description=help_)
    configure = module.configure
    # One module may serve several commands (the one-shot socket clients): pass the name.
    if getattr(module, "MULTI_COMMAND", False):
        configure(parser, name)
    else:
        configure(parser)
    ns = parser.parse_args(args[1:])
    ns.command = name
    try:
        return int(module.run(ns) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
