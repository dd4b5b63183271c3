"""The robot is never powered without the daemon knowing (issue #11).

Lockstep on python-can's `virtual` bus, so reactions are counted in cycles: each test puts a real
third endpoint (another master, a wrong firmware, an unconfigured module) on the same bus.
"""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest
from support import lockstep_sim
from test_faults import _enabled, _until

from drivers.codec import encode_current_cmd, encode_nmt, encode_status, encode_sync
from drivers.protocol import FaultFlag, ModuleState, NmtCommand
from service.clock import LockstepClock
from service.harness.lockstep import Sim
from service.loop import EnableRefused, RobotState
from service.recording import RecordingSink
from virtual_bus.device import FirmwareTwin
from virtual_bus.ports import SyntheticPort


def _sim(*overrides: str) -> Sim:
    return lockstep_sim(*overrides, sink=RecordingSink(10_000, 2))


@pytest.fixture
def intruder(sim: Sim) -> Iterator[can.BusABC]:
    """Another process's endpoint on the robot's bus."""
    bus = can.Bus(interface=sim.interface, channel=sim.channel)
    yield bus
    bus.shutdown()


def _send(bus: can.BusABC, frame: tuple[int, bytes]) -> None:
    bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))


def _events(sim: Sim, kind: str) -> list[str]:
    sink = sim.loop.sink
    assert isinstance(sink, RecordingSink)
    return [m for k, m, _ in sink.events if k == kind]


def _estops(sim: Sim) -> int:
    return sum(tr.faults & FaultFlag.ESTOP != 0 for tr in sim.emulator.transitions)


# -- another master -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("frame", "named"),
    [
        (encode_nmt(NmtCommand.ENABLE, 1), "NMT ENABLE to node 1"),
        (encode_sync(7), "SYNC seq 7"),
        (encode_current_cmd(1, 0.5, 7), "CURRENT_CMD +0.5000 A to node 1"),
    ],
)
def test_another_masters_frame_while_disabled_stops_the_robot(
    sim: Sim, intruder: can.BusABC, frame: tuple[int, bytes], named: str
) -> None:
    for _ in range(5):
        sim.loop.run_once()
    _send(intruder, frame)
    assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 3) == 1
    assert named in sim.loop.fault_cause and "another master" in sim.loop.fault_cause
    assert any(named in m for m in _events(sim, "fault"))
    for _ in range(3):
        sim.loop.run_once()
    assert all(t.state is ModuleState.FAULT for t in sim.emulator.twins)  # ESTOP went out on the wire
    with pytest.raises(EnableRefused):  # latched until a person clears it
        sim.loop.request_enable()


@pytest.mark.parametrize(
    "frame",
    [encode_current_cmd(105, 0.5, 7), encode_nmt(NmtCommand.ENABLE, 105), (0x080, b"\x01\x02\x03")],
    ids=["CURRENT_CMD for another node", "NMT for another node", "malformed SYNC"],
)
def test_frames_our_modules_would_not_act_on_are_only_counted(
    sim: Sim, intruder: can.BusABC, frame: tuple[int, bytes]
) -> None:
    _enabled(sim)
    _send(intruder, frame)
    for _ in range(3):
        sim.loop.run_once()
    assert sim.loop.state is RobotState.ENABLED
    assert sim.loop.bus.counters.foreign_frames == 1 and sim.loop.bus.counters.other_master_frames == 0


def test_another_master_while_enabled_is_stopped_within_one_cycle(sim: Sim, intruder: can.BusABC) -> None:
    _enabled(sim)
    _send(intruder, encode_current_cmd(1, 1.0, sim.loop.bus.seq))  # reusing our SYNC's sequence
    assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 3) == 1
    for _ in range(2):
        sim.loop.run_once()
    assert _estops(sim) == 2
    assert "CURRENT_CMD +1.0000 A to node 1" in sim.loop.fault_cause


def test_a_module_enabled_behind_the_daemons_back_is_stopped(sim: Sim) -> None:
    for _ in range(5):
        sim.loop.run_once()
    twin = sim.emulator.twins[1]
    sim.emulator._send_all(twin.handle(*encode_nmt(NmtCommand.ENABLE, twin.node), sim.emulator.now_s))
    sim.emulator._flush()  # as if a master we cannot hear (another bus segment) had enabled it
    assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 5) > 0
    assert "node 2 reports ENABLED while the robot is disabled" in sim.loop.fault_cause


def test_warn_mode_only_warns_once_a_second() -> None:
    with _sim('loop.bus_guard="warn"') as sim:
        intruder = can.Bus(interface=sim.interface, channel=sim.channel)
        try:
            for _ in range(5):
                sim.loop.run_once()
            for k in range(1500):  # a bench tool polling the bus at 1 kHz, on purpose
                _send(intruder, encode_sync(k))
                sim.loop.run_once()
        finally:
            intruder.shutdown()
        assert sim.loop.state is RobotState.DISABLED
        warned = [m for m in _events(sim, "warning") if "another master" in m]
        assert len(warned) == 2 and "SYNC seq 0" in warned[0]


