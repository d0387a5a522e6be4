"""Where the control socket is, for the console and the one-shot clients."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from controller.runtime.config import load_config


def add_socket_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--socket", help="control socket path (default: $CLEANFLEET_SOCKET, or from --config)"
    )
    parser.add_argument("--config", help="fleet config file to take the socket path from")
    parser.add_argument(
        "--fleet",
        default="factory",
        help="fleet name for the default path /run/cleanfleet/FLEET/control.sock",
    )


def socket_path(args: argparse.Namespace) -> Path:
    if args.socket:
        return Path(args.socket)
    if os.environ.get("CLEANFLEET_SOCKET"):
        return Path(os.environ["CLEANFLEET_SOCKET"])
    if args.config:
        return load_config(args.config).control_socket
    return Path(f"/run/cleanfleet/{args.fleet}/control.sock")
