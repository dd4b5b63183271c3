"""Fault matrix (issue #6): each rule, its reaction, and how long it takes.

Lockstep where timing must be exact (in cycles), real time where the rule is about
wall time (SIGKILL → watchdog within 20 ms, measured by the emulator).
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
import numpy as np
import pytest
from support import lockstep_sim

from drivers.bus import BusConfig, open_bus
from drivers.protocol import FaultFlag, ModuleState
from service.config import load_config
from service.harness.lockstep import Sim, make_emulator
from service.loop import EnableRefused, RobotState
from service.recording import RecordingSink
from service.safety import Cause, JointLimits, Safety, Violation
from virtual_bus.faults import Fault, FlakyBus, storm_frame
from virtual_bus.hub import HubConfig, HubThread

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"


def _enabled(sim: Sim, cycles: int = 50) -> None:
    sim.loop.request_enable()
    for _ in range(cycles):
        sim.loop.run_once()
    assert sim.loop.state is RobotState.ENABLED


def _state(sim: Sim) -> RobotState:
    """The loop's state, read through a call (a bare attribute stays narrowed by earlier asserts)."""
    return sim.loop.state


def _until(sim: Sim, cond: object, limit: int) -> int:
    for k in range(1, limit + 1):
        sim.loop.run_once()
        if cond():  # type: ignore[operator]
            return k
    return -1


def test_unplug_then_replug_stays_disabled_until_explicit_enable() -> None:
    sink = RecordingSink(5000, 2)
    with lockstep_sim(sink=sink) as sim:
        _enabled(sim)
        t = sim.emulator.now_s
        sim.emulator.faults.add(Fault("unplug", 2, t, duration_s=0.02))
        assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 10) == 3
        # replugged: the module reboots and announces itself; the daemon checks it and waits
        assert (
            _until(
                sim,
                lambda: 2 in sim.loop.announces and sim.loop.announces[2].state is not ModuleState.ENABLED,
                100,
            )
            > 0
        )
        for _ in range(200):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.FAULT and not sim.loop.identity_errors
        assert sim.emulator.twins[1].state is ModuleState.DISABLED
        sim.loop.clear()
        for _ in range(50):
            sim.loop.run_once()
        assert _state(sim) is RobotState.DISABLED  # no silent re-enable
        assert [t.state for t in sim.emulator.twins] == [ModuleState.DISABLED] * 2
        sim.loop.request_enable()
        sim.loop.run_once()
        assert _state(sim) is RobotState.ENABLED


def test_replugged_module_with_wrong_identity_is_refused() -> None:
    sink = RecordingSink(5000, 2)
    with lockstep_sim(sink=sink) as sim:
        _enabled(sim)
        t = sim.emulator.now_s
        sim.emulator.faults.add(Fault("unplug", 2, t, duration_s=0.02))
        sim.emulator.faults.add(Fault("wrong_identity", 2, t, gear_ratio=51.0))
        for _ in range(300):
            sim.loop.run_once()
        assert 2 in sim.loop.identity_errors and "gear_ratio" in sim.loop.identity_errors[2]
        sim.loop.clear()
        with pytest.raises(EnableRefused, match=r"node 2.*gear_ratio"):
            sim.loop.request_enable()
        assert any(f.get("cause") == "identity" for k, _, f in sink.events if k == "fault")


def _cycles_with_delayed_feedback(cycles: int, **fault: float) -> tuple[int, int, RobotState]:
    """(missing replies, stale FEEDBACK, final state) over `cycles` with node 2's FEEDBACK delayed."""
    missing, stale, state, _ = _delayed_run(cycles, **fault)
    return missing, stale, state


def _delayed_run(cycles: int, **fault: float) -> tuple[int, int, RobotState, int]:
    """… and the cycles that ran on the previous SYNC's set (JointBus.counters.delayed_samples)."""
    with lockstep_sim() as sim:
        _enabled(sim)
        sim.emulator.faults.add(Fault("delay_feedback", 2, sim.emulator.now_s, **fault))  # type: ignore[arg-type]
        for _ in range(cycles):
            sim.loop.run_once()
        bus = sim.loop.bus.counters
        return sim.loop.stats.missing_replies, bus.stale_feedback, sim.loop.state, bus.delayed_samples


