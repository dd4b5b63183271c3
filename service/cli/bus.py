"""`mrm-hil bus`: the userspace CAN bus in the foreground until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import sys

from service.rtsched import RealtimeUnavailable, apply_realtime
from virtual_bus.hub import HubConfig, serve


def main(args: argparse.Namespace) -> int:
    if args.rt_priority:
        try:
            print(f"mrm-hil bus: {apply_realtime(args.rt_priority)}", flush=True)
        except (RealtimeUnavailable, ValueError) as exc:
            print(f"mrm-hil bus: {exc}", file=sys.stderr)
            return 2
    config = HubConfig(host=args.host, port=args.port, channel=args.channel, bitrate_bps=args.bitrate)
    serve(config, ready=lambda port: print(f"mrm-hil bus: listening on {args.host}:{port}", flush=True))
    return 0
