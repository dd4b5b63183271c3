"""Run a calibration plan on a loop (any clock, any bus) and turn its samples into results.

The loop is the daemon's own (`build_loop`): the same estimator, limits, watchdogs and fault
handling as `mrm-hil run`, so a calibration stops exactly as a run would (zero current, DISABLE)
on any fault, and nothing is identified from a motion that did not finish.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.calibration.identify import (
    F64,
    FrictionFit,
    SpeedPoint,
    fit_sweeps,
    points_by_pose,
    speed_points,
    torque_through_gear_nm,
    zero_and_stiffness,
)
from service.calibration.plan import CalibrationPlan, Pass
from service.config import MrmConfig
from service.loop import ControlLoop, RobotState
from service.recording import RecordingSink
from service.sample import CycleSample

HOMING_WINDOW_RAD = math.radians(1.0)
ZERO_ROUNDS = 8
ZERO_SETTLED_RAD = 0.1e-6
# Above this load at the homing pose a zero found from one load is mostly the stiffness model's
# error there (10 % of k_f0 at 2.5 N·m is 30 µrad), and the experiment ran worse with it (joint 1
# at 9.3 N·m: tracking +38 %): the overlay keeps the configured zero unless k_f0 was identified too.
ZERO_MAX_LOAD_NM = 2.5
# pd's velocity feedback for the motions (PdParams.damping_per_cycle). Swept on the emulated arm
# (link N·m·s/rad = g × 110): at 0 both joints stick-slip 20-50 % of the time at 0.035-0.15 rad/s
# (joint 1: b_f -100 %, f_τ +155 %); 0.27 still 11 % on joint 1; 0.35 neither joint; 0.44 joint 2
# again (13-25 %: the loop rings) and 0.55 worse.
CALIBRATION_DAMPING_PER_CYCLE = 0.35


class CalibrationAborted(RuntimeError):
    """The motion did not finish (a fault, a stop): nothing is identified from it."""


@dataclass(frozen=True, slots=True)
class JointResult:
    joint: int  # index in the config's modules
    node: int
    name: str
    points: list[SpeedPoint]
    friction: FrictionFit
    torsion_zero_rad: float
    torsion_zero_sd_rad: float
    torsion_zero_used_rad: float
    homing_torque_nm: float  # what the gear carried at the homing pose (τ̂ + residual), speed sweep
    k_f0_nm_per_rad: float | None  # the flexspline's stiffness from several loads; None: not identified
    loads_nm: tuple[float, ...] = ()  # the torques at the homing pose the zero was fitted over

    @property
    def zero_trusted(self) -> bool:
        """Whether the zero is the gear's, not a stiffness error at one load (ZERO_MAX_LOAD_NM)."""
        return self.k_f0_nm_per_rad is not None or abs(self.homing_torque_nm) <= ZERO_MAX_LOAD_NM


def limits_rad(cfg: MrmConfig) -> list[tuple[float, float]]:
    """Each configured joint's (min, max) angle [rad]."""
    return [(math.radians(m.q_min_deg), math.radians(m.q_max_deg)) for m in cfg.modules]


def plan_for(
    cfg: MrmConfig,
    joints: Sequence[int],
    speeds_rad_s: Sequence[float],
    load_poses_rad: Sequence[float] = (0.0,),
    sweeps: int = 1,
) -> CalibrationPlan:
    return CalibrationPlan(
        len(cfg.modules),
        joints,
        limits_rad(cfg),
        speeds_rad_s=speeds_rad_s,
        load_poses_rad=load_poses_rad,
        sweeps=sweeps,
    )


def start_plan(loop: ControlLoop, plan: CalibrationPlan) -> None:
    """The plan as the loop's trajectory, enabling at the next cycle (EnableRefused in FAULT)."""
    loop.trajectory = plan
    loop.request_enable()


