"""Joint-module CAN protocol v2: identifiers, enums and scaling (see docs/protocol.md).

The numbers here are the wire contract. `tests/test_dbc.py` proves they equal
`drivers/joint_module.dbc`, so CAN tools and this code can never disagree.
"""

from __future__ import annotations

import enum

from can.typechecking import CanFilter

PROTOCOL_VERSION = 2
MAX_NODE_ID = 127

# Function bases (CANopen-style layout: COB-ID = base + node ID).
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
FEEDBACK_BASE = 0x180
CURRENT_CMD_BASE = 0x200
STATUS_BASE = 0x280
ANNOUNCE_BASE = 0x700

# Exact data length of every frame (DLC is exact, unused bytes are not sent).
DLC = {"NMT": 2, "SYNC": 2, "EMCY": 4, "FEEDBACK": 8, "CURRENT_CMD": 4, "STATUS": 8, "ANNOUNCE": 8}

# Wire scaling.
CURRENT_SCALE_A = 1e-4  # i16 current in 0.1 mA
GEAR_RATIO_SCALE = 100  # u16 gear ratio x 100
TORQUE_CONSTANT_SCALE_NM_PER_A = 1e-4  # u16 in 1e-4 Nm/A
SEQ_MODULO = 1 << 16
WATCHDOG_S = 0.020  # a module's default watchdog (docs/protocol.md, `watchdog_ms`)


def is_host_id(arbitration_id: int) -> bool:
    """An identifier only the host sends: NMT, SYNC or a CURRENT_CMD to a node."""
    return arbitration_id in (NMT_ID, SYNC_ID) or (
        CURRENT_CMD_BASE < arbitration_id <= CURRENT_CMD_BASE + MAX_NODE_ID
    )


def host_acceptance_filters() -> list[CanFilter]:
    """What a host's CAN controller lets through: every identifier of this protocol, by function
    code (the modules' EMCY, FEEDBACK, STATUS and ANNOUNCE, and the NMT, SYNC and CURRENT_CMD of
    another master, which the daemon must see), and no other 11-bit or any 29-bit ID.

    WHY: on a bus shared with other equipment, or under a storm, a frame for nobody here should
    cost the 1 kHz loop nothing (with SocketCAN the kernel drops it, with the userspace hub the
    hub does: drivers/acceptance.py)."""
    return [
        CanFilter(can_id=NMT_ID, can_mask=0x7FF, extended=False),
        CanFilter(can_id=SYNC_ID, can_mask=0x780, extended=False),  # SYNC and EMCY 0x081..0x0FF
        CanFilter(can_id=FEEDBACK_BASE, can_mask=0x780, extended=False),
        CanFilter(can_id=CURRENT_CMD_BASE, can_mask=0x700, extended=False),  # and STATUS 0x280..0x2FF
        CanFilter(can_id=ANNOUNCE_BASE, can_mask=0x780, extended=False),
    ]


STATUS_EVERY_SYNCS = 10  # a module's STATUS cadence unless configured (`loop.status_every`)


class TimeSource(enum.StrEnum):
    """What moves a simulated module's time on (the emulator's `time_source`)."""

    SYNC = "sync"  # one control period per SYNC: lockstep, deterministic, as fast as the CPU allows
    WALL = "wall"  # the monotonic clock, as on hardware: hardware-in-the-loop runs


COUNT_BITS = 24  # FEEDBACK carries each encoder count as a wrapping i24
COUNT_MODULO = 1 << COUNT_BITS
FAULT_WORD_MASK = 0xFFFF  # the u16 fault word; bits the FaultFlag enum does not name are reserved


class NmtCommand(enum.IntEnum):
    ENABLE = 0x01
    DISABLE = 0x02
    ESTOP = 0x03
    CLEAR_FAULT = 0x04
    IDENTIFY = 0x05


class ModuleState(enum.IntEnum):
    BOOT = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3


class FaultFlag(enum.IntFlag):
    NONE = 0
    WATCHDOG = 1 << 0
    OVERCURRENT = 1 << 1
    ENCODER = 1 << 2
    OVERTEMPERATURE = 1 << 3
    ESTOP = 1 << 4
    STALE_COMMAND = 1 << 5
    BUS_ERROR = 1 << 6
    LIMIT = 1 << 7


def cob_id(base: int, node: int) -> int:
    """COB-ID of a per-node frame; raises ValueError for a node outside 1..127."""
    if not 1 <= node <= MAX_NODE_ID:
        raise ValueError(f"node ID {node} outside 1..{MAX_NODE_ID}")
    return base + node
