"""Lockstep simulation speed: simulated seconds per wall second, every frame through python-can.

Runs the 2-module emulator + daemon (rbf_robust) on the in-process virtual bus in `sync`
time, as `mrm-hil experiment` does, and prints the figure plus a profile of where the
time goes. Usage: python bench/bench_sim.py [--seconds 10] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from pathlib import Path

from service.config import load_config
from service.harness.lockstep import Sim

ROOT = Path(__file__).resolve().parents[1]


def run(seconds: float, controller: str) -> float:
    cfg = load_config(ROOT / "config" / "mrm2.toml")
    with Sim(cfg, controller=controller) as sim:
        sim.loop.request_enable()
        sim.loop.run_once()
        n = round(seconds / cfg.loop.period_s)
        t0 = time.perf_counter()
        for _ in range(n):
            sim.loop.run_once()
        wall = time.perf_counter() - t0
    return seconds / wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    for controller in ("rbf_robust", "robust", "pd"):
        rate = run(args.seconds, controller)
        cycle_us = 1e6 / (rate * 1000)
        print(f"{controller:10s}: {rate:5.1f} simulated s per wall s ({cycle_us:.0f} µs per 1 ms cycle)")
    if args.profile:
        prof = cProfile.Profile()
        prof.runcall(run, min(args.seconds, 5.0), "rbf_robust")
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(18)
        print(out.getvalue())


if __name__ == "__main__":
    main()
