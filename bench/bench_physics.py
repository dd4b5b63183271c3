"""Physics-only speed of the emulated 2-module arm: simulated seconds per wall second.

The whole emulator (CAN frames + firmware twins + controller + physics) must run >= 10x
real time, so one 1 ms control period of physics (4 steps at 0.25 ms) should cost well
under 100 us. Prints the figures, pybullet's own share (its calls alone, no drive-train models),
and a cProfile top-15; asserts nothing.
Run: .venv/bin/python bench/bench_physics.py
"""

from __future__ import annotations

import cProfile
import io
import math
import pstats
import time

from virtual_bus.arm import Arm
from virtual_bus.truth import load_truth

PERIOD_S = 1e-3
SIM_S = 5.0


def currents(t_s: float) -> list[float]:
    """Moving arm: both joints slip back and forth, with sticks at the reversals."""
    return [0.314 + 0.4 * math.sin(2 * math.pi * 0.8 * t_s), 0.06 + 0.4 * math.sin(2 * math.pi * 1.3 * t_s)]


def run(arm: Arm, sim_s: float, moving: bool) -> None:
    for k in range(round(sim_s / PERIOD_S)):
        arm.advance(currents(k * PERIOD_S) if moving else [0.0, 0.0], PERIOD_S)


def measure(moving: bool) -> tuple[float, float]:
    arm = Arm(load_truth(), seed=1)
    arm.set_brakes([not moving, not moving])
    run(arm, 0.2, moving)  # warm-up
    wall0, cpu0 = time.perf_counter(), time.process_time()
    run(arm, SIM_S, moving)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    arm.close()
    return wall, cpu


def plant_floor(changing_limits: bool, steps: int = 20_000) -> float:
    """µs per 1 ms of pybullet's own calls (Plant.step: torques, rotor limits, step, states).

    WHY: lockstep's budget is 100 µs per 1 ms cycle for everything (issue 13); this is what the
    plant costs before a line of our Python runs. Moving, the stick limits change every step and
    are re-sent (a second pybullet call); at rest they are sent once."""
    arm = Arm(load_truth(), seed=1)
    plant = arm.plant
    per_ms = round(PERIOD_S / plant.step_s)
    torques = [0.01, 0.5, 0.01, 0.2]
    t0 = time.perf_counter()
    for k in range(steps):
        limits = [0.01 + (1e-7 * k if changing_limits else 0.0), 0.02]
        plant.step(torques, limits)
    wall = time.perf_counter() - t0
    arm.close()
    return wall / steps * per_ms * 1e6


def main() -> None:
    truth = load_truth()
    steps = round(PERIOD_S / truth.physics.step_s)
    step_ms = truth.physics.step_s * 1e3
    print(f"physics step {step_ms:.3f} ms, {steps} steps per {PERIOD_S * 1e3:.0f} ms advance")
    for label, moving in (("moving (brakes off, sine currents)", True), ("at rest (brakes on)", False)):
        wall, cpu = measure(moving)
        per_period_us = wall / (SIM_S / PERIOD_S) * 1e6
        print(
            f"{label:38s} {SIM_S / wall:6.1f} sim-s/wall-s  ({per_period_us:5.1f} us per 1 ms period,"
            f" cpu {SIM_S / cpu:6.1f} sim-s/cpu-s)"
        )
    for label, changing in (("limits re-sent every step (moving)", True), ("limits constant", False)):
        print(f"pybullet alone, {label:34s} {plant_floor(changing):5.1f} us per 1 ms period")
    arm = Arm(truth, seed=1)
    arm.set_brakes([False, False])
    prof = cProfile.Profile()
    prof.enable()
    run(arm, 1.0, True)
    prof.disable()
    arm.close()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(15)
    print("cProfile, 1 s simulated, moving (profiler overhead inflates Python-side calls):")
    print(out.getvalue())


if __name__ == "__main__":
    main()
