"""`calibrate` on the emulator in lockstep: identified values beside the emulator's truth.

Truth: the realised constant part of each module's friction (nominal + its drawn offset, the
slow variation averages out over a run) and the commissioning torsion zero of config/mrm2.toml
(derived from the truth's kinematic error at the homing pose). Also the friction each speed's
passes measured beside what the emulated rotor felt over the same passes.

Usage: python bench/bench_calibrate.py [--seeds 1,2,3] [--sweeps 4] [--constant-friction] [--zero-start 0]
                                      [--set KEY=VALUE ...]

--constant-friction runs a truth whose friction does not drift (variation_fraction 0): what is
left is the method's own error. With the drift (the default truth) each parameter also moves by
±0.4 ρ on a 20-60 s period during the sweep (f_τ: ±22 s²/rad², ±27 % of 80), so the summary
shows the error against both the constant part and the sweep's own mean.
"""

from __future__ import annotations

import argparse
import math
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from service.calibration.identify import speed_points
from service.calibration.overlay import FRICTION_KEYS, friction_values
from service.calibration.plan import DEFAULT_SPEEDS_RAD_S
from service.calibration.run import CALIBRATION_DAMPING_PER_CYCLE, follow_plan, identify, plan_for, start_plan
from service.config import load_config
from service.harness.lockstep import Sim
from service.recording import RecordingSink

