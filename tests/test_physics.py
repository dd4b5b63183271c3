"""Physics validation of the emulator (issue #3): each check against a closed form or an
independent computation, never against the model's own output alone."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import wrap_count
from drivers.tomlconf import ConfigError
from drivers.unwrap import Unwrapper
from virtual_bus.actuator import (
    CurrentLoop,
    Friction,
    HarmonicDrive,
    JointActuator,
    LinkEncoder,
    MotorEncoder,
)
from virtual_bus.arm import Arm
from virtual_bus.drive_kernel import DriveTrains, drive_step
from virtual_bus.truth import DEFAULT_TRUTH_PATH, ArmTruth, load_truth, merge_truth, truth_from_dict

G = 9.81
GAMMA = 101.0
KT = 0.321
TWO_PI = 2.0 * math.pi
LINK_COUNT_RAD = TWO_PI / 2**17
MOTOR_COUNT_RAD = TWO_PI / 2000

# model-decisions.md: link 1 = 0.30 m, 1.0 kg tube + 1.2 kg joint-2 module at its tip;
# link 2 = 0.25 m, 0.6 kg + 0.5 kg payload at its tip. Uniform tubes: COM at mid-length.
GRAVITY_TORQUE_NM = (
    G * (1.0 * 0.15 + 1.2 * 0.30 + 0.6 * (0.30 + 0.125) + 0.5 * (0.30 + 0.25)),
    G * (0.6 * 0.125 + 0.5 * 0.25),
)
LOSSLESS = {
    "friction": {"enabled": False},
    "drive": {"structural_damping_nms_per_rad": 0.0, "output_bearing_viscous_nms_per_rad": 0.0},
}


@pytest.fixture
def make_arm() -> Iterator[Callable[..., Arm]]:
    arms: list[Arm] = []

    def make(overrides: dict[str, object] | None = None, seed: int = 1) -> Arm:
        arm = Arm(merge_truth(ArmTruth(), overrides or {}), seed=seed)
        arms.append(arm)
        return arm

    yield make
    for arm in arms:
        arm.close()


def run(arm: Arm, currents: list[float], duration_s: float, period_s: float = 1e-3) -> None:
    for _ in range(round(duration_s / period_s)):
        arm.advance(currents, period_s)


def eq9(ke: dict[str, float], theta_m: float, q: float) -> float:
    """Kinematic error, typed from the paper's eq. 9 (independent of actuator.py)."""
    x = ke["omega_w"] * theta_m
    return (
        ke["a_w0"]
        + ke["a_w1"] * math.cos(x)
        + ke["b_w1"] * math.sin(x)
        + ke["a_w2"] * math.cos(2 * x)
        + ke["b_w2"] * math.sin(2 * x)
        + ke["a_f0"]
        + ke["a_f1"] * math.cos(ke["omega_f"] * q)
        + ke["b_f1"] * math.sin(ke["omega_f"] * q)
    )


def eq12_14(tau: float, kf0: float = 8.3e3, cf: float = 0.089, kw0: float = 1.33, cw: float = 90.0) -> float:
    """Elastic torsion (link side) at link torque tau: eq. 12 + eq. 14 (tau_w = tau/gamma)/gamma."""
    tw = tau / GAMMA
    wave = math.copysign(1.0 - math.exp(-cw * abs(tw)), tw) / (cw * kw0)
    return math.atan(cf * tau) / (cf * kf0) + wave / GAMMA


def eq19(params: tuple[float, float, float, float], v: float, fq: float = 0.0) -> float:
    b, fc, fs, ftau = params
    return b * v + (fc + fs * math.exp(-ftau * v * v) + fq) * math.copysign(1.0, v)


# ---------------------------------------------------------------- configuration
def test_shipped_toml_mirrors_the_defaults() -> None:
    shipped = load_truth(DEFAULT_TRUTH_PATH)
    assert merge_truth(shipped, {"physics": {"urdf": "urdf/mrm2.urdf"}}) == ArmTruth()
    k1, k2 = (m.drive.kinematic_error for m in shipped.modules)
    assert k1 != k2  # joint 2's gear has its own kinematic error


