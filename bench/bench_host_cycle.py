"""One host cycle (SYNC → 2 × FEEDBACK → 2 × CURRENT_CMD) for 2 modules: p50/p99.

On python-can's in-process `virtual` bus (twins pumped in the same thread) and through
the userspace hub with the twins in another thread of this process, over python-can's own
`socketcand` interface. Usage: python bench/bench_host_cycle.py [--cycles 5000]
"""

from __future__ import annotations

import argparse
import threading
import time

import can
import numpy as np

from drivers.bus import BusConfig, open_bus
from drivers.identity import ModuleIdentity
from drivers.joint_bus import JointBus, ModuleSpec
from drivers.protocol import NmtCommand
from virtual_bus.device import FirmwareTwin
from virtual_bus.hub import HubConfig, HubThread
from virtual_bus.ports import SyntheticPort

IDENT = ModuleIdentity(101.0, 2000, 17, 0.321)


def _serve(bus: can.BusABC, twins: list[FirmwareTwin], stop: threading.Event | None) -> None:
    t0 = time.monotonic()
    while stop is None or not stop.is_set():
        msg = bus.recv(timeout=0.0 if stop is None else 0.05)
        if msg is None:
            if stop is None:
                return
            continue
        now = time.monotonic() - t0
        for tw in twins:
            for fid, data in tw.handle(msg.arbitration_id, bytes(msg.data), now):
                bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def _measure(jb: JointBus, cycles: int) -> np.ndarray:
    jb.check_identities(jb.discover(2.0))
    jb.nmt(NmtCommand.ENABLE)
    out = np.zeros(cycles)
    for k in range(cycles):
        t = time.perf_counter()
        readout = jb.cycle_read(t + 0.05)
        assert readout.complete
        jb.write_currents([0.1, -0.1])
        out[k] = time.perf_counter() - t
    return out


def _report(name: str, d: np.ndarray) -> None:
    p50, p99 = np.percentile(d, [50, 99]) * 1e6
    print(f"{name:34s} p50 {p50:7.1f} µs  p99 {p99:7.1f} µs  max {d.max() * 1e6:8.1f} µs")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    args = ap.parse_args()
    twins = [FirmwareTwin(n, IDENT, SyntheticPort(), current_limit_a=1.5, watchdog_s=10.0) for n in (1, 2)]
    dev = open_bus(BusConfig("virtual", "bench-cycle"))
    host = open_bus(BusConfig("virtual", "bench-cycle"))
    for tw in twins:
        for fid, data in tw.boot(0.0):
            dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    _report(
        "virtual bus, twins pumped in-thread",
        _measure(
            JointBus(
                host, [ModuleSpec(n, f"j{n}", IDENT) for n in (1, 2)], pump=lambda: _serve(dev, twins, None)
            ),
            args.cycles,
        ),
    )
    dev.shutdown()
    host.shutdown()
    with HubThread(HubConfig(port=0)) as hub:
        dev = open_bus(BusConfig("socketcand", "vcan0", port=hub.port))
        host = open_bus(BusConfig("socketcand", "vcan0", port=hub.port))
        twins = [
            FirmwareTwin(n, IDENT, SyntheticPort(), current_limit_a=1.5, watchdog_s=10.0) for n in (1, 2)
        ]
        for tw in twins:
            for fid, data in tw.boot(0.0):
                dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        stop = threading.Event()
        th = threading.Thread(target=_serve, args=(dev, twins, stop), daemon=True)
        th.start()
        _report(
            "hub (socketcand), twins in a thread",
            _measure(JointBus(host, [ModuleSpec(n, f"j{n}", IDENT) for n in (1, 2)]), args.cycles),
        )
        stop.set()
        th.join(2)
        dev.shutdown()
        host.shutdown()


if __name__ == "__main__":
    main()
