"""The control socket's commands: what each request does to the fleet and its mission.

:func:`command` serves one request from :data:`COMMANDS` (``status``, ``survey``, ``clean``,
``dock``, ``pause``, ``resume``, ``stop``, ``estop``, ``reset``, ``plan``, ``map_save``,
``robot_enable`` / ``robot_disable``, ``log_level``); errors are :class:`ControlError` with a
clear message.  :func:`start_mission` is how anything (a command, ``cleanfleet sim``, the
experiment) starts a mission on a fleet, which runs it without knowing what a mission is.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterable
from typing import Any

from controller.app.control import INVALID_PARAMS, METHOD_NOT_FOUND, ControlError
from controller.fleet.events import FleetEvent
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import save_map
from controller.fleet.unit import RobotUnit
from controller.mission.context import cell_mask
from controller.mission.mission import Mission
from controller.mission.plan import expected_dirt, plan_cells
from controller.robot.state import Event, State

#: One command: the fleet and the request's params to the reply's result.
Command = Callable[[Fleet, dict[str, Any]], Awaitable[Any]]


def start_mission(
    fleet: Fleet, phases: Iterable[str] = ("survey", "plan", "clean", "dock")
) -> Mission:
    """Start a mission of ``phases`` as the fleet's mission; one at a time."""
    if fleet.mission_running():
        raise ControlError(INVALID_PARAMS, "a mission is already running")
    mission = Mission(fleet, tuple(phases))
    fleet.run_mission(mission)
    return mission


async def dry_run_plan(fleet: Fleet) -> dict[str, Any]:
    """The plan the fleet would follow now, without moving a wheel (the ``plan`` command)."""
    m = Mission(fleet, ("plan",))
    grid = fleet.grid.require()
    m.expected = await expected_dirt(m, fleet.clock.wall())
    units = [u for u in fleet.active_units() if u.state in (State.IDLE, State.CHARGING)]
    if not units:
        raise ValueError("no robot available to plan for")
    p = await plan_cells(
        m, grid, m.expected, grid.free & ~cell_mask(grid, fleet.grid.nogo), units, tag="dry_run"
    )
    return p.to_json()


async def command(fleet: Fleet, method: str, params: dict[str, Any] | None = None) -> Any:
    """Serve one control request on ``fleet``; errors are :class:`ControlError`."""
    params = dict(params or {})
    handler = COMMANDS.get(method)
    if handler is None:
        raise ControlError(
            METHOD_NOT_FOUND, f"unknown method {method!r} (known: {', '.join(COMMANDS)})"
        )
    return await handler(fleet, params)


def _units_for(fleet: Fleet, params: dict[str, Any]) -> list[RobotUnit]:
    name = params.get("robot")
    if name is None:
        return list(fleet.units.values())
    if name not in fleet.units:
        raise ControlError(
            INVALID_PARAMS, f"robot must be one of {sorted(fleet.units)}, got {name!r}"
        )
    return [fleet.units[name]]


def _broadcast(fleet: Fleet, event: Event, params: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for u in _units_for(fleet, params):
        t = u.agent.command(event)
        out[u.name] = t.target.value
    return out


async def _cmd_status(fleet: Fleet, params: dict[str, Any]) -> Any:
    return fleet.status()


async def _cmd_survey(fleet: Fleet, params: dict[str, Any]) -> Any:
    m = start_mission(fleet, ("survey",))
    return {"mission": m.name}


async def _cmd_clean(fleet: Fleet, params: dict[str, Any]) -> Any:
    phases = (
        ("plan", "clean", "dock")
        if fleet.grid.grid is not None
        else ("survey", "plan", "clean", "dock")
    )
    m = start_mission(fleet, phases)
    return {"mission": m.name, "phases": list(phases)}


async def _cmd_dock(fleet: Fleet, params: dict[str, Any]) -> Any:
    if "robot" in params:
        return _broadcast(fleet, Event.DOCK, params)
    m = start_mission(fleet, ("dock",))
    return {"mission": m.name}


async def _cmd_pause(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _broadcast(fleet, Event.PAUSE, params)


async def _cmd_resume(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _broadcast(fleet, Event.RESUME, params)


async def _cmd_stop(fleet: Fleet, params: dict[str, Any]) -> Any:
    if "robot" not in params:
        fleet.cancel_mission()
    return _broadcast(fleet, Event.STOP, params)


async def _cmd_estop(fleet: Fleet, params: dict[str, Any]) -> Any:
    # E-stop first, mission bookkeeping after: nothing may delay Drive 0.
    out = _broadcast(fleet, Event.ESTOP, params)
    if "robot" not in params:
        fleet.cancel_mission()
    return out


async def _cmd_reset(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _broadcast(fleet, Event.RESET, params)


async def _cmd_plan(fleet: Fleet, params: dict[str, Any]) -> Any:
    return await dry_run_plan(fleet)


async def _cmd_map_save(fleet: Fleet, params: dict[str, Any]) -> Any:
    path = params.get("path")
    return await save_map(fleet, None if path is None else str(path))


def _set_enabled(fleet: Fleet, params: dict[str, Any], enabled: bool) -> Any:
    name = params.get("robot")
    if name not in fleet.units:
        raise ControlError(
            INVALID_PARAMS, f"robot must be one of {sorted(fleet.units)}, got {name!r}"
        )
    unit = fleet.units[name]
    unit.enabled = enabled
    if not enabled:
        unit.agent.command(Event.STOP)
    else:
        unit.failed = None
    fleet.publish(
        {
            "event": FleetEvent.ROBOT_ENABLED if enabled else FleetEvent.ROBOT_DISABLED,
            "robot": name,
        }
    )
    return {"robot": name, "enabled": enabled}


async def _cmd_robot_enable(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _set_enabled(fleet, params, True)


async def _cmd_robot_disable(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _set_enabled(fleet, params, False)


async def _cmd_log_level(fleet: Fleet, params: dict[str, Any]) -> Any:
    from controller.runtime.logsetup import set_level

    level = params.get("level")
    try:
        set_level(str(level))
    except ValueError as exc:
        raise ControlError(INVALID_PARAMS, str(exc)) from None
    return {"level": str(level).lower()}


COMMANDS: dict[str, Command] = {
    "status": _cmd_status,
    "survey": _cmd_survey,
    "clean": _cmd_clean,
    "dock": _cmd_dock,
    "pause": _cmd_pause,
    "resume": _cmd_resume,
    "stop": _cmd_stop,
    "estop": _cmd_estop,
    "reset": _cmd_reset,
    "plan": _cmd_plan,
    "map_save": _cmd_map_save,
    "robot_enable": _cmd_robot_enable,
    "robot_disable": _cmd_robot_disable,
    "log_level": _cmd_log_level,
}
