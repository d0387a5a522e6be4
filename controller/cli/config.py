"""Implements `cleanfleet config check FILE`, which validates a fleet config and prints what
it means."""

from __future__ import annotations

import argparse
import json
import sys

from controller.runtime.config import ConfigError, load_config


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate FILE; exit 2 with the key and file on error")
    check.add_argument("file")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        print(f"cleanfleet: {e}", file=sys.stderr)
        return 2
    summary = {
        "ok": True,
        "fleet": cfg.name,
        "robots": [
            {"name": r.name, "oi": r.oi, "laser": r.laser, "enabled": r.enabled} for r in cfg.robots
        ],
        "state_dir": str(cfg.state_dir),
        "control_socket": str(cfg.control_socket),
        "map": str(cfg.map) if cfg.map else None,
        "keepout": [
            {"name": k.name, "bounds": list(k.bounds()), "kind": type(k).__name__}
            for k in cfg.keepout
        ],
    }
    print(json.dumps(summary, indent=2))
    return 0
