"""When the next cycle starts: absolute real-time deadlines, or lockstep (at once).

Real time sleeps until shortly before the deadline and spins the rest, on absolute
deadlines from the monotonic clock so periods never drift. A late cycle does not
try to catch up with a burst: the schedule skips to the next future deadline.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    period_s: float
    wall: bool  # True: modules sample when SYNC arrives in wall time; False: one period per SYNC

    def start(self) -> None: ...

    def wait(self) -> float:
        """Block until the next cycle may start; return how late it started [s]."""
        ...

    def deadline_s(self) -> float:
        """perf_counter time by which the current cycle must be done."""
        ...


class RealtimeClock:
    wall = True

    def __init__(self, period_s: float, spin_s: float = 2e-4) -> None:
        self.period_s = period_s
        self.spin_s = spin_s
        self._next = 0.0
        self.skipped_periods = 0

    def start(self) -> None:
        self._next = time.perf_counter()

    def wait(self) -> float:
        target = self._next
        now = time.perf_counter()
        if target - now > self.spin_s:
            time.sleep(target - now - self.spin_s)
        while (now := time.perf_counter()) < target:
            pass
        late = now - target
        self._next = target + self.period_s
        if now >= self._next:  # overran a whole period: skip ahead, don't burst
            missed = int((now - target) / self.period_s)
            self.skipped_periods += missed
            self._next = target + (missed + 1) * self.period_s
        return late

    def deadline_s(self) -> float:
        return self._next


class LockstepClock:
    """Next cycle as soon as the commands are out; the emulator in `sync` time follows."""

    wall = False

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s

    def start(self) -> None:
        pass

    def wait(self) -> float:
        return 0.0

    def deadline_s(self) -> float:
        return float("inf")
