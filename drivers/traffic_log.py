"""Record every frame that crosses a bus, through python-can's own writers.

Why a wrapper and not a `can.Notifier`: a notifier reads the bus in its own thread and would
steal the frames the control loop waits for; wrapping `send`/`recv` logs exactly the frames
the daemon sent and received, in the order it handled them, with no extra thread. The file
format comes from the suffix (`.log` candump, `.blf`, `.asc`, …: `can.Logger`); with
`max_bytes > 0` the files rotate (`can.SizedRotatingLogger`). Direction is `is_rx` (candump
`R`/`T`, ASC `Rx`/`Tx`, BLF's direction flag).

Frames are written after the cycle, not as they cross: `send`/`recv` only note them, and
`after_cycle()` (the loop calls it once its commands are out) or `flush`/`close` writes them, in
order. WHY: the path from a cycle's FEEDBACK to its commands is the loop's deadline, and a candump
line costs 2.5 µs hot (python-can's writer plus the copy), several times that with the caches
other processes emptied; five of them sat on that path. A caller that never calls `after_cycle`
still gets every frame: past `PENDING_MAX` they are written at once.

A writer that fails (disk full, file gone) never breaks the control loop: the error is
counted, the frame is lost from the log (and counted), the bus keeps working.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageWriter

from drivers.bus import BusConfig, open_bus

__all__ = [
    "PENDING_MAX",
    "ROLLOVER_CHECK_EVERY",
    "LoggingBus",
    "TrafficLogCounters",
    "count_frames",
    "logged_files",
    "open_logged_bus",
    "read_frames",
]

_log = logging.getLogger(__name__)

PENDING_MAX = 1024  # frames noted but not yet written: past this they are written at once

# A noted frame: (timestamp_s, arbitration_id, extended, remote, error, fd, brs, esi, dlc, data, is_rx)
_Noted = tuple[float, int, bool, bool, bool, bool, bool, bool, int, bytearray, bool]

ROLLOVER_CHECK_EVERY = 32
"""Frames between file-size checks: a text file's tell() costs more than writing a frame."""


class _SizedRotatingLogger(can.SizedRotatingLogger):
    """python-can's SizedRotatingLogger, asking the file size only every few frames.

    A part may therefore overshoot `max_bytes` by up to ROLLOVER_CHECK_EVERY frames.
    """

    _since_check = 0

    def should_rollover(self, msg: can.Message) -> bool:
        self._since_check += 1
        if self._since_check < ROLLOVER_CHECK_EVERY:
            return False
        self._since_check = 0
        return super().should_rollover(msg)


@dataclass(slots=True)
class TrafficLogCounters:
    frames_logged: int = 0  # handed to the writer without error
    frames_tx: int = 0  # of which sent by us (is_rx False)
    frames_rx: int = 0  # of which received
    write_errors: int = 0  # writer, flush or close failures (a frame that failed is not in the log)
    flushes: int = 0


