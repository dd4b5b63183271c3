"""Cycle statistics: the misses of an enabled robot are counted apart from the whole run's."""

from __future__ import annotations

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
