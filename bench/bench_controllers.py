"""Step cost of each controller and of the estimator, in µs per step per joint (goal ≤ 20 µs).

Run: .venv/bin/python bench/bench_controllers.py [--joints 2] [--steps 20000]
"step" is the law alone; "step+internals" adds building the telemetry arrays each cycle.
The laws run as the simulations run them: rbf_robust's step compiled where numba is installed
(the daemon runs its Python step), printed a second time as "rbf_robust/py", so the ratio is
measured in one run.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.controllers import NAMES, Controller, make_controller
from service.controllers.base import JointStates, PlantModel
from service.controllers.params import EstimatorParams, RbfRobustParams, TrajectoryParams
from service.controllers.rbf_robust import RbfRobustController
from service.estimator import Estimator
from service.trajectory import SineTrajectory


def _best_us(fn: Callable[[int], object], steps: int, repeats: int = 5) -> float:
    """Best of `repeats` runs, µs per call: the least-disturbed figure on a shared machine."""
    best = math.inf
    for _ in range(repeats):
        gc.disable()
        t0 = time.perf_counter()
        for k in range(steps):
            fn(k)
        dt = time.perf_counter() - t0
        gc.enable()
        best = min(best, dt / steps * 1e6)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--joints", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    n, steps, dt = args.joints, args.steps, 1e-3
    plant = PlantModel(gear_ratio=np.full(n, 101.0), rotor_inertia_kgm2=np.full(n, 1.08e-5))
    traj = SineTrajectory.from_params(
        TrajectoryParams(amplitude_deg=[20.0] * n, omega_rad_s=[math.pi / 18.0] * n)
    )
    refs = [traj.sample(k * dt) for k in range(1000)]
    rng = np.random.default_rng(1)
    states = [
        JointStates(
            q_rad=r.q_rad + rng.normal(0, 1e-3, n),
            dq_rad_s=r.dq_rad_s + rng.normal(0, 1e-2, n),
            tau_fc_nm=rng.normal(5.0, 1.0, n),
        )
        for r in refs
    ]
    print(f"joints={n} steps={steps} (best of 5), µs per step per joint; goal <= 20")
    laws = [(name, make_controller(name, None, plant, compiled=True)) for name in NAMES]
    if any(getattr(law, "compiled", False) for _, law in laws):
        laws.append(("rbf_robust/py", RbfRobustController(RbfRobustParams(), plant, compiled=False)))
    for name, c in laws:

        def step(k: int, c: Controller = c) -> object:
            return c.step(k * dt, dt, states[k % 1000], refs[k % 1000])

        def step_int(k: int, c: Controller = c) -> object:
            c.step(k * dt, dt, states[k % 1000], refs[k % 1000])
            return c.internals

        us, us_i = _best_us(step, steps), _best_us(step_int, steps)
        print(
            f"  {name:<11} step {us / n:6.2f}   step+internals {us_i / n:6.2f}"
            f"   (total {us:.1f} / {us_i:.1f})"
        )
    est = Estimator(EstimatorParams(), plant, [2000] * n, [17] * n)
    counts = [([7 * k + j for j in range(n)], [k + j for j in range(n)]) for k in range(1000)]
    tau_w = np.full(n, 0.05)

    def upd(k: int) -> object:
        m, lk = counts[k % 1000]
        return est.update(m, lk, tau_w, dt)

    us = _best_us(upd, steps)
    print(f"  {'estimator':<11} update {us / n:6.2f}   (total {us:.1f})")
    us = _best_us(lambda k: traj.sample(k * dt), steps)
    print(f"  {'trajectory':<11} sample {us / n:6.2f}   (total {us:.1f})")


if __name__ == "__main__":
    main()
