"""Implements `cleanfleet bench NAME`, which runs one benchmark and prints its JSON.

Each benchmark is ``controller.bench.<name>`` with ``configure(parser)`` and
``run(args) -> dict``; the dict carries the figure and the baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys

BENCHES = ["oi", "planner", "sim", "slam", "fleet", "chaos", "latency"]


def _available() -> list[str]:
    return [b for b in BENCHES if importlib.util.find_spec(f"controller.bench.{b}") is not None]


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name in _available():
        try:
            module = importlib.import_module(f"controller.bench.{name}")
        except Exception as e:  # one broken benchmark must not take the others down
            sub.add_parser(name, help=f"unavailable: {type(e).__name__}: {e}")
            continue
        p = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.configure(p)


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"controller.bench.{args.bench}")
    result = module.run(args)
    json.dump(result, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")
    return 0
