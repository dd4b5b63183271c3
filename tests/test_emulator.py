"""The emulator through the wire: determinism, truth kept off the wire, closed loops on both buses."""

from __future__ import annotations

import math
import multiprocessing as mp
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.bus import BusConfig, open_bus
from drivers.codec import Feedback, decode_device_frame, encode_current_cmd, encode_nmt, encode_sync
from drivers.joint_bus import JointBus
from drivers.protocol import FaultFlag, ModuleState, NmtCommand
from service.config import MrmConfig, load_config
from service.harness.lockstep import Sim, make_emulator
from virtual_bus.emulator import Emulator
from virtual_bus.hub import HubConfig, HubThread

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"


def _cfg(*overrides: str) -> MrmConfig:
    return load_config(CFG, ["emulator.settle_s=0.3", *overrides])


def _frame_log(seed: int, cycles: int = 400) -> list[tuple[float, str, int, bytes]]:
    with Sim(_cfg(f"emulator.seed={seed}"), controller="pd", record_frames=True) as sim:
        sim.loop.request_enable()
        for _ in range(cycles):
            sim.loop.run_once()
        return list(sim.emulator.frame_log)


def test_same_seed_bit_identical_frame_logs() -> None:
    a, b = _frame_log(7), _frame_log(7)
    assert len(a) > 2000
    assert a == b


def test_other_seed_changes_the_realisation_only() -> None:
    a, b = _frame_log(7), _frame_log(8)
    assert a != b
    # same protocol traffic (IDs and order), different numbers
    assert [(d, fid) for _, d, fid, _ in a] == [(d, fid) for _, d, fid, _ in b]


class SinePd:
    """Test helper (not the paper's controller): PD on link angle, currents out."""

    def __init__(self, amplitude_rad: float = math.radians(5.0), period_s: float = 4.0) -> None:
        self.a, self.w = amplitude_rad, 2 * math.pi / period_s

    def current(self, t: float, q: list[float], dq: list[float], g: list[float]) -> list[float]:
        ref = self.a * math.sin(self.w * t)
        return [
            max(-1.4, min(1.4, 60.0 * (ref - qi) - 3.0 * dqi + gi))
            for qi, dqi, gi in zip(q, dq, g, strict=True)
        ]


def _track(jb: JointBus, cycles: int, period_s: float, realtime_deadline: bool) -> float:
    """Run the PD helper through the protocol; return the worst tracking error [rad] after 0.5 s."""
    helper = SinePd()
    cpr, bits, gamma = 2000, 17, 101.0
    prev_q: list[float] | None = None
    worst = 0.0
    g_ff = [10.2 / 101 / 0.321, 1.96 / 101 / 0.321]
    for k in range(cycles):
        deadline = time.perf_counter() + (0.05 if realtime_deadline else 0.0)
        readout = jb.cycle_read(deadline)
        assert readout.complete, readout.missing_nodes
        q = [2 * math.pi * int(c) / cpr / gamma for c in readout.motor_counts]  # type: ignore[arg-type]
        _ = bits
        dq = [0.0, 0.0] if prev_q is None else [(a - b) / period_s for a, b in zip(q, prev_q, strict=True)]
        prev_q = q
        t = k * period_s
        jb.write_currents(helper.current(t, q, dq, g_ff))
        if t > 0.5:
            ref = helper.a * math.sin(helper.w * t)
            worst = max(worst, *(abs(ref - qi) for qi in q))
    return worst


def test_closed_loop_pd_over_the_in_process_virtual_bus() -> None:
    cfg = _cfg()
    emu_bus = open_bus(BusConfig("virtual", "emu-pd-test"))
    host_bus = open_bus(BusConfig("virtual", "emu-pd-test"))
    emu = make_emulator(cfg, emu_bus)
    try:
        emu.boot()
        jb = JointBus(host_bus, [m.spec() for m in cfg.modules], pump=emu.poll)
        jb.check_identities(jb.discover(0.5))
        jb.nmt(NmtCommand.ENABLE)
        worst = _track(jb, 3000, cfg.loop.period_s, realtime_deadline=False)
        truth = emu.truth()
        assert all(abs(q) < math.radians(10) for q in truth.q_rad)
    finally:
        emu.arm.close()
        emu_bus.shutdown()
        host_bus.shutdown()
    assert worst < math.radians(1.0), f"worst tracking error {math.degrees(worst):.3f}°"


