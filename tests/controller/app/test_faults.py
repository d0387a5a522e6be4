"""Drives the real service (`cleanfleet run --speed`, sim-world behind fault proxies, real
sockets) through the faults a deployment's robots have, mid-clean, and checks each from the
outside: the service lives, the mission completes every reachable cell with every robot docked,
and the store holds each cleaned cell once.

The world is the small hall with a cabinet by one wall and a pit in one corner (a keep-out in
the config, as an operator would mark it); at ``SPEED`` times real time a clean takes about a
minute of wall time.
"""

from __future__ import annotations

import math
import random
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from controller.app.control import MAX_CLIENTS
from controller.eval.service_run import ServiceRun
from tests.support.harness import write_small_world

SPEED = 4.0
PIT = [3.7, 2.5, 4.3, 3.1]  # x0, y0, x1, y1: the north-east corner drops off


def _run(tmp_path: Path, **kw: Any) -> ServiceRun:
    world = write_small_world(tmp_path, cliff=PIT, cabinet=True)
    return ServiceRun(tmp_path / "run", world, tmp_path / "small.yaml", speed=SPEED, **kw)


def _sim_s(seconds: float) -> float:
    """Wall seconds for ``seconds`` of simulated time."""
    return seconds / SPEED


def _cells_done(st: dict[str, Any]) -> int:
    m = st.get("mission") or {}
    return int(m.get("cells_done", 0))


def _mission_ok(run: ServiceRun, st: dict[str, Any]) -> None:
    """The mission ended done, with every cell, every robot on its dock."""
    m = st["mission"]
    log_tail = run.service_log()[-4000:]
    assert m["status"] == "done", (m, log_tail)
    assert m["cells_done"] == m["cells_total"] > 0, (m, log_tail)
    states = {r["name"]: r["state"] for r in st["robots"]}
    assert set(states.values()) == {"charging"}, (states, log_tail)
    truth = run.truth()[0]["robots"]
    assert all(r["on_home_base"] for r in truth), [(r["name"], r["pose"]) for r in truth]


def _nothing_lost_or_doubled(run: ServiceRun, st: dict[str, Any]) -> None:
    """The store wrote every row it was given (none dropped, none still held) and none twice."""
    health = st["store"]
    assert health["ok"] and health["rows_dropped"] == 0 and health["rows_held"] == 0, health
    for table in ("cleaning_events", "dirt_observations"):
        doubled = run.store_rows(
            f"SELECT COUNT(*) FROM (SELECT robot, r, c, t FROM {table} "
            "GROUP BY robot, r, c, t HAVING COUNT(*) > 1)"
        )[0][0]
        assert doubled == 0, (table, doubled)


def _last_mission_id(run: ServiceRun) -> int:
    return int(run.store_rows("SELECT MAX(id) FROM missions")[0][0])


def _crowd(run: ServiceRun, n: int) -> list[socket.socket]:
    """``n`` control clients that connect and say nothing; one sends garbage first."""
    out = []
    for i in range(n):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(run.socket))
        if i == 0:
            s.sendall(bytes(random.Random(5).randbytes(300)) + b"\n{not json\n")
        out.append(s)
    return out


@pytest.mark.timeout(420)
def test_link_faults_mid_clean_the_mission_still_completes(tmp_path: Path) -> None:
    """OI link reset, garbage bursts, a stalled laser, a drop to Passive, a reboot, a low
    battery and a crowd of idle and fuzzing control clients, one after another in one clean."""
    run = _run(tmp_path, robots=2, seed=3)
    proxies = run.proxies
    with run:
        run.call("clean")
        run.wait(lambda st: _cells_done(st) >= 6, 120, "the clean under way")
        p = proxies.proxies
        seen: dict[str, Any] = {}
        # 1. The OI bridge resets r1's connection.
        assert proxies.call(p["r1/oi"].reset)
        time.sleep(_sim_s(8))
        # 2. Line noise on r2's stream: 400 random bytes spliced in, twice.
        noise = random.Random(11).randbytes(400)
        proxies.call(p["r2/oi"].garbage, noise)
        time.sleep(_sim_s(2))
        proxies.call(p["r2/oi"].garbage, noise[::-1])
        time.sleep(_sim_s(8))
        # 3. r1's laser goes silent for 6 s (the connection stays up).
        proxies.call(p["r1/laser"].stall, _sim_s(6))
        time.sleep(_sim_s(12))
        # 4. r2 drops to Passive (a Start reached it: someone pressed its Clean button).
        assert proxies.call(p["r2/oi"].to_robot, b"\x80")
        time.sleep(_sim_s(10))
        # 5. Sixteen idle control clients, one of them fuzzing: status still answers.
        crowd = _crowd(run, MAX_CLIENTS)
        seen["status_in_crowd"] = run.status()
        for s in crowd:
            s.close()
        # 6. r1 reboots (a Reset: boot banner, OI off, encoders from zero).
        assert proxies.call(p["r1/oi"].to_robot, b"\x07")
        time.sleep(_sim_s(15))
        # 7. r2's battery falls to 12 %: it must go home and stay there.
        run.world_command({"cmd": "battery", "robot": "r2", "pct": 12})
        st = run.wait_mission_end(300)
        seen["log"] = run.service_log()
        assert run.service is not None and run.service.poll() is None, "the service died"

    _mission_ok(run, st)
    _nothing_lost_or_doubled(run, st)
    assert st["store"]["errors"] == 0, st["store"]
    log = seen["log"]
    by_name = {r["name"]: r for r in st["robots"]}
    r1, r2 = by_name["r1"], by_name["r2"]
    # 1. The reset is an outage the agent acted on (STALE, then its task resumed).
    assert '"cause": "ended"' in log and "link_restored" in log
    assert r1["stats"]["stale_episodes"] >= 2 and r1["stats"]["reopens"] >= 1, r1["stats"]
    # 2. The garbage was skipped and the stream found again, counted.
    assert r2["stats"]["resyncs"] >= 1 and r2["stats"]["skipped_bytes"] >= 400, r2["stats"]
    # 3. The silent laser was restarted.
    assert r1["laser_restarts"] >= 1, r1
    # 4. The drop to Passive was seen (and the robot went back to work: the mission is done).
    assert r2["stats"]["mode_drops"] >= 1, r2["stats"]
    # 5. The crowd did not lock the operator out.
    assert {r["name"] for r in seen["status_in_crowd"]["robots"]} == {"r1", "r2"}
    # 6. The reboot lost r1's pose and the fleet found it again on the map.
    assert r1["stats"]["poses_lost"] >= 1, r1["stats"]
    assert r1["needs_relocalization"] is None and r1["localization"]["start_relocalized"] >= 2
    # 7. The low battery sent r2 home, where it stayed, recharging.
    assert r2["recharging"] or r2["battery_frac"] < 0.5, r2


