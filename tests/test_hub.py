"""The userspace bus with real python-can `socketcand` clients, raw sockets and processes."""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from can.typechecking import CanFilter
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import wait_until

from drivers.bus import BusConfig
from drivers.bus import open_bus as open_ours
from drivers.busload import frame_time_s
from drivers.socketcand import SocketcandBus, unix_socket_path
from virtual_bus.hub import HubConfig, HubStats, HubThread, _Client

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _quiet_socketcand_log() -> None:
    # python-can warns "Got incomplete message" whenever a TCP read splits a line (harmless).
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


@pytest.fixture
def hub() -> Iterator[HubThread]:
    with HubThread(HubConfig(port=0)) as h:
        yield h


def open_bus(port: int, channel: str = "vcan0") -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel=channel, tcp_tune=True)


def open_lean(port: int) -> SocketcandBus:
    """The project's own client (`mrm_socketcand`), opened as the daemon opens its bus."""
    bus = open_ours(BusConfig("mrm_socketcand", channel="vcan0", host="127.0.0.1", port=port))
    assert isinstance(bus, SocketcandBus)
    return bus


def recv_n(bus: can.BusABC, n: int, timeout_s: float = 10.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(min(left, 0.5))
        if m is not None:
            out.append(m)
    return out


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def seq_msg(arb_id: int, seq: int, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=seq.to_bytes(4, "little"), is_extended_id=extended)


class RawClient:
    """A hand-driven TCP client, for what python-can would never send."""

    def __init__(self, port: int, rcvbuf: int | None = None, *, unix: bool = False) -> None:
        self.sock = socket.socket(socket.AF_UNIX if unix else socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(str(unix_socket_path(port)) if unix else ("127.0.0.1", port))
        self.buf = b""
        self.eof = False

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read_until(self, pred: Callable[[bytes], bool], timeout_s: float = 5.0) -> bytes:
        deadline = time.monotonic() + timeout_s
        while not pred(self.buf):
            left = deadline - time.monotonic()
            if left <= 0 or self.eof:
                raise AssertionError(f"raw client: condition not met; have {self.buf[-300:]!r}")
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(65536)
            except (TimeoutError, ConnectionResetError):
                continue
            if not chunk:
                self.eof = True
            self.buf += chunk
        return self.buf

    def wait_closed_by_peer(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                continue
            except ConnectionResetError:
                return
            if not chunk:
                return
            self.buf += chunk
        raise AssertionError("hub did not close the connection")

    def handshake(self, channel: bytes = b"vcan0") -> None:
        self.read_until(lambda b: b == b"< hi >")
        self.send(b"< open " + channel + b" >")
        self.read_until(lambda b: b.endswith(b"< ok >"))
        self.send(b"< rawmode >")
        self.read_until(lambda b: b.count(b"< ok >") == 2)
        self.buf = b""

    def close(self) -> None:
        self.sock.close()


# -- basic exchange ---------------------------------------------------------------


def test_python_can_clients_exchange_all_frame_shapes(hub: HubThread) -> None:
    a, b = open_bus(hub.port), open_bus(hub.port)
    try:
        sent = [
            can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),  # DLC 0
            can.Message(arbitration_id=0x7FF, data=b"\x00\xff", is_extended_id=False),
            can.Message(arbitration_id=0x001, data=bytes(range(1, 9)), is_extended_id=False),
            can.Message(arbitration_id=0x000, data=b"\x10", is_extended_id=True),
            can.Message(arbitration_id=0x1FFFFFFF, data=b"\xde\xad\xbe\xef", is_extended_id=True),
        ]
        for m in sent:
            a.send(m)
        got = recv_n(b, len(sent))
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) for m in got] == [
            (m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) for m in sent
        ]
        assert all(not m.is_error_frame and m.timestamp > 0 for m in got)
        # No echo to the sender: the first thing `a` receives is b's marker.
        b.send(seq_msg(0x123, 42))
        (marker,) = recv_n(a, 1)
        assert (marker.arbitration_id, bytes(marker.data)) == (0x123, (42).to_bytes(4, "little"))
        wait_for(lambda: hub.stats.frames_in == len(sent) + 1, what="frames_in")
        s = hub.stats
        assert (s.frames_out, s.bad_lines, s.clients_now, s.clients_total) == (len(sent) + 1, 0, 2, 2)
    finally:
        a.shutdown()
        b.shutdown()
    wait_for(lambda: hub.stats.clients_now == 0, what="clients to leave")


