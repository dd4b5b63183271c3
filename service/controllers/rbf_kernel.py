"""The learning-based robust law's step for every joint, compiled: `RbfRobustController.step`.

WHY: the law was the largest single item of a lockstep cycle outside the physics
(bench/bench_sim.py --profile): 13.6-18.8 µs a step for two joints in Python, where every operation
on a float is an object; compiled, 2.9-3.3 µs (bench/bench_controllers.py). The simulations run it
(service/harness); the daemon keeps the Python step (RbfRobustController.compiled_where_possible
says why). The arithmetic is `RbfRobustController._step_python`, operation for operation and in
the same order (no fast-math, no fused multiply-add), so a run is bit-identical to the Python
law, which stays the readable reference (tests/test_controllers.py holds the two together on
random states). Two caveats: where Intel's SVML is installed numba may vectorise the exp loop
with an exp that differs in the last bit (the property test would say so), and a NaN input may
come out as a NaN of another sign or payload (still a NaN).

Layout: `k` holds the law's constants (columns below); `w_z`, `w_d` (joints × nodes) and `u_pc`
(joints × 4) are the adaptive states, updated in place; `outs` gets one row per output (below).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from service.controllers.base import sat, sgn

# k columns: the law's constants
(
    K_LAM, K_INV_EPS, K_INV_PHI, K_RHO0, K_RHO1, K_RHO2, K_RHO3, K_ETA, K_SIGMA, K_K_ADAPT,
    K_B_F, K_F_C, K_F_S, K_F_TAU, K_RHO_F, K_Z_WIDTH, K_D_WIDTH, K_DESIRED_V,
    K_FLOOR0, K_FLOOR1, K_FLOOR2, K_FLOOR3,
    N_K,
) = range(23)  # fmt: skip
# outs rows
O_TAU, O_E, O_R, O_U_ROB, O_U_AD, O_U_NN, N_OUTS = range(7)


# the laws' own helpers, compiled as they are written: one definition for both steps
_sat = njit(cache=True)(sat)
_sgn = njit(cache=True)(sgn)


@njit(cache=True)
def rbf_step(
    k: NDArray[np.float64],
    inv_gamma: NDArray[np.float64],
    m: NDArray[np.float64],
    z_centres: NDArray[np.float64],
    d_centres: NDArray[np.float64],
    q_rad: NDArray[np.float64],
    dq_rad_s: NDArray[np.float64],
    tau_fc_nm: NDArray[np.float64],
    qd_rad: NDArray[np.float64],
    dqd_rad_s: NDArray[np.float64],
    ddqd_rad_s2: NDArray[np.float64],
    dt: float,
    w_z: NDArray[np.float64],
    w_d: NDArray[np.float64],
    u_pc: NDArray[np.float64],
    outs: NDArray[np.float64],
) -> None:
    """One step for every joint: the estimate (q, q̇, τ_fc), the reference (q_d, q̇_d, q̈_d)."""
    lam = k[K_LAM]
    inv_eps, inv_phi = k[K_INV_EPS], k[K_INV_PHI]
    rho0, rho1, rho2, rho3 = k[K_RHO0], k[K_RHO1], k[K_RHO2], k[K_RHO3]
    eta, sigma, k_adapt = k[K_ETA], k[K_SIGMA], k[K_K_ADAPT]
    b_f, f_c, f_s, f_tau = k[K_B_F], k[K_F_C], k[K_F_S], k[K_F_TAU]
    joints, nodes = w_z.shape
    if (  # no bounds checks below: a short array would be read past its end
        inv_gamma.shape[0] != joints
        or m.shape[0] != joints
        or q_rad.shape[0] != joints
        or dq_rad_s.shape[0] != joints
        or tau_fc_nm.shape[0] != joints
        or qd_rad.shape[0] != joints
        or dqd_rad_s.shape[0] != joints
        or ddqd_rad_s2.shape[0] != joints
    ):
        raise ValueError("rbf_step: every per-joint array needs one entry per joint")
    kz = -0.5 / (k[K_Z_WIDTH] * k[K_Z_WIDTH])
    kd = -0.5 / (k[K_D_WIDTH] * k[K_D_WIDTH])
    phi_z = np.empty(nodes)
    phi_d = np.empty(nodes)
    y = np.empty(4)
    for j in range(joints):
        ig = inv_gamma[j]
        q, dq, tau = q_rad[j], dq_rad_s[j], tau_fc_nm[j]
        qd, dqd, ddqd = qd_rad[j], dqd_rad_s[j], ddqd_rad_s2[j]
        # tracking_errors
        e = q - qd
        de = dq - dqd
        r = de + lam * e
        a = ddqd - 2.0 * lam * de - lam * lam * e
        v = dqd if k[K_DESIRED_V] != 0.0 else dq
        # friction_regressor
        s = _sgn(v)
        v2 = v * v
        ex = math.exp(-f_tau * v2)
        y0, y1, y2, y3 = v, s, ex * s, -f_s * v2 * ex * s
        f_nom = b_f * y0 + f_c * y1 + f_s * y2
        u_ic1 = m[j] * a + f_nom * ig
        u_u = -k[K_RHO_F] * ig * _sat(r * inv_eps)
        y_upv = -(
            rho0 * y0 * _sat(y0 * r * inv_phi)
            + rho1 * y1 * _sat(y1 * r * inv_phi)
            + rho2 * y2 * _sat(y2 * r * inv_phi)
            + rho3 * y3 * _sat(y3 * r * inv_phi)
        )
        y_upc = y0 * u_pc[j, 0] + y1 * u_pc[j, 1] + y2 * u_pc[j, 2] + y3 * u_pc[j, 3]
        ar = abs(r)
        for i in range(nodes):  # gaussian_features
            c = z_centres[i]
            phi_z[i] = math.exp(kz * (ar - c) * (ar - c))
            c = d_centres[i]
            phi_d[i] = math.exp(kd * (q - c) * (q - c))
        nn = 0.0
        for i in range(nodes):
            nn += w_z[j, i] * phi_z[i] + w_d[j, i] * phi_d[i]
        u_rob = u_u + y_upv * ig
        u_ad = y_upc * ig
        outs[O_TAU, j] = tau * ig + u_ic1 + u_rob + u_ad + nn
        outs[O_E, j] = e
        outs[O_R, j] = r
        outs[O_U_ROB, j] = u_rob
        outs[O_U_AD, j] = u_ad
        outs[O_U_NN, j] = nn
        # integrate_u_pc
        y[0], y[1], y[2], y[3] = y0, y1, y2, y3
        g = -k_adapt * r * dt
        for n in range(4):
            u = u_pc[j, n] + g * y[n]
            floor = k[K_FLOOR0 + n]
            u_pc[j, n] = u if u > floor else floor
        gz = -eta * r * dt
        leak = 1.0 - sigma * dt
        for i in range(nodes):
            w_z[j, i] = w_z[j, i] * leak + gz * phi_z[i]
            w_d[j, i] = w_d[j, i] * leak + gz * phi_d[i]


def warm_up() -> None:
    """Load `rbf_step`'s machine code from numba's cache now, without running it (as
    `drive_kernel.warm_up`: the experiment's fork server calls both, so its workers start loaded)."""
    from numba import types

    vector, matrix = types.float64[::1], types.float64[:, ::1]
    rbf_step.compile((vector,) * 11 + (types.float64,) + (matrix,) * 4)
