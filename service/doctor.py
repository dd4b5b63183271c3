"""`mrm-hil doctor`: can this machine hold the configured loop rate? Measured, as cyclictest would.

It measures the floor (an empty loop at the configured rate on the daemon's own clock, under the
normal scheduler and under SCHED_FIFO, a few seconds each), reads what the OS allows (real-time
priority, memory locking, RT throttling, preemption model, transparent huge pages, CPUs), how
steadily each CPU executes (the same work timed again and again: a host that runs the vCPUs
slower at times) and whether the bus answers, then says what to change. Exit code 0 only when
the machine can hold the rate: real-time scheduling granted and the real-time floor's worst
wake-up well inside the FEEDBACK rule (a stall of `missing_cycles_limit` periods is a fault),
or, with the chain on one CPU (`realtime.chain_cpu`), inside the modules' watchdog (a stall then
freezes the whole chain).

The verdict logic (`verdict`) is separate from the measurements, so it is tested on given facts.
"""

from __future__ import annotations

import gc
import gzip
import json
import os
import resource
import socket
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.protocol import WATCHDOG_S
from service.clock import RealtimeClock
from service.keep_awake import KeepAwake, Setting, cpuidle_driver, plan
from service.rtsched import (
    RealtimeUnavailable,
    apply_realtime,
    leave_realtime,
    lock_memory,
    reach_cpus,
    side_cpus,
    unlock_memory,
)

# A wake-up this late is a stall: with the FEEDBACK window it can take a whole cycle's reply.
STALL_FRACTION = 0.5
# The floor's p99 may use at most this share of the period: the rest is the round trip and compute.
P99_FRACTION = 0.1


@dataclass(frozen=True)
class Floor:
    """Wake-up lateness of an empty loop on the daemon's clock [s], and its period jitter."""

    scheduling: str
    seconds: float
    p50_s: float
    p99_s: float
    p999_s: float
    max_s: float
    stalls: int  # periods woken later than STALL_FRACTION of a period
    # |period − nominal| between consecutive wake-ups: what the daemon's statistics call jitter,
    # so a run's jitter can be set beside the floor's measured the same way (bench_realtime.py)
    jitter_p99_s: float = float("nan")
    cpus: tuple[int, ...] = ()  # where the loop was allowed to run

    @classmethod
    def of(
        cls, scheduling: str, late_s: np.ndarray, period_s: float, woke_s: np.ndarray | None = None
    ) -> Floor:
        p50, p99, p999 = (float(x) for x in np.percentile(late_s, [50, 99, 99.9]))
        jitter_p99 = float("nan")
        if woke_s is not None and woke_s.size > 1:
            jitter_p99 = float(np.percentile(np.abs(np.diff(woke_s) - period_s), 99))
        return cls(
            scheduling,
            float(late_s.size * period_s),
            p50,
            p99,
            p999,
            float(late_s.max()),
            int(np.count_nonzero(late_s > STALL_FRACTION * period_s)),
            jitter_p99,
        )


def measure_floor(
    period_s: float,
    seconds: float,
    priority: int = 0,
    keep_cpus_awake: Setting = "off",
    chain_cpu: int | str = "off",
) -> Floor:
    """An empty loop on RealtimeClock for `seconds`; SCHED_FIFO at `priority` (0: normal, with the
    clock's spin as the daemon uses it), the CPUs kept awake as `realtime.keep_cpus_awake` would
    keep them for a daemon so scheduled, and under FIFO on the CPU `realtime.chain_cpu` gives the
    daemon. WHY pinned as the daemon is: the run's jitter is judged against this floor, and a
    pinned thread cannot dodge a busy or stalled vCPU as a free one can (bench_realtime.py).
    Raises RealtimeUnavailable if FIFO is refused."""
    fifo = priority > 0
    reach = reach_cpus(chain_cpu)  # before this thread is pinned: pinning narrows it
    pinned = side_cpus(chain_cpu, "host") if fifo else None
    with KeepAwake() as awake:
        awake.start(plan(keep_cpus_awake, fifo=fifo, driver=cpuidle_driver()), reach if fifo else None)
        fl = _empty_loop(period_s, seconds, priority, pinned)
    if pinned is not None:
        fl = replace(fl, scheduling=f"{fl.scheduling} on CPU {','.join(map(str, fl.cpus))}")
    return replace(fl, scheduling=fl.scheduling + " + pollers") if awake.pollers_started else fl


