"""Firmware twin of one joint module: the module side of protocol.md, exactly, and nothing more.

Why a twin: the emulator must look like a real board on the wire, and real firmware will be
written from this later, so the twin knows only frames in, frames out, and a small port to
its hardware (encoders, current amplifier, brake). It is pure: no I/O and no clock of its
own. Time is passed in, so the emulator can run it in simulated time and tests are exact.

Semantics where protocol.md leaves room (the host may rely on these):

- Faults are *latched* (WATCHDOG, ENCODER, OVERTEMPERATURE, ESTOP, BUS_ERROR, LIMIT, or any
  bit given to `inject_fault`): they put the module in FAULT and stay set until CLEAR_FAULT.
  `faults != 0` exactly when the state is FAULT.
- OVERCURRENT and STALE_COMMAND are *warnings*, never latched: each is set in the next STATUS
  after the event happened (so the 10-SYNC STATUS period misses no event) and cleared once
  that STATUS is sent. They do not change the state and send no EMCY (a sustained overcurrent
  would otherwise put an EMCY on the bus every cycle).
- EMCY is sent once when a latched fault bit becomes set that was not set before; it carries
  all latched bits and the (new) state. Frame order on a fault: EMCY, then STATUS if the state
  changed (EMCY also wins arbitration on a real bus).
- STATUS goes out after the FEEDBACK of every `status_every`-th SYNC received since boot, at
  once on every state change, and as the answer to a refused ENABLE or CLEAR_FAULT. Its
  current is what the module's current sensor measures now (`ModulePort.measured_current_a`,
  noise included); its seq is the seq of the last applied CURRENT_CMD (0 before the first).
- ENABLE in ENABLED, DISABLE in DISABLED, CLEAR_FAULT outside FAULT: nothing happens, nothing
  is sent. DISABLE in FAULT does not leave FAULT (faults are latched until CLEAR_FAULT).
  ESTOP is accepted in every state. CLEAR_FAULT while a fault condition is still active
  (`set_fault_condition`) is refused as a whole: nothing is cleared, STATUS is sent.
- Synchronous actuation (protocol v2): an accepted CURRENT_CMD is held as the *pending*
  command and applied when the next SYNC arrives, at the instant the encoders are latched; a
  later accepted command replaces a pending one. So a command takes effect at a SYNC, never
  at whatever moment in the period it happened to arrive, and the host's deadline for it is
  the whole period. Without a pending command at a SYNC the applied current is held.
- CURRENT_CMD is checked in this order: state (outside ENABLED: ignored, counted in
  `commands_not_enabled`, no warning), sequence (not the latest SYNC seq or the one before,
  mod 65536, or no SYNC since boot: ignored, `stale_commands`, STALE_COMMAND warning), then
  limit (clamped to ±current_limit_a, OVERCURRENT warning if strictly beyond it; the codec
  decodes 15000 to exactly 1.5, so a command of exactly the limit is not flagged). Leaving
  ENABLED drops the pending command.
- Watchdog: in ENABLED, `watchdog_s` after the last applied command (or after ENABLE if none
  came) the module goes to FAULT|WATCHDOG. Checked in `tick()` and before every `handle()`,
  so a late command cannot sneak in after the deadline. Only an applied command feeds it, so a
  host that keeps commanding but stops sending SYNC trips it too.
- ANNOUNCE at boot (state BOOT in it), on IDENTIFY (target 0 or this node), and every
  `announce_period_s` on a fixed grid from boot; a tick that comes late sends one ANNOUNCE,
  never a burst.
- Before `boot()` the module is unpowered: frames are ignored (counted) and `tick()` is a no-op.
  `boot()` again is a power cycle: latched faults, warnings, SYNC phase and seq are reset;
  counters and fault conditions (physical causes) persist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from drivers.codec import (
    CurrentCmd,
    Nmt,
    ProtocolError,
    Sync,
    decode_host_frame,
    encode_announce,
    encode_emcy,
    encode_feedback,
    encode_status,
    wrap_count,
)
from drivers.identity import ModuleIdentity
from drivers.protocol import MAX_NODE_ID, SEQ_MODULO, STATUS_EVERY_SYNCS, FaultFlag, ModuleState, NmtCommand

__all__ = ["WARNING_FLAGS", "FirmwareTwin", "Frame", "ModuleIdentity", "ModulePort", "TwinCounters"]

Frame = tuple[int, bytes]
"""(arbitration_id, data) of an 11-bit data frame, as the codec produces it."""

WARNING_FLAGS = FaultFlag.OVERCURRENT | FaultFlag.STALE_COMMAND
"""Non-latched flags: reported once in the next STATUS, never a state change."""

_ALL_FLAGS = int(sum(FaultFlag))
_TIME_EPS_S = 1e-9  # absorbs float error of simulated time sums (k * dt) at deadlines


class ModulePort(Protocol):
    """What the twin drives: the physics (emulator) or a test double."""

    def read_encoders(self) -> tuple[int, int]:
        """Raw (motor, link) counts latched now (at SYNC); any int, the twin wraps to i32."""
        ...

    def apply_current(self, current_a: float) -> None:
        """The motor current the module applies from now on (already clamped to the limit)."""
        ...

    def set_brake(self, engaged: bool) -> None:
        """Holding brake: engaged whenever the module is not ENABLED."""
        ...

    def measured_current_a(self) -> float:
        """What the module's current sensor reads now (STATUS reports it)."""
        ...


