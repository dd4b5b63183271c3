"""The calibration motion: constant-velocity passes in both directions, one joint at a time.

WHY passes in pairs: at constant velocity the motor's torque balances the torque through the gear
plus friction, γ·k_t·i = τ + f(v) sgn v. Where a forward and a backward pass cross the same
position at the same speed, gravity and the other joints' loads are the same and friction flips,
so half the difference of (γ·k_t·i − τ̂) is friction alone and half the sum is what the torque
estimate τ̂ gets wrong: a torsion-zero error, times the gear's stiffness.

Each speed gets its own window: long enough for `cruise_s` of constant velocity plus the ramps,
centred on the homing pose (q = 0), inside the joint limits. The other joints hold the homing pose
for the speed sweep, then, if asked, other angles (`load_poses_rad`) for one more pair of passes
each: on an arm where that changes the torque the gear carries at the homing pose by a newton-metre
or more, it separates a torsion-zero error (the same at every load) from a stiffness error
(growing with the load). On the emulated arm it does not: joint 1's load at its homing pose is
mostly its own link's (9.2 N·m at q₂ = 0, 8.7 at q₂ = ±0.7 rad).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.controllers.base import Reference

# Dense where the Stribeck term changes, and up to 1 rad/s: where f_τ is low (48 s²/rad² on one
# emulated module) the Stribeck term is still 0.2 N·m at 0.25 rad/s, and without the fast passes
# the fit traded it for viscous friction (b_f +23 %; with 0.8 and 1.0: +2 %).
DEFAULT_SPEEDS_RAD_S = (0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.25, 0.4, 0.6, 0.8, 1.0)
CRUISE_S = 0.6
ACCEL_RAD_S2 = 2.0
MARGIN_RAD = math.radians(5.0)


def pass_half_width_rad(
    speed_rad_s: float, cruise_s: float = CRUISE_S, accel_rad_s2: float = ACCEL_RAD_S2
) -> float:
    """How far either side of the homing pose a pair of passes at this speed goes."""
    return 0.5 * speed_rad_s * cruise_s + speed_rad_s * speed_rad_s / accel_rad_s2


def speeds_within(
    speeds_rad_s: Sequence[float], limits_rad: Sequence[tuple[float, float]], margin_rad: float = MARGIN_RAD
) -> tuple[float, ...]:
    """The speeds whose passes fit every joint's limits (the default list on a narrower arm)."""
    room = min(min(-lo, hi) for lo, hi in limits_rad) - margin_rad
    return tuple(v for v in speeds_rad_s if pass_half_width_rad(v) <= room)


@dataclass(frozen=True, slots=True)
class Move:
    """A trapezoidal move of one joint from `start_rad` to `end_rad`; t is time since it began."""

    start_rad: float
    end_rad: float
    speed_rad_s: float  # cruise speed (reduced when the distance is too short to reach it)
    accel_rad_s2: float

    @property
    def ramp_s(self) -> float:
        return self.speed_rad_s / self.accel_rad_s2

    @property
    def duration_s(self) -> float:
        d = abs(self.end_rad - self.start_rad)
        return 2.0 * self.ramp_s + (d - self.speed_rad_s * self.ramp_s) / self.speed_rad_s

    def at(self, t_s: float) -> tuple[float, float, float]:
        """(q, q̇, q̈) at t_s (clamped to the move)."""
        sign = 1.0 if self.end_rad >= self.start_rad else -1.0
        v, a, tr, total = self.speed_rad_s, self.accel_rad_s2, self.ramp_s, self.duration_s
        t = min(max(t_s, 0.0), total)
        if t < tr:
            s, ds, dds = 0.5 * a * t * t, a * t, a
        elif t <= total - tr:
            s, ds, dds = 0.5 * v * tr + v * (t - tr), v, 0.0
        else:
            r = total - t
            s, ds, dds = abs(self.end_rad - self.start_rad) - 0.5 * a * r * r, a * r, -a
        if t_s >= total:
            ds = dds = 0.0
        return self.start_rad + sign * s, sign * ds, sign * dds


def move(start_rad: float, end_rad: float, speed_rad_s: float, accel_rad_s2: float) -> Move:
    """A move that reaches `speed_rad_s` if the distance allows, else a triangle at a lower peak."""
    d = abs(end_rad - start_rad)
    speed = min(speed_rad_s, math.sqrt(max(d, 1e-12) * accel_rad_s2))
    return Move(start_rad, end_rad, speed, accel_rad_s2)


@dataclass(frozen=True, slots=True)
class Pass:
    """The constant-velocity part of one move: what identification reads."""

    joint: int
    speed_index: int
    direction: int  # +1 forward, -1 backward
    t0_s: float  # plan time the cruise starts
    t1_s: float  # and ends
    pose: int = 0  # index in load_poses_rad: the angle the other joints hold
    sweep: int = 0  # which repetition of the speed sweep (CalibrationPlan's `sweeps`)


@dataclass(frozen=True, slots=True)
class Segment:
    t0_s: float
    joint: int  # the joint that moves
    move: Move
    hold_rad: tuple[float, ...]  # every joint's angle meanwhile (the moving one's entry unused)


