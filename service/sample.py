"""What one control cycle hands to telemetry: plain arrays, SI units, copied once.

The loop builds one `CycleSample` per cycle and offers it to a sink that must
never block. Every array has one entry per joint; the law's own signals (`signals`, named by the
law's `SIGNALS`) are per joint or, for network weights, joints x nodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(slots=True)
class CycleSample:
    seq: int  # cycle counter since start (not the wrapped u16 SYNC sequence)
    t_s: float  # controller time of the cycle
    q_d_rad: F64
    q_rad: F64
    e_rad: F64
    r_rad_s: F64
    tau_cmd_nm: F64  # motor-shaft torque command (after safety)
    tau_est_nm: F64  # link-side joint torque estimated from torsion (eq 17)
    current_cmd_a: F64
    period_s: float
    compute_latency_s: float
    deadline_missed: bool
    signals: dict[str, F64] = field(default_factory=dict)  # the law's internals by name, motor side
    missing_nodes: tuple[int, ...] = ()
    enabled: bool = False
    wake_late_s: float = 0.0  # how late the cycle started after its deadline
    compute_s: float = 0.0  # the daemon's own work: FEEDBACK complete → last command sent


class TelemetrySink:
    """The no-op sink: what the loop talks to when telemetry is off."""

    def offer(self, sample: CycleSample) -> None:
        """Take a sample without ever blocking; a real sink may drop and count."""

    def event(self, kind: str, message: str, **fields: object) -> None:
        """Report a fault, state change or warning."""

    def close(self) -> None:
        """Flush what is queued; called once at shutdown."""

    def status(self, **snapshot: object) -> None:
        """The robot's state, controller and fault cause, whenever one of them changes."""