def test_truth_rejects_unknown_keys_and_out_of_range_values() -> None:
    with pytest.raises(ConfigError, match=r"physics\.stepp_s"):
        truth_from_dict({"physics": {"stepp_s": 1e-4}})
    with pytest.raises(ConfigError, match=r"physics\.step_s"):
        truth_from_dict({"physics": {"step_s": 0.01}})
    with pytest.raises(ConfigError, match="peak_current_a"):
        merge_truth(ArmTruth(), {"modules": {0: {"motor": {"peak_current_a": -1.0}}}})


# ---------------------------------------------------------------- harmonic drive
@settings(max_examples=300, deadline=None)
@given(tau=st.floats(-150.0, 150.0), start=st.floats(-150.0, 150.0))
def test_newton_inverts_the_compliance_law_from_any_warm_start(tau: float, start: float) -> None:
    drive = HarmonicDrive(ArmTruth().modules[0].drive)
    drive.torque_of_torsion(drive.torsion_of_torque(start))  # arbitrary warm start
    got = drive.torque_of_torsion(drive.torsion_of_torque(tau))
    assert got == pytest.approx(tau, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("tau", [-48.0, -10.2, -2.0, -0.05, 0.0, 0.01, 0.3, 2.0, 10.2, 30.0, 59.0])
def test_compliance_is_eqs_12_and_14(tau: float) -> None:
    drive = HarmonicDrive(ArmTruth().modules[0].drive)
    assert drive.torsion_of_torque(tau) == pytest.approx(eq12_14(tau), rel=1e-12, abs=1e-18)


def test_gear_is_power_consistent_and_spring_energy_is_its_potential() -> None:
    """Rotor power in - link power out = d(spring energy)/dt + damping loss (massless gear)."""
    rng = np.random.default_rng(7)
    drive = HarmonicDrive(ArmTruth().modules[1].drive)
    d = 4.0
    for _ in range(50):
        th, q = rng.uniform(-300, 300), rng.uniform(-3, 3)
        th = GAMMA * q + rng.uniform(-0.2, 0.2)  # torsion within the gear's range
        dth, dq = rng.uniform(-300, 300), rng.uniform(-3, 3)
        tau_el, tau_gear, rotor_load, link_drive = drive.gear_torques(th, dth, q, dq)
        h = 1e-7

        def v_at(s: float, th: float = th, q: float = q, dth: float = dth, dq: float = dq) -> float:
            e, _, _ = drive.kinematic_error(th + dth * s, q + dq * s)
            tau = drive.torque_of_torsion((th + dth * s) / GAMMA - (q + dq * s) - e, commit=False)
            return drive.spring_energy_j(tau)

        def w_at(s: float, th: float = th, q: float = q, dth: float = dth, dq: float = dq) -> float:
            e, _, _ = drive.kinematic_error(th + dth * s, q + dq * s)
            return (th + dth * s) / GAMMA - (q + dq * s) - e

        wdot = (w_at(h) - w_at(-h)) / (2 * h)
        vdot = (v_at(h) - v_at(-h)) / (2 * h)
        assert tau_gear == pytest.approx(tau_el + d * wdot, rel=1e-6, abs=1e-9)
        power_in_minus_out = rotor_load * dth - link_drive * dq
        assert power_in_minus_out == pytest.approx(vdot + d * wdot * wdot, rel=1e-5, abs=1e-7)


def test_hot_path_agrees_with_the_separate_models() -> None:
    truth = ArmTruth().modules[0]

    def mk(seed: int) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(seed))

    act = JointActuator(truth, 2.5e-4, mk(1), mk(2))
    loop, drive, fric = (
        CurrentLoop(truth.motor, 2.5e-4, mk(2)),
        HarmonicDrive(truth.drive),
        Friction(truth.friction, mk(1)),
    )
    rng = np.random.default_rng(3)
    for k in range(200):
        q = rng.uniform(-2, 2)
        th, dth, dq, ref = (
            GAMMA * q + rng.uniform(-0.1, 0.1),
            rng.uniform(-200, 200),
            rng.uniform(-2, 2),
            rng.uniform(-2, 2),
        )
        act.brake_engaged = bool(k % 2)
        rotor, link, limit = act.forces(0.0, ref, th, dth, q, dq)
        i_avg = loop.step(ref)
        _, _, rotor_load, link_drive = drive.gear_torques(th, dth, q, dq)
        v = dth / GAMMA
        assert rotor == pytest.approx(KT * i_avg - rotor_load - fric.b * v / GAMMA, rel=1e-9, abs=1e-12)
        assert link == pytest.approx(link_drive - 0.02 * dq, rel=1e-9, abs=1e-12)
        expected_limit = fric.coulomb_nm(v, q, th) / GAMMA + (0.6 if k % 2 else 0.0)
        assert limit == pytest.approx(expected_limit, rel=1e-9)