@dataclass(slots=True)
class TwinCounters:
    """Diagnostics of one twin (cumulative across boots); not on the wire."""

    syncs: int = 0
    applied_commands: int = 0
    stale_commands: int = 0
    clamped_commands: int = 0  # applied, but beyond the limit (OVERCURRENT)
    commands_not_enabled: int = 0  # CURRENT_CMD for this node outside ENABLED
    ignored_frames: int = 0  # what reached the firmware but was not for it, malformed or pre-boot
    # (the emulator, like a module's CAN controller, filters out other nodes' CURRENT_CMD first)
    malformed_frames: int = 0  # our identifiers with a bad DLC or undefined value (ProtocolError)
    watchdog_trips: int = 0
    emcy_sent: int = 0
    status_sent: int = 0
    announce_sent: int = 0


class FirmwareTwin:
    """One joint module's firmware, as seen from the bus (see the module docstring)."""

    def __init__(
        self,
        node: int,
        identity: ModuleIdentity,
        port: ModulePort,
        *,
        current_limit_a: float,
        watchdog_s: float = 0.020,
        announce_period_s: float = 1.0,
        status_every: int = STATUS_EVERY_SYNCS,
    ) -> None:
        if not 1 <= node <= MAX_NODE_ID:
            raise ValueError(f"node ID {node} outside 1..{MAX_NODE_ID}")
        for name, value in (
            ("current_limit_a", current_limit_a),
            ("watchdog_s", watchdog_s),
            ("announce_period_s", announce_period_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"node {node}: {name} must be a positive finite number, got {value}")
        if status_every < 1:
            raise ValueError(f"node {node}: status_every must be >= 1, got {status_every}")
        self.node = node
        self.identity = identity
        self.port = port
        self.current_limit_a = float(current_limit_a)
        self.watchdog_s = float(watchdog_s)
        self.announce_period_s = float(announce_period_s)
        self.status_every = status_every

        self.state = ModuleState.BOOT
        self.faults = FaultFlag.NONE  # latched
        self.pending_warnings = FaultFlag.NONE  # OVERCURRENT / STALE_COMMAND since the last STATUS
        self.applied_current_a = 0.0
        self.last_applied_seq = 0
        self.latest_sync_seq: int | None = None
        self.pending: tuple[float, int] | None = None  # (clamped current, seq): applied at the next SYNC
        self.counters = TwinCounters()
        self._conditions = FaultFlag.NONE
        self._syncs_since_boot = 0
        self._watchdog_ref_s = 0.0
        self._next_announce_s = math.inf
        self._encode_announce()  # an identity the wire cannot carry is a configuration error: fail now

    # ------------------------------------------------------------------ public API

    @property
    def watchdog_reference_s(self) -> float:
        """When the watchdog last restarted: the last applied CURRENT_CMD, or ENABLE."""
        return self._watchdog_ref_s

    @property
    def fault_conditions(self) -> FaultFlag:
        """Causes that are still physically present (they block CLEAR_FAULT)."""
        return self._conditions

    @property
    def brake_engaged(self) -> bool:
        return self.state is not ModuleState.ENABLED

    def next_deadline_s(self) -> float:
        """Earliest time at which `tick()` has something to do (watchdog or ANNOUNCE); inf if none."""
        deadline = self._next_announce_s
        if self.state is ModuleState.ENABLED:
            deadline = min(deadline, self._watchdog_ref_s + self.watchdog_s)
        return deadline

    def boot(self, now_s: float) -> list[Frame]:
        """Power on: BOOT → ANNOUNCE → DISABLED (+ STATUS for the state change)."""
        self.state = ModuleState.BOOT
        self.faults = FaultFlag.NONE
        self.pending_warnings = FaultFlag.NONE
        self.last_applied_seq = 0
        self.latest_sync_seq = None
        self._syncs_since_boot = 0
        self._make_safe()
        out = [self._announce()]
        self._next_announce_s = now_s + self.announce_period_s
        self._enter(ModuleState.DISABLED, now_s, out)
        return out

    def handle(self, arbitration_id: int, data: bytes, now_s: float) -> list[Frame]:
        """One received 11-bit data frame → the frames the module sends in reply. Never raises."""
        if self.state is ModuleState.BOOT:
            self.counters.ignored_frames += 1
            return []
        out: list[Frame] = []
        self._check_watchdog(now_s, out)
        try:
            msg = decode_host_frame(arbitration_id, data)
        except ProtocolError:
            self.counters.malformed_frames += 1
            self.counters.ignored_frames += 1
            return out
        if isinstance(msg, Sync):
            self._on_sync(msg.seq, now_s, out)
        elif isinstance(msg, CurrentCmd) and msg.node == self.node:
            self._on_current_cmd(msg)
        elif isinstance(msg, Nmt) and msg.target in (0, self.node):
            self._on_nmt(msg.command, now_s, out)
        else:
            self.counters.ignored_frames += 1
        return out

    def tick(self, now_s: float) -> list[Frame]:
        """Time passes: watchdog and periodic ANNOUNCE. Call at least every ~1 ms of (simulated) time."""
        if self.state is ModuleState.BOOT:
            return []
        out: list[Frame] = []
        self._check_watchdog(now_s, out)
        if now_s >= self._next_announce_s - _TIME_EPS_S:
            out.append(self._announce())
            self._next_announce_s += self.announce_period_s
            if self._next_announce_s <= now_s:  # ticks came late: skip the missed slots, no burst
                self._next_announce_s = now_s + self.announce_period_s
        return out

    def inject_fault(self, flags: FaultFlag, now_s: float) -> list[Frame]:
        """A fault detected by the module's own hardware (emulator fault injection): latch it."""
        if self.state is ModuleState.BOOT:
            raise RuntimeError(f"node {self.node}: inject_fault before boot()")
        if flags & ~_ALL_FLAGS:
            raise ValueError(f"node {self.node}: undefined fault bits 0x{int(flags) & ~_ALL_FLAGS:04X}")
        out: list[Frame] = []
        self._trip(FaultFlag(flags), out)
        return out

    def set_fault_condition(self, flags: FaultFlag, active: bool) -> None:
        """Mark a physical cause as present/gone; while present, CLEAR_FAULT is refused.

        This does not trip a fault by itself (it cannot send the EMCY): call `inject_fault` too.
        """
        if active:
            self._conditions |= flags
        else:
            self._conditions &= ~flags

    # ------------------------------------------------------------------ frame handlers

    def _on_sync(self, seq: int, now_s: float, out: list[Frame]) -> None:
        self.latest_sync_seq = seq
        motor, link = self.port.read_encoders()
        out.append(encode_feedback(self.node, wrap_count(int(motor)), wrap_count(int(link)), seq))
        if self.pending is not None:
            current_a, cmd_seq = self.pending
            self.pending = None
            self.applied_current_a = current_a
            self.port.apply_current(current_a)
            self.last_applied_seq = cmd_seq
            self._watchdog_ref_s = now_s
            self.counters.applied_commands += 1
        self.counters.syncs += 1
        self._syncs_since_boot += 1
        if self._syncs_since_boot % self.status_every == 0:
            out.append(self._status())

    def _on_current_cmd(self, cmd: CurrentCmd) -> None:
        if self.state is not ModuleState.ENABLED:
            self.counters.commands_not_enabled += 1
            return
        latest = self.latest_sync_seq
        if latest is None or cmd.seq not in (latest, (latest - 1) % SEQ_MODULO):
            self.counters.stale_commands += 1
            self.pending_warnings |= FaultFlag.STALE_COMMAND
            return
        limit = self.current_limit_a
        if abs(cmd.current_a) > limit:
            self.counters.clamped_commands += 1
            self.pending_warnings |= FaultFlag.OVERCURRENT
        self.pending = (max(-limit, min(limit, cmd.current_a)), cmd.seq)

    def _on_nmt(self, command: NmtCommand, now_s: float, out: list[Frame]) -> None:
        state = self.state
        if command is NmtCommand.ENABLE:
            if state is ModuleState.FAULT:
                out.append(self._status())  # refused: tell the host why
            elif state is ModuleState.DISABLED:
                self._enter(ModuleState.ENABLED, now_s, out)
        elif command is NmtCommand.DISABLE:
            if state is ModuleState.ENABLED:
                self._enter(ModuleState.DISABLED, now_s, out)
        elif command is NmtCommand.ESTOP:
            self._trip(FaultFlag.ESTOP, out)
        elif command is NmtCommand.CLEAR_FAULT:
            if state is ModuleState.FAULT:
                if self._conditions:
                    out.append(self._status())  # refused: the cause is still there
                else:
                    self.faults = FaultFlag.NONE
                    self._enter(ModuleState.DISABLED, now_s, out)
        elif command is NmtCommand.IDENTIFY:
            out.append(self._announce())

    # ------------------------------------------------------------------ state machine

    def _check_watchdog(self, now_s: float, out: list[Frame]) -> None:
        if (
            self.state is ModuleState.ENABLED
            and now_s - self._watchdog_ref_s >= self.watchdog_s - _TIME_EPS_S
        ):
            self.counters.watchdog_trips += 1
            self._trip(FaultFlag.WATCHDOG, out)

    def _trip(self, flags: FaultFlag, out: list[Frame]) -> None:
        new = flags & ~self.faults
        if not new:
            return
        self.faults |= new
        was = self.state
        if was is not ModuleState.FAULT:
            self._leave(was)
            self.state = ModuleState.FAULT
        out.append(encode_emcy(self.node, self.faults, self.state))
        self.counters.emcy_sent += 1
        if was is not ModuleState.FAULT:
            out.append(self._status())

    def _enter(self, new_state: ModuleState, now_s: float, out: list[Frame]) -> None:
        """Non-fault transition with its side effects and the STATUS it owes the host."""
        self._leave(self.state)
        self.state = new_state
        if new_state is ModuleState.ENABLED:
            self._watchdog_ref_s = now_s
            self.port.set_brake(False)
        out.append(self._status())

    def _leave(self, old_state: ModuleState) -> None:
        if old_state is ModuleState.ENABLED:
            self._make_safe()

    def _make_safe(self) -> None:
        self.pending = None
        self.applied_current_a = 0.0
        self.port.apply_current(0.0)
        self.port.set_brake(True)

    # ------------------------------------------------------------------ frames out

    def _status(self) -> Frame:
        flags = self.faults | self.pending_warnings
        self.pending_warnings = FaultFlag.NONE
        self.counters.status_sent += 1
        measured_a = self.port.measured_current_a()
        return encode_status(self.node, self.state, flags, measured_a, self.last_applied_seq)

    def _announce(self) -> Frame:
        self.counters.announce_sent += 1
        return self._encode_announce()

    def _encode_announce(self) -> Frame:
        ident = self.identity
        return encode_announce(
            self.node,
            self.state,
            ident.gear_ratio,
            ident.motor_counts_per_rev,
            ident.link_bits,
            ident.torque_constant_nm_per_a,
            protocol_version=ident.protocol_version,
        )
