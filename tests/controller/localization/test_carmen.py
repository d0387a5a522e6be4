"""CARMEN log reading: FLASER and ROBOTLASER1 lines round-trip, sensor limits, bad lines, the
laser's mounting on the robot, and SLAM with a laser mounted ahead of the base."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.localization.carmen import (
    Message,
    format_robotlaser1,
    laser_offset,
    read_log,
)
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, office

poses = st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-3.14, 3.14)).map(
    lambda p: np.array(p)
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    n=st.integers(1, 400),
    start=st.floats(-3.2, 0.0),
    res=st.floats(0.001, 0.05),
    robot=poses,
    mount=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
    seed=st.integers(0, 1000),
    t=st.floats(1e8, 2e9),
)
def test_robotlaser1_round_trip(
    tmp_path: Path,
    n: int,
    start: float,
    res: float,
    robot: np.ndarray,
    mount: tuple[float, float, float],
    seed: int,
    t: float,
) -> None:
    rng = np.random.default_rng(seed)
    ranges = np.round(rng.uniform(0.05, 40.0, n), 3)
    ranges[rng.random(n) < 0.1] = 81.91  # no return
    laser = compose(robot, np.array(mount))
    stamp = f"{t:.6f}"
    p = tmp_path / "rl.clf"
    p.write_text(
        "# header\nODOM 0 0 0 0 0 0 1 nohost 1\n"
        + format_robotlaser1(stamp, start, res, ranges, laser, robot)
        + "\n"
    )
    (rec,) = list(read_log(p, no_return=81.9))
    assert rec.message is Message.ROBOTLASER1 and rec.stamp == stamp
    assert np.allclose(rec.odom, robot, atol=2e-6)
    assert np.allclose(rec.laser_offset, mount, atol=1e-5)
    s = rec.scan
    assert s.angles.size == n
    assert s.angles[0] == pytest.approx(start, abs=1e-6)
    assert np.allclose(np.diff(s.angles), res, atol=1e-6)
    hit = ranges < 81.9
    assert np.array_equal(np.isfinite(s.ranges), hit)
    assert np.allclose(s.ranges[hit], ranges[hit])
    # The robot's own sensor: 5.6 m and 240° at most.
    (cut,) = list(read_log(p, no_return=81.9, max_range=5.6, fov=np.radians(240)))
    assert np.all(np.abs(cut.scan.angles) <= np.radians(120) + 1e-9)
    assert not np.any(cut.scan.ranges > 5.6)


def test_flaser_and_robotlaser1_in_one_log_and_bad_lines(tmp_path: Path) -> None:
    ranges = " ".join(["1.5"] * 179 + ["81.83"])
    lines = [
        f"FLASER 180 {ranges} 1 2 0.5 1.0 2.0 0.5 100.000001 nohost 100.0",
        format_robotlaser1("100.2", -1.5620, np.radians(1.0), [2.0] * 180, [0.22, 0, 0], [0, 0, 0]),
    ]
    p = tmp_path / "mixed.clf.gz"
    with gzip.open(p, "wt") as f:
        f.write("\n".join(lines) + "\n")
    a, b = list(read_log(p))
    assert a.message is Message.FLASER and a.laser_offset.tolist() == [0.0, 0.0, 0.0]
    assert b.message is Message.ROBOTLASER1 and b.scan.angles[0] == pytest.approx(-1.562)
    assert b.laser_offset == pytest.approx([0.22, 0.0, 0.0])
    (short,) = list(read_log(p, limit=1))
    assert short.stamp == "100.000001"
    bad = tmp_path / "bad.clf"
    bad.write_text("ROBOTLASER1 0 -1.57 3.14 0.0174 81.9 0.01 0 180 1.0 2.0\n")
    with pytest.raises(ValueError, match=r"bad\.clf:1: ROBOTLASER1 line with 180 readings"):
        list(read_log(bad))
    with pytest.raises(ValueError, match="fov"):
        list(read_log(p, fov=0.0))


def test_laser_offset_must_be_fixed(tmp_path: Path) -> None:
    lines = [
        format_robotlaser1(f"{k}.0", -1.57, 0.0174, [2.0] * 10, compose(o, [0.22, 0, 0]), o)
        for k, o in enumerate([np.zeros(3), np.array([1.0, 2.0, 1.0])])
    ]
    p = tmp_path / "a.clf"
    p.write_text("\n".join(lines) + "\n")
    assert laser_offset(list(read_log(p))) == pytest.approx([0.22, 0, 0], abs=1e-5)
    lines.append(format_robotlaser1("9.0", -1.57, 0.0174, [2.0] * 10, [5, 5, 0], [0, 0, 0]))
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"scan 9\.0"):
        laser_offset(list(read_log(p)))
    assert laser_offset([]).tolist() == [0.0, 0.0, 0.0]


def test_slam_with_a_laser_ahead_of_the_base(tmp_path: Path) -> None:
    # The robot turns a full circle on the spot; its laser, 0.3 m ahead, sweeps a circle of
    # 0.3 m radius.  Read from ROBOTLASER1 lines, the mounting is known and SLAM reports the
    # base (standing still); taking the laser for the base puts the base on that circle.
    world = office()
    th = np.radians(np.arange(0.0, 361.0, 3.0))
    truth = np.column_stack((np.full_like(th, 3.0), np.full_like(th, 2.0), th))
    truth[:, 2] = (truth[:, 2] + np.pi) % (2 * np.pi) - np.pi
    mount = np.array([0.3, 0.0, 0.0])
    rng = np.random.default_rng(1)
    lines = []
    for k, p in enumerate(truth):
        r = cast(world, compose(p, mount), noise=0.01, rng=rng).ranges
        r = np.where(np.isnan(r), 81.91, r)
        lines.append(
            format_robotlaser1(f"{k * 0.1:.6f}", -np.pi / 2, np.pi / 179, r, compose(p, mount), p)
        )
    log = tmp_path / "m.clf"
    log.write_text("\n".join(lines) + "\n")
    recs = list(read_log(log, max_range=5.6))
    off = laser_offset(recs)
    assert off == pytest.approx(mount, abs=1e-5)
    errors = []
    for used in (off, np.zeros(3)):
        slam = Slam(SlamConfig(sensor_offset=(float(used[0]), float(used[1]), float(used[2]))))
        for r in recs:
            slam.add(r.scan, r.odom)
        slam.finish()
        est = slam.trajectory()
        assert est[0] == pytest.approx([0, 0, 0], abs=1e-9)  # the map's frame: the base's start
        tr = between(truth[0], truth)
        errors.append(float(np.hypot(*(est[:, :2] - tr[:, :2]).T).mean()))
    with_mount, without = errors
    assert with_mount < 0.2 and with_mount < without / 2
