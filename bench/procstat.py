"""What a benchmark reads about another process from /proc (Linux): resident memory and CPU time."""

from __future__ import annotations

import os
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
