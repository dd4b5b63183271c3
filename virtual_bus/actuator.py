"""Drive-train models of one joint module: pure Python floats, no pybullet.

Each model separates what happens (true current, torque, angle) from what a sensor
reports (noisy measured current, quantised encoder counts). The per-step hot path
(`JointActuator.forces`) runs 4000 times per simulated second per joint, so it uses
`math` on Python floats; numpy is used only to draw the random realisation once.

Sign conventions (model-decisions.md): link-side torques and angles; torsion
w = theta_m/gamma - q (> 0 when the motor drives the link forward); the transmitted
torque is positive for w > 0. Friction is reported in eq. 19's sign (positive for
positive velocity, i.e. the torque it takes to overcome it).
"""

from __future__ import annotations

import math

import numpy as np

from virtual_bus.truth import (
    EncoderTruth,
    FrictionTruth,
    HarmonicDriveTruth,
    ModuleTruth,
    MotorTruth,
)

TWO_PI = 2.0 * math.pi
_NEWTON_LINEAR_RAD = 1e-7  # last Newton step size at which the torque is finished linearly
_NEWTON_MAX_IT = 30


class CurrentLoop:
    """Amplifier: first-order current loop to a reference clamped at the peak current.

    Happens: `current_a` (winding current). Reported: `measured_a()` (adds sensor noise).
    `step` integrates the first-order lag exactly over one physics step and returns the
    step-average current, so the torque impulse is exact for a held reference and does not
    depend on the physics step.
    """

    __slots__ = ("_alpha", "_avg_gain", "_noise_a", "_peak_a", "_rng", "current_a", "kt_nm_per_a")

    def __init__(self, truth: MotorTruth, step_s: float, rng: np.random.Generator) -> None:
        self.kt_nm_per_a = truth.torque_constant_nm_per_a
        self._peak_a = truth.peak_current_a
        self._noise_a = truth.current_sensor_noise_a
        self._rng = rng
        tau = truth.current_loop_tau_s
        if tau > 0.0:
            self._alpha = math.exp(-step_s / tau)
            self._avg_gain = tau / step_s * (1.0 - self._alpha)
        else:
            self._alpha = 0.0
            self._avg_gain = 0.0
        self.current_a = 0.0

    def step(self, ref_a: float) -> float:
        """Advance one physics step; return the average current over it."""
        peak = self._peak_a
        ref = peak if ref_a > peak else (-peak if ref_a < -peak else ref_a)
        dev = self.current_a - ref
        self.current_a = ref + dev * self._alpha
        return ref + dev * self._avg_gain

    def measured_a(self) -> float:
        """What the module's current sensor reports now."""
        if self._noise_a == 0.0:
            return self.current_a
        return self.current_a + self._noise_a * float(self._rng.standard_normal())


