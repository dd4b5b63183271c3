"""What a benchmark reads about another process from /proc (Linux): resident memory and CPU time."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Self

import numpy as np

from service.doctor import work_unit_s

PAGE_B = os.sysconf("SC_PAGE_SIZE")
TICK_HZ = os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident set size [MB]."""
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_B / 1e6


def cpu_s(pid: int) -> float:
    """User + system CPU time of all its threads [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_HZ


def steal_ticks() -> list[int]:
    """Per-CPU steal time [ticks]: time the hypervisor ran something else while a vCPU wanted to run."""
    out = []
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("cpu") and line[3] != " ":
            out.append(int(line.split()[8]))
    return out


class Sampler:
    """A thread that calls `sample()` every `every_s` while the `with` block runs."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):  # the sampler's own pace
            self.sample()


class StealWatch(Sampler):
    """Steal time while it runs, sampled every `every_s`: how much of a run the hypervisor took.

    WHY: a vCPU the host does not run freezes whatever is on it, FIFO or not; a run's faults can
    only be blamed on the machine when they coincide with steal.
    """

    def __init__(self, every_s: float = 0.02) -> None:
        super().__init__(every_s)
        self.total_ms = 0.0
        self.windows = 0  # sampling windows in which some vCPU had steal
        self._prev: list[int] | None = None

    def sample(self) -> None:
        cur = steal_ticks()
        if self._prev is not None:
            d = sum(c - p for c, p in zip(cur, self._prev, strict=True))
            if d:
                self.windows += 1
                self.total_ms += d * 1e3 / TICK_HZ
        self._prev = cur


class CpuWatch(Sampler):
    """Each process's share of one CPU while it runs, from its CPU time sampled every `every_s`.

    WHY: whether the chain fits on one vCPU (`realtime.chain_cpu`) is a sum of these; a process
    that exits keeps the share it had at its last sample.
    """

    def __init__(self, pids: dict[str, int], every_s: float = 0.25) -> None:
        super().__init__(every_s)
        self._pids = pids
        self._first: dict[str, tuple[float, float]] = {}
        self._last: dict[str, tuple[float, float]] = {}

    def sample(self) -> None:
        for name, pid in self._pids.items():
            try:
                point = (time.monotonic(), cpu_s(pid))
            except (FileNotFoundError, ProcessLookupError):
                continue  # gone: its last sample stands
            self._first.setdefault(name, point)
            self._last[name] = point

    def shares(self) -> dict[str, float]:
        """name → CPU time / wall time over the samples (1.0 = one whole CPU)."""
        out = {}
        for name, (t0, c0) in self._first.items():
            t1, c1 = self._last[name]
            if t1 > t0:
                out[name] = (c1 - c0) / (t1 - t0)
        return out


class SpeedWatch(Sampler):
    """How fast the CPUs execute while it runs: the CPU time of one fixed piece of interpreter work
    (`service.doctor.work_unit_s`), sampled every `every_s` (about 0.5 % of a CPU).

    WHY: on the reference VM the same work took 1.75x longer for minutes at a time, with no steal
    to show for it; every process of the chain then needs that much more CPU. Two runs compare
    only beside their speeds.
    """

    def __init__(self, every_s: float = 0.5) -> None:
        super().__init__(every_s)
        self.took_s: list[float] = []

    def sample(self) -> None:
        self.took_s.append(work_unit_s())

    def p50_ms(self) -> float:
        return float(np.median(self.took_s)) * 1e3 if self.took_s else float("nan")


def process_label(cmdline: list[str]) -> str:
    """A short name for a process of a bench run, from its command line."""
    joined = " ".join(cmdline)
    if "service.cli" in cmdline or "mrm-hil" in joined:
        sub = next((a for a in cmdline if a in ("bus", "emulate", "run", "dashboard", "doctor")), "mrm-hil")
        return sub
    for needle, label in (
        ("service.telemetry.worker", "telemetry publisher"),
        ("--storm-child", "storm sender"),
        ("--status-child", "status poller"),
        ("--slow-cpu-child", "slow-cpu load"),
        ("--freeze-child", "freezer"),
        ("vcpu_probe", "stall probe"),
    ):
        if needle in joined:
            return label
    if "-c" in cmdline and len(cmdline) >= 2 and cmdline[0].endswith(("python", "python3")):
        return "keep-awake poller"  # service/keep_awake.py: `python -S -E -c POLLER cpu parent`
    return os.path.basename(cmdline[0]) if cmdline else "?"


class ProcessNames(Sampler):
    """Every process descended from this one, by pid, with `process_label`, sampled every `every_s`.

    WHY: a scheduler trace names the process a chain's wake-up waited behind only by pid; by the
    end of a run the telemetry publisher, the pollers and the bench's children are gone."""

    def __init__(self, every_s: float = 1.0) -> None:
        super().__init__(every_s)
        self.names: dict[int, str] = {}

    def sample(self) -> None:
        parent: dict[int, int] = {}
        cmd: dict[int, list[str]] = {}
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
                raw = (entry / "cmdline").read_bytes()
            except OSError:
                continue  # gone meanwhile
            pid = int(entry.name)
            parent[pid] = int(stat.rsplit(")", 1)[1].split()[1])
            cmd[pid] = [a.decode(errors="replace") for a in raw.split(b"\0") if a]
        me = os.getpid()
        for pid in parent:
            p, hops = pid, 0
            while p in parent and p != me and hops < 32:
                p, hops = parent[p], hops + 1
            if p == me and pid != me:
                self.names.setdefault(pid, process_label(cmd[pid]))