class CalibrationPlan:
    """Holds every joint at the homing pose except the one moving; a TrajectorySource."""

    def __init__(
        self,
        n_joints: int,
        joints: Sequence[int],
        limits_rad: Sequence[tuple[float, float]],
        *,
        speeds_rad_s: Sequence[float] = DEFAULT_SPEEDS_RAD_S,
        cruise_s: float = CRUISE_S,
        accel_rad_s2: float = ACCEL_RAD_S2,
        settle_s: float = 1.5,
        margin_rad: float = MARGIN_RAD,
        reposition_rad_s: float = 0.3,
        load_poses_rad: Sequence[float] = (0.0,),
        load_speed_rad_s: float = 0.25,
        sweeps: int = 1,
    ) -> None:
        if not speeds_rad_s or min(speeds_rad_s) <= 0.0:
            raise ValueError("calibration speeds must be positive")
        if not load_poses_rad or load_poses_rad[0] != 0.0:
            raise ValueError("the first load pose is the homing pose, 0.0")
        if sweeps < 1:
            raise ValueError(f"at least one speed sweep, got {sweeps}")
        self.sweeps = sweeps
        self.n = n_joints
        self.settle_s = settle_s  # the enable blend must be over by then (follow_plan checks)
        self.speeds_rad_s = tuple(float(v) for v in speeds_rad_s)
        self.load_speed_rad_s = load_speed_rad_s
        self.load_poses_rad = tuple(float(x) for x in load_poses_rad) if n_joints > 1 else (0.0,)
        self.segments: list[Segment] = []
        self.passes: list[Pass] = []
        self._accel = accel_rad_s2
        self._reposition = reposition_rad_s
        self._hold = [0.0] * n_joints
        self._t = settle_s  # the enable blend brings the arm to the homing pose first
        for j in joints:
            lo, hi = limits_rad[j]
            room = min(-lo, hi) - margin_rad
            for pose, angle in enumerate(self.load_poses_rad):
                for k in range(n_joints):  # the others to this pose's angle, one at a time
                    if k != j:
                        self._check_pose(k, angle, limits_rad[k], margin_rad)
                        self._reposition_to(k, angle)
                for sweep, k, v in self._speed_order(pose):
                    half = pass_half_width_rad(v, cruise_s, accel_rad_s2)
                    if half > room:
                        raise ValueError(
                            f"joint {j + 1}: a pass at {v:g} rad/s needs ±{math.degrees(half):.1f}° around "
                            f"the homing pose, the limits leave ±{math.degrees(room):.1f}°"
                        )
                    self._pair(j, k, v, half, pose, sweep)
            for k in range(n_joints):
                if k != j:
                    self._reposition_to(k, 0.0)
            self._t += 0.5  # rest between joints
        self.duration_s = self._t + 0.5
        self._starts = [seg.t0_s for seg in self.segments]

    def _speed_order(self, pose: int) -> list[tuple[int, int, float]]:
        """(sweep, speed index, speed) in the order passed: up, then down, then up again …

        WHY repeat: a module's friction drifts (temperature, wear; the emulator's by ±0.4 ρ on a
        20-60 s period, f_τ by ±27 %), and one sweep reads the Stribeck part in its first seconds,
        a snapshot. Each sweep is fitted on its own and the parameters averaged (`fit_sweeps`);
        alternating directions keep the slow speeds from always coming first.
        """
        if pose != 0:
            return [(0, -1, self.load_speed_rad_s)]
        up = list(enumerate(self.speeds_rad_s))
        return [(s, k, v) for s in range(self.sweeps) for k, v in (up if s % 2 == 0 else up[::-1])]

    @staticmethod
    def _check_pose(k: int, angle: float, limits: tuple[float, float], margin: float) -> None:
        if not limits[0] + margin <= angle <= limits[1] - margin:
            raise ValueError(f"joint {k + 1}: load pose {math.degrees(angle):.0f}° is outside its limits")

    def _add(self, joint: int, m: Move) -> None:
        self.segments.append(Segment(self._t, joint, m, tuple(self._hold)))
        self._t += m.duration_s

    def _reposition_to(self, k: int, angle: float) -> None:
        if self._hold[k] != angle:
            self._add(k, move(self._hold[k], angle, self._reposition, self._accel))
            self._hold[k] = angle

    def _pair(self, j: int, k: int, v: float, half: float, pose: int, sweep: int) -> None:
        """Out to −half, a forward and a backward pass at v, back to the homing pose."""
        legs = ((0.0, -half, 0), (-half, half, 1), (half, -half, -1), (-half, 0.0, 0))
        for start, end, direction in legs:
            # only the passes are measured: getting to and from them may go faster
            m = move(start, end, v if direction else max(v, self._reposition), self._accel)
            if direction:
                t0 = self._t + m.ramp_s
                t1 = self._t + m.duration_s - m.ramp_s
                self.passes.append(Pass(j, k, direction, t0, t1, pose, sweep))
            self._add(j, m)

    def sample(self, t_s: float) -> Reference:
        q, dq, ddq = [0.0] * self.n, [0.0] * self.n, [0.0] * self.n
        i = int(np.searchsorted(self._starts, t_s, side="right")) - 1
        if i >= 0:
            seg = self.segments[i]
            q = list(seg.hold_rad)
            q[seg.joint], dq[seg.joint], ddq[seg.joint] = seg.move.at(t_s - seg.t0_s)
        return Reference(q_rad=np.array(q), dq_rad_s=np.array(dq), ddq_rad_s2=np.array(ddq))
