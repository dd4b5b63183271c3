"""Real-time scheduling for the processes on the 1 kHz path (daemon, emulator, userspace bus).

WHY: under normal (CFS) scheduling a 1 ms loop shares the CPU with everything else on the machine
(the dashboard, a compiler, the other HIL processes), and a wake-up that comes late by a few
hundred µs is a missed deadline. SCHED_FIFO makes the loop's thread preempt every normal task.
Only the calling thread changes (and threads it starts later): threads started earlier (Zenoh,
telemetry) stay at normal priority. That does not make the loop immune to them: a Python thread
holding the GIL still delays the loop by up to the interpreter's switch interval (5 ms), which
priority cannot preempt. The kernel's RT throttling (95 % by default) keeps the machine usable
if a bug made the loop spin. Measured on a 2-vCPU VM it did not lower deadline misses (README).
Memory is not locked (mlockall would pin every thread stack of the Zenoh runtime, tens of MB).
"""

from __future__ import annotations

import os


class RealtimeUnavailable(RuntimeError):
    """The process may not use SCHED_FIFO (not root, no CAP_SYS_NICE, no rtprio limit)."""


def apply_realtime(priority: int) -> str:
    """SCHED_FIFO at `priority` (1..99) for the calling thread; returns what was done, for the log.

    Raises RealtimeUnavailable with the fix in its message when the kernel refuses.
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority must be 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        raise RealtimeUnavailable(
            f"SCHED_FIFO priority {priority} refused ({exc.strerror}): run as root, give the "
            "interpreter CAP_SYS_NICE (setcap cap_sys_nice+ep), or set an rtprio limit in "
            "/etc/security/limits.conf; or leave the priority at 0 (normal scheduling)"
        ) from exc
    return f"SCHED_FIFO priority {priority}"
