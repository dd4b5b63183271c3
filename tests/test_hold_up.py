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
    assert h.leave_out_between(physics_s=5.0, from_s=10.000, to_s=10.0605) == pytest.approx(0.060)


def test_a_frame_sent_before_the_hold_up_leaves_it_for_the_next_frame() -> None:
    """The first frame read after a freeze was in flight before it: it acts at its time, and the
    freeze is settled by the next one, stamped after it."""
    h = HoldUps(WATCHDOG_S)
    h.held(10.000, 10.060)
    assert h.leave_out_between(5.0, from_s=10.001, to_s=9.9995) == 0.0  # older than the physics
    assert h.leave_out_between(5.0, from_s=9.998, to_s=9.9995) == 0.0  # newer, but before the hold-up
    assert h.leave_out_between(5.0, from_s=9.9995, to_s=10.0602) == pytest.approx(0.060)


def test_frames_the_bus_carried_during_the_hold_up_act_at_their_times() -> None:
    """The host ran while this process did not: only the time before its first frame is left out;
    the frames after it are caught up one by one, and no later gap counts as the hold-up."""
    h = HoldUps(WATCHDOG_S)
    h.held(10.000, 10.070)
    assert h.leave_out_between(5.0, from_s=10.000, to_s=10.002) == pytest.approx(0.002)
    assert h.leave_out_between(5.01, from_s=10.002, to_s=10.003) == 0.0  # settled (the guard would allow it)


def test_a_hold_up_the_physics_passed_leaves_nothing_out_later() -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(1.000, 1.030)
    assert h.leave_out_between(5.0, from_s=2.000, to_s=2.050) == 0.0  # a later gap is the host's own
    assert h.leave_out_between(5.0, from_s=2.050, to_s=2.100) == 0.0


def test_after_a_hold_up_left_out_the_physics_lives_as_long_again_before_the_next() -> None:
    """However often this process is held up, it lives as much time as it leaves out (a watchdog
    period at most): a host silent that long trips the watchdogs. A short hold-up holds the
    next one back only as long as itself."""
    h = HoldUps(WATCHDOG_S)
    assert h.leave_out(0.500, 0.030) == pytest.approx(0.030)
    assert h.leave_out(0.500 + WATCHDOG_S / 2, 0.030) == 0.0  # caught up
    assert h.leave_out(0.500 + WATCHDOG_S, 0.003) == pytest.approx(0.003)
    assert h.leave_out(0.500 + WATCHDOG_S + 0.002, 0.060) == 0.0
    assert h.leave_out(0.500 + WATCHDOG_S + 0.003, 0.060) == pytest.approx(0.060)


def test_a_process_held_up_again_and_again_lives_half_the_time_at_least() -> None:
    """Every wake-up 3 ms late, nothing on the bus (a silent host): the physics still runs at half
    the wall clock's rate or faster, so the watchdog trips within 40 ms."""
    h = HoldUps(WATCHDOG_S)
    physics_s = 0.0
    for _ in range(100):
        physics_s += 0.003 - h.leave_out(physics_s, 0.003)
    assert physics_s >= 0.5 * 100 * 0.003


def test_hold_ups_not_yet_settled_merge() -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(1.000, 1.010)
    h.held(1.010, 1.050)  # seen again by the wait that followed
    assert h.leave_out_between(0.5, 1.000, 1.060) == pytest.approx(0.050)


times = st.floats(0.0, 1.0, allow_nan=False)


@given(start=times, length=st.floats(0.0, 0.2), from_s=times, to_s=times, physics_s=times)
def test_never_more_than_the_hold_up_nor_the_gap_to_catch_up(
    start: float, length: float, from_s: float, to_s: float, physics_s: float
) -> None:
    h = HoldUps(WATCHDOG_S)
    h.held(start, start + length)
    left = h.leave_out_between(physics_s, from_s, to_s)
    assert 0.0 <= left <= length + 1e-12
    assert left <= max(to_s - from_s, 0.0) + 1e-12
