"""Real-time 1 kHz HIL as a user runs it, beside this machine's floor measured the same way.

Per run: `mrm-hil bus`, `mrm-hil emulate --time wall`, `mrm-hil dashboard --save` and
`mrm-hil run --enable --telemetry`, each a process with its default flags (real-time priorities
from the config); before the daemon starts, the floor: the daemon's own clock on an empty loop at
its priority, beside the other processes already running (`mrm-hil doctor --floor-only`).
Optional: a storm of random frames from another process (`--storm-hz`), status queries from a
viewer (`--status-hz`), a CPU that slows down on purpose (`--slow-cpu 0.65`: the last CPU, the
pinned chain's or, by default, the host's side's, loses that share of each ms for 30 ms every
1.5 s), the whole chain frozen at once (`--freeze-ms 50`: SIGSTOP, every 5 s, as the hypervisor
froze this VM in noisy hours). Prints each run and whether the issue's goals hold over all runs.

Usage: python bench/bench_realtime.py [--runs 10] [--seconds 60] [--storm-hz 10000] [--status-hz 100]
                                     [--slow-cpu DUTY] [--freeze-ms MS [--freeze-every S]]
                                     [--stall-watch] [--sched-trace]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from chain import ROOT, Chain, daemon_stats, wait_dashboard
from procstat import CpuWatch, ProcessNames, Sampler, SpeedWatch, StealWatch
from sched_trace import Hold, SchedTrace, Wait, describe, holds, summary, waits
from vcpu_probe import Stall, StallWatch

from drivers.traffic_log import logged_files, read_frames
from drivers.wire_timing import wire_timing

OUT = ROOT / "out" / "bench_realtime"
PERIOD_S = 1e-3  # the default config's control period
STALL_S = 3e-3  # three periods: what the 3-cycle FEEDBACK rule cannot ride out
BLAME_WINDOW_S = 0.1  # a fault is logged within this of the stall that caused it
WAIT_S = 1e-3  # a wake-up of the chain this late: a whole FEEDBACK window gone (--sched-trace)
REAL_TIME = ("bus", "emulate", "run")  # the chain's SCHED_FIFO processes (the dashboard is not one)
FAULT_LOOKBACK_S = 0.03  # the 3-cycle rule and the log line: a fault's cause lies this far before it
RAW_WINDOW_S = 0.06  # the raw scheduler trace kept before each fault (`sched_faultN.txt`, --sched-trace)


@dataclass
class Run:
    floor: dict[str, Any]
    stats: dict[str, Any]
    faults: list[str]
    dash: dict[str, int]
    storm_sent: int
    status_queries: int
    steal_ms: float = 0.0  # hypervisor steal over all vCPUs while the daemon ran
    cpu: dict[str, float] = field(default_factory=dict)  # each chain process's share of one CPU
    stalls: list[Stall] = field(default_factory=list)  # an empty FIFO-90 loop's, per CPU
    fault_times_s: list[float] = field(default_factory=list)  # CLOCK_MONOTONIC, as the log showed them
    stalls_fifo: bool = True  # the probes ran at SCHED_FIFO (else their stalls are the chain's too)
    waits: list[Wait] = field(default_factory=list)  # wake-ups of the chain that waited (--sched-trace)
    holds: list[Hold] = field(default_factory=list)  # its stretches of running that lost CPU time
    names: dict[int, str] = field(default_factory=dict)  # pid → chain process
    trace_note: str = ""  # why there is no trace, or what it lost
    speed_ms: float = math.nan  # CPU time of the doctor's work unit, median over the run (SpeedWatch)


class FaultStamps(Sampler):
    """CLOCK_MONOTONIC of each `[fault]` line as it appears in a log (polled every 5 ms): when a
    fault happened, to set beside the machine's stalls."""

    def __init__(self, log: Path) -> None:
        super().__init__(0.005)
        self.times_s: list[float] = []
        self._file = log.open()
        self._pending = ""

    def sample(self) -> None:
        self._pending += self._file.read()
        *lines, self._pending = self._pending.split("\n")
        self.times_s += [time.monotonic() for ln in lines if ln.startswith("[fault]")]

    def __exit__(self, *exc: object) -> None:
        super().__exit__(*exc)
        self.sample()  # once more after the stop: the daemon's last lines
        self._file.close()


