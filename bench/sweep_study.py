"""The paper's open question (docs/results.md § 6): can the proposed law keep its ≥ 33 % / 40 %
torque-RMS reduction without sitting at the current limit?

`mrm-hil sweep` over rbf_robust's free parameters (ρ_f, ε, η) against two baseline switching
gains on the paper-like config. Runs are kept in out/sweep-study/runs (a rerun is instant).
Prints the markdown table of the Pareto-relevant rows and writes docs/img/sweep-tradeoff.png.
Usage: python bench/sweep_study.py
"""

from __future__ import annotations

import os
from pathlib import Path

from service.cli.sweep import write_table
from service.harness.sweep import Sweep, local_pool, parse_axis

ROOT = Path(__file__).resolve().parents[1]
GRID = [
    "controller.rbf_robust.rho_f_nm=4,8,12",
    "controller.rbf_robust.epsilon_rad_s=0.1,0.3,1",
    "controller.rbf_robust.eta_nm_per_rad=0.5,2",
    "controller.robust.bound_gain=0.05,0.1455",
]
K = (
    "controller.rbf_robust.rho_f_nm",
    "controller.rbf_robust.epsilon_rad_s",
    "controller.rbf_robust.eta_nm_per_rad",
)
GAIN = "controller.robust.bound_gain"


def main() -> None:
    sweep = Sweep(ROOT / "config" / "mrm2-paperlike.toml", [parse_axis(g) for g in GRID])
    out = ROOT / "out" / "sweep-study"
    rows = sweep.execute(out / "runs", local_pool(os.cpu_count() or 1))
    write_table(rows, out)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3), sharey=True)
    for ax, gain in zip(axes, (0.05, 0.1455), strict=True):
        sel = [r for r in rows if r[GAIN] == gain]
        sc = ax.scatter(
            [r["rbf_robust.joint1.saturated_pct"] for r in sel],
            [100 * r["reduction.joint1"] for r in sel],
            c=[r["rbf_robust.joint1.tracking_rms_deg"] for r in sel],
            s=[40 + 4000 * r["rbf_robust.joint1.chattering_nm"] for r in sel],
            cmap="viridis_r",
            edgecolors="k",
        )
        for r in sel:
            ax.annotate(
                f"{r[K[0]]:g}/{r[K[1]]:g}/{r[K[2]]:g}",
                (r["rbf_robust.joint1.saturated_pct"], 100 * r["reduction.joint1"]),
                fontsize=6,
                xytext=(3, 3),
                textcoords="offset points",
            )
        base_sat = sel[0]["robust.joint1.saturated_pct"]
        ax.axhline(33.3, color="r", lw=0.8, ls="--", label="paper: 33.3 %")
        ax.set_title(f"baseline bound_gain {gain:g} (itself at the limit {base_sat:.1f} %)", fontsize=9)
        ax.set_xlabel("rbf_robust joint 1 at the current limit [% of periods]")
        ax.legend(loc="lower right", fontsize=8)
        fig.colorbar(sc, ax=ax, label="rbf_robust joint 1 tracking RMS [°]")
    axes[0].set_ylabel("joint 1 torque-RMS reduction vs robust [%]")
    fig.suptitle("rbf_robust ρ_f / ε / η (labels); marker size = chattering", fontsize=10)
    fig.tight_layout()
    png = ROOT / "docs" / "img" / "sweep-tradeoff.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    print(f"figure: {png.relative_to(ROOT)}")

    print(
        "| ρ_f | ε | η | baseline gain | reduction j1 / j2 | at limit j1 [%] (baseline) "
        "| chattering j1 (baseline) | tracking RMS j1 / j2 [°] (baseline j1) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (r[GAIN], r["rbf_robust.joint1.saturated_pct"])):
        print(
            f"| {r[K[0]]:g} | {r[K[1]]:g} | {r[K[2]]:g} | {r[GAIN]:g} "
            f"| {100 * r['reduction.joint1']:+.1f} / {100 * r['reduction.joint2']:+.1f} % "
            f"| {r['rbf_robust.joint1.saturated_pct']:.1f} ({r['robust.joint1.saturated_pct']:.1f}) "
            f"| {r['rbf_robust.joint1.chattering_nm']:.4f} ({r['robust.joint1.chattering_nm']:.4f}) "
            f"| {r['rbf_robust.joint1.tracking_rms_deg']:.4f} / "
            f"{r['rbf_robust.joint2.tracking_rms_deg']:.4f} ({r['robust.joint1.tracking_rms_deg']:.4f}) |"
        )


if __name__ == "__main__":
    main()