def test_wire_format_seen_by_a_raw_client(hub: HubThread) -> None:
    raw = RawClient(hub.port)
    bus = open_bus(hub.port)
    try:
        raw.handshake()
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x181, data=b"\x01\x00\xab", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDEF, data=b"\x0f", is_extended_id=True))
        buf = raw.read_until(lambda b: b.count(b">") >= 3)
        assert re.fullmatch(
            rb"< frame 080 \d+\.\d{6}  >< frame 181 \d+\.\d{6} 0100AB >< frame 01ABCDEF \d+\.\d{6} 0F >",
            buf,
        ), buf
        raw.send(b"< echo >")
        raw.read_until(lambda b: b.endswith(b"< echo >"))
    finally:
        raw.close()
        bus.shutdown()


def test_wrong_channel_is_refused_with_a_clear_error(hub: HubThread) -> None:
    with pytest.raises(can.CanError, match="vcan0"):
        open_bus(hub.port, channel="can7")
    wait_for(lambda: hub.stats.clients_now == 0, what="refused client to be closed")


def test_ordering_preserved_for_5000_frames(hub: HubThread) -> None:
    a, b, c = open_bus(hub.port), open_bus(hub.port), open_bus(hub.port)
    try:
        n = 5000
        for i in range(n):
            a.send(seq_msg(0x200 + i % 8, i))
        for rx in (b, c):
            got = recv_n(rx, n)
            assert len(got) == n
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
            assert [m.arbitration_id for m in got] == [0x200 + i % 8 for i in range(n)]
        wait_for(lambda: hub.stats.frames_out == 2 * n, what="frames_out")
        assert hub.stats.frames_in == n
    finally:
        for bus in (a, b, c):
            bus.shutdown()


# -- three processes --------------------------------------------------------------


def _peer(port: int, me: int, n_peers: int, n_frames: int, barrier: Any, results: Any) -> None:
    """One process on the bus: send numbered frames, check everyone else's arrive in order."""
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    bus = open_bus(port)
    expected = {p: 0 for p in range(n_peers) if p != me}
    errors: list[str] = []

    def take(m: can.Message) -> None:
        sender, seq = m.arbitration_id - 0x100, int.from_bytes(m.data[:4], "little")
        if sender not in expected or bytes(m.data[4:]) != bytes([sender]) * 4:
            errors.append(f"foreign frame {m}")
        elif seq != expected[sender]:
            errors.append(f"from {sender}: got {seq}, expected {expected[sender]}")
            expected[sender] = seq + 1
        else:
            expected[sender] = seq + 1

    barrier.wait(60)
    for i in range(n_frames):
        bus.send(can.Message(arbitration_id=0x100 + me, data=i.to_bytes(4, "little") + bytes([me]) * 4))
        while (m := bus.recv(0)) is not None:
            take(m)
    deadline = time.monotonic() + 60
    while sum(expected.values()) < n_frames * (n_peers - 1) and time.monotonic() < deadline:
        if (m := bus.recv(0.5)) is not None:
            take(m)
    results.put((me, expected, errors[:10]))
    barrier.wait(60)  # stay connected until everyone has everything
    bus.shutdown()


