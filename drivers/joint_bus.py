"""The host side of one control cycle on the joint-module bus.

SYNC out, FEEDBACK in until a deadline, CURRENT_CMD out. A module that did not
answer is reported missing; its value is never invented or carried over. FEEDBACK
carries the sequence of the SYNC it was latched at (protocol v2), so a late reply to an
earlier SYNC is counted as stale and never read as this cycle's sample, but it still shows
that the module is there: `silent_nodes` are those that sent no FEEDBACK at all since the
last readout, which is what the "no FEEDBACK for 3 cycles" rule counts.

A delayed sample: when this SYNC's set is incomplete but the previous SYNC's set, which its own
cycle did not get in time, is complete now (its last replies came late, in this cycle), the
readout carries that set, `delayed`, latched one period earlier (two, where the loop left a
period out or skipped one: `delayed_seq` says which). WHY: on a loaded machine the chain
sometimes runs a period behind for ten or twenty cycles (every reply 1.2-2 ms after its SYNC,
bench/bench_realtime.py --bus-log, 2026-12-17); the loop then controls from a sample one period
older instead of holding its currents (and faulting `feedback_late` after ten). Only the
previous SYNC's set, only complete, only if unused: never older than two periods, never mixed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np
from numpy.typing import NDArray

from drivers.codec import (
    Announce,
    CurrentCmd,
    DeviceFrame,
    Emcy,
    Feedback,
    Nmt,
    ProtocolError,
    Status,
    Sync,
    decode_device_frame,
    decode_host_frame,
    encode_current_cmd,
    encode_nmt,
    encode_sync,
)
from drivers.identity import ModuleIdentity, check_identity
from drivers.protocol import SEQ_MODULO, NmtCommand, is_host_id
from drivers.unwrap import Unwrapper


@dataclass(frozen=True)
class ModuleSpec:
    """One configured joint module: where it is on the bus and what it must be."""

    node: int
    name: str
    identity: ModuleIdentity


@dataclass(slots=True)
class CycleReadout:
    """What one SYNC brought back. Counts are unwrapped; None means the node did not answer."""

    seq: int
    sync_sent_s: float
    motor_counts: list[int | None]
    link_counts: list[int | None]
    missing_nodes: tuple[int, ...]  # no FEEDBACK for this SYNC within the window
    events: list[DeviceFrame] = field(default_factory=list)  # STATUS / EMCY / ANNOUNCE seen meanwhile
    silent_nodes: tuple[int, ...] = ()  # missing, and no late FEEDBACK either since the last readout
    delayed: bool = False  # the counts are the previous SYNC's (`delayed_seq`), completed late
    delayed_seq: int = -1  # that SYNC's seq: one period before, or two when one was left out

    @property
    def complete(self) -> bool:
        """Every node's FEEDBACK of this SYNC came in its window: a fresh sample."""
        return not self.missing_nodes

    @property
    def has_sample(self) -> bool:
        """Counts to estimate and control from: fresh, or the previous SYNC's (delayed)."""
        return self.delayed or not self.missing_nodes

    @property
    def sample_seq(self) -> int:
        """The SYNC the counts were latched at."""
        return self.delayed_seq if self.delayed else self.seq


@dataclass(slots=True)
class BusCounters:
    frames_rx: int = 0
    feedback_rx: int = 0
    stale_feedback: int = 0  # FEEDBACK for an earlier SYNC (arrived after its cycle's window)
    delayed_samples: int = 0  # cycles that ran on the previous SYNC's set, completed late
    duplicate_feedback: int = 0
    foreign_frames: int = 0  # not of this protocol, or from unconfigured nodes (past the acceptance filter)
    malformed_frames: int = 0
    send_errors: int = 0
    consecutive_send_errors: int = 0
    recv_errors: int = 0
    reopens: int = 0
    other_master_frames: int = 0  # NMT / SYNC / CURRENT_CMD this host did not send