def test_the_kernel_is_compiled_and_shares_the_models_newton_constants() -> None:
    """Without numba the bit-identity test would compare the Python fallback with itself."""
    from virtual_bus import actuator, drive_kernel

    assert hasattr(drive_step, "py_func"), "drive_step is not a numba dispatcher"
    assert (drive_kernel._NEWTON_LINEAR_RAD, drive_kernel._NEWTON_MAX_IT) == (
        actuator._NEWTON_LINEAR_RAD,
        actuator._NEWTON_MAX_IT,
    )


def test_warm_up_loads_the_signature_an_arm_calls_with() -> None:
    """The fork server's warm-up is useless if an Arm's first step needs another signature."""
    import subprocess
    import sys

    code = (
        "from virtual_bus import drive_kernel as k\n"
        "from virtual_bus.arm import Arm\n"
        "from virtual_bus.truth import DEFAULT_TRUTH_PATH, load_truth\n"
        "k.warm_up()\n"
        "warmed = list(k.drive_step.signatures)\n"
        "with Arm(load_truth(DEFAULT_TRUTH_PATH), seed=1) as arm:\n"
        "    arm.advance([0.1] * arm.n_joints, 0.002)\n"
        "print(len(warmed), len(k.drive_step.signatures))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.split() == ["1", "1"], out.stdout + out.stderr


def test_arm_advance_is_the_python_models_step_by_step() -> None:
    """Arm.advance (kernel) against the loop it replaced, over ragged durations and brake changes."""
    truth = load_truth(DEFAULT_TRUTH_PATH)
    arm, ref = Arm(truth, seed=7), Arm(truth, seed=7)
    rng = np.random.default_rng(11)
    dt = ref.step_s
    states, k, debt = ref.plant.states(), 0, 0.0
    for call in range(150):
        brakes = [bool(call % 40 < 5), bool(call % 55 < 3)]
        arm.set_brakes(brakes)
        ref.set_brakes(brakes)
        refs = rng.uniform(-1.5, 1.5, 2).tolist()
        duration = float(rng.choice([0.0, 1e-4, 2.5e-4, 1e-3, 1.7e-3]))
        arm.advance(refs, duration)
        debt += duration  # the old loop: whole steps, the remainder carried over
        n = int(debt / dt + 1e-6)
        debt -= n * dt
        for _ in range(n):
            torques, limits = [], []
            for j, act in enumerate(ref.actuators):
                rotor, link = states[2 * j], states[2 * j + 1]
                rt, lt, lim = act.forces(k * dt, refs[j], rotor[0], rotor[1], link[0], link[1])
                torques += [rt, lt]
                limits.append(lim)
            states = ref.plant.step(torques, limits)
            k += 1
        assert arm.plant.states() == states, f"call {call}"
    for a, b in zip(arm.actuators, ref.actuators, strict=True):
        assert (a.current.current_a, a.drive._u, a.last_viscous_motor_nm) == (
            b.current.current_a,
            b.drive._u,
            b.last_viscous_motor_nm,
        )


@pytest.mark.parametrize(
    "friction",
    [
        {},  # f_q on eq 9's first wave harmonic: the coefficient path
        {"fq_wave_harmonic": 4.0},  # on eq 9's second wave harmonic (2 ω_w): its c2/s2 terms
        {"fq_wave_harmonic": 3.3, "fq_joint_harmonic": 1.7},  # harmonics of its own: the cos path
        {"enabled": False},
    ],
    ids=["fq-on-eq9", "fq-on-eq9-2nd", "fq-own", "friction-off"],
)
def test_compiled_drive_step_is_bit_identical_to_the_python_models(friction: dict[str, object]) -> None:
    """The kernel Arm runs must give exactly the floats of JointActuator.forces, state included."""
    base = ArmTruth().modules[0]
    truth = base.model_copy(update={"friction": base.friction.model_copy(update=friction)})

    def mk(seed: int) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(seed))

    ref = [JointActuator(truth, 2.5e-4, mk(1), mk(2)), JointActuator(truth, 2.5e-4, mk(3), mk(4))]
    twin = [JointActuator(truth, 2.5e-4, mk(1), mk(2)), JointActuator(truth, 2.5e-4, mk(3), mk(4))]
    kernel = DriveTrains(twin)
    rng = np.random.default_rng(5)
    t = 0.0
    for k in range(300):
        refs = rng.uniform(-30, 30, 2).tolist()  # beyond the peak current too: the clamp
        x = []
        for _ in range(2):
            q = rng.uniform(-2, 2)
            # torsions to ±5 mrad: beyond the flexspline's linear limit (1.9 mrad at 60 N·m) as well
            x += [GAMMA * q + rng.uniform(-0.5, 0.5), rng.uniform(-300, 300), q, rng.uniform(-3, 3)]
        for a, b in zip(ref, twin, strict=True):
            a.brake_engaged = b.brake_engaged = bool(k % 3 == 0)
        expected = [ref[j].forces(t, refs[j], *x[4 * j : 4 * j + 4]) for j in range(2)]
        kernel.load(refs)
        if t >= kernel.next_update_s:
            kernel.update_friction(t)
        drive_step(kernel.params, kernel.state, kernel.refs_a, np.array(x), kernel.torques, kernel.limits)
        kernel.store()
        got = [(kernel.torques[2 * j], kernel.torques[2 * j + 1], kernel.limits[j]) for j in range(2)]
        assert got == expected, f"step {k}"
        for a, b in zip(ref, twin, strict=True):
            assert (b.current.current_a, b.drive._u, b.drive._u_prev) == (
                a.current.current_a,
                a.drive._u,
                a.drive._u_prev,
            )
            assert (b.last_link_torque_nm, b.last_viscous_motor_nm) == (
                a.last_link_torque_nm,
                a.last_viscous_motor_nm,
            )
        t += 0.0037  # the friction's slow variation is due every third step or so (every 10 ms)


