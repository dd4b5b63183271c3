"""Helpers the test modules share (import as `from support import ...`: pytest puts tests/ on the path)."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from dashboards.sinks import free_port, wait_port
from service.config import load_config
from service.harness.lockstep import Sim
from service.recording import RecordingSink
from service.sample import CycleSample

__all__ = ["CLI", "CONFIG", "ROOT", "free_port", "lockstep_sim", "make_sample", "user_chain", "wait_until"]

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "mrm2.toml"
CLI = [sys.executable, "-m", "service.cli"]


@contextmanager
def user_chain(logs: Path, *emulate_args: str, rt_priority: int | None = None) -> Iterator[int]:
    """`mrm-hil bus` and `mrm-hil emulate` as a user starts them, logs in `logs`; yields the port."""
    port = free_port()
    sets: Sequence[str] = ["--set", f"bus.port={port}"]
    if rt_priority is not None:
        sets = [*sets, "--rt-priority", str(rt_priority)]
    files = [(logs / f"{name}.log").open("w") for name in ("bus", "emulate")]
    procs = [subprocess.Popen([*CLI, "bus", *sets], stdout=files[0], stderr=subprocess.STDOUT, cwd=ROOT)]
    try:
        wait_port(port, 20.0)
        emulate = [*CLI, "emulate", *sets, *emulate_args]
        procs.append(subprocess.Popen(emulate, stdout=files[1], stderr=subprocess.STDOUT, cwd=ROOT))
        log = logs / "emulate.log"
        # its modules are on the bus once it says so (pybullet takes seconds to load on a busy machine)
        wait_until(
            lambda: "mrm-hil emulate: nodes" in log.read_text() or procs[-1].poll() is not None,
            60,
            "mrm-hil emulate to start",
        )
        assert procs[-1].poll() is None, log.read_text()
        yield port
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(20)
        for f in files:
            f.close()


def lockstep_sim(*overrides: str, controller: str = "pd", sink: RecordingSink | None = None) -> Sim:
    """The project's config on the emulated arm in lockstep, settled 0.3 s on its brakes."""
    return Sim(load_config(CONFIG, ["emulator.settle_s=0.3", *overrides]), controller=controller, sink=sink)


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll `pred` (a condition another thread or process makes true) with a deadline."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def make_sample(seq: int, t_s: float, n_joints: int = 2, nodes: int = 5) -> CycleSample:
    q = np.full(n_joints, math.sin(t_s))
    return CycleSample(
        seq=seq,
        t_s=t_s,
        q_d_rad=q,
        q_rad=q * 0.99,
        e_rad=q * 0.01,
        r_rad_s=q * 2.0,
        tau_cmd_nm=q * 3.0,
        tau_est_nm=q * 2.9,
        current_cmd_a=q * 0.1,
        signals={
            "u_robust_nm": q * 0.5,
            "u_adaptive_nm": q * 0.25,
            "w_z": np.full((n_joints, nodes), seq * 1e-3),
            "w_d": np.full((n_joints, nodes), -seq * 1e-3),
        },
        period_s=1e-3,
        compute_latency_s=1e-4,
        deadline_missed=seq % 7 == 0,
        enabled=seq % 2 == 0,
    )


def processes(port: int, command: str) -> list[int]:
    """The pids of `mrm-hil COMMAND ... --set bus.port=PORT`, read from /proc as a user would look."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if command.encode() in argv and f"bus.port={port}".encode() in argv:
                found.append(int(entry.name))
    return found
