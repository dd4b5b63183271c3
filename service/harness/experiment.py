"""The experiment runner: each controller on the same trajectory, seed and arm, in lockstep,
in parallel processes (results identical to a serial run: every run is deterministic)."""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, wait
from multiprocessing import forkserver
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from service.config import MrmConfig
from service.recording import RecordingSink, joint_metrics


def default_duration_s(cfg: MrmConfig) -> float:
    """One period of joint 1's reference (36 s for the paper's eq 63)."""
    return 2.0 * math.pi / cfg.trajectory.omega_rad_s[0]


def run_one(cfg: MrmConfig, controller: str, duration_s: float, progress: Any = None) -> RecordingSink:
    # imported here: the parent of a parallel run never simulates, and pybullet and numba are
    # 0.4 s of its start-up, before the workers can start
    from service.harness.lockstep import Sim

    n = round(duration_s / cfg.loop.period_s) + 10
    sink = RecordingSink(n, len(cfg.modules))
    with Sim(cfg, controller=controller, sink=sink) as sim:
        sim.loop.request_enable()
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


def _controller_entry(
    cfg: MrmConfig, name: str, duration_s: float, out: Path, progress: Any
) -> dict[str, Any]:
    """One controller's run: its trace saved under `out/traces`, its metrics returned."""
    sink = run_one(cfg, name, duration_s, progress)
    faults = [m for k, m, _ in sink.events if k == "fault"]
    sink.save(out / "traces" / f"{name}.npz")
    entry: dict[str, Any] = {"joints": joint_metrics(sink.trace(), [m.name for m in cfg.modules])}
    if faults:
        entry["faults"] = faults
    return entry


def _worker(
    cfg: MrmConfig, name: str, duration_s: float, out: Path, ticks: Any
) -> tuple[str, dict[str, Any]]:
    """In a worker process: the run reports its progress (simulated seconds) through `ticks`."""
    return name, _controller_entry(cfg, name, duration_s, out, lambda s: ticks.put((name, s)))


def worker_context() -> mp.context.BaseContext:
    """Workers forked from a server that imported the simulation once, never copies of this process.

    WHY: this process may hold threads and a pybullet client; a fresh interpreter per worker
    (spawn) is safe but imports numpy, pybullet, numba and the project again and loads the compiled
    drive-train kernel: ~1.5 s of CPU per worker, a tenth of a 36 s run. The fork server is a
    clean process that does all that once (service.harness.forkserver_warm).
    """
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["service.harness.forkserver_warm"])
    forkserver.ensure_running()  # now: it preloads while this process does its own work
    return ctx


def run_experiment(
    cfg: MrmConfig,
    controllers: list[str],
    duration_s: float,
    out: Path,
    console: Console,
    *,
    jobs: int | None = None,
) -> dict[str, Any]:
    """Every controller on the same trajectory and seed; in `jobs` processes (default: one per
    controller while that is at most twice the CPUs, so every CPU stays busy to the end: three
    runs on two CPUs finish together at 1.5 runs' time instead of 2). Each run is deterministic,
    so the results do not depend on `jobs` (tests/test_experiment.py compares a parallel run
    with a serial one)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    jobs = min(len(controllers), 2 * cpus) if jobs is None else max(1, jobs)
    results: dict[str, Any] = {
        "config": cfg.model_dump(mode="json"),
        "duration_s": duration_s,
        "controllers": {},
    }
    entries: dict[str, dict[str, Any]] = {}
    with Progress(
        TextColumn("{task.description:<12}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as progress:
        tasks = {name: progress.add_task(name, total=duration_s) for name in controllers}
        if jobs == 1:
            for name in controllers:
                entries[name] = _controller_entry(
                    cfg, name, duration_s, out, lambda s, t=tasks[name]: progress.advance(t, s)
                )
        else:
            ctx = worker_context()
            with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
                ticks = manager.Queue()
                pending = {pool.submit(_worker, cfg, name, duration_s, out, ticks) for name in controllers}
                while pending:
                    done, pending = wait(pending, timeout=0.2)
                    while not ticks.empty():
                        name, step = ticks.get()
                        progress.advance(tasks[name], step)
                    for fut in done:
                        name, entry = fut.result()
                        entries[name] = entry
    for name in controllers:  # in the order asked, whatever order the workers finished in
        results["controllers"][name] = entries[name]
    ctl = results["controllers"]
    if "rbf_robust" in ctl and "robust" in ctl:
        results["torque_rms_reduction"] = [
            (b["torque_rms_nm"] - a["torque_rms_nm"]) / b["torque_rms_nm"]
            for a, b in zip(ctl["rbf_robust"]["joints"], ctl["robust"]["joints"], strict=True)
        ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    return results
