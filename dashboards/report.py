"""Paper figures 2-9 as PNG plus summary.md, from an experiment directory.

Input (written by the experiment runner): DIR/results.json and DIR/traces/<controller>.npz with
t_s (N,), q_d_rad, q_rad, e_rad, tau_cmd_nm (motor side), tau_est_nm, current_cmd_a (N, J), and
the law's signals by name; its network weights (N, J, nodes: rbf_robust's w_z, w_d) are Fig. 8-9.
WHY matplotlib Agg: headless, deterministic files a reviewer can diff by eye against the paper;
degrees on angle axes because the paper's discussion uses them.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import threading
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
PROPOSED = "rbf_robust"
CONVENTIONAL = "robust"
LABELS = {
    PROPOSED: "proposed (robust NN)",
    CONVENTIONAL: "conventional robust",
    "pd": "PD",
}
STYLE = {
    "desired": {"color": "black", "linestyle": "--", "linewidth": 1.4},
    PROPOSED: {"color": "tab:blue", "linewidth": 1.1},
    CONVENTIONAL: {"color": "tab:red", "linewidth": 0.9, "alpha": 0.85},
}
TRACE_KEYS = ("t_s", "q_d_rad", "q_rad", "e_rad", "tau_cmd_nm", "tau_est_nm", "current_cmd_a")
WEIGHT_LABELS = {"w_z": "$\\hat W_z$ (coupling NN)", "w_d": "$\\hat W_d$ (disturbance NN)"}


class ReportError(ValueError):
    """The experiment directory lacks what the report needs."""


@dataclass(frozen=True, slots=True)
class Trace:
    controller: str
    t_s: F64
    arrays: dict[str, F64]

    @property
    def joints(self) -> int:
        return int(self.arrays["q_rad"].shape[1])


def load_trace(path: Path) -> Trace:
    with np.load(path) as npz:
        missing = [k for k in TRACE_KEYS if k not in npz.files]
        if missing:
            raise ReportError(f"{path}: missing arrays {missing}")
        arrays = {k: np.asarray(npz[k], dtype=np.float64) for k in npz.files}
    n = arrays["t_s"].shape[0]
    for k, a in arrays.items():
        if a.shape[0] != n:
            raise ReportError(f"{path}: {k} has {a.shape[0]} samples, t_s has {n}")
    return Trace(path.stem, arrays["t_s"], arrays)


def _fig(title: str) -> tuple[Any, Any]:
    fig, ax = plt.subplots(figsize=(8.0, 4.2), dpi=120)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time (s)")
    return fig, ax


def _save(fig: Any, ax: Any, path: Path) -> Path:
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    # Fixed margins instead of tight_layout: one draw per figure instead of two.
    fig.subplots_adjust(left=0.11, right=0.98, top=0.92, bottom=0.12)
    fig.savefig(path)
    plt.close(fig)
    return path


def _compare(traces: Mapping[str, Trace]) -> list[Trace]:
    """Proposed first, conventional second (whichever exist): the paper's overlay order."""
    return [traces[c] for c in (PROPOSED, CONVENTIONAL) if c in traces]


def fig_tracking(traces: Mapping[str, Trace], j: int, out: Path, number: int) -> Path:
    fig, ax = _fig(f"Figure {number}. Joint {j + 1} trajectory tracking")
    ref = next(iter(_compare(traces)))
    ax.plot(ref.t_s, np.degrees(ref.arrays["q_d_rad"][:, j]), label="desired $q_d$", **STYLE["desired"])
    for tr in _compare(traces):
        ax.plot(
            tr.t_s, np.degrees(tr.arrays["q_rad"][:, j]), label=LABELS[tr.controller], **STYLE[tr.controller]
        )
    ax.set_ylabel(f"joint {j + 1} angle (deg)")
    return _save(fig, ax, out / f"fig{number}_joint{j + 1}_tracking.png")


def fig_error(traces: Mapping[str, Trace], j: int, out: Path, number: int) -> Path:
    fig, ax = _fig(f"Figure {number}. Joint {j + 1} trajectory tracking error")
    for tr in reversed(_compare(traces)):  # proposed drawn on top
        ax.plot(
            tr.t_s, np.degrees(tr.arrays["e_rad"][:, j]), label=LABELS[tr.controller], **STYLE[tr.controller]
        )
    ax.axhline(0.0, color="grey", linewidth=0.6)
    ax.set_ylabel("tracking error $e = q - q_d$ (deg)")
    return _save(fig, ax, out / f"fig{number}_joint{j + 1}_error.png")


def fig_torque(traces: Mapping[str, Trace], j: int, out: Path, number: int) -> Path:
    fig, ax = _fig(f"Figure {number}. Joint {j + 1} control torque")
    for tr in reversed(_compare(traces)):
        tau = tr.arrays["tau_cmd_nm"][:, j]
        rms = math.sqrt(float(np.mean(tau**2)))
        ax.plot(tr.t_s, tau, label=f"{LABELS[tr.controller]} (RMS {rms:.3f} N·m)", **STYLE[tr.controller])
    ax.set_ylabel("motor torque command (N·m, motor side)")
    return _save(fig, ax, out / f"fig{number}_joint{j + 1}_torque.png")


