"""Time the emulator's process did not run is time its modules did not live: it is left out.

WHY: the emulated modules live in this process. Held up (the hypervisor did not run the VM, a
CPU hog above it), the process cannot tell a host that fell silent from a host frozen with it:
both leave no frame on the bus for the time of the hold-up. Caught up afterwards, a freeze of the
whole chain (53 ms in the noisy hours of docs/realtime.md; `bench_realtime.py --freeze-ms 30`
every time) ran the modules 30 ms without a command and tripped their 20 ms watchdogs, or showed
up to 10 ms of motion between two SYNCs a period apart (velocity faults). So a hold-up of this
process is a pause of the whole emulated rig. What that costs: a host that froze *with* it is
not caught by the modules' watchdogs, as real modules (which do not freeze) would catch it; the
daemon's own statistics still show its frozen periods (deadline misses, `period_max_s`).

The guard: after a hold-up left out, the physics runs as long again (up to a watchdog period)
before the next one is left out. A process held up again and again still lives at least as
much time as it leaves out, so a host that is really silent trips the watchdogs within twice
their period of wall time, plus one hold-up (a 10 s pause of the VM delays the trip by 10 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class HoldUps:
    watchdog_s: float  # the modules' watchdog: the most physics a hold-up left out asks for
    _next_s: float = -math.inf  # physics time before which no hold-up is left out again
    _held: tuple[float, float] | None = None  # a hold-up (wall times) not yet settled

    def held(self, start_s: float, end_s: float) -> None:
        """This process did not run from `start_s` to `end_s` (monotonic; `leave_out_between` takes it)."""
        if self._held is not None:
            start_s, end_s = min(start_s, self._held[0]), max(end_s, self._held[1])
        self._held = (start_s, end_s)

    def leave_out_between(self, physics_s: float, from_s: float, to_s: float) -> float:
        """Of the wall time from `from_s` to `to_s` the physics is about to catch up (up to the
        next frame's bus time, or now), what to leave out: the part this process was held up
        (`held`). A frame the bus carried before the hold-up began, or older than the physics,
        says nothing about the gap and leaves it for the next one (the frames read first after a
        freeze were often sent before it); the first that does settles it: frames the bus
        carried during the hold-up act at their times, so only the time before them is not
        lived. A frame with no bus time acts at once: the hold-up up to now is left out."""
        if self._held is None:
            return 0.0
        start_s, end_s = self._held
        if to_s <= max(from_s, start_s):
            return 0.0
        self._held = None
        return self.leave_out(physics_s, min(to_s, end_s) - max(from_s, start_s))

    def leave_out(self, physics_s: float, lag_s: float) -> float:
        """Of the `lag_s` the physics (at `physics_s`) is behind the wall clock after a hold-up
        in which the bus carried nothing, how much to leave out: all of it, or nothing while the
        physics has not yet lived as long as the last hold-up left out (the guard)."""
        if lag_s <= 0.0 or physics_s < self._next_s:
            return 0.0
        self._next_s = physics_s + min(lag_s, self.watchdog_s)
        return lag_s
