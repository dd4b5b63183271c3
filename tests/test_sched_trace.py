"""bench/sched_trace.py: parsing the kernel's scheduler trace and telling held wake-ups from queued ones.

The lines below are real ones, from this machine's tracefs during a chain run (2026-12-17).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from sched_trace import Event, Resched, Runtime, SchedTrace, Switch, Wakeup, holds, parse, summary, waits

REAL = "\n".join([
    "# tracer: nop",
    "#",
    "# entries-in-buffer/entries-written: 162790/162790   #P:2",
    "#           TASK-PID     CPU#  |||||  TIMESTAMP  FUNCTION",
    "          python-10647   [001] d..6. 25866.916967: sched_wakeup: comm=python pid=10627 prio=24 "
    "target_cpu=000",
    "          python-10647   [001] d..2. 25866.917064: sched_switch: prev_comm=python prev_pid=10647 "
    "prev_prio=19 prev_state=S ==> next_comm=python next_pid=10660 next_prio=125",
    "          python-10639   [000] ..s.. 25865.436015: softirq_entry: vec=7 [action=SCHED]",
    "     migration/0-18      [000] d..2. 25865.436062: sched_migrate_task: comm=python pid=10653 "
    "prio=120 orig_cpu=0 dest_cpu=1",
    "          <idle>-0       [000] d..2. 25864.663878: sched_switch: prev_comm=swapper/0 prev_pid=0 "
    "prev_prio=120 prev_state=R ==> next_comm=python next_pid=10639 next_prio=29",
    "          python-10668   [000] d..2. 25871.749310: sched_switch: prev_comm=python prev_pid=10668 "
    "prev_prio=120 prev_state=R ==> next_comm=tokio-rt-worker next_pid=341 next_prio=110",
    "              sh-14458   [000] d.h1. 27914.971616: sched_stat_runtime: comm=sh pid=14458 "
    "runtime=3997355 [ns]",
    "          python-16985   [001] d.h1. 29016.401200: reschedule_entry: vector=253",
])  # fmt: skip


def test_real_lines_parse_and_the_rest_is_skipped() -> None:
    got = list(parse(REAL.splitlines()))
    assert got == [
        Wakeup(25866.916967, 1, 10627, 24, 0),
        Switch(25866.917064, 1, 10647, 19, 10660, 125, "python"),
        Switch(25864.663878, 0, 0, 120, 10639, 29, "python"),
        Switch(25871.749310, 0, 10668, 120, 341, 110, "tokio-rt-worker"),
        Runtime(27914.971616, 0, 14458, 3997355e-9),
        Resched(29016.401200, 1),
    ]


_comm = st.text(
    st.characters(min_codepoint=33, max_codepoint=126, exclude_characters="="), min_size=1, max_size=15
)
# a kernel task name is at most 15 characters (TASK_COMM_LEN), so the trace's 16-wide field always
# starts with a space: a line never begins with the header's '#'
_comm_spaced = (st.builds(lambda a, b: f"{a} {b}", _comm, _comm) | _comm).filter(lambda c: len(c) <= 15)
_pid = st.integers(0, 4_000_000)
_prio = st.integers(0, 139)
_cpu = st.integers(0, 511)
_ts = st.integers(0, 10**12).map(lambda us: us / 1e6)


@given(st.lists(st.one_of(
    st.tuples(st.just("switch"), _ts, _cpu, _comm_spaced, _pid, _prio, _comm_spaced, _pid, _prio),
    st.tuples(st.just("wakeup"), _ts, _cpu, _comm_spaced, _pid, _prio, _cpu),
), max_size=20))  # fmt: skip
def test_any_task_name_parses_back(rows: list[tuple[object, ...]]) -> None:
    """Task names may hold spaces, dashes and digits ('kworker/u4:2-events'): the pid is still found."""
    lines, want = [], []
    for row in rows:
        if row[0] == "switch":
            _, ts, cpu, prev_comm, prev_pid, prev_prio, next_comm, next_pid, next_prio = row
            lines.append(
                f"{prev_comm:>16}-{prev_pid:<7} [{cpu:03d}] d..2. {ts:.6f}: sched_switch: "
                f"prev_comm={prev_comm} prev_pid={prev_pid} prev_prio={prev_prio} prev_state=S ==> "
                f"next_comm={next_comm} next_pid={next_pid} next_prio={next_prio}"
            )
            want.append(Switch(float(f"{ts:.6f}"), cpu, prev_pid, prev_prio, next_pid, next_prio, next_comm))  # type: ignore[arg-type]
        else:
            _, ts, cpu, comm, pid, prio, target = row
            lines.append(
                f"{comm:>16}-{pid:<7} [{cpu:03d}] dNh4. {ts:.6f}: sched_wakeup: comm={comm} pid={pid} "
                f"prio={prio} target_cpu={target:03d}"
            )
            want.append(Wakeup(float(f"{ts:.6f}"), cpu, pid, prio, target))  # type: ignore[arg-type]
    assert list(parse(lines)) == want


def _sw(ts: float, cpu: int, nxt: int, prio: int, comm: str = "x") -> Switch:
    return Switch(ts, cpu, 0, 120, nxt, prio, comm)


def test_why_a_wakeup_waited_host_kernel_held_or_queued() -> None:
    hub, emulator, daemon, dashboard = 11, 12, 13, 14
    events: list[Event] = [
        _sw(0.0, 0, emulator, 29, "python"),  # CPU 0 runs the emulator (FIFO 70)
        _sw(0.0, 1, daemon, 19, "python"),  # CPU 1 the daemon (FIFO 80)
        # the hub (FIFO 75) woken onto CPU 0 must preempt the emulator at once; it ran 1.2 ms later,
        # and CPU 0 accounted its task 0.2 ms of that: the hypervisor had the vCPU
        Runtime(0.9999, 0, emulator, 0.9999),  # a tick books the emulator everything so far
        Wakeup(1.0000, 1, hub, 24, 0),
        Runtime(1.0012, 0, emulator, 0.0002),  # the switch-out closes the emulator's account
        _sw(1.0012, 0, hub, 24),
        # the emulator woken onto CPU 1, where the daemon runs: queued behind a more urgent task
        Wakeup(2.0000, 0, emulator, 29, 1),
        _sw(2.0015, 1, emulator, 29),
        # the daemon woken onto CPU 1 running the dashboard (normal), which the kernel accounts
        # all of the 1.3 ms: a kernel path of the dashboard that does not let go (preempt=none)
        _sw(3.0, 1, dashboard, 120, "dashboard"),
        Wakeup(3.0, 0, daemon, 19, 1),
        Resched(3.00001, 1),  # CPU 1 took the wake-up's interrupt at once
        Runtime(3.0013, 1, dashboard, 0.0013),
        _sw(3.0013, 1, daemon, 19),
        # the hub woken onto CPU 0 again but pulled to CPU 1: CPU 0's account is not closed
        _sw(4.0, 0, dashboard, 120, "dashboard"),
        _sw(4.0, 1, 0, 120, "swapper/1"),
        Wakeup(4.0, 1, hub, 24, 0),
        _sw(4.0011, 1, hub, 24),
        # 0.1 ms: below min_s, not reported
        Wakeup(5.0, 1, hub, 24, 0),
        _sw(5.0001, 0, hub, 24),
    ]
    found = waits(events, {hub, emulator, daemon}, min_s=0.5e-3)
    assert [(w.pid, w.kind, round(w.length_s, 4), w.running_pid) for w in found] == [
        (hub, "host", 0.0012, emulator),
        (emulator, "queued", 0.0015, daemon),
        (daemon, "kernel", 0.0013, dashboard),
        (hub, "held", 0.0011, dashboard),
    ]
    assert round(found[0].guest_s, 4) == 0.0002 and math.isnan(found[3].guest_s)
    names = {hub: "bus", emulator: "emulate", daemon: "run", dashboard: "dashboard"}
    text = summary(found, names, 1e-3)
    assert text.startswith(
        "4 wake-ups of the chain waited ≥ 1.0 ms: 1 held by the host (the vCPU did not run), "
        "1 held in the guest's kernel (not preemptible), 1 held (it ran elsewhere), "
        "1 queued behind a more urgent task; longest: emulate 1.50 ms, woken onto CPU 1 while it "
        "ran run (prio 19), ran on CPU 1: queued"
    )


def test_a_cpu_that_runs_something_less_urgent_while_a_real_time_task_waits_was_throttled() -> None:
    """RT throttling (sched_rt_runtime_us): the CPU stops its real-time tasks and runs a normal one."""
    hub, emulator, dashboard = 11, 12, 14
    events: list[Event] = [
        _sw(0.0, 1, emulator, 29),
        Wakeup(1.0, 0, hub, 24, 1),
        _sw(1.0001, 1, dashboard, 120, "dashboard"),  # the emulator is switched out for a normal task
        Runtime(1.05, 1, dashboard, 0.05),
        _sw(1.05, 1, hub, 24),
    ]
    (w,) = waits(events, {hub, emulator})
    assert w.kind == "throttled" and round(w.length_s, 3) == 0.05
    moved = [*events[:-1], _sw(1.05, 0, hub, 24)]  # it ran on the other CPU: not throttled there
    assert waits(moved, {hub})[0].kind != "throttled"
    assert "passed over for a less urgent task (RT throttling" in summary([w], {}, 1e-3)


def test_a_remote_wakeup_whose_interrupt_came_late_is_ipi_and_in_time_is_kernel() -> None:
    """The guest ran on (accounted) while the wake-up waited: late IPI = the host's, prompt = its kernel."""
    hub, poller = 11, 15
    base: list[Event] = [
        _sw(0.0, 1, poller, 120),
        Runtime(0.9999, 1, poller, 0.9999),
        Wakeup(1.0, 0, hub, 24, 1),
    ]
    late = [*base, Resched(1.0018, 1), Runtime(1.002, 1, poller, 0.002), _sw(1.002, 1, hub, 24)]
    prompt = [*base, Resched(1.00001, 1), Runtime(1.002, 1, poller, 0.002), _sw(1.002, 1, hub, 24)]
    assert waits(late, {hub})[0].kind == "ipi"
    assert waits(prompt, {hub})[0].kind == "kernel"


