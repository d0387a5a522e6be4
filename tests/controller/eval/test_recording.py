"""The mission's MCAP recording, read back with the mcap reader: its channels, their schemas
and encodings, how many messages each holds, and what the messages say."""

from __future__ import annotations

import asyncio
import base64
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from controller.eval.recording import SCHEMAS, Recording
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import RobotSpec
from controller.lidar.scan import Scan
from controller.mission.context import MissionContext, Phase
from controller.runtime.clock import LoopClock
from controller.runtime.store import CellSeries, Store
from oi.odometry import Pose2D
from planner.plan import plan_remaining
from tests.support.harness import map_from_world, write_small_world

SCAN_HZ_WORLD = 10.0  # the URG-04LX's rate
SECONDS = 3.0


def _read(path: Path) -> tuple[dict[str, tuple[str, str, str]], dict[str, list[dict[str, Any]]]]:
    """Per topic its (schema name, schema encoding, message encoding) and its messages."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {
            ch.topic: (
                summary.schemas[ch.schema_id].name,
                summary.schemas[ch.schema_id].encoding,
                ch.message_encoding,
            )
            for ch in summary.channels.values()
        }
        counts = {
            summary.channels[k].topic: n
            for k, n in summary.statistics.channel_message_counts.items()
        }
        msgs: dict[str, list[dict[str, Any]]] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            msgs.setdefault(channel.topic, []).append(json.loads(message.data))
    assert {t: len(m) for t, m in msgs.items()} == counts  # the summary agrees with the data
    return channels, msgs


def test_a_recording_holds_every_channel_as_foxglove_json(tmp_path: Path) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def main() -> Path:
        specs = [
            RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (1.0, 0.5 * i, 0.0)) for i in (1, 2)
        ]
        fleet = Fleet(specs, Store(tmp_path / "state"), clock=LoopClock())
        grid = set_map(fleet, occ, res, origin)
        rec = Recording(tmp_path / "recording.mcap", fleet, scan_hz=2.0)
        rec.attach()
        angles = np.linspace(-2.0, 2.0, 683)
        t0 = fleet.clock.now()
        n = int(SECONDS * SCAN_HZ_WORLD)
        for k in range(n):
            for u in fleet.units.values():
                ranges = np.full(683, 1.5)
                ranges[:10] = np.nan  # no return
                scan = Scan(t0 + k / SCAN_HZ_WORLD, angles, ranges)
                for listener in u.scan_listeners:
                    listener(u, scan, Pose2D(0.1 * k, 0.0, 0.0))
        # The end: a mission with its expected dirt and plan, and the truth and the readings.
        m = MissionContext(fleet, ("plan", "clean"))
        m.expected = np.where(grid.free, 2.0, 0.0)
        free = [tuple(int(v) for v in rc) for rc in np.argwhere(grid.free)]
        m.plan = plan_remaining(
            grid, m.expected, grid.free, [free[0], free[-1]], names=["r1", "r2"]
        )
        m.enter(Phase.CLEAN)
        truth = [
            {"t": 100.0 + 0.5 * k, "robots": [{"name": "r1", "pose": [1.0, 0.5, 0.0]}, {"name": "r2", "pose": [1.0, 1.0, 0.1]}]}
            for k in range(7)
        ]  # fmt: skip
        dirt = CellSeries(
            cells=np.array([[1, 2], [3, 4], [1, 2]]),
            times=np.array([5.0, 6.0, 7.0]) + fleet.clock.wall(),
            values=np.array([3.0, 0.0, 1.0]),
            robots=("r1", "r2", "r1"),
            xy=np.array([[0.5, 0.5], [np.nan, np.nan], [0.5, 0.5]]),
            cell_m=np.array([0.3, 0.3, 0.3]),
        )
        stats = await rec.finish(m, truth=truth, clock_offset=100.0 - t0, dirt=dirt)
        assert stats.dropped == 0
        assert not any(u.scan_listeners for u in fleet.units.values())  # detached
        await fleet.store.aclose()
        return rec.path

    path = asyncio.run(main())
    channels, msgs = _read(path)
    want = {
        **{f"/r{i}/{k}": s for i in (1, 2) for k, s in (
            ("scan", "foxglove.LaserScan"), ("odom", "foxglove.PoseInFrame"),
            ("pose", "foxglove.PoseInFrame"), ("truth", "foxglove.PoseInFrame"),
        )},
        "/r1/dirt": "cleanfleet.DirtReading", "/r2/dirt": "cleanfleet.DirtReading",
        "/tf": "foxglove.FrameTransform", "/map": "foxglove.Grid", "/dirt/expected": "foxglove.Grid",
        "/plan/r1": "foxglove.PosesInFrame", "/plan/r2": "foxglove.PosesInFrame",
        "/sim/truth": "cleanfleet.SimTruth",
    }  # fmt: skip
    assert {t: c[0] for t, c in channels.items()} == want
    assert all(c[1:] == ("jsonschema", "json") for c in channels.values())
    n = int(SECONDS * SCAN_HZ_WORLD)
    for r in ("r1", "r2"):
        assert len(msgs[f"/{r}/odom"]) == n and len(msgs[f"/{r}/pose"]) == n
        # 2 a second of the world's 10: every fifth scan, the first included.
        assert len(msgs[f"/{r}/scan"]) == math.ceil(n / 5)
        assert len(msgs[f"/{r}/truth"]) == 7
    assert len(msgs["/tf"]) == 2 * n
    scan = msgs["/r1/scan"][0]
    assert len(scan["ranges"]) == 683 and scan["ranges"][0] == 0.0 and scan["ranges"][-1] == 1.5
    assert scan["start_angle"] == -2.0 and scan["frame_id"] == "r1/base_link"
    odom = msgs["/r1/odom"][-1]
    assert odom["pose"]["position"]["x"] == pytest.approx(0.1 * (n - 1))
    assert [d["counts"] for d in msgs["/r1/dirt"]] == [3.0, 1.0] and msgs["/r2/dirt"][0][
        "x"
    ] is None
    grid = msgs["/map"][0]
    data = np.frombuffer(base64.b64decode(grid["data"]), np.int8)
    assert grid["column_count"] == occ.shape[1] and np.array_equal(data.reshape(occ.shape), occ)
    dirt = msgs["/dirt/expected"][0]
    assert dirt["fields"][0]["type"] == 7 and dirt["row_stride"] == 4 * dirt["column_count"]
    assert sum(len(msgs[f"/plan/{r}"][0]["poses"]) for r in ("r1", "r2")) > 0
    # Each schema is the JSON schema of its name, as Foxglove reads it.
    assert set(SCHEMAS) >= {c[0] for c in channels.values()}


def test_a_bad_scan_rate_is_refused(tmp_path: Path) -> None:
    async def main() -> None:
        spec = RobotSpec("r1", "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0))
        fleet = Fleet([spec], Store(tmp_path / "state"), clock=LoopClock())
        with pytest.raises(ValueError, match="scan_hz"):
            Recording(tmp_path / "x.mcap", fleet, scan_hz=-1.0)
        assert not (tmp_path / "x.mcap").exists()
        await fleet.store.aclose()

    asyncio.run(main())


def test_the_service_records_each_mission_in_its_own_file_and_keeps_the_newest(
    tmp_path: Path,
) -> None:
    from controller.eval.recording import MissionRecorder

    async def main() -> tuple[list[Path], str]:
        spec = RobotSpec("r1", "socket://127.0.0.1:9", None, (0.0, 0.0, 0.0))
        fleet = Fleet([spec], Store(tmp_path / "state"), clock=LoopClock())
        rec = MissionRecorder(fleet, tmp_path / "recordings", keep=2)
        fleet._publish = rec.publish  # what the service's fan-out does
        u = fleet.units["r1"]
        angles = np.linspace(-2.0, 2.0, 11)
        for k in range(3):
            m = MissionContext(fleet, ("dock",))
            fleet.mission = m
            m.enter(Phase.DOCK)  # its first phase: a file opens
            assert rec.current is not None and rec.current[0] == m.name
            for j in range(k + 1):
                for listener in u.scan_listeners:
                    listener(u, Scan(fleet.clock.now() + j, angles, np.ones(11)), Pose2D())
            fleet.publish({"event": "mission_end", "mission": m.name, "status": "done"})
            assert rec.current is None and not u.scan_listeners
            await asyncio.sleep(1.1)  # file names carry the start's second
        await rec.close()
        await fleet.store.aclose()
        assert [s.messages["/r1/odom"] for s in rec.finished] == [1, 2, 3]
        every = sorted((tmp_path / "recordings").glob("*.mcap"))
        files = [p for p in every if not p.name.endswith(".ros2.mcap")]
        # Each recording has its ROS 2 file, deleted with it.
        assert sorted(set(every) - set(files)) == [p.with_suffix(".ros2.mcap") for p in files]
        return files, m.name

    files, last = asyncio.run(main())
    assert len(files) == 2  # the oldest deleted as the third began
    _, msgs = _read(files[-1])
    assert len(msgs["/r1/odom"]) == 3 and files[-1].name.endswith(f"-{last}.mcap")
