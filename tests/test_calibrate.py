"""`mrm-hil calibrate`: the motion, the identification and the overlay, on the emulator.

The identification is checked against the emulator's truth (the friction its rotors feel, the
torsion zero the commissioning value was derived from), on synthetic data where the answer is
known exactly, and end to end as a user runs it: hub + emulator in wall time + the CLI.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import CLI, CONFIG, ROOT, lockstep_sim, user_chain

from service.calibration.identify import (
    SpeedPoint,
    fit_friction,
    fit_sweeps,
    speed_points,
    torque_through_gear_nm,
    torsion_zero_rad,
    zero_and_stiffness,
)
from service.calibration.plan import DEFAULT_SPEEDS_RAD_S, CalibrationPlan, Move, Pass, move, speeds_within
from service.calibration.run import (
    CALIBRATION_DAMPING_PER_CYCLE,
    CalibrationAborted,
    follow_plan,
    identify,
    plan_for,
    start_plan,
)
from service.config import load_config
from service.daemon import plant_model
from service.estimator import Estimator
from service.recording import RecordingSink

LIMITS = [(-math.radians(60), math.radians(60))] * 2
FEW_SPEEDS = (0.02, 0.05, 0.1, 0.25, 0.5)
COMMISSIONED_ZERO_RAD = (1.728e-4, 1.497e-4)  # config/mrm2.toml, derived from the emulator's truth


def eq19(v: np.ndarray, b: float, fc: float, fs: float, ft: float) -> np.ndarray:
    return np.asarray(np.sign(v) * (b * np.abs(v) + fc + fs * np.exp(-ft * v * v)), dtype=float)


@given(
    start=st.floats(-0.5, 0.5),
    length=st.floats(1e-3, 0.5),
    down=st.booleans(),
    speed=st.floats(0.01, 1.0),
    accel=st.floats(0.5, 10.0),
)
@settings(max_examples=60, deadline=None)
def test_a_move_goes_where_it_says_and_its_rates_are_its_derivatives(
    start: float, length: float, down: bool, speed: float, accel: float
) -> None:
    end = start - length if down else start + length
    m = move(start, end, speed, accel)
    assert m.speed_rad_s <= speed + 1e-12
    t = np.linspace(0.0, m.duration_s, 2001)
    q, dq, _ = np.array([m.at(x) for x in t]).T
    assert q[0] == pytest.approx(start, abs=1e-12) and q[-1] == pytest.approx(end, abs=1e-9)
    assert np.all(np.abs(dq) <= m.speed_rad_s + 1e-9)
    np.testing.assert_allclose(np.gradient(q, t), dq, atol=accel * (t[1] - t[0]) * 2 + 1e-9)
    assert m.at(m.duration_s + 1.0) == (end, 0.0, 0.0)


def test_the_plan_stays_inside_the_limits_and_holds_the_other_joints() -> None:
    plan = CalibrationPlan(2, [1], LIMITS, speeds_rad_s=FEW_SPEEDS)
    t = np.arange(0.0, plan.duration_s, 1e-3)
    q = np.array([plan.sample(x).q_rad for x in t])
    assert np.all(q[:, 0] == 0.0) and np.abs(q[:, 1]).max() < math.radians(60)
    assert [(p.speed_index, p.direction) for p in plan.passes] == [(k, d) for k in range(5) for d in (1, -1)]
    for p in plan.passes:  # cruise: constant commanded speed
        dq = np.array([plan.sample(x).dq_rad_s[1] for x in np.linspace(p.t0_s, p.t1_s, 50)])
        np.testing.assert_allclose(dq, p.direction * FEW_SPEEDS[p.speed_index], rtol=1e-9)
    with pytest.raises(ValueError, match=r"joint 2: a pass at 0\.6 rad/s needs"):
        CalibrationPlan(2, [1], [LIMITS[0], (-0.3, 0.3)], speeds_rad_s=(0.1, 0.2, 0.3, 0.4, 0.6))
    assert isinstance(plan.segments[0].move, Move)


def test_sweeps_alternate_up_and_down_and_the_default_speeds_shrink_to_the_limits() -> None:
    plan = CalibrationPlan(1, [0], LIMITS[:1], speeds_rad_s=FEW_SPEEDS, sweeps=3)
    forward = [(p.sweep, p.speed_index) for p in plan.passes if p.direction == 1]
    up, down = list(range(5)), list(range(4, -1, -1))
    assert forward == [(s, k) for s, order in enumerate((up, down, up)) for k in order]
    assert len(speed_points(plan.passes, *_cruising(plan))) == 15  # a point per speed and sweep
    with pytest.raises(ValueError, match="at least one speed sweep"):
        CalibrationPlan(1, [0], LIMITS[:1], speeds_rad_s=FEW_SPEEDS, sweeps=0)
    assert speeds_within(DEFAULT_SPEEDS_RAD_S, LIMITS) == DEFAULT_SPEEDS_RAD_S
    narrow = [(-math.radians(30), math.radians(30))] * 2  # ±25° of room: up to 0.6 rad/s
    assert speeds_within(DEFAULT_SPEEDS_RAD_S, narrow) == DEFAULT_SPEEDS_RAD_S[:-2]
    CalibrationPlan(2, [0, 1], narrow, speeds_rad_s=speeds_within(DEFAULT_SPEEDS_RAD_S, narrow))


def _cruising(plan: CalibrationPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, q, y) of joint 0 following `plan` exactly, with a friction-like y = sgn q̇."""
    t = np.arange(0.0, plan.duration_s, 1e-3)
    ref = [plan.sample(x) for x in t]
    q, dq = np.array([r.q_rad[0] for r in ref]), np.array([r.dq_rad_s[0] for r in ref])
    return t, q, np.sign(dq)