# ---------------------------------------------------------------- friction
def test_friction_realisation_stays_within_rho_and_matches_eq19() -> None:
    truth = ArmTruth().modules[0].friction
    rho = truth.rho
    nominal = (1.2, 3.0, 4.0, 80.0)
    for seed in range(5):
        fr = Friction(truth, np.random.Generator(np.random.PCG64(seed)))
        assert all(abs(o) <= 0.6 * r for o, r in zip(fr.offsets, rho, strict=True))
        for t in np.linspace(0.0, 120.0, 25):
            p = fr.parameters_at(float(t))
            assert all(abs(x - n) <= r * (1 + 1e-12) for x, n, r in zip(p, nominal, rho, strict=True))
        fr.update(0.0)
        p0 = fr.parameters_at(0.0)
        for v in (-3.0, -0.5, -0.1, -0.02, -1e-3, 1e-3, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 3.0):
            q, th = 0.3, 17.0
            fq = fr.fq_nm(q, th)
            assert abs(fq) <= 0.14 + 1e-12
            assert fr.torque_nm(v, q, th) == pytest.approx(eq19(p0, v, fq), rel=1e-12)
    # Stribeck: breakaway above Coulomb, and the curve dips before viscous takes over.
    assert fr.torque_nm(1e-4, 0, 0) - fr.fq_nm(0, 0) > fr.torque_nm(0.3, 0, 0) - fr.fq_nm(0, 0)


