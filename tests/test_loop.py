"""The daemon's safety rules and determinism, in lockstep against the emulator (exact in cycles)."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import lockstep_sim

from drivers.protocol import FaultFlag, ModuleState
from service.clock import LockstepClock, RealtimeClock
from service.config import load_config
from service.controllers.params import TrajectoryParams
from service.daemon import make_configured_controller
from service.harness.lockstep import Sim
from service.loop import EnableRefused, RobotState
from service.recording import RecordingSink
from service.remote import RemoteCommands
from service.telemetry.commands import Command, ControllerArgs, Verb
from virtual_bus.faults import KINDS, Fault, parse_fault

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"


def _states(sim: Sim) -> list[ModuleState]:
    return [t.state for t in sim.emulator.twins]


def test_never_enables_without_a_request() -> None:
    with lockstep_sim() as sim:
        for _ in range(200):
            sample = sim.loop.run_once()
        assert not sample.enabled
        assert _states(sim) == [ModuleState.DISABLED] * 2
        assert all(c == 0.0 for c in sim.emulator.currents_a)


def test_enable_then_shutdown_disables_on_the_wire() -> None:
    with lockstep_sim() as sim:
        sim.loop.request_enable()
        for _ in range(100):
            sim.loop.run_once()
        assert _states(sim) == [ModuleState.ENABLED] * 2
        assert any(c != 0.0 for c in sim.emulator.currents_a)
        sim.loop.shutdown()
        assert _states(sim) == [ModuleState.DISABLED] * 2
        assert all(c == 0.0 for c in sim.emulator.currents_a)


@pytest.mark.parametrize("missing", [1, 2])
def test_short_feedback_gaps_are_tolerated(missing: int) -> None:
    with lockstep_sim() as sim:
        sim.loop.request_enable()
        for _ in range(50):
            sim.loop.run_once()
        t = sim.emulator.now_s
        sim.emulator.faults.add(Fault("drop_feedback", 2, t, duration_s=(missing - 0.5) * 1e-3))
        for _ in range(20):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.ENABLED
        assert sim.loop.stats.missing_replies == missing


def test_three_missing_feedbacks_fault_everything_in_exactly_three_cycles() -> None:
    sink = RecordingSink(1000, 2)
    with lockstep_sim(sink=sink) as sim:
        sim.loop.request_enable()
        for _ in range(50):
            sim.loop.run_once()
        sim.emulator.faults.add(Fault("unplug", 2, sim.emulator.now_s))
        cycles = 0
        while sim.loop.state is RobotState.ENABLED and cycles < 10:
            sim.loop.run_once()
            cycles += 1
        assert cycles == 3
        assert sim.loop.state is RobotState.FAULT
        # zero current and DISABLE reached the module that still listens
        assert sim.emulator.twins[0].state is ModuleState.DISABLED
        assert sim.emulator.currents_a[0] == 0.0
        faults = [(k, f) for k, _, f in sink.events if k == "fault"]
        assert faults == [("fault", {"node": 2, "cause": "feedback_missing"})]
        # stays faulted, no silent retry: enabling is refused until clear
        with pytest.raises(EnableRefused):
            sim.loop.request_enable()


def test_position_limit_faults() -> None:
    with lockstep_sim("modules.0.q_max_deg=5.0", "modules.0.q_min_deg=-5.0") as sim:
        sim.loop.request_enable()
        for _ in range(3000):
            sim.loop.run_once()
            if sim.loop.state is not RobotState.ENABLED:
                break
        assert sim.loop.state is RobotState.FAULT
        assert "position" in sim.loop.fault_cause
        assert np.degrees(sim.emulator.truth().q_rad[0]) < 6.0


def test_module_fault_reaches_the_daemon() -> None:
    with lockstep_sim() as sim:
        sim.loop.request_enable()
        for _ in range(20):
            sim.loop.run_once()
        sim.emulator.faults.add(Fault("overtemperature", 1, sim.emulator.now_s, duration_s=0.05))
        for _ in range(5):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.FAULT
        assert "module_fault" in sim.loop.fault_cause
        assert sim.emulator.twins[0].faults & FaultFlag.OVERTEMPERATURE


def test_estop_and_clear() -> None:
    with lockstep_sim() as sim:
        sim.loop.request_enable()
        for _ in range(20):
            sim.loop.run_once()
        sim.loop.estop()
        assert _states(sim) == [ModuleState.FAULT] * 2
        assert all(t.faults & FaultFlag.ESTOP for t in sim.emulator.twins)
        with pytest.raises(EnableRefused):
            sim.loop.request_enable()
        sim.loop.clear()
        sim.loop.run_once()
        assert _states(sim) == [ModuleState.DISABLED] * 2
        sim.loop.request_enable()


def test_lockstep_runs_are_bit_reproducible() -> None:
    traces = []
    for _ in range(2):
        sink = RecordingSink(2000, 2)
        with lockstep_sim(controller="rbf_robust", sink=sink) as sim:
            sim.run(1.0)
        traces.append(sink.trace())
    for key in ("q_rad", "tau_cmd_nm", "tau_est_nm", "w_z", "w_d"):
        assert np.array_equal(traces[0][key], traces[1][key]), key


def test_parse_fault_cli_form() -> None:
    f = parse_fault("drop_feedback:node=2,at=1.5,duration=0.01")
    assert (f.kind, f.node, f.at_s, f.duration_s) == ("drop_feedback", 2, 1.5, 0.01)
    with pytest.raises(ValueError, match="kind"):
        parse_fault("melt:node=1")
    with pytest.raises(ValueError, match="node"):
        parse_fault("unplug:at=1")


@given(
    kind=st.sampled_from(KINDS),
    node=st.integers(1, 127),
    at=st.floats(0, 1e4),
    duration=st.floats(1e-6, 1e4),
    delay=st.floats(1e-6, 1.0),
)
def test_parse_fault_round_trips_every_valid_fault(
    kind: str, node: int, at: float, duration: float, delay: float
) -> None:
    f = parse_fault(f"{kind}:node={node},at={at!r},duration={duration!r},delay={delay!r}")
    assert (f.kind, f.node, f.at_s, f.duration_s, f.delay_s) == (kind, node, at, duration, delay)


@given(st.text(max_size=80))
def test_parse_fault_refuses_garbage_with_a_value_error_only(text: str) -> None:
    try:
        f = parse_fault(text)
    except ValueError as exc:
        assert repr(text) in str(exc) or "kind must be" in str(exc)
        return
    assert f.kind in KINDS and 1 <= f.node <= 127 and f.at_s >= 0 and f.duration_s > 0


@pytest.mark.parametrize("bad", ["at=nan", "at=inf", "at=-1", "duration=0", "delay=inf", "delay=-1e-3"])
def test_parse_fault_refuses_non_finite_and_negative_times(bad: str) -> None:
    with pytest.raises(ValueError, match="finite"):
        parse_fault(f"delay_feedback:node=1,delay=0.001,{bad}")


def _reenable_mid_stroke(*overrides: str) -> tuple[Sim, float]:
    """Track 4 s (joint 2 near 15°), estop, clear, enable again: returns the sim and peak |q̇| after."""
    sim = lockstep_sim(*overrides, controller="rbf_robust")
    sim.loop.request_enable()
    for _ in range(4000):
        sim.loop.run_once()
    assert sim.loop.state is RobotState.ENABLED
    sim.loop.estop()
    for _ in range(300):
        sim.loop.run_once()
    sim.loop.clear()
    sim.loop.run_once()
    assert abs(np.degrees(sim.emulator.truth().q_rad[1])) > 5.0  # far from where the trajectory starts
    sim.loop.request_enable()
    peak = 0.0
    for _ in range(3000):
        sim.loop.run_once()
        peak = max(peak, float(np.max(np.abs(sim.emulator.truth().dq_rad_s))))
        if sim.loop.state is not RobotState.ENABLED:
            break
    return sim, peak


def test_enable_away_from_the_trajectory_blends_in_instead_of_stepping() -> None:
    sim, peak = _reenable_mid_stroke()
    with sim:
        assert sim.loop.state is RobotState.ENABLED, sim.loop.fault_cause
        assert peak < 1.0  # the blend adds ≤ 0.5 rad/s to a trajectory that moves ≤ 0.11 rad/s
        e_deg = np.degrees(
            np.abs(sim.emulator.truth().q_rad - sim.loop.trajectory.sample(sim.loop.t_enabled_s).q_rad)
        )
        assert e_deg.max() < 0.5  # 3 s later it is on the trajectory itself


def test_without_the_blend_the_same_re_enable_is_a_step() -> None:
    sim, peak = _reenable_mid_stroke("loop.approach_threshold_deg=180")
    with sim:
        assert peak > 2.0
        assert sim.loop.state is RobotState.FAULT and "velocity" in sim.loop.fault_cause


def test_velocity_after_a_feedback_gap_spans_the_whole_gap() -> None:
    """Counts after a 6-cycle gap hold 7 periods of motion: the estimate is their mean velocity,
    not 7× it (with the nominal period this case read 1.47 rad/s for a joint moving at 0.29)."""
    with lockstep_sim("loop.missing_cycles_limit=20", controller="rbf_robust") as sim:
        sim.loop.request_enable()
        recent = []
        for k in range(3000):
            sim.loop.run_once()
            if k >= 2800:
                assert sim.loop.core.last_est is not None
                recent.append(np.abs(sim.loop.core.last_est.dq_rad_s))
        assert sim.loop.core.last_est is not None
        q_before = sim.loop.core.last_est.q_rad.copy()
        sim.emulator.faults.add(Fault("drop_feedback", 2, sim.emulator.now_s, duration_s=5.5e-3))
        for _ in range(7):
            sim.loop.run_once()
        assert sim.loop.stats.missing_replies == 6
        assert sim.loop.state is RobotState.ENABLED
        est = sim.loop.core.last_est
        mean_dq = (est.q_rad - q_before) / 7e-3
        assert float(np.max(np.abs(mean_dq))) > 0.1  # moving
        assert est.dq_rad_s == pytest.approx(mean_dq, rel=0.02, abs=1e-3)  # the filter's α ≈ 1 over 7 ms
        assert np.all(np.abs(est.dq_rad_s) < 2 * np.max(recent, axis=0))


def test_real_time_loop_shortens_the_gil_switch_interval_only_while_it_runs() -> None:
    """A telemetry thread holding the GIL must hand it back within 0.2 ms, not Python's 5 ms."""
    before = sys.getswitchinterval()
    seen: list[float] = []
    with Sim(load_config(CFG, ["emulator.settle_s=0.0"]), controller="pd", realtime=True) as sim:
        sim.loop.run(0.02, on_cycle=lambda _: seen.append(sys.getswitchinterval()))
    assert seen and all(x == pytest.approx(2e-4) for x in seen)
    assert sys.getswitchinterval() == before
    with lockstep_sim() as lockstep:  # lockstep runs are not real time: nothing to change
        lockstep.loop.run(0.01, on_cycle=lambda _: seen.append(sys.getswitchinterval()))
    assert seen[-1] == before


