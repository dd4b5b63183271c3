"""`mrm-hil bus`: the userspace CAN bus in the foreground until Ctrl-C / SIGTERM.

Where it listens comes from the config's [bus] (the same place the daemon and the emulator read
it from); --host/--port/--channel/--bitrate override it.
"""

from __future__ import annotations

import argparse
import sys

from drivers.console import console
from service.cli import enter_realtime
from service.config import load_config
from service.rtsched import quiet_gc
from virtual_bus.hub import HubConfig, serve
from virtual_bus.peers import JoinPolicy


def main(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    for key, value in (("host", args.host), ("channel", args.channel)):
        if value is not None:
            overrides.append(f'bus.{key}="{value}"')
    if args.port is not None:
        overrides.append(f"bus.port={args.port}")
    if args.bitrate is not None:
        overrides.append(f"bus.bitrate_bps={args.bitrate}")
    cfg = load_config(args.config, overrides)
    b = cfg.bus
    try:
        join = JoinPolicy.parse(args.join)
    except ValueError as exc:
        console(sys.stderr).print(f"mrm-hil bus: --join: {exc}")
        return 2
    config = HubConfig(
        host=b.host,
        port=b.port,
        channel=b.channel,
        bitrate_bps=b.bitrate_bps,
        join=join,
        allow_remote=args.allow_remote,
    )
    try:
        config.check()
    except ValueError as exc:  # a non-loopback host without --allow-remote (the message says so)
        console(sys.stderr).print(f"mrm-hil bus: {exc}")
        return 2
    rt = cfg.realtime
    enter_realtime(
        "mrm-hil bus", args.rt_priority, rt.bus_priority, rt.lock_memory, rt.chain_cpu, side="host"
    )
    out = console()
    serve(
        config,
        status_interval_s=args.status_interval,
        log=out.print,
        ready=lambda port: out.print(f"mrm-hil bus: listening on {b.host}:{port}"),
        quiet_gc=quiet_gc,
    )
    out.close()
    return 0
