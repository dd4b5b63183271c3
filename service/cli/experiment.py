"""`mrm-hil experiment`: rbf_robust vs robust vs pd on the same trajectory, seed and arm.

Lockstep over the in-process virtual bus, so results are reproducible bit for bit.
Writes DIR/results.json, DIR/traces/<controller>.npz and (unless --no-report) the
paper-figure PNGs + summary.md.
"""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console
from rich.table import Table

from service.config import load_config
from service.controllers import NAMES
from service.harness.experiment import default_duration_s, run_experiment


def print_table(results: dict[str, Any], console: Console) -> None:
    table = Table(title=f"{results['duration_s']:g} s, same trajectory and seed")
    for col in (
        "controller",
        "joint",
        "tracking RMS [°]",
        "tracking max [°]",
        "torque RMS [Nm]",
        "chattering [Nm/period]",
        "max |Ŵ|",
    ):
        table.add_column(col, justify="right" if "[" in col or "Ŵ" in col else "left")
    for name, entry in results["controllers"].items():
        for j in entry["joints"]:
            table.add_row(
                name,
                j["name"],
                f"{j['tracking_rms_deg']:.4f}",
                f"{j['tracking_max_deg']:.4f}",
                f"{j['torque_rms_nm']:.4f}",
                f"{j['chattering_nm']:.5f}",
                f"{j['weight_max_abs']:.4f}",
            )
    console.print(table)
    if "torque_rms_reduction" in results:
        red = ", ".join(f"{r:+.1%}" for r in results["torque_rms_reduction"])
        console.print(f"control-torque RMS reduction rbf_robust vs robust (per joint): {red}")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    console = Console()
    duration = args.duration if args.duration is not None else default_duration_s(cfg)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = set(controllers) - set(NAMES)
    if unknown:
        console.print(f"[red]unknown controllers: {', '.join(sorted(unknown))}[/red]")
        return 2
    results = run_experiment(cfg, controllers, duration, args.out, console, jobs=args.jobs)
    print_table(results, console)
    if not args.no_report:
        from dashboards.report import write_report

        write_report(args.out)
        console.print(f"report: {args.out}/summary.md and {args.out}/fig*.png")
    console.print(f"results: {args.out / 'results.json'}")
    return 0
