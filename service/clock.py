"""When the next cycle starts: absolute real-time deadlines, or lockstep (at once).

Real time sleeps until the deadline on absolute times from the monotonic clock, so periods never
drift; under the normal scheduler it may spin the last `spin_s` (a woken process can wait for a
time slice), under SCHED_FIFO never (the kernel's RT throttling would stall a spinning process
for tens of ms). A late cycle does not try to catch up with a burst: the schedule skips to the
next future deadline, and `index` (the period number, which the SYNC sequence carries) says so.
"""

from __future__ import annotations

import os
import time
from typing import Protocol


class Clock(Protocol):
    period_s: float
    index: int  # period number of the current cycle since start(); skipped periods count

    def start(self) -> None: ...

    def wait(self) -> float:
        """Block until the next cycle may start; return how late it started [s]."""
        ...

    def deadline_s(self) -> float:
        """perf_counter time by which the current cycle's commands must be out (the next SYNC)."""
        ...

    def catch_up(self) -> None:
        """Right before the SYNC goes out: a cycle held up since its wake-up moves to the period
        it really starts in, so the sequence the modules see names the time they latch at."""
        ...

    def defer(self) -> bool:
        """Leave the next period out: the next wait() returns a period later, its index one more.
        Returns whether it will (a clock whose time does not pass has nothing to leave out)."""
        ...


class RealtimeClock:
    def __init__(self, period_s: float, spin_s: float = 0.0) -> None:
        self.period_s = period_s
        self.spin_s = spin_s  # under the normal scheduler only: start() drops it under SCHED_FIFO
        self._start = 0.0
        self._next = 0.0
        self.index = -1
        self.skipped_periods = 0
        self.deferred_periods = 0
        self._deferred = False  # the next wait() leaves a period out

    def start(self) -> None:
        if os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK in (os.SCHED_FIFO, os.SCHED_RR):
            self.spin_s = 0.0
        self._start = self._next = time.perf_counter()
        self.index = -1
        self._deferred = False

    def wait(self) -> float:
        if self._deferred:
            self._deferred = False
            self._next += self.period_s
            self.index += 1
        target = self._next
        now = time.perf_counter()
        if target - now > self.spin_s:
            time.sleep(target - now - self.spin_s)
        while (now := time.perf_counter()) < target:
            pass
        late = now - target
        self.index += 1
        self._next = target + self.period_s
        self._skip_to(now)
        return late

    def _skip_to(self, now: float) -> None:
        if now >= self._next:  # overran a whole period: skip ahead, don't burst
            missed = int((now - self._next) / self.period_s) + 1
            self.skipped_periods += missed
            self.index += missed
            self._next += missed * self.period_s

    def deadline_s(self) -> float:
        return self._next

    def catch_up(self) -> None:
        """WHY: the estimator takes the sample interval from the SYNC sequence. A process held up
        between its wake-up and the SYNC (a vCPU stall, a slow command) sent the SYNC of period
        k in period k + 8, and a joint moving at 0.3 rad/s read as 2.7 rad/s: a velocity fault
        (bench/bench_realtime.py, 2026-12-17)."""
        self._skip_to(time.perf_counter())

    def defer(self) -> bool:
        """WHY: a chain that fell behind (no FEEDBACK to control from: its modules' process slowed
        down or was held up, and every SYNC queued more work behind the last) catches up in a
        period with no new SYNC (ControlLoop._defer_if_behind asks). The period left out shows in
        the sequence, as a skipped one does."""
        if not self._deferred:
            self._deferred = True
            self.deferred_periods += 1
        return True


class LockstepClock:
    """Next cycle as soon as the commands are out; the emulator in `sync` time follows."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.index = -1

    def start(self) -> None:
        pass

    def wait(self) -> float:
        self.index += 1
        return 0.0

    def deadline_s(self) -> float:
        return float("inf")

    def catch_up(self) -> None:
        """Lockstep time does not pass between the wake-up and the SYNC."""

    def defer(self) -> bool:
        """Lockstep time does not pass: a chain in lockstep cannot fall behind (and an emulator in
        `sync` time advances one period per SYNC, whatever its sequence says)."""
        return False
