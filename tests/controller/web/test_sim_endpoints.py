"""`cleanfleet sim` is steerable like a deployment: it prints its control socket and its
dashboard's URL at start, both answer, and an e-stop over the socket ends the run with every
robot stopped."""

from __future__ import annotations

import asyncio
import json
import select
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

from controller.app.control import ControlClient


def _line_with(proc: subprocess.Popen[str], prefix: str, timeout_s: float = 60.0) -> str:
    assert proc.stdout is not None
    seen = []
    while True:
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        assert ready, f"no {prefix!r} line within {timeout_s} s; saw {seen}"
        line = proc.stdout.readline()
        assert line, f"sim ended before printing {prefix!r}; saw {seen}"
        seen.append(line)
        if line.startswith(prefix):
            return line[len(prefix) :].strip()


def test_sim_prints_a_control_socket_and_a_dashboard_that_answer() -> None:
    out = Path(tempfile.mkdtemp(prefix="cf-simsock-", dir="/tmp"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "sim", "--robots", "1", "--speed", "5",
         "--explore-max", "60", "--survey-passes", "1", "--night", "0", "--timeout", "120",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        sock = _line_with(proc, "control socket:").split()[0]
        assert Path(sock) == out / "control.sock"
        url = _line_with(proc, "dashboard:")
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "api/state", timeout=10) as r:
            assert [x["name"] for x in json.load(r)["robots"]] == ["r1"]

        async def steer() -> dict[str, object]:
            c = await ControlClient.connect(sock)
            try:
                status = await c.call("status")
                assert status["result"]["robots"][0]["name"] == "r1"
                return await c.call("estop")
            finally:
                await c.close()

        assert asyncio.run(steer())["result"] == {"r1": "estop"}
        # The e-stop ended the mission: the run stops, writes its report, exits non-zero
        # (not done), and its socket is gone.
        assert proc.wait(60) == 1
        report = json.loads((out / "report.json").read_text())
        assert report["robots"][0]["final_state"] == "estop"
        assert not Path(sock).exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
