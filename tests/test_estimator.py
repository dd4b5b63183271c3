"""Estimator against a forward model of the harmonic drive (eqs 12, 14) and encoder quantisation."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.controllers.base import PlantModel
from service.controllers.params import EstimatorParams
from service.estimator import Estimator

G = 101.0
CPR = 2000
BITS = 17
PLANT = PlantModel(gear_ratio=np.array([G, G]), rotor_inertia_kgm2=np.array([1.08e-5, 1.08e-5]))
P = EstimatorParams()
MOTOR_RAD = 2 * math.pi / CPR / G  # one motor count, seen on the link
LINK_RAD = 2 * math.pi / 2**BITS


def _estimator(**kw: Any) -> Estimator:
    return Estimator(EstimatorParams(**kw), PLANT, [CPR, CPR], [BITS, BITS])


def _torsion_rad(tau_f_nm: float, tau_w_nm: float) -> float:
    """Forward model: eq (12) flexspline + eq (14) wave generator / γ (link radians)."""
    flex = math.atan(0.089 * tau_f_nm) / (0.089 * 8.3e3)
    s = (tau_w_nm > 0) - (tau_w_nm < 0)
    wave = s * (1 - math.exp(-90.0 * abs(tau_w_nm))) / (90.0 * 1.33)
    return flex + wave / G


def _counts(q_link_rad: float, tau_f_nm: float, tau_w_nm: float) -> tuple[int, int]:
    theta_m = G * (q_link_rad + _torsion_rad(tau_f_nm, tau_w_nm))
    return math.floor(theta_m * CPR / (2 * math.pi)), math.floor(q_link_rad * 2**BITS / (2 * math.pi))


@settings(max_examples=300, deadline=None)
@given(
    tau_f=st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)),
    tau_w=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
    q_link=st.tuples(st.floats(-40.0, 40.0), st.floats(-40.0, 40.0)),
)
def test_torque_matches_forward_model_within_quantisation_bound(
    tau_f: tuple[float, float], tau_w: tuple[float, float], q_link: tuple[float, float]
) -> None:
    est = _estimator()
    c = [_counts(q, t, w) for q, t, w in zip(q_link, tau_f, tau_w, strict=True)]
    s = est.update([m for m, _ in c], [lk for _, lk in c], np.array(tau_w), 1e-3)
    err = np.abs(s.tau_fc_nm - np.array(tau_f))
    bound = est.quantisation_bound_nm(np.array(tau_f))
    assert (err <= bound).all(), (err, bound)


def test_quantisation_bound_by_hand() -> None:
    est = _estimator()
    d = MOTOR_RAD + LINK_RAD
    b0 = math.tan(0.089 * 8.3e3 * d) / 0.089
    x20 = math.atan(0.089 * 20.0) / (0.089 * 8.3e3)
    b20 = math.tan(0.089 * 8.3e3 * (x20 + d)) / 0.089 - 20.0
    assert est.quantisation_bound_nm(np.array([0.0, -20.0])).tolist() == pytest.approx([b0, b20], rel=1e-12)
    assert b0 == pytest.approx(8.3e3 * d, rel=2e-3)  # ≈ 0.66 N·m: about one stiffness × two counts
    assert b20 > b0  # stiffer at higher torque
    more = est.quantisation_bound_nm(np.array([0.0, 0.0]), extra_torsion_rad=2e-4)
    assert more[0] == pytest.approx(math.tan(0.089 * 8.3e3 * (d + 2e-4)) / 0.089, rel=1e-12)


def test_angle_from_motor_encoder_and_torsion_sign() -> None:
    est = _estimator()
    # Motor 30 counts ahead of a link at 0.5 rad: positive torsion, positive torque.
    link = round(0.5 * 2**BITS / (2 * math.pi))
    motor = round(link * LINK_RAD / MOTOR_RAD) + 30
    s = est.update([motor, -motor], [link, -link], np.zeros(2), 1e-3)
    assert s.q_rad.tolist() == pytest.approx(
        [motor * 2 * math.pi / (CPR * G), -motor * 2 * math.pi / (CPR * G)]
    )
    w = motor * MOTOR_RAD - link * LINK_RAD
    assert s.tau_fc_nm[0] == pytest.approx(math.tan(0.089 * 8.3e3 * w) / 0.089, rel=1e-9)
    assert s.tau_fc_nm[0] > 0 and s.tau_fc_nm[1] == pytest.approx(-s.tau_fc_nm[0])


def test_wave_generator_term_uses_previous_command() -> None:
    est = _estimator()
    m, lk = _counts(0.2, 0.0, 0.0)
    with_cmd = est.update([m, m], [lk, lk], np.array([0.1, -0.1]), 1e-3).tau_fc_nm
    no_cmd = est.update([m, m], [lk, lk], np.zeros(2), 1e-3).tau_fc_nm
    dw = (1 - math.exp(-9.0)) / (G * 90.0 * 1.33)  # Δθ_w/γ at |τ_w| = 0.1 N·m
    # Positive command: the wave generator took part of the torsion, less torque on the flexspline.
    assert with_cmd[0] < no_cmd[0] < with_cmd[1]
    w = m * MOTOR_RAD - lk * LINK_RAD
    assert with_cmd[0] == pytest.approx(math.tan(0.089 * 8.3e3 * (w - dw)) / 0.089, rel=1e-9)


def test_tan_argument_is_clamped() -> None:
    est = _estimator(tau_fc_max_nm=50.0)
    s = est.update([10**6, -(10**6)], [0, 0], np.zeros(2), 1e-3)  # absurd torsion (0.03 rad)
    assert np.isfinite(s.tau_fc_nm).all()
    assert s.tau_fc_nm.tolist() == pytest.approx([50.0, -50.0], rel=1e-9)


def test_unwrapped_counts_beyond_32_bits() -> None:
    est = _estimator()
    link = 3 * 2**32 + 12345  # many link revolutions after unwrapping
    motor = round(link * LINK_RAD / MOTOR_RAD)
    s = est.update([motor, motor], [link, link], np.zeros(2), 1e-3)
    assert abs(s.tau_fc_nm[0]) <= est.quantisation_bound_nm(np.zeros(2))[0]
    assert s.q_rad[0] == pytest.approx(link * LINK_RAD, abs=MOTOR_RAD)


def test_velocity_filter_on_an_exact_ramp_is_first_order() -> None:
    """7 counts per 1 ms sample: the raw difference is exact, the output the first-order step response."""
    dt, fc = 1e-3, 200.0
    est = _estimator(velocity_cutoff_hz=fc)
    alpha = 1 - math.exp(-2 * math.pi * fc * dt)
    v = 7 * MOTOR_RAD / dt
    for k in range(20):
        s = est.update([7 * k, -7 * k], [0, 0], np.zeros(2), dt)
        expected = 0.0 if k == 0 else v * (1 - (1 - alpha) ** k)  # first sample has no difference
        assert s.dq_rad_s.tolist() == pytest.approx([expected, -expected], rel=1e-12, abs=1e-15)
    est.reset()
    assert est.update([0, 0], [0, 0], np.zeros(2), dt).dq_rad_s.tolist() == [0.0, 0.0]


def _ramp_velocity(cutoff_hz: float, v_rad_s: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Filtered and raw backward-difference velocity of a floor-quantised ramp, after 0.1 s."""
    est = _estimator(velocity_cutoff_hz=cutoff_hz)
    out, raw, prev = [], [], 0
    for k in range(2000):
        m = math.floor(v_rad_s * k * dt / MOTOR_RAD)
        out.append(est.update([m, m], [0, 0], np.zeros(2), dt).dq_rad_s[0])
        raw.append((m - prev) * MOTOR_RAD / dt)
        prev = m
    return np.array(out[100:]), np.array(raw[100:])