@pytest.mark.timeout(420)
def test_sigkill_mid_clean_then_restart_finishes_with_nothing_cleaned_twice(
    tmp_path: Path,
) -> None:
    run = _run(tmp_path, robots=2, seed=4)
    with run:
        run.call("clean")
        before_kill = run.wait(lambda st: _cells_done(st) >= 25, 150, "a quarter of the clean")
        first_total = before_kill["mission"]["cells_total"]
        first = _last_mission_id(run)
        assert run.kill(signal.SIGKILL) == -signal.SIGKILL
        # The unit's ExecStopPost=: every robot told Drive 0, then Passive.
        halted = run.halt()
        assert halted.returncode == 0, halted.stdout + halted.stderr
        time.sleep(_sim_s(4))
        a = run.truth()[0]["robots"]
        time.sleep(_sim_s(4))
        b = run.truth()[0]["robots"]
        for ra, rb in zip(a, b, strict=True):
            assert ra["pose"] == rb["pose"], ("still moving after halt", ra["name"])
            assert rb["mode"] in (0, 1), rb
        done_before = {
            (r, c)
            for r, c in run.store_rows(
                "SELECT r, c FROM cleaning_events WHERE mission_id = ?", (first,)
            )
        }
        # systemd's restart: the store closes the dead run's mission as interrupted.
        run.start_service()
        st0 = run.status()
        assert first in st0["interrupted_missions"], st0["interrupted_missions"]
        # Robots off their docks are found on the map, near where they really are.
        st1 = run.wait(
            lambda st: all(
                r["relocalization"] is not None and r["localization"]["matched"] >= 3
                for r in st["robots"]
            ),
            60,
            "every robot relocalized, and its pose settled by three more scans",
        )
        errors = run.pose_errors(st1)
        # Before: robots assumed on their docks, metres off; then searched for, 1.2-7.1 cm
        # (a wall's returns slid into it; a place alike 3 m away taken now and then).
        assert max(errors.values()) < 0.05, errors
        truth = {r["name"]: r["pose"] for r in run.truth()[0]["robots"]}
        for r in st1["robots"]:
            turn = (r["pose"][2] - truth[r["name"]][2] + math.pi) % (2 * math.pi) - math.pi
            assert abs(turn) < math.radians(5), (r["name"], r["pose"], truth[r["name"]])
        run.call("clean")
        st = run.wait_mission_end(300)
        second = _last_mission_id(run)
        log = run.service_log()
    m = st["mission"]
    assert m["status"] == "done", (m, log[-4000:])
    assert m["resumes"] == first
    after = {
        (r, c)
        for r, c in run.store_rows(
            "SELECT r, c FROM cleaning_events WHERE mission_id = ?", (second,)
        )
    }
    # The resumed plan holds exactly the cells the dead run had not recorded cleaned: none
    # twice, none forgotten.  (A robot may still pass over a cleaned cell on its way, as in
    # any clean: such passes are not in the plan.)
    assert m["cells_already_done"] > 0 and done_before, m
    assert m["cells_total"] + m["cells_already_done"] == first_total, (m, first_total)
    assert m["cells_done"] == m["cells_total"] > 0, m
    assert len(after) > 0
    assert {r["state"] for r in st["robots"]} == {"charging"}, st["robots"]


@pytest.mark.timeout(420)
def test_a_full_disk_mid_clean_holds_every_row_and_loses_none(tmp_path: Path) -> None:
    """The disk fills for a few seconds mid-clean: the refused rows wait in memory, the status
    says so, the clean goes on, and once there is room every held row is written, none lost,
    none twice.  (A disk full for 30 s fails the mission and stops the robots, saying why:
    tests/controller/mission/test_store_failure.py, in virtual time.)"""
    run = _run(tmp_path, robots=2, seed=5)
    with run:
        run.call("clean")
        run.wait(lambda st: _cells_done(st) >= 10, 150, "the clean under way")
        run.fill_disk(True)
        full = run.wait(
            lambda st: st["store"]["rows_held"] > 0, 60, "rows held while the disk is full"
        )
        assert not full["store"]["ok"] and full["store"]["rows_dropped"] == 0, full["store"]
        assert "disk" in (full["store"]["last_error"] or ""), full["store"]
        time.sleep(3.0)
        run.fill_disk(False)
        st = run.wait(lambda st: st["store"]["rows_held"] == 0, 30, "the held rows written")
        assert st["store"]["ok"], st["store"]
        st = run.wait_mission_end(300)
        log = run.service_log()
    _mission_ok(run, st)
    _nothing_lost_or_doubled(run, st)
    assert '"event": "store_write_failed"' in log
