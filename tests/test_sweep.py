"""`mrm-hil sweep` (issue #13): pool and Dask give the same table, an interrupted sweep resumes,
a bad key is one clear error before anything runs."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest

from drivers.tomlconf import ConfigError
from service.harness.sweep import RunSpec, Sweep, dask_cluster, local_pool, parse_axis

ROOT = Path(__file__).resolve().parents[1]
PAPERLIKE = ROOT / "config" / "mrm2-paperlike.toml"
SHORT = ["emulator.settle_s=0.3"]


def _sweep(**kw: Any) -> Sweep:
    axes = [
        parse_axis("controller.robust.bound_gain=0,0.1455"),
        parse_axis("controller.rbf_robust.eta_nm_per_rad=0.5,1"),
    ]
    return Sweep(PAPERLIKE, axes, overrides=SHORT, duration_s=0.3, **kw)


def test_grid_values_parse_as_toml_literals() -> None:
    assert parse_axis('a.b=1,2.5,true,"x"').values == (1, 2.5, True, "x")
    assert parse_axis("trajectory.amplitude_deg=[1, 2],[3, 4]").values == ([1, 2], [3, 4])
    with pytest.raises(ConfigError, match="key=v1"):
        parse_axis("no-values")


def test_a_bad_key_or_value_is_one_error_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"controller\.robust\.bound_gian"):
        Sweep(PAPERLIKE, [parse_axis("controller.robust.bound_gian=0,1")], overrides=SHORT)
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", "sweep", "--config", str(PAPERLIKE), "--out", str(tmp_path),
         "--grid", "controller.robust.bound_gain=0,-1"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "controller.robust.bound_gain" in res.stderr, res.stderr
    assert not (tmp_path / "runs").exists()


def test_runs_are_shared_between_points_that_need_the_same_run() -> None:
    sweep = _sweep()
    assert len(sweep.points) == 4
    # rbf_robust does not read controller.robust.*: 2 eta values → 2 runs; robust: 2 gains → 2 runs
    assert len(sweep.runs()) == 4


def test_pool_and_dask_give_the_same_table_and_a_sweep_resumes(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed", reason="NOT TESTED: dask distributed missing")
    sweep = _sweep()
    pool_rows = sweep.execute(tmp_path / "pool", local_pool(2))
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
        scheduler_port=0, worker_dashboard_address=None,
    ) as cluster:  # fmt: skip
        dask_rows = sweep.execute(tmp_path / "dask", dask_cluster(cluster.scheduler_address))
    assert json.dumps(pool_rows, sort_keys=True) == json.dumps(dask_rows, sort_keys=True)
    assert all("reduction.joint1" in r for r in pool_rows)

    # interrupted: one run's result is lost; the resumed sweep does only that one
    victim = next(iter(sweep.runs()))
    (tmp_path / "pool" / f"{victim}.json").unlink()
    done: list[str] = []

    def counting(specs: Iterable[RunSpec]) -> Iterable[tuple[str, dict[str, Any]]]:
        for key, result in local_pool(1)(specs):
            done.append(key)
            yield key, result

    resumed = sweep.execute(tmp_path / "pool", counting)
    assert done == [victim]
    assert json.dumps(resumed, sort_keys=True) == json.dumps(pool_rows, sort_keys=True)


def test_the_cli_writes_table_and_plot(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", "sweep", "--config", str(PAPERLIKE), "--out", str(tmp_path),
         "--set", SHORT[0], "--duration", "0.2", "--jobs", "1",
         "--grid", "controller.robust.bound_gain=0,0.1455",
         "--grid", "controller.rbf_robust.eta_nm_per_rad=0.5,1"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    rows = json.loads((tmp_path / "sweep.json").read_text())
    assert len(rows) == 4
    header = (tmp_path / "sweep.csv").read_text().splitlines()[0]
    assert "controller.robust.bound_gain" in header and "reduction.joint1" in header
    png = tmp_path / "sweep-controller_robust_bound_gain-controller_rbf_robust_eta_nm_per_rad.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
