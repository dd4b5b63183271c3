"""Replay: a log recorded from the daemon's real loop, fed back offline, gives back its currents.

The log is made by the daemon's own ControlLoop (build_loop) in lockstep on python-can's
`virtual` bus, through a LoggingBus, against firmware twins whose encoders follow the
reference with a small, deterministic error. The run has disabled cycles before ENABLE, a
single missing FEEDBACK, a 3-cycle outage that faults the daemon, a second enable, and a
module fault (EMCY) that faults the daemon for a reason only the daemon could see.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.bus import BusConfig, open_bus
from drivers.codec import encode_current_cmd, encode_feedback, encode_nmt, encode_sync
from drivers.protocol import FaultFlag, NmtCommand
from drivers.traffic_log import LoggingBus
from service.cli import build_parser
from service.cli.replay import main as replay_main
from service.clock import LockstepClock
from service.config import MrmConfig, load_config
from service.daemon import build_loop, check_modules
from service.loop import RobotState
from service.recording import RecordingSink
from service.replay import ReplayResult, replay
from virtual_bus.device import FirmwareTwin

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "mrm2.toml"
OVERRIDES = ['bus.interface="virtual"', 'loop.clock="lockstep"']
_chan = itertools.count()
WIRE_LSB_A = 1e-4


class FollowingPort:
    """Encoders near the reference: q = q_d(t) + a small wobble, and a small torsion pattern.

    Time runs only while the brake is released (the module ENABLED), so the joint never jumps.
    """

    def __init__(self, joint: int, cfg: MrmConfig) -> None:
        m = cfg.modules[joint]
        tr = cfg.trajectory
        self.a_rad = math.radians(tr.amplitude_deg[joint])
        self.w = tr.omega_rad_s[joint]
        self.dt = cfg.loop.period_s
        self.motor_per_rad = m.gear_ratio * m.motor_counts_per_rev / (2 * math.pi)
        self.link_per_rad = (1 << m.link_bits) / (2 * math.pi)
        self.t = 0.0
        self.braked = True

    def read_encoders(self) -> tuple[int, int]:
        if not self.braked:
            self.t += self.dt
        t = self.t
        q = self.a_rad * math.sin(self.w * t) + 0.004 * math.sin(7.0 * t + 1.0)
        torsion = 2e-5 * math.sin(3.0 * t)  # not from the current: that would close a loop with no plant
        return round(q * self.motor_per_rad), round((q - torsion) * self.link_per_rad)

    def apply_current(self, current_a: float) -> None:
        pass

    def set_brake(self, engaged: bool) -> None:
        self.braked = engaged

    def measured_current_a(self) -> float:
        return 0.0


@dataclass
class Recorded:
    cfg: MrmConfig
    log: Path
    blf: Path
    sink: RecordingSink
    cycles: int


def _record(tmp: Path) -> Recorded:
    cfg = load_config(CONFIG, OVERRIDES)
    channel = f"replay-test-{os.getpid()}-{next(_chan)}"
    dev = open_bus(BusConfig("virtual", channel))
    log, blf = tmp / "run.log", tmp / "run.blf"
    # two loggers stacked: the same traffic in two formats (and the wrapper wraps a wrapper)
    host = LoggingBus(LoggingBus(open_bus(BusConfig("virtual", channel)), log, channel="vcan0"), blf)
    ports = [FollowingPort(j, cfg) for j in range(len(cfg.modules))]
    twins = [
        FirmwareTwin(m.node, m.identity(), ports[j], current_limit_a=m.current_limit_a)
        for j, m in enumerate(cfg.modules)
    ]
    silent: set[int] = set()
    now = [0.0]

    def pump() -> None:
        while (msg := dev.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == 0x080:
                now[0] += cfg.loop.period_s
            for tw in twins:
                out = tw.handle(msg.arbitration_id, bytes(msg.data), now[0])
                if tw.node not in silent:
                    for fid, data in out:
                        dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    for tw in twins:
        for fid, data in tw.boot(0.0):
            dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    sink = RecordingSink(1000, len(cfg.modules))
    loop = build_loop(cfg, host, pump=pump, clock=LockstepClock(cfg.loop.period_s), sink=sink)
    try:
        check_modules(loop, timeout_s=1.0)
        for _ in range(20):  # disabled: the estimator runs, the controller does not
            loop.run_once()
        loop.request_enable()
        for k in range(300):
            silent = {2} if k in (100, 200, 201, 202) else set()  # one miss, then a 3-cycle outage
            loop.run_once()
        assert loop.state is RobotState.FAULT
        silent = set()
        loop.clear()
        loop.request_enable()
        for k in range(150):
            if k == 120:  # over-temperature in module 1: EMCY + STATUS(FAULT) → the daemon faults
                for fid, data in twins[0].inject_fault(FaultFlag.OVERTEMPERATURE, now[0]):
                    dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            loop.run_once()
        assert loop.state is RobotState.FAULT
    finally:
        loop.shutdown()
        host.shutdown()
        dev.shutdown()
    return Recorded(cfg, log, blf, sink, loop.cycle)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    return _record(tmp_path_factory.mktemp("replay"))


@pytest.fixture(scope="module")
def replayed(recorded: Recorded) -> ReplayResult:
    return replay(recorded.log, recorded.cfg)


def _fault_cycles(recorded: Recorded) -> list[int]:
    """Cycles in which the daemon faulted: its sample of that cycle already says disabled."""
    on = recorded.sink.enabled[: recorded.sink.n]
    return [k for k in range(1, len(on)) if on[k - 1] and not on[k]]


def test_replay_reproduces_the_recorded_currents(recorded: Recorded, replayed: ReplayResult) -> None:
    s = replayed.summary
    faults = _fault_cycles(recorded)
    assert faults[0] == 20 + 202  # third missing FEEDBACK in a row
    assert 20 + 300 + 120 <= faults[1] <= 20 + 300 + 121  # the EMCY is read in the next cycle at most
    assert s.cycles == recorded.cycles == 20 + 300 + 150
    assert s.enables == 2
    assert s.daemon_faults == 2
    assert s.missing_feedback_cycles == 4
    assert s.enabled_cycles == int(recorded.sink.enabled.sum()) + 2  # + the two fault cycles
    assert s.compared_cycles == s.enabled_cycles  # every enabled cycle put CURRENT_CMD on the wire
    # the wire carries 1e-4 A steps: recorded and replayed agree to half of one
    assert s.max_abs_current_diff_a <= WIRE_LSB_A / 2 + 1e-12
    rec = replayed.current_recorded_a[replayed.enabled]
    assert np.all(np.isfinite(rec))
    # a meaningful comparison: the currents vary and are mostly below the 1.5 A clamp
    assert np.ptp(rec) > 0.5
    assert np.mean(np.abs(rec) < 1.4) > 0.9


def test_replay_equals_the_daemon_cycle_by_cycle(recorded: Recorded, replayed: ReplayResult) -> None:
    """Bit-for-bit against what the loop itself computed (its telemetry samples)."""
    n = recorded.sink.n
    assert n == replayed.summary.cycles
    daemon = {k: v[:n] for k, v in recorded.sink.arrays.items()}
    expected_on = recorded.sink.enabled[:n].copy()
    expected_on[_fault_cycles(recorded)] = True
    np.testing.assert_array_equal(replayed.enabled, expected_on)
    np.testing.assert_array_equal(replayed.current_replayed_a, daemon["current_cmd_a"])
    ok = replayed.complete
    np.testing.assert_array_equal(replayed.q_rad[ok], daemon["q_rad"][ok])
    np.testing.assert_array_equal(replayed.tau_est_nm[ok], daemon["tau_est_nm"][ok])
    assert np.all(np.isnan(replayed.q_rad[~ok]))
    on = replayed.enabled
    assert replayed.t_s[on][0] == 0.0 and np.all(np.isnan(replayed.t_s[~on]))
    assert np.all(np.diff(replayed.log_time_s) >= 0.0)


def test_missing_feedback_holds_the_previous_current(replayed: ReplayResult) -> None:
    k = 20 + 100
    assert not replayed.complete[k] and replayed.enabled[k]
    np.testing.assert_array_equal(replayed.current_replayed_a[k], replayed.current_replayed_a[k - 1])
    assert np.all(replayed.current_replayed_a[20 + 202] == 0.0)  # the fault cycle sends zeros
    assert not replayed.enabled[20 + 203]


def test_blf_log_replays_the_same(recorded: Recorded, replayed: ReplayResult) -> None:
    other = replay(recorded.blf, recorded.cfg)
    np.testing.assert_array_equal(other.current_replayed_a, replayed.current_replayed_a)
    np.testing.assert_array_equal(other.current_recorded_a, replayed.current_recorded_a)
    assert other.summary.frames == replayed.summary.frames


def test_another_controller_gives_other_currents(recorded: Recorded, replayed: ReplayResult) -> None:
    pd = replay(recorded.log, recorded.cfg, "pd")
    assert pd.summary.controller == "pd"
    assert pd.summary.enabled_cycles == replayed.summary.enabled_cycles
    np.testing.assert_array_equal(pd.q_rad, replayed.q_rad)  # same measurements...
    assert pd.summary.max_abs_current_diff_a > 10 * WIRE_LSB_A  # ...other law


def test_cli_prints_the_summary_and_writes_arrays(
    recorded: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.npz"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    args = build_parser().parse_args(
        [
            "replay",
            str(recorded.log),
            "--config",
            str(CONFIG),
            *sets,
            "--out",
            str(out),
        ]
    )
    assert replay_main(args) == 0
    text = capsys.readouterr().out
    assert "470 cycles" in text and "max |diff|" in text
    with np.load(out) as z:
        assert z["current_replayed_a"].shape == (470, 2)
        assert json.loads(str(z["summary_json"]))["enables"] == 2
    args.log = tmp_path / "absent.log"
    assert replay_main(args) == 1


def test_grouping_rules_on_a_hand_written_log(tmp_path: Path) -> None:
    """Late, duplicate and stale frames are classified as the daemon's JointBus would."""
    cfg = load_config(CONFIG, OVERRIDES)
    frames = [
        encode_nmt(NmtCommand.ENABLE),
        encode_sync(1),
        encode_feedback(1, 10, 0, 1),
        encode_feedback(2, 20, 0, 1),
        encode_current_cmd(1, 0.1, 1),
        encode_current_cmd(2, 0.2, 1),
        encode_sync(2),
        encode_feedback(1, 11, 0, 2),
        encode_current_cmd(1, 0.1, 2),
        encode_current_cmd(2, 0.2, 2),
        encode_feedback(2, 21, 0, 2),  # after the cycle's commands: late, node 2 missing in cycle 2
        encode_sync(3),
        encode_feedback(1, 99, 0, 2),  # answers SYNC 2: stale, whenever it arrives
        encode_feedback(2, 22, 0, 3),
        encode_feedback(2, 23, 0, 3),  # duplicate
        encode_feedback(1, 12, 0, 3),
        (0x7FF, b"\x00"),  # not ours
        (0x181, b"\x00"),  # our identifier, wrong DLC
        encode_current_cmd(1, 0.3, 2),  # the previous cycle's seq: not this cycle's command
        encode_current_cmd(2, 0.4, 3),
    ]
    log = tmp_path / "hand.log"
    with can.Logger(log) as writer:
        for i, (fid, data) in enumerate(frames):
            writer.on_message_received(
                can.Message(timestamp=100.0 + i * 1e-4, arbitration_id=fid, data=data, is_extended_id=False)
            )
        writer.on_message_received(can.Message(timestamp=101.0, arbitration_id=0x1234, is_extended_id=True))
    r = replay(log, cfg, "pd")
    s = r.summary
    assert (s.cycles, s.enables, s.enabled_cycles) == (3, 1, 3)
    assert s.missing_feedback_cycles == 1 and r.complete.tolist() == [True, False, True]
    assert s.late_feedback == 3
    assert s.malformed_frames == 1 and s.other_frames == 2
    assert r.seq.tolist() == [1, 2, 3]
    np.testing.assert_allclose(r.current_recorded_a[:2], [[0.1, 0.2], [0.1, 0.2]])
    assert np.isnan(r.current_recorded_a[2, 0]) and r.current_recorded_a[2, 1] == pytest.approx(0.4)
    assert s.compared_cycles == 2
    np.testing.assert_allclose(r.log_time_s, [1e-4, 6e-4, 11e-4], atol=2e-6)  # SYNC times
    np.testing.assert_array_equal(r.current_replayed_a[1], r.current_replayed_a[0])  # held while missing
