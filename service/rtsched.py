"""Real-time scheduling for the processes of the 1 kHz chain (daemon, userspace bus, emulator).

WHY: under the normal scheduler a woken process waits for a time slice whenever more processes
want a CPU than there are: on a 2-vCPU machine that is ≥ 3 ms, three periods, and the 3-cycle
FEEDBACK rule faults the robot. SCHED_FIFO on every process of the chain removed those stalls
(an empty 1 kHz loop beside busy neighbours: p99 33 µs, max 0.4 ms, no stall in 30 s).
- Only the calling thread changes (threads started before stay normal: the console writer);
  SCHED_RESET_ON_FORK keeps children (the telemetry publisher, a test's subprocess) normal.
- Never busy-wait under SCHED_FIFO: the kernel's RT throttling (95 % of each second by default)
  stalls a process that spins a whole period for tens of ms. The clock sleeps instead.
- mlockall keeps the process's pages in RAM, so a cycle never waits for a page to come back.
  The loop's process holds no Zenoh runtime (telemetry runs in its own process), so there are no
  large thread stacks to pin.
Where the OS refuses (not root, no CAP_SYS_NICE, no rtprio limit), the process runs as before and
says once, plainly, what that costs and how to grant it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
from dataclasses import dataclass
from typing import Literal

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_THP_DISABLE = 41

GRANT_HINT = (
    "grant it with `sudo setcap cap_sys_nice,cap_ipc_lock+ep $(readlink -f .venv/bin/python)`, "
    "or an rtprio limit (/etc/security/limits.conf: `@realtime - rtprio 95` and `@realtime - memlock "
    "unlimited`, then log in again as a member of `realtime`), or run the systemd units "
    "(docs/realtime.md); --rt-priority 0 keeps the normal scheduler without this message"
)


class RealtimeUnavailable(RuntimeError):
    """The process may not use SCHED_FIFO (not root, no CAP_SYS_NICE, no rtprio limit)."""


@dataclass(frozen=True)
class RealtimeState:
    """What a process got: the log line says it, `fifo` decides whether the clock may spin."""

    fifo: bool
    priority: int
    memory_locked: bool
    message: str


def rtprio_limit() -> int:
    """The soft RLIMIT_RTPRIO (0: none; root and CAP_SYS_NICE need none)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return int(soft) if soft != resource.RLIM_INFINITY else 99


def apply_realtime(priority: int) -> str:
    """SCHED_FIFO at `priority` (1..99) for the calling thread; returns what was done, for the log.

    Raises RealtimeUnavailable with the fix in its message when the kernel refuses.
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority must be 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except PermissionError as exc:
        raise RealtimeUnavailable(
            f"SCHED_FIFO priority {priority} refused ({exc.strerror}); {GRANT_HINT}"
        ) from exc
    return f"SCHED_FIFO priority {priority}"


def lock_memory() -> None:
    """mlockall(current and future pages); OSError (EPERM, ENOMEM) when the kernel refuses."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, os.strerror(errno))


def disable_transparent_huge_pages() -> bool:
    """PR_SET_THP_DISABLE for this process and its children; True if the kernel took it.

    WHY: with THP `always`, khugepaged wakes every 10 s and collapses a process's pages into huge
    pages, in kernel mode. On a kernel without full preemption (PREEMPT_NONE, this VM) that held a
    CPU for 3 ms at a time: every SCHED_FIFO process on it waited (traced with `perf sched`: three
    missing FEEDBACK in a row, exactly every 10 s). With the flag set khugepaged skips our memory.
    """
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return bool(libc.prctl(_PR_SET_THP_DISABLE, 1, 0, 0, 0) == 0)


def quiet_gc() -> None:
    """Keep the garbage collector's full passes out of a server's 1 kHz work.

    WHY: a full (generation 2) collection walks every object of the process: with pybullet, numpy
    and python-can loaded that took milliseconds in the emulator, a stalled reply. Objects that
    exist once a server has started are frozen (never scanned again) and full collections are
    left to the young generations' own thresholds, rarely.
    """
    gc.collect()
    gc.freeze()
    young, middle, _ = gc.get_threshold()
    gc.set_threshold(young, middle, 1000)


def unlock_memory() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    libc.munlockall()