def test_a_joint_that_stick_slips_is_told_apart_from_one_that_glides() -> None:
    """Read from the angle alone (as on real modules): a pass that rests in 20 ms spells half the
    time (moving at twice the speed between) spent half its time stuck; a gliding one none,
    even at 0.02 rad/s where a motor count is 1.5 ms of motion."""
    count_rad = 2 * math.pi / 2000 / 101
    t = np.arange(0.0, 1.0, 1e-3)
    rest = (t % 0.04) < 0.02
    q_slip = np.cumsum(np.where(rest, 0.0, 2 * 0.05 * 1e-3)) - 0.025
    passes = [Pass(0, 0, 1, 0.0, 1.0), Pass(0, 0, -1, 2.0, 3.0)]
    for q_fwd, stuck in ((np.floor((0.02 * t - 0.01) / count_rad) * count_rad, False), (q_slip, True)):
        tt = np.concatenate([t, t + 2.0])
        qq = np.concatenate([q_fwd, q_fwd[::-1]])
        y = np.concatenate([np.ones_like(t), -np.ones_like(t)])
        (point,) = speed_points(passes, tt, qq, y)
        assert point.stick_slipped is stuck
        # of the 10 ms windows, those wholly inside a rest (1/4) or nearly (< 1/3 of the distance)
        assert (0.25 <= point.stuck_share <= 0.5) if stuck else point.stuck_share == 0.0


def test_sweeps_under_a_drifting_stribeck_term_are_fitted_one_by_one_and_averaged() -> None:
    """f_τ 26, 48, 70 in three sweeps (a module whose f_τ of 48 drifts by ±22): one fit over all
    the points reads the mean curve's fat tail as less viscous friction; the sweeps' own fits,
    averaged, give back every parameter."""
    v = np.array(DEFAULT_SPEEDS_RAD_S)
    points = [
        SpeedPoint(float(x), float(f), 0.0, 0.0, 0, sweep=k)
        for k, ft in enumerate((26.0, 48.0, 70.0))
        for x, f in zip(v, eq19(v, 1.2, 3.0, 4.0, ft), strict=True)
    ]
    fit = fit_sweeps(points)
    got = (fit.b_f_nms_per_rad, fit.f_c_nm, fit.f_s_nm, fit.f_tau_s2_per_rad2)
    np.testing.assert_allclose(got, (1.2, 3.0, 4.0, 48.0), rtol=0.02)
    assert fit.sd[3] == pytest.approx(22.0 / math.sqrt(3), rel=0.1)  # the drift, not the fit, is the spread
    pooled = fit_friction(
        np.array([p.speed_rad_s for p in points]), np.array([p.friction_nm for p in points])
    )
    assert pooled.b_f_nms_per_rad < 0.95 * 1.2
    first = points[: len(v)]  # one sweep: its own fit, with its own uncertainties
    assert fit_sweeps(first) == fit_friction(v, np.array([p.friction_nm for p in first]), np.zeros(len(v)))