def test_three_clients_in_separate_processes(hub: HubThread) -> None:
    ctx = mp.get_context("spawn")
    n_peers, n_frames = 3, 2000
    barrier, results = ctx.Barrier(n_peers), ctx.Queue()
    procs = [
        ctx.Process(target=_peer, args=(hub.port, i, n_peers, n_frames, barrier, results))
        for i in range(n_peers)
    ]
    for p in procs:
        p.start()
    try:
        got = [results.get(timeout=120) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    for me, expected, errors in sorted(got):
        assert errors == [], f"peer {me}: {errors}"
        assert expected == {p: n_frames for p in range(n_peers) if p != me}, f"peer {me} lost frames"
    assert all(p.exitcode == 0 for p in procs)
    s = hub.stats
    assert (s.frames_in, s.frames_out, s.clients_total, s.dropped_clients) == (
        n_peers * n_frames,
        n_peers * n_frames * (n_peers - 1),
        n_peers,
        0,
    )


# -- misbehaving clients ----------------------------------------------------------

GARBAGE = [
    b"hello\n",
    b"< bogus >",
    b"<>",
    b"< send 123 2 1 >",  # DLC says 2, one byte
    b"< send FFF 0 >",  # 11-bit ID out of range
    b"< send 123 9 0 0 0 0 0 0 0 0 0 >",  # DLC > 8
    b"< send xyz 1 0 >",
    b"< send 123 1 100 >",  # byte > 0xFF
    b"< open vcan0 >",  # already open
    b"\x00\xff\xfe\n",  # binary junk outside '< >'
    b"<" + b"A" * 300 + b" >",
    b"< rawmode >< >",  # a valid command (answered `< ok >`), then an empty one
]


def test_garbage_and_vanishing_clients_do_not_disturb_others(hub: HubThread) -> None:
    a, b = open_bus(hub.port), open_bus(hub.port)
    g = RawClient(hub.port)
    g.handshake()
    stop = threading.Event()
    vanished = 0

    def misbehave() -> None:
        nonlocal vanished
        while not stop.is_set():
            for junk in GARBAGE:
                g.send(junk)
            v = RawClient(hub.port)
            v.read_until(lambda buf: buf == b"< hi >")
            v.send(b"< open vcan0 >")
            v.read_until(lambda buf: buf.endswith(b"< ok >"))
            v.send(b"< rawmode >< send 181 8 1 2 3")  # half a frame, then gone
            v.close()
            vanished += 1
            if vanished >= 5:
                return

    t = threading.Thread(target=misbehave)
    t.start()
    try:
        n = 1000
        got_b: list[can.Message] = []
        got_a: list[can.Message] = []
        for i in range(n):
            a.send(seq_msg(0x301, i))
            b.send(seq_msg(0x302, i))
            while (m := b.recv(0)) is not None:
                got_b.append(m)
            while (m := a.recv(0)) is not None:
                got_a.append(m)
        t.join(timeout=30)
        got_b += recv_n(b, n - len(got_b))
        got_a += recv_n(a, n - len(got_a))
        for got, arb in ((got_b, 0x301), (got_a, 0x302)):
            assert [(m.arbitration_id, int.from_bytes(m.data, "little")) for m in got] == [
                (arb, i) for i in range(n)
            ]
        assert vanished == 5
        # The garbage client is still served: it gets errors AND the bus traffic.
        g.send(b"< send 7ff 2 01 Ff >")  # valid: lower-case, padded hex
        (m,) = recv_n(a, 1)
        assert (m.arbitration_id, bytes(m.data)) == (0x7FF, b"\x01\xff")
        g.read_until(lambda buf: buf.count(b"< frame 301 ") == n)
        assert g.buf.count(b"< error ") == len(GARBAGE) * vanished
        s = hub.stats
        assert s.bad_lines == len(GARBAGE) * vanished
        assert s.frames_in == 2 * n + 1  # no half frame was ever forwarded
        assert s.dropped_clients == 0
        wait_for(lambda: hub.stats.clients_now == 3, what="vanished clients to be gone")
    finally:
        stop.set()
        t.join(timeout=10)
        g.close()
        a.shutdown()
        b.shutdown()


def test_unterminated_overlong_line_is_discarded(hub: HubThread) -> None:
    g, b = RawClient(hub.port), open_bus(hub.port)
    try:
        g.handshake()
        g.send(b"< send 123 1 " + b"1" * 300)  # never terminated
        g.read_until(lambda buf: b"longer than 256 bytes" in buf)
        g.send(b"1 >< send 124 1 2 >")  # the tail of the discarded line is junk, then a good frame
        (m,) = recv_n(b, 1)
        assert (m.arbitration_id, bytes(m.data)) == (0x124, b"\x02")
        assert hub.stats.bad_lines == 2 and hub.stats.frames_in == 1
    finally:
        g.close()
        b.shutdown()


def test_too_many_bad_lines_drop_the_client() -> None:
    with HubThread(HubConfig(port=0, max_bad_lines=20)) as h:
        g = RawClient(h.port)
        g.handshake()
        g.send(b"< nonsense >" * 21)
        g.wait_closed_by_peer()
        assert g.buf.count(b"< error ") >= 20
        wait_for(lambda: h.stats.dropped_clients == 1 and h.stats.clients_now == 0, what="drop")


def test_python_can_client_gets_error_frame_not_exception(hub: HubThread) -> None:
    # A CAN FD frame is beyond this classical bus; python-can must see an error frame, not crash.
    a, b = open_bus(hub.port), open_bus(hub.port)
    try:
        a.send(can.Message(arbitration_id=0x10, data=bytes(12), is_fd=True, is_extended_id=False))
        a.send(seq_msg(0x11, 7))
        (err,) = recv_n(a, 1)
        assert err.is_error_frame
        (ok,) = recv_n(b, 1)
        assert (ok.arbitration_id, int.from_bytes(ok.data, "little")) == (0x11, 7)
        assert hub.stats.bad_lines == 1
    finally:
        a.shutdown()
        b.shutdown()


def test_slow_client_is_dropped_without_stalling_others() -> None:
    with HubThread(HubConfig(port=0, client_buffer_bytes=32 * 1024)) as h:
        slow = RawClient(h.port, rcvbuf=4096)
        slow.handshake()  # ... and never reads again
        a, b = open_bus(h.port), open_bus(h.port)
        try:
            a.send(seq_msg(0x3FF, 0))  # b is live (past its join grace) once this arrives
            assert len(recv_n(b, 1)) == 1
            got: list[can.Message] = []
            i = 0
            deadline = time.monotonic() + 30
            while h.stats.dropped_clients == 0:
                assert time.monotonic() < deadline, "slow client never dropped"
                for _ in range(100):
                    a.send(can.Message(arbitration_id=0x400, data=i.to_bytes(8, "little")))
                    i += 1
                while (m := b.recv(0)) is not None:
                    got.append(m)
            got += recv_n(b, i - len(got))
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(i))
            s = h.stats
            assert (s.dropped_clients, s.clients_now) == (1, 2)
        finally:
            slow.close()
            a.shutdown()
            b.shutdown()


