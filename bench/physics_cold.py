"""What one period of the emulator's physics costs in CPU, by what ran on its CPU before.

WHY: on this VM the same `Arm.advance` (1 ms, four pybullet steps) costs 1.5-3x more CPU when its
process sleeps between periods, or shares its vCPU with the rest of the chain, than in a loop
that never sleeps: a halted vCPU and a vCPU that ran other processes both come back with cold
caches (docs/realtime.md, thirteenth round). This is the standalone half of that measurement;
`realtime.chain_cpu` decides the in-chain half.

Each mode runs the physics 3000 periods at SCHED_FIFO 70 (where allowed) and prints the thread's
CPU time per period (preemption and steal not counted):
- busy: back to back;
- sleep: to the next 1 ms tick, as the emulator does between SYNCs;
- pinned: sleep, pinned to the last CPU;
- pinned+poller: the same, an idle-class process spinning on that CPU (`realtime.keep_cpus_awake`).

Usage: python bench/physics_cold.py [--periods 3000] [--pairs 2]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time

import numpy as np

from service.keep_awake import KeepAwake, Plan
from service.rtsched import RealtimeUnavailable, apply_realtime

MODES = ("busy", "sleep", "pinned", "pinned+poller")


def child(mode: str, periods: int) -> None:
    """One mode in this process: print the p50 and mean CPU µs per period."""
    from virtual_bus.arm import Arm
    from virtual_bus.truth import load_truth

    if mode.startswith("pinned"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    with contextlib.suppress(RealtimeUnavailable):  # the normal scheduler where FIFO is refused
        apply_realtime(70)
    arm = Arm(load_truth(), seed=1)
    arm.set_brakes([False, False])
    for _ in range(500):  # warm: the arm moving, the kernel's caches loaded
        arm.advance([0.3, -0.2], 1e-3)
    cpu = np.empty(periods)
    t0 = time.monotonic()
    for k in range(periods):
        if mode != "busy":
            wait_s = t0 + k * 1e-3 - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
        start = time.thread_time()
        arm.advance([0.3 * np.sin(k / 100), -0.2], 1e-3)
        cpu[k] = time.thread_time() - start
    print(f"{np.median(cpu) * 1e6:.0f} {cpu.mean() * 1e6:.0f}")


def run_mode(mode: str, periods: int) -> tuple[float, float]:
    with KeepAwake() as awake:  # the daemon's own poller, on the CPU the child is pinned to
        if mode == "pinned+poller":
            awake.start(Plan(pm_qos=False, pollers=True), {max(os.sched_getaffinity(0))})
        out = subprocess.run(
            [sys.executable, __file__, "--child", mode, "--periods", str(periods)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
    return float(out[-2]), float(out[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--periods", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=2, help="rounds over all modes, interleaved")
    ap.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.periods)
        return
    print("Arm.advance(1 ms), CPU time of its thread per period (p50 / mean µs):")
    for r in range(args.pairs):
        for mode in MODES:
            p50, mean = run_mode(mode, args.periods)
            print(f"  round {r + 1} {mode:14s} {p50:5.0f} / {mean:5.0f}", flush=True)


if __name__ == "__main__":
    main()