def test_friction_torque_vs_velocity_in_the_plant_matches_eq19(make_arm: Callable[..., Arm]) -> None:
    """No gravity, joint 2 braked, constant current: at steady sliding the rotor's momentum
    balance gives friction = gamma·kt·i - (output-bearing loss), which must equal eq. 19."""
    arm = make_arm(
        {
            "physics": {"gravity_m_s2": 0.0},
            "modules": {
                "all": {
                    "friction": {
                        "variation_fraction": 0.0,
                        "fq_wave_amplitude_nm": 0.0,
                        "fq_joint_amplitude_nm": 0.0,
                    }
                }
            },
        },
        seed=5,
    )
    arm.set_brakes([False, True])
    params = arm.actuators[0].friction.parameters_at(0.0)
    for v_goal in (0.35, 0.8, 2.0):
        current = (eq19(params, v_goal) + 0.02 * v_goal) / (GAMMA * KT)
        run(arm, [0.3, 0.0], 0.15)  # break away
        run(arm, [current, 0.0], 2.5)
        q0, t0 = arm.truth().q_rad[0], arm.t_s
        run(arm, [current, 0.0], 0.5)
        state = arm.truth()
        v = (state.q_rad[0] - q0) / (state.t_s - t0)
        measured = GAMMA * KT * current - 0.02 * v
        assert v > 0.25
        assert measured == pytest.approx(eq19(params, v), abs=0.01)
        assert state.friction_nm[0] == pytest.approx(eq19(params, v), abs=0.05)


def test_stick_slip_below_breakaway_no_motion(make_arm: Callable[..., Arm]) -> None:
    arm = make_arm(seed=11)
    run(arm, [0.0, 0.0], 2.5)  # settle on the brakes
    hold = [GRAVITY_TORQUE_NM[j] / (GAMMA * KT) for j in range(2)]
    # Breakaway (link side) >= f_c + f_s - rho_c - rho_s - max|f_q|: an independent lower bound.
    margin_a = 0.8 * (3.0 + 4.0 - 0.072 - 0.085 - 0.14) / (GAMMA * KT)
    arm.set_brakes([False, False])
    before = arm.encoder_counts()
    for sign in (1.0, -1.0):
        run(arm, [hold[0] + sign * margin_a, hold[1] - sign * margin_a], 0.5)
        assert arm.encoder_counts() == before
        assert arm.truth().dtheta_m_rad_s == [0.0, 0.0]
    # Above the upper bound of breakaway it slips.
    upper_a = 1.2 * (3.0 + 4.0 + 0.072 + 0.085 + 0.14) / (GAMMA * KT)
    run(arm, [hold[0] + upper_a, hold[1]], 0.2)
    assert arm.truth().q_rad[0] > 0.01


def test_brakes_hold_the_disabled_arm_and_it_falls_without_them(make_arm: Callable[..., Arm]) -> None:
    arm = make_arm()
    run(arm, [0.0, 0.0], 1.0)
    assert all(abs(x) < 2e-3 for x in arm.truth().q_rad)  # static deflection only
    arm.set_brakes([False, True])
    run(arm, [0.0, 0.0], 0.3)
    assert arm.truth().q_rad[0] < -0.1  # 10.2 Nm of gravity beats ~7 Nm of breakaway


