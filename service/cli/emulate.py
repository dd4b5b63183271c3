"""`mrm-hil emulate`: firmware twins + the pybullet arm on a bus, in the foreground."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType

import can

from drivers.bus import BusOpenError, open_bus
from drivers.console import console
from service.cli import enter_realtime
from service.config import MrmConfig, load_config
from service.harness.lockstep import configured_faults, make_emulator
from service.rtsched import quiet_gc, understudy_cpus
from virtual_bus.arm import load_truth
from virtual_bus.emulator import Emulator
from virtual_bus.hosted import HostedEmulator
from virtual_bus.hub import Hub, HubConfig, serve


def _status(emu: Emulator) -> None:
    t = emu.truth()
    q = ", ".join(f"{q:+.3f}" for q in t.q_rad)
    states = " ".join(f"{tw.node}:{tw.state.name}" for tw in emu.twins)
    console().print(
        f"t={emu.now_s:8.3f} s  q=[{q}] rad  {states}  syncs={emu.stats.syncs} "
        f"rx={emu.stats.frames_in} tx={emu.stats.frames_out} "
        f"stalls={emu.stats.stalls} (max {emu.stats.max_gap_s * 1e3:.1f} ms"
        + (f", {emu.stats.dropped_s * 1e3:.1f} ms left out)" if emu.stats.dropped_s else ")")
        + (f" takeovers={emu.stats.takeovers}" if emu.stats.takeovers else "")
    )


def main(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.bus_interface:
        overrides.append(f'bus.interface="{args.bus_interface}"')
    if args.time_source:
        overrides.append(f'emulator.time_source="{args.time_source}"')
    if args.nodes is not None:
        overrides.append(f"emulator.nodes={args.nodes}")
    if args.status_interval is not None and not args.serve_bus:
        console(sys.stderr).print("mrm-hil emulate: --status-interval is the hub's, it needs --serve-bus")
        return 2
    if args.serve_bus:
        if args.time_source not in (None, "wall"):
            console(sys.stderr).print(
                "mrm-hil emulate: --serve-bus runs the modules in wall time, not --time sync"
            )
            return 2
        overrides.append('emulator.time_source="wall"')
    cfg = load_config(args.config, overrides)
    cfg.emulator.faults.extend(args.faults)
    configured_faults(cfg)  # a bad --fault stops here, before the bus is opened
    load_truth(cfg.path(cfg.emulator.truth))  # and so does a truth file naming a missing URDF
    if args.serve_bus:
        return _serve_bus(cfg, args)
    rt = cfg.realtime
    fifo = enter_realtime(
        "mrm-hil emulate",
        args.rt_priority,
        rt.emulator_priority,
        rt.lock_memory,
        rt.chain_cpu,
        side="modules",
    )
    understudy = understudy_cpus(rt.chain_cpu, rt.emulator_understudy) if fifo else None
    bus = open_bus(cfg.bus.to_bus_config())
    emu = make_emulator(cfg, bus)
    bus.set_filters(emu.acceptance_filters())  # the modules' controllers hear only what is theirs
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

    def reopen() -> can.BusABC | None:
        try:
            bus = open_bus(cfg.bus.to_bus_config())
        except BusOpenError:
            return None
        bus.set_filters(emu.acceptance_filters())
        return bus

    def on_bus(event: str) -> None:
        if event == "back":
            console().print("mrm-hil emulate: bus back; the modules ran on meanwhile")
        else:
            console().print(f"mrm-hil emulate: bus {event.replace(': ', ' (', 1)}); reconnecting")

    try:
        while not stop.is_set():
            try:
                emu.run(stop, on_second=_status, reopen=reopen, on_bus=on_bus, understudy_cpus=understudy)
            except (can.CanError, OSError) as exc:  # sync time: no clock to run on, wait for the bus
                on_bus(f"lost: {exc}")
                emu.bus = _reconnect(emu.bus, reopen, stop)
                if not stop.is_set():
                    on_bus("back")
    finally:
        emu.arm.close()
        emu.bus.shutdown()
        console().close()
    return 0


def _reconnect(old: can.BusABC, reopen: Callable[[], can.BusABC | None], stop: threading.Event) -> can.BusABC:
    """Reopen the bus with exponential backoff (0.1 s … 3.2 s) until it opens or we are stopped."""
    with contextlib.suppress(Exception):
        old.shutdown()
    backoff_s = 0.1
    while not stop.wait(backoff_s):
        bus = reopen()
        if bus is not None:
            return bus
        backoff_s = min(2 * backoff_s, 3.2)
    return old


def _serve_bus(cfg: MrmConfig, args: argparse.Namespace) -> int:
    """The hub and the modules in this one process (virtual_bus.hosted): the chain's two-process layout."""
    b = cfg.bus
    if b.interface != "mrm_socketcand":
        console(sys.stderr).print(
            f"mrm-hil emulate: --serve-bus serves the userspace bus (bus.interface mrm_socketcand), "
            f"but the config's bus is {b.interface}:{b.channel}"
        )
        return 2
    config = HubConfig(host=b.host, port=b.port, channel=b.channel, bitrate_bps=b.bitrate_bps)
    try:
        config.check()
    except ValueError as exc:  # a non-loopback host (mrm-hil bus --allow-remote is for that)
        console(sys.stderr).print(f"mrm-hil emulate: {exc}")
        return 2
    rt = cfg.realtime
    priority = max(rt.bus_priority, rt.emulator_priority)  # one thread does the hub's work too
    enter_realtime(
        "mrm-hil emulate", args.rt_priority, priority, rt.lock_memory, rt.chain_cpu, side="modules"
    )
    emu = make_emulator(cfg, None)
    out = console()

    def start(hub: Hub) -> Callable[[], None]:
        hosted = HostedEmulator(hub, emu)
        emu.boot()
        loop = asyncio.get_running_loop()

        def every_second() -> None:
            if not hosted.closed:
                _status(emu)
                loop.call_later(1.0, every_second)

        loop.call_later(1.0, every_second)
        out.print(
            f"mrm-hil emulate: nodes {[m.node for m in emu.modules]} on the bus it serves "
            f"({b.host}:{hub.port}, channel {b.channel}), time wall, seed {cfg.emulator.seed}"
        )
        return hosted.shutdown

    try:
        serve(
            config,
            status_interval_s=args.status_interval or 1.0,
            log=out.print,
            ready=lambda port: out.print(f"mrm-hil bus: listening on {b.host}:{port}"),
            quiet_gc=quiet_gc,
            on_start=start,
            stop_after_s=args.duration,
        )
    finally:
        emu.arm.close()
        out.close()
    return 0