def test_synthetic_passes_give_back_friction_and_the_zero_error() -> None:
    """y = γk_t i − τ̂ = gravity-free friction ± plus the τ̂ error of a wrong zero, k (z − z_used)."""
    plan = CalibrationPlan(1, [0], LIMITS[:1], speeds_rad_s=FEW_SPEEDS)
    t = np.arange(0.0, plan.duration_s, 1e-3)
    ref = [plan.sample(x) for x in t]
    q, dq = np.array([r.q_rad[0] for r in ref]), np.array([r.dq_rad_s[0] for r in ref])
    truth = (1.2, 3.0, 4.0, 80.0)
    k_f0, c_f, tau = 8300.0, 0.089, 2.0
    zero_true, zero_used = 1.5e-4, 0.0
    k = k_f0 * (1 + (c_f * tau) ** 2)
    y = eq19(dq, *truth) - k * (zero_true - zero_used) + 0.05 * np.sin(40 * q)  # + position ripple
    points = speed_points(plan.passes, t, q, y)
    np.testing.assert_allclose([p.speed_rad_s for p in points], FEW_SPEEDS, rtol=1e-6)
    np.testing.assert_allclose([p.friction_nm for p in points], eq19(np.array(FEW_SPEEDS), *truth), atol=0.02)
    zero, _ = torsion_zero_rad(points, zero_used, k_f0, c_f, tau)
    assert zero == pytest.approx(zero_true, abs=1e-7)


def test_a_pass_whose_speed_ripples_reads_the_friction_its_rotor_felt_on_average_in_time() -> None:
    """The joint slows where friction is high (position-dependent friction, a closed loop that
    does not hold the speed exactly): the friction is the pass's time average, not its average
    over positions, which weights the fast, low-friction stretches more."""
    kappa, v0, ripple = 60.0, 0.6, 0.3
    f0, f1 = 3.6, 0.6  # friction f(q) = f0 + f1 sin(κq), highest where the speed is lowest

    def one_pass(direction: int, t0: float) -> tuple[np.ndarray, np.ndarray]:
        q, qs, ts = -0.1 * direction, [], []
        t = t0
        while direction * q < 0.1:
            qs.append(q)
            ts.append(t)
            q += direction * v0 * (1.0 - ripple * math.sin(kappa * q)) * 1e-3
            t += 1e-3
        return np.array(ts), np.array(qs)

    tf, qf = one_pass(1, 0.0)
    tb, qb = one_pass(-1, tf[-1] + 1.0)
    t, q = np.concatenate([tf, tb]), np.concatenate([qf, qb])
    direction = np.concatenate([np.ones_like(tf), -np.ones_like(tb)])
    y = direction * (f0 + f1 * np.sin(kappa * q))
    passes = [Pass(0, 0, 1, tf[0], tf[-1]), Pass(0, 0, -1, tb[0], tb[-1])]
    (point,) = speed_points(passes, t, q, y)
    trimmed = (t >= tf[0] + 0.05) & (t <= tf[-1] - 0.05)
    felt = float(np.mean(f0 + f1 * np.sin(kappa * q[trimmed])))  # in time, over the forward pass
    assert felt - f0 > 0.05  # the time average is above the positions' one
    assert point.friction_nm == pytest.approx(felt, abs=0.01)


