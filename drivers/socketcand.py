"""A lean socketcand raw-mode client, registered with python-can as the interface `mrm_socketcand`.

WHY beside python-can's own `socketcand` interface (which still works with the project's hub):
on the 1 kHz path every system call and every wake-up of another process is latency. This
client sends a cycle's frames in one TCP write (`send_many`), so the hub and the modules wake
once per cycle instead of once per frame; it parses with one regular expression over bytes
instead of per-frame string work and a `setsockopt(TCP_QUICKACK)` per read; and it reports a
lost server as `can.CanOperationError` (python-can's client returns None after EOF and raises
a bare OSError on send, so a dead hub looked like a silent bus).

Wire format (socketcand raw mode, the same as python-can 4.6 speaks): `< hi >`, `< open CH >`,
`< rawmode >` (each answered `< ok >`), then `< send ID DLC B0 .. >` out and
`< frame ID SEC.USEC HEX >` in; `< error ... >` becomes an error frame. Beside these, with
`can_filters` set, the project's `< rawfilter ID MASK ... >` (drivers/acceptance.py), which
upstream socketcand refuses harmlessly.
"""

from __future__ import annotations

import collections
import math
import re
import select
import socket
import tempfile
import time
from binascii import Error as HexError
from binascii import unhexlify
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from drivers.acceptance import (
    EFF_FLAG,
    EXT_MASK,
    RAWFILTER_MAX_BYTES,
    RAWFILTER_MAX_PAIRS,
    STD_MASK,
    AcceptFilter,
)

DEFAULT_PORT = 29536  # the userspace hub's default (`mrm-hil bus`), everywhere the port has a default

_FRAME_RE = re.compile(rb"<\s*frame\s+([0-9A-Fa-f]{1,8})\s+(\d+(?:\.\d+)?)\s+([0-9A-Fa-f]*)\s*>")
_ERROR_RE = re.compile(rb"<\s*error\s+([0-9A-Fa-f]{1,8})\s+(\d+(?:\.\d+)?)[^>]*>")
_HEX = [b"%x" % i for i in range(256)]
_LOOPBACK = ("127.0.0.1", "::1", "localhost")
_MAX_BUFFER = 1 << 20  # an unterminated line this long is garbage, not a frame
_SEND_STALL_S = 0.05  # a server that takes nothing for this long is not reading: a bus error


def unix_socket_path(port: int) -> Path:
    """Where the project's hub for TCP `port` also listens as a Unix socket (local clients use it:
    no TCP/IP stack, a third less latency per hop). Per port, like the TCP endpoint it mirrors."""
    return Path(tempfile.gettempdir()) / f"mrm-hil-bus-{port}.sock"


def format_frame(arbitration_id: int, data: bytes) -> bytes:
    """`< send ID DLC B0 .. >` for one 11-bit data frame."""
    return (
        b"< send %03X %X " % (arbitration_id & 0x7FF, len(data)) + b" ".join([_HEX[b] for b in data]) + b" >"
    )


def format_send(msg: can.Message) -> bytes:
    """`< send ID DLC B0 .. >` for one classical frame (python-can's own formatting)."""
    if msg.is_extended_id:
        ident = b"%08X" % (msg.arbitration_id & 0x1FFFFFFF)
    else:
        ident = b"%03X" % (msg.arbitration_id & 0x7FF)
    data = bytes(msg.data)
    return b"< send " + ident + b" %X " % len(data) + b" ".join(_HEX[b] for b in data) + b" >"


