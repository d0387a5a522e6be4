"""The Freiburg metric on hand-made and synthetic relation sets: tolerant stamp matching,
the breakdown by minute and gap, the picture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.eval.slam_metric import Relations, analyse, evaluate, read_poses, read_relations
from controller.eval.slam_picture import render_errors
from controller.localization.se2 import between, compose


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


def _trajectory(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = np.column_stack((rng.uniform(0.0, 0.3, n), np.zeros(n), rng.normal(0.0, 0.2, n)))
    out = np.zeros((n, 3))
    for k in range(1, n):
        out[k] = compose(out[k - 1], steps[k])
    return out


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(5, 40),
    seed=st.integers(0, 10_000),
    t0=st.floats(1e8, 2e9),
    jitter=st.lists(st.floats(-0.95, 0.95), min_size=80, max_size=80),
    tol_ms=st.sampled_from([0.1, 1.0, 5.0]),
)
def test_matching_is_invariant_to_stamp_rounding_within_the_tolerance(
    n: int, seed: int, t0: float, jitter: list[float], tol_ms: float
) -> None:
    tol = tol_ms * 1e-3
    truth = _trajectory(n, seed)
    # Scans 50 ms apart, stamps written to 6 decimals as logs do.
    stamps = [f"{t0 + 0.05 * k:.6f}" for k in range(n)]
    poses = {s: p for s, p in zip(stamps, truth + 0.01 * np.arange(n)[:, None], strict=True)}
    pairs = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))][:40]
    delta = np.array([between(truth[i], truth[j]) for i, j in pairs])
    exact = Relations([stamps[i] for i, _ in pairs], [stamps[j] for _, j in pairs], delta)
    # The same relations with every stamp moved by less than the tolerance (rounded, jittered).
    moved = Relations(
        [f"{float(stamps[i]) + jitter[2 * k] * tol:.7f}" for k, (i, _) in enumerate(pairs)],
        [f"{float(stamps[j]) + jitter[2 * k + 1] * tol:.7f}" for k, (_, j) in enumerate(pairs)],
        delta,
    )
    a, b = analyse(poses, exact, tol), analyse(poses, moved, tol)
    assert np.allclose(a.trans, b.trans) and np.allclose(a.rot, b.rot)
    assert a.metric == b.metric
    # Rounding to 5 decimals (10 µs) is within every tolerance tried.
    five = Relations(
        [f"{float(s):.5f}" for s in exact.t1], [f"{float(s):.5f}" for s in exact.t2], delta
    )
    assert analyse(poses, five, tol).metric == a.metric
    # One stamp moved beyond the tolerance (but far from the next scan) is named.
    far = f"{float(stamps[pairs[0][1]]) + 3 * tol:.7f}"
    bad = Relations(exact.t1, [far, *exact.t2[1:]], delta)
    with pytest.raises(KeyError, match=far.replace(".", r"\.")):
        analyse(poses, bad, tol)


def test_breakdown_by_minute_and_gap_shows_where_the_map_bent() -> None:
    # 10 minutes at 1 Hz; relations every 5 s over a 2 s gap and every 50 s over a 200 s gap.
    n = 600
    truth = _trajectory(n, 3)
    est = truth.copy()
    # The first two minutes are misplaced against the rest: 0.5 m off and turned.
    est[:120] = compose(np.array([0.5, 0.0, 0.05]), truth[:120])
    stamps = [f"{1000.0 + k:.6f}" for k in range(n)]
    pairs = [(i, i + 2) for i in range(0, n - 2, 5)] + [(i, i + 200) for i in range(0, n - 200, 50)]
    rel = Relations(
        [stamps[i] for i, _ in pairs],
        [stamps[j] for _, j in pairs],
        np.array([between(truth[i], truth[j]) for i, j in pairs]),
    )
    a = analyse(dict(zip(stamps, est, strict=True)), rel)
    by_min = {int(b.lo // 60): b for b in a.by_minute}
    assert sorted(by_min) == list(range(10))
    assert sum(b.count for b in a.by_minute) == len(pairs)
    # Short hops inside the bent part are rigid: only relations that cross 120 s see the bend.
    assert all(by_min[k].trans_mean == pytest.approx(0.0, abs=1e-9) for k in range(2, 10))
    assert by_min[0].trans_mean > 0.02 and by_min[1].trans_mean > 0.02
    gaps = {b.lo: b for b in a.by_gap}
    assert gaps[1.0].count == len(range(0, n - 2, 5)) and gaps[100.0].count == 8
    assert gaps[1.0].trans_mean < 0.05 < gaps[100.0].trans_mean
    d = a.as_dict(rel, worst=3)
    assert [w["gap_s"] for w in d["worst"]] == [200.0] * 3
    assert d["by_gap"][-1]["to_s"] == 300.0 and json.dumps(d)


def test_picture_of_the_worst_relations(tmp_path: Path) -> None:
    truth = _trajectory(50, 1)
    stamps = [f"{k:.6f}" for k in range(50)]
    rel = Relations(
        stamps[:-5], stamps[5:], np.array([between(truth[i], truth[i + 5]) for i in range(45)])
    )
    est = truth + np.linspace(0, 0.3, 50)[:, None] * np.array([1.0, 0.0, 0.0])
    a = analyse(dict(zip(stamps, est, strict=True)), rel)
    occ = (np.zeros((40, 60), dtype=np.int8), 0.1, (-1.0, -2.0, 0.0))
    out = render_errors(tmp_path / "e.png", est, a, worst=5, occupancy=occ)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
