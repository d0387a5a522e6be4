"""Starts `cleanfleet sim-world` as a process and writes a fleet config for its robots, for tests
that drive the real service over sockets."""

from __future__ import annotations

import json
import select
import subprocess
import sys
from pathlib import Path
from typing import Any

from controller.sim.worldfile import DEFAULT_WORLD

MAP = DEFAULT_WORLD.parent / "factory.yaml"


def start_world(*args: str) -> tuple[subprocess.Popen[bytes], dict[str, Any]]:
    """`cleanfleet sim-world ARGS` in a subprocess, and the endpoints it prints on its first line."""
    cmd = [sys.executable, "-m", "controller", "sim-world", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    assert ready, "sim-world printed nothing within 60 s"
    return proc, json.loads(proc.stdout.readline())


def write_config(tmp: Path, world: dict[str, Any], *extra: str) -> Path:
    """A fleet config with the factory map and one robot per world robot; ``extra`` lines go
    into the ``[fleet]`` table's end (``log_level = ...``) or add tables (``[[keepout]]``)."""
    lines = [
        "[fleet]",
        'name = "svc"',
        f'state_dir = "{tmp / "state"}"',
        f'control_socket = "{tmp / "run" / "control.sock"}"',
        f'map = "{MAP}"',
        *extra,
    ]
    for r in world["robots"]:
        lines += [
            "[[robots]]",
            f'name = "{r["name"]}"',
            f'oi = "{r["oi"]}"',
            f'laser = "{r["laser"]}"',
            f"dock = {json.dumps(r['dock'])}",
        ]
    path = tmp / "fleet.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