# ---------------------------------------------------------------- statics, coupling, energy
def test_static_equilibrium_torque_and_measured_torsion(make_arm: Callable[..., Arm]) -> None:
    arm = make_arm()
    run(arm, [0.0, 0.0], 2.5)
    state = arm.truth()
    motor, link = arm.encoder_counts()
    truth = ArmTruth()
    for j in range(2):
        assert state.tau_f_nm[j] == pytest.approx(GRAVITY_TORQUE_NM[j], rel=2e-4)
        assert abs(state.dq_rad_s[j]) < 1e-5
        ke = truth.modules[j].drive.kinematic_error.model_dump()
        expected_w = eq12_14(GRAVITY_TORQUE_NM[j]) + eq9(ke, state.theta_m_rad[j], state.q_rad[j])
        measured = link[j] * LINK_COUNT_RAD - motor[j] * MOTOR_COUNT_RAD / GAMMA  # paper eq. 6
        assert abs(measured - -expected_w) <= LINK_COUNT_RAD
        assert abs(state.torsion_rad[j] - expected_w) < 1e-7  # true torsion: 0.002 counts


def test_rotor_two_rides_on_link_one_interconnection_coupling(make_arm: Callable[..., Arm]) -> None:
    """Eq. 23: Z_2 = I_m·z_m2·z_q1·q1dd, i.e. the mass-matrix entry (rotor 2, joint 1) = I_m."""
    arm = make_arm()
    m = arm.plant.mass_matrix()  # order: rotor1, link1, rotor2, link2
    im = 1.08e-5
    assert m[2][1] == pytest.approx(im, rel=1e-9)
    assert m[2][2] == pytest.approx(im, rel=1e-9)
    assert m[0][0] == pytest.approx(im, rel=1e-9)
    assert m[0][1] == m[0][2] == m[0][3] == 0.0
    assert abs(m[2][3]) < 1e-15


def test_energy_is_conserved_without_friction_and_damping(make_arm: Callable[..., Arm]) -> None:
    """Pendulum swing about the hanging pose, free rotors, kinematic error on: 10 s."""
    arm = make_arm(
        {"modules": {"all": LOSSLESS, 0: {"initial_q_rad": -math.pi / 2 + 0.3}, 1: {"initial_q_rad": 0.2}}}
    )
    arm.set_brakes([False, False])
    e_min = -G * (1.0 * 0.15 + 1.2 * 0.30 + 0.6 * 0.425 + 0.5 * 0.55)  # both links hanging down
    energies = []
    for _ in range(10_000):
        arm.advance([0.0, 0.0], 1e-3)
        energies.append(arm.total_energy_j())
    scale = energies[0] - e_min
    assert scale > 0.5
    drift = (np.mean(energies[-1000:]) - np.mean(energies[:1000])) / scale
    assert abs(drift) < 1e-3
    assert max(abs(e - energies[0]) for e in energies) / scale < 1e-2
    assert max(abs(x) for x in arm.truth().dq_rad_s) > 0.0


def test_physics_step_005_and_025_ms_agree_within_3_percent(make_arm: Callable[..., Arm]) -> None:
    """Same open-loop current profile, full model. The currents clear breakaway well (an
    amplitude within ~15 % of breakaway makes stick/slip timing ill-conditioned for any
    step: 0.1 ms then deviates from 0.05 ms as much as 0.25 ms does)."""

    def profile(t: float) -> list[float]:
        return [0.314 + 0.4 * math.sin(TWO_PI * 0.8 * t), 0.06 + 0.4 * math.sin(TWO_PI * 1.3 * t + 0.5)]

    traj = []
    for step_s in (0.05e-3, 0.25e-3):
        arm = make_arm({"physics": {"step_s": step_s}}, seed=3)
        arm.set_brakes([False, False])
        qs = []
        for k in range(2000):
            arm.advance(profile(k * 1e-3), 1e-3)
            qs.append(arm.truth().q_rad)
        traj.append(np.array(qs))
    fine, coarse = traj
    for j in range(2):
        span = fine[:, j].max() - fine[:, j].min()
        assert span > 0.3
        assert np.max(np.abs(fine[:, j] - coarse[:, j])) < 0.03 * span