class HarmonicDrive:
    """Massless compliant gear: eqs. 11-14 compliance, eq. 9 kinematic error, damping.

    The gear deformation is w_el = theta_m/gamma - q - e_kin(theta_m, q). Its elastic torque
    tau_el solves w_el = arctan(c_f tau)/(c_f k_f0) + sgn(tau)(1 - exp(-c_w|tau|/gamma))/(gamma c_w k_w0)
    (eq. 12 + eq. 14 / gamma with tau_w = tau/gamma). Because e_kin depends on both angles the
    gear's generalised forces are tau·(1/gamma - de/dtheta_m) on the rotor and tau·(1 + de/dq)
    on the link: exactly the gradients of the spring energy, so the gear is power-consistent
    (rotor power in - link power out = d(spring energy)/dt + damping loss).
    """

    __slots__ = (
        "_af1",
        "_aw1",
        "_aw2",
        "_bf1",
        "_bw1",
        "_bw2",
        "_c0",
        "_cf",
        "_cfk",
        "_cw_over_g",
        "_inv_g",
        "_inv_g2kw",
        "_kf0",
        "_klin",
        "_kw_term",
        "_of",
        "_ow",
        "_u",
        "_u_prev",
        "_ulin",
        "damping_nms_per_rad",
        "gear_ratio",
        "linear_above_nm",
    )

    def __init__(self, truth: HarmonicDriveTruth) -> None:
        g = truth.gear_ratio
        self.gear_ratio = g
        self._inv_g = 1.0 / g
        self._kf0 = truth.k_f0_nm_per_rad
        self._cf = truth.c_f_per_nm
        self._cfk = truth.c_f_per_nm * truth.k_f0_nm_per_rad
        self._cw_over_g = truth.c_w_per_nm / g
        self._kw_term = 1.0 / (g * truth.c_w_per_nm * truth.k_w0_nm_per_rad)
        self._inv_g2kw = 1.0 / (g * g * truth.k_w0_nm_per_rad)
        self.linear_above_nm = truth.linear_above_nm
        self._ulin = math.atan(self._cf * truth.linear_above_nm) / self._cfk
        self._klin = self._kf0 * (1.0 + (self._cf * truth.linear_above_nm) ** 2)
        self.damping_nms_per_rad = truth.structural_damping_nms_per_rad
        ke = truth.kinematic_error
        self._c0 = ke.a_w0 + ke.a_f0
        self._ow, self._aw1, self._bw1, self._aw2, self._bw2 = ke.omega_w, ke.a_w1, ke.b_w1, ke.a_w2, ke.b_w2
        self._of, self._af1, self._bf1 = ke.omega_f, ke.a_f1, ke.b_f1
        # Newton warm start: the last two flexspline torsions.
        self._u = 0.0
        self._u_prev = 0.0

    # -- kinematic error (eq. 9) -------------------------------------------------------------
    def kinematic_error(self, theta_m_rad: float, q_rad: float) -> tuple[float, float, float]:
        """(e, de/dtheta_m, de/dq) in rad, rad/rad."""
        ow = self._ow
        x = ow * theta_m_rad
        c1 = math.cos(x)
        s1 = math.sin(x)
        c2 = c1 * c1 - s1 * s1
        s2 = 2.0 * s1 * c1
        y = self._of * q_rad
        cq = math.cos(y)
        sq = math.sin(y)
        aw1, bw1, aw2, bw2, af1, bf1 = self._aw1, self._bw1, self._aw2, self._bw2, self._af1, self._bf1
        e = self._c0 + aw1 * c1 + bw1 * s1 + aw2 * c2 + bw2 * s2 + af1 * cq + bf1 * sq
        de_dth = ow * (bw1 * c1 - aw1 * s1 + 2.0 * (bw2 * c2 - aw2 * s2))
        de_dq = self._of * (bf1 * cq - af1 * sq)
        return e, de_dth, de_dq

    # -- compliance (eqs. 12, 14) -------------------------------------------------------------
    def _flex_torsion(self, tau: float) -> float:
        a = abs(tau)
        if a <= self.linear_above_nm:
            return math.atan(self._cf * tau) / self._cfk
        return math.copysign(self._ulin + (a - self.linear_above_nm) / self._klin, tau)

    def torsion_of_torque(self, tau_nm: float) -> float:
        """Elastic torsion (rad, link side) at transmitted torque tau_nm: eq. 12 + eq. 14/gamma."""
        wave = math.copysign((1.0 - math.exp(-self._cw_over_g * abs(tau_nm))) * self._kw_term, tau_nm)
        return self._flex_torsion(tau_nm) + wave

    def _tau_of_u(self, u: float) -> tuple[float, float]:
        """Flexspline torque and d tau/du at flexspline torsion u (inverse of eq. 12, extended)."""
        if -self._ulin <= u <= self._ulin:
            t = math.tan(self._cfk * u)
            return t / self._cf, self._kf0 * (1.0 + t * t)
        extra = (abs(u) - self._ulin) * self._klin
        return math.copysign(self.linear_above_nm + extra, u), self._klin

    def torque_of_torsion(self, w_el_rad: float, *, commit: bool = True) -> float:
        """Elastic torque for torsion w_el: Newton on the flexspline torsion u, warm-started.

        phi(u) = u + W(tau(u)) - w_el has phi' in [1, 1 + k_f0/(gamma^2 k_w0)]. The start is
        the linear extrapolation of the last two solutions; once the Newton step is below
        _NEWTON_LINEAR_RAD the torque is finished to first order (tau -= dtau/du·step), so a
        step of the physics usually costs one tan and one exp. Residual errors are < 1e-7 Nm.
        commit=False leaves the warm start untouched: observers must not perturb the run's
        floating-point path (bit-reproducibility).
        """
        u = 2.0 * self._u - self._u_prev
        kw_term, cw_over_g, inv_g2kw = self._kw_term, self._cw_over_g, self._inv_g2kw
        ulin, cfk, cf, kf0 = self._ulin, self._cfk, self._cf, self._kf0
        for _ in range(_NEWTON_MAX_IT):
            if -ulin <= u <= ulin:
                t = math.tan(cfk * u)
                tau = t / cf
                dtau = kf0 * (1.0 + t * t)
            else:
                tau, dtau = self._tau_of_u(u)
            ex = math.exp(-cw_over_g * (tau if tau >= 0.0 else -tau))
            wave = (1.0 - ex) * kw_term
            step = (u + (wave if tau >= 0.0 else -wave) - w_el_rad) / (1.0 + ex * inv_g2kw * dtau)
            u -= step
            if -_NEWTON_LINEAR_RAD < step < _NEWTON_LINEAR_RAD:
                tau -= dtau * step
                break
        else:
            u = self._bisect(w_el_rad, u)
            tau, _ = self._tau_of_u(u)
        if commit:
            self._u_prev = self._u
            self._u = u
        return tau

    def _phi(self, u: float, w_el: float) -> float:
        tau, _ = self._tau_of_u(u)
        return u + self.torsion_of_torque(tau) - self._flex_torsion(tau) - w_el

    def _bisect(self, w_el: float, u: float) -> float:
        """Fallback (never seen in practice): phi' >= 1, so the root is within |phi(u)| of u."""
        r = abs(self._phi(u, w_el))
        lo, hi = u - r - 1e-12, u + r + 1e-12
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            tau, _ = self._tau_of_u(mid)
            ex = math.exp(-self._cw_over_g * abs(tau))
            if mid + math.copysign((1.0 - ex) * self._kw_term, tau) - w_el > 0.0:
                hi = mid
            else:
                lo = mid
            if hi - lo < 1e-18:
                break
        return 0.5 * (lo + hi)

    def spring_energy_j(self, tau_nm: float) -> float:
        """Stored elastic energy at elastic torque tau: V = tau·w(tau) - integral_0^tau w dtau."""
        a = abs(tau_nm)
        cf, k = self._cf, self._kf0
        tl = self.linear_above_nm
        if a <= tl:
            comp_f = (a * math.atan(cf * a) - math.log1p((cf * a) ** 2) / (2.0 * cf)) / (cf * k)
        else:
            comp_f = (tl * math.atan(cf * tl) - math.log1p((cf * tl) ** 2) / (2.0 * cf)) / (cf * k)
            comp_f += self._ulin * (a - tl) + 0.5 * (a - tl) ** 2 / self._klin
        g_over_cw = 1.0 / self._cw_over_g
        comp_w = (a - g_over_cw * (1.0 - math.exp(-a / g_over_cw))) * self._kw_term
        return a * self.torsion_of_torque(a) - comp_f - comp_w

    def gear_torques(
        self,
        theta_m_rad: float,
        dtheta_m_rad_s: float,
        q_rad: float,
        dq_rad_s: float,
        *,
        commit: bool = True,
    ) -> tuple[float, float, float, float]:
        """(tau_el, tau_gear = tau_el + damping, rotor load (motor side), link drive) in Nm.

        rotor load = tau_gear·(1/gamma - de/dtheta_m) opposes the motor; link drive =
        tau_gear·(1 + de/dq) drives the link (the flexspline output torque).
        """
        e, de_dth, de_dq = self.kinematic_error(theta_m_rad, q_rad)
        a_m = self._inv_g - de_dth
        a_q = 1.0 + de_dq
        w = theta_m_rad * self._inv_g - q_rad
        tau_el = self.torque_of_torsion(w - e, commit=commit)
        tau_gear = tau_el + self.damping_nms_per_rad * (dtheta_m_rad_s * a_m - dq_rad_s * a_q)
        return tau_el, tau_gear, tau_gear * a_m, tau_gear * a_q


