"""The joint-module DBC: rendered from `drivers.protocol`, loaded once through cantools.

DBC has no parametric identifiers, so every per-node frame becomes one message per node
(`FEEDBACK_N3` = 0x183). The shipped `joint_module.dbc` covers nodes 1..`DBC_MAX_NODE`;
`python -m drivers.dbc --max-node 127 -o all.dbc` renders the same layout for more nodes.
The file is generated from this module so the numbers live in one place (`protocol.py`);
`tests/test_dbc.py` re-reads the shipped file with cantools and checks it independently.
"""

from __future__ import annotations

import argparse
import functools
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cantools
from cantools.database.can import Database

from drivers.protocol import (
    ANNOUNCE_BASE,
    COUNT_BITS,
    CURRENT_CMD_BASE,
    DLC,
    EMCY_BASE,
    FEEDBACK_BASE,
    MAX_NODE_ID,
    NMT_ID,
    PROTOCOL_VERSION,
    STATUS_BASE,
    SYNC_ID,
    FaultFlag,
    ModuleState,
    NmtCommand,
)

DBC_MAX_NODE = 8
"""Nodes 1..8 are in the shipped file: enough for any arm we build, small enough to read."""

DBC_PATH = Path(str(resources.files("drivers").joinpath("joint_module.dbc")))

BROADCAST_FRAMES = {"NMT": NMT_ID, "SYNC": SYNC_ID}
PER_NODE_BASES = {
    "EMCY": EMCY_BASE,
    "FEEDBACK": FEEDBACK_BASE,
    "CURRENT_CMD": CURRENT_CMD_BASE,
    "STATUS": STATUS_BASE,
    "ANNOUNCE": ANNOUNCE_BASE,
}
HOST = "Host"
FAULT_SIGNAL_PREFIX = "Fault_"


def message_name(frame: str, node: int | None = None) -> str:
    """DBC message name: `NMT`, `SYNC`, or `<FRAME>_N<node>` for per-node frames."""
    if frame in BROADCAST_FRAMES:
        if node is not None:
            raise ValueError(f"{frame} is a broadcast frame: no node")
        return frame
    if frame not in PER_NODE_BASES:
        raise ValueError(f"unknown frame {frame!r}")
    if node is None or not 1 <= node <= MAX_NODE_ID:
        raise ValueError(f"{frame} needs a node ID in 1..{MAX_NODE_ID}, got {node}")
    return f"{frame}_N{node}"


def joint_node(node: int) -> str:
    """DBC network-node (ECU) name of joint module `node`."""
    return f"Joint{node}"


@functools.cache
def load_database(path: Path = DBC_PATH) -> Database:
    """Parse the DBC once per path (strict); callers share the result and must not mutate it."""
    db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


# --------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class _Sig:
    name: str
    start: int
    length: int
    signed: bool = False
    scale: str = "1"
    minimum: str = "0"
    maximum: str = "0"
    unit: str = ""
    comment: str = ""
    choices: tuple[tuple[int, str], ...] = ()


def _enum_choices(enum_type: type[NmtCommand] | type[ModuleState]) -> tuple[tuple[int, str], ...]:
    return tuple((int(m), m.name) for m in enum_type)


_STATE_CHOICES = _enum_choices(ModuleState)
_STATE_MAX = str(int(max(ModuleState)))
_FAULT_BIT_CHOICES = ((0, "clear"), (1, "SET"))


def _fault_bits(start: int) -> list[_Sig]:
    """One 1-bit signal per FaultFlag: cantools then prints every active fault by name."""
    sigs = []
    for flag in FaultFlag:
        if flag.value == 0:
            continue
        assert flag.name is not None
        bit = flag.value.bit_length() - 1
        sigs.append(
            _Sig(
                FAULT_SIGNAL_PREFIX + flag.name,
                start + bit,
                1,
                maximum="1",
                comment=f"fault flag bit {bit} of the u16 fault word",
                choices=_FAULT_BIT_CHOICES,
            )
        )
    return sigs


def _seq(start: int, what: str) -> _Sig:
    return _Sig("Seq", start, 16, maximum="65535", comment=what)


def _current(start: int, what: str) -> _Sig:
    return _Sig("Current", start, 16, True, "0.0001", "-3.2768", "3.2767", "A", f"{what}, i16 in 0.1 mA")


def _state(start: int, length: int) -> _Sig:
    return _Sig("State", start, length, maximum=_STATE_MAX, comment="module state", choices=_STATE_CHOICES)


_COUNT_MIN, _COUNT_MAX = str(-(1 << (COUNT_BITS - 1))), str((1 << (COUNT_BITS - 1)) - 1)

