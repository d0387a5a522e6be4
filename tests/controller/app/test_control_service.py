"""The real service (`cleanfleet run --speed`, sim-world behind sockets, scaled time) under a
crowd of idle control clients and garbage: estop still answers within 100 ms and stops the
robots; the service lives and exits 0 on SIGTERM."""

from __future__ import annotations

import asyncio
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.app.control import MAX_CLIENTS, ControlClient
from tests.support.service import start_world, write_config

SPEED = 3.0


async def _crowd_then_estop(sock: Path) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    # Wait until the service's robots are up.
    c = await ControlClient.connect(sock)
    end = loop.time() + 60
    while True:
        st = (await c.call("status"))["result"]
        if all(r.get("link") == "streaming" for r in st["robots"]):
            break
        assert loop.time() < end, st
        await asyncio.sleep(0.2)
    await c.close()
    idle = [await asyncio.open_unix_connection(str(sock)) for _ in range(MAX_CLIENTS)]
    # Garbage on one of them: an error reply, the connection and the service go on.
    _r, w = idle[0]
    w.write(b"\x00\xff{not json\n" + b'{"method": 5}\n')
    await w.drain()
    await asyncio.sleep(0.2)
    t0 = loop.time()
    op = await ControlClient.connect(sock)
    reply = await op.call("estop", timeout=5)
    took = loop.time() - t0
    denied = await op.call("clean")
    await asyncio.sleep(0.5)
    after = (await op.call("status"))["result"]
    await op.close()
    for _r, w in idle:
        w.close()
    return {"took": took, "estop": reply, "denied": denied, "after": after}


def test_estop_answers_a_crowded_service_within_100ms() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="cf-cs-", dir="/tmp"))
    world_proc, world = start_world("--robots", "2", "--speed", str(SPEED), "--seed", "5")
    service = subprocess.Popen(
        [sys.executable, "-m", "controller", "run", "--config", str(write_config(tmp, world, "[[keepout]]", "x0 = 20.0\ny0 = 20.0\nx1 = 21.0\ny1 = 21.0")),
         "--speed", str(SPEED)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        sock = tmp / "run" / "control.sock"
        end = time.monotonic() + 60
        while not sock.exists():
            assert service.poll() is None, f"service exited early with {service.returncode}"
            assert time.monotonic() < end, "no control socket within 60 s"
            time.sleep(0.1)
        out = asyncio.run(_crowd_then_estop(sock))
        print(f"estop through {MAX_CLIENTS} idle clients: {out['took'] * 1000:.1f} ms")
        assert out["took"] < 0.1, out["took"]
        assert set(out["estop"]["result"].values()) == {"estop"}, out["estop"]
        assert "reserved slot" in out["denied"]["error"]["message"]
        assert all(r["state"] == "estop" for r in out["after"]["robots"]), out["after"]
        assert service.poll() is None
        service.send_signal(signal.SIGTERM)
        assert service.wait(timeout=15) == 0
        assert not sock.exists()
    finally:
        if service.poll() is None:
            service.kill()
        world_proc.terminate()
        try:
            world_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            world_proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
