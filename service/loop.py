"""ControlLoop.run_once(): read → estimate → step → safety → write → offer telemetry.

The loop owns the robot's safety state (DISABLED / ENABLED / FAULT). It never
enables on its own, never invents a missing measurement, and hands every cycle
to a telemetry sink whose `offer` must not block.
"""

from __future__ import annotations

import contextlib
import enum
import gc
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.codec import Announce, DeviceFrame, Emcy, Status, fault_names, state_name
from drivers.identity import IdentityMismatch, check_identity
from drivers.joint_bus import CycleReadout, JointBus, identity_of
from drivers.protocol import SEQ_MODULO, FaultFlag, ModuleState, NmtCommand
from service.clock import Clock
from service.controllers.base import Controller
from service.cycle import CycleCore, Plan, TrajectorySource
from service.safety import Cause, Violation
from service.sample import CycleSample, TelemetrySink
from service.stats import CycleStats

REOPEN_BACKOFF_MIN_S = 0.1
REOPEN_BACKOFF_MAX_S = 3.2
# Reports that make a DISABLED robot FAULT too: it must not look ready while a module is latched.
LATCH_WHEN_DISABLED = frozenset({Cause.MODULE_FAULT, Cause.BUS_LOST})


class RobotState(enum.Enum):
    DISABLED = "disabled"
    ENABLED = "enabled"
    FAULT = "fault"


class EventKind(enum.StrEnum):
    FAULT = "fault"
    STATE = "state"
    WARNING = "warning"
    INFO = "info"


@dataclass
class LoopEvent:
    kind: EventKind
    message: str
    fields: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class LoopSettings:
    """The supervisor's knobs, from `[loop]` (service.daemon.loop_settings builds it)."""

    send_error_limit: int = 10  # consecutive refused sends → bus_lost
    feedback_deadline_fraction: float = 0.75  # FEEDBACK is awaited until this fraction of the period
    enable_confirm_cycles: int = 50  # every module must report ENABLED within this many cycles
    # A requested enable waits until the loop has run this many cycles: measured, the first
    # replies of a cold chain took 0.86 ms (> the feedback window) and faulted a fresh enable.
    enable_warmup_cycles: int = 0
    bus_guard: str = "stop"  # another master on the bus: "stop" (ESTOP) | "warn"
    gc_control: bool = False  # real time: GC frozen and kept out of the cycle
    gil_switch_interval_s: float | None = None  # real time: hand the GIL back this fast
    # enabled, a cycle with nothing to control from (no fresh set, no delayed one): leave the next
    # period out, so a chain that fell behind catches up instead of queueing another SYNC
    defer_when_behind: bool = False


# Lockstep with a bus of its own (no in-process pump: `--set loop.clock="lockstep"` against an
# emulator in sync time) waits for FEEDBACK this long of wall time, then the cycle closes with the
# silent modules missing, as a real-time cycle would: three such cycles fault the robot.
LOCKSTEP_FEEDBACK_WAIT_S = 0.5


class EnableRefused(RuntimeError):
    """The robot may not be enabled now (FAULT, or a module that is not the configured one)."""


