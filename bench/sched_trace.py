"""Who held a hop of the chain: the kernel's scheduler events (ftrace) beside a benchmark run.

WHY: a reply of the emulator or the hub that comes milliseconds late has a few possible causes:
something of higher priority ran on its CPU (the chain's own doing, fixable here), the kernel's RT
throttling stopped every real-time task of the CPU for the rest of its second, the hypervisor had
taken the vCPU away (steal), or a kernel path that cannot be preempted held the CPU. The FIFO-90
stall probe (`vcpu_probe.py`) tells them apart only by disturbing the chain it watches. The
scheduler's own trace costs well under a microsecond per event and says, for every wake-up of a
chain process, how long it waited and what its CPU did meanwhile (`Wait.kind`): a wake-up onto a
CPU that runs something of *lower* priority must run at once (the kernel preempts for it), so when
it waits a millisecond there, that CPU did not switch, and the CPU time the kernel accounted to
its tasks meanwhile says why (paravirt time accounting leaves out the time the hypervisor held the
vCPU).

Needs root (tracefs). It uses its own trace instance (`instances/mrm-hil-<pid>`), so the global
trace and anyone else's tracing are left alone, and removes it at the end.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import subprocess
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Self

TRACEFS = Path("/sys/kernel/tracing")
EVENTS = ("sched/sched_switch", "sched/sched_wakeup", "sched/sched_stat_runtime")
OPTIONAL_EVENTS = ("irq_vectors/reschedule_entry",)  # x86: when a CPU took the IPI that asks it to switch
_KINDS = frozenset(e.split("/")[1] for e in (*EVENTS, *OPTIONAL_EVENTS))  # the names lines carry
BUFFER_KB_PER_CPU = 131072  # 60 s of the chain is ~1.8 M events: 64 MB per CPU lost a few thousand

# `          python-10647   [001] d..2. 25866.916088: sched_switch: prev_comm=python ...`
# (a task's name may hold spaces and dashes: the pid is the last `-digits` before the CPU field)
_LINE = re.compile(r"^\s*(?P<comm>.*)-(?P<pid>\d+)\s+(?:\(\s*[-\d]+\)\s+)?\[(?P<cpu>\d+)\]\s+\S+\s+"
                   r"(?P<ts>\d+\.\d+): (?P<event>\w+): (?P<body>.*)$")  # fmt: skip
_FIELD = re.compile(r"(\w+)=(\S+)")
_NEXT_COMM = re.compile(r"next_comm=(.*?) next_pid=")


@dataclass(frozen=True, slots=True)
class Switch:
    """CPU `cpu` went from `prev_pid` to `next_pid` (kernel priorities: lower number = more urgent;
    SCHED_FIFO p is 99 - p, a normal task 100-139)."""

    ts_s: float
    cpu: int
    prev_pid: int
    prev_prio: int
    next_pid: int
    next_prio: int
    next_comm: str = ""


@dataclass(frozen=True, slots=True)
class Wakeup:
    ts_s: float
    cpu: int  # where the waker ran
    pid: int
    prio: int
    target_cpu: int


@dataclass(frozen=True, slots=True)
class Runtime:
    """CPU time the kernel accounted to `pid` since its last account. With paravirt time accounting
    (CONFIG_PARAVIRT_TIME_ACCOUNTING) the time the hypervisor held the vCPU is not in it."""

    ts_s: float
    cpu: int
    pid: int
    runtime_s: float


@dataclass(frozen=True, slots=True)
class Resched:
    """CPU `cpu` took a reschedule interrupt: another CPU asked it to switch (a wake-up for it)."""

    ts_s: float
    cpu: int


Event = Switch | Wakeup | Runtime | Resched


def parse(lines: Iterable[str]) -> Iterator[Event]:
    """The scheduler events of a trace (EVENTS, OPTIONAL_EVENTS), in order; other lines are skipped."""
    for line in lines:
        if line.startswith("#"):
            continue
        m = _LINE.match(line)
        if m is None:
            continue
        kind = m["event"]
        if kind not in _KINDS:
            continue
        f = dict(_FIELD.findall(m["body"]))
        try:
            ts_s, cpu = float(m["ts"]), int(m["cpu"])
            if kind == "sched_switch":
                comm = _NEXT_COMM.search(m["body"])
                prev = int(f["prev_pid"]), int(f["prev_prio"])
                nxt = int(f["next_pid"]), int(f["next_prio"])
                yield Switch(ts_s, cpu, *prev, *nxt, comm[1] if comm else "")
            elif kind == "sched_wakeup":
                yield Wakeup(ts_s, cpu, int(f["pid"]), int(f["prio"]), int(f["target_cpu"]))
            elif kind == "reschedule_entry":
                yield Resched(ts_s, cpu)
            else:
                yield Runtime(ts_s, cpu, int(f["pid"]), int(f["runtime"]) * 1e-9)
        except (KeyError, ValueError):  # a format this kernel does not have: skip, never guess
            continue


Kind = Literal["host", "ipi", "kernel", "throttled", "held", "queued"]


@dataclass(frozen=True, slots=True)
class Wait:
    """A chain process woken at `woken_s` that ran only at `ran_s`.

    kind: `queued` behind something at least as urgent; `throttled` when its CPU switched to
    something less urgent while it waited (the kernel's RT throttling, sched_rt_runtime_us, stopping
    every real-time task of that CPU for the rest of its second; or the task was pushed to another
    CPU and came back); otherwise its CPU ran something
    less urgent and did not switch, and what that CPU's tasks were accounted meanwhile says why:
    `host` (under half the wait: the hypervisor held the vCPU); `ipi` (the guest ran, but the
    interrupt that asks the CPU to switch reached it only late: the hypervisor delivered it late,
    or the guest ran with interrupts off);
    `kernel` (it came in time, the guest ran on in a kernel path that cannot be preempted: this
    kernel is built preempt=none); `held` (it ran elsewhere, no account)."""

    pid: int
    woken_s: float
    ran_s: float
    target_cpu: int
    ran_cpu: int
    running_pid: int  # what the target CPU was running when the wake-up came
    running_prio: int
    running_comm: str
    kind: Kind
    guest_s: float = math.nan  # CPU time the target CPU accounted to its tasks during the wait

    @property
    def length_s(self) -> float:
        return self.ran_s - self.woken_s


def waits(events: Iterable[Event], pids: set[int], *, min_s: float = 0.0) -> list[Wait]:
    """Every wake-up of a task in `pids` that took at least `min_s` to run, with why.

    The kernel books a running task's CPU time at ticks and switches only (every 4 ms at HZ=250),
    so the account that closes when the woken task runs may reach back before the wake-up: `host`
    compares the time of that whole span that no task was given (steal) with the wait."""
    current: dict[int, tuple[int, int, str]] = {}  # cpu → (pid, prio, name) running there
    accounted: dict[int, float] = {}  # cpu → CPU time accounted to its tasks so far [s]
    opened: dict[int, float] = {}  # cpu → when its open account began (its last account or switch)
    pending: dict[int, tuple[Wakeup, tuple[int, int, str] | None, float, float]] = {}
    passed_over: set[int] = set()  # pending pids whose CPU chose something less urgent meanwhile
    outranked: set[int] = set()  # pending pids whose CPU ran something at least as urgent meanwhile
    ipi_s: dict[int, float] = {}  # pending pid → when its target CPU first took a reschedule IPI
    saw_ipi = False  # the trace has reschedule interrupts at all (x86)
    out: list[Wait] = []
    for e in events:
        if isinstance(e, Resched):
            saw_ipi = True
            for pid, (w, *_) in pending.items():
                if w.target_cpu == e.cpu and pid not in ipi_s:
                    ipi_s[pid] = e.ts_s
            continue
        if isinstance(e, Runtime):
            # booked to the CPU the task runs on, whichever CPU wrote the line (a remote wake-up
            # or an RT pull books another CPU's task)
            cpu = next((c for c, r in current.items() if r[0] == e.pid), e.cpu)
            accounted[cpu] = accounted.get(cpu, 0.0) + e.runtime_s
            opened[cpu] = e.ts_s
            continue
        if isinstance(e, Wakeup):
            running = current.get(e.target_cpu)
            # a wake-up of a task still on its CPU (it was just going to sleep) is no wait
            if e.pid in pids and e.pid not in pending and (running is None or running[0] != e.pid):
                since = opened.get(e.target_cpu, e.ts_s)
                pending[e.pid] = (e, running, accounted.get(e.target_cpu, 0.0), since)
            continue
        current[e.cpu] = (e.next_pid, e.next_prio, e.next_comm)
        for pid, (w, *_) in pending.items():
            if w.target_cpu == e.cpu and e.next_pid != pid:
                (passed_over if e.next_prio > w.prio else outranked).add(pid)
        woke = pending.pop(e.next_pid, None)
        opened[e.cpu] = e.ts_s
        if woke is None:
            continue
        w, running, before_s, since_s = woke
        skipped, behind = e.next_pid in passed_over, e.next_pid in outranked
        passed_over.discard(e.next_pid)
        outranked.discard(e.next_pid)
        ipi = ipi_s.pop(e.next_pid, None)
        length_s = e.ts_s - w.ts_s
        if length_s < min_s or running is None:
            continue
        kind: Kind = "queued"
        guest_s = math.nan
        same_cpu = e.cpu == w.target_cpu  # not moved to another CPU meanwhile
        if behind or running[1] <= w.prio:
            pass  # something at least as urgent ran there: queued
        elif skipped and same_cpu:
            kind = "throttled"
        else:
            kind = "held"
            if same_cpu:  # its switch-out closed the running task's account
                guest_s = accounted.get(e.cpu, 0.0) - before_s
                stolen_s = (e.ts_s - since_s) - guest_s  # of the span its accounts cover
                if stolen_s >= length_s / 2:
                    kind = "host"
                elif w.cpu != w.target_cpu and saw_ipi and (ipi is None or ipi - w.ts_s >= length_s / 2):
                    kind = "ipi"  # a remote wake-up: the target switches when its IPI comes
                elif w.cpu == w.target_cpu or saw_ipi:
                    kind = "kernel"
        out.append(Wait(w.pid, w.ts_s, e.ts_s, w.target_cpu, e.cpu, *running, kind, guest_s))
    return out


@dataclass(frozen=True, slots=True)
class Hold:
    """A chain process that ran on `cpu` from `start_s` to `end_s` but was accounted `lost_s` less
    CPU time than that: the hypervisor held its vCPU while it ran (a reply stuck half-way)."""

    pid: int
    cpu: int
    start_s: float
    end_s: float
    lost_s: float


def holds(events: Iterable[Event], pids: set[int], *, min_s: float = 0.0) -> list[Hold]:
    """Every stretch a task in `pids` ran without switching, whose CPU lost at least `min_s` of it."""
    running: dict[int, tuple[int, float, float]] = {}  # cpu → (pid, since, accounted since then)
    out: list[Hold] = []
    for e in events:
        if isinstance(e, Runtime):  # by pid: another CPU may write the line (a remote wake-up)
            cpu = next((c for c, r in running.items() if r[0] == e.pid), None)
            if cpu is not None:
                pid, since_s, got_s = running[cpu]
                running[cpu] = (pid, since_s, got_s + e.runtime_s)
        elif isinstance(e, Switch):
            ran = running.pop(e.cpu, None)
            if ran is not None and ran[0] == e.prev_pid:
                lost_s = (e.ts_s - ran[1]) - ran[2]
                if lost_s >= min_s:
                    out.append(Hold(ran[0], e.cpu, ran[1], e.ts_s, lost_s))
            if e.next_pid in pids:
                running[e.cpu] = (e.next_pid, e.ts_s, 0.0)
    return out


@dataclass
class SchedTrace:
    """`with SchedTrace() as t:` traces the scheduler for the block; then `t.events()`.

    `available` is False (and `why` says why) where tracefs cannot be had: not root, no tracefs."""

    enabled: bool = True
    buffer_kb: int = BUFFER_KB_PER_CPU
    available: bool = False
    why: str = ""
    lost: int = 0  # events the ring buffer overwrote (it was too small for the run)
    _dir: Path | None = None
    _text: str = field(default="", repr=False)

    def __enter__(self) -> Self:
        if not self.enabled:
            self.why = "not asked for"
            return self
        if not (TRACEFS / "instances").is_dir():
            with contextlib.suppress(OSError, subprocess.SubprocessError):
                subprocess.run(["mount", "-t", "tracefs", "nodev", str(TRACEFS)], check=True,
                               capture_output=True, timeout=10)  # fmt: skip
        inst = TRACEFS / "instances" / f"mrm-hil-{os.getpid()}"
        try:
            inst.mkdir()
        except OSError as exc:
            self.why = f"no trace instance at {inst} ({exc.strerror}; needs root and tracefs)"
            return self
        self._dir = inst
        try:
            (inst / "trace_clock").write_text("mono")  # CLOCK_MONOTONIC: time.monotonic() of every process
            (inst / "buffer_size_kb").write_text(str(self.buffer_kb))
            for ev in EVENTS:
                (inst / "events" / ev / "enable").write_text("1")
            for ev in OPTIONAL_EVENTS:
                with contextlib.suppress(FileNotFoundError):  # not every architecture has it
                    (inst / "events" / ev / "enable").write_text("1")
            (inst / "tracing_on").write_text("1")
        except OSError as exc:
            self.why = f"tracing refused: {exc}"
            self._remove()
            return self
        self.available = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._dir is None:
            return
        try:
            (self._dir / "tracing_on").write_text("0")
            self._text = (self._dir / "trace").read_text()
            head = re.search(r"entries-in-buffer/entries-written: (\d+)/(\d+)", self._text[:2000])
            if head:
                self.lost = int(head[2]) - int(head[1])
        finally:
            self._remove()

    def _remove(self) -> None:
        if self._dir is not None:
            with contextlib.suppress(OSError):
                self._dir.rmdir()  # tracefs frees the instance and its buffer
            self._dir = None

    def events(self) -> list[Event]:
        return list(parse(self._text.splitlines()))

    def window(self, start_s: float, end_s: float) -> str:
        """The trace's own lines stamped in [start_s, end_s]: for reading a fault by hand."""
        keep = []
        for line in self._text.splitlines():
            m = _LINE.match(line)
            if m is not None and start_s <= float(m["ts"]) <= end_s:
                keep.append(line)
        return "\n".join(keep) + "\n"


