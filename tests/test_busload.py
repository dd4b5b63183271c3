"""Bus-time arithmetic against hand-computed worst-case frame lengths and protocol.md."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.busload import BusLoadMeter, cycle_load_fraction, cycle_time_s, frame_bits, frame_time_s

# Hand-computed: bits = g + 8s + 13 + floor((g + 8s - 1)/4), g = 34 (11-bit) / 54 (29-bit).
STD_BITS = {0: 55, 1: 65, 2: 75, 3: 85, 4: 95, 5: 105, 6: 115, 7: 125, 8: 135}
EXT_BITS = {0: 80, 1: 90, 2: 100, 4: 120, 8: 160}


@pytest.mark.parametrize(("dlc", "bits"), sorted(STD_BITS.items()))
def test_standard_frame_bits(dlc: int, bits: int) -> None:
    assert frame_bits(dlc) == bits


@pytest.mark.parametrize(("dlc", "bits"), sorted(EXT_BITS.items()))
def test_extended_frame_bits(dlc: int, bits: int) -> None:
    assert frame_bits(dlc, extended=True) == bits


def test_protocol_md_frame_times_at_1_mbit() -> None:
    # protocol.md: 4-byte ≈ 95 µs, 8-byte ≈ 135 µs. Its "SYNC ≈ 55 µs" is the 0-byte figure:
    # SYNC carries 2 bytes, so by the same formula it takes 75 µs.
    assert frame_time_s(4, 1_000_000) == pytest.approx(95e-6)
    assert frame_time_s(8, 1_000_000) == pytest.approx(135e-6)
    assert frame_time_s(0, 1_000_000) == pytest.approx(55e-6)
    assert frame_time_s(2, 1_000_000) == pytest.approx(75e-6)
    assert frame_time_s(8, 500_000) == pytest.approx(270e-6)


def test_cycle_time_matches_protocol() -> None:
    # SYNC + N·(FEEDBACK + CURRENT_CMD) = 75 + 230·N µs; STATUS every 10th adds 13.5·N µs.
    assert cycle_time_s(0, 1_000_000) == pytest.approx(75e-6)
    assert cycle_time_s(2, 1_000_000, status_every=0) == pytest.approx((75 + 2 * 230) * 1e-6)
    assert cycle_time_s(2, 1_000_000) == pytest.approx((75 + 2 * 230 + 2 * 13.5) * 1e-6)
    assert cycle_time_s(3, 250_000) == pytest.approx(4 * cycle_time_s(3, 1_000_000))


def test_one_khz_fits_three_modules_not_four() -> None:
    assert cycle_load_fraction(3, 1000.0, 1_000_000) == pytest.approx(0.8055)
    assert cycle_load_fraction(4, 1000.0, 1_000_000) > 1.0


@pytest.mark.parametrize("bad", [-1, 9, 64])
def test_bad_dlc_rejected(bad: int) -> None:
    with pytest.raises(ValueError, match="DLC"):
        frame_bits(bad)
    with pytest.raises(ValueError, match="DLC"):
        BusLoadMeter().add(bad)


def test_bad_arguments_rejected() -> None:
    with pytest.raises(ValueError):
        frame_time_s(8, 0)
    with pytest.raises(ValueError):
        cycle_time_s(-1, 1_000_000)
    with pytest.raises(ValueError):
        cycle_time_s(1, 1_000_000, status_every=-1)
    with pytest.raises(ValueError):
        BusLoadMeter().load(0.0)


@given(st.integers(0, 7), st.booleans())
def test_each_byte_costs_8_to_10_bits(dlc: int, extended: bool) -> None:
    step = frame_bits(dlc + 1, extended=extended) - frame_bits(dlc, extended=extended)
    assert 8 <= step <= 10
    # Never shorter than the unstuffed frame, never more than one stuff bit per 4 stuffable bits.
    g = 54 if extended else 34
    assert g + 8 * dlc + 13 <= frame_bits(dlc, extended=extended) <= g + 8 * dlc + 13 + (g + 8 * dlc) / 4


def test_meter_known_mix() -> None:
    m = BusLoadMeter(1_000_000)
    m.add(2, 1000)  # SYNC
    m.add(8, 2000)  # FEEDBACK
    m.add(4, 2000)  # CURRENT_CMD
    m.add(8, extended=True)
    assert m.frames == 5001
    assert m.frames_by_dlc[8] == 2001
    assert m.bits == 1000 * 75 + 2000 * 135 + 2000 * 95 + 160
    assert m.busy_s == pytest.approx(0.535160)
    assert m.load(1.0) == pytest.approx(0.535160)
    assert m.load(0.5) == pytest.approx(1.070320)  # overload is reported, not clipped
    m.reset()
    assert (m.frames, m.bits, sum(m.frames_by_dlc)) == (0, 0, 0)


@given(st.lists(st.tuples(st.integers(0, 8), st.integers(0, 50)), max_size=20), st.integers(1, 8))
def test_meter_equals_sum_of_frame_times(mix: list[tuple[int, int]], mbit: int) -> None:
    m = BusLoadMeter(mbit * 125_000)
    for dlc, count in mix:
        m.add(dlc, count)
    assert m.busy_s == pytest.approx(sum(c * frame_time_s(d, mbit * 125_000) for d, c in mix))
