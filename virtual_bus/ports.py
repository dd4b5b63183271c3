"""A `ModulePort` without physics: for protocol demos, benches and tests of the wire alone.

WHY: the firmware twin needs something to drive. The emulator gives it a pybullet arm; a test of
the protocol, the bus or a log needs only encoders that move predictably and a record of what
the twin applied.
"""

from __future__ import annotations


class SyntheticPort:
    """Encoders that step per SYNC: motor += step + round(applied current × counts_per_a);
    link = motor × link_num // link_den. The current sensor reads exactly the applied current."""

    __slots__ = ("brake", "counts_per_a", "current_a", "link_den", "link_num", "motor", "step")

    def __init__(
        self,
        *,
        start: int = 0,
        step: int = 1,
        counts_per_a: float = 0.0,
        link_num: int = 1,
        link_den: int = 1,
    ) -> None:
        self.motor, self.step, self.counts_per_a = start, step, counts_per_a
        self.link_num, self.link_den = link_num, link_den
        self.current_a = 0.0
        self.brake = True

    def read_encoders(self) -> tuple[int, int]:
        self.motor += self.step + round(self.current_a * self.counts_per_a)
        return self.motor, self.motor * self.link_num // self.link_den

    def apply_current(self, current_a: float) -> None:
        self.current_a = current_a

    def set_brake(self, engaged: bool) -> None:
        self.brake = engaged

    def measured_current_a(self) -> float:
        return self.current_a