def test_feedback_a_period_late_is_used_as_the_previous_syncs_sample_never_as_a_fresh_one() -> None:
    """FEEDBACK carries the seq of its SYNC (protocol v2): replies consistently 1.5 periods late
    come in the next cycle's window. None passes as its cycle's sample (every cycle misses node 2);
    each completes the previous SYNC's set, which the loop controls from (delayed) instead of
    holding its currents, until 50 such cycles in a row stop it as late. (In protocol v1 they
    passed as the next cycle's sample: an estimate one cycle old, unnoticed.)"""
    missing, stale, state, delayed = _delayed_run(50, delay_s=1.5e-3)
    assert state is RobotState.ENABLED
    assert missing == 50 and delayed == 49  # the first cycle has no earlier set to complete
    missing, stale, state, delayed = _delayed_run(51, delay_s=1.5e-3)
    assert state is RobotState.FAULT
    assert missing == 51 and delayed == 50 and stale == 50


def test_a_late_streak_counted_while_disabled_does_not_spend_the_limit_after_the_enable() -> None:
    """Disabled, the chain a period behind: its 50th delayed cycle is only a warning. After the
    enable the count starts again, and 50 more delayed cycles stop the robot."""
    sink = RecordingSink(500, 2)
    with lockstep_sim(sink=sink) as sim:
        sim.emulator.faults.add(
            Fault("delay_feedback", 2, sim.emulator.now_s, delay_s=1.5e-3, duration_s=10.0)
        )
        for _ in range(60):
            sim.loop.run_once()
        warned = [f for k, _, f in sink.events if k == "warning" and f.get("cause") == "feedback_late"]
        assert warned and sim.loop.state is RobotState.DISABLED
        sim.loop.request_enable()
        for _ in range(45):
            sim.loop.run_once()
        assert _state(sim) is RobotState.ENABLED
        for _ in range(10):
            sim.loop.run_once()
        assert _state(sim) is RobotState.FAULT
        assert "feedback_late" in str(sim.loop.fault_cause) and "50 cycles" in str(sim.loop.fault_cause)


def test_feedback_two_periods_late_is_never_used_and_faults_at_the_late_limit() -> None:
    """A set is used only one period late: replies 2.5 periods late complete nothing in time, the
    loop holds its currents, and the late rule (10 cycles) faults the robot."""
    missing, stale, state, delayed = _delayed_run(9, delay_s=2.5e-3)
    assert state is RobotState.ENABLED  # late, not gone: the module is still there
    missing, stale, state, delayed = _delayed_run(10, delay_s=2.5e-3)
    assert state is RobotState.FAULT
    assert missing == 10 and delayed == 0
    assert stale >= 2


def test_a_burst_of_three_late_replies_is_ridden_out_not_taken_for_a_dead_module() -> None:
    """A hiccup of two or three periods somewhere in the chain: three replies in a row come after
    their window, in a burst. Three cycles without a fresh sample, but not without FEEDBACK: the
    loop holds its currents and goes on (before, the 3-cycle rule read this as a lost module)."""
    missing, stale, state = _cycles_with_delayed_feedback(30, duration_s=2.5e-3, delay_s=2.2e-3)
    assert missing == 3
    assert stale == 3
    assert state is RobotState.ENABLED


