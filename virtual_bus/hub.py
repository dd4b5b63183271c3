"""Userspace CAN bus: a socketcand raw-mode server that python-can's `socketcand` interface talks to.

Why: this machine's kernel has no CAN (no vcan), yet the daemon and the emulated modules must
meet on a bus in separate processes, through python-can's own code. The hub is that bus: every
frame one client sends is delivered to every OTHER raw-mode client, in one global order (a
single event loop, uvloop where installed). It never sends UDP beacons.

Where it listens: TCP on `host:port` (127.0.0.1 by default; anything else needs `allow_remote`,
and then the bus has no authentication) and a Unix socket at `unix_socket_path(port)`, which local
clients of `drivers.socketcand` prefer (a third less latency per hop than loopback TCP).

Who may join (`JoinPolicy`): by default only processes of the hub's own user (and root); a
client that may not join gets `< error access denied ... >` and is disconnected.

Wire format (socketcand raw mode, as upstream socketcand and python-can 4.6 speak it):
  server → client  `< hi >` on connect; `< ok >` after `< open CHANNEL >` and `< rawmode >`;
                   `< frame ID SEC.USEC HEXDATA >` per frame (ID as 3 hex digits for 11-bit,
                   8 for 29-bit; data contiguous hex, two spaces before `>` when DLC = 0).
  client → server  `< send ID DLC B0 B1 .. >` (hex, padding optional; an ID of exactly 8 digits
                   is 29-bit, as upstream socketcand decides), `< echo >`, and, ours only,
                   `< rawfilter ID MASK ... >`: the client's acceptance filter, applied here
                   (drivers/acceptance.py; upstream answers `< error unknown command >`).
Errors: a bad line gets `< error 0 SEC.USEC REASON >` (reasons never contain `<` or `>`) and the
client is kept (python-can reads that as an error frame); a client with more than
`max_bad_lines` bad lines is dropped.

Fairness, as on a wire, where one node cannot take the others off the bus:
- each client may put at most `rate_frames_per_s` frames on the bus (a 1 Mbit/s CAN bus carries
  8–16 k frames/s); beyond a burst of `burst_frames` the hub stops reading that client until its
  budget refills, so its frames wait (TCP holds them) and nobody else's do;
- a receiver is dropped only when its own backlog passes `client_buffer_bytes`, i.e. when it
  does not read; never because another client flooded. The backlog is one buffer of the hub's
  own past a small transport buffer (`_WRITE_HIGH_WATER_BYTES`), so the drop costs the others
  nothing.

Bus load: every frame is counted once with its worst-case stuffed length (drivers.busload).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypeVar

from drivers.acceptance import RAWFILTER_MAX_BYTES, AcceptFilter, frame_key, parse_rawfilter
from drivers.busload import BusLoadMeter
from drivers.socketcand import DEFAULT_PORT, unix_socket_path
from virtual_bus.peers import JoinPolicy, tcp_peer_uid, unix_peer_uid

T = TypeVar("T")

# an unterminated line longer than this is garbage (a frame's ≈ 50 bytes; a `< rawfilter >` the
# project's client sends stays within it)
MAX_LINE_BYTES = RAWFILTER_MAX_BYTES
_SEND_RE = re.compile(rb"\s*send\s+([0-9A-Fa-f]{1,8})\s+([0-9A-Fa-f]{1,2})((?:\s+[0-9A-Fa-f]{1,2})*)\s*")
_MAX_STD_ID = 0x7FF
_MAX_EXT_ID = 0x1FFFFFFF
_LOOPBACK = ("127.0.0.1", "::1", "localhost")
# WHY so small: past it a receiver's frames wait in one bytearray of the hub's, not as one queued
# write per fan-out in the transport. uvloop frees those one by one when the hub drops a client:
# 4 MB of them held every other client up for milliseconds (6.8-10.7 ms round trips at the drop,
# a 25-cycle FEEDBACK gap in the storm run of bench/bench_realtime.py, 2026-12-18).
_WRITE_HIGH_WATER_BYTES = 64 * 1024


def _hex_table() -> dict[bytes, bytes]:
    """Every spelling of a data byte a client may send (`a`, `0A`, `0a` …) → upper-case 2 digits."""
    table: dict[bytes, bytes] = {}
    for v in range(256):
        for text in {f"{v:x}", f"{v:02x}"}:
            for chars in itertools.product(*[(c.lower(), c.upper()) for c in text]):
                table["".join(chars).encode()] = b"%02X" % v
    return table


_HEX = _hex_table()


@dataclass
class HubConfig:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0 = pick a free port (see Hub.port)
    channel: str = "vcan0"
    bitrate_bps: int = 1_000_000
    unix_socket: bool = True  # also listen on unix_socket_path(port), for local clients
    join: JoinPolicy = field(default_factory=JoinPolicy)
    allow_remote: bool = False  # a non-loopback host is refused unless this says so
    rate_frames_per_s: float = 20_000.0  # per client: more than a 1 Mbit/s bus can carry
    burst_frames: int = 4_000
    client_buffer_bytes: int = 4 << 20  # per receiver; beyond → it does not read: dropped
    max_bad_lines: int = 100  # per client; beyond → client dropped
    join_grace_s: float = 0.1  # hold frames for a new raw client this long after its `< ok >`
    load_window_s: float = 1.0  # HubStats.load_fraction is measured over this window

    def check(self) -> None:
        """ValueError naming the setting for a configuration the hub must refuse."""
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port {self.port} outside 0..65535")
        if self.host not in _LOOPBACK and not self.allow_remote:
            raise ValueError(
                f"host {self.host!r} is not loopback: the bus has no authentication beyond this machine; "
                "pass --allow-remote to bind it anyway"
            )
        if not self.rate_frames_per_s > 0 or self.burst_frames < 1:
            raise ValueError("rate_frames_per_s and burst_frames must be positive")


@dataclass(frozen=True)
class HubStats:
    frames_in: int = 0  # valid frames received from clients (each counted once on the bus)
    frames_out: int = 0  # frame deliveries handed to receiving clients (each receiver's filter taken)
    bad_lines: int = 0  # lines answered with `< error ... >`
    clients_now: int = 0
    clients_total: int = 0
    dropped_clients: int = 0  # dropped by the hub: not reading, or too many bad lines
    refused_clients: int = 0  # not allowed to join (JoinPolicy)
    throttled: int = 0  # times a client was paused for sending faster than its budget
    load_fraction: float = 0.0  # bus load over the last completed load window (may exceed 1)
    bus_time_s: float = 0.0  # total worst-case bus time of all frames_in
    uptime_s: float = 0.0


def format_ts(t: float) -> bytes:
    return b"%.6f" % t


def _reason(text: str) -> bytes:
    """Error reasons are plain words: a `<` or `>` would end the line early for the client."""
    return text.replace("<", "").replace(">", "").encode("ascii", "replace")


class Member(Protocol):
    """What the hub fans frames out to: a TCP/unix client, or a member in this process."""

    accept: AcceptFilter | None  # the frames it takes (None: every frame)

    def deliver(self, payload: bytes) -> bool: ...


class _Client(asyncio.Protocol):
    """One connection: parses its lines, receives the others' frames, within its budget."""

    NO_BUS: ClassVar[int] = 0
    OPEN: ClassVar[int] = 1
    RAW: ClassVar[int] = 2

    def __init__(self, hub: Hub, kind: str) -> None:
        self.hub = hub
        self.kind = kind  # tcp | unix
        self.state = self.NO_BUS
        self.closed = False
        self.bad = 0
        self.live = False  # receives frames now (False during the join grace)
        self.accept: AcceptFilter | None = None  # `< rawfilter >`: what it takes of the fan-out
        self.uid: int | None = None
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._backlog = bytearray()  # frames for a receiver whose transport is full (pause_writing)
        self._write_paused = False
        self._buf = b""
        self._tokens = float(hub.config.burst_frames)
        self._refill_t = time.monotonic()
        self._paused = False
        self.transport: Any = None  # asyncio or uvloop transport

    # -- connection ---------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport
        high = min(_WRITE_HIGH_WATER_BYTES, self.hub.config.client_buffer_bytes)
        with contextlib.suppress(AttributeError, NotImplementedError):  # a transport without flow control
            transport.set_write_buffer_limits(high=high)  # type: ignore[attr-defined]
        sock: socket.socket | None = transport.get_extra_info("socket")
        if sock is not None and self.kind == "tcp":
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.uid = (
            None if sock is None else (unix_peer_uid(sock) if self.kind == "unix" else tcp_peer_uid(sock))
        )
        if not self.hub.config.join.allows(self.uid, self.hub.own_uid):
            who = "an unknown user" if self.uid is None else f"uid {self.uid}"
            self.transport.write(b"< error access denied for " + _reason(who) + b" >")
            self.hub._refused += 1
            self.closed = True
            self.transport.close()
            return
        self.hub._client_connected(self)
        self.transport.write(b"< hi >")

    def connection_lost(self, exc: Exception | None) -> None:
        was_closed, self.closed = self.closed, True
        self._buf = b""  # a half line of a vanished client is never forwarded
        self._backlog = bytearray()
        if not was_closed or self in self.hub._clients:
            self.hub._client_gone(self)

    def drop(self) -> None:
        """Hub-initiated disconnect: stop delivering at once, discard what is queued."""
        if self.closed:
            return
        self.closed = True
        self._backlog = bytearray()
        self.hub._client_gone(self)
        if self.transport is not None:
            self.transport.abort()

    # -- delivery -----------------------------------------------------------------
    def deliver(self, payload: bytes) -> bool:
        """Queue frames for this client; False if it does not read (and was dropped)."""
        if self.closed or self.transport is None:
            return False
        limit = self.hub.config.client_buffer_bytes
        if not self.live:
            self._pending.append(payload)
            self._pending_bytes += len(payload)
            if self._pending_bytes > limit:
                self.hub._dropped += 1
                self.drop()
                return False
            return True
        self._write(payload)
        if self._write_paused and len(self._backlog) + self.transport.get_write_buffer_size() > limit:
            self.hub._dropped += 1
            self.drop()
            return False
        return True

    def _write(self, data: bytes) -> None:
        """Everything the client gets after its join goes through here: one ordered stream, as
        from upstream socketcand (a reply never overtakes frames in the backlog)."""
        if self._write_paused:
            self._backlog += data
        else:
            self.transport.write(data)

    def pause_writing(self) -> None:
        """The transport's buffer passed its high-water mark: the receiver is behind the bus."""
        self._write_paused = True

    def resume_writing(self) -> None:
        """The receiver caught up below the low-water mark: its backlog goes out in one write."""
        self._write_paused = False
        if self._backlog and not self.closed and self.transport is not None:
            data, self._backlog = self._backlog, bytearray()  # the transport may keep `data`
            self.transport.write(data)

    def go_live(self) -> None:
        if self.closed or self.transport is None:
            return
        self.live = True
        if self._pending:
            data = b"".join(self._pending)
            self._pending.clear()
            self._pending_bytes = 0
            self.transport.write(data)

    # -- budget -------------------------------------------------------------------
    def _spend(self, frames: int) -> None:
        """Token bucket: past the burst, stop reading this client until its budget refills."""
        cfg = self.hub.config
        now = time.monotonic()
        self._tokens = min(
            float(cfg.burst_frames), self._tokens + (now - self._refill_t) * cfg.rate_frames_per_s
        )
        self._refill_t = now
        self._tokens -= frames
        if self._tokens < 0 and not self._paused and self.transport is not None:
            self._paused = True
            self.hub._throttled += 1
            self.transport.pause_reading()
            asyncio.get_running_loop().call_later(-self._tokens / cfg.rate_frames_per_s, self._resume)

    def _resume(self) -> None:
        self._paused = False
        if not self.closed and self.transport is not None:
            self.transport.resume_reading()

    # -- parsing ------------------------------------------------------------------
    def data_received(self, data: bytes) -> None:
        buf = self._buf + data if self._buf else data
        frames: list[bytes] = []
        keys: list[int] = []  # each frame's identifier and format (acceptance filters)
        ts: bytes | None = None
        pos = 0
        n = len(buf)
        while pos < n and not self.closed:
            start = buf.find(b"<", pos)
            if start < 0:
                if buf[pos:].strip():
                    self._bad("text outside angle brackets")
                pos = n
                break
            end = buf.find(b">", start)
            if end < 0:
                if buf[pos:start].strip():
                    self._bad("text outside angle brackets")
                pos = start
                break
            inner = buf.find(b"<", start + 1, end)
            if inner >= 0:  # `< ... < ... >`: the first part never ended
                self._bad("line without closing bracket")
                pos = inner
                continue
            if buf[pos:start].strip():
                self._bad("text outside angle brackets")
            body = buf[start + 1 : end]
            m = _SEND_RE.fullmatch(body)
            if m is not None and self.state != self.NO_BUS:
                if ts is None:
                    ts = format_ts(time.time())
                framed = self._frame_line(m, ts)
                if framed is not None:
                    keys.append(framed[0])
                    frames.append(framed[1])
            else:
                self._command(body)
            pos = end + 1
        if self.closed:
            return
        rest = buf[pos:]
        if len(rest) > MAX_LINE_BYTES:
            self._bad(f"line longer than {MAX_LINE_BYTES} bytes without closing bracket")
            rest = b""
        self._buf = rest
        if frames:
            self.hub.fanout(self, frames, keys)
            self._spend(len(frames))

    def _frame_line(self, m: re.Match[bytes], ts: bytes) -> tuple[int, bytes] | None:
        """(key, `< frame >` line) of a valid `< send >`; None (and an error reply) otherwise."""
        id_tok, dlc_tok, data_toks = m[1], m[2], m[3].split()
        can_id = int(id_tok, 16)
        extended = len(id_tok) == 8  # upstream socketcand: 29-bit exactly for 8 hex digits
        if can_id > (_MAX_EXT_ID if extended else _MAX_STD_ID):
            self._bad(f"CAN ID {id_tok.decode()} out of range")
            return None
        dlc = int(dlc_tok, 16)
        if dlc > 8:
            self._bad(f"DLC {dlc} more than 8, classical CAN only")
            return None
        if len(data_toks) != dlc:
            self._bad(f"DLC {dlc} but {len(data_toks)} data bytes")
            return None
        self.hub.meter_frame(dlc, extended=extended)
        id_out = b"%08X" % can_id if extended else b"%03X" % can_id
        data_hex = b"".join([_HEX[t] for t in data_toks])
        return frame_key(can_id, extended), b"< frame " + id_out + b" " + ts + b" " + data_hex + b" >"

    def _command(self, body: bytes) -> None:
        parts = body.split()
        cmd = parts[0] if parts else b""
        if cmd == b"open":
            if self.state != self.NO_BUS:
                self._bad("bus already open")
            elif len(parts) != 2 or parts[1].decode("ascii", "replace") != self.hub.config.channel:
                self._reply_error(f"no such bus, this hub serves {self.hub.config.channel}")
                self.hub._bad_lines += 1
                self.closed = True
                self.hub._client_gone(self)
                self.transport.close()  # socketcand terminates on a refused open
            else:
                self.state = self.OPEN
                self._write(b"< ok >")
        elif cmd == b"rawmode":
            if self.state == self.NO_BUS:
                self._bad("rawmode before open")
            else:
                if self.state == self.OPEN:
                    self.state = self.RAW
                    self.hub._client_raw(self)
                self._write(b"< ok >")
        elif cmd == b"echo":
            self._write(b"< echo >")
        elif cmd == b"rawfilter":
            if self.state == self.NO_BUS:
                self._bad("rawfilter before open")
                return
            self._spend(1)  # a filter costs the hub as a frame does, at least
            try:
                self.accept = parse_rawfilter(parts[1:])
            except ValueError as exc:
                self._bad(str(exc))  # the filter it had stays
                return
            self._write(b"< ok >")
        elif cmd == b"send":
            self._bad("send before open" if self.state == self.NO_BUS else "malformed send")
        else:
            self._bad("unknown command" if cmd else "empty line")

    def _reply_error(self, reason: str) -> None:
        if self.transport is not None and not self.closed:
            self._write(b"< error 0 " + format_ts(time.time()) + b" " + _reason(reason) + b" >")

    def _bad(self, reason: str) -> None:
        self.hub._bad_lines += 1
        self.bad += 1
        self._reply_error(reason)
        if self.bad > self.hub.config.max_bad_lines:
            self.hub._dropped += 1
            self.drop()