def test_a_receiver_behind_the_bus_waits_in_one_backlog_and_gets_every_frame_in_order() -> None:
    """WHY one backlog: queued as one transport write per fan-out, 4 MB of a receiver's frames
    cost the others 6-10 ms when the hub dropped it (bench/bench_hub_drop.py)."""
    with HubThread(HubConfig(port=0)) as h:
        behind = RawClient(h.port, unix=True)  # a unix socket: a fixed kernel buffer (no autotuning)
        behind.handshake()
        a = open_bus(h.port)
        try:
            a.send(seq_msg(0x3FF, 0))
            behind.read_until(lambda buf: b"< frame 3FF" in buf)  # live: past its join grace
            behind.buf = b""
            hub = h._hub
            assert hub is not None
            (client,) = [c for c in hub._raw if isinstance(c, _Client) and c.kind == "unix"]
            i = 0
            deadline = time.monotonic() + 20
            while not client._backlog:  # until the transport is full and frames back up
                assert time.monotonic() < deadline, "the receiver's transport never filled"
                for _ in range(100):
                    a.send(seq_msg(0x400, i))
                    i += 1
            queued_s = client.transport.get_write_buffer_size()
            backlog = len(client._backlog)
            for _ in range(2000):
                a.send(seq_msg(0x400, i))
                i += 1
            line = len(b"< frame 400 0.000000 00000000 >")
            wait_until(
                lambda: len(client._backlog) >= backlog + 2000 * line, 10.0, "2000 more in the backlog"
            )
            # they went to the backlog, not to the transport (nothing drains: the receiver reads nothing)
            assert client.transport.get_write_buffer_size() <= queued_s
            behind.read_until(lambda buf: buf.count(b"< frame 400") == i, timeout_s=20)
            data = [
                bytes.fromhex(m.group(1).decode())
                for m in re.finditer(rb"< frame 400 \S+ (\w+) >", behind.buf)
            ]
            assert [int.from_bytes(d, "little") for d in data] == list(range(i))
            assert (h.stats.dropped_clients, len(client._backlog)) == (0, 0)
        finally:
            behind.close()
            a.shutdown()


# -- hypothesis: any valid spelling of a frame arrives exactly; any junk harms no one ----

_hex_tok = st.integers(0, 255).flatmap(
    lambda v: st.sampled_from([f"{v:x}", f"{v:X}", f"{v:02x}", f"{v:02X}"]).map(lambda s: (v, s))
)


