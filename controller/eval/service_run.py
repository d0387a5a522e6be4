"""Runs the real service as a deployment does, against a simulated world behind fault proxies.

Three parts, as in production: `cleanfleet sim-world` serves the robots on ``socket://`` ports
(ser2net on each robot), one :class:`~controller.sim.faultproxy.FaultProxy` per port stands
in for the network between them, and `cleanfleet run --config FILE --speed S` is the service,
steered over its control socket.  The fault-injection tests and `cleanfleet bench chaos` both
drive it; everything they measure comes from outside the service: its control socket, its
store (SQLite, read-only) and the world's ground truth.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import select
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from controller.app.control import ControlClient
from controller.runtime.store import DB_NAME
from controller.sim.faultproxy import ProxyThread


@dataclass(frozen=True)
class WorldRobot:
    """One robot as the world serves it and as the service reaches it (through its proxies)."""

    name: str
    oi: str  # the proxy's URL the service opens
    laser: str
    dock: tuple[float, float, float]


class ServiceRun:
    """A world, proxies and the service in ``tmp``; ``start()`` brings them up, ``close()`` down."""

    def __init__(
        self,
        tmp: Path,
        world: Path,
        map_yaml: Path,
        *,
        robots: int = 2,
        speed: float = 4.0,
        seed: int = 0,
        extra_config: Sequence[str] = (),
        log_level: str = "info",
    ) -> None:
        self.tmp = tmp
        self.world_file = world
        self.map_yaml = map_yaml
        self.n_robots = robots
        self.speed = speed
        self.seed = seed
        self.extra_config = tuple(extra_config)
        self.log_level = log_level
        self.socket = tmp / "run" / "control.sock"
        self.state_dir = tmp / "state"
        self.truth_path = tmp / "truth.jsonl"
        self.config_path = tmp / "fleet.toml"
        self.proxies = ProxyThread()
        self.robots: list[WorldRobot] = []
        self.keepout: list[list[float]] = []
        self.world_proc: subprocess.Popen[bytes] | None = None
        self.service: subprocess.Popen[bytes] | None = None
        self.services_started = 0
        self._service_log: IO[bytes] | None = None
        self._log_thread: threading.Thread | None = None

    # -- bring-up -----------------------------------------------------------------------
    def start(self) -> None:
        self.tmp.mkdir(parents=True, exist_ok=True)
        self._start_world()
        self._write_config()
        self.start_service()

    def _start_world(self) -> None:
        cmd = [
            sys.executable, "-m", "controller", "sim-world",
            "--world", str(self.world_file), "--robots", str(self.n_robots),
            "--speed", str(self.speed), "--seed", str(self.seed),
            "--truth", str(self.truth_path), "--truth-period", "0.2", "--control-stdin",
        ]  # fmt: skip
        self.world_proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
        )
        line = json.loads(self._world_line(timeout=60))
        self.keepout = [list(map(float, k)) for k in line.get("keepout", [])]
        for r in line["robots"]:
            self.robots.append(
                WorldRobot(
                    r["name"],
                    self.proxies.proxy(f"{r['name']}/oi", r["oi"]),
                    self.proxies.proxy(f"{r['name']}/laser", r["laser"]),
                    tuple(r["dock"]),
                )
            )

    def _world_line(self, timeout: float) -> str:
        assert self.world_proc is not None and self.world_proc.stdout is not None
        ready, _, _ = select.select([self.world_proc.stdout], [], [], timeout)
        if not ready:
            raise TimeoutError(f"sim-world printed nothing within {timeout:g} s")
        return self.world_proc.stdout.readline().decode()

    def _write_config(self) -> None:
        lines = [
            "[fleet]",
            'name = "faults"',
            f'state_dir = "{self.state_dir}"',
            f'control_socket = "{self.socket}"',
            f'map = "{self.map_yaml}"',
            f'log_level = "{self.log_level}"',
        ]
        for i, (x0, y0, x1, y1) in enumerate(self.keepout):
            lines += ["[[keepout]]", f'name = "drop-off {i + 1}"']
            lines += [f"x0 = {x0}", f"y0 = {y0}", f"x1 = {x1}", f"y1 = {y1}"]
        lines += list(self.extra_config)
        for r in self.robots:
            lines += [
                "[[robots]]",
                f'name = "{r.name}"',
                f'oi = "{r.oi}"',
                f'laser = "{r.laser}"',
                f"dock = {json.dumps(list(r.dock))}",
            ]
        self.config_path.write_text("\n".join(lines) + "\n")

    def start_service(self, timeout: float = 90.0) -> None:
        """Start `cleanfleet run` and wait until every robot streams (its log in ``tmp``)."""
        self.services_started += 1
        self._service_log = (self.tmp / f"service-{self.services_started}.log").open("wb")
        cmd = [
            sys.executable, "-m", "controller", "run",
            "--config", str(self.config_path), "--speed", str(self.speed),
        ]  # fmt: skip
        # The journal is a pipe, not a file: a fault run may cap the service's file sizes
        # (a full disk) without silencing its log.
        self.service = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self._log_thread = threading.Thread(
            target=_copy, args=(self.service.stdout, self._service_log), daemon=True
        )
        self._log_thread.start()
        end = time.monotonic() + timeout
        while True:
            if self.service.poll() is not None:
                raise RuntimeError(
                    f"service exited with {self.service.returncode}; see {self._service_log.name}"
                )
            if self.socket.exists():
                try:
                    st = self.status()
                    if all(r.get("link") == "streaming" for r in st["robots"]):
                        return
                except (OSError, KeyError, TimeoutError):
                    pass
            if time.monotonic() > end:
                raise TimeoutError(f"robots not streaming within {timeout:g} s")
            time.sleep(0.2)

    # -- steering -----------------------------------------------------------------------
    def call(self, method: str, params: dict[str, Any] | None = None, timeout: float = 10.0) -> Any:
        """One control-socket request; its result (RuntimeError with the service's error)."""

        async def once() -> dict[str, Any]:
            client = await ControlClient.connect(self.socket)
            try:
                return await client.call(method, params or {}, timeout=timeout)
            finally:
                await client.close()

        reply = asyncio.run(once())
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply["result"]

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = self.call("status")
        return result

    def world_command(self, cmd: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
        """A JSON-line command to sim-world's stdin (``night``, ``battery``) and its answer."""
        assert self.world_proc is not None and self.world_proc.stdin is not None
        self.world_proc.stdin.write((json.dumps(cmd) + "\n").encode())
        self.world_proc.stdin.flush()
        reply: dict[str, Any] = json.loads(self._world_line(timeout))
        if not reply.get("ok"):
            raise RuntimeError(f"sim-world refused {cmd}: {reply.get('error')}")
        return reply

    def wait(
        self, pred: Callable[[dict[str, Any]], bool], timeout: float, what: str
    ) -> dict[str, Any]:
        """Poll ``status`` until ``pred`` holds (TimeoutError naming ``what`` otherwise)."""
        end = time.monotonic() + timeout
        st: dict[str, Any] = {}
        while time.monotonic() < end:
            assert self.service is not None
            if self.service.poll() is not None:
                raise RuntimeError(f"service died ({self.service.returncode}) waiting for {what}")
            try:
                st = self.status()
            except (OSError, TimeoutError):
                time.sleep(0.2)
                continue
            if pred(st):
                return st
            time.sleep(0.25)
        raise TimeoutError(f"{what}: not within {timeout:g} s; last status {_brief(st)}")

    def wait_mission_end(self, timeout: float) -> dict[str, Any]:
        """Wait for the mission to end and every robot to stand still; the last status."""

        def ended(st: dict[str, Any]) -> bool:
            m = st.get("mission")
            return m is not None and m.get("phase") == "finished"

        return self.wait(ended, timeout, "mission end")

    def kill(self, sig: int = signal.SIGKILL) -> int:
        """Signal the service and reap it; its exit code."""
        assert self.service is not None
        self.service.send_signal(sig)
        rc = self.service.wait(timeout=30)
        if self._log_thread is not None:
            self._log_thread.join(timeout=10)
        return rc

    def fill_disk(self, full: bool) -> None:
        """Make every file write of the service that grows a file fail (``EFBIG``, which SQLite
        meets as a full disk or an I/O error), or lift that again: a disk that fills up and is
        cleared, for this one process (Linux ``prlimit(RLIMIT_FSIZE)``; CPython ignores the
        SIGXFSZ that would otherwise kill it)."""
        import resource

        assert self.service is not None
        # The soft limit only: the hard one, once lowered, could not be raised again.
        _, hard = resource.prlimit(self.service.pid, resource.RLIMIT_FSIZE)
        resource.prlimit(self.service.pid, resource.RLIMIT_FSIZE, (0 if full else hard, hard))

    def halt(self) -> subprocess.CompletedProcess[str]:
        """`cleanfleet halt --config` as the unit's ExecStopPost= runs it after any exit."""
        cmd = [sys.executable, "-m", "controller", "halt", "--config", str(self.config_path)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)

    # -- what happened ----------------------------------------------------------------
    def truth(self, last: int = 1) -> list[dict[str, Any]]:
        """The world's last ``last`` truth lines (poses, modes, batteries)."""
        lines = self.truth_path.read_text().strip().splitlines()
        return [json.loads(x) for x in lines[-last:]]

    def pose_errors(self, status: dict[str, Any]) -> dict[str, float]:
        """Each robot's reported pose against the world's truth now, in metres."""
        truth = {r["name"]: r["pose"] for r in self.truth()[0]["robots"]}
        out = {}
        for r in status["robots"]:
            p = r.get("pose")
            t = truth[r["name"]]
            out[r["name"]] = math.inf if p is None else math.hypot(p[0] - t[0], p[1] - t[1])
        return out

    def store_rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        """A read-only query of the service's store (it may be running: WAL readers are safe)."""
        con = sqlite3.connect(f"file:{self.state_dir / DB_NAME}?mode=ro", uri=True)
        try:
            return con.execute(sql, params).fetchall()
        finally:
            con.close()

    def service_log(self) -> str:
        return "".join(
            p.read_text(errors="replace") for p in sorted(self.tmp.glob("service-*.log"))
        )

    # -- tear-down ----------------------------------------------------------------------
    def close(self) -> None:
        if self.service is not None and self.service.poll() is None:
            self.service.send_signal(signal.SIGTERM)
            try:
                self.service.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.service.kill()
                self.service.wait()
        if self._log_thread is not None:
            self._log_thread.join(timeout=10)
        if self.world_proc is not None:
            if self.world_proc.stdin is not None:
                self.world_proc.stdin.close()  # EOF stops the world
            try:
                self.world_proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.world_proc.kill()
                self.world_proc.wait()
        self.proxies.close()

    def __enter__(self) -> ServiceRun:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _copy(src: IO[bytes] | None, dst: IO[bytes]) -> None:
    """Copy the service's output to its log file until it ends, then close the file."""
    try:
        if src is not None:
            while chunk := os.read(src.fileno(), 65536):
                dst.write(chunk)
                dst.flush()
    finally:
        dst.close()


def _brief(st: dict[str, Any]) -> str:
    if not st:
        return "{}"
    m = st.get("mission") or {}
    robots = [(r.get("name"), r.get("state"), r.get("link")) for r in st.get("robots", [])]
    return json.dumps(
        {k: m.get(k) for k in ("phase", "status", "cells_done", "cells_total", "reason")}
        | {"robots": robots}
    )