class _Pending:
    def __init__(self, command: Command) -> None:
        self.command = command
        self.answer: tuple[bool, str | None] | None = None

    def reply(self, ok: bool, error: str | None = None) -> None:
        self.answer = (ok, error)


class _Inbox:
    def __init__(self) -> None:
        self.queue: list[_Pending] = []

    def drain(self) -> list[_Pending]:
        out, self.queue = self.queue, []
        return out


def test_the_inbox_is_read_after_the_cycles_commands_are_on_the_wire() -> None:
    """The SYNC goes out right after the wake-up: remote commands are read once the cycle's
    CURRENT_CMDs have left, so the modules have seen all of this cycle when the inbox is read."""
    with lockstep_sim() as sim:
        seen: list[int] = []
        sim.loop.commands = lambda loop: seen.append(sim.emulator.stats.frames_in)
        sim.loop.request_enable()
        sim.loop.run_once()
        for _ in range(3):
            sim.loop.run_once()
            assert seen[-1] == sim.emulator.stats.frames_in  # nothing of the cycle came after it
        assert sim.loop.state is RobotState.ENABLED
        assert np.diff(seen).tolist() == [3, 3, 3]  # each cycle: its SYNC and both CURRENT_CMDs


def test_a_remote_controller_and_trajectory_reach_the_cycle_core() -> None:
    """The loop's `controller` and `trajectory` are the core's: what the command API sets is what runs."""
    sink = RecordingSink(2000, 2)
    inbox = _Inbox()
    with lockstep_sim(controller="rbf_robust", sink=sink) as sim:
        cfg = sim.cfg
        sim.loop.commands = RemoteCommands(inbox, lambda name: make_configured_controller(cfg, name))
        traj = TrajectoryParams(amplitude_deg=[5.0, 5.0], omega_rad_s=[1.0, 1.0], offset_deg=[2.0, -2.0])
        switch = [
            _Pending(Command(Verb.CONTROLLER, ControllerArgs("pd"))),
            _Pending(Command(Verb.TRAJECTORY, traj)),
        ]
        inbox.queue = list(switch)
        sim.loop.run_once()
        assert [p.answer for p in switch] == [(True, None), (True, None)]
        assert sim.loop.core.controller.name == "pd"
        np.testing.assert_allclose(np.degrees(sim.loop.core.trajectory.sample(0.0).q_rad), [2.0, -2.0])
        sim.loop.request_enable()
        samples = [sim.loop.run_once() for _ in range(3)]
    assert samples[-1].enabled and samples[-1].signals == {}  # pd's (none), not rbf_robust's


