"""Real-time 1 kHz: the daemon against the emulator in another process, beside the VM's floor.

1. floor: an empty loop on the daemon's own RealtimeClock (sleep, then spin the last 0.2 ms,
   GC off) for the same duration, so the daemon's figures can be read against this VM.
2. HIL: `mrm-hil bus` and `mrm-hil emulate --time wall` as subprocesses, the daemon (`rbf_robust`,
   enabled, optional Zenoh telemetry) in this process over python-can's socketcand interface.
Prints wake-up lateness, period jitter, compute latency (SYNC sent → last command sent) and
deadline misses, split into those the daemon caused (compute overran the period) and the rest.
Usage: python bench/bench_realtime.py [--seconds 60] [--telemetry] [--rt-priority 80]
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dashboards.sinks import wait_port
from drivers.bus import open_bus
from service.clock import RealtimeClock
from service.config import load_config
from service.daemon import build_loop, check_modules
from service.loop import LoopEvent
from service.recording import RecordingSink
from service.rtsched import apply_realtime
from service.sample import TelemetrySink

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "mrm2.toml"
EMULATOR_LOG = ROOT / "out" / "bench_realtime_emulator.log"


def floor(seconds: float, period_s: float, spin_s: float) -> np.ndarray:
    clock = RealtimeClock(period_s, spin_s)
    n = round(seconds / period_s)
    late = np.zeros(n)
    gc.collect()
    gc.disable()
    clock.start()
    for k in range(n):
        late[k] = clock.wait()
    gc.enable()
    return late


def pct(x: np.ndarray) -> str:
    p50, p99, p999 = np.percentile(x, [50, 99, 99.9]) * 1e6
    return f"p50 {p50:8.1f}  p99 {p99:8.1f}  p99.9 {p999:8.1f}  max {x.max() * 1e6:9.1f} µs"


@dataclass
class HilRun:
    period: np.ndarray
    late: np.ndarray
    latency: np.ndarray
    compute: np.ndarray
    events: list[LoopEvent]
    misses: int
    missing: int
    cycles: int
    state: str
    foreign: int
    malformed: int
    tracking_rms_deg: list[float]


def storm(port: int, rate_hz: float, seconds: float) -> None:
    """Random frames on the bus at rate_hz: foreign IDs with any DLC, and our own IDs with a wrong
    DLC. (A random frame on a FEEDBACK ID with DLC 8 is a valid FEEDBACK: CAN cannot tell.)"""
    import random

    from drivers.bus import BusConfig
    from virtual_bus.faults import storm_frame

    rng = random.Random(7)
    bus = open_bus(BusConfig("socketcand", channel="vcan0", host="127.0.0.1", port=port))
    t0 = time.monotonic()
    k = 0
    while (now := time.monotonic() - t0) < seconds:
        for _ in range(int(now * rate_hz) - k):  # absolute schedule: bursts catch up after a stall
            msg = storm_frame(rng, wrong_dlc_share=0.2)
            bus.send(msg)
            k += 1
        time.sleep(5e-4)
    bus.shutdown()
    print(f"storm: {k} frames in {seconds:g} s", flush=True)


def hil(
    seconds: float, telemetry: bool, port: int, rt: int, overrides: list[str], storm_hz: float = 0.0
) -> HilRun:
    base = [f"bus.port={port}", "loop.missing_cycles_limit=100"]
    cfg = load_config(CONFIG, [*base, *overrides])
    py = [sys.executable, "-m", "service.cli"]
    bus = subprocess.Popen(
        [*py, "bus", "--port", str(port), "--rt-priority", str(max(rt - 5, 0))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    emu = None
    emu_rt = str(max(rt - 10, 0))
    try:
        wait_port(port, 20.0)
        EMULATOR_LOG.parent.mkdir(exist_ok=True)
        emu = subprocess.Popen(  # its status lines (late= counts withheld replies) go to the log
            [*py, "emulate", "--time", "wall", "--set", f"bus.port={port}", "--rt-priority", emu_rt],
            stdout=EMULATOR_LOG.open("w"),
            stderr=subprocess.STDOUT,
        )
        sink: TelemetrySink = RecordingSink(round(seconds * 1000) + 10, len(cfg.modules))
        tel = None
        if telemetry:
            from service.cli.telemetry_wiring import Telemetry

            tel = Telemetry(cfg)
            sink = tel.sink
        can_bus = open_bus(cfg.bus.to_bus_config())
        events: list[LoopEvent] = []
        loop = build_loop(cfg, can_bus, sink=sink, on_event=events.append)
        deadline = time.monotonic() + 30
        while True:
            try:
                check_modules(loop, 1.0)
                break
            except LookupError:
                if time.monotonic() > deadline:
                    raise
        if rt:
            apply_realtime(rt)
        noise = None
        if storm_hz > 0:
            noise = subprocess.Popen(
                [sys.executable, __file__, "--storm-child", str(port), str(storm_hz), str(seconds)]
            )
        loop.request_enable()
        loop.run(seconds)
        if noise is not None:
            noise.wait(30)
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        loop.shutdown()
        if tel is not None:
            tel.close()
        can_bus.shutdown()
        if isinstance(sink, RecordingSink):
            sink.save(ROOT / "out" / "bench_realtime_trace.npz")
        st = loop.stats
        k = min(st.n, len(st._period))
        return HilRun(
            period=st._period[:k].copy(),
            late=st._late[:k].copy(),
            latency=st._latency[:k].copy(),
            compute=st._compute[:k].copy(),
            events=[e for e in events if e.kind in ("fault", "state")],
            misses=st.deadline_misses,
            missing=st.missing_replies,
            cycles=st.cycles,
            state=loop.state.value,
            foreign=loop.bus.counters.foreign_frames,
            malformed=loop.bus.counters.malformed_frames,
            tracking_rms_deg=list(loop.tracking_summary()["tracking_rms_deg"]),  # type: ignore[call-overload]
        )
    finally:
        for p in (emu, bus):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                p.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--telemetry", action="store_true")
    ap.add_argument("--port", type=int, default=29611)
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO: daemon N, bus N-5, emulator N-10")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="daemon config override")
    ap.add_argument("--storm-hz", type=float, default=0.0, help="random frames per second on the bus")
    ap.add_argument("--storm-child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.storm_child:
        storm(int(args.storm_child[0]), float(args.storm_child[1]), float(args.storm_child[2]))
        return
    if args.rt_priority:
        apply_realtime(args.rt_priority)
    cfg = load_config(CONFIG, args.overrides)
    period_s = cfg.loop.period_s
    fl = floor(args.seconds, period_s, cfg.loop.spin_s)
    if args.rt_priority:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # Zenoh threads start normal
    r = hil(args.seconds, args.telemetry, args.port, args.rt_priority, args.overrides, args.storm_hz)
    period, late, latency, compute = r.period, r.late, r.latency, r.compute
    jitter = np.abs(period - period_s)
    budget = period_s * (1 - cfg.loop.feedback_deadline_fraction)  # the period after the feedback window
    overrun = int(np.count_nonzero(compute > budget))  # misses the daemon's own work caused
    sched = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "normal scheduling"
    sets = " ".join(args.overrides)
    telemetry = "on" if args.telemetry else "off"
    print(f"{args.seconds:g} s at {1 / period_s:g} Hz, telemetry {telemetry}, {sched} {sets}")
    print(f"floor  wake lateness   {pct(fl)}   > 0.5 ms late: {np.mean(fl > 5e-4):.2%}")
    print(f"daemon wake lateness   {pct(late)}   > 0.5 ms late: {np.mean(late > 5e-4):.2%}")
    print(f"daemon period jitter   {pct(jitter)}")
    print(f"daemon SYNC→commands   {pct(latency)}  (bus round trip through the hub + compute)")
    print(f"daemon own compute     {pct(compute)}  (FEEDBACK complete → commands sent)")
    print(
        f"deadline misses {r.misses} of {r.cycles} ({r.misses / max(r.cycles, 1):.2%}); "
        f"daemon's own work over its {budget * 1e6:.0f} µs budget: {overrun} ({overrun / len(latency):.3%}); "
        f"missing replies {r.missing}; final state {r.state}"
    )
    print(
        f"foreign frames {r.foreign}, malformed {r.malformed} (storm {args.storm_hz:g} Hz); "
        f"tracking RMS over enabled cycles {r.tracking_rms_deg} °"
    )
    status = [line for line in EMULATOR_LOG.read_text().splitlines() if line.startswith("t=")]
    if status:
        print(f"emulator, last status line: {status[-1]}")
    for e in r.events:
        print(f"  [{e.kind}] {e.message}")
    ratio = np.percentile(late, 99) / max(np.percentile(fl, 99), 1e-9)
    print(f"p99 wake lateness daemon / floor = {ratio:.2f}")
    # The goals as the project's design notes read them on a shared VM: within 1.5x the floor, and
    # < 0.1 % of cycles where the daemon's own work (not the bus round trip) overran; then the
    # issue's own (p99 jitter <= 200 us, misses < 0.1 %).
    own = overrun / max(len(latency), 1)
    p99_jitter = np.percentile(jitter, 99)
    print(
        f"goals: p99 lateness <= 1.5x floor: {'met' if ratio <= 1.5 else 'NOT met'} ({ratio:.2f}x); "
        f"own-work misses < 0.1 %: {'met' if own < 1e-3 else 'NOT met'} ({own:.3%}); "
        f"p99 jitter <= 200 µs: {'met' if p99_jitter <= 2e-4 else 'NOT met'} ({p99_jitter * 1e6:.0f} µs); "
        f"all misses < 0.1 %: {'met' if r.misses < 1e-3 * r.cycles else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
