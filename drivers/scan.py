"""Find the joint modules on a bus: IDENTIFY, then whatever ANNOUNCE / STATUS / EMCY comes back.

WHY a module of its own: bringing up hardware starts before there is a configuration, so this
cannot use `JointBus` (which knows the configured nodes). It sends exactly one frame, NMT
IDENTIFY to every node, which moves nothing (docs/protocol.md) and which a running daemon's bus
guard does not count as another master.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can

from drivers.codec import Announce, Emcy, ProtocolError, Status, decode_device_frame, encode_nmt, fault_names
from drivers.protocol import FaultFlag, ModuleState, NmtCommand


@dataclass
class FoundModule:
    node: int
    announce: Announce | None = None  # identity; None: only STATUS/EMCY heard (no ANNOUNCE yet)
    state: ModuleState | None = None
    state_raw: int = -1
    faults: FaultFlag | None = None  # None: no STATUS/EMCY heard (an ANNOUNCE has no faults)

    @property
    def faults_text(self) -> str:
        return "?" if self.faults is None else fault_names(self.faults)


def scan(bus: can.BusABC, window_s: float = 1.2) -> dict[int, FoundModule]:
    """IDENTIFY → every node that answers within `window_s` (≥ one ANNOUNCE period by default)."""
    arbitration_id, data = encode_nmt(NmtCommand.IDENTIFY, 0)
    bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    found: dict[int, FoundModule] = {}
    deadline = time.monotonic() + window_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            continue
        try:
            frame = decode_device_frame(msg.arbitration_id, bytes(msg.data))
        except ProtocolError:
            continue  # not a report we can read; other checks (check-module) care about it
        if not isinstance(frame, Announce | Status | Emcy):
            continue
        mod = found.setdefault(frame.node, FoundModule(frame.node))
        mod.state, mod.state_raw = frame.state, frame.state_raw
        if isinstance(frame, Announce):
            mod.announce = frame
        else:
            mod.faults = frame.faults
    return dict(sorted(found.items()))


def modules_toml(found: dict[int, FoundModule]) -> str:
    """`[[modules]]` blocks for the nodes that announced themselves, ready to paste into a config."""
    blocks = []
    for node, mod in found.items():
        a = mod.announce
        if a is None:
            continue
        blocks.append(
            "\n".join(
                [
                    "[[modules]]",
                    f'name = "joint{node}"',
                    f"node = {node}",
                    f"gear_ratio = {a.gear_ratio:g}",
                    f"motor_counts_per_rev = {a.motor_counts_per_rev}",
                    f"link_bits = {a.link_bits}",
                    f"torque_constant_nm_per_a = {a.torque_constant_nm_per_a:g}",
                ]
            )
        )
    return "\n\n".join(blocks)