def test_a_cycle_held_up_before_its_sync_moves_to_the_period_it_is_in() -> None:
    """The estimator divides the counts' change by the periods the SYNC sequence says passed; a
    SYNC of period k sent in period k + 8 made a joint at 0.3 rad/s read 2.7 rad/s."""
    clock = RealtimeClock(0.001)
    clock.start()
    clock.wait()
    woke = clock.index
    end = time.perf_counter() + 0.008  # held up after the wake-up (a slow command, a vCPU stall)
    while time.perf_counter() < end:
        pass
    before = time.perf_counter()
    clock.catch_up()
    assert clock.index >= woke + 8
    assert clock.deadline_s() > before  # the deadline is that period's, not one long gone
    assert clock.deadline_s() - clock.period_s <= time.perf_counter()


def test_the_loop_numbers_its_sync_after_catching_up_with_the_clock() -> None:
    """Whatever the clock says after catch_up() is the sequence on the wire."""

    class HeldUp(LockstepClock):
        def catch_up(self) -> None:
            if self.index == 50:
                self.index += 7  # as a real-time clock does after a 7-period hold-up

    with lockstep_sim() as sim:
        loop = sim.loop
        loop.clock = HeldUp(loop.period_s)
        seqs = []
        for _ in range(60):
            loop.run_once()
            seqs.append(loop.bus.seq)
    assert seqs[50] - seqs[49] == 8


