"""Tests the virtual URG-04LX's geometry in an analytic room, noise, error codes, and laser and
stream rules."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from controller.lidar.scip_host import (
    Event,
    Parameters,
    ScanReply,
    ScipClient,
    StatusInfo,
    StatusReply,
    TimeReply,
    VersionInfo,
)
from controller.lidar.urg import (
    AFRT,
    AMAX,
    AMIN,
    CODE_BEYOND_RANGE,
    CODE_FAR,
    CODE_LOW_INTENSITY,
    CODE_NON_MEASURABLE,
    READY_AFTER_US,
    VirtualURG04LX,
    step_angles,
)

HALF_SIDE_MM = 2000.0  # a 4 m square room, sensor at its centre


def square_room(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Distance to the walls of the room: 2 m / cos of the angle to the nearest wall normal."""
    return HALF_SIDE_MM / np.maximum(np.abs(np.cos(angles)), np.abs(np.sin(angles)))


def accuracy_mm(true_mm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The data-sheet bound plus half a millimetre of integer rounding."""
    return np.where(true_mm <= 1000.0, 10.0, 0.01 * true_mm) + 0.5


def run(urg: VirtualURG04LX, client: ScipClient, data: bytes, seconds: float) -> list[Event]:
    urg.receive(data)
    urg.step(seconds)
    return client.feed(urg.output())


def scans(events: list[Event]) -> list[ScanReply]:
    return [e for e in events if isinstance(e, ScanReply)]


def test_step_angles_follow_the_reference() -> None:
    a = step_angles()
    assert a.size == 682
    assert a[AFRT - AMIN] == 0.0
    assert np.degrees(a[0]) == pytest.approx(-119.53125)
    assert np.degrees(a[-1]) == pytest.approx(119.8828125)
    assert np.all(np.diff(a) > 0)  # CCW with increasing step


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_square_room_ranges_match_geometry_within_noise(seed: int) -> None:
    urg, client = VirtualURG04LX(square_room, seed=seed), ScipClient()
    evs = scans(run(urg, client, client.start_md(AMIN, AMAX, 1, 0, 5), 1.0))
    assert len(evs) == 5
    true = square_room(step_angles())
    for ev in evs:
        err = ev.ranges_mm - true
        assert np.all(np.abs(err) <= accuracy_mm(true))
        assert np.abs(err).max() > 0  # noise is there
    # Straight ahead the wall is 2 m away; at ±45° (steps 256, 512) the corners, 2√2 m.
    front = np.array([e.ranges_mm[AFRT - AMIN] for e in evs])
    corner = np.array([e.ranges_mm[512 - AMIN] for e in evs])
    assert np.all(np.abs(front - 2000) <= 20.5)
    assert np.all(np.abs(corner - 2000 * np.sqrt(2)) <= 29)


def test_noise_statistics_are_unbiased_and_near_the_spec() -> None:
    urg = VirtualURG04LX(lambda a: np.full(a.shape, 3000.0), seed=5)
    errs = np.concatenate([urg.measure()[AMIN : AMAX + 1] - 3000 for _ in range(50)])
    assert abs(errs.mean()) < 1.0
    assert 7.0 < errs.std() < 11.0  # bound 30 mm at 3σ
    assert np.abs(errs).max() <= 30
    quiet = VirtualURG04LX(lambda a: np.full(a.shape, 3000.0), noise_mm=0, noise_frac=0)
    assert np.all(quiet.measure()[AMIN : AMAX + 1] == 3000)


def test_same_seed_same_scans_other_seed_other_scans() -> None:
    a = VirtualURG04LX(square_room, seed=3).measure()
    b = VirtualURG04LX(square_room, seed=3).measure()
    c = VirtualURG04LX(square_room, seed=4).measure()
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_error_codes_for_no_return() -> None:
    def scene(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        r = np.full(angles.shape, 3000.0)
        r[angles < -1.0] = np.inf  # open space: nothing hit
        r[angles > 1.0] = 7000.0  # a wall past 5.6 m
        r[np.abs(angles) < 0.05] = 10.0  # something touching the window
        return r

    raw = VirtualURG04LX(scene, noise_mm=0, noise_frac=0).measure()
    a = step_angles()
    window = raw[AMIN : AMAX + 1]
    assert np.all(window[a < -1.0] == CODE_FAR)
    assert np.all(window[a > 1.0] == CODE_BEYOND_RANGE)
    assert np.all(window[np.abs(a) < 0.05] == CODE_NON_MEASURABLE)
    assert np.all(raw[:AMIN] == CODE_NON_MEASURABLE) and np.all(raw[AMAX + 1 :] == 19)
    assert np.all(window[(a > -0.9) & (a < 0.9) & (np.abs(a) > 0.06)] == 3000)


def test_dropouts_are_low_intensity_codes() -> None:
    urg = VirtualURG04LX(square_room, dropout=0.1, seed=1)
    raw = urg.measure()[AMIN : AMAX + 1]
    lost = raw == CODE_LOW_INTENSITY
    assert 30 < lost.sum() < 110
    assert np.all(raw[~lost] >= 2000 - 21)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"noise_mm": -1.0}, "noise_mm"),
        ({"noise_frac": 1.5}, "noise_frac"),
        ({"dropout": 2.0}, "dropout"),
    ],
)
def test_constructor_rejects_out_of_range(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        VirtualURG04LX(square_room, **kwargs)  # type: ignore[arg-type]


def test_step_rejects_negative_time() -> None:
    with pytest.raises(ValueError, match="dt"):
        VirtualURG04LX(square_room).step(-0.1)


def test_range_fn_shape_is_checked() -> None:
    with pytest.raises(ValueError, match="range_fn"):
        VirtualURG04LX(lambda a: np.zeros(3)).measure()


def test_gd_needs_the_laser_on() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    (off,) = run(urg, client, client.get_scan_gd(AMIN, AMAX), 0.2)
    assert isinstance(off, StatusReply) and off.status == "10"
    evs = run(urg, client, client.laser_on() + client.get_scan_gd(AMIN, AMAX, 4), 0.0)
    assert [type(e) for e in evs] == [StatusReply]  # BM ok; GD waits for the revolution
    (gd,) = run(urg, client, b"", 0.1)
    assert isinstance(gd, ScanReply) and gd.command == "GD" and gd.ranges_mm.size == 171
    again = run(urg, client, client.laser_on(), 0.0)
    assert isinstance(again[0], StatusReply) and again[0].status == "02"
    assert urg.scans_measured == 1  # the laser alone ray-casts nothing


def test_md_streams_count_scans_every_interval_then_turns_the_laser_off() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    evs = run(urg, client, client.start_md(AMIN, AMAX, 1, 2, 4), 2.0)
    ack, *rest = evs
    assert isinstance(ack, StatusReply) and ack.status == "00"
    got = scans(rest)
    assert [s.remaining for s in got] == [3, 2, 1, 0]
    assert np.diff([s.timestamp_ms for s in got]).tolist() == [300, 300, 300]
    assert not urg.server.laser_on
    (ii,) = run(urg, client, client.request_status(), 0.0)
    assert isinstance(ii, StatusInfo) and ii.fields["LASR"] == "OFF"


def test_md_data_comes_from_revolutions_after_the_command() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    urg.step(0.05)  # mid-revolution
    evs = scans(run(urg, client, client.start_md(AMIN, AMAX, 1, 0, 1), 0.3))
    assert [s.timestamp_ms for s in evs] == [100]
    # It arrives once the mirror passed step 768.
    urg2, client2 = VirtualURG04LX(square_room), ScipClient()
    urg2.step(0.05)
    assert not scans(run(urg2, client2, client2.start_md(AMIN, AMAX, 1, 0, 1), 0.125))
    assert scans(run(urg2, client2, b"", 0.001))


def test_qt_stops_a_forever_stream_and_rs_resets_the_timer() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    evs = scans(run(urg, client, client.start_md(AMIN, AMAX, 1, 0, 0), 1.0))
    assert len(evs) == 10 and all(s.remaining == 0 for s in evs)
    assert not scans(run(urg, client, client.quit(), 1.0))
    assert not urg.server.laser_on
    evs = scans(run(urg, client, client.reset() + client.start_md(AMIN, AMAX, 1, 0, 1), 0.3))
    assert len(evs) == 1 and evs[0].timestamp_ms < 100  # timer restarted at RS


def test_timestamps_wrap_at_24_bits() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    urg.step(((1 << 24) - 250) / 1000)
    stamps = [s.timestamp_ms for s in scans(run(urg, client, client.start_md(0, 768), 0.6))]
    assert stamps[0] > stamps[-1] and max(stamps) < (1 << 24)
    assert all((b - a) % (1 << 24) == 100 for a, b in itertools.pairwise(stamps))


def test_time_adjust_mode_reads_the_timer() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    urg.step(1.5)
    evs = run(urg, client, client.time_mode(0) + client.time_mode(1), 0.0)
    assert isinstance(evs[1], TimeReply) and evs[1].timestamp_ms == 1500


def test_identity_replies() -> None:
    urg, client = VirtualURG04LX(square_room, serial="H0000042"), ScipClient()
    vv, pp = run(urg, client, client.request_version() + client.request_parameters(), 0.0)
    assert isinstance(vv, VersionInfo) and vv.fields["PROD"] == "SOKUIKI Sensor URG-04LX"
    assert vv.fields["SERI"] == "H0000042" and vv.fields["PROT"] == "SCIP 2.0"
    assert isinstance(pp, Parameters) and (pp.amin, pp.amax, pp.afrt) == (AMIN, AMAX, AFRT)


@given(
    st.integers(0, 9),
    st.lists(st.floats(0.0, 0.35), min_size=1, max_size=30),
)
@example(0, [0.35] * 10)  # every revolution: the plain 10 Hz cadence
def test_cadence_is_independent_of_how_time_is_stepped_and_skips_are_never_measured(
    interval: int, dts: list[float]
) -> None:
    """MD's scan interval k: one revolution in k + 1 is sent, on the same 100 ms grid however
    time is stepped, and the skipped ones are never measured (the simulator's saving)."""
    urg, client = VirtualURG04LX(square_room), ScipClient()
    urg.receive(client.start_md(AMIN, AMAX, 1, interval, 0))
    events: list[Event] = []
    for dt in dts:
        urg.step(dt)
        events += client.feed(urg.output())
    elapsed_us = sum(round(dt * 1e6) for dt in dts)
    revolutions = max(0, (elapsed_us - READY_AFTER_US) // 100_000 + 1)
    expected = -(-revolutions // (interval + 1))  # revolutions 0, k+1, 2(k+1), ...
    got = scans(events)
    assert [s.timestamp_ms for s in got] == [100 * (interval + 1) * k for k in range(expected)]
    assert urg.scans_measured == expected
    # At most one more: the revolution in progress, measured when its front beam passed.
    assert expected <= urg.revolutions_taken <= expected + 1


def test_a_gd_during_a_skipping_stream_still_gets_the_next_revolution() -> None:
    urg, client = VirtualURG04LX(square_room), ScipClient()
    run(urg, client, client.start_md(AMIN, AMAX, 1, 9, 0), READY_AFTER_US / 1e6)
    # Revolution 0 went to the stream; the next nine are skipped by it but one is asked for.
    run(urg, client, b"", 0.1)
    taken = urg.revolutions_taken
    evs = run(urg, client, client.get_scan_gd(AMIN, AMAX), 0.1)
    assert [e.command for e in scans(evs)] == ["GD"]
    assert urg.revolutions_taken == taken + 1
