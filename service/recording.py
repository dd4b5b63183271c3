"""A telemetry sink that keeps every cycle in preallocated arrays (experiments, tests).

Also computes the experiment metrics, so results.json and the report agree on
one definition of "tracking RMS", "torque RMS" and "chattering".
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from service.sample import CycleSample, TelemetrySink

TRACE_FIELDS_2D = ("q_d_rad", "q_rad", "e_rad", "tau_cmd_nm", "tau_est_nm", "current_cmd_a", "r_rad_s")


class RecordingSink(TelemetrySink):
    def __init__(self, capacity: int, joints: int, nodes: int = 5) -> None:
        self.capacity = capacity
        self.n = 0
        self.t_s = np.zeros(capacity)
        self.enabled = np.zeros(capacity, dtype=bool)
        self.arrays = {name: np.zeros((capacity, joints)) for name in TRACE_FIELDS_2D}
        self.w_z = np.zeros((capacity, joints, nodes))
        self.w_d = np.zeros((capacity, joints, nodes))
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
        self.w_z[i] = sample.w_z
        self.w_d[i] = sample.w_d
        self.n = i + 1

    def event(self, kind: str, message: str, **fields: object) -> None:
        self.events.append((kind, message, fields))

    def trace(self, enabled_only: bool = True) -> dict[str, np.ndarray]:
        sel = self.enabled[: self.n] if enabled_only else np.ones(self.n, dtype=bool)
        out = {"t_s": self.t_s[: self.n][sel]}
        for name, arr in self.arrays.items():
            out[name] = arr[: self.n][sel]
        out["w_z"] = self.w_z[: self.n][sel]
        out["w_d"] = self.w_d[: self.n][sel]
        return out

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **self.trace())  # type: ignore[arg-type]


def joint_metrics(trace: dict[str, np.ndarray], names: list[str]) -> list[dict[str, Any]]:
    """Per-joint figures of one run (angles in degrees, torques motor-side N·m)."""
    out = []
    e_deg = np.degrees(trace["e_rad"])
    tau = trace["tau_cmd_nm"]
    for j, name in enumerate(names):
        w = np.concatenate([trace["w_z"][:, j, :].ravel(), trace["w_d"][:, j, :].ravel()])
        out.append(
            {
                "name": name,
                "tracking_rms_deg": _rms(e_deg[:, j]),
                "tracking_max_deg": float(np.max(np.abs(e_deg[:, j]))) if len(e_deg) else math.nan,
                "torque_rms_nm": _rms(tau[:, j]),
                "chattering_nm": float(np.mean(np.abs(np.diff(tau[:, j])))) if len(tau) > 1 else math.nan,
                "weight_max_abs": float(np.max(np.abs(w))) if w.size else 0.0,
            }
        )
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan
