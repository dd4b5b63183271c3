"""How the paper's headline moves with the conventional baseline's switching gain.

The torque-RMS reduction of `rbf_robust` against `robust` (the paper's 33 % / 40 %) is
measured against a baseline whose hard-switching amplitude the paper never states, so it is
a function of that amplitude, not a constant. This is `mrm-hil sweep` over the baseline's
settings (service/harness/sweep.py: `rbf_robust` runs once, as it reads none of them; `robust` once per
setting; every run kept, so a rerun is instant), on the same
trajectory, seed and lockstep virtual bus as `mrm-hil experiment`, and prints a markdown table
for the README / docs/results.md.

Usage (36 s ≈ 12 s wall per run on one free core):
  python bench/sweep_baseline.py                                  # paper-like, bound_gain sweep
  python bench/sweep_baseline.py --bound-gains 0 --rho-f 0.3,4,12,16 # sweep robust.rho_f_nm
  python bench/sweep_baseline.py --config config/mrm2.toml --duration 12 --set loop.rate_hz=1000
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from service.config import MrmConfig, load_config
from service.controllers.params import RobustParams
from service.harness.experiment import default_duration_s
from service.harness.sweep import Axis, RunSpec, Sweep, local_pool

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GAINS = (0.0, 0.05, 0.1455, 0.3, 0.6)


@dataclass(frozen=True)
class Run:
    """Per-joint figures of one controller run (motor-side N·m, degrees)."""

    tracking_rms_deg: list[float]
    torque_rms_nm: list[float]
    chattering_nm: list[float]
    saturated_pct: list[float]  # share of periods at the module's current limit
    faults: list[str]


def stored_run(store: Path, spec: RunSpec) -> Run:
    """A run's figures as `mrm-hil sweep` stored them."""
    data = json.loads((store / f"{spec.key}.json").read_text())
    joints = data["joints"]
    return Run(
        tracking_rms_deg=[j["tracking_rms_deg"] for j in joints],
        torque_rms_nm=[j["torque_rms_nm"] for j in joints],
        chattering_nm=[j["chattering_nm"] for j in joints],
        saturated_pct=[j["saturated_pct"] for j in joints],
        faults=data["faults"],
    )


def switching_total_nm(cfg: MrmConfig) -> float:
    """The baseline's hard-switching amplitude on sgn r, link side [N·m] (ρ_F|Y| excluded)."""
    p: RobustParams = cfg.controller.robust
    return p.rho_f_nm + p.bound_gain * (p.rho_u_nm + p.rho_v_nm + p.rho_dh_nm + p.rho_ds_nm)


def _pair(values: list[float], fmt: str) -> str:
    return " / ".join(format(v, fmt) for v in values)


def _reduction(rbf: Run, base: Run) -> list[float]:
    return [
        (b - a) / b if b > 0.0 else math.nan
        for a, b in zip(rbf.torque_rms_nm, base.torque_rms_nm, strict=True)
    ]


def table(rbf: Run, rows: list[tuple[float, float, float, Run]], rbf_cfg: MrmConfig) -> str:
    """Markdown: one row per baseline setting, plus rbf_robust's own figures on top."""
    head = (
        "| law | robust ρ_f [link N·m] | bound_gain | hard switching [link N·m] "
        "| tracking RMS j1 / j2 [°] | torque RMS j1 / j2 [N·m] | chattering j1 / j2 [N·m/period] "
        "| saturated j1 / j2 [%] | rbf_robust torque-RMS reduction j1 / j2 "
        "| rbf_robust tracks better j1 / j2 |"
    )
    sep = "|" + "---|" * 10
    p = rbf_cfg.controller.rbf_robust
    lines = [
        head,
        sep,
        f"| rbf_robust | {p.rho_f_nm:g} (boundary layer ε = {p.epsilon_rad_s:g}) | – | 0 "
        f"| {_pair(rbf.tracking_rms_deg, '.4f')} | {_pair(rbf.torque_rms_nm, '.4f')} "
        f"| {_pair(rbf.chattering_nm, '.5f')} | {_pair(rbf.saturated_pct, '.1f')} | – | – |",
    ]
    for rho_f, gain, total, base in rows:
        red = _pair([100.0 * r for r in _reduction(rbf, base)], "+.1f")
        better = " / ".join(
            "yes" if a < b else "no" for a, b in zip(rbf.tracking_rms_deg, base.tracking_rms_deg, strict=True)
        )
        fault = " (FAULT)" if base.faults else ""
        lines.append(
            f"| robust{fault} | {rho_f:g} | {gain:g} | {total:.2f} "
            f"| {_pair(base.tracking_rms_deg, '.4f')} | {_pair(base.torque_rms_nm, '.4f')} "
            f"| {_pair(base.chattering_nm, '.5f')} | {_pair(base.saturated_pct, '.1f')} "
            f"| {red} % | {better} |"
        )
    return "\n".join(lines)


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "mrm2-paperlike.toml")
    ap.add_argument(
        "--duration", type=float, default=None, help="seconds; default one period of joint 1 (36 s)"
    )
    ap.add_argument(
        "--bound-gains",
        type=_floats,
        default=list(DEFAULT_GAINS),
        help="controller.robust.bound_gain values, comma separated",
    )
    ap.add_argument(
        "--rho-f",
        type=_floats,
        default=None,
        help="controller.robust.rho_f_nm values (baseline only); default: the config's",
    )
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="dotted.key=value (both laws)"
    )
    args = ap.parse_args()

    cfg = load_config(args.config, args.overrides)
    duration = args.duration if args.duration is not None else default_duration_s(cfg)
    rho_fs = args.rho_f if args.rho_f is not None else [cfg.controller.robust.rho_f_nm]
    axes = [
        Axis("controller.robust.rho_f_nm", tuple(rho_fs)),
        Axis("controller.robust.bound_gain", tuple(args.bound_gains)),
    ]
    sweep = Sweep(
        args.config, axes, overrides=args.overrides, controllers=("rbf_robust", "robust"), duration_s=duration
    )
    store = ROOT / "out" / "sweep-baseline" / "runs"  # resumable: a rerun only does what is missing
    sweep.execute(store, local_pool(os.cpu_count() or 1))  # rbf_robust runs once: it reads no robust.*
    rbf = stored_run(store, RunSpec(sweep.configs[0], "rbf_robust", duration))
    rows = [
        (point["controller.robust.rho_f_nm"], point["controller.robust.bound_gain"], switching_total_nm(c),
         stored_run(store, RunSpec(c, "robust", duration)))
        for point, c in zip(sweep.points, sweep.configs, strict=True)
    ]  # fmt: skip
    cmd = " ".join(
        [
            "python bench/sweep_baseline.py",
            f"--config {args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT) else args.config}",
            f"--duration {duration:g}",
            "--bound-gains " + ",".join(f"{g:g}" for g in args.bound_gains),
            *(["--rho-f " + ",".join(f"{r:g}" for r in args.rho_f)] if args.rho_f is not None else []),
            *(f"--set {o}" for o in args.overrides),
        ]
    )
    print(f"<!-- {cmd} -->")
    print(f"{duration:g} s, same trajectory and seed; reduction = (robust − rbf_robust) / robust\n")
    print(table(rbf, rows, cfg))


if __name__ == "__main__":
    main()
