"""The wire-timing split of a bus log: written as candump by python-can, read back, timed by cycle."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import encode_current_cmd, encode_feedback, encode_nmt, encode_status, encode_sync
from drivers.protocol import FaultFlag, ModuleState, NmtCommand
from drivers.traffic_log import read_frames
from drivers.wire_timing import wire_timing

PERIOD_S = 1e-3


def _msg(frame: tuple[int, bytes], t_s: float, *, rx: bool) -> can.Message:
    can_id, data = frame
    return can.Message(timestamp=t_s, arbitration_id=can_id, data=data, is_extended_id=False, is_rx=rx)


def _cycle(seq: int, t0: float, fb_us: tuple[float, float], cmd_us: float | None) -> list[can.Message]:
    """SYNC at t0, FEEDBACK of nodes 1 and 2 after fb_us, both commands after cmd_us (None: disabled),
    in the order the daemon handles them: a FEEDBACK stamped after the commands comes after them."""
    fb = [
        _msg(encode_feedback(n, 100, 200, seq), t0 + us * 1e-6, rx=True)
        for n, us in zip((1, 2), fb_us, strict=True)
    ]
    if cmd_us is None:
        return [_msg(encode_sync(seq), t0, rx=False), *fb]
    cmd = [_msg(encode_current_cmd(n, 0.1, seq), t0 + cmd_us * 1e-6, rx=False) for n in (1, 2)]
    before = [m for m in fb if m.timestamp <= cmd[0].timestamp]
    after = [m for m in fb if m.timestamp > cmd[0].timestamp]
    return [_msg(encode_sync(seq), t0, rx=False), *before, *cmd, *after]


def _write_log(path: Path, msgs: list[can.Message]) -> None:
    with can.Logger(str(path)) as log:
        for m in msgs:  # in handling order, as LoggingBus writes
            log.on_message_received(m)


def test_a_logged_run_splits_into_modules_and_host_side(tmp_path: Path) -> None:
    t0 = 1_800_000_000.0
    msgs: list[can.Message] = []
    msgs += _cycle(1, t0, (200.0, 300.0), 500.0)  # modules 300 µs, host 200 µs
    msgs += _cycle(2, t0 + 1e-3, (250.0, 100.0), 900.0)  # modules 250, host 650
    msgs += _cycle(3, t0 + 2e-3, (700.0, 900.0), 1200.0)  # over the period, modules slow
    msgs += _cycle(4, t0 + 3e-3, (200.0, 800.0), 760.0)  # late: commands before node 2's FEEDBACK
    msgs += _cycle(5, t0 + 4e-3, (200.0, 300.0), None)  # disabled: no commands
    # node 2 silent in cycle 6; a STATUS and a malformed FEEDBACK in between time nothing
    msgs += [
        _msg(encode_sync(6), t0 + 5e-3, rx=False),
        _msg(encode_feedback(1, 1, 2, 6), t0 + 5.2e-3, rx=True),
    ]
    msgs += [_msg(encode_current_cmd(n, 0.0, 6), t0 + 5.8e-3, rx=False) for n in (1, 2)]
    msgs.append(_msg(encode_status(1, ModuleState.ENABLED, FaultFlag.NONE, 0.1, 6), t0 + 5.9e-3, rx=True))
    msgs.append(can.Message(timestamp=t0 + 5.95e-3, arbitration_id=0x182, data=b"\x01", is_rx=True))
    log = tmp_path / "bus.log"
    _write_log(log, msgs)

    t = wire_timing(read_frames(log), PERIOD_S)

    assert (t.syncs, t.complete, t.late, t.nodes) == (6, 3, 1, (1, 2))
    assert abs(t.modules_side.max_s - 900e-6) < 2e-6
    assert abs(t.host_side.max_s - 650e-6) < 2e-6
    assert abs(t.total.p50_s - 900e-6) < 2e-6  # totals 500, 900, 1200 µs
    assert (t.over_period, t.over_period_modules_slow) == (1, 1)
    assert "3 complete cycles, 1 late" in t.lines()[0]


def test_a_feedback_stamped_in_time_but_handled_after_the_commands_is_late() -> None:
    """The hub stamps a FEEDBACK when it reads it; the daemon may get it after its window closed."""
    t0 = 1000.0
    msgs = [
        _msg(encode_sync(9), t0, rx=False),
        _msg(encode_feedback(1, 1, 2, 9), t0 + 300e-6, rx=True),
        *(_msg(encode_current_cmd(n, 0.1, 9), t0 + 900e-6, rx=False) for n in (1, 2)),
        _msg(encode_feedback(2, 1, 2, 9), t0 + 740e-6, rx=True),  # stamped before, handled after
        _msg(encode_sync(10), t0 + 1e-3, rx=False),
        _msg(encode_feedback(1, 1, 2, 10), t0 + 1.2e-3, rx=True),
        *(_msg(encode_current_cmd(n, 0.1, 10), t0 + 1.9e-3, rx=False) for n in (1, 2)),
        _msg(encode_sync(11), t0 + 2e-3, rx=False),
        _msg(encode_feedback(2, 1, 2, 10), t0 + 2.1e-3, rx=True),  # after the next SYNC
    ]
    t = wire_timing(iter(msgs), PERIOD_S)
    assert (t.complete, t.late) == (0, 2)


def test_disable_and_estop_cycles_and_other_modules_are_left_out() -> None:
    t0 = 1000.0
    msgs = _cycle(1, t0, (200.0, 300.0), 500.0)
    msgs += _cycle(2, t0 + 1e-3, (200.0, 300.0), None)  # disabled ...
    msgs += [_msg(encode_nmt(NmtCommand.DISABLE, 0), t0 + 1.4e-3, rx=False)]  # ... zero currents and DISABLE
    msgs += [_msg(encode_current_cmd(n, 0.0, 2), t0 + 1.4e-3, rx=False) for n in (1, 2)]
    msgs += [_msg(encode_feedback(3, 5, 5, 1), t0 + 100e-6, rx=True)]  # a module nobody commands
    msgs += [_msg(encode_sync(3), t0 + 2e-3, rx=True)]  # another master's SYNC: not ours
    t = wire_timing(iter(msgs), PERIOD_S)
    assert (t.syncs, t.complete, t.late, t.nodes) == (2, 1, 0, (1, 2))
    assert abs(t.total.max_s - 500e-6) < 1e-9


def test_a_log_without_direction_marks_is_read_by_identifier(tmp_path: Path) -> None:
    t0 = 1000.0
    msgs = _cycle(1, t0, (200.0, 300.0), 500.0) + _cycle(2, t0 + 1e-3, (250.0, 100.0), 900.0)
    for m in msgs:
        m.is_rx = True  # another tool's candump: every frame reads as received
    t = wire_timing(iter(msgs), PERIOD_S)
    assert (t.syncs, t.complete) == (2, 2)
    assert abs(t.host_side.max_s - 650e-6) < 1e-9


def test_a_wrapped_sequence_times_the_newest_sync(tmp_path: Path) -> None:
    t0 = 1_800_000_000.0
    msgs = _cycle(65535, t0, (100.0, 100.0), 300.0) + _cycle(0, t0 + 1e-3, (200.0, 200.0), 400.0)
    msgs += _cycle(65535, t0 + 2e-3, (300.0, 300.0), 500.0)  # the same seq again, 65536 periods on
    log = tmp_path / "wrap.log"
    _write_log(log, msgs)
    t = wire_timing(read_frames(log), PERIOD_S)
    assert t.complete == 3
    assert abs(t.modules_side.max_s - 300e-6) < 2e-6


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(10.0, 900.0), st.floats(10.0, 900.0), st.floats(0.0, 900.0), st.booleans()),
        min_size=1,
        max_size=30,
    )
)
def test_the_split_matches_the_cycles_it_was_built_from(
    cycles: list[tuple[float, float, float, bool]],
) -> None:
    t0 = 1000.0  # in memory, not through a log: small times keep the differences exact to 1e-12 s
    msgs: list[can.Message] = []
    modules, host = [], []
    late = 0
    for k, (a, b, extra, held) in enumerate(cycles):
        last = max(a, b)
        cmd = last - 5.0 if held else last + extra  # held: the window closed before the last reply
        msgs += _cycle(k, t0 + k * 2e-3, (a, b), cmd)
        if held:
            late += 1
        else:
            modules.append(last * 1e-6)
            host.append(extra * 1e-6)
    t = wire_timing(iter(msgs), PERIOD_S)
    assert (t.complete, t.late) == (len(modules), late)
    if modules:
        assert abs(t.modules_side.max_s - max(modules)) < 1e-9
        assert abs(t.host_side.p50_s - float(np.percentile(host, 50))) < 1e-9