class JointBus:
    """One host-side cycle over any python-can bus.

    `pump`, when given, is called after each send and while waiting: a lockstep
    simulation in the same thread uses it to let the emulator answer, so the
    frames still travel through the real bus but without threads or sleeps.
    """

    def __init__(
        self,
        bus: can.BusABC,
        modules: Sequence[ModuleSpec],
        *,
        pump: Callable[[], object] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if len({m.node for m in modules}) != len(modules):
            raise ValueError("node IDs must be unique")
        self.bus = bus
        self.modules = tuple(modules)
        self._index = {m.node: i for i, m in enumerate(self.modules)}
        self._pump = pump
        self._clock = clock
        self._seq = 0
        self._sync_sent_s = 0.0
        self._motor = [Unwrapper() for _ in self.modules]
        self._link = [Unwrapper() for _ in self.modules]
        self.counters = BusCounters()
        self._heard = [False] * len(self.modules)  # a late FEEDBACK came since the last readout
        self._prev = PreviousSet(len(self.modules))
        self.pending_events: list[DeviceFrame] = []
        self.other_master: list[str] = []  # host frames someone else sent, described (drained by the loop)
        self.failure: str | None = None  # why the bus stopped working (OSError, EOF); reset on replace_bus

    @property
    def bus(self) -> can.BusABC:
        return self._bus

    @bus.setter
    def bus(self, bus: can.BusABC) -> None:
        self._bus = bus
        self._after_cycle: Callable[[], None] | None = getattr(bus, "after_cycle", None)

    @property
    def seq(self) -> int:
        """Sequence of the last SYNC sent."""
        return self._seq

    # -- sending ---------------------------------------------------------------------------
    def _send(self, frame: tuple[int, bytes]) -> bool:
        arbitration_id, data = frame
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError):  # python-can raises CanError; some interfaces plain OSError
            self.counters.send_errors += 1
            self.counters.consecutive_send_errors += 1
            return False
        self.counters.consecutive_send_errors = 0
        return True

    def nmt(self, command: NmtCommand, target: int = 0) -> bool:
        ok = self._send(encode_nmt(command, target))
        if self._pump is not None:
            self._pump()
        return ok

    def write_currents(self, currents_a: Sequence[float] | NDArray[np.float64]) -> bool:
        """CURRENT_CMD(seq of the last SYNC) to every module; False if the send failed.

        On a bus with `send_frames` (drivers.socketcand) the cycle's commands leave in one write:
        one wake-up of the hub and of each module's process instead of one per frame.
        """
        frames = [
            encode_current_cmd(module.node, float(current_a), self._seq)
            for module, current_a in zip(self.modules, currents_a, strict=True)
        ]
        send_frames = getattr(self.bus, "send_frames", None)
        if send_frames is None:
            ok = True
            for frame in frames:
                ok &= self._send(frame)
        else:
            ok = self._send_batch(send_frames, frames)
        if self._pump is not None:
            self._pump()
        return ok

    def _send_batch(
        self, send_frames: Callable[[list[tuple[int, bytes]]], None], frames: list[tuple[int, bytes]]
    ) -> bool:
        try:
            send_frames(frames)
        except (can.CanError, OSError):
            self.counters.send_errors += len(frames)
            self.counters.consecutive_send_errors += len(frames)
            return False
        self.counters.consecutive_send_errors = 0
        return True

    def after_cycle(self) -> None:
        """Work the bus may do once a cycle's commands are out (the traffic log writes its frames)."""
        if self._after_cycle is not None:
            self._after_cycle()

    def replace_bus(self, bus: can.BusABC) -> None:
        """Swap in a reopened bus (after bus-off); unwrapping restarts from the next sample."""
        self.bus = bus
        self.failure = None
        self.counters.reopens += 1
        self.counters.consecutive_send_errors = 0
        self.reset_unwrapping()

    # -- receiving -------------------------------------------------------------------------
    def _recv(self, timeout: float) -> can.Message | None:
        if self.failure is not None:
            return None
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:  # EOF of the hub, a dead interface: the bus is gone
            self.counters.recv_errors += 1
            self.failure = f"{type(exc).__name__}: {exc}"
            return None

    def _classify(self, msg: can.Message) -> DeviceFrame | None:
        self.counters.frames_rx += 1
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.counters.foreign_frames += 1
            return None
        try:
            frame = decode_device_frame(msg.arbitration_id, bytes(msg.data))
        except ProtocolError:
            self.counters.malformed_frames += 1
            return None
        if frame is None or frame.node not in self._index:
            self.counters.foreign_frames += 1
            if frame is None and self._commands_our_modules(msg.arbitration_id, bytes(msg.data)):
                self.counters.other_master_frames += 1
                self.other_master.append(describe_host_frame(msg.arbitration_id, bytes(msg.data)))
            return None
        return frame

    def _commands_our_modules(self, arbitration_id: int, data: bytes) -> bool:
        """A frame our modules would act on (a valid SYNC, an NMT for all or one of them, a
        CURRENT_CMD for one of them) that we did not send: another master. Malformed host frames,
        and commands for nodes we do not drive, are counted as foreign and left alone."""
        if not is_host_id(arbitration_id):
            return False
        try:
            frame = decode_host_frame(arbitration_id, data)
        except ProtocolError:
            return False
        if isinstance(frame, Nmt):  # IDENTIFY only makes modules announce themselves (mrm-hil scan)
            ours = frame.target == 0 or frame.target in self._index
            return ours and frame.command is not NmtCommand.IDENTIFY
        if isinstance(frame, CurrentCmd):
            return frame.node in self._index
        return isinstance(frame, Sync)

    def drain(self) -> None:
        """Take whatever is queued (late FEEDBACK, STATUS, EMCY…) before a new SYNC."""
        if self._pump is not None:
            self._pump()
        while (msg := self._recv(0.0)) is not None:
            frame = self._classify(msg)
            if isinstance(frame, Feedback):
                self._late_feedback(frame)
            elif frame is not None:
                self.pending_events.append(frame)

    def cycle_read(self, deadline_s: float, seq: int | None = None) -> CycleReadout:
        """Send SYNC(seq) and collect its FEEDBACK until every node answered or `deadline_s` (clock time).

        `seq` is the host's period index (mod 65536); None: the last one + 1. A real-time host
        that skipped periods passes the index of the period it is in, so the sequence says how
        much time passed between two SYNCs. (`start_cycle` + `collect` in one call.)
        """
        self.start_cycle(seq)
        return self.collect(deadline_s)

    def start_cycle(self, seq: int | None = None) -> None:
        """Drain what is queued, then send SYNC(seq): the modules latch their encoders now.

        A caller may do work that does not depend on this cycle's FEEDBACK before `collect`."""
        self.drain()
        self.send_sync(seq)

    def send_sync(self, seq: int | None = None) -> None:
        """SYNC(seq) now, without draining first: what is queued is read by `collect`, by the same
        rules (the daemon's loop: its SYNC goes out on time, whatever queued)."""
        self._seq = (self._seq + 1) % SEQ_MODULO if seq is None else seq % SEQ_MODULO
        self._sync_sent_s = self._clock()
        self._send(encode_sync(self._seq))
        if self._pump is not None:
            self._pump()

    def collect(self, deadline_s: float) -> CycleReadout:
        """FEEDBACK of the last SYNC until every node answered or `deadline_s` (clock time)."""
        n = len(self.modules)
        motor: list[int | None] = [None] * n
        link: list[int | None] = [None] * n
        waiting = n
        events, self.pending_events = self.pending_events, []
        while waiting:
            remaining = deadline_s - self._clock()
            msg = self._recv(0.0 if self._pump is not None else max(remaining, 0.0))
            if msg is None:
                if remaining <= 0.0 or self._pump is not None or self.failure is not None:
                    break  # pumped (lockstep): everything that will come is already queued
                continue
            frame = self._classify(msg)
            if frame is None:
                continue
            if isinstance(frame, Feedback):
                i = self._index[frame.node]
                if frame.seq != self._seq:
                    self._late_feedback(frame)
                    continue
                if motor[i] is not None:
                    self.counters.duplicate_feedback += 1
                    continue
                self.counters.feedback_rx += 1
                motor[i] = self._motor[i].update(frame.motor_count)
                link[i] = self._link[i].update(frame.link_count)
                waiting -= 1
            else:
                events.append(frame)
        missing = tuple(m.node for m, c in zip(self.modules, motor, strict=True) if c is None)
        silent: tuple[int, ...] = ()
        if missing:
            silent = tuple(
                m.node
                for m, c, h in zip(self.modules, motor, self._heard, strict=True)
                if c is None and not h
            )
            self._heard = [False] * n
        elif any(self._heard):
            self._heard = [False] * n
        readout = CycleReadout(self._seq, self._sync_sent_s, motor, link, missing, events, silent)
        if self._prev.close(readout):
            self.counters.delayed_samples += 1
        return readout

    def _late_feedback(self, frame: Feedback) -> None:
        """A FEEDBACK of an earlier SYNC: the module is there; the previous SYNC's may complete
        its set (unwrapped now: a node's replies come in order, so its unwrapper sees them so)."""
        i = self._index[frame.node]
        self.counters.stale_feedback += 1
        self._heard[i] = True
        if self._prev.wants(i, frame.seq):
            self._prev.fill(
                i, self._motor[i].update(frame.motor_count), self._link[i].update(frame.link_count)
            )

    # -- discovery -------------------------------------------------------------------------
    def discover(self, timeout_s: float = 0.5) -> dict[int, Announce]:
        """IDENTIFY → ANNOUNCE from every configured node (or as many as answer in time)."""
        self.drain()
        self.pending_events = [e for e in self.pending_events if not isinstance(e, Announce)]
        self.nmt(NmtCommand.IDENTIFY, 0)
        found: dict[int, Announce] = {}
        deadline = self._clock() + timeout_s
        while len(found) < len(self.modules):
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                break
            msg = self._recv(remaining)
            if msg is None:
                continue
            frame = self._classify(msg)
            if isinstance(frame, Announce):
                found[frame.node] = frame
            elif frame is not None and not isinstance(frame, Feedback):
                self.pending_events.append(frame)
        return found

    def check_identities(self, announces: dict[int, Announce]) -> None:
        """Raise IdentityMismatch (or LookupError for a silent node) naming node and field."""
        for module in self.modules:
            ann = announces.get(module.node)
            if ann is None:
                raise LookupError(f"node {module.node} ({module.name}): no ANNOUNCE received; is it powered?")
            check_identity(module.node, module.name, identity_of(ann), module.identity)

    def reset_unwrapping(self) -> None:
        for u in (*self._motor, *self._link):
            u.reset()
        self._prev.seq = -1  # its counts were unwrapped from the old origin


