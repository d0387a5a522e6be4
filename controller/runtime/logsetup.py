"""Configures structlog logging as JSON lines for journald or pretty on a terminal, one chain
for all.

Under systemd (``JOURNAL_STREAM`` set and stdout is that stream) every line is JSON prefixed
with a syslog priority ``<N>`` so journald files it at the right level.  On a TTY lines are
pretty.  Stdlib loggers (asyncio, serial, ...) go through the same processors.  Repeated
identical events (the same event and robot, e.g. a fault that keeps firing) are rate-limited
so a flapping sensor cannot flood the journal.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import MutableMapping
from typing import Any, TextIO

import structlog

_PRIORITY = {"critical": 2, "error": 3, "warning": 4, "warn": 4, "info": 6, "debug": 7}


def running_under_journald(stream: TextIO) -> bool:
    """True when stdout is the journal stream systemd gave us (JOURNAL_STREAM=dev:inode)."""
    js = os.environ.get("JOURNAL_STREAM", "")
    if not js:
        return False
    try:
        st = os.fstat(stream.fileno())
        dev, ino = (int(x) for x in js.split(":"))
    except (OSError, ValueError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class RateLimiter:
    """Drop repeats of the same (event, robot) within ``window`` seconds; count what was dropped."""

    def __init__(self, window: float = 5.0, burst: int = 3) -> None:
        self.window = window
        self.burst = burst
        self._seen: dict[tuple[str, str], tuple[float, int, int]] = {}

    def __call__(
        self, logger: Any, method: str, event_dict: MutableMapping[str, Any]
    ) -> MutableMapping[str, Any]:
        if method in ("debug",) or event_dict.pop("_no_rate_limit", False):
            return event_dict
        key = (str(event_dict.get("event")), str(event_dict.get("robot", "")))
        now = time.monotonic()  # wall rate limiting, independent of simulated time
        start, count, dropped = self._seen.get(key, (now, 0, 0))
        if now - start > self.window:
            if dropped:
                event_dict["suppressed_repeats"] = dropped
            self._seen[key] = (now, 1, 0)
            return event_dict
        if count >= self.burst:
            self._seen[key] = (start, count, dropped + 1)
            raise structlog.DropEvent
        self._seen[key] = (start, count + 1, dropped)
        if len(self._seen) > 4096:  # bounded memory: forget the oldest keys
            for k in list(self._seen)[:1024]:
                del self._seen[k]
        return event_dict


def _journal_prefix(logger: Any, method: str, event_dict: MutableMapping[str, Any]) -> str:
    return f"<{_PRIORITY.get(method, 6)}>"


def configure_logging(
    level: str = "info", stream: TextIO | None = None, json: bool | None = None
) -> None:
    """Set up structlog and stdlib logging once for the process."""
    out = stream or sys.stdout
    journald = running_under_journald(out)
    use_json = json if json is not None else (journald or not out.isatty())
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        RateLimiter(),
    ]
    if use_json:
        renderer: Any = structlog.processors.JSONRenderer()
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=out.isatty())

    class _Formatter(structlog.stdlib.ProcessorFormatter):
        def format(self, record: logging.LogRecord) -> str:
            line = super().format(record)
            if journald:
                return f"<{_PRIORITY.get(record.levelname.lower(), 6)}>{line}"
            return line

    formatter = _Formatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
    )
    handler = _StreamHandler(out)
    handler.setFormatter(formatter)
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )


class _StreamHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A stream handler that skips the records the rate limiter drops: a foreign record
    (asyncio's, say) goes through the formatter's pre-chain, where DropEvent would otherwise
    escape into whatever logged it."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
        except structlog.DropEvent:
            return
        try:
            self.stream.write(msg + self.terminator)
            self.flush()
        except Exception:
            self.handleError(record)


def set_level(level: str) -> None:
    """Change the level at run time (the control socket's `log level` method)."""
    if level.lower() not in _PRIORITY:
        raise ValueError(f"log level must be one of debug, info, warning, error; got {level!r}")
    logging.getLogger().setLevel(getattr(logging, level.upper()))
