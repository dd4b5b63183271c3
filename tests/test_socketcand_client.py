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


def client_reading(listener: socket.socket, lines: bytes) -> tuple[SocketcandBus, threading.Event]:
    done = threading.Event()
    threading.Thread(target=_serve_once, args=(listener, lines, done), daemon=True).start()
    bus = SocketcandBus(channel="vcan0", host="127.0.0.1", port=listener.getsockname()[1], prefer_unix=False)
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
