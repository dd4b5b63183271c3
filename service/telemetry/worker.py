"""The telemetry publisher process: ring rows → Zenoh batches, status, commands (see link.py).

Started by `TelemetryLink.start` as `python -m service.telemetry.worker SPEC LAYOUT RING_FD MSG_FD CMD_FD`.
It owns the daemon's Zenoh session (publisher, events, `status`, `cmd/*`, the alive token), so
none of that runs in the control loop's process. It exits when the loop closes the message pipe
(normal shutdown, after draining the ring) or when that pipe reaches EOF because the daemon died:
the alive token then disappears with this process.

Status is computed here from the rows: counters over the whole run and percentiles over the last
`_WINDOW` cycles. A query costs the loop nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from drivers.console import Console
from service.rtsched import keep_off
from service.telemetry.commands import CommandInbox, CommandServer, PendingCommand, TrajectoryLimits
from service.telemetry.link import WorkerSpec, command_message
from service.telemetry.publisher import ZenohTelemetry
from service.telemetry.ring import RingReader, RowLayout
from service.telemetry.rows import samples_from_rows

_WINDOW: Final = 1 << 16  # cycles the status percentiles cover (65 s at 1 kHz)
# WHY: the percentiles over a full window cost 6.7 ms of CPU; computed for every query, a viewer
# polling `status` at 100/s took two thirds of a CPU from a 2-CPU machine that runs the chain
# (the poller reached only 26-60 queries/s, bench/bench_realtime.py --status-hz 100, 2026-12-18)
PERCENTILES_EVERY_S: Final = 0.5
_POLL_S: Final = 0.01
_DEADLINE_MARGIN: Final = 0.25  # the loop must answer a quarter of the timeout before the caller gives up


class RunningStats:
    """What `status` reports, from the rows this process has read (the loop computes none of it)."""

    def __init__(
        self,
        layout: RowLayout,
        period_s: float,
        *,
        percentiles_every_s: float = PERCENTILES_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.layout = layout
        self.period_s = period_s
        self._every_s = percentiles_every_s
        self._clock = clock
        self._pct: dict[str, float] = {}  # the last percentiles, over `_pct_n` rows
        self._pct_n = 0
        self._pct_at: float | None = None
        self._computing = False  # a query is computing the percentiles: the others use the last
        self._lock = threading.Lock()
        self._win = {
            k: np.zeros(_WINDOW) for k in ("period_s", "compute_latency_s", "compute_s", "wake_late_s")
        }
        self._n = 0  # rows in the windows (ever, modulo _WINDOW for the index)
        self.cycles = 0
        self.deadline_misses = 0
        self.missing_replies = 0
        self.enabled_cycles = 0
        self.last_row_monotonic_s: float | None = None
        self.loop: dict[str, Any] = {"state": "disabled", "controller": "unknown", "fault": ""}

    def add(self, rows: NDArray[np.float64]) -> None:
        if rows.shape[0] == 0:
            return
        col = self.layout.column
        with self._lock:
            self.cycles = int(col(rows, "seq")[-1]) + 1
            self.deadline_misses += int(col(rows, "deadline_missed").sum())
            self.enabled_cycles += int(col(rows, "enabled").sum())
            masks = col(rows, "missing_mask").astype(np.int64)
            self.missing_replies += int(sum(bin(int(m)).count("1") for m in masks[masks != 0]))
            period = col(rows, "period_s")
            keep = period > 0.0  # the first cycle has no period
            n = int(keep.sum())
            idx = (self._n + np.arange(n)) % _WINDOW
            for name, win in self._win.items():
                win[idx] = col(rows, name)[keep]
            self._n += n
            self.last_row_monotonic_s = time.monotonic()

    def update_loop(self, snapshot: Mapping[str, Any]) -> None:
        with self._lock:
            self.loop.update({k: v for k, v in snapshot.items() if k != "t"})

    def snapshot(self) -> dict[str, Any]:
        """The counters as of now; the percentiles as of at most `percentiles_every_s` ago (their
        window: `window_cycles`, their age: `percentiles_age_s`), so a query costs microseconds."""
        now = self._clock()
        with self._lock:
            due = (
                not self._computing
                and self._n != self._pct_n
                and (self._pct_at is None or now - self._pct_at >= self._every_s)
            )
            if due:  # copied here (≈ 0.3 ms), computed outside the lock (6.7 ms), by one query at a time
                self._computing = True
                k = min(self._n, _WINDOW)
                windows = {name: win[:k].copy() for name, win in self._win.items()}
                n_then = self._n
            stats: dict[str, Any] = {
                "cycles": self.cycles,
                "deadline_misses": self.deadline_misses,
                "deadline_miss_fraction": self.deadline_misses / max(self.cycles, 1),
                "missing_replies": self.missing_replies,
                "enabled_s": self.enabled_cycles * self.period_s,
                "fault": self.loop.get("fault", ""),
                "last_cycle_age_s": (
                    None
                    if self.last_row_monotonic_s is None
                    else time.monotonic() - self.last_row_monotonic_s
                ),
            }
            state = self.loop.get("state", "disabled")
            controller = self.loop.get("controller", "unknown")
        if due:
            try:
                pct = self._percentiles(windows)
            finally:
                with self._lock:
                    self._computing = False
            with self._lock:
                self._pct, self._pct_n, self._pct_at = pct, n_then, now
        with self._lock:
            stats.update(self._pct)
            stats["window_cycles"] = min(self._pct_n, _WINDOW)
            stats["percentiles_age_s"] = None if self._pct_at is None else max(0.0, now - self._pct_at)
        return {"state": state, "controller": controller, "cycles": stats["cycles"], "stats": stats}

    def _percentiles(self, windows: Mapping[str, NDArray[np.float64]]) -> dict[str, float]:
        out: dict[str, float] = {}
        if not windows["period_s"].size:
            return out
        for name, v in windows.items():
            key = name.removesuffix("_s")
            p50, p99 = np.percentile(v, [50.0, 99.0])
            out[f"{key}_p50_s"], out[f"{key}_p99_s"] = float(p50), float(p99)
            out[f"{key}_max_s"] = float(v.max())
        jitter = np.abs(windows["period_s"] - self.period_s)
        out["jitter_p50_s"], out["jitter_p99_s"] = (float(x) for x in np.percentile(jitter, [50, 99]))
        out["jitter_max_s"] = float(jitter.max())
        return out


class ForwardingInbox(CommandInbox):
    """Validated commands go straight to the loop's pipe; its replies come back by id."""

    def __init__(self, cmd_fd: int, reply_timeout_s: float) -> None:
        super().__init__()
        self._fd = cmd_fd
        self._timeout_s = reply_timeout_s
        self._lock = threading.Lock()
        self._pending: dict[int, PendingCommand] = {}
        self._next_id = 1

    def put(self, pending: PendingCommand) -> bool:
        deadline = time.monotonic() + self._timeout_s * (1.0 - _DEADLINE_MARGIN)
        with self._lock:
            cid = self._next_id
            self._next_id += 1
            self._pending[cid] = pending
            line = json.dumps(command_message(cid, pending.command, deadline)).encode() + b"\n"
            try:
                os.write(self._fd, line)
            except OSError:
                del self._pending[cid]
                return False
        return True

    def reply(self, msg: Mapping[str, Any]) -> None:
        with self._lock:
            pending = self._pending.pop(int(msg.get("id", -1)), None)
        if pending is not None:
            pending.reply(bool(msg.get("ok")), msg.get("error"))


