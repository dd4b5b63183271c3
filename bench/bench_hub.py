"""Hub throughput and latency with real python-can `socketcand` clients in separate processes.

Prints figures; asserts nothing about speed (the machine is shared). Scenarios:
  1→2  one sender blasts N numbered frames, two receivers check order and count;
  3↔3  all-to-all: three peers each send N and must receive the other 2·N in order;
  lat  one sender at 1 kHz stamps CLOCK_MONOTONIC into each frame, two receivers measure
       one-way latency (same clock across processes on Linux).
Goal (issue #2): ≥ 20,000 frames/s forwarded with no loss.

    .venv/bin/python bench/bench_hub.py [--frames 30000] [--latency-s 3]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from virtual_bus.hub import HubConfig, HubThread


def _bus(port: int) -> can.BusABC:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0", tcp_tune=True)


WARM_BASE = 0x600  # warm-up frames: 0x600 + sender; measurement loops skip them


def _warm_up(bus: can.BusABC, me: int, expect_from: set[int], ready: Any, n_procs: int, send: bool) -> None:
    """Until every process has heard a warm-up from each peer it expects (all are past the
    hub's join grace), keep sending warm-ups; then all start together at the barrier."""
    heard: set[int] = set()
    marked = False
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if send:
            bus.send(can.Message(arbitration_id=WARM_BASE + me, data=b""))
        m = bus.recv(0.01)
        while m is not None:
            if m.arbitration_id >= WARM_BASE:
                heard.add(m.arbitration_id - WARM_BASE)
            m = bus.recv(0)
        if not marked and heard >= expect_from:
            with ready.get_lock():
                ready.value += 1
            marked = True
        if ready.value >= n_procs:
            return
    raise TimeoutError("warm-up did not complete")


def _sender(port: int, me: int, n: int, ready: Any, n_procs: int, barrier: Any, out: Any) -> None:
    bus = _bus(port)
    _warm_up(bus, me, set(), ready, n_procs, send=True)
    barrier.wait(60)
    t0 = time.monotonic()
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100 + me, data=i.to_bytes(4, "little") + b"\0\0\0\0"))
    out.put(("sent", me, t0, time.monotonic()))
    barrier.wait(120)
    bus.shutdown()


def _receiver(
    port: int, me: int, n_expected: int, senders: list[int], ready: Any, n_procs: int, barrier: Any, out: Any
) -> None:
    bus = _bus(port)
    nxt = dict.fromkeys(senders, 0)
    lost = reordered = got = 0
    _warm_up(bus, me, set(senders), ready, n_procs, send=False)
    barrier.wait(60)
    deadline = time.monotonic() + 120
    t_last = time.monotonic()
    while got < n_expected and time.monotonic() < deadline:
        m = bus.recv(1.0)
        if m is None or m.arbitration_id >= WARM_BASE:
            continue
        t_last = time.monotonic()
        s, seq = m.arbitration_id - 0x100, int.from_bytes(m.data[:4], "little")
        if seq > nxt[s]:
            lost += seq - nxt[s]
        elif seq < nxt[s]:
            reordered += 1
        nxt[s] = seq + 1
        got += 1
    lost += n_expected - got - lost if got < n_expected else 0
    out.put(("recv", me, got, lost, reordered, t_last))
    barrier.wait(120)
    bus.shutdown()


def _peer(port: int, me: int, n: int, n_peers: int, ready: Any, barrier: Any, out: Any) -> None:
    """Sends n and receives the others' frames, interleaved in one thread."""
    bus = _bus(port)
    nxt = {p: 0 for p in range(n_peers) if p != me}
    lost = reordered = got = 0
    total = n * (n_peers - 1)

    def take(m: can.Message) -> None:
        nonlocal lost, reordered, got
        if m.arbitration_id >= WARM_BASE:
            return
        s, seq = m.arbitration_id - 0x100, int.from_bytes(m.data[:4], "little")
        if seq > nxt[s]:
            lost += seq - nxt[s]
        elif seq < nxt[s]:
            reordered += 1
        nxt[s] = seq + 1
        got += 1

    _warm_up(bus, me, set(nxt), ready, n_peers, send=True)
    barrier.wait(60)
    t0 = time.monotonic()
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100 + me, data=i.to_bytes(4, "little") + b"\0\0\0\0"))
        while (m := bus.recv(0)) is not None:
            take(m)
    t_last = time.monotonic()
    deadline = t_last + 120
    while got < total and time.monotonic() < deadline:
        if (m := bus.recv(1.0)) is not None:
            take(m)
            t_last = time.monotonic()
    out.put(("peer", me, got, lost + max(0, total - got - lost), reordered, t0, t_last))
    barrier.wait(120)
    bus.shutdown()


