"""Every drive train for one physics step, compiled: `JointActuator.forces` for all joints at once.

WHY: the drive-train models run 4000 times per simulated second per joint, between two pybullet
calls that cannot move out of Python. As Python they cost a third of the emulator's physics
(2.2 µs per joint per step plus the loop around them); compiled, one call does every joint in
under a microsecond. The arithmetic is `JointActuator.forces`, operation for operation and in the
same order (no fast-math, no fused multiply-add), so a run is bit-identical to the Python models,
which stay the readable reference (`tests/test_physics.py` holds the two together).

Layout: one row of `params` and one row of `state` per joint (columns below); `x` holds the plant
joints as (θ_m, θ̇_m, q, q̇) per module, the order pybullet reports them in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

# No plain-Python fallback: on numpy scalars the kernel would run 5x slower than the Python models
# it replaces. Without numba the commands that simulate say which extra installs it (`sim`).
from numba import njit
from numpy.typing import NDArray

if TYPE_CHECKING:
    from virtual_bus.actuator import JointActuator


# params columns (constants of a run, plus the friction's slow variation)
(
    P_PEAK_A, P_ALPHA, P_AVG_GAIN, P_KT,  # current loop
    P_OW, P_OF, P_C0, P_AW1, P_BW1, P_AW2, P_BW2, P_AF1, P_BF1,  # kinematic error, eq 9
    P_INV_G, P_ULIN, P_CFK, P_CF, P_KF0, P_KW_TERM, P_CW_OVER_G, P_INV_G2KW, P_KLIN, P_LINEAR_NM,
    P_DAMPING, P_B_BEARING, P_BRAKE_NM,  # gear, bearing, brake
    P_FRICTION_ON, P_FQ_MODE, P_WC1, P_WS1, P_WC2, P_WS2, P_QC, P_QS,  # f_q on eq 9's harmonics
    P_FQ_WAVE, P_NW, P_PHW, P_FQ_JOINT, P_NQ, P_PHQ,  # f_q on harmonics of its own
    P_B, P_FC, P_FS, P_FTAU,  # friction now (Friction.update): N·m·s/rad, N·m, N·m, s²/rad²
    P_BRAKE_ON,
    N_PARAMS,
) = range(46)  # fmt: skip
# state columns (what a step changes)
S_CURRENT_A, S_U, S_U_PREV, S_LINK_NM, S_VISCOUS_NM, N_STATE = range(6)

_NEWTON_LINEAR_RAD = 1e-7  # as in actuator.py (a copy: numba's cache watches this file only;
_NEWTON_MAX_IT = 30  # tests/test_physics.py checks that the two agree)


@njit(cache=True)
def _tau_of_u(p: NDArray[np.float64], u: float) -> tuple[float, float]:
    ulin = p[P_ULIN]
    if -ulin <= u <= ulin:
        t = math.tan(p[P_CFK] * u)
        return t / p[P_CF], p[P_KF0] * (1.0 + t * t)
    extra = (abs(u) - ulin) * p[P_KLIN]
    return math.copysign(p[P_LINEAR_NM] + extra, u), p[P_KLIN]


@njit(cache=True)
def _bisect(p: NDArray[np.float64], w_el: float, u: float) -> float:
    """HarmonicDrive._bisect (never seen in practice)."""
    tau, _ = _tau_of_u(p, u)
    a = abs(tau)
    if a <= p[P_LINEAR_NM]:
        flex = math.atan(p[P_CF] * tau) / p[P_CFK]
    else:
        flex = math.copysign(p[P_ULIN] + (a - p[P_LINEAR_NM]) / p[P_KLIN], tau)
    wave = math.copysign((1.0 - math.exp(-p[P_CW_OVER_G] * abs(tau))) * p[P_KW_TERM], tau)
    r = abs(u + (flex + wave) - flex - w_el)
    lo, hi = u - r - 1e-12, u + r + 1e-12
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        tau, _ = _tau_of_u(p, mid)
        ex = math.exp(-p[P_CW_OVER_G] * abs(tau))
        if mid + math.copysign((1.0 - ex) * p[P_KW_TERM], tau) - w_el > 0.0:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-18:
            break
    return float(0.5 * (lo + hi))


@njit(cache=True)
def _torque_of_torsion(p: NDArray[np.float64], s: NDArray[np.float64], w_el: float) -> float:
    """HarmonicDrive.torque_of_torsion with commit=True."""
    u = 2.0 * s[S_U] - s[S_U_PREV]
    kw_term, cw_over_g, inv_g2kw = p[P_KW_TERM], p[P_CW_OVER_G], p[P_INV_G2KW]
    ulin, cfk, cf, kf0 = p[P_ULIN], p[P_CFK], p[P_CF], p[P_KF0]
    tau = 0.0
    converged = False
    for _ in range(_NEWTON_MAX_IT):
        if -ulin <= u <= ulin:
            t = math.tan(cfk * u)
            tau = t / cf
            dtau = kf0 * (1.0 + t * t)
        else:
            tau, dtau = _tau_of_u(p, u)
        ex = math.exp(-cw_over_g * (tau if tau >= 0.0 else -tau))
        wave = (1.0 - ex) * kw_term
        step = (u + (wave if tau >= 0.0 else -wave) - w_el) / (1.0 + ex * inv_g2kw * dtau)
        u -= step
        if -_NEWTON_LINEAR_RAD < step < _NEWTON_LINEAR_RAD:
            tau -= dtau * step
            converged = True
            break
    if not converged:
        u = _bisect(p, w_el, u)
        tau, _ = _tau_of_u(p, u)
    s[S_U_PREV] = s[S_U]
    s[S_U] = u
    return tau


@njit(cache=True)
def drive_step(
    params: NDArray[np.float64],
    state: NDArray[np.float64],
    refs_a: NDArray[np.float64],
    x: NDArray[np.float64],
    torques_nm: NDArray[np.float64],
    limits_nm: NDArray[np.float64],
) -> None:
    """One physics step of every drive train: torques (rotor, link per module) and rotor stick limits.

    `x` holds the plant joints as (θ_m rad, θ̇_m rad/s, q rad, q̇ rad/s) per module."""
    for j in range(params.shape[0]):
        p = params[j]
        s = state[j]
        theta_m, dtheta_m, q, dq = x[4 * j], x[4 * j + 1], x[4 * j + 2], x[4 * j + 3]
        # Current loop (CurrentLoop.step).
        peak = p[P_PEAK_A]
        ref_a = refs_a[j]
        ref = peak if ref_a > peak else (-peak if ref_a < -peak else ref_a)
        dev = s[S_CURRENT_A] - ref
        s[S_CURRENT_A] = ref + dev * p[P_ALPHA]
        motor_nm = p[P_KT] * (ref + dev * p[P_AVG_GAIN])
        # Kinematic error, eq 9.
        ow, of = p[P_OW], p[P_OF]
        aw1, bw1, aw2, bw2, af1, bf1 = p[P_AW1], p[P_BW1], p[P_AW2], p[P_BW2], p[P_AF1], p[P_BF1]
        xw = ow * theta_m
        c1 = math.cos(xw)
        s1 = math.sin(xw)
        c2 = c1 * c1 - s1 * s1
        s2 = 2.0 * s1 * c1
        y = of * q
        cq = math.cos(y)
        sq = math.sin(y)
        e = p[P_C0] + aw1 * c1 + bw1 * s1 + aw2 * c2 + bw2 * s2 + af1 * cq + bf1 * sq
        inv_g = p[P_INV_G]
        a_m = inv_g - ow * (bw1 * c1 - aw1 * s1 + 2.0 * (bw2 * c2 - aw2 * s2))
        a_q = 1.0 + of * (bf1 * cq - af1 * sq)
        # Gear.
        tau_el = _torque_of_torsion(p, s, theta_m * inv_g - q - e)
        tau_gear = tau_el + p[P_DAMPING] * (dtheta_m * a_m - dq * a_q)
        link_torque = tau_gear * a_q - p[P_B_BEARING] * dq
        s[S_LINK_NM] = link_torque
        # Friction at the rotor, eq 19; v is link-equivalent.
        v = dtheta_m * inv_g
        visc = p[P_B] * v * inv_g
        s[S_VISCOUS_NM] = visc
        if p[P_FRICTION_ON] != 0.0:
            if p[P_FQ_MODE] != 0.0:
                fqv = (
                    p[P_WC1] * c1 - p[P_WS1] * s1 + p[P_WC2] * c2 - p[P_WS2] * s2
                    + p[P_QC] * cq - p[P_QS] * sq
                )  # fmt: skip
            else:
                fqv = p[P_FQ_WAVE] * math.cos(p[P_NW] * theta_m + p[P_PHW]) + p[P_FQ_JOINT] * math.cos(
                    p[P_NQ] * q + p[P_PHQ]
                )
            coul = p[P_FC] + p[P_FS] * math.exp(-p[P_FTAU] * v * v) + fqv
            limit = coul * inv_g if coul > 0.0 else 0.0
        else:
            limit = 0.0
        if p[P_BRAKE_ON] != 0.0:
            limit += p[P_BRAKE_NM]
        torques_nm[2 * j] = motor_nm - tau_gear * a_m - visc
        torques_nm[2 * j + 1] = link_torque
        limits_nm[j] = limit


class DriveTrains:
    """The kernel's arrays for a set of `JointActuator`s, kept in step with the Python objects.

    The actuators stay the models' home (tests, truth, sensors read them): `load` copies their
    state in before a run of steps, `store` copies it back after, so a reader between two
    `Arm.advance` calls sees exactly what the Python models would hold.
    """

    def __init__(self, acts: Sequence[JointActuator]) -> None:
        self._acts = list(acts)
        n = len(self._acts)
        self.params = np.zeros((n, N_PARAMS))
        self.state = np.zeros((n, N_STATE))
        self.refs_a = np.zeros(n)
        self.x = np.zeros(4 * n)  # the plant joints' (θ_m, θ̇_m, q, q̇) per module, for the next step
        self.torques = np.zeros(2 * n)
        self.limits = np.zeros(n)
        for j, a in enumerate(self._acts):
            self._fill_params(self.params[j], a)
        self.next_update_s = min(a.friction._next_update_s for a in self._acts)

    @staticmethod
    def _fill_params(p: NDArray[np.float64], a: JointActuator) -> None:
        cl, d, fr = a.current, a.drive, a.friction
        p[P_PEAK_A], p[P_ALPHA], p[P_AVG_GAIN], p[P_KT] = cl._peak_a, cl._alpha, cl._avg_gain, cl.kt_nm_per_a
        p[P_OW : P_BF1 + 1] = a._kin
        p[P_INV_G] = a._inv_g
        p[P_ULIN], p[P_CFK], p[P_CF], p[P_KF0] = d._ulin, d._cfk, d._cf, d._kf0
        p[P_KW_TERM], p[P_CW_OVER_G] = d._kw_term, d._cw_over_g
        p[P_INV_G2KW], p[P_KLIN] = d._inv_g2kw, d._klin
        p[P_LINEAR_NM], p[P_DAMPING] = d.linear_above_nm, d.damping_nms_per_rad
        p[P_B_BEARING], p[P_BRAKE_NM] = a._b_bearing, a._brake_nm
        p[P_FRICTION_ON] = 1.0 if fr._enabled else 0.0
        if a._fq is not None:
            p[P_FQ_MODE] = 1.0
            p[P_WC1 : P_QS + 1] = a._fq
        p[P_FQ_WAVE], p[P_NW], p[P_PHW] = fr._fq_wave, fr._nw, fr._phw
        p[P_FQ_JOINT], p[P_NQ], p[P_PHQ] = fr._fq_joint, fr._nq, fr._phq
        p[P_B], p[P_FC], p[P_FS], p[P_FTAU] = fr.b, fr.fc, fr.fs, fr.ftau

    def load(self, refs_a: Sequence[float]) -> None:
        """Copy the actuators' state and brake flags in, and hold `refs_a` for the steps to come.

        WHY at every call: between two `Arm.advance` calls the twins may set a brake."""
        for j, a in enumerate(self._acts):
            s = self.state[j]
            s[S_CURRENT_A] = a.current.current_a
            s[S_U] = a.drive._u
            s[S_U_PREV] = a.drive._u_prev
            self.params[j, P_BRAKE_ON] = 1.0 if a.brake_engaged else 0.0
            self.refs_a[j] = refs_a[j]

    def update_friction(self, t_s: float) -> None:
        """Friction.update for the joints due at t_s, as `forces` does first: the slow variation
        stays in Python (every 10 ms), the kernel reads its result from the params."""
        for j, a in enumerate(self._acts):
            fr = a.friction
            if t_s >= fr._next_update_s:
                fr.update(t_s)
                p = self.params[j]
                p[P_B], p[P_FC], p[P_FS], p[P_FTAU] = fr.b, fr.fc, fr.fs, fr.ftau
        self.next_update_s = min(a.friction._next_update_s for a in self._acts)

    def store(self) -> None:
        """Copy what the steps changed back into the actuators: sensors, truth() and the tests
        read the Python models, never the arrays."""
        for a, s in zip(self._acts, self.state.tolist(), strict=True):
            a.current.current_a = s[S_CURRENT_A]
            a.drive._u = s[S_U]
            a.drive._u_prev = s[S_U_PREV]
            a.last_link_torque_nm = s[S_LINK_NM]
            a.last_viscous_motor_nm = s[S_VISCOUS_NM]


def warm_up() -> None:
    """Load `drive_step`'s machine code from numba's cache now, without running it.

    WHY: the first call of a cached kernel costs 0.5–0.6 s of CPU in every process (numba builds
    its type registries, then reads the cache). The experiment's fork server calls this once, so
    the workers it forks start with the kernel loaded instead of each paying for it."""
    from numba import types

    matrix, vector = types.float64[:, ::1], types.float64[::1]
    drive_step.compile((matrix, matrix, vector, vector, vector, vector))
