"""Cycle statistics: the misses of an enabled robot are counted apart from the whole run's."""

from __future__ import annotations

import numpy as np
import pytest
from support import lockstep_sim

from service.stats import CycleStats


def test_misses_while_enabled_are_counted_apart() -> None:
    stats = CycleStats(capacity=64)
    # (missed, enabled): 4 cycles enabled with 2 misses, then 6 disabled (after a fault) with 1
    enabled_part = [(True, True), (False, True), (True, True), (False, True)]
    cycles = enabled_part + [(False, False)] * 5 + [(True, False)]
    for k, (missed, enabled) in enumerate(cycles):
        stats.record(k * 1e-3, 0.0, 5e-4, missed, 0, enabled=enabled)
    s = stats.summary(1e-3)
    assert (s["cycles"], s["deadline_misses"]) == (10, 3)
    assert s["deadline_miss_fraction"] == pytest.approx(0.3)
    assert (s["cycles_enabled"], s["deadline_misses_enabled"]) == (4, 2)
    assert s["deadline_miss_fraction_enabled"] == pytest.approx(0.5)


def test_the_loop_says_which_cycles_were_enabled() -> None:
    with lockstep_sim() as sim:
        disabled = [sim.loop.run_once().enabled for _ in range(50)]
        sim.loop.request_enable()
        enabled = sum(sim.loop.run_once().enabled for _ in range(250))
        assert not any(disabled) and 0 < enabled <= 250
        assert sim.loop.stats.summary(1e-3)["cycles_enabled"] == enabled


def test_a_deferred_period_is_counted_apart_not_as_jitter() -> None:
    stats = CycleStats(capacity=8)
    stats.record(0.0, 0.0, 0.0, False, 0)
    assert stats.record(0.001, 0.0, 0.0, False, 0) == pytest.approx(0.001)
    assert stats.record(0.0031, 0.0, 0.0, False, 1, left_out_s=0.001) == pytest.approx(0.0011)
    summary = stats.summary(0.001)
    assert summary["deferred_periods"] == 1
    assert summary["jitter_max_s"] == pytest.approx(1e-4)


def test_wake_jitter_is_the_spread_of_consecutive_wake_ups_in_order_after_the_ring_wraps() -> None:
    stats = CycleStats(capacity=4)
    # the first cycle has no period and is not kept; the ring then wraps and holds the last four
    for k, late_us in enumerate([0, 10, 30, 20, 60, 61, 62]):
        stats.record(k * 1e-3 + late_us * 1e-6, late_us * 1e-6, 0.0, False, 0)
    summary = stats.summary(1e-3)
    # oldest first: 20, 60, 61, 62 µs late -> |Δ| 40, 1, 1 µs (in ring order it would be 1, 42, 40)
    assert summary["wake_jitter_p99_s"] == pytest.approx(float(np.percentile([40e-6, 1e-6, 1e-6], 99)))
    # the periods themselves: the ring's last four, whose jitter holds the same steps (and one more)
    assert summary["jitter_p99_s"] == pytest.approx(float(np.percentile([10e-6, 40e-6, 1e-6, 1e-6], 99)))