def enter_realtime(priority: int, *, lock: bool) -> RealtimeState:
    """Real-time scheduling (and memory locking) if allowed; otherwise the normal scheduler, explained.

    `priority` 0 asks for the normal scheduler and returns quietly.
    """
    if priority == 0:
        return RealtimeState(False, 0, False, "normal scheduler (--rt-priority 0)")
    # Lock first, still under the normal scheduler: mlockall faults in every page in kernel mode
    # (10 ms here) and at SCHED_FIFO that would hold a CPU against the rest of the chain.
    lock_err: str | None = "not asked"
    if lock:
        try:
            lock_memory()
            lock_err = None
        except OSError as exc:
            lock_err = exc.strerror
    # Likewise the first full collection: it walks every live object (16 ms in the daemon), so
    # it runs now and what exists is frozen; later collections at FIFO see only new objects.
    gc.collect()
    gc.freeze()
    try:
        what = apply_realtime(priority)
    except RealtimeUnavailable as exc:
        if lock_err is None:
            unlock_memory()
        return RealtimeState(
            False,
            0,
            False,
            f"real-time scheduling refused, running under the normal scheduler: on a busy machine a "
            f"cycle can then wait a whole time slice (≥ 3 ms: missed deadlines and FEEDBACK faults). {exc}",
        )
    locked = lock_err is None
    if lock:
        what += ", memory locked" if locked else f", memory NOT locked ({lock_err}: raise the memlock limit)"
    return RealtimeState(True, priority, locked, what)


Side = Literal["host", "modules"]


def chain_cpus(setting: int | str) -> set[int] | None:
    """The CPU `realtime.chain_cpu` puts the whole chain on, on this machine; None: not one CPU."""
    allowed = os.sched_getaffinity(0)
    if setting in ("off", "host") or (setting == "auto" and len(allowed) < 2):
        return None
    return {max(allowed)} if setting == "auto" else {int(setting)}


def side_cpus(setting: int | str, side: Side) -> set[int] | None:
    """The CPUs one side of the chain is pinned to: the host's (`run`, `bus`) or the modules'
    (`emulate`, with the bus it serves under --serve-bus); None: not pinned.

    'host' pins the host's side to the last CPU and leaves the modules free. WHY: on this VM a
    process's CPU time depends on what ran on its CPU since it last slept (512 KiB of L2 per
    vCPU). Left to the kernel, the daemon, the hub and the emulator hop between the two vCPUs
    and each finds the others' data in its cache: the emulator's period of physics took 157-170
    µs of CPU instead of 96-105 µs, and the chain 92-101 % of a CPU instead of 75-78 %. With the
    host's side on one CPU the emulator settles on the other by itself (a woken FIFO task leaves
    a CPU that runs a higher priority), yet may still move; pinned there too, it stalled more
    often and the chain stopped in 3 of 8 runs against 0 of 3 (docs/realtime.md, thirteenth
    round). The host's side is one pipeline (the daemon waits while the hub forwards), so
    sharing a CPU costs it no latency.
    """
    if setting == "host":
        allowed = os.sched_getaffinity(0)
        return {max(allowed)} if side == "host" and len(allowed) >= 2 else None
    return chain_cpus(setting)


def understudy_cpus(setting: int | str, enabled: bool) -> set[int] | None:
    """Where the emulator's understudy serves (`virtual_bus.wall_serve`): the host's CPU under
    'host', the one the modules do not settle on; None (no understudy) where the whole chain
    shares one CPU or is not placed, since a thread beside the lead there is held with it."""
    if not enabled or setting != "host":
        return None
    return side_cpus(setting, "host")


def reach_cpus(setting: int | str) -> set[int]:
    """Every CPU a process of the chain may run on: the chain's one CPU, else all this thread may
    use. Call it before this thread is pinned (pinning narrows what it may use)."""
    return chain_cpus(setting) or os.sched_getaffinity(0)


def pin_chain(cpus: set[int] | None, *, whole_chain: bool = True) -> str:
    """The calling thread onto its CPU of the chain; returns what was done, for the log line.

    WHY one CPU for the chain: on a VM the host can stall a vCPU for milliseconds. With the bus,
    the emulator and the daemon on different vCPUs, a stall of one silences the modules while
    the daemon runs on and counts the silence (a FEEDBACK fault); on one vCPU they freeze
    together and the daemon's clock skips the frozen periods. The cost: their CPU time adds up
    on one CPU (docs/realtime.md has both, measured). `whole_chain` False: only the host's side
    goes there ('host').
    """
    if cpus is None:
        return ""
    os.sched_setaffinity(0, cpus)
    where = ",".join(map(str, sorted(cpus)))
    if not whole_chain:
        return f", on CPU {where} with the host's side of the chain (realtime.chain_cpu = host)"
    return f", on CPU {where} with the rest of the chain"


def pin_side(setting: int | str, side: Side) -> str:
    """The calling thread where `realtime.chain_cpu` puts its side of the chain; returns what was
    done, for the log line (the modules' side under 'host' says it is left free)."""
    if setting != "host":
        return pin_chain(side_cpus(setting, side))
    pinned = pin_chain(side_cpus(setting, side), whole_chain=False)
    if not pinned and side == "modules":
        return ", free to move (realtime.chain_cpu = host: only the host's side is pinned)"
    return pinned


def keep_off(cpus: set[int] | None) -> None:
    """A helper process (the telemetry publisher) off the chain's CPU, if another remains."""
    if cpus is None:
        return
    rest = os.sched_getaffinity(0) - cpus
    if rest:
        os.sched_setaffinity(0, rest)


def leave_realtime() -> None:
    """Back to the normal scheduler (benches measure both in one process)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
