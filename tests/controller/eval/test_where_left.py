"""Tests where the dirt is left in the experiment's tables and in report.json."""

from __future__ import annotations

from typing import Any

import pytest

from controller.eval.runreport import _where
from controller.eval.tables import markdown_table, summarise


def _result(never: float, once: float) -> dict[str, Any]:
    where = {
        "where_never_frac": never,
        "where_once_frac": once,
        "where_more_frac": 0.01,
        "where_band_frac": never / 2,
        "where_interior_frac": never / 2 + once + 0.01,
        "where_floor_never_frac": 0.1,
        "where_floor_once_frac": 0.6,
        "where_total": 1000.0,
    }
    return {
        "duration_s": 300.0,
        "battery_used_pct": 10.0,
        "battery_used_mah": 200.0,
        "coverage": 0.9,
        "all_docked": True,
        "dirt": {"removed": 900.0, "remaining_frac": never + once + 0.01, **where},
    }


def test_the_tables_say_where_the_dirt_is_left() -> None:
    runs = [{"arms": {"c": _result(0.05, 0.03)}}, {"arms": {"c": _result(0.07, 0.01)}}]
    s = summarise(runs, ("c",))
    assert s["c"]["left_never_pct"]["mean"] == pytest.approx(6.0)
    assert s["c"]["floor_never_pct"]["mean"] == pytest.approx(10.0)
    table = markdown_table(s)
    assert "Where the dirt is left" in table
    assert "left on floor never passed (pts)" in table and "6.0 ± 1.4" in table
    # Results from before the split keep the one table.
    runs[0]["arms"]["c"]["dirt"] = {"removed": 1.0, "remaining_frac": 0.1}
    assert "Where the dirt is left" not in markdown_table(summarise(runs, ("c",)))


def test_report_json_gives_where_in_units_and_fractions_of_the_clean() -> None:
    where = {
        "left": 30.0,
        "never": 12.0,
        "once": 10.0,
        "more": 8.0,
        "band": 9.0,
        "interior": 21.0,
        "band_never": 6.0,
        "floor_never_frac": 0.05,
        "floor_once_frac": 0.5,
        "floor_band_frac": 0.1,
    }
    out = _where(where, 600.0)
    assert out["never_frac"] == pytest.approx(0.02) and out["left_frac"] == pytest.approx(0.05)
    assert out["floor_never_frac"] == 0.05
    assert _where(where, 0.0)["left_frac"] == 0.0
