"""HoldUps: which time an emulator held up leaves out of its modules' physics, and when it must not."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from virtual_bus.hold_up import HoldUps

WATCHDOG_S = 0.020


def test_a_hold_up_with_nothing_on_the_bus_is_left_out_up_to_now() -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(10.000, 10.060)  # 60 ms, longer than the watchdog
    assert h.left_out(physics_s=5.0, from_s=10.000, to_s=10.0605) == pytest.approx(0.060)


def test_a_frame_sent_before_the_hold_up_leaves_it_for_the_next_frame() -> None:
    """The first frame read after a freeze was in flight before it: it acts at its time, and the
    freeze is settled by the next one, stamped after it."""
    h = HoldUps(WATCHDOG_S)
    h.held(10.000, 10.060)
    assert h.left_out(5.0, from_s=10.001, to_s=9.9995) == 0.0  # older than the physics
    assert h.left_out(5.0, from_s=9.998, to_s=9.9995) == 0.0  # newer, but before the hold-up
    assert h.left_out(5.0, from_s=9.9995, to_s=10.0602) == pytest.approx(0.060)


def test_frames_the_bus_carried_during_the_hold_up_act_at_their_times() -> None:
    """The host ran while this process did not: only the time before its first frame is left out;
    the frames after it are caught up one by one, and no later gap counts as the hold-up."""
    h = HoldUps(WATCHDOG_S)
    h.held(10.000, 10.070)
    assert h.left_out(5.0, from_s=10.000, to_s=10.002) == pytest.approx(0.002)
    assert h.left_out(5.001, from_s=10.002, to_s=10.003) == 0.0


def test_hold_ups_are_left_out_once_per_watchdog_period_of_physics() -> None:
    """However often this process is held up, the physics runs a watchdog period between two
    hold-ups left out: a host silent that long trips the watchdogs."""
    h = HoldUps(WATCHDOG_S)
    h.held(1.0, 1.03)
    assert h.left_out(0.5, 1.0, 1.03) == pytest.approx(0.03)
    h.held(1.04, 1.07)
    assert h.left_out(0.5 + WATCHDOG_S / 2, 1.04, 1.07) == 0.0  # caught up
    h.held(1.10, 1.13)
    assert h.left_out(0.5 + WATCHDOG_S, 1.10, 1.13) == pytest.approx(0.03)


def test_hold_ups_not_yet_settled_merge() -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(1.000, 1.010)
    h.held(1.010, 1.050)  # seen again by the wait that followed
    assert h.left_out(0.5, 1.000, 1.060) == pytest.approx(0.050)


times = st.floats(0.0, 1.0, allow_nan=False)


@given(start=times, length=st.floats(0.0, 0.2), from_s=times, to_s=times, physics_s=times)
def test_never_more_than_the_hold_up_nor_the_gap_to_catch_up(
    start: float, length: float, from_s: float, to_s: float, physics_s: float
) -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(start, start + length)
    left = h.left_out(physics_s, from_s, to_s)
    assert 0.0 <= left <= length + 1e-12
    assert left <= max(to_s - from_s, 0.0) + 1e-12
