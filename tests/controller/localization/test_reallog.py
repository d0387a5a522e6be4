"""CARMEN reading, and SLAM on the first 500 scans of the real Intel log (skips without ../shared)."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from controller.eval.slam_metric import Relations, evaluate, read_relations
from controller.localization.carmen import read_log
from controller.localization.slam import Slam


def test_reader_on_a_hand_written_log(tmp_path: Path) -> None:
    ranges = " ".join(["1.5"] * 178 + ["81.83", "2.0"])
    lines = [
        "# a comment",
        "ODOM 0 0 0 0 0 0 1.0 nohost 1.0",
        f"FLASER 180 {ranges} 1.0 2.0 0.5 1.0 2.0 0.5 976052857.337284 nohost 976052857.3",
        "PARAM robot_front_laser_max 81.9",
    ]
    p = tmp_path / "x.clf.gz"
    with gzip.open(p, "wt") as f:
        f.write("\n".join(lines) + "\n")
    (rec,) = list(read_log(p))
    assert rec.stamp == "976052857.337284"
    assert rec.odom.tolist() == [1.0, 2.0, 0.5]
    s = rec.scan
    assert s.angles[0] == pytest.approx(-np.pi / 2) and s.angles[1] - s.angles[0] == pytest.approx(
        np.pi / 180
    )
    assert np.isnan(s.ranges[178]) and s.ranges[179] == 2.0  # 81.83 is "no return"
    assert s.valid.sum() == 179
    (short,) = list(read_log(p, max_range=1.0))
    assert short.scan.valid.sum() == 0  # URG-04LX emulation drops everything beyond the range
    with pytest.raises(ValueError, match="max_range"):
        list(read_log(p, max_range=0.0))


def test_slam_on_first_intel_scans(shared_dir: Path) -> None:
    data = shared_dir / "data" / "slam"
    records = list(read_log(data / "intel.clf.gz", limit=500))
    assert len(records) == 500 and all(r.scan.ranges.size == 180 for r in records)
    slam = Slam()
    for r in records:
        slam.add(r.scan, r.odom)
    slam.finish()
    traj = slam.trajectory()
    rel = read_relations(data / "intel.relations")
    have = {r.stamp for r in records}
    keep = [
        i for i, (a, b) in enumerate(zip(rel.t1, rel.t2, strict=True)) if a in have and b in have
    ]
    assert len(keep) >= 30  # the first 300 scans hold only 4 relations
    sub = Relations([rel.t1[i] for i in keep], [rel.t2[i] for i in keep], rel.delta[keep])
    ours = evaluate({r.stamp: p for r, p in zip(records, traj, strict=True)}, sub)
    odom = evaluate({r.stamp: r.odom for r in records}, sub)
    # The early relations are short hops where Intel's odometry is good in translation; its
    # heading is what drifts, and what scan matching fixes.
    assert ours.trans_mean < 0.03
    assert ours.trans_std < odom.trans_std / 2
    assert ours.rot_mean_deg < odom.rot_mean_deg / 2


def test_clinic_log_is_read_as_robotlaser1(shared_dir: Path) -> None:
    data = shared_dir / "data" / "slam"
    log = data / "fr-clinic.clf.gz"
    if not log.exists():
        pytest.skip(f"{log} not found")
    from controller.localization.carmen import Message, laser_offset

    records = list(read_log(log, limit=200))
    assert len(records) == 200 and all(r.message is Message.ROBOTLASER1 for r in records)
    # The interlaced scanner: 181 beams from -90°, or 180 from -89.25/-89.5/-89.75°.
    starts = {round(float(np.degrees(r.scan.angles[0])), 2) for r in records}
    assert starts == {-90.0, -89.75, -89.5, -89.25}
    assert {r.scan.angles.size for r in records} == {180, 181}
    assert laser_offset(records) == pytest.approx([0.22, 0.0, 0.0], abs=1e-6)
