"""The recording's ROS 2 file, read back with mcap-ros2-support's decoder: its types, CDR
encoding and profile, and that its scans, odometry, poses, transforms and map say what was
written (and what the JSON recording says)."""

from __future__ import annotations

import asyncio
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from controller.eval import recording_ros2 as ros2
from controller.eval.recording import Recording, RecordingStats, ros2_path
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import RobotSpec
from controller.lidar.scan import Scan
from controller.runtime.clock import LoopClock
from controller.runtime.store import Store
from oi.odometry import Pose2D
from tests.support.harness import map_from_world, write_small_world

BEAMS = 683
N_SCANS = 12  # 10 a second for 1.2 s; 2 a second kept


def _record(
    tmp_path: Path, *, ros2_on: bool = True, angles: np.ndarray[Any, Any] | None = None
) -> tuple[RecordingStats, np.ndarray[Any, Any], tuple[float, float, float]]:
    occ, res, origin = map_from_world(write_small_world(tmp_path))
    a = np.linspace(-2.0, 2.0, BEAMS) if angles is None else angles

    async def main() -> RecordingStats:
        specs = [
            RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (1.0, 0.5 * i, 0.0)) for i in (1, 2)
        ]
        fleet = Fleet(specs, Store(tmp_path / "state"), clock=LoopClock())
        set_map(fleet, occ, res, origin)
        rec = Recording(tmp_path / "recording.mcap", fleet, scan_hz=2.0, ros2=ros2_on)
        rec.attach()
        t0 = fleet.clock.now()
        for k in range(N_SCANS):
            for u in fleet.units.values():
                ranges = np.full(len(a), 1.5)
                ranges[:10] = np.nan  # no return
                ranges[-1] = 0.25 * (k + 1)
                scan = Scan(t0 + k / 10.0, a, ranges)
                for listener in u.scan_listeners:
                    listener(u, scan, Pose2D(0.1 * k, 0.02 * k, 0.05 * k))
        stats = await rec.finish(None)
        await fleet.store.aclose()
        return stats

    return asyncio.run(main()), occ, (res, float(origin[0]), float(origin[1]))


def read_ros2_messages(path: Path) -> list[tuple[str, str, Any]]:
    """Every message of ``path`` as (topic, type, decoded message), in log-time order (the
    library's ``make_reader`` with its decoder: its ``read_ros2_messages`` is deprecated)."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (c.topic, s.name, m)
            for s, c, _raw, m in reader.iter_decoded_messages(log_time_order=True)
            if s is not None
        ]


def _encodings(path: Path) -> tuple[str, set[tuple[str, str]]]:
    """The file's profile and its (schema encoding, message encoding) pairs."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        pairs = {
            (summary.schemas[c.schema_id].encoding, c.message_encoding)
            for c in summary.channels.values()
        }
        return reader.get_header().profile, pairs


def test_the_ros2_file_holds_scans_odometry_poses_tf_and_map_as_written(tmp_path: Path) -> None:
    stats, occ, (res, ox, oy) = _record(tmp_path)
    path = tmp_path / "recording.ros2.mcap"
    assert stats.ros2_path == path == ros2_path(tmp_path / "recording.mcap")
    # One serialization format per file: rosbag2 refuses a file that mixes them.
    assert _encodings(path) == ("ros2", {("ros2msg", "cdr")})
    assert _encodings(tmp_path / "recording.mcap")[1] == {("jsonschema", "json")}

    msgs: dict[str, list[Any]] = {}
    types: dict[str, str] = {}
    for topic, type_name, m in read_ros2_messages(path):
        msgs.setdefault(topic, []).append(m)
        types[topic] = type_name
    want = {f"/r{i}/{k}": t for i in (1, 2) for k, t in (
        ("scan", ros2.LASER_SCAN), ("odom", ros2.ODOMETRY), ("pose", ros2.POSE_STAMPED))}  # fmt: skip
    assert types == {**want, "/tf": ros2.TF_MESSAGE, "/map": ros2.OCCUPANCY_GRID}
    assert {t: len(v) for t, v in msgs.items()} == stats.ros2_messages
    assert stats.as_dict()["ros2"]["file"] == "recording.ros2.mcap"

    scans = msgs["/r1/scan"]
    assert len(scans) == math.ceil(N_SCANS / 5)  # every fifth of the world's 10 a second
    s = scans[1]
    assert s.header.frame_id == "r1/base_link"
    assert s.angle_min == pytest.approx(-2.0) and s.angle_max == pytest.approx(2.0)
    assert s.angle_increment == pytest.approx(4.0 / (BEAMS - 1), rel=1e-6)
    assert s.range_min == pytest.approx(0.02) and s.range_max == pytest.approx(5.6)
    r = np.asarray(s.ranges)
    assert len(r) == BEAMS and np.isnan(r[:10]).all() and np.all(r[10:-1] == 1.5)
    assert r[-1] == pytest.approx(0.25 * 6)  # the sixth scan, k = 5

    odom = msgs["/r2/odom"]
    assert len(odom) == N_SCANS
    o = odom[-1]
    k = N_SCANS - 1
    assert (o.header.frame_id, o.child_frame_id) == ("r2/odom", "r2/base_link")
    p = o.pose.pose
    assert (p.position.x, p.position.y) == pytest.approx((0.1 * k, 0.02 * k))
    assert 2 * math.atan2(p.orientation.z, p.orientation.w) == pytest.approx(0.05 * k)

    # The estimated poses and transforms say what the JSON recording's /ROBOT/pose says.
    with (tmp_path / "recording.mcap").open("rb") as f:
        js = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/r1/pose"])]
    poses = msgs["/r1/pose"]
    assert len(poses) == len(js) == N_SCANS
    for ros, j in zip(poses, js, strict=True):
        assert ros.header.frame_id == "map"
        stamp = ros.header.stamp.sec + ros.header.stamp.nanosec * 1e-9
        assert stamp == pytest.approx(j["timestamp"]["sec"] + j["timestamp"]["nsec"] * 1e-9)
        assert ros.pose.position.x == pytest.approx(j["pose"]["position"]["x"])
        assert ros.pose.orientation.z == pytest.approx(j["pose"]["orientation"]["z"])
    tf = [t.transforms[0] for t in msgs["/tf"] if t.transforms[0].child_frame_id == "r1/base_link"]
    assert [t.transform.translation.y for t in tf] == pytest.approx(
        [q.pose.position.y for q in poses]
    )

    (grid,) = msgs["/map"]
    info = grid.info
    assert (info.height, info.width) == occ.shape and info.resolution == pytest.approx(res)
    assert (info.origin.position.x, info.origin.position.y) == pytest.approx((ox, oy))
    assert np.array_equal(np.asarray(grid.data, dtype=np.int8).reshape(occ.shape), occ)


