"""Tests sd_notify against a fake NOTIFY_SOCKET: path and abstract addresses, message order."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from controller.runtime.sdnotify import Notifier


def _recv_all(sock: socket.socket) -> list[str]:
    out = []
    sock.setblocking(False)
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_arrive_in_order(tmp_path: Path, abstract: bool) -> None:
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"cleanfleet-test-{os.getpid()}"
        srv.bind("\0" + name)
        address = "@" + name
    else:
        address = str(tmp_path / "notify.sock")
        srv.bind(address)
    n = Notifier(address)
    assert n.enabled
    n.status("connecting r1 r2")
    n.ready("3 robots up")
    n.watchdog()
    n.stopping("bye")
    got = _recv_all(srv)
    assert got == [
        "STATUS=connecting r1 r2",
        "READY=1\nSTATUS=3 robots up",
        "WATCHDOG=1",
        "STOPPING=1\nSTATUS=bye",
    ]
    n.close()
    srv.close()


def test_no_socket_is_a_noop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and n.ready() is False and n.sent == ["READY=1"]


def test_watchdog_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert Notifier.watchdog_interval() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert Notifier.watchdog_interval() is None


def test_vanished_manager_does_not_raise(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "gone.sock"))
    assert n.watchdog() is False


def test_a_full_manager_queue_never_blocks(tmp_path: Path) -> None:
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(tmp_path / "n.sock"))  # bound, never read: its queue fills up
    n = Notifier(str(tmp_path / "n.sock"))
    results = [n.status("x" * 300) for _ in range(5000)]
    assert results[0] is True and results[-1] is False  # later messages dropped, no hang
    n.close()
    srv.close()
