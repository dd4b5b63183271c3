"""Controller laws against hand-computed values (eqs 30, 34-37, 44-47 as resolved in model-decisions).

Expected values are written out with explicit arithmetic so a wrong sign, a missing 1/γ or a
swapped boundary layer in the implementation shows up as a number that differs.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service.controllers import NAMES, PARAMS, Controller, make_controller
from service.controllers.base import (
    JointStates,
    PlantModel,
    Reference,
    friction_regressor,
    gaussian_features,
    sat,
    sgn,
)
from service.controllers.params import (
    FrictionNominal,
    PdParams,
    RbfRobustParams,
    RobustParams,
)
from service.controllers.pd import PdController
from service.controllers.rbf_robust import RbfRobustController
from service.controllers.robust import RobustController

ROOT = Path(__file__).resolve().parents[1]
G = 101.0
IM = 1.08e-5  # 108 g·cm²
M = IM * G
PLANT = PlantModel(gear_ratio=np.array([G, G]), rotor_inertia_kgm2=np.array([IM, IM]))

# Joint 1: slightly ahead, slower than desired, inside the u_u boundary layer.
Q, DQ, TAU = 0.001, 0.04, 5.0
QD, DQD, DDQD = 0.0, 0.05, 0.1
E = 0.001
DE = -0.01
R = DE + 100.0 * E  # 0.09 rad/s < ε
A = DDQD - 2.0 * 100.0 * DE - 100.0**2 * E  # 0.1 + 2 − 10 = −7.9


def _state(q: float, dq: float, tau: float) -> JointStates:
    """Joint 2 mirrors joint 1, so every law must return the negated torque for it."""
    return JointStates(q_rad=np.array([q, -q]), dq_rad_s=np.array([dq, -dq]), tau_fc_nm=np.array([tau, -tau]))


def _ref(q: float, dq: float, ddq: float) -> Reference:
    return Reference(q_rad=np.array([q, -q]), dq_rad_s=np.array([dq, -dq]), ddq_rad_s2=np.array([ddq, -ddq]))


STATE = _state(Q, DQ, TAU)
REF = _ref(QD, DQD, DDQD)

# Hand-computed pieces at v = q̇_d = 0.05 rad/s.
EXP = math.exp(-80.0 * 0.05**2)  # e^{−f̂_τ v²} = e^{−0.2}
Y = (0.05, 1.0, EXP, -4.0 * 0.05**2 * EXP)
F_NOM = 1.2 * 0.05 + (3.0 + 4.0 * EXP) * 1.0  # link N·m
PD_TORQUE = TAU / G + M * A + F_NOM / G


def _mirrored(tau: np.ndarray) -> float:
    assert tau[1] == pytest.approx(-tau[0], rel=1e-12, abs=1e-15)
    return float(tau[0])


# ---------------------------------------------------------------- helpers


def test_sgn_and_sat() -> None:
    assert (sgn(2.0), sgn(-1e-300), sgn(0.0)) == (1.0, -1.0, 0.0)
    assert (sat(3.0), sat(-3.0), sat(0.25)) == (1.0, -1.0, 0.25)


def test_friction_regressor_by_hand() -> None:
    y = friction_regressor(-0.1, 4.0, 80.0)
    ex = math.exp(-80.0 * 0.01)
    assert y == pytest.approx((-0.1, -1.0, -ex, 4.0 * 0.01 * ex))
    assert friction_regressor(0.0, 4.0, 80.0) == (0.0, 0.0, 0.0, -0.0)


def test_gaussian_features_by_hand() -> None:
    phi = gaussian_features(0.15, (0.0, 0.1, 0.2), 0.1)
    assert phi == pytest.approx(
        [math.exp(-0.0225 / 0.02), math.exp(-0.0025 / 0.02), math.exp(-0.0025 / 0.02)]
    )


# ---------------------------------------------------------------- pd


def test_pd_by_hand() -> None:
    c = PdController(PdParams(), PLANT)
    assert _mirrored(c.step(0.0, 1e-3, STATE, REF)) == pytest.approx(PD_TORQUE, rel=1e-12)
    i = c.internals
    assert i.e_rad.tolist() == pytest.approx([E, -E])
    assert i.r_rad_s.tolist() == pytest.approx([R, -R])
    assert i.signals == {}  # no robust, adaptive or network terms to report


def test_measured_velocity_in_friction_terms() -> None:
    c = PdController(PdParams(friction_velocity="measured"), PLANT)
    f_meas = 1.2 * 0.04 + (3.0 + 4.0 * math.exp(-80.0 * 0.04**2))
    assert _mirrored(c.step(0.0, 1e-3, STATE, REF)) == pytest.approx(TAU / G + M * A + f_meas / G, rel=1e-12)


def test_lambda_305_is_accepted_and_used() -> None:
    c = PdController(PdParams(lambda_=305.0), PLANT)
    a = DDQD - 2.0 * 305.0 * DE - 305.0**2 * E
    assert _mirrored(c.step(0.0, 1e-3, STATE, REF)) == pytest.approx(TAU / G + M * a + F_NOM / G, rel=1e-12)


def test_pd_damping_removes_its_share_of_the_speed_error_per_cycle() -> None:
    """g = 0.35 adds −g·M·ė/dt: at dt 2 ms half the torque of dt 1 ms, and 0 by default."""
    for dt in (1e-3, 2e-3):
        c = PdController(PdParams(damping_per_cycle=0.35), PLANT)
        extra = -0.35 * M * DE / dt
        got = _mirrored(c.step(0.0, dt, STATE, REF))
        assert got == pytest.approx(PD_TORQUE + extra, rel=1e-12)
    assert PdParams().damping_per_cycle == 0.0  # the paper's PD unless asked
    with pytest.raises(ValidationError):
        PdParams(damping_per_cycle=1.0)  # a whole cycle's worth overshoots: the loop rings


# ---------------------------------------------------------------- rbf_robust


def _rbf_terms_first_step() -> tuple[float, float]:
    """u_u and Y u_pv/γ at the first sample (all adaptive states zero)."""
    u_u = -(0.3 / G) * (R / 0.1)  # |r| < ε: linear part of the boundary layer
    rho = (0.045, 0.072, 0.085, 55.0)
    zeta = [y * R for y in Y]
    # ζ/φ = [0.45, 9, 7.37, −0.074]: entries 1 and 4 inside the layer, 2 and 3 saturated.
    sats = [zeta[0] / 0.01, 1.0, 1.0, zeta[3] / 0.01]
    assert abs(sats[0]) < 1 and abs(sats[3]) < 1 and zeta[1] / 0.01 > 1 and zeta[2] / 0.01 > 1
    y_upv = sum(y * -r * s for y, r, s in zip(Y, rho, sats, strict=True))
    return u_u, y_upv / G


COMPILED = [pytest.param(False, id="python"), pytest.param(True, id="compiled")]


@pytest.mark.parametrize("compiled", COMPILED)
def test_rbf_first_step_by_hand(compiled: bool) -> None:
    c = RbfRobustController(RbfRobustParams(), PLANT, compiled=compiled)
    u_u, y_upv = _rbf_terms_first_step()
    assert _mirrored(c.step(0.0, 1e-3, STATE, REF)) == pytest.approx(PD_TORQUE + u_u + y_upv, rel=1e-12)
    i = c.internals
    assert i.signals["u_robust_nm"][0] == pytest.approx(u_u + y_upv, rel=1e-12)
    assert i.signals["u_adaptive_nm"][0] == 0.0 and i.signals["u_nn_nm"][0] == 0.0


@pytest.mark.parametrize("compiled", COMPILED)
def test_rbf_second_step_adds_adaptation_and_networks_by_hand(compiled: bool) -> None:
    dt = 1e-3
    c = RbfRobustController(RbfRobustParams(), PLANT, compiled=compiled)
    c.step(0.0, dt, STATE, REF)
    tau2 = _mirrored(c.step(dt, dt, STATE, REF))
    u_pc = [-100.0 * y * R * dt for y in Y]  # one Euler step of −k Yᵀ r
    y_upc = sum(y * u for y, u in zip(Y, u_pc, strict=True)) / G
    phi_z = [math.exp(-((R - cz) ** 2) / (2 * 0.1**2)) for cz in (0.0, 0.1, 0.2, 0.3, 0.4)]
    cd = [math.radians(x) for x in (-20.0, -10.0, 0.0, 10.0, 20.0)]
    phi_d = [math.exp(-((Q - x) ** 2) / (2 * math.radians(10.0) ** 2)) for x in cd]
    w_z = [-0.05 * p * R * dt for p in phi_z]  # Ŵ̇ = −ηΦr (leakage acts on zero weights)
    w_d = [-0.05 * p * R * dt for p in phi_d]
    nn = sum(w * p for w, p in zip(w_z, phi_z, strict=True)) + sum(
        w * p for w, p in zip(w_d, phi_d, strict=True)
    )
    u_u, y_upv = _rbf_terms_first_step()
    assert tau2 == pytest.approx(PD_TORQUE + u_u + y_upv + y_upc + nn, rel=1e-12)
    i = c.internals
    assert i.signals["u_adaptive_nm"][0] == pytest.approx(y_upc, rel=1e-12)
    assert i.signals["u_nn_nm"][0] == pytest.approx(nn, rel=1e-12)
    # Internals show the weights after this step's update: one more Euler step with leakage.
    w_z3 = [w * (1 - 0.05 * dt) - 0.05 * p * R * dt for w, p in zip(w_z, phi_z, strict=True)]
    assert i.signals["w_z"][0].tolist() == pytest.approx(w_z3, rel=1e-12)
    assert i.signals["w_z"][1].tolist() == pytest.approx([-w for w in w_z3], rel=1e-12)
    assert c.u_pc[0].tolist() == pytest.approx([2 * u for u in u_pc], rel=1e-12)


def test_rbf_outside_boundary_layer_switches_at_rho_f() -> None:
    c = RbfRobustController(RbfRobustParams(nodes=5, eta_nm_per_rad=0.0), PLANT)
    ahead = _state(0.05, DQD, 0.0)  # r = 5 rad/s ≫ ε, and |ζ_4| = 5·|Y_4| = 0.041 > φ
    base = PdController(PdParams(), PLANT).step(0.0, 1e-3, ahead, REF)
    tau = c.step(0.0, 1e-3, ahead, REF)
    # Every ζ_n is outside φ: Y u_pv = −Σ ρ_F,n |Y_n| sgn r.
    y_upv = -(0.045 * abs(Y[0]) + 0.072 * abs(Y[1]) + 0.085 * abs(Y[2]) + 55.0 * abs(Y[3]))
    assert tau[0] - base[0] == pytest.approx(-0.3 / G + y_upv / G, rel=1e-12)


_joint = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.tuples(*[st.tuples(_joint, _joint)] * 6), min_size=1, max_size=40),
    dt_s=st.sampled_from([1e-3, 2e-3, 0.0, -1e-3]),
    velocity=st.sampled_from(["measured", "desired"]),
    nodes=st.integers(1, 7),
    eta=st.sampled_from([0.05, 50.0]),
)
def test_rbf_compiled_step_is_the_python_step_bit_for_bit(
    steps: list[tuple[tuple[float, float], ...]],
    dt_s: float,
    velocity: Literal["measured", "desired"],
    nodes: int,
    eta: float,
) -> None:
    """Every output, internal signal and adaptive state, after each step of a random run (a large η
    and wild states drive u_pc onto its floors and the weights far from zero)."""
    params = RbfRobustParams(friction_velocity=velocity, nodes=nodes, eta_nm_per_rad=eta)
    python = RbfRobustController(params, PLANT, compiled=False)
    compiled = RbfRobustController(params, PLANT, compiled=True)
    assert compiled.compiled and not python.compiled
    for k, (q, dq, tau, qd, dqd, ddqd) in enumerate(steps):
        state = JointStates(np.array(q), np.array(dq), np.array(tau))
        ref = Reference(np.array(qd), np.array(dqd), np.array(ddqd))
        a, b = python.step(k * 1e-3, dt_s, state, ref), compiled.step(k * 1e-3, dt_s, state, ref)
        assert a.tobytes() == b.tobytes()
        ia, ib = python.internals, compiled.internals
        assert ia.e_rad.tobytes() == ib.e_rad.tobytes() and ia.r_rad_s.tobytes() == ib.r_rad_s.tobytes()
        assert ia.signals.keys() == ib.signals.keys()
        for name in ia.signals:
            assert ia.signals[name].tobytes() == ib.signals[name].tobytes(), name
        assert python.u_pc.tobytes() == compiled.u_pc.tobytes()


def test_rbf_internals_are_copies_the_next_step_does_not_change() -> None:
    c = RbfRobustController(RbfRobustParams(), PLANT, compiled=True)
    c.step(0.0, 1e-3, STATE, REF)
    before = {k: v.copy() for k, v in c.internals.signals.items()}
    kept = c.internals
    c.step(1e-3, 1e-3, _state(0.01, 0.2, 1.0), REF)
    for name, values in before.items():
        assert kept.signals[name].tobytes() == values.tobytes(), name
    assert c.internals.signals["w_z"].tobytes() != before["w_z"].tobytes()


def test_rbf_reset_forgets_everything() -> None:
    c = RbfRobustController(RbfRobustParams(), PLANT)
    first = c.step(0.0, 1e-3, STATE, REF).copy()
    for k in range(50):
        c.step(k * 1e-3, 1e-3, STATE, REF)
    c.reset()
    assert c.step(0.0, 1e-3, STATE, REF).tolist() == first.tolist()
    assert not c.internals.signals["u_nn_nm"].any() and not c.internals.signals["u_adaptive_nm"].any()


def test_projection_keeps_friction_admissible() -> None:
    """Drive u_pc hard both ways: F̂ + u_pc never leaves b_f, f_c, f_s ≥ 0, f_τ ≥ floor > 0."""
    fn = FrictionNominal()
    floor_tau = 1.0
    nominal = np.array([fn.b_f_nms_per_rad, fn.f_c_nm, fn.f_s_nm, fn.f_tau_s2_per_rad2])
    for sign in (1.0, -1.0):
        c = RbfRobustController(RbfRobustParams(f_tau_min_s2_per_rad2=floor_tau), PLANT)
        # Moving forward (Y_0..2 > 0, Y_3 < 0) with a large error of either sign.
        state = _state(sign * 0.1, DQD, 0.0)
        for k in range(2000):
            c.step(k * 1e-2, 1e-2, state, REF)
            est = nominal + c.u_pc[0]
            assert (est[:3] >= 0.0).all() and est[3] >= floor_tau
        est = nominal + c.u_pc[0]
        if sign > 0:  # joint ahead: friction estimates fall onto the floors
            assert est[:3].tolist() == [0.0, 0.0, 0.0]
        else:  # joint behind: Y_3 < 0 drives f_τ down to its floor
            assert est[3] == pytest.approx(floor_tau)
            assert (est[:3] > nominal[:3]).all()


def test_leakage_bounds_weights_and_pure_law_drifts() -> None:
    dt, steps = 1e-2, 20000  # 200 s at constant r
    phi_max = 1.0
    bound = 0.05 * phi_max * abs(R) / 0.05
    leaky = RbfRobustController(RbfRobustParams(sigma_per_s=0.05), PLANT)
    pure = RbfRobustController(RbfRobustParams(sigma_per_s=0.0, k_adapt=0.0), PLANT)
    for k in range(steps):
        leaky.step(k * dt, dt, STATE, REF)
        pure.step(k * dt, dt, STATE, REF)
    w_leaky = np.concatenate([leaky.internals.signals["w_z"], leaky.internals.signals["w_d"]])
    assert np.abs(w_leaky).max() <= bound
    # Euler steady state w* = −ηΦr/σ, reached to e^{−σT} = e^{−10}.
    phi_z = np.exp(-((R - np.linspace(0.0, 0.4, 5)) ** 2) / (2 * 0.1**2))
    assert leaky.internals.signals["w_z"][0] == pytest.approx(-0.05 * phi_z * R / 0.05, rel=1e-4)
    # Without leakage the weights integrate for ever: −ηΦr·T, past the leaky bound.
    assert pure.internals.signals["w_z"][0] == pytest.approx(-0.05 * phi_z * R * steps * dt, rel=1e-9)
    assert np.abs(pure.internals.signals["w_z"]).max() > bound


# ---------------------------------------------------------------- robust


def _robust_first_step(gain: float, rho_f: float = 0.3) -> float:
    c = RobustController(RobustParams(bound_gain=gain, rho_f_nm=rho_f), PLANT)
    return _mirrored(c.step(0.0, 1e-3, STATE, REF))


def test_robust_gain_zero_is_plain_sign_switching() -> None:
    # r > 0 (0.09, inside what would be the boundary layer): full hard switching anyway.
    y_upv = -(0.045 * abs(Y[0]) + 0.072 * abs(Y[1]) + 0.085 * abs(Y[2]) + 55.0 * abs(Y[3]))
    expected = PD_TORQUE - 0.3 / G + y_upv / G
    assert _robust_first_step(0.0) == pytest.approx(expected, rel=1e-12)
    assert _robust_first_step(0.0, rho_f=1.7) == pytest.approx(expected - 1.4 / G, rel=1e-12)


def test_robust_bound_gain_adds_switching_on_table_bounds() -> None:
    bounds = 3.0 + 2.5 + 10.0 + 12.0
    for g in (0.5, 1.0, 2.0):
        assert _robust_first_step(g) - _robust_first_step(0.0) == pytest.approx(-g * bounds / G, rel=1e-9)


def test_robust_switching_is_hard_and_zero_at_zero_r() -> None:
    c = RobustController(RobustParams(bound_gain=1.0), PLANT)
    pd = PdController(PdParams(), PLANT)
    tiny = _state(QD + 1e-12, DQD, 0.0)  # r = 1e-10 rad/s: still the full switching gain
    switching = (0.3 + 27.5) / G
    assert c.step(0.0, 1e-3, tiny, REF)[0] - pd.step(0.0, 1e-3, tiny, REF)[0] < -switching
    exact = _state(QD, DQD, 0.0)  # r = 0: sgn 0 = 0, nothing switches
    c.reset()
    assert c.step(0.0, 1e-3, exact, REF)[0] == pytest.approx(pd.step(0.0, 1e-3, exact, REF)[0], rel=1e-12)
    assert c.internals.signals["u_robust_nm"][0] == 0.0


def test_robust_adapts_u_pc_like_eq_36() -> None:
    dt = 1e-3
    c = RobustController(RobustParams(bound_gain=0.0), PLANT)
    c.step(0.0, dt, STATE, REF)
    assert c.u_pc[0].tolist() == pytest.approx([-100.0 * y * R * dt for y in Y], rel=1e-12)
    c.step(dt, dt, STATE, REF)
    y_upc = sum(y * -100.0 * y * R * dt for y in Y) / G
    assert c.internals.signals["u_adaptive_nm"][0] == pytest.approx(y_upc, rel=1e-12)


# ---------------------------------------------------------------- all laws


@pytest.mark.parametrize("name", NAMES)
def test_joint_ahead_lowers_torque(name: str) -> None:
    """Sign check: q > q_d (same velocities) must give less torque than on track."""
    on_track = _state(QD, DQD, 2.0)
    ahead = _state(QD + 0.002, DQD, 2.0)
    a = make_controller(name, None, PLANT).step(0.0, 1e-3, ahead, REF)
    b = make_controller(name, None, PLANT).step(0.0, 1e-3, on_track, REF)
    assert a[0] < b[0] and a[1] > b[1]  # joint 2 is mirrored: "ahead" there means below


@pytest.mark.parametrize("name", ["rbf_robust", "robust"])
def test_learning_pushes_torque_down_when_ahead(name: str) -> None:
    c = make_controller(name, None, PLANT)
    ahead = _state(QD + 0.0005, DQD, 0.0)
    for k in range(200):
        c.step(k * 1e-3, 1e-3, ahead, REF)
    i = c.internals
    assert i.signals["u_adaptive_nm"][0] < 0.0
    if name == "rbf_robust":
        assert i.signals["u_nn_nm"][0] < 0.0


def test_registry_and_factory() -> None:
    assert set(NAMES) == {"rbf_robust", "robust", "pd"}
    for name in NAMES:
        c: Controller = make_controller(name, PARAMS[name](), PLANT)
        assert c.name == name
    with pytest.raises(ValueError, match="unknown controller 'lqr'"):
        make_controller("lqr", None, PLANT)
    with pytest.raises(TypeError, match="RobustParams"):
        make_controller("robust", RbfRobustParams(), PLANT)
    with pytest.raises(ValueError, match="rotor inertias"):
        make_controller("pd", None, PlantModel(np.array([G, G]), np.array([IM])))


# ---------------------------------------------------------------- params


def test_param_defaults_are_table_1_as_resolved() -> None:
    p = RbfRobustParams()
    assert p.lambda_ == 100.0 and p.friction_velocity == "desired"
    assert (
        p.friction.b_f_nms_per_rad,
        p.friction.f_c_nm,
        p.friction.f_s_nm,
        p.friction.f_tau_s2_per_rad2,
    ) == (
        1.2,
        3.0,
        4.0,
        80.0,
    )
    rf = p.rho_friction
    assert (rf.b_f_nms_per_rad, rf.f_c_nm, rf.f_s_nm, rf.f_tau_s2_per_rad2) == (0.045, 0.072, 0.085, 55.0)
    assert (p.k_adapt, p.eta_nm_per_rad, p.phi_zeta, p.epsilon_rad_s, p.sigma_per_s, p.rho_f_nm) == (
        100.0,
        0.05,
        0.01,
        0.1,
        0.05,
        0.3,
    )
    r = RobustParams()
    assert (r.rho_u_nm, r.rho_v_nm, r.rho_dh_nm, r.rho_ds_nm, r.bound_gain) == (3.0, 2.5, 10.0, 12.0, 1.0)


def test_params_reject_unknown_and_out_of_range() -> None:
    assert RbfRobustParams.model_validate({"lambda_": 305, "sigma_per_s": 0}).lambda_ == 305.0
    with pytest.raises(ValidationError, match="lamda"):
        RbfRobustParams.model_validate({"lamda": 305})
    with pytest.raises(ValidationError, match="epsilon_rad_s"):
        RbfRobustParams.model_validate({"epsilon_rad_s": 0.0})
    with pytest.raises(ValidationError, match="f_tau_s2_per_rad2"):
        PdParams.model_validate({"friction": {"f_tau_s2_per_rad2": 0.0}})
    with pytest.raises(ValidationError, match="friction_velocity"):
        PdParams.model_validate({"friction_velocity": "estimated"})
    with pytest.raises(ValidationError, match="bound_gain"):
        RobustParams.model_validate({"bound_gain": -1})


@pytest.mark.parametrize("name", ["rbf_robust", "robust"])
def test_non_positive_period_does_not_adapt(name: str) -> None:
    c = make_controller(name, None, PLANT)
    first = c.step(0.0, 0.0, STATE, REF).tolist()
    assert c.step(0.0, -1e-3, STATE, REF).tolist() == first
    assert not any(
        c.internals.signals[k].any() for k in ("u_adaptive_nm", "u_nn_nm") if k in c.internals.signals
    )


def test_every_registered_law_has_its_config_section_and_nothing_else() -> None:
    from service.config import ControllerSection

    section = ControllerSection()
    assert set(section.model_dump()) - {"name"} == set(NAMES)
    for name in NAMES:
        assert type(section.params(name)) is PARAMS[name]


def test_an_unregistered_controller_name_is_a_config_error() -> None:
    from drivers.tomlconf import ConfigError
    from service.config import load_config

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    with pytest.raises(ConfigError, match="choose one of rbf_robust, robust, pd"):
        load_config(root / "config" / "mrm2.toml", ['controller.name="pid"'])


@pytest.mark.parametrize("name", list(NAMES))
def test_each_law_reports_exactly_the_signals_it_declares(name: str) -> None:
    """What telemetry, recordings and the dashboard lay out (SIGNALS) is what the law fills."""
    from service.controllers import SPECS

    c = make_controller(name, None, PLANT)
    c.step(0.0, 1e-3, STATE, REF)
    spec = SPECS[name]
    got = c.internals.signals
    assert list(got) == [s.name for s in spec.signals]
    for s in spec.signals:
        assert got[s.name].ndim == (2 if s.per_node else 1) and got[s.name].shape[0] == PLANT.joints
        assert np.all(np.isfinite(got[s.name]))


def _fresh_python(code: str) -> list[str]:
    """Lines `code` prints in an interpreter of its own (what it imports is its own business)."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_without_numba_the_law_runs_its_python_step() -> None:
    """The daemon needs only numpy: where numba is not installed the law is the Python step, and
    asking for the compiled one says what to install."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from service.controllers.base import PlantModel\n"
        "from service.controllers.params import RbfRobustParams\n"
        "from service.controllers.rbf_robust import RbfRobustController\n"
        "plant = PlantModel(np.array([101.0]), np.array([1e-5]))\n"
        "print(RbfRobustController.compiled_where_possible(RbfRobustParams(), plant).compiled)\n"
        "try:\n"
        "    RbfRobustController(RbfRobustParams(), plant, compiled=True)\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    first, second = _fresh_python(code)
    assert first == "False" and "numba" in second and ".[sim]" in second


def test_the_daemon_runs_the_python_step_and_never_loads_numba() -> None:
    """The compiled step is the simulations' (service/harness): the real-time daemon would load
    numba and LLVM for 1 % of a CPU and lock them into memory with the rest of its pages."""
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from service.config import load_config\n"
        "import service.cli.run\n"
        "from service.daemon import build_core, make_configured_controller, signal_shapes\n"
        "cfg = load_config(Path('config/mrm2.toml'))\n"
        "signal_shapes(cfg)\n"
        "build_core(cfg)\n"
        "print(make_configured_controller(cfg, 'rbf_robust').compiled, 'numba' in sys.modules)\n"
    )
    assert _fresh_python(code) == ["False False"]


def test_a_simulation_runs_the_compiled_step_with_one_specialisation() -> None:
    """A second numba specialisation (a read-only or strided array, an int period) would be
    compiled in the middle of a run, costing the cycle about a second: one is all a run needs."""
    pytest.importorskip("numba")
    pytest.importorskip("pybullet")
    from service.config import load_config
    from service.controllers import rbf_kernel
    from service.harness.lockstep import Sim

    cfg = load_config(ROOT / "config" / "mrm2.toml")
    with Sim(cfg, controller="rbf_robust") as sim:
        law = sim.loop.core.controller
        assert isinstance(law, RbfRobustController) and law.compiled
        before = list(rbf_kernel.rbf_step.signatures)  # the warm-up's (other tests may add theirs)
        sim.run(0.3)
    assert rbf_kernel.rbf_step.signatures == before


def test_rbf_compiled_step_refuses_a_state_of_another_joint_count() -> None:
    c = RbfRobustController(RbfRobustParams(), PLANT, compiled=True)
    one = np.zeros(1)
    with pytest.raises(ValueError, match="one entry per joint"):
        c.step(0.0, 1e-3, JointStates(one, one, one), REF)
