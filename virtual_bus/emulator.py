"""Firmware twins + the physical arm on one python-can bus: the stand-in for real modules.

Two time sources:
- `sync`: every SYNC advances exactly one control period (after the FEEDBACK reply,
  so a command computed from the samples at t_k acts from t_k+1, like the real bus).
  Deterministic and as fast as the CPU allows.
- `wall`: physics follows the monotonic clock; a frame acts when the bus carried it (its age
  from its timestamp, `FrameAge`), so a stall of this process delays the replies but not the
  commands' effect; time it was held up with nothing on the bus is left out (`HoldUps`, with a
  guard that keeps a silent host's watchdog trip). A reply that leaves late carries its SYNC's
  sequence (protocol v2), so the host counts it as stale instead of taking it for a later
  cycle's sample.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
from can.typechecking import CanFilter

from drivers.identity import ModuleIdentity
from drivers.protocol import (
    CURRENT_CMD_BASE,
    DLC,
    MAX_NODE_ID,
    NMT_ID,
    STATUS_EVERY_SYNCS,
    SYNC_ID,
    FaultFlag,
    ModuleState,
    TimeSource,
)
from virtual_bus.arm import Arm, ArmState
from virtual_bus.device import FirmwareTwin
from virtual_bus.faults import FaultInjector
from virtual_bus.frame_age import FrameAge
from virtual_bus.hold_up import HoldUps

STALL_S = 0.002  # a gap in the wall-time serve loop this long can cost the host its FEEDBACK


@dataclass(frozen=True)
class EmulatedModule:
    node: int
    joint: int  # index of the arm joint this module drives
    identity: ModuleIdentity
    current_limit_a: float


@dataclass(frozen=True, slots=True)
class Transition:
    """A module state change, in simulated time: how the fault tests measure reaction times."""

    t_s: float
    node: int
    old: ModuleState
    new: ModuleState
    faults: FaultFlag
    watchdog_reference_s: float
    current_a: float


@dataclass(slots=True)
class EmulatorStats:
    frames_in: int = 0
    frames_out: int = 0
    syncs: int = 0
    send_errors: int = 0
    stalls: int = 0  # wall time: iterations of the serve loop more than STALL_S apart (this process held up)
    max_gap_s: float = 0.0  # the longest such gap
    dropped_s: float = 0.0  # wall time and hosted: time this process was held up, left out (HoldUps)
    takeovers: int = 0  # wall time: the understudy served (the lead silent a whole look, frames waiting)
    understudy_served: int = 0  # the iterations it served then


class _JointPort:
    """What one twin drives: its joint of the shared arm.

    Bumpless enable: the twin releases the brake on ENABLE, but the module keeps it
    closed until the first current setpoint arrives, as HD joint modules do; otherwise
    the spring-loaded rotor is kicked for the cycle or two before the first command.
    """

    __slots__ = ("_emu", "_joint", "_node", "_release_pending")

    def __init__(self, emu: Emulator, joint: int, node: int) -> None:
        self._emu, self._joint, self._node = emu, joint, node
        self._release_pending = False

    def read_encoders(self) -> tuple[int, int]:
        motor, link = self._emu.latched_counts()
        return self._emu.faults.encoders(self._node, motor[self._joint], link[self._joint], self._emu.now_s)

    def apply_current(self, current_a: float) -> None:
        self._emu.currents_a[self._joint] = current_a
        if self._release_pending and current_a != 0.0:
            self._release_pending = False
            self._set(False)

    def measured_current_a(self) -> float:
        return self._emu.arm.measured_current_a(self._joint)

    def set_brake(self, engaged: bool) -> None:
        if engaged:
            self._release_pending = False
            self._set(True)
        else:
            self._release_pending = True

    def _set(self, engaged: bool) -> None:
        self._emu.brakes[self._joint] = engaged
        self._emu.arm.set_brakes(self._emu.brakes)


@dataclass
class Emulator:
    bus: can.BusABC
    arm: Arm
    modules: Sequence[EmulatedModule]
    period_s: float
    time_source: TimeSource = TimeSource.SYNC
    watchdog_s: float = 0.020
    status_every: int = STATUS_EVERY_SYNCS  # each twin's STATUS cadence, in SYNCs
    record_frames: bool = False
    stats: EmulatorStats = field(default_factory=EmulatorStats)
    frame_log: list[tuple[float, str, int, bytes]] = field(default_factory=list)
    faults: FaultInjector = field(default_factory=FaultInjector)
    transitions: list[Transition] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.arm.n_joints
        self.currents_a = [0.0] * n
        self.brakes = [True] * n
        self._latched: tuple[list[int], list[int]] | None = None
        self._outbox: list[tuple[int, bytes]] = []
        self._delayed: list[tuple[float, int, bytes]] = []  # (release time, id, data): delay_feedback
        self.twins = [
            FirmwareTwin(
                m.node,
                m.identity,
                _JointPort(self, m.joint, m.node),
                current_limit_a=m.current_limit_a,
                watchdog_s=self.watchdog_s,
                status_every=self.status_every,
            )
            for m in self.modules
        ]
        self._states = [t.state for t in self.twins]
        self._frame_age = FrameAge()
        self.hold_ups = HoldUps(self.watchdog_s)

    def accepted_ids(self) -> frozenset[int]:
        """The 11-bit IDs these modules' CAN controllers let through: NMT, SYNC, each one's CURRENT_CMD."""
        return frozenset([NMT_ID, SYNC_ID, *(CURRENT_CMD_BASE + m.node for m in self.modules)])

    def acceptance_filters(self) -> list[CanFilter]:
        """`accepted_ids` for `bus.set_filters`: as on hardware, a frame for nobody here never reaches
        the firmware (with `mrm_socketcand` it is not even parsed; a storm of foreign frames costs
        next to nothing)."""
        return [CanFilter(can_id=i, can_mask=0x7FF, extended=False) for i in sorted(self.accepted_ids())]

    def bus_time_s(self, msg: can.Message) -> float | None:
        """When the bus carried `msg`, on the monotonic clock (None: the interface gave no time)."""
        now = time.monotonic()
        age = self._frame_age.age_s(msg.timestamp, now)
        return None if age is None else now - age

    def _note_transitions(self) -> None:
        for i, twin in enumerate(self.twins):
            if twin.state is not self._states[i]:
                self.transitions.append(
                    Transition(
                        self.now_s,
                        twin.node,
                        self._states[i],
                        twin.state,
                        twin.faults,
                        twin.watchdog_reference_s,
                        self.currents_a[self.modules[i].joint],
                    )
                )
                self._states[i] = twin.state

    # -- time --------------------------------------------------------------------------------
    @property
    def now_s(self) -> float:
        return self.arm.t_s

    def latched_counts(self) -> tuple[list[int], list[int]]:
        if self._latched is None:
            self._latched = self.arm.encoder_counts()
        return self._latched

    def _advance(self, duration_s: float) -> None:
        self.arm.advance(self.currents_a, duration_s)
        self._latched = None
        now = self.arm.t_s
        if self._delayed:
            self._release_delayed(now)
        for twin in self.twins:
            self._module_faults(twin, now)
            self._send_all(twin.tick(now), twin.node)
        self._flush()
        self._note_transitions()

    # -- wire --------------------------------------------------------------------------------
    def _module_faults(self, twin: FirmwareTwin, now: float) -> None:
        """Conditions the module's firmware detects itself, and power cycles after an unplug."""
        if not self.faults.faults:
            return
        if self.faults.replugged(twin.node, now):
            wrong = self.faults.identity_gear_ratio(twin.node, now)
            if wrong is not None:  # someone plugged in a different module
                twin.identity = dataclasses.replace(twin.identity, gear_ratio=wrong)
            self._send_all(twin.boot(now), twin.node)
        flags = self.faults.flags(twin.node, now)
        active = twin.fault_conditions
        for flag in (FaultFlag.OVERTEMPERATURE,):
            if flags & flag and not active & flag:
                twin.set_fault_condition(flag, True)
                self._send_all(twin.inject_fault(flag, now), twin.node)
            elif active & flag and not flags & flag:
                twin.set_fault_condition(flag, False)

    def _release_delayed(self, now: float) -> None:
        due = [f for f in self._delayed if f[0] <= now]
        self._delayed = [f for f in self._delayed if f[0] > now]
        for _, arbitration_id, data in due:
            self._send_frame(arbitration_id, data)

    def _send_all(self, frames: Sequence[tuple[int, bytes]], node: int | None = None) -> None:
        now = self.arm.t_s
        for arbitration_id, data in frames:
            if node is not None and self.faults.faults:
                if not self.faults.passes(node, arbitration_id, now):
                    continue
                if (delay := self.faults.delay_s(node, arbitration_id, now)) > 0.0:
                    self._delayed.append((now + delay, arbitration_id, data))
                    continue
            self._send_frame(arbitration_id, data)

    def _send_frame(self, arbitration_id: int, data: bytes) -> None:
        if self.record_frames:
            self.frame_log.append((self.arm.t_s, "tx", arbitration_id, data))
        self._outbox.append((arbitration_id, data))

    def _flush(self) -> None:
        """Send what the modules said in reply to one frame or one tick: in one write where the bus
        can (every module answers the same SYNC, as on a real bus within microseconds)."""
        if not self._outbox:
            return
        frames, self._outbox = self._outbox, []
        send_frames = getattr(self.bus, "send_frames", None)
        try:
            if send_frames is not None:
                send_frames(frames)
            else:
                for arbitration_id, data in frames:
                    self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
            self.stats.frames_out += len(frames)
        except (can.CanError, OSError):  # a dead bus must not kill the emulated modules
            self.stats.send_errors += len(frames)

    def boot(self) -> None:
        for twin in self.twins:
            self._send_all(twin.boot(self.now_s), twin.node)
        self._flush()

    def handle(self, msg: can.Message) -> None:
        """Act on one frame now (in wall time `run` first brings the physics to its bus time)."""
        self.stats.frames_in += 1
        data = bytes(msg.data)
        if self.record_frames:
            self.frame_log.append((self.arm.t_s, "rx", msg.arbitration_id, data))
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        now = self.now_s
        if self.time_source is TimeSource.SYNC:
            self._latched = None
        # The modules' CAN controllers filter by ID, as on hardware: another node's CURRENT_CMD
        # never reaches a module's firmware (half the twin calls of a cycle, bench/bench_sim.py).
        cmd_node = msg.arbitration_id - CURRENT_CMD_BASE
        addressed = cmd_node if 1 <= cmd_node <= MAX_NODE_ID else None
        for twin in self.twins:
            if addressed is not None and twin.node != addressed:
                continue
            if self.faults.faults and self.faults.unplugged(twin.node, now):
                continue  # an unplugged module hears nothing
            frames = twin.handle(msg.arbitration_id, data, now)
            self._send_all(frames, twin.node)
        self._flush()
        self._note_transitions()
        if self.time_source is TimeSource.SYNC and msg.arbitration_id == SYNC_ID and len(data) == DLC["SYNC"]:
            self.stats.syncs += 1
            self._advance(self.period_s)

    def poll(self) -> int:
        """Handle every frame already queued (non-blocking). Lockstep co-simulation calls this."""
        n = 0
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self.handle(msg)
            n += 1
        return n

    # -- foreground runs -----------------------------------------------------------------------
    def run(
        self,
        stop: threading.Event,
        on_second: Callable[[Emulator], None] | None = None,
        reopen: Callable[[], can.BusABC | None] | None = None,
        on_bus: Callable[[str], None] | None = None,
        understudy_cpus: set[int] | None = None,
    ) -> None:
        """Serve until `stop` is set; `sync` blocks on frames, `wall` follows the monotonic clock.

        In wall time with `reopen` (a new bus, or None when it cannot be opened yet), a lost bus
        does not stop the modules: physics and firmware run on, as on hardware whose cable was
        pulled (an ENABLED module's watchdog trips after 20 ms), their frames are counted as send
        errors, and the bus is reopened with backoff 0.1 … 3.2 s; `on_bus` hears "lost: why"/"back".
        With `understudy_cpus` a second thread there serves while this one is held up
        (`virtual_bus.wall_serve`).
        """
        if self.time_source is TimeSource.WALL:
            from virtual_bus.wall_serve import WallServe  # it needs this module's STALL_S and is_sync

            WallServe(self, stop, on_second, reopen, on_bus).run(understudy_cpus)
            return
        next_report = time.monotonic() + 1.0
        while not stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                self.handle(msg)
            if on_second is not None and time.monotonic() >= next_report:
                next_report += 1.0
                on_second(self)

    def catch_up(self, lag_s: float) -> None:
        """Advance the physics by the whole steps it is `lag_s` behind the wall clock.

        A period at most per call into the physics: the twins tick (and their watchdogs run) at
        least once per period, as in lockstep, and a late process catches up at a quarter of the
        calls it took step by step.
        """
        step_s = self.arm.step_s
        steps = int(lag_s / step_s)
        per_period = max(1, round(self.period_s / step_s))
        while steps > 0:
            chunk = min(steps, per_period)
            self._advance(chunk * step_s)
            steps -= chunk

    def look_ahead(self) -> None:
        """Compute the coming period's physics now, right after answering its SYNC.

        WHY: under synchronous actuation (protocol v2) the currents are fixed from one SYNC to the
        next, so the whole period's motion is known the moment a SYNC is answered. Doing it now,
        not step by step as the wall clock passes, means the next SYNC is answered at once from
        the state already computed, and this process wakes once per period instead of once per
        physics step (the serve loop's CPU fell by more than half). If no SYNC comes, the loop
        goes on stepping in wall time from the end of this period. An NMT frame (DISABLE, ESTOP)
        arriving mid-period acts from the end of the period already computed: at most one
        period late. The twins tick once, at the period's end, as in lockstep (their watchdog and
        ANNOUNCE need a tick per period, not per physics step): one call into the physics per period.
        """
        self._advance(self.period_s)

    def truth(self) -> ArmState:
        """True arm state: for tests and the dashboard only, never on the wire."""
        return self.arm.truth()


def is_sync(msg: can.Message) -> bool:
    return msg.arbitration_id == SYNC_ID and not msg.is_extended_id and len(msg.data) == DLC["SYNC"]