# ---------------------------------------------------------------- encoders
def test_encoder_quantisation() -> None:
    enc = ArmTruth().modules[0].encoder
    motor, link = MotorEncoder(enc), LinkEncoder(enc)
    for k in (-5, 0, 1, 7, 1999, 2000, 123456):
        for frac in (-0.49, 0.0, 0.49):
            assert motor.counts((k + frac) * MOTOR_COUNT_RAD) == k
    for q in np.linspace(-3, 3, 61):
        reading = q + 2e-5 * math.sin(q + 0.7)
        assert link.reading_rad(float(q)) == pytest.approx(reading, abs=1e-15)
        assert abs(link.counts(float(q)) * LINK_COUNT_RAD - reading) <= 0.5 * LINK_COUNT_RAD + 1e-15


def test_motor_counts_cross_the_wire_wrap_and_unwrap_to_the_motion(make_arm: Callable[..., Arm]) -> None:
    """The encoder counts without bound (a firmware counter); the wire carries i24 (the twin wraps)
    and the host's Unwrapper recovers the motion across the wrap."""
    arm = make_arm({"modules": {0: {"encoder": {"motor_count_offset": -(2**23) + 50}}}})
    arm.set_brakes([False, True])  # joint 1 falls: its rotor turns backwards fast
    theta0 = arm.truth().theta_m_rad[0]
    raw = [arm.encoder_counts()[0][0]]
    fastest = 0.0
    for _ in range(300):
        arm.advance([0.0, 0.0], 1e-3)
        raw.append(arm.encoder_counts()[0][0])
        fastest = max(fastest, abs(arm.truth().dtheta_m_rad_s[0]))
    assert raw[0] == -(2**23) + 50
    wire = [wrap_count(c) for c in raw]
    assert wire[-1] > 0  # wrapped past -2^23 to the top of the i24 range
    u = Unwrapper()
    unwrapped = [u.update(c) for c in wire]
    moved = arm.truth().theta_m_rad[0] - theta0
    assert abs((unwrapped[-1] - unwrapped[0]) * MOTOR_COUNT_RAD - moved) <= MOTOR_COUNT_RAD
    assert fastest > 150.0  # pybullet's default 100 rad/s clamp is off


# ---------------------------------------------------------------- determinism, stepping
def _record(arm: Arm) -> list[object]:
    arm.set_brakes([False, False])
    log: list[object] = []
    for k in range(400):
        t = k * 1e-3
        arm.advance([0.33 + 0.3 * math.sin(TWO_PI * 2 * t), 0.1 * math.cos(TWO_PI * 3 * t)], 1e-3)
        log.append((arm.encoder_counts(), arm.truth().q_rad, arm.measured_currents_a()))
    return log


def test_same_seed_bit_identical_other_seed_other_friction(make_arm: Callable[..., Arm]) -> None:
    a, b, c = make_arm(seed=42), make_arm(seed=42), make_arm(seed=43)  # three plants, one process
    la, lb, lc = _record(a), _record(b), _record(c)
    assert la == lb
    assert la != lc
    assert a.actuators[0].friction.offsets != c.actuators[0].friction.offsets


def test_other_seed_changes_only_friction_and_noise(make_arm: Callable[..., Arm]) -> None:
    quiet = {"modules": {"all": {"friction": {"enabled": False}, "motor": {"current_sensor_noise_a": 0.0}}}}
    assert _record(make_arm(quiet, seed=1)) == _record(make_arm(quiet, seed=2))


def test_advance_integrates_whole_steps_and_carries_the_rest(make_arm: Callable[..., Arm]) -> None:
    arm = make_arm()
    for _ in range(10):
        arm.advance([0.0, 0.0], 1e-4)  # 0.4 step each
    assert arm.t_s == pytest.approx(4 * 2.5e-4)
    arm.advance([0.0, 0.0], 1e-3)
    assert arm.t_s == pytest.approx(8 * 2.5e-4)
    with pytest.raises(ValueError):
        arm.advance([0.0], 1e-3)
