"""Replay of a wall-time log: the real hub, the emulator in wall time, the daemon's real-time loop.

The log is what the daemon's LoggingBus saw, in the order it handled it. Lateness is whatever
this machine produced, plus a burst the emulator injects (node 2's FEEDBACK 1.2 ms late for
10 ms, node 1's dropped for 2 ms): replies after the window, stale ones in the next cycle's
collect, and a disable and a second enable in the middle. Replay must give every enabled cycle's
currents back to one wire step: it runs the loop's own cycle step (service.cycle), so only the
log's reading could differ.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support import CONFIG, user_chain

from drivers.traffic_log import open_logged_bus
from service.config import load_config
from service.daemon import build_loop, check_modules
from service.loop import ControlLoop, RobotState
from service.replay import replay
from service.rtsched import enter_realtime, leave_realtime

pytestmark = pytest.mark.wall_time
WIRE_LSB_A = 1e-4
# Tolerant timing and velocity limits: this test is about replay, not the machine. The chain takes
# real-time priority where it may (as a user starts it), and the daemon numbers each SYNC for the
# period it leaves in (Clock.catch_up). But a hub held up on a loaded machine still delivers a
# SYNC milliseconds late: the modules latch then, the sequence says a period passed, and the
# estimated velocity jumps past the 2 rad/s limit (CI, twice in 20 suite runs), or the chain goes
# 100 ms without a reply (CI once: the feedback limits are their maximum, 100 cycles, and the
# modules' watchdog is 1 s here; a longer stall reruns the test, see conftest.py).
# Replay computes the same estimates from the same log, so a jump is reproduced, not hidden.
TOLERANT = [
    "loop.missing_cycles_limit=100",
    "loop.late_cycles_limit=100",
    "loop.enable_confirm_s=1.0",
    "modules.0.dq_max_rad_s=20",
    "modules.1.dq_max_rad_s=20",
]


@pytest.fixture
def chain(tmp_path: Path) -> Iterator[int]:
    """The bus and a wall-time emulator that drops node 1's FEEDBACK for 2 ms and delays node 2's."""
    faults = [
        "drop_feedback:node=1,at=1.5,duration=0.002",
        "delay_feedback:node=2,at=2.0,duration=0.01,delay=0.0012",
    ]
    args = ["--time", "wall", "--set", "emulator.watchdog_ms=1000"]
    args += [a for f in faults for a in ("--fault", f)]
    with user_chain(tmp_path, *args) as port:
        yield port


def _schedule(loop: ControlLoop) -> None:
    """Enable at once (it acts after the 0.5 s real-time warm-up), disable at 1.3 s, enable again
    at 1.7 s: commands act at cycle boundaries."""
    if loop.cycle in (100, 1700):
        loop.request_enable()
    elif loop.cycle == 1300:
        loop.disable("test")


def test_replay_of_a_wall_time_hub_log_gives_every_enabled_cycles_currents(
    chain: int, tmp_path: Path
) -> None:
    cfg = load_config(CONFIG, [f"bus.port={chain}", *TOLERANT])
    log = tmp_path / "run.log"
    loop = build_loop(cfg, open_logged_bus(cfg.bus.to_bus_config(), log), commands=_schedule)
    try:
        check_modules(loop, timeout_s=10.0)
        rt = enter_realtime(cfg.realtime.daemon_priority, lock=False)  # this thread only
        try:
            loop.run(3.2)
        finally:
            if rt.fifo:
                leave_realtime()
        assert loop.state is RobotState.ENABLED, loop.fault_cause
    finally:
        loop.shutdown()
        loop.bus.bus.shutdown()
    assert loop.bus.counters.stale_feedback >= 5  # the delayed burst (and whatever the machine added)
    # 1.2 ms late: most of the burst's replies complete the previous SYNC's set in the next window
    assert loop.bus.counters.delayed_samples >= 3

    result = replay(log, cfg)
    s = result.summary
    assert s.enables == 2
    assert s.daemon_faults == 0
    assert s.late_feedback >= 5
    # Replay runs the daemon's rule for delayed samples: the currents below agree only if it does
    # (0.6-1.3 A apart without it). Their counts may differ in disabled cycles, which put no
    # command on the wire, so the log cannot show where their window closed.
    assert s.delayed_sample_cycles >= 3
    # every enabled cycle has a recorded command set to compare with
    assert s.compared_cycles == s.enabled_cycles > 2000
    assert s.max_abs_current_diff_a <= WIRE_LSB_A
    moving = np.nanmax(np.abs(result.current_recorded_a), axis=0)
    assert np.all(moving > 0.05)  # the comparison is of real commands, not of zeros
