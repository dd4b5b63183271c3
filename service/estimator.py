"""Joint state from the two encoders: angle and rate from the motor, torque from torsion (eq 17).

- q = θ_m/γ with θ_m = 2π·motor/cpr: the paper's experiment feeds the controller the motor
  encoder, which is 101× finer on the link than its own 500-line count suggests.
- q̇: backward difference of the (integer) motor count, then a first-order low-pass with
  α = 1 − e^{−2π f_c dt}. One motor count is 2π/(2000·101) = 3.1e-5 link rad, so at 1 kHz the
  raw difference moves in steps of 0.031 rad/s, about half the paper's joint-1 peak speed;
  the low-pass trades that quantisation noise against phase lag in the λ loop (see
  `EstimatorParams.velocity_cutoff_hz`).
- τ_fc: torsion w = θ_m/γ − q_link (positive when the motor drives the link forward), minus the
  wave-generator part predicted from τ_w (eq 14, τ_w ≈ the previous motor-torque command), through
  the inverse flexspline law (eq 12): τ_fc = tan(c_f k_f0 (w − Δθ_w/γ))/c_f. The tan argument is
  clamped to atan(c_f τ_max) < π/2, so a glitch can never produce an infinite torque.
The kinematic error (eq 9) is unknown here: it is part of the uncertainty the controller handles.
Only its value at the homing pose is known, as a commissioning constant (`torsion_zero_rad`: the
torsion read with the gear unloaded), because eq 17's inverse amplifies a constant torsion offset
into a torque error that grows with the torque (see `EstimatorParams.torsion_zero_rad`).
Counts arrive already unwrapped (the host unwraps the 24-bit wire counts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from service.controllers.base import F64, JointStates, PlantModel, check_joint_count
from service.controllers.params import EstimatorParams

__all__ = ["Estimator", "EstimatorParams"]


class Estimator:
    def __init__(
        self,
        params: EstimatorParams,
        plant: PlantModel,
        motor_counts_per_rev: Sequence[int],
        link_bits: Sequence[int],
    ) -> None:
        n = check_joint_count(plant)
        if len(motor_counts_per_rev) != n or len(link_bits) != n:
            raise ValueError(
                f"{n} joints but {len(motor_counts_per_rev)} motor resolutions and {len(link_bits)} link bits"
            )
        if any(c <= 0 for c in motor_counts_per_rev) or any(not 1 <= b <= 32 for b in link_bits):
            raise ValueError("motor counts per rev must be > 0 and link bits in 1..32")
        self.params = params
        self.joints = n
        gamma = [float(g) for g in plant.gear_ratio]
        # Link radians per count of each encoder.
        self._motor_rad = [2.0 * math.pi / c / g for c, g in zip(motor_counts_per_rev, gamma, strict=True)]
        self._link_rad = [2.0 * math.pi / (1 << b) for b in link_bits]
        p = params
        self._cfk = p.c_f_per_nm * p.k_f0_nm_per_rad
        self._inv_cf = 1.0 / p.c_f_per_nm
        self._cw = p.c_w_per_nm
        self._wg_rad = [1.0 / (g * p.c_w_per_nm * p.k_w0_nm_per_rad) for g in gamma]  # max Δθ_w/γ [link rad]
        self._arg_max = math.atan(p.c_f_per_nm * p.tau_fc_max_nm)
        self._zero_rad = p.torsion_zeros_rad(n)
        self._alpha_dt = -1.0
        self._alpha = 1.0
        self.reset()

    def reset(self) -> None:
        """Forget the previous counts: the next update reports zero velocity."""
        self._prev: list[int] | None = None
        self._dq = [0.0] * self.joints

    def _alpha_for(self, dt_s: float) -> float:
        if dt_s != self._alpha_dt:
            self._alpha_dt = dt_s
            self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.params.velocity_cutoff_hz * dt_s)
        return self._alpha

    def torque_from_torsion_nm(self, w_rad: float, tau_w_nm: float, joint: int) -> float:
        """Eq (17), deterministic part, for one joint; `w_rad` = θ_m/γ − q_link."""
        a = abs(tau_w_nm)
        dw = (1.0 - math.exp(-self._cw * a)) * self._wg_rad[joint]
        if tau_w_nm < 0.0:
            dw = -dw
        elif tau_w_nm == 0.0:
            dw = 0.0
        arg = self._cfk * (w_rad - dw)
        if arg > self._arg_max:
            arg = self._arg_max
        elif arg < -self._arg_max:
            arg = -self._arg_max
        return math.tan(arg) * self._inv_cf

    def update(
        self,
        motor_counts: Sequence[int],
        link_counts: Sequence[int],
        tau_w_prev_nm: F64,
        dt_s: float,
    ) -> JointStates:
        """One sample: unwrapped counts, the previous motor-torque command [N·m], period [s]."""
        n = self.joints
        if len(motor_counts) != n or len(link_counts) != n:
            raise ValueError(f"expected {n} motor and link counts")
        tau_w = tau_w_prev_nm.tolist()
        prev = self._prev
        alpha = self._alpha_for(dt_s) if dt_s > 0.0 else 0.0
        q = [0.0] * n
        tau = [0.0] * n
        dq = self._dq
        for j in range(n):
            m = int(motor_counts[j])
            qj = m * self._motor_rad[j]
            q[j] = qj
            w = qj - int(link_counts[j]) * self._link_rad[j] - self._zero_rad[j]
            tau[j] = self.torque_from_torsion_nm(w, tau_w[j], j)
            if prev is not None and alpha > 0.0:
                raw = (m - prev[j]) * self._motor_rad[j] / dt_s
                dq[j] += alpha * (raw - dq[j])
        self._prev = [int(c) for c in motor_counts]
        return JointStates(q_rad=np.array(q), dq_rad_s=np.array(dq), tau_fc_nm=np.array(tau))

    def quantisation_bound_nm(self, tau_nm: F64, extra_torsion_rad: float = 0.0) -> F64:
        """Worst torque error one count of EACH encoder implies at the true torque `tau_nm`.

        Counts are truncated, so the measured torsion is off by at most one motor count (seen on
        the link) plus one link count; the flexspline law is stiffer at higher |τ|, so the error
        is largest on the far side. `extra_torsion_rad` adds other known torsion errors (e.g. the
        kinematic error or encoder eccentricity when comparing with an emulator that models them).
        """
        out = []
        for j, t in enumerate(np.abs(tau_nm).tolist()):
            x0 = math.atan(self.params.c_f_per_nm * t) / self._cfk
            dx = self._motor_rad[j] + self._link_rad[j] + extra_torsion_rad
            arg = min(self._cfk * (x0 + dx), self._arg_max)
            out.append(math.tan(arg) * self._inv_cf - t)
        return np.array(out)


def sample_interval_s(period_s: float, *, first: bool, periods: int) -> float:
    """Time the encoders moved since the FEEDBACK of the previous estimate [s].

    WHY not the nominal period: after missing FEEDBACK, or a cycle that started late, the counts
    carry several periods of motion; divided by one period they read as a velocity spike that
    trips the velocity limit (seen in real-time HIL after a 7-cycle gap: 2.3 rad/s at 0.1).
    `periods` comes from the SYNC sequences (the host's period index), not from a clock, so a
    replay of the bus log computes exactly what the loop computed.
    """
    if first:
        return period_s
    return max(periods, 1) * period_s
