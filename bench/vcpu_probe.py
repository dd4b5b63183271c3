"""Per-vCPU stall probe: one SCHED_FIFO sleeper pinned to each CPU, waking about every millisecond.

WHY: a stall the chain suffers is the machine's when the vCPU itself stopped (the hypervisor
took it away, or the kernel held it), and the chain's own when it is not. An empty loop at a
priority above the whole chain (90 against 70-80), alone on its CPU, that wakes milliseconds
late saw the vCPU stop. Each probe is its own process (no GIL shared with whoever watches). It
perturbs the chain a little (two more wake-ups per millisecond, ~1 % of each CPU); its sleeps are
drawn from 0.5-1.5 ms so it never phase-locks with the chain's own 1 kHz (a fixed 1 ms period
preempted the same hop every cycle for seconds).

Beside a benchmark: `with StallWatch() as w: ...` then `w.stalls` → [Stall(start_s, length_s, cpu)],
times in CLOCK_MONOTONIC, the clock every process here shares (bench/bench_realtime.py).
Alone: sudo .venv/bin/python bench/vcpu_probe.py 60   (one JSON line per CPU at the end)
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from types import FrameType
from typing import Self

PERIOD_S = 1e-3  # mean sleep; each is drawn from 0.5-1.5 of it
PRIORITY = 90
PR_SET_PDEATHSIG = 1


@dataclass(frozen=True, slots=True)
class Stall:
    start_s: float  # CLOCK_MONOTONIC when the loop should have woken
    length_s: float  # how late it woke
    cpu: int


def watch(cpu: int, threshold_s: float, seconds: float = math.inf, *, child: bool = False) -> None:
    """One probe: sleep, note lateness beyond threshold, print JSON at the end or on SIGTERM.

    As a `StallWatch` child it says "ready" once running and dies with its parent (a probe left
    at FIFO 90 on every CPU would be a benchmark's worst leftover)."""
    if child:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
        fifo = True
    except PermissionError:
        fifo = False
    stalls: list[tuple[float, float]] = []
    running = True

    def stop(_sig: int, _frame: FrameType | None) -> None:
        nonlocal running
        running = False

    signal.signal(signal.SIGTERM, stop)
    if child:
        print("ready", flush=True)
    rnd = random.Random(cpu)
    next_s = time.monotonic() + PERIOD_S
    end_s = next_s + seconds
    while running and next_s < end_s:
        if (dt := next_s - time.monotonic()) > 0:
            time.sleep(dt)
        late = time.monotonic() - next_s
        if late > threshold_s:
            stalls.append((next_s, late))
        next_s = max(next_s + PERIOD_S * rnd.uniform(0.5, 1.5), time.monotonic())
    print(
        json.dumps(
            {
                "cpu": cpu,
                "fifo": fifo,
                "stalls_over_3ms": sum(n >= 3e-3 for _, n in stalls),
                "max_ms": round(max((n for _, n in stalls), default=0.0) * 1e3, 2),
                "stalls": stalls,  # (CLOCK_MONOTONIC of the due wake-up, how late [s])
            }
        ),
        flush=True,
    )


class StallWatch:
    """One watcher process per CPU for the `with` block."""

    def __init__(self, threshold_s: float = 1e-3, *, enabled: bool = True) -> None:
        self.threshold_s, self.enabled = threshold_s, enabled
        self.stalls: list[Stall] = []
        self.fifo = True
        self._procs: list[subprocess.Popen[str]] = []

    def __enter__(self) -> Self:
        try:
            for cpu in sorted(os.sched_getaffinity(0)) if self.enabled else ():
                p = subprocess.Popen(
                    [sys.executable, __file__, "--child", str(cpu), str(self.threshold_s)],
                    stdout=subprocess.PIPE,
                    text=True,
                )
                self._procs.append(p)
            for cpu, p in enumerate(self._procs):
                if p.stdout is None or p.stdout.readline().strip() != "ready":
                    raise RuntimeError(f"the stall probe of CPU {cpu} did not start")
        except BaseException:
            self._kill()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            for p in self._procs:
                p.send_signal(signal.SIGTERM)
            for p in self._procs:
                out, _ = p.communicate(timeout=10)
                got = json.loads(out.strip().splitlines()[-1])
                self.fifo = self.fifo and got["fifo"]
                self.stalls += [Stall(s, n, got["cpu"]) for s, n in got["stalls"]]
        finally:
            self._kill()
        self.stalls.sort(key=lambda s: s.start_s)

    def _kill(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("seconds", type=float, nargs="?")
    ap.add_argument("--threshold-ms", type=float, default=2.0, help="a wake-up this late is a stall")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        watch(int(args.child[0]), float(args.child[1]), child=True)
        return
    if args.seconds is None:
        ap.error("how many seconds?")
    kids = []
    for cpu in sorted(os.sched_getaffinity(0)):
        pid = os.fork()
        if pid == 0:
            watch(cpu, args.threshold_ms * 1e-3, args.seconds)
            os._exit(0)
        kids.append(pid)
    for pid in kids:
        os.waitpid(pid, 0)


if __name__ == "__main__":
    main()
