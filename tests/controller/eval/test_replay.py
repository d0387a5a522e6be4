"""The recording is the run's source of truth: a short mission written to MCAP, read back with
the ``mcap`` reader, holds the simulator's truth and the matched poses whole, and the
localization CSV and pictures made from it (no truth side file anywhere) are the ones the
original data gives; ``cleanfleet replay`` makes the same from the file alone."""

from __future__ import annotations

import asyncio
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from controller.cli import main as cli_main
from controller.eval.recording import CLOCKS_METADATA, Recording, ros2_path
from controller.eval.replay import RecordingError, RunRecord, read_recording
from controller.eval.run_pictures import write_localization
from controller.fleet.fleet import Fleet
from controller.fleet.options import RobotSpec
from controller.lidar.scan import Scan
from controller.runtime.clock import LoopClock
from controller.runtime.store import Store
from oi.odometry import Pose2D

ORIGIN_S = 3.36  # the laser's stamps count from this world time
WORLD0_S = 5.0  # the world's time when the recording began
BIAS_M = 0.05  # the localizer's error along x


def _truth(n: int) -> list[dict[str, Any]]:
    """One robot on a 2 m circle at 0.3 m/s (world time), dirt falling and picked, and the
    dirt grid on the last line, as sim-world writes them."""
    out = []
    for k in range(n):
        t = 5.0 + 0.25 * k
        a = 0.15 * t
        line: dict[str, Any] = {
            "t": t,
            "robots": [{"name": "r1", "pose": [2 * math.cos(a), 2 * math.sin(a), a],
                        "laser_timer_origin_s": ORIGIN_S, "battery_mah": 2600.0 - k}],
            "dirt": {"deposited": 10.0 + k, "picked": 0.5 * k, "remaining": 10.0 + 0.5 * k},
            "cleanable": {"remaining": 8.0, "rate_share": 0.8},
        }  # fmt: skip
        out.append(line)
    out[-1]["dirt_grid"] = {
        "cell_m": 0.4,
        "origin": [-3.0, -3.0],
        "rows_from_bottom": [[0.0, 1.25, 2.5], [0.125, 0.0, 3.0]],
    }
    out[-1]["where"] = {"left": 6.875, "never": 3.0, "once": 2.0, "more": 1.875, "band": 1.0}
    return out


def _write(tmp_path: Path, truth: list[dict[str, Any]]) -> tuple[Path, np.ndarray]:
    """A mission of one robot: scans through the live path, then its matched poses (one
    without a laser stamp) and the truth at the end.  Returns the file and the trace."""

    async def main() -> tuple[Path, np.ndarray]:
        spec = RobotSpec("r1", "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0))
        fleet = Fleet([spec], Store(tmp_path / "state"), clock=LoopClock())
        rec = Recording(tmp_path / "recording.mcap", fleet, scan_hz=2.0)
        rec.attach()
        u = fleet.units["r1"]
        t0 = fleet.clock.now()
        angles = np.linspace(-2.0, 2.0, 11)
        for k in range(5):
            for listener in u.scan_listeners:
                listener(u, Scan(t0 + 0.1 * k, angles, np.ones(11)), Pose2D(0.1 * k, 0.0, 0.0))
        world = np.arange(6.0, 5.0 + 0.25 * (len(truth) - 1), 0.2)
        a = 0.15 * world
        trace = np.column_stack((world - WORLD0_S + t0, 2 * np.cos(a) + BIAS_M, 2 * np.sin(a),
                                 (a + math.pi) % (2 * math.pi) - math.pi, world - ORIGIN_S))  # fmt: skip
        trace[3, 4] = np.nan  # a scan that came without its laser stamp
        # A match from before the recording began (another mission's): not this file's.
        u.tracker.trace.append((t0 - 1.0, 0.0, 0.0, 0.0, 0.0))
        u.tracker.trace.extend(tuple(float(v) for v in row) for row in trace)
        stats = await rec.finish(None, truth=truth, clock_offset=WORLD0_S - t0)
        assert stats.dropped == 0
        await fleet.store.aclose()
        return rec.path, trace

    return asyncio.run(main())


def test_the_truth_and_the_matched_poses_come_back_whole(tmp_path: Path) -> None:
    truth = _truth(200)
    path, trace = _write(tmp_path, truth)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas["/sim/truth"] == "cleanfleet.SimTruth"
    assert schemas["/r1/match"] == "cleanfleet.MatchedPose"
    assert schemas["/r1/truth"] == "foxglove.PoseInFrame"
    assert schemas["/dirt/truth"] == "foxglove.Grid"
    assert CLOCKS_METADATA in meta

    record = read_recording(path)
    assert record.truth == truth  # every line, every field, bit for bit
    assert record.messages["/sim/truth"] == 200 and record.messages["/r1/truth"] == 200
    assert record.messages["/dirt/truth"] == 1 and record.messages["/r1/odom"] == 5
    got = record.traces["r1"]
    assert got.shape == trace.shape
    assert np.array_equal(got, trace, equal_nan=True)
    assert record.clock_offset is not None


def test_the_localization_csv_is_made_from_the_recording(tmp_path: Path) -> None:
    truth = _truth(200)
    path, trace = _write(tmp_path, truth)
    assert not list(tmp_path.rglob("*.jsonl"))  # no side file: only the MCAP holds the truth
    record = read_recording(path)
    for d in ("from_file", "direct"):
        (tmp_path / d).mkdir()
    from_file = write_localization(tmp_path / "from_file", record)
    assert from_file == ["localization.csv", "localization.png"]
    direct = RunRecord(path, truth, {"r1": trace}, record.clock_offset)
    write_localization(tmp_path / "direct", direct)
    csv_file = (tmp_path / "from_file" / "localization.csv").read_text()
    assert csv_file == (tmp_path / "direct" / "localization.csv").read_text()
    rows = list(csv.DictReader(csv_file.splitlines()))
    # Every pose with a laser stamp is scored on the laser's clock, the one without is not.
    assert len(rows) == len(trace) - 1
    assert all(abs(float(r["error_m"]) - BIAS_M) < 2e-3 for r in rows)

    # `cleanfleet replay` from the file alone: the same CSV, and the error in its summary.
    out = tmp_path / "replayed"
    assert cli_main(["replay", str(path), "--out", str(out)]) == 0
    assert (out / "localization.csv").read_text() == csv_file
    assert (out / "dirt_left.png").stat().st_size > 1000
    summary = json.loads((out / "replay.json").read_text())
    assert summary["truth_lines"] == 200
    assert summary["robots"]["r1"]["localization_rmse_m"] == pytest.approx(BIAS_M, abs=2e-3)


def test_a_file_that_is_no_recording_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "truth.mcap"
    bad.write_text('{"t": 1.0}\n')
    with pytest.raises(RecordingError, match=r"truth\.mcap"):
        read_recording(bad)
    assert cli_main(["replay", str(bad)]) == 2
    assert "truth.mcap" in capsys.readouterr().err
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "missing.mcap")


def test_the_ros2_twin_is_refused_with_the_file_to_give_instead(tmp_path: Path) -> None:
    path, _ = _write(tmp_path, _truth(20))
    twin = ros2_path(path)
    assert twin.exists()
    with pytest.raises(RecordingError, match=r"recording\.mcap"):
        read_recording(twin)