@st.composite
def spelled_frames(draw: st.DrawFn) -> tuple[int, bool, bytes, bytes]:
    extended = draw(st.booleans())
    can_id = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    id_txt = f"{can_id:08x}" if extended else f"{can_id:x}"
    data = draw(st.lists(_hex_tok, max_size=8))
    sep = draw(st.sampled_from([" ", "  ", "\t"]))
    words = ["send", id_txt, f"{len(data):x}", *[s for _, s in data]]
    line = "<" + sep + sep.join(words) + " >"
    return can_id, extended, bytes(v for v, _ in data), line.encode()


@pytest.fixture(scope="module")
def shared_hub() -> Iterator[tuple[HubThread, can.BusABC, can.BusABC]]:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    with HubThread(HubConfig(port=0, max_bad_lines=10**9)) as h:
        a, b = open_bus(h.port), open_bus(h.port)
        yield h, a, b
        a.shutdown()
        b.shutdown()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frame=spelled_frames())
def test_any_valid_spelling_arrives_exactly(
    shared_hub: tuple[HubThread, can.BusABC, can.BusABC], frame: tuple[int, bool, bytes, bytes]
) -> None:
    h, _, b = shared_hub
    can_id, extended, data, line = frame
    raw = RawClient(h.port)
    try:
        raw.handshake()
        raw.send(line)
        (m,) = recv_n(b, 1, timeout_s=5)
        assert (m.arbitration_id, m.is_extended_id, bytes(m.data)) == (can_id, extended, data), line
    finally:
        raw.close()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(max_size=400) | st.lists(st.sampled_from([*GARBAGE, b"<", b">", b" "])).map(b"".join))
def test_junk_never_disturbs_the_bus(
    shared_hub: tuple[HubThread, can.BusABC, can.BusABC], junk: bytes
) -> None:
    h, a, b = shared_hub
    raw = RawClient(h.port)
    try:
        raw.handshake()
        raw.send(junk)
        raw.send(b"< send 1 >")  # ends any half line with one more bad line, then a marker
        raw.send(b"< echo >")
        raw.read_until(lambda buf: buf.endswith(b"< echo >"))
    finally:
        raw.close()
    a.send(seq_msg(0x5A5, 99))
    deadline = time.monotonic() + 5
    while True:  # junk may have contained valid sends: skip them, the marker must come
        m = b.recv(max(0.0, deadline - time.monotonic()))
        assert m is not None, "marker lost"
        if (m.arbitration_id, bytes(m.data)) == (0x5A5, (99).to_bytes(4, "little")):
            break
    while a.recv(0) is not None:  # drain what the junk sent to `a`
        pass


# -- bus load ---------------------------------------------------------------------


def test_bus_load_of_a_known_frame_mix() -> None:
    window_s = 0.5
    with HubThread(HubConfig(port=0, bitrate_bps=500_000, load_window_s=window_s)) as h:
        a, b = open_bus(h.port), open_bus(h.port)
        try:
            a.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
            assert len(recv_n(b, 1)) == 1  # b is live
            wait_for(lambda: h.stats.load_fraction == 0.0, what="a window without that frame")
            mix = [(2, 100, False), (8, 200, False), (4, 200, False), (8, 10, True)]
            t0 = time.monotonic()
            for dlc, count, ext in mix:
                for _ in range(count):
                    a.send(can.Message(arbitration_id=0x181, data=bytes(dlc), is_extended_id=ext))
            assert len(recv_n(b, 510)) == 510
            burst_s = time.monotonic() - t0
            wait_for(lambda: h.stats.frames_in == 511, what="frames_in")
            expected_s = sum(n * frame_time_s(d, 500_000, extended=e) for d, n, e in mix)
            assert expected_s == pytest.approx((100 * 75 + 200 * 135 + 200 * 95 + 10 * 160) / 500_000)
            assert h.stats.bus_time_s == pytest.approx(expected_s + frame_time_s(0, 500_000))
            # Each window's value lasts a whole window, so polling sees every window after the
            # burst. No window holds more than the burst; one burst shorter than a window lies
            # in at most two windows, so one of them holds at least half of it (windows may run
            # late on a loaded machine: 1.5x slack). Then an idle window reads 0.
            seen: list[float] = []

            def busy_then_idle() -> bool:
                seen.append(h.stats.load_fraction)
                return max(seen) > 0.0 and seen[-1] == 0.0

            wait_for(busy_then_idle, timeout_s=5.0, what="a busy window, then an idle one")
            assert max(seen) <= 1.05 * expected_s / window_s
            if burst_s < window_s:
                assert max(seen) >= expected_s / 2 / (1.5 * window_s)
        finally:
            a.shutdown()
            b.shutdown()


