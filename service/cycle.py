"""One control cycle as a step: readout in; estimate, currents, sample and violations out.

WHY one place: the live loop and offline replay both run it, so replay cannot drift from the
loop (replay used to keep its own copy of this pipeline). What is around it differs and stays
outside: the loop's supervisor (robot state machine, module events, the bus) and replay's
reading of a traffic log. Neither touches the estimator, the controller or the limits directly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.joint_bus import CycleReadout
from drivers.protocol import SEQ_MODULO
from service.controllers.base import Controller, JointStates, Reference
from service.estimator import Estimator, sample_interval_s
from service.safety import Safety, Violation
from service.sample import CycleSample
from service.trajectory import Approach, through_approach

F64 = NDArray[np.float64]


class TrajectorySource(Protocol):
    """Anything with `sample(t_s) -> Reference` (service.trajectory)."""

    def sample(self, t_s: float) -> Reference: ...


@dataclass(frozen=True, slots=True)
class Plan:
    """What a cycle needs before its FEEDBACK: the time step, controller time and reference."""

    dt_s: float
    t_s: float
    ref: Reference
    left_out: int = 0  # a period deferred before it (after a cycle with no sample): held currents


@dataclass(slots=True)
class StepResult:
    est: JointStates | None  # this cycle's estimate, or the last one when the readout is incomplete
    tau_nm: F64  # motor-shaft torque the cycle wants sent (held when no fresh sample)
    current_a: F64
    violations: list[Violation]


class CycleCore:
    """Estimator → controller → limits, with the state that links one cycle to the next."""

    def __init__(
        self,
        controller: Controller,
        estimator: Estimator,
        trajectory: TrajectorySource,
        safety: Safety,
        *,
        torque_constant_nm_per_a: Sequence[float],
        period_s: float,
        approach_threshold_rad: float = math.inf,
        approach_speed_rad_s: float = 0.5,
    ) -> None:
        self.controller = controller
        self.estimator = estimator
        self.trajectory = trajectory
        self.safety = safety
        self.kt = np.asarray(torque_constant_nm_per_a, dtype=float)
        self.n = len(self.kt)
        self.period_s = period_s
        self.approach_threshold_rad = approach_threshold_rad
        self.approach_speed_rad_s = approach_speed_rad_s
        self.approach: Approach | None = None  # blend into the trajectory after this enable
        self.t_enabled_s = 0.0  # controller time since the last enable
        self.last_est: JointStates | None = None
        self.est_seq = -1  # SYNC seq of the FEEDBACK the estimate was last updated from
        self.prev_seq = -1  # SYNC seq of the previous cycle: periods between cycles come from it
        self.had_sample = True  # the previous cycle had counts to control from
        self.zero = np.zeros(self.n)
        self.tau_prev = self.zero.copy()
        self.current_prev = self.zero.copy()

    def on_enable(self) -> None:
        """Fresh adaptive state and controller time; blend in from where the joints are.

        The FEEDBACK counts start again too: a late streak counted while disabled (a warning
        then) must not leave its limit already told when the robot is under control."""
        self.controller.reset()
        self.safety.reset_feedback()
        self.t_enabled_s = 0.0
        self.approach = Approach.from_position(
            None if self.last_est is None else self.last_est.q_rad,
            self.trajectory.sample(0.0),
            threshold_rad=self.approach_threshold_rad,
            speed_rad_s=self.approach_speed_rad_s,
        )

    def hold_zero(self) -> None:
        """The output went to zero (disable, fault): the next estimate sees zero motor torque."""
        self.tau_prev = self.zero.copy()
        self.current_prev = self.zero.copy()

    def plan(self, seq: int, enabled: bool) -> Plan:
        """(dt, controller time, reference) of the cycle that SYNC `seq` started."""
        # a skipped period (a late cycle) advances the SYNC seq, and controller time with it
        periods = 1 if self.prev_seq < 0 else max((seq - self.prev_seq) % SEQ_MODULO, 1)
        self.prev_seq = seq
        t = self.t_enabled_s
        ref = self.trajectory.sample(t)
        if enabled:
            ref, self.approach = through_approach(self.approach, ref, t)
        # WHY from the sequence: replay must count the held period exactly as the loop did, and
        # after a cycle with no sample a gap means the loop deferred (ControlLoop._defer_if_behind)
        left_out = 1 if periods >= 2 and not self.had_sample else 0
        return Plan(periods * self.period_s, t, ref, left_out)

    def step(
        self, readout: CycleReadout, plan: Plan, enabled: bool, violations: list[Violation]
    ) -> StepResult:
        """Estimate from a readout's sample (fresh, or the previous SYNC's completed late: `delayed`);
        run the law only while enabled and nothing is wrong.

        `violations` are the supervisor's (module reports, enable confirmation); the FEEDBACK,
        encoder and limit rules are added here. Any violation means no control step.
        """
        violations += self.safety.feedback(
            readout.missing_nodes, readout.silent_nodes, readout.delayed, plan.left_out
        )
        est = self.last_est
        sample = readout.has_sample
        self.had_sample = sample
        if sample:
            motor = [c for c in readout.motor_counts if c is not None]
            link = [c for c in readout.link_counts if c is not None]
            seq = readout.sample_seq
            periods = (seq - self.est_seq) % SEQ_MODULO
            interval_s = sample_interval_s(self.period_s, first=self.est_seq < 0, periods=periods)
            violations += self.safety.encoders(motor, link, interval_s)
            est = self.estimator.update(motor, link, self.tau_prev, interval_s)
            self.last_est = est
            self.est_seq = seq
        tau, current = self.tau_prev, self.current_prev
        if enabled and sample and est is not None and not violations:
            tau = self.controller.step(plan.t_s, plan.dt_s, est, plan.ref)
            verdict = self.safety.check(est.q_rad, est.dq_rad_s, tau / self.kt)
            violations += verdict.violations
            current = verdict.current_a
            tau = current * self.kt
        return StepResult(est, tau, current, violations)

    def commit(self, result: StepResult, plan: Plan, enabled: bool) -> tuple[F64, F64]:
        """What the cycle leaves on the wire (and for the next estimate): its output while still
        enabled, else zero. Returns (tau, current)."""
        if enabled:
            self.tau_prev, self.current_prev = result.tau_nm, result.current_a
            self.t_enabled_s += plan.dt_s
            return result.tau_nm, result.current_a
        self.hold_zero()
        return self.zero, self.zero

    def sample(
        self,
        cycle: int,
        readout: CycleReadout,
        est: JointStates | None,
        ref: Reference,
        tau: F64,
        current: F64,
        enabled: bool,
    ) -> CycleSample:
        """The cycle for telemetry: fresh arrays, SI units; timing fields are the loop's to fill."""
        if est is not None:
            q, tau_est = est.q_rad.copy(), est.tau_fc_nm.copy()
        else:  # no estimate yet: NaN, which telemetry shows as a gap
            q = np.full(self.n, math.nan)
            tau_est = q.copy()
        ints = self.controller.internals
        return CycleSample(
            seq=cycle,
            t_s=self.t_enabled_s,
            q_d_rad=ref.q_rad.copy(),
            q_rad=q,
            e_rad=q - ref.q_rad,
            r_rad_s=ints.r_rad_s.copy(),
            tau_cmd_nm=np.array(tau, dtype=float),
            tau_est_nm=tau_est,
            current_cmd_a=np.array(current, dtype=float),
            period_s=0.0,
            compute_latency_s=0.0,
            deadline_missed=False,
            signals=dict(ints.signals),  # the law's arrays are fresh each step: no second copy
            missing_nodes=readout.missing_nodes,
            enabled=enabled,
        )
