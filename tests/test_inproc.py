"""The in-process lockstep bus: every other endpoint gets each frame, in order, unchanged."""

from __future__ import annotations

import threading
import time

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

frames = st.builds(
    lambda ext, i, data: can.Message(
        arbitration_id=i % (1 << (29 if ext else 11)), is_extended_id=ext, data=data
    ),
    st.booleans(),
    st.integers(0, (1 << 29) - 1),
    st.binary(max_size=8),
)


@given(st.lists(frames, max_size=30))
def test_frames_arrive_unchanged_in_order_at_every_other_endpoint(sent: list[can.Message]) -> None:
    a, b, c = (can.Bus(interface="mrm_inproc", channel="prop") for _ in range(3))
    try:
        for m in sent:
            a.send(m)
        for rx in (b, c):
            got = [rx.recv(0) for _ in sent]
            assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [  # type: ignore[union-attr]
                (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent
            ]
            assert rx.recv(0) is None
        assert a.recv(0) is None  # never its own frames
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_a_receive_with_timeout_wakes_on_a_frame_and_times_out_without() -> None:
    a, b = can.Bus(interface="mrm_inproc", channel="wait"), can.Bus(interface="mrm_inproc", channel="wait")
    try:
        t0 = time.monotonic()
        assert b.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.05
        threading.Timer(0.05, lambda: a.send(can.Message(arbitration_id=0x12, data=b"\x01"))).start()
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x12
    finally:
        a.shutdown()
        b.shutdown()


def test_a_shut_endpoint_refuses_to_send_and_leaves_the_channel() -> None:
    a, b = can.Bus(interface="mrm_inproc", channel="shut"), can.Bus(interface="mrm_inproc", channel="shut")
    b.shutdown()
    a.send(can.Message(arbitration_id=1))  # nobody left to receive: fine
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1))
