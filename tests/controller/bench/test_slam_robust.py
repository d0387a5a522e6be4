"""The robustness protocol's perturbations: odometry noise that triples the model's std, and
the table."""

from __future__ import annotations

import numpy as np

from controller.bench.slam_robust import Variant, noisy_odometry, table
from controller.lidar.scan import Scan
from controller.localization.carmen import LaserRecord
from controller.localization.se2 import between
from controller.localization.slam import OdometryNoise


def _records(n: int) -> list[LaserRecord]:
    scan = Scan(t=0.0, angles=np.zeros(1), ranges=np.ones(1))
    # Straight ahead, 0.1 m per scan.
    odom = np.column_stack((0.1 * np.arange(n), np.zeros(n), np.zeros(n)))
    return [LaserRecord(f"{k}.0", scan, odom[k], np.zeros(3)) for k in range(n)]


def test_odometry_noise_is_sqrt8_times_the_model_per_increment() -> None:
    recs = _records(4000)
    same = noisy_odometry(recs, 1.0, seed=0)
    assert all(np.allclose(a.odom, b.odom) for a, b in zip(same, recs, strict=True))
    noisy = noisy_odometry(recs, 3.0, seed=0)
    o = np.array([r.odom for r in noisy])
    inc = between(o[:-1], o[1:])
    m = OdometryNoise()
    assert abs(np.std(inc[:, 1]) / (np.sqrt(8) * m.trans_per_m * 0.1) - 1) < 0.1
    assert abs(np.std(inc[:, 2]) / (np.sqrt(8) * m.rot_per_m * 0.1) - 1) < 0.1
    assert [r.stamp for r in noisy] == [r.stamp for r in recs]
    assert noisy_odometry(recs, 3.0, seed=0)[-1].odom.tolist() == o[-1].tolist()  # seeded


def test_table_marks_missing_runs() -> None:
    run = {"ours": {"trans_mean_m": 0.05, "rot_mean_deg": 0.5}, "speed_x_real_time_cpu": 20.0}
    md = table(
        {"x": {"plain": run, "urg": {"skipped": "no relations"}}}, [Variant.PLAIN, Variant.URG]
    )
    assert md.splitlines()[-1] == "| x | 0.050 m, 0.50°, 20× | — |"
