"""Console output that never blocks or kills a real-time process.

WHY: a server's stdout is often a pipe. When nobody reads it, `print` blocks once the pipe is
full (the hub froze after about 11 minutes); when the reader is gone (`mrm-hil bus | head -2`),
`print` raises BrokenPipeError and the server dies. Here a line is handed to a bounded queue and
written by a daemon thread: a full pipe stalls only that thread (the write releases the GIL) and
lines beyond the queue are dropped and counted; a closed pipe stops the output, not the program.
The thread holds the GIL only to take a line off the queue.
"""

from __future__ import annotations

import atexit
import collections
import io
import os
import sys
import threading
from typing import Final, TextIO

_DEFAULT_QUEUE: Final = 1000


class Console:
    """`print` for servers. One per stream; `close()` flushes what is queued (bounded wait)."""

    def __init__(
        self, prefix: str = "", stream: TextIO | None = None, *, queue_lines: int = _DEFAULT_QUEUE
    ) -> None:
        self.prefix = f"{prefix}: " if prefix else ""
        self._stream = stream if stream is not None else sys.stdout
        try:
            self._fd: int | None = self._stream.fileno()
        except (AttributeError, OSError, ValueError):  # pytest's capture, io.StringIO: write directly
            self._fd = None
        self._queue: collections.deque[bytes] = collections.deque()
        self._capacity = queue_lines
        self._wake = threading.Condition()
        self._closing = False
        self.dropped = 0  # lines lost because the stream was not read fast enough (total)
        self._unreported = 0
        self.broken = False
        self._thread: threading.Thread | None = None
        if self._fd is not None:
            self._thread = threading.Thread(target=self._run, name="console", daemon=True)
            self._thread.start()

    def print(self, text: str) -> None:
        """Queue one line (the prefix is added); never blocks, never raises."""
        line = f"{self.prefix}{text}\n"
        if self._fd is None:
            try:
                self._stream.write(line)
                self._stream.flush()
            except (OSError, ValueError):
                self.broken = True
            return
        if self.broken:
            return
        with self._wake:
            if self._closing:  # after close(): the writer thread is gone, write it ourselves
                self._write_now(line.encode("utf-8", "replace"))
                return
            if len(self._queue) >= self._capacity:
                self.dropped += 1
                self._unreported += 1
                return
            self._queue.append(line.encode("utf-8", "replace"))
            self._wake.notify()

    def _run(self) -> None:
        assert self._fd is not None
        while True:
            with self._wake:
                while not self._queue and not self._closing:
                    self._wake.wait()
                if not self._queue:
                    return
                lines = list(self._queue)
                self._queue.clear()
                dropped, self._unreported = self._unreported, 0
            if dropped:
                lines.append(f"{self.prefix}({dropped} lines dropped: output not read)\n".encode())
            self._write_now(b"".join(lines))
            if self.broken:
                return

    def _write_now(self, data: bytes) -> None:
        assert self._fd is not None
        try:
            while data:
                data = data[os.write(self._fd, data) :]
        except OSError:  # EPIPE, EIO: nobody will read this any more
            self.broken = True

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is queued (bounded wait); later lines are written directly, in the caller."""
        with self._wake:
            self._closing = True
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)


class LineStream(io.TextIOBase):
    """A text stream (for sys.stdout / sys.stderr) whose lines go through a Console."""

    def __init__(self, console: Console) -> None:
        super().__init__()
        self.console = console
        self._partial = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        data = self._partial + text
        *lines, self._partial = data.split("\n")
        for line in lines:
            self.console.print(line)
        return len(text)

    def flush(self) -> None:
        if self._partial:
            self.console.print(self._partial)
            self._partial = ""

    def isatty(self) -> bool:
        return False


def protect_std_streams() -> None:
    """Route print, logging, warnings and tracebacks of this process through non-blocking consoles.

    For the servers of the 1 kHz chain (bus, emulator, daemon): their stdout/stderr may be a pipe
    that nobody reads, or one that was closed. Lines still queued at exit are written then
    (bounded wait), unless the stream is gone.
    """
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if isinstance(stream, LineStream):
            continue
        out = console(stream)
        setattr(sys, name, LineStream(out))
    atexit.register(close_all)


def close_all() -> None:
    for c in list(_shared.values()):
        c.close()


_shared: dict[int, Console] = {}


def console(stream: TextIO | None = None) -> Console:
    """The process's console for stdout (default) or stderr; created on first use."""
    s = stream if stream is not None else sys.stdout
    if isinstance(s, LineStream):  # protect_std_streams already put a console behind it
        return s.console
    key = id(s)
    if key not in _shared:
        _shared[key] = Console(stream=s)
    return _shared[key]
