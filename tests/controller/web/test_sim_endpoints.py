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
import time
import urllib.request
from pathlib import Path

from mcap.reader import make_reader

from controller.app.control import ControlClient
from controller.cli import main as cli_main
from controller.eval.replay import read_recording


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
        # The robot connected and scanning for a few seconds: something to record.
        end = time.monotonic() + 60
        while time.monotonic() < end:
            with urllib.request.urlopen(url + "api/state", timeout=10) as r:
                if json.load(r)["robots"][0]["state"] != "connecting":
                    break
            time.sleep(0.5)
        time.sleep(3.0)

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
        # The recording, as the run report counts it: the truth is in it, and the side file
        # the world wrote it through is gone; the CSV is what the file gives on its own.
        assert not (out / "truth.jsonl").exists()
        record = read_recording(out / "recording.mcap")
        assert record.truth and record.messages["/sim/truth"] == len(record.truth)
        if (out / "localization.csv").exists():
            assert "localization.csv" in report["files"]
            again = out / "again"
            assert cli_main(["replay", str(out / "recording.mcap"), "--out", str(again)]) == 0
            assert (again / "localization.csv").read_text() == (
                out / "localization.csv"
            ).read_text()
        with (out / "recording.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            summary.channels[k].topic: n
            for k, n in summary.statistics.channel_message_counts.items()
        }
        assert counts == report["recording"]["messages"] and report["recording"]["dropped"] == 0
        assert counts["/r1/odom"] > 0 and counts["/r1/truth"] > 0, counts
        assert not Path(sock).exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
