"""The physical arm: the pybullet plant plus one drive train per module.

`Arm` is what a firmware twin talks to: it takes current-loop references, integrates
whole physics steps, and reports what the sensors see (`encoder_counts`,
`measured_currents_a`). `truth()` exposes what really happens, for tests and the
dashboard only (never over the wire).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from virtual_bus.actuator import JointActuator
from virtual_bus.drive_kernel import DriveTrains, drive_step
from virtual_bus.plant import JointState, Plant
from virtual_bus.truth import ArmTruth, load_truth, resolve_urdf

__all__ = ["Arm", "ArmState", "load_truth"]

_STEP_SLACK = 1e-6  # fraction of a step treated as rounding error when splitting durations


@dataclass(frozen=True)
class ArmState:
    """True state, per joint (link side unless the name says motor)."""

    t_s: float
    q_rad: list[float]
    dq_rad_s: list[float]
    theta_m_rad: list[float]  # motor angle relative to its stator (motor side)
    dtheta_m_rad_s: list[float]
    torsion_rad: list[float]  # w = theta_m/gamma - q
    tau_f_nm: list[float]  # torque the gear transmits to the link (flexspline output)
    current_a: list[float]  # winding current (applied)
    friction_nm: list[float]  # eq. 19 sign, link-side equivalent; includes the brake while engaged
    brake_engaged: list[bool]


class Arm:
    """N modules on one pybullet plant. Deterministic: `seed` fixes every random realisation."""

    def __init__(self, truth: ArmTruth, *, seed: int, urdf_path: Path | None = None) -> None:
        self._truth = truth
        self.n_joints = len(truth.modules)
        self._dt = truth.physics.step_s
        streams = np.random.SeedSequence(seed).spawn(2 * self.n_joints)
        self._acts = [
            JointActuator(
                m,
                self._dt,
                np.random.Generator(np.random.PCG64(streams[2 * i])),
                np.random.Generator(np.random.PCG64(streams[2 * i + 1])),
            )
            for i, m in enumerate(truth.modules)
        ]
        self._plant = Plant(
            urdf_path or resolve_urdf(truth),
            [(m.rotor_joint, m.joint) for m in truth.modules],
            step_s=self._dt,
            gravity_m_s2=truth.physics.gravity_m_s2,
            rotor_inertia_kg_m2=[m.motor.rotor_inertia_kg_m2 for m in truth.modules],
            solver_iterations=truth.physics.solver_iterations,
            max_joint_velocity_rad_s=truth.physics.max_joint_velocity_rad_s,
        )
        q0 = [m.initial_q_rad for m in truth.modules]
        # Index homing: theta_m/gamma = q at zero torsion; the arm then settles on its gears.
        self._plant.reset([m.drive.gear_ratio * q for m, q in zip(truth.modules, q0, strict=True)], q0)
        self._states: Sequence[JointState] = self._plant.states()
        self._steps = 0
        self._debt_s = 0.0
        self._refs = [0.0] * self.n_joints
        for a in self._acts:
            a.brake_engaged = True
        self._kernel = DriveTrains(self._acts)

    # -- inputs ----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self._steps * self._dt

    @property
    def step_s(self) -> float:
        return self._dt

    @property
    def actuators(self) -> tuple[JointActuator, ...]:
        """The per-module models (read their parameters; tests only)."""
        return tuple(self._acts)

    @property
    def plant(self) -> Plant:
        return self._plant

    def set_brakes(self, engaged: Sequence[bool]) -> None:
        """Spring-applied brakes: engaged = rotor held up to the holding torque (module not ENABLED)."""
        if len(engaged) != self.n_joints:
            raise ValueError(f"expected {self.n_joints} brake flags, got {len(engaged)}")
        for a, e in zip(self._acts, engaged, strict=True):
            a.brake_engaged = bool(e)

    def advance(self, current_ref_a: Sequence[float], duration_s: float) -> None:
        """Hold the current references for duration_s, integrating whole physics steps.

        A remainder shorter than one step is carried over to the next call, so wall-clock
        callers with ragged durations still advance by the right total.
        """
        n = self.n_joints
        if len(current_ref_a) != n:
            raise ValueError(f"expected {n} current references, got {len(current_ref_a)}")
        if duration_s < 0.0 or not math.isfinite(duration_s):
            raise ValueError(f"duration_s must be finite and >= 0, got {duration_s}")
        dt = self._dt
        self._debt_s += duration_s
        n_steps = int(self._debt_s / dt + _STEP_SLACK)
        self._debt_s -= n_steps * dt
        refs = [float(c) for c in current_ref_a]
        self._refs = refs
        if n_steps == 0:
            return
        kernel = self._kernel
        kernel.load(refs)
        params, state, refs_a, x = kernel.params, kernel.state, kernel.refs_a, kernel.x
        torques, limits = kernel.torques, kernel.limits
        step = self._plant.step
        states = self._states
        k = self._steps
        try:
            for _ in range(n_steps):
                t = k * dt
                if t >= kernel.next_update_s:
                    kernel.update_friction(t)
                i = 0
                for s in states:  # (θ_m, θ̇_m, q, q̇) per module: position and velocity of each joint
                    x[i] = s[0]
                    x[i + 1] = s[1]
                    i += 2
                drive_step(params, state, refs_a, x, torques, limits)
                states = step(torques.tolist(), limits.tolist())
                k += 1
        finally:  # the models and the plant stay in step even if pybullet raised mid-way
            kernel.store()
            self._states = states
            self._steps = k

    # -- sensors -----------------------------------------------------------------------------
    def encoder_counts(self) -> tuple[list[int], list[int]]:
        """(motor counts, link counts) as raw wrapped int32, what the encoders report now."""
        s = self._states
        motor = [a.motor_encoder.counts(s[2 * i][0]) for i, a in enumerate(self._acts)]
        link = [a.link_encoder.counts(s[2 * i + 1][0]) for i, a in enumerate(self._acts)]
        return motor, link

    def measured_current_a(self, joint: int) -> float:
        """What joint `joint`'s current sensor reads now (noise included)."""
        return self._acts[joint].current.measured_a()

    def measured_currents_a(self) -> list[float]:
        """What the modules' current sensors report now (true current + sensor noise)."""
        return [a.current.measured_a() for a in self._acts]

    # -- truth (tests, dashboard) ----------------------------------------------------------
    def truth(self) -> ArmState:
        s = self._states
        acts = self._acts
        theta = [s[2 * i][0] for i in range(self.n_joints)]
        dtheta = [s[2 * i][1] for i in range(self.n_joints)]
        q = [s[2 * i + 1][0] for i in range(self.n_joints)]
        dq = [s[2 * i + 1][1] for i in range(self.n_joints)]
        tau: list[float] = []
        torsion: list[float] = []
        friction: list[float] = []
        for i, a in enumerate(acts):
            _, _, _, link_drive = a.drive.gear_torques(theta[i], dtheta[i], q[i], dq[i], commit=False)
            tau.append(link_drive)
            g = a.drive.gear_ratio
            torsion.append(theta[i] / g - q[i])
            # Torque friction exerted on the rotor during the last step = constraint + viscous.
            friction.append(-g * (s[2 * i][3] - a.last_viscous_motor_nm))
        return ArmState(
            t_s=self.t_s,
            q_rad=q,
            dq_rad_s=dq,
            theta_m_rad=theta,
            dtheta_m_rad_s=dtheta,
            torsion_rad=torsion,
            tau_f_nm=tau,
            current_a=[a.current.current_a for a in acts],
            friction_nm=friction,
            brake_engaged=[a.brake_engaged for a in acts],
        )

    def spring_energy_j(self) -> float:
        """Elastic energy stored in all gears at the current state."""
        s = self._states
        total = 0.0
        for i, a in enumerate(self._acts):
            tau_el, _, _, _ = a.drive.gear_torques(s[2 * i][0], 0.0, s[2 * i + 1][0], 0.0, commit=False)
            total += a.drive.spring_energy_j(tau_el)
        return total

    def total_energy_j(self) -> float:
        """Kinetic (links + rotors) + gravity potential + gear spring energy."""
        return self._plant.mechanical_energy_j() + self.spring_energy_j()

    def close(self) -> None:
        self._plant.close()

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