@pytest.mark.parametrize("phase", [0.0, 1.1, 2.6])
def test_the_zero_is_read_at_the_homing_pose_not_averaged_over_the_gears_ripple(phase: float) -> None:
    """The torsion offset ripples twice per motor turn; the zero is its value at q = 0."""
    plan = CalibrationPlan(1, [0], LIMITS[:1], speeds_rad_s=FEW_SPEEDS)
    t = np.arange(0.0, plan.duration_s, 1e-3)
    ref = [plan.sample(x) for x in t]
    q, dq = np.array([r.q_rad[0] for r in ref]), np.array([r.dq_rad_s[0] for r in ref])
    k_f0, c_f, tau, gamma = 8300.0, 0.089, 2.0, 101.0
    k = k_f0 * (1 + (c_f * tau) ** 2)
    ripple_rad = 6e-5 * np.cos(2.0 * gamma * q + phase)  # the kinematic error's wave-generator term
    zero_true = 1.0e-4 + 6e-5 * math.cos(phase)  # the offset the gear shows at the homing pose
    y = eq19(dq, 1.2, 3.0, 4.0, 80.0) - k * (1.0e-4 + ripple_rad)
    mean = torsion_zero_rad(speed_points(plan.passes, t, q, y), 0.0, k_f0, c_f, tau)[0]
    at_homing = torsion_zero_rad(speed_points(plan.passes, t, q, y, gear_ratio=gamma), 0.0, k_f0, c_f, tau)[0]
    assert at_homing == pytest.approx(zero_true, abs=5e-6)
    if abs(math.cos(phase)) > 0.5:  # the plain mean misses the ripple's value there
        assert abs(mean - zero_true) > 2e-5


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-40.0, 40.0),  # the torque the gear carries, link side
    st.floats(-0.2, 0.2),  # the motor command the online estimate used (mostly friction)
)
def test_offline_torque_drives_the_wave_generator_with_the_gears_own_torque(
    tau_true_nm: float, tau_w_used_nm: float
) -> None:
    """The live estimator's τ̂ for a torsion made with the gear's own torque, corrected offline."""
    cfg = load_config(CONFIG)
    e, gamma = cfg.estimator, cfg.modules[0].gear_ratio
    wg = 1.0 / (gamma * e.c_w_per_nm * e.k_w0_nm_per_rad)
    tau_w = tau_true_nm / gamma
    wave = math.copysign((1.0 - math.exp(-e.c_w_per_nm * abs(tau_w))) * wg, tau_w)
    torsion = math.atan(e.c_f_per_nm * tau_true_nm) / (e.c_f_per_nm * e.k_f0_nm_per_rad) + wave
    est = Estimator(e, plant_model(cfg), [2000, 2000], [17, 17])
    tau_online = est.torque_from_torsion_nm(torsion, tau_w_used_nm, 0)
    got = torque_through_gear_nm(
        np.array([tau_online]),
        np.array([tau_w_used_nm]),
        gamma,
        e.k_f0_nm_per_rad,
        e.c_f_per_nm,
        e.k_w0_nm_per_rad,
        e.c_w_per_nm,
    )
    assert got[0] == pytest.approx(tau_true_nm, abs=1e-6)


@given(
    zero=st.floats(-3e-4, 3e-4),
    k_true=st.floats(7e3, 1e4),  # within ±20 % of the model: tan stays on one branch
    loads=st.lists(st.floats(-15, 15), min_size=2, max_size=4),
)
@settings(max_examples=50, deadline=None)
def test_several_loads_separate_the_torsion_zero_from_the_stiffness(
    zero: float, k_true: float, loads: list[float]
) -> None:
    """Residuals an estimator with k_f0 8300 and zero 0 would see, at loads a newton-metre apart."""
    c_f, k_used = 0.089, 8300.0
    if max(loads) - min(loads) < 1.5:
        loads = [*loads, max(loads) + 1.5]
    points = []
    for pose, tau in enumerate(loads):
        w = zero + math.atan(c_f * tau) / (c_f * k_true)  # the torsion the gear really has
        tau_hat = math.tan(c_f * k_used * w) / c_f  # what the estimator makes of it
        points.append(SpeedPoint(0.1, 3.0, 0.0, tau - tau_hat, 3, pose, tau_hat))
    got_zero, _, got_k = zero_and_stiffness(points, 0.0, k_used, c_f)
    assert got_zero == pytest.approx(zero, abs=1e-9) and got_k == pytest.approx(k_true, rel=1e-6)
    _, _, none = zero_and_stiffness(points[:1], 0.0, k_used, c_f)
    assert none is None  # one load: the stiffness stays the config's


@given(b=st.floats(0.2, 3.0), fc=st.floats(0.5, 5.0), fs=st.floats(0.5, 5.0), ft=st.floats(20.0, 400.0))
@settings(max_examples=25, deadline=None)
def test_the_fit_recovers_eq19_from_noise_free_points(b: float, fc: float, fs: float, ft: float) -> None:
    v = np.array([0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.25, 0.4, 0.6, 1.0])
    fit = fit_friction(v, eq19(v, b, fc, fs, ft))
    got = (fit.b_f_nms_per_rad, fit.f_c_nm, fit.f_s_nm, fit.f_tau_s2_per_rad2)
    np.testing.assert_allclose(got, (b, fc, fs, ft), rtol=0.05, atol=0.05)  # the f_τ grid's step: 3.4 %
    with pytest.raises(ValueError, match="at least 5"):
        fit_friction(v[:4], eq19(v[:4], b, fc, fs, ft))


