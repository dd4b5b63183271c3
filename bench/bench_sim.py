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
from collections.abc import Sequence
from pathlib import Path

from service.config import load_config
from service.harness.lockstep import Sim
from virtual_bus.plant import JointState

ROOT = Path(__file__).resolve().parents[1]


def run(seconds: float, controller: str) -> tuple[float, float, float]:
    """(simulated s per wall s, physics µs per cycle, pybullet's own calls µs per cycle)."""
    cfg = load_config(ROOT / "config" / "mrm2.toml")
    with Sim(cfg, controller=controller) as sim:
        arm = sim.emulator.arm
        plant = arm.plant
        spent = {"physics": 0.0, "pybullet": 0.0}
        advance, step = arm.advance, plant.step

        def timed_advance(refs: Sequence[float], duration_s: float) -> None:
            t = time.perf_counter()
            advance(refs, duration_s)
            spent["physics"] += time.perf_counter() - t

        def timed_step(torques: list[float], limits: list[float]) -> Sequence[JointState]:
            t = time.perf_counter()
            out = step(torques, limits)
            spent["pybullet"] += time.perf_counter() - t
            return out

        arm.advance = timed_advance  # type: ignore[method-assign,assignment]
        plant.step = timed_step  # type: ignore[method-assign,assignment]
        sim.loop.request_enable()
        sim.loop.run_once()
        n = round(seconds / cfg.loop.period_s)
        spent["physics"] = spent["pybullet"] = 0.0
        t0 = time.perf_counter()
        for _ in range(n):
            sim.loop.run_once()
        wall = time.perf_counter() - t0
    return seconds / wall, spent["physics"] / n * 1e6, spent["pybullet"] / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    print("(physics: the emulator's Arm.advance, of which pybullet: Plant.step, its set/step/get calls)")
    for controller in ("rbf_robust", "robust", "pd"):
        rate, physics_us, pybullet_us = run(args.seconds, controller)
        cycle_us = 1e6 / (rate * 1000)
        print(
            f"{controller:10s}: {rate:5.1f} simulated s per wall s ({cycle_us:.0f} µs per 1 ms cycle; "
            f"physics {physics_us:.0f} µs, of which pybullet {pybullet_us:.0f} µs; "
            f"the rest {cycle_us - physics_us:.0f} µs)"
        )
    if args.profile:
        prof = cProfile.Profile()
        prof.runcall(run, min(args.seconds, 5.0), "rbf_robust")  # the timers add ~2 µs a cycle here
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(18)
        print(out.getvalue())


if __name__ == "__main__":
    main()
