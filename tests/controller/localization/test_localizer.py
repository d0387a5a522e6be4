"""Tests known-map localization: tracking from a known start, global relocalization, confidence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.localization.localizer import Localizer
from controller.localization.occupancy import OccupancyGrid, save_map
from controller.localization.se2 import wrap
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry

WORLD = loop_world()
TRUTH = loop_path(laps=0.6, step=0.1)


@pytest.fixture(scope="module")
def grid() -> OccupancyGrid:
    poses = TRUTH[::10]
    pts = [cast(WORLD, p, n_beams=720, fov=2 * np.pi, max_range=8.0).points() for p in poses]
    return OccupancyGrid.from_scans(poses, pts, 0.05)


def test_tracking_beats_odometry(grid: OccupancyGrid) -> None:
    rng = np.random.default_rng(5)
    odom = noisy_odometry(TRUTH, 0.03, 0.02, rng, rot_bias=0.02)
    loc = Localizer(grid, TRUTH[0])
    err, conf = [], []
    for p, o in zip(TRUTH, odom, strict=True):
        pose, c = loc.update(cast(WORLD, p, noise=0.01, rng=rng), o)
        err.append(np.hypot(*(pose[:2] - p[:2])))
        conf.append(c)
    err_a = np.array(err)
    odo = np.hypot(*(odom[:, :2] - TRUTH[:, :2]).T)
    assert np.sqrt(np.mean(err_a**2)) < 0.05 < odo.mean()
    assert min(conf) > 0.5 and not loc.lost


def test_relocalize_finds_the_robot(grid: OccupancyGrid) -> None:
    true = TRUTH[95]  # near a corner: a mid-corridor pose is ambiguous within 5.6 m
    loc = Localizer(grid, [7.0, 8.0, 2.0])  # told the wrong place
    scan = cast(WORLD, true, noise=0.01, rng=np.random.default_rng(2))
    assert loc.score(scan, loc.pose) < 0.3
    pose, conf = loc.relocalize(scan)
    assert np.hypot(*(pose[:2] - true[:2])) < 0.1
    assert abs(float(wrap(pose[2] - true[2]))) < np.radians(3.0)
    assert conf > 0.6


def test_lost_after_kidnapping(grid: OccupancyGrid) -> None:
    loc = Localizer(grid, TRUTH[0])
    kidnapped = np.array([11.0, 5.0, 1.0])
    for _ in range(6):
        _, conf = loc.update(cast(WORLD, kidnapped), TRUTH[0])
    assert loc.lost and conf < 0.3
    pose, conf = loc.relocalize(cast(WORLD, kidnapped))
    assert np.hypot(*(pose[:2] - kidnapped[:2])) < 0.1 and conf > 0.6
    assert not loc.lost


def test_ros_grid_input_and_arguments(grid: OccupancyGrid, tmp_path: Path) -> None:
    ros = grid.to_ros()
    loc = Localizer(ros, TRUTH[0], resolution=grid.resolution, origin=grid.origin)
    assert loc.score(cast(WORLD, TRUTH[0]), TRUTH[0]) > 0.6
    save_map(tmp_path / "m.yaml", grid)
    from_file = Localizer.from_map_file(tmp_path / "m.yaml", TRUTH[0])
    scan = cast(WORLD, TRUTH[3])
    assert from_file.score(scan, TRUTH[3]) == pytest.approx(loc.score(scan, TRUTH[3]))
    assert from_file.score(scan, TRUTH[3]) > from_file.score(scan, TRUTH[3] + [0.2, 0.1, 0.05])
    with pytest.raises(ValueError, match="resolution and origin"):
        Localizer(ros, TRUTH[0])


def test_fast_path_tracks_as_well_as_searching_every_scan(grid: OccupancyGrid) -> None:
    from controller.localization.localizer import LocalizerConfig

    rng = np.random.default_rng(7)
    odom = noisy_odometry(TRUTH, 0.03, 0.02, rng, rot_bias=0.02)
    scans = [cast(WORLD, p, noise=0.01, rng=rng) for p in TRUTH]
    errs = {}
    for ratio in (0.0, 0.92):
        loc = Localizer(grid, TRUTH[0], config=LocalizerConfig(fast_ratio=ratio))
        e = [
            np.hypot(*(loc.update(s, o)[0][:2] - p[:2]))
            for s, o, p in zip(scans, odom, TRUTH, strict=True)
        ]
        errs[ratio] = float(np.sqrt(np.mean(np.square(e))))
        if ratio == 0.0:
            assert loc.fast_updates == 0 and loc.searched_updates == len(TRUTH)
        else:
            # Most updates skip the search, and tracking is no worse for it.
            assert loc.fast_updates > len(TRUTH) // 2
    assert errs[0.92] < 0.05 and errs[0.92] <= errs[0.0] + 0.01


def test_fast_path_falls_back_to_the_search_when_odometry_jumps(grid: OccupancyGrid) -> None:
    loc = Localizer(grid, TRUTH[0])
    for p in TRUTH[:20]:
        loc.update(cast(WORLD, p), p)
    searched = loc.searched_updates
    # The robot slid 12 cm sideways that odometry did not see (a bump): the refinement from
    # the prediction cannot get there within its 5 cm, so the search must run.
    th = TRUTH[20][2]
    true = TRUTH[20] + np.array([-0.12 * np.sin(th), 0.12 * np.cos(th), 0.0])
    pose, conf = loc.update(cast(WORLD, true), TRUTH[20])
    assert loc.searched_updates == searched + 1
    assert np.hypot(*(pose[:2] - true[:2])) < 0.05 and conf > 0.5
