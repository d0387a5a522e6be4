"""The fleet's frozen start-up heap: frozen while any holder runs, given back after the last."""

from __future__ import annotations

import gc

import pytest

from controller.runtime.heap import frozen_heap


@pytest.fixture(autouse=True)
def _unfrozen() -> None:
    gc.unfreeze()  # whatever an earlier test left frozen


def test_nested_holders_share_one_freeze_and_the_last_unfreezes() -> None:
    with frozen_heap() as n:
        assert n > 0 and gc.get_freeze_count() > 0
        with frozen_heap():
            pass
        assert gc.get_freeze_count() > 0  # the outer holder still runs
    assert gc.get_freeze_count() == 0


def test_an_error_inside_still_unfreezes() -> None:
    with pytest.raises(RuntimeError), frozen_heap():
        raise RuntimeError("boom")
    assert gc.get_freeze_count() == 0
