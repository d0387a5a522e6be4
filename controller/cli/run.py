"""Implements `cleanfleet run --config FILE`, the service entry (systemd runs this; so can you)."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

from controller.runtime.config import ConfigError, load_config


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, help="fleet config (TOML), e.g. /etc/cleanfleet/factory.toml"
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        help="seconds to wait for robot links before READY",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=None,
        help="the robots are a simulated world (cleanfleet sim-world --speed S) running S times "
        "real time: run the fleet on the same scaled clock (default: real time, real robots)",
    )


def run(args: argparse.Namespace) -> int:
    if args.speed is not None and not (math.isfinite(args.speed) and 0 < args.speed <= 200):
        print(f"cleanfleet: --speed must be in (0, 200], got {args.speed}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        # Nothing has touched a robot yet: a bad config never moves anything.
        print(f"cleanfleet: {e}", file=sys.stderr)
        return 2
    from controller.app.control import ControlSocketError
    from controller.app.service import serve
    from controller.eval.recording import start_recorder
    from controller.runtime.logsetup import configure_logging
    from controller.web.server import DashboardError, start_dashboard

    configure_logging(cfg.log_level)
    try:
        return asyncio.run(
            serve(
                cfg,
                connect_timeout_s=args.connect_timeout,
                speed=args.speed,
                extensions=(start_dashboard, start_recorder),
            )
        )
    except ConfigError as e:  # e.g. the configured map cannot be read: robots were never moved
        print(f"cleanfleet: {e}", file=sys.stderr)
        return 2
    except ControlSocketError as e:
        # Another instance serves this socket (or the path cannot be one): restarting would
        # not help, and exit 2 keeps systemd from trying (RestartPreventExitStatus=2).
        print(f"cleanfleet: {cfg.source}: fleet.control_socket: {e}", file=sys.stderr)
        return 2
    except DashboardError as e:  # its port is taken, or it may not listen there
        print(f"cleanfleet: {cfg.source}: dashboard: {e.strerror}", file=sys.stderr)
        return 2
