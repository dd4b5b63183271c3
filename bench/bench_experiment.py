"""`mrm-hil experiment` wall time against another commit's, alternating, in one run (issue #13).

WHY alternating: this shared 2-vCPU machine changes speed by a quarter from one minute to the
next, so two figures taken at different times say nothing; the ratio of neighbours does. The
other commit runs from a temporary `git worktree` on this checkout's interpreter (its own numba
cache: the first of its runs compiles, so every run is preceded by one untimed warm-up per side).

Run: .venv/bin/python bench/bench_experiment.py [--against ab45f91] [--pairs 3] [--config ...]
(ab45f91 is the code before #13: the issue's goal is a ratio ≤ 1/3 against it.)
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEFORE_ISSUE_13 = "ab45f91"


def experiment_s(tree: Path, config: str, out: Path) -> float:
    """Wall seconds of one `mrm-hil experiment --no-report` run from `tree`'s sources."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = "import sys; from service.cli import main; sys.argv[0] = 'mrm-hil'; main()"
    cmd = [sys.executable, "-c", code, "experiment", "--config", config, "--no-report", "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default=BEFORE_ISSUE_13, help="commit to compare with")
    ap.add_argument("--pairs", type=int, default=3, help="alternating (this, other) pairs")
    ap.add_argument("--config", default="config/mrm2-paperlike.toml")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="mrm-bench-exp-") as tmp:
        other = Path(tmp) / "other"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(other), args.against],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            sides = {"this": ROOT, args.against: other}
            for name, tree in sides.items():  # untimed: numba compiles a fresh tree's kernels here
                experiment_s(tree, args.config, Path(tmp) / f"warm-{name}")
            times: dict[str, list[float]] = {name: [] for name in sides}
            for k in range(args.pairs):
                order = list(sides.items())
                for name, tree in order if k % 2 == 0 else reversed(order):  # neither always first
                    s = experiment_s(tree, args.config, Path(tmp) / f"{name}-{k}")
                    times[name].append(s)
                    print(f"pair {k + 1}: {name:>8s} {s:6.1f} s", flush=True)
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)],
                check=False,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
    this, that = times["this"], times[args.against]
    ratios = [a / b for a, b in zip(this, that, strict=True)]
    print(
        f"this checkout: median {statistics.median(this):.1f} s; {args.against}: median "
        f"{statistics.median(that):.1f} s; ratio per pair {', '.join(f'{r:.3f}' for r in ratios)}"
        f" (median {statistics.median(ratios):.3f})"
    )


if __name__ == "__main__":
    main()
