"""Defines what each control socket request does to the fleet and its mission.

:func:`command` serves one request from :data:`COMMANDS` (``status``, ``survey``, ``clean``,
``dock``, ``pause``, ``resume``, ``stop``, ``estop``, ``reset``, ``plan``, ``map_save``,
``robot_enable`` / ``robot_disable``, ``log_level``, ``keepout``); errors are :class:`ControlError` with a
clear message.  :func:`start_mission` is how anything (a command, ``cleanfleet sim``, the
experiment) starts a mission on a fleet, which runs it without knowing what a mission is.
"""

from __future__ import annotations

import asyncio
import contextlib
import weakref
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

import structlog

from controller.app.control import INVALID_PARAMS, METHOD_NOT_FOUND, ControlError
from controller.fleet.events import FleetEvent
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import save_map, set_map
from controller.fleet.keepout import (
    KEEPOUT_KEY,
    as_json,
    in_effect,
    parse_zones,
    set_operator_zones,
)
from controller.fleet.unit import RobotUnit
from controller.mission.context import POLL_S, cell_mask
from controller.mission.dock import dock_one, dock_zone
from controller.mission.mission import Mission
from controller.mission.plan import expected_dirt, plan_cells
from controller.robot.state import Event, State

log = structlog.get_logger("commands")

#: One command: the fleet and the request's params to the reply's result.
Command = Callable[[Fleet, dict[str, Any]], Awaitable[Any]]

#: Robots an operator's ``dock ROBOT`` took out of the running mission: disabled until the
#: mission ends, then given back (unless the operator disabled them meanwhile).
_WITHDRAWN: weakref.WeakKeyDictionary[Fleet, set[str]] = weakref.WeakKeyDictionary()
#: How long ``dock`` (the whole fleet) waits for a running mission to wind down.
MISSION_END_WAIT_S = 10.0
#: Background tasks taking withdrawn robots home, by robot name (kept so they are not
#: garbage-collected, and so that stop, estop and a whole-fleet dock can end them).
_HOMING: weakref.WeakKeyDictionary[Fleet, dict[str, asyncio.Task[Any]]] = (
    weakref.WeakKeyDictionary()
)


def _cancel_homing(fleet: Fleet, params: dict[str, Any]) -> None:
    """End the homing drives of the robots a command names (all without ``robot``)."""
    tasks = _HOMING.get(fleet, {})
    names = list(tasks) if "robot" not in params else [params["robot"]]
    for name in names:
        t = tasks.pop(name, None)
        if t is not None:
            t.cancel()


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
    # A robot recharging after a low battery takes no task until resume_above_pct.
    units = [
        u for u in fleet.active_units() if u.state in (State.IDLE, State.CHARGING) and u.available
    ]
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


def _withdraw(fleet: Fleet, unit: RobotUnit) -> None:
    """Leave ``unit`` out of the running mission's further rounds and its dock phase; it
    comes back to the fleet when that mission ends."""
    task = fleet.mission_task
    if task is None or task.done() or not unit.enabled:
        return
    names = _WITHDRAWN.setdefault(fleet, set())
    if not names:

        def give_back(_t: asyncio.Task[Any]) -> None:
            for name in _WITHDRAWN.pop(fleet, set()):
                if name in fleet.units:
                    fleet.units[name].enabled = True

        task.add_done_callback(give_back)
    names.add(unit.name)
    # Disabled, the mission neither re-tasks it in a sweep round nor docks it a second time.
    unit.enabled = False
    tasks = _HOMING.setdefault(fleet, {})
    t = asyncio.ensure_future(_home(fleet, unit))
    tasks[unit.name] = t
    t.add_done_callback(
        lambda done: tasks.pop(unit.name, None) if tasks.get(unit.name) is done else None
    )


