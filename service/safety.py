"""Limits and the stale-feedback rule: what may actually be sent this cycle.

Pure: takes the controller's wish and the measured state, returns the currents to
send plus the violations that must fault the robot. The loop decides what to do.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class JointLimits:
    name: str
    node: int
    current_limit_a: float
    q_min_rad: float
    q_max_rad: float
    dq_max_rad_s: float
    motor_rad_per_count: float = 0.0  # link radians per motor count (2π / cpr / γ)
    link_rad_per_count: float = 0.0
    max_jump_rad_s: float = math.inf  # either encoder: the fastest plausible move [link rad/s] ...
    jump_slack_rad: float = 0.0  # ... plus this (quantisation), over the time between two samples
    max_torsion_rad: float = math.inf  # |q_link − θ_m/γ| beyond what the drive can carry


class Cause(enum.StrEnum):
    """Why the robot faulted: the `cause` of a fault event and of the status (a typo is an error)."""

    POSITION = "position"
    VELOCITY = "velocity"
    ENCODER = "encoder"
    FEEDBACK_MISSING = "feedback_missing"
    FEEDBACK_LATE = "feedback_late"
    MODULE_FAULT = "module_fault"
    MODULE_RESET = "module_reset"
    MODULE_NOT_ENABLED = "module_not_enabled"
    BUS_LOST = "bus_lost"
    OTHER_MASTER = "other_master"


@dataclass(frozen=True)
class Violation:
    node: int
    cause: Cause
    detail: str


@dataclass
class SafetyVerdict:
    current_a: F64  # what may be sent: clamped to each module's limit, non-finite → 0
    violations: list[Violation] = field(default_factory=list)


class Safety:
    """Two FEEDBACK rules, because a module can be gone or merely late:

    - `missing_cycles_limit` (3) cycles in a row with no FEEDBACK at all from a node: the module,
      its cable or the bus is gone (`feedback_missing`);
    - `late_cycles_limit` (10) cycles in a row with no FEEDBACK inside the window (replies came,
      but after it): the loop has run that long on held currents (`feedback_late`).
    A hiccup of two or three periods somewhere in the chain (the replies then come in a burst,
    late) is ridden out on held currents; a module answering consistently late is not.
    A cycle that ran on the previous SYNC's set (`delayed`, drivers.joint_bus) did not hold its
    currents: it neither adds to nor clears the late count, and `delayed_cycles_limit` (50) of them
    with no fresh sample between are `feedback_late` too (a loop a period behind that long is a
    slow chain). Both counts run until a fresh sample; held and delayed cycles do not clear each
    other's. The late count is of periods on held currents: a period the loop left out after a
    cycle with no sample (`loop.defer_when_behind`) held them too, and counts.
    """

    def __init__(
        self,
        limits: Sequence[JointLimits],
        missing_cycles_limit: int = 3,
        period_s: float = math.inf,
        late_cycles_limit: int | None = None,
        delayed_cycles_limit: int = 50,
    ) -> None:
        self.limits = tuple(limits)
        self.missing_cycles_limit = missing_cycles_limit
        self.late_cycles_limit = missing_cycles_limit if late_cycles_limit is None else late_cycles_limit
        self.delayed_cycles_limit = delayed_cycles_limit
        # a jump is never judged over more than the FEEDBACK gap the loop tolerates: a long stall
        # must not excuse any jump
        self.max_jump_window_s = max(missing_cycles_limit, self.late_cycles_limit) * period_s
        self._limit_list = [lim.current_limit_a for lim in self.limits]
        self.reset_feedback()
        self._prev_counts: tuple[list[int], list[int]] | None = None

    def reset(self) -> None:
        self.reset_feedback()
        self._prev_counts = None

    def reset_feedback(self) -> None:
        n = len(self.limits)
        self._silent, self._late, self._late_told = [0] * n, [0] * n, [False] * n
        self._delayed = [0] * n

    def feedback(
        self,
        missing_nodes: Sequence[int],
        silent_nodes: Sequence[int] | None = None,
        delayed: bool = False,
        left_out: int = 0,
    ) -> list[Violation]:
        """Count, per node, cycles in a row without FEEDBACK in the window (`missing_nodes`) and
        without any FEEDBACK at all (`silent_nodes`, default: the missing ones); a violation at
        either limit. `delayed`: the cycle ran on an earlier SYNC's set, completed late.
        `left_out`: periods with no cycle just before this one, which held the last currents (a
        period the loop deferred): they count as held, so the late limit stays one of periods."""
        out: list[Violation] = []
        if not missing_nodes:
            if any(self._late) or any(self._delayed):
                self.reset_feedback()
            return out
        silent = missing_nodes if silent_nodes is None else silent_nodes
        for i, lim in enumerate(self.limits):
            late = lim.node in missing_nodes
            if not late:
                self._late[i] = self._delayed[i] = 0
            elif delayed:
                self._delayed[i] += 1
                self._late[i] += left_out
            else:
                self._late[i] += 1 + left_out
            self._silent[i] = self._silent[i] + 1 if late and lim.node in silent else 0
            if self._silent[i] == self.missing_cycles_limit:
                out.append(
                    Violation(lim.node, Cause.FEEDBACK_MISSING, f"no FEEDBACK for {self._silent[i]} cycles")
                )
            elif self._silent[i] == 0 and not self._late_told[i]:
                # replies keep coming, after the window (a silent node is the rule above's)
                detail = ""
                if self._late[i] >= self.late_cycles_limit:
                    detail = f"no FEEDBACK in its window for {self._late[i]} periods (replies late)"
                elif self._delayed[i] >= self.delayed_cycles_limit:
                    n = self._delayed[i]
                    detail = f"replies late in {n} cycles since its last fresh sample (delayed samples)"
                if detail:
                    self._late_told[i] = True
                    out.append(Violation(lim.node, Cause.FEEDBACK_LATE, detail))
            if not late:
                self._late_told[i] = False
        return out

    def encoders(
        self, motor_counts: Sequence[int], link_counts: Sequence[int], interval_s: float
    ) -> list[Violation]:
        """Implausible encoder data: a jump no joint can make in `interval_s`, or a torsion no drive carries.

        `interval_s` is the time since the previous sample (one period, or more after missing
        FEEDBACK or a late cycle; at most `max_jump_window_s` counts): judged per period, the
        motion over a legitimate gap read as a glitch. A stuck motor encoder shows up as a growing
        torsion while the link moves.
        """
        out: list[Violation] = []
        window_s = min(interval_s, self.max_jump_window_s)
        prev = self._prev_counts
        for i, lim in enumerate(self.limits):
            m, k = motor_counts[i], link_counts[i]
            torsion = k * lim.link_rad_per_count - m * lim.motor_rad_per_count
            if abs(torsion) > lim.max_torsion_rad:
                out.append(
                    Violation(lim.node, Cause.ENCODER, f"torsion {torsion * 1e3:.2f} mrad is implausible")
                )
            elif prev is not None:
                jump = max(
                    abs(m - prev[0][i]) * lim.motor_rad_per_count,
                    abs(k - prev[1][i]) * lim.link_rad_per_count,
                )
                if jump > lim.max_jump_rad_s * window_s + lim.jump_slack_rad:
                    out.append(
                        Violation(
                            lim.node,
                            Cause.ENCODER,
                            f"jump of {jump * 1e3:.2f} mrad in {interval_s * 1e3:.1f} ms",
                        )
                    )
        self._prev_counts = (list(motor_counts), list(link_counts))
        return out

    def check(self, q_rad: F64, dq_rad_s: F64, current_a: F64) -> SafetyVerdict:
        out: list[Violation] = []
        for i, lim in enumerate(self.limits):
            q, dq = float(q_rad[i]), float(dq_rad_s[i])
            if not (lim.q_min_rad <= q <= lim.q_max_rad) or not math.isfinite(q):
                out.append(
                    Violation(
                        lim.node,
                        Cause.POSITION,
                        f"{lim.name} at {math.degrees(q):.1f}° outside "
                        f"[{math.degrees(lim.q_min_rad):.1f}°, {math.degrees(lim.q_max_rad):.1f}°]",
                    )
                )
            if not abs(dq) <= lim.dq_max_rad_s:
                out.append(
                    Violation(
                        lim.node,
                        Cause.VELOCITY,
                        f"{lim.name} at {dq:.2f} rad/s beyond {lim.dq_max_rad_s} rad/s",
                    )
                )
        # Python floats, not numpy: two or three joints, on the cycle's critical path
        limits = self._limit_list
        clamped = [
            0.0 if not math.isfinite(c) else (-lim if c < -lim else lim if c > lim else c)
            for c, lim in zip(current_a.tolist(), limits, strict=True)
        ]
        return SafetyVerdict(np.array(clamped), out)
