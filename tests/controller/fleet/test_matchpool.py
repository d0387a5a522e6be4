"""Tracking matches in worker processes give the in-process poses, survive a killed worker and
die with their parent; virtual time keeps the synchronous path."""

from __future__ import annotations

import asyncio
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from controller.fleet.matchpool import MAP_ATTRS, MatchPool, accepts, loc_state, shared_pool
from controller.fleet.options import FleetOptions
from controller.fleet.pose import PoseTracker
from controller.fleet.relocalize import LocalizerAdapter
from controller.fleet.unit import RobotUnit
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer
from controller.localization.occupancy import OccupancyGrid
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry
from controller.runtime.clock import run_virtual
from oi.odometry import Pose2D

_ROOT = Path(__file__).resolve().parents[3]
WORLD = loop_world()
TRUTH = loop_path(laps=0.3, step=0.1)


@pytest.fixture(scope="module")
def grid() -> OccupancyGrid:
    poses = TRUTH[::8]
    pts = [cast(WORLD, p, n_beams=360, fov=2 * np.pi, max_range=8.0).points() for p in poses]
    return OccupancyGrid.from_scans(poses, pts, 0.05)


def _run(seed: int, n: int, kidnap_at: int | None = None) -> list[tuple[Scan, np.ndarray]]:
    """Scans and odometry along the loop; from ``kidnap_at`` on the robot is elsewhere (the
    localizer gets lost and its adapter searches the map)."""
    rng = np.random.default_rng(seed)
    truth = TRUTH[:n]
    odom = noisy_odometry(truth, 0.03, 0.02, rng, rot_bias=0.02)
    out = []
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        where = np.array([11.0, 5.0, 1.0]) if kidnap_at is not None and k >= kidnap_at else p
        out.append((cast(WORLD, where, noise=0.01, rng=rng, t=0.4 * k), o))
    return out


def _adapter(grid: OccupancyGrid) -> tuple[LocalizerAdapter, PoseTracker]:
    tracker = PoseTracker(Pose2D(*TRUTH[0]), 0.1, 0.1, "r")
    return LocalizerAdapter(Localizer(grid, TRUTH[0]), tracker, 1.0), tracker


def _state(a: LocalizerAdapter) -> dict[str, Any]:
    s = {k: v for k, v in vars(a).items() if k not in ("loc", "tracker")}
    return {**s, **loc_state(a.loc)}


def _same(x: dict[str, Any], y: dict[str, Any]) -> None:
    assert x.keys() == y.keys()
    for k in x:
        np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=k)


def test_the_worker_gives_the_in_process_poses(grid: OccupancyGrid) -> None:
    steps = _run(1, 40, kidnap_at=28)
    here, here_t = _adapter(grid)
    there, there_t = _adapter(grid)

    async def main() -> list[tuple[np.ndarray, float]]:
        pool = MatchPool(1)
        try:
            out = []
            for scan, od in steps:
                reply = await pool.update(there_t.key, there, scan, od)
                out.append((reply.pose, reply.confidence))
            assert pool.stats.maps_sent == 1 and pool.stats.attaches == 1
            return out
        finally:
            pool.close()

    remote = asyncio.run(main())
    local = [here.update(scan, od) for scan, od in steps]
    for (p1, c1), (p2, c2) in zip(local, remote, strict=True):
        np.testing.assert_array_equal(p1, p2)
        assert c1 == c2
    _same(_state(here), _state(there))  # the controller's mirror is what a local run left
    assert here_t.stats.relocalized > 0  # the kidnapping made the adapter search the map
    assert there_t.stats.relocalized == here_t.stats.relocalized
    assert there_t.stats.low_confidence == here_t.stats.low_confidence


def test_robots_stick_to_balanced_workers_and_a_map_goes_once_per_worker(
    grid: OccupancyGrid,
) -> None:
    steps = _run(2, 6)

    async def main() -> None:
        pool = MatchPool(2)
        try:
            robots = [_adapter(grid) for _ in range(5)]
            for scan, od in steps:
                await asyncio.gather(*(pool.update(t.key, a, scan, od) for a, t in robots))
            where = [pool.worker_of(t.key) for _, t in robots]
            assert None not in where
            assert sorted(w for w in where if w is not None) == [0, 0, 0, 1, 1]
            assert pool.stats.maps_sent == 2  # one map, two workers
            assert pool.stats.attaches == 5 and pool.stats.updates == 5 * len(steps)
            # A new localizer for one robot (a relocalization): its state goes again, to the
            # same worker, without the map.
            _, t = robots[0]
            fresh = LocalizerAdapter(Localizer(grid, TRUTH[3]), t)
            await pool.update(t.key, fresh, *steps[-1])
            assert pool.worker_of(t.key) == where[0]
            assert pool.stats.attaches == 6 and pool.stats.maps_sent == 2
        finally:
            pool.close()

    asyncio.run(main())


def test_a_killed_worker_is_restarted_with_its_robots_state(grid: OccupancyGrid) -> None:
    steps = _run(3, 16)
    here, _ = _adapter(grid)
    there, there_t = _adapter(grid)

    async def main() -> list[np.ndarray]:
        pool = MatchPool(1)
        try:
            out = []
            for k, (scan, od) in enumerate(steps):
                if k == 8:
                    (pid,) = pool.pids()
                    os.kill(pid, signal.SIGKILL)
                    await asyncio.sleep(0.2)  # the pool sees its pipe close
                out.append((await pool.update(there_t.key, there, scan, od)).pose)
            assert pool.stats.restarts == 1 and pool.pids() != [pid]
            await asyncio.sleep(0.5)  # the death report waits for the exit code off the loop
            return out
        finally:
            pool.close()

    with capture_logs() as logs:
        remote = asyncio.run(main())
    events = {e["event"]: e for e in logs}
    assert events["match_worker_died"]["robots"] == [there_t.key]
    assert events["match_worker_died"]["exitcode"] == -signal.SIGKILL
    assert events["match_worker_restarted"]["robots"] == [there_t.key]
    local = [here.update(scan, od)[0] for scan, od in steps]
    for p1, p2 in zip(local, remote, strict=True):
        np.testing.assert_array_equal(p1, p2)


