"""Lets dirt build up between passes; a simulation skips the hours, real robots wait
them out charging on their docks."""

from __future__ import annotations

from controller.mission.context import MissionContext, Phase
from controller.mission.dock import dock as dock_phase


async def wait_for_dirt(m: MissionContext, seconds: float, *, dock: bool = True) -> None:
    """Let ``seconds`` of dirt build up: on real robots the fleet charges on its docks
    that long; a simulation skips them (:attr:`Fleet.skip_time`)."""
    f = m.fleet
    back = m.phase
    if f.skip_time is not None:
        m.enter(Phase.NIGHT)
        await f.skip_time(seconds)
    else:
        if dock:
            await dock_phase(m)
        m.enter(Phase.WAITING)
        await f.clock.sleep(seconds)
    m.enter(back)