class Friction:
    """Eq. 19 friction (link side) with the random truth realisation drawn once.

    Sliding: f = b·v + (f_c + f_s·exp(-f_tau·v^2) + f_q(q, theta_m))·sgn(v). Sticking is the
    plant's job: the sign-dependent magnitude becomes the force limit of a zero-velocity
    constraint on the rotor, so a joint below breakaway does not move at all.
    """

    __slots__ = (
        "_amp",
        "_enabled",
        "_fq_joint",
        "_fq_wave",
        "_next_update_s",
        "_nominal",
        "_nq",
        "_nw",
        "_offsets",
        "_omegas",
        "_phases",
        "_phq",
        "_phw",
        "_update_s",
        "b",
        "fc",
        "fs",
        "ftau",
    )

    def __init__(self, truth: FrictionTruth, rng: np.random.Generator) -> None:
        rho = truth.rho
        # Always draw the same numbers in the same order, so flags never shift a stream.
        u_off = rng.uniform(-1.0, 1.0, 4)
        periods = rng.uniform(truth.variation_period_s[0], truth.variation_period_s[1], 4)
        phases = rng.uniform(0.0, TWO_PI, 4)
        ph_fq = rng.uniform(0.0, TWO_PI, 2)
        self._enabled = truth.enabled
        self._nominal = (truth.b_f_nms_per_rad, truth.f_c_nm, truth.f_s_nm, truth.f_tau_s2_per_rad2)
        self._offsets = tuple(float(u) * truth.offset_fraction * r for u, r in zip(u_off, rho, strict=True))
        self._amp = tuple(truth.variation_fraction * r for r in rho)
        self._omegas = tuple(TWO_PI / float(p) for p in periods)
        self._phases = tuple(float(p) for p in phases)
        self._fq_wave = truth.fq_wave_amplitude_nm if truth.enabled else 0.0
        self._fq_joint = truth.fq_joint_amplitude_nm if truth.enabled else 0.0
        self._nw, self._nq = truth.fq_wave_harmonic, truth.fq_joint_harmonic
        self._phw, self._phq = float(ph_fq[0]), float(ph_fq[1])
        self._update_s = truth.variation_update_s
        self._next_update_s = 0.0
        self.b = self.fc = self.fs = self.ftau = 0.0
        self.update(0.0)

    @property
    def offsets(self) -> tuple[float, ...]:
        """Constant part of the realisation (b_f, f_c, f_s, f_tau) minus nominal."""
        return self._offsets

    def parameters_at(self, t_s: float) -> tuple[float, float, float, float]:
        """True (b_f, f_c, f_s, f_tau) at time t_s (zeros when disabled)."""
        if not self._enabled:
            return (0.0, 0.0, 0.0, 0.0)
        n, o, a, w, p = self._nominal, self._offsets, self._amp, self._omegas, self._phases
        sin = math.sin
        return (
            max(0.0, n[0] + o[0] + a[0] * sin(w[0] * t_s + p[0])),
            max(0.0, n[1] + o[1] + a[1] * sin(w[1] * t_s + p[1])),
            max(0.0, n[2] + o[2] + a[2] * sin(w[2] * t_s + p[2])),
            max(0.0, n[3] + o[3] + a[3] * sin(w[3] * t_s + p[3])),
        )

    def update(self, t_s: float) -> None:
        """Re-evaluate the slow variation (cheap enough at the update interval, not every step)."""
        self.b, self.fc, self.fs, self.ftau = self.parameters_at(t_s)
        self._next_update_s = t_s + self._update_s

    def fq_nm(self, q_rad: float, theta_m_rad: float) -> float:
        """Position-dependent Coulomb modulation f_q (wave-generator and joint harmonics)."""
        return self._fq_wave * math.cos(self._nw * theta_m_rad + self._phw) + self._fq_joint * math.cos(
            self._nq * q_rad + self._phq
        )

    def fq_coefficients(self, omega_w: float, omega_f: float) -> tuple[float, ...] | None:
        """f_q as (wc1, ws1, wc2, ws2, qc, qs) on cos/sin of (omega_w·theta_m, 2·omega_w·theta_m,
        omega_f·q), when its harmonics coincide with eq. 9's, so the hot path reuses that trig.
        None when they do not (then fq_nm is called).
        """
        aw, nw, phw = self._fq_wave, self._nw, self._phw
        aq, nq, phq = self._fq_joint, self._nq, self._phq
        wc1 = ws1 = wc2 = ws2 = 0.0
        if aw == 0.0:
            pass
        elif nw == omega_w:
            wc1, ws1 = aw * math.cos(phw), aw * math.sin(phw)
        elif nw == 2.0 * omega_w:
            wc2, ws2 = aw * math.cos(phw), aw * math.sin(phw)
        else:
            return None
        if aq == 0.0:
            qc = qs = 0.0
        elif nq == omega_f:
            qc, qs = aq * math.cos(phq), aq * math.sin(phq)
        else:
            return None
        return wc1, ws1, wc2, ws2, qc, qs

    def coulomb_nm(self, v_rad_s: float, q_rad: float, theta_m_rad: float) -> float:
        """Magnitude of the sign-dependent part at velocity v (>= 0): the stick limit at v = 0."""
        if not self._enabled:
            return 0.0
        c = self.fc + self.fs * math.exp(-self.ftau * v_rad_s * v_rad_s) + self.fq_nm(q_rad, theta_m_rad)
        return c if c > 0.0 else 0.0

    def torque_nm(self, v_rad_s: float, q_rad: float, theta_m_rad: float) -> float:
        """Eq. 19 while sliding (v != 0); 0 at v = 0 (sticking torque is set by the constraint)."""
        if v_rad_s == 0.0:
            return 0.0
        c = self.coulomb_nm(v_rad_s, q_rad, theta_m_rad)
        return self.b * v_rad_s + math.copysign(c, v_rad_s)


