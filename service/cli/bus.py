"""`mrm-hil bus`: the userspace CAN bus in the foreground until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse

from service.cli import apply_rt_priority
from virtual_bus.hub import HubConfig, serve


def main(args: argparse.Namespace) -> int:
    if not apply_rt_priority("mrm-hil bus", args.rt_priority):
        return 2
    config = HubConfig(host=args.host, port=args.port, channel=args.channel, bitrate_bps=args.bitrate)
    serve(config, ready=lambda port: print(f"mrm-hil bus: listening on {args.host}:{port}", flush=True))
    return 0
