"""From the recorded passes to numbers: friction per speed, the eq (19) fit, the torsion zero.

Pure functions of arrays (no bus, no loop), so they are tested on recorded data and reused by
any front end. Link side throughout: y = γ·k_t·i − τ̂ is what the motor gives beyond the torque
through the gear (N·m at the link).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.calibration.plan import Pass

F64 = NDArray[np.float64]
F_TAU_GRID_S2_PER_RAD2 = np.geomspace(1.0, 3000.0, 240)
SPREAD_FLOOR_NM = 0.1  # no point counts more than one with this spread
# Stick-slip, seen in the angle alone: a window of 10 ms in which the joint covered under a third
# of what the pass's mean speed (measured, not commanded) gives is time spent stuck (10 ms: 6
# motor counts at 0.02 rad/s, so the count's rounding cannot fake it). Smooth passes on the
# emulator: 0-1 %; stick-slipping ones 10-50 %.
STUCK_WINDOW_S = 0.01
STUCK_FRACTION_OF_SPEED = 1.0 / 3.0
STICK_SLIP_SHARE = 0.05


@dataclass(frozen=True, slots=True)
class SpeedPoint:
    """One speed's pair of passes: mean |q̇|, friction and the torque estimate's residual."""

    speed_rad_s: float
    friction_nm: float  # ½(y₊ − y₋), averaged over the positions both passes crossed
    friction_sd_nm: float  # spread of that over the positions
    residual_nm: float  # ½(y₊ + y₋) near the homing pose: τ̂'s error there
    residual_positions: int  # position bins that residual averages
    pose: int = 0  # the plan's load pose (the other joints' angle)
    tau_nm: float = math.nan  # mean τ̂ near the homing pose: the load the gear carried there
    stuck_share: float = 0.0  # share of STUCK_WINDOW_S windows of the passes spent nearly at rest
    sweep: int = 0  # the plan's repetition of the speed sweep this pair belongs to

    @property
    def stick_slipped(self) -> bool:
        """Whether the joint stuck for part of these passes: then the mean lies below eq 19."""
        return self.stuck_share > STICK_SLIP_SHARE


@dataclass(frozen=True, slots=True)
class FrictionFit:
    """Eq (19) for v > 0: f = b_f v + f_c + f_s e^{−f_τ v²}, with 1-σ uncertainties."""

    b_f_nms_per_rad: float
    f_c_nm: float
    f_s_nm: float
    f_tau_s2_per_rad2: float
    sd: tuple[float, float, float, float]
    rms_residual_nm: float

    def __call__(self, v_rad_s: F64) -> F64:
        v = np.abs(v_rad_s)
        out: F64 = np.sign(v_rad_s) * (
            self.b_f_nms_per_rad * v + self.f_c_nm + self.f_s_nm * np.exp(-self.f_tau_s2_per_rad2 * v * v)
        )
        return out


def torque_through_gear_nm(
    tau_est_nm: F64,
    tau_w_used_nm: F64,
    gear_ratio: float,
    k_f0_nm_per_rad: float,
    c_f_per_nm: float,
    k_w0_nm_per_rad: float,
    c_w_per_nm: float,
    zero_shift_rad: float = 0.0,
) -> F64:
    """τ̂ again, with eq 14's wave-generator torsion driven by the torque the gear carries (τ/γ),
    and the torsion zero moved by `zero_shift_rad` from the one the estimator used.

    WHY: online the estimator must predict the wave-generator torsion from the previous motor
    command (`tau_w_used_nm`: it has nothing better before this sample's torque is known). In a
    constant-speed pass the command is mostly friction and flips sign with the direction, while
    the gear's own torque does not: the prediction is then off by up to k_f0/(γ c_w k_w0) (0.69
    N·m on these gears) with the sign of the motion, which the half difference of the two passes
    reads as Coulomb friction (+21-23 % f_c before this). Offline the whole record is known, so
    solve τ = tan(c_f k_f0 (w − Δθ_w(τ/γ)/γ))/c_f for the torsion w the estimator saw; the fixed
    point contracts by k_f0/(γ² k_w0) < 1 per iteration.
    """
    cfk = c_f_per_nm * k_f0_nm_per_rad
    wg_rad = 1.0 / (gear_ratio * c_w_per_nm * k_w0_nm_per_rad)

    def wave_rad(tau_w_nm: F64) -> F64:
        out: F64 = np.sign(tau_w_nm) * (1.0 - np.exp(-c_w_per_nm * np.abs(tau_w_nm))) * wg_rad
        return out

    tau_est = np.asarray(tau_est_nm, dtype=float)
    torsion_rad = np.arctan(c_f_per_nm * tau_est) / cfk + wave_rad(np.asarray(tau_w_used_nm, dtype=float))
    torsion_rad -= zero_shift_rad
    rate = k_f0_nm_per_rad / (gear_ratio * gear_ratio * k_w0_nm_per_rad)
    if rate >= 1.0:
        raise ValueError(f"k_f0/(γ² k_w0) = {rate:.2f} ≥ 1: the wave-generator correction does not converge")
    tau = tau_est.copy()
    for _ in range(200):
        nxt: F64 = np.tan(cfk * (torsion_rad - wave_rad(tau / gear_ratio))) / c_f_per_nm
        if np.max(np.abs(nxt - tau), initial=0.0) < 1e-9:
            return nxt
        tau = nxt
    raise ValueError(
        "the wave-generator correction did not converge in 200 rounds (torques beyond the model?)"
    )


def speed_points(
    passes: Sequence[Pass],
    t_s: F64,
    q_rad: F64,
    y_nm: F64,
    tau_nm: F64 | None = None,
    *,
    bin_rad: float = math.radians(0.25),
    homing_rad: float = math.radians(1.0),
    trim_s: float = 0.05,
    gear_ratio: float | None = None,
) -> list[SpeedPoint]:
    """Pair each speed's forward and backward pass of one joint (t_s, q_rad, y_nm: its samples).

    With `gear_ratio`, the residual is read at the homing pose itself, not averaged over the
    window around it: `_at_homing` separates the wave generator's ripple from the offset.
    """
    by_speed: dict[tuple[int, int, int], dict[int, Pass]] = {}
    for p in passes:
        by_speed.setdefault((p.pose, p.sweep, p.speed_index), {})[p.direction] = p
    out = []
    for pose, sweep, k in sorted(by_speed):
        pair = by_speed[(pose, sweep, k)]
        if set(pair) != {1, -1}:
            continue
        binned: dict[int, dict[int, list[float]]] = {1: {}, -1: {}}
        speeds = []
        loads = []
        stuck = []
        for direction, p in pair.items():
            sel = (t_s >= p.t0_s + trim_s) & (t_s <= p.t1_s - trim_s)
            if sel.sum() < 10:
                raise ValueError(
                    f"speed {k}: only {int(sel.sum())} samples in a pass (a fault, or too short)"
                )
            tq, qq = t_s[sel], q_rad[sel]
            speeds.append(abs(float(np.polyfit(tq, qq, 1)[0])))
            stuck.append(_stuck_share(tq, qq * direction, speeds[-1]))
            if tau_nm is not None and (np.abs(qq) <= homing_rad).any():
                loads.append(float(np.mean(tau_nm[sel][np.abs(qq) <= homing_rad])))
            for b, yv in zip(np.floor(qq / bin_rad).astype(int), y_nm[sel], strict=True):
                binned[direction].setdefault(int(b), []).append(float(yv))
        common = sorted(set(binned[1]) & set(binned[-1]))
        if not common:
            raise ValueError(f"speed {k}: the two passes share no position")
        fwd = np.array([np.mean(binned[1][b]) for b in common])
        bwd = np.array([np.mean(binned[-1][b]) for b in common])
        dwell = _dwell_weights([len(binned[1][b]) for b in common], [len(binned[-1][b]) for b in common])
        centres = (np.array(common) + 0.5) * bin_rad
        near = np.abs(centres) <= homing_rad
        half_diff = 0.5 * (fwd - bwd)
        half_sum = 0.5 * (fwd + bwd)
        friction = float(np.sum(dwell * half_diff))
        out.append(
            SpeedPoint(
                speed_rad_s=float(np.mean(speeds)),
                friction_nm=friction,
                friction_sd_nm=float(np.sqrt(np.sum(dwell * (half_diff - friction) ** 2))),
                residual_nm=_at_homing(centres[near], half_sum[near], gear_ratio) if near.any() else math.nan,
                residual_positions=int(near.sum()),
                pose=pose,
                tau_nm=float(np.mean(loads)) if loads else math.nan,
                stuck_share=float(np.mean(stuck)),
                sweep=sweep,
            )
        )
    return out


def _stuck_share(t_s: F64, q_forward_rad: F64, speed_rad_s: float) -> float:
    """Share of STUCK_WINDOW_S windows in which the joint moved under a third of speed × window."""
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.0
    k = max(1, round(STUCK_WINDOW_S / dt)) if dt > 0.0 else 1
    if len(t_s) <= k or speed_rad_s <= 0.0:
        return 0.0
    rate = (q_forward_rad[k:] - q_forward_rad[:-k]) / (t_s[k:] - t_s[:-k])
    return float(np.mean(rate < STUCK_FRACTION_OF_SPEED * speed_rad_s))


def _dwell_weights(fwd_samples: Sequence[int], bwd_samples: Sequence[int]) -> F64:
    """Each position bin's share of the time the two passes spent in the common bins.

    WHY: the friction a pass feels is its time average (over a pass the motor's torque balances
    friction on average in time: ∫ J q̈ dt = J Δq̇ ≈ 0), and no closed loop holds the speed
    exactly: the joint slows where friction is high and hurries where it is low. Bins weighted
    equally weight by position, i.e. by speed, and read the slow, high-friction stretches too
    little (joint 1 at 0.6 rad/s, ±0.2 rad/s of speed ripple: 3.39 N·m against the 3.73 its
    rotor felt). The half difference is still taken bin by bin, so what the torque estimate gets
    wrong at a position cancels as before; the two passes' dwell shares are averaged so it does.
    """
    f = np.asarray(fwd_samples, dtype=float)
    b = np.asarray(bwd_samples, dtype=float)
    w: F64 = 0.5 * (f / f.sum() + b / b.sum())
    return w


WAVE_HARMONIC_PER_MOTOR_RAD = 2.0  # eq 9's ω_w: the wave generator bends the flexspline twice a turn


def _at_homing(q_rad: F64, half_sum_nm: F64, gear_ratio: float | None) -> float:
    """½(y₊ + y₋) at q = 0: offset + the kinematic error's wave-generator ripple, fitted over the window.

    WHY: the torsion offset the gear shows repeats twice per motor turn (eq 9, ±55-65 µrad on the
    emulated gears), and the ±1° window spans more than one period of it, so its plain mean is the
    offset averaged over the ripple, off the homing pose's own value by the ripple's amplitude.
    A fit c + a·cos(2γq) + b·sin(2γq) separates the two; at q = 0 it is c + a. Without the gear
    ratio, with too few bins for three coefficients or under half a period of it, the mean.
    `q_rad` is the estimator's angle, θ_m/γ from the motor encoder, so 2γq is the ripple's own
    phase 2θ_m even where the gear twists under load.
    """
    if gear_ratio is None or len(q_rad) < 5:
        return float(np.mean(half_sum_nm))
    phase = WAVE_HARMONIC_PER_MOTOR_RAD * gear_ratio * q_rad
    if np.ptp(phase) < math.pi:  # under half a ripple period: c and a are not separable
        return float(np.mean(half_sum_nm))
    a = np.column_stack([np.ones_like(phase), np.cos(phase), np.sin(phase)])
    (c, ca, _), *_ = np.linalg.lstsq(a, half_sum_nm, rcond=None)
    return float(c + ca)


def _nonnegative_lstsq(a: F64, y: F64) -> tuple[F64, float]:
    """Least squares with every coefficient ≥ 0: the best of the feasible active sets (3 columns)."""
    best: tuple[F64, float] | None = None
    cols = a.shape[1]
    for keep in itertools.chain.from_iterable(
        itertools.combinations(range(cols), r) for r in range(cols, 0, -1)
    ):
        sub = a[:, keep]
        coef, *_ = np.linalg.lstsq(sub, y, rcond=None)
        if np.any(coef < 0.0):
            continue
        full = np.zeros(cols)
        full[list(keep)] = coef
        sse = float(np.sum((a @ full - y) ** 2))
        if best is None or sse < best[1]:
            best = (full, sse)
    if best is None:
        return np.zeros(cols), float(np.sum(y * y))
    return best


def fit_friction(speed_rad_s: F64, friction_nm: F64, spread_nm: F64 | None = None) -> FrictionFit:
    """Eq (19) by a grid over f_τ with non-negative least squares for (b_f, f_c, f_s) at each.

    Weighted by 1/(spread² + floor²) when the spread over positions is given: where the joint
    stick-slips (the Stribeck slope beats the loop's damping) the friction seen varies along the
    pass and its mean lies below the curve, and those points then count less.
    Uncertainties: (b_f, f_c, f_s) from the residual variance and the design at the best f_τ;
    f_τ from where the residual sum of squares rises by one residual variance (profile).
    """
    v = np.asarray(speed_rad_s, dtype=float)
    f = np.asarray(friction_nm, dtype=float)
    if len(v) < 5:
        raise ValueError(f"{len(v)} speeds: the four-parameter fit needs at least 5")
    sd = np.zeros_like(v) if spread_nm is None else np.asarray(spread_nm, dtype=float)
    w = 1.0 / np.sqrt(sd * sd + SPREAD_FLOOR_NM**2)  # row scale: weights 1/(sd² + floor²)
    w = w / w.mean()
    results = []
    for ft in F_TAU_GRID_S2_PER_RAD2:
        a = np.column_stack([v, np.ones_like(v), np.exp(-ft * v * v)]) * w[:, None]
        coef, sse = _nonnegative_lstsq(a, f * w)
        results.append((sse, ft, coef, a))
    sse_min, ft_best, coef, a = min(results, key=lambda r: r[0])
    dof = max(len(v) - 4, 1)
    var = sse_min / dof
    try:
        cov = var * np.linalg.inv(a.T @ a)
        sd3 = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sd3 = np.full(3, math.inf)
    within = [ft for sse, ft, _, _ in results if sse <= sse_min + var]
    sd_ft = 0.5 * (max(within) - min(within))
    return FrictionFit(
        b_f_nms_per_rad=float(coef[0]),
        f_c_nm=float(coef[1]),
        f_s_nm=float(coef[2]),
        f_tau_s2_per_rad2=float(ft_best),
        sd=(float(sd3[0]), float(sd3[1]), float(sd3[2]), float(sd_ft)),
        rms_residual_nm=math.sqrt(sse_min / len(v)),
    )


def fit_sweeps(points: Sequence[SpeedPoint]) -> FrictionFit:
    """Eq (19) per sweep, then each parameter's mean over the sweeps (one sweep: its fit).

    WHY not one fit over every sweep's points: a module's friction drifts during the run, f_τ
    the most (the emulator's by ±0.4 ρ, ±22 s²/rad²), and a mean of e^{−f_τ v²} over a drifting
    f_τ is no eq 19 curve: its tail is fatter, and one fit over all points read it as viscous
    friction (a module of f_τ 48: b_f −18 % with 3 sweeps, −25 % with 4, +4 % with 1). Each
    sweep is a snapshot eq 19 fits; the drift averages out in the parameters. 1-σ: the
    sweeps' scatter (or, if larger, one fit's own) over √n; with one sweep, that fit's own.
    """
    by_sweep: dict[int, list[SpeedPoint]] = {}
    for p in points:
        by_sweep.setdefault(p.sweep, []).append(p)
    fits = [
        fit_friction(
            np.array([p.speed_rad_s for p in ps]),
            np.array([p.friction_nm for p in ps]),
            np.array([p.friction_sd_nm for p in ps]),
        )
        for _, ps in sorted(by_sweep.items())
    ]
    if not fits:
        raise ValueError("no speed sweep to fit")
    if len(fits) == 1:
        return fits[0]
    values = np.array(
        [(f.b_f_nms_per_rad, f.f_c_nm, f.f_s_nm, f.f_tau_s2_per_rad2) for f in fits], dtype=float
    )
    mean = values.mean(axis=0)
    # the scatter of a few sweeps can agree by chance (or be 0 where each clamps a parameter to
    # the same value): never below what one fit's own uncertainty says
    own = np.mean(np.array([f.sd for f in fits], dtype=float) ** 2, axis=0)
    sd = np.sqrt(np.maximum(values.var(axis=0, ddof=1), own) / len(fits))
    return FrictionFit(
        b_f_nms_per_rad=float(mean[0]),
        f_c_nm=float(mean[1]),
        f_s_nm=float(mean[2]),
        f_tau_s2_per_rad2=float(mean[3]),
        sd=(float(sd[0]), float(sd[1]), float(sd[2]), float(sd[3])),
        rms_residual_nm=float(np.sqrt(np.mean([f.rms_residual_nm**2 for f in fits]))),
    )


def points_by_pose(points: Sequence[SpeedPoint]) -> dict[int, list[SpeedPoint]]:
    """The points that crossed the homing pose, by load pose, in pose order."""
    by_pose: dict[int, list[SpeedPoint]] = {}
    for p in sorted(points, key=lambda p: p.pose):
        if math.isfinite(p.residual_nm) and math.isfinite(p.tau_nm):
            by_pose.setdefault(p.pose, []).append(p)
    return by_pose


def zero_and_stiffness(
    points: Sequence[SpeedPoint], zero_used_rad: float, k_f0_nm_per_rad: float, c_f_per_nm: float
) -> tuple[float, float, float | None]:
    """(torsion zero, its 1-σ, k_f0 or None) from the residuals at several loads (the plan's poses).

    The true torque at the homing pose is τ = τ̂ + residual (friction cancels in the half sum).
    Through the flexspline law (eq 12), atan(c_f τ)/c_f = k_f0 (w − z) with w the torsion the
    estimator saw, z_used + atan(c_f τ̂)/(c_f k_f0,used): a straight line in w whose slope is the
    gear's k_f0 and whose zero crossing is the torsion zero. One load cannot tell the two apart
    (then k_f0 is None: the configured one is kept and only the zero moves); two or more can.
    """
    by_pose = points_by_pose(points)
    if not by_pose:
        raise ValueError("no pass crossed the homing pose")
    tau_hat = np.array([np.mean([p.tau_nm for p in ps]) for ps in by_pose.values()])
    tau = tau_hat + np.array([np.median([p.residual_nm for p in ps]) for ps in by_pose.values()])
    w = zero_used_rad + np.arctan(c_f_per_nm * tau_hat) / (c_f_per_nm * k_f0_nm_per_rad)
    y = np.arctan(c_f_per_nm * tau) / c_f_per_nm
    spread = np.ptp(tau)  # the loads the gear really carried
    if len(by_pose) < 2 or spread < 1.0:  # loads too close to separate zero from stiffness
        zero, sd = torsion_zero_rad(
            list(points), zero_used_rad, k_f0_nm_per_rad, c_f_per_nm, float(tau_hat.mean())
        )
        return zero, sd, None
    a = np.column_stack([w, np.ones_like(w)])
    (k, b), *_ = np.linalg.lstsq(a, y, rcond=None)
    if not 0.5 * k_f0_nm_per_rad <= k <= 2.0 * k_f0_nm_per_rad:  # no gear is that far off its model
        zero, sd = torsion_zero_rad(
            list(points), zero_used_rad, k_f0_nm_per_rad, c_f_per_nm, float(tau.mean())
        )
        return zero, sd, None
    zero = -b / k
    sd = math.inf
    if len(w) > 2:  # the intercept's variance from the residuals, through z = −b/k
        var = float(np.sum((a @ np.array([k, b]) - y) ** 2)) / (len(w) - 2)
        sd = math.sqrt(var * float(np.linalg.inv(a.T @ a)[1, 1])) / abs(k)
    return float(zero), sd, float(k)


def torsion_zero_rad(
    points: Sequence[SpeedPoint],
    zero_used_rad: float,
    k_f0_nm_per_rad: float,
    c_f_per_nm: float,
    tau_nm: float,
) -> tuple[float, float]:
    """(torsion zero, its 1-σ) from the residuals near the homing pose.

    τ̂ = τ + k (z − z_used) with z the true zero and k = k_f0 (1 + (c_f τ)²) the flexspline's
    stiffness at the torque τ it carries there (the slope of eq 12's inverse), so the residual
    ½(y₊ + y₋) = γ k_t i − τ̂ = −k (z − z_used).
    """
    r = np.array([p.residual_nm for p in points if math.isfinite(p.residual_nm)])
    if len(r) == 0:
        raise ValueError("no pass crossed the homing pose")
    k = k_f0_nm_per_rad * (1.0 + (c_f_per_nm * tau_nm) ** 2)
    # the median: one speed whose passes cross the window off their cruise must not move the zero
    # (1.25: the median's standard error over the mean's, for normal scatter)
    sd = 1.25 * float(np.std(r) / math.sqrt(len(r))) / k if len(r) > 1 else math.inf
    return zero_used_rad - float(np.median(r)) / k, sd