def test_a_silent_module_faults_at_three_cycles_a_late_one_at_five() -> None:
    lim = JointLimits("j", 1, 1.0, -1.0, 1.0, 1.0)
    for pattern, cause, at in (
        ("SSS", Cause.FEEDBACK_MISSING, 3),  # S: no FEEDBACK at all
        ("LLLLL", Cause.FEEDBACK_LATE, 5),  # L: FEEDBACK, but after the window
        ("LSLSL", Cause.FEEDBACK_LATE, 5),  # never 3 silent in a row, never a fresh sample
        ("LLSSS", Cause.FEEDBACK_MISSING, 5),
    ):
        safety = Safety([lim], missing_cycles_limit=3, period_s=1e-3, late_cycles_limit=5)
        seen = []
        for k, c in enumerate(pattern, 1):
            for v in safety.feedback([1], [1] if c == "S" else []):
                seen.append((k, v.cause))
        assert seen == [(at, cause)], pattern
    safety = Safety([lim], missing_cycles_limit=3, period_s=1e-3, late_cycles_limit=5)
    for c in "LLLLFLLLL":  # F: a fresh sample resets both counts
        assert safety.feedback([] if c == "F" else [1], []) == []


def test_cycles_on_a_delayed_sample_neither_add_to_nor_clear_the_late_count() -> None:
    """D: a cycle on the previous SYNC's set. It held nothing, so the late rule does not count it,
    but does not forget the held cycles around it; a run of D is faulted at its own limit."""
    lim = JointLimits("j", 1, 1.0, -1.0, 1.0, 1.0)

    def run(pattern: str) -> list[tuple[int, Cause, str]]:
        safety = Safety(
            [lim], missing_cycles_limit=3, period_s=1e-3, late_cycles_limit=5, delayed_cycles_limit=4
        )
        seen = []
        for k, c in enumerate(pattern, 1):
            fresh = c == "F"
            for v in safety.feedback([] if fresh else [1], [1] if c == "S" else [], delayed=c == "D"):
                seen.append((k, v.cause, v.detail))
        return seen

    assert run("LLDDLLD") == []  # 4 held, 3 delayed: neither limit
    assert [(k, c) for k, c, _ in run("LLDLLDL")] == [(7, Cause.FEEDBACK_LATE)]  # the 5th held one
    ((k, cause, detail),) = run("DDDD")
    assert (k, cause) == (4, Cause.FEEDBACK_LATE) and "replies late in 4 cycles" in detail
    assert run("DDDFDDD") == []  # a fresh sample clears both
    assert [(k, c) for k, c, _ in run("DSSS")] == [(4, Cause.FEEDBACK_MISSING)]


def test_a_short_delay_burst_is_tolerated() -> None:
    """Two replies 2 ms late: two cycles missing (held, not faulted), the late frames refused."""
    missing, stale, state = _cycles_with_delayed_feedback(20, duration_s=1.5e-3, delay_s=2e-3)
    assert state is RobotState.ENABLED
    assert missing == 2
    assert stale == 2


