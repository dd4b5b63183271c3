"""What the hub's drop of a receiver that never reads costs everyone else: round trips around it.

A raw client joins `mrm-hil bus` (its default flags) and never reads again; two python-can clients
ping-pong through the hub at about 1 kHz, and the pinger adds a burst of frames per ping so the
silent receiver's backlog passes the hub's limit (4 MB) in seconds. The drop is dated by the hub's
status line (once a second, "dropped 1"): prints the longest round trips, the longest in the
second before that line, and the p99 and max outside it.

WHY: a storm sender that never read was dropped by the hub after 33 s of the chain's traffic, and
in that moment both modules' FEEDBACK went missing for 25 cycles (bench/bench_realtime.py
--storm-hz 10000, docs/realtime.md, eleventh round).

    .venv/bin/python bench/bench_hub_drop.py [--seconds 20] [--port 50991]
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.bus import BusConfig, open_bus  # noqa: E402
from drivers.socketcand import SocketcandBus  # noqa: E402

STATUS_S = 1.0  # the hub's status interval: the drop happened in the second before its line


def silent_receiver(port: int) -> socket.socket:
    """A raw-mode client that never reads after its handshake (a small receive buffer)."""
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(5.0)
    for line in (b"", b"< open vcan0 >", b"< rawmode >"):
        if line:
            s.sendall(line)
        got = b""
        while not got.endswith(b">"):
            got += s.recv(1)
    return s


def wait_for(bus: can.BusABC, arbitration_id: int, data: bytes) -> bool:
    """Until this ping's own frame arrives (False: lost, 1 s); others' frames are skipped."""
    while (m := bus.recv(1.0)) is not None:
        if m.arbitration_id == arbitration_id and bytes(m.data) == data:
            return True
    return False


def watch_drops(lines: Iterable[str], seen: list[float]) -> None:
    """The monotonic time of the first status line that counts a dropped client."""
    for line in lines:
        if not seen and "dropped 1" in line:
            seen.append(time.monotonic())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--port", type=int, default=50991)
    args = ap.parse_args()
    hub = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "bus", "--port", str(args.port)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert hub.stdout is not None
        for line in hub.stdout:  # readiness: the hub says it listens
            if "listening on" in line:
                break
        seen: list[float] = []
        threading.Thread(target=watch_drops, args=(hub.stdout, seen), daemon=True).start()
        silent = silent_receiver(args.port)
        cfg = BusConfig("mrm_socketcand", channel="vcan0", host="127.0.0.1", port=args.port)
        a, b = open_bus(cfg), open_bus(cfg)
        assert isinstance(a, SocketcandBus)
        # ~13 frames per ping: under the hub's budget of 20 k frames/s per client, so the pinger is
        # never throttled (a throttle's pause would show in the round trips)
        bulk = [can.Message(arbitration_id=0x600, data=bytes(8), is_extended_id=False)] * 11
        a.send(can.Message(arbitration_id=0x101, data=b"warm", is_extended_id=False))
        while (m := b.recv(2.0)) is not None and m.data != b"warm":  # b is past its join grace
            pass
        rtts: list[tuple[float, float]] = []
        t0 = time.monotonic()
        k = lost = 0
        while (now := time.monotonic() - t0) < args.seconds:
            k += 1
            sent = time.perf_counter()
            ping = k.to_bytes(4, "little")
            a.send(can.Message(arbitration_id=0x100, data=ping, is_extended_id=False))
            if wait_for(b, 0x100, ping):
                b.send(can.Message(arbitration_id=0x102, data=ping, is_extended_id=False))
            if not wait_for(a, 0x102, ping):
                lost += 1
                continue
            rtts.append((now, time.perf_counter() - sent))
            a.send_many(bulk)
            while b.recv(0) is not None:
                pass
            time.sleep(5e-4)  # the ping's pacing, not synchronisation
        a.shutdown()
        b.shutdown()
        silent.close()
    finally:
        hub.terminate()
        hub.wait(10)
    t = np.array([x[0] for x in rtts])
    r = np.array([x[1] for x in rtts]) * 1e3
    top = np.argsort(r)[::-1][:5]
    print(
        f"{len(r)} round trips through the hub ({lost} lost); longest (ms at s): "
        + ", ".join(f"{r[i]:.2f} at {t[i]:.2f}" for i in top)
    )
    if not seen:
        print("the silent receiver was not dropped: run longer (--seconds)")
        return
    line_s = seen[0] - t0
    near = (t >= line_s - STATUS_S) & (t <= line_s)
    if not near.any() or near.all():
        print(f"dropped at about {line_s:.2f} s, with no round trip on one side of it")
        return
    print(
        f"dropped in {line_s - STATUS_S:.2f}-{line_s:.2f} s: longest round trip in that second "
        f"{r[near].max():.2f} ms; outside it p99 {np.percentile(r[~near], 99):.2f} ms, "
        f"max {r[~near].max():.2f} ms"
    )


if __name__ == "__main__":
    main()