async def _home(fleet: Fleet, unit: RobotUnit) -> None:
    """Take a withdrawn robot home by the map, as the mission's own dock phase does.

    DOCK (sent already) ends the mission's drive of it (a robot docking is a DOCKED outcome,
    as after a low battery); once that drive has seen it, the robot stops and drives to the
    staging pose in front of its dock, then Seeks Dock -- Seek Dock alone from across the
    floor does not find the dock's beams (measured on the small hall: still DOCKING when
    the mission ended)."""
    m = fleet.mission
    if m is None or fleet.grid.grid is None:
        return
    await fleet.clock.sleep(3 * POLL_S)  # the mission's drive polls every POLL_S
    if unit.enabled or unit.agent.state is not State.DOCKING:
        return  # given back, or already home, faulted or stopped: not ours to move
    unit.agent.command(Event.STOP)
    for cell in dock_zone(m, unit):
        fleet.reservations.try_reserve(unit.name, cell)
    try:
        await dock_one(m, unit)
    except Exception:  # a failed homing leaves the robot stopped; the operator sees its state
        log.exception("withdrawn_robot_homing_failed", robot=unit.name)


async def _cmd_dock(fleet: Fleet, params: dict[str, Any]) -> Any:
    if "robot" in params:
        # During a mission too: the robot finishes nothing more for it and goes home (Seek
        # Dock from where it is, as a low battery sends it); the others carry on.
        units = _units_for(fleet, params)
        if fleet.mission_running():
            for u in units:
                _withdraw(fleet, u)
        return _broadcast(fleet, Event.DOCK, params)
    interrupted = None
    # The dock mission drives every robot home itself: no second driver for any of them.
    _cancel_homing(fleet, params)
    if fleet.mission_running():
        # The whole fleet home: the running mission ends (cancelled) and a dock mission
        # takes every robot to its dock by the map, as a mission's own dock phase does.
        task = fleet.mission_task
        interrupted = getattr(fleet.mission, "name", None)
        fleet.cancel_mission()
        if task is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(asyncio.shield(task), MISSION_END_WAIT_S)
        if fleet.mission_running():
            raise ControlError(INVALID_PARAMS, "the running mission did not end; try again")
    m = start_mission(fleet, ("dock",))
    return {"mission": m.name, "interrupted": interrupted}


async def _cmd_pause(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _broadcast(fleet, Event.PAUSE, params)


async def _cmd_resume(fleet: Fleet, params: dict[str, Any]) -> Any:
    return _broadcast(fleet, Event.RESUME, params)


async def _cmd_stop(fleet: Fleet, params: dict[str, Any]) -> Any:
    _cancel_homing(fleet, params)
    if "robot" not in params:
        fleet.cancel_mission()
    return _broadcast(fleet, Event.STOP, params)


async def _cmd_estop(fleet: Fleet, params: dict[str, Any]) -> Any:
    # E-stop first, mission bookkeeping after: nothing may delay Drive 0.
    out = _broadcast(fleet, Event.ESTOP, params)
    _cancel_homing(fleet, params)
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
    # The operator's word on it now outranks a withdrawal from the mission by `dock`.
    _WITHDRAWN.get(fleet, set()).discard(name)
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


async def _cmd_keepout(fleet: Fleet, params: dict[str, Any]) -> Any:
    """The no-go zones in effect; with ``set``, make those the operator's own (kept in the
    store, added to the config's) and rebuild the cleaning grid on the map."""
    if "set" in params:
        try:
            zones = parse_zones(params["set"])
        except ValueError as e:
            raise ControlError(INVALID_PARAMS, f"set: {e}") from None
        if fleet.mission_running():
            raise ControlError(
                INVALID_PARAMS, "a mission is running: its plan was made without these zones; "
                "stop it or wait for its end, then set them"
            )  # fmt: skip
        fleet.store.set_meta(KEEPOUT_KEY, as_json(zones))
        await fleet.store.flush()
        set_operator_zones(fleet, zones)
        if fleet.occupancy is not None:
            set_map(fleet, *fleet.occupancy)
        log.info("keepout_set", zones=as_json(zones))
        fleet.publish({"event": FleetEvent.KEEPOUT, "zones": as_json(in_effect(fleet))})
    return {
        "config": as_json(fleet.config_keepout),
        "operator": as_json(fleet.operator_keepout),
        "in_effect": as_json(in_effect(fleet)),
    }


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
    "keepout": _cmd_keepout,
}