def test_a_chain_process_whose_vcpu_is_held_while_it_runs_loses_accounted_time() -> None:
    emulator, hub = 12, 11
    events: list[Event] = [
        Switch(1.0, 0, 0, 120, emulator, 29),
        Runtime(1.0035, 0, emulator, 0.0005),  # 3.5 ms on the CPU, 0.5 ms of it accounted
        Switch(1.0035, 0, emulator, 29, hub, 24),
        Runtime(1.0036, 0, hub, 0.0001),
        Switch(1.0036, 0, hub, 24, 0, 120),  # the hub ran its whole stretch: no hold
    ]
    (h,) = holds(events, {emulator, hub}, min_s=0.5e-3)
    assert h.pid == emulator and h.cpu == 0 and round(h.lost_s, 4) == 0.003


def test_an_account_that_reaches_back_before_the_wakeup_is_not_taken_for_guest_time() -> None:
    """The kernel books a task at ticks: the account that closes at the switch may start 4 ms before
    the wake-up. What counts is the time of that span no task was given."""
    hub, poller = 11, 15
    events: list[Event] = [
        _sw(0.0, 1, poller, 120),
        Runtime(0.996, 1, poller, 0.996),  # the last tick before the wake-up
        Wakeup(1.0, 0, hub, 24, 1),
        Runtime(1.0015, 1, poller, 0.004),  # 4 ms booked for the 5.5 ms since that tick: 1.5 ms stolen
        _sw(1.0015, 1, hub, 24),
    ]
    (w,) = waits(events, {hub})
    assert w.kind == "host" and round(w.guest_s, 4) == 0.004


