"""The shipped DBC against protocol.md, protocol.py's enums, and the cantools command line."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from drivers import dbc
from drivers.codec import (
    encode_announce,
    encode_current_cmd,
    encode_emcy,
    encode_feedback,
    encode_nmt,
    encode_status,
    encode_sync,
)
from drivers.protocol import (
    ANNOUNCE_BASE,
    CURRENT_CMD_BASE,
    DLC,
    EMCY_BASE,
    FEEDBACK_BASE,
    NMT_ID,
    STATUS_BASE,
    SYNC_ID,
    FaultFlag,
    ModuleState,
    NmtCommand,
    cob_id,
)

REPO = Path(__file__).resolve().parents[1]
PER_NODE = {
    "EMCY": EMCY_BASE,
    "FEEDBACK": FEEDBACK_BASE,
    "CURRENT_CMD": CURRENT_CMD_BASE,
    "STATUS": STATUS_BASE,
    "ANNOUNCE": ANNOUNCE_BASE,
}
FAULTS = [f"Fault_{f.name}" for f in FaultFlag if f.value]

# Written from docs/protocol.md, independently of drivers/dbc.py:
# (signal, start bit, length, signed, scale, minimum, maximum, unit)
_Sig = tuple[str, int, int, bool, float, float, float, str | None]


def _fault_sigs(start: int) -> list[_Sig]:
    return [(name, start + i, 1, False, 1, 0, 1, None) for i, name in enumerate(FAULTS)]


EXPECTED: dict[str, list[_Sig]] = {
    "NMT": [("Command", 0, 8, False, 1, 1, 5, None), ("TargetNode", 8, 8, False, 1, 0, 127, None)],
    "SYNC": [("Seq", 0, 16, False, 1, 0, 65535, None)],
    "EMCY": [*_fault_sigs(0), ("State", 16, 8, False, 1, 0, 3, None)],
    "FEEDBACK": [
        ("MotorCount", 0, 24, True, 1, -(2**23), 2**23 - 1, "counts"),
        ("LinkCount", 24, 24, True, 1, -(2**23), 2**23 - 1, "counts"),
        ("Seq", 48, 16, False, 1, 0, 65535, None),
    ],
    "CURRENT_CMD": [
        ("Current", 0, 16, True, 1e-4, -3.2768, 3.2767, "A"),
        ("Seq", 16, 16, False, 1, 0, 65535, None),
    ],
    "STATUS": [
        ("State", 0, 8, False, 1, 0, 3, None),
        *_fault_sigs(16),
        ("Current", 32, 16, True, 1e-4, -3.2768, 3.2767, "A"),
        ("Seq", 48, 16, False, 1, 0, 65535, None),
    ],
    "ANNOUNCE": [
        ("State", 0, 4, False, 1, 0, 3, None),
        ("ProtocolVersion", 4, 4, False, 1, 0, 15, None),
        ("GearRatio", 8, 16, False, 0.01, 0, 655.35, None),
        ("MotorCountsPerRev", 24, 16, False, 1, 0, 65535, "counts/rev"),
        ("LinkBits", 40, 8, False, 1, 0, 255, "bits"),
        ("TorqueConstant", 48, 16, False, 1e-4, 0, 6.5535, "Nm/A"),
    ],
}


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return dbc.load_database()


def test_shipped_file_is_the_rendered_one() -> None:
    assert (REPO / "drivers" / "joint_module.dbc").read_text() == dbc.render_dbc(), (
        "drivers/joint_module.dbc is stale: run `python -m drivers.dbc -o drivers/joint_module.dbc`"
    )


def test_load_is_cached(db: cantools.database.can.Database) -> None:
    assert dbc.load_database() is db


def test_message_set_ids_and_dlcs(db: cantools.database.can.Database) -> None:
    expected = {"NMT": (NMT_ID, DLC["NMT"]), "SYNC": (SYNC_ID, DLC["SYNC"])}
    for frame, base in PER_NODE.items():
        for node in range(1, dbc.DBC_MAX_NODE + 1):
            expected[f"{frame}_N{node}"] = (cob_id(base, node), DLC[frame])
    assert {m.name: (m.frame_id, m.length) for m in db.messages} == expected
    assert all(not m.is_extended_frame and not m.is_fd for m in db.messages)


def test_senders_and_receivers(db: cantools.database.can.Database) -> None:
    for m in db.messages:
        frame, _, node = m.name.partition("_N")
        if frame in ("NMT", "SYNC", "CURRENT_CMD"):
            assert m.senders == ["Host"], m.name
            joints = [f"Joint{node}"] if node else [f"Joint{n}" for n in range(1, dbc.DBC_MAX_NODE + 1)]
            assert all(s.receivers == joints for s in m.signals), m.name
        else:
            assert m.senders == [f"Joint{node}"], m.name
            assert all(s.receivers == ["Host"] for s in m.signals), m.name


@pytest.mark.parametrize("frame", list(EXPECTED))
def test_signal_layout_matches_protocol_md(db: cantools.database.can.Database, frame: str) -> None:
    names = [frame] if frame in ("NMT", "SYNC") else [f"{frame}_N{n}" for n in range(1, dbc.DBC_MAX_NODE + 1)]
    for name in names:
        message = db.get_message_by_name(name)
        got = [
            (s.name, s.start, s.length, s.is_signed, s.scale, s.minimum, s.maximum, s.unit)
            for s in message.signals
        ]
        assert got == EXPECTED[frame], name
        for s in message.signals:
            assert s.byte_order == "little_endian", (name, s.name)
            assert s.offset == 0 and not s.is_float
            assert s.comment, (name, s.name)
        assert message.comment


def test_value_tables_equal_the_enums(db: cantools.database.can.Database) -> None:
    command = db.get_message_by_name("NMT").get_signal_by_name("Command")
    assert command.choices is not None
    assert dict(command.choices) == {int(c): c.name for c in NmtCommand}
    for name in ("EMCY_N1", "STATUS_N4", "ANNOUNCE_N8"):
        state = db.get_message_by_name(name).get_signal_by_name("State")
        assert state.choices is not None
        assert dict(state.choices) == {int(s): s.name for s in ModuleState}, name


@pytest.mark.parametrize(("name", "word_start"), [("EMCY_N2", 0), ("STATUS_N7", 16)])
def test_fault_bits_equal_fault_flags(db: cantools.database.can.Database, name: str, word_start: int) -> None:
    message = db.get_message_by_name(name)
    bits = {
        s.name.removeprefix(dbc.FAULT_SIGNAL_PREFIX): 1 << (s.start - word_start)
        for s in message.signals
        if s.name.startswith(dbc.FAULT_SIGNAL_PREFIX)
    }
    assert bits == {f.name: f.value for f in FaultFlag if f.value}
    for s in message.signals:
        if s.name.startswith(dbc.FAULT_SIGNAL_PREFIX):
            assert s.length == 1
            assert s.choices is not None
            assert {int(k): str(v) for k, v in s.choices.items()} == {0: "clear", 1: "SET"}


def test_message_name() -> None:
    assert dbc.message_name("SYNC") == "SYNC"
    assert dbc.message_name("FEEDBACK", 3) == "FEEDBACK_N3"
    for bad in [("SYNC", 1), ("FEEDBACK", None), ("FEEDBACK", 0), ("FEEDBACK", 128), ("BOGUS", 1)]:
        with pytest.raises(ValueError):
            dbc.message_name(*bad)


def test_render_for_all_127_nodes_loads(tmp_path: Path) -> None:
    path = tmp_path / "all.dbc"
    assert dbc.main(["--max-node", "127", "-o", str(path)]) == 0
    db = cantools.database.load_file(str(path), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    assert len(db.messages) == 2 + 5 * 127
    assert db.get_message_by_frame_id(0x77F).name == "ANNOUNCE_N127"
    assert db.get_message_by_frame_id(0x0FF).name == "EMCY_N127"
    with pytest.raises(ValueError):
        dbc.render_dbc(128)


# --------------------------------------------------------------------------- cantools CLI

FRAMES = [
    encode_nmt(NmtCommand.ESTOP),
    encode_sync(513),
    encode_feedback(1, 1, -2, 513),
    encode_current_cmd(2, -1.5, 513),
    encode_status(2, ModuleState.ENABLED, FaultFlag.OVERCURRENT | FaultFlag.STALE_COMMAND, 0.25, 48879),
    encode_emcy(3, FaultFlag.ESTOP, ModuleState.FAULT),
    encode_announce(1, ModuleState.DISABLED, 101.0, 2000, 17, 0.321),
]
EXPECTED_DECODE = [
    "NMT(Command: ESTOP, TargetNode: 0)",
    "SYNC(Seq: 513)",
    "FEEDBACK_N1(MotorCount: 1 counts, LinkCount: -2 counts, Seq: 513)",
    "CURRENT_CMD_N2(Current: -1.5 A, Seq: 513)",
    "STATUS_N2(State: ENABLED, Fault_WATCHDOG: clear, Fault_OVERCURRENT: SET, Fault_ENCODER: clear, "
    "Fault_OVERTEMPERATURE: clear, Fault_ESTOP: clear, Fault_STALE_COMMAND: SET, Fault_BUS_ERROR: clear, "
    "Fault_LIMIT: clear, Current: 0.25 A, Seq: 48879)",
    "EMCY_N3(Fault_WATCHDOG: clear, Fault_OVERCURRENT: clear, Fault_ENCODER: clear, "
    "Fault_OVERTEMPERATURE: clear, Fault_ESTOP: SET, Fault_STALE_COMMAND: clear, Fault_BUS_ERROR: clear, "
    "Fault_LIMIT: clear, State: FAULT)",
    "ANNOUNCE_N1(State: DISABLED, ProtocolVersion: 2, GearRatio: 101.0, MotorCountsPerRev: 2000 counts/rev, "
    "LinkBits: 17 bits, TorqueConstant: 0.321 Nm/A)",
]


def candump_line(t_s: float, arbitration_id: int, data: bytes) -> str:
    return f"({t_s:.6f}) vcan0 {arbitration_id:03X}#{data.hex().upper()}"


def test_cantools_cli_decodes_a_candump_log() -> None:
    lines = [candump_line(1_700_000_000 + i * 1e-4, *f) for i, f in enumerate(FRAMES)]
    foreign = candump_line(1_700_000_001, 0x7FF, b"\x00")  # not ours: cantools must say so, not crash
    log = "\n".join([*lines, foreign]) + "\n"
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc.DBC_PATH)],
        input=log,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    out = result.stdout.splitlines()
    assert len(out) == len(lines) + 1, result.stdout
    for line, got, want in zip(lines, out, EXPECTED_DECODE, strict=False):
        assert got == f"{line} :: {want}"
    assert re.search(r"Unknown frame id 2047", out[-1])
