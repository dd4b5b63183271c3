"""Telemetry cost inside a 1 kHz loop and end-to-end latency cycle -> subscriber in another process.

Prints: offer() cost per cycle p50/p99 (goal <= 20 µs p50), the loop's wake-up lateness with the
no-op sink (the machine's floor) next to the same loop with ZenohTelemetry, and the latency from a
cycle to a subscriber in this process — of every sample (includes waiting for its batch) and of the
newest sample of each batch (encode + transport only). Both processes use CLOCK_MONOTONIC, which is
system-wide on Linux, so their timestamps compare directly.

    .venv/bin/python bench/bench_telemetry.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import gc
import math
import multiprocessing as mp
import threading
import time
from array import array
from typing import Any

import numpy as np
import zenoh

from dashboards.sinks import free_port
from service.sample import CycleSample, TelemetrySink
from service.telemetry import schema
from service.telemetry.publisher import ZenohTelemetry
from service.telemetry.session import close_session, loopback_connector, loopback_peer, open_session

JOINTS = ("joint1", "joint2")
NODES = 5
PERIOD_S = 1e-3


def sample(seq: int, t_s: float) -> CycleSample:
    q = np.full(len(JOINTS), math.sin(t_s))
    w = np.full((len(JOINTS), NODES), 0.1)
    signals = {"u_robust_nm": q, "u_adaptive_nm": q, "u_nn_nm": q, "w_z": w, "w_d": w}
    return CycleSample(seq, t_s, q, q, q, q, q, q, q, PERIOD_S, 1e-4, False, signals, enabled=True)


def run_loop(sink: TelemetrySink, seconds: float, seq0: int) -> tuple[array[float], array[float]]:
    """A 1 kHz loop (sleep, then spin the last 0.2 ms, GC off); returns offer cost and lateness in µs."""
    cost, late = array("d"), array("d")
    n = int(seconds / PERIOD_S)
    gc.disable()
    deadline = time.monotonic() + PERIOD_S
    for k in range(n):
        remaining = deadline - time.monotonic()
        if remaining > 3e-4:
            time.sleep(remaining - 2e-4)
        while time.monotonic() < deadline:
            pass
        wake = time.monotonic()
        s = sample(seq0 + k, wake)  # t_s = CLOCK_MONOTONIC at the cycle: the latency reference
        c0 = time.perf_counter()
        sink.offer(s)
        cost.append((time.perf_counter() - c0) * 1e6)
        late.append((wake - deadline) * 1e6)
        deadline += PERIOD_S
        if wake - deadline > 0.02:
            deadline = wake + PERIOD_S
    gc.enable()
    return cost, late


def producer(port: int, seconds: float, out: Any) -> None:
    _floor_cost, floor_late = run_loop(TelemetrySink(), min(3.0, seconds), 0)
    tel = ZenohTelemetry(loopback_peer(port), robot="bench", joint_names=JOINTS)
    deadline = time.monotonic() + 20
    while not tel.has_subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    cost, late = run_loop(tel, seconds, 0)
    tel.flush(10)
    out.put({"floor_late": list(floor_late), "cost": list(cost), "late": list(late), "stats": tel.stats()})
    tel.close()


def pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100 * len(s)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    port = free_port()
    sess = open_session(loopback_connector(port))
    every: list[float] = []
    newest: list[float] = []
    received = [0]
    lock = threading.Lock()

    def on_batch(s: zenoh.Sample) -> None:
        now = time.monotonic()
        b = schema.decode_batch(s.payload.to_bytes())
        with lock:
            every.extend((now - b.t_s) * 1e3)
            newest.append((now - float(b.t_s[-1])) * 1e3)
            received[0] += b.n_samples

    sub = sess.declare_subscriber(schema.telemetry_key("bench"), on_batch)
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=producer, args=(port, args.seconds, out), daemon=True)
    proc.start()
    report = out.get(timeout=args.seconds + 60)
    proc.join(10)
    sub.undeclare()  # type: ignore[no-untyped-call]
    close_session(sess)

    cost, late, floor = report["cost"], report["late"], report["floor_late"]
    st = report["stats"]
    print(f"telemetry bench: {len(cost)} cycles at 1 kHz, batches of 50 / 50 ms, 2 joints x {NODES} nodes")
    print(
        f"  offer() cost per cycle   p50 {pct(cost, 50):6.2f} µs   p99 {pct(cost, 99):6.2f} µs   "
        f"max {max(cost):8.1f} µs"
    )
    print("  goal: offer() p50 <= 20 µs ->", "MET" if pct(cost, 50) <= 20 else "NOT MET")
    for name, v in (("floor (no-op sink)", floor), ("with ZenohTelemetry", late)):
        print(
            f"  loop lateness {name:20s} p50 {pct(v, 50):7.1f} µs  p99 {pct(v, 99):7.1f} µs  "
            f"p99.9 {pct(v, 99.9):7.1f} µs  >0.5 ms {100 * sum(x > 500 for x in v) / len(v):.2f} %"
        )
    print(f"  lateness p99 ratio telemetry/floor: {pct(late, 99) / max(pct(floor, 99), 1e-9):.2f}")
    print(
        f"  cycle -> subscriber, every sample (incl. batching)  p50 {pct(every, 50):6.2f} ms  "
        f"p99 {pct(every, 99):6.2f} ms"
    )
    print(
        f"  cycle -> subscriber, newest sample of each batch     p50 {pct(newest, 50):6.2f} ms  "
        f"p99 {pct(newest, 99):6.2f} ms  (n={len(newest)})"
    )
    print(f"  received {received[0]} of {st['published']} published; dropped {st['dropped']}; stats {st}")
    print(f"  mean batch {st['published'] / max(st['batches'], 1):.1f} samples")


if __name__ == "__main__":
    main()