def _empty_loop(period_s: float, seconds: float, priority: int, cpus: set[int] | None = None) -> Floor:
    fifo = priority > 0
    allowed = os.sched_getaffinity(0)
    n = max(int(seconds / period_s), 10)
    late, woke = np.zeros(n), np.zeros(n)
    if fifo:
        apply_realtime(priority)  # raises before anything needs undoing
    try:  # from here on the scheduler and the affinity are given back, whatever happens
        if fifo and cpus is not None:
            os.sched_setaffinity(0, cpus)
        ran_on = tuple(sorted(os.sched_getaffinity(0)))
        clock = RealtimeClock(period_s, 0.0 if fifo else 2e-4)
        gc.collect()
        gc.disable()
        clock.start()
        for k in range(n):
            late[k] = clock.wait()
            woke[k] = time.perf_counter()
    finally:
        gc.enable()
        if fifo:
            leave_realtime()
            os.sched_setaffinity(0, allowed)
    fl = Floor.of(f"SCHED_FIFO {priority}" if fifo else "normal", late, period_s, woke)
    return replace(fl, cpus=ran_on)


# A CPU whose p90 time for the same work is this many times its best changes speed under the chain.
SPEED_SPREAD_WARN = 1.4
_UNIT_ITERATIONS = 20_000  # ≈ 2 ms of the interpreter at full speed on the reference VM


def work_unit_s() -> float:
    """CPU time [s] this thread needs for a fixed piece of interpreter work, now.

    WHY CPU time, not wall time: time the thread was preempted or the vCPU not run (steal) does not
    count, so what is left is how fast the CPU executes right now. On the reference VM that swung
    1.75x within minutes (another tenant on the host's cores, or frequency scaling), unseen by
    the steal counters, and a chain sized for the fast phase needs 1.75x its CPU in the slow one."""
    t = time.thread_time()
    acc = 0.0
    for i in range(_UNIT_ITERATIONS):
        acc += (i & 7) * 1.0001
    return time.thread_time() - t


@dataclass(frozen=True)
class CpuSpeed:
    """How long the same work took on one CPU [s]: its best, median and 90th percentile."""

    cpu: int
    samples: int
    best_s: float
    p50_s: float
    p90_s: float

    @property
    def spread(self) -> float:
        """p90 over best: 1.0 for a CPU that runs at one speed."""
        return self.p90_s / self.best_s if self.best_s > 0 else 1.0  # a clock too coarse to see it


def measure_cpu_speed(seconds: float, cpus: list[int] | None = None, every_s: float = 0.02) -> list[CpuSpeed]:
    """`work_unit_s` on each CPU in turn (this thread pinned there), `seconds` split between them
    (at least 5 samples each). A CPU this thread may not be moved to is left out."""
    before = os.sched_getaffinity(0)
    cpus = sorted(before) if cpus is None else cpus
    out = []
    try:
        for cpu in cpus:
            try:
                os.sched_setaffinity(0, {cpu})
            except OSError:  # not ours to run on (a container's cpuset): no figure for it
                continue
            took: list[float] = []
            end = time.monotonic() + seconds / max(len(cpus), 1)
            while time.monotonic() < end or len(took) < 5:
                took.append(work_unit_s())
                time.sleep(every_s)  # the probe's pace: a duty cycle of a few per cent
            a = np.sort(np.array(took))
            out.append(CpuSpeed(cpu, a.size, float(a[0]), float(np.median(a)), float(np.percentile(a, 90))))
    finally:
        os.sched_setaffinity(0, before)
    return out


@dataclass
class Facts:
    """What doctor found; every field is plain data, so `verdict` can be tested without a machine."""

    rate_hz: float
    missing_cycles_limit: int
    cpus: int
    fifo_allowed: bool
    fifo_error: str
    rtprio_limit: int
    memlock_ok: bool
    memlock_error: str
    rt_runtime_us: int | None  # sched_rt_runtime_us; -1 = no throttling
    rt_period_us: int | None
    preemption: str  # none | voluntary | full | rt | unknown
    thp: str  # transparent_hugepage/enabled: always | madvise | never | unknown
    bus: str  # "ok ..." or why not
    floors: list[Floor] = field(default_factory=list)
    cpuidle: str = "unknown"  # the kernel's cpuidle driver; "none": an idle CPU halts
    keep_cpus_awake: str = "auto"  # realtime.keep_cpus_awake; the real-time floor was measured so
    chain_cpu: str = "host"  # realtime.chain_cpu: "host", "auto", "off" or a CPU number
    watchdog_s: float = WATCHDOG_S  # the modules' (the protocol's default)
    cpu_speed: list[CpuSpeed] = field(default_factory=list)


