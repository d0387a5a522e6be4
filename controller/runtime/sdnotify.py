"""Speaks systemd's notify protocol (READY, STATUS, WATCHDOG, STOPPING) in a few lines of stdlib.

``NOTIFY_SOCKET`` is a datagram socket path, or an abstract socket when it starts with ``@``.
Outside systemd (no ``NOTIFY_SOCKET``) every call is a cheap no-op, so the same code runs in
a terminal, in tests and under the service manager.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends sd_notify messages; remembers what it sent (tests and `status` read it)."""

    def __init__(self, address: str | None = None) -> None:
        self.address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.sent: list[str] = []
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            # Never block the event loop on a full receive queue (a busy or hung manager):
            # a dropped STATUS or WATCHDOG is harmless, a frozen fleet is not.
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @staticmethod
    def watchdog_interval() -> float | None:
        """Half the watchdog period systemd asked for (WATCHDOG_USEC), in seconds."""
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
            return None
        try:
            return max(0.05, int(usec) / 2e6)
        except ValueError:
            return None

    def notify(self, message: str) -> bool:
        self.sent.append(message)
        if self._sock is None or not self.address:
            return False
        addr = self.address
        target = "\0" + addr[1:] if addr.startswith("@") else addr
        try:
            self._sock.sendto(message.encode("utf-8", "replace"), target)
        except OSError:
            # The manager went away or the socket is full: health reporting must never crash
            # the fleet; systemd's watchdog notices silence by itself.
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        # STATUS is one line in systemctl status; keep it short and newline-free.
        return self.notify("STATUS=" + text.replace("\n", " ")[:400])

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