def storm(port: int, rate_hz: float, seconds: float) -> None:
    """Random frames at rate_hz: foreign IDs with any DLC and our IDs with a wrong DLC (a random
    FEEDBACK-ID frame with DLC 8 would be a valid FEEDBACK: no bus can tell)."""
    from drivers.bus import BusConfig, open_bus
    from drivers.socketcand import SocketcandBus
    from virtual_bus.faults import storm_frame

    rng = random.Random(7)
    bus = open_bus(BusConfig("mrm_socketcand", channel="vcan0", host="127.0.0.1", port=port))
    assert isinstance(bus, SocketcandBus)
    t0 = time.monotonic()
    k = 0
    while (now := time.monotonic() - t0) < seconds:
        due = int(now * rate_hz) - k  # absolute schedule: a stall is caught up, never lost
        try:
            if due > 0:
                bus.send_many([storm_frame(rng, wrong_dlc_share=0.2) for _ in range(due)])
                k += due
            # It reads what the bus carries, as a node on a wire does: a sender that never read was
            # dropped by the hub after ~33 s (its 4 MB backlog), and the storm ended with it.
            while bus.recv(0.0) is not None:
                pass
        except can.CanOperationError:  # the chain stopped (and its hub with it) before we did
            break
        time.sleep(5e-4)  # the storm's pacing, not synchronisation
    bus.shutdown()
    print(f"storm: {k} frames in {seconds:g} s", flush=True)


def status_poller(client_cfg: str, rate_hz: float, seconds: float) -> None:
    from service.telemetry.client import status_on
    from service.telemetry.session import close_session, open_session

    session = open_session(client_cfg, retry_for_s=60.0)  # the daemon may not listen yet
    n = ok = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            status_on(session, timeout_s=0.5)
            ok += 1
        except (TimeoutError, RuntimeError):
            pass
        n += 1
        time.sleep(max(0.0, (n / rate_hz) - (time.monotonic() - t0)))  # the poller's own rate
    close_session(session)
    print(f"status: {ok} of {n} queries answered", flush=True)


def slow_cpu(cpu: int, duty: float, burst_s: float, every_s: float, seconds: float) -> None:
    """A CPU that runs the chain slower for a while, on purpose: every `every_s`, for `burst_s`, a
    SCHED_FIFO 90 loop on `cpu` takes `duty` of each millisecond (0.65: the chain's work takes
    2.9× as long, what the scheduler's trace showed before the pinned chain's stops)."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    end_s, bursts = time.monotonic() + seconds, 0
    while time.monotonic() + every_s < end_s:
        time.sleep(every_s)
        burst_end = time.perf_counter() + burst_s
        while (t := time.perf_counter()) < burst_end:
            busy_end = t + duty * 1e-3
            while time.perf_counter() < busy_end:
                pass
            time.sleep((1.0 - duty) * 1e-3)
        bursts += 1
    print(f"slow CPU {cpu}: {bursts} bursts of {burst_s * 1e3:g} ms at {duty:.0%}", flush=True)


def descendants(pids: list[int]) -> list[int]:
    """`pids` and every process below them (the daemon's telemetry publisher, say)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], list(pids)
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def freeze_chain(pids: list[int], freeze_s: float, every_s: float, seconds: float) -> None:
    """The whole chain frozen at once, as when the hypervisor does not run this VM (the noisy
    hours' 53 ms freezes, docs/realtime.md): every `every_s`, SIGSTOP to each process of the
    chain and its children, SIGCONT `freeze_s` later. Above the chain's priorities where allowed,
    so the freezes start and end on time."""
    with contextlib.suppress(PermissionError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(95))
    end_s, n, longest_s = time.monotonic() + seconds, 0, 0.0
    while time.monotonic() + every_s < end_s:
        time.sleep(every_s)
        group = descendants(pids)
        t0 = time.perf_counter()
        for pid in group:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGSTOP)
        time.sleep(freeze_s)
        for pid in group:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        longest_s = max(longest_s, time.perf_counter() - t0)
        n += 1
    print(f"freeze: {n} × {freeze_s * 1e3:g} ms of the chain (longest {longest_s * 1e3:.1f} ms)", flush=True)


