"""Reference generators; the default is the paper's sines (eqs 63-64).

q_d = offset + A sin(ωt + φ), with q̇_d and q̈_d exact, so a = q̈_d − 2λė − λ²e gets a clean
feed-forward instead of a differentiated one.
"""

from __future__ import annotations

import math

import numpy as np

from service.controllers.base import F64, Reference
from service.controllers.params import TrajectoryParams

__all__ = ["SineTrajectory", "TrajectoryParams"]


class SineTrajectory:
    def __init__(
        self,
        amplitude_rad: F64,
        omega_rad_s: F64,
        offset_rad: F64 | None = None,
        phase_rad: F64 | None = None,
    ) -> None:
        n = len(amplitude_rad)
        self._a = [float(x) for x in amplitude_rad]
        self._w = [float(x) for x in omega_rad_s]
        self._o = [0.0] * n if offset_rad is None else [float(x) for x in offset_rad]
        self._p = [0.0] * n if phase_rad is None else [float(x) for x in phase_rad]
        if not len(self._w) == len(self._o) == len(self._p) == n:
            raise ValueError("amplitude, omega, offset and phase need one entry per joint")
        self.joints = n

    @classmethod
    def from_params(cls, p: TrajectoryParams) -> SineTrajectory:
        n = len(p.amplitude_deg)
        return cls(
            amplitude_rad=np.radians(p.amplitude_deg),
            omega_rad_s=np.array(p.omega_rad_s, dtype=np.float64),
            offset_rad=np.radians(p.offset_deg if p.offset_deg is not None else [0.0] * n),
            phase_rad=np.radians(p.phase_deg if p.phase_deg is not None else [0.0] * n),
        )

    def sample(self, t_s: float) -> Reference:
        n = self.joints
        q, dq, ddq = [0.0] * n, [0.0] * n, [0.0] * n
        for j in range(n):
            a, w = self._a[j], self._w[j]
            th = w * t_s + self._p[j]
            s, c = math.sin(th), math.cos(th)
            q[j] = self._o[j] + a * s
            dq[j] = a * w * c
            ddq[j] = -a * w * w * s
        return Reference(q_rad=np.array(q), dq_rad_s=np.array(dq), ddq_rad_s2=np.array(ddq))