class Hub:
    """The bus: accepts clients, fans frames out, counts. Runs on the caller's event loop."""

    def __init__(self, config: HubConfig | None = None) -> None:
        self.config = config or HubConfig()
        self.config.check()
        self.own_uid = os.getuid()
        self._meter = BusLoadMeter(self.config.bitrate_bps)
        self._servers: list[asyncio.AbstractServer] = []
        self._clients: set[_Client] = set()
        self._raw: dict[Member, None] = {}  # insertion-ordered set of raw-mode receivers
        self._fanout_queue: collections.deque[tuple[Member, list[bytes], list[int]]] = collections.deque()
        self._fanning = False
        self._frames_out = 0
        self._bad_lines = 0
        self._clients_total = 0
        self._dropped = 0
        self._refused = 0
        self._throttled = 0
        self._t0 = time.monotonic()
        self._load_fraction = 0.0
        self._load_task: asyncio.Task[None] | None = None
        self._port = 0
        self.unix_path: Path | None = None

    @property
    def port(self) -> int:
        """The port actually bound (differs from config.port when that is 0)."""
        return self._port

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        tcp = await loop.create_server(
            lambda: _Client(self, "tcp"), self.config.host, self.config.port, reuse_address=True
        )
        self._servers.append(tcp)
        self._port = tcp.sockets[0].getsockname()[1]
        if self.config.unix_socket:
            path = unix_socket_path(self._port)
            if path.exists() and not _answers(path):  # a hub that died left it behind
                path.unlink()
            unix = await loop.create_unix_server(lambda: _Client(self, "unix"), str(path))
            path.chmod(0o666)  # who may join is decided per peer (JoinPolicy), not by file mode
            self._servers.append(unix)
            self.unix_path = path
        self._t0 = time.monotonic()
        self._load_task = asyncio.create_task(self._measure_load())

    async def stop(self, timeout_s: float = 1.0) -> None:
        """Stop listening, close every client (flushing what is queued, up to timeout_s)."""
        for server in self._servers:
            server.close()
        if self.unix_path is not None:
            with contextlib.suppress(OSError):
                self.unix_path.unlink()
        if self._load_task is not None:
            self._load_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._load_task
            self._load_task = None
        conns = [c for c in self._clients if c.transport is not None]
        for c in conns:
            c.transport.close()
        deadline = time.monotonic() + timeout_s
        while any(c in self._clients for c in conns):
            if time.monotonic() > deadline:
                for c in conns:
                    if c.transport is not None:
                        c.transport.abort()
                break
            await asyncio.sleep(0.005)
        for server in self._servers:
            await server.wait_closed()
        self._servers.clear()

    @property
    def stats(self) -> HubStats:
        return HubStats(
            frames_in=self._meter.frames,
            frames_out=self._frames_out,
            bad_lines=self._bad_lines,
            clients_now=len(self._clients),
            clients_total=self._clients_total,
            dropped_clients=self._dropped,
            refused_clients=self._refused,
            throttled=self._throttled,
            load_fraction=self._load_fraction,
            bus_time_s=self._meter.busy_s,
            uptime_s=time.monotonic() - self._t0,
        )

    async def _measure_load(self) -> None:
        window = self.config.load_window_s
        t_prev, bits_prev = time.monotonic(), self._meter.bits
        while True:
            await asyncio.sleep(window)
            t, bits = time.monotonic(), self._meter.bits
            self._load_fraction = (bits - bits_prev) / self.config.bitrate_bps / (t - t_prev)
            t_prev, bits_prev = t, bits

    # -- called by clients --------------------------------------------------------
    def _client_connected(self, c: _Client) -> None:
        self._clients.add(c)
        self._clients_total += 1

    def _client_raw(self, c: _Client) -> None:
        self._raw[c] = None
        asyncio.get_running_loop().call_later(self.config.join_grace_s, c.go_live)

    def _client_gone(self, c: _Client) -> None:
        self._clients.discard(c)
        self._raw.pop(c, None)

    def fanout(self, src: Member, frames: list[bytes], keys: list[int]) -> None:
        """Every raw-mode member but `src` gets the frame lines its filter takes, in one write each.

        `keys[i]`: frame i's identifier and format (`acceptance.frame_key`).

        A member in this process answers inside `deliver` (the hosted modules reply to a SYNC
        there): its frames wait until every member has this one, so all see one order.
        """
        if self._fanning:  # called from inside a `deliver`: after the frames being delivered
            self._fanout_queue.append((src, frames, keys))
            return
        self._fanning = True
        try:
            self._deliver(src, frames, keys)
            while self._fanout_queue:  # empty unless a member in this process answered
                self._deliver(*self._fanout_queue.popleft())
        finally:
            self._fanning = False

    def _deliver(self, src: Member, frames: list[bytes], keys: list[int]) -> None:
        everything: bytes | None = None  # the payload of the members without a filter, made once
        n = len(frames)
        for c in tuple(self._raw):
            if c is src:
                continue
            accept = c.accept
            if accept is None:
                if everything is None:
                    everything = frames[0] if n == 1 else b"".join(frames)
                if c.deliver(everything):
                    self._frames_out += n
                continue
            if accept.masked_ext:
                mine = [f for f, k in zip(frames, keys, strict=True) if accept.accepts(k)]
            else:  # the usual filter: one set look-up a frame, no call
                taken = accept.taken
                mine = [f for f, k in zip(frames, keys, strict=True) if k in taken]
            if mine and c.deliver(mine[0] if len(mine) == 1 else b"".join(mine)):
                self._frames_out += len(mine)

    def meter_frame(self, dlc: int, *, extended: bool) -> None:
        """Count a frame put on the bus (the bus-load figure) by a member."""
        self._meter.add(dlc, extended=extended)

    def attach(self, member: Member) -> None:
        """A member in this process (the hosted emulator): it receives the fan-out at once."""
        self._raw[member] = None

    def detach(self, member: Member) -> None:
        self._raw.pop(member, None)