def test_faults_from_config_and_cli_reach_the_emulator() -> None:
    text = "unplug:node=2,at=0.35,duration=0.5"
    with lockstep_sim(f'emulator.faults=["{text}"]') as sim:
        # `at` counts from boot: the arm has settled 0.3 s on its brakes before
        assert sim.emulator.faults.faults == [Fault("unplug", 2, 0.3 + 0.35, duration_s=0.5)]
        sim.loop.request_enable()
        states = []
        for _ in range(700):
            states.append(sim.loop.run_once().enabled)
        assert sim.loop.state is RobotState.FAULT  # the unplug happened, in the window it names
        assert 0.349 < states.index(False, 1) * 1e-3 < 0.356
    bad = subprocess.run(
        [sys.executable, "-m", "service.cli", "sim", "--duration", "0.1", "--fault", "unplug:node=2,at=-1"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert bad.returncode == 2
    assert "emulator.faults[0]" in bad.stderr and "finite at >= 0" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_encoder_jump_faults_in_one_cycle() -> None:
    with lockstep_sim() as sim:
        _enabled(sim)
        sim.emulator.faults.add(Fault("encoder_jump", 1, sim.emulator.now_s, counts=5000))
        assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 5) == 1
        assert "encoder" in sim.loop.fault_cause


def test_encoder_jump_limit_scales_with_the_time_since_the_previous_sample() -> None:
    """10 mrad is a glitch within one period but a legitimate move over a 5 ms gap (missing
    FEEDBACK or a late cycle): judged per period, real-time HIL faulted on such gaps."""
    lim = JointLimits(
        "joint1", 1, 2.0, -1.0, 1.0, 2.0, motor_rad_per_count=1e-5, link_rad_per_count=1e-5,
        max_jump_rad_s=8.0, jump_slack_rad=2e-5,
    )  # fmt: skip
    after_gap, within_period = Safety([lim]), Safety([lim])
    for safety in (after_gap, within_period):
        assert safety.encoders([0], [0], 1e-3) == []
    assert after_gap.encoders([1000], [1000], 5e-3) == []
    (v,) = within_period.encoders([1000], [1000], 1e-3)
    assert (v.node, v.cause) == (1, "encoder")
    assert "10.00 mrad in 1.0 ms" in v.detail
    # ... but never over more than the FEEDBACK gap the loop tolerates (3 periods here)
    capped = Safety([lim], missing_cycles_limit=3, period_s=1e-3)
    assert capped.encoders([0], [0], 1e-3) == []
    (v,) = capped.encoders([3000], [3000], 0.1)  # 30 mrad: 8 rad/s × 3 ms + slack = 24 mrad
    assert "30.00 mrad in 100.0 ms" in v.detail


def test_the_loop_judges_encoder_jumps_over_the_whole_feedback_gap() -> None:
    with lockstep_sim() as sim:
        _enabled(sim)
        seen: list[float] = []
        judge = sim.loop.safety.encoders

        def spy(motor: Sequence[int], link: Sequence[int], interval_s: float) -> list[Violation]:
            seen.append(interval_s)
            return judge(motor, link, interval_s)

        sim.loop.safety.encoders = spy  # type: ignore[method-assign,assignment]
        sim.emulator.faults.add(Fault("drop_feedback", 1, sim.emulator.now_s, duration_s=1.5e-3))
        for _ in range(4):
            sim.loop.run_once()
        assert sim.loop.stats.missing_replies == 2
        assert sim.loop.state is RobotState.ENABLED
        assert seen == pytest.approx([3e-3, 1e-3])  # 2 cycles without a sample, then the gap's 3 periods


def test_stuck_encoder_while_moving_faults() -> None:
    with lockstep_sim() as sim:
        _enabled(sim, 500)  # moving along the sine
        sim.emulator.faults.add(Fault("encoder_stuck", 1, sim.emulator.now_s))
        # The link drifts away from the frozen motor count at the trajectory's pace (≈ 0.06 rad/s),
        # so the torsion passes 3 mrad (the drive carries ≤ 2.1 mrad at full current) after ~0.5 s.
        k = _until(sim, lambda: sim.loop.state is RobotState.FAULT, 1500)
        assert 0 < k <= 1000, k
        assert "encoder" in sim.loop.fault_cause


def _flaky_sim(*overrides: str) -> tuple[Sim, FlakyBus]:
    sim = lockstep_sim(*overrides)
    flaky = FlakyBus(sim.loop.bus.bus)
    sim.loop.bus.bus = flaky
    sim.loop.reopen_bus = lambda: _reopen(flaky)
    return sim, flaky


def _reopen(flaky: FlakyBus) -> can.BusABC:
    if flaky._off:  # the controller is still bus-off: opening fails, like a real interface
        raise OSError("interface down")
    return flaky


def test_transient_send_errors_are_counted_and_retried() -> None:
    sim, flaky = _flaky_sim()
    with sim:
        _enabled(sim)
        flaky.fail_sends(2)
        for _ in range(20):
            sim.loop.run_once()
        assert sim.loop.state is RobotState.ENABLED
        assert sim.loop.bus.counters.send_errors == 2


def test_persistent_send_errors_escalate_to_a_fault() -> None:
    sim, flaky = _flaky_sim("loop.send_error_limit=6")
    with sim:
        _enabled(sim)
        flaky.fail_sends(1000)
        k = _until(sim, lambda: sim.loop.state is RobotState.FAULT, 10)
        # 3 frames a cycle (SYNC + 2 commands): the 6th failure is in cycle 2, seen at the next SYNC
        assert k == 3
        assert "bus_lost" in sim.loop.fault_cause and "frames in a row" in sim.loop.fault_cause


def test_bus_off_is_reported_reopened_with_backoff_and_resumes_disabled() -> None:
    sink = RecordingSink(100_000, 2)
    sim, flaky = _flaky_sim("loop.send_error_limit=6")
    sim.loop.sink = sink
    with sim:
        _enabled(sim)
        flaky.bus_off(True)
        assert _until(sim, lambda: sim.loop.state is RobotState.FAULT, 10) > 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:  # cycles keep running (lockstep), reopen attempts back off
            sim.loop.run_once()
        failed = [m for k, m, _ in sink.events if k == "warning" and "reopen failed" in m]
        assert 1 <= len(failed) <= 4  # 0.1 s, 0.2 s, 0.4 s: backoff, not one attempt per cycle
        flaky.bus_off(False)
        assert _until(sim, lambda: sim.loop.bus.counters.reopens == 1, 100_000) > 0
        assert any("bus reopened" in m for k, m, _ in sink.events if k == "info")
        for _ in range(60):  # the repeated DISABLE reaches the modules; their reports come in
            sim.loop.run_once()
        assert sim.loop.state is RobotState.DISABLED  # never re-enabled on its own
        assert sim.emulator.twins[0].state is ModuleState.DISABLED
        sim.loop.clear()
        for _ in range(5):
            sim.loop.run_once()
        sim.loop.request_enable()


def test_random_frame_storm_is_counted_and_ignored() -> None:
    """10 foreign frames per 1 ms cycle (10 kHz): the run is bit-identical to a quiet one."""
    rng = random.Random(5)
    traces = []
    for storm in (False, True):
        sink = RecordingSink(2000, 2)
        with lockstep_sim(sink=sink, controller="rbf_robust") as sim:
            noise = open_bus(BusConfig(sim.interface, sim.channel))
            try:
                sim.loop.request_enable()
                for _ in range(1500):
                    if storm:
                        for _ in range(10):
                            noise.send(storm_frame(rng))
                    sim.loop.run_once()
                foreign = sim.loop.bus.counters.foreign_frames
            finally:
                noise.shutdown()
        traces.append((sink.trace(), foreign))
    (quiet, f0), (noisy, f1) = traces
    assert f1 - f0 >= 15_000
    for key in ("q_rad", "tau_cmd_nm"):
        assert np.array_equal(quiet[key], noisy[key]), key


@pytest.fixture
def hub() -> Iterator[HubThread]:
    with HubThread(HubConfig(port=0)) as h:
        yield h


def _wall_emulator(port: int, stop: threading.Event, *overrides: str) -> tuple[object, threading.Thread]:
    """A wall-time emulator in a thread of this process (so the test can read its transitions)."""
    out: list[object] = []
    started = threading.Event()

    def run() -> None:
        sets = ["emulator.settle_s=0.3", f"bus.port={port}", 'emulator.time_source="wall"', *overrides]
        cfg = load_config(CFG, sets)
        bus = open_bus(cfg.bus.to_bus_config())
        emu = make_emulator(cfg, bus)
        out.append(emu)
        emu.boot()
        started.set()
        try:
            emu.run(stop)
        finally:
            emu.arm.close()
            bus.shutdown()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert started.wait(30), "emulator did not start"
    return out[0], th


def _daemon(port: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        # holding position with a soft PD: these tests are about the watchdog, not tracking,
        # and must not trip the daemon's own limits on a loaded machine
        [
            sys.executable,
            "-m",
            "service.cli",
            "run",
            "--enable",
            "--config",
            str(CFG),
            "--set",
            f"bus.port={port}",
            "--set",
            "loop.feedback_deadline_fraction=0.9",
            "--controller",
            "pd",
            "--set",
            "controller.pd.lambda_=30",
            "--set",
            "trajectory.amplitude_deg=[0.0, 0.0]",
            "--set",
            "loop.missing_cycles_limit=100",
            "--set",
            "loop.late_cycles_limit=100",
            "--set",
            "loop.enable_confirm_s=1.0",  # the emulator here is a thread of the (unprioritised) test
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_enabled(emu: object, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(t.state is ModuleState.ENABLED for t in emu.twins):  # type: ignore[attr-defined]
            return
        time.sleep(0.01)  # polling the emulator's state with a deadline
    raise AssertionError("modules never enabled")


@pytest.mark.wall_time
def test_sigkill_leaves_every_module_unpowered_within_20_ms(hub: HubThread) -> None:
    stop = threading.Event()
    emu, th = _wall_emulator(hub.port, stop)
    proc = _daemon(hub.port)
    try:
        _wait_enabled(emu, 30)
        time.sleep(0.3)  # let it run a while in real time before the kill (not synchronisation)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not all(t.state is ModuleState.FAULT for t in emu.twins):  # type: ignore[attr-defined]
            time.sleep(0.005)
        trips = [tr for tr in emu.transitions if tr.new is ModuleState.FAULT]  # type: ignore[attr-defined]
        assert sorted(tr.node for tr in trips) == [1, 2]
        for tr in trips:
            assert tr.faults & FaultFlag.WATCHDOG
            assert tr.current_a == 0.0
            reaction_s = tr.t_s - tr.watchdog_reference_s
            assert 0.019 <= reaction_s <= 0.0205, reaction_s  # 20 ms, ± one physics step
        assert all(c == 0.0 for c in emu.currents_a)  # type: ignore[attr-defined]
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
        th.join(10)


@pytest.mark.wall_time
def test_sigterm_disables_on_the_wire_and_exits_0(hub: HubThread) -> None:
    """SIGTERM: zero current and DISABLE on the wire, exit 0, no module tripping its watchdog.

    The hub and the emulator are threads of this (unprioritised) test process: on a loaded
    machine they can hold the daemon's commands 20 ms (one CI run), and 200 ms (another), so the
    modules' watchdog is 1 s here. The daemon's shutdown still has to reach them before it."""
    stop = threading.Event()
    emu, th = _wall_emulator(hub.port, stop, "emulator.watchdog_ms=1000")
    proc = _daemon(hub.port)
    try:
        _wait_enabled(emu, 30)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        assert "cycle statistics" in out
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not all(t.state is ModuleState.DISABLED for t in emu.twins):  # type: ignore[attr-defined]
            time.sleep(0.005)
        transitions = "\n".join(map(str, emu.transitions))  # type: ignore[attr-defined]
        assert [t.state for t in emu.twins] == [ModuleState.DISABLED] * 2, f"{out}\n{transitions}"  # type: ignore[attr-defined]
        assert not any(tr.faults & FaultFlag.WATCHDOG for tr in emu.transitions)  # type: ignore[attr-defined]
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
        th.join(10)


def test_a_period_left_out_counts_as_held_for_the_late_rule() -> None:
    """The loop deferred a period after a cycle with no sample: its currents were held through it.
    So the late limit stays one of periods on held currents, whatever delayed cycles come between
    (held, left out, delayed, held, left out, ... would otherwise run 19 cycles, 28 periods)."""
    lim = JointLimits("j", 1, 1.0, -1.0, 1.0, 1.0)
    safety = Safety([lim], missing_cycles_limit=3, period_s=1e-3, late_cycles_limit=5)
    assert safety.feedback([1], [], left_out=1) == []  # held, after a period left out: 2
    assert safety.feedback([1], [], delayed=True, left_out=1) == []  # delayed: only the left-out one, 3
    (v,) = safety.feedback([1], [], left_out=1)  # 5 periods on held currents
    assert v.cause is Cause.FEEDBACK_LATE and "5 periods" in v.detail
