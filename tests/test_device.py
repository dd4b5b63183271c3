"""The firmware twin against protocol.md, in simulated time (pure and fast: no bus, no clock)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import (
    Announce,
    CurrentCmd,
    DeviceFrame,
    Emcy,
    Feedback,
    Nmt,
    ProtocolError,
    Status,
    decode_device_frame,
    decode_host_frame,
    encode_current_cmd,
    encode_nmt,
    encode_sync,
)
from drivers.protocol import PROTOCOL_VERSION, SEQ_MODULO, FaultFlag, ModuleState, NmtCommand
from virtual_bus.device import FirmwareTwin, Frame, ModuleIdentity

NODE = 3
OTHER = 4
LIMIT_A = 1.5
IDENTITY = ModuleIdentity(
    gear_ratio=101.0, motor_counts_per_rev=2000, link_bits=17, torque_constant_nm_per_a=0.321
)
DT_S = 0.00025  # physics step: the emulator ticks the twin this often

E, D, F = ModuleState.ENABLED, ModuleState.DISABLED, ModuleState.FAULT


@dataclass
class RecordingPort:
    """A real ModulePort: settable encoders, and a log of everything the twin drove."""

    motor: int = 0
    link: int = 0
    currents_a: list[float] = field(default_factory=list)
    brakes: list[bool] = field(default_factory=list)

    def read_encoders(self) -> tuple[int, int]:
        return self.motor, self.link

    def apply_current(self, current_a: float) -> None:
        self.currents_a.append(current_a)

    def set_brake(self, engaged: bool) -> None:
        self.brakes.append(engaged)

    def measured_current_a(self) -> float:
        return self.current_a

    @property
    def current_a(self) -> float:
        return self.currents_a[-1] if self.currents_a else 0.0

    @property
    def brake(self) -> bool:
        return self.brakes[-1] if self.brakes else True


def decode(frames: list[Frame]) -> list[DeviceFrame]:
    out = []
    for arbitration_id, data in frames:
        msg = decode_device_frame(arbitration_id, data)
        assert msg is not None, (hex(arbitration_id), data)
        assert msg.node == NODE
        out.append(msg)
    return out


def kinds(frames: list[Frame]) -> list[str]:
    return [type(m).__name__.upper() for m in decode(frames)]


def make(status_every: int = 10) -> tuple[FirmwareTwin, RecordingPort]:
    port = RecordingPort()
    return FirmwareTwin(NODE, IDENTITY, port, current_limit_a=LIMIT_A, status_every=status_every), port


def nmt(twin: FirmwareTwin, command: NmtCommand, now_s: float, target: int = NODE) -> list[Frame]:
    return twin.handle(*encode_nmt(command, target), now_s)


def sync(twin: FirmwareTwin, seq: int, now_s: float) -> list[Frame]:
    return twin.handle(*encode_sync(seq), now_s)


def cmd(twin: FirmwareTwin, current_a: float, seq: int, now_s: float, node: int = NODE) -> list[Frame]:
    return twin.handle(*encode_current_cmd(node, current_a, seq), now_s)


def booted(state: ModuleState = D) -> tuple[FirmwareTwin, RecordingPort]:
    twin, port = make()
    twin.boot(0.0)
    if state is E:
        nmt(twin, NmtCommand.ENABLE, 0.0)
    elif state is F:
        nmt(twin, NmtCommand.ESTOP, 0.0)
    assert twin.state is state
    return twin, port


def statuses(frames: list[Frame]) -> list[Status]:
    return [m for m in decode(frames) if isinstance(m, Status)]


def emcy_then_status(frames: list[Frame]) -> tuple[Emcy, Status]:
    emcy, status = decode(frames)
    assert isinstance(emcy, Emcy) and isinstance(status, Status)
    return emcy, status


# ----------------------------------------------------------------------------- state machine

# (start, command, end, frames sent). FAULT here is an ESTOP fault.
TRANSITIONS = [
    (D, NmtCommand.ENABLE, E, ["STATUS"]),
    (D, NmtCommand.DISABLE, D, []),
    (D, NmtCommand.ESTOP, F, ["EMCY", "STATUS"]),
    (D, NmtCommand.CLEAR_FAULT, D, []),
    (D, NmtCommand.IDENTIFY, D, ["ANNOUNCE"]),
    (E, NmtCommand.ENABLE, E, []),
    (E, NmtCommand.DISABLE, D, ["STATUS"]),
    (E, NmtCommand.ESTOP, F, ["EMCY", "STATUS"]),
    (E, NmtCommand.CLEAR_FAULT, E, []),
    (E, NmtCommand.IDENTIFY, E, ["ANNOUNCE"]),
    (F, NmtCommand.ENABLE, F, ["STATUS"]),  # refused, STATUS carries the fault
    (F, NmtCommand.DISABLE, F, []),  # latched until CLEAR_FAULT
    (F, NmtCommand.ESTOP, F, []),  # not a new fault: no second EMCY
    (F, NmtCommand.CLEAR_FAULT, D, ["STATUS"]),
    (F, NmtCommand.IDENTIFY, F, ["ANNOUNCE"]),
]


@pytest.mark.parametrize("target", [NODE, 0])
@pytest.mark.parametrize(("start", "command", "end", "sent"), TRANSITIONS)
def test_nmt_transitions(
    start: ModuleState, command: NmtCommand, end: ModuleState, sent: list[str], target: int
) -> None:
    twin, port = booted(start)
    out = nmt(twin, command, 0.001, target)
    assert twin.state is end
    assert kinds(out) == sent
    for msg in decode(out):
        if isinstance(msg, Status | Emcy | Announce):
            assert msg.state is end
    assert port.brake == (end is not E)
    assert port.current_a == 0.0
    assert (twin.faults != FaultFlag.NONE) == (end is F)


@pytest.mark.parametrize(("start", "command", "end", "sent"), TRANSITIONS)
def test_nmt_for_another_node_is_ignored(
    start: ModuleState, command: NmtCommand, end: ModuleState, sent: list[str]
) -> None:
    twin, port = booted(start)
    before = (twin.faults, list(port.currents_a), list(port.brakes), twin.counters.ignored_frames)
    assert nmt(twin, command, 0.001, OTHER) == []
    assert twin.state is start
    assert (twin.faults, port.currents_a, port.brakes) == before[:3]
    assert twin.counters.ignored_frames == before[3] + 1


def test_boot_announces_then_disables() -> None:
    twin, port = make()
    out = twin.boot(0.0)
    announce, status = decode(out)
    assert announce == Announce(NODE, PROTOCOL_VERSION, ModuleState.BOOT, 101.0, 2000, 17, 0.321)
    assert status == Status(NODE, D, FaultFlag.NONE, 0.0, 0)
    assert twin.state is D
    assert port.brake is True and port.current_a == 0.0


def test_frames_before_boot_are_ignored() -> None:
    twin, port = make()
    assert twin.handle(*encode_nmt(NmtCommand.ENABLE), 0.0) == []
    assert twin.handle(*encode_sync(0), 0.0) == []
    assert twin.tick(5.0) == []
    assert twin.state is ModuleState.BOOT
    assert port.currents_a == [] and port.brakes == []
    assert twin.counters.ignored_frames == 2


def test_every_exit_from_enabled_applies_zero_current_and_brakes() -> None:
    exits: list[Callable[[FirmwareTwin, float], list[Frame]]] = [
        lambda t, now: nmt(t, NmtCommand.DISABLE, now),
        lambda t, now: nmt(t, NmtCommand.ESTOP, now),
        lambda t, now: t.inject_fault(FaultFlag.ENCODER, now),
        lambda t, now: t.tick(now + 0.1),  # watchdog
    ]
    for leave in exits:
        twin, port = booted(E)
        sync(twin, 7, 0.001)
        cmd(twin, 0.8, 7, 0.001)
        sync(twin, 8, 0.0015)  # applied at the next SYNC
        assert port.current_a == 0.8 and port.brake is False
        out = leave(twin, 0.002)
        assert twin.state is not E
        assert port.current_a == 0.0 and port.brake is True
        assert twin.applied_current_a == 0.0
        assert statuses(out)[-1].current_a == 0.0


def test_current_cmd_needs_enabled() -> None:
    for state in (D, F):
        twin, port = booted(state)
        sync(twin, 1, 0.0)
        assert cmd(twin, 0.5, 1, 0.0) == []
        assert 0.5 not in port.currents_a
        assert twin.counters.commands_not_enabled == 1
        assert twin.counters.applied_commands == 0


def test_current_cmd_for_another_node_is_ignored() -> None:
    twin, port = booted(E)
    sync(twin, 1, 0.0)
    cmd(twin, 0.5, 1, 0.0, node=OTHER)
    assert 0.5 not in port.currents_a
    assert twin.counters.ignored_frames == 1


# ----------------------------------------------------------------------------- watchdog


def run_ticks(twin: FirmwareTwin, first_step: int, last_step: int) -> tuple[float | None, list[Frame]]:
    """Tick at every DT_S step in [first_step, last_step]; return the time of the first fault."""
    for k in range(first_step, last_step + 1):
        now = k * DT_S
        out = twin.tick(now)
        if twin.state is F:
            return now, out
    return None, []


def test_watchdog_fires_20ms_after_last_applied_command_and_latches() -> None:
    twin, port = booted(E)
    # 100 ms of a healthy 1 kHz cycle with 4 physics ticks per period: no fault.
    for cycle in range(100):
        step = cycle * 4
        sync(twin, cycle, step * DT_S)
        cmd(twin, 0.1, cycle, step * DT_S + 0.0001)
        assert run_ticks(twin, step + 1, step + 3)[0] is None
    # each command takes effect at the next SYNC: the last one (cycle 99) never does
    last_cmd_s = 99 * 4 * DT_S
    assert twin.counters.applied_commands == 99
    assert twin.pending == (0.1, 99)
    fault_s, out = run_ticks(twin, 400, 400 + 200)
    assert fault_s is not None
    assert 0.019 <= fault_s - last_cmd_s <= 0.021
    emcy, status = emcy_then_status(out)
    assert emcy == Emcy(NODE, FaultFlag.WATCHDOG, F)
    assert status.state is F and status.faults == FaultFlag.WATCHDOG and status.current_a == 0.0
    assert port.current_a == 0.0 and port.brake is True
    assert twin.counters.watchdog_trips == 1

    # Latched: commands flowing again, time passing, ENABLE: still FAULT.
    now = fault_s
    for seq in range(100, 110):
        now += 0.001
        sync(twin, seq, now)
        cmd(twin, 0.2, seq, now)
    twin.tick(now + 5.0)
    assert twin.state is F
    assert kinds(nmt(twin, NmtCommand.ENABLE, now)) == ["STATUS"]
    assert twin.state is F and twin.faults == FaultFlag.WATCHDOG
    assert 0.2 not in port.currents_a
    assert kinds(nmt(twin, NmtCommand.CLEAR_FAULT, now)) == ["STATUS"]
    assert twin.state is D
    nmt(twin, NmtCommand.ENABLE, now)
    assert twin.state is E


def test_watchdog_measures_from_enable_without_any_command() -> None:
    twin, _ = booted(D)
    enable_step = 40
    nmt(twin, NmtCommand.ENABLE, enable_step * DT_S)
    fault_s, _ = run_ticks(twin, enable_step + 1, enable_step + 200)
    assert fault_s is not None
    assert 0.019 <= fault_s - enable_step * DT_S <= 0.021


def test_watchdog_is_checked_in_handle_too() -> None:
    """No tick() at all: a command 30 ms late finds the module already faulted, not applied."""
    twin, port = booted(E)
    sync(twin, 5, 0.0)
    cmd(twin, 0.3, 5, 0.0)
    out = sync(twin, 6, 0.030)
    assert twin.state is F and twin.faults == FaultFlag.WATCHDOG
    assert kinds(out) == ["EMCY", "STATUS", "FEEDBACK"]
    cmd(twin, 0.4, 6, 0.030)
    assert 0.4 not in port.currents_a and port.current_a == 0.0


def test_stale_commands_do_not_feed_the_watchdog() -> None:
    twin, port = booted(E)
    for ms in range(30):
        sync(twin, ms, ms * 0.001)
        cmd(twin, 0.3, (ms + 100) % SEQ_MODULO, ms * 0.001)  # never a recent sequence
        if twin.state is F:
            break
    assert twin.state is F and twin.faults == FaultFlag.WATCHDOG
    assert 0.3 not in port.currents_a
    assert twin.counters.stale_commands == 20  # ms 0..19; the 20 ms SYNC trips first


# ----------------------------------------------------------------------------- sequence check


@pytest.mark.parametrize(
    ("sync_seq", "cmd_seq", "applied"),
    [
        (10, 10, True),
        (10, 9, True),  # one cycle of slack
        (10, 8, False),
        (10, 11, False),  # a command from the future
        (0, 65535, True),  # wrap: 65535 is "the one before" 0
        (0, 0, True),
        (65535, 65535, True),
        (65535, 65534, True),
        (65535, 0, False),
        (0, 65534, False),
    ],
)
def test_sequence_check(sync_seq: int, cmd_seq: int, applied: bool) -> None:
    twin, port = booted(E)
    sync(twin, sync_seq, 0.0)
    cmd(twin, 0.25, cmd_seq, 0.0)
    assert port.current_a == 0.0  # nothing acts before the next SYNC
    sync(twin, (sync_seq + 1) % SEQ_MODULO, 0.001)
    assert (port.current_a == 0.25) is applied
    assert twin.counters.applied_commands == int(applied)
    assert twin.counters.stale_commands == int(not applied)
    status = statuses(nmt(twin, NmtCommand.DISABLE, 0.0))[0]
    assert bool(status.faults & FaultFlag.STALE_COMMAND) is not applied
    assert status.faults & ~FaultFlag.STALE_COMMAND == FaultFlag.NONE
    assert twin.state is D


def test_seq_wraps_through_65535_in_a_running_cycle() -> None:
    twin, port = booted(E)
    for i in range(10):
        seq = (65530 + i) % SEQ_MODULO
        sync(twin, seq, i * 0.001)
        cmd(twin, 0.01 * (i + 1), seq, i * 0.001 + 0.0002)
    assert twin.counters.applied_commands == 9 and twin.counters.stale_commands == 0
    assert twin.last_applied_seq == 2 and port.current_a == pytest.approx(0.09)
    sync(twin, 4, 0.010)
    assert twin.counters.applied_commands == 10
    assert twin.last_applied_seq == 3
    assert port.current_a == pytest.approx(0.1)


def test_a_command_takes_effect_at_the_next_sync_and_the_latest_one_wins() -> None:
    """Synchronous actuation: where in the period a command lands does not change when it acts."""
    twin, port = booted(E)
    sync(twin, 10, 0.0)
    cmd(twin, 0.2, 10, 0.0001)
    cmd(twin, 0.3, 10, 0.0009)  # a second command for the same SYNC replaces the pending one
    assert port.current_a == 0.0 and twin.pending == (0.3, 10)
    sync(twin, 11, 0.001)
    assert port.current_a == 0.3 and twin.last_applied_seq == 10
    sync(twin, 12, 0.002)  # no command for SYNC 11: the current is held
    assert port.current_a == 0.3 and twin.counters.applied_commands == 1
    cmd(twin, -0.1, 11, 0.0021)  # late (answers SYNC 11 after SYNC 12): one cycle of slack
    sync(twin, 13, 0.003)
    assert port.current_a == -0.1 and twin.last_applied_seq == 11


def test_command_before_any_sync_is_stale() -> None:
    twin, port = booted(E)
    cmd(twin, 0.25, 0, 0.0)
    assert twin.counters.stale_commands == 1 and port.current_a == 0.0


def test_stale_flag_is_reported_once_then_cleared() -> None:
    twin, _ = booted(E)
    sync(twin, 1, 0.0)
    cmd(twin, 0.1, 50, 0.0)
    assert FaultFlag.STALE_COMMAND in statuses(nmt(twin, NmtCommand.DISABLE, 0.0))[0].faults
    assert statuses(nmt(twin, NmtCommand.ENABLE, 0.0))[0].faults == FaultFlag.NONE


# ----------------------------------------------------------------------------- ESTOP, faults, EMCY


def test_estop_is_latched() -> None:
    twin, port = booted(E)
    sync(twin, 1, 0.0)
    cmd(twin, 1.0, 1, 0.0)
    sync(twin, 2, 0.0005)
    assert port.current_a == 1.0
    emcy, status = decode(nmt(twin, NmtCommand.ESTOP, 0.001, target=0))
    assert emcy == Emcy(NODE, FaultFlag.ESTOP, F)
    assert status == Status(NODE, F, FaultFlag.ESTOP, 0.0, 1)
    assert port.current_a == 0.0
    for now in (0.002, 0.5, 3.0):
        twin.tick(now)
        (refused,) = decode(nmt(twin, NmtCommand.ENABLE, now))
        assert refused == Status(NODE, F, FaultFlag.ESTOP, 0.0, 1)
        assert nmt(twin, NmtCommand.DISABLE, now) == []
        assert twin.state is F
    sync(twin, 3, 3.0)
    cmd(twin, 1.0, 3, 3.0)
    sync(twin, 4, 3.0)
    assert port.current_a == 0.0
    (cleared,) = decode(nmt(twin, NmtCommand.CLEAR_FAULT, 3.0))
    assert cleared == Status(NODE, D, FaultFlag.NONE, 0.0, 1)


def test_clear_fault_blocked_while_condition_persists() -> None:
    twin, port = booted(E)
    twin.set_fault_condition(FaultFlag.OVERTEMPERATURE, True)
    emcy, status = emcy_then_status(twin.inject_fault(FaultFlag.OVERTEMPERATURE, 0.0))
    assert emcy == Emcy(NODE, FaultFlag.OVERTEMPERATURE, F)
    assert status.state is F and port.current_a == 0.0
    for now in (0.1, 0.2):
        (refused,) = decode(nmt(twin, NmtCommand.CLEAR_FAULT, now))
        assert refused == Status(NODE, F, FaultFlag.OVERTEMPERATURE, 0.0, 0)
        assert twin.state is F
    twin.set_fault_condition(FaultFlag.OVERTEMPERATURE, False)
    assert twin.fault_conditions == FaultFlag.NONE
    assert kinds(nmt(twin, NmtCommand.CLEAR_FAULT, 0.3)) == ["STATUS"]
    assert twin.state is D and twin.faults == FaultFlag.NONE


def test_clear_fault_blocked_by_any_active_condition() -> None:
    twin, _ = booted(F)  # ESTOP
    twin.set_fault_condition(FaultFlag.ENCODER | FaultFlag.LIMIT, True)
    twin.set_fault_condition(FaultFlag.ENCODER, False)
    nmt(twin, NmtCommand.CLEAR_FAULT, 0.0)
    assert twin.state is F
    twin.set_fault_condition(FaultFlag.LIMIT, False)
    nmt(twin, NmtCommand.CLEAR_FAULT, 0.0)
    assert twin.state is D


def test_emcy_once_per_new_fault() -> None:
    twin, _ = booted(E)
    assert kinds(twin.inject_fault(FaultFlag.OVERTEMPERATURE, 0.0)) == ["EMCY", "STATUS"]
    assert twin.inject_fault(FaultFlag.OVERTEMPERATURE, 0.001) == []
    (emcy,) = decode(twin.inject_fault(FaultFlag.ENCODER, 0.002))  # new bit, state unchanged
    assert emcy == Emcy(NODE, FaultFlag.OVERTEMPERATURE | FaultFlag.ENCODER, F)
    (emcy,) = decode(nmt(twin, NmtCommand.ESTOP, 0.003))
    assert emcy == Emcy(NODE, FaultFlag.OVERTEMPERATURE | FaultFlag.ENCODER | FaultFlag.ESTOP, F)
    assert nmt(twin, NmtCommand.ESTOP, 0.004) == []
    assert twin.inject_fault(FaultFlag.ENCODER | FaultFlag.ESTOP, 0.005) == []
    assert twin.counters.emcy_sent == 3
    # After a clear the same fault is new again.
    nmt(twin, NmtCommand.CLEAR_FAULT, 0.006)
    assert kinds(twin.inject_fault(FaultFlag.OVERTEMPERATURE, 0.007)) == ["EMCY", "STATUS"]


def test_inject_fault_rejects_undefined_bits_and_pre_boot() -> None:
    twin, _ = make()
    with pytest.raises(RuntimeError):
        twin.inject_fault(FaultFlag.ENCODER, 0.0)
    twin.boot(0.0)
    with pytest.raises(ValueError, match="undefined fault bits"):
        twin.inject_fault(FaultFlag(0x100), 0.0)
    assert twin.state is D


# ----------------------------------------------------------------------------- current limit


@pytest.mark.parametrize(
    ("command_a", "applied_a", "flagged"),
    [
        (1.0, 1.0, False),
        (1.5, 1.5, False),  # exactly the limit is not "beyond" it
        (-1.5, -1.5, False),
        (1.5001, 1.5, True),
        (2.0, 1.5, True),
        (-3.2768, -1.5, True),  # most negative i16
        (3.2767, 1.5, True),
    ],
)
def test_current_clamp_and_overcurrent(command_a: float, applied_a: float, flagged: bool) -> None:
    twin, port = booted(E)
    sync(twin, 1, 0.0)
    cmd(twin, command_a, 1, 0.0)
    sync(twin, 2, 0.0002)
    assert port.current_a == applied_a
    assert twin.state is E  # OVERCURRENT is not a latched fault
    assert twin.faults == FaultFlag.NONE
    out: list[Frame] = []
    for seq in range(3, 11):  # the 10th SYNC carries STATUS
        out = sync(twin, seq, 0.0001 * seq)
    (status,) = statuses(out)
    assert status == Status(NODE, E, FaultFlag.OVERCURRENT if flagged else FaultFlag.NONE, applied_a, 1)
    assert twin.counters.clamped_commands == int(flagged)
    # Reported once, not latched: after in-range commands the 20th SYNC's STATUS is clean.
    for seq in range(11, 21):
        out = sync(twin, seq, 0.0001 * seq)
        cmd(twin, 0.5, seq, 0.0001 * seq)
    (status,) = statuses(out)
    assert status == Status(NODE, E, FaultFlag.NONE, 0.5, 19)


# ----------------------------------------------------------------------------- SYNC / STATUS / FEEDBACK


def test_status_every_10th_sync_after_feedback() -> None:
    twin, port = booted(E)
    with_status = []
    for i in range(1, 36):
        port.motor, port.link = i, -i
        out = sync(twin, i % SEQ_MODULO, i * 0.001)
        cmd(twin, 0.0, i, i * 0.001)
        names = kinds(out)
        assert names[0] == "FEEDBACK"
        assert decode(out)[0] == Feedback(NODE, i, -i, i)
        if "STATUS" in names:
            assert names == ["FEEDBACK", "STATUS"]
            with_status.append(i)
        else:
            assert names == ["FEEDBACK"]
    assert with_status == [10, 20, 30]


def test_status_period_is_configurable_and_counts_from_boot() -> None:
    twin, _ = make(status_every=3)
    twin.boot(0.0)
    sent = [i for i in range(1, 10) if "STATUS" in kinds(sync(twin, 100 + i, 0.0))]
    assert sent == [3, 6, 9]
    twin.boot(1.0)  # power cycle restarts the phase
    sent = [i for i in range(1, 7) if "STATUS" in kinds(sync(twin, i, 1.0))]
    assert sent == [3, 6]


def test_feedback_in_every_state_and_status_reports_applied_current_and_seq() -> None:
    twin, port = booted(D)
    assert kinds(sync(twin, 1, 0.0)) == ["FEEDBACK"]
    nmt(twin, NmtCommand.ENABLE, 0.0)
    sync(twin, 2, 0.0005)
    cmd(twin, -0.7321, 2, 0.0006)
    sync(twin, 3, 0.0015)
    cmd(twin, 0.9, 1, 0.0016)  # stale: not applied, seq stays 2
    (status,) = statuses(nmt(twin, NmtCommand.ESTOP, 0.002))
    assert status == Status(NODE, F, FaultFlag.ESTOP | FaultFlag.STALE_COMMAND, 0.0, 2)
    assert port.currents_a[-2:] == [-0.7321, 0.0]
    assert kinds(sync(twin, 4, 0.003)) == ["FEEDBACK"]


@pytest.mark.parametrize(
    ("raw", "wire"),
    [
        (0, 0),
        (2**23 - 1, 2**23 - 1),
        (2**23, -(2**23)),
        (2**24 + 5, 5),
        (-(2**23) - 1, 2**23 - 1),
        (-(2**40) - 7, -7),
    ],
)
def test_feedback_counts_wrap_to_i24(raw: int, wire: int) -> None:
    twin, port = booted(D)
    port.motor, port.link = raw, -raw
    (feedback,) = decode(sync(twin, 77, 0.0))
    assert feedback == Feedback(NODE, wire, ((-raw + 2**23) % 2**24) - 2**23, 77)


# ----------------------------------------------------------------------------- ANNOUNCE


def test_announce_at_boot_identify_and_every_second() -> None:
    twin, _ = make()
    identity = Announce(NODE, PROTOCOL_VERSION, ModuleState.BOOT, 101.0, 2000, 17, 0.321)
    assert decode(twin.boot(0.0))[0] == identity
    announce_times = []
    for k in range(1, int(3.5 / DT_S) + 1):
        now = k * DT_S
        for msg in decode(twin.tick(now)):
            assert isinstance(msg, Announce)
            assert msg == Announce(NODE, PROTOCOL_VERSION, D, 101.0, 2000, 17, 0.321)
            announce_times.append(now)
    assert announce_times == pytest.approx([1.0, 2.0, 3.0], abs=DT_S)

    nmt(twin, NmtCommand.ENABLE, 3.5)
    for target in (0, NODE):
        (announce,) = decode(nmt(twin, NmtCommand.IDENTIFY, 3.5, target))
        assert announce == Announce(NODE, PROTOCOL_VERSION, E, 101.0, 2000, 17, 0.321)
    assert nmt(twin, NmtCommand.IDENTIFY, 3.5, OTHER) == []


def test_late_tick_sends_one_announce_not_a_burst() -> None:
    twin, _ = booted(D)
    assert kinds(twin.tick(1.0004)) == ["ANNOUNCE"]  # a late tick does not shift the 1 s grid
    assert twin.tick(1.9999) == []
    assert kinds(twin.tick(2.0)) == ["ANNOUNCE"]
    assert kinds(twin.tick(10.3)) == ["ANNOUNCE"]
    assert twin.tick(10.31) == []
    assert twin.tick(11.2) == []
    assert kinds(twin.tick(11.3)) == ["ANNOUNCE"]


def test_identity_that_the_wire_cannot_carry_fails_at_construction() -> None:
    bad = ModuleIdentity(
        gear_ratio=1000.0, motor_counts_per_rev=2000, link_bits=17, torque_constant_nm_per_a=0.3
    )
    with pytest.raises(ProtocolError, match="gear_ratio"):
        FirmwareTwin(NODE, bad, RecordingPort(), current_limit_a=LIMIT_A)
    with pytest.raises(ValueError, match="current_limit_a"):
        FirmwareTwin(NODE, IDENTITY, RecordingPort(), current_limit_a=0.0)
    with pytest.raises(ValueError, match="node ID"):
        FirmwareTwin(0, IDENTITY, RecordingPort(), current_limit_a=LIMIT_A)


def test_next_deadline_tracks_watchdog_and_announce() -> None:
    twin, _ = booted(D)
    assert twin.next_deadline_s() == pytest.approx(1.0)
    nmt(twin, NmtCommand.ENABLE, 0.5)
    assert twin.next_deadline_s() == pytest.approx(0.52)


# ----------------------------------------------------------------------------- garbage


def is_for_this_node(arbitration_id: int, data: bytes) -> bool:
    """The oracle is the codec: a decodable host frame addressed to NODE (or to all)."""
    try:
        msg = decode_host_frame(arbitration_id, data)
    except ProtocolError:
        return False
    if isinstance(msg, Nmt):
        return msg.target in (0, NODE)
    if isinstance(msg, CurrentCmd):
        return msg.node == NODE
    return msg is not None  # SYNC


raw_frames = st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
# Frames near our identifiers are far likelier to hit edge cases than uniform 11-bit IDs.
near_frames = st.tuples(
    st.sampled_from([0x000, 0x080, 0x200, 0x200 + NODE, 0x200 + OTHER, 0x27F, 0x280 + NODE, 0x700 + NODE]),
    st.binary(min_size=0, max_size=8),
)
any_frame = st.one_of(raw_frames, near_frames)


@settings(max_examples=300, deadline=None)
@given(start=st.sampled_from([D, E, F]), frame=any_frame)
def test_garbage_never_raises_and_changes_nothing_unless_valid(start: ModuleState, frame: Frame) -> None:
    twin, port = booted(start)
    sync(twin, 0, 0.0)
    before = (twin.state, twin.faults, list(port.currents_a), list(port.brakes))
    ignored = twin.counters.ignored_frames
    out = twin.handle(frame[0], frame[1], 0.001)
    decode(out)  # whatever it sends is a valid frame of ours
    if not is_for_this_node(*frame):
        assert out == []
        assert (twin.state, twin.faults, port.currents_a, port.brakes) == before
        assert twin.counters.ignored_frames == ignored + 1


@settings(max_examples=150, deadline=None)
@given(
    frames=st.lists(
        st.one_of(
            any_frame,
            st.tuples(st.just(0x000), st.binary(min_size=2, max_size=2)),
            st.builds(lambda c, t: encode_nmt(c, t), st.sampled_from(NmtCommand), st.sampled_from([0, NODE])),
            st.builds(lambda s: encode_sync(s), st.integers(0, 3)),
            st.builds(
                lambda i, s: encode_current_cmd(NODE, i, s),
                st.floats(-3.2768, 3.2767, allow_nan=False),
                st.integers(0, 3),
            ),
        ),
        max_size=40,
    )
)
def test_invariants_hold_under_any_frame_sequence(frames: list[Frame]) -> None:
    twin, port = booted(D)
    for k, (arbitration_id, data) in enumerate(frames):
        now = k * 0.002  # slow enough that the watchdog can fire mid-sequence
        decode(twin.handle(arbitration_id, data, now) + twin.tick(now))
        assert port.brake == (twin.state is not E)
        assert (twin.faults != FaultFlag.NONE) == (twin.state is F)
        assert abs(port.current_a) <= LIMIT_A
        assert twin.applied_current_a == port.current_a
        if twin.state is not E:
            assert port.current_a == 0.0
