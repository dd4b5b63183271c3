"""`mrm-hil sweep`: the experiment over a grid of config values; a table, plots, resumable.

    mrm-hil sweep --grid controller.robust.bound_gain=0,0.05,0.1455 \\
                  --grid controller.rbf_robust.rho_f_nm=4,8,12 --out out/sweep [--dask tcp://127.0.0.1:8786]

Each run is kept in `OUT/runs/<hash>.json`; a rerun (or a resumed, interrupted sweep) does only
what is missing. The table is `OUT/sweep.csv` and `OUT/sweep.json`; one PNG per swept pair.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from service.harness.sweep import Sweep, dask_cluster, local_pool, parse_axis


def main(args: argparse.Namespace) -> int:
    console = Console()
    axes = [parse_axis(g) for g in args.grid]
    sweep = Sweep(
        args.config,
        axes,
        overrides=args.overrides,
        controllers=[c.strip() for c in args.controllers.split(",") if c.strip()],
        duration_s=args.duration,
        sample=args.sample,
        seed=args.seed,
    )
    out: Path = args.out
    jobs = args.jobs or os.cpu_count() or 1
    submit = dask_cluster(args.dask) if args.dask else local_pool(jobs)
    where = f"Dask at {args.dask}" if args.dask else f"{jobs} local processes"
    console.print(
        f"[bold]sweep[/bold]: {len(sweep.points)} points × {len(sweep.controllers)} controllers, "
        f"{len(sweep.runs())} distinct runs of {sweep.duration_s:g} s, on {where}"
    )
    with Progress(
        TextColumn("runs"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console
    ) as progress:
        task = progress.add_task("runs", total=len(sweep.runs()))
        rows = sweep.execute(out / "runs", submit, lambda done, total: progress.update(task, completed=done))
    write_table(rows, out)
    for path in plot(rows, [a.key for a in axes], out):
        console.print(f"plot: {path}")
    console.print(f"table: {out / 'sweep.csv'} and {out / 'sweep.json'}")
    return 0


def write_table(rows: list[dict[str, Any]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with (out / "sweep.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in row.items()})


def _figure_metric(rows: list[dict[str, Any]]) -> str:
    """The headline of a point: the torque reduction on joint 1 if both laws ran, else a tracking RMS."""
    keys = list(rows[0])
    return next((k for k in keys if k.startswith("reduction.")), next(k for k in keys if "tracking_rms" in k))


def plot(rows: list[dict[str, Any]], keys: list[str], out: Path) -> list[Path]:
    """A line per swept key (one axis) or a heatmap per swept pair, of the headline metric."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = _figure_metric(rows)
    paths = []
    pairs = [(k,) for k in keys] if len(keys) == 1 else list(itertools.combinations(keys, 2))
    for pair in pairs:
        fig, ax = plt.subplots(figsize=(6, 4.2))
        if len(pair) == 1:
            pts = sorted((r[pair[0]], r[metric]) for r in rows)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-")
            ax.set_xlabel(pair[0])
            ax.set_ylabel(metric)
        else:
            xs = sorted({r[pair[0]] for r in rows})
            ys = sorted({r[pair[1]] for r in rows})
            sums = [[0.0] * len(xs) for _ in ys]
            counts = [[0] * len(xs) for _ in ys]
            for r in rows:  # the other swept keys: the mean over the points sharing (x, y)
                yi, xi = ys.index(r[pair[1]]), xs.index(r[pair[0]])
                sums[yi][xi] += r[metric]
                counts[yi][xi] += 1
            grid = [
                [t / n if n else float("nan") for t, n in zip(sr, cr, strict=True)]
                for sr, cr in zip(sums, counts, strict=True)
            ]
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
            for yi, row in enumerate(grid):
                for xi, v in enumerate(row):
                    label = f"{v:+.2f}" if "reduction" in metric else f"{v:.4f}"
                    ax.text(xi, yi, label, ha="center", va="center", color="white", fontsize=8)
            ax.set_xlabel(pair[0])
            ax.set_ylabel(pair[1])
            fig.colorbar(im, ax=ax, label=metric)
        ax.set_title(metric if len(keys) <= 2 else f"{metric} (mean over the other swept keys)")
        fig.tight_layout()
        path = out / ("sweep-" + "-".join(k.replace(".", "_") for k in pair) + ".png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
