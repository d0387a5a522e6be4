"""The dashboard in a real browser (headless Chromium, driven by Playwright) against the real
service (`cleanfleet run --speed`, sim-world behind sockets, scaled time): the page loads with
no console errors, a no-go zone dragged on the map reaches the control socket and the store,
the robots move on the map as they clean, the dirt layers show, the history lists the
mission, a click on a robot's "dock" docks it, and the E-STOP button stops every robot.

Skipped only off CI when Chromium is absent; under CI=true a missing browser fails the test
(``.ci/run`` installs Debian's ``chromium``).  ``CLEANFLEET_SCREENSHOT=docs/dashboard.png``
keeps the page's picture mid-clean there (docs/dashboard.md).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.fleet.keepout import KEEPOUT_KEY
from controller.runtime.store import DB_NAME
from controller.sim.worldfile import DEFAULT_WORLD, keepout_of
from tests.support.service import start_world, write_config

SPEED = 4.0
#: The docs' picture is taken at a lower speed: on a loaded machine the localizer keeps up.
SCREENSHOT_SPEED = 2.0
CHROMIUM = "/usr/bin/chromium"
# What the machine's notes say a headless Chromium needs here: no sandbox as root, and none of
# the background connections a closed network refuses.
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _browser_or_skip() -> Any:
    missing = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "the playwright package is not installed (pip install -e '.[test]')"
    if missing is None and not os.path.exists(CHROMIUM):
        missing = f"{CHROMIUM} is missing (apt-get install -y chromium)"
    if missing is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI runs the browser tests: {missing}")
        pytest.skip(missing)
    return sync_playwright


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(what: str, cond: Callable[[], Any], timeout_s: float, step_s: float = 0.25) -> Any:
    end = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout_s:.0f} s: {what}")
        time.sleep(step_s)


# Its waits add up to more than the suite's 300 s per test; it takes about a minute on a
# quiet 2-core machine.
@pytest.mark.timeout(1500)  # the docs picture waits longer at half the speed
def test_dashboard_in_chromium_shows_the_fleet_and_steers_it() -> None:
    sync_playwright = _browser_or_skip()
    tmp = Path(tempfile.mkdtemp(prefix="cf-web-", dir="/tmp"))
    port = _free_port()
    # A picture for the docs shows a clean well under way; the test needs only a few cells.
    for_docs = bool(os.environ.get("CLEANFLEET_SCREENSHOT"))
    speed = SCREENSHOT_SPEED if for_docs else SPEED
    world_proc, world = start_world("--robots", "2", "--speed", str(speed), "--seed", "3")
    # The factory's drop-offs as keep-out zones, as `cleanfleet sim` marks them.
    keepout = [
        f"[[keepout]]\nx0 = {a}\ny0 = {b}\nx1 = {c}\ny1 = {d}"
        for a, b, c, d in keepout_of(DEFAULT_WORLD)
    ]
    cfg = write_config(tmp, world, *keepout, "[dashboard]", f"port = {port}")
    service = subprocess.Popen(
        [sys.executable, "-m", "controller", "run", "--config", str(cfg), "--speed", str(speed)],
        stdout=subprocess.DEVNULL,
        stderr=(tmp / "service.log").open("w"),
    )
    errors: list[str] = []
    cells_for_shot = 120 if for_docs else 20
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                str(tmp / "chromium"),
                executable_path=CHROMIUM,
                headless=True,
                args=FLAGS,
                viewport={"width": 1400, "height": 820},
            )
            page = ctx.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            url = f"http://127.0.0.1:{port}/"
            _wait("the service's dashboard answers", lambda: _answers(page, url), 60, 0.5)

            def states() -> dict[str, str]:
                return dict(
                    page.eval_on_selector_all(
                        "#robots tbody tr",
                        "rows => rows.map(r => [r.dataset.robot, r.dataset.state])",
                    )
                )

            def poses() -> dict[str, tuple[float, float]]:
                got = page.eval_on_selector_all(
                    "#overlay g.robot",
                    "gs => gs.filter(g => g.dataset.x).map(g => [g.dataset.robot, +g.dataset.x, +g.dataset.y])",
                )
                return {name: (x, y) for name, x, y in got}

            _wait("both robots on their docks", lambda: set(states().values()) == {"charging"}, 90)
            assert page.locator("#link").inner_text() == "live"
            start = _wait("both robots drawn on the map", lambda: len(poses()) == 2 and poses(), 30)

            # A no-go zone dragged on the map, before the clean: the control socket lists it
            # and the store keeps it.
            zone_m = _drag_zone(page, (2.0, 2.0), (3.0, 2.6))
            _wait("the zone drawn", lambda: page.locator("#zones rect.operator").count() == 1, 10)
            listed = subprocess.run(
                [sys.executable, "-m", "controller", "keepout", "--socket", str(tmp / "run" / "control.sock")],
                capture_output=True, text=True, timeout=60, check=True,
            )  # fmt: skip
            (got,) = json.loads(listed.stdout)["operator"]
            assert all(abs(a - b) < 0.05 for a, b in zip(got, zone_m, strict=True)), (got, zone_m)
            with sqlite3.connect(tmp / "state" / DB_NAME) as db:
                (stored,) = db.execute(
                    "SELECT value FROM meta WHERE key = ?", (KEEPOUT_KEY,)
                ).fetchone()
            assert json.loads(stored) == [got]

            page.click("#fleet-buttons button[data-method=clean]")
            _wait(
                "the mission cleans",
                lambda: page.get_attribute("#phase", "data-phase") == "clean",
                120,
            )

            def moved() -> bool:
                now = poses()
                return all(
                    (now[n][0] - start[n][0]) ** 2 + (now[n][1] - start[n][1]) ** 2 > 0.5**2
                    for n in start
                )

            _wait("every robot moves on the map", moved, 90)
            # The expected dirt, then what the passes left, drawn from the dirt map it serves.
            page.select_option("#dirt-layer", "expected")
            _wait(
                "the dirt map fetched",
                lambda: page.evaluate("!!(view.dirt && view.dirt.expected)"),
                20,
            )
            assert "darkest" in page.inner_text("#dirt-scale")
            # The phase's own progress: the clean's cells and an ETA.
            assert " cells" in page.inner_text("#cells") and "to go" in page.inner_text("#eta")
            _wait(
                "cells done drawn",
                lambda: page.evaluate("Object.values(view.done).flat().length") >= cells_for_shot,
                900 if for_docs else 180,
            )
            page.select_option("#dirt-layer", "left")
            _wait("the dirt left shown", lambda: " left (" in page.inner_text("#dirt-scale"), 20)
            shot = os.environ.get("CLEANFLEET_SCREENSHOT") or str(tmp / "dashboard.png")
            page.screenshot(path=shot)
            # The history lists the store's missions (this one, running).
            page.click("#history-load")
            _wait("the mission listed", lambda: page.locator("#missions tbody tr").count() >= 1, 10)

            # One robot home by its row's button; the other goes on cleaning.
            page.click('#robots tr[data-robot="r1"] button[data-method=dock]')
            _wait("the reply to dock r1", lambda: page.get_attribute("#reply", "data-done"), 10)
            assert "error" not in (page.get_attribute("#reply", "class") or ""), page.inner_text(
                "#reply"
            )
            _wait("r1 docked (charging)", lambda: states()["r1"] == "charging", 240)
            # Not stopped with r1: r2 cleans on (it may be idle for a moment between rounds,
            # when a loaded machine's stale link or a skipped cell makes the fleet replan).
            _wait("r2 cleaning on", lambda: states()["r2"] == "clean", 60)

            page.click("#estop")
            _wait("every robot e-stopped", lambda: set(states().values()) == {"estop"}, 5, 0.05)
            # Stopped means stopped: once the last state message before the stop has passed,
            # nobody moves on the map (a few cm of pose correction by the localizer allowed).
            time.sleep(1.0)
            held = poses()
            time.sleep(1.5)
            after = poses()
            drift = {n: abs(after[n][0] - held[n][0]) + abs(after[n][1] - held[n][1]) for n in held}
            assert all(d < 0.15 for d in drift.values()), drift
            ctx.close()
        assert not errors, errors
    finally:
        service.send_signal(signal.SIGTERM)
        try:
            service.wait(30)
        except subprocess.TimeoutExpired:
            service.kill()
        world_proc.terminate()
        world_proc.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    assert service.returncode == 0


def _drag_zone(page: Any, a: tuple[float, float], b: tuple[float, float]) -> list[float]:
    """Drag a no-go zone from map point ``a`` to ``b`` (metres) with the mouse; the zone in
    metres as the page computed it from the pixels."""
    page.click("#nogo-draw")
    box = page.locator("#overlay").bounding_box()
    pa, pb = (page.evaluate(f"[view.T.x({x}), view.T.y({y})]") for x, y in (a, b))
    page.mouse.move(box["x"] + pa[0], box["y"] + pa[1])
    page.mouse.down()
    page.mouse.move(box["x"] + (pa[0] + pb[0]) / 2, box["y"] + (pa[1] + pb[1]) / 2)
    page.mouse.move(box["x"] + pb[0], box["y"] + pb[1])
    page.mouse.up()
    return [min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])]


def _answers(page: Any, url: str) -> bool:
    try:
        page.goto(url, timeout=5000)
    except Exception:  # the service is still starting: connection refused
        return False
    return True
