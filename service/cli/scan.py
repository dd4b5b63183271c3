"""`mrm-hil scan`: which joint modules answer on the configured bus, and what they say they are.

Never enables anything: the only frame it sends is NMT IDENTIFY. Exit 1 when nobody answers.
"""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from drivers.bus import open_bus
from drivers.codec import state_name
from drivers.scan import modules_toml, scan
from service.config import load_config


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    console = Console()
    bus = open_bus(cfg.bus.to_bus_config())
    try:
        found = scan(bus, args.window)
    finally:
        bus.shutdown()
    where = f"{cfg.bus.interface}:{cfg.bus.channel}"
    if not found:
        console.print(
            f"[red]no module answered on {where} within {args.window:g} s[/red]. Check that the modules are "
            f"powered, that this is their bus (bus.interface / bus.channel), and the bit rate "
            f"({cfg.bus.bitrate_bps} bit/s here: every node on a CAN bus must use the same)."
        )
        return 1
    table = Table(title=f"{len(found)} module(s) on {where}")
    for col in ("node", "protocol", "gear ratio", "counts/rev", "link bits", "k_t [Nm/A]", "state", "faults"):
        table.add_column(col, justify="right" if col not in ("state", "faults") else "left")
    for node, mod in found.items():
        a = mod.announce
        ident = (
            [str(a.protocol_version), f"{a.gear_ratio:g}", str(a.motor_counts_per_rev), str(a.link_bits),
             f"{a.torque_constant_nm_per_a:g}"]
            if a is not None
            else ["?"] * 5
        )  # fmt: skip
        table.add_row(str(node), *ident, state_name(mod.state, mod.state_raw), mod.faults_text)
    console.print(table)
    if any(mod.faults is None for mod in found.values()):
        console.print(
            "faults ?: not reported yet. A module reports its fault word in STATUS, which follows SYNCs, "
            "and scan sends none (it must not disturb a running daemon); a FAULT state shows above."
        )
    if args.toml:
        print(modules_toml(found))
    return 0