def one_run(i: int, args: argparse.Namespace) -> Run:
    chain = Chain(OUT / f"run-{i:02d}", list(args.overrides))
    helpers: list[subprocess.Popen[str]] = []
    try:
        if not args.serve_bus:
            chain.start_bus()
        chain.start_emulator(serve_bus=args.serve_bus)
        dash = chain.start_dashboard(chain.out / "hil.rrd")
        floor = chain.floor(args.floor_s)
        daemon = chain.start_daemon(
            args.seconds, extra=["--bus-log", str(chain.out / "traffic.log")] if args.bus_log else None
        )
        me = [sys.executable, __file__]
        if args.storm_hz > 0:
            helpers.append(
                subprocess.Popen(
                    [*me, "--storm-child", str(chain.bus_port), str(args.storm_hz), str(args.seconds)],
                    text=True,
                )
            )
        if args.slow_cpu > 0:
            # where chain_cpu 'auto' puts the chain, and 'host' (the default) the bus and the daemon
            chain_cpu = max(os.sched_getaffinity(0)) if args.slow_cpu_on is None else args.slow_cpu_on
            burst = [str(args.slow_cpu), "0.03", "1.5"]  # duty, 30 ms, every 1.5 s
            helpers.append(
                subprocess.Popen(
                    [*me, "--slow-cpu-child", str(chain_cpu), *burst, str(args.seconds)], text=True
                )
            )
        if args.status_hz > 0:
            helpers.append(
                subprocess.Popen(
                    [*me, "--status-child", str(chain.client), str(args.status_hz), str(args.seconds)],
                    text=True,
                )
            )
        pids = {p.name: p.popen.pid for p in chain.procs}
        if args.pin_modules is not None:  # the emulator's main thread only: its understudy stays put
            os.sched_setaffinity(pids["emulate"], {args.pin_modules})
        if args.freeze_ms > 0:
            frozen = ",".join(str(pid) for pid in pids.values())
            freeze = [frozen, str(args.freeze_ms / 1e3), str(args.freeze_every), str(args.seconds)]
            helpers.append(subprocess.Popen([*me, "--freeze-child", *freeze], text=True))
        with (
            StealWatch() as steal,
            CpuWatch(pids) as cpu,
            SpeedWatch() as speed,
            ProcessNames() as family,
            StallWatch(enabled=args.stall_watch) as stalls,
            SchedTrace(enabled=args.sched_trace) as trace,
            FaultStamps(daemon.log) as ft,
        ):
            daemon.popen.wait(args.seconds + 120)
        for h in helpers:
            h.wait(60)
        stats = daemon_stats(daemon.log) or {}
        published = int(stats.get("telemetry", {}).get("offered", 0))
        prog = wait_dashboard(dash.log, published, 30.0)
        faults = [ln for ln in daemon.log.read_text().splitlines() if ln.startswith("[fault]")]
        run = Run(floor, stats, faults, prog, 0, 0, steal.total_ms, cpu.shares(), stalls.stalls)
        run.fault_times_s, run.stalls_fifo = ft.times_s, stalls.fifo
        run.speed_ms = speed.p50_ms()
        if trace.available:
            run.names = {**family.names, **{pid: name for name, pid in pids.items()}}
            chain_pids = {pid for name, pid in pids.items() if name in REAL_TIME}
            events = trace.events()
            run.waits = waits(events, chain_pids, min_s=WAIT_S / 4)
            run.holds = holds(events, chain_pids, min_s=WAIT_S / 4)
            rows = [
                {
                    "who": run.names.get(w.pid),
                    **dataclasses.asdict(w),
                    "guest_s": None if math.isnan(w.guest_s) else w.guest_s,
                }
                for w in run.waits
            ]  # strict JSON: an unknown account is null
            (chain.out / "sched_waits.json").write_text(json.dumps(rows, indent=0))
            held = [{"who": run.names.get(h.pid), **dataclasses.asdict(h)} for h in run.holds]
            (chain.out / "sched_holds.json").write_text(json.dumps(held, indent=0))
            for stale in chain.out.glob("sched_fault*.txt"):  # an earlier run's, in the same directory
                stale.unlink()
            for k, t_s in enumerate(one_per_fault(ft.times_s)[:2], 1):
                raw = trace.window(t_s - RAW_WINDOW_S, t_s + 0.005)
                (chain.out / f"sched_fault{k}.txt").write_text(raw)
            if trace.lost:
                run.trace_note = f" ({trace.lost} events lost: the trace buffer was too small)"
        elif args.sched_trace:
            run.trace_note = trace.why
        return run
    finally:
        for h in helpers:
            if h.poll() is None:
                h.kill()
        chain.stop()