def _round(x: float) -> int:
    return math.floor(x + 0.5)


class MotorEncoder:
    """Incremental motor encoder (counts per motor revolution); count 0 at theta_m = 0."""

    __slots__ = ("_offset", "_scale", "resolution_rad")

    def __init__(self, truth: EncoderTruth) -> None:
        self._scale = truth.motor_counts_per_rev / TWO_PI
        self.resolution_rad = TWO_PI / truth.motor_counts_per_rev
        self._offset = truth.motor_count_offset

    def counts(self, theta_m_rad: float) -> int:
        return _round(theta_m_rad * self._scale) + self._offset


class LinkEncoder:
    """Link encoder, 2^bits counts per link revolution, with a once-per-rev eccentricity error."""

    __slots__ = ("_ecc", "_offset", "_phase", "_scale", "resolution_rad")

    def __init__(self, truth: EncoderTruth) -> None:
        self._scale = (1 << truth.link_bits) / TWO_PI
        self.resolution_rad = TWO_PI / (1 << truth.link_bits)
        self._ecc = truth.link_eccentricity_rad
        self._phase = truth.link_eccentricity_phase_rad
        self._offset = truth.link_count_offset

    def reading_rad(self, q_rad: float) -> float:
        """The angle the disc reports before quantisation (true angle + eccentricity)."""
        return q_rad + self._ecc * math.sin(q_rad + self._phase)

    def counts(self, q_rad: float) -> int:
        return _round(self.reading_rad(q_rad) * self._scale) + self._offset


