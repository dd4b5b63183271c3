"""Cycle statistics: period, jitter, compute latency, deadline misses, missing replies.

Samples go into preallocated numpy buffers (no allocation per cycle); the
summary is computed once, at the end or on request.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Percentiles:
    p50: float
    p99: float
    max: float

    @classmethod
    def of(cls, values: np.ndarray) -> Percentiles:
        if values.size == 0:
            return cls(0.0, 0.0, 0.0)
        p50, p99 = np.percentile(values, [50.0, 99.0])
        return cls(float(p50), float(p99), float(values.max()))


class CycleStats:
    def __init__(self, capacity: int = 1 << 20) -> None:
        self._cap = capacity
        # np.full, not np.zeros: every page is touched now, so RSS does not creep up for the
        # 17 minutes the ring takes to fill at 1 kHz (a soak would read that as a leak).
        self._period = np.full(capacity, 0.0)
        self._late = np.full(capacity, 0.0)
        self._latency = np.full(capacity, 0.0)
        self._compute = np.full(capacity, 0.0)  # the daemon's own work: FEEDBACK complete → commands sent
        self.n = 0
        self.deadline_misses = 0
        self.missing_replies = 0
        self.cycles = 0
        # WHY apart: after a fault the chain cycles on disabled, without the law or commands; a
        # run that stopped early would otherwise report the misses of a lighter load
        self.cycles_enabled = 0
        self.deadline_misses_enabled = 0
        self._streak = 0  # consecutive cycles with a reply missing (any node)
        self.missing_streak_max = 0
        self.missing_streaks_3 = 0  # times a streak reached 3: the FEEDBACK rule's fault threshold
        self.deferred_periods = 0  # periods the loop left out for a chain that fell behind (clock.defer)
        self._last_start: float | None = None

    def record(
        self,
        start_s: float,
        late_s: float,
        latency_s: float,
        missed: bool,
        missing: int,
        compute_s: float = 0.0,
        enabled: bool = False,
        left_out_s: float = 0.0,
    ) -> float:
        """Add one cycle (`enabled`: the robot was enabled in it); returns its period (0 for the first).

        `left_out_s`: the period the loop deferred before this cycle, on purpose: the period (and
        its jitter) is measured against the schedule, and the deferral is counted apart."""
        period = 0.0 if self._last_start is None else start_s - self._last_start - left_out_s
        self._last_start = start_s
        self.deferred_periods += left_out_s > 0.0
        self.cycles += 1
        self.deadline_misses += missed
        if enabled:
            self.cycles_enabled += 1
            self.deadline_misses_enabled += missed
        self.missing_replies += missing
        if missing:
            self._streak += 1
            self.missing_streak_max = max(self.missing_streak_max, self._streak)
            self.missing_streaks_3 += self._streak == 3
        else:
            self._streak = 0
        if period > 0.0:
            i = self.n % self._cap
            self._period[i] = period
            self._late[i] = late_s
            self._latency[i] = latency_s
            self._compute[i] = compute_s
            self.n += 1
        return period

    def _wake_jitter(self, k: int, nominal_period_s: float) -> np.ndarray:
        """|Δ wake-up lateness| between consecutive cycles: the period jitter of the wake-ups alone.

        WHY beside the period's: a period is stamped right before its SYNC, after the command API
        ran, so its jitter also holds that spread; an empty loop's (the doctor's floor) holds only
        its wake-ups'. Wake-ups sit on a grid of whole periods, so the difference of two latenesses
        is their period's deviation; a pair with a lateness of a period or more (the clock skipped
        ahead after it) is left out, its grid moved."""
        if k < 2:
            return np.empty(0)
        late = self._late[:k] if self.n <= self._cap else np.roll(self._late, -(self.n % self._cap))
        on_grid = (late[:-1] < nominal_period_s) & (late[1:] < nominal_period_s)
        return np.abs(np.diff(late))[on_grid]

    def summary(self, nominal_period_s: float) -> dict[str, float | int]:
        k = min(self.n, self._cap)
        jitter = np.abs(self._period[:k] - nominal_period_s)
        per, lat, late, comp = (
            Percentiles.of(a)
            for a in (self._period[:k], self._latency[:k], self._late[:k], self._compute[:k])
        )
        jit = Percentiles.of(jitter)
        wake_jit = Percentiles.of(self._wake_jitter(k, nominal_period_s))
        return {
            "cycles": self.cycles,
            "period_p50_s": per.p50,
            "period_p99_s": per.p99,
            "period_max_s": per.max,
            "jitter_p50_s": jit.p50,
            "jitter_p99_s": jit.p99,
            "jitter_max_s": jit.max,
            "wake_jitter_p99_s": wake_jit.p99,
            "wake_late_p50_s": late.p50,
            "wake_late_p99_s": late.p99,
            "latency_p50_s": lat.p50,
            "latency_p99_s": lat.p99,
            "latency_max_s": lat.max,
            "compute_p50_s": comp.p50,
            "compute_p99_s": comp.p99,
            "compute_max_s": comp.max,
            "deadline_misses": self.deadline_misses,
            "deadline_miss_fraction": self.deadline_misses / max(self.cycles, 1),
            "cycles_enabled": self.cycles_enabled,
            "deadline_misses_enabled": self.deadline_misses_enabled,
            "deadline_miss_fraction_enabled": self.deadline_misses_enabled / max(self.cycles_enabled, 1),
            "missing_replies": self.missing_replies,
            "missing_streak_max": self.missing_streak_max,
            "missing_streaks_3": self.missing_streaks_3,
            "deferred_periods": self.deferred_periods,
        }