ROOT = Path(__file__).resolve().parents[1]
NAMES = FRICTION_KEYS


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1", help="emulator seeds, comma separated (default 1)")
    ap.add_argument("--constant-friction", action="store_true", help="a truth without friction drift")
    ap.add_argument("--sweeps", type=int, default=4, help="speed sweeps per joint (calibrate --sweeps)")
    ap.add_argument("--zero-start", type=float, default=None, help="start from this torsion zero (rad)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    args = ap.parse_args()
    sets = ["emulator.settle_s=0.3", f"controller.pd.damping_per_cycle={CALIBRATION_DAMPING_PER_CYCLE}"]
    sets += args.overrides
    if args.zero_start is not None:
        sets.append(f"estimator.torsion_zero_rad=[{args.zero_start}, {args.zero_start}]")
    summary: list[tuple[int, str, list[float], list[float]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.constant_friction:
            sets.append(f'emulator.truth="{_constant_truth(Path(tmp))}"')
        for seed in (int(x) for x in args.seeds.split(",")):
            summary += run(seed, [*sets, f"emulator.seed={seed}"], args.sweeps)
    print(f"\nsummary: error of each identified friction parameter ({', '.join(NAMES)})")
    print(f"  {'seed':>4s} {'joint':8s} {'against the constant part':>40s}   {'against the sweep mean':>40s}")
    for seed, name, err, err_sweep in summary:
        row = " ".join(f"{e:+8.1%}" for e in err)
        row_d = " ".join(f"{e:+8.1%}" for e in err_sweep)
        print(f"  {seed:4d} {name:8s} {row}   {row_d}")
    worst = [max(abs(r[2][i]) for r in summary) for i in range(len(NAMES))]
    worst_row = ", ".join(f"{n} {w:.1%}" for n, w in zip(NAMES, worst, strict=True))
    print(f"  worst against the constant part: {worst_row}")


def _constant_truth(directory: Path) -> Path:
    """The default truth with its friction drift switched off (a copy; the URDF path made absolute)."""
    src = ROOT / "config" / "mrm2-emulator.toml"
    text = src.read_text(encoding="utf-8")
    text = re.sub(r"^variation_fraction\s*=\s*[0-9.]+", "variation_fraction = 0.0", text, flags=re.M)
    urdf = r'^urdf\s*=\s*"([^"]+)"'
    text = re.sub(urdf, lambda m: f'urdf = "{(src.parent / m[1]).resolve()}"', text, flags=re.M)
    out = directory / "truth-constant-friction.toml"
    out.write_text(text, encoding="utf-8")
    return out


def run(seed: int, sets: list[str], sweeps: int) -> list[tuple[int, str, list[float], list[float]]]:
    cfg = load_config(ROOT / "config" / "mrm2.toml", sets)
    commissioned = load_config(ROOT / "config" / "mrm2.toml").estimator.torsion_zero_rad
    plan = plan_for(cfg, [0, 1], DEFAULT_SPEEDS_RAD_S, sweeps=sweeps)
    sink = RecordingSink(round(plan.duration_s / cfg.loop.period_s) + 2000, 2)
    felt: list[list[float]] = []
    now: list[list[tuple[float, ...]]] = []  # each module's friction parameters at each cycle

    def observe(sim: Sim) -> None:
        felt.append(sim.emulator.truth().friction_nm)
        now.append([a.friction.parameters_at(sim.emulator.now_s) for a in sim.emulator.arm.actuators])

    t0 = time.perf_counter()
    with Sim(cfg, controller="pd", sink=sink) as sim:
        start_plan(sim.loop, plan)
        follow_plan(sim.loop, plan, sink, lambda _: observe(sim))
        truth = []
        for act in sim.emulator.arm._acts:
            nominal, offsets = act.friction._nominal, act.friction.offsets
            truth.append([n + o for n, o in zip(nominal, offsets, strict=True)])
    wall = time.perf_counter() - t0
    results = identify(cfg, plan, sink, [0, 1])
    on = sink.enabled[: sink.n]
    tr = sink.trace(enabled_only=False)
    t, q, f_true = tr["t_s"][on], tr["q_rad"][on], np.array(felt)[: sink.n][on]
    params_now = np.array(now)[: sink.n][on]  # (cycle, joint, parameter)
    print(
        f"\nseed {seed}: calibrate in lockstep: {plan.duration_s:.0f} s of motion in {wall:.1f} s wall, "
        f"law pd, damping {cfg.controller.pd.damping_per_cycle:g} per cycle"
    )
    out = []
    for r, tv in zip(results, truth, strict=True):
        got = friction_values(r)
        print(f"{r.name}: gear torque at the homing pose {', '.join(f'{x:.2f}' for x in r.loads_nm)} N·m")
        # the truth's slow variation (±0.4 ρ: ±22 s²/rad² on f_τ) moves it during the sweep itself
        sweep = [p for p in plan.passes if p.joint == r.joint and p.pose == 0]
        in_sweep = np.zeros(len(t), dtype=bool)
        for p in sweep:
            in_sweep |= (t >= p.t0_s) & (t <= p.t1_s)
        during = params_now[in_sweep, r.joint].mean(axis=0)
        print(
            f"  {'':20s} {'identified':>12s} {'± 1σ':>8s} {'truth':>10s} {'error':>8s}"
            f" {'in the sweep':>13s} {'error':>8s}"
        )
        errs, errs_d = [], []
        for name, g, sd, tv_, dv in zip(NAMES, got, r.friction.sd, tv, during, strict=True):
            err = (g - tv_) / tv_ if tv_ else math.nan
            err_d = (g - dv) / dv if dv else math.nan
            errs.append(err)
            errs_d.append(err_d)
            print(f"  {name:20s} {g:12.4g} {sd:8.2g} {tv_:10.4g} {err:+8.1%} {dv:13.4g} {err_d:+8.1%}")
        out.append((seed, r.name, errs, errs_d))
        zc = commissioned[r.joint]
        print(
            f"  {'torsion_zero_rad':20s} {r.torsion_zero_rad:12.4e} {r.torsion_zero_sd_rad:8.1e} {zc:10.4e} "
            f"{(r.torsion_zero_rad - zc) * 1e6:+7.1f} µrad (started at {r.torsion_zero_used_rad:.4e})"
        )
        k = "not identified" if r.k_f0_nm_per_rad is None else f"{r.k_f0_nm_per_rad:.5g}"
        print(f"  {'k_f0_nm_per_rad':20s} {k:>12s} (config {cfg.estimator.k_f0_nm_per_rad:.5g})")
        felt_points = speed_points(sweep, t, q[:, r.joint], f_true[:, r.joint])
        print("  speed rad/s   measured N·m   felt by the rotor N·m   time stuck")
        for mp, fp in zip(r.points, felt_points, strict=True):
            speed, measured, rotor = mp.speed_rad_s, mp.friction_nm, fp.friction_nm
            print(f"  {speed:10.3f} {measured:14.3f} {rotor:14.3f} {mp.stuck_share:17.0%}")
    return out


if __name__ == "__main__":
    main()
