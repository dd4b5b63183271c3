"""`mrm-hil protocol-demo`: the wire contract end to end, across processes, no hardware.

This process runs the userspace hub, a candump monitor and N firmware twins (fed by a
synthetic encoder source); a spawned process runs the host side (python-can's own
`socketcand` interface) for ≥ 10,000 SYNC cycles. Prints cycles, frames, lost and
reordered frames, and the bus load the cycle would put on a 1 Mbit/s bus.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import queue as queue_mod
import threading
import time
from dataclasses import asdict
from typing import Any

import can

from drivers.bus import BusConfig, open_bus
from drivers.busload import cycle_time_s
from drivers.identity import ModuleIdentity
from drivers.joint_bus import JointBus, ModuleSpec
from drivers.protocol import NmtCommand
from virtual_bus.device import FirmwareTwin
from virtual_bus.hub import HubConfig, HubThread
from virtual_bus.ports import SyntheticPort

IDENTITY = ModuleIdentity(101.0, 2000, 17, 0.321)


def _host(port: int, nodes: list[int], cycles: int, queue: Any) -> None:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    bus = open_bus(BusConfig("socketcand", "vcan0", port=port))
    jb = JointBus(bus, [ModuleSpec(n, f"joint{n}", IDENTITY) for n in nodes])
    found = jb.discover(2.0)
    jb.check_identities(found)
    jb.nmt(NmtCommand.ENABLE)
    missing = 0
    t0 = time.perf_counter()
    for k in range(cycles):
        readout = jb.cycle_read(time.perf_counter() + 0.05)
        missing += len(readout.missing_nodes)
        jb.write_currents([0.01 * ((k % 20) - 10)] * len(nodes))
    elapsed = time.perf_counter() - t0
    jb.nmt(NmtCommand.DISABLE)
    queue.put({"cycles": cycles, "elapsed_s": elapsed, "missing_feedback": missing, **asdict(jb.counters)})
    bus.shutdown()


def main(args: argparse.Namespace) -> int:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    nodes = list(range(1, args.modules + 1))
    args.log.parent.mkdir(parents=True, exist_ok=True)
    with HubThread(HubConfig(port=0)) as hub:
        twin_bus = open_bus(BusConfig("socketcand", "vcan0", port=hub.port))
        mon_bus = open_bus(BusConfig("socketcand", "vcan0", port=hub.port))
        twins = [
            FirmwareTwin(
                n,
                IDENTITY,
                SyntheticPort(counts_per_a=100, link_num=65, link_den=101),
                current_limit_a=1.5,
                watchdog_s=1.0,
            )
            for n in nodes
        ]
        stop = threading.Event()
        t_start = time.monotonic()

        def serve_twins() -> None:
            for tw in twins:
                for fid, data in tw.boot(0.0):
                    twin_bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            while not stop.is_set():
                msg = twin_bus.recv(timeout=0.05)
                now = time.monotonic() - t_start
                out = []
                for tw in twins:
                    if msg is not None:
                        out += tw.handle(msg.arbitration_id, bytes(msg.data), now)
                    out += tw.tick(now)
                for fid, data in out:
                    twin_bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

        frames_logged = 0
        final_seen = threading.Event()  # the host's last frame is NMT DISABLE

        def monitor() -> None:
            nonlocal frames_logged
            with can.Logger(str(args.log)) as log:
                while not stop.is_set():
                    msg = mon_bus.recv(timeout=0.05)
                    if msg is not None:
                        msg.channel = "vcan0"
                        log.on_message_received(msg)
                        frames_logged += 1
                        if msg.arbitration_id == 0 and bytes(msg.data) == bytes([NmtCommand.DISABLE, 0]):
                            final_seen.set()

        threads = [
            threading.Thread(target=serve_twins, daemon=True),
            threading.Thread(target=monitor, daemon=True),
        ]
        for t in threads:
            t.start()
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        host = ctx.Process(target=_host, args=(hub.port, nodes, args.cycles, queue))
        host.start()
        result = None
        while result is None:
            try:
                result = queue.get(timeout=0.5)
            except queue_mod.Empty:
                if not host.is_alive():
                    stop.set()
                    print("protocol-demo: the host process died (see its traceback above)")
                    return 1
        host.join(timeout=10)
        final_seen.wait(timeout=5.0)
        stop.set()
        for t in threads:
            t.join(timeout=2)
        stale = sum(tw.counters.stale_commands for tw in twins)
        applied = sum(tw.counters.applied_commands for tw in twins)
        stats = hub.stats
        twin_bus.shutdown()
        mon_bus.shutdown()
    cycle_s = cycle_time_s(len(nodes), 1_000_000)
    print(
        f"cycles               {result['cycles']} in {result['elapsed_s']:.2f} s "
        f"({result['elapsed_s'] / result['cycles'] * 1e6:.0f} µs per cycle through the hub)"
    )
    print(f"frames through hub   in {stats.frames_in}, forwarded {stats.frames_out}, logged {frames_logged}")
    print(f"lost FEEDBACK        {result['missing_feedback']}")
    print(f"stale/reordered CMD  {stale} (applied {applied} of {result['cycles'] * len(nodes)})")
    print(
        f"host counters        stale feedback {result['stale_feedback']}, "
        f"malformed {result['malformed_frames']}, "
        f"send errors {result['send_errors']}"
    )
    print(
        f"bus load at 1 kHz    {cycle_s * 1e3:.1%} of a 1 Mbit/s bus ({cycle_s * 1e6:.0f} µs per cycle, "
        f"worst-case stuffing, {len(nodes)} modules)"
    )
    print(
        f"candump log          {args.log}  "
        f"(decode: python -m cantools decode drivers/joint_module.dbc < {args.log})"
    )
    ok = result["missing_feedback"] == 0 and stale == 0 and applied == result["cycles"] * len(nodes)
    return 0 if ok else 1
