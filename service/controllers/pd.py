"""PD + feed-forward baseline: τ = τ_fc/γ + u_ic1, nothing robust or learned.

u_ic1 = M a + f̂(v)/γ (eq 47's model part): with a = q̈_d − 2λė − λ²e it is a PD law with
gains 2λM and λ²M plus acceleration and nominal-friction feed-forward.

`damping_per_cycle` g adds −g·M·ė/dt: velocity feedback that removes the share g of the rotor's
velocity error per cycle. WHY: the Stribeck slope of eq 19 (−29.5 link N·m·s/rad for Table 1) is
negative damping that beats the PD's own 2λMγ (22 at λ = 100), so at 0.03–0.15 rad/s a joint
stick-slips instead of moving at the speed asked; `calibrate` needs exactly that speed held. The
one cycle of delay bounds g well below 1 (on the emulated arm joint 2 rings from about 0.44).
"""

from __future__ import annotations

import numpy as np

from service.controllers.base import (
    F64,
    JointStates,
    LawBase,
    PlantModel,
    Reference,
    friction_regressor,
    tracking_errors,
)
from service.controllers.params import PdParams


class PdController(LawBase):
    name = "pd"

    def __init__(self, params: PdParams, plant: PlantModel) -> None:
        super().__init__(params, plant)
        self.params = params
        self._g = params.damping_per_cycle

    def reset(self) -> None:
        self._clear_outputs()

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> F64:
        q, dq, tau = state.q_rad.tolist(), state.dq_rad_s.tolist(), state.tau_fc_nm.tolist()
        qd, dqd, ddqd = ref.q_rad.tolist(), ref.dq_rad_s.tolist(), ref.ddq_rad_s2.tolist()
        f = self._fric
        lam = self._lam
        damp = self._g / dt_s if dt_s > 0.0 else 0.0
        out = [0.0] * self.joints
        for j in range(self.joints):
            e, r, a = tracking_errors(q[j], dq[j], qd[j], dqd[j], ddqd[j], lam)
            v = dqd[j] if self._desired_v else dq[j]
            y0, y1, y2, _ = friction_regressor(v, f.f_s_nm, f.f_tau_s2_per_rad2)
            f_nom = f.b_f_nms_per_rad * y0 + f.f_c_nm * y1 + f.f_s_nm * y2
            out[j] = (tau[j] + f_nom) * self._inv_gamma[j] + self._m[j] * (a - damp * (dq[j] - dqd[j]))
            self._e[j] = e
            self._r[j] = r
        self._cache = None
        return np.array(out)
