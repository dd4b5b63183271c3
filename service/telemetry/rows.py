"""CycleSample ↔ one ring row: the loop writes samples, the publisher process reads them back.

The row layout is built from the robot's joint count and the shapes of every registered law's
signals (`signal_shapes`), identically in both processes: the publisher gets the layout on its
command line, and the ring's header carries its hash, so a mismatch is refused, not misread.
A row holds every law's signals, since the law can change while the loop runs; `signal_mask`
says which the row's law reported. Missing nodes travel as a bitmask over joint indices (exact
in float64 up to 52 joints), and so do the present signals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from service.sample import CycleSample
from service.telemetry.ring import Field, RowLayout
from service.telemetry.schema import JOINT_FIELDS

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
    "signal_mask",
)
PER_JOINT = JOINT_FIELDS  # the ring carries what the wire carries, in the same order
MAX_MASK_BITS = 52  # float64 holds integers exactly up to 2^53


def sample_layout(n_joints: int, signals: Mapping[str, Sequence[int]]) -> RowLayout:
    """`signals`: name → shape of each law signal a row can carry, e.g. {"w_z": (2, 5)}."""
    if not 1 <= n_joints <= MAX_MASK_BITS:
        raise ValueError(f"{n_joints} joints: the missing-node mask holds 1..{MAX_MASK_BITS}")
    if len(signals) > MAX_MASK_BITS:
        raise ValueError(f"{len(signals)} law signals: the signal mask holds at most {MAX_MASK_BITS}")
    clash = sorted(set(signals) & {*SCALARS, *PER_JOINT})
    if clash:
        raise ValueError(f"law signals {clash} reuse the names of the cycle's own fields")
    return RowLayout(
        [Field(n) for n in SCALARS]
        + [Field(n, (n_joints,)) for n in PER_JOINT]
        + [Field(n, tuple(shape)) for n, shape in signals.items()]
    )


def signal_fields(layout: RowLayout) -> list[Field]:
    """The layout's law signals, in mask-bit order."""
    fixed = {*SCALARS, *PER_JOINT}
    return [f for f in layout.fields if f.name not in fixed]


class SampleWriter:
    """Fills a row from a sample with precomputed slices (no allocation but numpy's own)."""

    def __init__(self, layout: RowLayout, nodes: Sequence[int]) -> None:
        self.layout = layout
        self._bit = {node: float(1 << i) for i, node in enumerate(nodes)}
        self._scalar = {name: layout.offset(name) for name in SCALARS}
        self._arrays = [(name, layout.slices[name]) for name in PER_JOINT]
        self._signals = {
            f.name: (layout.slices[f.name], float(1 << i)) for i, f in enumerate(signal_fields(layout))
        }

    def fill(self, row: NDArray[np.float64], sample: CycleSample) -> None:
        """Raises KeyError for a signal the layout has no room for (a law registered after start)."""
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
            row[sl] = getattr(sample, name)
        mask = 0.0
        for name, values in sample.signals.items():
            sl, bit = self._signals[name]
            row[sl] = values.ravel()  # the method: np.ravel dispatches first (1.1 µs more per signal)
            mask += bit
        row[o["signal_mask"]] = mask


def samples_from_rows(
    layout: RowLayout, rows: NDArray[np.float64], nodes: Sequence[int]
) -> list[CycleSample]:
    """Rebuild the samples (publisher side; allocation here is not on the loop's time)."""
    col = {name: layout.column(rows, name) for name in (*SCALARS, *PER_JOINT)}
    sig = [(f.name, layout.column(rows, f.name)) for f in signal_fields(layout)]
    out = []
    for k in range(rows.shape[0]):
        mask = int(col["missing_mask"][k])
        present = int(col["signal_mask"][k])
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
                period_s=float(col["period_s"][k]),
                compute_latency_s=float(col["compute_latency_s"][k]),
                deadline_missed=bool(col["deadline_missed"][k]),
                signals={name: c[k] for i, (name, c) in enumerate(sig) if present >> i & 1},
                missing_nodes=tuple(n for i, n in enumerate(nodes) if mask >> i & 1),
                enabled=bool(col["enabled"][k]),
                wake_late_s=float(col["wake_late_s"][k]),
                compute_s=float(col["compute_s"][k]),
            )
        )
    return out
