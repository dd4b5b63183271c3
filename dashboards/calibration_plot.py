"""One PNG per calibrated joint: friction measured at each speed, both directions, and the fit.

Plain arrays in (dashboards depends on no service type but the telemetry schema); matplotlib Agg,
so it runs headless beside a module on a bench.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def plot_friction(
    path: Path,
    title: str,
    speeds_rad_s: Sequence[float],
    friction_nm: Sequence[float],
    friction_sd_nm: Sequence[float],
    fit: Callable[[F64], F64],
    fit_label: str,
) -> Path:
    v = np.asarray(speeds_rad_s, dtype=float)
    f = np.asarray(friction_nm, dtype=float)
    sd = np.asarray(friction_sd_nm, dtype=float)
    fig, ax = plt.subplots(figsize=(8.0, 4.5), dpi=120)
    ax.set_title(title)
    label = "measured: ½(y₊ − y₋) per speed, ± spread over positions"
    both = np.concatenate
    ax.errorbar(
        both([v, -v]), both([f, -f]), yerr=both([sd, sd]), fmt="o", color="tab:blue", capsize=3, label=label
    )
    grid = np.linspace(-1.1 * float(v.max()), 1.1 * float(v.max()), 801)
    grid = grid[np.abs(grid) > 1e-4]
    ax.plot(grid[grid > 0], fit(grid[grid > 0]), color="tab:red", label=fit_label)
    ax.plot(grid[grid < 0], fit(grid[grid < 0]), color="tab:red")
    ax.axhline(0.0, color="grey", linewidth=0.6)
    ax.axvline(0.0, color="grey", linewidth=0.6)
    ax.set_xlabel("link velocity (rad/s)")
    ax.set_ylabel("friction, link side (N·m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.9, bottom=0.12)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
