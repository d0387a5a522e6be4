"""The bench's loop profile: a callback's CPU is charged to it by name, bursts are counted,
and uninstalling leaves asyncio as it was."""

from __future__ import annotations

import asyncio
import time

from controller.bench.fleet import _targets_met
from controller.bench.loopprofile import LoopProfile


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_cpu_goes_to_the_task_that_spent_it_and_bursts_are_seen() -> None:
    original = asyncio.Handle._run

    async def heavy() -> None:
        for _ in range(5):
            _spin(0.004)
            await asyncio.sleep(0)

    async def light() -> None:
        for _ in range(5):
            await asyncio.sleep(0)

    async def main() -> dict[str, object]:
        prof = LoopProfile()
        prof.install()
        try:
            await asyncio.gather(
                *(asyncio.create_task(heavy(), name=f"r{i}:heavy") for i in range(3)),
                asyncio.create_task(light(), name="r9:light"),
            )
        finally:
            prof.uninstall()
        return prof.report()

    rep = asyncio.run(main())
    assert asyncio.Handle._run is original
    cbs = {c["what"]: c for c in rep["callbacks"]}  # type: ignore[attr-defined]
    heavy_cpu = cbs["task rN:heavy"]["cpu_pct_of_core"]
    assert cbs["task rN:heavy"]["n_per_s"] > 0
    assert heavy_cpu > 10 * cbs["task rN:light"]["cpu_pct_of_core"]
    worst = rep["worst_iterations"][0]  # type: ignore[index]
    assert worst["cpu_ms"] >= 3 * 4.0 * 0.9  # the three heavy steps ran in one iteration
    assert rep["callbacks_per_iteration"]["max"] >= 4  # type: ignore[index]


def test_targets_met_needs_every_target() -> None:
    good = {
        "loop_lag_ms": {"p99_ms": 4.0},
        "every_scan_matched": True,
        "controller_cpu_pct_per_robot": 1.5,
    }
    assert _targets_met({"p99_ms": 3.0}, 1.0, good)["all"]
    assert not _targets_met({"p99_ms": 6.0}, 1.0, good)["all"]
    assert not _targets_met({"p99_ms": 3.0}, 1.0, {**good, "every_scan_matched": False})["all"]
    bad_cpu = {**good, "controller_cpu_pct_per_robot": 2.5}
    assert not _targets_met({"p99_ms": 3.0}, 1.0, bad_cpu)["all"]