def stalls_before(r: Run, fault_s: float) -> list[Stall]:
    """The probe stalls that ended in the BLAME_WINDOW_S before a fault was logged (10 ms after
    it too: a line can be read before the stall's end is)."""
    return [st for st in r.stalls if fault_s - BLAME_WINDOW_S <= st.start_s + st.length_s <= fault_s + 0.01]


def print_sched(r: Run) -> None:
    """The run's wake-ups that waited ≥ WAIT_S and its stretches of running that lost as much, and for
    each fault the longest of either that overlaps the FAULT_LOOKBACK_S before it was logged."""
    if not r.names:
        print(f"         sched: no trace: {r.trace_note}")
        return
    print(f"         sched: {summary(r.waits, r.names, WAIT_S)}{r.trace_note}")
    long = [h for h in r.holds if h.lost_s >= WAIT_S]
    worst = max(long, key=lambda h: h.lost_s, default=None)
    print(
        f"         sched: {len(long)} stretches of the chain running lost ≥ {WAIT_S * 1e3:.1f} ms to the "
        "host (its vCPU held while it ran)" + (f"; longest: {held(worst, r.names)}" if worst else "")
    )
    for t_s in one_per_fault(r.fault_times_s)[:2]:
        since = t_s - FAULT_LOOKBACK_S
        w = max(
            (w for w in r.waits if w.woken_s <= t_s and w.ran_s >= since),
            key=lambda w: w.length_s,
            default=None,
        )
        h = max(
            (h for h in r.holds if h.start_s <= t_s and h.end_s >= since),
            key=lambda h: h.lost_s,
            default=None,
        )
        waited = describe(w, r.names) if w else "none"
        lost = held(h, r.names) if h else "none"
        print(
            f"         sched: fault logged at {t_s:.3f}; in the {FAULT_LOOKBACK_S * 1e3:.0f} ms before, "
            f"the longest wait: {waited}; the longest hold: {lost}"
        )


def one_per_fault(times_s: list[float], apart_s: float = 0.005) -> list[float]:
    """The first of each group of `[fault]` lines logged within `apart_s` of the one before (every
    node of one fault has a line)."""
    times = sorted(times_s)
    return [t for i, t in enumerate(times) if i == 0 or t - times[i - 1] > apart_s]


def held(h: Hold, names: dict[int, str]) -> str:
    return (
        f"{names.get(h.pid, h.pid)} on CPU {h.cpu} lost {h.lost_s * 1e3:.2f} ms of "
        f"{(h.end_s - h.start_s) * 1e3:.2f} ms running"
    )


def floor_jitter_s(floor: dict[str, Any]) -> float:
    """The floor's period jitter p99 (a floor measured before it had one: its wake-up p99)."""
    j = floor.get("jitter_p99_s")
    return float(floor["p99_s"]) if j is None or math.isnan(j) else float(j)


