"""How long ago the bus carried a frame, whatever clock its receive timestamp is on.

WHY not `now - msg.timestamp`: python-can timestamps are epoch seconds on some interfaces
(virtual, socketcan, this project's hub), adapter time on others (serial: device milliseconds;
kvaser: the adapter's clock from open), or another machine's clock (a remote socketcand). The
smallest `now - timestamp` seen over the last window is the transport's fixed delay plus that
clock offset, so subtracting it cancels any constant offset and follows slow drift or a clock
step within two windows. Ages read short by the transport's minimum delay: the safe side for
the emulator, which uses them to act on frames at the time the bus carried them.
"""

from __future__ import annotations

import math


class FrameAge:
    def __init__(self, window_s: float = 1.0) -> None:
        if not window_s > 0.0:
            raise ValueError("window_s must be > 0")
        self.window_s = window_s
        self._window_start_s = -math.inf
        self._min_now = math.inf  # smallest delay (clock offset included) in the current window
        self._min_before = math.inf  # ... and in the previous one

    def age_s(self, timestamp: float, now_s: float) -> float | None:
        """Seconds since the bus carried a frame stamped `timestamp`, read at `now_s` on the
        caller's clock; None when the interface gave no usable timestamp (0, negative, not finite)."""
        if not (timestamp > 0.0 and math.isfinite(timestamp)):
            return None
        delay_s = now_s - timestamp
        if now_s - self._window_start_s > self.window_s:
            self._window_start_s, self._min_before, self._min_now = now_s, self._min_now, delay_s
        elif delay_s < self._min_now:
            self._min_now = delay_s
        return max(0.0, delay_s - min(self._min_before, self._min_now))
