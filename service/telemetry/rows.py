"""CycleSample ↔ one ring row: the loop writes samples, the publisher process reads them back.

The row layout is built from the robot's joint count and network size, identically in both
processes (the ring's header carries its hash, so a mismatch is refused, not misread). Missing
nodes travel as a bitmask over joint indices (exact in float64 up to 52 joints).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from service.sample import CycleSample
from service.telemetry.ring import Field, RowLayout
from service.telemetry.schema import JOINT_FIELDS, WEIGHT_FIELDS

SCALARS = (
    "seq",
    "t_s",
    "period_s",
    "compute_latency_s",
    "wake_late_s",
    "compute_s",
    "deadline_missed",
    "enabled",
    "missing_mask",
)
PER_JOINT = JOINT_FIELDS  # the ring carries what the wire carries, in the same order
PER_NODE = WEIGHT_FIELDS


def sample_layout(n_joints: int, nodes: int) -> RowLayout:
    if not 1 <= n_joints <= 52:
        raise ValueError(f"{n_joints} joints: the missing-node mask holds 1..52")
    return RowLayout(
        [Field(n) for n in SCALARS]
        + [Field(n, (n_joints,)) for n in PER_JOINT]
        + [Field(n, (n_joints, nodes)) for n in PER_NODE]
    )


class SampleWriter:
    """Fills a row from a sample with precomputed slices (no allocation but numpy's own)."""

    def __init__(self, layout: RowLayout, nodes: Sequence[int]) -> None:
        self.layout = layout
        self._bit = {node: float(1 << i) for i, node in enumerate(nodes)}
        self._scalar = {name: layout.offset(name) for name in SCALARS}
        self._arrays = [(name, layout.slices[name]) for name in (*PER_JOINT, *PER_NODE)]

    def fill(self, row: NDArray[np.float64], sample: CycleSample) -> None:
        o = self._scalar
        row[o["seq"]] = sample.seq
        row[o["t_s"]] = sample.t_s
        row[o["period_s"]] = sample.period_s
        row[o["compute_latency_s"]] = sample.compute_latency_s
        row[o["wake_late_s"]] = sample.wake_late_s
        row[o["compute_s"]] = sample.compute_s
        row[o["deadline_missed"]] = sample.deadline_missed
        row[o["enabled"]] = sample.enabled
        row[o["missing_mask"]] = sum(self._bit.get(n, 0.0) for n in sample.missing_nodes)
        for name, sl in self._arrays:
            row[sl] = np.ravel(getattr(sample, name))


def samples_from_rows(
    layout: RowLayout, rows: NDArray[np.float64], nodes: Sequence[int]
) -> list[CycleSample]:
    """Rebuild the samples (publisher side; allocation here is not on the loop's time)."""
    col = {name: layout.column(rows, name) for name in (*SCALARS, *PER_JOINT, *PER_NODE)}
    out = []
    for k in range(rows.shape[0]):
        mask = int(col["missing_mask"][k])
        out.append(
            CycleSample(
                seq=int(col["seq"][k]),
                t_s=float(col["t_s"][k]),
                q_d_rad=col["q_d_rad"][k],
                q_rad=col["q_rad"][k],
                e_rad=col["e_rad"][k],
                r_rad_s=col["r_rad_s"][k],
                tau_cmd_nm=col["tau_cmd_nm"][k],
                tau_est_nm=col["tau_est_nm"][k],
                current_cmd_a=col["current_cmd_a"][k],
                w_z=col["w_z"][k],
                w_d=col["w_d"][k],
                u_robust_nm=col["u_robust_nm"][k],
                u_adaptive_nm=col["u_adaptive_nm"][k],
                period_s=float(col["period_s"][k]),
                compute_latency_s=float(col["compute_latency_s"][k]),
                deadline_missed=bool(col["deadline_missed"][k]),
                missing_nodes=tuple(n for i, n in enumerate(nodes) if mask >> i & 1),
                enabled=bool(col["enabled"][k]),
                wake_late_s=float(col["wake_late_s"][k]),
                compute_s=float(col["compute_s"][k]),
            )
        )
    return out