class _Deferring(LockstepClock):
    """Lockstep that notes each deferral the loop asks for (a real-time clock leaves the period out)."""

    def __init__(self, period_s: float) -> None:
        super().__init__(period_s)
        self.asked: list[int] = []

    def defer(self) -> bool:
        self.asked.append(self.index)
        return True


def _deferring(sim: Sim) -> _Deferring:
    clock = _Deferring(sim.loop.period_s)
    sim.loop.clock = clock
    sim.loop.settings = dataclasses.replace(sim.loop.settings, defer_when_behind=True)
    return clock


def test_a_cycle_without_a_sample_defers_the_next_sync_a_delayed_one_does_not() -> None:
    """A chain that fell behind gets a period without a SYNC to catch up in; one steadily a period
    late keeps full rate on its delayed samples; a module that is gone still faults at its 3rd
    silent cycle."""
    sink = RecordingSink(500, 2)
    with lockstep_sim(sink=sink) as sim:
        clock = _deferring(sim)
        sim.loop.request_enable()
        for _ in range(20):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.ENABLED
        assert clock.asked == []  # fresh replies: nothing deferred
        late_from = clock.index + 1
        late = Fault("delay_feedback", 2, sim.emulator.now_s, delay_s=1.5e-3, duration_s=0.02)
        sim.emulator.faults.add(late)
        for _ in range(30):
            sim.loop.run_once()
        # only the first late cycle had nothing to control from; the others ran on delayed samples
        assert clock.asked == [late_from]
        assert sim.loop.bus.counters.delayed_samples >= 18
        told = [m for k, m, _ in sink.events if k == "warning" and "waits a period" in m]
        assert len(told) == 1 and "nodes [2]" in told[0]
        for _ in range(5):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.ENABLED
        silent_from = clock.index + 1
        sim.emulator.faults.add(Fault("drop_feedback", 2, sim.emulator.now_s, duration_s=1.0))
        for expected in (RobotState.ENABLED, RobotState.ENABLED, RobotState.FAULT):
            sim.loop.run_once()
            assert sim.loop.state is expected
    assert "feedback_missing" in sim.loop.fault_cause
    # silent: deferred too, until the 3rd cycle faults (a robot not enabled defers nothing)
    assert clock.asked[1:] == [silent_from, silent_from + 1]


def test_deferral_is_the_real_time_loops_and_can_be_turned_off() -> None:
    from service.daemon import loop_settings

    cfg = load_config(CFG)
    assert loop_settings(cfg, realtime=True).defer_when_behind
    assert not loop_settings(cfg, realtime=False).defer_when_behind  # lockstep cannot fall behind
    off = load_config(CFG, ["loop.defer_when_behind=false"])
    assert not loop_settings(off, realtime=True).defer_when_behind


def test_a_deferred_period_is_left_out_and_shows_in_the_sequence() -> None:
    clock = RealtimeClock(0.002)
    clock.start()
    clock.wait()
    index, due_s, skipped = clock.index, clock.deadline_s(), clock.skipped_periods
    assert clock.defer() and clock.defer()  # asked twice before the next cycle: still one period
    clock.wait()
    assert time.perf_counter() >= due_s + clock.period_s
    assert clock.index == index + 2 + (clock.skipped_periods - skipped)  # + any overrun of a loaded CPU
    assert clock.deferred_periods == 1
    assert not LockstepClock(0.001).defer()  # lockstep time does not pass: nothing to leave out