class LoggingBus(can.BusABC):
    """A python-can bus that logs every frame sent or received through it.

    `send`/`recv` go straight to the wrapped bus; each frame that crossed is noted, and written
    once at `after_cycle`, `flush` or `close` (a failed send did not cross and is not logged).
    Sent frames get `is_rx=False` and the host time of the send; received frames keep the
    interface's timestamp. The caller's Message objects are never modified: their fields are
    noted at once, and the writer sees a reused scratch copy (python-can writers format a frame
    at once and keep no reference to it). All frames
    are logged under one channel name so a candump file stays one bus.
    Anything else (`state`, `fileno`, interface-specific attributes) passes through.
    """

    def __init__(
        self,
        bus: can.BusABC,
        log_path: str | Path,
        *,
        max_bytes: int = 0,
        channel: str = "can0",
        flush_period_s: float = 1.0,
        **writer_kwargs: Any,
    ) -> None:
        # BusABC.__init__ is not called on purpose: it would call set_filters(None), which
        # this class forwards, and so clear the wrapped bus's filters.
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        if not flush_period_s > 0.0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        self._inner = bus
        self.log_path = Path(log_path)
        self.max_bytes = max_bytes
        self.log_channel = channel
        self.flush_period_s = flush_period_s
        self.counters = TrafficLogCounters()
        self.last_error: BaseException | None = None
        self._periodic_tasks = []
        self._lock = threading.Lock()
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._rotating: _SizedRotatingLogger | None = None
        self._writer: MessageWriter | None
        if max_bytes > 0:
            self._rotating = _SizedRotatingLogger(self.log_path, max_bytes=max_bytes, **writer_kwargs)
            self._writer = self._rotating
        else:
            self._writer = can.Logger(self.log_path, **writer_kwargs)
        self._scratch = can.Message(channel=channel)
        self._next_flush_s = time.monotonic() + flush_period_s
        self._pending: list[_Noted] = []
        self._is_shutdown = False

    # -- the wrapped bus -------------------------------------------------------------------
    @property
    def inner(self) -> can.BusABC:
        return self._inner

    def __getattr__(self, name: str) -> Any:
        # Only reached for names this class and BusABC do not define. Never a way to move frames:
        # a forwarded batch send (the socketcand client's `send_frames`) left every CURRENT_CMD
        # of a hub run out of its log.
        inner = self.__dict__.get("_inner")
        if inner is None or name.startswith(("__", "send", "recv", "_recv", "_send")):
            raise AttributeError(name)
        return getattr(inner, name)

    @property
    def channel_info(self) -> str:  # type: ignore[override]
        return f"{self._inner.channel_info} (logged to {self.log_path})"

    @property
    def state(self) -> can.BusState:
        return self._inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._inner.state = new_state

    @property
    def protocol(self) -> can.CanProtocol:
        return self._inner.protocol

    @property
    def filters(self) -> Any:
        return self._inner.filters

    @filters.setter
    def filters(self, filters: Any) -> None:
        self._inner.set_filters(filters)

    def set_filters(self, filters: Any = None) -> None:
        self._inner.set_filters(filters)

    def fileno(self) -> int:
        return self._inner.fileno()

    def flush_tx_buffer(self) -> None:
        self._inner.flush_tx_buffer()

    # -- traffic ---------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        self._note(msg, False, time.time())

    def send_frames(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """A cycle's 11-bit data frames: in one write where the inner bus can, each one logged."""
        frames = list(frames)
        batch = getattr(self._inner, "send_frames", None)
        if batch is not None:
            batch(frames)
            if self._writer is None:  # closed: later frames are not logged
                return
            now = time.time()
            with self._lock:
                self._pending.extend(
                    (now, i, False, False, False, False, False, False, len(d), bytearray(d), False)
                    for i, d in frames
                )
            self._write_if_full()
            return
        for arbitration_id, data in frames:
            self.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._inner.recv(timeout)
        if msg is not None:
            self._note(msg, True, msg.timestamp or time.time())
        return msg

    def after_cycle(self) -> None:
        """Write the frames noted since the last call: the control loop calls it after its commands."""
        with self._lock:
            self._write_pending_locked()
        inner = getattr(self._inner, "after_cycle", None)  # a log of a log writes its own too
        if inner is not None:
            inner()

    def release_inner(self) -> None:
        """The wrapped bus is lost: write what it carried, shut it down, keep the log open.

        WHY: the loop reopens a lost bus (hub restarted, bus-off); a new logger on the same path
        would start the file again and lose everything before the loss. `replace_inner` then
        continues this log with the reopened bus."""
        with self._lock:
            self._write_pending_locked()
            self._flush_locked()
        self._inner.shutdown()

    def replace_inner(self, bus: can.BusABC) -> None:
        """Continue logging on a reopened bus (after `release_inner`)."""
        self._inner = bus

    def _note(self, msg: can.Message, is_rx: bool, timestamp_s: float) -> None:
        if self._writer is None:  # closed: later frames are not logged
            return
        noted = (
            timestamp_s,
            msg.arbitration_id,
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
            msg.is_fd,
            msg.bitrate_switch,
            msg.error_state_indicator,
            msg.dlc,
            bytearray(msg.data),
            is_rx,
        )
        with self._lock:
            self._pending.append(noted)
        self._write_if_full()

    def _write_if_full(self) -> None:
        if len(self._pending) > PENDING_MAX:
            with self._lock:
                self._write_pending_locked()

    def _write_pending_locked(self) -> None:
        pending, self._pending = self._pending, []
        for noted in pending:
            self._log_locked(noted)

    def _log_locked(self, noted: _Noted) -> None:
        writer = self._writer
        if writer is None:
            return
        s = self._scratch
        (
            s.timestamp,
            s.arbitration_id,
            s.is_extended_id,
            s.is_remote_frame,
            s.is_error_frame,
            s.is_fd,
            s.bitrate_switch,
            s.error_state_indicator,
            s.dlc,
            s.data,
            s.is_rx,
        ) = noted
        c = self.counters
        try:
            writer.on_message_received(s)
        except Exception as exc:  # the log must never stop the loop
            c.write_errors += 1
            if self.last_error is None:
                _log.error("traffic log %s: writer failed (%s); counting and continuing", self.log_path, exc)
            self.last_error = exc
            return
        c.frames_logged += 1
        if s.is_rx:
            c.frames_rx += 1
        else:
            c.frames_tx += 1
        now = time.monotonic()
        if now >= self._next_flush_s:
            self._next_flush_s = now + self.flush_period_s
            self._flush_locked()

    # -- files -----------------------------------------------------------------------------
    def _flush_locked(self) -> None:
        writer = self._writer
        if writer is None:
            return
        target: object = self._rotating.writer if self._rotating is not None else writer
        try:
            if isinstance(target, can.BLFWriter):
                target._flush()  # python-can has no public flush for BLF: write the pending container
            file = getattr(target, "file", None)
            if file is not None and not file.closed:
                file.flush()
            self.counters.flushes += 1
        except Exception as exc:
            self.counters.write_errors += 1
            self.last_error = exc

    def flush(self) -> None:
        """Write the noted frames and push them to the OS (also done every `flush_period_s`)."""
        with self._lock:
            self._write_pending_locked()
            self._flush_locked()

    def close(self) -> None:
        """Flush and close the log (the bus stays open; later frames are not logged)."""
        with self._lock:
            self._write_pending_locked()
            writer, self._writer = self._writer, None
            if writer is None:
                return
            try:
                writer.stop()
            except Exception as exc:
                self.counters.write_errors += 1
                self.last_error = exc

    def shutdown(self) -> None:
        """Stop periodic tasks, shut the wrapped bus down, then flush and close the log."""
        if self._is_shutdown:
            return
        try:
            super().shutdown()
            self._inner.shutdown()
        finally:
            self.close()

    def files(self) -> list[Path]:
        """The log files written so far, oldest first (rotated ones, then the current one)."""
        return logged_files(self.log_path)


def open_logged_bus(bus_config: BusConfig, log_path: str | Path, max_bytes: int = 0) -> LoggingBus:
    """`open_bus(bus_config)` with every frame logged to `log_path` (format by suffix)."""
    bus = open_bus(bus_config)
    try:
        return LoggingBus(bus, log_path, max_bytes=max_bytes, channel=bus_config.channel)
    except BaseException:
        bus.shutdown()
        raise


_ROLLOVER = re.compile(r"_#(\d+)$")


def logged_files(log_path: str | Path) -> list[Path]:
    """A log and its rotated predecessors (SizedRotatingLogger's names), oldest first.

    Rotated files are `<stem>_<date>_#NNN<suffix>`; the base file itself is the newest.
    """
    path = Path(log_path)
    stem = path.stem.split(".")[0]
    suffix = "".join(path.suffixes[-2:])
    rotated: list[tuple[int, str, Path]] = []
    for p in path.parent.glob(f"{stem}_*_#*{suffix}"):
        m = _ROLLOVER.search(p.name[: len(p.name) - len(suffix)] if suffix else p.name)
        if m is not None:
            rotated.append((int(m.group(1)), p.name, p))
    out = [p for _, _, p in sorted(rotated)]
    if path.exists():
        out.append(path)
    return out


def read_frames(paths: str | Path | Sequence[str | Path]) -> Iterator[can.Message]:
    """Every frame of one or more log files, in file order (`can.LogReader` per file)."""
    items: Iterable[str | Path] = [paths] if isinstance(paths, str | Path) else paths
    for p in items:
        with can.LogReader(p) as reader:
            yield from reader


def count_frames(paths: str | Path | Sequence[str | Path]) -> int:
    return sum(1 for _ in read_frames(paths))
