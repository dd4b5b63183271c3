"""`mrm-hil experiment` in parallel processes gives exactly what a serial run gives (issue #13)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from rich.console import Console

from service.config import load_config
from service.harness.experiment import run_experiment

ROOT = Path(__file__).resolve().parents[1]


def test_parallel_experiment_is_identical_to_serial(tmp_path: Path) -> None:
    cfg = load_config(ROOT / "config" / "mrm2-paperlike.toml", ["emulator.settle_s=0.3"])
    quiet = Console(file=io.StringIO())
    serial = run_experiment(cfg, ["rbf_robust", "pd"], 0.5, tmp_path / "serial", quiet, jobs=1)
    parallel = run_experiment(cfg, ["rbf_robust", "pd"], 0.5, tmp_path / "parallel", quiet, jobs=2)
    assert list(parallel["controllers"]) == ["rbf_robust", "pd"]
    assert parallel["controllers"] == serial["controllers"]
    for name in ("rbf_robust", "pd"):
        a = np.load(tmp_path / "serial" / "traces" / f"{name}.npz")
        b = np.load(tmp_path / "parallel" / "traces" / f"{name}.npz")
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert np.array_equal(a[key], b[key], equal_nan=True), (name, key)