def _emulate_process(port: int, ready: mp.Event, stop: mp.Event) -> None:  # type: ignore[valid-type]
    import threading

    cfg = load_config(CFG, ["emulator.settle_s=0.3", f"bus.port={port}"])
    bus = open_bus(cfg.bus.to_bus_config())
    emu = make_emulator(cfg, bus)
    emu.boot()
    ready.set()  # type: ignore[attr-defined]
    done = threading.Event()

    def relay() -> None:
        stop.wait()  # type: ignore[attr-defined]
        done.set()

    threading.Thread(target=relay, daemon=True).start()
    emu.run(done)
    emu.arm.close()
    bus.shutdown()


@pytest.fixture
def hub() -> Iterator[HubThread]:
    with HubThread(HubConfig(port=0)) as h:
        yield h


@pytest.mark.wall_time
def test_closed_loop_pd_over_the_hub_with_the_emulator_in_another_process(hub: HubThread) -> None:
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_emulate_process, args=(hub.port, ready, stop))
    proc.start()
    try:
        assert ready.wait(60), "emulator process did not start"
        cfg = _cfg(f"bus.port={hub.port}")
        bus = open_bus(cfg.bus.to_bus_config())
        try:
            jb = JointBus(bus, [m.spec() for m in cfg.modules])
            found: dict[int, object] = {}
            deadline = time.monotonic() + 10
            while len(found) < 2 and time.monotonic() < deadline:
                found.update(jb.discover(0.5))
            jb.check_identities(found)  # type: ignore[arg-type]
            jb.nmt(NmtCommand.ENABLE)
            worst = _track(jb, 2000, cfg.loop.period_s, realtime_deadline=True)
        finally:
            bus.shutdown()
    finally:
        stop.set()
        proc.join(20)
        if proc.is_alive():
            proc.kill()
    assert worst < math.radians(1.0), f"worst tracking error {math.degrees(worst):.3f}°"


def test_truth_never_reaches_the_wire() -> None:
    """Every frame the emulator sends is a protocol frame of its nodes (no side channel)."""
    log = _frame_log(3, cycles=100)
    allowed = {0x80 + n for n in (1, 2)} | {0x180 + n for n in (1, 2)} | {0x280 + n for n in (1, 2)}
    allowed |= {0x700 + n for n in (1, 2)}
    assert {fid for _, d, fid, _ in log if d == "tx"} <= allowed


def test_emulating_a_subset_of_nodes() -> None:
    cfg = _cfg("emulator.nodes=[2]")
    bus = open_bus(BusConfig("virtual", "subset-test"))
    emu = make_emulator(cfg, bus)
    try:
        assert [t.node for t in emu.twins] == [2]
    finally:
        emu.arm.close()
        bus.shutdown()


def test_estimator_matches_true_torque_within_quantisation(tmp_path: Path) -> None:
    """Loop estimate vs the emulator's true transmitted torque at the instant the encoders were
    latched, with the uncertainties the estimator cannot know (kinematic error, eccentricity)
    switched off in the truth. At rest, so the gear damping term (c·ẇ) is zero too."""
    truth = (ROOT / "config" / "mrm2-emulator.toml").read_text()
    import re

    for key in ("a_w1", "b_w1", "a_w2", "b_w2", "a_f0", "a_f1", "b_f1", "link_eccentricity_rad"):
        truth = re.sub(rf"(?m)^{key} = .*$", f"{key} = 0.0", truth)
    truth = truth.replace('urdf = "urdf/mrm2.urdf"', f'urdf = "{ROOT / "config" / "urdf" / "mrm2.urdf"}"')
    path = tmp_path / "truth.toml"
    path.write_text(truth)
    # no kinematic error in this truth, so no torsion zero to calibrate either
    cfg = _cfg(
        f'emulator.truth="{path}"',
        "trajectory.amplitude_deg=[0.0, 0.0]",
        "estimator.torsion_zero_rad=[0.0, 0.0]",
    )
    errors, bounds = [], []
    with Sim(cfg, controller="pd") as sim:
        sim.loop.request_enable()
        for _ in range(300):
            true_tau = np.array(sim.emulator.truth().tau_f_nm)  # what the next SYNC latches
            sample = sim.loop.run_once()
            errors.append(np.abs(sample.tau_est_nm - true_tau))
            bounds.append(sim.loop.core.estimator.quantisation_bound_nm(true_tau))
    err, bound = np.array(errors[50:]), np.array(bounds[50:])
    assert np.all(err <= bound), f"max error {err.max(axis=0)} vs bound {bound.min(axis=0)}"


