"""FrameAge: a frame's age from its receive timestamp, whatever clock the interface stamps with."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from virtual_bus.frame_age import FrameAge

delays = st.lists(st.floats(0.0, 0.05), min_size=1, max_size=60)  # transport delay + stalls [s]
gaps = st.floats(1e-4, 0.3)  # time between frames [s]
offsets = st.floats(-2e9, 2e9)  # the timestamp clock minus the reader's clock [s]


def _ages(delays_s: list[float], gap_s: float, offset_s: float) -> list[float | None]:
    age = FrameAge(window_s=1.0)
    now = 1000.0
    out = []
    for d in delays_s:
        now += gap_s
        out.append(age.age_s(now - d + offset_s + 3e9, now))  # + 3e9 keeps every timestamp > 0
    return out


@given(delays, gaps, offsets, offsets)
def test_a_constant_clock_offset_cancels(delays_s: list[float], gap_s: float, a: float, b: float) -> None:
    """Epoch stamps, an adapter's own clock or another host's: the same frames get the same ages."""
    for x, y in zip(_ages(delays_s, gap_s, a), _ages(delays_s, gap_s, b), strict=True):
        assert x is not None and y is not None
        assert x == pytest.approx(y, abs=1e-5)


@given(delays, gaps)
def test_ages_are_delays_above_the_smallest_recent_one(delays_s: list[float], gap_s: float) -> None:
    ages = _ages(delays_s, gap_s, 0.0)
    assert all(a is not None and a >= 0.0 for a in ages)
    assert ages[0] == 0.0  # the first frame is the reference
    if gap_s * len(delays_s) < 1.0:  # all in one window: exactly delay − min so far
        for k, a in enumerate(ages):
            assert a == pytest.approx(delays_s[k] - min(delays_s[: k + 1]), abs=1e-6)


def test_a_stalled_reader_sees_the_stall_as_age() -> None:
    age = FrameAge()
    assert age.age_s(12.000, 500.000) == 0.0  # an adapter clock: 12 s since it opened
    assert age.age_s(12.001, 500.001) == pytest.approx(0.0, abs=1e-9)
    assert age.age_s(12.002, 500.042) == pytest.approx(0.040)  # read 40 ms late


def test_a_clock_step_is_forgotten_within_two_windows() -> None:
    age = FrameAge(window_s=1.0)
    now, ts = 0.0, 100.0
    for _ in range(10):
        now, ts = now + 0.1, ts + 0.1
        assert age.age_s(ts, now) == pytest.approx(0.0, abs=1e-9)
    ts -= 0.005  # the stamping clock steps back 5 ms: every frame looks 5 ms old ...
    late = []
    for _ in range(25):
        now, ts = now + 0.1, ts + 0.1
        a = age.age_s(ts, now)
        assert a is not None
        late.append(a)
    assert late[0] == pytest.approx(0.005)
    assert late[-1] == pytest.approx(0.0, abs=1e-9)  # ... until the old minimum has aged out


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_no_usable_timestamp_has_no_age(bad: float) -> None:
    age = FrameAge()
    assert age.age_s(bad, 10.0) is None
    assert age.age_s(9.99, 10.0) == 0.0  # and it did not disturb the reference


def test_window_must_be_positive() -> None:
    with pytest.raises(ValueError):
        FrameAge(window_s=0.0)