# -- foreground serve() -----------------------------------------------------------


def test_serve_stops_cleanly_on_sigterm_and_prints_status() -> None:
    code = (
        "from virtual_bus.hub import HubConfig, serve\n"
        "s = serve(HubConfig(port=0), status_interval_s=0.1,"
        " ready=lambda p: print('READY', p, flush=True))\n"
        "print('FINAL', s.frames_in, s.clients_total, flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for ln in proc.stdout:
            lines.put(ln)

    threading.Thread(target=pump, daemon=True).start()
    out: list[str] = []

    def next_matching(pattern: str, timeout_s: float = 20.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                ln = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no line matching {pattern!r}; got {out}") from None
            out.append(ln)
            if m := re.search(pattern, ln):
                return m

    try:
        port = int(next_matching(r"^READY (\d+)")[1])
        a, b = open_bus(port), open_bus(port)
        for i in range(10):
            a.send(seq_msg(0x181, i))
        assert len(recv_n(b, 10)) == 10
        next_matching(r"clients 2 .*frames in 10 out 10 .*bus load \d+\.\d %")
        a.shutdown()
        b.shutdown()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        next_matching(r"^hub: stopped")
        assert next_matching(r"^FINAL")[0] and out[-1].split() == ["FINAL", "10", "2"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stderr is not None
        err = proc.stderr.read()
        proc.stderr.close()
    assert "Traceback" not in err


def test_hub_thread_reports_final_stats_after_stop() -> None:
    h = HubThread(HubConfig(port=0)).start()
    a = open_bus(h.port)
    a.shutdown()
    h.stop()
    s = h.stats
    assert isinstance(s, HubStats) and s.clients_total == 1 and s.clients_now == 0


def test_a_10_mb_burst_from_one_client_drops_nobody() -> None:
    """One client floods 10 MB of valid frames as fast as TCP takes them: the hub reads it only as
    fast as its budget allows, and the two clients that read keep exchanging every frame."""
    from drivers.socketcand import SocketcandBus

    with HubThread(HubConfig(port=0)) as h:
        a, b = SocketcandBus(port=h.port), SocketcandBus(port=h.port)
        flooder = RawClient(h.port)
        flooder.handshake()
        line = b"< send 123 8 01 02 03 04 05 06 07 08 >"
        burst = line * (10_000_000 // len(line))
        pings = {"sent": 0}
        got: list[int] = []
        stop = threading.Event()

        def flood() -> None:
            with contextlib.suppress(OSError):  # closed under it at the end of the test
                flooder.send(burst)

        def read_b() -> None:
            while not stop.is_set():
                m = b.recv(0.05)
                if m is not None and m.arbitration_id == 0x101:
                    got.append(int.from_bytes(m.data, "little"))

        threads = [threading.Thread(target=flood, daemon=True), threading.Thread(target=read_b, daemon=True)]
        try:
            a.send(seq_msg(0x3FF, 0))  # past the join grace before the burst starts
            wait_until(lambda: h.stats.frames_in >= 1, 5, "hub up")
            for t in threads:
                t.start()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:  # a ping every 10 ms, through the storm
                while a.recv(0) is not None:  # a reads the storm too, like the emulator would
                    pass
                a.send(seq_msg(0x101, pings["sent"]))
                pings["sent"] += 1
                time.sleep(0.01)  # the ping rate, not synchronisation
            wait_until(lambda: len(got) >= pings["sent"], 10, "every ping")
            s = h.stats
            assert got == list(range(pings["sent"]))
            assert s.dropped_clients == 0 and s.clients_now == 3
            assert s.throttled >= 1  # the flooder was held to its budget
            assert s.frames_in < 0.5 * len(burst) // len(line)  # ... so most of it is still waiting
        finally:
            stop.set()
            if threads[1].is_alive():
                threads[1].join(5)  # the reader leaves its recv before its bus is shut
            flooder.close()
            a.shutdown()
            b.shutdown()


def test_an_infinite_receive_timeout_blocks_until_a_frame(hub: HubThread) -> None:
    """A lockstep cycle waits for FEEDBACK with deadline inf: the client must block, not overflow."""
    a = open_bus(hub.port)
    b = open_lean(hub.port)
    try:
        got: list[can.Message | None] = []
        waiter = threading.Thread(target=lambda: got.append(b.recv(timeout=math.inf)))
        waiter.start()
        a.send(seq_msg(0x321, 7))
        waiter.join(10.0)
        assert not waiter.is_alive() and got and got[0] is not None and got[0].arbitration_id == 0x321
    finally:
        a.shutdown()
        b.shutdown()


def test_a_receivers_filter_is_applied_at_the_hub_so_foreign_frames_never_reach_it(hub: HubThread) -> None:
    """`can_filters` on the project's client go to the hub (`< rawfilter >`): a storm of foreign
    frames is not even sent to the filtered receiver, as SocketCAN drops them in the kernel."""
    sender = open_bus(hub.port)
    listener = open_lean(hub.port)
    everyone = RawClient(hub.port)
    try:
        everyone.handshake()
        listener.set_filters([{"can_id": 0x200, "can_mask": 0x780, "extended": False}])
        listener.send(seq_msg(0x7FF, 0))  # read by the hub after the filter: once seen, it holds
        everyone.read_until(lambda b: b"< frame 7FF " in b)
        everyone.send(b"< echo >")  # once answered, the hub has counted that fan-out too
        everyone.read_until(lambda b: b.endswith(b"< echo >"))
        everyone.buf = b""
        out_before = hub.stats.frames_out
        foreign = [seq_msg(0x123, k) for k in range(200)] + [seq_msg(0x201, 0, extended=True)]
        for m in [*foreign[:100], seq_msg(0x201, 1), *foreign[100:], seq_msg(0x27F, 2)]:
            sender.send(m)
        got = recv_n(listener, 2)
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0x201, False), (0x27F, False)]
        everyone.read_until(lambda b: b.count(b"< frame ") >= 203)  # the unfiltered one got all
        assert listener.recv(timeout=0.2) is None
        assert listener.filtered_frames == 0  # nothing foreign arrived to be dropped here
        assert hub.stats.frames_out - out_before == 203 + 2
    finally:
        everyone.close()
        listener.shutdown()
        sender.shutdown()


def test_rawfilter_on_the_wire_bad_lines_keep_the_filter_and_no_pairs_lift_it(hub: HubThread) -> None:
    raw = RawClient(hub.port)
    sender = open_bus(hub.port)
    try:
        raw.handshake()
        raw.send(b"< rawfilter 181 7FF >")
        raw.read_until(lambda b: b.endswith(b"< ok >"))
        raw.send(b"< rawfilter 181 >< rawfilter 800 7FF >")
        raw.read_until(lambda b: b.count(b"< error ") == 2)
        assert b"pairs" in raw.buf and b"out of range" in raw.buf
        raw.buf = b""
        for arb in (0x182, 0x181):
            sender.send(seq_msg(arb, 1))
        raw.read_until(lambda b: b.count(b"< frame ") == 1)
        assert raw.buf.startswith(b"< frame 181 ")  # the first filter still holds
        raw.send(b"< rawfilter >")
        raw.read_until(lambda b: b.endswith(b"< ok >"))
        sender.send(seq_msg(0x182, 2))
        raw.read_until(lambda b: b.count(b"< frame ") == 2)
        assert b"< frame 182 " in raw.buf
    finally:
        raw.close()
        sender.shutdown()


def test_a_filter_past_the_hubs_bound_is_kept_by_the_client_alone(hub: HubThread) -> None:
    sender = open_bus(hub.port)
    listener = open_lean(hub.port)
    try:
        many = [CanFilter(can_id=0x10000000 + 7 * i, can_mask=0x1FFFFFFF, extended=True) for i in range(70)]
        listener.set_filters([*many, CanFilter(can_id=0x181, can_mask=0x7FF, extended=False)])
        for arb in (0x182, 0x181):
            sender.send(seq_msg(arb, 1))
        got = recv_n(listener, 1)
        assert [m.arbitration_id for m in got] == [0x181]
        assert listener.filtered_frames == 1  # the hub sent it everything; the client kept its filter
    finally:
        listener.shutdown()
        sender.shutdown()
