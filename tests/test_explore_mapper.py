"""The mapping robot's hand-over from live SLAM to the final, optimised map."""

from __future__ import annotations

import numpy as np

from controller.explore import SurveyMapper
from controller.localization.se2 import between, compose
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry


def test_correction_carries_the_live_pose_into_the_final_map() -> None:
    world = loop_world()
    truth = loop_path(laps=1.15, step=0.1)  # past the start: a loop to close
    rng = np.random.default_rng(11)
    odom = noisy_odometry(truth, 0.03, 0.02, rng, rot_bias=0.03)
    dock = truth[0]
    mapper = SurveyMapper(tuple(dock), extent_m=30.0)
    live = None
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        scan = cast(world, p, n_beams=360, fov=2 * np.pi, max_range=8.0, t=0.1 * k)
        live, _ = mapper.update(scan, between(odom[0], o))
    assert live is not None
    mapper.final_map()
    final_last = mapper.trajectory()[-1]
    corrected = compose(mapper.correction, live)
    # The correction is exactly what the final optimisation did at the latest scan ...
    assert np.allclose(corrected[:2], final_last[:2], atol=1e-6)
    # ... and the corrected pose is no further from the truth than the live one was.
    err_live = float(np.hypot(*(live[:2] - truth[-1][:2])))
    err_corr = float(np.hypot(*(corrected[:2] - truth[-1][:2])))
    assert err_corr <= err_live + 0.01, (err_live, err_corr)
