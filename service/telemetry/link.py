"""The loop's side of telemetry: a shared-memory ring and two pipes to a publisher process.

WHY a process: anything that encodes JSON or runs Zenoh callbacks in the loop's process competes
with the loop for the GIL (jitter p99 went from 15 µs to 2 ms with the publisher thread, and a
status query took 18–158 ms of the loop's time). Here the loop pays a row copy per cycle and one
non-blocking `read` for commands; the publisher (`service/telemetry/worker.py`) owns the Zenoh
session, encodes and publishes batches, answers `status` from the rows it has read, validates
commands and forwards them. This module imports no zenoh.

Pipes carry JSON lines:
  loop → worker   {"t": "event"|"status"|"reply"|"close", ...}   (non-blocking; a full pipe drops and counts)
  worker → loop   {"t": "ready"|"error"} once at start, then {"t": "cmd", "id", "verb", "args", "deadline_s"}
A command whose deadline (CLOCK_MONOTONIC, shared by all processes) has passed is refused as
expired, never applied late: the caller was already told the loop did not answer.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from drivers.console import console
from service.controllers.params import TrajectoryParams
from service.sample import CycleSample, TelemetrySink
from service.telemetry.commands import Command, ControllerArgs, Verb
from service.telemetry.ring import RingWriter
from service.telemetry.rows import SampleWriter, sample_layout
from service.telemetry.schema import dumps, sanitize

_READY_TIMEOUT_S: Final = 20.0
_CLOSE_TIMEOUT_S: Final = 10.0
_MAX_LINE: Final = 4000  # below PIPE_BUF: one write is one atomic message


class TelemetryStartError(RuntimeError):
    """The publisher process could not start (bad or unsafe Zenoh config, port taken, ...)."""


@dataclass(frozen=True)
class WorkerSpec:
    """Everything the publisher process needs; travels as JSON on its command line."""

    robot: str
    joint_names: list[str]
    nodes: list[int]
    signals: dict[str, list[int]]  # every law signal a row can carry → its shape (signal_shapes)
    signal_labels: dict[str, str]  # → its legend text with unit
    zenoh_config: str
    batch_samples: int
    batch_period_s: float
    queue_samples: int
    max_amplitude_deg: float
    max_omega_rad_s: float
    q_min_deg: list[float]
    q_max_deg: list[float]
    controllers: list[str]
    period_s: float = 1e-3
    reply_timeout_s: float = 1.0
    avoid_cpus: list[int] | None = None  # the chain's one CPU (chain_cpu 'auto' or a number): keep off it


@dataclass(slots=True)
class LinkStats:
    offered: int = 0
    ring_waits: int = 0  # lockstep back-pressure
    lines_dropped: int = 0  # events/replies refused by a full pipe
    worker_lost: bool = False


class RemoteCommand:
    """A command from the publisher, applied by the loop; `reply` answers it (once)."""

    __slots__ = ("_answered", "_link", "command", "id")

    def __init__(self, link: TelemetryLink, command_id: int, command: Command) -> None:
        self._link, self.id, self.command, self._answered = link, command_id, command, False

    def reply(self, ok: bool, error: str | None = None) -> None:
        if not self._answered:
            self._answered = True
            self._link._send({"t": "reply", "id": self.id, "ok": bool(ok), "error": error})


def parse_command(msg: dict[str, Any]) -> Command:
    """A forwarded command (already validated by the worker) back into a `Command`."""
    verb = Verb(msg["verb"])
    args = msg.get("args")
    if verb is Verb.TRAJECTORY:
        return Command(verb, TrajectoryParams.model_validate(args))
    if verb is Verb.CONTROLLER:
        if not isinstance(args, dict):
            raise ValueError("controller: args must be an object")
        return Command(verb, ControllerArgs(str(args["name"])))
    return Command(verb)


def command_message(command_id: int, command: Command, deadline_s: float) -> dict[str, Any]:
    args: dict[str, Any] | None = None
    if isinstance(command.args, TrajectoryParams):
        args = command.args.model_dump(mode="json")
    elif isinstance(command.args, ControllerArgs):
        args = {"name": command.args.name}
    return {"t": "cmd", "id": command_id, "verb": command.verb.value, "args": args, "deadline_s": deadline_s}


class TelemetryLink(TelemetrySink):
    """A `TelemetrySink` whose far end is the publisher process. `start` spawns it."""

    def __init__(self, spec: WorkerSpec, *, ring_capacity: int = 1 << 16, lockstep: bool = False) -> None:
        self.spec = spec
        self.lockstep = lockstep
        layout = sample_layout(len(spec.joint_names), spec.signals)
        self.ring = RingWriter(layout, ring_capacity)
        self._writer = SampleWriter(layout, spec.nodes)
        self.stats = LinkStats()
        self._buf = b""
        self._proc: subprocess.Popen[bytes] | None = None
        self._msg_w = -1
        self._cmd_r = -1
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, stderr: int | None = None) -> TelemetryLink:
        """Spawn the publisher and wait until its Zenoh session is up; TelemetryStartError if not."""
        msg_r, msg_w = os.pipe()
        cmd_r, cmd_w = os.pipe()
        fds = (self.ring.fd, msg_r, cmd_w)
        argv = [
            sys.executable,
            "-m",
            "service.telemetry.worker",
            json.dumps(self.spec.__dict__),
            json.dumps(self.ring.layout.to_spec()),
            *(str(fd) for fd in fds),
        ]
        try:
            self._proc = subprocess.Popen(
                argv, pass_fds=fds, stdin=subprocess.DEVNULL, stderr=stderr, cwd=Path.cwd()
            )
        finally:
            os.close(msg_r)
            os.close(cmd_w)
        self._msg_w, self._cmd_r = msg_w, cmd_r
        first = self._wait_first_line(_READY_TIMEOUT_S)
        if first.get("t") != "ready":
            self._kill()
            raise TelemetryStartError(str(first.get("message", "telemetry process failed to start")))
        os.set_blocking(self._msg_w, False)
        os.set_blocking(self._cmd_r, False)
        return self

    def _wait_first_line(self, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        buf = b""
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return {
                    "t": "error",
                    "message": f"the telemetry process did not start within {timeout_s:g} s",
                }
            ready, _, _ = select.select([self._cmd_r], [], [], left)
            if ready:
                chunk = os.read(self._cmd_r, 65536)
                if not chunk:
                    rc = self._proc.wait(5) if self._proc is not None else None
                    return {"t": "error", "message": f"the telemetry process exited (code {rc})"}
                buf += chunk
        line, _, self._buf = buf.partition(b"\n")
        try:
            msg: dict[str, Any] = json.loads(line)
        except ValueError:
            return {"t": "error", "message": f"unexpected line from the telemetry process: {line[:200]!r}"}
        return msg

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        for fd in (self._msg_w, self._cmd_r):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._msg_w = self._cmd_r = -1

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        """Let the publisher drain the ring and publish the tail, then wait for it (bounded)."""
        if self._closed:
            return
        self._closed = True
        self.ring.close()
        if self._msg_w >= 0:
            os.set_blocking(self._msg_w, True)
            self._send({"t": "close"})
            with contextlib.suppress(OSError):
                os.close(self._msg_w)
            self._msg_w = -1
        if self._proc is not None:
            try:
                self._proc.wait(_CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                try:
                    self._proc.wait(5)
                except subprocess.TimeoutExpired:  # stuck in the kernel: the daemon still ends, and says so
                    self.stats.worker_lost = True
                    console(sys.stderr).print(
                        f"mrm-hil: the telemetry publisher (pid {self._proc.pid}) did not end within "
                        f"{_CLOSE_TIMEOUT_S:g} s of close nor 5 s of SIGKILL; left to init"
                    )
        if self._cmd_r >= 0:
            with contextlib.suppress(OSError):
                os.close(self._cmd_r)
            self._cmd_r = -1
        self.ring.release()

    # ------------------------------------------------------------------ loop side (never blocks)
    def offer(self, sample: CycleSample) -> None:
        self.stats.offered += 1
        if self.lockstep and not self.ring.wait_for_space(_CLOSE_TIMEOUT_S):
            self.stats.ring_waits += 1
        self._writer.fill(self.ring.row(), sample)
        self.ring.commit()

    def event(self, kind: str, message: str, **fields: object) -> None:
        t_s = fields.pop("t_s", None)
        self._send({"t": "event", "kind": kind, "message": message, "fields": fields, "t_s": t_s})

    def status(self, **snapshot: object) -> None:
        self._send({"t": "status", **snapshot})

    def drain(self) -> Sequence[RemoteCommand]:
        """Commands forwarded since the last call (one non-blocking read; usually nothing)."""
        if self._cmd_r < 0:
            return ()
        try:
            chunk = os.read(self._cmd_r, 65536)
        except BlockingIOError:
            return ()
        except OSError:
            chunk = b""
        if not chunk:  # EOF: the publisher is gone
            self._lost()
            return ()
        self._buf += chunk
        out: list[RemoteCommand] = []
        while b"\n" in self._buf:
            line, _, self._buf = self._buf.partition(b"\n")
            try:
                msg = json.loads(line)
                if msg.get("t") != "cmd":
                    continue
                cmd = RemoteCommand(self, int(msg["id"]), parse_command(msg))
            except (ValueError, KeyError, TypeError):
                continue  # the worker validated it; a line it did not write is not ours to guess
            if time.monotonic() > float(msg.get("deadline_s", 0.0)):
                cmd.reply(False, "expired: the loop took the command after its caller gave up")
                continue
            out.append(cmd)
        return out

    def _send(self, msg: dict[str, Any]) -> None:
        if self._msg_w < 0:
            return
        line = dumps(sanitize(msg)) + b"\n"
        if len(line) > _MAX_LINE:  # an event with huge fields: keep the message, drop the fields
            short = {**msg, "fields": {"truncated": True}, "message": str(msg.get("message"))[:1000]}
            line = dumps(sanitize(short)) + b"\n"
        try:
            os.write(self._msg_w, line)
        except BlockingIOError:
            self.stats.lines_dropped += 1
        except OSError:  # EPIPE: the publisher died; the loop runs on without telemetry
            self._lost()

    def _lost(self) -> None:
        if not self.stats.worker_lost:
            self.stats.worker_lost = True
            with contextlib.suppress(OSError):
                os.close(self._msg_w)
            self._msg_w = -1
