"""The protocol as an executable suite: one check per clause of docs/protocol.md, run against
whatever answers on a python-can bus (real firmware or the emulator).

WHY: firmware written from the protocol page alone is where a host's assumptions break (an
independent firmware once did). Before a module drives an arm, `mrm-hil check-module` shows
which clauses it keeps, each with the figure it measured. Without `allow_motion` nothing is
ever enabled; with it the module is enabled with tiny currents, and it is always left
DISABLED, whatever happens (an exception or Ctrl-C included).

Time is counted in SYNC periods, as a module counts it: paced, the prober sends one SYNC per
period of wall time (a real module); unpaced, the next SYNC goes as soon as the module has
answered the last one (an emulator in `sync` time, where a module's clock is the SYNCs).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from enum import StrEnum

import can

from drivers.codec import (
    Announce,
    DeviceFrame,
    Emcy,
    Feedback,
    ProtocolError,
    Status,
    decode_device_frame,
    encode_current_cmd,
    encode_nmt,
    encode_sync,
)
from drivers.identity import ModuleIdentity
from drivers.protocol import (
    ANNOUNCE_BASE,
    CURRENT_CMD_BASE,
    MAX_NODE_ID,
    NMT_ID,
    PROTOCOL_VERSION,
    SEQ_MODULO,
    SYNC_ID,
    WATCHDOG_S,
    FaultFlag,
    ModuleState,
    NmtCommand,
)

TINY_FRACTION = 0.02  # motion checks command at most this fraction of the module's current limit
WATCHDOG_TOLERANCE_PERIODS = 2  # a module checks it once per period; one more for the frame order
ANNOUNCE_PERIOD_S = 1.0
ANNOUNCE_TOLERANCE = 0.05
REPLY_TIMEOUT_S = 0.05  # unpaced: a SYNC not answered by then is unanswered
MAX_REPLY_PERIODS = 1  # a reply may land in the next period (bus, hub latency), not later


class Verdict(StrEnum):
    PASS = "PASS"
    FAIL = "FAIL"
    SKIP = "SKIP"


@dataclass(frozen=True)
class CheckResult:
    name: str  # the clause of docs/protocol.md
    verdict: Verdict
    measured: str  # the figure behind the verdict, or why it was skipped
    motion: bool = False

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class CheckFailed(Exception):
    """A clause the module does not keep; the message is the measured figure."""


class Prober:
    """The host side, for one node: SYNCs on the module's clock, its frames back, decoded."""

    def __init__(self, bus: can.BusABC, node: int, *, period_s: float = 1e-3, paced: bool = True) -> None:
        self.bus, self.node, self.period_s, self.paced = bus, node, period_s, paced
        self.seq = 0
        self.periods = 0  # SYNC periods since the prober started
        self.undecodable = 0  # frames from the node's identifiers that the codec refused
        self._next_s = time.monotonic()

    def send(self, frame: tuple[int, bytes]) -> None:
        self.send_raw(*frame)

    def send_raw(self, arbitration_id: int, data: bytes, *, extended: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended))

    def nmt(self, command: NmtCommand, target: int | None = None) -> None:
        self.send(encode_nmt(command, self.node if target is None else target))

    def command(self, current_a: float, seq: int | None = None) -> None:
        self.send(encode_current_cmd(self.node, current_a, self.seq if seq is None else seq))

    def sync(self, seq: int | None = None) -> list[DeviceFrame]:
        """One period: SYNC(seq, default the next), then the node's frames until the period ends
        (paced) or its FEEDBACK for this SYNC came (unpaced)."""
        self.seq = (self.seq + 1) % SEQ_MODULO if seq is None else seq % SEQ_MODULO
        if self.paced:
            self._next_s = max(self._next_s + self.period_s, time.monotonic())
            _sleep_until(self._next_s - self.period_s)
        self.send(encode_sync(self.seq))
        self.periods += 1
        got: list[DeviceFrame] = []
        end_s = self._next_s if self.paced else time.monotonic() + REPLY_TIMEOUT_S
        while (left := end_s - time.monotonic()) > 0:
            frame = self._recv(left)
            if frame is None:
                continue
            got.append(frame)
            if not self.paced and isinstance(frame, Feedback) and frame.seq == self.seq:
                got += self.drain()
                break
        return got

    def syncs(self, n: int) -> list[tuple[int, DeviceFrame]]:
        """`n` periods; (period number, frame) for every frame of the node."""
        return [(self.periods, f) for _ in range(n) for f in self.sync()]

    def settle(self, limit_s: float = 2.0) -> bool:
        """SYNCs until 5 in a row are answered in their own period (a hub may hold a new client's
        frames for its join grace); False if the node never answers."""
        in_row = 0
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            answered = any(isinstance(f, Feedback) and f.seq == self.seq for f in self.sync())
            in_row = in_row + 1 if answered else 0
            if in_row == 5:
                self.drain()
                return True
        return False

    def free_node(self) -> int:
        """A node ID no module on the bus answers to (IDENTIFY to all, ANNOUNCEs for 20 periods):
        the targeting checks address it, so they never touch another module."""
        self.nmt(NmtCommand.IDENTIFY, 0)
        taken = {self.node}
        end_s = time.monotonic() + 20 * max(self.period_s, 1e-3)
        while (left := end_s - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None and not msg.is_extended_id and msg.arbitration_id & ~0x7F == ANNOUNCE_BASE:
                taken.add(msg.arbitration_id & 0x7F)
        return next(n for n in range(MAX_NODE_ID, 0, -1) if n not in taken)

    def drain(self) -> list[DeviceFrame]:
        out = []
        while (frame := self._recv(0.0)) is not None:
            out.append(frame)
        return out

    def _recv(self, timeout_s: float) -> DeviceFrame | None:
        msg = self.bus.recv(timeout=timeout_s)
        if msg is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return None
        try:
            frame = decode_device_frame(msg.arbitration_id, bytes(msg.data))
        except ProtocolError:
            if msg.arbitration_id & 0x7F == self.node:
                self.undecodable += 1
            return None
        return frame if frame is not None and frame.node == self.node else None


def _sleep_until(t_s: float) -> None:
    if (dt := t_s - time.monotonic()) > 0:
        time.sleep(dt)


def _last_status(p: Prober, frames: list[DeviceFrame], periods: int = 12) -> Status:
    """The newest STATUS in `frames`, else within `periods` more SYNCs (it comes every 10th)."""
    found = [f for f in frames if isinstance(f, Status)]
    for _ in range(periods):
        if found:
            break
        found = [f for f in p.sync() if isinstance(f, Status)]
    if not found:
        raise CheckFailed(f"no STATUS within {periods} SYNCs")
    return found[-1]


def _await_status(p: Prober, want: Callable[[Status], bool], periods: int = 5) -> tuple[bool, Status | None]:
    """SYNCs until a STATUS `want`s (True) or `periods` passed (False, the last STATUS seen): a
    report already on its way when the host acted may still arrive first."""
    last = None
    for _ in range(periods):
        for f in p.sync():
            if isinstance(f, Status):
                last = f
                if want(f):
                    return True, f
    return False, last


def _state(p: Prober) -> Status:
    return _last_status(p, [])


# -- checks that cannot move the joint ------------------------------------------------------
def check_identify(p: Prober, other: int) -> str:
    """Boot/ANNOUNCE: IDENTIFY to the node, or to all, is answered with ANNOUNCE; to another node, not."""
    got = []
    for target in (p.node, 0):
        p.nmt(NmtCommand.IDENTIFY, target)
        frames = p.syncs(3)
        ann = [f for _, f in frames if isinstance(f, Announce)]
        if not ann:
            raise CheckFailed(f"no ANNOUNCE within 3 periods of IDENTIFY to {target}")
        got.append(ann[0])
    # so no periodic one falls into the next window (if none come, none can: that is its own check)
    with contextlib.suppress(CheckFailed):
        _wait_periodic_announce(p)
    p.nmt(NmtCommand.IDENTIFY, other)
    stray = [f for _, f in p.syncs(round(0.3 / p.period_s)) if isinstance(f, Announce)]
    if stray:
        raise CheckFailed(f"answered IDENTIFY to node {other} (ANNOUNCE within 0.3 s)")
    return f"ANNOUNCE for IDENTIFY to {p.node} and to 0; none for node {other}"


def check_protocol_version(p: Prober, expected: ModuleIdentity | None) -> str:
    """ANNOUNCE: protocol version 2, and (configured) the identity the config expects."""
    p.nmt(NmtCommand.IDENTIFY)
    ann = [f for _, f in p.syncs(3) if isinstance(f, Announce)]
    if not ann:
        raise CheckFailed("no ANNOUNCE")
    a = ann[0]
    if a.protocol_version != PROTOCOL_VERSION:
        raise CheckFailed(f"protocol version {a.protocol_version}, expected {PROTOCOL_VERSION}")
    seen = ModuleIdentity(a.gear_ratio, a.motor_counts_per_rev, a.link_bits, a.torque_constant_nm_per_a)
    if expected is not None and seen != expected:
        raise CheckFailed(f"identity {seen} differs from the configuration's {expected}")
    counts = f"{a.motor_counts_per_rev} counts/rev, {a.link_bits} link bits"
    return f"v{a.protocol_version}, gear {a.gear_ratio:g}, {counts}"


def _wait_periodic_announce(p: Prober, limit_s: float = 1.5) -> int:
    for _ in range(round(limit_s / p.period_s)):
        if any(isinstance(f, Announce) for f in p.sync()):
            return p.periods
    raise CheckFailed(f"no periodic ANNOUNCE within {limit_s:g} s")


def check_announce_period(p: Prober) -> str:
    """ANNOUNCE once per second (± 5 %)."""
    first = _wait_periodic_announce(p)
    second = _wait_periodic_announce(p)
    period_s = (second - first) * p.period_s
    if abs(period_s - ANNOUNCE_PERIOD_S) > ANNOUNCE_TOLERANCE * ANNOUNCE_PERIOD_S:
        raise CheckFailed(f"ANNOUNCE every {period_s:.3f} s")
    return f"every {period_s:.3f} s"


def check_feedback_seq(p: Prober) -> str:
    """Cycle 2: every SYNC is answered with FEEDBACK carrying its seq (skips included); a reply
    that comes a period late still names its own SYNC."""
    n = 100
    sent: dict[int, int] = {}  # seq → period it was sent in
    late = 0
    seen: set[int] = set()
    foreign: list[int] = []
    for k in range(n + 3):  # three more periods for late replies
        seq = (p.seq + (3 if k == n // 2 else 1)) % SEQ_MODULO  # the host skipped two periods once
        frames = p.sync(seq)
        sent[seq] = p.periods
        for f in frames:
            if not isinstance(f, Feedback):
                continue
            if f.seq in sent and f.seq not in seen:
                seen.add(f.seq)
                late = max(late, p.periods - sent[f.seq])
            elif f.seq not in sent:
                foreign.append(f.seq)
    answered = len(seen & set(list(sent)[:n]))
    if answered < n or foreign or late > MAX_REPLY_PERIODS:
        unsent = f"FEEDBACK for unsent seqs {foreign[:3]}"
        got = f"{answered}/{n} SYNCs answered with their seq, latest {late} period(s) late"
        raise CheckFailed(f"{got}; {unsent}")
    return f"{n}/{n} answered with their seq (one skip of 3), latest {late} period(s) after its SYNC"


def check_status_cadence(p: Prober) -> str:
    """Cycle 5: STATUS every 10th SYNC, state and reserved bits as defined."""
    frames = p.syncs(200)
    status = [f for _, f in frames if isinstance(f, Status)]
    if not 19 <= len(status) <= 21:
        raise CheckFailed(f"{len(status)} STATUS in 200 SYNCs, expected 20")
    bad = [s for s in status if s.state is None or int(s.faults) >> 8]
    if bad:
        raise CheckFailed(f"STATUS with an undefined state or reserved fault bits: {bad[0]}")
    return f"{len(status)} STATUS in 200 SYNCs"


def check_disabled_ignores_commands(p: Prober, tiny_a: float) -> str:
    """Module behaviour: outside ENABLED a CURRENT_CMD is ignored."""
    before = _state(p)
    if before.state is not ModuleState.DISABLED:
        raise CheckFailed(f"module is {before.state!r}, not DISABLED, before the check")
    for _ in range(30):
        frames = p.sync()
        p.command(tiny_a)
    after = _last_status(p, frames)
    if after.state is not ModuleState.DISABLED or after.seq != before.seq:
        raise CheckFailed(
            f"after 30 commands: state {after.state!r}, last applied seq {after.seq} (was {before.seq})"
        )
    return f"30 commands of {tiny_a:.3f} A: still DISABLED, last applied seq {after.seq}"


def check_garbage_ignored(p: Prober, other: int) -> str:
    """Unknown IDs, wrong DLC, NMT for other nodes, undefined NMT commands: ignored, never a crash."""
    cmd_id = CURRENT_CMD_BASE + p.node
    junk = [
        (cmd_id, b"\x01\x02"),  # CURRENT_CMD, DLC 2
        (cmd_id, b"\x01\x02\x03\x04\x05\x06"),  # DLC 6
        (SYNC_ID, b"\x01"),  # SYNC, DLC 1
        (NMT_ID, bytes([NmtCommand.ENABLE])),  # NMT, DLC 1
        (NMT_ID, bytes([NmtCommand.ENABLE, other])),  # ENABLE for another node
        (NMT_ID, bytes([0x7F, p.node])),  # an undefined NMT command
        (0x7FF, b"\xff" * 8),  # an identifier of no protocol
    ]
    for arbitration_id, data in junk:
        p.send_raw(arbitration_id, data)
    p.send_raw(0x1ABCDE00 | p.node, bytes([NmtCommand.ENABLE, p.node]), extended=True)
    frames = p.syncs(20)
    answered = sum(isinstance(f, Feedback) for _, f in frames)
    st = _last_status(p, [f for _, f in frames])
    if answered < 20 or st.state is not ModuleState.DISABLED:
        raise CheckFailed(
            f"after {len(junk) + 1} foreign frames: {answered}/20 SYNCs answered, state {st.state!r}"
        )
    return f"{len(junk) + 1} foreign frames: still DISABLED, 20/20 SYNCs answered"


# -- checks that move the joint (tiny currents) ----------------------------------------------
def _enable(p: Prober) -> Status:
    p.nmt(NmtCommand.ENABLE)
    for _ in range(5):
        st = [f for f in p.sync() if isinstance(f, Status)]
        if st and st[-1].state is ModuleState.ENABLED:
            return st[-1]
    raise CheckFailed("no STATUS ENABLED within 5 periods of ENABLE")


def _disable(p: Prober) -> None:
    p.nmt(NmtCommand.DISABLE)
    p.syncs(2)


def _clear(p: Prober) -> None:
    p.nmt(NmtCommand.CLEAR_FAULT)
    p.syncs(2)


@contextlib.contextmanager
def _enabled(p: Prober, *, clear_after: bool = False) -> Iterator[Status]:
    """The module ENABLED for a motion check, DISABLED again however the check ends (cleared
    first when the check latches a fault on purpose)."""
    try:
        yield _enable(p)
    finally:
        if clear_after:
            _clear(p)
        _disable(p)


def check_enable(p: Prober) -> str:
    """ENABLE: DISABLED → ENABLED, STATUS at once on the change."""
    t0 = p.periods
    with _enabled(p):
        n = p.periods - t0
    return f"ENABLED reported {n} period(s) after ENABLE"


def _applied_seq_after(p: Prober, periods: int = 12) -> int:
    return _last_status(p, [], periods).seq


def check_command_at_next_sync(p: Prober, tiny_a: float) -> str:
    """Cycle 4: an accepted command is applied at the next SYNC (STATUS names its seq)."""
    with _enabled(p):
        p.sync()
        seq = p.seq
        p.command(tiny_a)
        applied = _applied_seq_after(p)
        if applied != seq:
            raise CheckFailed(f"commanded with seq {seq}; STATUS says last applied {applied}")
        return f"{tiny_a:.3f} A with seq {seq}: applied (STATUS seq {applied})"


def check_stale_command(p: Prober, tiny_a: float) -> str:
    """Cycle 4: a command whose seq is neither the latest SYNC's nor the one before is ignored,
    STALE_COMMAND in the next STATUS."""
    with _enabled(p):
        p.sync()
        p.command(tiny_a)
        good = _applied_seq_after(p)
        p.command(tiny_a, seq=(p.seq - 3) % SEQ_MODULO)
        ok, st = _await_status(p, lambda s: bool(s.faults & FaultFlag.STALE_COMMAND), 12)
        if not ok or st is None or st.seq != good:
            raise CheckFailed(f"seq 3 behind: within 12 periods {st} (applied seq was {good})")
        return f"seq 3 behind: ignored, STALE_COMMAND flagged, applied seq stays {good}"


def check_one_cycle_slack(p: Prober, tiny_a: float) -> str:
    """Cycle 4: a command for the SYNC before the latest is still accepted (one cycle of slack)."""
    with _enabled(p):
        p.sync()
        late = p.seq
        p.sync()
        p.command(tiny_a, seq=late)
        applied = _applied_seq_after(p)
        if applied != late:
            raise CheckFailed(
                f"command for seq {late} after SYNC {(late + 1) % SEQ_MODULO}: applied {applied}"
            )
        return f"seq {late} one SYNC late: applied"


def check_seq_wrap(p: Prober, tiny_a: float) -> str:
    """Cycle 1: the sequence wraps at 65536 (a command for 65535 after SYNC 0 is one cycle late)."""
    with _enabled(p):
        p.sync(SEQ_MODULO - 2)
        p.command(tiny_a)
        p.sync(SEQ_MODULO - 1)
        p.sync(0)
        p.command(tiny_a, seq=SEQ_MODULO - 1)
        applied = _applied_seq_after(p)
        if applied != SEQ_MODULO - 1:
            raise CheckFailed(f"command for 65535 after SYNC 0: STATUS says last applied {applied}")
        return "65534 → 65535 → 0: a command for 65535 after SYNC 0 applied"


def check_current_limit(p: Prober, limit_a: float) -> str:
    """Current limit: a command beyond it is clamped and flagged OVERCURRENT, not a fault (one
    period only)."""
    with _enabled(p):
        p.sync()
        p.command(min(limit_a * 1.2, 3.2))
        p.sync()
        p.command(0.0)  # the clamped current acts for one period
        ok, st = _await_status(p, lambda s: bool(s.faults & FaultFlag.OVERCURRENT), 12)
        if not ok or st is None or st.state is not ModuleState.ENABLED:
            raise CheckFailed(f"{limit_a * 1.2:.3f} A: within 12 periods {st}")
        return f"{limit_a * 1.2:.3f} A for one period: OVERCURRENT, still ENABLED"


def check_watchdog(p: Prober, tiny_a: float) -> str:
    """Watchdog: in ENABLED, 20 ms without an applied command → FAULT with WATCHDOG (EMCY)."""
    with _enabled(p, clear_after=True):
        p.sync()
        p.command(tiny_a)
        p.sync()  # applied at this SYNC: the watchdog counts from here
        last = p.periods
        limit = round(WATCHDOG_S / p.period_s) + 10
        for _ in range(limit):
            emcy = [f for f in p.sync() if isinstance(f, Emcy) and f.faults & FaultFlag.WATCHDOG]
            if emcy:
                ms = (p.periods - last) * p.period_s * 1e3
                tol = WATCHDOG_TOLERANCE_PERIODS * p.period_s * 1e3
                if abs(ms - WATCHDOG_S * 1e3) > tol:
                    raise CheckFailed(
                        f"WATCHDOG after {ms:.0f} ms, expected {WATCHDOG_S * 1e3:.0f} ± {tol:.0f} ms"
                    )
                return f"EMCY WATCHDOG {ms:.0f} ms after the last applied command (± {tol:.0f} ms)"
        raise CheckFailed(f"no WATCHDOG EMCY within {limit} ms without a command")


def check_estop_latch(p: Prober) -> str:
    """ESTOP: → FAULT with ESTOP, latched: ENABLE refused until CLEAR_FAULT, then DISABLED."""
    with _enabled(p, clear_after=True):
        p.nmt(NmtCommand.ESTOP)
        ok, st = _await_status(p, lambda s: s.state is ModuleState.FAULT and bool(s.faults & FaultFlag.ESTOP))
        if not ok:
            raise CheckFailed(f"5 periods after ESTOP: {st}")
        p.nmt(NmtCommand.ENABLE)
        enabled, st = _await_status(p, lambda s: s.state is not ModuleState.FAULT)
        if enabled:
            raise CheckFailed(f"ENABLE while latched: {st}")
        p.nmt(NmtCommand.CLEAR_FAULT)
        ok, st = _await_status(p, lambda s: s.state is ModuleState.DISABLED)
        if not ok:
            raise CheckFailed(f"5 periods after CLEAR_FAULT: {st}")
        return "ESTOP → FAULT(ESTOP); ENABLE refused; CLEAR_FAULT → DISABLED"


# -- the suite --------------------------------------------------------------------------------
@dataclass
class Suite:
    """Which checks run, against which node, with which limits."""

    node: int
    current_limit_a: float
    expected: ModuleIdentity | None = None
    allow_motion: bool = False
    other_node: int = 0  # a node ID nobody answers to, for the targeting checks (0: pick one)
    results: list[CheckResult] = field(default_factory=list)

    @property
    def tiny_a(self) -> float:
        return TINY_FRACTION * self.current_limit_a

    def checks(self, p: Prober) -> Iterator[tuple[str, bool, Callable[[], str]]]:
        other = self.other_node or p.free_node()
        tiny = self.tiny_a
        yield (
            "ANNOUNCE: protocol version and identity",
            False,
            lambda: check_protocol_version(p, self.expected),
        )
        yield "IDENTIFY: this node and all answer, another does not", False, lambda: check_identify(p, other)
        yield "ANNOUNCE once per second", False, lambda: check_announce_period(p)
        yield "cycle 2: FEEDBACK carries its SYNC's seq", False, lambda: check_feedback_seq(p)
        yield "cycle 5: STATUS every 10th SYNC", False, lambda: check_status_cadence(p)
        yield "DISABLED ignores CURRENT_CMD", False, lambda: check_disabled_ignores_commands(p, tiny)
        yield "foreign frames and wrong DLC ignored", False, lambda: check_garbage_ignored(p, other)
        yield "ENABLE reported at once", True, lambda: check_enable(p)
        yield "cycle 4: command acts at the next SYNC", True, lambda: check_command_at_next_sync(p, tiny)
        yield "cycle 4: stale command ignored, STALE_COMMAND", True, lambda: check_stale_command(p, tiny)
        yield "cycle 4: one cycle of slack", True, lambda: check_one_cycle_slack(p, tiny)
        yield "cycle 1: seq wraps at 65536", True, lambda: check_seq_wrap(p, tiny)
        yield (
            "current limit: clamped, OVERCURRENT",
            True,
            lambda: check_current_limit(p, self.current_limit_a),
        )
        yield "watchdog: 20 ms without a command", True, lambda: check_watchdog(p, tiny)
        yield "ESTOP latched until CLEAR_FAULT", True, lambda: check_estop_latch(p)

    def run(self, p: Prober, on_result: Callable[[CheckResult], None] | None = None) -> list[CheckResult]:
        """Every check in order; the module is left DISABLED whatever happens."""
        try:
            if not p.settle():
                silent = f"node {self.node} answers no SYNC (bus, node ID, power?)"
                self.results.append(CheckResult("the node answers SYNC", Verdict.FAIL, silent))
                if on_result is not None:
                    on_result(self.results[-1])
                return self.results
            for name, motion, check in self.checks(p):
                if motion and not self.allow_motion:
                    result = CheckResult(name, Verdict.SKIP, "moves the joint: needs --allow-motion", motion)
                else:
                    try:
                        result = CheckResult(name, Verdict.PASS, check(), motion)
                    except CheckFailed as exc:
                        result = CheckResult(name, Verdict.FAIL, str(exc), motion)
                self.results.append(result)
                if on_result is not None:
                    on_result(result)
        finally:
            leave_disabled(p)
        return self.results


def leave_disabled(p: Prober) -> None:
    """DISABLE to the node, three times (a lost frame must not leave it enabled)."""
    for _ in range(3):
        try:
            p.nmt(NmtCommand.DISABLE)
        except (can.CanError, OSError):
            continue
