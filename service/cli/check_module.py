"""`mrm-hil check-module`: one module against docs/protocol.md, a PASS/FAIL/SKIP line per clause.

Without --allow-motion nothing is enabled. Exit 0 only when every check that ran passed; 1 when
one failed or the node does not answer at all.
"""

from __future__ import annotations

import argparse
import json

from rich.console import Console
from rich.table import Table

from drivers.bus import open_bus
from drivers.conformance import TINY_FRACTION, CheckResult, Prober, Suite, Verdict
from service.cli import enter_realtime
from service.config import load_config

_COLOUR = {Verdict.PASS: "green", Verdict.FAIL: "red", Verdict.SKIP: "yellow"}


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    console = Console()
    module = next((m for m in cfg.modules if m.node == args.node), None)
    limit_a = module.current_limit_a if module is not None else 1.0
    suite = Suite(
        args.node,
        current_limit_a=limit_a,
        expected=module.identity() if module is not None else None,
        allow_motion=args.allow_motion,
    )
    where = f"{cfg.bus.interface}:{cfg.bus.channel}"
    what = f"module {args.node} on {where}"
    if args.allow_motion:
        what += (
            f", motion allowed: at most {suite.tiny_a:.3f} A ({TINY_FRACTION:.0%} of its {limit_a:g} A limit)"
        )
    console.print(f"mrm-hil check-module: {what}")
    if module is None:
        console.print(f"node {args.node} is not in {args.config}: identity not compared, limit taken as 1 A")

    def show(r: CheckResult) -> None:
        console.print(f"  [{_COLOUR[r.verdict]}]{r.verdict}[/] {r.name}: {r.measured}")
        console.file.flush()  # a line per check as it ends, also through a pipe

    bus = open_bus(cfg.bus.to_bus_config())
    if not args.fast:  # the prober paces SYNCs like the daemon: its own lateness is not the module's
        rt = cfg.realtime
        enter_realtime(
            "mrm-hil check-module",
            args.rt_priority,
            rt.daemon_priority,
            rt.lock_memory,
            rt.chain_cpu,
            side="host",
        )
    try:
        results = suite.run(Prober(bus, args.node, period_s=cfg.loop.period_s, paced=not args.fast), show)
    finally:
        bus.shutdown()
    table = Table(title=f"module {args.node}: docs/protocol.md, clause by clause")
    for col in ("check", "result", "measured"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, f"[{_COLOUR[r.verdict]}]{r.verdict}[/]", r.measured)
    console.print(table)
    ran = [r for r in results if r.verdict is not Verdict.SKIP]
    failed = [r for r in ran if r.verdict is Verdict.FAIL]
    console.print(f"{len(ran) - len(failed)}/{len(ran)} run checks passed, {len(results) - len(ran)} skipped")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps([r.as_dict() for r in results], indent=1))
    return 0 if not failed and ran else 1