class SocketcandBus(can.BusABC):
    """python-can bus over a socketcand server's raw mode; `send_many` writes several frames at once."""

    def __init__(
        self,
        channel: str = "vcan0",
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        can_filters: Any = None,
        connect_timeout_s: float = 2.0,
        prefer_unix: bool = True,
        **kwargs: Any,
    ) -> None:
        self.channel = channel
        self.channel_info = f"socketcand {host}:{port} {channel}"
        self._buf = b""
        self._queue: collections.deque[can.Message] = collections.deque()
        self.malformed_lines = 0  # `< frame >` lines whose data is no whole number of bytes: skipped
        self._accept: AcceptFilter | None = None  # python-can's can_filters (None: every frame)
        self._hub_filters = False  # a `< rawfilter >` with pairs was sent
        self.filtered_frames = 0  # frames no acceptance filter took: dropped before they were parsed
        path = unix_socket_path(port)
        local = prefer_unix and host in _LOOPBACK and path.exists()
        try:
            if local:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(connect_timeout_s)
                sock.connect(str(path))
                self.channel_info = f"socketcand {path} {channel}"
            else:
                sock = socket.create_connection((host, port), timeout=connect_timeout_s)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:
            where = path if local else f"{host}:{port}"
            raise can.CanInitializationError(f"cannot connect to socketcand at {where}: {exc}") from exc
        self._sock = sock
        try:
            self._expect(b"hi")
            sock.sendall(b"< open " + channel.encode() + b" >")
            self._expect(b"ok")
            sock.sendall(b"< rawmode >")
            self._expect(b"ok")
        except (OSError, can.CanError) as exc:
            sock.close()
            if isinstance(exc, can.CanError):
                raise
            raise can.CanInitializationError(
                f"socketcand handshake with {host}:{port} failed: {exc}"
            ) from exc
        sock.settimeout(None)
        sock.setblocking(False)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, word: bytes) -> None:
        """Read one `< word >` line; anything after it (frames glued on) stays in the buffer."""
        while b">" not in self._buf:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise can.CanInitializationError(
                    f"socketcand server closed the connection (waiting for {word!r})"
                )
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b">")
        got = line.strip(b"< \t\r\n")
        if got.startswith(b"error"):
            reason = got.decode("ascii", "replace").removeprefix("error").strip()
            raise can.CanInitializationError(f"socketcand server refused: {reason}")
        if got != word:
            raise can.CanInitializationError(f"socketcand: expected < {word.decode()} >, got {line + b'>'!r}")

    # ------------------------------------------------------------------ receiving
    def _apply_filters(self, filters: Any) -> None:
        """python-can's `can_filters`, applied as a CAN controller's acceptance filter is: a frame
        no filter takes is never read. The project's hub applies it before sending
        (`< rawfilter >`, drivers/acceptance.py); this client filters again, before a Message is
        made, so a server without the command (upstream socketcand) changes nothing but the cost.
        WHY: the emulated modules listen to three identifiers, and a storm of 10 k foreign frames
        a second cost them a wake-up, a read and a parse each. Error frames always pass."""
        self._accept = AcceptFilter.from_can_filters(filters) if filters else None
        line = self._hub_line(self._accept)
        if line is None and not self._hub_filters:
            return  # `< rawfilter >` is never said to a server that was given no filter
        try:
            self._write(line or b"< rawfilter >")
        except can.CanOperationError:  # the hub went away: the next recv or send says so
            self._hub_filters = False
            return
        self._hub_filters = line is not None

    @staticmethod
    def _hub_line(accept: AcceptFilter | None) -> bytes | None:
        """The `< rawfilter >` line for the hub, or None where the hub should send every frame: no
        filter, one that takes nothing (no pair on the wire reads as every frame), or one past the
        hub's bounds (this client then filters alone)."""
        if accept is None or accept.takes_nothing or len(accept.entries) > RAWFILTER_MAX_PAIRS:
            return None
        line = accept.rawfilter_line()
        return line if len(line) <= RAWFILTER_MAX_BYTES else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        filtered = self._accept is not None  # then python-can need not filter again
        if self._queue:
            return self._queue.popleft(), filtered
        # an infinite timeout (a lockstep cycle's deadline) blocks, as None does: select refuses inf
        deadline = None if timeout is None or not math.isfinite(timeout) else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
            except (OSError, ValueError) as exc:  # closed socket
                raise can.CanOperationError(f"socketcand connection unusable: {exc}") from exc
            if not ready:
                return None, False
            try:
                chunk = self._sock.recv(65536)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise can.CanOperationError(f"socketcand connection lost: {exc}") from exc
            if not chunk:
                raise can.CanOperationError("socketcand server closed the connection")
            self._parse(chunk)
            if self._queue:
                return self._queue.popleft(), filtered
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _parse(self, chunk: bytes) -> None:
        buf = self._buf + chunk if self._buf else chunk
        end = buf.rfind(b">") + 1
        complete, self._buf = buf[:end], buf[end:]
        if len(self._buf) > _MAX_BUFFER:
            self._buf = b""
        if not complete:
            return
        accept = self._accept
        for m in _FRAME_RE.finditer(complete):
            ident, stamp, data = m.groups()
            can_id, extended = int(ident, 16), len(ident) != 3
            # the key of the ID at its width, as python-can compares (a server's 3 digits may say FFF)
            if accept is not None and not accept.accepts(
                (can_id & EXT_MASK) | EFF_FLAG if extended else can_id & STD_MASK
            ):
                self.filtered_frames += 1
                continue
            try:
                payload = unhexlify(data)  # bytes in, bytes out: a third of fromhex(data.decode())
            except HexError:  # an odd number of digits: no frame a server should send
                self.malformed_lines += 1
                continue
            self._queue.append(
                can.Message(
                    timestamp=float(stamp),
                    arbitration_id=can_id,
                    is_extended_id=extended,
                    data=payload,
                    channel=self.channel,
                    is_rx=True,
                )
            )
        if b"error" in complete:
            for m in _ERROR_RE.finditer(complete):
                self._queue.append(
                    can.Message(
                        timestamp=float(m[2]),
                        arbitration_id=int(m[1], 16) & 0x1FFFFFFF,
                        is_error_frame=True,
                        is_extended_id=True,
                        data=b"\x00",
                        channel=self.channel,
                        is_rx=True,
                    )
                )

    # ------------------------------------------------------------------ sending
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._write(format_send(msg))

    def send_many(self, msgs: Iterable[can.Message]) -> None:
        """Several frames in one write: one wake-up of the server instead of one per frame."""
        self._write(b"".join(format_send(m) for m in msgs))

    def send_frames(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """`send_many` for 11-bit data frames given as (identifier, data): no Message objects."""
        self._write(b"".join([format_frame(i, d) for i, d in frames]))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                try:
                    n = self._sock.send(view)
                except BlockingIOError:  # our socket buffer is full: the server reads slower than we write
                    _, writable, _ = select.select([], [self._sock], [], _SEND_STALL_S)
                    if not writable:
                        raise can.CanOperationError(
                            "socketcand server is not reading (send buffer full)"
                        ) from None
                    continue
                view = view[n:]
        except OSError as exc:
            raise can.CanOperationError(f"socketcand connection lost: {exc}") from exc

    def fileno(self) -> int:
        return self._sock.fileno()

    @property
    def queued(self) -> int:
        """Frames read from the socket but not yet taken by `recv`: the socket alone does not show them."""
        return len(self._queue)

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