class ControlLoop:
    """The supervisor around the cycle core: the robot state machine (enable, disable, fault,
    clear), module reports and identity, another master, bus recovery with backoff, timing."""

    def __init__(
        self,
        joint_bus: JointBus,
        core: CycleCore,
        clock: Clock,
        settings: LoopSettings,
        *,
        sink: TelemetrySink | None = None,
        on_event: Callable[[LoopEvent], None] | None = None,
        reopen_bus: Callable[[], can.BusABC] | None = None,
        commands: Callable[[ControlLoop], None] | None = None,
    ) -> None:
        self.bus = joint_bus
        self.core = core
        self.safety = core.safety
        self.clock = clock
        self.settings = settings
        self.sink = sink or TelemetrySink()
        self.n = core.n
        self.period_s = clock.period_s
        self.feedback_window_s = settings.feedback_deadline_fraction * clock.period_s
        self.on_event = on_event
        self.stats = CycleStats()
        self._e_sq = np.zeros(self.n)  # Σ e² over enabled cycles with feedback: tracking RMS at exit
        self._e_max = np.zeros(self.n)
        self.enabled_cycles = 0
        self.state = RobotState.DISABLED
        self.fault_cause = ""
        self.module_state: dict[int, ModuleState | None] = {}  # None: an undefined state
        self.module_faults: dict[int, FaultFlag] = {}
        self.announces: dict[int, Announce] = {}
        self.identity_errors: dict[int, str] = {}  # node → mismatch message; blocks enabling
        self.cycle = 0
        self._enable_requested = False
        self._stop = threading.Event()
        self._commands_sent_s = 0.0  # perf_counter time the last command of this cycle left
        self.commands = commands  # drains remote commands at each cycle boundary
        self.reopen_bus = reopen_bus
        self.bus_trouble = False  # faulted because the bus refused frames: try to reopen it
        self._reopen_backoff_s = REOPEN_BACKOFF_MIN_S
        self._reopen_next_s = 0.0
        self.unconfirmed: set[int] = set()  # nodes told to ENABLE that have not yet reported ENABLED
        self._confirm_by = 0  # cycle by which every node must have reported ENABLED
        # Until this cycle, reports sent before our last DISABLE / ESTOP / CLEAR may still arrive
        # (ENABLED after a disable, FAULT after a clear): not yet a sign of another master.
        self._in_flight_until = 0
        self._guard_warned_cycle = -(10**9)
        self._deferred = False  # the clock leaves the period after this cycle out (clock.defer)
        self._defer_warned_index = -(10**9)

    @property
    def controller(self) -> Controller:
        """The law the core runs; set it only while disabled (the command API checks)."""
        return self.core.controller

    @controller.setter
    def controller(self, law: Controller) -> None:
        self.core.controller = law

    @property
    def trajectory(self) -> TrajectorySource:
        """What the core follows; a new one starts at t = 0 with the next enable."""
        return self.core.trajectory

    @trajectory.setter
    def trajectory(self, source: TrajectorySource) -> None:
        self.core.trajectory = source

    @property
    def t_enabled_s(self) -> float:
        """Controller time since the last enable."""
        return self.core.t_enabled_s

    # -- requests (from the CLI or the command API; applied at a cycle boundary) ------------
    def request_enable(self) -> None:
        """Enable at the next cycle; EnableRefused if the robot is in FAULT or a module is not ours."""
        if self.state is RobotState.FAULT:
            raise EnableRefused(f"in FAULT ({self.fault_cause}): clear it first")
        if self.identity_errors:
            raise EnableRefused("; ".join(self.identity_errors.values()))
        self._enable_requested = True

    def disable(self, reason: str = "requested") -> None:
        self._enable_requested = False
        self._write_zero()
        self.bus.nmt(NmtCommand.DISABLE)
        self._reports_in_flight()
        if self.state is RobotState.ENABLED:
            self._set_state(RobotState.DISABLED, reason)

    def estop(self, reason: str = "estop requested") -> None:
        self._enable_requested = False
        self.bus.nmt(NmtCommand.ESTOP)
        self._write_zero()
        self._reports_in_flight()
        if self.state is not RobotState.FAULT:
            self.fault_cause = reason
        self._set_state(RobotState.FAULT, reason)

    def clear(self) -> None:
        """CLEAR_FAULT to each configured module (also when the robot is not in FAULT: a module may
        have latched one we have not heard of yet, e.g. its watchdog while the bus was gone)."""
        for module in self.bus.modules:  # only our modules: another one's fault is not ours to clear
            self.bus.nmt(NmtCommand.CLEAR_FAULT, module.node)
        self._reports_in_flight()
        if self.state is not RobotState.FAULT:
            return
        self.fault_cause = ""
        self.safety.reset()
        self._set_state(RobotState.DISABLED, "fault cleared")

    def stop(self) -> None:
        self._stop.set()

    def adopt_module_reports(self, reports: Sequence[DeviceFrame]) -> None:
        """Start-up: take the modules' own reports (ANNOUNCE, STATUS) as the robot's truth."""
        violations = self._module_events(reports)
        self._guard()
        latched = [v for v in violations if v.cause in LATCH_WHEN_DISABLED]
        if latched and self.state is RobotState.DISABLED:
            self.fault(latched)

    def _reports_in_flight(self) -> None:
        self._in_flight_until = self.cycle + self.settings.enable_confirm_cycles

    # -- internals ---------------------------------------------------------------------------
    def _emit(self, kind: EventKind, message: str, **fields: object) -> None:
        event = LoopEvent(kind, message, dict(fields))
        self.sink.event(kind, message, **fields)
        if self.on_event is not None:
            self.on_event(event)

    def _set_state(self, state: RobotState, why: str) -> None:
        if state is not self.state:
            old, self.state = self.state, state
            self._emit(EventKind.STATE, f"{old.value} → {state.value}: {why}", old=old.value, new=state.value)
            self.publish_status()

    def publish_status(self) -> None:
        """Tell the sink what a status query should say (on every change; queries cost the loop nothing)."""
        self.sink.status(state=self.state.value, controller=self.controller.name, fault=self.fault_cause)

    def _write_zero(self) -> None:
        self.bus.write_currents(self.core.zero)
        self.core.hold_zero()

    def fault(self, violations: Sequence[Violation]) -> None:
        """Zero current to all, DISABLE on the wire, one fault event per cause."""
        self._enable_requested = False
        self._write_zero()
        self.bus.nmt(NmtCommand.DISABLE)
        self._reports_in_flight()
        # One line per (node, cause): EMCY + STATUS of one fault, or STATUS + ANNOUNCE of one reboot.
        violations = list({(v.node, v.cause): v for v in reversed(violations)}.values())[::-1]
        causes = "; ".join(f"node {v.node}: {v.cause} ({v.detail})" for v in violations)
        if self.state is not RobotState.FAULT:
            self.fault_cause = causes
            for v in violations:
                self._emit(
                    EventKind.FAULT, f"node {v.node}: {v.cause}: {v.detail}", node=v.node, cause=v.cause
                )
            self._set_state(RobotState.FAULT, causes)

    def _module_events(self, events: Sequence[DeviceFrame]) -> list[Violation]:
        """The robot's view of each module from its STATUS / EMCY / ANNOUNCE; violations to act on."""
        out: list[Violation] = []
        enabled = self.state is RobotState.ENABLED
        settled = self.cycle >= self._in_flight_until  # older reports can no longer be in flight
        for ev in events:
            if isinstance(ev, Announce):
                self.announces[ev.node] = ev
                self._check_identity(ev)
            if not isinstance(ev, Status | Emcy | Announce):
                continue
            self.module_state[ev.node] = ev.state
            if not isinstance(ev, Announce):
                self.module_faults[ev.node] = ev.faults
            if ev.state is ModuleState.FAULT or ev.state is None:
                # a state this protocol version does not define is a fault too: the module may not be safe
                if enabled or settled:
                    out.append(Violation(ev.node, Cause.MODULE_FAULT, f"module reports {self._what(ev)}"))
            elif ev.state is ModuleState.ENABLED:
                if enabled:
                    self.unconfirmed.discard(ev.node)
                elif settled:
                    self.bus.other_master.append(
                        f"node {ev.node} reports ENABLED while the robot is {self.state.value}"
                    )
            elif enabled and ev.state is ModuleState.BOOT:
                # a rebooted (or replugged) module announces itself in BOOT
                out.append(Violation(ev.node, Cause.MODULE_RESET, f"module reports {self._what(ev)}"))
            elif enabled and ev.node not in self.unconfirmed and not isinstance(ev, Announce):
                # DISABLED after it had confirmed ENABLED (an ANNOUNCE may have left before our ENABLE)
                out.append(Violation(ev.node, Cause.MODULE_RESET, f"module left ENABLED ({self._what(ev)})"))
        return out

    def _what(self, ev: Status | Emcy | Announce) -> str:
        """A module's report in words, only for a violation: naming the fault bits costs 12 µs a
        report, and every module reports every 10 cycles (it was a third of those cycles' compute)."""
        known = self.module_faults.get(ev.node)  # an ANNOUNCE carries the state, not the faults
        faults = "not yet reported" if known is None else fault_names(known)
        return f"{state_name(ev.state, ev.state_raw)}, faults {faults}"

    def _unconfirmed_enable(self) -> list[Violation]:
        if not self.unconfirmed or self.state is not RobotState.ENABLED or self.cycle < self._confirm_by:
            return []
        ms = self.settings.enable_confirm_cycles * self.period_s * 1e3
        out = []
        for node in sorted(self.unconfirmed):
            last = self.module_state.get(node, ModuleState.BOOT)
            raw = self.announces[node].state_raw if node in self.announces else -1
            seen = state_name(last, raw) if node in self.module_state else "nothing"
            out.append(
                Violation(
                    node, Cause.MODULE_NOT_ENABLED, f"no ENABLED report {ms:g} ms after ENABLE (last: {seen})"
                )
            )
        self.unconfirmed.clear()
        return out

    def _guard(self) -> None:
        """Frames of another master on our bus: stop the robot (ESTOP on the wire), or warn."""
        seen, self.bus.other_master = self.bus.other_master, []
        if not seen:
            return
        more = f" (+{len(seen) - 1} more)" if len(seen) > 1 else ""
        what = f"another master on the bus: {seen[0]}{more}"
        if self.settings.bus_guard == "warn":
            if self.cycle - self._guard_warned_cycle >= round(1.0 / self.period_s):  # once a second
                self._guard_warned_cycle = self.cycle
                self._emit(EventKind.WARNING, what, cause=Cause.OTHER_MASTER)
            return
        if self.state is RobotState.FAULT and self.fault_cause.startswith("another master"):
            self.bus.nmt(NmtCommand.ESTOP)  # it is still at it: keep the modules stopped
            return
        self._emit(EventKind.FAULT, what, node=0, cause=Cause.OTHER_MASTER)
        self.estop(what)

    def _try_reopen(self) -> None:
        """Bus-off or a dead interface: reopen with exponential backoff, then resume DISABLED."""
        now = time.monotonic()
        if self.reopen_bus is None or now < self._reopen_next_s:
            return
        old = self.bus.bus
        # the old bus is already broken; a traffic log around it stays open for the reopened one
        with contextlib.suppress(Exception):
            release = getattr(old, "release_inner", None)
            if release is not None:
                release()
            else:
                old.shutdown()
        try:
            self.bus.replace_bus(self.reopen_bus())
        except Exception as exc:
            self._emit(
                EventKind.WARNING, f"bus reopen failed ({exc}); retry in {self._reopen_backoff_s:.1f} s"
            )
            self._reopen_next_s = now + self._reopen_backoff_s
            self._reopen_backoff_s = min(2 * self._reopen_backoff_s, REOPEN_BACKOFF_MAX_S)
            return
        self.bus_trouble = False
        self._reopen_backoff_s = REOPEN_BACKOFF_MIN_S
        # Our DISABLE may never have reached a module while the bus was gone: say it again, and
        # its ENABLED reports until then are ours, not another master's.
        self._write_zero()
        self.bus.nmt(NmtCommand.DISABLE)
        self._reports_in_flight()
        self.fault_cause = ""
        self.safety.reset()
        self._emit(EventKind.INFO, "bus reopened; robot stays disabled until an explicit enable")
        self._set_state(RobotState.DISABLED, "bus recovered")

    def _check_identity(self, ann: Announce) -> None:
        """Every ANNOUNCE (boot, replug, once a second) is checked against the configuration."""
        spec = next((m for m in self.bus.modules if m.node == ann.node), None)
        if spec is None:
            return
        try:
            check_identity(ann.node, spec.name, identity_of(ann), spec.identity)
        except IdentityMismatch as exc:
            if self.identity_errors.get(ann.node) != str(exc):
                self.identity_errors[ann.node] = str(exc)
                self._emit(EventKind.FAULT, str(exc), node=ann.node, cause="identity")
            return
        if self.identity_errors.pop(ann.node, None) is not None:
            self._emit(
                EventKind.INFO, f"node {ann.node} ({spec.name}): identity matches the configuration again"
            )

    # -- one cycle ---------------------------------------------------------------------------
    def run_once(self) -> CycleSample:
        """One period: wake, SYNC, FEEDBACK, commands; then the remote commands that came meanwhile.

        WHY the remote commands last: the SYNC's cadence is what the modules latch on, and reading
        the command inbox between the wake-up and the SYNC put its spread into every period (the
        period jitter p99 was 1.29-1.40x the wake-ups' alone, 1.07-1.14x after this change:
        docs/realtime.md, fourteenth round). An ESTOP or DISABLE that came meanwhile acts right
        after this cycle's commands, within a period of its arrival as before; an ENABLE at the
        next cycle. The inbox is not read before the first cycle.
        """
        sample = self._cycle()
        if self.commands is not None:
            self.commands(self)
        return sample

    def _cycle(self) -> CycleSample:
        late_s = self.clock.wait()
        left_out_s = self.period_s if self._deferred else 0.0  # the period just left out
        self._deferred = False
        if self.bus_trouble:
            self._try_reopen()
        if self.bus_trouble:  # no bus: serve commands and status, touch nothing else
            return self._busless_cycle()
        if (
            self._enable_requested
            and self.state is RobotState.DISABLED
            and self.cycle >= self.settings.enable_warmup_cycles
        ):
            self._enable_requested = False
            for module in self.bus.modules:  # never node 0: an unconfigured module must stay braked
                self.bus.nmt(NmtCommand.ENABLE, module.node)
            self.unconfirmed = {m.node for m in self.bus.modules}
            self._confirm_by = self.cycle + self.settings.enable_confirm_cycles
            self.core.on_enable()
            approach = self.core.approach
            how = f", blending in over {approach.duration_s:.2f} s" if approach else ""
            self._set_state(RobotState.ENABLED, "enable requested" + how)
        # No drain first: what queued since the last window (late FEEDBACK, STATUS, EMCY) is read
        # by `collect` while the modules answer, by the same rules. WHY: the SYNC's cadence is what
        # the modules latch on; a drain before it put its spread into every period (its jitter p99
        # 84 µs against 53 µs of the wake-ups alone, bench/bench_realtime.py, 2026-12-18).
        self.clock.catch_up()
        start_s = time.perf_counter()
        # FEEDBACK may come until the window closes; what is left of the period is for compute and commands
        window_end_s = self.clock.deadline_s() - self.period_s + self.feedback_window_s
        if window_end_s == math.inf:  # lockstep over a real bus: a silent module must not hang us
            window_end_s = start_s + LOCKSTEP_FEEDBACK_WAIT_S
        self.bus.send_sync(seq=self.clock.index)
        # while the modules answer: nothing here needs their FEEDBACK
        plan = self.core.plan(self.bus.seq, self.state is RobotState.ENABLED)
        readout = self.bus.collect(window_end_s)
        fed_s = time.perf_counter()
        if self.bus.failure is not None:
            return self._bus_lost(self.bus.failure, readout)
        if self.bus.counters.consecutive_send_errors >= self.settings.send_error_limit:
            errors = self.bus.counters.consecutive_send_errors
            return self._bus_lost(f"the bus refused {errors} frames in a row", readout)
        violations = self._module_events(readout.events)
        violations += self._unconfirmed_enable()
        self._guard()
        sample = self._compute(readout, violations, plan)
        done_s = self._commands_sent_s  # the deadline is for the commands, not the telemetry sample
        latency_s = done_s - readout.sync_sent_s
        missed = done_s > self.clock.deadline_s()
        period_s = self.stats.record(
            start_s,
            late_s,
            latency_s,
            missed,
            len(readout.missing_nodes),
            compute_s=done_s - fed_s,
            enabled=sample.enabled,
            left_out_s=left_out_s,
        )
        self._deferred = self.settings.defer_when_behind and self._defer_if_behind(readout)
        sample.period_s, sample.compute_latency_s, sample.deadline_missed = period_s, latency_s, missed
        sample.wake_late_s, sample.compute_s = late_s, done_s - fed_s
        if sample.enabled and not readout.missing_nodes:
            self._e_sq += sample.e_rad * sample.e_rad
            np.maximum(self._e_max, np.abs(sample.e_rad), out=self._e_max)
            self.enabled_cycles += 1
        self.cycle += 1
        self.sink.offer(sample)
        self.bus.after_cycle()  # the traffic log writes now, off the path from FEEDBACK to commands
        return sample

    def _defer_if_behind(self, readout: CycleReadout) -> bool:
        """Enabled, a cycle with no sample at all (neither fresh nor delayed): the next SYNC waits a period
        (once a second an event says so), so a chain that fell behind catches up instead of
        queueing more work, and the replies that come meanwhile are the next cycle's delayed
        sample. A chain steadily a period late keeps its delayed samples and full rate.

        WHY silent nodes too: on a CPU the chain shares, a slowed-down CPU starves the modules'
        process (it runs below the daemon), which goes silent before it is merely late; each new
        SYNC adds to its backlog (`bench/bench_realtime.py --slow-cpu`, docs/realtime.md). The
        cost: for a module that is really gone, the missing rule's 3 cycles span up to 5 periods."""
        if readout.has_sample or self.state is not RobotState.ENABLED or not self.clock.defer():
            return False
        if self.clock.index - self._defer_warned_index >= round(1.0 / self.period_s):  # once a second
            self._defer_warned_index = self.clock.index
            left_out = self.stats.deferred_periods + 1
            self._emit(
                EventKind.WARNING,
                f"no FEEDBACK to control from (nodes {list(readout.missing_nodes)} late or silent): the "
                f"next SYNC waits a period for the chain to catch up ({left_out} periods left out so far)",
            )
        return True

    def _compute(self, readout: CycleReadout, violations: list[Violation], plan: Plan) -> CycleSample:
        """The shared cycle step, then what only the live loop does: fault, write, say so."""
        result = self.core.step(readout, plan, self.state is RobotState.ENABLED, violations)
        if result.violations and self.state is RobotState.ENABLED:
            self.fault(result.violations)
        elif result.violations and self.state is RobotState.DISABLED:
            latched = [v for v in result.violations if v.cause in LATCH_WHEN_DISABLED]
            if latched:  # a module latched in FAULT: the robot is not ready, whatever we last asked
                self.fault(latched)
            for v in result.violations:  # report, do not fault a disabled robot
                if v.cause in (Cause.FEEDBACK_MISSING, Cause.FEEDBACK_LATE):
                    self._emit(EventKind.WARNING, f"node {v.node}: {v.detail}", node=v.node, cause=v.cause)
        enabled = self.state is RobotState.ENABLED
        if enabled:
            self.bus.write_currents(result.current_a)  # a refused send shows as a lost bus at the next cycle
        tau, current = self.core.commit(result, plan, enabled)
        self._commands_sent_s = time.perf_counter()
        return self.core.sample(self.cycle, readout, result.est, plan.ref, tau, current, enabled)

    def _bus_lost(self, why: str, readout: CycleReadout) -> CycleSample:
        """Any failure of the bus is a bus fault: FAULT with cause bus_lost, then reopen with backoff."""
        self.bus_trouble = True
        self._reopen_next_s = time.monotonic() + self._reopen_backoff_s
        if self.state is not RobotState.FAULT:
            self.fault([Violation(0, Cause.BUS_LOST, why)])
        else:  # already FAULT for another cause: still say it
            self._emit(EventKind.WARNING, f"bus lost: {why}", cause=Cause.BUS_LOST)
        return self._busless_cycle(readout)

    def _busless_cycle(self, readout: CycleReadout | None = None) -> CycleSample:
        """A cycle without a bus: the sample says every node is missing and nothing is commanded."""
        nodes = tuple(m.node for m in self.bus.modules)
        if readout is None:
            n = len(nodes)
            readout = CycleReadout(
                self.clock.index % SEQ_MODULO, time.perf_counter(), [None] * n, [None] * n, nodes
            )
        readout.missing_nodes = nodes
        core = self.core
        ref = core.trajectory.sample(core.t_enabled_s)
        enabled = self.state is RobotState.ENABLED
        sample = core.sample(self.cycle, readout, core.last_est, ref, core.zero, core.zero, enabled)
        self.cycle += 1
        self.sink.offer(sample)
        return sample

    # -- running -------------------------------------------------------------------------------
    def run(
        self, duration_s: float | None = None, on_cycle: Callable[[CycleSample], None] | None = None
    ) -> None:
        """Run cycles until stop() or `duration_s` of cycles; GC is kept out of the cycle."""
        n_cycles = None if duration_s is None else round(duration_s / self.period_s)
        was_enabled = gc.isenabled()
        switch_interval_s = sys.getswitchinterval()
        if self.settings.gil_switch_interval_s is not None:
            # WHY: a telemetry thread encoding a batch holds the GIL; the woken loop thread gets it
            # back only at the next forced switch (5 ms by default, five control periods).
            sys.setswitchinterval(self.settings.gil_switch_interval_s)
        if self.settings.gc_control:
            gc.collect()
            gc.freeze()
            gc.disable()
        try:
            self.clock.start()
            while not self._stop.is_set() and (n_cycles is None or self.cycle < n_cycles):
                sample = self.run_once()
                if on_cycle is not None:
                    on_cycle(sample)
                if self.settings.gc_control and self.cycle % 1000 == 0:
                    gc.collect(0)  # young generation only, between cycles
        finally:
            sys.setswitchinterval(switch_interval_s)
            if self.settings.gc_control and was_enabled:
                gc.unfreeze()
                gc.enable()

    def tracking_summary(self) -> dict[str, object]:
        """Tracking RMS and max per joint [deg] over the enabled cycles so far."""
        n = max(self.enabled_cycles, 1)
        return {
            "enabled_s": self.enabled_cycles * self.period_s,
            "tracking_rms_deg": [round(float(x), 5) for x in np.degrees(np.sqrt(self._e_sq / n))],
            "tracking_max_deg": [round(float(x), 5) for x in np.degrees(self._e_max)],
        }

    def shutdown(self) -> None:
        """Zero current and DISABLE on the wire: what SIGINT/SIGTERM does before exit 0."""
        self._write_zero()
        self.bus.nmt(NmtCommand.DISABLE)
        if self.state is RobotState.ENABLED:
            self._set_state(RobotState.DISABLED, "shutdown")
