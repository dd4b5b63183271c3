"""Keep the CPUs from sleeping between cycles while the daemon runs in real time.

WHY: every cycle wakes four processes in turn (daemon → bus → modules → bus → daemon), and a CPU
that went to sleep between two of them has to be woken first. On bare metal that is a C-state exit,
which a PM QoS request of 0 µs forbids (cyclictest does the same: it writes 0 to
/dev/cpu_dma_latency and keeps the file open). A virtual machine without a cpuidle driver halts an
idle vCPU whatever PM QoS says, and waking a halted vCPU goes through the hypervisor. On the
project's 2-vCPU reference VM a 4-hop round trip took p50 127–142 µs and p99 0.8–1.1 ms that way,
and 82–103 µs / 137–158 µs with one idle-class process spinning on each vCPU (`bench/hop_floor.py
[--keep-awake]`), which is what the kernel's `idle=poll` would do. So where PM QoS cannot work, the
daemon runs one such poller per CPU:
- at SCHED_IDLE: it gets a CPU only when nothing else wants it, so it never delays a process of
  the chain (SCHED_FIFO preempts it at once) nor a normal one; it is not real-time, so the RT
  throttling that forbids spinning under SCHED_FIFO does not apply;
- a process of its own, never a thread: a spinning thread would hold the daemon's GIL;
- it dies with the daemon, however the daemon ends (PR_SET_PDEATHSIG), and it is never restarted.
The price is the CPUs' idle time, burnt: a HIL bench's trade, said in the daemon's log.
"""

from __future__ import annotations

import contextlib
import os
import signal
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Setting = Literal["auto", "on", "off"]

PM_QOS_PATH = Path("/dev/cpu_dma_latency")
CPUIDLE_DRIVER_PATH = Path("/sys/devices/system/cpu/cpuidle/current_driver")

# The poller, run as `python -S -E -c POLLER CPU PARENT_PID`: stdlib only, no site, nothing to import.
POLLER = """
import ctypes, os, signal, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
if os.getppid() != parent:  # the daemon died before the line above: nobody would kill us
    sys.exit(0)
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
while True:
    pass
"""


def _spawn_poller(cpu: int) -> int:
    """One poller, under the normal scheduler from its first instruction, with nothing of ours open.

    posix_spawn sets the policy before exec: a parent at SCHED_FIFO without SCHED_RESET_ON_FORK
    (under systemd's CPUSchedulingPolicy=fifo with `--rt-priority 0`, say) would otherwise start
    it at FIFO for the interpreter's start-up. It moves itself to SCHED_IDLE (glibc's spawn
    attributes take only OTHER, FIFO and RR)."""
    devnull = [(os.POSIX_SPAWN_OPEN, fd, os.devnull, os.O_RDWR, 0) for fd in (0, 1, 2)]
    argv = [sys.executable, "-S", "-E", "-c", POLLER, str(cpu), str(os.getpid())]
    return os.posix_spawn(
        sys.executable,
        argv,
        os.environ,
        file_actions=devnull,
        scheduler=(os.SCHED_OTHER, os.sched_param(0)),
    )


def cpuidle_driver() -> str:
    """The kernel's cpuidle driver ('none' where there is none: the CPU halts when idle)."""
    try:
        return CPUIDLE_DRIVER_PATH.read_text().strip() or "none"
    except OSError:
        return "none"


@dataclass(frozen=True)
class Plan:
    """What to do for a setting on a machine: ask PM QoS for 0 µs, run pollers, or nothing."""

    pm_qos: bool
    pollers: bool


def plan(setting: Setting, *, fifo: bool, driver: str) -> Plan:
    """`auto`: only under SCHED_FIFO (a normal process has no deadline this would help), and
    pollers only where no cpuidle driver can honour the PM QoS request. `on`: both, always.
    `off`: neither."""
    if setting == "off":
        return Plan(False, False)
    if setting == "on":
        return Plan(True, True)
    return Plan(fifo, fifo and driver == "none")


class KeepAwake:
    """The PM QoS request and the pollers of one process; `stop` (or the process's end) undoes them."""

    def __init__(self) -> None:
        self._qos_fd: int | None = None
        self.pollers: list[int] = []  # pids, until `stop`
        self.said = ""  # what `start` did, for the log
        self.pollers_started = 0  # how many `start` began (they stay counted after `stop`)

    def start(self, p: Plan, cpus: set[int] | None = None) -> str:
        """Do what `p` says on `cpus` (default: every CPU this thread may use; the daemon passes
        `rtsched.reach_cpus`, every CPU of the chain); returns what was done, for the log ('' when nothing
        was asked). A poller that cannot be started is said, never raised: the daemon runs on."""
        said: list[str] = []
        if p.pm_qos:
            said.append(self._request_zero_latency())
        if p.pollers:
            where = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
            started: list[int] = []
            for cpu in where:
                try:
                    self.pollers.append(_spawn_poller(cpu))
                    started.append(cpu)
                except OSError as exc:
                    said.append(f"no poller on CPU {cpu} ({exc.strerror or exc})")
            self.pollers_started += len(started)
            if started:
                cpus_said = ", ".join(map(str, started))
                said.append(f"an idle-class poller on CPU {cpus_said} (their idle time is burnt)")
        self.said = "; ".join(said)
        return self.said

    def _request_zero_latency(self) -> str:
        try:
            fd = os.open(PM_QOS_PATH, os.O_RDWR)
        except OSError as exc:
            return f"no PM QoS request ({PM_QOS_PATH}: {exc.strerror or exc})"
        try:
            os.write(fd, struct.pack("i", 0))
        except OSError as exc:
            os.close(fd)
            return f"no PM QoS request (writing {PM_QOS_PATH}: {exc.strerror or exc})"
        self._qos_fd = fd  # the request holds while the file stays open
        return "PM QoS 0 µs"

    def stop(self) -> None:
        for pid in self.pollers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        self.pollers.clear()
        if self._qos_fd is not None:
            os.close(self._qos_fd)
            self._qos_fd = None

    def __enter__(self) -> KeepAwake:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
