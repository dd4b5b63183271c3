"""What a joint module says it is (ANNOUNCE) and the check against what we expect.

A wrong gear ratio or encoder resolution silently scales every angle and torque,
so the daemon refuses to run until every module's identity matches the config.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.protocol import GEAR_RATIO_SCALE, PROTOCOL_VERSION, TORQUE_CONSTANT_SCALE_NM_PER_A


@dataclass(frozen=True)
class ModuleIdentity:
    gear_ratio: float
    motor_counts_per_rev: int
    link_bits: int
    torque_constant_nm_per_a: float
    protocol_version: int = PROTOCOL_VERSION


class IdentityMismatch(RuntimeError):
    """A module announced something other than the configuration expects."""

    def __init__(self, node: int, name: str, field: str, announced: object, configured: object) -> None:
        self.node, self.name, self.field = node, name, field
        super().__init__(
            f"node {node} ({name}): {field} announced {announced}, configured {configured}; "
            "fix the module or config [[modules]] before enabling"
        )


def check_identity(node: int, name: str, announced: ModuleIdentity, expected: ModuleIdentity) -> None:
    """Raise IdentityMismatch naming the first field that differs (wire resolution tolerances)."""
    checks: list[tuple[str, object, object, bool]] = [
        (
            "protocol_version",
            announced.protocol_version,
            expected.protocol_version,
            announced.protocol_version == expected.protocol_version,
        ),
        (
            "gear_ratio",
            announced.gear_ratio,
            expected.gear_ratio,
            abs(announced.gear_ratio - expected.gear_ratio) <= 0.5 / GEAR_RATIO_SCALE,
        ),
        (
            "motor_counts_per_rev",
            announced.motor_counts_per_rev,
            expected.motor_counts_per_rev,
            announced.motor_counts_per_rev == expected.motor_counts_per_rev,
        ),
        ("link_bits", announced.link_bits, expected.link_bits, announced.link_bits == expected.link_bits),
        (
            "torque_constant_nm_per_a",
            announced.torque_constant_nm_per_a,
            expected.torque_constant_nm_per_a,
            abs(announced.torque_constant_nm_per_a - expected.torque_constant_nm_per_a)
            <= 0.5 * TORQUE_CONSTANT_SCALE_NM_PER_A + 1e-12,
        ),
    ]
    for field, got, want, ok in checks:
        if not ok:
            raise IdentityMismatch(node, name, field, got, want)
