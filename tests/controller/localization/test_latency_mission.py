"""A survey mission on virtual time with a real-time run's latencies injected keeps its
localization: the scans' stamps 150-200 ms late against the odometry, matches answered up to
200 ms late (docs/benchmarks.md §7)."""

from __future__ import annotations

from pathlib import Path

from controller.eval.latency_protocol import run_latency_mission
from controller.fleet.latency import LatencyInjection
from tests.support.harness import write_small_world


def test_late_scans_and_late_answers_keep_the_pose_within_5_cm(tmp_path: Path) -> None:
    # The hall with its cabinet: without it the hall looks the same turned half round, and
    # a lost robot's global search may take the twin (that is relocalization, not latency).
    world = write_small_world(tmp_path, cabinet=True)
    injection = LatencyInjection(
        scan_delay_s=0.15, scan_jitter_s=0.05, match_delay_s=0.05, match_jitter_s=0.15, seed=4
    )
    out = run_latency_mission(world, injection, robots=2, max_s=600.0)
    assert out["status"] == "done"
    for name, r in out["robots"].items():
        assert r["samples"] > 50, name
        assert r["rmse_m"] is not None and r["rmse_m"] <= 0.05, (name, r)
        # Without the learnt lag the present heading is off by the turn rate times 150 ms
        # in every turn (measured: 11 degrees RMS with 200 ms), and the robots get lost.
        assert r["heading_rmse_deg"] is not None and r["heading_rmse_deg"] <= 6.0, (name, r)
        # The least injected delay is what the minimum-delay sync cannot see.
        assert r["scan_lag_s"] is not None and abs(r["scan_lag_s"] - 0.15) <= 0.02, (name, r)