def us(x: float) -> str:
    return f"{x * 1e6:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--floor-s", type=float, default=10.0)
    ap.add_argument(
        "--storm-hz", type=float, default=0.0, help="random frames per second from another process"
    )
    ap.add_argument("--status-hz", type=float, default=0.0, help="status queries per second from a viewer")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="config override for the chain"
    )
    ap.add_argument(
        "--stall-watch",
        action="store_true",
        help="an empty FIFO-90 loop per CPU beside the chain, to tell the machine's stalls from the "
        "chain's; off by default because it disturbs what it watches: waking above the chain about "
        "1000 times a second on each CPU, it took the misses of a running robot from 0.003 %% to "
        "0.85-1.6 %% (docs/realtime.md)",
    )
    ap.add_argument(
        "--serve-bus",
        action="store_true",
        help="two processes: `emulate --serve-bus` instead of `bus` + `emulate --time wall`",
    )
    ap.add_argument(
        "--bus-log",
        action="store_true",
        help="the daemon logs its traffic (`run --bus-log`, as `make demo` does); each run then prints "
        "where SYNC → last command went: the modules' side and the host's (drivers/wire_timing.py)",
    )
    ap.add_argument(
        "--sched-trace",
        action="store_true",
        help="trace the kernel scheduler (ftrace, needs root) and say, for each fault, which wake-up of "
        "the chain waited and why: its CPU held by the host (the vCPU did not run), held in a kernel "
        "path that cannot be preempted, or queued behind something more urgent (bench/sched_trace.py)",
    )
    ap.add_argument(
        "--slow-cpu",
        type=float,
        default=0.0,
        metavar="DUTY",
        help="every 1.5 s for 30 ms, a FIFO-90 loop on the last CPU takes DUTY of each ms (root)",
    )
    ap.add_argument(
        "--slow-cpu-on",
        type=int,
        default=None,
        metavar="CPU",
        help="--slow-cpu on this CPU instead of the last; with DUTY 1 and the modules pinned there, "
        "a vCPU the host holds 30 ms (`0` under chain_cpu 'host': the modules' CPU)",
    )
    ap.add_argument(
        "--pin-modules",
        type=int,
        default=None,
        metavar="CPU",
        help="pin the emulator's main thread (the modules' lead, virtual_bus/wall_serve.py) to CPU: "
        "with --slow-cpu 1 --slow-cpu-on CPU its vCPU is held as the hypervisor holds one, unseen "
        "by the kernel's placement",
    )
    ap.add_argument(
        "--freeze-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="every --freeze-every s, the whole chain (every process and its children) is stopped "
        "for MS ms at once: a VM the hypervisor did not run",
    )
    ap.add_argument("--freeze-every", type=float, default=5.0, metavar="S")
    ap.add_argument("--freeze-child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--slow-cpu-child", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument("--storm-child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--status-child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]  # a line per run as it ends
    if args.slow_cpu_child:
        c = args.slow_cpu_child
        slow_cpu(int(c[0]), float(c[1]), float(c[2]), float(c[3]), float(c[4]))
        return
    if args.freeze_child:
        c = args.freeze_child
        freeze_chain([int(p) for p in c[0].split(",")], float(c[1]), float(c[2]), float(c[3]))
        return
    if args.storm_child:
        storm(int(args.storm_child[0]), float(args.storm_child[1]), float(args.storm_child[2]))
        return
    if args.status_child:
        status_poller(args.status_child[0], float(args.status_child[1]), float(args.status_child[2]))
        return
    extra = f", storm {args.storm_hz:g} Hz" if args.storm_hz else ""
    extra += f", slow CPU {args.slow_cpu:.0%}" if args.slow_cpu else ""
    extra += f", chain frozen {args.freeze_ms:g} ms every {args.freeze_every:g} s" if args.freeze_ms else ""
    extra += f", status queries {args.status_hz:g}/s" if args.status_hz else ""
    chain = "emulate --serve-bus" if args.serve_bus else "bus + emulate --time wall"
    print(f"{args.runs} × {args.seconds:g} s: {chain} + dashboard --save + run --telemetry{extra}")
    runs: list[Run] = []
    for i in range(1, args.runs + 1):
        r = one_run(i, args)
        runs.append(r)
        s, fl = r.stats, r.floor
        if not s:
            print(f"run {i}: the daemon printed no statistics (see {OUT / f'run-{i:02d}'})")
            continue
        tel = s.get("telemetry", {})
        print(
            f"run {i:2d}: floor wake p99 {us(fl['p99_s'])} µs, jitter p99 {us(floor_jitter_s(fl))} µs, max "
            f"{fl['max_s'] * 1e3:.2f} ms | jitter p99 {us(s['jitter_p99_s'])} µs, wake p99 "
            f"{us(s['wake_late_p99_s'])} µs, wake jitter p99 {us(s.get('wake_jitter_p99_s', math.nan))} µs | "
            f"SYNC→last command p50 "
            f"{us(s['latency_p50_s'])} p99 {us(s['latency_p99_s'])} max {us(s['latency_max_s'])} µs | misses "
            f"{s['deadline_misses']} ({s['deadline_miss_fraction']:.3%}; enabled "
            f"{s.get('cycles_enabled', 0) * PERIOD_S:.1f} s, "
            f"{s.get('deadline_miss_fraction_enabled', 0.0):.3%}) | "
            f"missing {s['missing_replies']}, deferred {s.get('deferred_periods', 0)}, "
            f"streak max {s['missing_streak_max']} | faults {len(r.faults)} | steal {r.steal_ms:.0f} ms | "
            f"CPU {' '.join(f'{name} {share:.0%}' for name, share in r.cpu.items())}, "
            f"work unit {r.speed_ms:.2f} ms | "
            f"tracking {s['tracking_rms_deg']} ° | "
            f"telemetry {tel.get('offered')} offered, dashboard {r.dash.get('samples')} samples, "
            f"{r.dash.get('gaps')} gaps"
        )
        if args.bus_log:
            log = OUT / f"run-{i:02d}" / "traffic.log"
            for line in wire_timing(read_frames(logged_files(log)), PERIOD_S).lines():
                print(f"         wire: {line.strip()}")
        if args.stall_watch and not r.stalls_fifo:
            print("         the stall probes got no SCHED_FIFO: their stalls include the chain's")
        long = [st for st in r.stalls if st.length_s >= STALL_S]
        print(
            "         machine: not watched (--stall-watch to watch it)"
            if not args.stall_watch
            else f"         machine: {len(long)} stalls ≥ {STALL_S * 1e3:.0f} ms of an empty FIFO-90 loop "
            f"(longest {max((st.length_s for st in r.stalls), default=0) * 1e3:.1f} ms, "
            f"{len(r.stalls)} ≥ 1 ms)"
        )
        for f, t_s in zip(r.faults[:2], r.fault_times_s, strict=False):
            near = max(stalls_before(r, t_s), key=lambda st: st.length_s, default=None)
            why = (
                f"a {near.length_s * 1e3:.1f} ms stall of CPU {near.cpu} ended "
                f"{(t_s - near.start_s - near.length_s) * 1e3:.0f} ms before it was logged"
                if near
                else f"no stall ≥ 1 ms in the {BLAME_WINDOW_S * 1e3:.0f} ms before"
            )
            print(f"         {f}: {why}" if args.stall_watch else f"         {f}")
        if args.sched_trace:
            print_sched(r)
    ok = [r for r in runs if r.stats]
    if not ok:
        return
    faults = sum(len(r.faults) for r in ok)
    stamped = [(t, r) for r in ok for t in r.fault_times_s]
    blamed = sum(any(st.length_s >= STALL_S for st in stalls_before(r, t)) for t, r in stamped)
    # the stricter of the whole run and its enabled part: a run that faulted early cycled on disabled
    worst_miss = max(
        max(r.stats["deadline_miss_fraction"], r.stats.get("deadline_miss_fraction_enabled", 0.0)) for r in ok
    )
    # a period the loop left out for a late chain ran no control: counted against the same 0.1 %
    worst_left_out = max(r.stats.get("deferred_periods", 0) / max(r.stats["cycles"], 1) for r in ok)
    worst_jit = max(r.stats["jitter_p99_s"] for r in ok)
    # like with like: the run's period jitter against the empty loop's (its wake-up lateness is
    # a different figure: a period is the difference of two wake-ups)
    worst_ratio = max(r.stats["jitter_p99_s"] / max(floor_jitter_s(r.floor), 1e-9) for r in ok)
    worst_wake = max(r.stats["wake_late_p99_s"] / max(r.floor["p99_s"], 1e-9) for r in ok)
    worst_lat = max(r.stats["latency_p99_s"] for r in ok)
    period = PERIOD_S
    goals = [
        ("0 faults", faults == 0, f"{faults}"),
        ("misses < 0.1 %", worst_miss < 1e-3, f"worst {worst_miss:.3%}"),
        ("periods left out (deferred) < 0.1 %", worst_left_out < 1e-3, f"worst {worst_left_out:.3%}"),
        ("jitter p99 ≤ 200 µs", worst_jit <= 2e-4, f"worst {us(worst_jit)} µs"),
        (
            "jitter p99 ≤ 1.5 × floor's jitter p99",
            worst_ratio <= 1.5,
            f"worst {worst_ratio:.2f}× (wake-up lateness p99 against the floor's: {worst_wake:.2f}×)",
        ),
        ("SYNC→last command p99 < period", worst_lat < period, f"worst {us(worst_lat)} µs"),
        (
            "telemetry lossless after the dashboard joined",
            all(r.dash.get("gaps", 1) == 0 for r in ok),
            "gaps " + ",".join(str(r.dash.get("gaps")) for r in ok),
        ),
    ]
    calm = [r for r in ok if not any(st.length_s >= STALL_S for st in r.stalls)]
    print(
        f"faults logged within {BLAME_WINDOW_S * 1e3:.0f} ms after a stall ≥ {STALL_S * 1e3:.0f} ms of an "
        f"empty FIFO-90 loop: {blamed} of {len(stamped)}; runs with no such stall: {len(calm)} of "
        f"{len(ok)}, of which faulted: {sum(bool(r.faults) for r in calm)}"
    )
    print("goals over all runs:")
    for name, met, fig in goals:
        print(f"  {'met    ' if met else 'NOT met'}  {name}: {fig}")
    (OUT / "summary.json").write_text(json.dumps([r.__dict__ for r in runs], indent=1, default=str))


if __name__ == "__main__":
    main()
