"""Userspace CAN bus: a socketcand raw-mode server that python-can's `socketcand` interface talks to.

Why: this machine's kernel has no CAN (no vcan), yet the daemon and the emulated modules must
meet on a bus in separate processes, through python-can's own code. The hub is that bus: every
frame one client sends is delivered to every OTHER raw-mode client, in one global order (a
single asyncio fan-out). It never sends UDP beacons; it only listens on TCP.

Wire format (socketcand raw mode, as python-can 4.6.1 speaks it):
  server → client  `< hi >` on connect; `< ok >` after `< open CHANNEL >` and `< rawmode >`;
                   `< frame ID SEC.USEC HEXDATA >` per frame (ID as 3 hex digits for 11-bit,
                   8 for 29-bit, which is how python-can tells them apart; data contiguous hex,
                   two spaces before `>` when DLC = 0 so python-can still finds the data field).
  client → server  `< send ID DLC B0 B1 .. >` (hex, padding optional; an ID of more than 3
                   digits is 29-bit, as python-can writes it), `< echo >`.
Errors: a bad line gets `< error 0 SEC.USEC REASON >` and the client is kept (python-can reads
that as an error frame instead of raising); a client with more than `max_bad_lines` bad lines
is dropped. `< open >` of another channel gets an error and the connection is closed, as
socketcand does. A half line left by a client that vanishes is discarded, never forwarded.

Flow: a client that does not read fast enough (its write buffer exceeds `client_buffer_bytes`)
is dropped so it can never stall the others (a sender is only slowed by how fast the hub
reads, through TCP). A new raw-mode client gets its first frames `join_grace_s` after its `< ok >`
(held, not lost): python-can reads the `< ok >` with a single recv() and fails if a frame is
glued to it.

Bus load: every frame is counted once with its worst-case stuffed length (drivers.busload)
at `bitrate_bps`; the hub models no arbitration or bit time.
"""

from __future__ import annotations

import argparse
import asyncio
import binascii
import contextlib
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar

from drivers.busload import BusLoadMeter

MAX_LINE_BYTES = 256  # an unterminated line longer than this is garbage (longest real one ≈ 50)
_SEND_RE = re.compile(rb"\s*send\s+([0-9A-Fa-f]{1,8})\s+([0-9A-Fa-f]{1,2})((?:\s+[0-9A-Fa-f]{1,2})*)\s*")
_MAX_STD_ID = 0x7FF
_MAX_EXT_ID = 0x1FFFFFFF


@dataclass
class HubConfig:
    host: str = "127.0.0.1"
    port: int = 29536  # 0 = pick a free port (see Hub.port)
    channel: str = "vcan0"
    bitrate_bps: int = 1_000_000
    client_buffer_bytes: int = 1 << 20  # per client; beyond → client dropped as too slow
    max_bad_lines: int = 100  # per client; beyond → client dropped
    join_grace_s: float = 0.1  # hold frames for a new raw client this long after its `< ok >`
    load_window_s: float = 1.0  # HubStats.load_fraction is measured over this window


@dataclass(frozen=True)
class HubStats:
    frames_in: int = 0  # valid frames received from clients (each counted once on the bus)
    frames_out: int = 0  # frame deliveries handed to receiving clients (frames × receivers)
    bad_lines: int = 0  # lines answered with `< error ... >`
    clients_now: int = 0
    clients_total: int = 0
    dropped_clients: int = 0  # dropped by the hub: too slow or too many bad lines
    load_fraction: float = 0.0  # bus load over the last completed load window (may exceed 1)
    bus_time_s: float = 0.0  # total worst-case bus time of all frames_in
    uptime_s: float = 0.0


def _format_ts(t: float) -> bytes:
    return b"%.6f" % t