@dataclass(frozen=True)
class Finding:
    level: str  # ok | warn | fail
    what: str
    fix: str = ""


def verdict(f: Facts) -> tuple[bool, list[Finding]]:
    """(can hold the rate, findings in order of importance)."""
    period = 1.0 / f.rate_hz
    out: list[Finding] = []
    if f.fifo_allowed:
        out.append(Finding("ok", "real-time scheduling (SCHED_FIFO) is allowed"))
    else:
        out.append(
            Finding(
                "fail",
                f"real-time scheduling refused ({f.fifo_error}): under the normal scheduler a busy "
                "machine delays a woken process by a time slice (≥ 3 ms, three periods)",
                "run as root, `sudo setcap cap_sys_nice,cap_ipc_lock+ep $(readlink -f .venv/bin/python)`, "
                "an rtprio limit in /etc/security/limits.conf, or the systemd units (docs/realtime.md)",
            )
        )
    out.append(
        Finding("ok", "memory can be locked (mlockall)")
        if f.memlock_ok
        else Finding(
            "warn",
            f"memory cannot be locked ({f.memlock_error}): a page fault can stall a cycle",
            "raise the memlock limit (limits.conf `memlock unlimited`, systemd LimitMEMLOCK=infinity)",
        )
    )
    if f.cpus < 2:
        out.append(Finding("fail", f"{f.cpus} CPU: the daemon, the bus and the modules need 2 or more"))
    else:
        out.append(Finding("ok", f"{f.cpus} CPUs"))
    if f.rt_runtime_us is not None and f.rt_period_us and f.rt_runtime_us >= 0:
        share = f.rt_runtime_us / f.rt_period_us
        # 'host' shares a CPU only between the daemon and the hub (about half of it here): not counted
        pinned = f.chain_cpu not in ("off", "host") and f.rt_runtime_us < f.rt_period_us
        level = "ok" if share >= 0.9 and not pinned else "warn"
        # WHY pinned: the throttle counts per CPU; the chain on one CPU reaches it in a catch-up, and
        # then every process of the chain stops for the rest of the second (traced: 22 and 52 ms)
        gap_ms = (f.rt_period_us - f.rt_runtime_us) / 1000
        what = f"RT throttling lets real-time tasks use {share:.0%} of each second"
        if pinned:
            what += (
                f", per CPU: with realtime.chain_cpu the whole chain stops up to {gap_ms:.0f} ms "
                "once it uses that much"
            )
        fix = "" if level == "ok" else "raise /proc/sys/kernel/sched_rt_runtime_us (-1: no throttling)"
        out.append(Finding(level, what, fix))
    if f.preemption in ("none", "voluntary"):
        out.append(
            Finding(
                "warn",
                f"the kernel is not fully preemptible (preempt={f.preemption}): kernel work holds a CPU",
                "boot with preempt=full (or a PREEMPT_RT kernel) for the tightest latency",
            )
        )
    if f.thp == "always":
        out.append(
            Finding(
                "warn",
                "transparent huge pages are `always`: khugepaged held a CPU for 3 ms at a time here "
                "(mrm-hil opts its own processes out)",
                "echo madvise | sudo tee /sys/kernel/mm/transparent_hugepage/enabled",
            )
        )
    if f.cpuidle == "none" and f.keep_cpus_awake == "off":
        out.append(
            Finding(
                "warn",
                "no cpuidle driver: an idle CPU halts, and waking a halted vCPU goes through the "
                "hypervisor (4 hops p99 ~1 ms instead of ~0.15 ms on the reference VM)",
                'realtime.keep_cpus_awake = "auto" (idle-class pollers while the daemon runs)',
            )
        )
    elif f.cpuidle == "none" and f.fifo_allowed:  # the daemon keeps them awake only under FIFO
        out.append(
            Finding("ok", "no cpuidle driver; the daemon keeps the CPUs awake with idle-class pollers")
        )
    out.append(Finding("ok", f"bus: {f.bus}") if f.bus.startswith("ok") else Finding("warn", f"bus: {f.bus}"))
    if f.cpu_speed:
        worst = max(f.cpu_speed, key=lambda c: c.spread)
        what = (
            f"CPU speed: the same work took up to {worst.spread:.2f}x its best time (p90, CPU {worst.cpu};"
            f" {', '.join(f'CPU {c.cpu} {c.spread:.2f}x, p50 {c.p50_s * 1e3:.2f} ms' for c in f.cpu_speed)})"
        )
        if worst.spread > SPEED_SPREAD_WARN:
            fix = (
                "the host runs these vCPUs slower at times (another tenant, frequency scaling; no steal "
                "shows it): the chain then needs that much more CPU, so leave it the headroom "
                "(docs/realtime.md, twelfth round)"
            )
            out.append(Finding("warn", what + ": the CPUs change speed", fix))
        else:
            out.append(Finding("ok", what))
    rt_floor = next((fl for fl in f.floors if fl.scheduling.startswith("SCHED_FIFO")), None)
    hold = f.fifo_allowed and f.cpus >= 2
    if rt_floor is None:
        hold = False
        out.append(Finding("fail", "no real-time floor could be measured"))
    else:
        # WHY two limits: with the chain spread over CPUs, a stall of the modules' CPU silences them
        # while the daemon runs on (3 silent cycles: a fault); with the chain on one CPU a stall
        # freezes all of it, the daemon's clock skips the frozen periods, and only a real module's
        # watchdog could see it
        pinned = f.chain_cpu not in ("off", "host")  # host: the modules are not with it
        silence_limit = (f.missing_cycles_limit - 1) * period
        stall_limit = f.watchdog_s if pinned else silence_limit
        p99_ok = rt_floor.p99_s <= P99_FRACTION * period
        max_ok = rt_floor.max_s < stall_limit
        level = "ok" if p99_ok and max_ok else "fail"
        us = 1e6
        fix = ""
        if not p99_ok or rt_floor.max_s >= f.watchdog_s:
            fix = "free the machine (other busy processes, VMs on the host) or lower loop.rate_hz"
        elif not max_ok:  # the stalls a one-CPU chain rides out
            fix = (
                "put the chain on one CPU, so a stall freezes all of it: `mrm-hil emulate --serve-bus` "
                'and `mrm-hil run` with realtime.chain_cpu = "auto" (docs/realtime.md, eighth round)'
            )
        what = "a whole-chain freeze the modules' watchdog sees" if pinned else "a fault"
        out.append(
            Finding(
                level,
                f"real-time floor: p99 {rt_floor.p99_s * us:.0f} µs (limit {P99_FRACTION * period * us:.0f}),"
                f" max {rt_floor.max_s * 1e3:.2f} ms ({what} takes {stall_limit * 1e3:.1f} ms),"
                f" {rt_floor.stalls} stalls > {STALL_FRACTION * period * us:.0f} µs"
                f" in {rt_floor.seconds:.0f} s",
                fix,
            )
        )
        hold = hold and p99_ok and max_ok
    return hold, out


