"""`mrm-hil doctor`: measure this machine for real-time HIL and say what to change (exit 0: it can hold)."""

from __future__ import annotations

import argparse
import json
import sys

from service.config import load_config
from service.doctor import facts_json, floor_json, gather, report, verdict


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    priority = cfg.realtime.daemon_priority if args.rt_priority is None else args.rt_priority
    if args.floor_only is not None:  # the bench's floor, in a process of its own
        awake = cfg.realtime.keep_cpus_awake
        floor = floor_json(cfg.loop.period_s, args.floor_only, priority, awake, cfg.realtime.chain_cpu)
        print(floor, flush=True)
        return 0
    facts = gather(
        rate_hz=cfg.loop.rate_hz,
        missing_cycles_limit=cfg.loop.missing_cycles_limit,
        priority=priority or 80,
        seconds=args.seconds,
        bus=(cfg.bus.host, cfg.bus.port, cfg.bus.interface),
        keep_cpus_awake=cfg.realtime.keep_cpus_awake,
        chain_cpu=cfg.realtime.chain_cpu,
    )
    hold, findings = verdict(facts)
    for line in report(facts, hold, findings):
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps(facts_json(facts, hold, findings), indent=2) + "\n")
    sys.stdout.flush()
    return 0 if hold else 1
