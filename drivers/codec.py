"""Pure, bidirectional codec of the joint-module protocol (docs/protocol.md).

The host encodes NMT/SYNC/CURRENT_CMD and decodes device frames; the emulator (and real
firmware written after it) does the reverse. No I/O here: frames are `(arbitration_id, data)`.
The hot path is precompiled `struct` layouts; `tests/test_codec.py` proves them byte-for-byte
equal to cantools on `joint_module.dbc`, so the DBC stays the one readable contract.

Receivers: `decode_*` returns None for an identifier this protocol does not use (foreign
traffic on a shared bus) and raises ProtocolError for one of our identifiers with a wrong DLC.
A state report (STATUS, EMCY, ANNOUNCE) is never rejected for a value this version does not
define: reserved fault bits are kept in `faults` (FaultFlag keeps unknown bits), an undefined
state decodes as `state=None` with the wire value in `state_raw` — dropping such a report would
hide a module in FAULT from the host. Reserved bytes are sent as 0 and ignored on receipt.
Host frames (NMT with an undefined command) are still rejected: a module must not guess an order.
Only 11-bit data frames are ours: drop extended, remote and error frames before decoding.
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import SupportsIndex

from drivers.protocol import (
    ANNOUNCE_BASE,
    COUNT_BITS,
    COUNT_MODULO,
    CURRENT_CMD_BASE,
    CURRENT_SCALE_A,
    DLC,
    EMCY_BASE,
    FAULT_WORD_MASK,
    FEEDBACK_BASE,
    GEAR_RATIO_SCALE,
    MAX_NODE_ID,
    NMT_ID,
    PROTOCOL_VERSION,
    SEQ_MODULO,
    STATUS_BASE,
    SYNC_ID,
    TORQUE_CONSTANT_SCALE_NM_PER_A,
    FaultFlag,
    ModuleState,
    NmtCommand,
)

__all__ = [
    "STRUCTS",
    "Announce",
    "CurrentCmd",
    "DeviceFrame",
    "Emcy",
    "Feedback",
    "HostFrame",
    "Nmt",
    "Payload",
    "ProtocolError",
    "Status",
    "Sync",
    "decode_device_frame",
    "decode_frame",
    "decode_host_frame",
    "encode_announce",
    "encode_current_cmd",
    "encode_emcy",
    "encode_feedback",
    "encode_frame",
    "encode_nmt",
    "encode_status",
    "encode_sync",
    "fault_names",
    "frame_name",
    "state_name",
    "wrap_count",
]


class ProtocolError(ValueError):
    """A frame cannot be encoded, or one of our identifiers carries an invalid payload."""


# --------------------------------------------------------------------------- frame types


@dataclass(frozen=True, slots=True)
class Nmt:
    command: NmtCommand
    target: int  # 0 = all nodes


@dataclass(frozen=True, slots=True)
class Sync:
    seq: int


@dataclass(frozen=True, slots=True)
class CurrentCmd:
    node: int
    current_a: float
    seq: int


@dataclass(frozen=True, slots=True)
class Feedback:
    node: int
    motor_count: int  # signed i24 as on the wire (wrapped); the host unwraps
    link_count: int
    seq: int  # the SYNC these counts were latched at


@dataclass(frozen=True, slots=True)
class Status:
    node: int
    state: ModuleState | None  # None: a state this protocol version does not define (see state_raw)
    faults: FaultFlag  # may carry reserved bits (FaultFlag keeps them)
    current_a: float
    seq: int
    state_raw: int = -1  # the wire value; -1 when built from a known state

    def __post_init__(self) -> None:
        if self.state_raw < 0 and self.state is not None:
            object.__setattr__(self, "state_raw", int(self.state))


@dataclass(frozen=True, slots=True)
class Emcy:
    node: int
    faults: FaultFlag
    state: ModuleState | None
    state_raw: int = -1

    def __post_init__(self) -> None:
        if self.state_raw < 0 and self.state is not None:
            object.__setattr__(self, "state_raw", int(self.state))


@dataclass(frozen=True, slots=True)
class Announce:
    node: int
    protocol_version: int
    state: ModuleState | None
    gear_ratio: float
    motor_counts_per_rev: int
    link_bits: int
    torque_constant_nm_per_a: float
    state_raw: int = -1

    def __post_init__(self) -> None:
        if self.state_raw < 0 and self.state is not None:
            object.__setattr__(self, "state_raw", int(self.state))


HostFrame = Nmt | Sync | CurrentCmd
DeviceFrame = Feedback | Status | Emcy | Announce
Payload = bytes | bytearray | memoryview  # python-can's Message.data is a bytearray

# --------------------------------------------------------------------------- layouts

# Little-endian, no padding; field order = DBC start-bit order. "x" = reserved byte (0).
STRUCTS: dict[str, struct.Struct] = {
    "NMT": struct.Struct("<BB"),  # command, target
    "SYNC": struct.Struct("<H"),  # seq
    "EMCY": struct.Struct("<HBx"),  # faults, state, reserved
    # motor count i24 (low u16, high i8), link count i24 (same), seq: struct has no 3-byte integer
    "FEEDBACK": struct.Struct("<HbHbH"),
    "CURRENT_CMD": struct.Struct("<hH"),  # current (1e-4 A), seq
    "STATUS": struct.Struct("<BxHhH"),  # state, reserved, faults, current, seq
    "ANNOUNCE": struct.Struct("<BHHBH"),  # version<<4 | state, gear x100, counts/rev, link bits, kt
}
for _name, _s in STRUCTS.items():
    assert _s.size == DLC[_name], _name

_NMT, _SYNC, _EMCY, _FEEDBACK = STRUCTS["NMT"], STRUCTS["SYNC"], STRUCTS["EMCY"], STRUCTS["FEEDBACK"]
_CURRENT_CMD, _STATUS, _ANNOUNCE = STRUCTS["CURRENT_CMD"], STRUCTS["STATUS"], STRUCTS["ANNOUNCE"]

_I16_MIN, _I16_MAX = -(1 << 15), (1 << 15) - 1
_COUNT_MIN, _COUNT_MAX = -(1 << (COUNT_BITS - 1)), (1 << (COUNT_BITS - 1)) - 1
_U16_MAX = 0xFFFF
_SEQ_MAX = SEQ_MODULO - 1
# Encoding divides by the LSB exactly like cantools (round((value - offset) / scale)), so both
# paths agree bit-for-bit on any float; decoding divides by the integer count per unit, which
# returns the nearest float to the decimal value (-15000 -> -1.5, not -1.5000000000000002).
_CURRENT_PER_A = round(1 / CURRENT_SCALE_A)  # 10000
_KT_PER_NM_PER_A = round(1 / TORQUE_CONSTANT_SCALE_NM_PER_A)  # 10000
_GEAR_LSB = 1 / GEAR_RATIO_SCALE  # 0.01
_KT_LSB = TORQUE_CONSTANT_SCALE_NM_PER_A

# Enum lookups by raw value: a dict/tuple lookup is much cheaper than calling the enum class.
_STATES: dict[int, ModuleState] = {int(s): s for s in ModuleState}
_COMMANDS: dict[int, NmtCommand] = {int(c): c for c in NmtCommand}
_FAULT_MASK = int(sum(FaultFlag))  # 0x00FF: bits 8..15 are reserved (kept on decode)
_FAULTS: tuple[FaultFlag, ...] = tuple(FaultFlag(i) for i in range(_FAULT_MASK + 1))


# --------------------------------------------------------------------------- helpers


def wrap_count(count: int) -> int:
    """Two's-complement wrap of any integer into the wire's i24, as a 24-bit encoder counter does."""
    half = 1 << (COUNT_BITS - 1)
    return ((count + half) & (COUNT_MODULO - 1)) - half


def fault_names(faults: int) -> str:
    """`OVERTEMPERATURE+ESTOP`, reserved bits as `bit8`; `none` for 0 (for messages and logs)."""
    raw = int(faults)
    if not raw:
        return "none"
    names = [f.name for f in FaultFlag if f.value and raw & f.value and f.name]
    names += [f"bit{b}" for b in range(16) if raw >> b & 1 and not (1 << b) & _FAULT_MASK]
    return "+".join(names) if names else "none"


def state_name(state: ModuleState | None, state_raw: int) -> str:
    """`FAULT`, or `undefined(7)` for a state this version does not know."""
    return state.name if state is not None else f"undefined({state_raw})"


def frame_name(arbitration_id: int) -> str | None:
    """Protocol frame name of an 11-bit identifier (`"FEEDBACK"`), None if not ours."""
    if arbitration_id == NMT_ID:
        return "NMT"
    if arbitration_id == SYNC_ID:
        return "SYNC"
    if not 0 <= arbitration_id <= 0x7FF or arbitration_id & 0x7F == 0:
        return None
    return _BASE_NAMES.get(arbitration_id & 0x780)


_BASE_NAMES = {
    EMCY_BASE: "EMCY",
    FEEDBACK_BASE: "FEEDBACK",
    CURRENT_CMD_BASE: "CURRENT_CMD",
    STATUS_BASE: "STATUS",
    ANNOUNCE_BASE: "ANNOUNCE",
}
# Every per-node base is a multiple of 0x80, so base = id & 0x780 and node = id & 0x7F.
assert all(base & 0x7F == 0 for base in _BASE_NAMES) and MAX_NODE_ID == 0x7F


@dataclass(frozen=True, slots=True)
class _Field:
    """How one argument goes on the wire; used only to explain a rejected encode."""

    name: str
    value: object
    lo: int = 0
    hi: int = 0
    lsb: float | None = None  # None: integer field; else a physical value in `unit`, stepped by lsb
    unit: str = ""
    enum: type[ModuleState] | type[NmtCommand] | None = None  # enum field: lo/hi unused


def _explain(frame: str, node: object, fields: tuple[_Field, ...]) -> ProtocolError:
    """The slow path: find the first bad argument and name it (the fast path only knows *that*)."""
    where = frame
    if node is not None:
        if not isinstance(node, SupportsIndex):
            return ProtocolError(f"{frame}: node {node!r} is not an integer")
        node_id = operator.index(node)
        if not 1 <= node_id <= MAX_NODE_ID:
            return ProtocolError(f"{frame}: node {node_id} outside 1..{MAX_NODE_ID}")
        where = f"{frame} node {node_id}"
    for f in fields:
        if f.enum is not None:
            if not any(f.value == member for member in f.enum):  # `in` would fail on unhashables
                return ProtocolError(f"{where}: {f.name} {f.value!r} is not a {f.enum.__name__}")
        elif f.lsb is None:
            if not isinstance(f.value, SupportsIndex):
                return ProtocolError(f"{where}: {f.name} {f.value!r} is not an integer")
            raw = operator.index(f.value)
            if not f.lo <= raw <= f.hi:
                return ProtocolError(f"{where}: {f.name} {raw} outside {f.lo}..{f.hi}")
        elif not isinstance(f.value, int | float) or not math.isfinite(f.value):
            return ProtocolError(f"{where}: {f.name} {f.value!r} is not a finite number")
        elif not f.lo <= round(f.value / f.lsb) <= f.hi:
            unit = f" {f.unit}" if f.unit else ""
            lo, hi = _fmt(f.lo * f.lsb), _fmt(f.hi * f.lsb)
            return ProtocolError(f"{where}: {f.name} {f.value}{unit} outside {lo}..{hi}{unit}")
    return ProtocolError(f"{where}: cannot encode {fields!r}")  # unreachable unless a check is missing


def _fmt(x: float) -> str:
    return f"{x:.4f}".rstrip("0").rstrip(".")


def _state_field(state: object) -> _Field:
    return _Field("state", state, enum=ModuleState)


def _faults_field(faults: object) -> _Field:
    return _Field("faults", faults, 0, FAULT_WORD_MASK)


def _current_field(current_a: object) -> _Field:
    return _Field("current", current_a, _I16_MIN, _I16_MAX, CURRENT_SCALE_A, "A")


def _seq_field(seq: object) -> _Field:
    return _Field("seq", seq, 0, _SEQ_MAX)


# Each encoder is one fast path inside `try` (range checks are chained comparisons, struct
# rejects non-integers); anything it does not accept goes to `_explain` for the message.
_ENCODE_ERRORS = (TypeError, ValueError, OverflowError, struct.error)


# --------------------------------------------------------------------------- host side: encode


def encode_nmt(command: NmtCommand, target: int = 0) -> tuple[int, bytes]:
    """NMT to one node (1..127) or to all (target 0)."""
    try:
        if command in _COMMANDS and 0 <= target <= MAX_NODE_ID:
            return NMT_ID, _NMT.pack(_COMMANDS[command], target)
    except _ENCODE_ERRORS:
        pass
    fields = (_Field("command", command, enum=NmtCommand), _Field("target", target, 0, MAX_NODE_ID))
    raise _explain("NMT", None, fields)


def encode_sync(seq: int) -> tuple[int, bytes]:
    """SYNC with a sequence in 0..65535 (the caller wraps: seq % SEQ_MODULO)."""
    try:
        return SYNC_ID, _SYNC.pack(seq)
    except _ENCODE_ERRORS:
        raise _explain("SYNC", None, (_seq_field(seq),)) from None


def encode_current_cmd(node: int, current_a: float, seq: int) -> tuple[int, bytes]:
    """CURRENT_CMD; the current is rounded to the nearest 1e-4 A."""
    try:
        node = operator.index(node)
        if 1 <= node <= MAX_NODE_ID:
            return CURRENT_CMD_BASE + node, _CURRENT_CMD.pack(round(current_a / CURRENT_SCALE_A), seq)
    except _ENCODE_ERRORS:
        pass
    raise _explain("CURRENT_CMD", node, (_current_field(current_a), _seq_field(seq)))


# --------------------------------------------------------------------------- device side: encode


def encode_feedback(node: int, motor_count: int, link_count: int, seq: int) -> tuple[int, bytes]:
    """FEEDBACK latched at SYNC(seq); counts must already be wrapped into i24 (see wrap_count)."""
    try:
        node, m, k = operator.index(node), operator.index(motor_count), operator.index(link_count)
        if 1 <= node <= MAX_NODE_ID:
            # the high byte of each count is signed: struct rejects anything outside i24
            return FEEDBACK_BASE + node, _FEEDBACK.pack(m & 0xFFFF, m >> 16, k & 0xFFFF, k >> 16, seq)
    except _ENCODE_ERRORS:
        pass
    raise _explain(
        "FEEDBACK",
        node,
        (
            _Field("motor_count", motor_count, _COUNT_MIN, _COUNT_MAX),
            _Field("link_count", link_count, _COUNT_MIN, _COUNT_MAX),
            _seq_field(seq),
        ),
    )


def encode_status(
    node: int, state: ModuleState, faults: FaultFlag, current_a: float, seq: int
) -> tuple[int, bytes]:
    """STATUS; the measured current is rounded to the nearest 1e-4 A."""
    try:
        node, fault_bits = operator.index(node), operator.index(faults)  # int ops, not Flag ops (10x)
        if 1 <= node <= MAX_NODE_ID and state in _STATES and not fault_bits & ~FAULT_WORD_MASK:
            data = _STATUS.pack(_STATES[state], fault_bits, round(current_a / CURRENT_SCALE_A), seq)
            return STATUS_BASE + node, data
    except _ENCODE_ERRORS:
        pass
    fields = (_state_field(state), _faults_field(faults), _current_field(current_a), _seq_field(seq))
    raise _explain("STATUS", node, fields)


def encode_emcy(node: int, faults: FaultFlag, state: ModuleState) -> tuple[int, bytes]:
    try:
        node, fault_bits = operator.index(node), operator.index(faults)
        if 1 <= node <= MAX_NODE_ID and state in _STATES and not fault_bits & ~FAULT_WORD_MASK:
            return EMCY_BASE + node, _EMCY.pack(fault_bits, _STATES[state])
    except _ENCODE_ERRORS:
        pass
    raise _explain("EMCY", node, (_faults_field(faults), _state_field(state)))


def encode_announce(
    node: int,
    state: ModuleState,
    gear_ratio: float,
    motor_counts_per_rev: int,
    link_bits: int,
    torque_constant_nm_per_a: float,
    protocol_version: int = PROTOCOL_VERSION,
) -> tuple[int, bytes]:
    """ANNOUNCE: the identity the host checks against its configuration."""
    try:
        node = operator.index(node)
        if 1 <= node <= MAX_NODE_ID and state in _STATES and 0 <= protocol_version <= 15:
            data = _ANNOUNCE.pack(
                operator.index(protocol_version) << 4 | _STATES[state],
                round(gear_ratio / _GEAR_LSB),
                motor_counts_per_rev,
                link_bits,
                round(torque_constant_nm_per_a / _KT_LSB),
            )
            return ANNOUNCE_BASE + node, data
    except _ENCODE_ERRORS:
        pass
    fields = (
        _state_field(state),
        _Field("gear_ratio", gear_ratio, 0, _U16_MAX, _GEAR_LSB),
        _Field("motor_counts_per_rev", motor_counts_per_rev, 0, _U16_MAX),
        _Field("link_bits", link_bits, 0, 0xFF),
        _Field("torque_constant", torque_constant_nm_per_a, 0, _U16_MAX, _KT_LSB, "Nm/A"),
        _Field("protocol_version", protocol_version, 0, 15),
    )
    raise _explain("ANNOUNCE", node, fields)


# --------------------------------------------------------------------------- decode


def _dlc_error(frame: str, node: int | None, data: Payload) -> ProtocolError:
    where = frame if node is None else f"{frame} node {node}"
    return ProtocolError(f"{where}: DLC {len(data)}, expected {DLC[frame]}")


def _faults(raw: int) -> FaultFlag:
    # reserved bits are kept (IntFlag's KEEP boundary): a receiver that drops them could miss a fault
    return _FAULTS[raw] if raw <= _FAULT_MASK else FaultFlag(raw)


def _decode_feedback(node: int, data: Payload) -> Feedback:
    if len(data) != 8:
        raise _dlc_error("FEEDBACK", node, data)
    m_lo, m_hi, k_lo, k_hi, seq = _FEEDBACK.unpack(data)
    return Feedback(node, m_lo | m_hi << 16, k_lo | k_hi << 16, seq)


def _decode_status(node: int, data: Payload) -> Status:
    if len(data) != 8:
        raise _dlc_error("STATUS", node, data)
    state, faults, current, seq = _STATUS.unpack(data)
    return Status(node, _STATES.get(state), _faults(faults), current / _CURRENT_PER_A, seq, state)


def _decode_emcy(node: int, data: Payload) -> Emcy:
    if len(data) != 4:
        raise _dlc_error("EMCY", node, data)
    faults, state = _EMCY.unpack(data)
    return Emcy(node, _faults(faults), _STATES.get(state), state)


def _decode_announce(node: int, data: Payload) -> Announce:
    if len(data) != 8:
        raise _dlc_error("ANNOUNCE", node, data)
    head, gear, counts, link_bits, kt = _ANNOUNCE.unpack(data)
    state = head & 0x0F
    return Announce(
        node,
        head >> 4,
        _STATES.get(state),
        gear / GEAR_RATIO_SCALE,
        counts,
        link_bits,
        kt / _KT_PER_NM_PER_A,
        state,
    )


def _decode_current_cmd(node: int, data: Payload) -> CurrentCmd:
    if len(data) != 4:
        raise _dlc_error("CURRENT_CMD", node, data)
    current, seq = _CURRENT_CMD.unpack(data)
    return CurrentCmd(node, current / _CURRENT_PER_A, seq)


_DEVICE_DECODERS: dict[int, Callable[[int, Payload], DeviceFrame]] = {
    EMCY_BASE: _decode_emcy,
    FEEDBACK_BASE: _decode_feedback,
    STATUS_BASE: _decode_status,
    ANNOUNCE_BASE: _decode_announce,
}


def decode_device_frame(arbitration_id: int, data: Payload) -> DeviceFrame | None:
    """Host side: FEEDBACK/STATUS/EMCY/ANNOUNCE, or None for any other identifier."""
    node = arbitration_id & 0x7F
    if node == 0 or not 0 <= arbitration_id <= 0x7FF:  # SYNC (0x080) and the bases themselves
        return None
    decoder = _DEVICE_DECODERS.get(arbitration_id & 0x780)
    return None if decoder is None else decoder(node, data)


def decode_host_frame(arbitration_id: int, data: Payload) -> HostFrame | None:
    """Device side: NMT/SYNC/CURRENT_CMD, or None for any other identifier."""
    if arbitration_id == SYNC_ID:
        if len(data) != 2:
            raise _dlc_error("SYNC", None, data)
        return Sync(_SYNC.unpack(data)[0])
    if CURRENT_CMD_BASE < arbitration_id <= CURRENT_CMD_BASE + MAX_NODE_ID:
        return _decode_current_cmd(arbitration_id - CURRENT_CMD_BASE, data)
    if arbitration_id == NMT_ID:
        if len(data) != 2:
            raise _dlc_error("NMT", None, data)
        command, target = _NMT.unpack(data)
        nmt_command = _COMMANDS.get(command)
        if nmt_command is None:
            raise ProtocolError(f"NMT: undefined command 0x{command:02X}")
        return Nmt(nmt_command, target)
    return None


def decode_frame(arbitration_id: int, data: Payload) -> HostFrame | DeviceFrame | None:
    """Either direction (host and device identifiers are disjoint): for sniffers and logs."""
    frame = decode_host_frame(arbitration_id, data)
    return frame if frame is not None else decode_device_frame(arbitration_id, data)


def encode_frame(frame: HostFrame | DeviceFrame) -> tuple[int, bytes]:
    """Encode any frame object (the inverse of decode_frame)."""
    match frame:
        case Nmt(command, target):
            return encode_nmt(command, target)
        case Sync(seq):
            return encode_sync(seq)
        case CurrentCmd(node, current_a, seq):
            return encode_current_cmd(node, current_a, seq)
        case Feedback(node, motor_count, link_count, seq):
            return encode_feedback(node, motor_count, link_count, seq)
        case Status(node, ModuleState() as state, faults, current_a, seq):
            return encode_status(node, state, faults, current_a, seq)
        case Emcy(node, faults, ModuleState() as state):
            return encode_emcy(node, faults, state)
        case Announce(node, version, ModuleState() as state, gear, counts, link_bits, kt):
            return encode_announce(node, state, gear, counts, link_bits, kt, version)
    raise ProtocolError(f"not a protocol frame: {frame!r}")