def test_without_ros2_no_file_is_written(tmp_path: Path) -> None:
    stats, _, _ = _record(tmp_path, ros2_on=False)
    assert stats.ros2_path is None and "ros2" not in stats.as_dict()
    assert not (tmp_path / "recording.ros2.mcap").exists()
    assert stats.messages["/r1/scan"] == math.ceil(N_SCANS / 5)


def test_a_scan_with_uneven_beams_is_left_out_and_counted(tmp_path: Path) -> None:
    a = np.linspace(-2.0, 2.0, BEAMS)
    a[100] += 1e-3
    stats, _, _ = _record(tmp_path, angles=a)
    assert "/r1/scan" not in stats.ros2_messages
    assert stats.ros2_uneven_scans == 2 * math.ceil(N_SCANS / 5)
    assert stats.ros2_messages["/r1/odom"] == N_SCANS
    assert stats.messages["/r1/scan"] == math.ceil(N_SCANS / 5)  # the JSON one keeps them


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(1, 1100),
    start=st.floats(-math.pi, 0.0),
    inc=st.floats(1e-4, 0.01),
    seed=st.integers(0, 2**32 - 1),
)
def test_any_even_scan_reads_back_as_written(n: int, start: float, inc: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    angles = start + inc * np.arange(n)
    ranges = rng.uniform(0.0, 6.0, n)
    ranges[rng.random(n) < 0.2] = np.nan
    scan = Scan(1.0, angles, ranges)
    msg = ros2.laser_scan(1.7e9 + 0.25, "r1", scan)
    assert msg is not None
    with tempfile.TemporaryDirectory() as d:
        f = ros2.Ros2File(Path(d) / "x.mcap")
        f.write(ros2.LASER_SCAN, "/r1/scan", 1.7e9 + 0.25, msg)
        f.close()
        ((_, _, s),) = read_ros2_messages(Path(d) / "x.mcap")
    assert (s.header.stamp.sec, s.header.stamp.nanosec) == (1_700_000_000, 250_000_000)
    assert s.angle_min == pytest.approx(start, abs=1e-6)
    assert s.angle_max == pytest.approx(angles[-1], abs=1e-6)
    if n > 1:
        assert s.angle_increment == pytest.approx(inc, rel=1e-5)
    got = np.asarray(s.ranges, dtype=np.float64)
    assert np.array_equal(np.isnan(got), np.isnan(ranges))
    ok = ~np.isnan(ranges)
    assert np.array_equal(got[ok], ranges[ok].astype(np.float32))


def test_each_definition_names_every_type_it_needs_once() -> None:
    for t in ros2.TYPES:
        text = ros2.msgdef(t)
        names = [ln[5:] for ln in text.splitlines() if ln.startswith("MSG: ")]
        assert len(names) == len(set(names)) and t not in names
        assert "std_msgs/msg/Header" in names and "builtin_interfaces/msg/Time" in names
    assert "geometry_msgs/msg/Quaternion" in ros2.msgdef(ros2.ODOMETRY)