class JointActuator:
    """One module's drive train between the current reference and the two plant joints.

    `forces` is the per-physics-step hot path: it returns the torque on the rotor joint
    (motor torque - gear load - viscous friction), the torque on the link joint (flexspline
    output - output-bearing viscous loss) and the rotor's Coulomb/Stribeck/brake limit that
    the plant enforces as a zero-velocity constraint (motor side). It inlines the formulas of
    CurrentLoop.step, HarmonicDrive.gear_torques and Friction.coulomb_nm (Python calls cost
    more than the arithmetic); tests check that it agrees with those models.
    """

    __slots__ = (
        "_b_bearing",
        "_brake_nm",
        "_fq",
        "_inv_g",
        "_kin",
        "brake_engaged",
        "current",
        "drive",
        "friction",
        "last_link_torque_nm",
        "last_viscous_motor_nm",
        "link_encoder",
        "motor_encoder",
        "name",
        "truth",
    )

    def __init__(
        self,
        truth: ModuleTruth,
        step_s: float,
        friction_rng: np.random.Generator,
        noise_rng: np.random.Generator,
    ) -> None:
        self.truth = truth
        self.name = truth.name
        self.current = CurrentLoop(truth.motor, step_s, noise_rng)
        self.drive = HarmonicDrive(truth.drive)
        self.friction = Friction(truth.friction, friction_rng)
        self.motor_encoder = MotorEncoder(truth.encoder)
        self.link_encoder = LinkEncoder(truth.encoder)
        self._inv_g = 1.0 / truth.drive.gear_ratio
        self._b_bearing = truth.drive.output_bearing_viscous_nms_per_rad
        self._brake_nm = truth.brake.holding_torque_nm
        ke = truth.drive.kinematic_error
        self._kin = (
            ke.omega_w,
            ke.omega_f,
            ke.a_w0 + ke.a_f0,
            ke.a_w1,
            ke.b_w1,
            ke.a_w2,
            ke.b_w2,
            ke.a_f1,
            ke.b_f1,
        )
        self._fq = self.friction.fq_coefficients(ke.omega_w, ke.omega_f)
        self.brake_engaged = True
        self.last_link_torque_nm = 0.0
        self.last_viscous_motor_nm = 0.0

    def forces(
        self,
        t_s: float,
        ref_a: float,
        theta_m: float,
        dtheta_m: float,
        q: float,
        dq: float,
    ) -> tuple[float, float, float]:
        """(rotor torque, link torque, rotor stick limit), Nm, for the coming physics step.

        The readable reference of `drive_kernel.drive_step`, which Arm runs: change both together
        (tests/test_physics.py holds them to the same floats)."""
        fr = self.friction
        if t_s >= fr._next_update_s:
            fr.update(t_s)
        # Current loop (CurrentLoop.step).
        cl = self.current
        peak = cl._peak_a
        ref = peak if ref_a > peak else (-peak if ref_a < -peak else ref_a)
        dev = cl.current_a - ref
        cl.current_a = ref + dev * cl._alpha
        motor_nm = cl.kt_nm_per_a * (ref + dev * cl._avg_gain)
        # Kinematic error, eq. 9 (HarmonicDrive.kinematic_error).
        ow, of, c0, aw1, bw1, aw2, bw2, af1, bf1 = self._kin
        x = ow * theta_m
        c1 = math.cos(x)
        s1 = math.sin(x)
        c2 = c1 * c1 - s1 * s1
        s2 = 2.0 * s1 * c1
        y = of * q
        cq = math.cos(y)
        sq = math.sin(y)
        e = c0 + aw1 * c1 + bw1 * s1 + aw2 * c2 + bw2 * s2 + af1 * cq + bf1 * sq
        inv_g = self._inv_g
        a_m = inv_g - ow * (bw1 * c1 - aw1 * s1 + 2.0 * (bw2 * c2 - aw2 * s2))
        a_q = 1.0 + of * (bf1 * cq - af1 * sq)
        # Gear (HarmonicDrive.gear_torques).
        drive = self.drive
        tau_el = drive.torque_of_torsion(theta_m * inv_g - q - e)
        tau_gear = tau_el + drive.damping_nms_per_rad * (dtheta_m * a_m - dq * a_q)
        link_torque = tau_gear * a_q - self._b_bearing * dq
        self.last_link_torque_nm = link_torque
        # Friction at the rotor, eq. 19 (Friction.coulomb_nm); v is link-equivalent.
        v = dtheta_m * inv_g
        visc = fr.b * v * inv_g
        self.last_viscous_motor_nm = visc
        if fr._enabled:
            fq = self._fq
            if fq is None:
                fqv = fr.fq_nm(q, theta_m)
            else:
                wc1, ws1, wc2, ws2, qc, qs = fq
                fqv = wc1 * c1 - ws1 * s1 + wc2 * c2 - ws2 * s2 + qc * cq - qs * sq
            coul = fr.fc + fr.fs * math.exp(-fr.ftau * v * v) + fqv
            limit = coul * inv_g if coul > 0.0 else 0.0
        else:
            limit = 0.0
        if self.brake_engaged:
            limit += self._brake_nm
        return motor_nm - tau_gear * a_m - visc, link_torque, limit
