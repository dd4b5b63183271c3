"""`mrm-hil run`: the daemon on the configured bus (vcan/can0, the userspace hub, any python-can bus).

Start-up order, each step a clear error and exit code if it fails: config → telemetry publisher
process → bus → module discovery and identity → real-time scheduling → loop. Output goes through
`drivers.console`: a stdout or stderr that nobody reads never blocks the loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

import can

from drivers.bus import open_bus
from drivers.console import console
from drivers.identity import IdentityMismatch
from drivers.protocol import host_acceptance_filters
from drivers.traffic_log import LoggingBus, open_logged_bus
from service import keep_awake
from service.cli import enter_realtime, with_consoles
from service.config import load_config
from service.daemon import StopOnSignal, build_loop, check_modules
from service.loop import EnableRefused, LoopEvent
from service.rtsched import reach_cpus
from service.sample import TelemetrySink


def main(args: argparse.Namespace) -> int:
    return with_consoles(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    out, err = console(sys.stdout), console(sys.stderr)
    overrides = list(args.overrides)
    if args.telemetry:
        overrides.append("telemetry.enabled=true")
    cfg = load_config(args.config, overrides)
    load = cfg.bus_utilisation()
    if load > 0.7:
        err.print(f"warning: one cycle needs {load:.0%} of the bus at {cfg.loop.rate_hz:g} Hz")
    sink: TelemetrySink = TelemetrySink()
    telemetry = None
    if cfg.telemetry.enabled:
        from service.cli.telemetry_wiring import Telemetry
        from service.telemetry.link import TelemetryStartError

        try:
            telemetry = Telemetry(cfg)
        except TelemetryStartError as exc:  # missing/unsafe config, port taken
            err.print(f"mrm-hil run: telemetry ({cfg.telemetry.zenoh_config}): {exc}")
            return 2
        sink = telemetry.sink

    logged: list[LoggingBus] = []  # one traffic log for the whole run, across bus reopens

    def make_bus() -> can.BusABC:
        bus = _make_bus()
        bus.set_filters(host_acceptance_filters())  # foreign frames stop at the controller (or the hub)
        return bus

    def _make_bus() -> can.BusABC:
        if args.bus_log is None:
            return open_bus(cfg.bus.to_bus_config())
        if logged:  # a reopen after a loss: the same log goes on
            logged[0].replace_inner(open_bus(cfg.bus.to_bus_config()))
            return logged[0]
        logged.append(open_logged_bus(cfg.bus.to_bus_config(), args.bus_log, args.bus_log_max_bytes))
        return logged[0]

    def on_event(event: LoopEvent) -> None:
        err.print(f"[{event.kind}] {event.message}")

    try:
        bus = make_bus()
    except BaseException:
        if telemetry is not None:
            telemetry.close()
        raise
    commands = telemetry.commands() if telemetry is not None else None
    loop = build_loop(
        cfg,
        bus,
        sink=sink,
        controller=args.controller,
        on_event=on_event,
        reopen_bus=make_bus,
        commands=commands,
    )
    awake = keep_awake.KeepAwake()
    try:
        try:
            check_modules(loop, timeout_s=1.5)
        except (LookupError, IdentityMismatch) as exc:
            err.print(f"mrm-hil run: {exc}")
            return 1
        out.print(
            f"mrm-hil run: {len(cfg.modules)} modules OK on {cfg.bus.interface}:{cfg.bus.channel}, "
            f"{cfg.loop.rate_hz:g} Hz {cfg.loop.clock}, controller {args.controller or cfg.controller.name}"
        )
        if telemetry is not None:
            loop.publish_status()  # a viewer's status query has an answer before the first cycle
        if args.enable:
            try:
                loop.request_enable()
            except EnableRefused as exc:
                err.print(f"mrm-hil run: {exc}")
                return 1
        # Real time only now that start-up (imports, allocations, discovery) is done: at FIFO 80
        # that work held a CPU for 30 ms and starved the emulator (traced with perf sched).
        rt = cfg.realtime
        # every CPU of the chain, the modules' too (their vCPU halts between SYNCs), read before this
        # thread is pinned, which narrows what it may run on
        chain = reach_cpus(rt.chain_cpu)
        fifo = enter_realtime(
            "mrm-hil run", args.rt_priority, rt.daemon_priority, rt.lock_memory, rt.chain_cpu, side="host"
        )
        awake_plan = keep_awake.plan(rt.keep_cpus_awake, fifo=fifo, driver=keep_awake.cpuidle_driver())
        awake.start(awake_plan, chain if fifo else None)
        if awake.said:
            out.print(f"mrm-hil run: CPUs kept awake: {awake.said} (realtime.keep_cpus_awake)")
        with StopOnSignal(loop):
            loop.run(args.duration)
    finally:
        try:
            loop.shutdown()  # zero current and DISABLE first: nothing else may delay them
            if telemetry is not None:
                telemetry.close()
        finally:  # whatever failed above, the bus is shut and its traffic log written to the end
            try:
                loop.bus.bus.shutdown()
            finally:
                awake.stop()
    stats: dict[str, object] = dict(loop.stats.summary(cfg.loop.period_s))
    stats.update(state=loop.state.value, **loop.tracking_summary(), **asdict(loop.bus.counters))
    if telemetry is not None:
        stats["telemetry"] = asdict(telemetry.sink.stats)
    out.print("cycle statistics: " + json.dumps(stats, indent=None, default=float))
    return 0