# WHY two: after a cycle with no sample the loop leaves the next period out (ControlLoop,
# `loop.defer_when_behind`); the replies that come meanwhile complete the SYNC before it.
# Older sets are not used: a sample that old has no business steering the arm.
MAX_DELAYED_PERIODS = 2


class PreviousSet:
    """The previous SYNC's FEEDBACK set, as far as it came, while its own cycle did not use it:
    what late replies may complete into a delayed sample. One rule for the daemon (JointBus) and
    for replay (service.replay), which must decide every cycle as the daemon did."""

    def __init__(self, n: int) -> None:
        self.seq = -1  # −1: no set to complete (the last one was used fresh, or none yet)
        self.motor: list[int | None] = [None] * n
        self.link: list[int | None] = [None] * n

    def wants(self, i: int, seq: int) -> bool:
        """A late FEEDBACK of node `i` for SYNC `seq` completes this set (then unwrap and `fill`)."""
        return seq == self.seq and self.motor[i] is None

    def fill(self, i: int, motor: int, link: int) -> None:
        self.motor[i], self.link[i] = motor, link

    def close(self, readout: CycleReadout) -> bool:
        """At the end of a cycle's window: make `readout` a delayed sample if it is incomplete and
        this set, of the previous SYNC, is complete and at most `MAX_DELAYED_PERIODS` before (one
        period, or two where the host left one out or skipped one); then keep the readout's own
        set for the next cycle, unless it was used fresh. Returns whether the readout became
        delayed. Its age is its seq's (`sample_seq`), never taken for one period."""
        delayed = bool(readout.missing_nodes) and None not in self.motor
        age = (readout.seq - self.seq) % SEQ_MODULO  # periods between the two SYNCs
        delayed = delayed and self.seq >= 0 and 1 <= age <= MAX_DELAYED_PERIODS
        own_motor, own_link = list(readout.motor_counts), list(readout.link_counts)
        if delayed:
            readout.motor_counts, readout.link_counts, readout.delayed = self.motor, self.link, True
            readout.delayed_seq = self.seq
        self.seq = readout.seq if readout.missing_nodes else -1
        self.motor, self.link = own_motor, own_link
        return delayed