def test_a_wait_behind_a_more_urgent_task_that_came_meanwhile_is_queued() -> None:
    hub, daemon, dashboard = 11, 13, 14
    events: list[Event] = [
        _sw(0.0, 1, dashboard, 120),
        Wakeup(1.0, 0, hub, 24, 1),  # woken onto a CPU running a normal task...
        Wakeup(1.0001, 0, daemon, 19, 1),
        _sw(1.0002, 1, daemon, 19),  # ...but the daemon, more urgent, ran there first
        Switch(1.0017, 1, daemon, 19, hub, 24),
    ]
    assert [w.kind for w in waits(events, {hub})] == ["queued"]


def test_cpu_time_another_cpu_books_goes_to_the_cpu_the_task_runs_on() -> None:
    """A remote wake-up books the target's running task from the waker's CPU: not a false hold."""
    emulator = 12
    events: list[Event] = [
        Switch(1.0, 0, 0, 120, emulator, 29),
        Runtime(1.002, 1, emulator, 0.002),  # written by CPU 1, for the emulator running on CPU 0
        Runtime(1.003, 0, emulator, 0.001),
        Switch(1.003, 0, emulator, 29, 0, 120),
    ]
    assert holds(events, {emulator}, min_s=0.5e-3) == []


def test_a_wakeup_of_a_task_still_running_is_no_wait() -> None:
    """Woken while it was just going to sleep: it never left its CPU, whatever runs there next."""
    events: list[Event] = [
        _sw(0.0, 1, 13, 19),
        Wakeup(1.0, 0, 13, 19, 1),
        _sw(1.0001, 1, 14, 120),  # it does sleep, a moment later, and the CPU runs a normal task
        Wakeup(1.0005, 0, 13, 19, 1),
        _sw(1.0006, 1, 13, 19),
    ]
    (w,) = waits(events, {13})
    assert w.woken_s == 1.0005 and w.running_pid == 14