# -- enable confirmation ---------------------------------------------------------------------------
def test_enable_goes_to_each_configured_node_never_to_all(sim: Sim) -> None:
    """An unconfigured module on the bus must keep its brake on when the robot is enabled."""
    port = SyntheticPort()
    stranger = FirmwareTwin(3, sim.emulator.twins[0].identity, port, current_limit_a=1.0)
    bus = can.Bus(interface=sim.interface, channel=sim.channel)
    emulator_pump = sim.loop.bus._pump
    assert emulator_pump is not None

    def pump() -> None:  # lockstep: the stranger answers in the same thread, like the emulator
        emulator_pump()
        while (msg := bus.recv(0.0)) is not None:
            for arbitration_id, data in stranger.handle(msg.arbitration_id, bytes(msg.data), 0.0):
                bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    sim.loop.bus._pump = pump
    try:
        stranger.boot(0.0)
        _enabled(sim)
        assert stranger.state is ModuleState.DISABLED
        assert port.brake
    finally:
        sim.loop.bus._pump = emulator_pump
        bus.shutdown()


def test_a_module_that_ignores_enable_faults_the_robot_in_bounded_time() -> None:
    with _sim("loop.enable_confirm_s=0.05") as sim:
        twin = sim.emulator.twins[0]
        handle = twin.handle

        def deaf_to_enable(arbitration_id: int, data: bytes, now_s: float) -> list[tuple[int, bytes]]:
            if arbitration_id == 0 and data[0] == NmtCommand.ENABLE:
                return []
            return handle(arbitration_id, data, now_s)

        twin.handle = deaf_to_enable  # type: ignore[method-assign]
        sim.loop.request_enable()
        k = _until(sim, lambda: sim.loop.state is RobotState.FAULT, 200)
        assert 50 <= k <= 52, k  # 50 cycles = enable_confirm_s, then one cycle to act
        assert "node 1: module_not_enabled" in sim.loop.fault_cause
        assert "last: DISABLED" in sim.loop.fault_cause


def test_a_confirmed_module_that_leaves_enabled_faults_the_robot(sim: Sim) -> None:
    _enabled(sim)
    twin = sim.emulator.twins[1]
    sim.emulator._send_all(twin.handle(*encode_nmt(NmtCommand.DISABLE, twin.node), sim.emulator.now_s))
    sim.emulator._flush()
    assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 3) == 1
    assert "node 2: module_reset" in sim.loop.fault_cause


def test_unknown_fault_bit_faults_within_one_cycle_and_is_shown_raw(sim: Sim) -> None:
    _enabled(sim)
    bus = can.Bus(interface=sim.interface, channel=sim.channel)
    try:  # the independent firmware's frame: FAULT with OVERTEMPERATURE and reserved bit 8
        node, data = encode_status(1, ModuleState.FAULT, FaultFlag(0x0108), 0.0, 0)
        bus.send(can.Message(arbitration_id=node, data=data, is_extended_id=False))
    finally:
        bus.shutdown()
    assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 3) == 1
    assert "OVERTEMPERATURE+bit8" in sim.loop.fault_cause


# -- a restarted daemon --------------------------------------------------------------------------
def test_a_restarted_daemon_reports_latched_modules_and_refuses_to_enable() -> None:
    with _sim() as sim:
        _enabled(sim)
        sim.loop.estop("the previous daemon's last act")
        for _ in range(3):
            sim.loop.run_once()
        assert all(t.state is ModuleState.FAULT for t in sim.emulator.twins)
        # a new daemon on the same bus and modules: discovery sees the latched FAULTs
        from service.daemon import build_loop, check_modules

        bus = can.Bus(interface=sim.interface, channel=sim.channel)
        try:
            clock = LockstepClock(sim.cfg.loop.period_s)
            fresh = build_loop(sim.cfg, bus, pump=sim.emulator.poll, clock=clock, controller="pd")
            check_modules(fresh, timeout_s=0.5)
            assert fresh.state is RobotState.FAULT
            assert "node 1: module_fault (module reports FAULT" in fresh.fault_cause
            with pytest.raises(EnableRefused):
                fresh.request_enable()
            fresh.clear()
            for _ in range(5):
                fresh.run_once()
            fresh.request_enable()  # cleared: DISABLED, ready
            for _ in range(5):
                fresh.run_once()
            assert fresh.module_state == {1: ModuleState.ENABLED, 2: ModuleState.ENABLED}
        finally:
            fresh.shutdown()
            bus.shutdown()


def test_a_scan_beside_a_running_daemon_is_not_another_master(sim: Sim, intruder: can.BusABC) -> None:
    """`mrm-hil scan` sends NMT IDENTIFY to every node: that moves nothing, so the guard lets it be."""
    _enabled(sim)
    _send(intruder, encode_nmt(NmtCommand.IDENTIFY, 0))
    for _ in range(3):
        sim.loop.run_once()
    assert sim.loop.state is RobotState.ENABLED


def test_the_configured_status_cadence_reaches_the_emulated_modules() -> None:
    with _sim("loop.status_every=5") as sim:
        before = [t.counters.status_sent for t in sim.emulator.twins]
        for _ in range(100):  # disabled: no state changes, only the periodic STATUS
            sim.loop.run_once()
        sent = [t.counters.status_sent - b for t, b in zip(sim.emulator.twins, before, strict=True)]
        assert sent == [20, 20]