def describe_host_frame(arbitration_id: int, data: bytes) -> str:
    """A host frame in words (for the bus guard's event): what another master tried to do."""
    raw = f"0x{arbitration_id:03X}#{data.hex().upper()}"
    try:
        frame = decode_host_frame(arbitration_id, data)
    except ProtocolError as exc:
        return f"{raw} ({exc})"
    if isinstance(frame, Nmt):
        to = "every node" if frame.target == 0 else f"node {frame.target}"
        return f"NMT {frame.command.name} to {to} ({raw})"
    if isinstance(frame, Sync):
        return f"SYNC seq {frame.seq} ({raw})"
    if isinstance(frame, CurrentCmd):
        return f"CURRENT_CMD {frame.current_a:+.4f} A to node {frame.node} seq {frame.seq} ({raw})"
    return raw


def identity_of(ann: Announce) -> ModuleIdentity:
    return ModuleIdentity(
        gear_ratio=ann.gear_ratio,
        motor_counts_per_rev=ann.motor_counts_per_rev,
        link_bits=ann.link_bits,
        torque_constant_nm_per_a=ann.torque_constant_nm_per_a,
        protocol_version=ann.protocol_version,
    )


__all__ = ["BusCounters", "CycleReadout", "Emcy", "JointBus", "ModuleSpec", "Status", "identity_of"]
