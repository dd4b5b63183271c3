"""The conventional robust baseline the paper compares against (model-decisions, "The baseline").

τ = τ_fc/γ + u_ic1 − (ρ_f/γ) sgn r + Y(u_pc + u_pv)/γ − (g (ρ_U + ρ_V + ρ_dh + ρ_ds)/γ) sgn r

Same structure as eq (47) without the networks and with HARD switching: u_pv,n = −ρ_F,n sgn ζ_n,
no boundary layers; the Table 1 uncertainty bounds are switched on instead of being learned.
`bound_gain` g = 0 leaves plain sign switching; the paper's comparison depends strongly on g.
"""

from __future__ import annotations

import numpy as np

from service.controllers.base import (
    F64,
    U_ADAPTIVE,
    U_ROBUST,
    JointStates,
    LawBase,
    PlantModel,
    Reference,
    friction_regressor,
    integrate_u_pc,
    sgn,
    tracking_errors,
    u_pc_floors,
)
from service.controllers.params import RobustParams


class RobustController(LawBase):
    name = "robust"
    SIGNALS = (U_ROBUST, U_ADAPTIVE)

    def __init__(self, params: RobustParams, plant: PlantModel) -> None:
        super().__init__(params, plant)
        self.params = params
        p = params
        self._floors = u_pc_floors(p.friction, p.f_tau_min_s2_per_rad2)
        rf = p.rho_friction
        self._rho_F = (rf.b_f_nms_per_rad, rf.f_c_nm, rf.f_s_nm, rf.f_tau_s2_per_rad2)
        # Link-side switching gain on sgn r: ρ_f plus the scaled uncertainty bounds.
        self._switch_nm = p.rho_f_nm + p.bound_gain * (p.rho_u_nm + p.rho_v_nm + p.rho_dh_nm + p.rho_ds_nm)
        self.reset()

    def reset(self) -> None:
        self._u_pc = [[0.0] * 4 for _ in range(self.joints)]
        self._clear_outputs()

    @property
    def u_pc(self) -> F64:
        """(joints, 4) adaptive friction correction, link-side units of F̂ (eq 36)."""
        return np.array(self._u_pc)

    def _signal_values(self) -> dict[str, F64]:
        return {"u_robust_nm": np.array(self._u_rob), "u_adaptive_nm": np.array(self._u_ad)}

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> F64:
        q, dq, tau = state.q_rad.tolist(), state.dq_rad_s.tolist(), state.tau_fc_nm.tolist()
        qd, dqd, ddqd = ref.q_rad.tolist(), ref.dq_rad_s.tolist(), ref.ddq_rad_s2.tolist()
        f = self._fric
        lam = self._lam
        k = self.params.k_adapt
        rho0, rho1, rho2, rho3 = self._rho_F
        dt = dt_s if dt_s > 0.0 else 0.0  # a non-positive period never un-learns
        out = [0.0] * self.joints
        for j in range(self.joints):
            ig = self._inv_gamma[j]
            e, r, a = tracking_errors(q[j], dq[j], qd[j], dqd[j], ddqd[j], lam)
            v = dqd[j] if self._desired_v else dq[j]
            y = friction_regressor(v, f.f_s_nm, f.f_tau_s2_per_rad2)
            y0, y1, y2, y3 = y
            f_nom = f.b_f_nms_per_rad * y0 + f.f_c_nm * y1 + f.f_s_nm * y2
            u_ic1 = self._m[j] * a + f_nom * ig
            s = sgn(r)
            # sgn(ζ_n) = sgn(Y_n r) = sgn(Y_n) sgn(r), so Y_n u_pv,n = −ρ_F,n |Y_n| sgn r.
            y_upv = -s * (rho0 * abs(y0) + rho1 * abs(y1) + rho2 * abs(y2) + rho3 * abs(y3))
            upc = self._u_pc[j]
            y_upc = y0 * upc[0] + y1 * upc[1] + y2 * upc[2] + y3 * upc[3]
            u_rob = (y_upv - self._switch_nm * s) * ig
            u_ad = y_upc * ig
            out[j] = tau[j] * ig + u_ic1 + u_rob + u_ad
            self._e[j], self._r[j] = e, r
            self._u_rob[j], self._u_ad[j] = u_rob, u_ad
            integrate_u_pc(upc, y, r, k, dt, self._floors)
        self._cache = None
        return np.array(out)