def _answers(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(0.5)
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True


def status_line(stats: HubStats, load_fraction: float) -> str:
    return (
        f"clients {stats.clients_now} (total {stats.clients_total}, dropped {stats.dropped_clients},"
        f" refused {stats.refused_clients}) | frames in {stats.frames_in} out {stats.frames_out}"
        f" | bad lines {stats.bad_lines} | throttled {stats.throttled}"
        f" | bus load {100.0 * load_fraction:.1f} %"
    )


async def _serve(
    config: HubConfig,
    status_interval_s: float,
    ready: Callable[[int], None] | None,
    log: Callable[[str], None],
    quiet_gc: Callable[[], None] | None = None,
    on_start: Callable[[Hub], Callable[[], None]] | None = None,
    stop_after_s: float | None = None,
) -> HubStats:
    hub = Hub(config)
    await hub.start()
    on_stop: Callable[[], None] | None = None
    if quiet_gc is not None:
        quiet_gc()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (ValueError, RuntimeError, NotImplementedError):  # not the main thread
            pass
    try:
        if on_start is not None:
            on_stop = on_start(hub)
        where = f"tcp {config.host}:{hub.port}" + (f" and {hub.unix_path}" if hub.unix_path else "")
        log(
            f"hub: socketcand raw mode on {where}, channel {config.channel} (bus load at "
            f"{config.bitrate_bps} bit/s); joins: {config.join.describe()}; Ctrl-C to stop"
        )
        if config.host not in _LOOPBACK:
            log(f"hub: WARNING: listening on {config.host}: anyone who can reach it can drive the robot")
        if ready is not None:
            ready(hub.port)
        if stop_after_s is not None:
            loop.call_later(stop_after_s, stop.set)
        t_prev, busy_prev = time.monotonic(), 0.0
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), status_interval_s)
            if stop.is_set():
                break
            s = hub.stats
            t = time.monotonic()
            log("hub: " + status_line(s, (s.bus_time_s - busy_prev) / (t - t_prev)))
            t_prev, busy_prev = t, s.bus_time_s
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        try:
            if on_stop is not None:
                on_stop()
        finally:
            await hub.stop()
    final = hub.stats
    avg = final.bus_time_s / final.uptime_s if final.uptime_s > 0 else 0.0
    log("hub: stopped; " + status_line(final, avg) + " (average)")
    return final


