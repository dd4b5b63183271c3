"""`mrm-hil experiment`: rbf_robust vs robust vs pd on the same trajectory, seed and arm.

Lockstep over the in-process virtual bus, so results are reproducible bit for bit.
Writes DIR/results.json, DIR/traces/<controller>.npz and (unless --no-report) the
paper-figure PNGs + summary.md.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from service.cli.sim import Sim
from service.config import MrmConfig, load_config
from service.recording import RecordingSink, joint_metrics


def default_duration_s(cfg: MrmConfig) -> float:
    """One period of joint 1's reference (36 s for the paper's eq 63)."""
    return 2.0 * math.pi / cfg.trajectory.omega_rad_s[0]


def run_one(cfg: MrmConfig, controller: str, duration_s: float, progress: Any = None) -> RecordingSink:
    n = round(duration_s / cfg.loop.period_s) + 10
    sink = RecordingSink(n, len(cfg.modules))
    with Sim(cfg, controller=controller, sink=sink) as sim:
        err = sim.loop.request_enable()
        if err:
            raise RuntimeError(err)
        chunk = 1.0
        done = 0.0
        sim.loop.run(cfg.loop.period_s)  # the enabling cycle
        while done < duration_s - 1e-9 and sim.loop.state.value == "enabled":
            step = min(chunk, duration_s - done)
            target = sim.loop.cycle + round(step / cfg.loop.period_s)
            while sim.loop.cycle < target and sim.loop.state.value == "enabled":
                sim.loop.run_once()
            done += step
            if progress is not None:
                progress(step)
    return sink


def run_experiment(
    cfg: MrmConfig, controllers: list[str], duration_s: float, out: Path, console: Console
) -> dict[str, Any]:
    names = [m.name for m in cfg.modules]
    results: dict[str, Any] = {
        "config": cfg.model_dump(mode="json"),
        "duration_s": duration_s,
        "controllers": {},
    }
    with Progress(
        TextColumn("{task.description:<12}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as progress:
        for name in controllers:
            task = progress.add_task(name, total=duration_s)
            sink = run_one(cfg, name, duration_s, lambda s, t=task: progress.advance(t, s))
            faults = [m for k, m, _ in sink.events if k == "fault"]
            sink.save(out / "traces" / f"{name}.npz")
            entry: dict[str, Any] = {"joints": joint_metrics(sink.trace(), names)}
            if faults:
                entry["faults"] = faults
            results["controllers"][name] = entry
    ctl = results["controllers"]
    if "rbf_robust" in ctl and "robust" in ctl:
        results["torque_rms_reduction"] = [
            (b["torque_rms_nm"] - a["torque_rms_nm"]) / b["torque_rms_nm"]
            for a, b in zip(ctl["rbf_robust"]["joints"], ctl["robust"]["joints"], strict=True)
        ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    return results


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
    unknown = set(controllers) - {"rbf_robust", "robust", "pd"}
    if unknown:
        console.print(f"[red]unknown controllers: {', '.join(sorted(unknown))}[/red]")
        return 2
    results = run_experiment(cfg, controllers, duration, args.out, console)
    print_table(results, console)
    if not args.no_report:
        from dashboards.report import write_report

        write_report(args.out)
        console.print(f"report: {args.out}/summary.md and {args.out}/fig*.png")
    console.print(f"results: {args.out / 'results.json'}")
    return 0