_LAYOUT: dict[str, tuple[str, list[_Sig]]] = {
    "NMT": (
        "Network management command (host to all modules)",
        [
            _Sig(
                "Command",
                0,
                8,
                minimum=str(int(min(NmtCommand))),
                maximum=str(int(max(NmtCommand))),
                comment="NMT command",
                choices=_enum_choices(NmtCommand),
            ),
            _Sig("TargetNode", 8, 8, maximum=str(MAX_NODE_ID), comment="target node ID, 0 = all"),
        ],
    ),
    "SYNC": (
        "Cycle start: modules latch both encoders, apply the pending command, answer FEEDBACK",
        [_seq(0, "host period index, wraps at 65536 (steps by more than 1 after a skipped period)")],
    ),
    "EMCY": (
        "Sent once when a new fault appears",
        [*_fault_bits(0), _state(16, 8)],
    ),
    "FEEDBACK": (
        "Encoder counts latched at SYNC Seq (each wraps as a 24-bit integer)",
        [
            _Sig("MotorCount", 0, 24, True, "1", _COUNT_MIN, _COUNT_MAX, "counts", "motor encoder count"),
            _Sig("LinkCount", 24, 24, True, "1", _COUNT_MIN, _COUNT_MAX, "counts", "link encoder count"),
            _seq(48, "sequence of the SYNC the counts were latched at"),
        ],
    ),
    "CURRENT_CMD": (
        "Motor current command answering one SYNC; applied at the next SYNC",
        [_current(0, "commanded motor current"), _seq(16, "sequence of the SYNC it answers")],
    ),
    "STATUS": (
        "Module state, faults and measured current (every 10th SYNC and on state change)",
        [
            _state(0, 8),
            *_fault_bits(16),
            _current(32, "measured motor current"),
            _seq(48, "sequence of the last applied CURRENT_CMD"),
        ],
    ),
    "ANNOUNCE": (
        "Module identity (at boot, on IDENTIFY and once per second)",
        [
            _state(0, 4),
            _Sig("ProtocolVersion", 4, 4, maximum="15", comment="protocol version (high nibble of byte 0)"),
            _Sig("GearRatio", 8, 16, False, "0.01", "0", "655.35", "", "gear ratio, u16 x 100"),
            _Sig("MotorCountsPerRev", 24, 16, maximum="65535", unit="counts/rev", comment="motor encoder"),
            _Sig("LinkBits", 40, 8, maximum="255", unit="bits", comment="log2 of link counts per rev"),
            _Sig("TorqueConstant", 48, 16, False, "0.0001", "0", "6.5535", "Nm/A", "u16 in 1e-4 Nm/A"),
        ],
    ),
}

_HEADER = """VERSION ""


NS_ :
\tNS_DESC_
\tCM_
\tBA_DEF_
\tBA_
\tVAL_
\tCAT_DEF_
\tCAT_
\tFILTER
\tBA_DEF_DEF_
\tEV_DATA_
\tENVVAR_DATA_
\tSGTYPE_
\tSGTYPE_VAL_
\tBA_DEF_SGTYPE_
\tBA_SGTYPE_
\tSIG_TYPE_REF_
\tVAL_TABLE_
\tSIG_GROUP_
\tSIG_VALTYPE_
\tSIGTYPE_VALTYPE_
\tBO_TX_BU_
\tBA_DEF_REL_
\tBA_REL_
\tBA_DEF_DEF_REL_
\tBU_SG_REL_
\tBU_EV_REL_
\tBU_BO_REL_
\tSG_MUL_VAL_

BS_:

"""


def _messages(max_node: int) -> list[tuple[str, int, str, str, str]]:
    """(name, frame_id, frame, sender, receivers) in frame-ID order."""
    joints = ",".join(joint_node(n) for n in range(1, max_node + 1))
    out = [("NMT", NMT_ID, "NMT", HOST, joints), ("SYNC", SYNC_ID, "SYNC", HOST, joints)]
    for frame, base in PER_NODE_BASES.items():
        for node in range(1, max_node + 1):
            sender, receiver = (
                (HOST, joint_node(node)) if frame == "CURRENT_CMD" else (joint_node(node), HOST)
            )
            out.append((message_name(frame, node), base + node, frame, sender, receiver))
    return sorted(out, key=lambda m: m[1])


def render_dbc(max_node: int = DBC_MAX_NODE) -> str:
    """The DBC text for nodes 1..max_node (the shipped file is `render_dbc()`)."""
    if not 1 <= max_node <= MAX_NODE_ID:
        raise ValueError(f"max_node {max_node} outside 1..{MAX_NODE_ID}")
    msgs = _messages(max_node)
    lines = [_HEADER + "BU_: " + " ".join([HOST, *(joint_node(n) for n in range(1, max_node + 1))]), ""]
    comments = [f'CM_ "mrm-hil joint-module CAN protocol version {PROTOCOL_VERSION}, nodes 1..{max_node}";']
    values: list[str] = []
    for name, frame_id, frame, sender, receivers in msgs:
        text, sigs = _LAYOUT[frame]
        lines.append(f"BO_ {frame_id} {name}: {DLC[frame]} {sender}")
        for s in sigs:
            sign = "-" if s.signed else "+"
            lines.append(
                f" SG_ {s.name} : {s.start}|{s.length}@1{sign} ({s.scale},0) "
                f'[{s.minimum}|{s.maximum}] "{s.unit}" {receivers}'
            )
            comments.append(f'CM_ SG_ {frame_id} {s.name} "{s.comment}";')
            if s.choices:
                pairs = " ".join(f'{v} "{label}"' for v, label in sorted(s.choices, reverse=True))
                values.append(f"VAL_ {frame_id} {s.name} {pairs} ;")
        lines.append("")
        comments.insert(-len(sigs), f'CM_ BO_ {frame_id} "{text}";')
    return "\n".join([*lines, "", *comments, *values, ""])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render the joint-module DBC for nodes 1..N.")
    parser.add_argument("--max-node", type=int, default=DBC_MAX_NODE)
    parser.add_argument("-o", "--output", type=Path, help="file to write (default: stdout)")
    args = parser.parse_args(argv)
    text = render_dbc(args.max_node)
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