def test_a_tracker_matches_every_scan_on_its_thread_while_its_worker_restarts(
    grid: OccupancyGrid,
) -> None:
    steps = _run(5, 14)
    here, _ = _adapter(grid)

    async def main() -> PoseTracker:
        pool = MatchPool(1)
        tracker = PoseTracker(Pose2D(*TRUTH[0]), 0.1, 0.1, "r")
        tracker.matcher = LocalizerAdapter(Localizer(grid, TRUTH[0]), tracker, 1.0)
        try:
            assert not pool.ready(tracker.key)  # the first one starts the worker ...
            for k, (scan, od) in enumerate(steps):
                if k == 3:
                    await pool.warm_up()  # ... the next ones find it up
                if k == 8:
                    os.kill(pool.pids()[0], signal.SIGKILL)
                    await asyncio.sleep(0.2)
                await tracker.match(scan, Pose2D(*od), scan.t, None, pool.offload_for(tracker))
            return tracker
        finally:
            pool.close()

    tracker = asyncio.run(main())
    local = None
    for scan, od in steps:
        local = here.update(scan, od)
    assert local is not None
    assert tracker.stats.matched == len(steps)  # no scan lost to the start or the restart
    assert 0 < tracker.stats.in_workers < len(steps)
    np.testing.assert_array_equal(tracker.trace[-1][1:4], local[0])
    _same(_state(here), _state(tracker.matcher))


def test_the_tracker_matches_in_the_pool_and_keeps_other_matchers_on_its_thread(
    grid: OccupancyGrid,
) -> None:
    class Other:
        def update(self, scan: Scan, odom: np.ndarray) -> tuple[np.ndarray, float]:
            return np.asarray(odom, dtype=np.float64), 0.9

    steps = _run(4, 3)

    async def main() -> None:
        pool = shared_pool(1)
        assert shared_pool(1) is pool
        tracker = PoseTracker(Pose2D(*TRUTH[0]), 0.1, 0.1, "r")
        tracker.matcher = LocalizerAdapter(Localizer(grid, TRUTH[0]), tracker)
        await pool.warm_up()
        for scan, od in steps:
            await tracker.match(scan, Pose2D(*od), scan.t, None, pool.offload_for(tracker))
        assert tracker.stats.in_workers == len(steps) == tracker.stats.matched
        tracker.matcher = Other()
        assert not accepts(tracker.matcher)
        await tracker.match(
            steps[0][0], Pose2D(1.0, 2.0, 0.5), 0.0, None, pool.offload_for(tracker)
        )
        assert tracker.stats.in_workers == len(steps) and tracker.stats.matched == len(steps) + 1
        assert tracker.pose(Pose2D(1.0, 2.0, 0.5)) == Pose2D(1.0, 2.0, 0.5)
        pool.close()

    asyncio.run(main())


def test_virtual_time_and_the_thread_option_keep_the_in_process_path() -> None:
    def unit(processes: int) -> Any:
        options = FleetOptions(localization_processes=processes)
        return SimpleNamespace(fleet=SimpleNamespace(options=options))

    async def pick(processes: int) -> object:
        return RobotUnit._match_pool(unit(processes))

    assert run_virtual(pick(2)) is None  # an experiment's seed gives the numbers it gave
    assert asyncio.run(pick(0)) is None
    with pytest.raises(ValueError, match="localization_processes"):
        FleetOptions(localization_processes=-1)


def test_the_map_part_is_what_a_localizer_derives_from_its_map(grid: OccupancyGrid) -> None:
    loc = Localizer(grid, TRUTH[0])
    assert set(vars(loc)) >= MAP_ATTRS
    # The rest is the tracking state a reply carries: small, whatever the map's size.
    assert len(pickle.dumps(loc_state(loc))) < 2048 < len(pickle.dumps(loc))


def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    code = (
        "import asyncio, sys, time\n"
        "from controller.fleet.matchpool import MatchPool\n"
        "async def main():\n"
        "    pool = MatchPool(2)\n"
        "    await pool.warm_up()\n"
        "    print(*pool.pids(), flush=True)\n"
        "    time.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=_ROOT
    )
    try:
        assert proc.stdout is not None
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
    finally:
        proc.send_signal(signal.SIGKILL)  # no atexit, no close: a crash
        proc.wait()
    deadline = time.monotonic() + 10.0
    alive = pids
    while alive and time.monotonic() < deadline:
        alive = [p for p in pids if _alive(p)]
        time.sleep(0.05)
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert not alive, "a match worker outlived its killed parent"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_the_config_chooses_processes_or_threads() -> None:
    from controller.app.service import _options_of
    from controller.runtime.config import ConfigError, parse_config

    doc: dict[str, Any] = {
        "fleet": {"name": "f1"},
        "robots": [{"name": "r1", "oi": "socket://127.0.0.1:1", "dock": [0, 0, 0]}],
    }
    assert _options_of(parse_config(doc)).localization_processes == 2
    doc["fleet"]["localization_processes"] = 0  # the thread path
    assert _options_of(parse_config(doc)).localization_processes == 0
    for bad in (-1, 1.5, True, "2", 65):
        doc["fleet"]["localization_processes"] = bad
        with pytest.raises(ConfigError, match=r"fleet\.localization_processes"):
            parse_config(doc)
