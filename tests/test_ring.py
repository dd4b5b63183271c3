"""The shared-memory telemetry ring: rows in order, drops counted, wrap, layouts checked, two processes."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.sample import CycleSample
from service.telemetry.ring import Field, RingReader, RingWriter, RowLayout
from service.telemetry.rows import SampleWriter, sample_layout, samples_from_rows

LAYOUT = RowLayout([Field("seq"), Field("x", (2,)), Field("w", (2, 3))])


def write(w: RingWriter, seq_value: float) -> int:
    row = w.row()
    row[:] = seq_value
    return w.commit()


def test_rows_come_back_in_order_with_their_values() -> None:
    w = RingWriter(LAYOUT, capacity=8)
    r = RingReader(w.fd, LAYOUT)
    for k in range(5):
        write(w, k)
    first, rows = r.read()
    assert first == 0 and rows.shape == (5, LAYOUT.width)
    assert LAYOUT.column(rows, "seq").tolist() == [0, 1, 2, 3, 4]
    assert LAYOUT.column(rows, "w").shape == (5, 2, 3)
    assert r.read()[1].shape == (0, LAYOUT.width)
    assert r.dropped == 0
    w.release()
    r.release()


def test_a_lapping_writer_makes_the_reader_count_drops_and_skip_to_the_oldest_row() -> None:
    w = RingWriter(LAYOUT, capacity=8)
    r = RingReader(w.fd, LAYOUT)
    for k in range(20):  # the reader sleeps through 20 rows of an 8-row ring
        write(w, k)
    first, rows = r.read()
    assert r.dropped == 12
    assert first == 12 and LAYOUT.column(rows, "seq").tolist() == list(range(12, 20))
    write(w, 20)
    assert LAYOUT.column(r.read()[1], "seq").tolist() == [20]
    w.release()
    r.release()


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(2, 16), batches=st.lists(st.integers(0, 40), min_size=1, max_size=12))
def test_every_row_is_either_read_once_or_counted_as_dropped(capacity: int, batches: list[int]) -> None:
    """Whatever the interleaving of writes and reads, rows arrive in order, none twice, and
    read + dropped == written."""
    w = RingWriter(LAYOUT, capacity=capacity)
    r = RingReader(w.fd, LAYOUT)
    seen: list[int] = []
    written = 0
    for n in batches:
        for _ in range(n):
            write(w, written)
            written += 1
        _, rows = r.read()
        seen += [int(x) for x in LAYOUT.column(rows, "seq")]
    assert seen == sorted(set(seen))
    assert len(seen) + r.dropped == written
    w.release()
    r.release()


def test_wait_for_space_is_back_pressure_for_lockstep() -> None:
    w = RingWriter(LAYOUT, capacity=4)
    r = RingReader(w.fd, LAYOUT)
    for k in range(4):
        write(w, k)
    assert w.free_slots() == 0
    assert not w.wait_for_space(0.01)  # nobody reads: no room, bounded wait
    r.read(2)
    assert w.free_slots() == 2 and w.wait_for_space(0.01)
    r.stop()  # the reader is gone: a waiting writer gives up at once
    for k in range(2):
        write(w, k)
    assert not w.wait_for_space(10.0)
    w.release()
    r.release()


def test_a_reader_with_another_layout_is_refused() -> None:
    w = RingWriter(LAYOUT, capacity=4)
    with pytest.raises(ValueError, match="another row layout"):
        RingReader(w.fd, RowLayout([Field("seq"), Field("x", (3,))]))
    w.release()


def test_layout_spec_round_trip_and_duplicates_refused() -> None:
    assert RowLayout.from_spec(LAYOUT.to_spec()).digest() == LAYOUT.digest()
    with pytest.raises(ValueError, match="duplicate"):
        RowLayout([Field("a"), Field("a")])


def _sample(seq: int, n: int = 2, nodes: int = 5) -> CycleSample:
    v = np.arange(n, dtype=float) + seq
    w = np.full((n, nodes), float(seq))
    # a law switch every 4 cycles: rows carry one law's signals, then the other's
    signals = {"u_robust_nm": v, "w_z": w} if seq % 8 < 4 else {"u_robust_nm": -v}
    return CycleSample(seq, seq * 1e-3, v, v, v, v, v, v, v, 1e-3, 2e-4, seq % 7 == 0, signals,
                       missing_nodes=(2,) if seq % 5 == 0 else (), enabled=True, wake_late_s=1e-5,
                       compute_s=3e-5)  # fmt: skip


def test_samples_survive_the_row_layout_exactly() -> None:
    layout = sample_layout(2, {"u_robust_nm": (2,), "w_z": (2, 5), "w_d": (2, 5)})
    w = RingWriter(layout, capacity=64)
    writer = SampleWriter(layout, [1, 2])
    sent = [_sample(k) for k in range(10)]
    for s in sent:
        writer.fill(w.row(), s)
        w.commit()
    r = RingReader(w.fd, layout)
    _, rows = r.read()
    back = samples_from_rows(layout, rows, [1, 2])
    for a, b in zip(sent, back, strict=True):
        assert (a.seq, a.t_s, a.deadline_missed, a.missing_nodes, a.enabled) == (
            b.seq,
            b.t_s,
            b.deadline_missed,
            b.missing_nodes,
            b.enabled,
        )
        assert a.signals.keys() == b.signals.keys()  # w_d has room in the row, no law reported it
        for name in a.signals:
            np.testing.assert_array_equal(a.signals[name], b.signals[name])
        np.testing.assert_array_equal(a.q_rad, b.q_rad)
    w.release()
    r.release()


def test_another_process_reads_the_ring_through_the_inherited_fd() -> None:
    """As the publisher process does: the memfd is inherited, mapped, read while being written."""
    w = RingWriter(LAYOUT, capacity=1 << 12)
    code = (
        "import sys\n"
        "from service.telemetry.ring import Field, RingReader, RowLayout\n"
        "L = RowLayout([Field('seq'), Field('x', (2,)), Field('w', (2, 3))])\n"
        f"r = RingReader({w.fd}, L)\n"
        "seen = []\n"
        "while len(seen) + r.dropped < 3000:\n"
        "    _, rows = r.read()\n"
        "    seen += [int(x) for x in L.column(rows, 'seq')]\n"
        "ok = seen == sorted(set(seen))\n"
        "print(len(seen), r.dropped, ok)\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], pass_fds=(w.fd,), stdout=subprocess.PIPE, text=True, env=os.environ
    )
    for k in range(3000):
        write(w, k)
    out, _ = child.communicate(timeout=60)
    n_seen, dropped, ok = out.split()
    assert ok == "True" and int(n_seen) + int(dropped) == 3000 and int(n_seen) > 0
    w.release()
