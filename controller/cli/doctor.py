"""Implements `cleanfleet doctor --config FILE`, the bring-up check of every robot's OI link,
sensors and laser (controller/app/doctor.py), one pass/warn/fail line per check.

Nothing moves unless ``--move`` is given and nothing reboots unless ``--reset`` is; every
robot is left with Drive 0, Passive, then Stop.  Exit 0 when no check failed, 1 when one
did, 2 on a bad config, bad arguments or a running service (nothing was touched).
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from dataclasses import replace

from controller.app.doctor import (
    ServiceRunning,
    check_fleet,
    check_service_stopped,
    exit_code,
    select_robots,
    to_json,
)
from controller.app.doctor_checks import CheckResult, DoctorOptions, Status
from controller.runtime.config import ConfigError, load_config


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, help="fleet config (TOML), e.g. /etc/cleanfleet/factory.toml"
    )
    parser.add_argument(
        "--robot",
        action="append",
        default=[],
        metavar="NAME",
        help="check only this robot (repeatable; default: every enabled robot)",
    )
    parser.add_argument(
        "--move",
        action="store_true",
        help="also drive each robot 2 cm and back at 5 cm/s, checking its encoders",
    )
    parser.add_argument(
        "--reset",
        action="store_true",
        help="send Reset to read the boot banner and firmware (reboots the robot)",
    )
    parser.add_argument("--json", action="store_true", help="print the results as a JSON list")
    parser.add_argument(
        "--seconds",
        type=float,
        default=DoctorOptions.measure_s,
        help=f"how long each stream is timed (default {DoctorOptions.measure_s} s)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=DoctorOptions.reply_timeout_s,
        help=f"seconds to wait for a reply (default {DoctorOptions.reply_timeout_s})",
    )


async def _main(args: argparse.Namespace, options: DoctorOptions) -> list[CheckResult]:
    cfg = load_config(args.config)
    robots = select_robots(cfg, args.robot)
    check_service_stopped(cfg)
    width = max((len(r.name) for r in robots), default=0)
    task = asyncio.current_task()
    assert task is not None
    # SIGTERM ends the run like Ctrl-C: through every robot's safe stop.
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)

    printer = _Printer(width)
    # The battery warns where the fleet would send the robot to its dock.
    options = replace(options, dock_below_pct=cfg.battery.dock_below_pct)
    try:
        return await check_fleet(robots, options, None if args.json else printer.show)
    finally:
        printer.flush()


class _Printer:
    """Prints each result as it comes, folding a run of skips with one reason into one line
    (the checks a failed port left undone)."""

    def __init__(self, width: int) -> None:
        self.width = width
        self.held: list[CheckResult] = []

    def show(self, r: CheckResult) -> None:
        h = self.held
        if h and not (r.robot == h[0].robot and r.summary == h[0].summary):
            self.flush()
        if r.status is Status.SKIP:
            self.held.append(r)
        else:
            print(r.line(self.width), flush=True)

    def flush(self) -> None:
        h, self.held = self.held, []
        if len(h) == 1:
            print(h[0].line(self.width), flush=True)
        elif h:
            checks = ", ".join(r.check.value for r in h)
            print(f"{h[0].robot:<{self.width}}  skip  {checks}: {h[0].summary}", flush=True)


def run(args: argparse.Namespace) -> int:
    try:
        options = DoctorOptions(
            move=args.move, reset=args.reset, measure_s=args.seconds, reply_timeout_s=args.timeout
        )
    except ValueError as e:
        print(f"cleanfleet doctor: {e}", file=sys.stderr)
        return 2
    try:
        results = asyncio.run(_main(args, options))
    except (ConfigError, ServiceRunning) as e:
        print(f"cleanfleet doctor: {e}", file=sys.stderr)
        return 2
    except asyncio.CancelledError:
        # SIGTERM: every robot already got its safe stop on the way out.
        print("cleanfleet doctor: terminated; robots left stopped", file=sys.stderr)
        return 128 + signal.SIGTERM
    if args.json:
        print(to_json(results))
    return exit_code(results)
