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
) -> list[SpeedPoint]:
    """Pair each speed's forward and backward pass of one joint (t_s, q_rad, y_nm: its samples)."""
    by_speed: dict[tuple[int, int], dict[int, Pass]] = {}
    for p in passes:
        by_speed.setdefault((p.pose, p.speed_index), {})[p.direction] = p
    out = []
    for pose, k in sorted(by_speed):
        pair = by_speed[(pose, k)]
        if set(pair) != {1, -1}:
            continue
        binned: dict[int, dict[int, list[float]]] = {1: {}, -1: {}}
        speeds = []
        loads = []
        for direction, p in pair.items():
            sel = (t_s >= p.t0_s + trim_s) & (t_s <= p.t1_s - trim_s)
            if sel.sum() < 10:
                raise ValueError(
                    f"speed {k}: only {int(sel.sum())} samples in a pass (a fault, or too short)"
                )
            tq, qq = t_s[sel], q_rad[sel]
            speeds.append(abs(float(np.polyfit(tq, qq, 1)[0])))
            if tau_nm is not None and (np.abs(qq) <= homing_rad).any():
                loads.append(float(np.mean(tau_nm[sel][np.abs(qq) <= homing_rad])))
            for b, yv in zip(np.floor(qq / bin_rad).astype(int), y_nm[sel], strict=True):
                binned[direction].setdefault(int(b), []).append(float(yv))
        common = sorted(set(binned[1]) & set(binned[-1]))
        if not common:
            raise ValueError(f"speed {k}: the two passes share no position")
        fwd = np.array([np.mean(binned[1][b]) for b in common])
        bwd = np.array([np.mean(binned[-1][b]) for b in common])
        centres = (np.array(common) + 0.5) * bin_rad
        near = np.abs(centres) <= homing_rad
        half_diff = 0.5 * (fwd - bwd)
        half_sum = 0.5 * (fwd + bwd)
        out.append(
            SpeedPoint(
                speed_rad_s=float(np.mean(speeds)),
                friction_nm=float(np.mean(half_diff)),
                friction_sd_nm=float(np.std(half_diff)),
                residual_nm=float(np.mean(half_sum[near])) if near.any() else math.nan,
                residual_positions=int(near.sum()),
                pose=pose,
                tau_nm=float(np.mean(loads)) if loads else math.nan,
            )
        )
    return out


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
    tau = tau_hat + np.array([np.mean([p.residual_nm for p in ps]) for ps in by_pose.values()])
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
    sd = float(np.std(r) / math.sqrt(len(r))) / k if len(r) > 1 else math.inf
    return zero_used_rad - float(np.mean(r)) / k, sd