class _WallRig:
    """An emulator in wall time on a virtual channel, serving in a thread, and a host whose frames
    carry the time the bus carried them (`put`)."""

    def __init__(self, channel: str) -> None:
        self.emu_bus = open_bus(BusConfig("virtual", channel))
        self.host = can.Bus(
            interface="virtual", channel=channel, preserve_timestamps=True, ignore_config=True
        )
        self.emu = make_emulator(_cfg('emulator.time_source="wall"'), self.emu_bus)
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self.emu.run, args=(self.stop,), daemon=True)
        self.emu.boot()

    def put(self, frame: tuple[int, bytes], at_s: float) -> None:
        arbitration_id, data = frame
        self.host.send(
            can.Message(timestamp=at_s, arbitration_id=arbitration_id, data=data, is_extended_id=False)
        )

    def command(self, seq: int, at_s: float) -> None:
        """Every module's command `seq`, then SYNC `seq + 1` (a command acts at the next SYNC)."""
        for m in self.emu.modules:
            self.put(encode_current_cmd(m.node, 0.1, seq), at_s)
        self.put(encode_sync(seq + 1), at_s + 1e-3 - 1e-5)

    def enable(self, at_s: float) -> None:
        """ENABLE, SYNC 1 and the first command."""
        self.put(encode_nmt(NmtCommand.ENABLE), at_s)
        self.put(encode_sync(1), at_s)
        self.command(1, at_s)

    def serve(self) -> None:
        self._thread.start()

    def wait_for(self, done: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            time.sleep(0.005)  # polling the emulator's state with a deadline
        return done()

    def __enter__(self) -> _WallRig:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.stop.set()
        if self._thread.ident is not None:
            self._thread.join(10)
        stuck = self._thread.is_alive()
        self.emu.arm.close()
        self.emu_bus.shutdown()
        self.host.shutdown()
        assert exc_type is not None or not stuck, "the serve loop did not stop"


def _watchdog_trips_after_the_last_command(emu: Emulator) -> None:
    trips = [tr for tr in emu.transitions if tr.new is ModuleState.FAULT]
    assert {tr.node for tr in trips} == {m.node for m in emu.modules}, emu.transitions
    for tr in trips:  # 20 ms of the modules' time after the last command
        assert tr.faults & FaultFlag.WATCHDOG
        assert 0.019 <= tr.t_s - tr.watchdog_reference_s <= 0.0205


def test_a_stalled_wall_emulator_applies_each_command_at_its_bus_time() -> None:
    """The emulator process stalls 70 ms while the host keeps commanding every 1 ms (bus times).

    Real modules would have seen a command every millisecond, so their 20 ms watchdog must not
    trip: each frame acts at its bus timestamp, not when the stalled process reads it. (Before,
    the emulator caught up 70 ms of physics first and every enabled module tripped its watchdog.)
    """
    stalled, resume = threading.Event(), threading.Event()
    stall_epoch_s: list[float] = []
    commands = 60
    with _WallRig("emu-stall-test") as rig:
        emu = rig.emu
        advance = emu._advance

        def advance_then_stall(duration_s: float) -> None:  # the stall, inside the emulator's own thread
            advance(duration_s)
            if not stall_epoch_s and all(t.last_applied_seq == 1 for t in emu.twins):
                stall_epoch_s.append(time.time())
                stalled.set()
                resume.wait(10)

        emu._advance = advance_then_stall  # type: ignore[method-assign]
        rig.enable(time.time())
        rig.serve()
        try:
            assert stalled.wait(10), "the modules never took their first command"
            t0 = stall_epoch_s[0]
            for seq in range(2, commands + 1):  # what the host sent while the emulator was stalled
                rig.command(seq, t0 + seq * 1e-3)
            while time.time() < t0 + 0.070:  # the stall outlasts the frames' bus times (the stimulus)
                time.sleep(0.005)
        finally:
            resume.set()
        expected = 1 + (1 + len(emu.modules)) + 1 + (commands - 1) * (1 + len(emu.modules))
        assert rig.wait_for(lambda: emu.stats.frames_in >= expected)
    for twin in emu.twins:
        assert twin.last_applied_seq == commands, f"node {twin.node} stopped at seq {twin.last_applied_seq}"
    for tr in emu.transitions:
        if tr.new is ModuleState.FAULT:  # only once the commands stopped, 20 ms after the last one
            assert tr.faults & FaultFlag.WATCHDOG
            assert 0.019 <= tr.t_s - tr.watchdog_reference_s <= 0.0205


@pytest.mark.wall_time
@pytest.mark.parametrize("frozen_in", ["wait", "work"])
def test_a_freeze_of_the_whole_chain_is_left_out_and_a_silent_host_still_trips_the_watchdogs(
    frozen_in: str,
) -> None:
    """The emulator and its host frozen together 60 ms (the hypervisor did not run the VM): the
    bus carries nothing meanwhile, then the host commands on. Caught up, the modules ran 60 ms
    without a command and tripped their 20 ms watchdogs (`bench_realtime.py --freeze-ms 30`, every
    time): left out, they take every command. When the host then falls silent for real, they
    trip 20 ms of their time after its last command, as before. Frozen in the wait for a frame
    (where the serve loop spends most of its time) or in its work (a physics step)."""
    frozen, resume = threading.Event(), threading.Event()
    freeze_epoch_s: list[float] = []
    commands = 30
    with _WallRig(f"emu-freeze-{frozen_in}") as rig:
        emu = rig.emu

        def freeze_once_enabled() -> None:  # in the emulator's own thread
            if not freeze_epoch_s and all(t.last_applied_seq == 1 for t in emu.twins):
                freeze_epoch_s.append(time.time())
                frozen.set()
                resume.wait(10)

        if frozen_in == "work":
            advance = emu._advance

            def advance_then_freeze(duration_s: float) -> None:
                advance(duration_s)
                freeze_once_enabled()

            emu._advance = advance_then_freeze  # type: ignore[method-assign]
        else:
            recv = rig.emu_bus.recv

            def freeze_then_recv(timeout: float | None = None) -> can.Message | None:
                freeze_once_enabled()
                return recv(timeout)

            rig.emu_bus.recv = freeze_then_recv  # type: ignore[method-assign]
        rig.enable(time.time())
        rig.serve()
        try:
            assert frozen.wait(10), "the modules never took their first command"
            t0 = freeze_epoch_s[0] + 0.060  # the host's first frame after the freeze
            for seq in range(2, commands + 1):  # sent after the freeze, before this process reads them
                rig.command(seq, t0 + (seq - 2) * 1e-3)
            while time.time() < t0 + commands * 1e-3:  # the process resumes once they are all sent
                time.sleep(0.005)
        finally:
            resume.set()
        assert rig.wait_for(lambda: all(t.state is ModuleState.FAULT for t in emu.twins))  # host silent now
    for twin in emu.twins:
        assert twin.last_applied_seq == commands, f"node {twin.node} stopped at seq {twin.last_applied_seq}"
    assert 0.055 <= emu.stats.dropped_s <= 0.060 + 0.03  # the freeze (and the odd hold-up of this machine's)
    _watchdog_trips_after_the_last_command(emu)


@pytest.mark.wall_time
def test_an_emulator_held_up_at_every_wake_up_still_trips_the_watchdogs_of_a_silent_host() -> None:
    """Every wait of the serve loop 5 ms late (a starved process) and the host silent after its
    first command: both modules still trip, 20 ms of their time after the command, and the
    process lives at least as much time as it leaves out (HoldUps' guard: without it, 0.42 s were
    left out against 0.02 s lived)."""
    with _WallRig("emu-starved-test") as rig:
        emu = rig.emu
        recv = rig.emu_bus.recv

        def late_recv(timeout: float | None = None) -> can.Message | None:
            time.sleep(0.005)  # the stimulus: this process held up at every wake-up
            return recv(timeout)

        rig.emu_bus.recv = late_recv  # type: ignore[method-assign]
        physics0_s = emu.now_s
        rig.enable(time.time())
        rig.serve()
        assert rig.wait_for(lambda: all(t.state is ModuleState.FAULT for t in emu.twins)), emu.transitions
    assert 0.0 < emu.stats.dropped_s <= (emu.now_s - physics0_s) + emu.watchdog_s  # the guard
    _watchdog_trips_after_the_last_command(emu)


def test_a_late_sync_is_answered_with_its_own_sequence() -> None:
    """Firmware answers every SYNC, however late it read it; the reply carries that SYNC's seq
    (protocol v2), so a host that has moved on counts it stale instead of taking it for a later
    cycle's sample."""
    cfg = _cfg('emulator.time_source="wall"')
    emu_bus = open_bus(BusConfig("virtual", "emu-late-test"))
    host = open_bus(BusConfig("virtual", "emu-late-test"))
    emu = make_emulator(cfg, emu_bus)
    try:
        emu.boot()
        while host.recv(0.0) is not None:  # boot frames
            pass
        arbitration_id, data = encode_sync(41)
        emu.handle(
            can.Message(
                timestamp=time.time() - 0.5, arbitration_id=arbitration_id, data=data, is_extended_id=False
            )
        )
        replies = []
        while (reply := host.recv(0.0)) is not None:
            replies.append(decode_device_frame(reply.arbitration_id, bytes(reply.data)))
        feedback = [r for r in replies if isinstance(r, Feedback)]
        assert sorted(f.node for f in feedback) == sorted(m.node for m in emu.modules)
        assert {f.seq for f in feedback} == {41}
    finally:
        emu.arm.close()
        emu_bus.shutdown()
        host.shutdown()


def test_the_modules_acceptance_filter_takes_nmt_sync_and_their_own_commands_only() -> None:
    """Set on a real python-can bus, as `mrm-hil emulate` does: another node's command, a FEEDBACK and a
    foreign frame never reach the firmware; what the modules need all does."""
    cfg = _cfg()
    emu_bus = open_bus(BusConfig("virtual", "emu-filter-test"))
    host_bus = open_bus(BusConfig("virtual", "emu-filter-test"))
    emu = make_emulator(cfg, emu_bus)
    try:
        emu_bus.set_filters(emu.acceptance_filters())
        nodes = [m.node for m in emu.modules]
        stranger = max(nodes) + 1
        sent = [
            encode_sync(7),
            encode_nmt(NmtCommand.ENABLE),
            *(encode_current_cmd(n, 0.1, 7) for n in nodes),
            encode_current_cmd(stranger, 0.1, 7),
            (0x180 + nodes[0], bytes(8)),  # a module's FEEDBACK
            (0x123, b"\x00"),
        ]
        for arbitration_id, data in sent:
            host_bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        host_bus.send(can.Message(arbitration_id=0x080, data=b"\x08\x00", is_extended_id=True))  # 29-bit
        got = []
        while (msg := emu_bus.recv(timeout=0.2)) is not None:
            got.append(msg.arbitration_id)
        assert got == [0x080, 0x000, *(0x200 + n for n in nodes)]
    finally:
        emu.arm.close()
        emu_bus.shutdown()
        host_bus.shutdown()
