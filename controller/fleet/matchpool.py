"""Runs robots' tracking scan matches in worker processes, off the event loop's GIL.

A match is numpy and Python for 2-10 ms; on a thread it takes turns with the event loop for
the GIL, and at 32 robots matching every scan the loop's lag tripled (``cleanfleet bench
fleet``, docs/benchmarks.md §5).  Here each robot is assigned to one of a few worker processes
(the one with the fewest robots when it first matches; sticky after that), which holds its
:class:`~controller.localization.localizer.Localizer` -- and the
:class:`~controller.fleet.relocalize.LocalizerAdapter` around it, so a lost robot's global
search runs there too.  The map part of a localizer (its likelihood fields, the free mask,
the config) goes to a worker once per map, keyed by a digest of it; a robot's state (pose,
covariance, odometry, counters: a few hundred bytes) goes once per matcher; then each update
sends the scan and odometry and gets back the pose, the confidence and the new state.

The controller keeps a mirror of every robot's state: each reply writes the worker's state
back into the robot's own :class:`Localizer` and adapter, so they are what an in-process
match would have left (a test holds both paths to the same poses).  A worker that dies is
restarted in the background and its robots' state re-sent from the mirror; until it answers
(and while one starts, at first) those robots match on the fleet's threads from that same
mirror, so no scan is lost and no pose differs.  Workers die with the controller
(:mod:`controller.runtime.childproc`).

Only tracking goes here; the start-up relocalization (:mod:`controller.fleet.relocalize`)
stays on the fleet's thread pool, and so does any other matcher (the survey's SLAM).  On
virtual time nothing goes here either (``RobotUnit._match_pool``): the clock
stands still while a thread works, so an experiment's numbers for a seed stay as they were.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import copy
import hashlib
import itertools
import math
import multiprocessing
import os
import pickle
import socket
import struct
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import structlog

from controller.fleet.pose import Offload, PoseTracker, TrackerStats
from controller.fleet.relocalize import LocalizerAdapter
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer
from controller.runtime.childproc import die_with_parent, lower_priority, on_parent_thread
from controller.runtime.pacer import loop_pacer

log = structlog.get_logger("cleanfleet.matchpool")

F64 = npt.NDArray[np.float64]

#: A localizer's attributes that derive from its map (and config): sent once per map.
#: Every other attribute is tracking state, sent with each reply; a test checks this split
#: against a fresh :class:`Localizer` (tests/controller/fleet/test_matchpool.py).
MAP_ATTRS = frozenset(
    {"config", "resolution", "origin", "free", "field", "_coarse_free", "_coarse"}
)
#: An adapter's attributes that are not its state: its localizer and its tracker.
_ADAPTER_REFS = frozenset({"loc", "tracker"})

#: Niceness added to the workers: on two cores the loop, the workers and a simulator compete;
#: the loop's rhythm (links, watchdogs) matters more than a match a few ms later.
MATCH_NICENESS = 2
#: Seconds before a worker that would not start is tried again.
RETRY_START_S = 10.0
#: Seconds a worker has to answer its first message (it imports numpy, scipy, the localizer).
START_TIMEOUT_S = 60.0

_HEADER = struct.Struct("!Q")


class MatchPoolError(RuntimeError):
    """The pool could not match this scan (its worker died, failed it or would not start)."""


class _WorkerDied(Exception):
    pass


# -- messages ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _SetMap:
    digest: bytes
    template: Localizer  # its map part; its state is overwritten by every attach


@dataclass(frozen=True)
class _Attach:
    key: str
    digest: bytes
    loc_state: dict[str, Any]
    adapter_state: dict[str, Any] | None  # None: the matcher is the bare localizer


@dataclass(frozen=True)
class _Update:
    seq: int
    key: str
    scan: Scan
    odom: F64


@dataclass(frozen=True)
class _Ping:
    seq: int


@dataclass(frozen=True)
class MatchReply:
    """One tracking update's answer, with the state it left and the adapter's counters."""

    seq: int
    pose: F64
    confidence: float
    seconds: float  # the match's time in the worker
    loc_state: dict[str, Any]
    adapter_state: dict[str, Any] | None
    relocalized: int = 0  # global searches the adapter ran for a lost localizer
    low_confidence: int = 0


@dataclass(frozen=True)
class _Failed:
    seq: int
    error: str


# -- the matcher's parts -----------------------------------------------------------------
def accepts(matcher: object) -> bool:
    """A matcher the pool can take: a :class:`Localizer` or the fleet's adapter around one
    (exact types: a subclass may hold more than the state the pool mirrors)."""
    if type(matcher) is LocalizerAdapter:
        return type(matcher.loc) is Localizer
    return type(matcher) is Localizer


def _parts(matcher: object) -> tuple[Localizer, LocalizerAdapter | None]:
    if isinstance(matcher, LocalizerAdapter):
        return matcher.loc, matcher
    assert isinstance(matcher, Localizer)
    return matcher, None


def loc_state(loc: Localizer) -> dict[str, Any]:
    return {k: v for k, v in vars(loc).items() if k not in MAP_ATTRS}


def _adapter_state(adapter: LocalizerAdapter | None) -> dict[str, Any] | None:
    if adapter is None:
        return None
    return {k: v for k, v in vars(adapter).items() if k not in _ADAPTER_REFS}


def map_digest(loc: Localizer) -> bytes:
    """Digest of a localizer's map part: two localizers built on one map share it."""
    h = hashlib.blake2b(digest_size=20)
    h.update(repr((loc.config, loc.resolution, loc.origin)).encode())
    for a in (loc.field.values, loc.free, loc._coarse_free, loc._coarse.values):
        h.update(repr((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).data)  # hashlib lets go of the GIL on big buffers
    return h.digest()


def _template(loc: Localizer) -> Localizer:
    """A copy of ``loc`` sharing its map arrays, without the fields' cached pyramid levels
    (each worker grows its own)."""
    t = copy.copy(loc)
    t.field = copy.copy(loc.field)
    t.field.invalidate()
    t._coarse = copy.copy(loc._coarse)
    t._coarse.invalidate()
    return t


def _frame(obj: object) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


# -- the worker process ------------------------------------------------------------------
class _StatsSink:
    """Stands in for the tracker a worker-side adapter counts into."""

    def __init__(self) -> None:
        self.stats = TrackerStats()


def _worker_main(sock: socket.socket, parent_pid: int, niceness: int) -> None:
    lower_priority(niceness)
    die_with_parent(parent_pid)
    templates: dict[bytes, Localizer] = {}
    robots: dict[str, tuple[Localizer, LocalizerAdapter | None, _StatsSink, bytes]] = {}
    rfile = sock.makefile("rb")
    while True:
        head = rfile.read(_HEADER.size)
        if len(head) < _HEADER.size:
            return  # the parent closed its end
        (n,) = _HEADER.unpack(head)
        msg = pickle.loads(rfile.read(n))
        if isinstance(msg, _SetMap):
            templates[msg.digest] = msg.template
        elif isinstance(msg, _Attach):
            loc = copy.copy(templates[msg.digest])
            loc.__dict__.update(msg.loc_state)
            sink = _StatsSink()
            adapter = None
            if msg.adapter_state is not None:
                adapter = LocalizerAdapter(loc, sink)  # type: ignore[arg-type]
                adapter.__dict__.update(msg.adapter_state)
            robots[msg.key] = (loc, adapter, sink, msg.digest)
            live = {r[3] for r in robots.values()} | {msg.digest}
            for d in [d for d in templates if d not in live]:
                del templates[d]  # a map no robot here tracks in any more
        elif isinstance(msg, _Update):
            sock.sendall(_frame(_update(robots, msg)))
        elif isinstance(msg, _Ping):
            sock.sendall(_frame(_Failed(msg.seq, "")))


def _update(
    robots: dict[str, tuple[Localizer, LocalizerAdapter | None, _StatsSink, bytes]], msg: _Update
) -> MatchReply | _Failed:
    try:
        loc, adapter, sink, _ = robots[msg.key]
        sink.stats = TrackerStats()
        t0 = time.perf_counter()
        pose, conf = (adapter or loc).update(msg.scan, msg.odom)
        spent = time.perf_counter() - t0
        return MatchReply(
            msg.seq,
            np.asarray(pose, dtype=np.float64),
            float(conf),
            spent,
            loc_state(loc),
            _adapter_state(adapter),
            sink.stats.relocalized,
            sink.stats.low_confidence,
        )
    except Exception:  # the controller logs it and matches on its thread instead
        return _Failed(msg.seq, traceback.format_exc(limit=5))


# -- the controller's side ---------------------------------------------------------------
@dataclass
class _Worker:
    index: int
    proc: Any  # multiprocessing.process.BaseProcess
    writer: asyncio.StreamWriter
    reader: asyncio.Task[None] | None = None
    pending: dict[int, asyncio.Future[Any]] = field(default_factory=dict)
    #: Maps sent, or being sent (done when the frame is written; attaches wait for it).
    maps: dict[bytes, asyncio.Future[None]] = field(default_factory=dict)
    robots: set[str] = field(default_factory=set)
    alive: bool = True


@dataclass
class _Robot:
    worker: int
    attached: object | None = None  # the matcher whose state the worker holds
    digest: tuple[Localizer, bytes] | None = None  # the last localizer's map digest


@dataclass
class PoolStats:
    updates: int = 0
    restarts: int = 0
    failures: int = 0  # updates given up (the caller matched on its thread)
    attaches: int = 0
    maps_sent: int = 0


class MatchPool:
    """``workers`` matcher processes for the running event loop (see the module's text)."""

    def __init__(self, workers: int, niceness: int = MATCH_NICENESS) -> None:
        if not 1 <= workers <= 64:
            raise ValueError(f"workers must be in 1..64, got {workers!r}")
        self.size = workers
        self.niceness = niceness
        self.loop = asyncio.get_running_loop()
        self.stats = PoolStats()
        self._workers: list[_Worker | None] = [None] * workers
        self._starting: dict[int, asyncio.Future[_Worker]] = {}
        self._robots: dict[str, _Robot] = {}
        self._seq = itertools.count(1)
        self._retry_at = [-math.inf] * workers
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False

    # -- workers ------------------------------------------------------------------------
    async def _start(self, index: int) -> _Worker:
        ctx = multiprocessing.get_context("spawn")  # a fork of a threaded event loop is unsafe
        mine, theirs = socket.socketpair()
        proc = ctx.Process(
            target=_worker_main,
            args=(theirs, os.getpid(), self.niceness),
            name=f"cleanfleet-match-{index}",
            daemon=True,
        )
        try:
            # The kernel's parent-death signal follows the thread that starts the child.
            await asyncio.to_thread(on_parent_thread, proc.start)
        finally:
            theirs.close()
        reader, writer = await asyncio.open_connection(sock=mine)
        w = _Worker(index, proc, writer)
        w.reader = asyncio.create_task(self._read(w, reader), name=f"match-worker-{index}")
        try:
            await asyncio.wait_for(self._call(w, _Ping(next(self._seq))), START_TIMEOUT_S)
        except (TimeoutError, _WorkerDied) as exc:
            self._kill(w)
            raise MatchPoolError(f"match worker {index} did not start: {exc!r}") from exc
        return w

    async def _worker(self, index: int) -> _Worker:
        w = self._workers[index]
        if w is not None and w.alive:
            return w
        fut = self._starting.get(index)
        if fut is None:
            fut = self.loop.create_future()
            self._starting[index] = fut
            try:
                w2 = await self._start(index)
            except BaseException as exc:
                fut.set_exception(exc)
                fut.exception()  # retrieved: the waiters below re-raise it
                raise
            finally:
                del self._starting[index]
            if w is not None:
                self.stats.restarts += 1
                log.warning(
                    "match_worker_restarted",
                    worker=index,
                    pid=w2.proc.pid,
                    robots=sorted(k for k, r in self._robots.items() if r.worker == index),
                )
            self._workers[index] = w2
            fut.set_result(w2)
            return w2
        return await asyncio.shield(fut)

    async def _read(self, w: _Worker, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                (n,) = _HEADER.unpack(await reader.readexactly(_HEADER.size))
                msg = pickle.loads(await reader.readexactly(n))
                fut = w.pending.pop(msg.seq, None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            self._lost(w)
        except asyncio.CancelledError:
            # The loop is ending (asyncio.run cancels what is left): the pool goes with it.
            self.close()
            raise

    def _lost(self, w: _Worker) -> None:
        if not w.alive:
            return
        w.alive = False
        for fut in w.pending.values():
            if not fut.done():
                fut.set_exception(_WorkerDied())
        w.pending.clear()
        with contextlib.suppress(Exception):
            w.writer.close()
        if not self._closed:
            robots = sorted(k for k, r in self._robots.items() if r.worker == w.index)
            self.loop.create_task(self._report_death(w, robots), name="match-worker-death")

    async def _report_death(self, w: _Worker, robots: list[str]) -> None:
        await asyncio.to_thread(w.proc.join, 2.0)  # its exit code, off the loop
        log.error(
            "match_worker_died",
            worker=w.index,
            pid=w.proc.pid,
            exitcode=w.proc.exitcode,
            robots=robots,
            restart="on its robots' next scan, their state re-sent",
        )

    def _kill(self, w: _Worker) -> None:
        self._lost(w)
        with contextlib.suppress(Exception):
            w.proc.kill()

    async def _call(self, w: _Worker, msg: _Update | _Ping) -> Any:
        if not w.alive:
            raise _WorkerDied()
        # A scan's pickle is ~10 KB of copying, and 32 robots' scans come at once: paced
        # with the loop's other bursts (controller.runtime.pacer).
        frame = _frame(msg) if isinstance(msg, _Ping) else await loop_pacer().run(_frame, msg)
        fut: asyncio.Future[Any] = self.loop.create_future()
        w.pending[msg.seq] = fut
        self._send(w, frame)
        return await fut

    def _send(self, w: _Worker, frame: bytes) -> None:
        if not w.alive:
            raise _WorkerDied()
        w.writer.write(frame)  # buffered by the transport: the loop never blocks on the pipe

    def _assign(self, key: str) -> _Robot:
        r = self._robots.get(key)
        if r is None:
            load = [0] * self.size
            for other in self._robots.values():
                load[other.worker] += 1
            r = _Robot(worker=load.index(min(load)))
            self._robots[key] = r
        return r

    # -- matching -----------------------------------------------------------------------
    def ready(self, key: str) -> bool:
        """``key``'s worker is up; if it is not, it is being started in the background (the
        caller matches on its thread meanwhile and invalidates the copy in the worker)."""
        if self._closed:
            return False
        r = self._assign(key)
        w = self._workers[r.worker]
        if w is not None and w.alive:
            return True
        if r.worker not in self._starting and self.loop.time() >= self._retry_at[r.worker]:
            task = self.loop.create_task(self._start_quietly(r.worker))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        return False

    async def _start_quietly(self, index: int) -> None:
        try:
            await self._worker(index)
        except (MatchPoolError, OSError, ValueError) as exc:  # too many processes, ...
            self._retry_at[index] = self.loop.time() + RETRY_START_S
            log.warning("match_worker_unavailable", worker=index, error=str(exc))

    def invalidate(self, key: str) -> None:
        """``key``'s matcher moved on without its worker (a match on a thread): its state
        goes to the worker again before the next update there."""
        r = self._robots.get(key)
        if r is not None:
            r.attached = None

    async def update(self, key: str, matcher: object, scan: Scan, odom: F64) -> MatchReply:
        """``matcher.update(scan, odom)`` in ``key``'s worker (started first if it is not up);
        the matcher (a Localizer or the fleet's adapter, :func:`accepts`) is left as the
        update leaves it.  :class:`MatchPoolError` if the worker fails it or dies meanwhile
        (the matcher is then as it was: the caller may run the update itself)."""
        if self._closed:
            raise MatchPoolError("the match pool is closed")
        loc, adapter = _parts(matcher)
        r = self._assign(key)
        w = await self._worker(r.worker)
        try:
            if r.attached is not matcher or key not in w.robots:
                await self._attach(w, r, key, matcher, loc, adapter)
            msg = await self._call(w, _Update(next(self._seq), key, scan, odom))
        except _WorkerDied:
            self.stats.failures += 1
            raise MatchPoolError(f"{key}: match worker {r.worker} died") from None
        if isinstance(msg, _Failed):
            self.stats.failures += 1
            raise MatchPoolError(f"{key}: the match failed in its worker:\n{msg.error}")
        assert isinstance(msg, MatchReply)
        self.stats.updates += 1
        loc.__dict__.update(msg.loc_state)
        if adapter is not None and msg.adapter_state is not None:
            adapter.__dict__.update(msg.adapter_state)
            adapter.tracker.stats.relocalized += msg.relocalized
            adapter.tracker.stats.low_confidence += msg.low_confidence
        return msg

    async def _attach(
        self,
        w: _Worker,
        r: _Robot,
        key: str,
        matcher: object,
        loc: Localizer,
        adapter: LocalizerAdapter | None,
    ) -> None:
        if r.digest is None or r.digest[0] is not loc:
            r.digest = (loc, await asyncio.to_thread(map_digest, loc))
        digest = r.digest[1]
        sent = w.maps.get(digest)
        if sent is None:
            sent = w.maps[digest] = self.loop.create_future()
            try:
                # Pickling a map is milliseconds of copying: on a thread, not on the loop.
                frame = await asyncio.to_thread(_frame, _SetMap(digest, _template(loc)))
                self._send(w, frame)
            except BaseException as exc:
                del w.maps[digest]
                sent.set_exception(exc)
                sent.exception()  # retrieved: the robots waiting for it re-raise it
                raise
            sent.set_result(None)
            self.stats.maps_sent += 1
        await asyncio.shield(sent)  # the map goes before any robot's state on it
        self._send(w, _frame(_Attach(key, digest, loc_state(loc), _adapter_state(adapter))))
        w.robots.add(key)
        r.attached = matcher
        self.stats.attaches += 1

    def offload_for(self, tracker: PoseTracker) -> Offload:
        """What ``tracker.match`` runs a match by: in this pool when it takes the matcher and
        the robot's worker is up, else None and the tracker matches on its thread (then the
        worker's copy is stale: it is sent again before the next match there)."""
        key = tracker.key

        async def offload(matcher: Any, scan: Scan, od: F64) -> tuple[F64, float, float] | None:
            if not accepts(matcher):
                return None
            if not self.ready(key):  # starting (or restarting): this one on a thread
                self.invalidate(key)
                return None
            try:
                reply = await self.update(key, matcher, scan, od)
            except MatchPoolError as exc:
                # The matcher is as the last good reply left it: the thread goes on from it.
                self.invalidate(key)
                tracker.stats.worker_failures += 1
                log.warning("match_in_worker_failed", robot=key, error=str(exc))
                return None
            tracker.stats.in_workers += 1
            return reply.pose, reply.confidence, reply.seconds

        return offload

    async def warm_up(self) -> None:
        """Start every worker now (each takes a second or two to import numpy and scipy)."""
        await asyncio.gather(*(self._worker(i) for i in range(self.size)))

    def pids(self) -> list[int]:
        """The live workers' process ids (for CPU accounting and tests)."""
        return [w.proc.pid for w in self._workers if w is not None and w.alive]

    def worker_of(self, key: str) -> int | None:
        r = self._robots.get(key)
        return None if r is None else r.worker

    def close(self) -> None:
        """Stop the workers (the pool cannot be used after)."""
        self._closed = True
        for task in list(self._tasks):
            with contextlib.suppress(RuntimeError):
                task.cancel()
        for w in self._workers:
            if w is not None:
                if w.reader is not None:
                    with contextlib.suppress(RuntimeError):  # at exit its loop is closed
                        w.reader.cancel()
                self._kill(w)
                with contextlib.suppress(Exception):
                    w.proc.join(1.0)


_shared: MatchPool | None = None
_at_exit = False


def shared_pool(workers: int) -> MatchPool:
    """The process's pool for the running loop, started on first use; a pool made for
    another loop (an earlier ``asyncio.run``) or size is closed and replaced."""
    global _shared, _at_exit
    loop = asyncio.get_running_loop()
    pool = _shared
    if pool is not None and (pool.loop is not loop or pool.size != workers or pool._closed):
        pool.close()
        pool = None
    if pool is None:
        if not _at_exit:
            _at_exit = True
            atexit.register(close_shared)
        pool = _shared = MatchPool(workers)
    return pool


def close_shared() -> None:
    """Stop the shared pool's workers (at exit, or to start afresh)."""
    global _shared
    pool, _shared = _shared, None
    if pool is not None:
        pool.close()
