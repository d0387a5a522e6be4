"""`cleanfleet fake-robot`, one virtual Create 2 on a raw TCP port in real time.

Once listening it prints one JSON line, ``{"oi": "socket://HOST:PORT"}``, so a script can
start it with port 0 and connect to the port it got; any pyserial client (and
:func:`oi.link.open_link`) opens that URL like a ser2net bridge to a real robot.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys

from controller.runtime.clock import LoopClock
from controller.sim.endpoints import close_endpoint, serve_device, serve_tcp
from oi.link import DEFAULT_MAX_PENDING, memory_link_pair
from oi.virtual_create2 import VirtualCreate2


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"--listen must be HOST:PORT, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--listen port must be an integer, got {port!r}"
        ) from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"--listen port must be in 0..65535, got {number}")
    return host.strip("[]"), number


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        type=_host_port,
        default=("127.0.0.1", 0),
        metavar="HOST:PORT",
        help="address to listen on; port 0 picks a free one (default 127.0.0.1:0)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the robot's sensor noise")


async def _serve(host: str, port: int, seed: int) -> None:
    host_end, device_end = memory_link_pair()
    # A client that stops reading loses output once a link's worth is queued to it.
    endpoint = await serve_tcp(
        host_end, host, port, max_client_buffer=DEFAULT_MAX_PENDING, read_size=4096
    )
    # The robot lives whether or not anyone is connected.
    robot = asyncio.create_task(serve_device(VirtualCreate2(seed=seed), device_end, LoopClock()))
    print(json.dumps({"oi": endpoint.url}), flush=True)
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, task.cancel)
    try:
        await robot
    finally:
        robot.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await robot
        await close_endpoint(endpoint)
        host_end.close()
        device_end.close()


def run(args: argparse.Namespace) -> int:
    host, port = args.listen
    with contextlib.suppress(asyncio.CancelledError):
        try:
            asyncio.run(_serve(host, port, args.seed))
        except OSError as exc:
            print(f"cleanfleet fake-robot: cannot listen on {host}:{port}: {exc}", file=sys.stderr)
            return 1
    return 0