class _Client(asyncio.Protocol):
    """One TCP connection: parses its lines, and receives the others' frames."""

    NO_BUS: ClassVar[int] = 0
    OPEN: ClassVar[int] = 1
    RAW: ClassVar[int] = 2

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.state = self.NO_BUS
        self.closed = False
        self.bad = 0
        self.live = False  # receives frames now (False during the join grace)
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._buf = b""
        self.transport: asyncio.Transport | None = None

    # -- connection ---------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.hub._client_connected(self)
        transport.write(b"< hi >")

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        self._buf = b""  # a half line of a vanished client is never forwarded
        self.hub._client_gone(self)

    def drop(self) -> None:
        """Hub-initiated disconnect: stop delivering at once, discard what is queued."""
        if self.closed:
            return
        self.closed = True
        self.hub._client_gone(self)
        if self.transport is not None:
            self.transport.abort()

    # -- delivery -----------------------------------------------------------------
    def deliver(self, payload: bytes) -> bool:
        """Queue frames for this client; False if it overflowed and was dropped."""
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
        self.transport.write(payload)
        if self.transport.get_write_buffer_size() > limit:
            self.hub._dropped += 1
            self.drop()
            return False
        return True

    def go_live(self) -> None:
        if self.closed or self.transport is None:
            return
        self.live = True
        if self._pending:
            data = b"".join(self._pending)
            self._pending.clear()
            self._pending_bytes = 0
            self.transport.write(data)

    # -- parsing ------------------------------------------------------------------
    def data_received(self, data: bytes) -> None:
        buf = self._buf + data if self._buf else data
        frames: list[bytes] = []
        ts: bytes | None = None
        pos = 0
        while not self.closed:
            end = buf.find(b">", pos)
            if end < 0:
                break
            start = buf.rfind(b"<", pos, end)
            if start < 0:
                self._bad("text outside '< >'")
            else:
                if buf[pos:start].strip():
                    self._bad("text outside '< >'")
                body = buf[start + 1 : end]
                m = _SEND_RE.fullmatch(body)
                if m is not None and self.state != self.NO_BUS:
                    if ts is None:
                        ts = _format_ts(time.time())
                    line = self._frame_line(m, ts)
                    if line is not None:
                        frames.append(line)
                else:
                    self._command(body)
            pos = end + 1
        if self.closed:
            return
        rest = buf[pos:]
        if rest:
            lt = rest.find(b"<")
            if lt < 0:
                if rest.strip():
                    self._bad("text outside '< >'")
                rest = b""
            elif lt > 0:
                if rest[:lt].strip():
                    self._bad("text outside '< >'")
                rest = rest[lt:]
            if len(rest) > MAX_LINE_BYTES:
                self._bad(f"line longer than {MAX_LINE_BYTES} bytes without '>'")
                rest = b""
        self._buf = rest
        if frames and not self.closed:
            self.hub._fanout(self, frames)

    def _frame_line(self, m: re.Match[bytes], ts: bytes) -> bytes | None:
        id_tok, dlc_tok, data_toks = m[1], m[2], m[3].split()
        can_id = int(id_tok, 16)
        extended = len(id_tok) > 3
        if can_id > (_MAX_EXT_ID if extended else _MAX_STD_ID):
            self._bad(f"CAN ID {id_tok.decode()} out of range")
            return None
        dlc = int(dlc_tok, 16)
        if dlc > 8:
            self._bad(f"DLC {dlc} > 8 (classical CAN only)")
            return None
        if len(data_toks) != dlc:
            self._bad(f"DLC {dlc} but {len(data_toks)} data bytes")
            return None
        data = bytes([int(t, 16) for t in data_toks])
        self.hub._meter.add(dlc, extended=extended)
        id_out = b"%08X" % can_id if extended else b"%03X" % can_id
        return b"< frame " + id_out + b" " + ts + b" " + binascii.hexlify(data).upper() + b" >"

    def _command(self, body: bytes) -> None:
        assert self.transport is not None
        parts = body.split()
        cmd = parts[0] if parts else b""
        if cmd == b"open":
            if self.state != self.NO_BUS:
                self._bad("bus already open")
            elif len(parts) != 2 or parts[1].decode("ascii", "replace") != self.hub.config.channel:
                self._reply_error(f"no such bus; this hub serves '{self.hub.config.channel}'")
                self.hub._bad_lines += 1
                self.closed = True
                self.hub._client_gone(self)
                self.transport.close()  # socketcand terminates on a refused open
            else:
                self.state = self.OPEN
                self.transport.write(b"< ok >")
        elif cmd == b"rawmode":
            if self.state == self.NO_BUS:
                self._bad("rawmode before open")
            else:
                if self.state == self.OPEN:
                    self.state = self.RAW
                    self.hub._client_raw(self)
                self.transport.write(b"< ok >")
        elif cmd == b"echo":
            self.transport.write(b"< echo >")
        elif cmd == b"send":
            self._bad("send before open" if self.state == self.NO_BUS else "malformed send")
        else:
            self._bad("unknown command" if cmd else "empty line")

    def _reply_error(self, reason: str) -> None:
        if self.transport is not None and not self.closed:
            clean = reason.replace("<", "(").replace(">", ")")
            self.transport.write(b"< error 0 " + _format_ts(time.time()) + b" " + clean.encode() + b" >")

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
        self._meter = BusLoadMeter(self.config.bitrate_bps)
        self._server: asyncio.Server | None = None
        self._clients: set[_Client] = set()
        self._raw: dict[_Client, None] = {}  # insertion-ordered set of raw-mode receivers
        self._frames_out = 0
        self._bad_lines = 0
        self._clients_total = 0
        self._dropped = 0
        self._t0 = time.monotonic()
        self._load_fraction = 0.0
        self._load_task: asyncio.Task[None] | None = None
        self._port = 0

    @property
    def port(self) -> int:
        """The port actually bound (differs from config.port when that is 0)."""
        return self._port

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _Client(self), self.config.host, self.config.port, reuse_address=True
        )
        self._port = self._server.sockets[0].getsockname()[1]
        self._t0 = time.monotonic()
        self._load_task = asyncio.create_task(self._measure_load())

    async def stop(self, timeout_s: float = 1.0) -> None:
        """Stop listening, close every client (flushing what is queued, up to timeout_s)."""
        if self._server is not None:
            self._server.close()
        if self._load_task is not None:
            self._load_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._load_task
            self._load_task = None
        conns = [c for c in self._clients if c.transport is not None]
        for c in conns:
            assert c.transport is not None
            c.transport.close()
        deadline = time.monotonic() + timeout_s
        while any(c in self._clients for c in conns):
            if time.monotonic() > deadline:
                for c in conns:
                    if c.transport is not None:
                        c.transport.abort()
                break
            await asyncio.sleep(0.005)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    @property
    def stats(self) -> HubStats:
        return HubStats(
            frames_in=self._meter.frames,
            frames_out=self._frames_out,
            bad_lines=self._bad_lines,
            clients_now=len(self._clients),
            clients_total=self._clients_total,
            dropped_clients=self._dropped,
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

    def _fanout(self, src: _Client, frames: list[bytes]) -> None:
        payload = frames[0] if len(frames) == 1 else b"".join(frames)
        n = len(frames)
        for c in tuple(self._raw):
            if c is not src and c.deliver(payload):
                self._frames_out += n


def status_line(stats: HubStats, load_fraction: float) -> str:
    return (
        f"clients {stats.clients_now} (total {stats.clients_total}, dropped {stats.dropped_clients})"
        f" | frames in {stats.frames_in} out {stats.frames_out} | bad lines {stats.bad_lines}"
        f" | bus load {100.0 * load_fraction:.1f} %"
    )


async def _serve(
    config: HubConfig, status_interval_s: float, ready: Callable[[int], None] | None
) -> HubStats:
    hub = Hub(config)
    await hub.start()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (ValueError, RuntimeError, NotImplementedError):  # not the main thread
            pass
    print(
        f"hub: socketcand raw mode on tcp {config.host}:{hub.port} channel {config.channel}"
        f" (bus load at {config.bitrate_bps} bit/s); Ctrl-C to stop",
        flush=True,
    )
    if ready is not None:
        ready(hub.port)
    t_prev, busy_prev = time.monotonic(), 0.0
    try:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), status_interval_s)
            if stop.is_set():
                break
            s = hub.stats
            t = time.monotonic()
            print("hub: " + status_line(s, (s.bus_time_s - busy_prev) / (t - t_prev)), flush=True)
            t_prev, busy_prev = t, s.bus_time_s
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        await hub.stop()
    final = hub.stats
    avg = final.bus_time_s / final.uptime_s if final.uptime_s > 0 else 0.0
    print("hub: stopped; " + status_line(final, avg) + " (average)", flush=True)
    return final