def test_only_the_first_wakeup_of_a_sleep_counts() -> None:
    """A second wake-up of a task already runnable (the kernel may emit one) must not restart its wait."""
    events: list[Event] = [
        _sw(0.0, 0, 99, 120),
        Wakeup(1.0, 1, 5, 24, 0),
        Wakeup(1.001, 1, 5, 24, 0),
        _sw(1.002, 0, 5, 24),
    ]
    (w,) = waits(events, {5})
    assert w.woken_s == 1.0 and round(w.length_s, 4) == 0.002


def test_a_calm_run_says_so() -> None:
    assert summary([], {}, 1e-3) == "no wake-up of the chain waited ≥ 1.0 ms"


def test_switched_off_says_so() -> None:
    with SchedTrace(enabled=False) as t:
        pass
    assert not t.available and t.why == "not asked for" and t.events() == []


def test_a_real_trace_sees_a_child_wake_up() -> None:
    """tracefs as root: a child that sleeps 5 ms ten times is woken, and the trace says so."""
    with SchedTrace(buffer_kb=4096) as t:
        if not t.available:
            pytest.skip(f"SCHED TRACE NOT TESTED: {t.why}")
        child = subprocess.Popen([sys.executable, "-c", "import time\nfor _ in range(10): time.sleep(0.005)"])
        child.wait(30)  # ftrace records each event as it happens: all of the child's are in by now
    ours = [e for e in t.events() if isinstance(e, Wakeup) and e.pid == child.pid]
    assert len(ours) >= 10
    assert not any(
        p.name.startswith(f"mrm-hil-{os.getpid()}") for p in Path("/sys/kernel/tracing/instances").iterdir()
    )
