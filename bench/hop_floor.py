"""The process-hop floor of this machine: a frame-sized message round a ring of processes.

WHY: the chain's SYNC → FEEDBACK crosses four process hops (daemon → hub → emulator → hub →
daemon). This measures the same number of hops with no work at each: what the round trip would
cost if every stage were free. Each member is a forked process at SCHED_FIFO (where allowed)
blocked in recv on a Unix socket, as the chain's processes are.

Usage: python bench/hop_floor.py [--hops 4] [--rounds 5000] [--priority 70] [--keep-awake | --pairs N]
--keep-awake runs it as the daemon does by default where no cpuidle driver exists: PM QoS 0 µs and an
idle-class poller on every CPU (service/keep_awake.py); --pairs N alternates without and with, N times.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import time

import numpy as np

from service.keep_awake import KeepAwake, Plan

FRAME = b"< frame 181 0 00 >"  # a socketcand line's size


def _fifo(priority: int) -> None:
    if priority > 0:  # refused: the normal scheduler, and the figure says so by itself
        with contextlib.suppress(PermissionError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def ring_round_trips_s(hops: int, rounds: int, priority: int) -> np.ndarray:
    links = [socket.socketpair() for _ in range(hops)]  # link i: member i → member i+1 (mod hops)
    children = []
    for i in range(1, hops):
        pid = os.fork()
        if pid == 0:  # a member: pass on whatever comes, until the ring closes
            try:
                _fifo(priority)
                rx, tx = links[i - 1][1], links[i][0]
                for sock in (s for pair in links for s in pair if s is not rx and s is not tx):
                    sock.close()  # so that the parent's close reaches every member as end of file
                while data := rx.recv(64):
                    tx.send(data)
            finally:
                os._exit(0)
        children.append(pid)
    _fifo(priority + 1 if priority > 0 else 0)
    tx, rx = links[0][0], links[hops - 1][1]
    for sock in (s for pair in links for s in pair if s is not rx and s is not tx):
        sock.close()  # a member that dies then ends the ring instead of hanging the parent
    rx.settimeout(1.0)
    out = np.empty(rounds)
    try:
        for k in range(rounds):
            t = time.perf_counter()
            tx.send(FRAME)
            if rx.recv(64) != FRAME:
                raise RuntimeError("the ring returned something else: a member failed")
            out[k] = time.perf_counter() - t
            time.sleep(0.0005)  # let every member block again, as between the chain's cycles
    finally:
        tx.close()
        rx.close()
        for pid in children:
            os.waitpid(pid, 0)
    return out


def measure(hops: int, rounds: int, priority: int, keep_awake: bool) -> str:
    with KeepAwake() as awake:
        if keep_awake:
            awake.start(Plan(pm_qos=True, pollers=True))
        rtt = ring_round_trips_s(hops, rounds, priority)
    p50, p99 = np.percentile(rtt, [50.0, 99.0]) * 1e6
    sched = f"FIFO {priority}" if os.sched_getscheduler(0) == os.SCHED_FIFO else "normal scheduler"
    how = "CPUs kept awake" if keep_awake else "CPUs may sleep"
    return (
        f"{hops} hops, {sched}, {how}: round trip p50 {p50:.0f} µs, p99 {p99:.0f} µs, "
        f"max {rtt.max() * 1e6:.0f} µs; per hop p50 {p50 / hops:.0f} µs"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hops", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=5000)
    ap.add_argument("--priority", type=int, default=70, help="SCHED_FIFO priority (0: normal scheduler)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--keep-awake", action="store_true", help="an idle-class poller per CPU, PM QoS 0 µs")
    how.add_argument("--pairs", type=int, default=0, help="alternate without / with --keep-awake N times")
    args = ap.parse_args()
    if args.pairs:
        for _ in range(args.pairs):
            for keep in (False, True):
                print(measure(args.hops, args.rounds, args.priority, keep), flush=True)
    else:
        print(measure(args.hops, args.rounds, args.priority, args.keep_awake))


if __name__ == "__main__":
    main()