def fig_weights(trace: Trace, j: int, out: Path, number: int) -> Path:
    """Every network of the law (its per-node signals), one axis each, one line per node."""
    nets = {k: a[:, j, :] for k, a in trace.arrays.items() if a.ndim == 3}
    if not nets:
        raise ReportError(f"{trace.controller}: the trace has no network weights to plot")
    fig, axes = plt.subplots(
        len(nets), 1, figsize=(8.0, 3.0 * len(nets)), dpi=120, sharex=True, squeeze=False
    )
    fig.suptitle(f"Figure {number}. Joint {j + 1} weight: NN weights per node, proposed controller")
    colors = plt.get_cmap("tab10")
    for a, (name, w) in zip(axes[:, 0], nets.items(), strict=True):
        for k in range(w.shape[1]):
            a.plot(trace.t_s, w[:, k], color=colors(k), linewidth=1.0, label=f"node {k + 1}")
        a.set_ylabel(WEIGHT_LABELS.get(name, name))
    axes[-1, 0].set_xlabel("time (s)")
    for a in axes[:, 0]:
        a.grid(True, alpha=0.3)
        # Outside the axes: never hides a curve, and loc="best" is slow on 36 k-point traces.
        a.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, framealpha=0.85)
    fig.subplots_adjust(left=0.11, right=0.86, top=0.93, bottom=0.08, hspace=0.12)
    path = out / f"fig{number}_joint{j + 1}_weights.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _fmt(v: Any, digits: int = 4) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return "n/a" if not math.isfinite(float(v)) else f"{float(v):.{digits}g}"
    return str(v)


def summary_markdown(results: Mapping[str, Any]) -> str:
    """The metrics table (one row per controller and joint) and the torque-RMS reduction."""
    cols = [
        ("tracking_rms_deg", "tracking RMS (deg)"),
        ("tracking_max_deg", "tracking max (deg)"),
        ("torque_rms_nm", "torque RMS (N·m)"),
        ("chattering_nm", "chattering (N·m)"),
        ("weight_max_abs", "max abs weight"),
    ]
    lines = [
        "# Experiment summary",
        "",
        f"Duration: {_fmt(results.get('duration_s', float('nan')))} s. "
        f"Controllers: {', '.join(results.get('controllers', {}))}.",
        "",
        "| controller | joint | " + " | ".join(h for _, h in cols) + " |",
        "|---|---|" + "---:|" * len(cols),
    ]
    for ctrl, data in results.get("controllers", {}).items():
        for jd in data.get("joints", []):
            vals = " | ".join(_fmt(jd.get(k, float("nan"))) for k, _ in cols)
            lines.append(f"| {LABELS.get(ctrl, ctrl)} (`{ctrl}`) | {jd.get('name', '?')} | {vals} |")
    red = results.get("torque_rms_reduction")
    lines += ["", "## Control-torque RMS reduction (proposed vs conventional)", ""]
    if isinstance(red, list) and red:
        lines.append("| joint | reduction |")
        lines.append("|---|---:|")
        for j, r in enumerate(red):
            pct = "n/a" if not isinstance(r, (int, float)) or not math.isfinite(r) else f"{100.0 * r:.1f} %"
            lines.append(f"| joint{j + 1} | {pct} |")
        lines += [
            "",
            "Paper (Figures 6-7): 33.3 % (joint 1) and 40 % (joint 2); (RMS_conv − RMS_prop) / RMS_conv.",
        ]
    else:
        lines.append("not available")
    return "\n".join(lines) + "\n"


_jobs_traces: Mapping[str, Trace] = {}  # what forked renderers read (set before the fork, never pickled)
_jobs_dir = Path()


def _render(job: tuple[str, int, int]) -> Path:
    kind, j, number = job
    if kind == "weights":
        return fig_weights(_jobs_traces[PROPOSED], j, _jobs_dir, number)
    fig = {"tracking": fig_tracking, "error": fig_error, "torque": fig_torque}[kind]
    return fig(_jobs_traces, j, _jobs_dir, number)


def _render_all(traces: Mapping[str, Trace], directory: Path, jobs: list[tuple[str, int, int]]) -> list[Path]:
    """The figures in forked processes, one per CPU: each takes a quarter second of Agg rendering,
    and they share nothing but the traces, which the children inherit instead of receiving."""
    global _jobs_traces, _jobs_dir
    _jobs_traces, _jobs_dir = traces, directory
    try:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        # forking a process with other threads running can leave a child on a lock it never gets
        if (
            cpus < 2
            or len(jobs) < 2
            or threading.active_count() > 1
            or "fork" not in mp.get_all_start_methods()
        ):
            return [_render(job) for job in jobs]
        with ProcessPoolExecutor(min(cpus, len(jobs)), mp_context=mp.get_context("fork")) as pool:
            return list(pool.map(_render, jobs))
    finally:
        _jobs_traces, _jobs_dir = {}, Path()


def write_report(directory: Path) -> list[Path]:
    """Figures 2-9 for joints 1-2 (fig 2/3 tracking, 4/5 error, 6/7 torque, 8/9 weights) + summary.md."""
    results_path = directory / "results.json"
    if not results_path.is_file():
        raise ReportError(f"{results_path} not found")
    results = json.loads(results_path.read_text(encoding="utf-8"))
    traces = {p.stem: load_trace(p) for p in sorted((directory / "traces").glob("*.npz"))}
    if not _compare(traces):
        raise ReportError(f"{directory}/traces has neither {PROPOSED}.npz nor {CONVENTIONAL}.npz")
    joints = min(2, min(t.joints for t in _compare(traces)))
    jobs = [
        (kind, j, first + j)
        for kind, first in (("tracking", 2), ("error", 4), ("torque", 6))
        for j in range(joints)
    ]
    if PROPOSED in traces:
        jobs += [("weights", j, 8 + j) for j in range(joints)]
    out = _render_all(traces, directory, jobs)
    summary = directory / "summary.md"
    figs = "\n".join(f"- ![{p.stem}]({p.name})" for p in out)
    summary.write_text(summary_markdown(results) + "\n## Figures\n\n" + figs + "\n", encoding="utf-8")
    out.append(summary)
    return out