def serve(
    config: HubConfig, *, status_interval_s: float = 1.0, ready: Callable[[int], None] | None = None
) -> HubStats:
    """Run the hub in the foreground until SIGINT/SIGTERM; print a status line per interval.

    `ready(port)` is called once the port is bound. Returns the final stats.
    """
    return asyncio.run(_serve(config, status_interval_s, ready))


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
            self._hub = Hub(self.config)
            try:
                await self._hub.start()
            except BaseException as e:
                self._error = e
                self._ready.set()
                return
            self._ready.set()
            await self._stop.wait()
            await self._hub.stop()
            self._final = self._hub.stats

        asyncio.run(main())


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m virtual_bus.hub` (the `mrm-hil bus` subcommand can call this)."""
    d = HubConfig()
    p = argparse.ArgumentParser(description="Userspace CAN bus (socketcand raw mode over TCP).")
    p.add_argument("--host", default=d.host)
    p.add_argument("--port", type=int, default=d.port)
    p.add_argument("--channel", default=d.channel)
    p.add_argument("--bitrate", type=int, default=d.bitrate_bps, help="for the bus-load figure, bit/s")
    p.add_argument("--interval", type=float, default=1.0, help="status line period, s")
    a = p.parse_args(argv)
    serve(
        HubConfig(host=a.host, port=a.port, channel=a.channel, bitrate_bps=a.bitrate),
        status_interval_s=a.interval,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
