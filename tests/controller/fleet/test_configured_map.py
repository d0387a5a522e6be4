"""With a configured map, then ``clean``, in virtual time on the small world, every robot is
relocalized on start and tracked by its localizer through the clean, and a robot that is not where
the fleet believes (1 m off its dock) is found before it is tasked."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.fleet.pose import PoseQuality
from controller.fleet.unit import POSE_KEY
from controller.mission.mission import Mission
from controller.runtime.clock import Clock
from tests.support.harness import map_from_world, run_fleet, write_small_world

_END_ERROR_M = 0.10  # pose error against the world's truth at the end of the clean
_FOUND_M = 0.05  # a relocalized robot against the truth before it is tasked
_OPTIONS = FleetOptions(survey_passes=1, seed=3, localization_workers=1)


async def _until(pred: Callable[[], bool], clock: Clock, timeout: float = 600.0) -> None:
    end = clock.now() + timeout
    while not pred():
        if clock.now() > end:
            raise TimeoutError("condition not met in virtual time")
        await clock.sleep(0.1)


def _errors(h: Harness) -> dict[str, float]:
    """Each robot's map pose against the world's truth (evaluation only)."""
    out = {}
    for unit, body in zip(h.fleet.units.values(), h.sim.bodies, strict=True):
        p = unit.pose()
        out[unit.name] = math.inf if p is None else math.hypot(p.x - body.x, p.y - body.y)
    return out


def _matched(f: Fleet) -> dict[str, int]:
    return {n: u.tracker.stats.matched for n, u in f.units.items()}


def test_configured_map_then_clean_runs_localized(tmp_path: Path) -> None:
    world = write_small_world(tmp_path)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert await f.wait_connected() == []
        # As `cleanfleet run` with `map` in its config does at start-up; nobody calls
        # set_localizers.
        set_map(f, *map_from_world(world))
        seen: dict[str, Any] = {"pending": await f.wait_localized()}
        seen["relocalized"] = {n: u.relocalization for n, u in f.units.items()}
        seen["at_start"] = _errors(h)
        m = Mission(f, ("plan", "clean", "dock"))
        f.run_mission(m)
        await _until(lambda: m.phase == "clean", clock)
        before = _matched(f)
        worst: dict[str, float] = {}
        while m.phase == "clean":
            for n, e in _errors(h).items():
                worst[n] = max(worst.get(n, 0.0), e)
            await clock.sleep(1.0)
        seen["end_of_clean"] = _errors(h)
        seen["worst"] = worst
        seen["matched_in_clean"] = {n: k - before[n] for n, k in _matched(f).items()}
        seen["quality"] = {n: u.tracker.quality for n, u in f.units.items()}
        seen["summary"] = await f.wait_mission()
        seen["status"] = f.status()["robots"]
        f.persist_poses()
        await f.store.flush()
        seen["stored"] = {n: await f.store.meta(POSE_KEY.format(name=n)) for n in f.units}
        return seen

    seen = run_fleet(world, tmp_path / "state", scenario, options=_OPTIONS)
    assert seen["pending"] == []
    assert all(r is not None and r["confidence"] >= 0.5 for r in seen["relocalized"].values())
    # On their docks each robot's scan holds its dock's tower, which this map (walls only,
    # as an operator might draw it) lacks: it pulls the match 2-7 cm towards the wall.
    assert max(seen["at_start"].values()) < _END_ERROR_M, seen["at_start"]
    assert seen["summary"]["status"] == "done", seen["summary"]
    assert seen["summary"]["coverage"] > 0.9, seen["summary"]
    # Before the fix every robot matched 0 scans in the clean and drifted 0.35-3.2 m.
    assert all(k > 10 for k in seen["matched_in_clean"].values()), seen["matched_in_clean"]
    assert max(seen["end_of_clean"].values()) < _END_ERROR_M, seen["end_of_clean"]
    assert max(seen["worst"].values()) < 2 * _END_ERROR_M, seen["worst"]
    assert all(q is PoseQuality.TRACKING for q in seen["quality"].values()), seen["quality"]
    # `status` reports each robot's pose, confidence and quality; the store keeps them.
    for robot in seen["status"]:
        assert robot["pose"] is not None and robot["confidence"] >= 0.5, robot
        assert robot["pose_quality"] == "tracking" and robot["relocalize_pending"] is False
        stored = seen["stored"][robot["name"]]
        assert stored is not None and stored["quality"] == "tracking", stored
        assert math.dist((stored["x"], stored["y"]), robot["pose"][:2]) < 0.05


def _found_when_displaced(
    tmp_path: Path, stored: tuple[float, float, float] | None
) -> dict[str, Any]:
    world = write_small_world(tmp_path)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        body = h.sim.bodies[0]  # r1, dock at (1.0, 0.36), carried 1 m into the hall
        body.y += 1.0
        if stored is not None:
            f.store.set_meta(
                POSE_KEY.format(name="r1"), dict(zip(("x", "y", "theta"), stored, strict=True))
            )
            await f.store.flush()
        assert await f.wait_connected() == []
        r1 = f.units["r1"]
        assumed = r1.pose()
        set_map(f, *map_from_world(world))
        quality_before = r1.tracker.quality
        pending = await f.wait_localized()
        # Tasked now: where the fleet thinks r1 is against where it is.
        p = r1.pose()
        assert p is not None and assumed is not None
        await clock.sleep(2.0)  # and it stays found while it sits there
        return {
            "assumed_off": math.hypot(assumed.x - body.x, assumed.y - body.y),
            "quality_before": quality_before,
            "pending": pending,
            "error": math.hypot(p.x - body.x, p.y - body.y),
            "error_later": _errors(h)["r1"],
            "record": r1.relocalization,
            "quality": r1.tracker.quality,
            "seed_kept": stored,
        }

    return run_fleet(world, tmp_path / "state", scenario, options=_OPTIONS)  # type: ignore[no-any-return]


def test_a_robot_off_its_dock_is_found_before_it_is_tasked(tmp_path: Path) -> None:
    seen = _found_when_displaced(tmp_path, None)
    assert seen["assumed_off"] > 0.9  # the dock pose the fleet would have assumed
    assert seen["quality_before"] is PoseQuality.ASSUMED
    assert seen["pending"] == []
    assert seen["error"] < _FOUND_M, seen
    assert seen["error_later"] < _FOUND_M, seen
    # Not within the dock's window: the search around the seed or over the map found it.
    assert seen["record"]["found"] in ("region", "global"), seen["record"]
    assert seen["quality"] is PoseQuality.TRACKING


def test_the_stored_pose_seeds_the_relocalization(tmp_path: Path) -> None:
    # Where the last run left r1 (to a few cm): the search around it settles it.
    seen = _found_when_displaced(tmp_path, (1.03, 1.34, -math.pi / 2 + 0.05))
    assert seen["error"] < _FOUND_M, seen
    assert seen["record"]["found"] == "seed", seen["record"]
    assert seen["record"]["seed"][:2] == [1.03, 1.34]
