"""Reference generators; the default is the paper's sines (eqs 63-64).

q_d = offset + A sin(ωt + φ), with q̇_d and q̈_d exact, so a = q̈_d − 2λė − λ²e gets a clean
feed-forward instead of a differentiated one.
"""

from __future__ import annotations

import math

import numpy as np

from service.controllers.base import F64, Reference
from service.controllers.params import TrajectoryParams

__all__ = ["Approach", "SineTrajectory", "TrajectoryParams", "through_approach"]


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


class Approach:
    """A quintic blend from where the arm is to the trajectory, for the first seconds after enable.

    WHY: the trajectory restarts at t = 0 on every enable, but after a fault the arm rests wherever
    it stopped. Without a blend the first command is a step of that whole offset (tens of degrees),
    which the controller answers with full current and the velocity limit answers with a fault.
    The blend q_ref = q_d + Δ·s(t/T), s: 1 → 0 with zero slope and curvature at both ends, keeps
    q̇ and q̈ exact for the feed-forward; T is chosen so that Δ adds at most `speed_rad_s`.
    """

    def __init__(self, offset_rad: F64, speed_rad_s: float, min_duration_s: float = 0.5) -> None:
        self.offset_rad = np.asarray(offset_rad, dtype=np.float64).copy()
        # A quintic's peak slope is 15/8 of the mean: T = 1.875 |Δ| / v.
        self.duration_s = max(min_duration_s, 1.875 * float(np.max(np.abs(self.offset_rad))) / speed_rad_s)

    @classmethod
    def from_position(
        cls, q_rad: F64 | None, start: Reference, *, threshold_rad: float, speed_rad_s: float
    ) -> Approach | None:
        """An Approach when the arm (q_rad; None: not known yet) is farther than threshold from the
        trajectory's start."""
        if q_rad is None:
            return None
        offset = q_rad - start.q_rad
        if not np.all(np.isfinite(offset)) or float(np.max(np.abs(offset))) <= threshold_rad:
            return None
        return cls(offset, speed_rad_s)

    def active(self, t_s: float) -> bool:
        return t_s < self.duration_s

    def apply(self, ref: Reference, t_s: float) -> Reference:
        """The reference `ref` (sampled at t_s) shifted by the part of Δ not yet blended away."""
        T = self.duration_s
        x = min(max(t_s / T, 0.0), 1.0)
        s = 1.0 - x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = -30.0 * x * x * (1.0 - x) ** 2 / T
        dds = -60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        d = self.offset_rad
        return Reference(
            q_rad=ref.q_rad + d * s, dq_rad_s=ref.dq_rad_s + d * ds, ddq_rad_s2=ref.ddq_rad_s2 + d * dds
        )


def through_approach(
    approach: Approach | None, ref: Reference, t_s: float
) -> tuple[Reference, Approach | None]:
    """`ref` blended while the approach lasts; the approach is dropped once it has ended."""
    if approach is None or not approach.active(t_s):
        return ref, None
    return approach.apply(ref, t_s), approach
