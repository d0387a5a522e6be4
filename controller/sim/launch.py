"""Starts and stops the ``cleanfleet sim-world`` process that serves a simulated fleet on sockets."""

from __future__ import annotations

import argparse
import json
import select
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO, Any


def start_world(
    args: argparse.Namespace, truth: Path, log: IO[str]
) -> tuple[subprocess.Popen[bytes], dict[str, Any]]:
    """Start ``cleanfleet sim-world`` and read its JSON line (30 s at most)."""
    cmd = [
        sys.executable, "-m", "controller", "sim-world",
        "--world", str(args.world), "--robots", str(args.robots),
        "--speed", str(args.speed), "--seed", str(args.seed),
        "--truth", str(truth), "--truth-period", "0.25", "--control-stdin",
    ]  # fmt: skip
    # Its own session: a Ctrl-C reaches this process only, which stops the robots first and
    # then the world.
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, start_new_session=True
    )
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 30.0)
    line = proc.stdout.readline() if ready else b""
    if not line:
        stop_world(proc)
        raise RuntimeError(f"sim-world printed nothing (exit code {proc.poll()}); see {log.name}")
    return proc, json.loads(line)


def stop_world(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM the world (it closes its endpoints), and kill it if it is not gone in 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