def _limits(spec: WorkerSpec) -> TrajectoryLimits:
    return TrajectoryLimits(
        n_joints=len(spec.joint_names),
        max_amplitude_deg=spec.max_amplitude_deg,
        max_omega_rad_s=spec.max_omega_rad_s,
        q_min_deg=spec.q_min_deg,
        q_max_deg=spec.q_max_deg,
    )


def serve(spec: WorkerSpec, layout: RowLayout, ring_fd: int, msg_fd: int, cmd_fd: int) -> int:
    console = Console("mrm-hil telemetry")
    reader = RingReader(ring_fd, layout)
    stats = RunningStats(layout, spec.period_s)
    try:
        tel = ZenohTelemetry(
            spec.zenoh_config,
            robot=spec.robot,
            joint_names=spec.joint_names,
            signal_labels=spec.signal_labels,
            status_provider=stats.snapshot,
            batch_samples=spec.batch_samples,
            batch_period_s=spec.batch_period_s,
            queue_samples=spec.queue_samples,
        )
    except Exception as exc:  # unsafe or unreadable config, port taken: the daemon prints it, exit 2
        os.write(cmd_fd, json.dumps({"t": "error", "message": str(exc)}).encode() + b"\n")
        return 2
    inbox = ForwardingInbox(cmd_fd, spec.reply_timeout_s)
    server = CommandServer(
        tel.session,
        robot=spec.robot,
        limits=_limits(spec),
        controllers=spec.controllers,
        reply_timeout_s=spec.reply_timeout_s,
        inbox=inbox,
    )
    os.write(cmd_fd, b'{"t": "ready"}\n')
    buf = b""
    closing = False
    try:
        while True:
            ready, _, _ = select.select([msg_fd], [], [], _POLL_S)
            if ready:
                chunk = os.read(msg_fd, 65536)
                if not chunk:
                    closing = True  # the loop closed its end, or died
                buf += chunk
                while b"\n" in buf:
                    line, _, buf = buf.partition(b"\n")
                    closing |= _dispatch(line, tel, stats, inbox, console)
            _, rows = reader.read(max(tel.free_slots, 0))
            if rows.shape[0]:
                stats.add(rows)
                for sample in samples_from_rows(layout, rows, spec.nodes):
                    tel.offer(sample)
            if reader.dropped:
                tel.count_dropped(reader.dropped)
                reader.dropped = 0
            if closing and not reader.pending():
                return 0
    finally:
        reader.stop()
        server.close()
        tel.close()
        reader.release()
        console.close()


def _dispatch(
    line: bytes, tel: ZenohTelemetry, stats: RunningStats, inbox: ForwardingInbox, console: Console
) -> bool:
    """Act on one line from the loop; True when it asks to close."""
    try:
        msg = json.loads(line)
    except ValueError:
        console.print(f"ignored a line from the loop that is not JSON: {line[:120]!r}")
        return False
    kind = msg.get("t")
    if kind == "event":
        fields = dict(msg.get("fields") or {})
        if msg.get("t_s") is not None:
            fields["t_s"] = msg["t_s"]
        tel.event(str(msg.get("kind")), str(msg.get("message")), **fields)
    elif kind == "status":
        stats.update_loop(msg)
    elif kind == "reply":
        inbox.reply(msg)
    elif kind == "close":
        return True
    return False


def main(argv: list[str]) -> int:
    spec_json, layout_json, ring_fd, msg_fd, cmd_fd = argv
    spec = WorkerSpec(**json.loads(spec_json))
    # Never real time, whatever the daemon's process was started with (a systemd unit with
    # CPUSchedulingPolicy=fifo): encoding and Zenoh's threads must yield to the 1 kHz chain.
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(5)
    keep_off(set(spec.avoid_cpus) if spec.avoid_cpus else None)
    layout = RowLayout.from_spec(json.loads(layout_json))
    return serve(spec, layout, int(ring_fd), int(msg_fd), int(cmd_fd))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