def _lat_sender(
    port: int, rate_hz: float, duration_s: float, ready: Any, n_procs: int, barrier: Any, out: Any
) -> None:
    bus = _bus(port)
    _warm_up(bus, 0, set(), ready, n_procs, send=True)
    barrier.wait(60)
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    n = int(rate_hz * duration_s)
    for _ in range(n):
        t_next += period
        while (d := t_next - time.monotonic()) > 0:
            time.sleep(d)
        bus.send(can.Message(arbitration_id=0x181, data=time.monotonic_ns().to_bytes(8, "little")))
    out.put(("sent", 0, n))
    barrier.wait(120)
    bus.shutdown()


def _lat_receiver(port: int, me: int, n: int, ready: Any, n_procs: int, barrier: Any, out: Any) -> None:
    bus = _bus(port)
    lat_us: list[float] = []
    _warm_up(bus, me, {0}, ready, n_procs, send=False)
    barrier.wait(60)
    deadline = time.monotonic() + 120
    while len(lat_us) < n and time.monotonic() < deadline:
        m = bus.recv(1.0)
        if m is not None and m.arbitration_id < WARM_BASE:
            lat_us.append((time.monotonic_ns() - int.from_bytes(m.data, "little")) / 1e3)
    out.put(("lat", me, lat_us))
    barrier.wait(120)
    bus.shutdown()


def _run(ctx: Any, targets: list[tuple[Any, tuple[Any, ...]]], barrier: Any, out: Any) -> list[Any]:
    procs = [ctx.Process(target=t, args=a) for t, a in targets]
    for p in procs:
        p.start()
    res = [out.get(timeout=300) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    return res


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30000)
    ap.add_argument("--latency-s", type=float, default=3.0)
    a = ap.parse_args()
    ctx = mp.get_context("spawn")
    n = a.frames

    with HubThread(HubConfig(port=0)) as hub:
        port = hub.port

        # 1 → 2
        out, bar, rdy = ctx.Queue(), ctx.Barrier(3), ctx.Value("i", 0)
        s0 = hub.stats
        res = _run(
            ctx,
            [
                (_sender, (port, 0, n, rdy, 3, bar, out)),
                (_receiver, (port, 1, n, [0], rdy, 3, bar, out)),
                (_receiver, (port, 2, n, [0], rdy, 3, bar, out)),
            ],
            bar,
            out,
        )
        s1 = hub.stats
        t_start = next(r[2] for r in res if r[0] == "sent")
        t_sent = next(r[3] for r in res if r[0] == "sent")
        recv = [r for r in res if r[0] == "recv"]
        t_end = max(r[5] for r in recv)
        dt = t_end - t_start
        print(f"hub bench: {n} frames, python-can socketcand clients in separate processes")
        print(
            f"  1→2  : {n / dt:9.0f} frames/s through the bus ({sum(r[2] for r in recv) / dt:.0f}"
            f" deliveries/s); sender alone {n / (t_sent - t_start):.0f} frames/s;"
            f" lost {sum(r[3] for r in recv)}, reordered {sum(r[4] for r in recv)},"
            f" received {[r[2] for r in recv]}, dropped clients {s1.dropped_clients - s0.dropped_clients}"
        )

        # 3 ↔ 3
        out, bar, rdy = ctx.Queue(), ctx.Barrier(3), ctx.Value("i", 0)
        n3 = n // 3
        s0 = hub.stats
        res = _run(ctx, [(_peer, (port, i, n3, 3, rdy, bar, out)) for i in range(3)], bar, out)
        s1 = hub.stats
        dt = max(r[6] for r in res) - min(r[5] for r in res)
        print(
            f"  3↔3  : {sum(r[2] for r in res) / dt:9.0f} frame deliveries/s forwarded ({3 * n3 / dt:.0f}"
            f" frames/s in), each peer sent {n3}; lost {sum(r[3] for r in res)},"
            f" reordered {sum(r[4] for r in res)}, received {[r[2] for r in res]},"
            f" dropped clients {s1.dropped_clients - s0.dropped_clients}"
        )

        # latency at 1 kHz
        rate = 1000.0
        n_lat = int(rate * a.latency_s)
        out, bar, rdy = ctx.Queue(), ctx.Barrier(3), ctx.Value("i", 0)
        res = _run(
            ctx,
            [
                (_lat_sender, (port, rate, a.latency_s, rdy, 3, bar, out)),
                (_lat_receiver, (port, 1, n_lat, rdy, 3, bar, out)),
                (_lat_receiver, (port, 2, n_lat, rdy, 3, bar, out)),
            ],
            bar,
            out,
        )
        lat = [x for r in res if r[0] == "lat" for x in r[2]]
        print(
            f"  lat  : one-way sender→receiver at {rate:.0f} Hz, {len(lat)} samples (2 receivers):"
            f" p50 {statistics.median(lat):.0f} µs, p99 {pct(lat, 0.99):.0f} µs,"
            f" p99.9 {pct(lat, 0.999):.0f} µs, max {max(lat):.0f} µs"
        )
        s = hub.stats
        print(
            f"  hub  : frames in {s.frames_in}, out {s.frames_out}, bad {s.bad_lines},"
            f" clients {s.clients_total}, dropped {s.dropped_clients}"
        )


if __name__ == "__main__":
    main()