def summary(found: list[Wait], names: dict[int, str], threshold_s: float) -> str:
    """One line: how many wake-ups of the chain waited ≥ threshold, by kind, and the longest."""
    long = [w for w in found if w.length_s >= threshold_s]
    counts = {k: sum(w.kind == k for w in long) for k in KIND_WORDS}
    worst = max(long, key=lambda w: w.length_s, default=None)
    if not long:
        return f"no wake-up of the chain waited ≥ {threshold_s * 1e3:.1f} ms"
    text = f"{len(long)} wake-ups of the chain waited ≥ {threshold_s * 1e3:.1f} ms: " + ", ".join(
        f"{n} {KIND_WORDS[k]}" for k, n in counts.items() if n
    )
    if worst is not None:
        text += f"; longest: {describe(worst, names)}"
    return text


KIND_WORDS = {
    "host": "held by the host (the vCPU did not run)",
    "ipi": "held by a late wake-up interrupt (delivered late by the host, or interrupts off)",
    "kernel": "held in the guest's kernel (not preemptible)",
    "throttled": "passed over for a less urgent task (RT throttling, or moved away and back)",
    "held": "held (it ran elsewhere)",
    "queued": "queued behind a more urgent task",
}


def describe(w: Wait, names: dict[int, str]) -> str:
    who = names.get(w.pid, str(w.pid))
    running = names.get(w.running_pid) or f"{w.running_comm or '?'} (pid {w.running_pid})"
    if w.running_pid == 0:
        running = "nothing (idle)"
    account = "" if math.isnan(w.guest_s) else f", {w.guest_s * 1e3:.2f} ms of it accounted to the guest"
    return (
        f"{who} {w.length_s * 1e3:.2f} ms, woken onto CPU {w.target_cpu} while it ran {running} "
        f"(prio {w.running_prio}), ran on CPU {w.ran_cpu}: {w.kind}{account}"
    )
