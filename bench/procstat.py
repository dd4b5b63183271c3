"""What a benchmark reads about another process from /proc (Linux): resident memory and CPU time."""

from __future__ import annotations

import os
import threading
from pathlib import Path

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


class StealWatch:
    """Steal time while it runs, sampled every `every_s`: how much of a run the hypervisor took.

    WHY: a vCPU the host does not run freezes whatever is on it, FIFO or not; a run's faults can
    only be blamed on the machine when they coincide with steal.
    """

    def __init__(self, every_s: float = 0.02) -> None:
        self.every_s = every_s
        self.total_ms = 0.0
        self.windows = 0  # sampling windows in which some vCPU had steal
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> StealWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        prev = steal_ticks()
        while not self._stop.wait(self.every_s):  # the sampler's own pace
            cur = steal_ticks()
            d = sum(c - p for c, p in zip(cur, prev, strict=True))
            if d:
                self.windows += 1
                self.total_ms += d * 1e3 / TICK_HZ
            prev = cur
