"""Defines the kinds of event the fleet publishes (the control socket's ``{"event": ...}`` lines).

Each event is a flat JSON object: ``t`` (clock seconds, added by
:meth:`~controller.fleet.fleet.Fleet.publish`), ``event`` (one of :class:`FleetEvent`) and that
kind's fields.  The kinds are a :class:`~enum.StrEnum`, so an event serializes exactly as the
bare string did.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import StrEnum
from typing import Any


class FleetEvent(StrEnum):
    """The ``event`` field of what the fleet publishes."""

    #: An agent's report (``what``: e.g. a safety stop, a skipped cell) with its details.
    ROBOT = "robot"
    #: A robot's behaviour state changed (``state``).
    STATE = "state"
    #: A robot unit's tasks died (``error``); the fleet goes on without it.
    ROBOT_CRASHED = "robot_crashed"
    ROBOT_ENABLED = "robot_enabled"
    ROBOT_DISABLED = "robot_disabled"
    #: The mission gave up on a robot (``why``).
    ROBOT_FAILED = "robot_failed"
    #: The mission entered a phase (``mission``, ``phase``).
    PHASE = "phase"
    #: A plan was made (its tag, times, loop stall and balance).
    PLAN = "plan"
    #: A robot was found on the map by a global search (``pose``, ``confidence``, ``found``:
    #: around its seed or elsewhere, ``seed``, ``tries``).
    RELOCALIZED = "relocalized"
    #: The mapping survey built the map (``rows``, ``cols``).
    MAP = "map"
    #: The clean phase ended (``coverage``).
    CLEAN_DONE = "clean_done"
    MISSION_FAILED = "mission_failed"
    #: The no-go zones in effect changed (``zones``: ``[[x0, y0, x1, y1], ...]``).
    KEEPOUT = "keepout"
    #: The mission ended (``status``: a :class:`~controller.mission.context.MissionStatus`).
    MISSION_END = "mission_end"


def jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` with every value JSON can carry as it is, sequences as lists, the rest as str."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, str | int | float | bool) or v is None:
            out[k] = v
        elif isinstance(v, list | tuple):
            out[k] = [list(x) if isinstance(x, tuple) else x for x in v]
        else:
            out[k] = str(v)
    return out