def test_on_the_emulator_friction_matches_what_its_rotors_feel_and_the_zero_is_found() -> None:
    """Lockstep: joint 2 from a wrong torsion zero (0), every speed's friction against the truth."""
    cfg = load_config(CONFIG, ["emulator.settle_s=0.3", "estimator.torsion_zero_rad=[1.728e-4, 0.0]"])
    plan = plan_for(cfg, [0, 1], FEW_SPEEDS)
    sink = RecordingSink(round(plan.duration_s / 1e-3) + 2000, 2)
    true_friction: list[list[float]] = []
    damping = f"controller.pd.damping_per_cycle={CALIBRATION_DAMPING_PER_CYCLE}"  # as calibrate runs it
    with lockstep_sim(
        "estimator.torsion_zero_rad=[1.728e-4, 0.0]", damping, controller="pd", sink=sink
    ) as sim:
        start_plan(sim.loop, plan)
        follow_plan(sim.loop, plan, sink, lambda _: true_friction.append(sim.emulator.truth().friction_nm))
    results = identify(cfg, plan, sink, [0, 1])
    trace = sink.trace(enabled_only=False)
    on = sink.enabled[: sink.n]
    t, q = trace["t_s"][on], trace["q_rad"][on]
    felt = np.array(true_friction)[: sink.n][on]
    # without the damping both joints stick-slip at 0.05 and 0.1 rad/s (20-50 % of the time)
    assert not [(r.name, p.speed_rad_s) for r in results for p in r.points if p.stick_slipped]
    j1 = results[0]
    truth_points = speed_points([p for p in plan.passes if p.joint == 0], t, q[:, 0], felt[:, 0])
    np.testing.assert_allclose(
        [p.friction_nm for p in j1.points], [p.friction_nm for p in truth_points], rtol=0.05
    )
    assert not j1.zero_trusted and j1.homing_torque_nm > 5.0  # a loaded gear: its zero is not written
    j2 = results[1]
    assert j2.zero_trusted and j2.torsion_zero_used_rad == 0.0
    assert j2.torsion_zero_rad == pytest.approx(COMMISSIONED_ZERO_RAD[1], abs=20e-6)
    for r in results:  # the fitted curve goes through its points
        v = np.array([p.speed_rad_s for p in r.points])
        np.testing.assert_allclose(r.friction(v), [p.friction_nm for p in r.points], rtol=0.1)


