"""`drivers.socketcand` against a socketcand server that is not ours: what it sends, the client reads.

The server is a real TCP socket on loopback speaking raw mode by hand, as a third-party socketcand
would; whatever it sends, the client must not raise out of `recv` (the daemon's loop would die) and
must deliver every well-formed frame around a bad one.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.socketcand import SocketcandBus


def _serve_once(listener: socket.socket, lines: bytes, done: threading.Event) -> None:
    conn, _ = listener.accept()
    with conn:
        conn.sendall(b"< hi >")
        buf = b""
        for _ in range(2):  # `< open vcan0 >`, `< rawmode >`
            while b">" not in buf:
                buf += conn.recv(256)
            buf = buf.split(b">", 1)[1]
            conn.sendall(b"< ok >")
        conn.sendall(lines)
        done.wait(10)


@pytest.fixture
def listener() -> Iterator[socket.socket]:
    with socket.create_server(("127.0.0.1", 0)) as s:
        yield s


def client_reading(
    listener: socket.socket, lines: bytes, can_filters: list[dict[str, int | bool]] | None = None
) -> tuple[SocketcandBus, threading.Event]:
    done = threading.Event()
    threading.Thread(target=_serve_once, args=(listener, lines, done), daemon=True).start()
    port = listener.getsockname()[1]
    bus = SocketcandBus(
        channel="vcan0", host="127.0.0.1", port=port, prefer_unix=False, can_filters=can_filters
    )
    return bus, done


def test_a_frame_with_an_odd_number_of_digits_is_skipped_and_the_next_one_arrives(
    listener: socket.socket,
) -> None:
    bus, done = client_reading(listener, b"< frame 181 1.000000 ABC >< frame 182 2.000000 0102 >")
    try:
        msg = bus.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x182 and bytes(msg.data) == b"\x01\x02"
        assert msg.timestamp == 2.0 and bus.malformed_lines == 1
    finally:
        done.set()
        bus.shutdown()


@settings(max_examples=40, deadline=None)
@given(
    junk=st.binary(max_size=40).filter(lambda b: b"<" not in b and b">" not in b),
    digits=st.text("0123456789abcdefABCDEF", max_size=17),
)
def test_no_line_makes_recv_raise(junk: bytes, digits: str) -> None:
    """Any frame body the server's regular expression accepts, and junk between lines."""
    with socket.create_server(("127.0.0.1", 0)) as s:
        line = b"< frame 123 5.5 " + digits.encode() + b" >"
        bus, done = client_reading(s, junk + line + b"< frame 7FF 6.0 00 >")
        try:
            seen: list[can.Message] = []
            while not seen or seen[-1].arbitration_id != 0x7FF:
                msg = bus.recv(timeout=5.0)
                assert msg is not None, "the good frame after the line never came"
                seen.append(msg)
            whole = len(digits) % 2 == 0
            assert len(seen) == (2 if whole else 1)
            if whole:
                assert bytes(seen[0].data) == bytes.fromhex(digits)
        finally:
            done.set()
            bus.shutdown()


def test_an_acceptance_filter_drops_foreign_frames_before_parsing_and_lets_errors_through(
    listener: socket.socket,
) -> None:
    """As a CAN controller's filter: only what it takes becomes a Message; bus errors always come."""
    takes = [{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x200, "can_mask": 0x780}]
    lines = (
        b"< frame 080 1.0 0001 >< frame 123 1.1 00 >< frame 12345678 1.2 01 >"
        b"< frame 202 1.3 0000 >< error 20000004 1.4 >< frame 7FF 1.5 >"
    )
    bus, done = client_reading(listener, lines, takes)
    try:
        got: list[tuple[int, bool]] = []
        while len(got) < 3:
            msg = bus.recv(timeout=5.0)
            assert msg is not None, f"only {got} arrived"
            got.append((msg.arbitration_id, msg.is_error_frame))
        assert got == [(0x080, False), (0x202, False), (0x004, True)]  # the error class, as the driver says
        assert bus.recv(timeout=0.2) is None and bus.filtered_frames == 3
    finally:
        done.set()
        bus.shutdown()


_filter = st.fixed_dictionaries(
    {"can_id": st.integers(0, 0x7FF), "can_mask": st.integers(0, 0x7FF)},
    optional={"extended": st.booleans()},
)


@settings(max_examples=30, deadline=None)
@given(
    filters=st.lists(_filter, min_size=1, max_size=3),
    frames=st.lists(st.tuples(st.integers(0, 0x1FFFFFFF), st.booleans()), min_size=1, max_size=12),
)
def test_the_filter_takes_exactly_what_python_cans_own_filtering_takes(
    filters: list[dict[str, int | bool]], frames: list[tuple[int, bool]]
) -> None:
    """The driver's filter and python-can's software filter (BusABC) agree on every frame."""
    frames = [(i if ext else i & 0x7FF, ext) for i, ext in frames]
    frames = [f for f in frames if f != (0x7FF, False)]  # 7FF is the end marker, taken on purpose
    lines = (
        b"".join(b"< frame " + (b"%08X" % i if ext else b"%03X" % i) + b" 1.0 00 >" for i, ext in frames)
        + b"< frame 7FF 2.0 01 >"
    )  # the end marker
    reference = can.Bus(interface="virtual", channel="filter-reference", receive_own_messages=False)
    try:
        reference.set_filters(filters)  # type: ignore[arg-type]
        want = [
            (i, ext)
            for i, ext in frames
            if reference._matches_filters(can.Message(arbitration_id=i, is_extended_id=ext))
        ]
    finally:
        reference.shutdown()
    with socket.create_server(("127.0.0.1", 0)) as s:
        marker = [{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": False}]
        bus, done = client_reading(s, lines, [*filters, *marker])
        try:
            got = []
            while True:
                msg = bus.recv(timeout=5.0)
                assert msg is not None, "the end marker never came"
                if msg.arbitration_id == 0x7FF and bytes(msg.data) == b"\x01":
                    break
                got.append((msg.arbitration_id, msg.is_extended_id))
        finally:
            done.set()
            bus.shutdown()
    assert got == want


def test_setting_a_filter_on_a_server_that_went_away_does_not_raise_and_the_next_recv_does(
    listener: socket.socket,
) -> None:
    """The hub's filter is a saving: losing it must not turn `set_filters` (a reopen path calls it
    on a fresh bus) into a failure; the lost server is reported where a bus reports it."""
    bus, done = client_reading(listener, b"")
    try:
        done.set()  # the server closes its end
        with pytest.raises(can.CanOperationError, match="closed"):
            bus.recv(timeout=5.0)
        for can_id in (0x181, 0x182, 0x183):  # the first write may still be taken; the later ones fail
            bus.set_filters([{"can_id": can_id, "can_mask": 0x7FF, "extended": False}])
        assert bus._hub_filters is False
    finally:
        bus.shutdown()
