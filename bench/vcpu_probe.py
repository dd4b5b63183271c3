"""Per-vCPU stall probe: one SCHED_FIFO sleeper pinned to each CPU, waking every millisecond.

WHY: a stall the chain suffers is the machine's when the vCPU itself stopped (the hypervisor
took it away), and the chain's own when it is not. Run this beside the chain (or alone) and
compare the times of its stalls with the daemon's missing-FEEDBACK streaks. Its priority (90,
above the chain's 70–80) makes it see the vCPU, not the chain's load; it perturbs the chain a
little (two more wake-ups per millisecond), so use it to attribute faults, not to benchmark.

Run: sudo .venv/bin/python bench/vcpu_probe.py 60   (prints one JSON line per CPU at the end)
"""

from __future__ import annotations

import argparse
import json
import os
import time

PERIOD_S = 1e-3
STALL_S = 2e-3  # a wake-up this late is a stall (two periods)


def probe(cpu: int, seconds: float, priority: int) -> dict[str, object]:
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    stalls: list[tuple[float, float]] = []
    n = 0
    t_end = time.monotonic() + seconds
    while (t0 := time.monotonic()) < t_end:
        time.sleep(PERIOD_S)
        late_s = time.monotonic() - t0 - PERIOD_S
        n += 1
        if late_s > STALL_S:
            stalls.append((round(t0, 4), round(late_s * 1e3, 2)))
    return {
        "cpu": cpu,
        "wakeups": n,
        "stalls_over_2ms": len(stalls),
        "stalls_over_3ms": sum(ms >= 3.0 for _, ms in stalls),
        "max_ms": max((ms for _, ms in stalls), default=0.0),
        "stalls": stalls,  # (monotonic time of the sleep, how late [ms])
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", type=float)
    ap.add_argument("--priority", type=int, default=90)
    args = ap.parse_args()
    kids = []
    for cpu in sorted(os.sched_getaffinity(0)):
        pid = os.fork()
        if pid == 0:
            print(json.dumps(probe(cpu, args.seconds, args.priority)), flush=True)
            os._exit(0)
        kids.append(pid)
    for pid in kids:
        os.waitpid(pid, 0)


if __name__ == "__main__":
    main()