# --------------------------------------------------------------------------- reading the machine


def _read_int(path: str) -> int | None:
    try:
        return int(Path(path).read_text().strip())
    except (OSError, ValueError):
        return None


def preemption_model() -> str:
    """From /sys/kernel/debug/sched/preempt, else the kernel config, else `uname -v`."""
    try:
        text = Path("/sys/kernel/debug/sched/preempt").read_text()
        chosen = [w.strip("()") for w in text.split() if w.startswith("(")]
        if chosen:
            return chosen[0]
    except OSError:
        pass
    try:
        with gzip.open("/proc/config.gz", "rt") as cfg:
            conf = cfg.read()
        for key, name in (("CONFIG_PREEMPT_RT=y", "rt"), ("CONFIG_PREEMPT=y", "full")):
            if key in conf:
                return name
        for key, name in (("CONFIG_PREEMPT_VOLUNTARY=y", "voluntary"), ("CONFIG_PREEMPT_NONE=y", "none")):
            if key in conf:
                return name
    except OSError:
        pass
    version = os.uname().version
    return "rt" if "PREEMPT_RT" in version else "full" if "PREEMPT " in version else "unknown"


def thp_mode() -> str:
    try:
        text = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return "unknown"
    return next((w.strip("[]") for w in text.split() if w.startswith("[")), "unknown")


