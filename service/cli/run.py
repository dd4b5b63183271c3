"""`mrm-hil run`: the daemon on the configured bus (vcan/can0, the userspace hub, any python-can bus)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

import can

from drivers.bus import open_bus
from drivers.identity import IdentityMismatch
from drivers.traffic_log import open_logged_bus
from service.cli import apply_rt_priority
from service.config import load_config
from service.daemon import StopOnSignal, build_loop, check_modules
from service.loop import LoopEvent
from service.sample import TelemetrySink


def _print_event(event: LoopEvent) -> None:
    print(f"[{event.kind}] {event.message}", file=sys.stderr, flush=True)


def main(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.telemetry:
        overrides.append("telemetry.enabled=true")
    cfg = load_config(args.config, overrides)
    load = cfg.bus_utilisation()
    if load > 0.7:
        print(f"warning: one cycle needs {load:.0%} of the bus at {cfg.loop.rate_hz:g} Hz", file=sys.stderr)
    sink: TelemetrySink = TelemetrySink()
    telemetry = None
    if cfg.telemetry.enabled:
        import zenoh

        from service.cli.telemetry_wiring import Telemetry

        try:
            telemetry = Telemetry(cfg)
        except (FileNotFoundError, ValueError, zenoh.ZError) as exc:  # missing/unsafe config, port taken
            print(f"mrm-hil run: telemetry ({cfg.telemetry.zenoh_config}): {exc}", file=sys.stderr)
            return 2
        sink = telemetry.sink

    def make_bus() -> can.BusABC:
        if args.bus_log is not None:
            return open_logged_bus(cfg.bus.to_bus_config(), args.bus_log, args.bus_log_max_bytes)
        return open_bus(cfg.bus.to_bus_config())

    bus = make_bus()
    loop = build_loop(
        cfg, bus, sink=sink, controller=args.controller, on_event=_print_event, reopen_bus=make_bus
    )
    try:
        try:
            check_modules(loop, timeout_s=1.5)
        except (LookupError, IdentityMismatch) as exc:
            print(f"mrm-hil run: {exc}", file=sys.stderr)
            return 1
        print(
            f"mrm-hil run: {len(cfg.modules)} modules OK on {cfg.bus.interface}:{cfg.bus.channel}, "
            f"{cfg.loop.rate_hz:g} Hz {cfg.loop.clock}, controller {args.controller or cfg.controller.name}",
            flush=True,
        )
        if telemetry is not None:
            telemetry.attach(loop)
        if not apply_rt_priority("mrm-hil run", args.rt_priority):  # after Zenoh's threads started
            return 2
        if args.enable:
            err = loop.request_enable()
            if err:
                print(f"mrm-hil run: {err}", file=sys.stderr)
                return 1
        with StopOnSignal(loop):
            loop.run(args.duration)
    finally:
        loop.shutdown()
        if telemetry is not None:
            telemetry.close()
        loop.bus.bus.shutdown()
    stats: dict[str, object] = dict(loop.stats.summary(cfg.loop.period_s))
    stats.update(state=loop.state.value, **loop.tracking_summary(), **asdict(loop.bus.counters))
    if telemetry is not None:
        stats["telemetry"] = asdict(telemetry.sink.stats_counters)
    print("cycle statistics: " + json.dumps(stats, indent=None, default=float), flush=True)
    return 0
