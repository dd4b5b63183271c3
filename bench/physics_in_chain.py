"""The emulator's physics per period inside the running chain, by where the chain's processes run.

WHY: `bench/physics_cold.py` shows that a period of physics costs more CPU on a vCPU that ran
other processes since; this measures it in the user's chain (bus, `emulate --time wall`, `run
--enable --telemetry`), with the config's placement or another (`--set realtime.chain_cpu=off`),
so placements compare in one sitting. The emulator runs as `mrm-hil emulate` does, with
`Arm.advance` wrapped to time each call as its thread's CPU time (printed when it exits).

Usage: python bench/physics_in_chain.py [--seconds 30] [--pairs 2] [--set realtime.chain_cpu=off ...]
Each pair runs the config's placement, then the one given with --set.
"""

from __future__ import annotations

import argparse
import atexit
import re
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from chain import ROOT, Chain, Proc, daemon_stats, wait_log
from procstat import cpu_s

TIMED = "physics per 1 ms period:"


def emulator_child(argv: list[str]) -> None:
    """`mrm-hil emulate ARGV` with Arm.advance timed; prints the figure at exit."""
    from virtual_bus import arm as arm_mod

    advance = arm_mod.Arm.advance
    spent: list[float] = []

    def timed(self: arm_mod.Arm, refs: Sequence[float], duration_s: float) -> None:
        start = time.thread_time()
        advance(self, refs, duration_s)
        if abs(duration_s - 1e-3) < 1e-9:  # a period's look-ahead, not a catch-up's chunk
            spent.append(time.thread_time() - start)

    def report() -> None:
        cpu = np.array(spent[2000:]) * 1e6  # after start-up and the enable
        if len(cpu):
            print(f"{TIMED} p50 {np.median(cpu):.0f} µs, mean {cpu.mean():.0f} µs, n {len(cpu)}", flush=True)

    arm_mod.Arm.advance = timed  # type: ignore[method-assign,assignment]
    atexit.register(report)
    from service.cli import main

    sys.argv = ["mrm-hil", *argv]
    main()


def one_run(out: Path, seconds: float, overrides: list[str]) -> str:
    c = Chain(out, overrides=overrides)
    try:
        bus = c.start_bus()
        log = out / "emulate.log"
        p = subprocess.Popen(
            [sys.executable, __file__, "--emulator-child", "emulate", "--time=wall", *c.sets],
            stdout=log.open("w"),
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        emu = Proc("emulate", p, log)
        c.procs.append(emu)
        wait_log(log, "mrm-hil emulate: nodes", 60.0)
        daemon = c.start_daemon(seconds)
        time.sleep(min(5.0, seconds / 4))
        procs = {"bus": bus, "emulate": emu, "run": daemon}
        before, t0 = {k: cpu_s(v.popen.pid) for k, v in procs.items()}, time.monotonic()
        time.sleep(seconds / 2)
        after, t1 = {k: cpu_s(v.popen.pid) for k, v in procs.items()}, time.monotonic()
        daemon.popen.wait(seconds + 60)
    finally:
        c.stop()
    share = " ".join(f"{k} {100 * (after[k] - before[k]) / (t1 - t0):.0f}%" for k in procs)
    found = re.search(rf"^{TIMED} (.*)$", log.read_text(errors="replace"), re.M)
    stats = daemon_stats(out / "run.log") or {}
    return (
        f"{found.group(1) if found else 'no figure'} | CPU {share} | "
        f"SYNC→last command p50 {stats.get('latency_p50_s', float('nan')) * 1e6:.0f} µs"
    )


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--emulator-child":
        emulator_child(sys.argv[2:])
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "physics_in_chain")
    args = ap.parse_args()
    other = " ".join(args.overrides) or "(the same)"
    for r in range(args.pairs):
        for label, sets in (("config", []), (other, args.overrides)):
            print(f"round {r + 1} {label:32s} {one_run(args.out, args.seconds, sets)}", flush=True)


if __name__ == "__main__":
    main()
