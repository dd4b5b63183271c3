"""Parameter sweeps: a grid (or a random sample of it) over dotted config keys, each point the
experiment's metrics, resumable, on a local process pool or a Dask cluster.

WHY this shape: a point is a set of controller runs, and a run depends only on the config it
resolves to minus the other laws' sections. Each run is kept under a hash of exactly that, so a
sweep over the baseline's gains runs `rbf_robust` once, a rerun skips every run already done,
and a pool and a cluster (or an interrupted and a resumed sweep) produce the same table.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import random
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.tomlconf import ConfigError, parse_value
from service.config import MrmConfig, load_config
from service.controllers import NAMES

__all__ = ["Axis", "RunSpec", "Sweep", "parse_axis", "run_metrics"]


@dataclass(frozen=True)
class Axis:
    key: str  # dotted config key, e.g. controller.robust.bound_gain
    values: tuple[Any, ...]


def parse_axis(text: str) -> Axis:
    """`key=v1,v2,...` (each value a TOML literal, like --set). ConfigError if malformed."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key or not rest.strip():
        raise ConfigError(f"--grid {text!r}: expected key=v1,v2,...")
    values = tuple(parse_value(v.strip()) for v in _split_values(rest))
    if len(set(map(repr, values))) != len(values):
        raise ConfigError(f"--grid {key}: a value is repeated")
    return Axis(key, values)


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes, so list values like [1, 2] survive."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [v for v in out if v.strip()]


@dataclass(frozen=True)
class RunSpec:
    """One controller run: everything that decides its result, and the hash that names it."""

    cfg: MrmConfig
    controller: str
    duration_s: float

    @property
    def key(self) -> str:
        data = self.cfg.model_dump(mode="json", exclude={"base_dir"})
        data["controller"] = {self.controller: data["controller"][self.controller]}  # not the others'
        blob = json.dumps([data, self.controller, self.duration_s], sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]


def run_metrics(spec: RunSpec) -> dict[str, Any]:
    """The experiment's per-joint figures of one run, plus time at the current limit and faults."""
    from service.harness.experiment import run_one
    from service.recording import joint_metrics

    sink = run_one(spec.cfg, spec.controller, spec.duration_s)
    trace = sink.trace()
    joints = joint_metrics(trace, [m.name for m in spec.cfg.modules])
    limit_a = np.array([m.current_limit_a for m in spec.cfg.modules])
    saturated = np.mean(np.abs(trace["current_cmd_a"]) >= 0.999 * limit_a, axis=0)
    for j, share in zip(joints, saturated, strict=True):
        j["saturated_pct"] = 100.0 * float(share)
    faults = [m for k, m, _ in sink.events if k == "fault"]
    return {"controller": spec.controller, "joints": joints, "faults": faults}


