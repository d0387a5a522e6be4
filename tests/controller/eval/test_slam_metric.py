"""The Freiburg metric on a hand-made relation set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.eval.slam_metric import evaluate, read_poses, read_relations


def test_metric_on_hand_made_relations(tmp_path: Path) -> None:
    (tmp_path / "r.relations").write_text(
        "1.000000 2.000000 1.0 0.0 0 0 0 0.0\n2.000000 3.000000 0.0 1.0 0 0 0 1.5707963\n"
    )
    # Scan 2 is 0.1 m too far ahead; scan 3 is right relative to scan 2 but 0.2 rad over-turned.
    (tmp_path / "p.txt").write_text("1.000000 0 0 0\n2.000000 1.1 0 0\n3.0 1.1 1.0 1.7707963\n")
    m = evaluate(read_poses(tmp_path / "p.txt"), read_relations(tmp_path / "r.relations"))
    assert m.count == 2
    assert m.trans_mean == pytest.approx(0.05, abs=1e-6)
    assert m.trans_std == pytest.approx(0.05, abs=1e-6)
    assert m.rot_mean_deg == pytest.approx(np.degrees(0.1), abs=1e-4)
    assert m.rot_std_deg == pytest.approx(np.degrees(0.1), abs=1e-4)


def test_rotated_frames_and_missing_stamps(tmp_path: Path) -> None:
    # x1 rotated by 90°: the relation is in x1's frame, so "ahead" is +y in the world.
    (tmp_path / "r.relations").write_text("10.5 11.5 2.0 0.0 0 0 0 0.0\n")
    (tmp_path / "p.txt").write_text("10.5 5 5 1.5707963268\n11.5 5 7.3 1.5707963268\n")
    m = evaluate(read_poses(tmp_path / "p.txt"), read_relations(tmp_path / "r.relations"))
    assert m.trans_mean == pytest.approx(0.3, abs=1e-6)
    (tmp_path / "q.txt").write_text("10.5 0 0 0\n")
    with pytest.raises(KeyError, match=r"11\.5"):
        evaluate(read_poses(tmp_path / "q.txt"), read_relations(tmp_path / "r.relations"))