def probe_fifo(priority: int) -> tuple[bool, str]:
    try:
        apply_realtime(priority)
    except RealtimeUnavailable as exc:
        return False, str(exc).split(";")[0]
    leave_realtime()
    return True, ""


def probe_memlock() -> tuple[bool, str]:
    try:
        lock_memory()
    except OSError as exc:
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        return False, f"{exc.strerror}, memlock limit {soft} bytes"
    unlock_memory()
    return True, ""


def probe_bus(host: str, port: int, interface: str) -> str:
    if interface not in ("socketcand", "mrm_socketcand"):
        return f"ok ({interface}: not probed)"
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return f"ok (the userspace bus answers on {host}:{port})"
    except OSError as exc:
        return f"nothing answers on {host}:{port} ({exc.strerror or exc}); start `mrm-hil bus`"


def gather(
    *,
    rate_hz: float,
    missing_cycles_limit: int,
    priority: int,
    seconds: float,
    bus: tuple[str, int, str],
    keep_cpus_awake: Setting = "auto",
    chain_cpu: int | str = "host",
) -> Facts:
    fifo, fifo_err = probe_fifo(priority)
    mem_ok, mem_err = probe_memlock()
    facts = Facts(
        rate_hz=rate_hz,
        missing_cycles_limit=missing_cycles_limit,
        cpus=os.cpu_count() or 1,
        fifo_allowed=fifo,
        fifo_error=fifo_err,
        rtprio_limit=resource.getrlimit(resource.RLIMIT_RTPRIO)[0],
        memlock_ok=mem_ok,
        memlock_error=mem_err,
        rt_runtime_us=_read_int("/proc/sys/kernel/sched_rt_runtime_us"),
        rt_period_us=_read_int("/proc/sys/kernel/sched_rt_period_us"),
        preemption=preemption_model(),
        thp=thp_mode(),
        bus=probe_bus(*bus),
        cpuidle=cpuidle_driver(),
        keep_cpus_awake=keep_cpus_awake,
        chain_cpu=str(chain_cpu),
    )
    period = 1.0 / rate_hz
    facts.cpu_speed = measure_cpu_speed(min(2.0, seconds / 5))
    facts.floors.append(measure_floor(period, seconds / 2, 0))
    if fifo:  # as the daemon runs: with the CPUs kept awake where its setting says so
        facts.floors.append(measure_floor(period, seconds / 2, priority, keep_cpus_awake, chain_cpu))
    return facts


def report(facts: Facts, hold: bool, findings: list[Finding]) -> list[str]:
    lines = [f"mrm-hil doctor: {facts.rate_hz:g} Hz, FEEDBACK rule {facts.missing_cycles_limit} cycles"]
    for fl in facts.floors:
        us = 1e6
        lines.append(
            f"  floor, {fl.scheduling:32s}: wake-up late p50 {fl.p50_s * us:6.1f} µs,"
            f" p99 {fl.p99_s * us:7.1f} µs,"
            f" p99.9 {fl.p999_s * us:7.1f} µs, max {fl.max_s * 1e3:6.2f} ms, stalls {fl.stalls}"
            f" ({fl.seconds:.0f} s)"
        )
    mark = {"ok": "ok  ", "warn": "WARN", "fail": "FAIL"}
    for fd in findings:
        lines.append(f"  [{mark[fd.level]}] {fd.what}")
        if fd.fix:
            lines.append(f"         fix: {fd.fix}")
    lines.append(
        "verdict: this machine can hold the configured rate"
        if hold
        else "verdict: this machine cannot hold the configured rate reliably (see FAIL above)"
    )
    return lines


def facts_json(facts: Facts, hold: bool, findings: list[Finding]) -> dict[str, Any]:
    return {"hold": hold, "facts": asdict(facts), "findings": [asdict(f) for f in findings]}


def floor_json(
    period_s: float,
    seconds: float,
    priority: int,
    keep_cpus_awake: Setting = "off",
    chain_cpu: int | str = "off",
) -> str:
    """One floor measurement as JSON (the bench runs this in a process of its own)."""
    t0 = time.monotonic()
    fl = measure_floor(period_s, seconds, priority, keep_cpus_awake, chain_cpu)
    return json.dumps({**asdict(fl), "wall_s": time.monotonic() - t0})