def test_velocity_filter_on_a_quantised_ramp() -> None:
    """0.0613 rad/s (the paper's joint-1 peak) is 1.97 counts per sample: noisy raw, unbiased output."""
    dt = 1e-3
    v = (20 * math.pi / 180) * (math.pi / 18)
    filt, raw = _ramp_velocity(200.0, v, dt)
    assert abs(filt.mean() - v) < 1e-4  # the count staircase averages out
    assert np.abs(filt - v).max() < MOTOR_RAD / dt  # never a full count per sample off
    assert filt.std() < 0.8 * raw.std()  # the low-pass removes part of the count noise
    smoother, _ = _ramp_velocity(50.0, v, dt)
    assert smoother.std() < 0.6 * filt.std()


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match="motor resolutions"):
        Estimator(P, PLANT, [CPR], [BITS, BITS])
    with pytest.raises(ValueError, match="link bits"):
        Estimator(P, PLANT, [CPR, CPR], [BITS, 40])
    with pytest.raises(ValueError, match="expected 2"):
        _estimator().update([0], [0, 0], np.zeros(2), 1e-3)


def test_torsion_zero_calibration_is_subtracted_before_eq17() -> None:
    """A commissioning offset of 4 link counts on joint 1: its torque reads as if the offset were absent."""
    offset = 4 * LINK_RAD
    plain = _estimator()
    est = Estimator(EstimatorParams(torsion_zero_rad=[offset, 0.0]), PLANT, [CPR, CPR], [BITS, BITS])
    m, lk = _counts(0.1, 20.0, 0.2)
    s = est.update([m, m], [lk - 4, lk - 4], np.array([0.2, 0.2]), 1e-3)  # link reads 4 counts low
    ref = plain.update([m, m], [lk, lk], np.array([0.2, 0.2]), 1e-3)
    assert s.tau_fc_nm[0] == pytest.approx(ref.tau_fc_nm[0], abs=1e-9)
    w = m * MOTOR_RAD - lk * LINK_RAD
    assert s.tau_fc_nm[1] == pytest.approx(plain.torque_from_torsion_nm(w + offset, 0.2, 1), abs=1e-9)
    assert s.tau_fc_nm[1] > ref.tau_fc_nm[1] + 8.0  # uncalibrated: 1.9e-4 rad at 20 N·m is +8.5 N·m
    with pytest.raises(ValueError, match="torsion_zero_rad"):
        Estimator(EstimatorParams(torsion_zero_rad=[offset]), PLANT, [CPR, CPR], [BITS, BITS])
