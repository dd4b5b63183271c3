"""`mrm-hil emulate`: firmware twins + the pybullet arm on a bus, in the foreground."""

from __future__ import annotations

import argparse
import signal
import threading
from types import FrameType

from drivers.bus import open_bus
from drivers.console import console
from service.cli import enter_realtime
from service.cli.sim import configured_faults, make_emulator
from service.config import load_config
from service.rtsched import quiet_gc
from virtual_bus.emulator import Emulator


def _status(emu: Emulator) -> None:
    t = emu.truth()
    q = ", ".join(f"{q:+.3f}" for q in t.q_rad)
    states = " ".join(f"{tw.node}:{tw.state.name}" for tw in emu.twins)
    console().print(
        f"t={emu.now_s:8.3f} s  q=[{q}] rad  {states}  syncs={emu.stats.syncs} "
        f"rx={emu.stats.frames_in} tx={emu.stats.frames_out} "
        f"stalls={emu.stats.stalls} (max {emu.stats.max_gap_s * 1e3:.1f} ms)"
    )


def main(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.bus_interface:
        overrides.append(f'bus.interface="{args.bus_interface}"')
    if args.time_source:
        overrides.append(f'emulator.time_source="{args.time_source}"')
    cfg = load_config(args.config, overrides)
    cfg.emulator.faults.extend(args.faults)
    configured_faults(cfg)  # a bad --fault stops here, before the bus is opened
    rt = cfg.realtime
    enter_realtime("mrm-hil emulate", args.rt_priority, rt.emulator_priority, rt.lock_memory)
    bus = open_bus(cfg.bus.to_bus_config())
    emu = make_emulator(cfg, bus)
    stop = threading.Event()

    def _handle(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _handle)
    signal.signal(signal.SIGTERM, _handle)
    if args.duration is not None:
        threading.Timer(args.duration, stop.set).start()
    console().print(
        f"mrm-hil emulate: nodes {[m.node for m in emu.modules]} on {cfg.bus.interface}:{cfg.bus.channel}, "
        f"time {emu.time_source}, seed {cfg.emulator.seed}"
    )
    emu.boot()
    quiet_gc()
    try:
        emu.run(stop, on_second=_status)
    finally:
        emu.arm.close()
        bus.shutdown()
        console().close()
    return 0