class Sweep:
    """The points of a grid (all, or `sample` of them drawn with `seed`), resolved and checked."""

    def __init__(
        self,
        config: Path,
        axes: Sequence[Axis],
        *,
        overrides: Sequence[str] = (),
        controllers: Sequence[str] = ("rbf_robust", "robust"),
        duration_s: float | None = None,
        sample: int | None = None,
        seed: int = 0,
    ) -> None:
        if not axes:
            raise ConfigError("a sweep needs at least one --grid key=v1,v2,...")
        keys = [a.key for a in axes]
        if len(set(keys)) != len(keys):
            raise ConfigError(f"--grid: a key appears twice ({', '.join(keys)})")
        unknown = [c for c in controllers if c not in NAMES]
        if unknown:
            raise ConfigError(f"--controllers: unknown {', '.join(unknown)}; choose from {', '.join(NAMES)}")
        self.axes = tuple(axes)
        self.controllers = tuple(controllers)
        grid = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(a.values for a in axes))]
        if sample is not None and sample < len(grid):
            grid = random.Random(seed).sample(grid, sample)
        self.points: list[dict[str, Any]] = grid
        # Resolve every point now: a bad key or value is one clear error before anything runs.
        self.configs: list[MrmConfig] = []
        for point in grid:
            sets = [*overrides, *(f"{k}={_toml(v)}" for k, v in point.items())]
            self.configs.append(load_config(config, sets))
        first = self.configs[0]
        self.duration_s = (
            duration_s if duration_s is not None else 2 * math.pi / first.trajectory.omega_rad_s[0]
        )

    def runs(self) -> dict[str, RunSpec]:
        """Every distinct run the sweep needs, by key (points that share a run share its result)."""
        out: dict[str, RunSpec] = {}
        for cfg in self.configs:
            for c in self.controllers:
                spec = RunSpec(cfg, c, self.duration_s)
                out.setdefault(spec.key, spec)
        return out

    def execute(
        self,
        store: Path,
        submit: Callable[[Iterable[RunSpec]], Iterable[tuple[str, dict[str, Any]]]],
        on_done: Callable[[int, int], None] | None = None,
    ) -> list[dict[str, Any]]:
        """Run what `store` does not hold yet (through `submit`), then build the table's rows."""
        store.mkdir(parents=True, exist_ok=True)
        todo = {k: s for k, s in self.runs().items() if not (store / f"{k}.json").is_file()}
        total, done = len(self.runs()), len(self.runs()) - len(todo)
        if on_done is not None:
            on_done(done, total)
        for key, result in submit(todo.values()):
            tmp = store / f"{key}.json.tmp"
            tmp.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
            tmp.replace(store / f"{key}.json")  # a run is kept whole or not at all
            done += 1
            if on_done is not None:
                on_done(done, total)
        return self.rows(store)

    def rows(self, store: Path) -> list[dict[str, Any]]:
        rows = []
        for point, cfg in zip(self.points, self.configs, strict=True):
            row: dict[str, Any] = dict(point)
            runs = {}
            for c in self.controllers:
                runs[c] = json.loads((store / f"{RunSpec(cfg, c, self.duration_s).key}.json").read_text())
                for j in runs[c]["joints"]:
                    for metric in ("tracking_rms_deg", "torque_rms_nm", "chattering_nm", "saturated_pct"):
                        row[f"{c}.{j['name']}.{metric}"] = j[metric]
                row[f"{c}.faults"] = len(runs[c]["faults"])
            if "rbf_robust" in runs and "robust" in runs:
                for a, b in zip(runs["rbf_robust"]["joints"], runs["robust"]["joints"], strict=True):
                    row[f"reduction.{a['name']}"] = (b["torque_rms_nm"] - a["torque_rms_nm"]) / b[
                        "torque_rms_nm"
                    ]
            rows.append(row)
        return rows


def _toml(value: Any) -> str:
    """A value back as the TOML literal --set expects."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def local_pool(jobs: int) -> Callable[[Iterable[RunSpec]], Iterable[tuple[str, dict[str, Any]]]]:
    """Runs in `jobs` spawned processes (each starts its own pybullet), results as they finish."""

    def submit(specs: Iterable[RunSpec]) -> Iterable[tuple[str, dict[str, Any]]]:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        specs = list(specs)
        if not specs:
            return
        if jobs == 1:
            for s in specs:
                yield s.key, run_metrics(s)
            return
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_metrics, s): s.key for s in specs}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()

    return submit


def dask_cluster(address: str) -> Callable[[Iterable[RunSpec]], Iterable[tuple[str, dict[str, Any]]]]:
    """The same runs on an existing Dask distributed scheduler (`tcp://127.0.0.1:8786`)."""

    def submit(specs: Iterable[RunSpec]) -> Iterable[tuple[str, dict[str, Any]]]:
        from distributed import Client, as_completed

        specs = list(specs)
        if not specs:
            return
        with Client(address, timeout="10s") as client:  # type: ignore[no-untyped-call]
            futures = {client.submit(run_metrics, s, pure=False): s.key for s in specs}
            for fut in as_completed(futures):  # type: ignore[no-untyped-call]
                yield futures[fut], fut.result()

    return submit
