"""Serves the web dashboard from the fleet's own process: one page, its static files, a
Server-Sent Events stream of the fleet's state and events, and a command API.

Routes: ``/`` (the page), ``/static/*`` (its script and style, package data), and under
``/api/``: ``events`` (SSE: ``hello``, then ``state`` every stream period and ``fleet`` for each
fleet event), ``state``, ``map``, ``plan``, ``cells/{robot}?from=N`` (JSON) and ``command``
(POST ``{"method": ..., "params": {...}}``).  Commands go through the control socket's own
table (:func:`controller.app.commands.command`), with its errors and codes.

Security: the listener is loopback unless the ``[dashboard]`` config names another host, which
it may only do with a token (:meth:`Dashboard.start` refuses too).  With a token, every
``/api/`` request must carry it (``Authorization: Bearer T``, or ``?token=T`` for the event
stream, which a browser cannot give headers); without one (loopback), the ``Host`` header must
be a loopback name, so a page elsewhere cannot reach the API by rebinding its DNS name to
127.0.0.1.  A command must come as JSON and, when the browser names its origin, from this
origin: another site's page cannot send one (a cross-origin JSON POST needs a preflight this
server never grants).

A slow or vanished browser never blocks the loop: each client has a bounded drop-oldest
queue (:class:`~controller.web.feed.ClientFeed`), its own writer, and a write that does not
finish within ``WRITE_TIMEOUT_S`` ends that client.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import hmac
import json
import re
import socket
import time
from collections import deque
from pathlib import Path
from typing import Any

import structlog
from aiohttp import web

from controller.app.commands import command
from controller.app.control import (
    INTERNAL_ERROR,
    INVALID_PARAMS,
    INVALID_REQUEST,
    MAX_LINE,
    PARSE_ERROR,
    ControlError,
)
from controller.fleet.fleet import Fleet
from controller.mission.history import cell_dirt_by_mission
from controller.runtime.config import (
    DEFAULT_DASHBOARD_PORT,
    DashboardConfig,
    FleetConfig,
    is_loopback,
)
from controller.web.feed import (
    QUEUE_LIMIT,
    ClientFeed,
    CountsBase,
    cells_view,
    counts_now,
    dirt_view,
    dumps,
    event_message,
    lag_figures,
    map_view,
    plan_view,
    sse,
    state,
)
from controller.web.progress import PhaseMeter

log = structlog.get_logger("dashboard")

STATIC = Path(__file__).resolve().parent / "static"
PAGE_FILES = ("index.html", "app.js", "style.css")
#: Seconds between two state messages: four a second looks live to a person and costs the
#: loop one snapshot per period however many browsers watch (it is encoded once for all).
PERIOD_S = 0.25
#: The loop lag's figures are refreshed every this many state messages (5 s): their percentiles
#: over the probe's window took most of a snapshot's time (0.9 of 1.05 ms on a loaded machine).
LAG_EVERY = 20
#: Browsers at once; one more gets 503.
MAX_CLIENTS = 16
#: A write to one browser taking longer than this ends that browser's stream.
WRITE_TIMEOUT_S = 10.0

_SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


class DashboardError(OSError):
    """The dashboard cannot listen where it was asked to (in use, beyond loopback unguarded)."""


def _json(obj: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(obj), status=status, content_type="application/json")


def _error(code: int, message: str, status: int = 400) -> web.Response:
    return _json({"error": {"code": code, "message": message}}, status)


class Dashboard:
    """The dashboard of one fleet: :meth:`start`, :meth:`publish` each fleet event, :meth:`close`."""

    def __init__(
        self,
        fleet: Fleet,
        cfg: DashboardConfig,
        *,
        period_s: float = PERIOD_S,
        queue_limit: int = QUEUE_LIMIT,
        max_clients: int = MAX_CLIENTS,
        runs_dir: Path | None = None,
    ) -> None:
        self.fleet = fleet
        self.cfg = cfg
        self.period_s = period_s
        self.queue_limit = queue_limit
        self.max_clients = max_clients
        #: Where run directories are (each with report.json and pictures): the history.
        self.runs_dir = runs_dir
        self.clients: set[ClientFeed] = set()
        self.port: int | None = None
        self.stats = {"clients": 0, "events_dropped": 0, "slow_closed": 0, "unauthorized": 0}
        self._runner: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._closing = False
        #: Seconds each state snapshot took to build, encode and queue (``bench fleet``).
        self.tick_s: deque[float] = deque(maxlen=10_000)
        #: Seconds each write to a browser took on the loop (taking its queue, writing it;
        #: one that had to wait for the socket counts its wait too).
        self.write_s: deque[float] = deque(maxlen=10_000)
        #: The same, as the loop thread's CPU time: what the work itself took, without the
        #: moments the machine gave the core to another process meanwhile.
        self.tick_cpu_s: deque[float] = deque(maxlen=10_000)
        self.write_cpu_s: deque[float] = deque(maxlen=10_000)
        self.meter = PhaseMeter(fleet)
        #: The robots' dirt counts when the running clean began (the dirt left counts from it).
        self.clean_base: CountsBase | None = None

    # -- life ---------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.cfg.host}]" if ":" in self.cfg.host else self.cfg.host
        return f"http://{host}:{self.port}/"

    def _bind(self) -> socket.socket:
        family = socket.AF_INET6 if ":" in self.cfg.host else socket.AF_INET
        ports = [self.cfg.port] if self.cfg.port is not None else [DEFAULT_DASHBOARD_PORT, 0]
        for i, port in enumerate(ports):
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((self.cfg.host.strip("[]"), port))
            except OSError as e:
                sock.close()
                if e.errno == errno.EADDRINUSE and i + 1 < len(ports):
                    continue  # the default port is taken: any free one will do
                raise DashboardError(
                    e.errno, f"dashboard cannot listen on {self.cfg.host}:{port}: {e.strerror}"
                ) from None
            sock.listen(128)
            sock.setblocking(False)
            return sock
        raise AssertionError("unreachable: the last port raises")

    async def start(self) -> str:
        """Listen; return the page's URL."""
        if not self.cfg.loopback and not self.cfg.token:
            raise DashboardError(
                errno.EACCES,
                f"dashboard.host {self.cfg.host!r} is beyond loopback: refusing to listen "
                "there without dashboard.token",
            )
        # A package built without its data would serve a blank page: fail at start instead
        # (the wheel check in CI runs `cleanfleet sim` from an installed wheel).
        missing = [f for f in PAGE_FILES if not (STATIC / f).is_file()]
        if missing:
            raise DashboardError(errno.ENOENT, f"dashboard files missing in {STATIC}: {missing}")
        app = web.Application(client_max_size=MAX_LINE, middlewares=[self._headers])
        app.router.add_get("/", self._index)
        app.router.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
        app.router.add_get("/api/events", self._events)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/map", self._map)
        app.router.add_get("/api/plan", self._plan)
        app.router.add_get("/api/dirt", self._dirt)
        app.router.add_get("/api/cells/{robot}", self._cells)
        app.router.add_get("/api/history", self._history)
        app.router.add_get("/api/runs/{run}/{file}", self._run_file)
        app.router.add_get("/api/cellhistory", self._cell_history)
        app.router.add_post("/api/command", self._command)
        sock = self._bind()
        self.port = int(sock.getsockname()[1])
        self._runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        await web.SockSite(self._runner, sock).start()
        self._ticker = asyncio.create_task(self._tick(), name="dashboard:tick")
        log.info("dashboard_ready", url=self.url, token=self.cfg.token is not None)
        return self.url

    async def close(self) -> None:
        self._closing = True
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        for c in self.clients:
            c.wake.set()  # their writers see _closing and end
        if self._runner is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._runner.cleanup(), 5.0)
            self._runner = None

    # -- the feed -----------------------------------------------------------------------------
    def publish(self, event: dict[str, Any]) -> None:
        """Queue a fleet event for every browser (never waits; a full queue drops its oldest)."""
        if event.get("event") == "phase" and str(event.get("phase")) == "clean":
            self.clean_base = counts_now(self.fleet)
        if not self.clients:
            return
        msg = event_message(event)
        for c in self.clients:
            c.push_event(msg)

    async def _tick(self) -> None:
        # Paced in the loop's seconds, for a person's eyes (wall time in a deployment and in
        # `cleanfleet sim`, virtual time in tests): the fleet's clock may run faster.
        lag: dict[str, float] | None = None
        n = 0
        while True:
            if self.clients:
                t0, c0 = time.perf_counter(), time.thread_time()  # on the real clock
                if n % LAG_EVERY == 0:
                    lag = lag_figures(self.fleet.lag)
                n += 1
                msg = sse("state", dumps(state(self.fleet, lag, self.meter)))
                for c in self.clients:
                    c.push_state(msg)
                self.tick_s.append(time.perf_counter() - t0)
                self.tick_cpu_s.append(time.thread_time() - c0)
            await asyncio.sleep(self.period_s)

    # -- security -----------------------------------------------------------------------------
    @web.middleware
    async def _headers(self, request: web.Request, handler: Any) -> web.StreamResponse:
        resp: web.StreamResponse = await handler(request)
        if not resp.prepared:
            resp.headers.update(_SECURITY_HEADERS)
        return resp

    def _authorize(self, request: web.Request) -> None:
        token = self.cfg.token
        if token is None:
            host = request.url.host or ""
            if not is_loopback(host):
                self.stats["unauthorized"] += 1
                raise web.HTTPForbidden(text=f"Host {host!r} is not loopback")
            return
        given = request.headers.get("Authorization", "")
        given = given[7:].strip() if given.startswith("Bearer ") else request.query.get("token", "")
        if not hmac.compare_digest(given.encode(), token.encode()):
            self.stats["unauthorized"] += 1
            raise web.HTTPUnauthorized(
                text="the dashboard token is required", headers={"WWW-Authenticate": "Bearer"}
            )

    # -- handlers -----------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _state(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        return _json(state(self.fleet, meter=self.meter))

    async def _dirt(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        return _json(dirt_view(self.fleet, self.clean_base))

    async def _map(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        view = map_view(self.fleet)
        return _json(view)

    async def _plan(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        return _json(plan_view(self.fleet))

    async def _cells(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        try:
            start = int(request.query.get("from", "0"))
            return _json(cells_view(self.fleet, request.match_info["robot"], start))
        except ValueError:
            return _error(INVALID_PARAMS, "from must be an integer")
        except KeyError as e:
            return _error(INVALID_PARAMS, str(e.args[0]), 404)

    async def _history(self, request: web.Request) -> web.StreamResponse:
        """The store's missions and the run directories' reports (newest first)."""
        self._authorize(request)
        missions = await self.fleet.store.missions()
        runs = await asyncio.to_thread(list_runs, self.runs_dir) if self.runs_dir else []
        return _json(
            {
                "missions": [
                    {k: m[k] for k in ("id", "started_t", "ended_t", "status")} for m in missions
                ],
                "runs": runs,
                "runs_dir": None if self.runs_dir is None else str(self.runs_dir),
            }
        )

    async def _run_file(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        path = run_file(self.runs_dir, request.match_info["run"], request.match_info["file"])
        if path is None:
            raise web.HTTPNotFound(text="no such run file")
        return web.FileResponse(path)

    async def _cell_history(self, request: web.Request) -> web.StreamResponse:
        """Per mission, the dirt read on one cell of today's grid (``?row=R&col=C&last=N``)."""
        self._authorize(request)
        grid = self.fleet.grid.grid
        if grid is None:
            return _error(INVALID_REQUEST, "no map yet: no cells", 409)
        try:
            row, col = int(request.query["row"]), int(request.query["col"])
            last = int(request.query.get("last", "10"))
        except (KeyError, ValueError):
            return _error(INVALID_PARAMS, "need integer row and col (and last)")
        missions = await self.fleet.store.missions()
        series = await self.fleet.store.dirt_history()
        try:
            # Off the loop: re-filing the store's readings is ~3 us each (docs/design.md §6).
            got = await asyncio.to_thread(
                cell_dirt_by_mission, grid, series, missions, (row, col), last
            )
        except ValueError as e:
            return _error(INVALID_PARAMS, str(e))
        return _json(
            {
                "cell": [row, col],
                "missions": [
                    {
                        "id": h.mission_id,
                        "started_t": h.started_t,
                        "dirt": round(h.dirt, 3),
                        "passes": h.passes,
                    }
                    for h in got
                ],
            }
        )

    async def _command(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            self.stats["unauthorized"] += 1
            return _error(INVALID_REQUEST, f"origin {origin!r} may not send commands", 403)
        if request.content_type != "application/json":
            return _error(INVALID_REQUEST, "a command is a JSON body (application/json)", 415)
        try:
            req = await request.json()
        except ValueError as e:
            return _error(PARSE_ERROR, f"not JSON: {e}")
        method = req.get("method") if isinstance(req, dict) else None
        params = req.get("params", {}) if isinstance(req, dict) else None
        if params is None:
            params = {}
        if not isinstance(method, str) or not isinstance(params, dict):
            return _error(INVALID_REQUEST, 'need "method" (string) and "params" (object)')
        try:
            result = await command(self.fleet, method, params)
        except ControlError as e:
            return _error(e.code, e.message)
        except (ValueError, KeyError, TypeError) as e:
            return _error(INVALID_PARAMS, str(e))
        except Exception as e:  # a bug in a command must not take the dashboard down
            log.exception("dashboard_command_failed", method=method)
            return _error(INTERNAL_ERROR, f"{type(e).__name__}: {e}", 500)
        log.info("dashboard_command", method=method, params=params)
        return _json({"result": result})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        self._authorize(request)
        if len(self.clients) >= self.max_clients:
            raise web.HTTPServiceUnavailable(text=f"at most {self.max_clients} dashboard clients")
        resp = web.StreamResponse(
            headers={
                **_SECURITY_HEADERS,
                "Content-Type": "text/event-stream",
                "X-Accel-Buffering": "no",  # a reverse proxy must not hold the stream back
            }
        )
        await resp.prepare(request)
        feed = ClientFeed(self.queue_limit)
        hello = {
            "fleet": [u.name for u in self.fleet.units.values()],
            "period_s": self.period_s,
            "token": self.cfg.token is not None,
        }
        feed.push_event(sse("hello", dumps(hello)))
        feed.push_state(sse("state", dumps(state(self.fleet, meter=self.meter))))
        self.clients.add(feed)
        self.stats["clients"] += 1
        reported = 0
        try:
            while not self._closing:
                await feed.wake.wait()
                if self._closing:
                    break
                if feed.dropped != reported:
                    self.stats["events_dropped"] += feed.dropped - reported
                    reported = feed.dropped
                    feed.push_event(sse("dropped", dumps({"events": feed.dropped})))
                t0, c0 = time.perf_counter(), time.thread_time()
                data = feed.take()
                try:
                    # A timeout scope, not wait_for: that made a task for every write.
                    async with asyncio.timeout(WRITE_TIMEOUT_S):
                        await resp.write(data)
                    self.write_s.append(time.perf_counter() - t0)
                    self.write_cpu_s.append(time.thread_time() - c0)
                except TimeoutError:
                    self.stats["slow_closed"] += 1
                    log.warning("dashboard_client_too_slow", peer=request.remote)
                    break
        except (ConnectionError, RuntimeError):
            pass  # the browser went away (aiohttp raises RuntimeError on a closed transport)
        finally:
            self.clients.discard(feed)
        return resp


#: A run directory's name and the files of it the page may fetch: no path, no dot-file.
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
_RUN_FILES = (".png", ".json", ".csv", ".mcap")
#: Run directories listed, newest first.
MAX_RUNS = 50


def list_runs(root: Path) -> list[dict[str, Any]]:
    """The run directories under ``root`` that hold a report.json, newest first, with the
    report's headline figures and their pictures (a report that does not parse is listed
    with its error, not hidden)."""
    if not root.is_dir():
        return []
    dirs = [
        d
        for d in root.iterdir()
        if d.is_dir() and _NAME.match(d.name) and (d / "report.json").is_file()
    ]
    dirs.sort(key=lambda d: (d / "report.json").stat().st_mtime, reverse=True)
    out = []
    for d in dirs[:MAX_RUNS]:
        entry: dict[str, Any] = {
            "id": d.name,
            "pictures": sorted(p.name for p in d.glob("*.png") if _NAME.match(p.name)),
            "files": sorted(
                p.name for p in d.iterdir() if p.suffix in _RUN_FILES and _NAME.match(p.name)
            ),
        }
        try:
            rep = json.loads((d / "report.json").read_text())
            for k in ("status", "duration_s", "coverage", "dirt_remaining_frac", "wall_s"):
                entry[k] = rep.get(k) if isinstance(rep, dict) else None
        except (OSError, ValueError) as e:
            entry["error"] = f"{d / 'report.json'}: {e}"
        out.append(entry)
    return out


def run_file(root: Path | None, run: str, name: str) -> Path | None:
    """The file ``name`` of run directory ``run`` under ``root``, if the page may have it."""
    if root is None or not (_NAME.match(run) and _NAME.match(name)):
        return None
    if not name.endswith(_RUN_FILES):
        return None
    path = root / run / name
    try:
        if (
            path.resolve().parent != (root / run).resolve()
            or (root / run).resolve().parent != root.resolve()
        ):
            return None
    except OSError:
        return None
    return path if path.is_file() else None


async def start_dashboard(fleet: Fleet, cfg: FleetConfig) -> Dashboard | None:
    """Start the dashboard a fleet config asks for (None when ``[dashboard] enabled = false``):
    the hook ``cleanfleet run`` gives the service (controller.app.service.serve's
    ``extensions``)."""
    if not cfg.dashboard.enabled:
        return None
    dash = Dashboard(fleet, cfg.dashboard)
    await dash.start()
    return dash
