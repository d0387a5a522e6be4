"""`cleanfleet run --config FILE`: the service entry (systemd runs this; so can you)."""

from __future__ import annotations

import argparse
import asyncio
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


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        # Nothing has touched a robot yet: a bad config never moves anything.
        print(f"cleanfleet: {e}", file=sys.stderr)
        return 2
    from controller.app.service import serve
    from controller.runtime.logsetup import configure_logging

    configure_logging(cfg.log_level)
    try:
        return asyncio.run(serve(cfg, connect_timeout_s=args.connect_timeout))
    except ConfigError as e:  # e.g. the configured map cannot be read: robots were never moved
        print(f"cleanfleet: {e}", file=sys.stderr)
        return 2
