"""Opens a robot's OI and laser links by URL, or takes them as handed out in memory by the
simulator."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Mapping

from controller.robot.supervisor import Opener
from oi.link import Link, LinkError, open_link

LaserOpener = Callable[[str], Awaitable[Link]]


class ThroughLink:
    """The wrapped link's URL and dropped-byte count, read and written through, and its writes.

    Read through, not copied: a laser's byte link need not carry them, and then they read as
    blank; and a wrapper's own life (a detach, a delay) resets neither.
    """

    inner: Link

    @property
    def url(self) -> str:
        return str(getattr(self.inner, "url", ""))

    @url.setter
    def url(self, value: str) -> None:
        self.inner.url = value

    @property
    def dropped_bytes(self) -> int:
        return int(getattr(self.inner, "dropped_bytes", 0))

    @dropped_bytes.setter
    def dropped_bytes(self, n: int) -> None:
        self.inner.dropped_bytes = n

    async def write(self, data: bytes) -> None:
        await self.inner.write(data)

    async def drain(self) -> None:
        await self.inner.drain()

    def pending(self) -> int:
        return self.inner.pending()


class KeepOpenLink(ThroughLink):
    """A link that a supervisor may 'close' and 'reopen': an in-memory cable stays plugged in.

    The in-process simulator hands out one host link per device for the whole run; the
    supervisor's reopen-after-failure must not end it, so closing only detaches.
    """

    def __init__(self, inner: Link) -> None:
        self.inner = inner

    async def read(self, max_bytes: int = 4096) -> bytes:
        return await self.inner.read(max_bytes)

    def close(self) -> None:
        return None

    async def aclose(self) -> None:
        return None


def memory_openers(oi: Mapping[str, Link], laser: Mapping[str, Link]) -> tuple[Opener, LaserOpener]:
    """Openers that hand out fixed in-memory links by URL (the in-process simulator's)."""

    async def open_oi(url: str, baudrate: int) -> Link:
        try:
            return KeepOpenLink(oi[url])
        except KeyError:
            raise LinkError(f"no in-memory OI link {url!r}") from None

    async def open_laser(url: str) -> Link:
        try:
            return KeepOpenLink(laser[url])
        except KeyError:
            raise LinkError(f"no in-memory laser link {url!r}") from None

    return open_oi, open_laser


async def default_laser_opener(url: str) -> Link:
    return await open_link(url, 115200)
