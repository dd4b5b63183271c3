"""Servers never block or die on their own output: a full pipe nobody reads, a pipe that was closed."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import can

from dashboards.sinks import free_port, wait_port
from drivers.console import Console
from drivers.socketcand import SocketcandBus

ROOT = Path(__file__).resolve().parents[1]


def _exchange(port: int, n: int = 200) -> int:
    """Frames one client sends that the other receives through the hub."""
    a, b = SocketcandBus(port=port), SocketcandBus(port=port)
    try:
        time.sleep(0.2)  # the hub holds a new client's first frames for its join grace (0.1 s)
        for k in range(n):
            a.send(can.Message(arbitration_id=0x123, data=k.to_bytes(2, "little"), is_extended_id=False))
        got = 0
        deadline = time.monotonic() + 10
        while got < n and time.monotonic() < deadline:
            if b.recv(0.5) is not None:
                got += 1
        return got
    finally:
        a.shutdown()
        b.shutdown()


def _hub(port: int, stdout: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "bus", "--port", str(port), "--status-interval", "0.0005",
         "--rt-priority", "0"],
        stdout=stdout,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
    )  # fmt: skip


def test_a_full_stdout_pipe_nobody_reads_does_not_stall_the_hub() -> None:
    port = free_port()
    r, w = os.pipe()
    hub = _hub(port, w)
    os.close(w)
    try:
        wait_port(port, 20.0)
        deadline = time.monotonic() + 30
        # 2000 status lines per second: the 64 KiB pipe is full within a second
        # "full" is not 65,536 bytes: a pipe is 16 pages and a write that does not fit the last
        # one's rest starts a new page (measured: writes blocked at 58,341 bytes)
        while _pipe_bytes(r) < 48_000 and time.monotonic() < deadline:
            time.sleep(0.05)  # waiting for the pipe to fill (the condition under test)
        assert _pipe_bytes(r) >= 48_000, "the pipe never filled"
        assert _exchange(port) == 200  # the hub still carries every frame
        assert hub.poll() is None
        drained = b""
        os.set_blocking(r, False)
        for _ in range(200):
            try:
                drained += os.read(r, 1 << 20)
            except BlockingIOError:
                time.sleep(0.01)
        assert b"lines dropped: output not read" in drained
    finally:
        hub.terminate()
        assert hub.wait(20) == 0
        os.close(r)


def _pipe_bytes(fd: int) -> int:
    import fcntl
    import struct
    import termios

    return int(struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0])


def test_a_closed_stdout_pipe_does_not_kill_the_hub() -> None:
    """`mrm-hil bus | head -2`: the reader goes away after two lines."""
    port = free_port()
    hub = _hub(port, subprocess.PIPE)
    try:
        assert hub.stdout is not None
        hub.stdout.readline()
        hub.stdout.readline()
        hub.stdout.close()
        wait_port(port, 20.0)
        time.sleep(0.2)  # let the hub write (and fail to write) more status lines
        assert _exchange(port) == 200
        assert hub.poll() is None, "the hub died on EPIPE"
    finally:
        hub.terminate()
        hub.wait(20)


def test_console_drops_and_counts_instead_of_blocking() -> None:
    r, w = os.pipe()
    stream = os.fdopen(w, "w")
    out = Console("t", stream, queue_lines=10)
    for k in range(100_000):  # far more than the pipe and the queue hold: it returns, never waits
        out.print(f"line {k} " + "x" * 100)
    assert out.dropped > 0
    os.close(r)  # the reader is gone: the writer thread stops, print stays harmless
    out.print("after the reader left")
    out.close(timeout_s=2.0)
    stream.close()


def test_lines_printed_after_close_are_still_written() -> None:
    """A command closes its console, then the CLI prints the error that ended it: it must not vanish."""
    r, w = os.pipe()
    stream = os.fdopen(w, "w")
    out = Console("t", stream)
    out.print("before")
    out.close()
    out.print("after close")
    stream.close()
    with os.fdopen(r, "rb") as reader:
        assert reader.read().decode().splitlines() == ["t: before", "t: after close"]