def serve(
    config: HubConfig,
    *,
    status_interval_s: float = 1.0,
    ready: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
    quiet_gc: Callable[[], None] | None = None,
    on_start: Callable[[Hub], Callable[[], None]] | None = None,
    stop_after_s: float | None = None,
) -> HubStats:
    """Run the hub in the foreground until SIGINT/SIGTERM (or `stop_after_s`); `log` a status
    line per interval.

    `ready(port)` is called once the port is bound. Returns the final stats. `log` must not block
    (the CLI passes `drivers.console`): the hub's event loop runs it. `quiet_gc` (the CLI passes
    `service.rtsched.quiet_gc`) runs once the hub is up. `on_start(hub)` runs on the event loop
    before `ready` (members in this process attach there) and returns what to call at the stop.
    """
    return run_event_loop(_serve(config, status_interval_s, ready, log, quiet_gc, on_start, stop_after_s))


def run_event_loop(main: Coroutine[Any, Any, T]) -> T:
    """`asyncio.run` on uvloop where it is installed: a third of the CPU per forwarded frame and
    ~40 µs less latency per hop on this project's 2-vCPU reference machine (bench/bench_hub.py)."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency; asyncio is the fallback
        return asyncio.run(main)
    return uvloop.run(main)


class HubThread:
    """A Hub on its own event loop in a background thread (tests, single-process demos)."""

    def __init__(self, config: HubConfig | None = None, *, start_timeout_s: float = 5.0) -> None:
        self.config = config or HubConfig()
        self._start_timeout_s = start_timeout_s
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hub: Hub | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._final: HubStats | None = None

    def start(self) -> HubThread:
        self._thread = threading.Thread(target=self._run, name="mrm-hil-hub", daemon=True)
        self._thread.start()
        if not self._ready.wait(self._start_timeout_s):
            raise TimeoutError("hub thread did not start")
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join()
            self._thread = None

    def __enter__(self) -> HubThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        assert self._hub is not None, "hub not started"
        return self._hub.port

    @property
    def stats(self) -> HubStats:
        """A consistent snapshot (taken on the hub's loop); the final stats once stopped."""
        if self._final is not None:
            return self._final
        assert self._loop is not None and self._hub is not None, "hub not started"
        hub = self._hub

        async def snap() -> HubStats:
            return hub.stats

        return asyncio.run_coroutine_threadsafe(snap(), self._loop).result(timeout=5.0)

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            try:
                self._hub = Hub(self.config)
                await self._hub.start()
            except BaseException as e:
                self._error = e
                self._ready.set()
                return
            self._ready.set()
            await self._stop.wait()
            await self._hub.stop()
            self._final = self._hub.stats

        run_event_loop(main())