@pytest.mark.wall_time
def test_calibrate_as_a_user_runs_it_writes_an_overlay_that_is_a_config(tmp_path: Path) -> None:
    out, json_out = tmp_path / "cal" / "calibration.toml", tmp_path / "cal.json"
    speeds = ",".join(map(str, FEW_SPEEDS))
    # The daemon's lockstep clock over the hub, the emulator in sync time: every frame crosses the
    # real bus, and a vCPU stall of this shared machine cannot stop the motion (docs/realtime.md).
    with user_chain(tmp_path, "--time", "sync") as port:
        sets = ["--set", f"bus.port={port}", "--set", 'loop.clock="lockstep"']
        base = [*CLI, "calibrate", *sets, "--node", "2", "--out", str(out)]
        refused = subprocess.run(base, capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert refused.returncode == 2 and "--allow-motion" in refused.stderr and not out.exists()
        assert "11 speeds 0.02…1 rad/s in 4 sweeps" in refused.stderr  # the defaults, said before moving
        for bad, why in (
            (["--damping", "1"], "in [0, 1)"),
            (["--controller", "robust", "--damping", "0.2"], "pd's"),
        ):
            wrong = subprocess.run([*base, "--allow-motion", *bad], capture_output=True, text=True, cwd=ROOT)
            assert wrong.returncode == 2 and why in wrong.stderr and not out.exists(), wrong.stderr
        done = subprocess.run(
            [*base, "--allow-motion", "--speeds", speeds, "--sweeps", "1", "--json", str(json_out)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=180,
        )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "joint2 (node 2)" in done.stdout and "f_tau_s2_per_rad2" in done.stdout
    assert "damping 0.35 per cycle" in done.stdout and "stuck for part" not in done.stderr
    cfg = load_config(out)  # the overlay extends the config it was measured with
    base_cfg = load_config(CONFIG)
    assert cfg.estimator.torsion_zero_rad[0] == base_cfg.estimator.torsion_zero_rad[0]  # not calibrated
    assert cfg.estimator.torsion_zero_rad[1] == pytest.approx(COMMISSIONED_ZERO_RAD[1], abs=20e-6)
    assert cfg.controller.rbf_robust.friction != base_cfg.controller.rbf_robust.friction
    assert cfg.controller.pd.friction == cfg.controller.robust.friction == cfg.controller.rbf_robust.friction
    png = out.parent / "calibration-joint2.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (row,) = json.loads(json_out.read_text())
    assert row["node"] == 2 and len(row["points"]) == len(FEW_SPEEDS)


def test_the_default_speeds_fit_the_joint_that_moves_and_a_set_damping_is_kept(tmp_path: Path) -> None:
    """Joint 1 limited to ±20°: its own sweep drops to 0.4 rad/s, joint 2's keeps all 11 speeds;
    `--set controller.pd.damping_per_cycle` wins over the calibration default. Said before moving."""
    text = CONFIG.read_text(encoding="utf-8")
    narrow = tmp_path / "narrow.toml"
    narrow.write_text(text.replace("q_min_deg = -60.0", "q_min_deg = -20.0", 1).replace(
        "q_max_deg = 60.0", "q_max_deg = 20.0", 1), encoding="utf-8")  # fmt: skip
    cases = (
        (["--node", "1"], "8 speeds 0.02…0.4 rad/s", "damping 0.35 per cycle"),
        (["--node", "2"], "11 speeds 0.02…1 rad/s", "damping 0.35 per cycle"),
        (["--node", "2", "--set", "controller.pd.damping_per_cycle=0.2"], "11 speeds", "damping 0.2 per"),
    )
    for args, speeds, damping in cases:
        r = subprocess.run([*CLI, "calibrate", "--config", str(narrow), *args], capture_output=True,
                           text=True, cwd=ROOT, timeout=60)  # fmt: skip
        assert r.returncode == 2 and speeds in r.stderr and damping in r.stderr, r.stderr


def test_a_fault_during_the_motion_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "calibration.toml"
    with user_chain(tmp_path, "--time", "sync", "--fault", "unplug:node=2,at=3") as port:
        done = subprocess.run(
            [*CLI, "calibrate", "--set", f"bus.port={port}", "--set", 'loop.clock="lockstep"', "--node", "2",
             "--allow-motion",
             "--speeds", ",".join(map(str, FEW_SPEEDS)), "--sweeps", "1", "--out", str(out)],
            capture_output=True, text=True, cwd=ROOT, timeout=180,
        )  # fmt: skip
    assert done.returncode == 1, done.stdout + done.stderr
    assert "aborted, nothing written" in done.stderr and not out.exists()


def test_an_arm_still_blending_in_when_the_passes_start_is_refused() -> None:
    """The enable blend lasts ≥ 0.5 s once the arm is off the homing pose; a plan that starts its
    passes sooner would measure the blend, so the motion stops and nothing is identified."""
    plan = CalibrationPlan(2, [1], LIMITS, speeds_rad_s=FEW_SPEEDS, settle_s=0.2)
    sink = RecordingSink(round(plan.duration_s / 1e-3) + 2000, 2)
    with lockstep_sim(controller="pd", sink=sink) as sim:
        sim.run(0.5)  # the paper's sines take the arm a few degrees away; disabled, the brakes hold it
        sim.loop.disable("test")
        sim.loop.run_once()
        sink.n = 0
        start_plan(sim.loop, plan)
        with pytest.raises(CalibrationAborted, match=r"blending away from the homing pose"):
            follow_plan(sim.loop, plan, sink)
        assert sim.loop.state.value == "disabled" and sink.n < 1000  # stopped at once, not after 15 s


def test_the_overlay_pools_the_joints_by_their_uncertainty() -> None:
    from service.calibration.overlay import _pooled

    assert _pooled([0.0, 1.0], [1.2, 0.5]) == pytest.approx((0.0 / 1.44 + 1.0 / 0.25) / (1 / 1.44 + 1 / 0.25))
    assert _pooled([5.0, 1.0], [math.inf, 0.5]) == 1.0  # a singular fit counts for nothing
    assert _pooled([186.0, 120.0], [0.0, 14.0]) == pytest.approx(153.0)  # σ = 0 cannot be weighted
    assert _pooled([2.0, 4.0], [math.inf, math.inf]) == pytest.approx(3.0)