def follow_plan(
    loop: ControlLoop,
    plan: CalibrationPlan,
    sink: RecordingSink,
    on_cycle: Callable[[CycleSample], None] | None = None,
) -> None:
    """Follow the plan to its end, disable; CalibrationAborted if it did not get there."""
    warmup_s = loop.settings.enable_warmup_cycles * loop.period_s
    blend: list[float] = []  # the enable blend's duration, read at the first enabled cycle

    def each(sample: CycleSample) -> None:
        if loop.state is RobotState.FAULT:  # the motion is over: no point holding a faulted arm
            loop.stop()
        if sample.enabled and not blend:
            blend.append(loop.core.approach.duration_s if loop.core.approach is not None else 0.0)
            if blend[0] > plan.settle_s:  # still blending into the first passes: they would lie
                loop.stop()
        if on_cycle is not None:
            on_cycle(sample)

    loop.run(warmup_s + plan.duration_s + 2 * loop.period_s, each)
    if blend and blend[0] > plan.settle_s:
        loop.disable("calibration refused")
        raise CalibrationAborted(
            f"the arm started {blend[0]:.1f} s of blending away from the homing pose (at most "
            f"{plan.settle_s:.1f} s): bring it within about 20° of q = 0 first"
        )
    state, cause = loop.state, loop.fault_cause
    loop.disable("calibration done")
    if state is not RobotState.ENABLED:
        raise CalibrationAborted(f"the robot left ENABLED ({state.value}: {cause or 'stopped'})")
    t = sink.trace()["t_s"]
    if len(t) == 0 or t[-1] < plan.duration_s - 0.01:
        got = t[-1] if len(t) else 0.0
        raise CalibrationAborted(f"the motion stopped at {got:.2f} s of {plan.duration_s:.2f} s")


def _points_at(
    cfg: MrmConfig,
    tr: Mapping[str, F64],
    tau_w_used: F64,
    j: int,
    passes: Sequence[Pass],
    zero_used_rad: float,
    zero_rad: float,
) -> tuple[list[SpeedPoint], tuple[float, float, float | None]]:
    """Joint j's speed points with its torques re-read for torsion zero `zero_rad`, and the zero
    (with its 1-σ and k_f0) those points give."""
    m, est = cfg.modules[j], cfg.estimator
    tau = torque_through_gear_nm(
        tr["tau_est_nm"][:, j],
        tau_w_used[:, j],
        m.gear_ratio,
        est.k_f0_nm_per_rad,
        est.c_f_per_nm,
        est.k_w0_nm_per_rad,
        est.c_w_per_nm,
        zero_shift_rad=zero_rad - zero_used_rad,
    )
    y = m.gear_ratio * m.torque_constant_nm_per_a * tr["current_cmd_a"][:, j] - tau
    points = speed_points(
        passes, tr["t_s"], tr["q_rad"][:, j], y, tau, homing_rad=HOMING_WINDOW_RAD, gear_ratio=m.gear_ratio
    )
    return points, zero_and_stiffness(points, zero_rad, est.k_f0_nm_per_rad, est.c_f_per_nm)


def identify(
    cfg: MrmConfig, plan: CalibrationPlan, sink: RecordingSink, joints: Sequence[int]
) -> list[JointResult]:
    """Per joint: friction at each speed, the eq (19) fit, the torsion zero and the stiffness."""
    tr = sink.trace()
    tau_cmd = tr["tau_cmd_nm"]
    # each estimate used the torque committed one cycle before (CycleCore.step's tau_prev); the
    # first enabled cycle's, the zero of the disabled one before it
    tau_w_used = np.vstack([np.zeros_like(tau_cmd[:1]), tau_cmd[:-1]])
    est = cfg.estimator
    zeros = est.torsion_zeros_rad(len(cfg.modules))
    out = []
    for j in joints:
        m = cfg.modules[j]
        passes = [p for p in plan.passes if p.joint == j]

        # One reading's zero assumes the torque error is linear in the zero error, which holds only
        # near the truth (the flexspline law, and the wave generator's share of the torsion moves
        # with the torque): re-read the torques at the zero found until it is the zero they give,
        # by secant steps on (zero given − zero read at).
        read_at = zeros[j]
        points, (zero, zero_sd, k_f0) = _points_at(cfg, tr, tau_w_used, j, passes, zeros[j], read_at)
        prev: tuple[float, float] | None = None
        for _ in range(ZERO_ROUNDS):
            gap = zero - read_at
            if k_f0 is not None or abs(gap) < ZERO_SETTLED_RAD:
                break
            if prev is None or gap == prev[1]:
                nxt = zero
            else:
                nxt = read_at - gap * (read_at - prev[0]) / (gap - prev[1])
            prev = (read_at, gap)
            read_at = nxt
            points, (zero, zero_sd, k_f0) = _points_at(cfg, tr, tau_w_used, j, passes, zeros[j], read_at)
        sweep = [p for p in points if p.pose == 0]  # friction: the speed sweep at the homing pose
        fit = fit_sweeps(sweep)
        loads = tuple(
            round(float(np.mean([p.tau_nm for p in ps])), 2) for ps in points_by_pose(points).values()
        )
        homing = float(np.nanmean([p.tau_nm + p.residual_nm for p in sweep]))  # τ̂ corrected: the true load
        out.append(JointResult(j, m.node, m.name, sweep, fit, zero, zero_sd, zeros[j], homing, k_f0, loads))
    return out
