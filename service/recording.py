"""A telemetry sink that keeps every cycle in preallocated arrays (experiments, tests).

Also computes the experiment metrics, so results.json and the report agree on
one definition of "tracking RMS", "torque RMS" and "chattering". The law's signals are kept by
name, as the law reports them (rbf_robust: w_z, w_d, ...; pd: none).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from service.sample import CycleSample, TelemetrySink

TRACE_FIELDS_2D = ("q_d_rad", "q_rad", "e_rad", "tau_cmd_nm", "tau_est_nm", "current_cmd_a", "r_rad_s")


class RecordingSink(TelemetrySink):
    def __init__(self, capacity: int, joints: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.t_s = np.zeros(capacity)
        self.enabled = np.zeros(capacity, dtype=bool)
        self.arrays = {name: np.zeros((capacity, joints)) for name in TRACE_FIELDS_2D}
        self.signals: dict[str, np.ndarray] = {}  # allocated at a signal's first sample; NaN before
        self.events: list[tuple[str, str, dict[str, object]]] = []
        self.overflow = 0

    def offer(self, sample: CycleSample) -> None:
        i = self.n
        if i >= self.capacity:
            self.overflow += 1
            return
        self.t_s[i] = sample.t_s
        self.enabled[i] = sample.enabled
        for name, arr in self.arrays.items():
            arr[i] = getattr(sample, name)
        for name, values in sample.signals.items():
            kept = self.signals.get(name)
            if kept is None:
                kept = self.signals[name] = np.full((self.capacity, *np.shape(values)), np.nan)
            kept[i] = values
        self.n = i + 1

    def event(self, kind: str, message: str, **fields: object) -> None:
        self.events.append((kind, message, fields))

    def trace(self, enabled_only: bool = True) -> dict[str, np.ndarray]:
        sel = self.enabled[: self.n] if enabled_only else np.ones(self.n, dtype=bool)
        out = {"t_s": self.t_s[: self.n][sel]}
        for name, arr in self.arrays.items():
            out[name] = arr[: self.n][sel]
        for name, arr in self.signals.items():
            out[name] = arr[: self.n][sel]
        return out

    def save(self, path: Path) -> None:
        """Uncompressed: the traces are noisy floats that deflate by 11 % (10.5 MB for 11.8 MB of
        rbf_robust's 36 s) at 0.7 s of CPU, where writing them plain takes 13 ms."""
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **self.trace())  # type: ignore[arg-type]


def joint_metrics(trace: dict[str, np.ndarray], names: list[str]) -> list[dict[str, Any]]:
    """Per-joint figures of one run (angles in degrees, torques motor-side N·m)."""
    out = []
    e_deg = np.degrees(trace["e_rad"])
    tau = trace["tau_cmd_nm"]
    per_node = [a for a in trace.values() if a.ndim == 3]  # network weights (N, J, nodes), if any
    for j, name in enumerate(names):
        w = np.concatenate([a[:, j, :].ravel() for a in per_node]) if per_node else np.zeros(0)
        out.append(
            {
                "name": name,
                "tracking_rms_deg": _rms(e_deg[:, j]),
                "tracking_max_deg": float(np.max(np.abs(e_deg[:, j]))) if len(e_deg) else math.nan,
                "torque_rms_nm": _rms(tau[:, j]),
                "chattering_nm": float(np.mean(np.abs(np.diff(tau[:, j])))) if len(tau) > 1 else math.nan,
                "weight_max_abs": float(np.nanmax(np.abs(w))) if np.isfinite(w).any() else 0.0,
            }
        )
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan
