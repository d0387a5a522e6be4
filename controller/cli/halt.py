"""Implements `cleanfleet halt --config FILE`, which stops every configured robot -- Drive 0,
then Start (Passive).

The Create 2 has no command watchdog: a robot keeps driving on its last command until a new
process talks to it, so a controller that died (``SIGKILL``, an out-of-memory kill, a crash)
leaves its robots driving.  The unit runs this after any exit of the service
(``ExecStopPost=``, which runs even after ``SIGKILL``): it opens every configured robot's OI
link, a short timeout each and all at once, sends Drive 0 (velocity 0, straight), then Start,
which puts the OI in Passive (no actuator obeys the host there; the buttons and the dock work
as the owner expects), and closes.  One line per robot: ``ok`` or ``unreachable`` with why.
Exit 0 when every robot was reached, 1 otherwise, 2 on a bad config (nothing was touched).

A robot already in Passive or Off ignores Drive (it needs Safe or Full) and Start only
opens its OI in Passive: running this after a clean stop does no harm.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from dataclasses import dataclass
from enum import StrEnum

from controller.runtime.config import ConfigError, RobotConfig, load_config
from oi import commands
from oi.link import Link, LinkError, open_link

#: What halt sends, in this order.
HALT_BYTES = commands.drive(0, 0) + commands.start()

DEFAULT_TIMEOUT_S = 2.0


class HaltOutcome(StrEnum):
    OK = "ok"
    UNREACHABLE = "unreachable"


@dataclass(frozen=True)
class HaltResult:
    robot: str
    url: str
    outcome: HaltOutcome
    detail: str = ""

    def line(self) -> str:
        tail = f": {self.detail}" if self.detail else ""
        return f"{self.robot} {self.outcome} ({self.url}){tail}"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, help="fleet config (TOML), e.g. /etc/cleanfleet/factory.toml"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds per robot to open its link and send (default {DEFAULT_TIMEOUT_S})",
    )


async def halt_robot(robot: RobotConfig, timeout_s: float) -> HaltResult:
    """Open ``robot``'s OI link, send Drive 0 then Start, close; never raises."""
    link: Link | None = None
    try:
        async with asyncio.timeout(timeout_s):
            link = await open_link(robot.oi, robot.baud)
            await link.write(HALT_BYTES)
            await link.drain()
    except TimeoutError:
        return HaltResult(
            robot.name, robot.oi, HaltOutcome.UNREACHABLE, f"no answer in {timeout_s} s"
        )
    except (OSError, LinkError, ValueError) as exc:
        return HaltResult(robot.name, robot.oi, HaltOutcome.UNREACHABLE, str(exc) or repr(exc))
    finally:
        if link is not None:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(timeout_s):
                    await link.aclose()
    return HaltResult(robot.name, robot.oi, HaltOutcome.OK, "Drive 0, Start (Passive) sent")


async def halt_all(robots: list[RobotConfig], timeout_s: float) -> list[HaltResult]:
    """Every robot at once: a dead bridge must not hold up the stop of the others."""
    return list(await asyncio.gather(*(halt_robot(r, timeout_s) for r in robots)))


def run(args: argparse.Namespace) -> int:
    if not 0 < args.timeout <= 60:
        print(
            f"cleanfleet halt: --timeout must be in (0, 60] s, got {args.timeout}", file=sys.stderr
        )
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"cleanfleet halt: {e}", file=sys.stderr)
        return 2
    # Disabled robots too: a robot left out of the fleet may still be driving.
    results = asyncio.run(halt_all(list(cfg.robots), args.timeout))
    for r in results:
        print(r.line(), flush=True)
    return 0 if all(r.outcome is HaltOutcome.OK for r in results) else 1
