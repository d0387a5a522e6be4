"""Logs are JSON lines with journald priorities under systemd, with one chain for stdlib loggers and
repeated events rate-limited."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest
import structlog

from controller.runtime.logsetup import (
    RateLimiter,
    configure_logging,
    running_under_journald,
    set_level,
)


def _journal_env(monkeypatch: pytest.MonkeyPatch, f: object) -> None:
    st = os.fstat(f.fileno())  # type: ignore[attr-defined]
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")


def test_journald_lines_are_json_with_priority(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with (tmp_path / "out").open("w+") as f:
        _journal_env(monkeypatch, f)
        assert running_under_journald(f)
        configure_logging("info", stream=f)
        structlog.get_logger("t").bind(robot="r1").warning("cliff", sensor="front_left")
        logging.getLogger("asyncio").error("loop trouble")
        structlog.get_logger("t").debug("hidden")
        f.flush()
        f.seek(0)
        lines = f.read().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("<4>") and lines[1].startswith("<3>")
    first = json.loads(lines[0][3:])
    assert first["event"] == "cliff" and first["robot"] == "r1" and first["level"] == "warning"
    assert json.loads(lines[1][3:])["event"] == "loop trouble"


def test_not_journald_without_matching_stream(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("JOURNAL_STREAM", "1:2")
    with (tmp_path / "o").open("w") as f:
        assert not running_under_journald(f)


def test_repeats_are_rate_limited() -> None:
    rl = RateLimiter(window=60.0, burst=3)
    passed = 0
    for _ in range(50):
        try:
            rl(None, "warning", {"event": "bump", "robot": "r2"})
            passed += 1
        except structlog.DropEvent:
            pass
    assert passed == 3
    # Another robot's event is not suppressed by r2's flood.
    assert rl(None, "warning", {"event": "bump", "robot": "r3"})["robot"] == "r3"


def test_set_level_rejects_unknown() -> None:
    set_level("debug")
    assert logging.getLogger().level == logging.DEBUG
    with pytest.raises(ValueError, match="log level must be one of"):
        set_level("loud")
    set_level("info")
