"""Runs the service behind `cleanfleet run --config FILE`, a fleet under systemd steered over
its socket.

Order of life: validate the config (exit 2 before touching a robot) → logs → store → control
socket → fleet links → READY=1 once every enabled robot's link is up (or the wait times out,
with the missing robots in STATUS) → WATCHDOG=1 only while the event loop is healthy → on
SIGTERM/SIGINT: STOPPING=1, every robot Drive 0, Passive, Stop, the store flushed, exit 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import signal
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Protocol

import structlog

from controller.app.commands import command
from controller.app.control import ControlServer
from controller.fleet.fleet import Fleet
from controller.fleet.keepout import config_zones, set_operator_zones, stored_zones
from controller.fleet.options import FleetOptions
from controller.robot.linkconfig import STREAM_PERIOD_S
from controller.runtime.clock import Clock, LoopClock, ScaledClock
from controller.runtime.config import ConfigError, FleetConfig
from controller.runtime.sdnotify import Notifier
from controller.runtime.store import Store
from planner.dwell import DwellTable

log = structlog.get_logger("service")

#: Wall seconds of scheduling jitter the watchdogs tolerate when the service runs against a
#: simulated world in scaled time (``--speed``): the same allowance as ``cleanfleet sim``'s
#: (controller.cli.sim.JITTER_S, measured there).  Real robots (no ``--speed``) keep the
#: fleet's own three stream periods.
SCALED_JITTER_S = 0.1


class Extension(Protocol):
    """Something the service runs beside the fleet (the dashboard): it sees every fleet
    event and is closed after the robots are stopped."""

    def publish(self, event: dict[str, Any]) -> None: ...

    async def close(self) -> None: ...


#: Starts an extension on the fleet (None: the config turned it off); it is given by the
#: caller (``cleanfleet run``), so the service needs no import of what it starts.
ExtensionFactory = Callable[[Fleet, FleetConfig], Awaitable[Extension | None]]


def fleet_from_config(
    cfg: FleetConfig,
    store: Store,
    clock: Clock,
    publish: Callable[[dict[str, Any]], None],
    *,
    speed: float | None = None,
    **kw: Any,
) -> Fleet:
    return Fleet(
        list(cfg.robots),
        store,
        clock=clock,
        options=options_of(cfg, speed=speed),
        publish=publish,
        **kw,
    )


def options_of(cfg: FleetConfig, *, speed: float | None = None) -> FleetOptions:
    """The fleet options a config file asks for: every key that tunes the fleet lands here.

    The keep-out zones become the fleet's no-go rectangles (a polygon keeps out its bounding
    rectangle: the fleet plans round rectangles only).  ``speed`` (a simulated world run
    faster than real time) widens the link and laser watchdogs as ``cleanfleet sim`` does."""
    opts = _options_of(cfg)
    if speed is None:
        return opts
    return dataclasses.replace(
        opts,
        stale_periods=max(3, math.ceil(SCALED_JITTER_S * speed / STREAM_PERIOD_S)),
        laser_timeout_s=max(1.0, 10 * SCALED_JITTER_S * speed),
        laser_scan_timeout_s=max(1.6, 10 * SCALED_JITTER_S * speed),
    )


def _options_of(cfg: FleetConfig) -> FleetOptions:
    return FleetOptions(
        cell_size_m=cfg.cell_size_m,
        survey_cell_size_m=cfg.survey_cell_size_m,
        strip_again_m=cfg.strip_again_m,
        wall_follow=cfg.wall_follow,
        localization_processes=cfg.localization_processes,
        clean_speed_m_s=cfg.motion.cleaning_speed_m_s,
        max_accel_m_s2=cfg.motion.max_accel_m_s2,
        dock_below_frac=cfg.battery.dock_below_pct / 100.0,
        charged_frac=cfg.battery.resume_above_pct / 100.0,
        dwell_table=DwellTable(cfg.dwell.edges, cfg.dwell.seconds),
        dirt_detect=cfg.dirt_detect,
        keepout=config_zones(cfg.keepout),
    )


def adopt_map_file(fleet: Fleet, cfg: FleetConfig) -> None:
    """Use the configured map (ROS map_server YAML) instead of surveying one."""
    from controller.fleet.fleet_map import set_map
    from controller.mapping.mapfiles import load_ros_map

    assert cfg.map is not None
    try:
        occ, res, origin = load_ros_map(cfg.map)
    except (OSError, ValueError) as e:
        raise ConfigError(cfg.source, "fleet.map", f"cannot load {cfg.map}: {e}") from None
    # map_server images have row 0 at the top; the fleet keeps ROS grids with row 0 at the bottom.
    set_map(fleet, occ[::-1].copy(), res, (origin[0], origin[1], origin[2]))
    log.info("map_loaded", path=str(cfg.map), rows=int(occ.shape[0]), cols=int(occ.shape[1]))


def _status_line(fleet: Fleet) -> str:
    parts = []
    for r in fleet.status()["robots"]:
        parts.append(f"{r.get('name')}={r.get('state')}")
    return " ".join(parts)


async def serve(
    cfg: FleetConfig,
    *,
    clock: Clock | None = None,
    notifier: Notifier | None = None,
    connect_timeout_s: float = 30.0,
    stop: asyncio.Event | None = None,
    speed: float | None = None,
    extensions: Sequence[ExtensionFactory] = (),
    **fleet_kw: Any,
) -> int:
    """Run the fleet until SIGTERM/SIGINT (or ``stop`` is set); return the exit code.

    ``speed``: the robots are a simulated world run that many times faster than real time
    (``cleanfleet run --speed``); the clock defaults to a ScaledClock of it.  The control
    socket is bound before any robot link is opened: a second instance on the same socket
    fails with :class:`~controller.app.control.ControlSocketError` and never talks to the
    robots the first one drives."""
    if clock is None and speed is not None:
        clock = ScaledClock(speed)
    clock = clock or LoopClock()
    notifier = notifier or Notifier()
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    installed: list[signal.Signals] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)

    store = Store(cfg.state_dir)
    fleet_box: list[Fleet] = []

    async def handler(method: str, params: dict[str, Any]) -> Any:
        return await command(fleet_box[0], method, params)

    control = ControlServer(handler, cfg.control_socket, tcp=cfg.tcp_control)
    running: list[Extension] = []

    def publish(event: dict[str, Any]) -> None:
        control.publish(event)
        for ext in running:
            ext.publish(event)

    fleet = fleet_from_config(cfg, store, clock, publish, speed=speed, **fleet_kw)
    fleet_box.append(fleet)
    try:
        # The operator's no-go zones from the last run, before any map is adopted.
        try:
            zones = await stored_zones(store)
        except ValueError as e:  # unreadable: never run without them (exit 2)
            raise ConfigError(cfg.source, "keepout", str(e)) from None
        set_operator_zones(fleet, zones)
        if cfg.map is not None:
            adopt_map_file(fleet, cfg)
        await control.start()
        for start in extensions:
            ext = await start(fleet, cfg)
            if ext is not None:
                running.append(ext)
    except BaseException:
        # Nothing was opened to a robot: close what was, and say why (run.py: exit 2).
        await _tear_down(running, control, store, installed)
        raise
    run_task = asyncio.ensure_future(fleet.run())
    try:
        notifier.status("connecting to " + ", ".join(r.name for r in cfg.robots if r.enabled))
        await fleet.started()
        missing = await fleet.wait_connected(connect_timeout_s)
        ready = "all robots up" if not missing else "up, unreachable: " + ", ".join(missing)
        notifier.ready(ready)
        log.info("service_ready", fleet=cfg.name, missing=missing, socket=str(cfg.control_socket))
        interval = Notifier.watchdog_interval() or 1.0
        last_status = ""
        while not stop.is_set() and not run_task.done():
            # A stalled loop never gets here: systemd's watchdog then restarts the service.
            if fleet.lag.healthy(bound_s=max(0.5, interval)):
                notifier.watchdog()
            status = _status_line(fleet)
            if status != last_status:
                notifier.status(status)
                last_status = status
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), interval)
        if run_task.done() and not run_task.cancelled() and run_task.exception() is not None:
            log.error("fleet_failed", error=repr(run_task.exception()))
    finally:
        notifier.stopping("stopping: robots to Passive")
        log.info("service_stopping", fleet=cfg.name)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(fleet.shutdown(), 10.0)
        run_task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await run_task
        await _tear_down(running, control, store, installed)
        log.info("service_stopped", fleet=cfg.name)
    return 0


async def _tear_down(
    running: list[Extension],
    control: ControlServer,
    store: Store,
    installed: list[signal.Signals],
) -> None:
    """Close the extensions, the control socket and the store; give the signals back."""
    for ext in running:
        with contextlib.suppress(Exception):
            await ext.close()
    with contextlib.suppress(Exception):
        await control.close()
    await asyncio.to_thread(store.close)
    loop = asyncio.get_running_loop()
    for sig in installed:
        loop.remove_signal_handler(sig)
