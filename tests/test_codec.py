"""The struct codec: golden bytes, round trips, rejection, and equality with cantools on the DBC."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import codec
from drivers.codec import (
    Announce,
    CurrentCmd,
    Emcy,
    Feedback,
    Nmt,
    ProtocolError,
    Status,
    Sync,
    decode_device_frame,
    decode_frame,
    decode_host_frame,
    encode_announce,
    encode_current_cmd,
    encode_emcy,
    encode_feedback,
    encode_frame,
    encode_nmt,
    encode_status,
    encode_sync,
    fault_names,
    frame_name,
    state_name,
    wrap_count,
)
from drivers.dbc import DBC_MAX_NODE, FAULT_SIGNAL_PREFIX, load_database, message_name
from drivers.protocol import DLC, MAX_NODE_ID, FaultFlag, ModuleState, NmtCommand

I24 = (-(1 << 23), (1 << 23) - 1)

# --------------------------------------------------------------------------- golden bytes
# Hand-computed from docs/protocol.md, little-endian; e.g. -1.5 A = -15000 = 0xC568 -> 68 C5.

GOLDEN: list[tuple[Callable[[], tuple[int, bytes]], int, str, object]] = [
    (lambda: encode_nmt(NmtCommand.ESTOP), 0x000, "03 00", Nmt(NmtCommand.ESTOP, 0)),
    (lambda: encode_nmt(NmtCommand.ENABLE, 5), 0x000, "01 05", Nmt(NmtCommand.ENABLE, 5)),
    (lambda: encode_sync(513), 0x080, "01 02", Sync(513)),
    (lambda: encode_sync(0xFFFF), 0x080, "FF FF", Sync(0xFFFF)),
    (lambda: encode_current_cmd(2, -1.5, 513), 0x202, "68 C5 01 02", CurrentCmd(2, -1.5, 513)),
    (lambda: encode_current_cmd(127, 3.2767, 0), 0x27F, "FF 7F 00 00", CurrentCmd(127, 3.2767, 0)),
    (
        lambda: encode_feedback(1, 1, -2, 513),
        0x181,
        "01 00 00 FE FF FF 01 02",
        Feedback(1, 1, -2, 513),
    ),
    (
        lambda: encode_feedback(127, I24[0], I24[1], 0xFFFF),
        0x1FF,
        "00 00 80 FF FF 7F FF FF",
        Feedback(127, I24[0], I24[1], 0xFFFF),
    ),
    (
        lambda: encode_status(
            2, ModuleState.ENABLED, FaultFlag.OVERCURRENT | FaultFlag.STALE_COMMAND, 0.25, 0xBEEF
        ),
        0x282,
        "02 00 22 00 C4 09 EF BE",
        Status(2, ModuleState.ENABLED, FaultFlag.OVERCURRENT | FaultFlag.STALE_COMMAND, 0.25, 0xBEEF),
    ),
    (
        lambda: encode_emcy(3, FaultFlag.ESTOP, ModuleState.FAULT),
        0x083,
        "10 00 03 00",
        Emcy(3, FaultFlag.ESTOP, ModuleState.FAULT),
    ),
    (
        lambda: encode_emcy(127, FaultFlag.WATCHDOG | FaultFlag.LIMIT, ModuleState.FAULT),
        0x0FF,
        "81 00 03 00",
        Emcy(127, FaultFlag.WATCHDOG | FaultFlag.LIMIT, ModuleState.FAULT),
    ),
    (
        lambda: encode_announce(1, ModuleState.DISABLED, 101.0, 2000, 17, 0.321),
        0x701,
        "21 74 27 D0 07 11 8A 0C",
        Announce(1, 2, ModuleState.DISABLED, 101.0, 2000, 17, 0.321),
    ),
]


@pytest.mark.parametrize(("encode", "arbitration_id", "hex_data", "frame"), GOLDEN)
def test_golden_bytes(
    encode: Callable[[], tuple[int, bytes]], arbitration_id: int, hex_data: str, frame: object
) -> None:
    assert encode() == (arbitration_id, bytes.fromhex(hex_data))
    assert decode_frame(arbitration_id, bytes.fromhex(hex_data)) == frame
    assert encode_frame(frame) == (arbitration_id, bytes.fromhex(hex_data))  # type: ignore[arg-type]


def test_every_frame_has_a_golden_case() -> None:
    names = {frame_name(arbitration_id) for _, arbitration_id, _, _ in GOLDEN}
    assert names == set(DLC)


def test_decoders_accept_bytearray_and_memoryview() -> None:
    data = bytes.fromhex("02 00 22 00 C4 09 EF BE")
    expected = decode_device_frame(0x282, data)
    assert decode_device_frame(0x282, bytearray(data)) == expected
    assert decode_device_frame(0x282, memoryview(data)) == expected


def test_reserved_bytes_are_ignored_on_receipt() -> None:
    status = decode_device_frame(0x282, bytes.fromhex("02 FF 00 00 00 00 00 00"))
    assert status == Status(2, ModuleState.ENABLED, FaultFlag.NONE, 0.0, 0)
    assert decode_device_frame(0x083, bytes.fromhex("00 00 01 AA")) == Emcy(
        3, FaultFlag.NONE, ModuleState.DISABLED
    )


def test_numpy_integers_are_accepted() -> None:
    np = pytest.importorskip("numpy")
    assert encode_feedback(np.int64(3), np.int64(-5), np.int32(7), np.uint16(9)) == encode_feedback(
        3, -5, 7, 9
    )
    assert encode_current_cmd(2, np.float64(-1.5), np.uint16(513)) == (0x202, bytes.fromhex("68 C5 01 02"))


# --------------------------------------------------------------------------- identifiers


def test_sync_emcy_overlap() -> None:
    """SYNC is 0x080 and EMCY is 0x080 + node: the two decoders split the range cleanly."""
    assert decode_host_frame(0x080, b"\x01\x02") == Sync(513)
    assert decode_device_frame(0x080, b"\x01\x02") is None
    assert decode_device_frame(0x081, b"\x00\x00\x00\x00") == Emcy(1, FaultFlag.NONE, ModuleState.BOOT)
    assert decode_device_frame(0x0FF, b"\x00\x00\x00\x00") == Emcy(127, FaultFlag.NONE, ModuleState.BOOT)
    assert decode_host_frame(0x081, b"\x00\x00\x00\x00") is None


OUR_HOST_IDS = {0x000, 0x080, *range(0x201, 0x280)}
OUR_DEVICE_IDS = {*range(0x081, 0x100), *range(0x181, 0x200), *range(0x281, 0x300), *range(0x701, 0x780)}


@given(st.integers(0, 0x7FF) | st.integers(0x800, 0x1FFFFFFF), st.binary(max_size=8))
def test_foreign_ids_decode_to_none(arbitration_id: int, data: bytes) -> None:
    if arbitration_id not in OUR_HOST_IDS:
        assert decode_host_frame(arbitration_id, data) is None
    if arbitration_id not in OUR_DEVICE_IDS:
        assert decode_device_frame(arbitration_id, data) is None
    if arbitration_id not in OUR_HOST_IDS | OUR_DEVICE_IDS:
        assert frame_name(arbitration_id) is None
        assert decode_frame(arbitration_id, data) is None


def test_frame_name() -> None:
    assert [frame_name(i) for i in (0x000, 0x080, 0x081, 0x1FF, 0x202, 0x2FF, 0x701)] == [
        "NMT",
        "SYNC",
        "EMCY",
        "FEEDBACK",
        "CURRENT_CMD",
        "STATUS",
        "ANNOUNCE",
    ]
    assert [frame_name(i) for i in (0x180, 0x200, 0x280, 0x700, 0x300, 0x7FF, 0x800)] == [None] * 7


# --------------------------------------------------------------------------- round trips

nodes = st.integers(1, MAX_NODE_ID)
seqs = st.integers(0, 0xFFFF)
i24s = st.integers(*I24)
states = st.sampled_from(ModuleState)
faults = st.integers(0, 0xFF).map(FaultFlag)
grid_currents = st.integers(-(1 << 15), (1 << 15) - 1).map(lambda raw: raw / 10_000)


def host_frames() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.builds(Nmt, st.sampled_from(NmtCommand), st.integers(0, MAX_NODE_ID)),
        st.builds(Sync, seqs),
        st.builds(CurrentCmd, nodes, grid_currents, seqs),
    )


def device_frames(node: st.SearchStrategy[int] = nodes) -> st.SearchStrategy[Any]:
    return st.one_of(
        st.builds(Feedback, node, i24s, i24s, seqs),
        st.builds(Status, node, states, faults, grid_currents, seqs),
        st.builds(Emcy, node, faults, states),
        st.builds(
            Announce,
            node,
            st.integers(0, 15),
            states,
            st.integers(0, 0xFFFF).map(lambda raw: raw / 100),
            st.integers(0, 0xFFFF),
            st.integers(0, 0xFF),
            st.integers(0, 0xFFFF).map(lambda raw: raw / 10_000),
        ),
    )


@given(host_frames())
def test_host_to_device_round_trip(frame: Any) -> None:
    arbitration_id, data = encode_frame(frame)
    assert len(data) == DLC[str(frame_name(arbitration_id))]
    assert decode_host_frame(arbitration_id, data) == frame
    assert decode_device_frame(arbitration_id, data) is None


@given(device_frames())
def test_device_to_host_round_trip(frame: Any) -> None:
    arbitration_id, data = encode_frame(frame)
    assert len(data) == DLC[str(frame_name(arbitration_id))]
    assert decode_device_frame(arbitration_id, data) == frame
    assert decode_host_frame(arbitration_id, data) is None


@given(nodes, st.floats(-3.27684999, 3.27674999), seqs)
def test_current_rounds_to_nearest_step(node: int, current_a: float, seq: int) -> None:
    decoded = decode_host_frame(*encode_current_cmd(node, current_a, seq))
    assert isinstance(decoded, CurrentCmd)
    assert abs(decoded.current_a - current_a) <= 0.5e-4 + 1e-12
    assert decoded.current_a * 10_000 == pytest.approx(round(decoded.current_a * 10_000), abs=1e-9)


@given(st.integers(-(1 << 70), 1 << 70))
def test_wrap_count(count: int) -> None:
    wrapped = wrap_count(count)
    assert I24[0] <= wrapped <= I24[1]
    assert (wrapped - count) % (1 << 24) == 0
    encode_feedback(1, wrapped, wrapped, 0)  # always encodable


def test_wrap_count_examples() -> None:
    assert [wrap_count(x) for x in (0, -1, 1 << 23, (1 << 24) + 5, -(1 << 23) - 1)] == [
        0,
        -1,
        -(1 << 23),
        5,
        I24[1],
    ]


# --------------------------------------------------------------------------- rejection

NAN, INF = math.nan, math.inf
BAD_ENCODES: list[tuple[str, Callable[[], object], str]] = [
    ("NMT", lambda: encode_nmt(9), "command"),  # type: ignore[arg-type]
    ("NMT", lambda: encode_nmt(NmtCommand.ENABLE, 128), "target"),
    ("NMT", lambda: encode_nmt(NmtCommand.ENABLE, -1), "target"),
    ("SYNC", lambda: encode_sync(-1), "seq"),
    ("SYNC", lambda: encode_sync(65536), "seq"),
    ("SYNC", lambda: encode_sync(1.0), "seq"),  # type: ignore[arg-type]
    ("CURRENT_CMD", lambda: encode_current_cmd(2, 5.0, 0), "current 5.0 A outside -3.2768..3.2767 A"),
    ("CURRENT_CMD", lambda: encode_current_cmd(2, -3.27686, 0), "current"),
    ("CURRENT_CMD", lambda: encode_current_cmd(2, NAN, 0), "current"),
    ("CURRENT_CMD", lambda: encode_current_cmd(2, INF, 0), "current"),
    ("CURRENT_CMD", lambda: encode_current_cmd(2, 0.0, 65536), "seq"),
    ("CURRENT_CMD", lambda: encode_current_cmd(0, 0.0, 0), "node 0"),
    ("CURRENT_CMD", lambda: encode_current_cmd(128, 0.0, 0), "node 128"),
    ("CURRENT_CMD", lambda: encode_current_cmd(2.0, 0.0, 0), "node"),  # type: ignore[arg-type]
    ("FEEDBACK", lambda: encode_feedback(1, 1 << 23, 0, 0), "motor_count"),
    ("FEEDBACK", lambda: encode_feedback(1, 0, -(1 << 23) - 1, 0), "link_count"),
    ("FEEDBACK", lambda: encode_feedback(1, 0, 0.5, 0), "link_count"),  # type: ignore[arg-type]
    ("FEEDBACK", lambda: encode_feedback(1, 0, 0, 65536), "seq"),
    ("FEEDBACK", lambda: encode_feedback(200, 0, 0, 0), "node"),
    ("STATUS", lambda: encode_status(1, 7, FaultFlag.NONE, 0.0, 0), "state"),  # type: ignore[arg-type]
    ("STATUS", lambda: encode_status(1, ModuleState.FAULT, FaultFlag(0x10000), 0.0, 0), "faults"),
    ("STATUS", lambda: encode_status(1, ModuleState.FAULT, -1, 0.0, 0), "faults"),  # type: ignore[arg-type]
    ("STATUS", lambda: encode_status(1, ModuleState.FAULT, FaultFlag.NONE, 4.0, 0), "current"),
    ("STATUS", lambda: encode_status(1, ModuleState.FAULT, FaultFlag.NONE, 0.0, -1), "seq"),
    ("EMCY", lambda: encode_emcy(1, FaultFlag.NONE, 4), "state"),  # type: ignore[arg-type]
    ("EMCY", lambda: encode_emcy(1, FaultFlag(0x10000), ModuleState.FAULT), "faults"),
    ("EMCY", lambda: encode_emcy(0, FaultFlag.NONE, ModuleState.FAULT), "node"),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, 655.36, 2000, 17, 0.321), "gear_ratio"),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, -1.0, 2000, 17, 0.321), "gear_ratio"),
    (
        "ANNOUNCE",
        lambda: encode_announce(1, ModuleState.BOOT, 101.0, 65536, 17, 0.321),
        "motor_counts_per_rev",
    ),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, 101.0, 2000, 256, 0.321), "link_bits"),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, 101.0, 2000, 17, 6.6), "torque_constant"),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, 101.0, 2000, 17, NAN), "torque_constant"),
    ("ANNOUNCE", lambda: encode_announce(1, ModuleState.BOOT, 101.0, 2000, 17, 0.3, 16), "protocol_version"),
    ("ANNOUNCE", lambda: encode_announce(1, 4, 101.0, 2000, 17, 0.3), "state"),  # type: ignore[arg-type]
]


@pytest.mark.parametrize(("frame", "encode", "detail"), BAD_ENCODES)
def test_out_of_range_encode_names_the_frame(frame: str, encode: Callable[[], object], detail: str) -> None:
    with pytest.raises(ProtocolError) as info:
        encode()
    assert str(info.value).startswith(frame)
    assert detail in str(info.value)
    assert isinstance(info.value, ValueError)


ENCODERS: list[tuple[str, Callable[..., tuple[int, bytes]], tuple[object, ...]]] = [
    ("NMT", encode_nmt, (NmtCommand.ENABLE, 0)),
    ("SYNC", encode_sync, (1,)),
    ("CURRENT_CMD", encode_current_cmd, (1, 0.5, 1)),
    ("FEEDBACK", encode_feedback, (1, 5, 6, 7)),
    ("STATUS", encode_status, (1, ModuleState.ENABLED, FaultFlag.NONE, 0.5, 1)),
    ("EMCY", encode_emcy, (1, FaultFlag.ESTOP, ModuleState.FAULT)),
    ("ANNOUNCE", encode_announce, (1, ModuleState.BOOT, 101.0, 2000, 17, 0.321, 1)),
]


@pytest.mark.parametrize(("frame", "encode", "good"), ENCODERS)
@pytest.mark.parametrize("junk", [None, "1", [], 1.5, math.nan])
def test_junk_arguments_raise_protocol_error(
    frame: str, encode: Callable[..., tuple[int, bytes]], good: tuple[object, ...], junk: object
) -> None:
    """Whatever a caller passes, the answer is a ProtocolError naming the frame, never TypeError."""
    encode(*good)
    for position in range(len(good)):
        args = list(good)
        args[position] = junk
        if junk == 1.5 and isinstance(good[position], float):
            continue  # a valid physical value
        with pytest.raises(ProtocolError, match=f"^{frame}"):
            encode(*args)


def test_encode_frame_rejects_non_frames() -> None:
    with pytest.raises(ProtocolError):
        encode_frame("SYNC")  # type: ignore[arg-type]


OUR_FRAMES = (
    [(0x000, "NMT"), (0x080, "SYNC"), (0x203, "CURRENT_CMD")],
    [
        (0x083, "EMCY"),
        (0x183, "FEEDBACK"),
        (0x283, "STATUS"),
        (0x703, "ANNOUNCE"),
    ],
)


@pytest.mark.parametrize(
    ("decode", "arbitration_id", "frame"),
    [(decode_host_frame, i, f) for i, f in OUR_FRAMES[0]]
    + [(decode_device_frame, i, f) for i, f in OUR_FRAMES[1]],
)
@pytest.mark.parametrize("length", range(9))
def test_wrong_dlc_names_the_frame(
    decode: Callable[[int, bytes], object], arbitration_id: int, frame: str, length: int
) -> None:
    if length == DLC[frame]:
        return
    with pytest.raises(ProtocolError, match=rf"^{frame}\b.*DLC {length}, expected {DLC[frame]}"):
        decode(arbitration_id, bytes(length))


@pytest.mark.parametrize(
    ("arbitration_id", "hex_data", "message"),
    [
        (0x000, "00 00", "NMT: undefined command 0x00"),
        (0x000, "06 00", "NMT: undefined command 0x06"),
    ],
)
def test_undefined_host_commands_are_rejected(arbitration_id: int, hex_data: str, message: str) -> None:
    """A module must not guess what an undefined NMT command means."""
    with pytest.raises(ProtocolError, match=f"^{message}$"):
        decode_frame(arbitration_id, bytes.fromhex(hex_data))


@pytest.mark.parametrize(
    ("arbitration_id", "hex_data", "expected"),
    [
        # FAULT with OVERTEMPERATURE and the reserved bit 8 (the independent firmware's frame)
        (0x281, "03 00 08 01 00 00 00 00", Status(1, ModuleState.FAULT, FaultFlag(0x108), 0.0, 0)),
        (0x282, "07 00 00 00 00 00 00 00", Status(2, None, FaultFlag.NONE, 0.0, 0, state_raw=7)),
        (0x282, "04 00 00 00 00 00 00 00", Status(2, None, FaultFlag.NONE, 0.0, 0, state_raw=4)),
        (0x085, "00 80 01 00", Emcy(5, FaultFlag(0x8000), ModuleState.DISABLED)),
        (0x085, "00 00 FF 00", Emcy(5, FaultFlag.NONE, None, state_raw=255)),
        (0x77F, "1F 74 27 D0 07 11 8A 0C", Announce(127, 1, None, 101.0, 2000, 17, 0.321, state_raw=15)),
    ],
)
def test_state_reports_with_undefined_values_still_decode(
    arbitration_id: int, hex_data: str, expected: object
) -> None:
    """Decode what you can: a report with a reserved fault bit or a state this version does not know
    is still the module telling the host something, never a frame to drop."""
    assert decode_frame(arbitration_id, bytes.fromhex(hex_data)) == expected


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF))
def test_any_status_word_decodes(fault_word: int, state: int) -> None:
    data = bytes([state, 0]) + fault_word.to_bytes(2, "little") + bytes(4)
    status = decode_device_frame(0x281, data)
    assert isinstance(status, Status)
    assert int(status.faults) == fault_word and status.state_raw == state
    assert (status.state is None) == (state not in {s.value for s in ModuleState})


def test_fault_and_state_names_are_readable() -> None:
    assert fault_names(FaultFlag(0x108)) == "OVERTEMPERATURE+bit8"
    assert fault_names(FaultFlag.WATCHDOG | FaultFlag.ESTOP) == "WATCHDOG+ESTOP"
    assert fault_names(FaultFlag.NONE) == "none"
    assert state_name(None, 7) == "undefined(7)" and state_name(ModuleState.FAULT, 3) == "FAULT"


def test_nmt_target_is_decoded_whatever_it_is() -> None:
    """Which targets a device obeys is the device's business, not the codec's."""
    assert decode_host_frame(0x000, bytes.fromhex("01 C8")) == Nmt(NmtCommand.ENABLE, 200)


# --------------------------------------------------------------------------- struct == cantools


def signals_of(frame: Any) -> tuple[str, dict[str, int | float]]:
    """The DBC message name and physical signal values that describe `frame`."""

    def fault_bits(flags: FaultFlag) -> dict[str, int | float]:
        return {FAULT_SIGNAL_PREFIX + str(f.name): int(f in flags) for f in FaultFlag if f.value}

    match frame:
        case Nmt(command, target):
            return "NMT", {"Command": int(command), "TargetNode": target}
        case Sync(seq):
            return "SYNC", {"Seq": seq}
        case CurrentCmd(node, current_a, seq):
            return message_name("CURRENT_CMD", node), {"Current": current_a, "Seq": seq}
        case Feedback(node, motor, link, seq):
            return message_name("FEEDBACK", node), {"MotorCount": motor, "LinkCount": link, "Seq": seq}
        case Status(node, state, flags, current_a, seq):
            signals = {"State": int(state or 0), "Current": current_a, "Seq": seq, **fault_bits(flags)}
            return message_name("STATUS", node), signals
        case Emcy(node, flags, state):
            return message_name("EMCY", node), {"State": int(state or 0), **fault_bits(flags)}
        case Announce(node, version, state, gear, counts, link_bits, kt):
            signals = {
                "State": int(state or 0),
                "ProtocolVersion": version,
                "GearRatio": gear,
                "MotorCountsPerRev": counts,
                "LinkBits": link_bits,
                "TorqueConstant": kt,
            }
            return message_name("ANNOUNCE", node), signals
    raise AssertionError(frame)


dbc_nodes = st.integers(1, DBC_MAX_NODE)
any_currents = st.floats(-3.2768, 3.2767)


def any_float_frames() -> st.SearchStrategy[Any]:
    """Frames with arbitrary (off-grid) floats inside the DBC's physical ranges."""
    return st.one_of(
        st.builds(CurrentCmd, dbc_nodes, any_currents, seqs),
        st.builds(Status, dbc_nodes, states, faults, any_currents, seqs),
        st.builds(
            Announce,
            dbc_nodes,
            st.integers(0, 15),
            states,
            st.floats(0, 655.35),
            st.integers(0, 0xFFFF),
            st.integers(0, 0xFF),
            st.floats(0, 6.5535),
        ),
    )


@given(
    host_frames().filter(lambda f: getattr(f, "node", 1) <= DBC_MAX_NODE)
    | device_frames(dbc_nodes)
    | any_float_frames()
)
def test_struct_path_equals_cantools(frame: Any) -> None:
    db = load_database()
    name, signals = signals_of(frame)
    message = db.get_message_by_name(name)
    arbitration_id, data = encode_frame(frame)
    assert arbitration_id == message.frame_id
    assert data == message.encode(signals, strict=True)

    decoded = message.decode(data, decode_choices=False)
    assert isinstance(decoded, dict)
    assert decoded.keys() == signals.keys()
    ours = decode_frame(arbitration_id, data)
    _, our_signals = signals_of(ours)
    for key, value in decoded.items():
        # cantools scales with raw * 0.0001, we divide by 10000: equal within one ulp.
        assert our_signals[key] == pytest.approx(value, rel=1e-15, abs=1e-15), key


def test_public_structs_match_dlc() -> None:
    assert {name: s.size for name, s in codec.STRUCTS.items()} == DLC
    assert all(s.format.startswith("<") for s in codec.STRUCTS.values())
