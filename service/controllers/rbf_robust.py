"""The paper's learning-based robust law, eq (47), as resolved in model-decisions.md.

τ = τ_fc/γ + u_ic1 + u_u + Y(u_pc + u_pv)/γ + Ŵ_zᵀΦ_z(|r|) + Ŵ_dᵀΦ_d(q)   [motor N·m]

- u_u = −(ρ_f/γ) sat(r/ε), u_pv,n = −ρ_F,n sat(ζ_n/φ), ζ = Yᵀr: boundary layers, no chatter.
- u_pc = −k∫Yᵀr dt, projected so F̂ + u_pc stays physical (the raw law drifts under dither).
- Networks: the paper's update uses the unmeasurable approximation error; we use the filtered
  error, Ŵ̇ = −ηΦr − σŴ (r > 0: joint ahead, torque drops), σ leakage bounds the weights.
  The network outputs are MOTOR-side N·m (they add to τ directly, unlike the link-side friction
  terms), so η is in motor N·m/rad.
The output uses the states of the previous sample; then the states advance by one Euler step of dt.
The simulations run the step compiled (service/controllers/rbf_kernel.py, where numba is
installed), bit for bit the Python step below, which the daemon runs.
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np

from service.controllers.base import (
    F64,
    U_ADAPTIVE,
    U_ROBUST,
    JointStates,
    LawBase,
    PlantModel,
    Reference,
    Signal,
    friction_regressor,
    gaussian_features,
    integrate_u_pc,
    rbf_centres,
    sat,
    tracking_errors,
    u_pc_floors,
)
from service.controllers.params import RbfRobustParams


def _kernel() -> ModuleType | None:
    """The compiled step, or None where numba is not installed (the daemon needs only numpy)."""
    try:
        from service.controllers import rbf_kernel
    except ImportError:
        return None
    return rbf_kernel


class RbfRobustController(LawBase):
    name = "rbf_robust"
    SIGNALS = (
        U_ROBUST,
        U_ADAPTIVE,
        Signal("u_nn_nm", "NN term Ŵ_zᵀΦ_z + Ŵ_dᵀΦ_d (N·m)"),
        Signal("w_z", "Ŵ_z coupling NN (N·m)", per_node=True),
        Signal("w_d", "Ŵ_d disturbance NN (N·m)", per_node=True),
    )

    def __init__(self, params: RbfRobustParams, plant: PlantModel, *, compiled: bool | None = False) -> None:
        """`compiled`: True runs the numba step, None where numba is installed, False the Python step."""
        super().__init__(params, plant)
        self.params = params
        p = params
        self._z_centres = rbf_centres(0.0, p.z_centre_max_rad_s, p.nodes)
        d_max = math.radians(p.d_centre_max_deg)
        self._d_centres = rbf_centres(-d_max, d_max, p.nodes)
        self._d_width = math.radians(p.d_width_deg)
        self._floors = u_pc_floors(p.friction, p.f_tau_min_s2_per_rad2)
        rf = p.rho_friction
        self._rho_F = (rf.b_f_nms_per_rad, rf.f_c_nm, rf.f_s_nm, rf.f_tau_s2_per_rad2)
        kernel = _kernel() if compiled is not False else None
        if compiled and kernel is None:
            raise ImportError("the compiled rbf_robust step needs numba (pip install -e '.[sim]')")
        self._kernel = kernel
        if kernel is not None:
            self._consts = self._kernel_constants(kernel)
            self._kernel_geometry = (
                np.array(self._inv_gamma),
                np.array(self._m),
                np.array(self._z_centres),
                np.array(self._d_centres),
            )
            self._outs = np.zeros((kernel.N_OUTS, self.joints))
        self.reset()
        if kernel is not None:  # compile (or load from numba's cache) now, not in the first cycle
            zero = np.zeros(self.joints)
            self.step(0.0, 0.0, JointStates(zero, zero, zero), Reference(zero, zero, zero))
            self.reset()

    @classmethod
    def compiled_where_possible(cls, params: RbfRobustParams, plant: PlantModel) -> RbfRobustController:
        """The compiled step where numba is installed: what the simulations run (service/harness).

        WHY not the daemon's default: it saves about 22 µs of a lockstep cycle's 260-280 µs, but
        at most 1 % of a CPU in the real-time daemon (bench/bench_realtime.py, 28 % -> 27 % with
        this and the inbox moved after the cycle), which would then load numba and LLVM and lock
        them into memory with the rest of its pages."""
        return cls(params, plant, compiled=None)

    @property
    def compiled(self) -> bool:
        return self._kernel is not None

    def _kernel_constants(self, kernel: ModuleType) -> F64:
        p, f, km = self.params, self._fric, kernel
        c = np.zeros(km.N_K)
        c[km.K_LAM] = self._lam
        c[km.K_INV_EPS], c[km.K_INV_PHI] = 1.0 / p.epsilon_rad_s, 1.0 / p.phi_zeta
        c[km.K_RHO0], c[km.K_RHO1], c[km.K_RHO2], c[km.K_RHO3] = self._rho_F
        c[km.K_ETA], c[km.K_SIGMA], c[km.K_K_ADAPT] = p.eta_nm_per_rad, p.sigma_per_s, p.k_adapt
        c[km.K_B_F], c[km.K_F_C], c[km.K_F_S] = f.b_f_nms_per_rad, f.f_c_nm, f.f_s_nm
        c[km.K_F_TAU] = f.f_tau_s2_per_rad2
        c[km.K_RHO_F], c[km.K_Z_WIDTH], c[km.K_D_WIDTH] = p.rho_f_nm, p.z_width_rad_s, self._d_width
        c[km.K_DESIRED_V] = 1.0 if self._desired_v else 0.0
        c[km.K_FLOOR0 : km.K_FLOOR3 + 1] = self._floors
        return c

    def reset(self) -> None:
        n, k = self.joints, self.params.nodes
        self._w_z: list[list[float]] | F64
        self._w_d: list[list[float]] | F64
        self._u_pc: list[list[float]] | F64
        if self._kernel is not None:  # the compiled step updates arrays in place
            self._w_z, self._w_d, self._u_pc = np.zeros((n, k)), np.zeros((n, k)), np.zeros((n, 4))
        else:  # Python floats: several times faster than numpy on a handful of entries
            self._w_z = [[0.0] * k for _ in range(n)]
            self._w_d = [[0.0] * k for _ in range(n)]
            self._u_pc = [[0.0] * 4 for _ in range(n)]
        self._clear_outputs()
        if self._kernel is not None:  # the outputs are rows of the kernel's buffer (`internals` copies)
            km, outs = self._kernel, self._outs
            outs[:] = 0.0
            self._e, self._r = outs[km.O_E], outs[km.O_R]
            self._u_rob, self._u_ad, self._u_nn = outs[km.O_U_ROB], outs[km.O_U_AD], outs[km.O_U_NN]

    @property
    def u_pc(self) -> F64:
        """(joints, 4) adaptive friction correction, link-side units of F̂ (eq 36)."""
        return np.array(self._u_pc)

    def _signal_values(self) -> dict[str, F64]:
        return {
            "u_robust_nm": np.array(self._u_rob),
            "u_adaptive_nm": np.array(self._u_ad),
            "u_nn_nm": np.array(self._u_nn),
            "w_z": np.array(self._w_z),
            "w_d": np.array(self._w_d),
        }

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> F64:
        if self._kernel is None:
            return self._step_python(dt_s, state, ref)
        outs = self._outs
        inv_gamma, m, z_centres, d_centres = self._kernel_geometry
        self._kernel.rbf_step(
            self._consts,
            inv_gamma,
            m,
            z_centres,
            d_centres,
            state.q_rad,
            state.dq_rad_s,
            state.tau_fc_nm,
            ref.q_rad,
            ref.dq_rad_s,
            ref.ddq_rad_s2,
            dt_s if dt_s > 0.0 else 0.0,  # a non-positive period never un-learns
            self._w_z,
            self._w_d,
            self._u_pc,
            outs,
        )
        self._cache = None
        tau: F64 = outs[self._kernel.O_TAU].copy()
        return tau

    def _step_python(self, dt_s: float, state: JointStates, ref: Reference) -> F64:
        """The law as written (the reference the compiled step is held to)."""
        q, dq, tau = state.q_rad.tolist(), state.dq_rad_s.tolist(), state.tau_fc_nm.tolist()
        qd, dqd, ddqd = ref.q_rad.tolist(), ref.dq_rad_s.tolist(), ref.ddq_rad_s2.tolist()
        p = self.params
        f = self._fric
        lam = self._lam
        inv_eps = 1.0 / p.epsilon_rad_s
        inv_phi = 1.0 / p.phi_zeta
        rho0, rho1, rho2, rho3 = self._rho_F
        eta, sigma, k = p.eta_nm_per_rad, p.sigma_per_s, p.k_adapt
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
            u_u = -p.rho_f_nm * ig * sat(r * inv_eps)
            y_upv = -(
                rho0 * y0 * sat(y0 * r * inv_phi)
                + rho1 * y1 * sat(y1 * r * inv_phi)
                + rho2 * y2 * sat(y2 * r * inv_phi)
                + rho3 * y3 * sat(y3 * r * inv_phi)
            )
            upc = self._u_pc[j]
            y_upc = y0 * upc[0] + y1 * upc[1] + y2 * upc[2] + y3 * upc[3]
            phi_z = gaussian_features(abs(r), self._z_centres, p.z_width_rad_s)
            phi_d = gaussian_features(q[j], self._d_centres, self._d_width)
            wz, wd = self._w_z[j], self._w_d[j]
            nn = 0.0
            for i in range(p.nodes):
                nn += wz[i] * phi_z[i] + wd[i] * phi_d[i]
            u_rob = u_u + y_upv * ig
            u_ad = y_upc * ig
            out[j] = tau[j] * ig + u_ic1 + u_rob + u_ad + nn
            self._e[j], self._r[j] = e, r
            self._u_rob[j], self._u_ad[j], self._u_nn[j] = u_rob, u_ad, nn
            # Advance the adaptive states (explicit Euler).
            integrate_u_pc(upc, y, r, k, dt, self._floors)
            gz = -eta * r * dt
            leak = 1.0 - sigma * dt
            for i in range(p.nodes):
                wz[i] = wz[i] * leak + gz * phi_z[i]
                wd[i] = wd[i] * leak + gz * phi_d[i]
        self._cache = None
        return np.array(out)
